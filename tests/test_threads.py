"""Threads of StaQ's worker and main thread (staq_sb3/threads.py), under the settings users run.

Thread settings do not reset inside a process, so each case runs in a fresh interpreter.
"""

import json
import os
import signal
import subprocess
import sys

import pytest
import torch as th

from staq_sb3.threads import available_cores

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Learns with a full stack of M=300 (a smaller one keeps the worker's products below the sizes where
# MKL and OpenMP start a team) and reports: the OS threads the process gained during learn(), the intra-op threads of the worker
# and of the main thread while learning, and the main thread's count after learn().
_PROBE = """
import json, os, sys, torch as th
{setup}
from stable_baselines3.common.callbacks import BaseCallback
from staq_sb3 import StaQ

def tasks():
    return len(os.listdir("/proc/self/task"))

class Probe(BaseCallback):
    def _on_step(self):
        if self.n_calls == 300:
            worker = self.model._acting.worker.submit(th.get_num_threads).result()
            self.seen = dict(main_inside=th.get_num_threads(), worker=worker)
        return True

model = StaQ("MlpPolicy", "CartPole-v1", learning_starts=100, batch_size=64, buffer_size=2000,
             policy_update_interval=200, memory_size=300, policy_kwargs=dict(net_arch=[256, 256]),
             overlap_acting=True, overlap_targets=True, seed=0, device="cpu")
for _ in range(300):
    model.actor.push(model.q_net, 1 / 300)
x = th.randn(256, 256)
for _ in range(10):  # the main thread's own OpenMP/MKL threads exist before learn()
    th.nn.functional.relu(x @ x).sum()
before, main_before = tasks(), th.get_num_threads()
probe = Probe()
model.learn(400, callback=probe)
print(json.dumps(dict(new_threads=tasks() - before, main_before=main_before, main_after=th.get_num_threads(), **probe.seen)))
"""

SETTINGS = {
    "default": ({}, ""),
    "set_num_threads_1": ({}, "th.set_num_threads(1)"),
    "omp_num_threads_1": ({"OMP_NUM_THREADS": "1"}, ""),
}


def probe(setting: str) -> dict[str, int]:
    env_vars, setup = SETTINGS[setting]
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")} | env_vars
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run(
        [sys.executable, "-c", _PROBE.format(setup=setup)], capture_output=True, text=True, env=env, timeout=300
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("setting", sorted(SETTINGS))
def test_worker_and_main_thread_never_oversubscribe_the_cores(setting):
    seen = probe(setting)
    # the worker computes with one thread, and only the worker itself is a new OS thread: no OpenMP
    # team of its own (before the fix, torch.set_num_threads(1) in the main thread left the worker's
    # MKL products two-threaded, with a team spinning beside it)
    assert seen["worker"] == 1
    assert seen["new_threads"] == 1, seen
    # the main thread's intra-op threads leave the worker a core, and come back after learn()
    assert seen["main_inside"] == max(1, min(seen["main_before"], available_cores() - 1)), seen
    assert seen["main_after"] == seen["main_before"], seen


def test_worker_runs_jobs_in_submission_order_on_one_single_threaded_thread() -> None:
    import copy
    import pickle
    import threading

    from staq_sb3.threads import Worker

    worker = Worker()
    assert not worker.started
    seen: list[int] = []
    futures = [worker.submit(lambda k=k: seen.append(k) or threading.current_thread().name) for k in range(20)]
    names = {f.result() for f in futures}
    assert seen == list(range(20)) and len(names) == 1 and next(iter(names)).startswith("staq-worker")
    assert worker.submit(th.get_num_threads).result() == 1 and worker.started
    for clone in (copy.deepcopy(worker), pickle.loads(pickle.dumps(worker))):
        assert not clone.started and clone.submit(lambda: 7).result() == 7


def test_auto_overlap_follows_the_tuner_and_only_on_a_cpu_with_two_cores(monkeypatch: pytest.MonkeyPatch) -> None:
    from staq_sb3 import threads

    cpu, cuda = th.device("cpu"), th.device("cuda")
    tuner = threads.OverlapTuner()
    monkeypatch.setattr(threads, "available_cores", lambda: 2)
    assert not threads.overlap_enabled(None, cpu, tuner)  # off until timing says otherwise
    tuner.enabled = True
    assert threads.overlap_enabled(None, cpu, tuner) and not threads.overlap_enabled(None, cuda, tuner)
    assert threads.overlap_enabled(True, cuda) and not threads.overlap_enabled(False, cpu, tuner)
    monkeypatch.setattr(threads, "available_cores", lambda: 1)
    assert not threads.overlap_enabled(None, cpu, tuner)


class FakeClock:
    """Steps take ``cost[mode]`` seconds, the mode being what the tuner asks for at each step."""

    def __init__(self, tuner, cost: dict[bool, float]) -> None:
        self.now, self.tuner, self.cost = 0.0, tuner, cost

    def __call__(self) -> float:
        return self.now

    def run(self, steps: int, stack_size: int, capacity: int = 300) -> None:
        for _ in range(steps):
            self.now += self.cost[self.tuner.mode()]
            self.tuner.step(stack_size, capacity)


@pytest.mark.parametrize(("on", "off", "expected"), [(0.8, 1.0, True), (1.0, 0.8, False), (0.99, 1.0, False)])
def test_the_tuner_keeps_the_worker_only_where_it_is_faster(on, off, expected) -> None:
    from staq_sb3.threads import OverlapTuner

    tuner = OverlapTuner()
    clock = FakeClock(tuner, {True: on, False: off})
    tuner._clock = clock
    clock.run(10, stack_size=0)  # learning has not started: nothing is timed
    assert not tuner.measuring and not tuner.decisions
    clock.run(4 * tuner.window + 1, stack_size=1)
    assert tuner.decisions == [(1, expected, pytest.approx(on), pytest.approx(off))]
    assert tuner.mode() == expected and not tuner.measuring


def test_the_tuner_keeps_the_worker_only_if_every_window_with_it_was_faster() -> None:
    """Windows with the worker 0.80 and 1.00 s a step, without 0.95 and 1.05: on average 10% faster, but one
    window with it was slower than one without (noise as large as the gain): off."""
    from staq_sb3.threads import OverlapTuner

    for costs, expected in (([0.80, 0.95, 1.00, 1.05], False), ([0.80, 0.95, 0.90, 1.05], True)):
        tuner = OverlapTuner()
        clock = FakeClock(tuner, {})
        tuner._clock = clock
        for i, cost in enumerate(costs):  # the windows' order: with, without, with, without
            clock.cost = {True: cost, False: cost}
            clock.run(tuner.window + (1 if i == 0 else 0), stack_size=1)  # the first step starts the timing
        assert [d[1] for d in tuner.decisions] == [expected], costs


def test_the_tuner_decides_again_as_the_stack_grows_and_once_full() -> None:
    from staq_sb3.threads import OverlapTuner

    tuner = OverlapTuner()
    clock = FakeClock(tuner, {True: 1.0, False: 0.5})
    tuner._clock = clock
    for size in (1, 2, 3, 4, 10, 16, 64, 256, 299, 300, 300):
        clock.run(4 * tuner.window + 2, stack_size=size)
        if size == 3:
            clock.cost = {True: 0.5, False: 1.0}  # from here on the worker pays
    assert [d[0] for d in tuner.decisions] == [1, 4, 16, 64, 256, 300]
    assert [d[1] for d in tuner.decisions] == [False, True, True, True, True, True]


def test_a_window_with_a_policy_update_is_timed_again() -> None:
    from staq_sb3.threads import OverlapTuner

    tuner = OverlapTuner()
    clock = FakeClock(tuner, {True: 0.8, False: 1.0})
    tuner._clock = clock
    clock.run(tuner.window // 2, stack_size=1)
    clock.now += 1000.0  # a policy update in the first window (worker on) ...
    tuner.interrupt()  # ... which StaQ reports
    clock.run(4 * tuner.window, stack_size=1)
    assert tuner.decisions[0][1] is True and tuner.decisions[0][2] == pytest.approx(0.8)


def test_auto_overlap_decides_during_learn_and_changes_nothing_computed() -> None:
    """A run with the worker's auto setting is the run without a worker, step for step."""
    from staq_sb3 import StaQ, threads

    if not threads.overlap_possible(th.device("cpu")):
        pytest.skip("one core: no worker thread to decide on")
    settings = dict(
        learning_starts=50, batch_size=16, buffer_size=2000, policy_update_interval=100, memory_size=4, seed=1
    )
    auto = StaQ("MlpPolicy", "CartPole-v1", policy_kwargs=dict(net_arch=[16]), device="cpu", **settings)
    auto._tuner.window = 20
    auto.learn(700)
    assert [d[0] for d in auto._tuner.decisions][:2] == [1, 4]
    off = StaQ(
        "MlpPolicy", "CartPole-v1", policy_kwargs=dict(net_arch=[16]), device="cpu", overlap_acting=False,
        overlap_targets=False, **settings,
    )  # fmt: skip
    off.learn(700)
    a, b = auto.policy.state_dict(), off.policy.state_dict()
    assert all(th.equal(a[k], b[k]) for k in a)
    assert th.equal(auto.replay_buffer.next_logits, off.replay_buffer.next_logits)


def test_a_deferred_interrupt_reaches_python_handlers_after_the_block(ctrl_c_raises) -> None:
    """SIGINT inside ``deferred_interrupts`` lets the block finish, then goes to the handler that was in place
    (Python's raises ``KeyboardInterrupt``; another is called once), which is put back."""
    from staq_sb3.threads import deferred_interrupts

    finished = []
    with pytest.raises(KeyboardInterrupt):
        with deferred_interrupts():
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)
            finished.append(True)
    assert finished == [True] and signal.getsignal(signal.SIGINT) is signal.default_int_handler

    calls = []
    handler = lambda signum, frame: calls.append(signum)  # noqa: E731
    signal.signal(signal.SIGINT, handler)
    with deferred_interrupts():
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGINT)
        assert calls == []
    assert calls == [signal.SIGINT] and signal.getsignal(signal.SIGINT) is handler  # once, however many came
    with deferred_interrupts():
        pass
    assert calls == [signal.SIGINT]


@pytest.mark.parametrize("disposition", ["SIG_DFL", "SIG_IGN"])
def test_a_deferred_interrupt_keeps_the_default_and_the_ignored_disposition(disposition) -> None:
    """With SIGINT at ``SIG_DFL`` the process ends by it after the block (not inside, not never); with
    ``SIG_IGN`` it goes on."""
    script = f"""
import os, signal, sys
from staq_sb3.threads import deferred_interrupts
signal.signal(signal.SIGINT, signal.{disposition})
with deferred_interrupts():
    os.kill(os.getpid(), signal.SIGINT)
    print("block finished", flush=True)
print("after the block", signal.getsignal(signal.SIGINT) is signal.{disposition}, flush=True)
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=120)
    if disposition == "SIG_DFL":
        assert done.returncode == -signal.SIGINT and done.stdout == "block finished\n", done
    else:
        assert done.returncode == 0 and done.stdout == "block finished\nafter the block True\n", done
