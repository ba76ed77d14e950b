"""Running jobs: the marker protocol of one job, and the local / Ray launchers.

**Marker protocol** (:func:`execute_job`). A job is complete only when ``DONE.json`` exists in its
directory; it is written atomically (temporary file + ``os.replace``) after the zoo process exited 0
and left an ``evaluations.npz``, and records the command, return code, wall time and host. A process
that fails (non-zero exit, no evaluations, time-out, interrupt) leaves ``FAILED.json`` instead, with the
tail of its stderr; a process killed together with the runner leaves neither. Either way the job is
not complete: the next invocation moves its directory aside to ``RUN_DIR/attempts/...`` and runs it
again, so a partial directory can never be mistaken for a result.

**No job outlives its runner, and no two processes share a job directory.** On Linux every zoo process
is started with a parent-death signal (``prctl(PR_SET_PDEATHSIG, SIGKILL)``): when the process that
launched it dies, even by ``kill -9``, the kernel kills it. Each job directory holds ``job.lock``, an
exclusive ``flock`` held by the runner and inherited by the zoo process for as long as the job runs (it
names the process); :func:`move_aside` takes that lock before moving a directory, waiting at most
``JOB_LOCK_GRACE_S`` for a dying process, and otherwise refuses (:class:`LockBusy`). The kernel drops a
``flock`` when the last process holding it exits, so a crash never leaves a lock stuck. :class:`FileLock`
is also the one-runner-per-run-directory lock of ``benchmark.run`` (``RUN_DIR/.lock``).

**Launchers.** :class:`LocalLauncher` runs each job as its own process on this machine, ``n_jobs`` at a
time. :class:`RayLauncher` runs each job as a Ray task that executes the same command on whichever node
Ray picks; ``ray`` is imported only there. Both report to a :class:`Monitor` from the main thread.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import hashlib
import io
import json
import os
import platform
import shutil
import signal
import socket
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
import uuid
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from queue import Empty, Queue
from typing import Any, Literal, Protocol

from benchmark.grid import (
    CHECKPOINT_DIR,
    PROJECT_ROOT,
    CheckpointPolicy,
    Job,
    build_command,
    checkpoints_job,
    job_conf_file,
)

__all__ = [
    "DONE",
    "FAILED",
    "ExecContext",
    "FileLock",
    "LocalLauncher",
    "LockBusy",
    "Monitor",
    "Outcome",
    "RayLauncher",
    "execute_job",
    "find_evaluations",
    "is_complete",
    "job_dir",
    "make_launcher",
    "move_aside",
    "out_dir_problem",
]

DONE = "DONE.json"
FAILED = "FAILED.json"
JOB_JSON = "job.json"
JOB_LOCK = "job.lock"
JOB_LOCK_GRACE_S = 10.0
STDERR_TAIL_LINES = 40

Status = Literal["done", "failed", "interrupted"]


class LockBusy(RuntimeError):
    """A :class:`FileLock` is held by another live process.

    :param path: the lock file
    :param holder: what the holder wrote into it (``pid``, ``host``, ``started_at``, ``command``...);
        empty if it had not written yet
    """

    def __init__(self, path: Path, holder: dict[str, Any]) -> None:
        self.path = Path(path)
        self.holder = holder
        super().__init__(f"{self.path} is held by {describe_holder(holder)}")


def describe_holder(holder: dict[str, Any]) -> str:
    """``pid 123 on host h since 2026-...: python -m benchmark.run ...`` (what is known of a lock holder)."""
    if not holder:
        return "another process (it has not written its details yet)"
    text = f"pid {holder.get('pid', '?')} on host {holder.get('host', '?')} since {holder.get('started_at', '?')}"
    command = holder.get("command")
    if command:
        text += ": " + (" ".join(command) if isinstance(command, list) else str(command))
    return text


class FileLock:
    """An exclusive ``flock`` on ``path``, with a JSON note of who holds it written into the file.

    The kernel releases a ``flock`` when every process holding its file descriptor has exited (a crashed
    holder never leaves it stuck); a child given :attr:`fd` (``pass_fds``) keeps it held while it lives.
    The file itself stays in place (removing a lock file races with a process opening it).

    :param path: the lock file (created if missing)
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.fd: int | None = None

    def acquire(self, wait: bool | float = False, note: dict[str, Any] | None = None) -> FileLock:
        """Take the lock and write ``note`` into the file.

        :param wait: ``False``: fail at once if it is held; ``True``: block until it is free; a number: wait at
            most that many seconds
        :raises LockBusy: still held by another process
        :return: ``self``
        """
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            if wait is True:
                fcntl.flock(fd, fcntl.LOCK_EX)
            else:
                deadline = time.monotonic() + float(wait)
                while not _try_flock(fd):
                    if time.monotonic() >= deadline:
                        raise LockBusy(self.path, _read_note(fd))
                    time.sleep(0.05)
        except BaseException:
            os.close(fd)
            raise
        self.fd = fd
        self.write_note(note or {})
        return self

    def write_note(self, note: dict[str, Any]) -> None:
        """Replace the note in the file (the lock must be held)."""
        assert self.fd is not None, "FileLock.write_note: the lock is not held"
        data = json.dumps(note, sort_keys=True).encode()
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, data, 0)

    def release(self) -> None:
        """Drop the lock (a child still holding the descriptor keeps it held)."""
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def __enter__(self) -> FileLock:
        return self if self.fd is not None else self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def _try_flock(fd: int) -> bool:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return False
        raise
    return True


def _read_note(fd: int) -> dict[str, Any]:
    try:
        note = json.loads(os.pread(fd, 1 << 16, 0) or b"{}")
    except (OSError, ValueError):
        return {}
    return note if isinstance(note, dict) else {}


def lock_note(**extra: Any) -> dict[str, Any]:
    """What a lock holder writes: this process' pid, host, start time and command line, plus ``extra``."""
    return {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started_at": _utc_now(),
        "command": list(getattr(sys, "orig_argv", sys.argv)),
        **extra,
    }


def out_dir_problem(path: Path) -> str | None:
    """Why ``path`` cannot be used (created if missing) as a writable output directory, or ``None``.

    Creates nothing: checks that ``path`` is not a file and that it, or its nearest existing ancestor,
    is a directory this process may write to.
    """
    path = Path(os.path.abspath(path))
    if path.exists() and not path.is_dir():
        return "it is a file, not a directory"
    existing = path
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        return f"{existing} is a file, not a directory"
    if not os.access(existing, os.W_OK | os.X_OK):
        return f"{existing} is not writable"
    return None


def job_dir(run_dir: Path, job: Job) -> Path:
    """Directory of ``job`` in ``run_dir``."""
    return Path(run_dir) / "jobs" / job.relpath


def is_complete(run_dir: Path, job: Job) -> bool:
    """Whether ``job`` has a ``DONE.json`` marker in ``run_dir``."""
    return (job_dir(run_dir, job) / DONE).is_file()


def find_evaluations(directory: Path) -> Path | None:
    """The ``evaluations.npz`` RL-Zoo's EvalCallback wrote under ``directory/zoo``, or ``None``."""
    found = sorted((Path(directory) / "zoo").glob("**/evaluations.npz"))
    return found[-1] if found else None


SOURCE_PATHS = ("staq_sb3", "hyperparams", "benchmark", "setup.cfg", ":(exclude)benchmark/results")
"""What a job's result depends on in the source tree (``git status`` of these decides ``dirty``): the
committed results under ``benchmark/results`` are not code, and results being added there are no change."""


def source_version(root: Path = PROJECT_ROOT) -> dict[str, Any]:
    """The code a job runs: ``{"commit": <HEAD of the git tree at root> | None, "dirty": bool | None}``.

    ``dirty``: :data:`SOURCE_PATHS` differ from the commit (uncommitted or untracked changes). ``None``
    values when ``root`` is not a git checkout or git is missing (an installed copy).
    """

    def git(*args: str) -> str | None:
        try:
            proc = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return proc.stdout if proc.returncode == 0 else None

    head = git("rev-parse", "HEAD")
    if head is None:
        return {"commit": None, "dirty": None}
    status = git("status", "--porcelain", "--", *SOURCE_PATHS)
    return {"commit": head.strip(), "dirty": None if status is None else bool(status.strip())}


def machine_info() -> dict[str, Any]:
    """What ran a job: CPU model, logical cores (and those this process may use), architecture, OS, Python and the
    versions of torch, Stable-Baselines3, sb3-contrib, RL-Zoo and Gymnasium (read from their metadata, not imported)."""
    from importlib import metadata

    model, flags = None, None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if model is None and key.strip().lower() in ("model name", "hardware", "cpu model"):
                model = value.strip()
            if flags is None and key.strip().lower() == "flags":  # what the kernels' speed depends on
                flags = sorted(
                    set(value.split()) & {"avx", "avx2", "fma", "f16c", "avx512f", "avx512_bf16", "amx_bf16"}
                )
    except OSError:
        pass
    try:
        usable: int | None = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = None
    versions = {}
    for package in ("torch", "stable-baselines3", "sb3-contrib", "rl-zoo3", "gymnasium"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = None
    return {
        "host": socket.gethostname(),
        "cpu": model or platform.processor() or None,
        "cpu_flags": flags,
        "logical_cpus": os.cpu_count(),
        "usable_cpus": usable,
        "machine": platform.machine(),
        "os": platform.platform(),
        "python": platform.python_version(),
        "versions": versions,
    }


def _utc_now() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` to ``path`` so that readers see either nothing or the whole file."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def move_aside(run_dir: Path, job: Job, grace_s: float | None = None) -> Path | None:
    """Move an incomplete (partial or failed) job directory to ``RUN_DIR/attempts/<relpath>/<UTC time>``.

    The directory's ``job.lock`` is taken first: a process still running in it (one that is dying, or
    one that outlived its runner where there is no parent-death signal) is waited for at most
    ``grace_s`` seconds (default ``JOB_LOCK_GRACE_S``), then the directory is left where it is.

    :return: where it went, or ``None`` if there was nothing to move
    :raises RuntimeError: if the job is complete (a result is never moved)
    :raises LockBusy: a live process still holds the job directory
    """
    directory = job_dir(run_dir, job)
    if not directory.exists():
        return None
    if (directory / DONE).is_file():
        raise RuntimeError(f"refusing to move aside the completed job {directory}")
    with FileLock(directory / JOB_LOCK).acquire(wait=JOB_LOCK_GRACE_S if grace_s is None else grace_s):
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S%fZ")
        target = Path(run_dir) / "attempts" / job.relpath / stamp
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(directory), str(target))
    return target


def stderr_tail(path: Path, n_lines: int = STDERR_TAIL_LINES, max_bytes: int = 64_000) -> str:
    """Last ``n_lines`` lines of a log file (progress-bar carriage returns collapsed)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - max_bytes))
            text = f.read().decode("utf-8", errors="replace")
    except OSError:
        return ""
    lines = [line.rsplit("\r", 1)[-1] for line in text.splitlines()]
    return "\n".join([line for line in lines if line.strip()][-n_lines:])


@dataclass
class ExecContext:
    """How jobs are executed (shared by every job of an invocation).

    :param entry_point: module run as ``python -m ENTRY`` (see :func:`benchmark.grid.build_command`)
    :param python: interpreter (``None``: the executing process' own)
    :param num_threads: torch / OpenMP threads per job
    :param timeout_s: wall-clock limit per job in seconds (``None``: none)
    :param project_root: source tree put on the job's ``PYTHONPATH`` (skipped if absent on the node)
    :param env: extra environment variables of the job processes (applied on the executing node)
    :param checkpoint: how often resumable jobs checkpoint (``None``: never; a stopped job starts again)
    """

    entry_point: str
    python: str | None = None
    num_threads: int = 1
    timeout_s: float | None = None
    project_root: str = str(PROJECT_ROOT)
    env: dict[str, str] = field(default_factory=dict)
    checkpoint: CheckpointPolicy | None = None


@dataclass
class Outcome:
    """Result of one job execution.

    :param job: the job
    :param status: ``"done"``, ``"failed"`` or ``"interrupted"``
    :param wall_time_s: seconds the process ran
    :param returncode: process exit status (``None`` if it never started)
    :param message: short reason of a failure
    :param host: node that ran it
    """

    job: Job
    status: Status
    wall_time_s: float
    returncode: int | None
    message: str = ""
    host: str = field(default_factory=socket.gethostname)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (for Ray)."""
        data = asdict(self)
        data["job"] = self.job.identity()
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Outcome:
        """Inverse of :meth:`to_dict`."""
        return cls(**{**data, "job": Job.from_identity(data["job"])})


def _child_env(ctx: ExecContext) -> dict[str, str]:
    env = {**os.environ, **ctx.env}
    threads = str(ctx.num_threads)
    env.update(
        OMP_NUM_THREADS=threads,
        MKL_NUM_THREADS=threads,
        OPENBLAS_NUM_THREADS=threads,
        MPLBACKEND="Agg",
        PYTHONUNBUFFERED="1",
    )
    if Path(ctx.project_root).is_dir():
        env["PYTHONPATH"] = os.pathsep.join(p for p in (ctx.project_root, env.get("PYTHONPATH", "")) if p)
    return env


PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _die_with_parent_fn() -> Any:
    """A ``preexec_fn`` that makes the child get SIGKILL when the thread that started it exits (Linux).

    That thread waits for the child (a job's worker thread, or the Ray task), so the child dies with it
    or with its whole process, ``kill -9`` included. ``None`` elsewhere. ``prctl`` is looked up here, in the parent, so the child (forked from a process
    with threads) only makes one foreign call. The parent's pid is checked after the call: a parent that
    died before it would otherwise go unnoticed.
    """
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    parent = os.getpid()

    def die_with_parent() -> None:
        prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        if os.getppid() != parent:
            os.kill(os.getpid(), signal.SIGKILL)

    return die_with_parent


CHECKPOINT_GRACE_S = 180.0
"""How long a stopped job that checkpoints gets to finish its step and write its checkpoint before SIGKILL."""


def latest_job_checkpoint(directory: Path) -> tuple[Path, int] | None:
    """The newest complete checkpoint of a job directory and its step (see :mod:`staq_sb3.resume`), or None."""
    found = []
    for folder in (Path(directory) / CHECKPOINT_DIR).glob("step-*"):
        step = folder.name.removeprefix("step-")
        if step.isdigit() and (folder / "meta.json").is_file():
            found.append((int(step), folder))
    if not found:
        return None
    step, folder = max(found)
    return folder, step


def _kill(proc: subprocess.Popen[bytes], grace_s: float = 5.0) -> None:
    """Terminate the process group of ``proc`` (SIGTERM, then SIGKILL after ``grace_s``)."""
    if proc.poll() is not None:
        return
    for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 30.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait_s)
            return
        except subprocess.TimeoutExpired:
            continue


def execute_job(
    job: Job,
    run_dir: Path,
    ctx: ExecContext,
    cancel: threading.Event | None = None,
) -> Outcome:
    """Run one job to completion in its directory and write its marker.

    Moves an earlier incomplete attempt aside (:func:`move_aside`: never one a live process still holds),
    takes the new directory's ``job.lock`` (the zoo process inherits it), writes ``job.json``, runs the zoo
    command (killed with its launcher, see the module docstring) with stdout and
    stderr in ``stdout.log`` / ``stderr.log`` (cwd: the job directory, so stray files stay there), then
    writes ``DONE.json`` (exit 0 and an ``evaluations.npz`` exists) or ``FAILED.json``. Both markers repeat
    ``job.json`` (identity, command, config file and its SHA-256, host, source commit, start time) and add the return code,
    wall time and end time; ``FAILED.json`` adds the reason and the stderr tail.

    :param job: the job
    :param run_dir: run directory (``--out``)
    :param ctx: execution settings
    :param cancel: set it to stop the job (the process group is killed, ``FAILED.json`` says "interrupted")
    :return: the outcome; a job already complete is not re-run and returns ``"done"`` with its recorded data
    :raises LockBusy: the job's directory is still held by a live process (nothing was touched)
    """
    # Absolute: the zoo command runs with the job directory as cwd, and its -f must not be relative to it
    run_dir = Path(run_dir).resolve()
    directory = job_dir(run_dir, job)
    if (directory / DONE).is_file():
        recorded = json.loads((directory / DONE).read_text())
        return Outcome(job, "done", float(recorded.get("wall_time_s", 0.0)), 0, "already complete")
    resumable = checkpoints_job(job, ctx.entry_point, ctx.checkpoint) and (directory / JOB_JSON).is_file()
    if resumable and latest_job_checkpoint(directory) is not None:
        with FileLock(directory / JOB_LOCK).acquire(wait=JOB_LOCK_GRACE_S, note=lock_note()) as lock:
            return _run_in(job, directory, ctx, lock, cancel, resume=True)
    move_aside(run_dir, job)
    directory.mkdir(parents=True)
    with FileLock(directory / JOB_LOCK).acquire(note=lock_note()) as lock:
        return _run_in(job, directory, ctx, lock, cancel)


def _recorded_wall_time(marker: Path) -> float:
    """The ``wall_time_s`` a ``FAILED.json`` records (0 when there is none or it cannot be read)."""
    try:
        return float(json.loads(marker.read_text()).get("wall_time_s", 0.0))
    except (OSError, ValueError, AttributeError):
        return 0.0


def _threads_of(command: list[str] | None) -> str | None:
    if not command or "--num-threads" not in command:
        return None
    return command[command.index("--num-threads") + 1]


def _resume_refusal(
    record: dict[str, Any], current: dict[str, Any], conf_sha256: str | None, command: list[str]
) -> str | None:
    """Why a job's checkpoint may not be resumed by this code (None: it may): a resume continues one run, under
    the commit, configuration file and thread count that started it."""
    if _threads_of(record.get("command")) != _threads_of(command):
        return (
            f"it ran with --num-threads {_threads_of(record.get('command'))}, this runner gives {_threads_of(command)}"
        )
    started = record.get("source") or {}
    if started.get("commit") is None or current.get("commit") is None:
        return "the commit that started it or this code's is unknown (not a git checkout)"
    if started.get("dirty") or current.get("dirty"):
        return "it or this code has uncommitted changes to the sources"
    if started["commit"] != current["commit"]:
        return f"it was started at commit {started['commit'][:12]}, this code is {current['commit'][:12]}"
    if record.get("conf_sha256") != conf_sha256:
        return "its configuration file changed since it started"
    return None


def _run_in(
    job: Job,
    directory: Path,
    ctx: ExecContext,
    lock: FileLock,
    cancel: threading.Event | None,
    resume: bool = False,
) -> Outcome:
    """Body of :func:`execute_job` in the fresh (or, ``resume``, the checkpointed), locked ``directory``."""
    done_path = directory / DONE
    python = ctx.python or sys.executable
    conf_file = job_conf_file(job, Path(ctx.project_root))
    checkpoint = ctx.checkpoint if checkpoints_job(job, ctx.entry_point, ctx.checkpoint) else None
    command = build_command(job, directory / "zoo", python, ctx.entry_point, conf_file, ctx.num_threads, checkpoint)
    conf_sha256 = hashlib.sha256(conf_file.read_bytes()).hexdigest() if conf_file else None
    source = source_version(Path(ctx.project_root))
    log_mode = "wb"
    if resume:
        record: dict[str, Any] = json.loads((directory / JOB_JSON).read_text())
        latest = latest_job_checkpoint(directory)
        assert latest is not None
        before = _recorded_wall_time(directory / FAILED)  # the stopped attempt's, kept on record
        refusal = _resume_refusal(record, source, conf_sha256, command)
        if refusal is not None:
            message = (
                f"resume refused: {refusal}. Run it as it was started (a clone pinned at its commit), or remove "
                f"{directory / CHECKPOINT_DIR} to start it again from step 0"
            )
            _write_failed(directory, record, None, before, message)  # for the resume that will come
            return Outcome(job, "failed", 0.0, None, message)
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S%fZ")
        if (directory / "zoo").exists():  # the resumed zoo process writes the same folders anew, whole
            (directory / "resumed" / stamp).mkdir(parents=True)
            shutil.move(str(directory / "zoo"), str(directory / "resumed" / stamp / "zoo"))
        (directory / FAILED).unlink(missing_ok=True)
        record["command"] = command
        resume_entry = {
            "checkpoint": latest[0].name,
            "num_timesteps": latest[1],
            "at": _utc_now(),
            "host": socket.gethostname(),
            "machine": machine_info(),
            "stopped_attempt_wall_time_s": round(before, 3),
        }
        record["resumes"] = [*record.get("resumes", []), resume_entry]
        log_mode = "ab"
        before_machine, now_machine = (record.get("machine") or {}), resume_entry["machine"]
        moved = {k: (before_machine.get(k), now_machine.get(k)) for k in ("cpu", "cpu_flags", "versions")}
        moved = {k: v for k, v in moved.items() if v[0] != v[1]}
    else:
        moved = {}
        record = {
            "job": job.identity(),
            "command": command,
            "entry_point": ctx.entry_point,
            "conf_file": str(conf_file) if conf_file else None,
            "conf_sha256": conf_sha256,
            "host": socket.gethostname(),
            "machine": machine_info(),
            "source": source,
            "started_at": _utc_now(),
        }
    _write_json_atomic(directory / JOB_JSON, record)

    start = time.monotonic()
    status: Status = "failed"
    message = ""
    returncode: int | None = None
    grace = CHECKPOINT_GRACE_S if checkpoint is not None else 5.0
    with open(directory / "stdout.log", log_mode) as out, open(directory / "stderr.log", log_mode) as err:
        if resume:
            err.write(f"benchmark.run: resuming from {CHECKPOINT_DIR}/{latest[0].name} at {_utc_now()}\n".encode())
            if moved:  # a valid continuation, not bit for bit the uninterrupted run
                err.write(f"benchmark.run: the job started on another machine or packages: {moved}\n".encode())
            err.flush()
        proc = subprocess.Popen(
            command,
            cwd=directory,
            env=_child_env(ctx),
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=err,
            start_new_session=True,  # its own process group: killed as a whole on interrupt / time-out
            pass_fds=(lock.fd,),  # holds job.lock while it lives, even if it outlived this process
            preexec_fn=_die_with_parent_fn(),
        )
        lock.write_note(lock_note(pid=proc.pid, runner_pid=os.getpid()))
        try:
            while True:
                try:
                    returncode = proc.wait(timeout=0.5)
                    break
                except subprocess.TimeoutExpired:
                    pass
                if cancel is not None and cancel.is_set():
                    _kill(proc, grace)
                    status, message = "interrupted", "interrupted by the runner"
                    break
                if ctx.timeout_s is not None and time.monotonic() - start > ctx.timeout_s:
                    _kill(proc, grace)
                    message = f"timed out after {ctx.timeout_s:g} s"
                    break
        except BaseException:  # KeyboardInterrupt, Ray cancellation: never leave the process behind
            _kill(proc, grace)
            _write_failed(directory, record, proc.returncode, time.monotonic() - start, "interrupted")
            raise
    wall = time.monotonic() - start
    returncode = proc.returncode if returncode is None else returncode

    if not message:
        if returncode != 0:
            message = f"exit status {returncode}"
        elif (evaluations := find_evaluations(directory)) is None:
            message = "exit status 0 but no evaluations.npz was written"
        else:
            status = "done"
            earlier = sum(float(r.get("stopped_attempt_wall_time_s", 0.0)) for r in record.get("resumes", []))
            done = {
                **record,
                "returncode": returncode,
                "wall_time_s": round(wall + earlier, 3),  # every attempt's (steps redone after a resume included)
                "finished_at": _utc_now(),
                "evaluations": evaluations.relative_to(directory).as_posix(),
            }
            _write_json_atomic(done_path, done)
            shutil.rmtree(directory / CHECKPOINT_DIR, ignore_errors=True)  # a finished job needs none
            return Outcome(job, "done", wall, returncode)
    if checkpoint is not None and (latest := latest_job_checkpoint(directory)) is not None:
        message += f"; checkpoint at step {latest[1]}: re-run the same command to resume"
    _write_failed(directory, record, returncode, wall, message)
    return Outcome(job, status, wall, returncode, message)


def _write_failed(directory: Path, record: dict[str, Any], returncode: int | None, wall: float, message: str) -> None:
    _write_json_atomic(
        directory / FAILED,
        {
            **record,
            "returncode": returncode,
            "wall_time_s": round(wall, 3),
            "finished_at": _utc_now(),
            "reason": message,
            "stderr_tail": stderr_tail(directory / "stderr.log"),
        },
    )


def _in_use_message(exc: LockBusy) -> str:
    return f"its directory is still in use by {describe_holder(exc.holder)}; left in place, not run"


class Monitor(Protocol):
    """Receives a launcher's events, always from the main thread."""

    def started(self, job: Job) -> None:
        """``job`` was launched (local: its process started; Ray: its task was submitted)."""

    def finished(self, outcome: Outcome) -> None:
        """A launched job ended."""

    def tick(self) -> None:
        """Called about twice a second while jobs run."""


class LocalLauncher:
    """Run every job as a process on this machine, ``n_jobs`` at a time.

    :param n_jobs: maximum number of concurrent processes
    """

    def __init__(self, n_jobs: int) -> None:
        if n_jobs < 1:
            raise ValueError(f"LocalLauncher: n_jobs must be >= 1, got {n_jobs}")
        self.n_jobs = n_jobs

    def run(self, jobs: Sequence[Job], run_dir: Path, ctx: ExecContext, monitor: Monitor) -> list[Outcome]:
        """Execute ``jobs``; on KeyboardInterrupt every running process is killed, then the interrupt re-raised."""
        events: Queue[tuple[str, Any]] = Queue()
        cancel = threading.Event()

        def work(job: Job) -> Outcome:
            if cancel.is_set():
                return Outcome(job, "interrupted", 0.0, None, "not started")
            events.put(("started", job))
            try:
                outcome = execute_job(job, run_dir, ctx, cancel)
            except LockBusy as exc:
                outcome = Outcome(job, "failed", 0.0, None, _in_use_message(exc))
            except Exception as exc:
                outcome = Outcome(job, "failed", 0.0, None, f"runner error: {exc!r}")
            events.put(("finished", outcome))
            return outcome

        outcomes: list[Outcome] = []
        pool = ThreadPoolExecutor(max_workers=self.n_jobs, thread_name_prefix="benchmark-job")
        futures: list[Future[Outcome]] = [pool.submit(work, job) for job in jobs]
        try:
            while len(outcomes) < len(jobs):
                try:
                    kind, payload = events.get(timeout=0.5)
                except Empty:
                    monitor.tick()
                    continue
                if kind == "started":
                    monitor.started(payload)
                else:
                    outcomes.append(payload)
                    monitor.finished(payload)
        except BaseException:
            cancel.set()
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
        for future in futures:
            future.result()
        return outcomes


# ------------------------------------------------------------------------------------------------ Ray launcher
RAY_TOKEN = ".ray-token"
Transfer = Literal["auto", "shared", "copy"]


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise ImportError(
            "the Ray launcher needs ray: pip install 'staq_sb3[ray]' (or pip install 'ray[default]')"
        ) from exc
    return ray


def _tar_dir(directory: Path) -> bytes:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz") as tar:
        tar.add(directory, arcname=".")
    return buffer.getvalue()


def _ray_execute(
    identity: dict[str, Any], run_dir: str, ctx: dict[str, Any], token: str, transfer: str
) -> dict[str, Any]:
    """Body of the Ray task: run the job on this node, in place (shared file system) or in a temporary folder.

    :return: ``{"outcome": Outcome.to_dict(), "archive": tar.gz bytes of the job directory or None}``
    """
    job = Job.from_identity(identity)
    exec_ctx = ExecContext(**{**ctx, "python": None})  # the node's own interpreter
    try:
        shared = (Path(run_dir) / RAY_TOKEN).read_text().strip() == token
    except OSError:
        shared = False
    if transfer == "shared" or (transfer == "auto" and shared):
        try:
            outcome = execute_job(job, Path(run_dir), exec_ctx)
        except LockBusy as exc:
            outcome = Outcome(job, "failed", 0.0, None, _in_use_message(exc))
        return {"outcome": outcome.to_dict(), "archive": None}
    with tempfile.TemporaryDirectory(prefix="staq-benchmark-") as tmp:
        outcome = execute_job(job, Path(tmp), exec_ctx)
        archive = _tar_dir(job_dir(Path(tmp), job))
    return {"outcome": outcome.to_dict(), "archive": archive}


def _unpack(archive: bytes, run_dir: Path, job: Job) -> None:
    """Install a job directory shipped back by a Ray task (atomically: extract beside, then rename)."""
    move_aside(run_dir, job)
    target = job_dir(run_dir, job)
    target.parent.mkdir(parents=True, exist_ok=True)
    incoming = target.with_name(f".{target.name}.incoming-{uuid.uuid4().hex[:8]}")
    with tarfile.open(fileobj=io.BytesIO(archive), mode="r:gz") as tar:
        tar.extractall(incoming, filter="data")
    os.replace(incoming, target)


class RayLauncher:
    """Run every job as a Ray task executing the same zoo command on whichever node Ray schedules it.

    Results reach ``run_dir`` directly when it is on a file system the node shares with the driver (detected
    with a token file), otherwise the task ships the job directory back as a tar.gz (``transfer="copy"``).
    Each node needs this project's Python environment (``pip install -e '.[ray]'``); the ``benchmark``
    code itself is sent by value.

    :param address: Ray address (``"auto"``, ``"ray://host:10001"``); ``None`` starts a local instance
        unless Ray is already initialised
    :param transfer: ``"auto"`` (shared file system if detected, else copy), ``"shared"`` or ``"copy"``
    :param cpus_per_job: Ray CPUs reserved per task
    :param max_in_flight: cap on submitted-but-unfinished tasks (``None``: submit everything, Ray queues)
    :param init_kwargs: extra ``ray.init`` keyword arguments (e.g. ``num_cpus`` for a local instance)
    """

    def __init__(
        self,
        address: str | None = None,
        transfer: Transfer = "auto",
        cpus_per_job: float = 1.0,
        max_in_flight: int | None = None,
        init_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if transfer not in ("auto", "shared", "copy"):
            raise ValueError(f"RayLauncher: transfer must be 'auto', 'shared' or 'copy', got {transfer!r}")
        if cpus_per_job <= 0:
            raise ValueError(f"RayLauncher: cpus_per_job must be > 0, got {cpus_per_job}")
        if max_in_flight is not None and max_in_flight < 1:
            raise ValueError(f"RayLauncher: max_in_flight must be >= 1 or None, got {max_in_flight}")
        self.address = address
        self.transfer = transfer
        self.cpus_per_job = cpus_per_job
        self.max_in_flight = max_in_flight
        self.init_kwargs = init_kwargs or {}

    def run(self, jobs: Sequence[Job], run_dir: Path, ctx: ExecContext, monitor: Monitor) -> list[Outcome]:
        """Execute ``jobs`` as Ray tasks; on KeyboardInterrupt the tasks are cancelled, then the interrupt re-raised."""
        ray = _import_ray()
        import benchmark.grid

        for module in (benchmark.grid, sys.modules[__name__]):  # nodes need not have the benchmark package
            ray.cloudpickle.register_pickle_by_value(module)
        if not ray.is_initialized():
            ray.init(address=self.address, **self.init_kwargs)
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        token = uuid.uuid4().hex
        (run_dir / RAY_TOKEN).write_text(token)
        task = ray.remote(num_cpus=self.cpus_per_job, max_retries=0)(_ray_execute)
        ctx_dict = asdict(ctx)

        pending = list(jobs)
        in_flight: dict[Any, Job] = {}
        outcomes: list[Outcome] = []
        cap = self.max_in_flight or len(jobs) or 1
        try:
            while pending or in_flight:
                while pending and len(in_flight) < cap:
                    job = pending.pop(0)
                    ref = task.remote(job.identity(), str(run_dir.resolve()), ctx_dict, token, self.transfer)
                    in_flight[ref] = job
                    monitor.started(job)
                ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=0.5)
                if not ready:
                    monitor.tick()
                    continue
                for ref in ready:
                    job = in_flight.pop(ref)
                    outcome = self._collect(ray, ref, job, run_dir)
                    outcomes.append(outcome)
                    monitor.finished(outcome)
        except BaseException:
            for ref in in_flight:
                ray.cancel(ref)  # KeyboardInterrupt inside the task: execute_job kills the zoo process
            raise
        return outcomes

    @staticmethod
    def _collect(ray: Any, ref: Any, job: Job, run_dir: Path) -> Outcome:
        try:
            result = ray.get(ref)
        except Exception as exc:
            return Outcome(job, "failed", 0.0, None, f"ray task failed: {type(exc).__name__}: {exc}")
        outcome = Outcome.from_dict(result["outcome"])
        if result["archive"] is not None:
            try:
                _unpack(result["archive"], run_dir, job)
            except LockBusy as exc:
                return Outcome(job, "failed", outcome.wall_time_s, outcome.returncode, _in_use_message(exc))
        return outcome


def make_launcher(
    kind: str,
    n_jobs: int,
    address: str | None = None,
    transfer: Transfer = "auto",
    explicit_jobs: bool = False,
) -> LocalLauncher | RayLauncher:
    """Launcher for ``--launcher`` (``"local"`` or ``"ray"``); for Ray, ``--jobs`` caps in-flight tasks if given."""
    if kind == "local":
        return LocalLauncher(n_jobs)
    if kind == "ray":
        return RayLauncher(address=address, transfer=transfer, max_in_flight=n_jobs if explicit_jobs else None)
    raise ValueError(f"unknown launcher {kind!r}; use 'local' or 'ray'")
