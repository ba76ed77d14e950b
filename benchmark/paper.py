"""The StaQ paper's reference numbers: Table 2's final returns (SPEC Sec. 11), 5M steps, 10 seeds."""

from __future__ import annotations

__all__ = ["PAPER_TABLE2", "paper_best", "paper_env_name", "paper_value"]

# Paper Table 2 (SPEC Sec. 11): final return, keyed by the paper's env names and algorithm columns.
_TABLE2_COLUMNS = ("staq", "ppo", "trpo", "mdqn", "dqn")
_TABLE2_ROWS: dict[str, tuple[float, float, float, float, float]] = {
    "CartPole-v1": (500, 500, 500, 457, 463),
    "Acrobot-v1": (-62, -63, -64, -63, -69),
    "LunarLander-v2": (285, 227, 222, 88, 265),
    "MountainCar-v0": (-200, -141, -118, -100, -113),
    "Hopper-v4": (3196, 2411, 2672, 2600, 2279),
    "Walker2d-v4": (3550, 2799, 3010, 1364, 1424),
    "HalfCheetah-v4": (3061, 2001, 1731, 2098, 2294),
    "Ant-v4": (2910, 2277, 2452, 1776, 1871),
    "Humanoid-v4": (5273, 588, 700, 2580, 2887),
    "MinAtar/Asterix-v1": (1, 2, 2, 17, 15),
    "MinAtar/Breakout-v1": (37, 14, 9, 30, 32),
    "MinAtar/Freeway-v1": (32, 36, 26, 59, 58),
    "MinAtar/Seaquest-v1": (14, 3, 5, 51, 47),
    "MinAtar/SpaceInvaders-v1": (204, 44, 54, 193, 132),
}
PAPER_TABLE2: dict[str, dict[str, float]] = {
    env: dict(zip(_TABLE2_COLUMNS, row, strict=True)) for env, row in _TABLE2_ROWS.items()
}
"""``PAPER_TABLE2[paper env][algo]``: the paper's final returns (Table 2)."""

_ENV_ALIASES = {"LunarLander-v3": "LunarLander-v2"}  # Gymnasium renamed v2 -> v3; same task


def paper_env_name(env_id: str) -> str:
    """The paper's name of ``env_id``: ``LunarLander-v3`` -> ``LunarLander-v2``, ``DiscreteHopper-v4`` -> ``Hopper-v4``."""
    if env_id in _ENV_ALIASES:
        return _ENV_ALIASES[env_id]
    if env_id.startswith("Discrete") and env_id.endswith("-v4"):
        return env_id[len("Discrete") :]
    return env_id


def paper_value(env_id: str, label: str) -> float | None:
    """Paper Table 2 value for (env, algorithm label), or ``None`` (other envs, ablation or unknown labels)."""
    return PAPER_TABLE2.get(paper_env_name(env_id), {}).get(label)


def paper_best(env_id: str) -> float | None:
    """The best final return of any algorithm of Table 2 on ``env_id`` (the 1 of the normalised score), or ``None``."""
    row = PAPER_TABLE2.get(paper_env_name(env_id))
    return float(max(row.values())) if row else None
