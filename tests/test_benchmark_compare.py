"""Tests of benchmark.compare on hand-made run directories (numbers checked by hand)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from benchmark import compare
from benchmark.archive import TRAIN_LOG
from benchmark.grid import Job
from benchmark.launchers import DONE, job_dir

T = [100, 200, 300, 400]


def _write_job(out: Path, seed: int, returns: list[float], hyperparams: dict[str, str], kl: list[float]) -> None:
    """A complete staq job with an evaluations.npz (2 episodes around each return) and a train_log.csv."""
    job = Job.make("staq", "CartPole-v1", seed, max(T), T[0], 2, hyperparams)
    directory = job_dir(out, job)
    save = directory / "zoo" / "staq" / "CartPole-v1_1"
    save.mkdir(parents=True)
    r = np.asarray(returns, dtype=float)[:, None]
    np.savez(save / "evaluations.npz", timesteps=np.asarray(T), results=np.hstack([r - 1.0, r + 1.0]))
    (directory / "job.json").write_text(json.dumps({"job": job.identity()}))
    evaluations = (save / "evaluations.npz").relative_to(directory).as_posix()
    (directory / DONE).write_text(json.dumps({"job": job.identity(), "evaluations": evaluations}))
    # one dump without a policy update, then one per update; the last update is dumped twice (SB3 repeats it)
    rows = [{"time/total_timesteps": 50, "rollout/ep_rew_mean": 9.0}]
    for k, value in enumerate(kl, start=1):
        rows.append({"time/total_timesteps": 100 * k, "train/policy_updates": k, "train/kl": value,
                     "train/policy_entropy": 0.1 * k})  # fmt: skip
    rows.append(dict(rows[-1], **{"time/total_timesteps": 100 * len(kl) + 10}))
    pd.DataFrame(rows).to_csv(directory / TRAIN_LOG, index=False)


@pytest.fixture
def variants(tmp_path: Path) -> list[str]:
    reference, faster = tmp_path / "reference", tmp_path / "faster"
    base = {"kl_weight": "20.0"}
    _write_job(reference, 0, [10, 200, 200, 500], base, kl=[0.4, 0.2, 0.1, 0.1])
    _write_job(reference, 1, [10, 200, 300, 300], base, kl=[0.3, 0.1, 0.1, 0.3])
    _write_job(faster, 0, [100, 500, 500, 500], {"kl_weight": "5.0"}, kl=[1.0, 1.0])
    _write_job(faster, 1, [300, 500, 480, 500], {"kl_weight": "5.0"}, kl=[2.0, 4.0])
    return [f"paper={reference}", f"kl5={faster}"]


def test_compare_table_has_the_hand_computed_numbers(variants: list[str], tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    assert compare.main([*variants, "--out", str(out), "--threshold", "475"]) == 0
    table = pd.read_csv(out / "compare.csv")
    paper, kl5 = (table[table["variant"] == name].iloc[0] for name in ("paper", "kl5"))
    assert paper["changes"] == "(reference)" and kl5["changes"] == "kl_weight:5.0"
    # finals 500, 300 -> 400 ± 100 sqrt(2) (sample std); per-seed means 227.5 and 202.5 -> 215 ± 12.5 sqrt(2)
    assert (paper["final_mean"], paper["final_std"]) == pytest.approx((400.0, 100.0 * np.sqrt(2)))
    assert (paper["auc_mean"], paper["auc_std"]) == pytest.approx((215.0, 12.5 * np.sqrt(2)))
    # oscillation: (190 + 0 + 300) / 3 and (190 + 100 + 0) / 3 -> mean 130
    assert paper["oscillation_mean"] == pytest.approx(130.0)
    assert paper["first_at_threshold"] == "400 never" and kl5["first_at_threshold"] == "200 200"
    # 4 updates each (the repeated dump is not a new update); late half = updates 3-4
    assert paper["policy_updates"] == "4 4"
    assert paper["kl_late"] == pytest.approx(np.mean([0.1, 0.1, 0.1, 0.3]) * 1.0)
    assert paper["policy_entropy_late"] == pytest.approx(0.35)
    assert kl5["kl_late"] == pytest.approx((1.0 + 4.0) / 2)
    md = (out / "compare.md").read_text()
    assert "| kl5 | `kl_weight:5.0` | 2 | 500 ± 0 |" in md and "| paper | `(reference)` | 2 | 400 ± 141 |" in md
    assert (out / "CartPole-v1_staq.png").read_bytes()[:4] == b"\x89PNG"


def test_compare_reads_the_logs_of_a_run_directory_from_stdout(tmp_path: Path, variants: list[str]) -> None:
    run_dir = Path(variants[0].split("=", 1)[1])
    job = next((run_dir / "jobs").glob("**/seed-0_*"))
    (job / TRAIN_LOG).unlink()
    (job / "stdout.log").write_text(
        "\n".join(
            [
                "-" * 20,
                "| time/      |      |",
                "|    total_timesteps | 100 |",
                "| train/     |      |",
                "|    kl      | 0.5  |",
                "|    policy_updates | 1 |",
                "-" * 20,
            ]
        )
    )
    log = compare.train_log(job)
    assert log["train/kl"].tolist() == [0.5] and log["time/total_timesteps"].tolist() == [100]


def test_a_malformed_variant_is_refused_with_its_value(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"variant='paper' is invalid: expected NAME=RUN_DIR"):
        compare.parse_variant("paper")
    assert compare.main(["paper", "--out", str(tmp_path / "x")]) == 2
    assert compare.main([f"a={tmp_path}", "--out", str(tmp_path / "x")]) == 2  # no jobs/ folder


def test_up_to_compares_the_first_steps_of_runs_with_different_budgets(variants: list[str], tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    assert compare.main([*variants, "--out", str(out), "--up-to", "200"]) == 0
    table = pd.read_csv(out / "compare.csv")
    paper = table[table["variant"] == "paper"].iloc[0]
    # evaluations at 100 and 200 only: finals 200, 200; per-seed means 105, 105
    assert (paper["steps"], paper["final_mean"], paper["auc_mean"]) == (200, 200.0, 105.0)
    assert paper["policy_updates"] == "2 2"  # updates logged at 100 and 200 (not the repeated dump at 410)
    assert compare.main([*variants, "--out", str(out), "--up-to", "50"]) == 2  # no evaluation before 50
