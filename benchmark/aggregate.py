"""The field's statistics of a benchmark run, from ``rliable`` (Agarwal et al. 2021, "Deep RL at the Edge of the
Statistical Precipice"): what :mod:`benchmark.report` writes into ``aggregate.md`` and ``aggregate/``.

Scores are normalised per env, ``(return - uniform random) / (paper best - uniform random)``: 0 is the
uniform-random policy (``benchmark/results/baselines/``, :mod:`benchmark.baselines`), 1 the best return of any
algorithm in the paper's Table 2 for that env. Every interval is rliable's stratified-bootstrap 95%
confidence interval (percentile method; runs resampled within each env), with a fixed seed so that a report
regenerates byte for byte. The metrics are rliable's (``rliable.metrics``); :func:`iqm_per_evaluation`,
:func:`mean_per_evaluation` and :func:`score_distribution` apply them at every evaluation or threshold in one
array operation, which the tests check against rliable's own functions.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import scipy.stats

from benchmark.paper import paper_best

__all__ = [
    "BOOTSTRAP_REPS",
    "Baselines",
    "baseline_table",
    "interval",
    "iqm_per_evaluation",
    "mean_ci",
    "mean_per_evaluation",
    "normalisers",
    "sample_std",
    "score_distribution",
    "score_matrices",
    "write_aggregate",
]

BOOTSTRAP_REPS = 2000
"""Bootstrap replications per interval (rliable's default is 50000; 2000 keeps a block's report to minutes on
two cores; ``python -m benchmark.report --bootstrap-reps`` changes it)."""
BOOTSTRAP_SEED = 0

AGGREGATE_METRICS = ("IQM", "mean", "optimality gap")

Scores = Mapping[str, np.ndarray]
"""Per algorithm label, normalised scores ``(n_runs, n_tasks)`` (or ``(n_runs, n_tasks, n_evals)``)."""


def interval(
    scores: Mapping[str, np.ndarray | tuple[np.ndarray, np.ndarray]],
    func: Callable[..., np.ndarray],
    reps: int = BOOTSTRAP_REPS,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """``rliable.library.get_interval_estimates`` with the report's fixed seed: ``(points, cis (2, ...))``.

    rliable 1.2's ``StratifiedBootstrap.update_indices`` draws from numpy's global generator whatever
    ``random_state`` says, so that generator is seeded for each key's call and restored afterwards; each key's
    interval is then the same whatever the other keys and whatever ran before.
    """
    from rliable import library as rly

    points, cis = {}, {}
    for key, value in scores.items():
        state = np.random.get_state()
        np.random.seed(BOOTSTRAP_SEED)
        try:
            with warnings.catch_warnings():  # arch: "random_state is deprecated", the argument rliable passes
                warnings.simplefilter("ignore", FutureWarning)
                p, c = rly.get_interval_estimates({key: value}, func, reps=reps,
                                                  random_state=np.random.RandomState(BOOTSTRAP_SEED))  # fmt: skip
        finally:
            np.random.set_state(state)
        points[key], cis[key] = np.asarray(p[key]), np.asarray(c[key])
    return points, cis


def sample_std(values: np.ndarray) -> float:
    """Sample std (ddof=1) of ``values``; NaN for fewer than two."""
    return float(np.std(values, ddof=1)) if len(values) > 1 else math.nan


def mean_ci(values: Sequence[float], reps: int = BOOTSTRAP_REPS) -> tuple[float, float, float]:
    """``(mean, 95% CI low, high)`` over runs (rliable's bootstrap of the mean; one env, so plain resampling)."""
    from rliable import metrics

    scores = np.asarray(values, dtype=np.float64).reshape(-1, 1)
    point, ci = interval({"x": scores}, lambda s: np.array([metrics.aggregate_mean(s)]), reps)
    return float(point["x"][0]), float(ci["x"][0, 0]), float(ci["x"][1, 0])


Baselines = dict[str, dict]
"""``benchmark.baselines.load_baselines()``: per env id, the random and constant-action evaluations."""


def normalisers(envs: Iterable[str], baselines: Baselines) -> dict[str, tuple[float, float]]:
    """Per env with both: ``(uniform-random mean return, best return of the paper's Table 2)``, the 0 and 1 of
    the normalised score."""
    found = {}
    for env in envs:
        best = paper_best(env)
        if best is not None and env in baselines:
            found[env] = (float(np.mean(baselines[env]["policies"]["random"]["per_seed"])), best)
    return found


def baseline_table(envs: Iterable[str], baselines: Baselines, reps: int = BOOTSTRAP_REPS) -> pd.DataFrame:
    """Per env: the uniform-random policy and the best constant action, each ``policy, n_seeds`` (evaluation
    seeds), ``episodes`` (per evaluation), ``mean, ci_low, ci_high, sd`` of the per-seed evaluations."""
    rows = []
    for env in envs:
        if env not in baselines:
            continue
        data = baselines[env]
        best = data["best_constant"]
        for name, policy in (("uniform random", "random"), (f"constant action {best.split('-')[1]} (best)", best)):
            per_seed = np.asarray(data["policies"][policy]["per_seed"])
            mean, low, high = mean_ci(per_seed, reps)
            rows.append({"env": env, "policy": name, "n_seeds": len(per_seed), "episodes": data["episodes"],
                         "mean": mean, "ci_low": low, "ci_high": high, "sd": sample_std(per_seed)})  # fmt: skip
    return pd.DataFrame(rows, columns=["env", "policy", "n_seeds", "episodes", "mean", "ci_low", "ci_high", "sd"])


def score_matrices(
    groups: dict[tuple[str, str], list[Any]], scale: dict[str, tuple[float, float]]
) -> tuple[dict[str, np.ndarray], list[str], np.ndarray | None, list[str]]:
    """Normalised scores for rliable: ``(curves, envs, timesteps, notes)``.

    ``curves[label]`` is ``(n_runs, n_envs, n_evals)``, over the envs of ``scale`` that every label ran (a label
    missing one is left out, with a note), the seeds that label ran on all of them, and the evaluations all
    runs share (``timesteps``: ``None``, with a note, where their steps differ). ``curves[label][..., -1]`` are
    the final scores.
    """
    notes: list[str] = []
    labels = list(dict.fromkeys(label for (_, label) in groups))
    envs = [env for env in scale if any((env, label) in groups for label in labels)]
    for label in labels:
        missing = [env for env in envs if (env, label) not in groups]
        if missing:
            notes.append(f"aggregate: {label} left out (no runs on {', '.join(missing)})")
    labels = [label for label in labels if all((env, label) in groups for env in envs)]
    if not envs or not labels:
        return {}, envs, None, notes
    runs: dict[str, list[list[Any]]] = {}
    for label in labels:
        seeds = set.intersection(*({r.job.seed for r in groups[(env, label)]} for env in envs))
        dropped = sorted({r.job.seed for env in envs for r in groups[(env, label)]} - seeds)
        if dropped:
            notes.append(f"aggregate: {label} seeds {dropped} left out (not run on every env)")
        if not seeds:
            continue
        runs[label] = [[r for r in groups[(env, label)] if r.job.seed in seeds] for env in envs]
    if not runs:
        return {}, envs, None, notes
    every = [r for per_env in runs.values() for env_runs in per_env for r in env_runs]
    n = min(len(r.returns) for r in every)
    timesteps: np.ndarray | None = every[0].timesteps[:n]
    if any(not np.array_equal(r.timesteps[:n], timesteps) for r in every):
        notes.append("aggregate: the runs' evaluation steps differ; no sample-efficiency curve")
        timesteps = None
    curves = {}
    for label, per_env in runs.items():
        raw = np.stack([np.stack([r.returns[:n] for r in env_runs]) for env_runs in per_env], axis=1)
        zero = np.array([scale[env][0] for env in envs])[None, :, None]
        one = np.array([scale[env][1] for env in envs])[None, :, None]
        curves[label] = (raw - zero) / (one - zero)
    return curves, envs, timesteps, notes


def iqm_per_evaluation(scores: np.ndarray) -> np.ndarray:
    """rliable's ``aggregate_iqm`` (scipy's 25% ``trim_mean`` over all runs and envs) at each evaluation of
    ``(n_runs, n_envs, n_evals)`` scores, in one call: ``(n_evals,)``."""
    return scipy.stats.trim_mean(scores.reshape(-1, scores.shape[-1]), proportiontocut=0.25, axis=0)


def mean_per_evaluation(scores: np.ndarray) -> np.ndarray:
    """rliable's ``aggregate_mean`` (the mean over envs of the mean over runs) at each evaluation: ``(n_evals,)``."""
    return scores.mean(axis=0).mean(axis=0)


def _aggregates(scores: np.ndarray) -> np.ndarray:
    from rliable import metrics

    return np.array([metrics.aggregate_iqm(scores), metrics.aggregate_mean(scores),
                     metrics.aggregate_optimality_gap(scores)])  # fmt: skip


def score_distribution(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """rliable's ``score_distributions`` (the fraction of runs scoring above each tau; a performance profile),
    every tau in one comparison: ``(len(taus),)``."""
    return (scores.reshape(-1, 1) > taus.reshape(1, -1)).mean(axis=0)


def _fmt_ci(point: float, ci: np.ndarray) -> str:
    return f"{point:.2f} [{ci[0]:.2f}, {ci[1]:.2f}]"


def write_aggregate(
    curves: Scores,
    timesteps: np.ndarray | None,
    normalisers: Mapping[str, tuple[float, float]],
    reference: str | None,
    colors: Mapping[str, object],
    out: Path,
    reps: int = BOOTSTRAP_REPS,
) -> tuple[Path, list[Path]]:
    """``aggregate.md`` and ``aggregate.csv`` (the normalisation; IQM, mean and optimality gap of the final scores
    ``curves[label][..., -1]``; ``P(reference > X)`` for every other label X) into ``out``, and into
    ``out/aggregate/`` the figures ``intervals.png``, ``profiles.png`` (performance profiles) and, given
    ``timesteps``, ``sample_efficiency.png`` (IQM at each evaluation, CI bands). Returns ``(aggregate.md, figures)``."""
    import matplotlib.pyplot as plt
    from rliable import metrics, plot_utils

    finals = {label: scores[..., -1] for label, scores in curves.items()}
    labels, rows = list(finals), []
    points, cis = interval(finals, _aggregates, reps)
    for label in labels:
        rows += [{"label": label, "metric": metric, "versus": "", "point": points[label][i],
                  "ci_low": cis[label][0, i], "ci_high": cis[label][1, i], "runs": finals[label].shape[0],
                  "envs": finals[label].shape[1]} for i, metric in enumerate(AGGREGATE_METRICS)]  # fmt: skip
    lines = [
        "# Aggregate metrics (rliable)",
        "",
        "Final evaluation of each run, normalised per env: (return - uniform random) / (paper best - uniform "
        "random), 0 = the uniform-random policy, 1 = the best return of any algorithm in the paper's Table 2 "
        f"(5M steps). Point estimate [95% stratified-bootstrap CI] over runs, {reps} bootstrap replications. "
        "Optimality gap: the mean shortfall below 1 (lower is better).",
        "",
        "| env | uniform random (0) | paper best (1) |",
        "|---|---|---|",
        *[f"| {env} | {zero:.2f} | {one:g} |" for env, (zero, one) in normalisers.items()],
        "",
        "| algorithm | runs x envs | " + " | ".join(AGGREGATE_METRICS) + " |",
        "|---|---|---|---|---|",
        *[f"| {r['label']} | {r['runs']} x {r['envs']} | " + " | ".join(
            _fmt_ci(q["point"], np.array([q["ci_low"], q["ci_high"]])) for q in rows if q["label"] == r["label"]
        ) + " |" for r in rows if r["metric"] == "IQM"],
    ]  # fmt: skip
    if reference is not None and len(finals) > 1:
        pairs = {other: (finals[reference], finals[other]) for other in labels if other != reference}
        improvement, improvement_cis = interval(pairs, metrics.probability_of_improvement, reps)
        lines += ["", f"Probability of improvement: P({reference} > X) is the probability that a run of {reference} "
                  "scores above a run of X on an env drawn at random (0.5: no difference; Mann-Whitney per env, "
                  "averaged over envs).", "", f"| X | P({reference} > X) |", "|---|---|"]  # fmt: skip
        for other in pairs:
            point, ci = float(improvement[other]), improvement_cis[other][:, 0]
            lines.append(f"| {other} | {_fmt_ci(point, ci)} |")
            rows.append({"label": reference, "metric": "probability of improvement", "versus": other, "point": point,
                         "ci_low": ci[0], "ci_high": ci[1], "runs": finals[reference].shape[0],
                         "envs": finals[reference].shape[1]})  # fmt: skip
    (out / "aggregate.md").write_text("\n".join(lines) + "\n")
    pd.DataFrame(rows).to_csv(out / "aggregate.csv", index=False)

    figures = out / "aggregate"
    figures.mkdir(parents=True, exist_ok=True)
    colors = {label: colors[label] for label in labels}
    fig, _ = plot_utils.plot_interval_estimates(points, cis, metric_names=list(AGGREGATE_METRICS), algorithms=labels,
                                                colors=colors, xlabel="normalised score", subfigure_width=3.6,
                                                row_height=0.5, xlabel_y_coordinate=-0.35)  # fmt: skip
    paths = [figures / "intervals.png"]
    fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    every = np.concatenate([scores.ravel() for scores in finals.values()])
    taus = np.linspace(min(0.0, float(every.min())), max(1.0, float(every.max())), 101)
    profiles, profile_cis = interval(finals, lambda s: score_distribution(s, taus), reps)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    plot_utils.plot_performance_profiles(profiles, taus, performance_profile_cis=profile_cis, colors=colors, ax=ax,
                                         xlabel=r"normalised score ($\tau$)", labelsize="large",
                                         ticklabelsize="large", legend=True, legendsize="small")  # fmt: skip
    paths.append(figures / "profiles.png")
    fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    if timesteps is not None:
        iqm, iqm_cis = interval(curves, iqm_per_evaluation, reps)
        fig, ax = plt.subplots(figsize=(7, 4.5))
        plot_utils.plot_sample_efficiency_curve(timesteps, iqm, iqm_cis, algorithms=labels, colors=colors, ax=ax,
                                                xlabel="environment steps", ylabel="IQM of normalised return",
                                                labelsize="large", ticklabelsize="large", legend=True,
                                                legendsize="small")  # fmt: skip
        paths.append(figures / "sample_efficiency.png")
        fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
        plt.close(fig)
    return out / "aggregate.md", paths
