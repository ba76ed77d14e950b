"""What used to go wrong silently (or deep inside torch) and is now refused or said where it enters.

Each test fails on the code before the fix: a half stack that would store inf, a stack larger than the machine,
weights the mirror-descent step cannot take, an action space that starts at 1, float64 observations beyond
float32, a Ctrl-C between the replay add and the row's logits, two learn() at once, a budget that never updates
the policy, SB3's contract on strict and partial loads, and the benchmark's markers, env ids and machine records.
"""

from __future__ import annotations

import json
import threading
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv

from staq_sb3 import MDQN, StaQ
from staq_sb3.stacked import StateDictError
from staq_sb3.validation import UnsupportedSpaceError

FAST = dict(
    learning_starts=50,
    batch_size=16,
    buffer_size=500,
    policy_update_interval=100,
    target_update_interval=20,
    memory_size=3,
    policy_kwargs=dict(net_arch=[8]),
)


# -- half stacks ------------------------------------------------------------------------------------------------
def test_a_half_stack_refuses_a_network_it_would_store_as_inf_and_stays_as_it_was() -> None:
    model = StaQ("MlpPolicy", "CartPole-v1", stack_dtype="float16", **FAST)
    with th.no_grad():
        model.q_net.q_net[0].bias[1] = 1e5
    before = {k: v.clone() for k, v in model.actor.state_dict().items()}
    with pytest.raises(
        ValueError, match=r"q_net\.0\.bias holds 100000, beyond float16's largest value 65504.*bfloat16"
    ):
        model.actor.push(model.q_net)
    assert len(model.actor) == 0
    for key, value in model.actor.state_dict().items():
        assert th.equal(value, before[key])
    bf16 = StaQ("MlpPolicy", "CartPole-v1", stack_dtype="bfloat16", **FAST)
    bf16.q_net.load_state_dict(model.q_net.state_dict())
    bf16.actor.push(bf16.q_net)  # within bfloat16's range
    assert th.isfinite(bf16.actor.slot_weights).all() and len(bf16.actor) == 1


def test_a_float32_file_too_large_for_a_half_stack_is_refused_at_load(tmp_path: Path) -> None:
    model = StaQ("MlpPolicy", "CartPole-v1", **FAST)
    with th.no_grad():
        model.q_net.q_net[0].weight[0, 0] = -7e4
    model.actor.push(model.q_net)
    model.save(tmp_path / "model")
    with pytest.raises(ValueError, match=r"actor\.slot__q_net__0__weight holds 70000, beyond float16"):
        StaQ.load(tmp_path / "model", stack_dtype="float16")
    half = StaQ("MlpPolicy", "CartPole-v1", stack_dtype="float16", **FAST)
    before = {k: v.clone() for k, v in half.policy.state_dict().items()}
    with pytest.raises(ValueError, match="beyond float16"):
        half.set_parameters(tmp_path / "model.zip")
    for key, value in half.policy.state_dict().items():
        assert th.equal(value, before[key]), key


# -- arguments the machine or the maths cannot take ------------------------------------------------------------
def test_a_stack_larger_than_the_memory_is_refused_before_it_is_allocated() -> None:
    with pytest.raises(
        ValueError, match=r"memory_size=1000000 is invalid: the stack would take .* GB .* expected memory_size <="
    ):
        StaQ("MlpPolicy", "CartPole-v1", memory_size=10**6, policy_kwargs=dict(net_arch=[256, 256]))


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        (dict(kl_weight=1e17), r"kl_weight=1e\+17 is invalid: beta = eta / \(eta \+ tau\) rounds to 1"),
        (
            dict(kl_weight=0.0, ent_weight_initial=1e-39, ent_weight_final=1e-39),
            r"ent_weight_final=1e-39 is invalid: .* beyond float32",
        ),
    ],
)
def test_weights_the_mirror_descent_step_cannot_take_are_refused_at_construction(kwargs: dict, pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern):
        StaQ("MlpPolicy", "CartPole-v1", **{**FAST, **kwargs})


def test_large_but_computable_weights_are_accepted() -> None:
    StaQ("MlpPolicy", "CartPole-v1", **{**FAST, "kl_weight": 1e9})
    StaQ("MlpPolicy", "CartPole-v1", **{**FAST, "kl_weight": 0.0, "ent_weight_initial": 1e-6, "ent_weight_final": 1e-6})


def test_an_action_space_that_does_not_start_at_zero_is_refused_at_construction() -> None:
    env = gym.wrappers.TransformAction(gym.make("CartPole-v1"), lambda a: a - 1, gym.spaces.Discrete(2, start=1))
    with pytest.raises(UnsupportedSpaceError, match=r"Discrete\(2, start=1\) is invalid: StaQ indexes actions from 0"):
        StaQ("MlpPolicy", env, **FAST)


# -- data ------------------------------------------------------------------------------------------------------
class _Float64Beyond(gym.Env):
    """Declares a float32 Box, returns float64 observations; the 30th is beyond float32's range."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):  # type: ignore[no-untyped-def]
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2), {}

    def step(self, action):  # type: ignore[no-untyped-def]
        self.t += 1
        obs = np.array([1e39 if self.t == 30 else 0.0, 0.0], dtype=np.float64)
        return obs, 1.0, False, False, {}


class _RawVecEnv(DummyVecEnv):
    """A VecEnv that hands on observations as the env made them (as SubprocVecEnv does), not in the space's dtype."""

    def step_wait(self):  # type: ignore[no-untyped-def]
        results = [env.step(a) for env, a in zip(self.envs, self.actions, strict=True)]
        obs = np.stack([r[0] for r in results])
        return obs, np.array([r[1] for r in results]), np.zeros(len(results), bool), [{} for _ in results]


def test_float64_observations_beyond_float32_are_refused_as_they_would_be_stored() -> None:
    model = StaQ("MlpPolicy", _RawVecEnv([_Float64Beyond]), **FAST)
    with pytest.raises(ValueError, match=r"observation\[0, 0\]=inf is invalid: expected a finite observation"):
        model.learn(100)
    assert np.isfinite(model.replay_buffer.observations).all()


def test_a_ctrl_c_between_the_replay_add_and_the_rows_logits_leaves_the_row_stale(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    model = StaQ("MlpPolicy", "CartPole-v1", overlap_acting=False, overlap_targets=False, seed=0, **FAST)
    model.learn(300)
    buffer = model.replay_buffer
    original = type(buffer).add

    def add_then_interrupt(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        original(self, *args, **kwargs)
        raise KeyboardInterrupt  # after the add, before the logits of the row are submitted

    monkeypatch.setattr(type(buffer), "add", add_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        model.learn(10, reset_num_timesteps=False)
    monkeypatch.setattr(type(buffer), "add", original)
    row = buffer.newest_row
    assert row in buffer.stale_rows
    model._repair_rows()
    next_obs = th.as_tensor(buffer.next_observations[row])
    expected = model.policy.logits(next_obs)
    th.testing.assert_close(buffer.next_logits[row], expected)


def test_a_second_learn_at_the_same_time_is_refused_and_the_first_goes_on() -> None:
    model = StaQ("MlpPolicy", "CartPole-v1", seed=0, **FAST)
    started, release = threading.Event(), threading.Event()
    errors: list[BaseException] = []

    def first() -> None:
        from stable_baselines3.common.callbacks import BaseCallback

        class Hold(BaseCallback):
            def _on_step(self) -> bool:
                if self.num_timesteps == 60:
                    started.set()
                    release.wait(30)
                return True

        try:
            model.learn(200, callback=Hold())
        except BaseException as error:  # pragma: no cover - reported below
            errors.append(error)

    thread = threading.Thread(target=first)
    thread.start()
    assert started.wait(60)
    with pytest.raises(RuntimeError, match=r"StaQ\.learn\(\) is already running \(thread \d+\)"):
        model.learn(50)
    release.set()
    thread.join(60)
    assert not errors and model.num_timesteps == 200
    model.learn(50, reset_num_timesteps=False)  # free again once it returned
    assert model.num_timesteps == 250


def test_a_budget_that_never_updates_the_policy_warns() -> None:
    model = StaQ("MlpPolicy", "CartPole-v1", **{**FAST, "policy_update_interval": 5000})
    with pytest.warns(
        UserWarning, match=r"learn\(1500\) ends at step 1500, before the first policy update \(step 5050"
    ):
        model.learn(1500)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        StaQ("MlpPolicy", "CartPole-v1", **FAST).learn(200)  # an update at 150: no warning


# -- SB3's contract on loads ------------------------------------------------------------------------------------
def test_a_strict_load_with_a_missing_key_raises_a_runtime_error_and_changes_nothing() -> None:
    model = StaQ("MlpPolicy", "CartPole-v1", **FAST)
    state = model.policy.state_dict()
    before = {k: v.clone() for k, v in state.items()}
    partial = {k: v + 1 if k.startswith("q_net.") else v for k, v in state.items() if k != "q_net.q_net.0.weight"}
    for load in (lambda: model.policy.load_state_dict(partial), lambda: model.set_parameters({"policy": partial})):
        with pytest.raises(RuntimeError, match=r"missing \['q_net\.q_net\.0\.weight'\]") as raised:
            load()
        assert isinstance(raised.value, (StateDictError, ValueError))
        for key, value in model.policy.state_dict().items():
            assert th.equal(value, before[key]), key


def test_a_non_strict_load_takes_a_critic_alone() -> None:
    model = StaQ("MlpPolicy", "CartPole-v1", **FAST)
    critic = {k: v + 1 for k, v in model.policy.state_dict().items() if k.startswith("q_net.")}
    model.set_parameters({"policy": critic}, exact_match=False)
    for key, value in critic.items():
        assert th.equal(model.policy.state_dict()[key], value)
    assert len(model.actor) == 0


def test_mdqn_is_unchanged_by_the_loud_checks() -> None:
    MDQN("MlpPolicy", "CartPole-v1", learning_starts=10, buffer_size=100).learn(50)


# -- the benchmark ----------------------------------------------------------------------------------------------
def test_a_done_marker_of_the_wrong_shape_skips_that_job_only(tmp_path: Path) -> None:
    from benchmark import report
    from benchmark.grid import Job
    from benchmark.launchers import DONE, JOB_JSON, job_dir

    for seed, done in ((0, {"evaluations": 5}), (1, None)):
        job = Job.make("staq", "CartPole-v1", seed, 1000, 500, 2)
        directory = job_dir(tmp_path, job)
        (directory / "zoo").mkdir(parents=True)
        (directory / JOB_JSON).write_text(json.dumps({"job": job.identity()}))
        np.savez(directory / "zoo" / "evaluations.npz", timesteps=np.array([500, 1000]), results=np.ones((2, 2)))
        marker = done if done is not None else {"evaluations": "zoo/evaluations.npz"}
        (directory / DONE).write_text(json.dumps(marker))
    records, notes = report.load_run(tmp_path)
    assert [r.job.seed for r in records] == [1]
    assert any("is not a job marker (evaluations=5); job skipped" in note for note in notes)


def test_an_unknown_env_id_is_refused_up_front_naming_the_nearest(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from benchmark import run

    status = run.main(["--algos", "staq", "--envs", "Acrobat-v1", "--steps", "100", "--out", str(tmp_path / "r")])
    assert status == 2
    assert (
        "'Acrobat-v1' is not a registered environment id; the nearest registered ids: Acrobot-v1"
        in capsys.readouterr().err
    )
    assert not (tmp_path / "r" / "jobs").exists()


def test_every_job_records_the_machine_that_ran_it() -> None:
    from benchmark.launchers import machine_info

    info = machine_info()
    assert info["logical_cpus"] >= 1 and info["machine"] and info["python"]
    assert info["versions"]["torch"] == th.__version__.split("+")[0] or info["versions"]["torch"] == th.__version__
    assert isinstance(info["cpu"], str) or info["cpu"] is None


# -- from the review of the above --------------------------------------------------------------------------------
def test_learn_is_free_again_after_the_workers_last_pass_failed(monkeypatch: pytest.MonkeyPatch) -> None:
    from staq_sb3 import threads

    model = StaQ("MlpPolicy", "CartPole-v1", overlap_acting=True, overlap_targets=False, seed=0, **FAST)
    original = threads.next_state_logits
    calls = {"n": 0}

    def failing(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 70:  # the pass of the last step, joined by learn()'s own clean-up
            raise RuntimeError("the worker's pass failed")
        return original(*args, **kwargs)

    monkeypatch.setattr(threads, "next_state_logits", failing)
    with pytest.raises(RuntimeError, match="the worker's pass failed"):
        model.learn(70)
    monkeypatch.setattr(threads, "next_state_logits", original)
    model.learn(40, reset_num_timesteps=False)  # not "already running"
    assert model.num_timesteps == 110


def test_a_row_the_worker_is_writing_is_not_stale_unless_it_fails() -> None:
    model = StaQ("MlpPolicy", "CartPole-v1", **FAST)
    buffer = model.replay_buffer
    buffer.stale_rows.add(0)  # as _store_transition marks it before the add
    buffer.begin_row(0)
    assert 0 not in buffer.stale_rows  # train()'s repair does not wait for the worker's row
    buffer.fail_row(0, RuntimeError("interrupted"))
    assert 0 in buffer.stale_rows


def test_the_no_update_warning_names_the_callers_line_and_counts_the_last_rollout() -> None:
    from stable_baselines3.common.env_util import make_vec_env

    model = StaQ("MlpPolicy", "CartPole-v1", **{**FAST, "policy_update_interval": 5000})
    with pytest.warns(UserWarning, match="before the first policy update") as caught:
        model.learn(100)
    assert caught[0].filename == __file__
    four = StaQ("MlpPolicy", make_vec_env("CartPole-v1", n_envs=4), **FAST)  # 149 steps end at 152 >= 150
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        four.learn(149)
    assert four._n_policy_updates == 1


def test_an_unused_initial_entropy_weight_is_not_checked() -> None:
    StaQ("MlpPolicy", "CartPole-v1", **{**FAST, "ent_decay_steps": 0, "ent_weight_initial": 1e-39, "kl_weight": 0.0})
