import math
import time

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.monitor import Monitor

from staq_sb3.mdqn import (
    MDQN,
    munchausen_bonus,
    munchausen_target,
    policy_entropy,
    scaled_log_policy,
)

# Small, fast settings for smoke tests
FAST_KWARGS = {
    "learning_starts": 50,
    "batch_size": 16,
    "buffer_size": 1_000,
    "train_freq": 1,
    "target_update_interval": 50,
    "policy_kwargs": {"net_arch": [16]},
}


def _hand_munchausen_target(q_next, q_curr, actions, rewards, dones, gamma, tau, alpha, l0):
    """Reference target with plain Python loops and the textbook softmax (no log-sum-exp trick)."""
    targets = []
    for i in range(len(rewards)):
        # pi̅(.|s_t) = softmax(q̄(s_t, .) / tau), then the clipped, scaled log-prob of the taken action
        z_curr = sum(math.exp(q / tau) for q in q_curr[i])
        log_pi_taken = q_curr[i][actions[i]] / tau - math.log(z_curr)
        bonus = alpha * min(max(tau * log_pi_taken, l0), 0.0)
        # Soft value of s_{t+1}: sum_a pi(a) * (q(a) - tau * log pi(a))
        z_next = sum(math.exp(q / tau) for q in q_next[i])
        soft_value = 0.0
        for q in q_next[i]:
            pi = math.exp(q / tau) / z_next
            soft_value += pi * (q - tau * math.log(pi))
        targets.append(rewards[i] + bonus + gamma * (1.0 - dones[i]) * soft_value)
    return targets


def _tiny_batch():
    q_next = [[1.0, 0.5, -0.2], [0.3, 0.31, 0.0], [2.0, -1.0, 0.5]]
    q_curr = [[0.2, 0.1, 0.0], [1.0, 0.0, 0.95], [-0.5, 0.5, 0.4]]
    actions = [1, 0, 0]
    rewards = [1.0, -0.5, 0.25]
    dones = [0.0, 1.0, 0.0]  # second transition is terminal
    return q_next, q_curr, actions, rewards, dones


def _as_tensors(q_next, q_curr, actions, rewards, dones):
    f64 = {"dtype": th.float64}
    return (
        th.tensor(q_next, **f64),
        th.tensor(q_curr, **f64),
        th.tensor(actions, dtype=th.long).reshape(-1, 1),
        th.tensor(rewards, **f64).reshape(-1, 1),
        th.tensor(dones, **f64).reshape(-1, 1),
    )


@pytest.mark.parametrize("tau,alpha,l0", [(0.5, 0.9, -1.0), (0.03, 1.0, -1.0), (1.0, 0.5, -0.1)])
def test_munchausen_target_matches_hand_computation(tau, alpha, l0):
    batch = _tiny_batch()
    # tau = 0.03 overflows the textbook softmax in float64 only for |q| / tau > ~700: fine here
    expected = _hand_munchausen_target(*batch, gamma=0.9, tau=tau, alpha=alpha, l0=l0)
    target = munchausen_target(*_as_tensors(*batch), gamma=0.9, tau=tau, alpha=alpha, l0=l0)
    assert target.shape == (3, 1)
    np.testing.assert_allclose(target.squeeze(1).numpy(), expected, rtol=1e-10, atol=1e-10)


def test_munchausen_target_terminal_ignores_next_state():
    q_next, q_curr, actions, rewards, dones = _as_tensors(*_tiny_batch())
    target = munchausen_target(q_next, q_curr, actions, rewards, dones, 0.99, 0.03, 0.9, -1.0)
    target_other_next = munchausen_target(q_next + 100.0, q_curr, actions, rewards, dones, 0.99, 0.03, 0.9, -1.0)
    # Only the terminal transition (index 1) is unaffected by q̄(s_{t+1}, .)
    assert th.allclose(target[1], target_other_next[1])
    assert not th.allclose(target[0], target_other_next[0])


def test_munchausen_target_reduces_to_dqn_with_alpha_zero_and_small_temperature():
    q_next, q_curr, actions, rewards, dones = _as_tensors(*_tiny_batch())
    q_next, q_curr, rewards, dones = q_next.float(), q_curr.float(), rewards.float(), dones.float()
    target = munchausen_target(q_next, q_curr, actions, rewards, dones, gamma=0.9, tau=1e-6, alpha=0.0, l0=-1.0)
    dqn_target = rewards + 0.9 * (1.0 - dones) * q_next.max(dim=1, keepdim=True).values
    assert th.all(th.isfinite(target))
    np.testing.assert_allclose(target.numpy(), dqn_target.numpy(), atol=1e-4)


def test_munchausen_target_accepts_per_sample_discounts():
    q_next, q_curr, actions, rewards, dones = _as_tensors(*_tiny_batch())
    gammas = th.tensor([[0.9], [0.9], [0.9]], dtype=th.float64)
    target_tensor = munchausen_target(q_next, q_curr, actions, rewards, dones, gammas, 0.5, 0.9, -1.0)
    target_float = munchausen_target(q_next, q_curr, actions, rewards, dones, 0.9, 0.5, 0.9, -1.0)
    assert th.allclose(target_tensor, target_float)


def test_scaled_log_policy_is_stable_and_normalised():
    q = th.tensor([[1000.0, 999.0, -1000.0], [0.0, 0.0, 0.0]])
    tau_log_pi = scaled_log_policy(q, tau=0.03)
    assert th.all(th.isfinite(tau_log_pi))
    assert th.all(tau_log_pi <= 0)
    np.testing.assert_allclose((tau_log_pi / 0.03).exp().sum(dim=1).numpy(), [1.0, 1.0], rtol=1e-6)
    # Uniform policy: entropy log(3); the bonus is clipped to alpha * l0 for very unlikely actions
    np.testing.assert_allclose(policy_entropy(q[1:], tau=0.03).numpy(), [math.log(3)], rtol=1e-6)
    bonus = munchausen_bonus(q[:1], th.tensor([[2]]), tau=0.03, alpha=0.9, l0=-1.0)
    np.testing.assert_allclose(bonus.numpy(), [[-0.9]])


def _check_logged_keys(model):
    logged = model.logger.name_to_value
    for key in ("train/loss", "train/munchausen_bonus", "train/policy_entropy"):
        assert key in logged, key
        assert np.isfinite(logged[key])
    assert -model.alpha <= logged["train/munchausen_bonus"] <= 0.0
    assert 0.0 <= logged["train/policy_entropy"] <= math.log(2) + 1e-6


@pytest.mark.parametrize("n_envs", [1, 4])
def test_mdqn_learns_on_cartpole_and_logs_keys(n_envs):
    env = make_vec_env("CartPole-v1", n_envs=n_envs, seed=0)
    model = MDQN("MlpPolicy", env, seed=0, **FAST_KWARGS)
    # Keep the values of the last dump: record to a logger without any output format
    model.set_logger(Logger(folder=None, output_formats=[]))
    # log_interval=None: no dump at episode ends, so the last train() records are still there
    model.learn(total_timesteps=300, log_interval=None)
    assert model.num_timesteps >= 300
    assert model._n_updates > 0
    _check_logged_keys(model)


def test_mdqn_save_load_round_trip(tmp_path):
    model = MDQN("MlpPolicy", "CartPole-v1", temperature=0.05, alpha=0.7, l0=-0.5, seed=1, **FAST_KWARGS)
    model.learn(total_timesteps=200)
    path = tmp_path / "mdqn_cartpole"
    model.save(path)
    loaded = MDQN.load(path)
    assert isinstance(loaded, MDQN)
    assert (loaded.temperature, loaded.alpha, loaded.l0) == (0.05, 0.7, -0.5)
    assert loaded.target_update_interval == model.target_update_interval
    obs = np.stack([model.observation_space.sample() for _ in range(20)])
    actions, _ = model.predict(obs, deterministic=True)
    loaded_actions, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(actions, loaded_actions)
    with th.no_grad():
        obs_t = th.as_tensor(obs)
        th.testing.assert_close(model.q_net(obs_t), loaded.q_net(obs_t))
        th.testing.assert_close(model.q_net_target(obs_t), loaded.q_net_target(obs_t))
    # The loaded model keeps training
    loaded.set_env(make_vec_env("CartPole-v1", n_envs=1, seed=2))
    loaded.learn(total_timesteps=100, reset_num_timesteps=False)


@pytest.mark.parametrize(
    "kwargs,name",
    [
        ({"temperature": 0.0}, "temperature"),
        ({"temperature": -0.1}, "temperature"),
        ({"temperature": float("nan")}, "temperature"),
        ({"alpha": -0.5}, "alpha"),
        ({"l0": 0.5}, "l0"),
    ],
)
def test_bad_hyperparameters_raise_value_error_naming_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        MDQN("MlpPolicy", "CartPole-v1", **kwargs)


def test_box_action_space_is_rejected_at_construction():
    with pytest.raises(ValueError, match="action_space=Box.* is invalid: MDQN needs a Discrete action space"):
        MDQN("MlpPolicy", "Pendulum-v1")
    with pytest.raises(ValueError, match="Discrete"):
        MDQN("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=2))


def test_n_steps_warns_about_first_action_bonus():
    with pytest.warns(UserWarning, match="n_steps"):
        MDQN("MlpPolicy", "CartPole-v1", n_steps=3, **FAST_KWARGS)


@pytest.mark.slow
def test_mdqn_cartpole_beats_random_policy():
    # M-DQN terms from the StaQ paper's Table 8, Classic column (temperature 0.03, alpha 1.0, l0 -1,
    # gamma 0.99); the DQN part is RL-Zoo's tuned CartPole-v1 DQN, which learns in ~2 min on one core.
    # Measured on CPU (seeds 0, 1, 2): 500, 285, 500.
    n_threads = th.get_num_threads()
    th.set_num_threads(1)
    total_timesteps = 50_000
    model = MDQN(
        "MlpPolicy",
        "CartPole-v1",
        learning_rate=2.3e-3,
        buffer_size=100_000,
        learning_starts=1_000,
        batch_size=64,
        gamma=0.99,
        train_freq=256,
        gradient_steps=128,
        target_update_interval=10,
        exploration_fraction=0.16,
        exploration_final_eps=0.04,
        temperature=0.03,
        alpha=1.0,
        l0=-1.0,
        policy_kwargs={"net_arch": [256, 256]},
        seed=0,
    )
    try:
        start = time.perf_counter()
        model.learn(total_timesteps=total_timesteps)
        train_time = time.perf_counter() - start
    finally:
        th.set_num_threads(n_threads)
    eval_env = Monitor(gym.make("CartPole-v1"))
    eval_env.reset(seed=123)
    mean_return, std_return = evaluate_policy(model, eval_env, n_eval_episodes=10, deterministic=True)
    print(
        f"MDQN CartPole-v1: {mean_return:.1f} +/- {std_return:.1f} after {total_timesteps} steps in {train_time:.0f}s"
    )
    # A random policy scores about 22
    assert mean_return > 150
