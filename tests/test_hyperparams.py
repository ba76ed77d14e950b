"""Tests of hyperparams/*.yml: RL-Zoo files for StaQ and the baselines on the paper's suite (App. H)."""

from __future__ import annotations

import inspect
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest
import yaml
from torch import nn

from staq_sb3.envs import (
    MINATAR_ENVS,
    MUJOCO_ENVS,
    PAPER_ENVS,
    PAPER_TIME_LIMIT,
    env_family,
    register_envs,
)

register_envs()

HYPERPARAMS_DIR = Path(__file__).resolve().parents[1] / "hyperparams"
ALGOS = ("staq", "ppo", "trpo", "dqn", "mdqn")
# Keys RL-Zoo consumes itself (rl_zoo3/exp_manager.py) instead of passing them to the algorithm.
ZOO_ONLY_KEYS = frozenset(
    {
        "n_timesteps",
        "policy",
        "env_wrapper",
        "vec_env_wrapper",
        "n_envs",
        "normalize",
        "frame_stack",
        "callback",
        "env_kwargs",
        "monitor_kwargs",
        "eval_env_kwargs",
        "noise_type",
        "noise_std",
    }
)
# Constructor arguments of StaQ / MDQN named by the project brief, used if the class is missing.
STAQ_ARGS = frozenset(
    {
        "learning_rate",
        "buffer_size",
        "batch_size",
        "gamma",
        "train_freq",
        "gradient_steps",
        "learning_starts",
        "memory_size",
        "policy_update_interval",
        "kl_weight",
        "ent_weight_initial",
        "ent_weight_final",
        "ent_decay_steps",
        "reward_scale",
        "epsilon",
        "behavior",
        "target_agg",
        "target_update_interval",
        "weight_correction",
        "target_estimate",
        "policy_kwargs",
    }
)
MDQN_EXTRA_ARGS = frozenset({"temperature", "alpha", "l0"})


def _algo_class(algo: str) -> type | None:
    if algo == "ppo":
        from stable_baselines3 import PPO

        return PPO
    if algo == "dqn":
        from stable_baselines3 import DQN

        return DQN
    if algo == "trpo":
        from sb3_contrib import TRPO

        return TRPO
    try:
        if algo == "staq":
            from staq_sb3.staq import StaQ

            return StaQ
        from staq_sb3.mdqn import MDQN

        return MDQN
    except ImportError:
        return None


def _accepted_args(algo: str) -> frozenset[str]:
    cls = _algo_class(algo)
    if cls is None:
        if algo == "staq":
            return STAQ_ARGS
        return frozenset(inspect.signature(_algo_class("dqn").__init__).parameters) | MDQN_EXTRA_ARGS  # type: ignore[union-attr]
    return frozenset(inspect.signature(cls.__init__).parameters) - {"self", "policy", "env"}


def _load(algo: str, family_defaults: bool = False) -> dict[str, dict[str, Any]]:
    """The entries of ``<algo>.yml`` by env id; with ``family_defaults``, RL-Zoo's family keys too (``atari``)."""
    with open(HYPERPARAMS_DIR / f"{algo}.yml") as file:
        config = yaml.safe_load(file)
    return config if family_defaults else {key: value for key, value in config.items() if key != "atari"}


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _algo_kwargs(entry: dict[str, Any]) -> dict[str, Any]:
    """An entry as RL-Zoo passes it to the algorithm (without schedules conversion)."""
    kwargs = {key: value for key, value in entry.items() if key not in ZOO_ONLY_KEYS}
    if "policy_kwargs" in kwargs:
        kwargs["policy_kwargs"] = eval(kwargs["policy_kwargs"], {"nn": nn})  # as rl_zoo3 does
    return kwargs


@pytest.mark.parametrize("algo", ALGOS)
def test_yml_parses_and_has_an_entry_for_every_paper_env(algo: str) -> None:
    config = _load(algo)
    missing = [env_id for env_id in PAPER_ENVS if env_id not in config]
    assert not missing, f"{algo}.yml lacks {missing}"
    for env_id, entry in config.items():
        assert env_id in gym.registry, f"{algo}.yml: {env_id} is not a registered env id"
        assert entry["n_timesteps"] == 5e6 and entry["policy"] == "MlpPolicy"


@pytest.mark.parametrize("algo", ALGOS)
def test_every_key_is_an_argument_of_the_algorithm(algo: str) -> None:
    accepted = _accepted_args(algo)
    for env_id, entry in _load(algo).items():
        unknown = set(entry) - ZOO_ONLY_KEYS - accepted
        assert not unknown, f"{algo}.yml, {env_id}: keys {sorted(unknown)} are not arguments of {algo}"


@pytest.mark.parametrize("algo", ALGOS)
def test_values_are_typed_and_policy_kwargs_evaluate(algo: str) -> None:
    for env_id, entry in _load(algo).items():
        kwargs = _algo_kwargs(entry)
        for key, value in kwargs.items():
            if isinstance(value, str):  # YAML loads a number written "1e-4" as a str
                assert not _is_number(value), f"{algo}.yml, {env_id}: {key}={value!r} is a str, write !!float"
                if value.startswith("lin_"):
                    assert _is_number(value[len("lin_") :]), f"{algo}.yml, {env_id}: bad schedule {key}={value!r}"
        assert isinstance(kwargs["policy_kwargs"], dict)
        assert len(kwargs["policy_kwargs"]["net_arch"]) == 2


@pytest.mark.parametrize("algo", ALGOS)
def test_every_entry_applies_the_paper_time_limit(algo: str) -> None:
    from rl_zoo3.utils import get_wrapper_class

    config = _load(algo)
    for entry in config.values():
        assert entry["env_wrapper"] == [{"staq_sb3.envs.PaperTimeLimit": {"max_episode_steps": PAPER_TIME_LIMIT}}]
    wrapper = get_wrapper_class(config["CartPole-v1"])
    env = wrapper(gym.make("CartPole-v1"))
    assert env.spec is not None and env.spec.max_episode_steps == 500


def test_staq_values_follow_table_5() -> None:
    config = _load("staq")
    for env_id in PAPER_ENVS:
        entry, family = config[env_id], env_family(env_id)
        assert (entry["learning_rate"], entry["buffer_size"], entry["batch_size"]) == (1e-4, 50_000, 256)
        assert (entry["memory_size"], entry["policy_update_interval"], entry["target_update_interval"]) == (
            300,
            5000,
            200,
        )
        assert (entry["gamma"], entry["epsilon"], entry["ent_weight_initial"], entry["ent_weight_final"]) == (
            0.99,
            0.05,
            2.0,
            0.4,
        )
        expected = {
            "classic": ("mean", 10.0, 20.0, 500_000),
            "mujoco": ("min", 1.0 if env_id == "DiscreteHopper-v4" else 10.0, 10.0, 1_000_000),
            "minatar": ("mean", 200.0, 20.0, 1_000_000),
        }[family]
        assert (entry["target_agg"], entry["reward_scale"], entry["kl_weight"], entry["ent_decay_steps"]) == expected
        behavior = "epsilon_greedy" if env_id == "MountainCar-v0" else "epsilon_softmax"
        assert entry["behavior"] == behavior


def test_baseline_values_follow_tables_6_to_8() -> None:
    ppo, trpo, dqn, mdqn = (_load(algo) for algo in ("ppo", "trpo", "dqn", "mdqn"))
    for env_id in MINATAR_ENVS:
        assert ppo[env_id]["learning_rate"] == "lin_2.5e-4" and ppo[env_id]["clip_range"] == "lin_0.1"
        assert (ppo[env_id]["n_steps"], ppo[env_id]["n_epochs"], ppo[env_id]["batch_size"]) == (1024, 3, 32)
    assert "256, 256" in ppo["DiscreteHumanoid-v4"]["policy_kwargs"]
    assert "256, 256" in trpo["DiscreteHumanoid-v4"]["policy_kwargs"]
    assert "64, 64" in ppo["DiscreteAnt-v4"]["policy_kwargs"] and "64, 64" in trpo["DiscreteAnt-v4"]["policy_kwargs"]
    for env_id in PAPER_ENVS:
        assert trpo[env_id]["target_kl"] == 0.01 and trpo[env_id]["n_steps"] == 2048
        for config in (dqn, mdqn):
            entry = config[env_id]
            assert entry["exploration_fraction"] * entry["n_timesteps"] == pytest.approx(20_000)
            assert entry["exploration_final_eps"] == 0.1
            classic = env_family(env_id) == "classic"
            assert entry["target_update_interval"] == (100 if classic else 8000)
            assert entry["learning_rate"] == (1e-3 if classic else 5e-5)
            assert entry["batch_size"] == (128 if classic else 32)
        assert (mdqn[env_id]["temperature"], mdqn[env_id]["l0"]) == (0.03, -1.0)
        assert mdqn[env_id]["alpha"] == (1.0 if env_family(env_id) == "classic" else 0.9)
        assert not {"temperature", "alpha", "l0"} & set(dqn[env_id])


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("env_id", ["CartPole-v1", MUJOCO_ENVS[0], MINATAR_ENVS[1]])
def test_algorithm_constructs_from_the_entry(algo: str, env_id: str) -> None:
    from rl_zoo3.utils import get_wrapper_class, linear_schedule

    cls = _algo_class(algo)
    if cls is None:
        pytest.skip(f"staq_sb3.{algo} is not importable yet")
    entry = _load(algo)[env_id]
    kwargs = _algo_kwargs(entry)
    for key in ("learning_rate", "clip_range"):
        if isinstance(kwargs.get(key), str):
            kwargs[key] = linear_schedule(float(kwargs[key][len("lin_") :]))
    if "buffer_size" in kwargs:
        kwargs["buffer_size"] = 1000  # the paper's 1M would allocate GBs
    if "memory_size" in kwargs:
        kwargs["memory_size"] = 3
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = get_wrapper_class(entry)(gym.make(env_id))
        model = cls(entry["policy"], env, device="cpu", **kwargs)
    assert model.gamma == 0.99


def test_staq_atari_entry_is_the_zoos_dqn_atari_setting_with_table_5_minatar_values() -> None:
    """No Atari column in the paper: RL-Zoo's DQN `atari` defaults plus StaQ's knobs from Table 5 (MinAtar)."""
    import rl_zoo3

    entry = _load("staq", family_defaults=True)["atari"]
    with open(Path(rl_zoo3.__file__).parent / "hyperparams" / "dqn.yml") as file:
        zoo = yaml.safe_load(file)["atari"]
    shared = ("env_wrapper", "frame_stack", "policy", "n_timesteps", "buffer_size", "learning_rate", "batch_size")
    shared += ("learning_starts", "target_update_interval", "train_freq", "gradient_steps", "optimize_memory_usage")
    assert {key: entry[key] for key in shared} == {key: zoo[key] for key in shared}
    minatar = _load("staq")[MINATAR_ENVS[1]]
    for key in ("memory_size", "policy_update_interval", "kl_weight", "reward_scale", "ent_decay_steps", "epsilon"):
        assert entry[key] == minatar[key], key
    assert set(entry) - ZOO_ONLY_KEYS <= _accepted_args("staq")


def test_staq_cnn_file_is_the_minatar_column_with_cnn_policy() -> None:
    with open(HYPERPARAMS_DIR / "staq_cnn.yml") as file:
        cnn = yaml.safe_load(file)
    mlp = _load("staq")
    assert set(cnn) == set(MINATAR_ENVS)
    for env_id, entry in cnn.items():
        assert entry["policy"] == "CnnPolicy" and _algo_kwargs(entry)["policy_kwargs"] == {"net_arch": []}
        assert {k: v for k, v in entry.items() if k not in ("policy", "policy_kwargs")} == {
            k: v for k, v in mlp[env_id].items() if k not in ("policy", "policy_kwargs")
        }


def test_staq_cnn_entry_constructs_a_minatar_cnn() -> None:
    from rl_zoo3.utils import get_wrapper_class

    from staq_sb3 import MinAtarCNN, StaQ

    with open(HYPERPARAMS_DIR / "staq_cnn.yml") as file:
        entry = yaml.safe_load(file)[MINATAR_ENVS[1]]
    kwargs = {**_algo_kwargs(entry), "buffer_size": 1000, "memory_size": 3}
    model = StaQ(entry["policy"], get_wrapper_class(entry)(gym.make(MINATAR_ENVS[1])), device="cpu", **kwargs)
    assert isinstance(model.q_net.features_extractor, MinAtarCNN)


def test_dqn_cnn_file_is_dqn_minatar_column_with_the_minatar_cnn() -> None:
    import rl_zoo3.exp_manager
    from stable_baselines3 import DQN

    from staq_sb3 import MinAtarCNN

    with open(HYPERPARAMS_DIR / "dqn_cnn.yml") as file:
        cnn = yaml.safe_load(file)
    mlp = _load("dqn")
    assert set(cnn) == set(MINATAR_ENVS)
    for env_id, entry in cnn.items():
        assert entry["policy"] == "CnnPolicy"
        assert {k: v for k, v in entry.items() if k not in ("policy", "policy_kwargs")} == {
            k: v for k, v in mlp[env_id].items() if k not in ("policy", "policy_kwargs")
        }
    entry = cnn[MINATAR_ENVS[1]]
    # RL-Zoo evaluates policy_kwargs in rl_zoo3.exp_manager's namespace (where staq_sb3's hook adds MinAtarCNN)
    policy_kwargs = eval(entry["policy_kwargs"], vars(rl_zoo3.exp_manager))
    assert policy_kwargs == {"features_extractor_class": MinAtarCNN, "net_arch": []}
    kwargs = {**_algo_kwargs({k: v for k, v in entry.items() if k != "policy_kwargs"}), "buffer_size": 1000}
    model = DQN(entry["policy"], gym.make(MINATAR_ENVS[1]), policy_kwargs=policy_kwargs, device="cpu", **kwargs)
    assert isinstance(model.q_net.features_extractor, MinAtarCNN)
