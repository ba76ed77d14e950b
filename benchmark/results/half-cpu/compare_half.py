"""StaQ with a float16 stack (``staq-f16``) against the same run with a float32 one (``staq``), seed by seed.

    python benchmark/results/half-cpu/compare_half.py > benchmark/results/half-cpu/compare-half.txt

The two jobs of one (env, seed) differ only by ``stack_dtype``: they draw the same random numbers in the same
order and act alike until a stored network's rounding changes an action or a TD target. Per pair: the final
return and the mean over all evaluations of each; the first evaluation whose return differs; and, over the SB3 log
dumps (``train_log.csv``, every 4 episodes, values as printed: about 3 significant digits), the step of the first
dump whose ``train/kl`` or ``train/policy_entropy`` differs (computed from the stack, they carry its rounding
from the first push on: a difference there can be that rounding alone, seen in the printed digits), of
the first whose episode lengths or returns differ (the behaviour diverged by then) and of the first whose
``train/loss`` differs (the critics had diverged by then, more than the printed digits show); and the median of
``train/q_max`` over the dumps after 100K steps (the critic's largest Q-value on a minibatch, as logged).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))

from benchmark import report  # noqa: E402

BLOCK = Path(__file__).resolve().parent


def first_difference(a: pd.DataFrame, b: pd.DataFrame, columns: list[str]) -> str:
    """The environment step of the first log dump, in order, where the two logs differ in any of ``columns``
    (as SB3's stdout prints them: to about 3 significant digits), or "none"."""
    n = min(len(a), len(b))
    x, y = a[columns].iloc[:n].reset_index(drop=True), b[columns].iloc[:n].reset_index(drop=True)
    differ = ~((x == y) | (x.isna() & y.isna())).all(axis=1)
    if not differ.any():
        return f"none in {n} dumps"
    i = int(differ.to_numpy().argmax())
    return str(int(min(a["time/total_timesteps"].iloc[i], b["time/total_timesteps"].iloc[i])))


LATE = 100_000


def late_q_max(log: pd.DataFrame) -> float:
    """The median of ``train/q_max`` over the log dumps after ``LATE`` steps."""
    return float(log.loc[log["time/total_timesteps"] > LATE, "train/q_max"].dropna().median())


def main() -> None:
    records, _ = report.load_run(BLOCK)
    found = {(r.job.env, r.job.seed, r.job.label): r for r in records}
    rows = []
    for env, seed in sorted({(e, s) for e, s, label in found if label == "staq-f16"}):
        if (env, seed, "staq") not in found:
            continue
        f32, f16 = found[(env, seed, "staq")], found[(env, seed, "staq-f16")]
        log32, log16 = (pd.read_csv(r.path / "train_log.csv") for r in (f32, f16))
        evals = [int(t) for t, x, y in zip(f32.timesteps, f32.returns, f16.returns) if x != y]
        rows.append({"env": env, "seed": seed, "final f32": round(f32.final, 1), "final f16": round(f16.final, 1),
                     "mean f32": round(float(f32.returns.mean()), 1), "mean f16": round(float(f16.returns.mean()), 1),
                     "first eval differing": evals[0] if evals else "none",
                     "kl/entropy differ by": first_difference(log32, log16, ["train/kl", "train/policy_entropy"]),
                     "episodes differ by": first_difference(log32, log16, ["time/total_timesteps", "rollout/ep_rew_mean"]),
                     "losses differ by": first_difference(log32, log16, ["train/loss"]),
                     "q_max f32 >100K": round(late_q_max(log32)), "q_max f16 >100K": round(late_q_max(log16))})  # fmt: skip
    with pd.option_context("display.width", 250, "display.max_columns", 20):
        print(pd.DataFrame(rows).to_string(index=False))


if __name__ == "__main__":
    main()
