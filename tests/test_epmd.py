import math

import pytest
import torch as th

from staq_sb3.epmd import (
    apply_to_logits,
    apply_to_weights,
    entropy_weight,
    mirror_descent_coefficients,
    policy_update,
)


def test_coefficients_match_spec():
    alpha, beta = mirror_descent_coefficients(tau=0.5, eta=2.0)
    assert alpha == pytest.approx(1 / 2.5) and beta == pytest.approx(2 / 2.5)
    assert entropy_weight(2.0, 4) == pytest.approx(2.0 / math.log(4))


def test_weight_corrected_full_stack_weights_sum_to_one_over_tau():
    tau, eta, M = 0.3, 5.0, 7
    w = th.zeros(0, dtype=th.float64)
    for _ in range(3 * M):
        w = apply_to_weights(w, policy_update(w, tau=tau, eta=eta, memory_size=M, weight_correction=True))
    assert len(w) == M
    assert float(w.sum()) == pytest.approx(1 / tau, rel=1e-12)
    _, beta = mirror_descent_coefficients(tau, eta)
    ratios = (w[:-1] / w[1:]).numpy()
    assert ratios == pytest.approx([beta] * (M - 1))


def test_vanilla_weights_are_alpha_beta_powers():
    tau, eta, M = 0.3, 5.0, 4
    alpha, beta = mirror_descent_coefficients(tau, eta)
    w = th.zeros(0, dtype=th.float64)
    for _ in range(10):
        w = apply_to_weights(w, policy_update(w, tau=tau, eta=eta, memory_size=M, weight_correction=False))
    assert w.numpy() == pytest.approx([alpha * beta**i for i in reversed(range(M))])


def test_eviction_coefficient_is_scaled_oldest_weight():
    w = th.tensor([0.5, 1.0, 2.0], dtype=th.float64)
    up = policy_update(w, tau=1.0, eta=1.0, memory_size=3)
    assert up.evicts and up.evicted_weight == pytest.approx(0.5 * 0.5)
    up = policy_update(w, tau=1.0, eta=1.0, memory_size=4)
    assert not up.evicts and up.evicted_weight == 0.0


def test_logits_rule_matches_weights_rule():
    th.manual_seed(0)
    qs = [th.randn(5, 3, dtype=th.float64) for _ in range(6)]
    w = th.zeros(0, dtype=th.float64)
    stored: list[th.Tensor] = []
    xi = th.zeros(5, 3, dtype=th.float64)
    for q in qs:
        up = policy_update(w, tau=0.7, eta=3.0, memory_size=3)
        xi = apply_to_logits(xi, up, q, stored[0] if up.evicts else None)
        w = apply_to_weights(w, up)
        stored = [*stored[1:], q] if up.evicts else [*stored, q]
        direct = sum(wj * qj for wj, qj in zip(w, stored))
        assert th.allclose(xi, direct)


def test_evicting_update_requires_evicted_q_values():
    up = policy_update(th.ones(2), tau=1.0, eta=1.0, memory_size=2)
    with pytest.raises(ValueError, match="q_evicted"):
        apply_to_logits(th.zeros(1, 2), up, th.zeros(1, 2), None)


@pytest.mark.parametrize("kwargs", [dict(tau=0.0, eta=1.0), dict(tau=1.0, eta=-1.0)])
def test_bad_coefficients_raise(kwargs):
    with pytest.raises(ValueError):
        mirror_descent_coefficients(**kwargs)
