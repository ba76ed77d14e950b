"""Smoke tests of benchmark.timing and benchmark.throughput (tiny budgets: they check the machinery, not speed)."""

import math
from pathlib import Path

import pytest
import torch as th

from benchmark import throughput, timing


def test_timing_table_has_every_algorithm_and_ratios(tmp_path: Path) -> None:
    out = tmp_path / "timing.md"
    timing.main(
        ["--envs", "CartPole-v1", "--memory-sizes", "1", "4", "--algos", "dqn", "--train-steps", "64",
         "--predict-steps", "50", "--rounds", "1", "--warmup-steps", "600", "--out", str(out)]
    )  # fmt: skip
    text = out.read_text()
    assert "device cpu" in text
    rows = [line for line in text.splitlines() if line.startswith("| staq-M") or line.startswith("| dqn")]
    assert [row.split("|")[1].strip() for row in rows] == ["staq-M1", "staq-M4", "dqn"]
    assert rows[0].split("|")[3].strip() == "1.00" and rows[2].split("|")[4].strip() == "1.00"


def test_paper_config_reads_the_yml_entry() -> None:
    config = timing.paper_config("staq", "DiscreteHopper-v4")
    assert config["target_agg"] == "min" and config["reward_scale"] == 1.0 and "n_timesteps" not in config
    assert config["policy_kwargs"]["net_arch"] == [256, 256]


def test_throughput_sections_report_ratios() -> None:
    cpu = th.device("cpu")
    acting = throughput.acting_vs_bandwidth(cpu, repeats=2)
    assert [r.name.split(",")[1].strip() for r in acting] == ["batch 1", "batch 8"]
    assert all(r.measured > 0 and r.met in (True, False) for r in acting)
    (update,) = throughput.policy_update_cost(cpu, repeats=1)
    assert update.measured > 0 and "M=300" in update.detail
    table = throughput.report([*acting, update], "header")
    assert table.count("\n| ") == 4  # the column titles and 3 result rows


def test_throughput_step_check_section_reports_a_ratio() -> None:
    (result,) = throughput.step_check_cost(
        th.device("cpu"), steps=10, rounds=1, all_n_envs=(2,), memory_sizes=(1,), warm_up=10
    )
    assert result.name == "finite-data check / learn() step, n_envs=2, StaQ M=1"
    assert 0 < result.measured < 1 and result.goal == 0.02


def test_overlap_capacity_times_acting_and_a_gradient_step_alone_and_together() -> None:
    rows = throughput.overlap_capacity(repeats=1, rounds=1, memory_size=3)
    assert [r.name.split(" ")[0] for r in rows] == ["acting", "gradient", "speedup"]
    assert all(r.measured > 0 and math.isfinite(r.measured) and r.goal is None for r in rows)
    assert "M=3 " in rows[0].name and "serial" in rows[2].detail


def test_conv_throughput_rows_report_ratios() -> None:
    rows = throughput.conv_acting(th.device("cpu"), repeats=1, kinds=("minatar",), memory_size=4)
    assert [r.name for r in rows] == [
        "stack bytes / raw bytes of M=4 networks, MinAtar-sized CNN",
        "stack bytes, M=4, MinAtar-sized CNN: float16 / float32",
        "acting forward, batch 1, M=4, MinAtar-sized CNN / bandwidth floor",
        "acting forward, batch 8, M=4, MinAtar-sized CNN / bandwidth floor",
    ]
    assert rows[0].met and rows[1].met and all(r.measured > 0 and r.met in (True, False) for r in rows)
    assert all("vmap of functional_call" in r.detail for r in rows[2:])  # both paths, side by side


def test_interleaved_rounds_run_forward_then_backward_so_a_steady_drift_favours_no_one() -> None:
    """A machine that slows down steadily through the run: each call takes one unit longer than the one before.
    Each round runs a, b, c, then c, b, a: three identical programs get the same time."""
    calls: list[str] = []

    def program(name: str):
        def run() -> float:
            calls.append(name)
            return 1.0 / len(calls)  # seconds per step grow by one unit a call: the rate is 1 / time

        return run

    rates = throughput.interleaved({n: program(n) for n in "abc"}, rounds=2)
    assert calls == list("abccba") * 2
    expected = (2 / 7 + 2 / 19) / 2  # rounds of 1+6, 2+5, 3+4 units, then 7+12, 8+11, 9+10: the median of the two
    assert rates == pytest.approx({"a": expected, "b": expected, "c": expected}, rel=1e-12)
