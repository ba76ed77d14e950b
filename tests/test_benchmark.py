"""Tests of the benchmark package: job identity, runner (resume, interrupt, failure), report, Ray launcher.

Runner mechanics use a fake zoo module (``fakezoo``, written into a temporary folder) that writes an
``evaluations.npz`` in milliseconds; the end-to-end test runs the real ``smoke`` preset through RL-Zoo.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from benchmark import atomicdir, report
from benchmark import run as bench_run
from benchmark.grid import Job, build_command, conf_name, expand_grid, job_conf_file, parse_algo_label
from benchmark.launchers import (
    DONE,
    FAILED,
    JOB_LOCK,
    ExecContext,
    LocalLauncher,
    LockBusy,
    execute_job,
    is_complete,
    job_dir,
    move_aside,
    source_version,
)
from benchmark.presets import PAPER_ENVS, get_preset

ROOT = Path(__file__).resolve().parent.parent  # benchmark/ is importable: setup.cfg sets pytest's pythonpath
FEW_REPS = 100  # bootstrap replications of a report whose intervals the test does not check
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

FAKE_ZOO = textwrap.dedent(
    '''
    """Stand-in for the zoo CLI: parses the same flags, writes an evaluations.npz like EvalCallback."""
    import argparse, os, sys, time
    import numpy as np

    p = argparse.ArgumentParser()
    for flag in ("--algo", "--env", "-f", "--conf-file"):
        p.add_argument(flag)
    for flag in ("--seed", "-n", "--eval-freq", "--eval-episodes", "--num-threads"):
        p.add_argument(flag, type=int)
    p.add_argument("--hyperparams", nargs="+", default=[])
    args = p.parse_args()
    with open(os.environ["FAKEZOO_COUNTER"], "a") as f:
        f.write(f"{args.env} {args.algo} {args.seed} {os.getpid()}\\n")
    if args.env == "Fail-v0":
        print("boom: failing on purpose", file=sys.stderr)
        sys.exit(3)
    if args.env == "Slow-v0":
        time.sleep(float(os.environ.get("FAKEZOO_SLOW_S", "120")))
    save = os.path.join(args.f, args.algo, args.env.replace("/", "-") + "_1")
    os.makedirs(save, exist_ok=True)
    t = np.arange(args.eval_freq, args.n + 1, args.eval_freq)
    r = np.tile(np.arange(len(t), dtype=float)[:, None] + args.seed, (1, args.eval_episodes))
    np.savez(os.path.join(save, "evaluations.npz"), timesteps=t, results=r, ep_lengths=np.ones_like(r))
    '''
)


@pytest.fixture
def fakezoo(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Install the fake zoo module on the children's PYTHONPATH; returns the counter file (one line per launch)."""
    module_dir = tmp_path / "fakemods"
    module_dir.mkdir()
    (module_dir / "fakezoo.py").write_text(FAKE_ZOO)
    counter = tmp_path / "launches.txt"
    counter.touch()
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(module_dir), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv("FAKEZOO_COUNTER", str(counter))
    return counter


def _launches(counter: Path) -> list[str]:
    return [line for line in counter.read_text().splitlines() if line]


def _fake_args(out: Path, envs: list[str], *extra: str) -> list[str]:
    return [
        "--algos", "ppo", "dqn",
        "--envs", *envs,
        "--seeds", "0", "1",
        "--steps", "300",
        "--eval-freq", "100",
        "--eval-episodes", "2",
        "--out", str(out),
        "--entry-point", "fakezoo",
        "--jobs", "2",
        "--no-live",
        *extra,
    ]  # fmt: skip


def _assert_png(path: Path) -> None:
    import matplotlib.image

    assert path.read_bytes()[:8] == PNG_SIGNATURE, f"{path} is not a PNG"
    image = matplotlib.image.imread(path)
    assert image.ndim == 3 and image.shape[0] > 50 and image.shape[1] > 50


# ------------------------------------------------------------------------------------------- grid and presets
def test_job_directory_is_deterministic_and_depends_on_every_identity_field() -> None:
    job = Job.make("staq", "MinAtar/Breakout-v1", 3, 1000, 100, 5, {"learning_starts": "10"})
    same = Job.make("staq", "MinAtar/Breakout-v1", 3, 1000, 100, 5, {"learning_starts": "10"})
    assert job.relpath == same.relpath
    assert job.relpath.startswith("MinAtar-Breakout-v1/staq/seed-3_steps-1000_")
    variants = [
        Job.make("staq", "MinAtar/Breakout-v1", 4, 1000, 100, 5, {"learning_starts": "10"}),
        Job.make("staq", "MinAtar/Breakout-v1", 3, 2000, 100, 5, {"learning_starts": "10"}),
        Job.make("staq", "MinAtar/Breakout-v1", 3, 1000, 100, 5, {"learning_starts": "20"}),
        Job.make("staq", "MinAtar/Breakout-v1", 3, 1000, 200, 5, {"learning_starts": "10"}),
        Job.make("staq-M50", "MinAtar/Breakout-v1", 3, 1000, 100, 5, {"learning_starts": "10"}),
    ]
    assert len({v.relpath for v in variants} | {job.relpath}) == len(variants) + 1
    assert Job.from_identity(json.loads(json.dumps(job.identity()))) == job


def test_ablation_label_runs_staq_with_its_memory_size_override() -> None:
    assert parse_algo_label("staq-M50") == ("staq", {"memory_size": "50"})
    assert parse_algo_label("ppo") == ("ppo", {})
    (job,) = expand_grid(["staq-M50"], ["Acrobot-v1"], [0], 1000, 100, 5, {"staq": {"memory_size": "5", "x": "1"}})
    assert job.algo == "staq" and dict(job.hyperparams) == {"memory_size": "50", "x": "1"}
    with pytest.raises(ValueError, match="label"):
        parse_algo_label("staq M50")


def test_a_half_precision_label_runs_staq_with_its_stack_dtype_quoted_for_the_zoo() -> None:
    assert parse_algo_label("staq-f16") == ("staq", {"stack_dtype": "'float16'"})
    assert parse_algo_label("staq-M50-bf16") == ("staq", {"memory_size": "50", "stack_dtype": "'bfloat16'"})
    assert parse_algo_label("staq-f16-cnn") == ("staq", {"stack_dtype": "'float16'"})
    assert conf_name("staq-f16-cnn") == "staq_cnn"
    jobs = get_preset("half-cpu").jobs()
    assert {j.label for j in jobs} == {"staq", "staq-f16"} and len(jobs) == 8
    half = next(j for j in jobs if j.label == "staq-f16")
    assert dict(half.hyperparams)["stack_dtype"] == "'float16'" and dict(half.hyperparams)["memory_size"] == "100"
    assert "stack_dtype:'float16'" in " ".join(build_command(half, Path("/tmp/run")))


def test_invalid_job_arguments_are_rejected_with_the_argument_name() -> None:
    with pytest.raises(ValueError, match="eval_freq"):
        Job.make("ppo", "CartPole-v1", 0, 1000, 2000, 5)
    with pytest.raises(ValueError, match="steps"):
        Job.make("ppo", "CartPole-v1", 0, 0, 1, 5)


def test_build_command_is_a_zoo_train_command_with_budget_eval_protocol_and_overrides(tmp_path: Path) -> None:
    job = Job.make("staq-M50", "CartPole-v1", 2, 5000, 1000, 7, {"learning_starts": "100"})
    conf = tmp_path / "staq.yml"
    cmd = build_command(job, tmp_path / "zoo", "python", "staq_sb3.zoo", conf, num_threads=1)
    assert cmd[:4] == ["python", "-m", "staq_sb3.zoo", "train"]
    text = " ".join(cmd)
    for piece in ("--algo staq", "--env CartPole-v1", "--seed 2", "-n 5000", "--eval-freq 1000",
                  "--eval-episodes 7", f"-f {tmp_path / 'zoo'}", "--num-threads 1", f"--conf-file {conf}"):  # fmt: skip
        assert piece in text
    assert cmd[cmd.index("--hyperparams") + 1 :] == ["learning_starts:100", "memory_size:50"]
    plain = build_command(job, tmp_path / "zoo", "python", "rl_zoo3.train", None)
    assert plain[3] == "--algo" and "--conf-file" not in plain


def test_presets_match_the_papers_protocol_and_the_required_grids() -> None:
    smoke = get_preset("smoke")
    assert set(smoke.algos) == {"staq", "ppo", "trpo", "dqn", "mdqn"}
    assert smoke.envs == ("CartPole-v1", "Acrobot-v1") and len(smoke.seeds) == 1 and smoke.steps <= 10_000
    paper = get_preset("paper")
    assert paper.envs == PAPER_ENVS and len(PAPER_ENVS) == 14
    assert (len(paper.seeds), paper.steps, paper.eval_freq, paper.eval_episodes) == (10, 5_000_000, 100_000, 50)
    assert not paper.overrides
    ablation = get_preset("ablation-m")
    assert {dict(j.hyperparams)["memory_size"] for j in ablation.jobs()} == {"1", "50", "100", "300", "500"}
    cpu = get_preset("cpu")
    assert len(cpu.seeds) == 3 and 100_000 <= cpu.steps <= 200_000 and "LunarLander-v3" in cpu.envs
    with pytest.raises(ValueError, match="known presets"):
        get_preset("nope")


def test_cnn_labels_run_the_algorithms_cnn_configuration_file(tmp_path: Path) -> None:
    assert parse_algo_label("dqn-cnn") == ("dqn", {}) and conf_name("dqn-cnn") == "dqn_cnn"
    assert parse_algo_label("staq-M50-cnn") == ("staq", {"memory_size": "50"})
    assert conf_name("staq-M50") == "staq" and conf_name("ppo") == "ppo"
    (cnn, mlp) = expand_grid(["staq-cnn", "staq"], ["MinAtar/Breakout-v1"], [0], 1000, 100, 5, {"staq": {"x": "1"}})
    assert cnn.algo == "staq" and dict(cnn.hyperparams) == dict(mlp.hyperparams) == {"x": "1"}
    assert cnn.relpath != mlp.relpath
    assert job_conf_file(cnn) == ROOT / "hyperparams" / "staq_cnn.yml"
    assert job_conf_file(mlp) == ROOT / "hyperparams" / "staq.yml"
    command = build_command(cnn, tmp_path, "python", conf_file=job_conf_file(cnn))
    assert command[command.index("--conf-file") + 1].endswith("staq_cnn.yml")
    ppo_cnn = Job.make("ppo-cnn", "MinAtar/Breakout-v1", 0, 1000, 100, 5)
    with pytest.raises(FileNotFoundError, match="ppo_cnn.yml"):
        job_conf_file(ppo_cnn)
    # the runner refuses such a grid before it starts any job
    args = ["--algos", "ppo-cnn", "--envs", "CartPole-v1", "--steps", "100", "--out", str(tmp_path / "run")]
    assert bench_run.main(args) == 2 and not (tmp_path / "run" / "jobs").exists()


def test_minatar_cnn_preset_compares_cnn_and_mlp_policies_of_staq_and_dqn() -> None:
    preset = get_preset("minatar-cnn")
    jobs = preset.jobs()
    assert {j.label for j in jobs} == {"staq", "staq-cnn", "dqn", "dqn-cnn"} and len(preset.seeds) == 2
    assert set(preset.envs) == {"MinAtar/Breakout-v1", "MinAtar/Freeway-v1"}
    for job in jobs:
        conf = job_conf_file(job)
        assert conf is not None and conf.name == f"{conf_name(job.label)}.yml"
        if job.algo == "staq":  # the stack fills at most M slots; policy updates happen within the budget
            assert int(dict(job.hyperparams)["policy_update_interval"]) * 10 <= job.steps


def test_beyond_cpu_preset_shares_its_minatar_jobs_with_the_minatar_cnn_preset() -> None:
    beyond = {job.relpath: job for job in get_preset("beyond-cpu").jobs()}
    minatar = {job.relpath for job in get_preset("minatar-cnn").jobs()}
    shared = {path for path in beyond if path in minatar}
    assert {beyond[p].label for p in shared} == {"staq", "dqn"} and len(shared) == 4  # Breakout, 2 seeds each
    assert {job.env for job in beyond.values()} == {"MinAtar/Breakout-v1", "DiscreteHopper-v4"}
    assert {job.label for job in beyond.values()} == {"staq", "dqn", "ppo"}


def test_cpu_memory_ablation_fills_every_stack_and_runs_with_it_full() -> None:
    preset = get_preset("ablation-m-cpu")
    jobs = preset.jobs()
    sizes = sorted({int(dict(job.hyperparams)["memory_size"]) for job in jobs})
    assert sizes == [1, 5, 50, 300] and preset.envs == ("Acrobot-v1",) and len(preset.seeds) >= 2
    for job in jobs:
        params = dict(job.hyperparams)
        updates = (job.steps - int(params["learning_starts"])) // int(params["policy_update_interval"])
        # the largest stack fills, then lives through at least a fifth of the run's updates full
        assert updates - int(params["memory_size"]) >= updates // 5, (job.label, updates)


def test_cpu_staq_paper_preset_runs_staqs_config_file_unchanged_at_the_cpu_budget() -> None:
    import yaml

    preset, cpu = get_preset("cpu-staq-paper"), get_preset("cpu")
    jobs = preset.jobs()
    assert {job.label for job in jobs} == {"staq"} and preset.envs == ("CartPole-v1", "Acrobot-v1")
    assert preset.seeds == (0, 1, 2) and not preset.overrides and all(not job.hyperparams for job in jobs)
    assert (preset.steps, preset.eval_freq, preset.eval_episodes) == (cpu.steps, cpu.eval_freq, cpu.eval_episodes)
    # what the jobs run is the config file: the paper's Table 5 (classic column) on both envs
    config = yaml.safe_load(job_conf_file(jobs[0]).read_text())
    for env in preset.envs:
        entry = {**config["CartPole-v1"], **config[env]}
        assert (entry["memory_size"], entry["policy_update_interval"]) == (300, 5000)
        assert (entry["ent_weight_initial"], entry["ent_weight_final"], entry["ent_decay_steps"]) == (2.0, 0.4, 500_000)
        assert "learning_starts" not in entry  # the paper gives none for StaQ: the class default
    # a job of this preset is not a job of the cpu preset (another identity, another folder)
    assert not {job.relpath for job in jobs} & {job.relpath for job in cpu.jobs()}


def test_preset_fields_can_be_replaced_from_the_command_line(tmp_path: Path) -> None:
    args = bench_run.parse_args(["--preset", "smoke", "--envs", "CartPole-v1", "--steps", "500", "--out", "x",
                                 "--hyperparams", "ppo.n_epochs:2", "gamma:0.9"])  # fmt: skip
    jobs = bench_run.plan_jobs(args)
    assert len(jobs) == 5 and {j.env for j in jobs} == {"CartPole-v1"} and all(j.eval_freq <= 500 for j in jobs)
    ppo = next(j for j in jobs if j.label == "ppo")
    assert dict(ppo.hyperparams)["n_epochs"] == "2" and dict(ppo.hyperparams)["gamma"] == "0.9"
    assert "n_epochs" not in dict(next(j for j in jobs if j.label == "dqn").hyperparams)


# ---------------------------------------------------------------------------------------------------- runner
def test_jobs_record_the_commit_of_the_code_and_the_report_names_it(tmp_path: Path, fakezoo: Path) -> None:
    out = tmp_path / "run"
    assert bench_run.main(_fake_args(out, ["CartPole-v1"])) == 0
    expected = source_version(ROOT)
    for marker in (out / "jobs").glob(f"**/{DONE}"):
        assert json.loads(marker.read_text())["source"] == expected
        assert json.loads((marker.parent / "job.json").read_text())["source"] == expected
    report.write_report(out, reps=FEW_REPS)
    code = (out / "report" / "code.md").read_text()
    if expected["commit"] is not None:  # a git checkout (CI's clean clone is one)
        assert expected["commit"][:12] in code and "4 job(s)" in code
    assert "## Code" in (out / "report" / "report.md").read_text()
    # a job made before the runner recorded its commit
    marker = next((out / "jobs").glob(f"**/{DONE}"))
    data = json.loads(marker.read_text())
    del data["source"]
    marker.write_text(json.dumps(data))
    assert report.describe_source(marker) == "not recorded"
    report.write_report(out, reps=FEW_REPS)
    assert "not recorded: 1 job(s)" in (out / "report" / "code.md").read_text()


def test_source_version_sees_uncommitted_changes_and_trees_without_git(tmp_path: Path) -> None:
    assert source_version(tmp_path) == {"commit": None, "dirty": None}
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    repo = tmp_path / "repo"
    (repo / "staq_sb3").mkdir(parents=True)
    (repo / "staq_sb3" / "x.py").write_text("a = 1\n")
    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@t"}  # fmt: skip
    for cmd in (["init", "-q"], ["add", "-A"], ["commit", "-qm", "x"]):
        subprocess.run(["git", "-C", str(repo), *cmd], check=True, env=env)
    head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert source_version(repo) == {"commit": head, "dirty": False}
    (repo / "notes.txt").write_text("not source\n")  # outside SOURCE_PATHS: still clean
    (repo / "benchmark" / "results" / "block").mkdir(parents=True)  # results being added: not code
    (repo / "benchmark" / "results" / "block" / "baseline.json").write_text("{}\n")
    assert source_version(repo)["dirty"] is False
    (repo / "benchmark" / "run.py").write_text("b = 1\n")
    assert source_version(repo)["dirty"] is True
    (repo / "benchmark" / "run.py").unlink()
    (repo / "staq_sb3" / "x.py").write_text("a = 2\n")
    assert source_version(repo) == {"commit": head, "dirty": True}


def test_resume_skips_finished_jobs(tmp_path: Path, fakezoo: Path) -> None:
    out = tmp_path / "run"
    assert bench_run.main(_fake_args(out, ["CartPole-v1"])) == 0
    assert len(_launches(fakezoo)) == 4
    markers = sorted((out / "jobs").glob(f"**/{DONE}"))
    assert len(markers) == 4
    done = json.loads(markers[0].read_text())
    assert done["returncode"] == 0 and done["wall_time_s"] >= 0 and "fakezoo" in done["command"]
    mtimes = [m.stat().st_mtime_ns for m in markers]

    assert bench_run.main(_fake_args(out, ["CartPole-v1"])) == 0
    assert len(_launches(fakezoo)) == 4, "the second invocation must launch nothing"
    assert [m.stat().st_mtime_ns for m in markers] == mtimes


def test_a_relative_out_directory_gets_the_results_where_the_report_looks(
    tmp_path: Path, fakezoo: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Jobs run with their own directory as cwd: a relative --out must not be re-rooted there
    monkeypatch.chdir(tmp_path)
    assert bench_run.main(_fake_args(Path("relative-run"), ["CartPole-v1"])) == 0
    markers = sorted((tmp_path / "relative-run" / "jobs").glob(f"**/{DONE}"))
    assert len(markers) == 4
    for marker in markers:
        assert (marker.parent / json.loads(marker.read_text())["evaluations"]).is_file()
        assert not (marker.parent / "relative-run").exists()


def test_interrupted_job_is_rerun_and_never_reported_complete(tmp_path: Path, fakezoo: Path) -> None:
    out = tmp_path / "run"
    job = Job.make("ppo", "CartPole-v1", 0, 300, 100, 2)
    partial = job_dir(out, job)
    (partial / "zoo/ppo/CartPole-v1_1").mkdir(parents=True)
    (partial / "job.json").write_text(json.dumps({"job": job.identity()}))
    np.savez(partial / "zoo/ppo/CartPole-v1_1/evaluations.npz", timesteps=np.array([100]), results=np.ones((1, 2)))
    assert not is_complete(out, job)
    records, notes = report.load_run(out)
    assert records == [] and any("incomplete" in n for n in notes)
    assert len(report.load_run(out, include_incomplete=True)[0]) == 1

    assert bench_run.main(_fake_args(out, ["CartPole-v1"])) == 0
    assert len(_launches(fakezoo)) == 4, "the interrupted job is run again"
    assert is_complete(out, job)
    moved = list((out / "attempts").glob(f"{job.relpath}/*"))
    assert len(moved) == 1 and not (moved[0] / DONE).exists()
    records, _ = report.load_run(out)
    assert len(records) == 4 and all(r.complete for r in records)


def test_failed_job_leaves_failed_marker_with_stderr_and_exit_status_1(tmp_path: Path, fakezoo: Path) -> None:
    out = tmp_path / "run"
    assert bench_run.main(_fake_args(out, ["CartPole-v1", "Fail-v0"])) == 1
    failed = sorted((out / "jobs").glob(f"**/{FAILED}"))
    assert len(failed) == 4 and all("Fail-v0" in str(p) for p in failed)
    record = json.loads(failed[0].read_text())
    assert record["returncode"] == 3 and "boom: failing on purpose" in record["stderr_tail"]
    assert not any((p.parent / DONE).exists() for p in failed)
    assert len(list((out / "jobs").glob(f"**/{DONE}"))) == 4

    assert bench_run.main(_fake_args(out, ["CartPole-v1", "Fail-v0"], "--skip-failed")) == 1
    assert len(_launches(fakezoo)) == 8, "--skip-failed launches nothing"
    assert bench_run.main(_fake_args(out, ["CartPole-v1", "Fail-v0"])) == 1
    assert len(_launches(fakezoo)) == 12, "failed jobs are retried by default"
    assert len(list((out / "attempts").glob("**/FAILED.json"))) == 4


def test_job_timeout_kills_the_process_and_marks_it_failed(tmp_path: Path, fakezoo: Path) -> None:
    out = tmp_path / "run"
    job = Job.make("ppo", "Slow-v0", 0, 300, 100, 2)
    (outcome,) = LocalLauncher(1).run([job], out, ExecContext("fakezoo", timeout_s=1.0), _NullMonitor())
    assert outcome.status == "failed" and "timed out" in outcome.message
    assert not is_complete(out, job) and (job_dir(out, job) / FAILED).is_file()
    pid = int(_launches(fakezoo)[0].split()[-1])
    _assert_dead(pid)


def test_interrupting_the_runner_kills_running_jobs_and_leaves_no_done_marker(tmp_path: Path, fakezoo: Path) -> None:
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "benchmark.run", *_fake_args(out, ["Slow-v0"])]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ["PYTHONPATH"]])}
    # a shell's background job inherits SIGINT ignored, which Python keeps: give the runner the default
    runner = subprocess.Popen(
        cmd,
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 60
    while len(_launches(fakezoo)) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    assert len(_launches(fakezoo)) == 2, runner.communicate(timeout=30)[0].decode()
    runner.send_signal(signal.SIGINT)
    output = runner.communicate(timeout=60)[0].decode()
    assert runner.returncode == 130, output
    for line in _launches(fakezoo):
        _assert_dead(int(line.split()[-1]))
    assert not list((out / "jobs").glob(f"**/{DONE}"))
    reasons = [json.loads(p.read_text())["reason"] for p in (out / "jobs").glob(f"**/{FAILED}")]
    assert reasons and all("interrupted" in r for r in reasons)


@pytest.fixture
def reaper(fakezoo: Path):  # type: ignore[no-untyped-def]
    """Processes a test starts: ``reaper.append(popen)``; at teardown they, and every fake zoo launch, get SIGKILL."""
    started: list[subprocess.Popen[bytes]] = []
    yield started
    for proc in started:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)
    for line in _launches(fakezoo):
        pid = int(line.split()[-1])
        try:  # only if that pid is still a fake zoo process (never a process that reused the number)
            if b"fakezoo" in Path(f"/proc/{pid}/cmdline").read_bytes():
                os.kill(pid, signal.SIGKILL)
        except (OSError, ValueError):
            pass


def _start_runner(out: Path, envs: list[str], *extra: str, slow_s: float = 120.0) -> subprocess.Popen[bytes]:
    """``python -m benchmark.run`` on the fake grid, in a new process (SIGINT at its default)."""
    cmd = [sys.executable, "-m", "benchmark.run", *_fake_args(out, envs, *extra)]
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ["PYTHONPATH"]]),
        "FAKEZOO_SLOW_S": str(slow_s),
    }
    return subprocess.Popen(
        cmd,
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


def _wait_for_launches(counter: Path, n: int, runner: subprocess.Popen[bytes] | None = None) -> list[int]:
    deadline = time.monotonic() + 60
    while len(_launches(counter)) < n and time.monotonic() < deadline:
        assert runner is None or runner.poll() is None, runner.communicate()
        time.sleep(0.1)
    assert len(_launches(counter)) >= n
    return [int(line.split()[-1]) for line in _launches(counter)]


def _is_alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_kill_9_of_the_runner_kills_its_jobs_and_a_rerun_resumes_at_once(
    tmp_path: Path, fakezoo: Path, reaper: list, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "run"
    runner = _start_runner(out, ["Slow-v0"])
    reaper.append(runner)
    first = _wait_for_launches(fakezoo, 2, runner)
    runner.kill()  # SIGKILL: no handler runs, only the kernel can stop the jobs
    runner.wait(timeout=30)
    for pid in first:
        _assert_dead(pid)

    monkeypatch.setenv("FAKEZOO_SLOW_S", "0")
    assert bench_run.main(_fake_args(out, ["Slow-v0"])) == 0, "the dead runner's locks must not be stuck"
    markers = sorted((out / "jobs").glob(f"**/{DONE}"))
    assert len(markers) == 4 and not list((out / "jobs").glob(f"**/{FAILED}"))
    rerun = {int(line.split()[-1]) for line in _launches(fakezoo)[2:]}
    for marker in markers:  # every job folder belongs to a process of the rerun
        assert json.loads((marker.parent / JOB_LOCK).read_text())["pid"] in rerun
    assert len(list((out / "attempts").glob("*/*/*/*"))) == 2, "the killed jobs' folders were moved aside"


def test_a_job_directory_held_by_a_live_process_is_never_moved_aside_nor_rerun(
    tmp_path: Path, fakezoo: Path, reaper: list, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("benchmark.launchers.JOB_LOCK_GRACE_S", 0.5)  # how long a rerun waits for a dying job
    out = tmp_path / "run"
    job = Job.make("ppo", "Slow-v0", 0, 300, 100, 2)
    cancel = threading.Event()
    worker = threading.Thread(target=execute_job, args=(job, out, ExecContext("fakezoo"), cancel))
    worker.start()
    try:
        (pid,) = _wait_for_launches(fakezoo, 1)
        with pytest.raises(LockBusy) as busy:
            move_aside(out, job, grace_s=0.5)
        assert busy.value.holder["pid"] == pid
        assert (job_dir(out, job) / "job.json").is_file() and not (out / "attempts").exists()
        (outcome,) = LocalLauncher(1).run([job], out, ExecContext("fakezoo"), _NullMonitor())
        assert outcome.status == "failed" and f"pid {pid}" in outcome.message and "in use" in outcome.message
        assert len(_launches(fakezoo)) == 1 and _is_alive(pid)
    finally:
        cancel.set()
        worker.join(timeout=60)
    _assert_dead(pid)
    assert move_aside(out, job, grace_s=0.0) is not None, "a directory nobody holds is moved aside"


def test_a_second_runner_on_the_same_out_exits_at_once_naming_the_first_or_waits_with_wait_lock(
    tmp_path: Path, fakezoo: Path, reaper: list
) -> None:
    out = tmp_path / "run"
    first = _start_runner(out, ["Slow-v0"])
    reaper.append(first)
    pids = _wait_for_launches(fakezoo, 2, first)

    second = _start_runner(out, ["Slow-v0"])
    reaper.append(second)
    _, err = second.communicate(timeout=30)
    assert second.returncode == bench_run.EXIT_BUSY, err.decode()
    (line,) = err.decode().strip().splitlines()
    assert f"pid {first.pid} on host" in line and "benchmark.run" in line and "--wait-lock" in line
    assert len(_launches(fakezoo)) == 2 and all(_is_alive(pid) for pid in pids), "the first runner is untouched"

    waiting = _start_runner(out, ["Slow-v0"], "--wait-lock", slow_s=0)
    reaper.append(waiting)
    deadline = time.monotonic() + 30
    while b"waiting for the runner" not in waiting.stdout.peek() and time.monotonic() < deadline:  # type: ignore[union-attr]
        time.sleep(0.1)
    assert len(_launches(fakezoo)) == 2, "the waiting runner starts nothing while the first holds --out"
    first.send_signal(signal.SIGINT)
    assert first.wait(timeout=60) == 130
    output = waiting.communicate(timeout=60)
    assert waiting.returncode == 0, output
    jobs = [p for p in (out / "jobs").glob("*/*/*") if p.is_dir()]
    assert len(jobs) == 4 and all((p / DONE).is_file() and not (p / FAILED).exists() for p in jobs)


@pytest.mark.parametrize("cli", ["run", "report"])
@pytest.mark.parametrize("kind", ["file", "under-a-file", "read-only"])
def test_out_that_is_a_file_or_unwritable_is_a_one_line_error_with_status_2(
    tmp_path: Path, hand_made_run: Path, cli: str, kind: str, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "a-file").write_text("not a directory")
    bad = {"file": tmp_path / "a-file", "under-a-file": tmp_path / "a-file" / "sub", "read-only": Path("/proc/x")}
    if cli == "run":
        argv = ["--algos", "ppo", "--envs", "CartPole-v1", "--steps", "300", "--out", str(bad[kind]), "--no-live"]
        status = bench_run.main(argv)
    else:
        status = report.main([str(hand_made_run), "--out", str(bad[kind])])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1, err
    assert f"--out={bad[kind]} is invalid: " in err[0]
    assert (tmp_path / "a-file").read_text() == "not a directory"


def _snapshot(directory: Path) -> dict[str, bytes]:
    return {p.relative_to(directory).as_posix(): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


def test_a_killed_report_leaves_the_previous_one_complete_and_the_next_replaces_it(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    _write_run(run_dir, "staq", "CartPole-v1", 0, [100, 200, 300], [10, 20, 30])
    target = run_dir / "report"
    report.write_report(run_dir, reps=FEW_REPS)
    before = _snapshot(target)
    assert "report.md" in before and "curves/all.png" in before
    _write_run(run_dir, "trpo", "Acrobot-v1", 0, [100, 200, 300], [-500, -300, -100])
    kill_midway = (
        "import os, signal, sys; from benchmark import report; "
        "report.write_stability = lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL); "
        f"report.main([sys.argv[1], '--bootstrap-reps', '{FEW_REPS}'])"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    killed = subprocess.run([sys.executable, "-c", kill_midway, str(run_dir)], env=env, capture_output=True)
    assert killed.returncode == -signal.SIGKILL, killed.stderr.decode()
    assert _snapshot(target) == before, "the previous report must be untouched"
    assert len(list(run_dir.glob(".report.staging-*"))) == 1  # what the killed process had written

    written = report.write_report(run_dir, reps=FEW_REPS)
    assert "Acrobot-v1" in Path(written["results_md"]).read_text()
    assert (target / "curves" / "Acrobot-v1.png").is_file()
    assert sorted(p.name for p in run_dir.iterdir()) == ["jobs", "report"], "the dead process' staging is removed"


def test_without_an_atomic_swap_the_report_still_replaces_the_previous_one_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(atomicdir, "_exchange", lambda a, b: False)  # no renameat2: two renames
    run_dir = tmp_path / "run"
    _write_run(run_dir, "staq-M1", "CartPole-v1", 0, [100, 200], [1, 2])
    first = report.write_report(run_dir, reps=FEW_REPS)
    assert [p.name for p in first["ablation"]] == ["CartPole-v1.png"]  # type: ignore[union-attr]
    shutil.rmtree(job_dir(run_dir, Job.make("staq-M1", "CartPole-v1", 0, 200, 100, 2)))
    _write_run(run_dir, "staq", "CartPole-v1", 0, [100, 200], [3, 4])
    report.write_report(run_dir, reps=FEW_REPS)
    assert "| CartPole-v1 | staq |" in (run_dir / "report" / "results.md").read_text()
    assert not (run_dir / "report" / "ablation_memory").exists(), "nothing of the previous report is left"
    assert sorted(p.name for p in run_dir.iterdir()) == ["jobs", "report"]


def test_the_report_refuses_to_replace_a_directory_it_did_not_write(
    hand_made_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = sorted(p.relative_to(hand_made_run) for p in hand_made_run.rglob("*"))
    assert report.main([str(hand_made_run), "--out", str(hand_made_run)]) == 2
    assert "jobs, which a report does not write" in capsys.readouterr().err
    assert sorted(p.relative_to(hand_made_run) for p in hand_made_run.rglob("*")) == before


class _NullMonitor:
    def started(self, job: Job) -> None:
        pass

    def finished(self, outcome: object) -> None:
        pass

    def tick(self) -> None:
        pass


def _assert_dead(pid: int) -> None:
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        # a zombie still answers kill(0): check its state
        try:
            if Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] == "Z":
                return
        except OSError:
            return
        time.sleep(0.1)
    raise AssertionError(f"process {pid} is still running")


# ---------------------------------------------------------------------------------------------------- report
def _write_run(out: Path, label: str, env: str, seed: int, timesteps: list[int], returns: list[float]) -> None:
    """A hand-made complete job: job.json, DONE.json and an evaluations.npz with 2 episodes per evaluation."""
    job = Job.make(label, env, seed, max(timesteps), timesteps[0], 2)
    directory = job_dir(out, job)
    save = directory / "zoo" / job.algo / f"{env.replace('/', '-')}_1"
    save.mkdir(parents=True)
    r = np.asarray(returns, dtype=float)[:, None]
    np.savez(save / "evaluations.npz", timesteps=np.asarray(timesteps), results=np.hstack([r - 1.0, r + 1.0]))
    (directory / "job.json").write_text(json.dumps({"job": job.identity()}))
    evaluations = (save / "evaluations.npz").relative_to(directory).as_posix()
    (directory / DONE).write_text(json.dumps({"job": job.identity(), "returncode": 0, "evaluations": evaluations}))


def _write_baseline(directory: Path, env: str, random: list[float], constants: list[list[float]]) -> None:
    """A hand-made benchmark.baselines file: per-seed evaluations of the random policy and of each action."""
    policies = {"random": {"per_seed": random}} | {f"constant-{a}": {"per_seed": c} for a, c in enumerate(constants)}
    best = max((name for name in policies if name != "random"), key=lambda n: np.mean(policies[n]["per_seed"]))
    directory.mkdir(parents=True, exist_ok=True)
    data = {"env": env, "episodes": 2, "seeds": list(range(len(random))), "policies": policies, "best_constant": best}
    (directory / f"{env.replace('/', '-')}.json").write_text(json.dumps(data))


@pytest.fixture
def hand_made_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    out = tmp_path / "hand"
    t = [100, 200, 300]
    # baselines: CartPole-v1 random 20 (seeds 10, 30: sample std 14.1), constant actions 9 and 11 -> best is 1;
    # LunarLander-v3 random -180; none for DiscreteHopper-v4
    _write_baseline(tmp_path / "baselines", "CartPole-v1", [10.0, 30.0], [[9.0, 9.0], [10.0, 12.0]])
    _write_baseline(tmp_path / "baselines", "LunarLander-v3", [-170.0, -190.0], [[-500.0, -500.0]])
    monkeypatch.setattr(report, "BASELINES_DIR", tmp_path / "baselines")
    # CartPole-v1 staq: finals 30, 60, 30 -> mean 40, sample std sqrt((100 + 400 + 100) / 2) = sqrt(300),
    #   normalised (40 - 20) / (500 - 20); 95% bootstrap CI [30, 60] (P(all three 30) = 0.30, P(all 60) = 0.04)
    #   oscillation per seed: (10 + 10) / 2 = 10, (20 + 20) / 2 = 20, 0 -> mean 10, sample std 10
    _write_run(out, "staq", "CartPole-v1", 0, t, [10, 20, 30])
    _write_run(out, "staq", "CartPole-v1", 1, t, [20, 40, 60])
    _write_run(out, "staq", "CartPole-v1", 2, t, [30, 30, 30])
    # CartPole-v1 dqn: finals 100, 0 -> mean 50, sample std 50 sqrt(2); oscillation 50 and 0 -> mean 25
    _write_run(out, "dqn", "CartPole-v1", 0, t, [0, 100, 100])
    _write_run(out, "dqn", "CartPole-v1", 1, t, [0, 0, 0])
    # LunarLander-v3 ppo (paper's v2 value 227, best 285), one seed: final -10, no std, oscillation 15
    _write_run(out, "ppo", "LunarLander-v3", 4, t, [-10, -25, -10])
    # Memory ablation on DiscreteHopper-v4 (Hopper-v4 in the paper; n/a for ablation labels)
    _write_run(out, "staq-M1", "DiscreteHopper-v4", 0, t, [1, 2, 3])
    _write_run(out, "staq-M1", "DiscreteHopper-v4", 1, t, [1, 2, 5])
    _write_run(out, "staq-M50", "DiscreteHopper-v4", 0, t, [1, 5, 9])
    _write_run(out, "dqn", "DiscreteHopper-v4", 0, t, [7, 7, 7])
    # An interrupted job that must not be reported
    job = Job.make("ppo", "CartPole-v1", 0, 300, 100, 2)
    (job_dir(out, job)).mkdir(parents=True)
    (job_dir(out, job) / "job.json").write_text(json.dumps({"job": job.identity()}))
    return out


def test_report_on_a_hand_made_run_dir_computes_means_cis_sample_stds_and_paper_values(hand_made_run: Path) -> None:
    written = report.write_report(hand_made_run)
    csv = report.pd.read_csv(written["results_csv"])
    table = {(r.env, r.algo): r for r in csv.itertuples()}
    staq = table[("CartPole-v1", "staq")]
    assert staq.n_seeds == 3 and str(staq.steps) == "300" and staq.seeds == "0 1 2"
    assert staq.final_mean == pytest.approx(40.0) and staq.final_sd == pytest.approx(math.sqrt(300.0))
    assert (staq.final_ci_low, staq.final_ci_high) == (30.0, 60.0)
    assert staq.normalised == pytest.approx(20.0 / 480.0) and staq.paper == 500
    dqn = table[("CartPole-v1", "dqn")]
    assert (dqn.final_mean, dqn.final_sd, dqn.paper) == (pytest.approx(50.0), pytest.approx(50.0 * math.sqrt(2)), 463)
    ppo = table[("LunarLander-v3", "ppo")]
    assert (ppo.final_mean, ppo.paper, ppo.n_seeds) == (pytest.approx(-10.0), 227, 1) and math.isnan(ppo.final_sd)
    assert ppo.normalised == pytest.approx(170.0 / 465.0)
    hopper = table[("DiscreteHopper-v4", "dqn")]
    assert hopper.paper == 2279 and math.isnan(hopper.normalised)  # no baseline for Hopper: not normalised
    assert math.isnan(table[("DiscreteHopper-v4", "staq-M1")].paper)
    assert len(table) == 6

    markdown = Path(written["results_md"]).read_text()
    assert "| CartPole-v1 | staq | 40.0 | [30.0, 60.0] | 17.3 | 0.04 | 500 | 0 1 2 | 300 |" in markdown
    assert "| DiscreteHopper-v4 | staq-M50 | 9.0 | [9.0, 9.0] | n/a | n/a | n/a | 0 | 300 |" in markdown
    # each env's baselines follow its algorithms: random 20 (sample std 14.14), the best constant action 1 (11)
    lines = markdown.splitlines()
    cartpole = [line for line in lines if line.startswith("| CartPole-v1 |")]
    assert cartpole[-2].startswith("| CartPole-v1 | uniform random | 20.00 | [10.00, 30.00] | 14.14 | 0 |")
    assert cartpole[-1].startswith("| CartPole-v1 | constant action 1 (best) | 11.00 |")
    assert "| LunarLander-v3 | uniform random | -180.00 |" in markdown
    assert not [line for line in lines if line.startswith("| DiscreteHopper-v4 | uniform")]
    notes = Path(written["report_md"]).read_text().split("## Notes")[1]
    assert "DiscreteHopper-v4: no baseline or no paper value" in notes


def test_report_oscillation_is_the_mean_absolute_change_between_evaluations(hand_made_run: Path) -> None:
    written = report.write_report(hand_made_run, reps=FEW_REPS)
    per_run = report.pd.read_csv(written["oscillation_runs_csv"])
    staq = per_run[(per_run.env == "CartPole-v1") & (per_run.algo == "staq")].sort_values("seed")
    assert staq.oscillation.tolist() == pytest.approx([10.0, 20.0, 0.0])
    summary = report.pd.read_csv(written["oscillation_csv"]).set_index(["env", "algo"])
    assert summary.loc[("CartPole-v1", "staq"), "oscillation_mean"] == pytest.approx(10.0)
    assert summary.loc[("CartPole-v1", "staq"), "oscillation_std"] == pytest.approx(10.0)  # sample std
    assert summary.loc[("CartPole-v1", "dqn"), "oscillation_mean"] == pytest.approx(25.0)
    assert summary.loc[("LunarLander-v3", "ppo"), "oscillation_mean"] == pytest.approx(15.0)
    assert math.isnan(report.oscillation(np.array([3.0])))
    # second half of the 300-step budget: the evaluations at 200 and 300 steps only
    assert staq.oscillation_late.tolist() == pytest.approx([10.0, 20.0, 0.0])
    assert staq.worst_late.tolist() == pytest.approx([20.0, 40.0, 30.0])
    dqn = per_run[(per_run.env == "CartPole-v1") & (per_run.algo == "dqn")].sort_values("seed")
    assert dqn.oscillation_late.tolist() == [0.0, 0.0] and dqn.worst_late.tolist() == [100.0, 0.0]
    assert summary.loc[("CartPole-v1", "dqn"), "worst_late_mean"] == pytest.approx(50.0)
    assert summary.loc[("CartPole-v1", "staq"), "oscillation_late_std"] == pytest.approx(10.0)
    assert summary.loc[("LunarLander-v3", "ppo"), "oscillation_late_mean"] == pytest.approx(15.0)
    markdown = Path(written["oscillation_md"]).read_text()
    assert "| CartPole-v1 | staq | 10.0 ± 10.0 | 10.0 ± 10.0 | 30.0 ± 10.0 | 3 |" in markdown
    assert "| CartPole-v1 | dqn | 25.0 ± 35.4 | 0.0 ± 0.0 | 50.0 ± 70.7 | 2 |" in markdown
    assert "| LunarLander-v3 | ppo | 15.0 ± n/a |" in markdown  # one seed: no std


def test_report_stability_deviation_is_centred_on_the_across_seed_mean() -> None:
    returns = np.array([[10.0, 20.0, 30.0], [20.0, 40.0, 60.0], [30.0, 30.0, 30.0]])
    centred = report.stability_deviation(returns)
    np.testing.assert_allclose(centred, [[-10, -10, -10], [0, 10, 20], [10, 0, -10]])
    normalised = report.stability_deviation(returns, "normalised")
    assert normalised[:, 0].tolist() == pytest.approx([-0.5, 0.0, 0.5])


def test_report_writes_curves_stability_and_memory_ablation_plots(hand_made_run: Path) -> None:
    written = report.write_report(hand_made_run, hand_made_run / "rep", stability_mode="normalised", reps=FEW_REPS)
    envs = {"CartPole-v1", "LunarLander-v3", "DiscreteHopper-v4"}
    assert {p.stem for p in written["curves"]} == envs | {"all"}
    assert {p.stem for p in written["stability"]} == envs
    assert [p.stem for p in written["ablation"]] == ["DiscreteHopper-v4"]
    for path in [*written["curves"], *written["stability"], *written["ablation"]]:
        _assert_png(path)
    ablation = report.pd.read_csv(written["ablation_csv"])
    assert ablation.M.tolist() == [1, 50]
    assert ablation.final_mean.tolist() == pytest.approx([4.0, 9.0])
    assert ablation.final_std[0] == pytest.approx(math.sqrt(2.0)) and math.isnan(ablation.final_std[1])
    # second half of the 300-step budget (evaluations at 200 and 300): M1 runs 2.5 and 3.5, M50 7
    assert ablation.late_mean.tolist() == pytest.approx([3.0, 7.0])
    assert ablation.late_std[0] == pytest.approx(math.sqrt(0.5)) and math.isnan(ablation.late_std[1])
    text = Path(written["report_md"]).read_text()
    assert "curves/CartPole-v1.png" in text and "ablation_memory/DiscreteHopper-v4.png" in text


@pytest.mark.parametrize("damage", ["truncated", "empty", "garbage", "truncated member"])
def test_a_damaged_evaluations_file_is_noted_and_skipped_and_the_report_is_still_written(
    hand_made_run: Path, damage: str
) -> None:
    _write_run(hand_made_run, "trpo", "CartPole-v1", 0, [100, 200, 300], [1, 2, 3])
    (path,) = hand_made_run.glob("jobs/CartPole-v1/trpo/*/zoo/**/evaluations.npz")
    data = path.read_bytes()
    damaged = {
        "truncated": data[: len(data) // 2],  # the zip's central directory is gone: BadZipFile
        "empty": b"",  # EOFError
        "garbage": b"not an npz file at all" * 10,
        # the central directory kept, a member's bytes cut: the error comes when the array is read
        "truncated member": data[:40] + data[-200:],
    }[damage]
    path.write_bytes(damaged)
    records, notes = report.load_run(hand_made_run)
    assert "trpo" not in {r.job.label for r in records} and len(records) == 10  # the other jobs are all read
    (note,) = [n for n in notes if "trpo" in n]
    assert "evaluations.npz" in note
    written = report.write_report(hand_made_run, reps=FEW_REPS)
    text = Path(written["report_md"]).read_text()
    assert "trpo" in text.split("## Notes")[1] and "| CartPole-v1 | staq |" in text


def test_report_cli_errors_clearly_on_a_directory_without_jobs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert report.main([str(tmp_path)]) == 1
    assert "not a benchmark run directory" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------- end to end
def _zoo_available() -> bool:
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in ("staq_sb3.zoo", "staq_sb3.staq", "staq_sb3.mdqn"))


@pytest.mark.slow  # every algorithm for 3000 steps: minutes (the Ray launcher's test runs smoke jobs by default)
@pytest.mark.skipif(not _zoo_available(), reason="staq_sb3.zoo / StaQ / MDQN not importable yet")
def test_smoke_preset_end_to_end(tmp_path: Path) -> None:
    """Every algorithm of the smoke preset trains through RL-Zoo, then the report has every (env, algo) cell."""
    out = tmp_path / "smoke"
    assert bench_run.main(["--preset", "smoke", "--out", str(out), "--jobs", "2", "--no-live"]) == 0
    written = report.write_report(out)
    table = report.pd.read_csv(written["results_csv"])
    preset = get_preset("smoke")
    cells = {(r.env, r.algo) for r in table.itertuples()}
    assert cells == {(env, algo) for env in preset.envs for algo in preset.algos}
    assert (table.n_seeds == 1).all() and table.final_mean.notna().all()
    assert (table.paper.notna()).all()
    for path in [*written["curves"], *written["stability"]]:
        _assert_png(path)
    assert {p.stem for p in written["curves"]} == {"CartPole-v1", "Acrobot-v1", "all"}


# ------------------------------------------------------------------------------------------------------- Ray
@pytest.fixture(scope="module")
def local_ray():  # type: ignore[no-untyped-def]
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    ray.shutdown()


@pytest.mark.skipif(not _zoo_available(), reason="staq_sb3.zoo not importable yet")
@pytest.mark.xdist_group("local-ray")  # one Ray instance, on one xdist worker
def test_ray_launcher_runs_smoke_jobs_on_a_local_instance(local_ray, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from benchmark.grid import resolve_entry_point
    from benchmark.launchers import RayLauncher

    smoke = get_preset("smoke")
    jobs = [j for j in smoke.jobs() if j.env == "CartPole-v1" and j.label in ("trpo", "ppo")]
    out = tmp_path / "ray"
    outcomes = RayLauncher().run(jobs, out, ExecContext(resolve_entry_point()), _NullMonitor())
    assert [o.status for o in outcomes] == ["done", "done"], [o.message for o in outcomes]
    assert all(is_complete(out, j) for j in jobs)
    written = report.write_report(out)
    assert len(report.pd.read_csv(written["results_csv"])) == 2


@pytest.mark.xdist_group("local-ray")
def test_ray_launcher_copies_results_back_without_a_shared_file_system(
    local_ray, tmp_path: Path, fakezoo: Path
) -> None:  # type: ignore[no-untyped-def]
    from benchmark.launchers import RayLauncher

    jobs = expand_grid(["ppo"], ["CartPole-v1", "Fail-v0"], [0, 1], 300, 100, 2)
    out = tmp_path / "ray-copy"
    # Ray workers were started before the fixture set the variables: pass them explicitly
    child_env = {name: os.environ[name] for name in ("PYTHONPATH", "FAKEZOO_COUNTER")}
    ctx = ExecContext("fakezoo", env=child_env)
    outcomes = RayLauncher(transfer="copy").run(jobs, out, ctx, _NullMonitor())
    status = {(o.job.env, o.job.seed): o.status for o in outcomes}
    assert status == {("CartPole-v1", 0): "done", ("CartPole-v1", 1): "done",
                      ("Fail-v0", 0): "failed", ("Fail-v0", 1): "failed"}  # fmt: skip
    records, _ = report.load_run(out)
    assert sorted(r.job.seed for r in records) == [0, 1]
    assert all((job_dir(out, j) / FAILED).is_file() for j in jobs if j.env == "Fail-v0")


def test_results_table_keeps_a_decimal_for_small_returns() -> None:
    row = {"n_seeds": 2, "steps": "60000", "seeds": "0 1", "normalised": math.nan, "final_sd": 1.0}
    table = report.pd.DataFrame(
        [
            {"env": "MinAtar/Breakout-v1", "algo": "staq", "final_mean": 4.62, "final_ci_low": 4.4,
             "final_ci_high": 4.8, "paper": 37.0, **row},
            {"env": "CartPole-v1", "algo": "staq", "final_mean": 337.04, "final_ci_low": 63.0,
             "final_ci_high": 500.0, "paper": 500.0, **row},
        ]
    )  # fmt: skip
    markdown = report.results_markdown(table)
    assert "| staq | 4.6 | [4.4, 4.8] | 1.0 |" in markdown and "| staq | 337 | [63, 500] | 1 |" in markdown
