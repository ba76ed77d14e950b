"""The committed result blocks: each block's README names one ``benchmark.run`` command per run folder, and a dry
run of that command plans exactly the block's job folders (same identities: label, env, seed, budget,
evaluation protocol, overrides). A block still being made starts its README with ``**Status: N of M jobs
complete**``: its N jobs are among the command's M."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from benchmark import run as bench_run

RESULTS = Path(__file__).resolve().parent.parent / "benchmark" / "results"
STATUS = re.compile(r"^\*\*Status: (\d+) of (\d+) jobs complete\*\*", re.MULTILINE)
COMMAND = re.compile(r"^\s*(python -m benchmark\.run (?:[^\n]*\\\n)*[^\n]*)", re.MULTILINE)


def _rebuild_commands() -> dict[str, list[str]]:
    """Per run folder (relative to benchmark/results), the argv of every README command whose --out is
    ``runs/<that folder>``."""
    found: dict[str, list[str]] = {}
    for readme in sorted(RESULTS.glob("**/README.md")):
        for match in COMMAND.finditer(readme.read_text()):
            argv = shlex.split(match.group(1).replace("\\\n", " "), comments=True)[3:]
            out = argv[argv.index("--out") + 1]
            if out.startswith("runs/") and (RESULTS / out[len("runs/") :] / "jobs").is_dir():
                found.setdefault(out[len("runs/") :], []).append(argv)
    return found


RUN_FOLDERS = sorted(str(p.parent.relative_to(RESULTS)) for p in RESULTS.glob("**/jobs") if p.is_dir())


@pytest.mark.parametrize("folder", RUN_FOLDERS)
def test_each_run_folder_has_one_readme_command_whose_dry_run_plans_exactly_its_jobs(folder: str) -> None:
    commands = _rebuild_commands().get(folder, [])
    assert len(commands) == 1, f"{folder}: {len(commands)} README commands with --out runs/{folder}"
    (argv,) = commands
    planned = {job.relpath for job in bench_run.plan_jobs(bench_run.parse_args(argv))}
    committed = {
        str(p.parent.relative_to(RESULTS / folder / "jobs")) for p in (RESULTS / folder / "jobs").glob("**/job.json")
    }
    readme = RESULTS / folder / "README.md"
    status = STATUS.search(readme.read_text()) if readme.is_file() else None
    if status is not None:  # a block still being made says so: its jobs are some of the command's
        assert (int(status.group(1)), int(status.group(2))) == (len(committed), len(planned))
        assert committed <= planned, sorted(committed - planned)[:3]
    else:
        assert planned == committed, (sorted(planned - committed)[:3], sorted(committed - planned)[:3])
