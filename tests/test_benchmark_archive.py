"""Tests of benchmark.archive: a compact copy of a run is reported on and resumed from like the run itself.

The run is made by the real runner with a fake zoo module that writes, in milliseconds, what RL-Zoo writes
(an ``evaluations.npz``, config files, a model zip, a replay buffer, SB3 logger tables on stdout).
"""

from __future__ import annotations

import json
import os
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from benchmark import archive, report
from benchmark import run as bench_run
from benchmark.launchers import DONE, JOB_JSON

FAKE_ZOO = textwrap.dedent(
    '''
    """Stand-in for the zoo CLI: writes what RL-Zoo writes (evaluations, configs, model, logger tables)."""
    import argparse, os
    import numpy as np

    p = argparse.ArgumentParser()
    for flag in ("--algo", "--env", "-f", "--conf-file"):
        p.add_argument(flag)
    for flag in ("--seed", "-n", "--eval-freq", "--eval-episodes", "--num-threads"):
        p.add_argument(flag, type=int)
    p.add_argument("--hyperparams", nargs="+", default=[])
    args = p.parse_args()
    with open(os.environ["FAKEZOO_COUNTER"], "a") as f:
        f.write(f"{args.env} {args.algo} {args.seed}\\n")
    save = os.path.join(args.f, args.algo, args.env + "_1")
    os.makedirs(os.path.join(save, args.env), exist_ok=True)
    t = np.arange(args.eval_freq, args.n + 1, args.eval_freq)
    r = np.tile(np.arange(len(t), dtype=float)[:, None] * (args.seed + 1), (1, args.eval_episodes))
    np.savez(os.path.join(save, "evaluations.npz"), timesteps=t, results=r, ep_lengths=np.ones_like(r))
    for name in ("config.yml", "args.yml", "command.txt"):
        with open(os.path.join(save, args.env, name), "w") as f:
            f.write(f"{name} of {args.algo} seed {args.seed}\\n")
    with open(os.path.join(save, args.env + ".zip"), "wb") as f:
        f.write(os.urandom(100_000))
    with open(os.path.join(save, "replay_buffer.pkl"), "wb") as f:
        f.write(os.urandom(100_000))
    with open(os.path.join(save, "0.monitor.csv"), "w") as f:
        f.write("r,l,t\\n1,1,0.1\\n")
    for step in (100, 200):
        print("---------------------------------")
        print("| rollout/           |          |")
        print(f"|    ep_rew_mean     | {step / 10:<8g} |")
        print("| time/              |          |")
        print(f"|    total_timesteps | {step:<8d} |")
        print("| train/             |          |")
        print(f"|    kl              | {0.5 / step:<8.3g} |")
        print("---------------------------------")
    '''
)


@pytest.fixture
def fakezoo(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The fake zoo module on the children's PYTHONPATH; returns the counter file (one line per launch)."""
    module_dir = tmp_path / "fakemods"
    module_dir.mkdir()
    (module_dir / "archivezoo.py").write_text(FAKE_ZOO)
    counter = tmp_path / "launches.txt"
    counter.touch()
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(module_dir), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv("FAKEZOO_COUNTER", str(counter))
    return counter


def _run_args(out: Path, seeds: list[str]) -> list[str]:
    return [
        "--algos", "staq", "dqn",
        "--envs", "CartPole-v1",
        "--seeds", *seeds,
        "--steps", "300",
        "--eval-freq", "100",
        "--eval-episodes", "2",
        "--out", str(out),
        "--entry-point", "archivezoo",
        "--jobs", "2",
        "--no-live",
    ]  # fmt: skip


def _launches(counter: Path) -> list[str]:
    return [line for line in counter.read_text().splitlines() if line]


def test_archive_keeps_markers_evaluations_and_configs_and_drops_models(tmp_path: Path, fakezoo: Path) -> None:
    run_dir, dest = tmp_path / "run", tmp_path / "archive"
    assert bench_run.main(_run_args(run_dir, ["0", "1"])) == 0
    summary = archive.archive_run(run_dir, dest)
    assert len(summary.copied) == 4 and not summary.already and not summary.incomplete

    for job_dir in (dest / "jobs").glob("*/*/*"):
        files = sorted(p.relative_to(job_dir).as_posix() for p in job_dir.rglob("*") if p.is_file())
        algo = job_dir.parent.name
        zoo = f"zoo/{algo}/CartPole-v1_1"
        assert files == sorted(
            [
                DONE,
                JOB_JSON,
                archive.TRAIN_LOG,
                f"{zoo}/evaluations.npz",
                f"{zoo}/CartPole-v1/args.yml",
                f"{zoo}/CartPole-v1/command.txt",
                f"{zoo}/CartPole-v1/config.yml",
            ]
        ), files
        log = pd.read_csv(job_dir / archive.TRAIN_LOG)
        assert list(log["time/total_timesteps"]) == [100, 200]
        assert log["train/kl"].tolist() == pytest.approx([0.005, 0.0025])
        assert log["rollout/ep_rew_mean"].tolist() == pytest.approx([10.0, 20.0])
    size = sum(p.stat().st_size for p in dest.rglob("*") if p.is_file())
    assert size < 50_000, f"the archive holds {size} bytes: models or buffers were copied"


def test_report_on_the_archive_equals_the_report_on_the_run(tmp_path: Path, fakezoo: Path) -> None:
    run_dir, dest = tmp_path / "run", tmp_path / "archive"
    assert bench_run.main(_run_args(run_dir, ["0", "1"])) == 0
    archive.archive_run(run_dir, dest)
    original, _ = report.load_run(run_dir)
    compact, notes = report.load_run(dest)
    assert not notes
    assert [r.job for r in compact] == [r.job for r in original] and len(compact) == 4
    for a, b in zip(original, compact, strict=True):
        np.testing.assert_array_equal(a.timesteps, b.timesteps)
        np.testing.assert_array_equal(a.returns, b.returns)
    report.main([str(run_dir), "--out", str(tmp_path / "report-run"), "--bootstrap-reps", "100"])  # no interval checked
    report.main([str(dest), "--out", str(tmp_path / "report-archive"), "--bootstrap-reps", "100"])
    for name in ("results.csv", "oscillation.csv", "oscillation_runs.csv"):
        a = pd.read_csv(tmp_path / "report-run" / name)
        b = pd.read_csv(tmp_path / "report-archive" / name)
        pd.testing.assert_frame_equal(a, b)


def test_runner_resumes_from_an_archive_and_runs_only_the_missing_jobs(tmp_path: Path, fakezoo: Path) -> None:
    run_dir, dest = tmp_path / "run", tmp_path / "archive"
    assert bench_run.main(_run_args(run_dir, ["0"])) == 0
    archive.archive_run(run_dir, dest)
    assert len(_launches(fakezoo)) == 2
    # elsewhere: copy the archive back into a fresh run directory, and grow the grid by one seed
    elsewhere = tmp_path / "elsewhere"
    assert archive.main([str(dest), str(elsewhere)]) == 0
    assert bench_run.main(_run_args(elsewhere, ["0", "1"])) == 0
    launched = _launches(fakezoo)[2:]
    assert sorted(launched) == ["CartPole-v1 dqn 1", "CartPole-v1 staq 1"], launched
    # the archived jobs' markers are untouched; archiving again adds only the new jobs
    summary = archive.archive_run(elsewhere, dest)
    assert len(summary.copied) == 2 and len(summary.already) == 2
    records, _ = report.load_run(dest)
    assert sorted((r.job.label, r.job.seed) for r in records) == [("dqn", 0), ("dqn", 1), ("staq", 0), ("staq", 1)]


def test_incomplete_jobs_are_left_out_and_a_bad_run_dir_is_an_error(tmp_path: Path, fakezoo: Path) -> None:
    run_dir, dest = tmp_path / "run", tmp_path / "archive"
    assert bench_run.main(_run_args(run_dir, ["0"])) == 0
    (done,) = [p for p in (run_dir / "jobs").glob(f"**/dqn/*/{DONE}")]
    done.unlink()  # as if the job had been killed
    summary = archive.archive_run(run_dir, dest)
    assert len(summary.copied) == 1 and len(summary.incomplete) == 1
    assert not list((dest / "jobs").glob("**/dqn"))
    with pytest.raises(FileNotFoundError, match="no jobs/ folder"):
        archive.archive_run(tmp_path / "nowhere", dest)
    assert archive.main([str(tmp_path / "nowhere"), str(dest)]) == 2


def test_a_done_marker_naming_a_missing_evaluations_file_is_refused(tmp_path: Path, fakezoo: Path) -> None:
    run_dir = tmp_path / "run"
    assert bench_run.main(_run_args(run_dir, ["0"])) == 0
    job_dir = next((run_dir / "jobs").glob("**/staq/*"))
    for npz in job_dir.rglob("evaluations.npz"):
        npz.unlink()
    with pytest.raises(ValueError, match="evaluations.npz"):
        archive.compact_job(job_dir, tmp_path / "copy")


def test_parse_sb3_stdout_reads_sections_and_unsectioned_keys() -> None:
    text = "\n".join(
        [
            "Eval num_timesteps=5000, episode_reward=230.00 +/- 12.1",
            "---------------------------------",
            "| eval/              |          |",
            "|    mean_reward     | 230      |",
            "| time/              |          |",
            "|    total_timesteps | 5000     |",
            "| unsectioned        | 3        |",
            "---------------------------------",
            "New best mean reward!",
        ]
    )
    rows = archive.parse_sb3_stdout(text)
    assert rows == [{"eval/mean_reward": "230", "time/total_timesteps": "5000", "unsectioned": "3"}]
    assert json.dumps(rows)  # plain strings
