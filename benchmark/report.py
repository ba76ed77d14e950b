"""Tables and plots of a benchmark run: ``python -m benchmark.report RUN_DIR [--out REPORT_DIR]``.

Reads the ``evaluations.npz`` of every complete job (``DONE.json``) under ``RUN_DIR/jobs`` (RL-Zoo's
EvalCallback: ``timesteps`` ``(n_evals,)`` and ``results`` ``(n_evals, n_episodes)``; a run's return at
an evaluation is the mean over its episodes) and writes, into ``REPORT_DIR`` (default ``RUN_DIR/report``):

- ``results.md`` / ``results.csv``: final return (last evaluation) mean ± std over seeds per (env, algorithm),
  beside the paper's Table 2 value (SPEC Sec. 11; "n/a" where the paper has none), with the number of seeds
  and the steps actually run;
- ``curves/<env>.png`` (and ``curves/all.png``): mean and ±1 std band over seeds, every algorithm on one plot;
- ``stability/<env>.png``: paper Fig. 3 left / Fig. 7-8: return of the first three seeds minus the
  across-seed mean at each evaluation (``--stability normalised``: also divided by ``|mean|``), one panel per
  algorithm, StaQ first, sharing the y axis;
- ``oscillation.md`` / ``oscillation.csv`` (per (env, algorithm)) and ``oscillation_runs.csv`` (per run): the
  within-run oscillation, mean absolute change of the return between consecutive evaluations, over the
  whole run and over its second half, with the second half's worst return;
- ``ablation_memory.csv`` and ``ablation_memory/<env>.png`` when the run holds memory-ablation jobs (labels
  ``staq-M<m>``, e.g. ``staq-M50``): final return vs M, and learning curves per M;
- ``code.md``: the commit of the code that made each job (recorded by the runner);
- ``report.md``: all tables with links to the plots.

Standard deviations are over seeds, population form (``numpy.std``, ``ddof=0``).

The report appears complete or not at all: it is written into a temporary directory beside ``REPORT_DIR``,
which then takes ``REPORT_DIR``'s place in one rename (the previous report stays until then; on Linux the
two are swapped atomically). So ``REPORT_DIR`` is replaced as a whole, and must be new, empty or an earlier
report: a directory holding anything else is refused.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import shutil
import socket
import sys
import uuid
import warnings
import zipfile
import zlib
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd

from benchmark.grid import Job, env_slug, parse_algo_label
from benchmark.launchers import DONE, JOB_JSON, find_evaluations, out_dir_problem
from benchmark.presets import PAPER_ALGOS

__all__ = [
    "PAPER_TABLE2",
    "ReportDirError",
    "RunRecord",
    "ablation_table",
    "describe_source",
    "final_table",
    "load_run",
    "main",
    "oscillation",
    "oscillation_table",
    "paper_value",
    "stability_deviation",
    "write_report",
]

# Paper Table 2 (SPEC Sec. 11): final return, keyed by the paper's env names and algorithm columns.
_TABLE2_COLUMNS = ("staq", "ppo", "trpo", "mdqn", "dqn")
_TABLE2_ROWS: dict[str, tuple[float, float, float, float, float]] = {
    "CartPole-v1": (500, 500, 500, 457, 463),
    "Acrobot-v1": (-62, -63, -64, -63, -69),
    "LunarLander-v2": (285, 227, 222, 88, 265),
    "MountainCar-v0": (-200, -141, -118, -100, -113),
    "Hopper-v4": (3196, 2411, 2672, 2600, 2279),
    "Walker2d-v4": (3550, 2799, 3010, 1364, 1424),
    "HalfCheetah-v4": (3061, 2001, 1731, 2098, 2294),
    "Ant-v4": (2910, 2277, 2452, 1776, 1871),
    "Humanoid-v4": (5273, 588, 700, 2580, 2887),
    "MinAtar/Asterix-v1": (1, 2, 2, 17, 15),
    "MinAtar/Breakout-v1": (37, 14, 9, 30, 32),
    "MinAtar/Freeway-v1": (32, 36, 26, 59, 58),
    "MinAtar/Seaquest-v1": (14, 3, 5, 51, 47),
    "MinAtar/SpaceInvaders-v1": (204, 44, 54, 193, 132),
}
PAPER_TABLE2: dict[str, dict[str, float]] = {
    env: dict(zip(_TABLE2_COLUMNS, row, strict=True)) for env, row in _TABLE2_ROWS.items()
}
"""``PAPER_TABLE2[paper env][algo]``: the paper's final returns (Table 2)."""

_ENV_ALIASES = {"LunarLander-v3": "LunarLander-v2"}  # Gymnasium renamed v2 -> v3; same task


def paper_env_name(env_id: str) -> str:
    """The paper's name of ``env_id``: ``LunarLander-v3`` -> ``LunarLander-v2``, ``DiscreteHopper-v4`` -> ``Hopper-v4``."""
    if env_id in _ENV_ALIASES:
        return _ENV_ALIASES[env_id]
    if env_id.startswith("Discrete") and env_id.endswith("-v4"):
        return env_id[len("Discrete") :]
    return env_id


def paper_value(env_id: str, label: str) -> float | None:
    """Paper Table 2 value for (env, algorithm label), or ``None`` (other envs, ablation or unknown labels)."""
    return PAPER_TABLE2.get(paper_env_name(env_id), {}).get(label)


@dataclass
class RunRecord:
    """The evaluations of one job.

    :param job: the job
    :param timesteps: ``(n_evals,)`` environment steps at each evaluation
    :param returns: ``(n_evals,)`` mean return over the evaluation episodes
    :param path: the job directory
    :param complete: whether the job has its ``DONE.json``
    :param source: the code that made it: a commit (``+ uncommitted changes`` if the tree was dirty), or
        ``"not recorded"`` (jobs made before the runner recorded it)
    """

    job: Job
    timesteps: np.ndarray
    returns: np.ndarray
    path: Path
    complete: bool = True
    source: str = "not recorded"

    @property
    def final(self) -> float:
        """Return at the last evaluation."""
        return float(self.returns[-1])


def read_evaluations(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(timesteps (n_evals,), mean return per evaluation (n_evals,))`` from an EvalCallback ``evaluations.npz``.

    :raises ValueError: a damaged file (empty, truncated, not an npz) or a malformed one (missing keys,
        mismatched lengths, no evaluation); the message names the file
    """
    try:
        with np.load(path) as data:
            if "timesteps" not in data or "results" not in data:
                raise ValueError(f"{path}: expected keys 'timesteps' and 'results', found {sorted(data.keys())}")
            timesteps = np.asarray(data["timesteps"], dtype=np.int64).reshape(-1)
            results = np.asarray(data["results"], dtype=np.float64)
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error, ValueError) as exc:
        if str(path) in str(exc):
            raise
        raise ValueError(f"{path}: damaged ({type(exc).__name__}: {exc})") from exc
    returns = results.reshape(len(results), -1).mean(axis=1) if results.size else np.zeros(0)
    if len(timesteps) != len(returns) or len(timesteps) == 0:
        raise ValueError(f"{path}: {len(timesteps)} timesteps for {len(returns)} evaluations")
    return timesteps, returns


def load_run(run_dir: Path, include_incomplete: bool = False) -> tuple[list[RunRecord], list[str]]:
    """Every job of ``run_dir`` that has evaluations.

    :param run_dir: a ``benchmark.run`` output directory (its ``jobs/`` folder is scanned)
    :param include_incomplete: also read jobs without ``DONE.json`` (interrupted / failed: partial curves)
    :return: ``(records sorted by env, label, seed, notes about skipped or unreadable jobs)``
    """
    run_dir = Path(run_dir)
    jobs_root = run_dir / "jobs"
    if not jobs_root.is_dir():
        raise FileNotFoundError(f"{run_dir} is not a benchmark run directory (no jobs/ folder)")
    records: list[RunRecord] = []
    notes: list[str] = []
    incomplete = 0
    for job_json in sorted(jobs_root.glob(f"**/{JOB_JSON}")):
        directory = job_json.parent
        try:
            job = Job.from_identity(json.loads(job_json.read_text())["job"])
        except (ValueError, KeyError, TypeError) as exc:
            notes.append(f"{directory}: unreadable {JOB_JSON} ({exc})")
            continue
        complete = (directory / DONE).is_file()
        if not complete:
            incomplete += 1
            if not include_incomplete:
                continue
        evaluations: Path | None = None
        source = describe_source(job_json)
        if complete:
            try:
                done = json.loads((directory / DONE).read_text())
                recorded = done.get("evaluations")
                evaluations = directory / recorded if recorded else None
                source = describe_source(directory / DONE)
            except (ValueError, AttributeError):
                evaluations = None
        if evaluations is None or not evaluations.is_file():
            evaluations = find_evaluations(directory)
        if evaluations is None:
            notes.append(f"{directory}: no evaluations.npz")
            continue
        try:
            timesteps, returns = read_evaluations(evaluations)
        except (OSError, ValueError) as exc:
            notes.append(f"{directory}: {exc}")
            continue
        records.append(RunRecord(job, timesteps, returns, directory, complete, source))
    if incomplete and not include_incomplete:
        notes.append(f"{incomplete} incomplete job(s) (no {DONE}) ignored; --include-incomplete reads them")
    records.sort(key=lambda r: (r.job.env, _label_order(r.job.label), r.job.seed))
    return records, notes


def _label_order(label: str) -> tuple[int, int, str]:
    """StaQ first, then the paper's baselines in Table 2 order, then ablations by M, then the rest."""
    if label in PAPER_ALGOS:
        return (0, PAPER_ALGOS.index(label), label)
    m = _memory_size(label)
    if m is not None:
        return (1, m, label)
    return (2, 0, label)


def _memory_size(label: str) -> int | None:
    """M of a StaQ memory-ablation job, identified by its label ``staq-M<m>``; ``None`` for other labels."""
    try:
        algo, implied = parse_algo_label(label)
    except ValueError:
        return None
    return int(implied["memory_size"]) if algo == "staq" and "memory_size" in implied else None


def _config_key(job: Job) -> tuple[object, ...]:
    return (job.algo, job.steps, job.eval_freq, job.eval_episodes, job.hyperparams)


def group_runs(records: Iterable[RunRecord]) -> tuple[dict[tuple[str, str], list[RunRecord]], list[str]]:
    """Records per (env, label), one configuration per group (seeds sorted).

    When a label was run with several configurations (budgets, overrides) on one env, the one with the
    largest budget (then the most seeds) is kept and a note says so.
    """
    by_config: dict[tuple[str, str], dict[tuple[object, ...], list[RunRecord]]] = defaultdict(lambda: defaultdict(list))
    for record in records:
        by_config[(record.job.env, record.job.label)][_config_key(record.job)].append(record)
    groups: dict[tuple[str, str], list[RunRecord]] = {}
    notes: list[str] = []
    for key, configs in by_config.items():
        best = max(configs.values(), key=lambda rs: (rs[0].job.steps, len(rs)))
        if len(configs) > 1:
            notes.append(
                f"{key[0]} {key[1]}: {len(configs)} configurations found; reporting the one with "
                f"{best[0].job.steps} steps and {len(best)} seed(s)"
            )
        groups[key] = sorted(best, key=lambda r: r.job.seed)
    ordered = dict(sorted(groups.items(), key=lambda item: (item[0][0], _label_order(item[0][1]))))
    return ordered, notes


def stack_curves(runs: Sequence[RunRecord]) -> tuple[np.ndarray, np.ndarray]:
    """Align the seeds' curves on their common evaluations.

    :return: ``(timesteps (n_evals,), returns (n_seeds, n_evals))``, truncated to the shortest run
    """
    n = min(len(r.returns) for r in runs)
    timesteps = np.mean([r.timesteps[:n] for r in runs], axis=0)
    return timesteps, np.stack([r.returns[:n] for r in runs])


def oscillation(returns: np.ndarray) -> float:
    """Within-run oscillation: mean absolute change between consecutive evaluations (NaN with < 2 evaluations).

    :param returns: ``(n_evals,)`` return per evaluation of one run
    """
    returns = np.asarray(returns, dtype=np.float64)
    return float(np.mean(np.abs(np.diff(returns)))) if len(returns) >= 2 else math.nan


StabilityMode = Literal["centred", "normalised"]


def stability_deviation(returns: np.ndarray, mode: StabilityMode = "centred") -> np.ndarray:
    """Per-seed deviation from the across-seed mean at each evaluation (paper Fig. 3 left, Fig. 7-8).

    :param returns: ``(n_seeds, n_evals)``
    :param mode: ``"centred"``: ``r - mean``; ``"normalised"``: ``(r - mean) / |mean|`` (NaN where the mean is 0)
    :return: ``(n_seeds, n_evals)``
    """
    mean = returns.mean(axis=0, keepdims=True)
    deviation = returns - mean
    if mode == "normalised":
        with np.errstate(divide="ignore", invalid="ignore"):
            deviation = np.where(mean != 0, deviation / np.abs(mean), np.nan)
    elif mode != "centred":
        raise ValueError(f"stability mode must be 'centred' or 'normalised', got {mode!r}")
    return deviation


def _steps_label(values: Sequence[int]) -> str:
    lo, hi = min(values), max(values)
    return f"{lo}" if lo == hi else f"{lo}-{hi}"


def final_table(groups: dict[tuple[str, str], list[RunRecord]]) -> pd.DataFrame:
    """One row per (env, algorithm): final return mean and std over seeds, the paper's value, seeds, steps.

    Columns: ``env, algo, n_seeds, steps`` (last evaluated timestep, a range if seeds differ), ``budget``
    (requested ``-n``), ``final_mean, final_std, paper``, ``seeds`` (the seed list).
    """
    rows = []
    for (env, label), runs in groups.items():
        finals = np.array([r.final for r in runs])
        rows.append(
            {
                "env": env,
                "algo": label,
                "n_seeds": len(runs),
                "steps": _steps_label([int(r.timesteps[-1]) for r in runs]),
                "budget": runs[0].job.steps,
                "final_mean": float(finals.mean()),
                "final_std": float(finals.std()),
                "paper": paper_value(env, label),
                "seeds": " ".join(str(r.job.seed) for r in runs),
            }
        )
    return pd.DataFrame(rows, columns=["env", "algo", "n_seeds", "steps", "budget", "final_mean", "final_std",
                                       "paper", "seeds"])  # fmt: skip


OSCILLATION_RUN_COLUMNS = ["env", "algo", "seed", "n_evals", "oscillation", "oscillation_late", "worst_late"]


def second_half(run: RunRecord) -> np.ndarray:
    """Returns of the evaluations made after half of the run's budget (``timestep > steps / 2``)."""
    return run.returns[run.timesteps > run.job.steps / 2]


def oscillation_runs(groups: dict[tuple[str, str], list[RunRecord]]) -> pd.DataFrame:
    """One row per run: ``env, algo, seed, n_evals, oscillation``, and over the second half of the budget
    (:func:`second_half`, where most runs have learned and the paper's stability claim applies):
    ``oscillation_late`` and ``worst_late`` (its lowest return, which shows a collapse)."""
    rows = []
    for (env, label), runs in groups.items():
        for r in runs:
            late = second_half(r)
            rows.append(
                {
                    "env": env,
                    "algo": label,
                    "seed": r.job.seed,
                    "n_evals": len(r.returns),
                    "oscillation": oscillation(r.returns),
                    "oscillation_late": oscillation(late),
                    "worst_late": float(late.min()) if len(late) else math.nan,
                }
            )
    return pd.DataFrame(rows, columns=OSCILLATION_RUN_COLUMNS)


def oscillation_table(per_run: pd.DataFrame) -> pd.DataFrame:
    """Per (env, algorithm): mean and std over seeds of each per-run column of :func:`oscillation_runs`
    (``oscillation_mean``, ``oscillation_std``, ``oscillation_late_mean``, ...)."""
    measures = OSCILLATION_RUN_COLUMNS[4:]
    columns = ["env", "algo", "n_seeds"] + [f"{m}_{s}" for m in measures for s in ("mean", "std")]
    if per_run.empty:
        return pd.DataFrame(columns=columns)
    grouped = per_run.groupby(["env", "algo"], sort=False)
    table = grouped.size().rename("n_seeds").to_frame()
    for m in measures:
        table[f"{m}_mean"] = grouped[m].mean()
        table[f"{m}_std"] = grouped[m].agg(lambda s: float(np.std(s.to_numpy())))
    return table.reset_index()[columns]


def ablation_table(groups: dict[tuple[str, str], list[RunRecord]]) -> pd.DataFrame:
    """Memory-ablation rows (labels ``staq-M<m>``): ``env, algo, M, n_seeds, final_mean, final_std,
    late_mean, late_std`` (each run's mean return over the second half of its budget, :func:`second_half`,
    then mean and std over seeds: less noisy than one final evaluation), ``oscillation_mean``, sorted by
    env then M."""
    rows = []
    for (env, label), runs in groups.items():
        m = _memory_size(label)
        if m is None:
            continue
        finals = np.array([r.final for r in runs])
        late = np.array([half.mean() if len(half := second_half(r)) else math.nan for r in runs])
        rows.append(
            {
                "env": env,
                "algo": label,
                "M": m,
                "n_seeds": len(runs),
                "final_mean": float(finals.mean()),
                "final_std": float(finals.std()),
                "late_mean": float(late.mean()),
                "late_std": float(late.std()),
                "oscillation_mean": float(np.nanmean([oscillation(r.returns) for r in runs]))
                if any(len(r.returns) > 1 for r in runs)
                else math.nan,
            }
        )
    columns = ["env", "algo", "M", "n_seeds", "final_mean", "final_std", "late_mean", "late_std", "oscillation_mean"]
    table = pd.DataFrame(rows, columns=columns)
    return table.sort_values(["env", "M"], kind="stable").reset_index(drop=True)


# ------------------------------------------------------------------------------------------------------ writing
def _fmt(value: float | None, digits: int = 1) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return f"{value:.{digits}f}"


def _fmt_paper(value: float | None) -> str:
    return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:g}"


def _markdown(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def results_markdown(table: pd.DataFrame) -> str:
    """The final-return table as markdown: a long table, then an env x algorithm summary."""
    long = _markdown(
        ["env", "algorithm", "final return (mean ± std)", "paper (Table 2)", "seeds", "steps"],
        [
            [r.env, r.algo, f"{_fmt(r.final_mean)} ± {_fmt(r.final_std)}", _fmt_paper(r.paper), str(r.n_seeds),
             str(r.steps)]
            for r in table.itertuples()
        ],
    )  # fmt: skip
    algos = sorted(table["algo"].unique(), key=_label_order) if not table.empty else []
    summary_rows = []
    for env in table["env"].unique() if not table.empty else []:
        cells = [env]
        for algo in algos:
            hit = table[(table.env == env) & (table.algo == algo)]
            if hit.empty:
                cells.append("")
                continue
            r = hit.iloc[0]
            digits = 0 if abs(r.final_mean) >= 100 else 1  # MinAtar's returns are small numbers
            cells.append(f"{_fmt(r.final_mean, digits)} ± {_fmt(r.final_std, digits)} (paper {_fmt_paper(r.paper)})")
        summary_rows.append(cells)
    summary = _markdown(["env", *algos], summary_rows)
    return (
        "# Final return\n\nLast evaluation of the deterministic policy, mean ± std over seeds (std: ddof=0); "
        "paper: Table 2 of the StaQ paper (LunarLander-v3 shown against the paper's v2, Discrete*-v4 against "
        "*-v4).\n\n" + long + "\n## Summary\n\n" + summary
    )


OSCILLATION_HEADER = ["env", "algorithm", "oscillation, whole run", "oscillation, second half",
                      "worst return, second half", "seeds"]  # fmt: skip


def oscillation_markdown(table: pd.DataFrame) -> str:
    """The oscillation table as markdown."""
    rows = [
        [r.env, r.algo, f"{_fmt(r.oscillation_mean)} ± {_fmt(r.oscillation_std)}",
         f"{_fmt(r.oscillation_late_mean)} ± {_fmt(r.oscillation_late_std)}",
         f"{_fmt(r.worst_late_mean)} ± {_fmt(r.worst_late_std)}", str(r.n_seeds)]
        for r in table.itertuples()
    ]  # fmt: skip
    return (
        "# Within-run oscillation\n\nMean absolute change of the return between consecutive evaluations of a "
        "run, mean ± std over seeds (lower: more stable), over the whole run and over its second half (the "
        "evaluations after half the budget, where most runs have learned), and the lowest return of that "
        "second half (a collapse shows there).\n\n" + _markdown(OSCILLATION_HEADER, rows)
    )


def _colors(labels: Sequence[str]) -> dict[str, object]:
    import matplotlib.pyplot as plt

    cycle = plt.get_cmap("tab10")
    return {label: cycle(i % 10) for i, label in enumerate(labels)}


def plot_curves(ax: object, env_groups: dict[str, list[RunRecord]], colors: dict[str, object]) -> None:
    """Mean ±1 std over seeds of every algorithm of one env on ``ax``."""
    for label, runs in env_groups.items():
        timesteps, returns = stack_curves(runs)
        mean, std = returns.mean(axis=0), returns.std(axis=0)
        ax.plot(timesteps, mean, label=f"{label} ({len(runs)})", color=colors[label])  # type: ignore[attr-defined]
        ax.fill_between(timesteps, mean - std, mean + std, color=colors[label], alpha=0.2)  # type: ignore[attr-defined]


def _save(fig: object, path: Path) -> None:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")  # type: ignore[attr-defined]
    plt.close(fig)  # type: ignore[arg-type]


def write_curves(by_env: dict[str, dict[str, list[RunRecord]]], out: Path) -> list[Path]:
    """``curves/<env>.png`` per env and ``curves/all.png``; returns the paths written."""
    import matplotlib.pyplot as plt

    labels = sorted({label for groups in by_env.values() for label in groups}, key=_label_order)
    colors = _colors(labels)
    paths = []
    for env, env_groups in by_env.items():
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        plot_curves(ax, env_groups, colors)
        ax.set(title=env, xlabel="environment steps", ylabel="return (mean ± std over seeds)")
        ax.legend(fontsize="small", title="algorithm (seeds)", title_fontsize="small")
        ax.grid(alpha=0.3)
        path = out / "curves" / f"{env_slug(env)}.png"
        _save(fig, path)
        paths.append(path)
    if by_env:
        ncols = min(4, len(by_env))
        nrows = math.ceil(len(by_env) / ncols)
        fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 3.2 * nrows), squeeze=False)
        for ax, (env, env_groups) in zip(axes.flat, by_env.items(), strict=False):
            plot_curves(ax, env_groups, colors)
            ax.set_title(env, fontsize="medium")
            ax.grid(alpha=0.3)
        for ax in list(axes.flat)[len(by_env) :]:
            ax.set_visible(False)
        handles = [plt.Line2D([], [], color=colors[label], label=label) for label in labels]
        fig.legend(handles=handles, loc="lower center", ncol=min(len(labels), 8), bbox_to_anchor=(0.5, -0.02))
        fig.tight_layout(rect=(0, 0.05, 1, 1))
        path = out / "curves" / "all.png"
        _save(fig, path)
        paths.append(path)
    return paths


def write_stability(
    by_env: dict[str, dict[str, list[RunRecord]]], out: Path, mode: StabilityMode = "centred", n_seeds: int = 3
) -> list[Path]:
    """``stability/<env>.png``: first ``n_seeds`` seeds' deviation from the across-seed mean, a panel per algorithm."""
    import matplotlib.pyplot as plt

    paths = []
    for env, env_groups in by_env.items():
        labels = list(env_groups)
        ncols = min(5, len(labels))
        nrows = math.ceil(len(labels) / ncols)
        fig, axes = plt.subplots(nrows, ncols, figsize=(3.6 * ncols, 3.0 * nrows + 0.4), sharey=True, squeeze=False)
        for ax in list(axes.flat)[len(labels) :]:
            ax.set_visible(False)
        for ax, label in zip(axes.flat, labels, strict=False):
            timesteps, returns = stack_curves(env_groups[label])
            deviation = stability_deviation(returns, mode)
            seeds = [r.job.seed for r in env_groups[label]]
            for i in range(min(n_seeds, len(seeds))):
                ax.plot(timesteps, deviation[i], label=f"seed {seeds[i]}", lw=1.2)
            ax.axhline(0.0, color="black", lw=0.6)
            ax.set_title(f"{label} ({len(seeds)} seed{'s' if len(seeds) > 1 else ''})", fontsize="medium")
            ax.set_xlabel("environment steps")
            ax.grid(alpha=0.3)
            ax.legend(fontsize="x-small")
        ylabel = "return - seed mean" if mode == "centred" else "(return - seed mean) / |seed mean|"
        for row in axes:
            row[0].set_ylabel(ylabel)
        fig.suptitle(f"{env}: individual runs around the across-seed mean")
        fig.tight_layout()
        path = out / "stability" / f"{env_slug(env)}.png"
        _save(fig, path)
        paths.append(path)
    return paths


def write_ablation(groups: dict[tuple[str, str], list[RunRecord]], table: pd.DataFrame, out: Path) -> list[Path]:
    """``ablation_memory/<env>.png``: final return and second-half mean return vs M (left), learning curves
    per M (right; paper Fig. 3 right)."""
    import matplotlib.pyplot as plt

    paths = []
    for env, rows in table.groupby("env", sort=False):
        fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
        left.errorbar(
            rows["M"], rows["final_mean"], yerr=rows["final_std"], marker="o", capsize=4, label="final evaluation"
        )
        left.errorbar(rows["M"], rows["late_mean"], yerr=rows["late_std"], marker="s", capsize=4, linestyle="--",
                      label="mean over the second half")  # fmt: skip
        if rows["M"].min() > 0 and rows["M"].max() / rows["M"].min() >= 20:
            left.set_xscale("log")
        left.set_xticks(rows["M"].tolist(), [str(m) for m in rows["M"]])
        left.set(title=f"{env}: return vs memory size", xlabel="M (Q-functions in the stack)",
                 ylabel="return (mean ± std over seeds)")  # fmt: skip
        left.legend(fontsize="small")
        left.grid(alpha=0.3)
        labels = rows["algo"].tolist()
        colors = _colors(labels)
        plot_curves(right, {label: groups[(env, label)] for label in labels}, colors)
        right.set(title=f"{env}: learning curves per M", xlabel="environment steps", ylabel="return")
        right.legend(fontsize="small")
        right.grid(alpha=0.3)
        fig.tight_layout()
        path = out / "ablation_memory" / f"{env_slug(str(env))}.png"
        _save(fig, path)
        paths.append(path)
    return paths


#: Every entry a report writes at the top of its directory.
REPORT_ENTRIES = frozenset(
    {
        "report.md",
        "code.md",
        "results.md",
        "results.csv",
        "oscillation.md",
        "oscillation.csv",
        "oscillation_runs.csv",
        "ablation_memory.csv",
        "curves",
        "stability",
        "ablation_memory",
    }
)


class ReportDirError(ValueError):
    """The report directory cannot be written or replaced.

    :param path: the report directory
    :param reason: why
    """

    def __init__(self, path: Path, reason: str) -> None:
        self.path, self.reason = Path(path), reason
        super().__init__(f"out={path} is invalid: {reason}")


def check_report_dir(out: Path) -> None:
    """Refuse a report directory that is a file, cannot be created or written, or holds foreign files.

    :raises ReportDirError: with the reason
    """
    out = Path(out)
    if (problem := out_dir_problem(out)) is not None:
        raise ReportDirError(out, problem)
    if out.is_dir():
        foreign = sorted(set(os.listdir(out)) - REPORT_ENTRIES)
        if foreign:
            shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
            raise ReportDirError(
                out, f"it holds {shown}, which a report does not write; give a new, empty or report directory"
            )
        if not os.access(out, os.W_OK | os.X_OK):
            raise ReportDirError(out, "it is not writable")


_RENAME_EXCHANGE = 2  # <linux/fs.h>
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2(RENAME_EXCHANGE)``); ``False`` where unsupported."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    return renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0


def _staging_prefix(out: Path) -> str:
    return f".{out.name}.staging-{socket.gethostname()}-"


def _remove_stale_staging(out: Path) -> None:
    """Remove staging directories beside ``out`` left by report processes of this host that died.

    A previous report that such a process had moved aside but not replaced (see :func:`_install`) goes back
    to ``out``.
    """
    prefix = _staging_prefix(out)
    for path in sorted(out.parent.glob(f"{prefix}*")):
        try:
            pid = int(path.name[len(prefix) :].split("-", 1)[0])
            os.kill(pid, 0)
        except ProcessLookupError:
            if path.name.endswith("-previous") and not out.exists():
                os.rename(path, out)
            else:
                shutil.rmtree(path, ignore_errors=True)
        except (ValueError, PermissionError):
            continue


def _install(staging: Path, out: Path) -> None:
    """Put the complete ``staging`` directory at ``out``, replacing an earlier report only now."""
    if not out.exists():
        try:
            os.rename(staging, out)
            return
        except OSError:  # another report got there first: replace it as below
            if not out.is_dir():
                raise
    if _exchange(staging, out):  # out is the new report now, staging the previous one
        shutil.rmtree(staging)
    else:  # two renames: between them only ``previous`` exists (put back by the next report if killed there)
        previous = staging.with_name(staging.name + "-previous")
        os.rename(out, previous)
        try:
            os.rename(staging, out)
        except BaseException:
            os.rename(previous, out)
            raise
        shutil.rmtree(previous)


def describe_source(marker: Path) -> str:
    """The ``source`` of a ``job.json`` / ``DONE.json`` (:func:`benchmark.launchers.source_version`) in words:
    ``"<commit[:12]>"``, ``"<commit[:12]> + uncommitted changes"`` or ``"not recorded"``."""
    try:
        source = json.loads(Path(marker).read_text()).get("source") or {}
    except (OSError, ValueError, AttributeError):
        return "not recorded"
    commit = source.get("commit") if isinstance(source, dict) else None
    if not isinstance(commit, str) or not commit:
        return "not recorded"
    return commit[:12] + (" + uncommitted changes" if source.get("dirty") else "")


def source_markdown(records: Sequence[RunRecord]) -> str:
    """Which code made the jobs: one line per commit, with its jobs' (env, algorithm) pairs."""
    by_source: dict[str, list[RunRecord]] = defaultdict(list)
    for record in records:
        by_source[record.source].append(record)
    lines = [
        "# Code",
        "",
        "The commit of the source tree each job ran (recorded by `benchmark.run` in `job.json`).",
        "",
    ]
    for source, runs in sorted(by_source.items(), key=lambda item: (item[0] == "not recorded", item[0])):
        what = ", ".join(f"{env} {label}" for env, label in sorted({(r.job.env, r.job.label) for r in runs}))
        if source == "not recorded":
            lines.append(f"- not recorded: {len(runs)} job(s), made before the runner recorded its commit: {what}")
        else:
            lines.append(f"- `{source}`: {len(runs)} job(s): {what}")
    return "\n".join(lines) + "\n"


def write_report(
    run_dir: Path,
    out: Path | None = None,
    stability_mode: StabilityMode = "centred",
    include_incomplete: bool = False,
) -> dict[str, Path | list[Path]]:
    """Read ``run_dir`` and write every table and plot into ``out`` (default ``run_dir/report``), complete or not at all.

    The report is written into a staging directory beside ``out`` that then replaces ``out`` (see the module
    docstring): an interrupted or failing call leaves the previous report as it was.

    :return: what was written, by kind (``"results_md"``, ``"curves"``...)
    :raises FileNotFoundError: not a run directory
    :raises ReportDirError: ``out`` is a file, is not writable, or holds files a report does not write
    :raises ValueError: no job with evaluations
    """
    run_dir = Path(run_dir)
    out = Path(out) if out is not None else run_dir / "report"
    if out.is_symlink():  # replace the directory it points to, not the link
        out = out.resolve()
    records, notes = load_run(run_dir, include_incomplete)
    if not records:
        raise ValueError(f"{run_dir}: no job with evaluations found" + "".join(f"\n  {n}" for n in notes))
    check_report_dir(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale_staging(out)
        staging = out.parent / f"{_staging_prefix(out)}{os.getpid()}-{uuid.uuid4().hex[:8]}"
        staging.mkdir()  # not mkdtemp: the report gets the usual permissions, not 0700
    except OSError as exc:
        raise ReportDirError(out, exc.strerror or str(exc)) from exc
    try:
        written = _write_report_into(staging, run_dir, records, notes, stability_mode)
        _install(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    for note in notes:
        print(f"benchmark.report: note: {note}", file=sys.stderr)
    return {
        kind: [out / p.relative_to(staging) for p in value]
        if isinstance(value, list)
        else out / value.relative_to(staging)
        for kind, value in written.items()
    }


def _write_report_into(
    out: Path, run_dir: Path, records: list[RunRecord], notes: list[str], stability_mode: StabilityMode
) -> dict[str, Path | list[Path]]:
    """Every table and plot of ``records`` into the existing directory ``out``; ``notes`` gets the grouping notes."""
    import matplotlib

    matplotlib.use("Agg")
    groups, group_notes = group_runs(records)
    notes += group_notes
    written: dict[str, Path | list[Path]] = {}

    table = final_table(groups)
    table.to_csv(out / "results.csv", index=False)
    (out / "results.md").write_text(results_markdown(table))
    written["results_csv"], written["results_md"] = out / "results.csv", out / "results.md"

    per_run = oscillation_runs(groups)
    per_run.to_csv(out / "oscillation_runs.csv", index=False)
    osc = oscillation_table(per_run)
    osc.to_csv(out / "oscillation.csv", index=False)
    (out / "oscillation.md").write_text(oscillation_markdown(osc))
    written["oscillation_csv"], written["oscillation_md"] = out / "oscillation.csv", out / "oscillation.md"
    written["oscillation_runs_csv"] = out / "oscillation_runs.csv"

    by_env: dict[str, dict[str, list[RunRecord]]] = defaultdict(dict)
    for (env, label), runs in groups.items():
        by_env[env][label] = runs
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # tight_layout / log-scale chatter
        written["curves"] = write_curves(by_env, out)
        written["stability"] = write_stability(by_env, out, stability_mode)
        ablation = ablation_table(groups)
        written["ablation"] = []
        if not ablation.empty:
            ablation.to_csv(out / "ablation_memory.csv", index=False)
            written["ablation_csv"] = out / "ablation_memory.csv"
            written["ablation"] = write_ablation(groups, ablation, out)

    (out / "code.md").write_text(source_markdown(records))
    written["code_md"] = out / "code.md"

    index = [f"# Benchmark report: {run_dir}\n", (out / "results.md").read_text()]
    index += ["\n" + (out / "code.md").read_text().replace("# Code", "## Code"), "\n## Learning curves\n"]
    index += [f"![{p.stem}]({p.relative_to(out).as_posix()})\n" for p in written["curves"]]  # type: ignore[union-attr]
    index += ["\n## Stability (paper Fig. 3 left, Fig. 7-8)\n"]
    index += [f"![{p.stem}]({p.relative_to(out).as_posix()})\n" for p in written["stability"]]  # type: ignore[union-attr]
    index += ["\n" + (out / "oscillation.md").read_text().replace("# Within", "## Within")]
    if not ablation.empty:
        ablation_md = _markdown(
            ["env", "M", "final return (mean ± std)", "mean return, second half", "oscillation", "seeds"],
            [[r.env, str(r.M), f"{_fmt(r.final_mean)} ± {_fmt(r.final_std)}",
              f"{_fmt(r.late_mean)} ± {_fmt(r.late_std)}", _fmt(r.oscillation_mean),
              str(r.n_seeds)] for r in ablation.itertuples()],
        )  # fmt: skip
        index += ["\n## Memory ablation (paper Fig. 3 right, Fig. 9)\n\n", ablation_md]
        index += [f"![{p.stem}]({p.relative_to(out).as_posix()})\n" for p in written["ablation"]]  # type: ignore[union-attr]
    if notes:
        index += ["\n## Notes\n\n"] + [f"- {note}\n" for note in notes]
    (out / "report.md").write_text("".join(index))
    written["report_md"] = out / "report.md"
    return written


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m benchmark.report``; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m benchmark.report",
        description="Tables and plots (final returns vs the paper's Table 2, learning curves, stability, "
        "oscillation, memory ablation) of a benchmark.run output directory.",
    )
    parser.add_argument("run_dir", type=Path, help="the --out directory of benchmark.run")
    parser.add_argument("--out", type=Path, default=None, help="report directory (default: RUN_DIR/report)")
    parser.add_argument(
        "--stability",
        choices=("centred", "normalised"),
        default="centred",
        help="stability plots: return minus the across-seed mean (paper Fig. 3 left), or also divided by |mean|",
    )
    parser.add_argument(
        "--include-incomplete", action="store_true", help="also read jobs without DONE.json (partial curves)"
    )
    args = parser.parse_args(argv)
    try:
        written = write_report(args.run_dir, args.out, args.stability, args.include_incomplete)
    except ReportDirError as exc:
        print(f"benchmark.report: error: --out={exc.path} is invalid: {exc.reason}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError) as exc:
        print(f"benchmark.report: error: {exc}", file=sys.stderr)
        return 1
    print(f"benchmark.report: wrote {written['report_md']}")
    print((Path(written["results_md"])).read_text())  # type: ignore[arg-type]
    return 0


if __name__ == "__main__":
    sys.exit(main())
