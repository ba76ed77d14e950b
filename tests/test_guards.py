"""Data entering StaQ and MDQN is checked where it enters (staq_sb3/guards.py): environment steps,
predict's input and loaded replay buffers."""

import re

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.save_util import save_to_pkl
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from staq_sb3 import StaQ
from staq_sb3.buffers import LogitsReplayBuffer
from staq_sb3.mdqn import MDQN

STAQ_FAST = dict(
    learning_starts=20,
    batch_size=16,
    buffer_size=1000,
    policy_update_interval=40,
    target_update_interval=20,
    memory_size=4,
    ent_decay_steps=1000,
    policy_kwargs=dict(net_arch=[16, 16]),
)
MDQN_FAST = dict(
    learning_starts=20,
    batch_size=16,
    buffer_size=1000,
    train_freq=1,
    target_update_interval=20,
    policy_kwargs=dict(net_arch=[16]),
)


def make(algo, env, **kwargs):
    return (
        StaQ("MlpPolicy", env, **STAQ_FAST, **kwargs)
        if algo == "StaQ"
        else MDQN("MlpPolicy", env, **MDQN_FAST, **kwargs)
    )


class CorruptAt(gym.Wrapper):
    """CartPole that, at its ``step``-th step (0: the first reset), gives a NaN or inf ``what``."""

    def __init__(self, what: str, step: int) -> None:
        super().__init__(gym.make("CartPole-v1"))
        self.what, self.at, self.steps = what, step, 0

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        if self.what == "reset" and self.steps == self.at:
            obs[2] = np.nan
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        if self.steps == self.at:
            if self.what == "reward":
                reward = np.nan
            elif self.what == "inf reward":
                reward = np.inf
            elif self.what == "observation":
                obs[1] = np.inf
            elif self.what == "final observation":
                obs[3], terminated = -np.inf, True  # the last observation of an episode: in infos
        return obs, reward, terminated, truncated, info


def corrupt_vec_env(what: str, step: int) -> DummyVecEnv:
    """Two envs; env index 1 goes bad at its ``step``-th step."""
    return DummyVecEnv([lambda: Monitor(gym.make("CartPole-v1")), lambda: Monitor(CorruptAt(what, step))])


def assert_finite_model(model) -> None:
    for name, tensor in model.policy.state_dict().items():
        if tensor.is_floating_point():
            assert th.isfinite(tensor).all(), name
    buffer = model.replay_buffer
    rows = buffer.size()
    for array in (buffer.observations, buffer.next_observations, buffer.rewards):
        assert np.isfinite(array[:rows]).all()
    if isinstance(buffer, LogitsReplayBuffer):
        assert th.isfinite(buffer.next_logits[:rows]).all()


@pytest.mark.parametrize("algo", ["StaQ", "MDQN"])
@pytest.mark.parametrize("what", ["reward", "observation", "final observation"])
def test_non_finite_environment_data_raises_at_its_step_before_entering_the_buffer(tmp_path, algo, what):
    bad_step = 60  # after learning started and (StaQ) policy updates were made
    model = make(algo, corrupt_vec_env(what, bad_step), seed=0)
    with pytest.raises(
        ValueError, match=rf"expected a finite {what} from the environment; env index 1, step {2 * bad_step}"
    ):
        model.learn(500)
    assert model.num_timesteps == 2 * bad_step
    assert model.replay_buffer.pos == bad_step - 1  # every step before the bad one, not the bad one
    if algo == "StaQ":
        assert len(model.actor) >= 2
    assert_finite_model(model)
    model.save(tmp_path / "model")  # nothing learned is lost
    loaded = (StaQ if algo == "StaQ" else MDQN).load(tmp_path / "model")
    obs = np.random.default_rng(0).normal(size=(5, 4)).astype(np.float32)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


@pytest.mark.parametrize("algo", ["StaQ", "MDQN"])
def test_non_finite_first_observation_raises_when_learning_starts(algo):
    model = make(algo, corrupt_vec_env("reset", 0))
    with pytest.raises(
        ValueError,
        match=r"observation\[1, 2\]=nan is invalid: .* env index 1, step 0 \(num_timesteps, the first observation\)",
    ):
        model.learn(100)
    assert model.replay_buffer.pos == 0


def test_non_finite_reward_is_caught_behind_vec_normalize():
    """With VecNormalize the replay buffer stores the original rewards and observations: those are checked."""
    model = make("StaQ", VecNormalize(corrupt_vec_env("inf reward", 30)))
    with pytest.raises(ValueError, match=r"reward\[1\]=inf is invalid: .* env index 1, step 60"):
        model.learn(200)
    assert_finite_model(model)


@pytest.mark.parametrize("algo", ["StaQ", "MDQN"])
@pytest.mark.parametrize("deterministic", [True, False])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_predict_refuses_a_non_finite_observation(algo, deterministic, bad):
    model = make(algo, "CartPole-v1")
    if algo == "StaQ":
        for _ in range(3):  # a stack to act with (its native kernel at batch <= 16)
            model.actor.push(model.q_net, 1.0)
    else:
        model.exploration_rate = 1.0  # random actions that never look at the observation
    obs = np.zeros(4, np.float32)
    obs[2] = bad
    with pytest.raises(ValueError, match=r"observation\[2\]=-?(nan|inf) is invalid: expected a finite observation"):
        model.predict(obs, deterministic=deterministic)
    batch = np.zeros((3, 4), np.float32)
    batch[1, 0] = bad
    with pytest.raises(ValueError, match=r"observation\[1, 0\]=-?(nan|inf) is invalid"):
        model.predict(batch, deterministic=deterministic)
    model.predict(np.zeros((3, 4), np.float32), deterministic=deterministic)  # finite: fine


# -- load_replay_buffer ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def staq_with_buffer():
    model = StaQ("MlpPolicy", "CartPole-v1", seed=0, **STAQ_FAST).learn(100)
    return model


def foreign_buffers(tmp_path):
    box = gym.spaces.Box(-1, 1, (4,), np.float32)
    buffers = {
        "DQN": DQN("MlpPolicy", "CartPole-v1", buffer_size=50).replay_buffer,
        "n_actions": LogitsReplayBuffer(50, box, gym.spaces.Discrete(3)),
        "observation shape": LogitsReplayBuffer(50, gym.spaces.Box(-1, 1, (5,), np.float32), gym.spaces.Discrete(2)),
        "observation dtype": LogitsReplayBuffer(50, gym.spaces.Box(-1, 1, (4,), np.float64), gym.spaces.Discrete(2)),
        "n_envs": LogitsReplayBuffer(50, box, gym.spaces.Discrete(2), n_envs=2),
    }
    paths = {}
    for name, buffer in buffers.items():
        paths[name] = tmp_path / f"{name.replace(' ', '_')}.pkl"
        save_to_pkl(paths[name], buffer)
    return paths


def test_load_replay_buffer_refuses_a_foreign_buffer_and_keeps_its_own(tmp_path, staq_with_buffer):
    model = staq_with_buffer
    own = model.replay_buffer
    pos, observations = own.pos, own.observations.copy()
    expected = {
        "DQN": "it holds a stable_baselines3.common.buffers.ReplayBuffer, not a LogitsReplayBuffer",
        "n_actions": "n_actions 3 (the model's: 2)",
        "observation shape": "observation shape (5,) (the model's: (4,))",
        "observation dtype": "observation dtype float64 (the model's: float32)",
        "n_envs": "n_envs 2 (the model's: 1)",
    }
    for name, path in foreign_buffers(tmp_path).items():
        with pytest.raises(
            ValueError,
            match=rf"^path='.*' is invalid: the replay buffer there does not fit .*{re.escape(expected[name])}",
        ):
            model.load_replay_buffer(path)
        assert model.replay_buffer is own and own.pos == pos
        np.testing.assert_array_equal(own.observations, observations)
    model.learn(50, reset_num_timesteps=False)  # still trains on its own buffer


def test_load_replay_buffer_takes_a_buffer_that_fits(tmp_path, staq_with_buffer):
    other = StaQ("MlpPolicy", "CartPole-v1", seed=1, **STAQ_FAST).learn(60)
    other.save_replay_buffer(tmp_path / "buffer")
    staq_with_buffer.load_replay_buffer(tmp_path / "buffer")
    buffer = staq_with_buffer.replay_buffer
    assert buffer.pos == other.replay_buffer.pos
    np.testing.assert_array_equal(buffer.observations, other.replay_buffer.observations)
    # its logits were those of the other model's stack: rebuilt for this one's
    assert not th.equal(buffer.next_logits, other.replay_buffer.next_logits)
    with th.no_grad():
        direct = staq_with_buffer.policy.logits(th.as_tensor(buffer.next_observations[: buffer.pos, 0]))
    th.testing.assert_close(buffer.next_logits[: buffer.pos, 0], direct)


def test_mdqn_load_replay_buffer_refuses_another_envs_buffer(tmp_path):
    model = MDQN("MlpPolicy", "CartPole-v1", **MDQN_FAST).learn(50)
    own = model.replay_buffer
    MDQN("MlpPolicy", make_vec_env("Acrobot-v1", n_envs=1), **MDQN_FAST).save_replay_buffer(tmp_path / "acrobot")
    with pytest.raises(ValueError, match=r"n_actions 3 \(the model's: 2\); .*observation shape \(6,\)"):
        model.load_replay_buffer(tmp_path / "acrobot")
    assert model.replay_buffer is own


class HugeRewardAt(gym.Wrapper):
    """CartPole whose ``at``-th step gives a finite reward that overflows float32 once multiplied by 10."""

    def __init__(self, at: int, reward: float = 1e38) -> None:
        super().__init__(gym.make("CartPole-v1"))
        self.at, self.steps, self.reward = at, 0, reward

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        return obs, (self.reward if self.steps == self.at else reward), terminated, truncated, info


def test_a_finite_reward_that_overflows_once_scaled_stops_learn_naming_reward_scale_and_step():
    """1e38 is finite in float32 (the VecEnv's reward dtype); 10 times it is not: what the critic would see."""
    model = make("StaQ", DummyVecEnv([lambda: Monitor(HugeRewardAt(50))]), reward_scale=10.0, seed=0)
    with pytest.raises(
        ValueError,
        match=r"reward\[0\]=9\.99+\d*e\+37 is invalid: reward_scale=10 times it is inf in float32.* env index 0, step 50",
    ):
        model.learn(300)
    assert model.replay_buffer.pos == 49
    assert_finite_model(model)
    # a reward the scale keeps finite is taken
    make("StaQ", DummyVecEnv([lambda: Monitor(HugeRewardAt(50, 1e36))]), reward_scale=10.0, seed=0).learn(80)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({"target_agg": "max"}, r"target_agg='max' is invalid: expected one of \('mean', 'min'\)"),
        ({"epsilon": 3.0}, r"epsilon=3.0 is invalid: expected a finite number in \[0, 1\]"),
        ({"kl_weight": -5}, r"kl_weight=-5 is invalid"),
        ({"stack_dtype": "float64"}, r"stack_dtype='float64' is invalid"),
        ({"memory_size": 5}, r"memory_size=5 is invalid: the file's model has memory_size=4 .* load it as saved"),
    ],
)
def test_load_overrides_go_through_the_constructors_rules(tmp_path, override, message):
    model = make("StaQ", "CartPole-v1", seed=0).learn(100)
    model.save(tmp_path / "staq")
    with pytest.raises(ValueError, match=message):
        StaQ.load(tmp_path / "staq", **override)
    loaded = StaQ.load(tmp_path / "staq", epsilon=0.2, target_agg="min")  # valid overrides are taken
    assert loaded.epsilon == 0.2 and loaded.target_agg == "min"


def test_mdqn_load_overrides_go_through_its_rules(tmp_path):
    make("MDQN", "CartPole-v1", seed=0).save(tmp_path / "mdqn")
    with pytest.raises(ValueError, match=r"temperature=-1.0 is invalid"):
        MDQN.load(tmp_path / "mdqn", temperature=-1.0)
    make("StaQ", "CartPole-v1").save(tmp_path / "staq")
    with pytest.raises(ValueError, match="not a MDQN model"):
        MDQN.load(tmp_path / "staq.zip")


class FinalObservationOverflow(gym.Wrapper):
    """CartPole whose terminal observation holds 1e39: finite in float64, inf in the buffer's float32."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated or truncated:
            obs = obs.astype(np.float64)
            obs[0] = 1e39
        return obs, reward, terminated, truncated, info


def test_a_final_observation_that_is_inf_in_float32_is_refused():
    env = DummyVecEnv([lambda: Monitor(FinalObservationOverflow(gym.make("CartPole-v1")))])
    with pytest.raises(ValueError, match=r'infos\[0\]\["terminal_observation"\]\[0\]=inf is invalid'):
        make("StaQ", env, seed=0).learn(500)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("twin_targets.count", 0, "twin targets hold two networks"),
        ("actor.count", 1, "slots beyond it hold non-zero weights"),
    ],
)
def test_set_parameters_refuses_a_consistent_looking_but_corrupt_stack(key, value, message):
    model = make("StaQ", "CartPole-v1", seed=0).learn(200)
    state = {k: v.clone() for k, v in model.policy.state_dict().items()}
    corrupt = dict(state)
    corrupt[key] = th.tensor(value)
    if key == "actor.count":
        corrupt["actor.pos"] = th.tensor(value)
    with pytest.raises(ValueError, match=message):
        model.set_parameters({"policy": corrupt}, exact_match=False)
    assert all(th.equal(model.policy.state_dict()[k], v) for k, v in state.items())


def test_set_parameters_refuses_an_optimizer_state_of_other_shapes():
    model = make("StaQ", "CartPole-v1", seed=0).learn(200)
    optimizer = model.policy.optimizer.state_dict()
    bad = {"state": {k: dict(v) for k, v in optimizer["state"].items()}, "param_groups": optimizer["param_groups"]}
    bad["state"][0]["exp_avg"] = th.zeros(3, 3)
    with pytest.raises(ValueError, match=r"exp_avg of parameter 0 has shape \(3, 3\)"):
        model.set_parameters({"policy": model.policy.state_dict(), "policy.optimizer": bad})
