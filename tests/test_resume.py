"""Tests of staq_sb3.resume: a learn() stopped at any step and resumed from a checkpoint is the uninterrupted run.

Each case trains the same configuration three times in this process: uninterrupted (A), stopped by a real SIGTERM
(B), and B again from its checkpoint folder (B'). B' must end with A's evaluations, A's CSV training log (every
column but wall-clock time), A's networks and optimiser, and A's replay buffer, bit for bit.
"""

from __future__ import annotations

import os
import shutil
import signal
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch as th
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import SubprocVecEnv

from staq_sb3 import MDQN, StaQ
from staq_sb3.resume import (
    Preempted,
    ResumableCheckpoint,
    UncapturableState,
    capture_vec_env,
    latest_checkpoint,
    list_checkpoints,
    read_meta,
)

STEPS = 2_000
EVAL_FREQ = 400
STAQ = dict(
    learning_starts=200,
    policy_update_interval=300,
    memory_size=4,
    batch_size=32,
    buffer_size=5_000,
    ent_decay_steps=1_000,
    target_update_interval=50,
    policy_kwargs=dict(net_arch=[32, 32]),
)
DQN_LIKE = dict(
    learning_starts=200,
    batch_size=32,
    buffer_size=5_000,
    target_update_interval=100,
    exploration_fraction=0.3,
    policy_kwargs=dict(net_arch=[32, 32]),
)


class _SignalAt(BaseCallback):
    """Sends this process SIGTERM after environment step ``STOP["step"]`` (held in a module dict, not in the
    callback: a checkpoint restores a callback's data attributes)."""

    def _on_step(self) -> bool:
        if self.num_timesteps == STOP["step"]:
            signal.raise_signal(signal.SIGTERM)
        return True


STOP: dict[str, Any] = {"step": None, "update": None}


@pytest.fixture
def signal_in_policy_update(monkeypatch: pytest.MonkeyPatch) -> None:
    """SIGTERM arrives inside StaQ's policy update number ``STOP["update"]`` (before its commit)."""
    original = StaQ._policy_update

    def update(self: StaQ) -> None:
        if self._n_policy_updates == STOP["update"]:
            signal.raise_signal(signal.SIGTERM)
        original(self)

    monkeypatch.setattr(StaQ, "_policy_update", update)


@pytest.fixture(autouse=True)
def _reset_stop() -> Any:
    STOP.update(step=None, update=None)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    for s, handler in handlers.items():
        signal.signal(s, handler)


def _make(algo: str, env_id: str, folder: Path, overlap: bool | None = False, **checkpoint: Any) -> tuple[Any, list]:
    env = make_vec_env(env_id, n_envs=1, seed=3)
    evaluation = EvalCallback(
        make_vec_env(env_id, n_envs=1, seed=100),
        eval_freq=EVAL_FREQ,
        n_eval_episodes=2,
        log_path=str(folder / "eval"),
        verbose=0,
    )
    if algo == "staq":
        model: Any = StaQ("MlpPolicy", env, overlap_acting=overlap, overlap_targets=overlap, seed=3, **STAQ)
    else:
        model = {"dqn": DQN, "mdqn": MDQN}[algo]("MlpPolicy", env, seed=3, **DQN_LIKE)
    model.set_logger(configure(str(folder / "log"), ["csv"]))
    options = {"every_steps": 700, "every_seconds": 0, "verbose": 0, **checkpoint}
    return model, [ResumableCheckpoint(folder / "checkpoints", **options), evaluation, _SignalAt()]


def _learn(algo: str, env_id: str, folder: Path, overlap: bool | None = False) -> tuple[Any, EvalCallback] | None:
    model, callbacks = _make(algo, env_id, folder, overlap)
    try:
        model.learn(STEPS, callback=callbacks, log_interval=1)
    except Preempted:
        return None
    return model, callbacks[1]


def _assert_same_run(a: tuple[Any, EvalCallback], b: tuple[Any, EvalCallback], fa: Path, fb: Path) -> None:
    (model_a, eval_a), (model_b, eval_b) = a, b
    assert len(eval_a.evaluations_results) == STEPS // EVAL_FREQ
    assert eval_b.evaluations_timesteps == eval_a.evaluations_timesteps
    assert eval_b.evaluations_results == eval_a.evaluations_results
    saved_a, saved_b = np.load(fa / "eval" / "evaluations.npz"), np.load(fb / "eval" / "evaluations.npz")
    for key in ("timesteps", "results", "ep_lengths"):
        np.testing.assert_array_equal(saved_b[key], saved_a[key])
    log_a, log_b = pd.read_csv(fa / "log" / "progress.csv"), pd.read_csv(fb / "log" / "progress.csv")
    columns = [c for c in log_a.columns if c not in ("time/fps", "time/time_elapsed")]
    assert len(log_a) >= 5
    pd.testing.assert_frame_equal(log_b[columns], log_a[columns])
    state_a, state_b = model_a.policy.state_dict(), model_b.policy.state_dict()
    assert state_a.keys() == state_b.keys()
    for key in state_a:
        assert th.equal(state_a[key], state_b[key]), key
    adam_a, adam_b = model_a.policy.optimizer.state_dict(), model_b.policy.optimizer.state_dict()
    for index, entries in adam_a["state"].items():
        for name, value in entries.items():
            assert th.equal(value, adam_b["state"][index][name]), (index, name)
    buffer_a, buffer_b = model_a.replay_buffer, model_b.replay_buffer
    assert (buffer_a.pos, buffer_a.full) == (buffer_b.pos, buffer_b.full)
    np.testing.assert_array_equal(buffer_a.observations, buffer_b.observations)
    np.testing.assert_array_equal(buffer_a.actions, buffer_b.actions)
    if hasattr(buffer_a, "next_logits"):
        assert th.equal(buffer_a.next_logits, buffer_b.next_logits)
    assert model_b.num_timesteps == model_a.num_timesteps == STEPS


@pytest.mark.parametrize(
    ("algo", "env_id", "overlap", "stop"),
    [
        pytest.param("staq", "CartPole-v1", False, "step", marks=pytest.mark.slow),
        ("staq", "CartPole-v1", True, "step"),
        ("staq", "Acrobot-v1", False, "update"),
        pytest.param("staq", "Acrobot-v1", True, "update", marks=pytest.mark.slow),
        ("staq", "DiscreteHopper-v4", True, "step"),
        pytest.param("mdqn", "Acrobot-v1", None, "step", marks=pytest.mark.slow),
        ("dqn", "CartPole-v1", None, "lost"),
    ],
)
def test_a_stopped_run_resumed_is_the_uninterrupted_run(
    tmp_path: Path, signal_in_policy_update: None, algo: str, env_id: str, overlap: bool | None, stop: str
) -> None:
    """'step': SIGTERM after an arbitrary step (1,234: not a checkpoint step, not a policy update's);
    'update': SIGTERM inside a policy update; 'lost': the newest checkpoint is gone (a kill -9 between
    checkpoints): the run resumes from the one before and still ends as the uninterrupted run."""
    a = _learn(algo, env_id, tmp_path / "a", overlap)
    assert a is not None
    STOP.update(step=1_234) if stop in ("step", "lost") else STOP.update(update=2)
    assert _learn(algo, env_id, tmp_path / "b", overlap) is None
    written = list_checkpoints(tmp_path / "b" / "checkpoints")
    steps = [read_meta(c)["num_timesteps"] for c in written]
    if stop == "update":  # the third update (two made before it) completes first: the step it ends, 200 + 3 * 300
        assert steps[-1] == 1_100
    else:  # at the end of the rollout the signal came in (DQN's collect every 4 steps)
        assert steps[0] == 700 and 1_234 <= steps[1] < 1_234 + 4
    if stop == "lost":
        shutil.rmtree(written[-1])
    STOP.update(step=None, update=None)
    b = _learn(algo, env_id, tmp_path / "b", overlap)
    assert b is not None
    _assert_same_run(a, b, tmp_path / "a", tmp_path / "b")


def test_checkpoints_are_kept_atomically_and_only_the_newest(tmp_path: Path) -> None:
    model, callbacks = _make("staq", "CartPole-v1", tmp_path, keep=2, every_steps=500)
    model.learn(STEPS, callback=callbacks)
    folder = tmp_path / "checkpoints"
    assert [read_meta(c)["num_timesteps"] for c in list_checkpoints(folder)] == [1_000, 1_500]  # none at the end
    assert not [p for p in folder.iterdir() if p.name.startswith(".tmp-")]
    meta = read_meta(latest_checkpoint(folder))
    assert meta["algorithm"] == "StaQ" and meta["bytes"] > 0
    assert meta["bytes"] == sum(f.stat().st_size for f in latest_checkpoint(folder).iterdir() if f.name != "meta.json")


def test_a_finished_run_saved_on_end_resumes_to_nothing_left(tmp_path: Path) -> None:
    model, callbacks = _make("staq", "CartPole-v1", tmp_path, save_on_end=True, every_steps=0)
    model.learn(1_000, callback=callbacks)
    assert read_meta(latest_checkpoint(tmp_path / "checkpoints"))["num_timesteps"] == 1_000
    again, callbacks = _make("staq", "CartPole-v1", tmp_path, save_on_end=True, every_steps=0)
    again.learn(1_000, callback=callbacks)
    assert again.num_timesteps == 1_000
    for key, value in model.policy.state_dict().items():
        assert th.equal(value, again.policy.state_dict()[key])


def test_a_resume_under_another_configuration_is_refused(tmp_path: Path) -> None:
    STOP.update(step=500)
    model, callbacks = _make("staq", "CartPole-v1", tmp_path)
    with pytest.raises(Preempted) as stopped:
        model.learn(STEPS, callback=callbacks)
    assert stopped.value.code == 128 + signal.SIGTERM and stopped.value.num_timesteps == 500
    STOP.update(step=None)
    env = make_vec_env("CartPole-v1", n_envs=1, seed=3)
    other = StaQ("MlpPolicy", env, seed=3, **{**STAQ, "kl_weight": 5.0})
    with pytest.raises(ValueError, match=r"another configuration: kl_weight=5\.0 \(the checkpoint's: 20\.0\)\. Resume"):
        other.learn(STEPS, callback=[ResumableCheckpoint(tmp_path / "checkpoints", verbose=0), *callbacks[1:]])


def test_a_resume_with_other_callbacks_is_refused(tmp_path: Path) -> None:
    STOP.update(step=500)
    model, callbacks = _make("staq", "CartPole-v1", tmp_path)
    with pytest.raises(Preempted):
        model.learn(STEPS, callback=callbacks)
    model, callbacks = _make("staq", "CartPole-v1", tmp_path)
    with pytest.raises(ValueError, match="callbacks of this learn"):
        model.learn(STEPS, callback=callbacks[:2])


def test_on_policy_algorithms_and_subprocess_envs_are_refused(tmp_path: Path) -> None:
    ppo = PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=32)
    with pytest.raises(TypeError, match="off-policy"):
        ppo.learn(64, callback=ResumableCheckpoint(tmp_path / "p"))
    venv = SubprocVecEnv([lambda: gym.make("CartPole-v1")] * 2)
    try:
        with pytest.raises(UncapturableState, match="SubprocVecEnv.*DummyVecEnv"):
            capture_vec_env(venv, "training env")
    finally:
        venv.close()


def test_an_env_whose_state_cannot_be_copied_is_named_or_reset_on_request(tmp_path: Path) -> None:
    class Opaque(gym.Wrapper):
        def __init__(self, env: gym.Env) -> None:
            super().__init__(env)
            self.handle = _Uncopyable()

    venv = make_vec_env("CartPole-v1", n_envs=1, seed=0, wrapper_class=Opaque)
    venv.reset()
    with pytest.raises(UncapturableState, match=r"envs\[0\]\[Opaque\]\.handle .*env_state='reset'"):
        capture_vec_env(venv, "training env")
    assert capture_vec_env(venv, "training env", env_state="reset")["envs"][0]["reset"]

    model = DQN("MlpPolicy", venv, seed=0, **DQN_LIKE)
    STOP.update(step=300)
    options = dict(every_steps=0, every_seconds=0, verbose=0, env_state="reset")
    with pytest.raises(Preempted):
        model.learn(600, callback=[ResumableCheckpoint(tmp_path / "c", **options), _SignalAt()])
    STOP.update(step=None)
    venv = make_vec_env("CartPole-v1", n_envs=1, seed=0, wrapper_class=Opaque)
    model = DQN("MlpPolicy", venv, seed=0, **DQN_LIKE)
    model.learn(600, callback=[ResumableCheckpoint(tmp_path / "c", **options), _SignalAt()])
    assert model.num_timesteps == 600


class _Uncopyable:
    def __deepcopy__(self, memo: dict) -> Any:
        raise TypeError("this handle cannot be copied")


def test_mujoco_state_round_trips_exactly() -> None:
    venv = make_vec_env("DiscreteHopper-v4", n_envs=1, seed=0)
    venv.reset()
    for _ in range(5):
        venv.step(np.array([venv.action_space.sample()]))
    saved = capture_vec_env(venv, "env")
    ahead = [venv.step(np.array([a]))[0] for a in (1, 2, 3, 4)]
    for _ in range(7):
        venv.step(np.array([0]))
    from staq_sb3.resume import restore_vec_env

    restore_vec_env(venv, saved, "env")
    again = [venv.step(np.array([a]))[0] for a in (1, 2, 3, 4)]
    for x, y in zip(ahead, again, strict=True):
        np.testing.assert_array_equal(x, y)


def test_monitor_files_keep_their_rows_up_to_the_checkpoint(tmp_path: Path) -> None:
    def run() -> None:
        env = make_vec_env("CartPole-v1", n_envs=1, seed=3, monitor_dir=str(tmp_path / "monitor"))
        model = DQN("MlpPolicy", env, seed=3, **DQN_LIKE)
        model.learn(1_500, callback=[ResumableCheckpoint(tmp_path / "c", every_steps=0, verbose=0), _SignalAt()])

    STOP.update(step=1_000)
    with pytest.raises(Preempted):
        run()
    before = (tmp_path / "monitor" / "0.monitor.csv").read_text().splitlines()
    STOP.update(step=None)
    run()
    after = (tmp_path / "monitor" / "0.monitor.csv").read_text().splitlines()
    assert len(before) > 20 and after[: len(before)] == before and len(after) > len(before)


@pytest.mark.parametrize("bad", [dict(every_steps=-1), dict(every_seconds="10"), dict(keep=0), dict(env_state="x")])
def test_bad_arguments_are_refused_by_name(tmp_path: Path, bad: dict[str, Any]) -> None:
    with pytest.raises(ValueError, match=f"{next(iter(bad))}="):
        ResumableCheckpoint(tmp_path, **bad)


def test_stdout_of_a_job_is_rewound_to_the_checkpoint(tmp_path: Path) -> None:
    """A job's log (standard output to a regular file): the resumed process cuts what the stopped one printed
    after its checkpoint, and what it printed before training began, so the log reads as the uninterrupted run's."""
    import subprocess
    import sys

    script = tmp_path / "job.py"
    script.write_text(
        "import signal, sys\n"
        "from stable_baselines3 import DQN\n"
        "from stable_baselines3.common.callbacks import BaseCallback\n"
        "from staq_sb3.resume import ResumableCheckpoint\n"
        "stop = int(sys.argv[1])\n"
        "class Stop(BaseCallback):\n"
        "    def _on_step(self):\n"
        "        if self.num_timesteps == stop: signal.raise_signal(signal.SIGTERM)\n"
        "        return True\n"
        "print('banner of this process', flush=True)\n"
        f"model = DQN('MlpPolicy', 'CartPole-v1', seed=1, verbose=1, **{DQN_LIKE!r})\n"
        "cb = ResumableCheckpoint('ckpt', every_steps=400, every_seconds=0, rewind_stdout=True, verbose=0)\n"
        "model.learn(1200, callback=[cb, Stop()], log_interval=4)\n"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.getcwd()}

    def run(stop: int, log: Path, mode: str = "wb") -> int:
        with open(log, mode) as out:
            return subprocess.run(
                [sys.executable, str(script), str(stop)], cwd=tmp_path, stdout=out, env=env
            ).returncode

    assert run(-1, tmp_path / "whole.log") == 0
    shutil.rmtree(tmp_path / "ckpt")
    assert run(1_000, tmp_path / "job.log") == 128 + signal.SIGTERM
    assert run(-1, tmp_path / "job.log", "ab") == 0

    def masked(path: Path) -> list[str]:
        return [line for line in path.read_text().splitlines() if "fps" not in line and "time_elapsed" not in line]

    assert masked(tmp_path / "job.log") == masked(tmp_path / "whole.log")
    assert (tmp_path / "job.log").read_text().count("banner of this process") == 1


# -- what the review of the first version found --------------------------------------------------------------
def _wrapped_dqn(folder: Path, **checkpoint: Any) -> tuple[Any, list]:
    from stable_baselines3.common.vec_env import VecFrameStack, VecNormalize

    env = VecNormalize(VecFrameStack(make_vec_env("CartPole-v1", n_envs=1, seed=3), n_stack=2))
    evaluation = EvalCallback(
        VecNormalize(VecFrameStack(make_vec_env("CartPole-v1", n_envs=1, seed=100), n_stack=2), training=False),
        eval_freq=EVAL_FREQ,
        n_eval_episodes=2,
        log_path=str(folder / "eval"),
        verbose=0,
    )
    model = DQN("MlpPolicy", env, seed=3, **DQN_LIKE)
    model.set_logger(configure(str(folder / "log"), ["csv"]))
    options = {"every_steps": 700, "every_seconds": 0, "verbose": 0, **checkpoint}
    return model, [ResumableCheckpoint(folder / "checkpoints", **options), evaluation, _SignalAt()]


def test_vec_env_wrappers_are_checkpointed_and_resume_exactly(tmp_path: Path) -> None:
    """VecNormalize (moving statistics) over VecFrameStack, for training and evaluation (as SB3 orders them)."""
    runs = []
    for folder, stop in (("a", None), ("b", 1_234), ("b", None)):
        STOP.update(step=stop)
        model, callbacks = _wrapped_dqn(tmp_path / folder)
        try:
            model.learn(STEPS, callback=callbacks, log_interval=1)
        except Preempted:
            continue
        runs.append((model, callbacks[1]))
    _assert_same_run(runs[0], runs[1], tmp_path / "a", tmp_path / "b")
    norm_a, norm_b = runs[0][0].get_vec_normalize_env(), runs[1][0].get_vec_normalize_env()
    np.testing.assert_array_equal(norm_a.obs_rms.mean, norm_b.obs_rms.mean)


def test_a_resume_after_the_last_evaluation_still_writes_the_evaluations(tmp_path: Path) -> None:
    """RL-Zoo gives the resumed process a new folder: the evaluations are written there at the resume, even when
    no evaluation falls due after it."""
    STOP.update(step=1_234)
    model, callbacks = _make("staq", "CartPole-v1", tmp_path)
    with pytest.raises(Preempted):
        model.learn(1_300, callback=callbacks)
    STOP.update(step=None)
    model, callbacks = _make("staq", "CartPole-v1", tmp_path)
    callbacks[1].log_path = str(tmp_path / "new-folder" / "evaluations")
    model.learn(1_300, callback=callbacks)
    saved = np.load(tmp_path / "new-folder" / "evaluations.npz")
    assert saved["timesteps"].tolist() == [400, 800, 1_200]


def test_a_signal_at_the_last_step_writes_a_final_checkpoint_and_stops(tmp_path: Path) -> None:
    STOP.update(step=1_000)
    model, callbacks = _make("staq", "CartPole-v1", tmp_path)
    with pytest.raises(Preempted) as stopped:
        model.learn(1_000, callback=callbacks)
    assert stopped.value.num_timesteps == 1_000
    assert read_meta(latest_checkpoint(tmp_path / "checkpoints"))["num_timesteps"] == 1_000
    STOP.update(step=None)
    again, callbacks = _make("staq", "CartPole-v1", tmp_path)
    again.learn(1_000, callback=callbacks)  # nothing left to run
    assert again.num_timesteps == 1_000 and len(callbacks[1].evaluations_timesteps) == 2


def test_a_damaged_newest_checkpoint_falls_back_to_the_one_before(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    STOP.update(step=1_234)
    model, callbacks = _make("staq", "CartPole-v1", tmp_path)
    with pytest.raises(Preempted):
        model.learn(STEPS, callback=callbacks)
    newest = latest_checkpoint(tmp_path / "checkpoints")
    (newest / "state.pkl").write_bytes((newest / "state.pkl").read_bytes()[:100])  # truncated
    (tmp_path / "checkpoints" / ".tmp-killed").mkdir()  # a write that was killed
    STOP.update(step=None)
    model, callbacks = _make("staq", "CartPole-v1", tmp_path)
    model.learn(STEPS, callback=callbacks)
    assert callbacks[0].resumed_from.name == "step-000000000700"
    assert "state.pkl is not the file written" in capsys.readouterr().err
    assert not (tmp_path / "checkpoints" / ".tmp-killed").exists()


def test_one_callback_serves_two_learns_and_signals_after_learn_act_as_usual(tmp_path: Path) -> None:
    STOP.update(step=500)
    model, callbacks = _make("staq", "CartPole-v1", tmp_path)
    with pytest.raises(Preempted):
        model.learn(STEPS, callback=callbacks)
    STOP.update(step=None)
    model.learn(1_000, callback=callbacks)  # the same callback: resumes at 500, no stale signal
    assert model.num_timesteps == 1_000
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the latch is gone after learn()
    with pytest.raises(KeyboardInterrupt):
        signal.raise_signal(signal.SIGINT)


def test_the_runner_refuses_a_resume_with_other_threads() -> None:
    from benchmark.launchers import _resume_refusal

    source = {"commit": "a" * 40, "dirty": False}
    record = {"source": source, "conf_sha256": "x", "command": ["python", "--num-threads", "1"]}
    assert _resume_refusal(record, source, "x", ["python", "--num-threads", "1"]) is None
    assert "--num-threads 1, this runner gives 2" in _resume_refusal(
        record, source, "x", ["python", "--num-threads", "2"]
    )
    assert "configuration file changed" in _resume_refusal(record, source, "y", ["python", "--num-threads", "1"])
