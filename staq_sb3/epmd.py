"""The finite-memory EPMD policy update (SPEC Sec. 2 and 7), written once.

Everything that changes the policy goes through :func:`policy_update`: the stacked actor
(:class:`staq_sb3.stacked.QStack`), the replay buffer's cache of next-state logits
(:class:`staq_sb3.buffers.LogitsReplayBuffer`) and the tabular EPMD of :mod:`staq_sb3.theory`.

The policy is ``pi(a|s) = softmax(xi(s))_a`` with logits ``xi(s) = sum_j w_j Q_j(s)``.
At the end of iteration ``k`` (entropy weight ``tau_k``, KL weight ``eta``)::

    alpha_k = 1 / (eta + tau_k),   beta_k = eta / (eta + tau_k)
    every stored weight:  w_j <- beta_k * w_j
    push Q^k with weight  alpha_k / (1 - beta_k**M)      (weight-corrected, paper Eq. 13-14)
                     or   alpha_k                        (vanilla, paper Eq. 9)
    if more than M networks are stored, the oldest is dropped (its term leaves xi)

so the logits of any state move as (SPEC Sec. 7)::

    xi_new = beta_k * xi_old + w_new * Q^k - (beta_k * w_oldest) * Q_oldest
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch as th


def entropy_weight(tau_bar: float, n_actions: int) -> float:
    """Unscaled entropy weight ``tau = tau_bar / log(n)`` (SPEC Sec. 1), so the bonus is at most ``tau_bar``."""
    if n_actions < 2:
        raise ValueError(f"n_actions must be >= 2 for an entropy-regularised policy, got {n_actions}")
    return tau_bar / math.log(n_actions)


def mirror_descent_coefficients(tau: float, eta: float) -> tuple[float, float]:
    """Return ``(alpha, beta) = (1 / (eta + tau), eta / (eta + tau))`` (SPEC Sec. 1)."""
    if tau <= 0.0:
        raise ValueError(f"the entropy weight tau must be > 0, got {tau}")
    if eta < 0.0:
        raise ValueError(f"the KL weight eta must be >= 0, got {eta}")
    return 1.0 / (eta + tau), eta / (eta + tau)


@dataclass(frozen=True)
class PolicyUpdate:
    """One finite-memory EPMD step, as numbers to apply to weights or to logits.

    :param scale: ``beta_k``: every stored weight (and every cached logit) is multiplied by it.
    :param new_weight: weight of the pushed network ``Q^k``.
    :param evicts: whether the oldest network leaves the stack.
    :param evicted_weight: the evicted network's weight *after* scaling (``beta_k * w_oldest``),
        i.e. the coefficient of ``Q_oldest`` to subtract from scaled logits; 0 when nothing is evicted.
    :param alpha: ``alpha_k`` (for logging).
    :param tau: ``tau_k`` (for logging).
    """

    scale: float
    new_weight: float
    evicts: bool
    evicted_weight: float
    alpha: float
    tau: float


def policy_update(
    weights: th.Tensor,
    *,
    tau: float,
    eta: float,
    memory_size: float,
    weight_correction: bool = True,
) -> PolicyUpdate:
    """Compute the EPMD step for a stack whose current weights are ``weights`` (oldest first).

    :param weights: current slot weights, shape ``(len,)``, ordered oldest to newest.
    :param tau: unscaled entropy weight ``tau_k`` (> 0).
    :param eta: KL weight (>= 0).
    :param memory_size: ``M``, the number of networks kept (``math.inf``: exact EPMD).
    :param weight_correction: True for paper Eq. 13-14, False for vanilla Eq. 9.
    """
    if not memory_size >= 1:
        raise ValueError(f"memory_size must be >= 1, got {memory_size}")
    alpha, beta = mirror_descent_coefficients(tau, eta)
    # Eq. 14: the weights of a full stack sum to 1/tau when the newest gets alpha / (1 - beta^M)
    new_weight = alpha / (1.0 - beta**memory_size) if weight_correction else alpha
    evicts = len(weights) >= memory_size
    evicted_weight = beta * float(weights[0]) if evicts else 0.0
    return PolicyUpdate(beta, new_weight, evicts, evicted_weight, alpha, tau)


def apply_to_weights(weights: th.Tensor, update: PolicyUpdate) -> th.Tensor:
    """Weights after ``update`` (oldest first, length ``min(len + 1, M)``): the reference form of the step."""
    kept = weights[1:] if update.evicts else weights
    return th.cat([update.scale * kept, kept.new_tensor([update.new_weight])])


def apply_to_logits(xi: th.Tensor, update: PolicyUpdate, q_new: th.Tensor, q_evicted: th.Tensor | None) -> th.Tensor:
    """Logits after ``update``: ``beta * xi + w_new * Q_new - (beta * w_oldest) * Q_oldest`` (SPEC Sec. 7).

    :param xi: logits before the update, ``(..., n_actions)``.
    :param q_new: Q-values of the pushed network on the same states, same shape.
    :param q_evicted: Q-values of the evicted network (required when ``update.evicts``).
    """
    out = update.scale * xi + update.new_weight * q_new
    if update.evicts:
        if q_evicted is None:
            raise ValueError("this update evicts a network: pass its Q-values as q_evicted")
        out = out - update.evicted_weight * q_evicted
    return out
