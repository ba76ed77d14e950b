"""Compact copies of a benchmark run, small enough to commit: ``python -m benchmark.archive RUN_DIR DEST``.

A finished job directory holds its model (StaQ's stack of M=300 networks is ~80 MB), the best model, monitor
logs and the zoo process' output. The report needs none of that; it reads ``job.json``, ``DONE.json`` and the
``evaluations.npz`` that ``DONE.json`` names. A *compact job* keeps exactly those, at the same relative paths,
plus what tells how the job was run and how it trained:

- ``job.json``, ``DONE.json``: identity, command, config file hash, host, wall time (the runner's markers);
- ``zoo/**/evaluations.npz``: RL-Zoo's EvalCallback file (what every table and plot is made from);
- ``zoo/**/config.yml``, ``zoo/**/args.yml``, ``zoo/**/command.txt``: the hyperparameters RL-Zoo used;
- ``train_log.csv``: the SB3 logger's tables of ``stdout.log`` as one row per dump (``rollout/ep_rew_mean``,
  ``train/kl``, ``train/policy_entropy``, ...). An archive of an archive copies it as it is.

Model zips, replay buffers, monitor files and raw logs are left out. A directory of compact jobs is a run
directory for both halves of the benchmark: ``benchmark.report DEST`` makes the same tables and plots as on
``RUN_DIR``, and ``benchmark.run --out DEST`` (same grid) counts the compact jobs as complete (their
``DONE.json``) and runs only the others. Job identity, hashes and folder layout are the runner's
(:mod:`benchmark.grid`); this module only copies.

Only complete jobs (``DONE.json``) are archived. A job already in ``DEST`` is left alone (``--overwrite``
replaces it); each job is written to a temporary folder first and moved into place, so an interrupted
archive never leaves a half-copied job that looks complete.

Examples::

    python -m benchmark.archive runs/cpu benchmark/results/cpu-classic          # after (or during) a run
    python -m benchmark.archive benchmark/results/cpu-classic runs/cpu          # resume elsewhere: copy back,
    python -m benchmark.run --preset cpu --out runs/cpu                          # then run what is missing
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import sys
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from benchmark.launchers import DONE, JOB_JSON, find_evaluations

__all__ = ["TRAIN_LOG", "ArchiveSummary", "archive_run", "compact_job", "main", "parse_sb3_stdout"]

TRAIN_LOG = "train_log.csv"
"""Name of the compact training log (the SB3 logger's stdout tables as CSV) in a compact job."""

_ZOO_METADATA = ("config.yml", "args.yml", "command.txt")


def parse_sb3_stdout(text: str) -> list[dict[str, str]]:
    """The tables SB3's ``HumanOutputFormat`` printed, as one dict per dump (``"train/kl"`` -> ``"0.0123"``).

    A table is a block of ``| key | value |`` lines between dashed lines; a line with an empty value is a
    section header (``| rollout/ |  |``) whose name prefixes the indented keys below it. Other lines are
    ignored.
    """
    rows: list[dict[str, str]] = []
    current: dict[str, str] = {}
    section = ""
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("|") and stripped.endswith("|") and stripped.count("|") == 3:
            raw_key, raw_value = stripped[1:-1].split("|")
            key, value = raw_key.strip(), raw_value.strip()
            if not value:
                section = key
            elif key:  # SB3 indents the keys of a section by 3 more spaces
                current[section + key if section and raw_key.startswith("  ") else key] = value
        elif stripped and set(stripped) == {"-"}:
            if current:
                rows.append(current)
            current, section = {}, ""
    if current:
        rows.append(current)
    return rows


def _write_train_log(rows: Sequence[dict[str, str]], path: Path) -> None:
    columns: list[str] = []
    for row in rows:
        columns.extend(key for key in row if key not in columns)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)


def compact_job(source: Path, dest: Path) -> list[Path]:
    """Copy the compact form of the complete job directory ``source`` into ``dest`` (created).

    :return: the files written, relative to ``dest``
    :raises ValueError: ``source`` has no ``DONE.json``, or no ``evaluations.npz`` where ``DONE.json`` says
    """
    source, dest = Path(source), Path(dest)
    done_path = source / DONE
    if not done_path.is_file():
        raise ValueError(f"{source} is not a complete job (no {DONE})")
    recorded = json.loads(done_path.read_text()).get("evaluations")
    evaluations = source / recorded if recorded else find_evaluations(source)
    if evaluations is None or not evaluations.is_file():
        raise ValueError(f"{source}: {DONE} names no existing evaluations.npz ({recorded!r})")
    keep = [source / JOB_JSON, done_path, evaluations]
    for name in _ZOO_METADATA:
        keep += sorted((source / "zoo").glob(f"**/{name}"))
    written: list[Path] = []
    for path in keep:
        if not path.is_file():
            continue
        relative = path.relative_to(source)
        (dest / relative).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(path, dest / relative)
        written.append(relative)
    if (source / "stdout.log").is_file():
        rows = parse_sb3_stdout((source / "stdout.log").read_text(errors="replace"))
        if rows:
            _write_train_log(rows, dest / TRAIN_LOG)
            written.append(Path(TRAIN_LOG))
    elif (source / TRAIN_LOG).is_file():  # archiving an archive
        shutil.copy2(source / TRAIN_LOG, dest / TRAIN_LOG)
        written.append(Path(TRAIN_LOG))
    return written


@dataclass
class ArchiveSummary:
    """What :func:`archive_run` did, as job paths relative to ``jobs/``."""

    copied: list[str] = field(default_factory=list)
    already: list[str] = field(default_factory=list)
    incomplete: list[str] = field(default_factory=list)


def archive_run(run_dir: Path, dest: Path, overwrite: bool = False) -> ArchiveSummary:
    """Copy the compact form of every complete job of ``run_dir`` into ``dest/jobs/<same relative path>``.

    :param run_dir: a ``benchmark.run`` output directory, or another archive
    :param dest: the archive (created); may already hold jobs
    :param overwrite: replace jobs that ``dest`` holds already (default: leave them)
    :raises FileNotFoundError: ``run_dir`` has no ``jobs/`` folder
    """
    run_dir, dest = Path(run_dir), Path(dest)
    jobs_root = run_dir / "jobs"
    if not jobs_root.is_dir():
        raise FileNotFoundError(f"{run_dir} is not a benchmark run directory (no jobs/ folder)")
    summary = ArchiveSummary()
    for job_json in sorted(jobs_root.glob(f"**/{JOB_JSON}")):
        source = job_json.parent
        relative = source.relative_to(jobs_root).as_posix()
        if not (source / DONE).is_file():
            summary.incomplete.append(relative)
            continue
        target = dest / "jobs" / relative
        if (target / DONE).is_file() and not overwrite:
            summary.already.append(relative)
            continue
        staging = target.with_name(f".{target.name}.{uuid.uuid4().hex}.tmp")
        try:
            compact_job(source, staging)
            if target.exists():
                shutil.rmtree(target)
            os.replace(staging, target)
        finally:
            if staging.exists():
                shutil.rmtree(staging)
        summary.copied.append(relative)
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m benchmark.archive``; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m benchmark.archive",
        description="Copy the complete jobs of a benchmark run in compact form (evaluations and markers, "
        "no models): the copy can be committed, reported on, and resumed from.",
    )
    parser.add_argument("run_dir", type=Path, help="benchmark.run output directory (or an archive)")
    parser.add_argument("dest", type=Path, help="archive directory (created; jobs already there are kept)")
    parser.add_argument("--overwrite", action="store_true", help="replace jobs the archive holds already")
    args = parser.parse_args(argv)
    try:
        summary = archive_run(args.run_dir, args.dest, overwrite=args.overwrite)
    except (FileNotFoundError, ValueError) as exc:
        print(f"benchmark.archive: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"benchmark.archive: {len(summary.copied)} job(s) copied to {args.dest}, {len(summary.already)} already "
        f"there, {len(summary.incomplete)} incomplete job(s) left out"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
