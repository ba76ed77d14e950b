import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from test_policies import n_updates_bound

from staq_sb3 import StaQ
from staq_sb3.buffers import DictLogitsReplayBuffer, LogitsReplayBuffer
from staq_sb3.epmd import apply_to_logits, policy_update

FAST = dict(
    learning_starts=50,
    batch_size=32,
    buffer_size=600,
    policy_update_interval=100,
    target_update_interval=20,
    ent_decay_steps=1000,
    policy_kwargs=dict(net_arch=[32, 32]),
)


def stored_next_states(model: StaQ) -> th.Tensor:
    buffer = model.replay_buffer
    return th.as_tensor(buffer.stored_next_observations().reshape(-1, *buffer.obs_shape))


def direct_logits(model: StaQ) -> np.ndarray:
    buffer = model.replay_buffer
    with th.no_grad():
        xi = model.policy.logits(stored_next_states(model)).numpy()
    return xi.reshape(buffer.size(), buffer.n_envs, buffer.n_actions)


def assert_cache_exact(model: StaQ, rows: np.ndarray | None = None) -> None:
    """The cache equals a direct forward pass of the stack, within the rounding of its updates (tests/rounding.py)."""
    buffer = model.replay_buffer
    cached = buffer.next_logits[: buffer.size()].reshape(-1, buffer.n_actions)
    direct = th.as_tensor(direct_logits(model)).reshape(-1, buffer.n_actions)
    bound = n_updates_bound(model, stored_next_states(model))
    if rows is not None:  # rows of env 0
        cached, direct, bound = cached[rows * buffer.n_envs], direct[rows * buffer.n_envs], bound[rows * buffer.n_envs]
    assert float(direct.abs().max()) > 0.1  # not trivially zero
    error = (cached - direct).abs()
    assert bool((error <= bound.float() + (direct.abs() * 2.0**-22)).all()), float((error - bound).max())


@pytest.mark.parametrize("n_envs", [1, 4])
def test_cache_equals_direct_forward_pass_after_many_evicting_updates(n_envs):
    env = make_vec_env("CartPole-v1", n_envs=n_envs, seed=0)
    model = StaQ("MlpPolicy", env, memory_size=3, seed=0, **FAST)
    model.learn(1500)
    assert model._n_policy_updates >= 10 and len(model.actor) == 3  # many evictions happened
    assert model.replay_buffer.full  # rows written before and after the ring wrapped
    assert np.abs(direct_logits(model)).max() > 1.0  # not trivially zero
    assert_cache_exact(model)


def test_truncated_episode_stores_final_observation_logits():
    env = gym.wrappers.TimeLimit(gym.make("CartPole-v1"), max_episode_steps=20)
    model = StaQ("MlpPolicy", env, memory_size=2, seed=1, **FAST)
    model.learn(400)
    buffer = model.replay_buffer
    truncated = np.flatnonzero(buffer.timeouts[: buffer.size(), 0])
    assert len(truncated) > 0
    assert_cache_exact(model, truncated)


def test_samples_carry_the_logits_of_their_own_rows():
    obs_space = spaces.Box(-10, 10, (2,), np.float32)
    buffer = LogitsReplayBuffer(50, obs_space, spaces.Discrete(3), device="cpu", n_envs=2)
    for t in range(30):
        obs = np.full((2, 2), t, np.float32)
        next_obs = obs + np.array([[0.5, 0.5], [0.25, 0.25]], np.float32)
        buffer.add(obs, next_obs, np.zeros((2, 1)), np.zeros(2), np.zeros(2), [{}, {}])
        buffer.write_row(buffer.newest_row, th.tensor(np.repeat(next_obs[:, :1], 3, axis=1) * np.array([1, 2, 3])))
    batch = buffer.sample(64)
    expected = batch.next_observations[:, :1] * th.tensor([1.0, 2.0, 3.0])
    assert th.allclose(batch.next_logits, expected)


def test_dict_buffer_samples_and_refreshes_the_logits_of_their_own_rows():
    obs_space = spaces.Dict(
        {"x": spaces.Box(-100, 100, (2,), np.float32), "y": spaces.Box(-100, 100, (1,), np.float32)}
    )
    buffer = DictLogitsReplayBuffer(100, obs_space, spaces.Discrete(3), device="cpu", n_envs=2)  # 50 rows
    for t in range(30):
        obs = {"x": np.full((2, 2), t, np.float32), "y": np.full((2, 1), -t, np.float32)}
        next_obs = {"x": obs["x"] + np.array([[0.5], [0.25]], np.float32), "y": obs["y"] - 1}
        buffer.add(obs, next_obs, np.zeros((2, 1)), np.zeros(2), np.zeros(2), [{}, {}])
        buffer.write_row(buffer.newest_row, th.tensor(np.repeat(next_obs["x"][:, :1], 3, axis=1) * np.array([1, 2, 3])))
    batch = buffer.sample(64)
    assert th.allclose(batch.next_logits, batch.next_observations["x"][:, :1] * th.tensor([1.0, 2.0, 3.0]))

    def q(obs: dict[str, th.Tensor]) -> th.Tensor:  # a "network" reading both keys
        return (obs["x"][:, :1] + obs["y"]).repeat(1, 3) * th.tensor([0.0, 1.0, 2.0])

    update = policy_update(th.ones(0), tau=0.5, eta=1.0, memory_size=3)
    before = buffer.next_logits.clone()
    refreshed = buffer.refreshed_logits(update, q, None, chunk_size=7)  # chunks across rows and envs
    assert th.equal(buffer.next_logits, before)  # a new tensor: the cache itself is the caller's to replace
    stored = {k: th.as_tensor(v).reshape(-1, v.shape[-1]) for k, v in buffer.stored_next_observations().items()}
    expected = apply_to_logits(before[:30].reshape(-1, 3), update, q(stored), None).reshape(30, 2, 3)
    assert th.equal(refreshed[:30], expected) and not th.allclose(expected, before[:30])


def test_buffer_rejects_continuous_actions():
    with pytest.raises(ValueError, match="Discrete"):
        LogitsReplayBuffer(10, spaces.Box(-1, 1, (2,)), spaces.Box(-1, 1, (2,)))


def test_a_row_being_written_is_waited_for_and_a_failed_one_is_stale_until_rewritten():
    import threading

    buffer = LogitsReplayBuffer(10, spaces.Box(-1, 1, (2,), np.float32), spaces.Discrete(3), device="cpu")
    for _ in range(3):
        buffer.add(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 1)), np.zeros(1), np.zeros(1), [{}])
    row = buffer.newest_row
    buffer.begin_row(row)
    writer = threading.Timer(0.2, buffer.finish_row, (row, th.ones(1, 3)))
    writer.start()
    assert th.equal(buffer.samples_at(np.array([row]), np.array([0])).next_logits, th.ones(1, 3))  # waited
    assert not buffer.samples_at(np.array([0]), np.array([0])).next_logits.any()
    buffer.begin_row(row)
    buffer.fail_row(row, MemoryError("boom"))
    assert not buffer.samples_at(np.array([0]), np.array([0])).next_logits.any()  # other rows are readable
    assert buffer.stale_rows == {row}
    with pytest.raises(RuntimeError, match=rf"replay rows \[{row}\] have no logits yet"):
        buffer.samples_at(np.array([row]), np.array([0]))  # never read as if it were computed
    buffer.write_row(row, th.full((1, 3), 2.0))
    assert not buffer.stale_rows
    assert th.equal(buffer.samples_at(np.array([row]), np.array([0])).next_logits, th.full((1, 3), 2.0))
