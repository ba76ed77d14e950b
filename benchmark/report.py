"""Tables and plots of a benchmark run: ``python -m benchmark.report RUN_DIR [--out REPORT_DIR]``.

Reads the ``evaluations.npz`` of every complete job (``DONE.json``) under ``RUN_DIR/jobs`` (RL-Zoo's
EvalCallback: ``timesteps`` ``(n_evals,)`` and ``results`` ``(n_evals, n_episodes)``; a run's return at
an evaluation is the mean over its episodes) and writes, into ``REPORT_DIR`` (default ``RUN_DIR/report``):

- ``results.md`` / ``results.csv``: final return (last evaluation) per (env, algorithm): mean over seeds, its
  95% bootstrap CI (rliable), the sample std (ddof=1), the normalised score (:mod:`benchmark.aggregate`), the
  paper's Table 2 value (SPEC Sec. 11; "n/a" where the paper has none), seeds and steps; under each env,
  the uniform-random policy and the best constant action (``benchmark/results/baselines/``, ``--baselines``);
- ``aggregate.md`` and ``aggregate/`` (:mod:`benchmark.aggregate`, rliable): IQM, mean and optimality gap of the
  normalised final scores with stratified-bootstrap CIs, probability of improvement of StaQ over each other
  label, performance profiles, and the IQM sample-efficiency curves with CI bands;
- ``curves/<env>.png`` (and ``curves/all.png``): mean over seeds with its 95% bootstrap CI band, every
  algorithm on one plot, the random and best-constant baselines as horizontal lines;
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

Standard deviations are over seeds, sample form (``ddof=1``; "n/a" with one seed).

The report appears complete or not at all: it is written into a temporary directory beside ``REPORT_DIR``,
which then takes ``REPORT_DIR``'s place in one rename (the previous report stays until then; on Linux the
two are swapped atomically). So ``REPORT_DIR`` is replaced as a whole, and must be new, empty or an earlier
report: a directory holding anything else is refused.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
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

from benchmark import aggregate, atomicdir
from benchmark.aggregate import Baselines, baseline_table, mean_ci, normalisers, sample_std, score_matrices
from benchmark.baselines import BASELINES_DIR, load_baselines
from benchmark.grid import Job, env_slug, parse_algo_label
from benchmark.launchers import DONE, JOB_JSON, find_evaluations, out_dir_problem
from benchmark.paper import PAPER_TABLE2, paper_value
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
            except (OSError, ValueError) as exc:
                notes.append(f"{directory}: unreadable {DONE} ({exc}); job skipped")
                continue
            recorded = done.get("evaluations") if isinstance(done, dict) else None
            if not isinstance(done, dict) or not isinstance(recorded, (str, type(None))):
                notes.append(f"{directory}: {DONE} is not a job marker (evaluations={recorded!r}); job skipped")
                continue
            evaluations = directory / recorded if recorded else None
            source = describe_source(directory / DONE)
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


FINAL_COLUMNS = ["env", "algo", "n_seeds", "steps", "budget", "final_mean", "final_ci_low", "final_ci_high",
                 "final_sd", "normalised", "paper", "seeds"]  # fmt: skip


def final_table(
    groups: dict[tuple[str, str], list[RunRecord]],
    scale: dict[str, tuple[float, float]] | None = None,
    reps: int = aggregate.BOOTSTRAP_REPS,
) -> pd.DataFrame:
    """One row per (env, algorithm) of :data:`FINAL_COLUMNS`: ``steps`` is the last evaluated timestep (a range
    if seeds differ), ``budget`` the requested ``-n``, ``final_*`` the last evaluation's mean over seeds, its 95%
    bootstrap CI and sample std, ``normalised`` the mean normalised by ``scale`` (:func:`normalisers`; NaN
    without one), ``seeds`` the seed list."""
    scale = scale or {}
    rows = []
    for (env, label), runs in groups.items():
        finals = np.array([r.final for r in runs])
        mean, low, high = mean_ci(finals, reps)
        zero, one = scale.get(env, (math.nan, math.nan))
        rows.append(
            {
                "env": env,
                "algo": label,
                "n_seeds": len(runs),
                "steps": _steps_label([int(r.timesteps[-1]) for r in runs]),
                "budget": runs[0].job.steps,
                "final_mean": mean,
                "final_ci_low": low,
                "final_ci_high": high,
                "final_sd": sample_std(finals),
                "normalised": (mean - zero) / (one - zero),
                "paper": paper_value(env, label),
                "seeds": " ".join(str(r.job.seed) for r in runs),
            }
        )
    return pd.DataFrame(rows, columns=FINAL_COLUMNS)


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
    """Per (env, algorithm): mean and sample std over seeds of each per-run column of :func:`oscillation_runs`
    (``oscillation_mean``, ``oscillation_std``, ``oscillation_late_mean``, ...)."""
    measures = OSCILLATION_RUN_COLUMNS[4:]
    columns = ["env", "algo", "n_seeds"] + [f"{m}_{s}" for m in measures for s in ("mean", "std")]
    if per_run.empty:
        return pd.DataFrame(columns=columns)
    grouped = per_run.groupby(["env", "algo"], sort=False)
    table = grouped.size().rename("n_seeds").to_frame()
    for m in measures:
        table[f"{m}_mean"] = grouped[m].mean()
        table[f"{m}_std"] = grouped[m].std()  # ddof=1, NaN for one seed
    return table.reset_index()[columns]


def ablation_table(groups: dict[tuple[str, str], list[RunRecord]]) -> pd.DataFrame:
    """Memory-ablation rows (labels ``staq-M<m>``): ``env, algo, M, n_seeds, final_mean, final_std,
    late_mean, late_std`` (each run's mean return over the second half of its budget, :func:`second_half`,
    then mean and sample std over seeds: less noisy than one final evaluation), ``oscillation_mean``, sorted by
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
                "final_std": sample_std(finals),
                "late_mean": float(late.mean()),
                "late_std": sample_std(late),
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


RESULTS_HEADER = ["env", "algorithm", "final return, mean", "95% CI", "sample std", "normalised", "paper (Table 2)",
                  "seeds", "steps"]  # fmt: skip


def results_markdown(table: pd.DataFrame, baselines: pd.DataFrame | None = None) -> str:
    """The final-return table as markdown, each env's algorithms followed by its baseline policies."""
    rows = []
    for env in table["env"].unique() if not table.empty else []:
        for r in table[table.env == env].itertuples():
            digits = 0 if abs(r.final_mean) >= 100 else 1  # MinAtar's returns are small numbers
            rows.append([r.env, r.algo, _fmt(r.final_mean, digits),
                         f"[{_fmt(r.final_ci_low, digits)}, {_fmt(r.final_ci_high, digits)}]",
                         _fmt(r.final_sd, digits), _fmt(r.normalised, 2), _fmt_paper(r.paper), r.seeds,
                         str(r.steps)])  # fmt: skip
        for b in baselines[baselines.env == env].itertuples() if baselines is not None else []:
            rows.append([b.env, b.policy, _fmt(b.mean, 2), f"[{_fmt(b.ci_low, 2)}, {_fmt(b.ci_high, 2)}]",
                         _fmt(b.sd, 2), "0" if b.policy == "uniform random" else "", "",
                         f"{b.n_seeds} evaluation seeds", f"{b.episodes} episodes each"])  # fmt: skip
    return (
        "# Final return\n\nLast evaluation of the deterministic policy (the mean over its episodes): mean over "
        "seeds, its 95% CI (percentile bootstrap over seeds, rliable; with 2-3 seeds it spans little more than "
        "the seeds themselves) and the sample std (ddof=1). Normalised: (mean - uniform random) / (paper best - "
        "uniform random), see `aggregate.md`. Paper: Table 2 of the StaQ paper, 5M steps (LunarLander-v3 shown "
        "against the paper's v2, Discrete*-v4 against *-v4). Under each env, the uniform-random policy and the "
        "best constant action (deterministic), evaluated as the agents are (`benchmark/results/baselines/`).\n\n"
        + _markdown(RESULTS_HEADER, rows)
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
        "run, mean ± sample std over seeds (lower: more stable), over the whole run and over its second half (the "
        "evaluations after half the budget, where most runs have learned), and the lowest return of that "
        "second half (a collapse shows there).\n\n" + _markdown(OSCILLATION_HEADER, rows)
    )


def _colors(labels: Sequence[str]) -> dict[str, object]:
    import matplotlib.pyplot as plt

    cycle = plt.get_cmap("tab10")
    return {label: cycle(i % 10) for i, label in enumerate(labels)}


def curve_bands(
    by_env: dict[str, dict[str, list[RunRecord]]], reps: int = aggregate.BOOTSTRAP_REPS
) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per (env, label): ``(timesteps, mean over seeds, 95% bootstrap CI (2, n_evals), n_seeds)``."""
    bands = {}
    for env, env_groups in by_env.items():
        for label, runs in env_groups.items():
            timesteps, returns = stack_curves(runs)
            mean, ci = aggregate.interval({label: returns[:, None, :]}, aggregate.mean_per_evaluation, reps)
            bands[(env, label)] = (timesteps, mean[label], ci[label], len(runs))
    return bands


def plot_curves(ax: object, env: str, labels: Iterable[str], bands: dict, colors: dict, baseline: dict | None) -> None:
    """The ``bands`` (:func:`curve_bands`) of ``labels`` on ``env``, and the ``baseline`` policies (one env of
    :func:`benchmark.baselines.load_baselines`) as horizontal lines, on ``ax``."""
    for label in labels:
        timesteps, mean, ci, n_seeds = bands[(env, label)]
        ax.plot(timesteps, mean, label=f"{label} ({n_seeds})", color=colors[label])  # type: ignore[attr-defined]
        ax.fill_between(timesteps, ci[0], ci[1], color=colors[label], alpha=0.2)  # type: ignore[attr-defined]
    ax.xaxis.set_major_formatter(lambda x, _: f"{x / 1000:g}K")  # type: ignore[attr-defined]
    if baseline is not None:
        best = baseline["best_constant"]
        for policy, name, style in (("random", "uniform random", "--"), (best, f"constant {best[9:]} (best)", ":")):
            level = float(np.mean(baseline["policies"][policy]["per_seed"]))
            ax.axhline(level, color="black", lw=1.0, ls=style, label=name)  # type: ignore[attr-defined]


def _save(fig: object, path: Path) -> None:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")  # type: ignore[attr-defined]
    plt.close(fig)  # type: ignore[arg-type]


def write_curves(
    by_env: dict[str, dict[str, list[RunRecord]]], out: Path, baselines: Baselines, bands: dict
) -> list[Path]:
    """``curves/<env>.png`` per env and ``curves/all.png``; returns the paths written."""
    import matplotlib.pyplot as plt

    labels = sorted({label for groups in by_env.values() for label in groups}, key=_label_order)
    colors = _colors(labels)
    paths = []
    for env, env_groups in by_env.items():
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        plot_curves(ax, env, env_groups, bands, colors, baselines.get(env))
        ax.set(title=env, xlabel="environment steps", ylabel="return (mean over seeds, 95% CI)")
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
            plot_curves(ax, env, env_groups, bands, colors, baselines.get(env))
            ax.set_title(env, fontsize="medium")
            ax.grid(alpha=0.3)
        for ax in list(axes.flat)[len(by_env) :]:
            ax.set_visible(False)
        handles = [plt.Line2D([], [], color=colors[label], label=label) for label in labels]
        handles += [plt.Line2D([], [], color="black", ls="--", label="uniform random"),
                    plt.Line2D([], [], color="black", ls=":", label="best constant action")]  # fmt: skip
        fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 8), bbox_to_anchor=(0.5, 0.0))
        fig.tight_layout(rect=(0, 0.1, 1, 1))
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


def write_ablation(
    groups: dict[tuple[str, str], list[RunRecord]],
    table: pd.DataFrame,
    out: Path,
    baselines: Baselines,
    bands: dict,
) -> list[Path]:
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
                 ylabel="return (mean ± sample std over seeds)")  # fmt: skip
        left.legend(fontsize="small")
        left.grid(alpha=0.3)
        labels = rows["algo"].tolist()
        colors = _colors(labels)
        plot_curves(right, str(env), labels, bands, colors, baselines.get(str(env)))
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
        "aggregate.md",
        "aggregate.csv",
        "aggregate",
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
    baselines_dir: Path | None = None,
    reps: int = aggregate.BOOTSTRAP_REPS,
) -> dict[str, Path | list[Path]]:
    """Read ``run_dir`` and write every table and plot into ``out`` (default ``run_dir/report``), complete or not at all.

    ``baselines_dir``: the random and constant-action evaluations (:mod:`benchmark.baselines`; default
    :data:`BASELINES_DIR`, the committed ones); ``reps``: bootstrap replications of every confidence interval.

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
        staging = atomicdir.new_staging(out)
    except OSError as exc:
        raise ReportDirError(out, exc.strerror or str(exc)) from exc
    try:
        written = _write_report_into(
            staging, run_dir, records, notes, stability_mode, load_baselines(baselines_dir or BASELINES_DIR), reps
        )
        atomicdir.install(staging, out)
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
    out: Path,
    run_dir: Path,
    records: list[RunRecord],
    notes: list[str],
    stability_mode: StabilityMode,
    baselines: Baselines,
    reps: int,
) -> dict[str, Path | list[Path]]:
    """Every table and plot of ``records`` into the existing directory ``out``; ``notes`` gets the grouping notes."""
    import matplotlib

    matplotlib.use("Agg")
    groups, group_notes = group_runs(records)
    notes += group_notes
    written: dict[str, Path | list[Path]] = {}
    envs = list(dict.fromkeys(env for env, _ in groups))
    scale = normalisers(envs, baselines)
    notes += [f"{env}: no baseline or no paper value, so no normalised score" for env in envs if env not in scale]
    for (env, label), runs in groups.items():
        if env in baselines and baselines[env]["episodes"] != runs[0].job.eval_episodes:
            notes.append(f"{env} {label}: evaluated over {runs[0].job.eval_episodes} episodes, the baselines over "
                         f"{baselines[env]['episodes']}")  # fmt: skip

    table = final_table(groups, scale, reps)
    table.to_csv(out / "results.csv", index=False)
    (out / "results.md").write_text(results_markdown(table, baseline_table(envs, baselines, reps)))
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
    curves, agg_envs, timesteps, agg_notes = score_matrices(groups, scale)
    notes += agg_notes
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # tight_layout / log-scale chatter
        bands = curve_bands(by_env, reps)
        written["curves"] = write_curves(by_env, out, baselines, bands)
        written["stability"] = write_stability(by_env, out, stability_mode)
        ablation = ablation_table(groups)
        written["ablation"] = []
        if not ablation.empty:
            ablation.to_csv(out / "ablation_memory.csv", index=False)
            written["ablation_csv"] = out / "ablation_memory.csv"
            written["ablation"] = write_ablation(groups, ablation, out, baselines, bands)
        written["aggregate"] = []
        if curves:
            reference = "staq" if "staq" in curves else None
            agg_scale = {env: scale[env] for env in agg_envs}
            written["aggregate_md"], written["aggregate"] = aggregate.write_aggregate(
                curves, timesteps, agg_scale, reference, _colors(list(curves)), out, reps
            )

    (out / "code.md").write_text(source_markdown(records))
    written["code_md"] = out / "code.md"

    index = [f"# Benchmark report: {run_dir}\n", (out / "results.md").read_text()]
    index += ["\n" + (out / "code.md").read_text().replace("# Code", "## Code"), "\n## Learning curves\n"]
    index += [f"![{p.stem}]({p.relative_to(out).as_posix()})\n" for p in written["curves"]]  # type: ignore[union-attr]
    index += ["\n## Stability (paper Fig. 3 left, Fig. 7-8)\n"]
    index += [f"![{p.stem}]({p.relative_to(out).as_posix()})\n" for p in written["stability"]]  # type: ignore[union-attr]
    if curves:
        index += ["\n" + (out / "aggregate.md").read_text().replace("# Aggregate", "## Aggregate"), "\n"]
        index += [f"![{p.stem}]({p.relative_to(out).as_posix()})\n" for p in written["aggregate"]]  # type: ignore[union-attr]
    index += ["\n" + (out / "oscillation.md").read_text().replace("# Within", "## Within")]
    if not ablation.empty:
        ablation_md = _markdown(
            ["env", "M", "final return (mean ± sample std)", "mean return, second half", "oscillation", "seeds"],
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
        description="Tables and plots (final returns vs the paper's Table 2 and the random and constant-action "
        "baselines, rliable's aggregate metrics, learning curves, stability, oscillation, memory ablation) of a "
        "benchmark.run output directory.",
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
    parser.add_argument("--baselines", type=Path, default=None,
                        help="the random and constant-action evaluations (default: benchmark/results/baselines)")  # fmt: skip
    parser.add_argument("--bootstrap-reps", type=int, default=aggregate.BOOTSTRAP_REPS,
                        help="bootstrap replications per confidence interval")  # fmt: skip
    args = parser.parse_args(argv)
    try:
        written = write_report(args.run_dir, args.out, args.stability, args.include_incomplete, args.baselines,
                               args.bootstrap_reps)  # fmt: skip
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
