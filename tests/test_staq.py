import csv
import threading
from typing import NamedTuple

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure

from staq_sb3 import StaQ
from staq_sb3.epmd import entropy_weight
from staq_sb3.guards import observation_statistics
from staq_sb3.staq import sample_actions
from staq_sb3.threads import next_state_logits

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


class Batch(NamedTuple):
    """What the TD target reads of a replay sample."""

    next_observations: th.Tensor
    rewards: th.Tensor
    dones: th.Tensor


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
    for name, t in model.twin_targets.named_buffers():  # two different targets
        if name.startswith("slot__"):
            t.normal_()
    next_obs = th.randn(3, 4)
    xi = th.randn(3, 2)
    rewards = th.tensor([[1.0], [0.0], [-1.0]])
    dones = th.tensor([[0.0], [1.0], [0.0]])
    tau = 0.3
    with th.no_grad():
        y = model._td_target(Batch(next_obs, rewards, dones), xi, tau, None)
        q1, q2 = model.twin_targets(next_obs)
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
    for name, t in model.twin_targets.named_buffers():
        if name.startswith("slot__"):
            t.normal_()
    next_obs = th.randn(1, 4).repeat(20000, 1)
    xi = th.tensor([[0.3, -0.2]]).repeat(20000, 1)
    zeros = th.zeros(20000, 1)
    with th.no_grad():
        sampled = model._td_target(Batch(next_obs, zeros, zeros), xi, 0.5, th.rand(20000, 1)).mean()
        expected = model._td_target(Batch(next_obs, zeros, zeros), xi, 0.5, None).mean()
    assert float(sampled) == pytest.approx(float(expected), abs=0.02 * (1 + abs(float(expected))))


def test_target_actions_follow_the_policy():
    """The one-sample target's actions (inverse CDF of uniforms) have the policy's frequencies."""
    probs = th.tensor([[0.1, 0.6, 0.3]]).repeat(30000, 1)
    actions = sample_actions(probs, th.rand(30000, 1))
    frequencies = th.bincount(actions[:, 0], minlength=3).double() / 30000
    assert th.allclose(frequencies, probs[0].double(), atol=0.01)  # 4 standard deviations at most
    assert int(sample_actions(th.tensor([[0.5, 0.5]]), th.ones(1, 1))) == 1  # u = 1: the last action, never 2


def test_twin_targets_are_the_two_latest_snapshots():
    model = StaQ("MlpPolicy", "CartPole-v1", **FAST)
    x = th.randn(5, 4)
    snapshots = []
    for _ in range(3):
        for p in model.q_net.parameters():
            p.data.normal_()
        with th.no_grad():
            snapshots.append(model.q_net(x))
        model.twin_targets.update(model.q_net)
    with th.no_grad():
        older, newer = model.twin_targets(x)
    assert th.allclose(older, snapshots[1], atol=1e-5) and th.allclose(newer, snapshots[2], atol=1e-5)


def test_targets_are_updated_every_target_update_interval_gradient_steps():
    model = StaQ("MlpPolicy", "CartPole-v1", seed=0, **FAST)
    model.learn(FAST["learning_starts"] + 3 * FAST["target_update_interval"] + 5)
    # the newer target equals the online critic as of the last multiple of target_update_interval
    x = th.randn(4, 4)
    with th.no_grad():
        newer = model.twin_targets(x)[1]
        assert not th.allclose(newer, model.q_net(x))  # the critic moved since
        model.twin_targets.update(model.q_net)
        assert th.allclose(model.twin_targets(x)[1], model.q_net(x))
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


def test_a_budget_ending_an_iteration_updates_the_policy_before_the_callbacks_see_the_end(tmp_path):
    """Updates at 150, 250, 350 and 450: the last one is in the model a callback saves at training end."""

    class SaveAtEnd(BaseCallback):
        def _on_step(self) -> bool:
            return True

        def _on_training_end(self) -> None:
            self.updates = self.model._n_policy_updates
            self.model.save(tmp_path / "at_end")

    for callback_form in (lambda c: c, lambda c: [c]):
        at_end = SaveAtEnd()
        model = StaQ("MlpPolicy", "CartPole-v1", seed=0, **FAST).learn(450, callback=callback_form(at_end))
        assert at_end.updates == model._n_policy_updates == 4 and len(model.actor) == 4
        saved = StaQ.load(tmp_path / "at_end")
        assert_same_params(params(saved), params(model))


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
    assert loaded._critic_log.steps == 0 and loaded._critic_log.loss is None  # the loss average restarts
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
    assert model._acting.worker.started and not clone._acting.worker.started  # a copy starts its own thread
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
    assert model.actor.stored()["q_net.0.weight"].shape[1] == int(np.prod(env.observation_space.shape))


@pytest.mark.skipif(not th.cuda.is_available(), reason="no CUDA device")
def test_cuda_device_trains():
    model = StaQ("MlpPolicy", "CartPole-v1", device="cuda", **FAST).learn(300)
    assert all(t.is_cuda for t in model.actor.buffers())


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
        (dict(stack_dtype="float64"), "stack_dtype"),
        (dict(stack_dtype=th.float16), "stack_dtype"),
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
        samples_at, names = model.replay_buffer.samples_at, set()

        def recording_samples_at(*args, samples_at=samples_at, names=names, **kwargs):
            names.add(threading.current_thread().name)
            return samples_at(*args, **kwargs)

        model.replay_buffer.samples_at = recording_samples_at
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
    acting, stored = next_state_logits(model._logits_of, new_obs, terminal, [1, 3])
    with th.no_grad():
        direct_new = model.policy.logits(th.as_tensor(new_obs))
        direct_final = model.policy.logits(th.as_tensor(terminal))
    assert th.allclose(acting, direct_new, atol=1e-5)
    assert th.allclose(stored[[0, 2]], direct_new[[0, 2]], atol=1e-5)
    assert th.allclose(stored[[1, 3]], direct_final, atol=1e-5)


# -- a policy update is atomic; a refused file changes nothing (issue 22) ---------------------------------------
def model_with_data(**kwargs) -> StaQ:
    return StaQ("MlpPolicy", "CartPole-v1", seed=0, **{**FAST, **kwargs}).learn(650)


def state_of(model: StaQ) -> dict[str, th.Tensor]:
    return {**params(model), "cache": model.replay_buffer.next_logits.clone()}


def assert_same_state(a: dict[str, th.Tensor], b: dict[str, th.Tensor]) -> None:
    assert a.keys() == b.keys() and all(th.equal(a[k], b[k]) for k in a), [k for k in a if not th.equal(a[k], b[k])]


def assert_cache_is_the_stack(model: StaQ) -> None:
    from test_buffers import assert_cache_exact

    assert_cache_exact(model)


@pytest.mark.parametrize("failure", ["sigint", "error"])
def test_an_interrupt_or_error_during_the_refresh_leaves_stack_and_cache_as_they_were(failure, ctrl_c_raises):
    """A real SIGINT (Ctrl-C) between refresh chunks, or an exception: nothing of the update is applied."""
    import os
    import signal

    model = model_with_data()
    before, updates = state_of(model), model._n_policy_updates
    buffer = model.replay_buffer
    chunks = buffer._stored_next_observation_chunks

    def interrupted(env, chunk_size):
        for k, chunk in enumerate(chunks(env, 128)):  # several chunks
            if k == 2:
                if failure == "sigint":
                    os.kill(os.getpid(), signal.SIGINT)
                else:
                    raise MemoryError("no memory left")
            yield chunk

    buffer._stored_next_observation_chunks = interrupted
    with pytest.raises(KeyboardInterrupt if failure == "sigint" else MemoryError):
        model._policy_update()
    del buffer._stored_next_observation_chunks
    assert_same_state(state_of(model), before)
    assert model._n_policy_updates == updates and len(model.actor) == 4
    assert_cache_is_the_stack(model)
    model.learn(300, reset_num_timesteps=False)  # and it goes on
    assert model._n_policy_updates == updates + 3
    assert_cache_is_the_stack(model)


def test_an_interrupt_during_the_commit_is_delivered_after_it(ctrl_c_raises):
    import os
    import signal

    model = model_with_data()
    updates = model._n_policy_updates
    commit = model.actor.commit

    def commit_with_sigint(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)  # arrives while the stack is being written
        return commit(*args, **kwargs)

    model.actor.commit = commit_with_sigint
    with pytest.raises(KeyboardInterrupt):
        model._policy_update()
    del model.actor.commit
    assert model._n_policy_updates == updates + 1  # the whole update was applied, then the interrupt raised
    assert_cache_is_the_stack(model)


def test_a_refused_set_parameters_leaves_every_tensor_bit_identical(tmp_path):
    small = model_with_data(memory_size=3)
    small.save(tmp_path / "m3")
    other_arch = model_with_data(memory_size=5, policy_kwargs=dict(net_arch=[16, 16]))
    other_arch.save(tmp_path / "arch")
    model = model_with_data(memory_size=5)
    before = state_of(model)
    optimizer = {k: v for k, v in model.policy.optimizer.state_dict()["state"][0].items()}
    with pytest.raises(ValueError, match=r"memory_size=5 is invalid for this file: its stack has memory_size=3"):
        model.set_parameters(str(tmp_path / "m3.zip"))
    with pytest.raises(ValueError, match=r"has shape \(5, 4, 16\) in the file, this stack.s is \(5, 4, 32\)"):
        model.set_parameters(str(tmp_path / "arch.zip"))
    assert_same_state(state_of(model), before)
    after = model.policy.optimizer.state_dict()["state"][0]
    assert all(th.equal(after[k], v) for k, v in optimizer.items() if isinstance(v, th.Tensor))
    assert len(model.actor) == 5
    assert_cache_is_the_stack(model)


def test_set_parameters_of_another_run_rebuilds_the_cache(tmp_path):
    donor = StaQ("MlpPolicy", "CartPole-v1", seed=1, **FAST).learn(850)
    donor.save(tmp_path / "donor")
    model = model_with_data()
    model.set_parameters(str(tmp_path / "donor.zip"))
    assert_same_params(params(model), params(donor))
    assert_cache_is_the_stack(model)  # the cached logits are those of the loaded stack


def test_a_replay_buffer_saved_with_another_stack_gets_its_logits_rebuilt(tmp_path):
    model = model_with_data()
    model.save_replay_buffer(tmp_path / "early")
    model.learn(300, reset_num_timesteps=False)  # three more policy updates
    model.load_replay_buffer(tmp_path / "early")
    assert_cache_is_the_stack(model)


# -- VecNormalize (issue 21) --------------------------------------------------------------------------------------
def test_frozen_vecnormalize_statistics_keep_the_cache_exact_and_a_change_rebuilds_it():
    from stable_baselines3.common.vec_env import VecNormalize

    env = VecNormalize(make_vec_env("CartPole-v1", n_envs=1, seed=0), norm_reward=False)
    with pytest.warns(UserWarning, match="statistics that move at every step"):
        model = StaQ("MlpPolicy", env, seed=0, **FAST).learn(400)  # live statistics first
    env.training = False  # then frozen
    model.learn(700, reset_num_timesteps=False)
    assert model._cache_statistics == observation_statistics(env) != "live"
    assert_vecnormalized_cache_exact(model, env)
    env.obs_rms.mean += 0.5  # the user changes the statistics between two learn() calls
    model.learn(300, reset_num_timesteps=False)
    assert_vecnormalized_cache_exact(model, env)


def assert_vecnormalized_cache_exact(model: StaQ, env) -> None:
    from rounding import assert_within, stack_reference
    from test_policies import n_updates_bound

    from staq_sb3.policies import PreprocessedQNet

    buffer = model.replay_buffer
    obs = th.as_tensor(env.normalize_obs(buffer.stored_next_observations()[:, 0]))
    _, xi_ref, _, _ = stack_reference(model.actor, PreprocessedQNet(model.q_net), model.policy.preprocess(obs))
    assert float(xi_ref.abs().max()) > 0.1
    assert_within(buffer.next_logits[: buffer.size(), 0], xi_ref, n_updates_bound(model, obs), "cache")


def test_live_vecnormalize_statistics_make_every_target_use_the_stack_itself():
    from stable_baselines3.common.vec_env import VecNormalize

    env = VecNormalize(make_vec_env("CartPole-v1", n_envs=1, seed=0))
    model = StaQ("MlpPolicy", env, seed=0, **FAST)
    seen = []
    td_target = model._td_target

    def recording(data, next_logits, tau, u):
        with th.no_grad():
            seen.append(float((next_logits - model.policy.logits(data.next_observations)).abs().max()))
        return td_target(data, next_logits, tau, u)

    model._td_target = recording
    with pytest.warns(UserWarning, match="computed from the stack"):
        model.learn(650)
    assert model._n_policy_updates == 6 and len(seen) == model._n_updates
    assert max(seen) == 0.0  # the very logits of the stack on the sampled (normalised) next states


# -- what the review of the redesign found (interrupts while acting, rebuilds, stamps, resumed checkpoints) --------
@pytest.mark.parametrize("overlap", [False, True])
def test_an_interrupted_or_failed_acting_pass_leaves_a_stale_row_that_is_recomputed(overlap, tmp_path):
    model = model_with_data(overlap_acting=overlap)
    calls = {"n": 0}
    logits_of = model._logits_of

    def failing(obs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt if not overlap else RuntimeError("a transient failure on the worker")
        return logits_of(obs)

    model._logits_of = failing
    with pytest.raises(KeyboardInterrupt if not overlap else RuntimeError):
        model.learn(200, reset_num_timesteps=False)
    stale = model.replay_buffer.stale_rows
    # off: the row is stale; on: the gradient step that followed the failed job may have recomputed it already
    assert stale == {model.replay_buffer.newest_row} if not overlap else stale <= {model.replay_buffer.newest_row}
    model.save_replay_buffer(tmp_path / "buffer")  # repaired first: the saved buffer is whole
    assert not model.replay_buffer.stale_rows
    model.replay_buffer.stale_rows.add(model.replay_buffer.newest_row)
    model.learn(300, reset_num_timesteps=False)  # and learning goes on, the row recomputed
    assert not model.replay_buffer.stale_rows
    assert_cache_is_the_stack(model)


def test_a_submit_interrupted_before_the_worker_took_the_job_does_not_hang_the_buffer(tmp_path):
    model = model_with_data(overlap_acting=True)
    submit = model._acting.worker.submit
    model._acting.worker.submit = lambda *args: (_ for _ in ()).throw(KeyboardInterrupt)
    with pytest.raises(KeyboardInterrupt):
        model.learn(100, reset_num_timesteps=False)
    model._acting.worker.submit = submit
    model.save_replay_buffer(tmp_path / "buffer")  # no row is waited for forever
    model.learn(200, reset_num_timesteps=False)
    assert_cache_is_the_stack(model)


@pytest.mark.parametrize("where", ["set_parameters", "load_replay_buffer"])
def test_an_interrupted_rebuild_leaves_the_cache_marked_stale_and_it_is_rebuilt(tmp_path, where):
    donor = StaQ("MlpPolicy", "CartPole-v1", seed=1, **FAST).learn(850)
    donor.save(tmp_path / "donor")
    donor.save_replay_buffer(tmp_path / "buffer")
    model = model_with_data()
    recomputed = model.replay_buffer.recomputed_logits

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    model.replay_buffer.recomputed_logits = interrupted
    with pytest.raises(KeyboardInterrupt):
        if where == "set_parameters":
            model.set_parameters(str(tmp_path / "donor.zip"))
        else:
            type(model.replay_buffer).recomputed_logits = lambda self, *a, **k: interrupted()
            try:
                model.load_replay_buffer(tmp_path / "buffer")
            finally:
                type(model.replay_buffer).recomputed_logits = type(donor.replay_buffer).__mro__[1].recomputed_logits
    if where == "set_parameters":
        model.replay_buffer.recomputed_logits = recomputed
    assert not model._cache_is_current()  # known stale: targets come from the stack until it is rebuilt
    model.learn(300, reset_num_timesteps=False)
    assert model._cache_is_current()
    assert_cache_is_the_stack(model)


def test_a_checkpoint_saved_on_the_step_an_update_is_due_resumes_without_its_buffer(tmp_path):
    model = StaQ("MlpPolicy", "CartPole-v1", seed=0, **FAST).learn(
        FAST["learning_starts"] + FAST["policy_update_interval"]
    )
    model.save(tmp_path / "checkpoint")  # CheckpointCallback's default: no replay buffer
    loaded = StaQ.load(tmp_path / "checkpoint", env=gym.make("CartPole-v1"))
    loaded.learn(300, reset_num_timesteps=False)
    assert loaded._n_policy_updates >= 3


def test_a_replay_buffer_of_other_observation_statistics_gets_its_logits_rebuilt(tmp_path):
    from stable_baselines3.common.vec_env import VecNormalize

    env = VecNormalize(make_vec_env("CartPole-v1", n_envs=1, seed=0), norm_reward=False)
    with pytest.warns(UserWarning):
        model = StaQ("MlpPolicy", env, seed=0, **FAST).learn(500)
    env.training = False
    model.learn(200, reset_num_timesteps=False)
    model.save_replay_buffer(tmp_path / "s1")
    env.obs_rms.mean += 0.3  # other statistics
    model.learn(5, reset_num_timesteps=False)  # the cache follows them
    model.load_replay_buffer(tmp_path / "s1")  # a buffer of the same stack, but of the old statistics
    model.learn(5, reset_num_timesteps=False)
    assert_vecnormalized_cache_exact(model, env)


def test_parameters_of_an_earlier_stack_then_a_later_buffer_rebuild_the_cache(tmp_path):
    model = model_with_data()
    model.save(tmp_path / "early")
    model.learn(300, reset_num_timesteps=False)
    model.save_replay_buffer(tmp_path / "late")
    model.set_parameters(str(tmp_path / "early.zip"))
    model.load_replay_buffer(tmp_path / "late")
    assert_cache_is_the_stack(model)
