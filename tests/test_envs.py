"""Tests of staq_sb3/envs.py: registrations, discretisation, the paper's time limit."""

from __future__ import annotations

import importlib.util
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from staq_sb3.envs import (
    CLASSIC_ENVS,
    MINATAR_ENVS,
    MUJOCO_ENVS,
    MUJOCO_V5_ENVS,
    PAPER_ENVS,
    PAPER_TIME_LIMIT,
    DiscretizedActionWrapper,
    PaperTimeLimit,
    discrete_action_table,
    env_family,
    register_envs,
)

register_envs()

HAS_BOX2D = importlib.util.find_spec("Box2D") is not None
EXPECTED_N_ACTIONS = {"Hopper": 7, "Walker2d": 13, "HalfCheetah": 13, "Ant": 17, "Humanoid": 35}


def _make_quiet(env_id: str, **kwargs: Any) -> gym.Env:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*out of date.*")
        return gym.make(env_id, **kwargs)


class _BoxEnv(gym.Env):
    """Never-ending env with a given action space; records the last action it received."""

    def __init__(self, action_space: spaces.Space) -> None:
        self.action_space = action_space
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.last_action: Any = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return np.zeros(2, dtype=np.float32), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.last_action = action
        return np.zeros(2, dtype=np.float32), 0.0, False, False, {}


def _episode_length(env: gym.Env, max_steps: int = 100_000) -> tuple[int, bool, bool]:
    env.reset(seed=0)
    for t in range(1, max_steps + 1):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            return t, terminated, truncated
    raise AssertionError(f"episode longer than {max_steps} steps")


# --- suite and classification ------------------------------------------------------------------


def test_paper_envs_is_the_ordered_suite_of_14() -> None:
    assert len(PAPER_ENVS) == 14 and len(set(PAPER_ENVS)) == 14
    assert PAPER_ENVS[:4] == ("CartPole-v1", "Acrobot-v1", "LunarLander-v3", "MountainCar-v0")
    assert [env_family(env_id) for env_id in PAPER_ENVS] == ["classic"] * 4 + ["mujoco"] * 5 + ["minatar"] * 5
    assert PAPER_ENVS == CLASSIC_ENVS + MUJOCO_ENVS + MINATAR_ENVS


def test_env_family_accepts_base_and_v5_ids_and_rejects_unknown_ids() -> None:
    assert env_family("Hopper-v4") == "mujoco"
    assert env_family("DiscreteAnt-v5") == "mujoco"
    assert env_family("LunarLander-v2") == "classic"
    with pytest.raises(ValueError, match="Pendulum-v1"):
        env_family("Pendulum-v1")


def test_register_envs_is_idempotent_and_silent() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        register_envs()
        register_envs()
    for env_id in MUJOCO_ENVS + MUJOCO_V5_ENVS + MINATAR_ENVS:
        assert env_id in gym.registry


def test_register_envs_restores_the_limit_after_minatars_own_registration() -> None:
    import minatar.gym

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minatar.gym.register_envs()  # minatar's ids: same env, no time limit
        assert gym.spec("MinAtar/Breakout-v1").max_episode_steps is None
        register_envs()
    for env_id in MINATAR_ENVS:
        assert gym.spec(env_id).max_episode_steps == PAPER_TIME_LIMIT


def test_discrete_mujoco_env_passes_sb3_check_env() -> None:
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(_make_quiet("DiscreteHopper-v4"))


# --- every registered id creates, resets and steps ---------------------------------------------


@pytest.mark.parametrize("env_id", PAPER_ENVS + MUJOCO_V5_ENVS)
def test_each_env_creates_resets_steps(env_id: str) -> None:
    if env_id.startswith("LunarLander") and not HAS_BOX2D:
        pytest.skip('LunarLander needs box2d: pip install "gymnasium[box2d]"')
    env = _make_quiet(env_id)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert isinstance(env.action_space, spaces.Discrete)
    for _ in range(5):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)
        assert np.isfinite(float(reward))
        if terminated or truncated:
            env.reset()
    family = env_family(env_id)
    if family == "mujoco":
        name = env_id.removeprefix("Discrete").split("-")[0]
        assert env.action_space.n == EXPECTED_N_ACTIONS[name]
        assert env.spec is not None and env.spec.max_episode_steps == 1000
    if family == "minatar":
        assert obs.shape[:2] == (10, 10) and obs.dtype == np.bool_
        assert env.spec is not None and env.spec.max_episode_steps == PAPER_TIME_LIMIT
    env.close()


def test_minatar_bool_observation_is_accepted_by_sb3_mlp_policy() -> None:
    from stable_baselines3.common.preprocessing import preprocess_obs
    from stable_baselines3.common.torch_layers import FlattenExtractor

    env = _make_quiet("MinAtar/Breakout-v1")
    obs, _ = env.reset(seed=0)
    import torch as th

    features = FlattenExtractor(env.observation_space)(preprocess_obs(th.as_tensor(obs[None]), env.observation_space))
    assert features.dtype == th.float32 and features.shape == (1, int(np.prod(obs.shape)))


# --- discretisation -----------------------------------------------------------------------------


def test_discrete_action_table_rows() -> None:
    table = discrete_action_table(2)
    np.testing.assert_array_equal(table, [[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]])
    with pytest.raises(ValueError, match="action_dim"):
        discrete_action_table(0)


def test_discretisation_maps_each_index_to_the_rescaled_vector() -> None:
    low, high = np.array([-2.0, 0.0, 1.0], np.float32), np.array([2.0, 4.0, 3.0], np.float32)
    box = spaces.Box(low=low, high=high, dtype=np.float32)
    base = _BoxEnv(box)
    env = DiscretizedActionWrapper(base)
    assert env.action_space == spaces.Discrete(7)
    assert env.unit_actions.shape == (7, 3)
    expected = {  # hand-computed: mid = (0, 2, 2)
        0: [0.0, 2.0, 2.0],
        1: [2.0, 2.0, 2.0],
        2: [-2.0, 2.0, 2.0],
        3: [0.0, 4.0, 2.0],
        4: [0.0, 0.0, 2.0],
        5: [0.0, 2.0, 3.0],
        6: [0.0, 2.0, 1.0],
    }
    env.reset(seed=0)
    for index, vector in expected.items():
        env.step(np.int64(index))
        np.testing.assert_allclose(base.last_action, vector)
        assert base.last_action.dtype == np.float32 and box.contains(base.last_action)
    env.step(np.array([3]))  # a size-1 array, as some vec envs pass it
    np.testing.assert_allclose(base.last_action, expected[3])
    with pytest.raises(ValueError, match="action"):
        env.step(7)


def test_discretisation_of_humanoid_uses_its_04_bounds() -> None:
    env = _make_quiet("DiscreteHumanoid-v4")
    table = env.get_wrapper_attr("env_actions")
    assert table.shape == (35, 17)
    np.testing.assert_allclose(table[0], 0.0)
    np.testing.assert_allclose(table[1, 0], 0.4)
    np.testing.assert_allclose(table[2, 0], -0.4)


def test_discretisation_rejects_non_box_and_unbounded_spaces() -> None:
    with pytest.raises(TypeError, match="Box"):
        DiscretizedActionWrapper(_BoxEnv(spaces.Discrete(3)))
    with pytest.raises(ValueError, match="bounded"):
        DiscretizedActionWrapper(_BoxEnv(spaces.Box(-np.inf, 1.0, shape=(2,))))
    with pytest.raises(ValueError, match="1-D"):
        DiscretizedActionWrapper(_BoxEnv(spaces.Box(-1.0, 1.0, shape=(2, 2))))


# --- the paper's 5000-step limit ----------------------------------------------------------------


def test_paper_time_limit_truncates_an_endless_env_at_5000() -> None:
    env = PaperTimeLimit(_BoxEnv(spaces.Discrete(2)))
    assert _episode_length(env) == (PAPER_TIME_LIMIT, False, True)


def test_paper_time_limit_truncates_raw_minatar_at_the_cap() -> None:
    raw = _make_quiet("MinAtar/Seaquest-v1", max_episode_steps=-1)  # minatar's env, no limit
    assert raw.spec is not None and raw.spec.max_episode_steps is None
    env = PaperTimeLimit(raw, max_episode_steps=40)
    assert env.spec is not None and env.spec.max_episode_steps == 40
    env.action_space.seed(0)
    for _ in range(5):
        length, terminated, truncated = _episode_length(env)
        assert length <= 40 and (terminated or length == 40)
        assert truncated == (length == 40 and not terminated)


def test_registered_minatar_envs_carry_the_5000_limit_inside() -> None:
    for env_id in MINATAR_ENVS:
        env = _make_quiet(env_id)
        assert isinstance(env, gym.wrappers.TimeLimit) and env._max_episode_steps == PAPER_TIME_LIMIT


def test_paper_time_limit_never_lengthens_cartpole() -> None:
    env = PaperTimeLimit(gym.make("CartPole-v1"))
    assert env.spec is not None and env.spec.max_episode_steps == 500
    env.reset(seed=0)
    for t in range(1, 1001):  # noqa: B007 (t is checked after the loop)
        env.unwrapped.state = np.zeros(4)  # keep the pole upright: only the time limit can end it
        _, _, terminated, truncated, _ = env.step(0)
        if terminated or truncated:
            break
    assert (t, terminated, truncated) == (500, False, True)


def test_paper_time_limit_keeps_a_tighter_inner_limit_and_validates_its_argument() -> None:
    inner = gym.wrappers.TimeLimit(_BoxEnv(spaces.Discrete(2)), max_episode_steps=30)
    assert _episode_length(PaperTimeLimit(inner, max_episode_steps=50)) == (30, False, True)
    assert _episode_length(PaperTimeLimit(inner, max_episode_steps=20)) == (20, False, True)
    with pytest.raises(ValueError, match="max_episode_steps"):
        PaperTimeLimit(inner, max_episode_steps=0)
    with pytest.raises(TypeError, match="max_episode_steps"):
        PaperTimeLimit(inner, max_episode_steps=5e3)  # type: ignore[arg-type]


@pytest.mark.parametrize("env_id", ["BreakoutNoFrameskip-v4", "ALE/Pong-v5"])
def test_atari_id_without_ale_py_names_the_extra_to_install(env_id, monkeypatch):
    import sys

    from staq_sb3 import StaQ, zoo

    monkeypatch.setitem(sys.modules, "ale_py", None)  # as if ale-py were not installed
    if env_id in gym.registry:
        monkeypatch.delitem(gym.registry, env_id)
    with pytest.raises(ModuleNotFoundError, match=r'ale-py.*pip install -e "\.\[atari\]"'):
        StaQ("CnnPolicy", env_id)
    with pytest.warns(RuntimeWarning, match=r"\[atari\]"):  # the zoo's train script, before its own error
        zoo._warn_if_atari_is_missing(["train.py", "--algo", "staq", "--env", env_id])
