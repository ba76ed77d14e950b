"""Run a benchmark grid through RL-Zoo: ``python -m benchmark.run --preset smoke --out runs/smoke``.

Each job is one ``python -m staq_sb3.zoo train ...`` process (see :func:`benchmark.grid.build_command`),
launched locally (``--jobs N`` at a time) or as Ray tasks (``--launcher ray --address auto``). Finished
jobs (``DONE.json``) are skipped, so re-running the same command resumes an interrupted grid; failed or
partial jobs are moved aside to ``OUT/attempts/`` and run again. One runner at a time per ``--out``
(``OUT/.lock``); a second one exits at once naming the holder, or waits for it with ``--wait-lock``.
Exit status: 0 when every job of the grid is complete, 1 when some failed, 2 on a bad command line or
``--out``, 75 when another runner holds ``--out``, 130 when interrupted.

Examples::

    python -m benchmark.run --preset smoke --out runs/smoke
    python -m benchmark.run --preset cpu --out runs/cpu --jobs 8 --report
    python -m benchmark.run --algos staq dqn --envs CartPole-v1 Acrobot-v1 --seeds 0 1 2 --steps 200000 \\
        --eval-freq 10000 --eval-episodes 10 --out runs/mine
    python -m benchmark.run --preset paper --out /shared/runs/paper --launcher ray --address auto
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path
from types import FrameType
from typing import Any, Self

from benchmark.grid import (
    DEFAULT_ENTRY_POINT,
    FALLBACK_ENTRY_POINT,
    CheckpointPolicy,
    Job,
    build_command,
    env_unavailable_reason,
    expand_grid,
    job_conf_file,
    parse_overrides,
    resolve_entry_point,
    unknown_env_message,
)
from benchmark.launchers import (
    FAILED,
    ExecContext,
    FileLock,
    LockBusy,
    Outcome,
    describe_holder,
    is_complete,
    job_dir,
    latest_job_checkpoint,
    lock_note,
    make_launcher,
    out_dir_problem,
)
from benchmark.presets import PRESETS, get_preset

__all__ = ["ProgressDisplay", "default_n_jobs", "main", "parse_args", "plan_jobs", "run_jobs"]

RUN_LOCK = ".lock"
EXIT_BUSY = 75  # sysexits.h EX_TEMPFAIL: another runner holds --out; try again later


def default_n_jobs() -> int:
    """Cores available to this process (one single-threaded job per core)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _fmt_duration(seconds: float) -> str:
    seconds = int(seconds)
    return f"{seconds // 3600:d}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


class ProgressDisplay:
    """Live progress of a grid: jobs done / running / failed / left and elapsed time.

    A rich live panel (progress bar and running jobs) on a terminal, plain lines otherwise.

    :param total: jobs in the grid (skipped ones included)
    :param skipped: jobs already complete before this invocation
    :param live: use the rich live display (default: when stdout is a terminal)
    :param heartbeat_s: plain mode: print a status line at least this often
    """

    def __init__(self, total: int, skipped: int = 0, live: bool | None = None, heartbeat_s: float = 60.0) -> None:
        self.total = total
        self.skipped = skipped
        self.done = skipped
        self.failed = 0
        self.running: dict[str, float] = {}
        self.start = time.monotonic()
        self.heartbeat_s = heartbeat_s
        self._last_line = self.start
        self.live_mode = sys.stdout.isatty() if live is None else live
        self._live: Any = None

    # -- context management ----------------------------------------------------------------------------------
    def __enter__(self) -> Self:
        if self.live_mode:
            from rich.live import Live

            self._live = Live(get_renderable=self._render, refresh_per_second=2, transient=False)
            self._live.__enter__()
        else:
            self._print(f"{self.total} jobs, {self.skipped} already complete: running {self.left}")
        return self

    def __exit__(self, *exc: object) -> None:
        if self._live is not None:
            self._live.__exit__(*exc)
            self._live = None

    # -- counts ------------------------------------------------------------------------------------------------
    @property
    def left(self) -> int:
        """Jobs neither finished nor running."""
        return self.total - self.done - self.failed - len(self.running)

    def status_line(self) -> str:
        """``done 3/10 (2 skipped) | running 2 | failed 0 | left 5 | elapsed 0:01:02``."""
        return (
            f"done {self.done}/{self.total} ({self.skipped} skipped) | running {len(self.running)} | "
            f"failed {self.failed} | left {self.left} | elapsed {_fmt_duration(time.monotonic() - self.start)}"
        )

    # -- Monitor protocol ------------------------------------------------------------------------------------
    def started(self, job: Job) -> None:
        """A job was launched."""
        self.running[job.relpath] = time.monotonic()
        if not self.live_mode:
            self._print(f"start  {job.name} | {self.status_line()}")

    def finished(self, outcome: Outcome) -> None:
        """A job ended."""
        self.running.pop(outcome.job.relpath, None)
        if outcome.status == "done":
            self.done += 1
            line = f"done   {outcome.job.name} ({outcome.wall_time_s:.0f} s)"
        else:
            self.failed += 1
            line = f"FAILED {outcome.job.name}: {outcome.message}"
        if self._live is not None:
            style = "green" if outcome.status == "done" else "bold red"
            self._live.console.print(f"[{style}]{line}[/]", highlight=False)
        else:
            self._print(f"{line} | {self.status_line()}")

    def tick(self) -> None:
        """Periodic call: plain mode prints a heartbeat status line."""
        if not self.live_mode and time.monotonic() - self._last_line >= self.heartbeat_s:
            self._print(self.status_line())

    # -- rendering ---------------------------------------------------------------------------------------------
    def _print(self, line: str) -> None:
        print(f"[{_fmt_duration(time.monotonic() - self.start)}] {line}", flush=True)
        self._last_line = time.monotonic()

    def _render(self) -> Any:
        from rich.console import Group
        from rich.progress_bar import ProgressBar
        from rich.text import Text

        now = time.monotonic()
        rows: list[Any] = [
            ProgressBar(total=max(self.total, 1), completed=self.done + self.failed, width=60),
            Text(self.status_line()),
        ]
        shown = sorted(self.running.items(), key=lambda item: item[1])[:12]
        for relpath, since in shown:
            rows.append(Text(f"  running {_fmt_duration(now - since)}  {relpath}", style="dim"))
        if len(self.running) > len(shown):
            rows.append(Text(f"  ... and {len(self.running) - len(shown)} more", style="dim"))
        return Group(*rows)


def _split_overrides(items: Sequence[str]) -> dict[str, dict[str, str]]:
    """``[algo.]key:value`` strings -> overrides per algorithm label (``"*"``: every job)."""
    out: dict[str, dict[str, str]] = {}
    for item in items:
        head, sep, value = item.partition(":")
        scope, dot, key = head.rpartition(".")
        parsed = parse_overrides([f"{key}{sep}{value}"])
        out.setdefault(scope if dot else "*", {}).update(parsed)
    return out


def plan_jobs(args: argparse.Namespace) -> list[Job]:
    """The grid selected by the command line: a preset, explicit lists, or a preset with fields replaced.

    Environments whose optional package is missing are dropped with a message on stderr.

    :raises ValueError: incomplete or inconsistent grid arguments
    """
    if args.preset is not None:
        preset = get_preset(args.preset)
        fields: dict[str, Any] = {
            name: tuple(value) if isinstance(value, list) else value
            for name in ("algos", "envs", "seeds", "steps", "eval_freq", "eval_episodes")
            if (value := getattr(args, name)) is not None
        }
        preset = replace(preset, **fields)
        if args.steps is not None and args.eval_freq is None:
            preset = replace(preset, eval_freq=min(preset.eval_freq, preset.steps))
        overrides: dict[str, dict[str, str]] = {k: dict(v) for k, v in preset.overrides.items()}
        algos, envs, seeds = preset.algos, preset.envs, preset.seeds
        steps, eval_freq, eval_episodes = preset.steps, preset.eval_freq, preset.eval_episodes
    else:
        given = {"--algos": args.algos, "--envs": args.envs, "--steps": args.steps}
        missing = [flag for flag, value in given.items() if value is None]
        if missing:
            raise ValueError(f"without --preset, give {' '.join(missing)} (or pick a preset: {', '.join(PRESETS)})")
        algos, envs, seeds = tuple(args.algos), tuple(args.envs), tuple(args.seeds or (0,))
        steps = args.steps
        eval_freq = args.eval_freq if args.eval_freq is not None else max(1, min(100_000, steps // 10))
        eval_episodes = args.eval_episodes if args.eval_episodes is not None else 10
        overrides = {}
    for scope, values in _split_overrides(args.hyperparams or []).items():
        overrides.setdefault(scope, {}).update(values)

    available = []
    for env in envs:
        reason = env_unavailable_reason(env)
        if reason is None:
            available.append(env)
        else:
            print(f"benchmark.run: skipping {env}: {reason}", file=sys.stderr)
    return expand_grid(algos, available, seeds, steps, eval_freq, eval_episodes, overrides)


def _install_sigterm_handler() -> None:
    """Turn SIGTERM into KeyboardInterrupt so that running jobs are killed, not orphaned."""

    def handler(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    if threading.current_thread() is threading.main_thread():  # handlers can only be set there
        signal.signal(signal.SIGTERM, handler)


def run_jobs(
    jobs: Sequence[Job],
    out: Path,
    launcher: Any,
    ctx: ExecContext,
    skip_failed: bool = False,
    live: bool | None = None,
    wait_lock: bool = False,
) -> tuple[list[Outcome], list[Job]]:
    """Run the incomplete jobs of ``jobs`` with ``launcher``; complete ones are skipped.

    Holds ``out/.lock`` throughout (see :class:`benchmark.launchers.FileLock`): one runner per run directory.

    :param skip_failed: also skip jobs whose last attempt left ``FAILED.json``
    :param wait_lock: if another runner holds ``out``, wait for it to end instead of raising
    :return: ``(outcomes of the jobs run now, jobs skipped as complete)``
    :raises LockBusy: another runner holds ``out`` (and ``wait_lock`` is false)
    """
    out.mkdir(parents=True, exist_ok=True)
    lock = FileLock(out / RUN_LOCK)
    try:
        lock.acquire(note=lock_note())
    except LockBusy as exc:
        if not wait_lock:
            raise
        print(f"benchmark.run: waiting for the runner that holds {out}: {describe_holder(exc.holder)}", flush=True)
        lock.acquire(wait=True, note=lock_note())
    with lock:
        return _run_locked(jobs, out, launcher, ctx, skip_failed, live)


def _run_locked(
    jobs: Sequence[Job], out: Path, launcher: Any, ctx: ExecContext, skip_failed: bool, live: bool | None
) -> tuple[list[Outcome], list[Job]]:
    complete = [job for job in jobs if is_complete(out, job)]
    todo = [job for job in jobs if not is_complete(out, job)]
    if skip_failed:  # a stopped job with a checkpoint is resumed, not skipped
        todo = [
            job
            for job in todo
            if not (job_dir(out, job) / FAILED).is_file() or latest_job_checkpoint(job_dir(out, job)) is not None
        ]
    with open(out / "invocations.jsonl", "a") as f:
        invocation = {
            "time": datetime.now(UTC).isoformat(),
            "argv": sys.argv,
            "entry_point": ctx.entry_point,
            "jobs": len(jobs),
            "complete": len(complete),
            "to_run": len(todo),
        }
        f.write(json.dumps(invocation) + "\n")
    with ProgressDisplay(total=len(complete) + len(todo), skipped=len(complete), live=live) as display:
        outcomes = launcher.run(todo, out, ctx, display) if todo else []
        if not display.live_mode:
            display._print(f"finished: {display.status_line()}")
    return outcomes, complete


def _print_failures(out: Path, failures: Sequence[Outcome]) -> None:
    print(f"\n{len(failures)} job(s) failed:", file=sys.stderr)
    for outcome in failures:
        marker = job_dir(out, outcome.job) / FAILED
        print(f"- {outcome.job.name}: {outcome.message}  [{marker}]", file=sys.stderr)
        try:
            tail = json.loads(marker.read_text()).get("stderr_tail", "")
        except (OSError, ValueError):
            tail = ""
        for line in tail.splitlines()[-5:]:
            print(f"    {line}", file=sys.stderr)


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser of ``python -m benchmark.run``."""
    parser = argparse.ArgumentParser(
        prog="python -m benchmark.run",
        description="Run a grid of RL-Zoo trainings (StaQ and baselines); resumable; see benchmark/README.md.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    grid = parser.add_argument_group("grid (a preset, explicit lists, or a preset with some fields replaced)")
    grid.add_argument("--preset", choices=sorted(PRESETS), help="named grid (see --list-presets)")
    grid.add_argument("--algos", nargs="+", help="algorithm labels: staq ppo trpo dqn mdqn ..., or staq-M<m>")
    grid.add_argument("--envs", nargs="+", help="Gymnasium env ids")
    grid.add_argument("--seeds", nargs="+", type=int, help="seeds (default without a preset: 0)")
    grid.add_argument("--steps", type=int, help="environment steps per job (-n)")
    grid.add_argument("--eval-freq", type=int, help="evaluate every this many steps (default: steps/10, <= 100K)")
    grid.add_argument("--eval-episodes", type=int, help="episodes per evaluation (default without a preset: 10)")
    grid.add_argument(
        "--hyperparams",
        nargs="+",
        metavar="[ALGO.]KEY:VALUE",
        help="extra --hyperparams overrides, for every job or for one algorithm label, e.g. staq.memory_size:50",
    )
    grid.add_argument("--list-presets", action="store_true", help="print the presets and exit")

    run = parser.add_argument_group("execution")
    run.add_argument("--out", type=Path, help="run directory (created; re-use it to resume; one runner at a time)")
    run.add_argument(
        "--wait-lock", action="store_true", help="if another runner holds --out, wait for it (default: exit 75)"
    )
    run.add_argument("--jobs", type=int, help=f"concurrent jobs (local default: cores = {default_n_jobs()})")
    run.add_argument("--launcher", choices=("local", "ray"), default="local", help="where jobs run (default: local)")
    run.add_argument("--address", default=None, help="Ray address: auto, ray://HOST:10001 (default: local Ray)")
    run.add_argument(
        "--ray-transfer",
        choices=("auto", "shared", "copy"),
        default="auto",
        help="how Ray results reach --out: shared file system, copied back, or auto-detected (default: auto)",
    )
    run.add_argument("--entry-point", default="auto", help="zoo module (auto: staq_sb3.zoo if importable)")
    run.add_argument("--num-threads", type=int, default=1, help="torch/OpenMP threads per job (default: 1)")
    run.add_argument("--job-timeout", type=float, default=None, help="seconds before a job is killed (failed)")
    run.add_argument(
        "--checkpoint-every",
        type=int,
        default=25_000,
        metavar="STEPS",
        help="off-policy jobs (staq, dqn, mdqn, ...) checkpoint every STEPS environment steps, every "
        "--checkpoint-minutes and when stopped, and a re-run resumes them from there (0 with "
        "--checkpoint-minutes 0: no checkpoints, a stopped job starts again; default: 25000)",
    )
    run.add_argument(
        "--checkpoint-minutes",
        type=float,
        default=10.0,
        metavar="MIN",
        help="wall-clock minutes between checkpoints (0: by steps only; default: 10)",
    )
    run.add_argument("--skip-failed", action="store_true", help="do not retry jobs that failed before")
    run.add_argument("--dry-run", action="store_true", help="print the jobs' commands and exit")
    run.add_argument("--report", action="store_true", help="run benchmark.report on --out at the end")
    run.add_argument("--no-live", action="store_true", help="plain progress lines even on a terminal")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parse and validate the command line."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.list_presets and args.out is None:
        parser.error("--out is required")
    if args.jobs is not None and args.jobs < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
    if args.num_threads < 1:
        parser.error(f"--num-threads must be >= 1, got {args.num_threads}")
    if args.checkpoint_every < 0 or args.checkpoint_minutes < 0:
        parser.error(
            f"--checkpoint-every and --checkpoint-minutes must be >= 0, got {args.checkpoint_every} and "
            f"{args.checkpoint_minutes}"
        )
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m benchmark.run``; returns the exit status."""
    args = parse_args(argv)
    if args.list_presets:
        for preset in PRESETS.values():
            print(f"{preset.name:12s} {len(preset.jobs()):5d} jobs  {preset.description}")
            for scope, values in preset.overrides.items():
                print(f"{'':20s}{scope}: " + " ".join(f"{k}:{v}" for k, v in values.items()))
        return 0
    out: Path = args.out
    if (problem := out_dir_problem(out)) is not None:
        print(f"benchmark.run: error: --out={out} is invalid: {problem}", file=sys.stderr)
        return 2
    try:
        jobs = plan_jobs(args)
        for job in jobs:
            job_conf_file(job)  # a label whose configuration file is missing fails here, not in a job
    except (ValueError, FileNotFoundError) as exc:
        print(f"benchmark.run: error: {exc}", file=sys.stderr)
        return 2
    entry_point = resolve_entry_point(args.entry_point)
    if entry_point in (DEFAULT_ENTRY_POINT, FALLBACK_ENTRY_POINT):  # another entry point may know other envs
        unknown = [message for env in dict.fromkeys(job.env for job in jobs) if (message := unknown_env_message(env))]
        if unknown:
            print(f"benchmark.run: error: --envs: {'; '.join(unknown)}", file=sys.stderr)
            return 2
    if entry_point == FALLBACK_ENTRY_POINT and args.entry_point == "auto":
        print(
            f"benchmark.run: staq_sb3.zoo is not importable: using {FALLBACK_ENTRY_POINT} (no staq / mdqn)",
            file=sys.stderr,
        )
    checkpoint = None
    if args.checkpoint_every or args.checkpoint_minutes:
        checkpoint = CheckpointPolicy(every_steps=args.checkpoint_every, every_seconds=60.0 * args.checkpoint_minutes)
    ctx = ExecContext(
        entry_point=entry_point, num_threads=args.num_threads, timeout_s=args.job_timeout, checkpoint=checkpoint
    )
    if args.dry_run:
        for job in jobs:
            state = "complete" if is_complete(out, job) else "to run"
            zoo_dir = job_dir(out, job) / "zoo"
            conf = job_conf_file(job)
            command = build_command(job, zoo_dir, sys.executable, entry_point, conf, ctx.num_threads, checkpoint)
            print(f"# {job.name} ({state})\n{' '.join(command)}")
        return 0

    n_jobs = args.jobs or default_n_jobs()
    launcher = make_launcher(
        args.launcher, n_jobs, args.address, args.ray_transfer, explicit_jobs=args.jobs is not None
    )
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # passed out_dir_problem, failed all the same (a race, a full disk...)
        print(f"benchmark.run: error: --out={out} is invalid: {exc.strerror or exc}", file=sys.stderr)
        return 2
    _install_sigterm_handler()
    live = False if args.no_live else None
    try:
        outcomes, complete = run_jobs(jobs, out, launcher, ctx, args.skip_failed, live, args.wait_lock)
    except LockBusy as exc:
        print(
            f"benchmark.run: error: {out} is in use by another runner, {describe_holder(exc.holder)} "
            "(wait for it with --wait-lock)",
            file=sys.stderr,
        )
        return EXIT_BUSY
    except KeyboardInterrupt:
        message = "interrupted; running jobs were stopped. Re-run the same command to resume."
        print(f"\nbenchmark.run: {message}", file=sys.stderr)
        return 130
    failures = [o for o in outcomes if o.status != "done"]
    n_done = len(complete) + len(outcomes) - len(failures)
    print(
        f"benchmark.run: {n_done}/{len(jobs)} jobs complete ({len(complete)} were already), "
        f"{len(failures)} failed. Results in {out}/jobs"
    )
    if failures:
        _print_failures(out, failures)
    if args.report:
        from benchmark import report

        report.main([str(out)])
    not_run = len(jobs) - n_done - len(failures)
    if not_run:
        print(f"benchmark.run: {not_run} job(s) not run (--skip-failed)", file=sys.stderr)
    return 1 if failures or not_run else 0


if __name__ == "__main__":
    sys.exit(main())
