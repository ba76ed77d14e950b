"""Tests of benchmark jobs that resume: a real RL-Zoo StaQ job stopped (SIGTERM from its runner, or kill -9) and
run again ends with the uninterrupted job's evaluations and printed training log."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from benchmark import launchers
from benchmark.grid import CheckpointPolicy, Job
from benchmark.launchers import DONE, FAILED, ExecContext, execute_job, job_dir, latest_job_checkpoint

pytestmark = pytest.mark.xdist_group("zoo-resume")

JOB = Job.make(
    "staq",
    "CartPole-v1",
    seed=0,
    steps=2_500,
    eval_freq=500,
    eval_episodes=2,
    hyperparams={
        "learning_starts": "200",
        "policy_update_interval": "300",
        "memory_size": "4",
        "buffer_size": "5000",
        "policy_kwargs": "dict(net_arch=[32, 32])",
        "overlap_acting": "False",  # the auto setting logs its timed decisions (train/overlap), which differ
        "overlap_targets": "False",
    },
)
CLEAN = {"commit": "0123456789abcdef0123456789abcdef01234567", "dirty": False}


@pytest.fixture
def ctx(monkeypatch: pytest.MonkeyPatch) -> ExecContext:
    """Jobs that checkpoint every 600 steps, run by code that counts as one clean commit."""
    monkeypatch.setattr(launchers, "source_version", lambda root=None: dict(CLEAN))
    return ExecContext(entry_point="staq_sb3.zoo", checkpoint=CheckpointPolicy(every_steps=600, every_seconds=0))


def _stop_after_a_checkpoint(run_dir: Path, ctx: ExecContext, how: str) -> launchers.Outcome:
    """Run the job and stop it once it wrote a checkpoint past step 1,200: the runner cancels it (SIGTERM to the
    zoo process, which writes one more) or the zoo process is killed with SIGKILL."""
    cancel = threading.Event()
    result: list[launchers.Outcome] = []
    worker = threading.Thread(target=lambda: result.append(execute_job(JOB, run_dir, ctx, cancel)))
    worker.start()
    directory = job_dir(run_dir.resolve(), JOB)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and worker.is_alive():
        latest = latest_job_checkpoint(directory)
        if latest is not None and latest[1] >= 1_200:
            break
        time.sleep(0.05)
    assert worker.is_alive(), "the job ended before it could be stopped"
    if how == "sigterm":
        cancel.set()
    else:
        note = json.loads((directory / "job.lock").read_text())
        os.kill(int(note["pid"]), signal.SIGKILL)
    worker.join(240)
    return result[0]


def _masked_log(directory: Path) -> list[str]:
    lines = (directory / "stdout.log").read_text().splitlines()
    return [
        line for line in lines if not any(word in line for word in ("fps", "time_elapsed", "Log path", "Saving to"))
    ]


@pytest.mark.parametrize("how", ["sigterm", "kill9"])
def test_a_stopped_zoo_job_resumes_to_the_uninterrupted_jobs_results(
    tmp_path: Path, ctx: ExecContext, how: str
) -> None:
    whole = execute_job(JOB, tmp_path / "a", ctx)
    assert whole.status == "done", whole.message
    stopped = _stop_after_a_checkpoint(tmp_path / "b", ctx, how)
    b = job_dir((tmp_path / "b").resolve(), JOB)
    assert stopped.status != "done" and (b / FAILED).is_file() and not (b / DONE).exists()
    if how == "sigterm":  # the zoo process wrote a checkpoint of the step it was stopped at, and said so
        assert "checkpoint at step" in stopped.message and "re-run the same command to resume" in stopped.message
    at = latest_job_checkpoint(b)
    assert at is not None

    resumed = execute_job(JOB, tmp_path / "b", ctx)
    assert resumed.status == "done", resumed.message
    a = job_dir((tmp_path / "a").resolve(), JOB)
    done = json.loads((b / DONE).read_text())
    assert [r["num_timesteps"] for r in done["resumes"]] == [at[1]]
    assert not (b / "checkpoints").exists(), "a finished job keeps no checkpoint"
    eval_a, eval_b = np.load(a / done["evaluations"]), np.load(b / done["evaluations"])
    for key in ("timesteps", "results", "ep_lengths"):
        np.testing.assert_array_equal(eval_b[key], eval_a[key])
    assert len(eval_a["timesteps"]) == 5
    assert _masked_log(b) == _masked_log(a)
    assert "benchmark.run: resuming from checkpoints/" in (b / "stderr.log").read_text()


def test_a_resume_under_other_code_is_refused_and_leaves_the_job_as_it_was(
    tmp_path: Path, ctx: ExecContext, monkeypatch: pytest.MonkeyPatch
) -> None:
    stopped = _stop_after_a_checkpoint(tmp_path, ctx, "sigterm")
    assert stopped.status != "done"
    directory = job_dir(tmp_path.resolve(), JOB)
    before = latest_job_checkpoint(directory)
    monkeypatch.setattr(launchers, "source_version", lambda root=None: {**CLEAN, "commit": "f" * 40})
    refused = execute_job(JOB, tmp_path, ctx)
    assert refused.status == "failed"
    assert "resume refused: it was started at commit 0123456789ab, this code is ffffffffffff" in refused.message
    assert latest_job_checkpoint(directory) == before and (directory / "zoo").is_dir()
