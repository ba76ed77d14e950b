"""StaQ at the paper's configuration (this block) against StaQ with the ``cpu`` preset's overrides (``cpu-classic``).

    python benchmark/results/cpu-staq-paper/compare_preset.py > benchmark/results/cpu-staq-paper/compare-preset.txt

Per run: the final return, the first evaluation at or above the threshold (CartPole-v1 475, Acrobot-v1 -100),
the mean and the oscillation over the second half (evaluations after 75K steps), the worst return there, and
the critic's logged ``train/q_max`` (median per window of environment steps; scaled rewards, c = 10; shown as
``median / bound``) against ``(c r_max + tau_bar) / (1 - gamma)``, the largest soft value any policy can have at
scaled entropy ``tau_bar`` (``tau log n = tau_bar``, gamma 0.99): on CartPole-v1 (``r_max`` = 1) ``1000 + 100
tau_bar`` (1,040 once ``tau_bar`` = 0.4; 1,200 at 2.0), on Acrobot-v1 (-1 a step, 0 at the goal: ``r_max`` = 0)
``100 tau_bar`` (40 to 200). Then, on the final returns normalised as in the reports' ``aggregate.md``,
rliable's probability that a paper-configuration run scores above a preset run, per env and over both.
Only the envs and seeds both blocks hold are compared.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))

from benchmark import aggregate, report  # noqa: E402
from benchmark.baselines import load_baselines  # noqa: E402

RESULTS = ROOT / "benchmark" / "results"
BLOCKS = {"paper": RESULTS / "cpu-staq-paper", "cpu preset": RESULTS / "cpu-classic"}
THRESHOLDS = {"CartPole-v1": 475.0, "Acrobot-v1": -100.0}
WINDOWS = [(0, 20_000), (20_000, 60_000), (60_000, 100_000), (100_000, 150_000)]


def runs(block: Path) -> dict[tuple[str, int], report.RunRecord]:
    records, _ = report.load_run(block)
    return {(r.job.env, r.job.seed): r for r in records if r.job.label == "staq" and r.job.env in THRESHOLDS}


REWARD_MAX = {"CartPole-v1": 1.0, "Acrobot-v1": 0.0}  # the largest reward of a step


def bound(record: report.RunRecord, step: int) -> float:
    """``100 (10 r_max + tau_bar)`` at ``step`` (the entropy schedule of ``hyperparams/staq.yml``, 2.0 -> 0.4)."""
    decay = float(dict(record.job.hyperparams).get("ent_decay_steps", 500_000))
    return 100.0 * (10.0 * REWARD_MAX[record.job.env] + max(0.4, 2.0 - 1.6 * step / decay))


def q_max_medians(record: report.RunRecord) -> list[str]:
    """Per window: the median logged ``train/q_max`` / the bound over the window (``a-b`` where it moves)."""
    log = pd.read_csv(record.path / "train_log.csv")
    if "train/q_max" not in log:
        return ["not logged"] * len(WINDOWS)
    log = log.dropna(subset=["train/q_max"])
    steps = log["time/total_timesteps"]
    cells = []
    for lo, hi in WINDOWS:
        low, high = sorted((bound(record, lo), bound(record, hi)))
        limit = f"{low:.0f}" if low == high else f"{low:.0f}-{high:.0f}"
        cells.append(f"{log[(steps > lo) & (steps <= hi)]['train/q_max'].median():.0f} / {limit}")
    return cells


def main() -> None:
    found = {name: runs(block) for name, block in BLOCKS.items()}
    shared = sorted(set(found["paper"]) & set(found["cpu preset"]))
    rows = []
    for env, seed in shared:
        for name in BLOCKS:
            r = found[name][(env, seed)]
            late = report.second_half(r)
            hits = np.flatnonzero(r.returns >= THRESHOLDS[env])
            rows.append({"env": env, "config": name, "seed": seed, "final": round(r.final, 1),
                         "first >= threshold": int(r.timesteps[hits[0]]) if len(hits) else "never",
                         "late mean": round(float(late.mean()), 1), "late oscillation": round(report.oscillation(late), 1),
                         "late worst": round(float(late.min()), 1),
                         **{f"q_max {lo // 1000}K-{hi // 1000}K": q for (lo, hi), q in zip(WINDOWS, q_max_medians(r))}})  # fmt: skip
    print(pd.DataFrame(rows).to_string(index=False))
    envs = sorted({env for env, _ in shared})
    scale = aggregate.normalisers(envs, load_baselines())
    finals = {}
    for name in BLOCKS:
        seeds = sorted({s for e, s in shared if all((env, s) in shared for env in envs)})
        finals[name] = np.array([[(found[name][(env, s)].final - scale[env][0]) / (scale[env][1] - scale[env][0])
                                  for env in envs] for s in seeds])  # fmt: skip
    from rliable import metrics

    print(f"\nP(paper config > cpu preset), final returns normalised (seeds {seeds}), 95% bootstrap CI:")
    for i, env in enumerate(envs):
        point, ci = aggregate.interval({env: (finals["paper"][:, [i]], finals["cpu preset"][:, [i]])},
                                       metrics.probability_of_improvement)  # fmt: skip
        print(f"  {env}: {float(point[env]):.2f} [{ci[env][0, 0]:.2f}, {ci[env][1, 0]:.2f}]")
    if len(envs) > 1:
        point, ci = aggregate.interval(
            {"both": (finals["paper"], finals["cpu preset"])}, metrics.probability_of_improvement
        )
        print(f"  both envs: {float(point['both']):.2f} [{ci['both'][0, 0]:.2f}, {ci['both'][1, 0]:.2f}]")


if __name__ == "__main__":
    main()
