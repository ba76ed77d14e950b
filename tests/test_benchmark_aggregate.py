"""Tests of benchmark.aggregate (rliable's metrics on normalised scores) and of the report's aggregate pieces."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from rliable import library as rly
from rliable import metrics

from benchmark import aggregate, report
from benchmark.baselines import load_baselines
from benchmark.grid import Job
from benchmark.launchers import DONE, job_dir

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _job(out: Path, label: str, env: str, seed: int, returns: list[float]) -> None:
    timesteps = [100 * (i + 1) for i in range(len(returns))]
    job = Job.make(label, env, seed, timesteps[-1], 100, 2)
    directory = job_dir(out, job)
    (directory / "zoo").mkdir(parents=True)
    r = np.asarray(returns, dtype=float)[:, None]
    np.savez(directory / "zoo" / "evaluations.npz", timesteps=np.asarray(timesteps), results=np.hstack([r, r]))
    (directory / "job.json").write_text(json.dumps({"job": job.identity()}))
    (directory / DONE).write_text(json.dumps({"job": job.identity(), "evaluations": "zoo/evaluations.npz"}))


def _baseline(directory: Path, env: str, random: float) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    data = {"env": env, "episodes": 2, "seeds": [0, 1], "best_constant": "constant-0",
            "policies": {"random": {"per_seed": [random, random]}, "constant-0": {"per_seed": [random, random]}}}  # fmt: skip
    (directory / f"{env}.json").write_text(json.dumps(data))


@pytest.fixture
def two_env_run(tmp_path: Path) -> tuple[Path, Path]:
    """staq and dqn, 4 seeds, on CartPole-v1 (random 0, paper best 500) and Acrobot-v1 (random -500, best -62).

    Normalised finals: staq CartPole 1, 0.5, 0, 1 and Acrobot 1, 0, 0.5, 1; dqn 0 everywhere. So staq's 8 scores
    sorted are 0 0 .5 .5 1 1 1 1: IQM (the middle four) 0.75, mean 0.625, optimality gap 3/8; dqn 0, 0, 1.
    P(staq > dqn) per env: 3 of 4 staq runs above all 4 dqn runs, the fourth tied (half): 14/16 = 0.875.
    """
    out, baselines = tmp_path / "run", tmp_path / "baselines"
    _baseline(baselines, "CartPole-v1", 0.0)
    _baseline(baselines, "Acrobot-v1", -500.0)
    for seed, (cartpole, acrobot) in enumerate([(500, -62), (250, -500), (0, -281), (500, -62)]):
        _job(out, "staq", "CartPole-v1", seed, [0.0, 0.0, cartpole])  # the first evaluations: 0 and -500
        _job(out, "staq", "Acrobot-v1", seed, [-500.0, -500.0, acrobot])
        _job(out, "dqn", "CartPole-v1", seed, [0.0, 250.0, 0.0])
        _job(out, "dqn", "Acrobot-v1", seed, [-500.0, -281.0, -500.0])
    return out, baselines


def test_aggregate_metrics_and_probability_of_improvement_match_values_by_hand(two_env_run: tuple[Path, Path]) -> None:
    out, baselines = two_env_run
    written = report.write_report(out, baselines_dir=baselines, reps=500)
    table = pd.read_csv(written["aggregate_md"].with_name("aggregate.csv")).fillna("")
    point = {(r.label, r.metric, r.versus): r for r in table.itertuples()}
    staq = [point[("staq", m, "")].point for m in ("IQM", "mean", "optimality gap")]
    dqn = [point[("dqn", m, "")].point for m in ("IQM", "mean", "optimality gap")]
    assert staq == pytest.approx([0.75, 0.625, 0.375]) and dqn == pytest.approx([0.0, 0.0, 1.0])
    improvement = point[("staq", "probability of improvement", "dqn")]
    assert improvement.point == pytest.approx(0.875) and improvement.ci_low <= 0.875 <= improvement.ci_high
    assert all(r.ci_low <= r.point + 1e-12 and r.point <= r.ci_high + 1e-12 for r in table.itertuples())
    assert (point[("dqn", "IQM", "")].ci_low, point[("dqn", "IQM", "")].ci_high) == (0.0, 0.0)  # no spread
    text = written["aggregate_md"].read_text()
    assert "| staq | 4 x 2 | 0.75 [" in text and "| Acrobot-v1 | -500.00 | -62 |" in text
    assert {p.name for p in written["aggregate"]} == {"intervals.png", "profiles.png", "sample_efficiency.png"}
    assert all(p.read_bytes()[:8] == PNG_SIGNATURE for p in written["aggregate"])
    assert "## Aggregate metrics" in Path(written["report_md"]).read_text()


def test_score_matrices_normalise_per_env_and_keep_the_evaluations(two_env_run: tuple[Path, Path]) -> None:
    out, baselines = two_env_run
    groups, _ = report.group_runs(report.load_run(out)[0])
    scale = aggregate.normalisers(["CartPole-v1", "Acrobot-v1", "MountainCar-v0"], load_baselines(baselines))
    assert scale == {"CartPole-v1": (0.0, 500.0), "Acrobot-v1": (-500.0, -62.0)}  # MountainCar: no baseline
    curves, envs, timesteps, notes = aggregate.score_matrices(groups, scale)
    assert set(curves) == {"staq", "dqn"} and timesteps.tolist() == [100, 200, 300] and not notes
    column = {env: i for i, env in enumerate(envs)}
    np.testing.assert_allclose(curves["staq"][:, column["CartPole-v1"], -1], [1.0, 0.5, 0.0, 1.0])
    np.testing.assert_allclose(curves["staq"][:, column["Acrobot-v1"], -1], [1.0, 0.0, 0.5, 1.0])
    np.testing.assert_allclose(curves["dqn"][:, column["Acrobot-v1"], 1], [0.5] * 4)
    # a label missing an env is left out of the aggregate, with a note
    groups[("CartPole-v1", "ppo")] = groups[("CartPole-v1", "dqn")]
    curves, _, _, notes = aggregate.score_matrices(groups, scale)
    assert "ppo" not in curves and any("ppo left out" in n for n in notes)


def test_vectorised_metrics_equal_rliables_own_functions() -> None:
    rng = np.random.default_rng(0)
    scores = rng.normal(size=(5, 3, 7))
    expected_iqm = [metrics.aggregate_iqm(scores[..., i]) for i in range(7)]
    expected_mean = [metrics.aggregate_mean(scores[..., i]) for i in range(7)]
    np.testing.assert_allclose(aggregate.iqm_per_evaluation(scores), expected_iqm)
    np.testing.assert_allclose(aggregate.mean_per_evaluation(scores), expected_mean)
    taus = np.linspace(-2, 2, 11)
    np.testing.assert_allclose(aggregate.score_distribution(scores[..., 0], taus),
                               rly.score_distributions(scores[..., 0], taus))  # fmt: skip


def test_intervals_are_reproducible_and_the_mean_ci_of_a_single_env_resamples_its_runs() -> None:
    values = [0.2, 1.2, 0.2, 0.4, 0.0, 0.0, 0.0, 0.2, 0.2, 0.4]  # rliable draws from numpy's global generator
    first = aggregate.mean_ci(values)
    np.random.seed(123)
    assert aggregate.mean_ci(values) == first and aggregate.mean_ci(values) == first
    state = np.random.get_state()[1].copy()
    aggregate.mean_ci(values)
    np.testing.assert_array_equal(np.random.get_state()[1], state)  # the caller's generator is left as it was
    values = [30.0, 60.0, 30.0]
    mean, low, high = aggregate.mean_ci(values)
    assert mean == pytest.approx(40.0) and (low, high) == (30.0, 60.0)  # P(all 30) = 0.30, P(all 60) = 0.04
    assert aggregate.mean_ci([5.0, 5.0]) == (5.0, 5.0, 5.0)
