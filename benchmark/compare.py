"""Side-by-side variants of one experiment: ``python -m benchmark.compare NAME=RUN_DIR ... --out DIR``.

Each variant is a run directory (``benchmark.run`` output or a :mod:`benchmark.archive` copy) holding the
same (env, algorithm) grid run with different ``--hyperparams``, e.g. an ablation that changes one knob
at a time. For every (env, algorithm) this writes into ``DIR``:

- ``compare.md`` / ``compare.csv``: per variant, the overrides that differ from the first variant, the
  final return, the mean return over all evaluations (area under the curve: what a plateau costs), the
  first evaluation at which each seed reached ``--threshold``, the oscillation (mean absolute change
  between consecutive evaluations), and, from the training logs, the number of policy updates logged and
  the mean ``train/kl`` and ``train/policy_entropy`` over the last half of them (SB3 dumps its logs every
  few episodes: when two updates fall between two dumps, only the second is logged);
- ``<env>_<algo>.png``: learning curves (mean and ±1 sample std over seeds) of every variant, and below them
  the logged ``train/kl`` and ``train/policy_entropy`` of every seed against environment steps.

Training logs are read from each job's ``train_log.csv`` (archives) or ``stdout.log`` (run directories);
a job without either contributes to the returns only. Means and stds are over seeds; stds are sample stds
(ddof=1), none with one seed.

``--up-to STEPS`` compares variants run with different budgets on their first ``STEPS`` environment
steps (evaluations and policy updates after it are dropped). That is the same as running them all for
``STEPS`` only when nothing in the training depends on the total budget: a constant learning rate and
schedules counted in absolute steps, as StaQ's entropy schedule, but not RL-Zoo's ``lin_`` schedules.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from benchmark.archive import TRAIN_LOG, parse_sb3_stdout
from benchmark.report import RunRecord, group_runs, load_run, oscillation, stack_curves

__all__ = ["compare_table", "main", "parse_variant", "train_log", "truncate"]

LOG_KEYS = ("train/kl", "train/policy_entropy")


def parse_variant(text: str) -> tuple[str, Path]:
    """``"NAME=RUN_DIR"`` -> ``(NAME, Path(RUN_DIR))``.

    :raises ValueError: no ``=``, or an empty name or directory
    """
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise ValueError(f"variant={text!r} is invalid: expected NAME=RUN_DIR, e.g. kl5=runs/plateau/kl5")
    return name, Path(path)


def train_log(job_dir: Path) -> pd.DataFrame:
    """The SB3 logger's dumps of one job as numbers (``time/total_timesteps``, ``train/kl``, ...); may be empty."""
    if (job_dir / TRAIN_LOG).is_file():
        frame = pd.read_csv(job_dir / TRAIN_LOG)
    elif (job_dir / "stdout.log").is_file():
        frame = pd.DataFrame(parse_sb3_stdout((job_dir / "stdout.log").read_text(errors="replace")))
    else:
        return pd.DataFrame()
    return frame.apply(pd.to_numeric, errors="coerce")


def _policy_updates(job_dir: Path, up_to: int | None = None) -> pd.DataFrame:
    """The dumps that follow a policy update (they carry ``train/kl``), with the step and the logged keys."""
    log = train_log(job_dir)
    if log.empty or "train/kl" not in log:
        return pd.DataFrame(columns=["time/total_timesteps", *LOG_KEYS])
    updates = log.dropna(subset=["train/kl"])
    if up_to is not None:
        updates = updates[updates["time/total_timesteps"] <= up_to]
    if "train/policy_updates" in updates:  # one row per update (a dump repeats the last recorded value)
        updates = updates.drop_duplicates(subset=["train/policy_updates"])
    return updates[["time/total_timesteps", *[k for k in LOG_KEYS if k in updates]]]


def _differing_overrides(variant: dict[str, str], reference: dict[str, str]) -> str:
    keys = sorted(set(variant) | set(reference))
    changed = [f"{k}:{variant.get(k, '(default)')}" for k in keys if variant.get(k) != reference.get(k)]
    return " ".join(changed) if changed else "(reference)"


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample std (ddof=1; NaN with fewer than two values)."""
    array = np.asarray(values, dtype=np.float64)
    if not len(array):
        return math.nan, math.nan
    return float(array.mean()), float(array.std(ddof=1)) if len(array) > 1 else math.nan


def truncate(variants: dict[str, dict[tuple[str, str], list[RunRecord]]], up_to: int) -> None:
    """Drop, in place, every evaluation after ``up_to`` environment steps.

    :raises ValueError: a run has no evaluation at or before ``up_to``
    """
    for groups in variants.values():
        for runs in groups.values():
            for run in runs:
                keep = run.timesteps <= up_to
                if not keep.any():
                    raise ValueError(f"up_to={up_to} is invalid: {run.path} has no evaluation at or before it")
                run.timesteps, run.returns = run.timesteps[keep], run.returns[keep]


def compare_table(
    variants: dict[str, dict[tuple[str, str], list[RunRecord]]],
    threshold: float | None = None,
    up_to: int | None = None,
) -> pd.DataFrame:
    """One row per (env, algorithm, variant); see the module docstring for the columns.

    :param up_to: read only the policy updates logged at or before this step (see :func:`truncate`)
    """
    rows = []
    keys = [key for groups in variants.values() for key in groups]
    for env, label in dict.fromkeys(keys):
        reference: dict[str, str] | None = None
        for name, groups in variants.items():
            runs = groups.get((env, label))
            if not runs:
                continue
            overrides = dict(runs[0].job.hyperparams)
            reference = overrides if reference is None else reference
            _, returns = stack_curves(runs)
            updates = [_policy_updates(r.path, up_to) for r in runs]
            late = [u.iloc[len(u) // 2 :] for u in updates]
            row: dict[str, object] = {
                "env": env,
                "algo": label,
                "variant": name,
                "changes": _differing_overrides(overrides, reference),
                "n_seeds": len(runs),
                "steps": int(runs[0].timesteps[-1]),
                "final_mean": _mean_std(returns[:, -1])[0],
                "final_std": _mean_std(returns[:, -1])[1],
                "auc_mean": _mean_std(returns.mean(axis=1))[0],
                "auc_std": _mean_std(returns.mean(axis=1))[1],
                "oscillation_mean": _mean_std([oscillation(r.returns) for r in runs])[0],
                "policy_updates": " ".join(str(len(u)) for u in updates),
            }
            for key in LOG_KEYS:
                values = [float(u[key].mean()) for u in late if key in u and len(u)]
                row[f"{key.split('/')[1]}_late"] = _mean_std(values)[0] if values else math.nan
            if threshold is not None:
                row["first_at_threshold"] = " ".join(_first_reaching(r, threshold) for r in runs)
            rows.append(row)
    return pd.DataFrame(rows)


def _first_reaching(record: RunRecord, threshold: float) -> str:
    hits = np.flatnonzero(record.returns >= threshold)
    return str(int(record.timesteps[hits[0]])) if len(hits) else "never"


def _pm(mean: float, std: float) -> str:
    return f"{mean:.0f}" if math.isnan(std) else f"{mean:.0f} ± {std:.0f}"


def _markdown(table: pd.DataFrame, threshold: float | None) -> str:
    header = ["variant", "change vs reference", "seeds", "final return (mean ± sample std)",
              "mean over evaluations (± sample std)", "oscillation"]  # fmt: skip
    header += ["policy updates logged", "KL/update (late)", "entropy (late)"]
    if threshold is not None:
        header.append(f"first evaluation >= {threshold:g}")
    lines = []
    for (env, label), part in table.groupby(["env", "algo"], sort=False):
        lines += [f"### {env}, {label} ({int(part['steps'].iloc[0])} steps)", ""]
        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for _, row in part.iterrows():
            cells = [
                str(row["variant"]),
                f"`{row['changes']}`",
                str(row["n_seeds"]),
                _pm(row["final_mean"], row["final_std"]),
                _pm(row["auc_mean"], row["auc_std"]),
                f"{row['oscillation_mean']:.0f}",
                str(row["policy_updates"]),
                f"{row['kl_late']:.3g}",
                f"{row['policy_entropy_late']:.3g}",
            ]
            if threshold is not None:
                cells.append(str(row["first_at_threshold"]))
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def _plot(
    variants: dict[str, dict[tuple[str, str], list[RunRecord]]], env: str, label: str, path: Path, up_to: int | None
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_ret, ax_kl, ax_ent) = plt.subplots(3, 1, figsize=(7.5, 9), sharex=True)
    colors = plt.get_cmap("tab10")
    for i, (name, groups) in enumerate(variants.items()):
        runs = groups.get((env, label))
        if not runs:
            continue
        color = colors(i % 10)
        timesteps, returns = stack_curves(runs)
        mean, std = returns.mean(axis=0), returns.std(axis=0, ddof=1) if len(runs) > 1 else 0.0 * returns[0]
        ax_ret.plot(timesteps, mean, color=color, label=f"{name} ({len(runs)})")
        ax_ret.fill_between(timesteps, mean - std, mean + std, color=color, alpha=0.15)
        for j, run in enumerate(runs):
            updates = _policy_updates(run.path, up_to)
            if updates.empty:
                continue
            style = "-" if j == 0 else "--"
            steps = updates["time/total_timesteps"]
            ax_kl.plot(steps, updates["train/kl"], style, color=color, lw=1)
            if "train/policy_entropy" in updates:
                ax_ent.plot(steps, updates["train/policy_entropy"], style, color=color, lw=1)
    ax_ret.set_ylabel("return (mean ± sample std over seeds)")
    ax_ret.set_title(f"{env}, {label}: variants")
    ax_ret.legend(fontsize=8)
    ax_kl.set_ylabel("KL(pi_k+1 || pi_k) per update")
    ax_kl.set_yscale("log")
    ax_ent.set_ylabel("policy entropy (nats)")
    ax_ent.set_xlabel("environment steps (solid: first seed, dashed: others)")
    for ax in (ax_ret, ax_kl, ax_ent):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m benchmark.compare``; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m benchmark.compare",
        description="Compare variants (run directories) of one experiment: returns and policy-update logs.",
    )
    parser.add_argument("variants", nargs="+", metavar="NAME=RUN_DIR", help="the first is the reference")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--threshold", type=float, help="report the first evaluation reaching this return")
    parser.add_argument("--up-to", type=int, help="compare the first UP_TO environment steps only")
    args = parser.parse_args(argv)
    variants: dict[str, dict[tuple[str, str], list[RunRecord]]] = {}
    try:
        for text in args.variants:
            name, run_dir = parse_variant(text)
            if name in variants:
                raise ValueError(f"variant={name!r} is invalid: names must be unique")
            records, _ = load_run(run_dir)
            variants[name], notes = group_runs(records)
            for note in notes:
                print(f"benchmark.compare: {name}: {note}", file=sys.stderr)
        if args.up_to is not None:
            truncate(variants, args.up_to)
    except (ValueError, FileNotFoundError) as exc:
        print(f"benchmark.compare: error: {exc}", file=sys.stderr)
        return 2
    table = compare_table(variants, args.threshold, args.up_to)
    if table.empty:
        print("benchmark.compare: error: no complete job in any variant", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out / "compare.csv", index=False)
    (args.out / "compare.md").write_text(_markdown(table, args.threshold))
    for env, label in dict.fromkeys(zip(table["env"], table["algo"], strict=True)):
        _plot(variants, env, label, args.out / f"{env.replace('/', '-')}_{label}.png", args.up_to)
    print(f"benchmark.compare: {len(table)} rows -> {args.out / 'compare.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
