import math

import numpy as np
import pytest

from staq_sb3.theory import TabularMDP, memory_bound, minimum_memory_size, tabular_epmd

TAU, ETA, GAMMA = 0.2, 1.0, 0.9


@pytest.fixture(scope="module")
def mdp() -> TabularMDP:
    return TabularMDP.random(n_states=6, n_actions=3, gamma=GAMMA, seed=0)


def test_minimum_memory_size_matches_paper():
    assert minimum_memory_size(0.95, 0.99) == 265
    assert memory_bound(0.95, 0.99) == pytest.approx(264.6, abs=0.1)


def test_exact_policy_evaluation_is_a_fixed_point(mdp):
    rng = np.random.default_rng(1)
    pi = rng.dirichlet(np.ones(3), size=6)
    q = mdp.soft_q(pi, TAU)
    v = (pi * (q - TAU * np.log(pi))).sum(axis=1)
    np.testing.assert_allclose(q, mdp.R + GAMMA * mdp.P @ v, atol=1e-12)


def test_exact_epmd_converges(mdp):
    result = tabular_epmd(mdp, tau=TAU, eta=ETA, memory_size=math.inf, n_iterations=300)
    assert result.final_error < 1e-9


def test_weight_corrected_converges_above_the_bound(mdp):
    M = minimum_memory_size(ETA / (ETA + TAU), GAMMA)
    assert M == 42
    result = tabular_epmd(mdp, tau=TAU, eta=ETA, memory_size=M, weight_correction=True, n_iterations=300)
    assert result.final_error < 1e-9


def test_vanilla_keeps_a_residual_error_that_shrinks_with_memory(mdp):
    errors = {
        M: tabular_epmd(mdp, tau=TAU, eta=ETA, memory_size=M, weight_correction=False, n_iterations=300).final_error
        for M in (3, 5, 10, 20)
    }
    assert 0.2 < errors[3] < 0.6  # about 0.34 on this MDP
    assert 1e-4 < errors[20] < 1e-3  # about 3.5e-4
    assert errors[3] > errors[5] > errors[10] > errors[20]
    # weight correction removes the residual at the same small memory
    corrected = tabular_epmd(mdp, tau=TAU, eta=ETA, memory_size=3, weight_correction=True, n_iterations=300)
    assert corrected.final_error < 1e-9


def test_exact_evaluation_handles_deterministic_policies(mdp):
    pi = np.zeros((6, 3))
    pi[:, 0] = 1.0  # 0 log 0 = 0: no NaN
    q = mdp.soft_q(pi, TAU)
    assert np.isfinite(q).all()
