"""Tests of benchmark.baselines: the uniform-random and constant-action policies, evaluated as the agents are."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from benchmark import baselines


def _constant_rollouts(env_id: str, seed: int, action: int, episodes: int) -> list[float]:
    """By hand: the env seeded once at its first reset, as a seeded VecEnv is, then reset unseeded."""
    env = gym.make(env_id)
    env.reset(seed=seed)
    returns = []
    for _ in range(episodes):
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
        env.reset()
    return returns


def test_constant_actions_score_what_a_hand_rolled_episode_scores_and_the_best_is_the_argmax(tmp_path: Path) -> None:
    data = baselines.evaluate_env("CartPole-v1", [3, 4], episodes=2)
    assert data["n_actions"] == 2 and set(data["policies"]) == {"random", "constant-0", "constant-1"}
    for action in (0, 1):
        got = data["policies"][f"constant-{action}"]["episode_returns"]
        assert got == [_constant_rollouts("CartPole-v1", seed, action, 2) for seed in (3, 4)]
    means = {name: np.mean(p["per_seed"]) for name, p in data["policies"].items() if name != "random"}
    assert data["best_constant"] == max(means, key=means.get)
    # the random policy is seeded: the same seeds give the same returns, other seeds other ones
    again = baselines.evaluate_env("CartPole-v1", [3, 4], episodes=2)
    assert again["policies"]["random"] == data["policies"]["random"]
    other = baselines.evaluate_env("CartPole-v1", [5, 6], episodes=2)
    assert other["policies"]["random"]["episode_returns"] != data["policies"]["random"]["episode_returns"]


def test_the_eval_env_is_the_zoos_with_the_configs_wrappers() -> None:
    env = baselines.zoo_eval_env("CartPole-v1", 0)
    try:
        wrapped = env.envs[0]  # type: ignore[attr-defined]
        names = []
        while hasattr(wrapped, "env"):
            names.append(type(wrapped).__name__)
            wrapped = wrapped.env
        assert "Monitor" in names and "PaperTimeLimit" in names
    finally:
        env.close()


def test_random_policy_draws_every_action_and_a_constant_one_only_its_own() -> None:
    space = gym.spaces.Discrete(3)
    random = baselines.BaselinePolicy(space, None, seed=0)
    drawn = np.concatenate([random.predict(np.zeros((4, 2)))[0] for _ in range(50)])
    assert set(drawn.tolist()) == {0, 1, 2}
    constant, _ = baselines.BaselinePolicy(space, 2).predict(np.zeros((4, 2)))
    assert constant.tolist() == [2, 2, 2, 2]


def test_cli_writes_one_file_per_env_and_a_table_that_the_loader_reads(tmp_path: Path) -> None:
    assert (
        baselines.main(["--envs", "CartPole-v1", "--episodes", "2", "--seeds", "0", "1", "--out", str(tmp_path)]) == 0
    )
    data = json.loads((tmp_path / "CartPole-v1.json").read_text())
    assert data["episodes"] == 2 and data["seeds"] == [0, 1] and len(data["policies"]["random"]["per_seed"]) == 2
    assert baselines.load_baselines(tmp_path)["CartPole-v1"] == data
    mean, std = baselines.summary(data, "random")
    per_seed = data["policies"]["random"]["per_seed"]
    assert mean == pytest.approx(np.mean(per_seed)) and std == pytest.approx(np.std(per_seed, ddof=1))
    assert "| CartPole-v1 | 2 | 0-1 |" in (tmp_path / "baselines.md").read_text()
