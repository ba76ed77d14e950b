"""Returns of the policies that bound every claim: the uniform-random policy and each constant action.

    python -m benchmark.baselines --envs CartPole-v1 Acrobot-v1 --episodes 10 --seeds 0 1 2 3 4 5 6 7 8 9 \\
        --out benchmark/results/baselines

Each policy is evaluated as the benchmark's agents are: on RL-Zoo's evaluation env for that env id
(``ExperimentManager.create_envs(1, eval_env=True)`` with the wrappers of ``hyperparams/staq.yml``, the
same in every algorithm's config file), by SB3's ``evaluate_policy`` over ``--episodes`` episodes per
evaluation, once per evaluation seed (the env's seed, as ``--seed`` seeds the zoo's eval env; the random
policy's action draws are seeded with it too), so that the seeds give a spread. A constant action is a
deterministic policy; the best constant action is the one with the highest mean over all seeds.

One file per env, ``OUT/<env slug>.json`` (:func:`evaluate_env`'s dict), and ``OUT/baselines.md``, a table
of every file in ``OUT``. The report (:mod:`benchmark.report`) reads them from
``benchmark/results/baselines/``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

from benchmark.grid import env_slug
from benchmark.launchers import source_version

__all__ = [
    "BASELINES_DIR",
    "BaselinePolicy",
    "baselines_markdown",
    "evaluate_env",
    "load_baselines",
    "main",
    "zoo_eval_env",
]

ROOT = Path(__file__).resolve().parent.parent
BASELINES_DIR = ROOT / "benchmark" / "results" / "baselines"
"""Where the committed baseline files live."""
CONF_FILE = ROOT / "hyperparams" / "staq.yml"


class BaselinePolicy:
    """A policy with SB3's ``predict`` interface: uniform random (``action=None``) or one constant action.

    :param action_space: the env's ``Discrete`` action space
    :param action: the constant action, or ``None`` for uniform random actions
    :param seed: seed of the random policy's draws
    """

    def __init__(self, action_space: spaces.Discrete, action: int | None = None, seed: int = 0) -> None:
        self.n = int(action_space.n)
        self.action = action
        self.rng = np.random.default_rng(seed)

    def predict(
        self, observation: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = False
    ) -> tuple[np.ndarray, None]:
        """``(actions (n_envs,), None)`` for a batch of observations ``(n_envs, ...)``."""
        n_envs = len(observation)
        if self.action is None:
            return self.rng.integers(self.n, size=n_envs), None
        return np.full(n_envs, self.action, dtype=np.int64), None


def zoo_eval_env(env_id: str, seed: int, conf_file: Path = CONF_FILE):  # type: ignore[no-untyped-def]
    """RL-Zoo's evaluation env of ``env_id`` for a run with ``--seed seed --conf-file conf_file`` (a VecEnv)."""
    from rl_zoo3.exp_manager import ExperimentManager

    from staq_sb3.zoo import register

    register()
    with tempfile.TemporaryDirectory() as log_folder, contextlib.redirect_stdout(io.StringIO()):
        manager = ExperimentManager(
            argparse.Namespace(), "staq", env_id, log_folder, seed=seed, config=str(conf_file), verbose=0
        )
        hyperparams, _ = manager.read_hyperparameters()
        _, manager.env_wrapper, _, manager.vec_env_wrapper = manager._preprocess_hyperparams(hyperparams)
        return manager.create_envs(1, eval_env=True)


def _evaluate(env_id: str, seed: int, episodes: int, action: int | None, conf_file: Path) -> list[float]:
    from stable_baselines3.common.evaluation import evaluate_policy

    env = zoo_eval_env(env_id, seed, conf_file)
    try:
        policy = BaselinePolicy(env.action_space, action, seed)
        returns, _ = evaluate_policy(
            policy,  # type: ignore[arg-type]
            env,
            n_eval_episodes=episodes,
            deterministic=action is not None,
            return_episode_rewards=True,
        )
    finally:
        env.close()
    return [float(r) for r in returns]


def evaluate_env(env_id: str, seeds: Sequence[int], episodes: int, conf_file: Path = CONF_FILE) -> dict[str, Any]:
    """The uniform-random policy and every constant action on ``env_id``, ``episodes`` episodes per seed.

    :return: ``{"env", "episodes", "seeds", "conf_file", "source", "n_actions", "policies", "best_constant"}``;
        ``policies[name]`` (``"random"``, ``"constant-<a>"``) holds ``episode_returns`` ``(n_seeds, episodes)``
        and ``per_seed`` (the mean over each seed's episodes, as an agent's evaluation is); ``best_constant``
        names the constant action with the highest mean
    """
    n_actions = int(zoo_eval_env(env_id, seeds[0], conf_file).action_space.n)
    policies: dict[str, dict[str, Any]] = {}
    for name, action in [("random", None)] + [(f"constant-{a}", a) for a in range(n_actions)]:
        returns = [_evaluate(env_id, seed, episodes, action, conf_file) for seed in seeds]
        policies[name] = {"episode_returns": returns, "per_seed": [float(np.mean(r)) for r in returns]}
    constants = [name for name in policies if name != "random"]
    best = max(constants, key=lambda name: np.mean(policies[name]["per_seed"]))
    return {
        "env": env_id,
        "episodes": episodes,
        "seeds": list(seeds),
        "conf_file": conf_file.relative_to(ROOT).as_posix() if conf_file.is_relative_to(ROOT) else str(conf_file),
        "source": source_version(),
        "n_actions": n_actions,
        "policies": policies,
        "best_constant": best,
    }


def load_baselines(directory: Path = BASELINES_DIR) -> dict[str, dict[str, Any]]:
    """Every ``<env slug>.json`` of ``directory``, keyed by env id (empty if the folder does not exist)."""
    found: dict[str, dict[str, Any]] = {}
    for path in sorted(Path(directory).glob("*.json")):
        data = json.loads(path.read_text())
        found[data["env"]] = data
    return found


def summary(data: dict[str, Any], name: str) -> tuple[float, float]:
    """``(mean, sample std (ddof=1))`` over evaluation seeds of policy ``name`` (``"random"``, ``"best"``, ...)."""
    per_seed = np.asarray(data["policies"][data["best_constant"] if name == "best" else name]["per_seed"])
    return float(per_seed.mean()), float(per_seed.std(ddof=1)) if len(per_seed) > 1 else math.nan


def baselines_markdown(found: dict[str, dict[str, Any]]) -> str:
    """The table of ``baselines.md``: per env, the random policy, the best constant action and every action."""
    lines = [
        "# Baselines: the uniform-random policy and the constant actions",
        "",
        "Return per evaluation (the mean over its episodes), mean ± sample std (ddof=1) over evaluation seeds;",
        "RL-Zoo's evaluation env, SB3's `evaluate_policy` (`python -m benchmark.baselines`, module docstring).",
        "",
        "| env | episodes per evaluation | seeds | uniform random | best constant action | every constant action |",
        "|---|---|---|---|---|---|",
    ]
    for env, data in found.items():
        random_mean, random_std = summary(data, "random")
        best_mean, best_std = summary(data, "best")
        every = ", ".join(
            f"{name.split('-')[1]}: {np.mean(p['per_seed']):.1f}"
            for name, p in data["policies"].items()
            if name != "random"
        )
        seeds = data["seeds"]
        lines.append(
            f"| {env} | {data['episodes']} | {seeds[0]}-{seeds[-1]} | {random_mean:.2f} ± {random_std:.2f} "
            f"| {data['best_constant'].split('-')[1]}: {best_mean:.2f} ± {best_std:.2f} | {every} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m benchmark.baselines``; returns the exit status."""
    parser = argparse.ArgumentParser(prog="python -m benchmark.baselines", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--envs", nargs="+", required=True)
    parser.add_argument("--episodes", type=int, default=10, help="episodes per evaluation (as the agents')")
    parser.add_argument("--seeds", nargs="+", type=int, default=list(range(10)), help="evaluation seeds")
    parser.add_argument("--conf-file", type=Path, default=CONF_FILE, help="the config whose env wrappers to use")
    parser.add_argument("--out", type=Path, default=BASELINES_DIR)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for env_id in args.envs:
        data = evaluate_env(env_id, args.seeds, args.episodes, args.conf_file.resolve())
        path = args.out / f"{env_slug(env_id)}.json"
        path.write_text(json.dumps(data, indent=1) + "\n")
        print(f"benchmark.baselines: {env_id}: wrote {path}", flush=True)
    (args.out / "baselines.md").write_text(baselines_markdown(load_baselines(args.out)))
    print((args.out / "baselines.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
