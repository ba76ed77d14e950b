"""Named benchmark grids: ``smoke``, ``cpu``, ``cpu-staq-paper``, ``minatar-cnn``, ``beyond-cpu``, ``paper``,
``ablation-m``, ``ablation-m-cpu``, ``half-cpu``, ``full-stack``, ``paper-acrobot-long``.

Every preset lists, visibly, the ``--hyperparams`` overrides it adds on top of the config files
(``hyperparams/<algo>.yml``, the paper's configs), keyed by zoo algorithm or label (see
:func:`benchmark.grid.expand_grid`). The ``paper`` and ``ablation-m`` presets add none: they are the
paper's protocol (SPEC Sec. 10) as the config files define it; ``cpu-staq-paper`` adds none either (StaQ's paper
configuration at the ``cpu`` preset's budget). The others shrink the budgets
that are counted in environment steps (learning starts, policy update interval, entropy decay,
exploration decay, rollout length) so that short runs still learn something.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from benchmark.grid import Job, expand_grid

__all__ = ["BASELINES", "PAPER_ALGOS", "PAPER_ENVS", "PRESETS", "Preset", "get_preset"]

PAPER_ALGOS: tuple[str, ...] = ("staq", "ppo", "trpo", "mdqn", "dqn")
"""StaQ and the paper's four baselines, in the order of the paper's Table 2."""

BASELINES: tuple[str, ...] = PAPER_ALGOS[1:]

CLASSIC_ENVS: tuple[str, ...] = ("CartPole-v1", "Acrobot-v1", "LunarLander-v3", "MountainCar-v0")
MUJOCO_ENVS: tuple[str, ...] = tuple(
    f"Discrete{name}-v4" for name in ("Hopper", "Walker2d", "HalfCheetah", "Ant", "Humanoid")
)
MINATAR_ENVS: tuple[str, ...] = tuple(
    f"MinAtar/{game}-v1" for game in ("Asterix", "Breakout", "Freeway", "Seaquest", "SpaceInvaders")
)
PAPER_ENVS: tuple[str, ...] = CLASSIC_ENVS + MUJOCO_ENVS + MINATAR_ENVS
"""The 14 environments of the paper (Sec. 6, Table 2), in the table's order."""

MEMORY_SIZES: tuple[int, ...] = (1, 50, 100, 300, 500)
"""Memory sizes M of the ablation (paper Fig. 3 right, Fig. 9)."""


@dataclass(frozen=True)
class Preset:
    """A named grid of jobs.

    :param name: preset name (``--preset``)
    :param description: one line for ``--list-presets``
    :param algos: algorithm labels
    :param envs: env ids; those whose optional package is missing are skipped at run time, with a message
    :param seeds: seeds
    :param steps: environment steps per job
    :param eval_freq: evaluation period in environment steps
    :param eval_episodes: episodes per evaluation (deterministic policy)
    :param overrides: ``--hyperparams`` per zoo algorithm / label / ``"*"``
    """

    name: str
    description: str
    algos: tuple[str, ...]
    envs: tuple[str, ...]
    seeds: tuple[int, ...]
    steps: int
    eval_freq: int
    eval_episodes: int
    overrides: Mapping[str, Mapping[str, str]] = field(default_factory=dict)

    def jobs(self) -> list[Job]:
        """The preset's jobs (every env, available or not)."""
        return expand_grid(
            self.algos, self.envs, self.seeds, self.steps, self.eval_freq, self.eval_episodes, self.overrides
        )


# --- smoke: every algorithm, 2 classic envs, 1 seed, 3000 steps: a few minutes on 2 cores --------------------
SMOKE_OVERRIDES: dict[str, dict[str, str]] = {
    # StaQ: a new Q-function every 250 steps (paper: 5000), a stack of at most 10, entropy annealed over 2K steps
    "staq": {
        "policy_update_interval": "250",
        "memory_size": "10",
        "learning_starts": "250",
        "ent_decay_steps": "2000",
    },
    # (M-)DQN: learn from step 500, epsilon decayed over the first 30% of the run, frequent target syncs
    "dqn": {"learning_starts": "500", "exploration_fraction": "0.3", "target_update_interval": "100"},
    "mdqn": {"learning_starts": "500", "exploration_fraction": "0.3", "target_update_interval": "100"},
    # PPO / TRPO: short rollouts so that 3000 steps give several policy updates (paper horizon: 2048)
    "ppo": {"n_steps": "128", "batch_size": "64"},
    "trpo": {"n_steps": "128", "batch_size": "64"},
}

# --- cpu: classic control, 3 seeds, 150K steps: an afternoon on a laptop ---------------------------------------
CPU_OVERRIDES: dict[str, dict[str, str]] = {
    # StaQ: 150 policy updates in 150K steps (paper: 1000 in 5M), M=100, entropy annealed over the first 50K steps
    "staq": {
        "policy_update_interval": "1000",
        "memory_size": "100",
        "learning_starts": "1000",
        "ent_decay_steps": "50000",
    },
    # (M-)DQN: epsilon decayed over the first 15K steps (paper: 20K of 5M, i.e. the same absolute scale)
    "dqn": {"learning_starts": "1000", "exploration_fraction": "0.1"},
    "mdqn": {"learning_starts": "1000", "exploration_fraction": "0.1"},
    # PPO / TRPO: horizon 1024 instead of 2048: ~146 updates in 150K steps
    "ppo": {"n_steps": "1024"},
    "trpo": {"n_steps": "1024"},
}

# --- minatar-cnn: CnnPolicy vs MlpPolicy, StaQ and DQN, MinAtar Breakout and Freeway, 2 seeds, 60K steps ---------
MINATAR_CNN_ALGOS: tuple[str, ...] = ("staq", "staq-cnn", "dqn", "dqn-cnn")
"""MlpPolicy (``hyperparams/<algo>.yml``: the paper's 256 x 2 / 128 x 2 MLPs on the flattened grid) and
CnnPolicy (``-cnn``: ``hyperparams/<algo>_cnn.yml``, MinAtarCNN) of StaQ and DQN."""

MINATAR_CNN_OVERRIDES: dict[str, dict[str, str]] = {
    # StaQ: as the cpu preset (60 policy updates in 60K steps, M=100, entropy annealed over 50K steps)
    "staq": dict(CPU_OVERRIDES["staq"]),
    # DQN: learn from step 1000 (paper: 20K), epsilon decayed over 6K steps (paper: 20K), a target sync every
    # 1000 steps (paper: 8000, i.e. 7 syncs in 60K steps)
    "dqn": {"learning_starts": "1000", "exploration_fraction": "0.1", "target_update_interval": "1000"},
}

# --- beyond-cpu: a first look beyond classic control, StaQ, DQN and PPO, MinAtar/Breakout and DiscreteHopper ------
BEYOND_CPU_OVERRIDES: dict[str, dict[str, str]] = {
    # the minatar-cnn preset's StaQ and DQN overrides (its MinAtar/Breakout staq and dqn jobs are these jobs)
    "staq": dict(MINATAR_CNN_OVERRIDES["staq"]),
    "dqn": dict(MINATAR_CNN_OVERRIDES["dqn"]),
    # PPO: the cpu preset's horizon (1024 instead of 2048)
    "ppo": dict(CPU_OVERRIDES["ppo"]),
}

# --- ablation-m-cpu: the memory ablation (paper Fig. 3 right) at a budget where every M fills its stack -----------
CPU_MEMORY_SIZES: tuple[int, ...] = (1, 5, 50, 300)
"""M of the CPU memory ablation: the paper's "M > 5 seems sufficient" on Acrobot, bracketed."""

ABLATION_M_CPU_OVERRIDES: dict[str, dict[str, str]] = {
    # StaQ: a policy update every 375 steps, 397 in 150K steps, so that M=300 fills at ~114K and then runs ~97
    # updates with a full stack (at the paper's 5000, 150K steps give 30 updates: M=50 and M=300 would be one
    # run); entropy annealed over the first 50K steps as in the cpu preset, whose budget and evaluation it shares
    "staq": {"policy_update_interval": "375", "learning_starts": "1000", "ent_decay_steps": "50000"},
}

# --- half-cpu: StaQ's float16 stack beside its float32 one, at the cpu preset's StaQ config (issue 25) ----------
HALF_CPU_OVERRIDES: dict[str, dict[str, str]] = {
    # the cpu preset's StaQ (M=100, an update every 1000 steps: the stack is full from ~101K steps on)
    "staq": dict(CPU_OVERRIDES["staq"]),
}

FULL_STACK_OVERRIDES: dict[str, dict[str, str]] = {
    # StaQ (M=300, every other setting the paper's): a policy update every 800 steps instead of 5000, so that the
    # stack is full from 800 * 300 + learning_starts = 240K + learning_starts steps, the last 60% of a 600K run
    "staq": {"policy_update_interval": "800"},
    # DQN and M-DQN (their paper configurations): the 20K-step epsilon decay of the paper's Table 8, which the
    # yml writes as a fraction of 5M steps (0.004) and RL-Zoo applies to -n (0.004 of 600K would be 2.4K steps)
    "dqn": {"exploration_fraction": "20000/600000"},
    "mdqn": {"exploration_fraction": "20000/600000"},
}
PAPER_ACROBOT_LONG_OVERRIDES: dict[str, dict[str, str]] = {
    "dqn": {"exploration_fraction": "20000/2000000"},  # the paper's 20K-step decay at -n 2M (see above)
}

PRESETS: dict[str, Preset] = {
    preset.name: preset
    for preset in (
        Preset(
            name="smoke",
            description="every algorithm on CartPole-v1 and Acrobot-v1, 1 seed, 3000 steps (a few minutes, 2 cores)",
            algos=PAPER_ALGOS,
            envs=("CartPole-v1", "Acrobot-v1"),
            seeds=(0,),
            steps=3_000,
            eval_freq=1_000,
            eval_episodes=3,
            overrides=SMOKE_OVERRIDES,
        ),
        Preset(
            name="cpu",
            description="classic control (LunarLander-v3 only with box2d), 3 seeds, 150K steps (an afternoon)",
            algos=PAPER_ALGOS,
            envs=CLASSIC_ENVS,
            seeds=(0, 1, 2),
            steps=150_000,
            eval_freq=5_000,
            eval_episodes=10,
            overrides=CPU_OVERRIDES,
        ),
        # StaQ with hyperparams/staq.yml as it is (paper Table 5: M=300, a policy update every 5000 steps, scaled
        # entropy 2.0 -> 0.4 over 500K steps; learning_starts, which the paper does not give, the class default):
        # 29 policy updates in 150K steps, the stack never fills and the scaled entropy weight stays above 1.5
        Preset(
            name="cpu-staq-paper",
            description="StaQ at its paper configuration (no overrides) beside the cpu preset: CartPole-v1, "
            "Acrobot-v1, 3 seeds, 150K steps",
            algos=("staq",),
            envs=("CartPole-v1", "Acrobot-v1"),
            seeds=(0, 1, 2),
            steps=150_000,
            eval_freq=5_000,
            eval_episodes=10,
        ),
        Preset(
            name="minatar-cnn",
            description="CnnPolicy vs MlpPolicy, StaQ and DQN: MinAtar Breakout and Freeway, 2 seeds, 60K steps",
            algos=MINATAR_CNN_ALGOS,
            envs=("MinAtar/Breakout-v1", "MinAtar/Freeway-v1"),
            seeds=(0, 1),
            steps=60_000,
            eval_freq=10_000,
            eval_episodes=5,
            overrides=MINATAR_CNN_OVERRIDES,
        ),
        Preset(
            name="full-stack",
            description="StaQ with a full M=300 stack (an update every 800 steps: full from ~240K) beside StaQ M=1, "
            "DQN, M-DQN: Acrobot-v1, CartPole-v1, 3 seeds, 600K steps (days of CPU: resumable)",
            algos=("staq", "staq-M1", "dqn", "mdqn"),
            envs=("Acrobot-v1", "CartPole-v1"),
            seeds=(0, 1, 2),
            steps=600_000,
            eval_freq=10_000,
            eval_episodes=10,
            overrides=FULL_STACK_OVERRIDES,
        ),
        Preset(
            name="paper-acrobot-long",
            description="StaQ at its paper configuration (update every 5000 steps: the stack full from ~1.5M) and "
            "DQN on Acrobot-v1, seed 0, 2M steps (days of CPU: resumable)",
            algos=("staq", "dqn"),
            envs=("Acrobot-v1",),
            seeds=(0,),
            steps=2_000_000,
            eval_freq=10_000,
            eval_episodes=10,
            overrides=PAPER_ACROBOT_LONG_OVERRIDES,
        ),
        Preset(
            name="paper",
            description="the paper's protocol: 14 envs, 10 seeds, 5M steps, eval every 100K steps over 50 episodes",
            algos=PAPER_ALGOS,
            envs=PAPER_ENVS,
            seeds=tuple(range(10)),
            steps=5_000_000,
            eval_freq=100_000,
            eval_episodes=50,
        ),
        Preset(
            name="ablation-m",
            description="StaQ memory ablation M in {1,50,100,300,500}: Acrobot + 5 MuJoCo envs, 5 seeds, 5M steps",
            algos=tuple(f"staq-M{m}" for m in MEMORY_SIZES),
            envs=("Acrobot-v1", *MUJOCO_ENVS),
            seeds=tuple(range(5)),
            steps=5_000_000,
            eval_freq=100_000,
            eval_episodes=50,
        ),
        Preset(
            name="beyond-cpu",
            description="StaQ, DQN, PPO on MinAtar/Breakout-v1 and DiscreteHopper-v4 (mujoco), 2 seeds, 60K steps",
            algos=("staq", "dqn", "ppo"),
            envs=("MinAtar/Breakout-v1", "DiscreteHopper-v4"),
            seeds=(0, 1),
            steps=60_000,
            eval_freq=10_000,
            eval_episodes=5,
            overrides=BEYOND_CPU_OVERRIDES,
        ),
        Preset(
            name="ablation-m-cpu",
            description="StaQ memory ablation M in {1,5,50,300} on Acrobot-v1, 2 seeds, 150K steps (every stack fills)",
            algos=tuple(f"staq-M{m}" for m in CPU_MEMORY_SIZES),
            envs=("Acrobot-v1",),
            seeds=(0, 1),
            steps=150_000,
            eval_freq=5_000,
            eval_episodes=10,
            overrides=ABLATION_M_CPU_OVERRIDES,
        ),
        Preset(
            name="half-cpu",
            description="StaQ with a float32 and a float16 stack: CartPole-v1, Acrobot-v1, 2 seeds, 150K steps (cpu config)",
            algos=("staq", "staq-f16"),
            envs=("CartPole-v1", "Acrobot-v1"),
            seeds=(0, 1),
            steps=150_000,
            eval_freq=5_000,
            eval_episodes=10,
            overrides=HALF_CPU_OVERRIDES,
        ),
    )
}


def get_preset(name: str) -> Preset:
    """The preset called ``name``.

    :raises ValueError: unknown name (the message lists the known ones)
    """
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known presets: {', '.join(PRESETS)}") from None
