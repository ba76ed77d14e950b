import csv
import threading

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure

from staq_sb3 import StaQ
from staq_sb3.epmd import entropy_weight

FAST = dict(
    learning_starts=50,
    batch_size=32,
    buffer_size=1000,
    policy_update_interval=100,
    target_update_interval=20,
    memory_size=4,
    ent_decay_steps=1000,
    policy_kwargs=dict(net_arch=[32, 32]),
)


def params(model: StaQ) -> dict[str, th.Tensor]:
    return {k: v.clone() for k, v in model.policy.state_dict().items()}


def assert_same_params(a: dict[str, th.Tensor], b: dict[str, th.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert th.equal(a[key], b[key]), key


def test_defaults_are_the_papers_classic_column():
    model = StaQ("MlpPolicy", "CartPole-v1", _init_setup_model=False)
    expected = dict(
        memory_size=300,
        policy_update_interval=5000,
        kl_weight=20.0,
        ent_weight_initial=2.0,
        ent_weight_final=0.4,
        ent_decay_steps=500_000,
        reward_scale=10.0,
        epsilon=0.05,
        behavior="epsilon_softmax",
        target_agg="mean",
        target_update_interval=200,
        weight_correction=True,
        target_estimate="sample",
        gamma=0.99,
        batch_size=256,
        buffer_size=50_000,
        learning_rate=1e-4,
    )
    for key, value in expected.items():
        assert getattr(model, key) == value, key


def test_initial_critic_is_zero_and_policy_uniform():
    model = StaQ("MlpPolicy", "CartPole-v1", **FAST)
    obs = th.randn(5, 4)
    assert th.equal(model.q_net(obs), th.zeros(5, 2))
    assert th.equal(model.policy.logits(obs), th.zeros(5, 2))


def test_entropy_schedule_is_linear_in_the_step_each_iteration_starts():
    model = StaQ("MlpPolicy", "CartPole-v1", ent_weight_initial=2.0, ent_weight_final=0.4, ent_decay_steps=1000)
    for t, tau_bar in [(0, 2.0), (500, 1.2), (1000, 0.4), (5000, 0.4)]:
        model._iteration_start = t
        assert model.scaled_ent_weight == pytest.approx(tau_bar)
        assert model.ent_weight == pytest.approx(entropy_weight(tau_bar, 2))


def test_one_entropy_weight_per_iteration_and_iterations_start_with_learning():
    model = StaQ("MlpPolicy", "CartPole-v1", seed=0, **FAST)
    model.learn(FAST["learning_starts"] + FAST["policy_update_interval"] - 1)
    assert model._n_policy_updates == 0 and model.ent_weight == pytest.approx(entropy_weight(2.0, 2))
    model.learn(2, reset_num_timesteps=False)
    # iteration 0 had policy_update_interval gradient steps; iteration 1's tau is taken where it started
    assert model._n_policy_updates == 1 and model._iteration_start == model.num_timesteps - 1
    assert model.scaled_ent_weight == pytest.approx(2.0 - 1.6 * model._iteration_start / FAST["ent_decay_steps"])


@pytest.mark.parametrize("agg", ["mean", "min"])
def test_expected_target_equals_hand_computation(agg):
    model = StaQ(
        "MlpPolicy",
        "CartPole-v1",
        target_agg=agg,
        target_estimate="expected",
        gamma=0.9,
        reward_scale=2.0,
        **{k: v for k, v in FAST.items()},
    )
    th.manual_seed(0)
    for name, t in model.q_net_targets.named_buffers():  # two different targets
        if name.startswith(("weight", "bias")):
            t.normal_()
    next_obs = th.randn(3, 4)
    xi = th.randn(3, 2)
    rewards = th.tensor([[1.0], [0.0], [-1.0]])
    dones = th.tensor([[0.0], [1.0], [0.0]])
    tau = 0.3
    with th.no_grad():
        y = model._td_target(next_obs, xi, rewards, dones, tau)
        q1, q2 = model.q_net_targets.q_values(next_obs)
    for i in range(3):
        pi = np.exp(xi[i].numpy()) / np.exp(xi[i].numpy()).sum()
        q = [
            (float(q1[i, a]) + float(q2[i, a])) / 2 if agg == "mean" else min(float(q1[i, a]), float(q2[i, a]))
            for a in range(2)
        ]
        v = sum(pi[a] * (q[a] - tau * np.log(pi[a])) for a in range(2))
        expected = 2.0 * float(rewards[i]) + 0.9 * (1 - float(dones[i])) * v
        assert float(y[i]) == pytest.approx(expected, rel=1e-5)


def test_sampled_target_is_unbiased_for_the_expected_one():
    model = StaQ("MlpPolicy", "CartPole-v1", **FAST)
    for name, t in model.q_net_targets.named_buffers():
        if name.startswith(("weight", "bias")):
            t.normal_()
    next_obs = th.randn(1, 4).repeat(20000, 1)
    xi = th.tensor([[0.3, -0.2]]).repeat(20000, 1)
    zeros = th.zeros(20000, 1)
    with th.no_grad():
        model.target_estimate = "sample"
        sampled = model._td_target(next_obs, xi, zeros, zeros, 0.5).mean()
        model.target_estimate = "expected"
        expected = model._td_target(next_obs, xi, zeros, zeros, 0.5).mean()
    assert float(sampled) == pytest.approx(float(expected), abs=0.02 * (1 + abs(float(expected))))


def test_twin_targets_are_the_two_latest_snapshots():
    model = StaQ("MlpPolicy", "CartPole-v1", **FAST)
    x = th.randn(5, 4)
    snapshots = []
    for _ in range(3):
        for p in model.q_net.parameters():
            p.data.normal_()
        with th.no_grad():
            snapshots.append(model.q_net(x))
        model._update_targets()
    with th.no_grad():
        older, newer = model.q_net_targets.q_values(x)
    assert th.allclose(older, snapshots[1], atol=1e-5) and th.allclose(newer, snapshots[2], atol=1e-5)


def test_targets_are_updated_every_target_update_interval_gradient_steps():
    model = StaQ("MlpPolicy", "CartPole-v1", seed=0, **FAST)
    model.learn(FAST["learning_starts"] + 3 * FAST["target_update_interval"] + 5)
    # the newer target equals the online critic as of the last multiple of target_update_interval
    x = th.randn(4, 4)
    with th.no_grad():
        newer = model.q_net_targets.q_values(x)[1]
        assert not th.allclose(newer, model.q_net(x))  # the critic moved since
        model._update_targets()
        assert th.allclose(model.q_net_targets.q_values(x)[1], model.q_net(x))
    assert model._n_updates // FAST["target_update_interval"] == 3


def test_learning_pushes_one_network_per_iteration_and_logs(tmp_path):
    model = StaQ("MlpPolicy", "CartPole-v1", seed=0, **FAST)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(650, log_interval=1)
    assert model._n_policy_updates == 6 and len(model.actor) == 4
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in ["train/loss", "train/tau", "train/beta", "train/stack_size", "train/policy_entropy", "train/kl"]:
        assert key in header, key


def test_logged_q_mean_and_q_max_are_those_of_the_critic_on_its_minibatches(tmp_path):
    # a critic that answers 7 + 0.5 * a for every state, and that never moves (no optimizer steps): Q(s, a)
    # of the replayed actions averages between 7 and 7.5 and is never above 7.5
    model = StaQ("MlpPolicy", "CartPole-v1", seed=0, **FAST)
    last = model.q_net.q_net[-1]
    with th.no_grad():
        last.weight.zero_()
        last.bias.copy_(th.tensor([7.0, 7.5]))
    model.policy.optimizer.step = lambda *args, **kwargs: None
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(650, log_interval=1)
    rows = list(csv.DictReader((tmp_path / "progress.csv").open()))
    logged = [(float(r["train/q_mean"]), float(r["train/q_max"])) for r in rows if r.get("train/q_max")]
    assert logged, "train/q_mean and train/q_max are logged"
    for q_mean, q_max in logged:
        assert 7.0 < q_mean < 7.5 and q_max == 7.5


def test_same_seed_same_run():
    a = StaQ("MlpPolicy", "CartPole-v1", seed=3, **FAST).learn(400)
    b = StaQ("MlpPolicy", "CartPole-v1", seed=3, **FAST).learn(400)
    assert_same_params(params(a), params(b))


def test_vec_env_with_four_envs_trains():
    env = make_vec_env("CartPole-v1", n_envs=4, seed=0)
    model = StaQ("MlpPolicy", env, seed=0, **FAST).learn(1200)
    assert model.num_timesteps >= 1200 and model._n_policy_updates == 11  # at 150, 250, ..., 1150
    actions, _ = model.predict(env.reset(), deterministic=True)
    assert actions.shape == (4,)


def test_save_load_gives_same_predictions_and_same_continued_training(tmp_path):
    model = StaQ("MlpPolicy", "CartPole-v1", seed=0, **FAST).learn(450)
    model.save(tmp_path / "staq")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = StaQ.load(tmp_path / "staq", env=gym.make("CartPole-v1"))
    loaded.load_replay_buffer(tmp_path / "buffer")
    assert loaded._loss_count == 0 and loaded._loss_sum is None  # the loss average restarts after a load
    assert_same_params(params(model), params(loaded))
    assert len(loaded.actor) == len(model.actor) and loaded.actor.slot_order() == model.actor.slot_order()
    assert th.equal(loaded.replay_buffer.next_logits, model.replay_buffer.next_logits)
    obs = np.random.default_rng(0).normal(size=(20, 4)).astype(np.float32)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    for m in (model, loaded):  # same environment state and random state for both
        m.set_env(make_vec_env("CartPole-v1", n_envs=1))
        m.set_random_seed(7)
        m.learn(300, reset_num_timesteps=False)
    assert loaded.num_timesteps == model.num_timesteps == 750
    assert loaded._n_policy_updates == model._n_policy_updates == 7
    assert_same_params(params(model), params(loaded))


def test_sb3_callbacks_and_evaluation(tmp_path):
    env = make_vec_env("CartPole-v1", n_envs=1, seed=0)
    eval_cb = EvalCallback(
        make_vec_env("CartPole-v1", n_envs=1, seed=1), eval_freq=200, n_eval_episodes=2, log_path=str(tmp_path)
    )
    ckpt = CheckpointCallback(save_freq=200, save_path=str(tmp_path / "ckpt"), name_prefix="staq")
    model = StaQ("MlpPolicy", env, seed=0, tensorboard_log=str(tmp_path / "tb"), **FAST)
    model.learn(400, callback=[eval_cb, ckpt])
    assert (tmp_path / "evaluations.npz").exists()
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["staq_200_steps.zip", "staq_400_steps.zip"]
    assert any((tmp_path / "tb").rglob("events.out.tfevents.*"))
    StaQ.load(tmp_path / "ckpt" / "staq_400_steps.zip")
    mean, _ = evaluate_policy(model, env, n_eval_episodes=2)
    assert mean > 0


def test_predict_single_and_batched_observations():
    model = StaQ("MlpPolicy", "CartPole-v1", **FAST)
    obs, _ = gym.make("CartPole-v1").reset(seed=0)
    action, _ = model.predict(obs)
    assert np.shape(action) == () and action in (0, 1)
    actions, _ = model.predict(np.stack([obs] * 3))
    assert actions.shape == (3,)


@pytest.mark.parametrize("deterministic", [False, True])
def test_predict_of_one_observation_returns_an_array_as_sb3(deterministic):
    """SB3's predict gives a 0-d np.ndarray for an unvectorised observation (DQN's random branch too)."""
    obs, _ = gym.make("CartPole-v1").reset(seed=0)
    model = StaQ("MlpPolicy", "CartPole-v1", **FAST)
    model.actor.push(model.q_net)
    expected, _ = DQN("MlpPolicy", "CartPole-v1").predict(obs, deterministic=deterministic)
    for _ in range(5):  # the behaviour policy's epsilon branch as well
        action, _ = model.predict(obs, deterministic=deterministic)
        assert type(action) is np.ndarray and action.shape == expected.shape == ()
        assert action.dtype == expected.dtype


def test_greedy_behaviour_of_the_empty_stack_is_uniform():
    model = StaQ("MlpPolicy", "CartPole-v1", epsilon=0.0, behavior="epsilon_greedy", **FAST)
    actions = model._behavior_actions(th.zeros(400, 2))
    assert 140 < (actions == 1).sum() < 260  # xi = 0: every action is greedy


def test_model_pickles_and_forgets_the_worker_thread():
    import copy
    import pickle

    model = StaQ("MlpPolicy", "CartPole-v1", seed=0, overlap_acting=True, **FAST).learn(200)
    clone = copy.deepcopy(model)
    assert model._worker.started and not clone._worker.started  # a copy starts its own thread
    obs = np.zeros((3, 4), np.float32)
    np.testing.assert_array_equal(clone.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    assert pickle.loads(pickle.dumps(model.replay_buffer)).next_logits.device.type == "cpu"


def test_epsilon_one_is_uniform_and_greedy_behaviour_is_argmax():
    model = StaQ("MlpPolicy", "CartPole-v1", epsilon=0.0, behavior="epsilon_greedy", **FAST)
    model.actor.push(model.q_net)  # a non-empty stack
    xi = th.tensor([[0.0, 5.0]]).repeat(200, 1)
    assert (model._behavior_actions(xi) == 1).all()
    model.epsilon = 1.0
    assert 60 < (model._behavior_actions(xi) == 1).sum() < 140


def test_minatar_style_image_observations_are_flattened():
    env = gym.make("MinAtar/Breakout-v1") if "MinAtar/Breakout-v1" in gym.registry else None
    if env is None:
        pytest.skip("MinAtar ids not registered")
    model = StaQ("MlpPolicy", env, **FAST).learn(200)
    assert model.actor.n_inputs == int(np.prod(env.observation_space.shape))


@pytest.mark.skipif(not th.cuda.is_available(), reason="no CUDA device")
def test_cuda_device_trains():
    model = StaQ("MlpPolicy", "CartPole-v1", device="cuda", **FAST).learn(300)
    assert model.actor.weight_0.is_cuda


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(memory_size=0), "memory_size"),
        (dict(memory_size=2.5), "memory_size"),
        (dict(epsilon=1.5), "epsilon"),
        (dict(epsilon=-0.1), "epsilon"),
        (dict(kl_weight=-1.0), "kl_weight"),
        (dict(ent_weight_initial=-1.0), "ent_weight_initial"),
        (dict(ent_weight_final=0.0), "ent_weight_final"),
        (dict(behavior="boltzmann"), "behavior"),
        (dict(target_agg="max"), "target_agg"),
        (dict(target_estimate="mc"), "target_estimate"),
        (dict(policy_update_interval=0), "policy_update_interval"),
        (dict(target_update_interval=0), "target_update_interval"),
        (dict(overlap_acting="yes"), "overlap_acting"),
        (dict(overlap_targets=1), "overlap_targets"),
    ],
)
def test_bad_hyperparameters_raise_naming_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        StaQ("MlpPolicy", "CartPole-v1", **kwargs)


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "MountainCarContinuous-v0"])
def test_continuous_action_space_is_rejected(env_id):
    with pytest.raises(ValueError, match="Discrete action space"):
        StaQ("MlpPolicy", env_id)


def test_multidiscrete_action_space_is_rejected():
    class MultiEnv(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, (2,))
        action_space = gym.spaces.MultiDiscrete([2, 3])

    with pytest.raises(ValueError, match="Discrete action space"):
        StaQ("MlpPolicy", MultiEnv())


def test_loading_a_file_that_is_not_a_staq_model_raises(tmp_path):
    DQN("MlpPolicy", "CartPole-v1").save(tmp_path / "dqn")
    with pytest.raises(ValueError, match="not a StaQ model"):
        StaQ.load(tmp_path / "dqn.zip")
    (tmp_path / "junk.zip").write_bytes(b"definitely not a zip file")
    with pytest.raises(ValueError, match="not a StaQ model"):
        StaQ.load(tmp_path / "junk.zip")
    with pytest.raises(FileNotFoundError):
        StaQ.load(tmp_path / "missing.zip")


@pytest.mark.slow
def test_short_cartpole_run_beats_the_uniform_policy():
    env = make_vec_env("CartPole-v1", n_envs=1, seed=0)
    model = StaQ(
        "MlpPolicy",
        env,
        seed=0,
        policy_update_interval=1000,
        memory_size=50,
        ent_decay_steps=20_000,
        learning_starts=500,
    )
    model.learn(25_000)
    mean, _ = evaluate_policy(model, make_vec_env("CartPole-v1", n_envs=1, seed=1), n_eval_episodes=10)
    assert mean > 150  # the uniform policy averages about 22


def test_overlapped_acting_gives_the_same_run():
    runs = [
        StaQ("MlpPolicy", "CartPole-v1", seed=5, overlap_acting=overlap, **FAST).learn(500) for overlap in (False, True)
    ]
    assert_same_params(params(runs[0]), params(runs[1]))
    assert th.equal(runs[0].replay_buffer.next_logits, runs[1].replay_buffer.next_logits)


@pytest.mark.parametrize("target_estimate", ["sample", "expected"])
def test_overlapped_targets_give_the_same_run(target_estimate):
    """Minibatches drawn on the worker thread: the same draws, the same run, target updates mid-call."""
    # 4 gradient steps per call and targets updated every 7 steps: updates fall inside train() calls
    settings = dict(FAST, gradient_steps=4, target_update_interval=7, target_estimate=target_estimate)
    runs, threads = [], []
    for overlap in (False, True):
        model = StaQ(
            "MlpPolicy", make_vec_env("CartPole-v1", n_envs=2, seed=0), seed=3, overlap_targets=overlap, **settings
        )
        sample, names = model.replay_buffer.sample, set()

        def recording_sample(*args, sample=sample, names=names, **kwargs):
            names.add(threading.current_thread().name)
            return sample(*args, **kwargs)

        model.replay_buffer.sample = recording_sample
        runs.append(model.learn(600))
        threads.append(names)
    assert not any(name.startswith("staq-worker") for name in threads[0])
    assert any(name.startswith("staq-worker") for name in threads[1])  # the prefetch did run
    assert_same_params(params(runs[0]), params(runs[1]))
    assert th.equal(runs[0].replay_buffer.next_logits, runs[1].replay_buffer.next_logits)


def test_next_state_logits_act_on_the_reset_and_store_the_final_observation():
    """After a reset, the next action uses xi(new episode's obs); the stored row uses xi(final obs)."""
    env = make_vec_env("CartPole-v1", n_envs=4, seed=0)
    model = StaQ("MlpPolicy", env, seed=0, **FAST)
    for seed in range(3):
        th.manual_seed(seed)
        for p in model.q_net.parameters():
            th.nn.init.normal_(p)
        model.actor.push(model.q_net, 0.3)
    new_obs = np.random.default_rng(0).normal(size=(4, 4)).astype(np.float32)
    terminal = np.random.default_rng(1).normal(size=(2, 4)).astype(np.float32)
    acting, stored = model._next_state_logits(new_obs, terminal, [1, 3])
    with th.no_grad():
        direct_new = model.policy.logits(th.as_tensor(new_obs))
        direct_final = model.policy.logits(th.as_tensor(terminal))
    assert th.allclose(acting, direct_new, atol=1e-5)
    assert th.allclose(stored[[0, 2]], direct_new[[0, 2]], atol=1e-5)
    assert th.allclose(stored[[1, 3]], direct_final, atol=1e-5)
