"""benchmark/half.py: the policy error of half-precision stacks, on a tiny model."""

import pytest

from benchmark import half


@pytest.fixture(scope="module")
def model():
    return half.train("CartPole-v1", memory_size=4, interval=30, seed=0)


def test_a_float32_copy_has_no_policy_error_and_half_copies_a_small_one(model):
    exact = half.compare(model, "CartPole-v1", "float32", max_states=500, chunk=128)
    assert exact.kl_max == 0.0 and exact.greedy_agreement == 1.0 and exact.logit_error_max == 0.0
    for dtype in ("float16", "bfloat16"):
        row = half.compare(model, "CartPole-v1", dtype, max_states=500, chunk=128)
        assert row.states == 500 and 0.0 < row.logit_error_max < 1.0
        assert 0.0 <= row.kl_mean <= row.kl_p99 <= row.kl_max < 1e-3
        assert row.stack_mb < exact.stack_mb * 0.51


def test_the_command_writes_its_table(tmp_path):
    half.main(["--envs", "CartPole-v1", "--memory-size", "3", "--interval", "20", "--out", str(tmp_path)])
    text = (tmp_path / "half.md").read_text()
    assert "| CartPole-v1 | float16 |" in text and "| CartPole-v1 | bfloat16 |" in text
