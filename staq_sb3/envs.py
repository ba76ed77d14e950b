"""Environments of the StaQ paper's suite (paper Sec. 6, App. H), as Gymnasium registrations.

- **Classic** control: ``CartPole-v1``, ``Acrobot-v1``, ``LunarLander-v3`` (v2 in the paper; needs
  ``box2d``), ``MountainCar-v0``: Gymnasium's own ids, unchanged.
- **MuJoCo**, discretised: ``Discrete<Name>-v4`` (the paper's version) and ``Discrete<Name>-v5`` for
  Hopper, Walker2d, HalfCheetah, Ant, Humanoid: the Gymnasium MuJoCo env behind a
  :class:`DiscretizedActionWrapper` (``2d + 1`` actions), with the base env's 1000-step limit.
- **MinAtar**: ``MinAtar/<Game>-v1`` (minimal action set) for Asterix, Breakout, Freeway, Seaquest,
  SpaceInvaders, built by the ``minatar`` package's own Gymnasium env (``minatar.gym.BaseEnv``) and
  registered here with the paper's 5000-step limit (MinAtar has no limit of its own). Observations
  are boolean ``(10, 10, C)`` boxes, which SB3 MLP policies accept as they are (``preprocess_obs``
  casts them to float and ``FlattenExtractor`` flattens them), so no observation wrapper is needed.

The paper's 5000-step limit (App. H) is an *outer* cap: :class:`PaperTimeLimit` truncates at
``min(existing limit, 5000)``, so CartPole keeps 500 and MuJoCo 1000. Every RL-Zoo yml of
``hyperparams/`` applies it through ``env_wrapper``.

:func:`register_envs` is idempotent and cheap (entry points are strings: nothing is imported until an
env is made), so ``import staq_sb3`` can call it.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import TimeLimit

__all__ = [
    "CLASSIC_ENVS",
    "MINATAR_ENVS",
    "MUJOCO_ENVS",
    "MUJOCO_V5_ENVS",
    "PAPER_ENVS",
    "PAPER_TIME_LIMIT",
    "DiscretizedActionWrapper",
    "EnvFamily",
    "PaperTimeLimit",
    "discrete_action_table",
    "env_family",
    "make_discretized_mujoco",
    "register_envs",
]

PAPER_TIME_LIMIT: int = 5000
"""Episode cap (environment steps) enforced in every environment of the paper (App. H)."""

EnvFamily = Literal["classic", "mujoco", "minatar"]
"""The three families of the paper's suite (:func:`env_family`)."""

CLASSIC_ENVS: tuple[str, ...] = ("CartPole-v1", "Acrobot-v1", "LunarLander-v3", "MountainCar-v0")
"""The classic-control ids of the paper's suite (Gymnasium's own; LunarLander is v2 in the paper)."""
_MUJOCO_NAMES: tuple[str, ...] = ("Hopper", "Walker2d", "HalfCheetah", "Ant", "Humanoid")
MUJOCO_ENVS: tuple[str, ...] = tuple(f"Discrete{name}-v4" for name in _MUJOCO_NAMES)
"""The discretised MuJoCo ids of the paper's suite (v4, the paper's version), registered by :func:`register_envs`."""
MUJOCO_V5_ENVS: tuple[str, ...] = tuple(f"Discrete{name}-v5" for name in _MUJOCO_NAMES)
"""The same on Gymnasium's maintained v5 MuJoCo envs."""
# Gymnasium-style name -> minatar's game name.
_MINATAR_GAMES: dict[str, str] = {
    "Asterix": "asterix",
    "Breakout": "breakout",
    "Freeway": "freeway",
    "Seaquest": "seaquest",
    "SpaceInvaders": "space_invaders",
}
MINATAR_ENVS: tuple[str, ...] = tuple(f"MinAtar/{name}-v1" for name in _MINATAR_GAMES)
"""The MinAtar ids of the paper's suite, registered by :func:`register_envs` with the 5000-step limit."""

PAPER_ENVS: tuple[str, ...] = CLASSIC_ENVS + MUJOCO_ENVS + MINATAR_ENVS
"""The 14 env ids of the paper's suite, in the paper's order (Table 2), as registered here."""

# Episode limit of Gymnasium's MuJoCo envs, used if the base id is not in the registry at
# registration time (making the env then fails with Gymnasium's own error).
_MUJOCO_DEFAULT_LIMIT = 1000
_CLASSIC_NAMES = frozenset(env_id.split("-")[0] for env_id in CLASSIC_ENVS)


def env_family(env_id: str) -> EnvFamily:
    """Classify an env id of the paper's suite.

    :param env_id: a Gymnasium id, e.g. ``"CartPole-v1"``, ``"DiscreteHopper-v4"``, ``"Hopper-v4"``,
        ``"MinAtar/Breakout-v1"``, ``"LunarLander-v2"`` (any version is accepted).
    :return: ``"classic"``, ``"mujoco"`` or ``"minatar"``.
    :raises ValueError: if ``env_id`` belongs to none of the three families.
    """
    if env_id.startswith("MinAtar/"):
        return "minatar"
    name = env_id.split("-")[0]
    if name.startswith("Discrete") and name[len("Discrete") :] in _MUJOCO_NAMES:
        return "mujoco"
    if name in _MUJOCO_NAMES:
        return "mujoco"
    if name in _CLASSIC_NAMES:
        return "classic"
    raise ValueError(
        f"env_family: env_id={env_id!r} is not in the paper's suite (classic, mujoco or minatar); "
        f"known ids: {list(PAPER_ENVS) + list(MUJOCO_V5_ENVS)}"
    )


def discrete_action_table(action_dim: int) -> np.ndarray:
    """The ``2d + 1`` discrete actions of paper Sec. 6, as vectors of the ``[-1, 1]^d`` box.

    Row 0 is the zero vector; row ``1 + 2i`` is ``+1`` on coordinate ``i``; row ``2 + 2i`` is ``-1``
    on coordinate ``i`` (zeros elsewhere).

    :param action_dim: ``d >= 1``, the dimension of the continuous action.
    :return: float64 array of shape ``(2 * action_dim + 1, action_dim)``.
    """
    if isinstance(action_dim, bool) or not isinstance(action_dim, (int, np.integer)) or action_dim < 1:
        raise ValueError(f"discrete_action_table: action_dim must be an int >= 1, got action_dim={action_dim!r}")
    table = np.zeros((2 * action_dim + 1, action_dim), dtype=np.float64)
    for i in range(action_dim):
        table[1 + 2 * i, i] = 1.0
        table[2 + 2 * i, i] = -1.0
    return table


class DiscretizedActionWrapper(gym.ActionWrapper):
    """Turn a bounded 1-D ``Box`` action space into ``Discrete(2d + 1)`` (paper Sec. 6).

    Discrete action ``k`` is row ``k`` of :attr:`unit_actions` (a vector of ``[-1, 1]^d``), mapped
    affinely onto the env's bounds: ``low + (u + 1) / 2 * (high - low)``.

    ===============  ===========================================  ====================================
    index ``k``      vector ``u`` of ``[-1, 1]^d``                sent to the env
    ===============  ===========================================  ====================================
    ``0``            all zeros                                    ``(low + high) / 2``
    ``1 + 2i``       ``+1`` on coordinate ``i``, zeros elsewhere  ``high[i]`` on ``i``, mid elsewhere
    ``2 + 2i``       ``-1`` on coordinate ``i``, zeros elsewhere  ``low[i]`` on ``i``, mid elsewhere
    ===============  ===========================================  ====================================

    For the MuJoCo envs of the paper (symmetric bounds) "mid" is 0, i.e. the zero torque.

    :param env: env with a ``Box`` action space of shape ``(d,)`` and finite bounds.
    :raises TypeError: if the action space is not a ``Box``.
    :raises ValueError: if it is not 1-D or has an infinite bound.

    Attributes: ``unit_actions`` ``(2d + 1, d)`` float64, the ``[-1, 1]`` table;
    ``env_actions`` ``(2d + 1, d)`` in the env's action dtype, the actions actually sent.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        box = env.action_space
        if not isinstance(box, spaces.Box):
            raise TypeError(f"DiscretizedActionWrapper: env.action_space must be a gymnasium.spaces.Box, got {box!r}")
        if len(box.shape) != 1:
            raise ValueError(f"DiscretizedActionWrapper: env.action_space must be 1-D, got shape={box.shape} ({box!r})")
        low = np.asarray(box.low, dtype=np.float64)
        high = np.asarray(box.high, dtype=np.float64)
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            raise ValueError(
                f"DiscretizedActionWrapper: env.action_space must be bounded, got low={box.low}, high={box.high}"
            )
        self.unit_actions: np.ndarray = discrete_action_table(box.shape[0])
        self.env_actions: np.ndarray = (low + (self.unit_actions + 1.0) * 0.5 * (high - low)).astype(box.dtype)
        self.action_space = spaces.Discrete(self.unit_actions.shape[0])

    def action(self, action: Any) -> np.ndarray:
        """Map a discrete index (int, or a numpy scalar / size-1 array) to the env's action, shape ``(d,)``."""
        index = int(np.asarray(action).item())
        n = self.unit_actions.shape[0]
        if not 0 <= index < n:
            raise ValueError(f"DiscretizedActionWrapper: action must be in [0, {n}), got action={action!r}")
        return self.env_actions[index].copy()


def _existing_time_limit(env: gym.Env) -> int | None:
    """The tightest step limit already on ``env`` (its spec, or any ``TimeLimit`` in its chain)."""
    limits: list[int] = []
    spec = env.spec
    if spec is not None and spec.max_episode_steps is not None:
        limits.append(int(spec.max_episode_steps))
    inner: Any = env
    while isinstance(inner, gym.Wrapper):
        if isinstance(inner, TimeLimit):
            limits.append(int(inner._max_episode_steps))
        inner = inner.env
    return min(limits) if limits else None


class PaperTimeLimit(TimeLimit):
    """The paper's outer episode cap (App. H): truncate at ``min(existing limit, max_episode_steps)``.

    It never lengthens an episode: CartPole-v1 stays at 500 steps, MuJoCo at 1000; an env without a
    limit (raw MinAtar) is truncated at ``max_episode_steps``. For RL-Zoo::

        env_wrapper:
          - staq_sb3.envs.PaperTimeLimit:
              max_episode_steps: 5000

    Note that RL-Zoo applies ``env_wrapper`` *outside* SB3's ``Monitor``, which then does not see a
    truncation made by this wrapper; the MinAtar ids registered here carry the limit in their spec
    (inside ``Monitor``), so on the paper's suite this wrapper only ever re-states a limit.

    :param env: the env to wrap.
    :param max_episode_steps: the cap, an int >= 1 (environment steps; default 5000).
    """

    def __init__(self, env: gym.Env, max_episode_steps: int = PAPER_TIME_LIMIT) -> None:
        if isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, (int, np.integer)):
            raise TypeError(
                f"PaperTimeLimit: max_episode_steps must be an int, got max_episode_steps={max_episode_steps!r}"
            )
        if max_episode_steps < 1:
            raise ValueError(
                f"PaperTimeLimit: max_episode_steps must be >= 1, got max_episode_steps={max_episode_steps}"
            )
        existing = _existing_time_limit(env)
        cap = int(max_episode_steps)
        super().__init__(env, cap if existing is None else min(existing, cap))


def make_discretized_mujoco(base_id: str, **kwargs: Any) -> gym.Env:
    """Entry point of the ``Discrete<Name>-v*`` ids: ``gym.make(base_id)`` + :class:`DiscretizedActionWrapper`.

    The base env is made without its own ``TimeLimit`` (the registration of the discrete id carries
    the same limit, so ``spec.max_episode_steps`` reads right) and without its env checker (the outer
    ``gym.make`` adds one).

    :param base_id: a Gymnasium MuJoCo id, e.g. ``"Hopper-v4"``.
    :param kwargs: passed to the base env (e.g. ``render_mode``, ``ctrl_cost_weight``).
    :raises RuntimeError: if the base env cannot be made (its error is chained).
    """
    try:
        with warnings.catch_warnings():
            # The v4 ids are the paper's: Gymnasium's "out of date, upgrade to v5" is expected.
            warnings.filterwarnings("ignore", message=".*is out of date.*")
            env = gym.make(base_id, max_episode_steps=-1, disable_env_checker=True, **kwargs)
    except Exception as error:  # re-raised with the context a user needs
        hint = " (the paper used -v4; the -v5 ids are the maintained alternative)" if base_id.endswith("-v4") else ""
        raise RuntimeError(
            f"make_discretized_mujoco: could not make the base MuJoCo env base_id={base_id!r}{hint}: "
            f"{type(error).__name__}: {error}. MuJoCo envs need `pip install mujoco` (Gymnasium >= 1.0)."
        ) from error
    return DiscretizedActionWrapper(env)


def _register(env_id: str, entry_point: str, kwargs: Mapping[str, Any], max_episode_steps: int | None) -> None:
    """Register ``env_id`` unless the identical registration exists; replace (with a warning) a different one."""
    existing = gym.registry.get(env_id)
    if existing is not None:
        if (
            existing.entry_point == entry_point
            and dict(existing.kwargs) == dict(kwargs)
            and existing.max_episode_steps == max_episode_steps
        ):
            return
        gym.logger.warn(
            f"staq_sb3.envs.register_envs: replacing the registration of {env_id} "
            f"(entry_point={existing.entry_point!r}, kwargs={existing.kwargs}, "
            f"max_episode_steps={existing.max_episode_steps}) by the paper's "
            f"(entry_point={entry_point!r}, kwargs={dict(kwargs)}, max_episode_steps={max_episode_steps})"
        )
        del gym.registry[env_id]
    gym.register(id=env_id, entry_point=entry_point, kwargs=dict(kwargs), max_episode_steps=max_episode_steps)


def register_envs() -> None:
    """Register the discretised MuJoCo ids (v4 and v5) and the paper's MinAtar ids in Gymnasium.

    Idempotent and cheap: nothing is imported; ``minatar`` and ``mujoco`` are only needed when
    such an env is made. Classic ids are Gymnasium's own and are left untouched.
    """
    for name in _MUJOCO_NAMES:
        for version in ("v4", "v5"):
            base_id = f"{name}-{version}"
            base_spec = gym.registry.get(base_id)
            limit = base_spec.max_episode_steps if base_spec is not None else _MUJOCO_DEFAULT_LIMIT
            _register(
                f"Discrete{base_id}",
                entry_point="staq_sb3.envs:make_discretized_mujoco",
                kwargs={"base_id": base_id},
                max_episode_steps=limit,
            )
    for name, game in _MINATAR_GAMES.items():
        # Same entry point and kwargs as minatar.gym.register_envs() (v1 = minimal action set),
        # plus the paper's 5000-step limit, which MinAtar lacks (App. H: Seaquest can run forever).
        _register(
            f"MinAtar/{name}-v1",
            entry_point="minatar.gym:BaseEnv",
            kwargs={"game": game, "use_minimal_action_set": True},
            max_episode_steps=PAPER_TIME_LIMIT,
        )


ATARI_INSTALL = 'pip install -e ".[atari]"'
"""How to get Atari: ale-py, the optional ``atari`` extra of setup.cfg."""


def is_atari_id(env_id: str) -> bool:
    """An ALE id: ``ALE/<Game>-v5``, ``<Game>NoFrameskip-v4``, ``<Game>Deterministic-v4`` (and v0)."""
    return env_id.startswith("ALE/") or "NoFrameskip-v" in env_id or "Deterministic-v" in env_id


def check_atari_available(env_id: str) -> None:
    """Raise ``ModuleNotFoundError`` with the install command when ``env_id`` is an Atari game and ale-py is missing.

    With ale-py installed, importing it registers the ids in Gymnasium (ale-py >= 0.9).
    """
    if env_id in gym.registry or not is_atari_id(env_id):
        return
    try:
        import ale_py  # noqa: F401  (registers the ALE ids)
    except ModuleNotFoundError as error:
        raise ModuleNotFoundError(
            f"env_id={env_id!r} is an Atari game and needs ale-py, which is not installed: {ATARI_INSTALL}"
        ) from error
