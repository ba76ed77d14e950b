"""Threads of StaQ's worker and main thread (staq_sb3/threads.py), under the settings users run.

Thread settings do not reset inside a process, so each case runs in a fresh interpreter.
"""

import json
import os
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


def test_overlap_is_on_by_default_only_on_a_cpu_with_two_cores(monkeypatch: pytest.MonkeyPatch) -> None:
    from staq_sb3 import threads

    cpu, cuda = th.device("cpu"), th.device("cuda")
    monkeypatch.setattr(threads, "available_cores", lambda: 2)
    assert threads.overlap_enabled(None, cpu) and not threads.overlap_enabled(None, cuda)
    assert threads.overlap_enabled(True, cuda) and not threads.overlap_enabled(False, cpu)
    monkeypatch.setattr(threads, "available_cores", lambda: 1)
    assert not threads.overlap_enabled(None, cpu)
