"""Theory helpers: the memory bound of paper Thm. C.3 and a tabular EPMD that checks the maths.

The tabular EPMD runs the package's own policy-update code (:func:`staq_sb3.epmd.policy_update`,
:func:`staq_sb3.epmd.apply_to_weights`) on a small random MDP with exact policy evaluation, so the
claims of the paper can be checked in a test: weight-corrected finite-memory EPMD converges to the
optimal soft Q-function ``Q*`` when ``M`` is above the bound, vanilla finite-memory EPMD keeps a
residual error that shrinks as ``M`` grows, and exact EPMD (``M = inf``) converges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch as th

from staq_sb3.epmd import apply_to_weights, mirror_descent_coefficients, policy_update


def memory_bound(beta: float, gamma: float) -> float:
    """Right-hand side of paper Thm. C.3: weight-corrected EPMD has no residual error when ``M`` exceeds it.

    ``log((1-gamma)^2 (1-beta) / (gamma^2 (3+beta) + 1 - beta)) / log(beta)``
    """
    if not 0.0 < beta < 1.0:
        raise ValueError(f"beta must be in (0, 1), got {beta}")
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"gamma must be in (0, 1), got {gamma}")
    ratio = (1 - gamma) ** 2 * (1 - beta) / (gamma**2 * (3 + beta) + 1 - beta)
    return math.log(ratio) / math.log(beta)


def minimum_memory_size(beta: float, gamma: float) -> int:
    """Smallest integer ``M`` strictly above :func:`memory_bound` (265 for ``beta=0.95, gamma=0.99``)."""
    return math.floor(memory_bound(beta, gamma)) + 1


@dataclass
class TabularMDP:
    """A finite MDP: ``P`` ``(S, A, S)`` transition probabilities, ``R`` ``(S, A)`` rewards, discount ``gamma``."""

    P: np.ndarray
    R: np.ndarray
    gamma: float

    @classmethod
    def random(cls, n_states: int = 6, n_actions: int = 3, gamma: float = 0.9, seed: int = 0) -> TabularMDP:
        """Dense random transitions (Dirichlet(1) rows) and uniform [0, 1) rewards."""
        rng = np.random.default_rng(seed)
        P = rng.dirichlet(np.ones(n_states), size=(n_states, n_actions))
        R = rng.random((n_states, n_actions))
        return cls(P=P, R=R, gamma=gamma)

    @property
    def n_states(self) -> int:
        return self.R.shape[0]

    @property
    def n_actions(self) -> int:
        return self.R.shape[1]

    def soft_q(self, pi: np.ndarray, tau: float) -> np.ndarray:
        """Exact entropy-regularised ``Q^pi`` ``(S, A)`` (SPEC Sec. 1) by solving the Bellman linear system."""
        S, A = self.R.shape
        entropy_bonus = -tau * (pi * np.log(np.maximum(pi, 1e-300))).sum(axis=1)  # (S,); 0 log 0 = 0
        # Q = R + gamma P (pi Q + bonus): (I - gamma P Pi) Q = R + gamma P bonus, with Pi[s', (s',a')] = pi(a'|s')
        P_flat = self.P.reshape(S * A, S)
        Pi = np.zeros((S, S * A))
        for s in range(S):
            Pi[s, s * A : (s + 1) * A] = pi[s]
        lhs = np.eye(S * A) - self.gamma * P_flat @ Pi
        rhs = self.R.reshape(-1) + self.gamma * P_flat @ entropy_bonus
        return np.linalg.solve(lhs, rhs).reshape(S, A)

    def optimal_soft_q(self, tau: float, tol: float = 1e-13, max_iter: int = 100_000) -> np.ndarray:
        """``Q*`` of the entropy-regularised MDP by soft value iteration."""
        q = np.zeros_like(self.R)
        for _ in range(max_iter):
            m = q.max(axis=1, keepdims=True)
            v = (m + tau * np.log(np.exp((q - m) / tau).sum(axis=1, keepdims=True)))[:, 0]
            q_new = self.R + self.gamma * self.P @ v
            if np.abs(q_new - q).max() < tol:
                return q_new
            q = q_new
        return q


@dataclass
class EPMDResult:
    """Errors ``max |Q^{pi_k} - Q*|`` per iteration (``errors[k]``) and the final policy."""

    errors: np.ndarray
    policy: np.ndarray

    @property
    def final_error(self) -> float:
        return float(self.errors[-1])


def softmax(xi: np.ndarray) -> np.ndarray:
    """Row-wise softmax of tabular logits ``xi`` ``(S, A)``: the policy ``pi = softmax(xi)``."""
    z = np.exp(xi - xi.max(axis=1, keepdims=True))
    return z / z.sum(axis=1, keepdims=True)


def tabular_epmd(
    mdp: TabularMDP,
    *,
    tau: float,
    eta: float,
    memory_size: float,
    weight_correction: bool = True,
    n_iterations: int = 300,
) -> EPMDResult:
    """Finite-memory EPMD with exact policy evaluation, through the package's update code.

    Iteration k: evaluate ``Q^k = Q^{pi_k}`` exactly, then apply :func:`staq_sb3.epmd.policy_update`
    to the stack of tables, ``pi_{k+1} = softmax(sum_j w_j Q_j)``. ``memory_size=math.inf`` is exact EPMD.
    """
    mirror_descent_coefficients(tau, eta)  # validates tau, eta
    q_star = mdp.optimal_soft_q(tau)
    pi = np.full((mdp.n_states, mdp.n_actions), 1.0 / mdp.n_actions)
    weights = th.zeros(0, dtype=th.float64)
    tables: list[np.ndarray] = []
    errors = []
    for _ in range(n_iterations):
        q = mdp.soft_q(pi, tau)
        errors.append(np.abs(q - q_star).max())
        update = policy_update(weights, tau=tau, eta=eta, memory_size=memory_size, weight_correction=weight_correction)
        weights = apply_to_weights(weights, update)
        tables = [*tables[1:], q] if update.evicts else [*tables, q]
        xi = sum(float(w) * table for w, table in zip(weights, tables))
        pi = softmax(np.asarray(xi))
    return EPMDResult(errors=np.asarray(errors), policy=pi)
