"""Up-front validation of what StaQ and MDQN are constructed with: every argument, and the action space.

Each constructor argument has a rule (:data:`STAQ_ARGUMENTS`, :data:`MDQN_ARGUMENTS`) and the
constructor is wrapped by :func:`validated`, which checks them all before anything is built and hands
the constructor plain Python values (``np.float32(10)`` becomes ``10.0``, ``np.int64(32)`` becomes
``32``, ``[4, "step"]`` becomes ``(4, "step")``). Booleans are not integers or numbers here, strings
are not numbers, and NaN or inf is refused wherever a finite value is needed. Every message reads
``name=value is invalid: <what is allowed>``.
"""

from __future__ import annotations

import functools
import inspect
import math
import os
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from staq_sb3.buffers import LogitsCache

Rule = Callable[[str, Any], Any]
"""Checks one argument (its name, its value) and returns it as a plain Python value, or raises ``ValueError``."""
F = TypeVar("F", bound=Callable[..., None])

BEHAVIORS = ("epsilon_softmax", "epsilon_greedy")
TARGET_AGGS = ("mean", "min")
TARGET_ESTIMATES = ("sample", "expected")
STACK_DTYPES = ("float32", "float16", "bfloat16")


class UnsupportedSpaceError(AssertionError, ValueError):
    """A space the algorithm cannot learn with. An ``AssertionError``, as SB3 raises for unsupported action
    spaces (so code written for SB3 catches it), and a ``ValueError``, as every other refusal here."""


def invalid(name: str, value: Any, allowed: str) -> ValueError:
    """The project's one error message style: ``name=value is invalid: allowed``."""
    return ValueError(f"{name}={value!r} is invalid: {allowed}")


def _is_integer(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


# -- rules ---------------------------------------------------------------------------------------
def integer(minimum: int, *, or_minus_one: bool = False, optional: bool = False) -> Rule:
    """An integer ``>= minimum`` (numpy integers too, not bools); ``or_minus_one``: also -1; ``optional``: also None."""
    allowed = (
        f"expected an integer >= {minimum}" + (" or -1" if or_minus_one else "") + (" or None" if optional else "")
    )

    def rule(name: str, value: Any) -> Any:
        if value is None and optional:
            return None
        if not _is_integer(value) or not (value >= minimum or (or_minus_one and value == -1)):
            raise invalid(name, value, allowed)
        return int(value)

    return rule


def number(
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    optional: bool = False,
    note: str = "",
) -> Rule:
    """A finite number in ``[low, high]`` (``(low, high]`` if ``low_open``; numpy scalars too, not bools or
    strings); ``optional``: also None. Returns a float."""
    if low is not None and high is not None:
        allowed = f"expected a finite number in {'(' if low_open else '['}{low:g}, {high:g}]"
    elif low is not None:
        allowed = f"expected a finite number {'>' if low_open else '>='} {low:g}"
    elif high is not None:
        allowed = f"expected a finite number <= {high:g}"
    else:
        allowed = "expected a finite number"
    allowed += (" or None" if optional else "") + (f" ({note})" if note else "")

    def rule(name: str, value: Any) -> Any:
        if value is None and optional:
            return None
        if not _is_number(value) or not math.isfinite(value):
            raise invalid(name, value, allowed)
        if low is not None and (value <= low if low_open else value < low):
            raise invalid(name, value, allowed)
        if high is not None and value > high:
            raise invalid(name, value, allowed)
        return float(value)

    return rule


def boolean(*, optional: bool = False, note: str = "") -> Rule:
    """``True`` or ``False`` (``np.bool_`` too); ``optional``: also None."""
    allowed = "expected True, False" + (" or None" if optional else "") + (f" ({note})" if note else "")

    def rule(name: str, value: Any) -> Any:
        if value is None and optional:
            return None
        if not isinstance(value, (bool, np.bool_)):
            raise invalid(name, value, allowed)
        return bool(value)

    return rule


def one_of(*options: str) -> Rule:
    """One of the strings ``options`` (a builtin that the RL-Zoo made of an unquoted value gets the quoting to use)."""

    def rule(name: str, value: Any) -> Any:
        if not isinstance(value, str) or value not in options:
            allowed = f"expected one of {options}"
            if getattr(value, "__name__", None) in options:
                # The RL-Zoo's --hyperparams eval()s each value: an unquoted `min` is the builtin.
                allowed += f" (on the RL-Zoo command line, quote the string: {name}:\"'{value.__name__}'\")"
            raise invalid(name, value, allowed)
        return value

    return rule


def learning_rate(name: str, value: Any) -> Any:
    """A finite number > 0, or a schedule: a callable of the progress remaining (SB3's ``Schedule``)."""
    if callable(value):
        return value
    return number(0.0, low_open=True, note="or a callable schedule of the progress remaining")(name, value)


def train_freq(name: str, value: Any) -> Any:
    """An integer >= 1 (steps), or ``(n, "step")`` / ``(n, "episode")`` (a list of two is made a tuple)."""
    allowed = 'expected an integer >= 1, or a pair (integer >= 1, "step" or "episode")'
    if _is_integer(value) and value >= 1:
        return int(value)
    if isinstance(value, (tuple, list)) and len(value) == 2:
        frequency, unit = value
        if _is_integer(frequency) and frequency >= 1 and unit in ("step", "episode"):
            return (int(frequency), unit)
    raise invalid(name, value, allowed)


def instance_of(types: type | tuple[type, ...], description: str, *, optional: bool = True) -> Rule:
    """An instance of ``types``, named ``description`` in the message; ``optional``: also None."""

    def rule(name: str, value: Any) -> Any:
        if (value is None and optional) or (value is not None and isinstance(value, types)):
            return value
        raise invalid(name, value, f"expected {description}" + (" or None" if optional else ""))

    return rule


def subclass_of(base: type) -> Rule:
    """None or a subclass of ``base``."""

    def rule(name: str, value: Any) -> Any:
        if value is None or (isinstance(value, type) and issubclass(value, base)):
            return value
        raise invalid(name, value, f"expected None or a subclass of {base.__module__}.{base.__qualname__}")

    return rule


def policy(name: str, value: Any) -> Any:
    """A registered alias (``"MlpPolicy"``, ...) or a policy class; which ones is SB3's check."""
    if isinstance(value, str) or isinstance(value, type):
        return value
    raise invalid(name, value, 'expected a policy name (e.g. "MlpPolicy") or a policy class')


def passed_to_sb3(name: str, value: Any) -> Any:
    """Checked by SB3 itself, at the same point (the environment: an id, a gymnasium env or a VecEnv)."""
    return value


# -- the argument tables ---------------------------------------------------------------------------
OFF_POLICY_ARGUMENTS: dict[str, Rule] = {
    "policy": policy,
    "env": passed_to_sb3,
    "learning_rate": learning_rate,
    "buffer_size": integer(1),
    "learning_starts": integer(0),
    "batch_size": integer(1),
    "gamma": number(0.0, 1.0),
    "train_freq": train_freq,
    "gradient_steps": integer(0, or_minus_one=True),
    "replay_buffer_class": subclass_of(ReplayBuffer),
    "replay_buffer_kwargs": instance_of(dict, "a dict of keyword arguments"),
    "optimize_memory_usage": boolean(),
    "stats_window_size": integer(1),
    "tensorboard_log": instance_of((str, os.PathLike), "a folder path"),
    "policy_kwargs": instance_of(dict, "a dict of keyword arguments"),
    "verbose": integer(0),
    "seed": integer(0, optional=True),
    "device": instance_of((str, th.device), 'a torch.device or its name ("auto", "cpu", "cuda", ...)', optional=False),
    "_init_setup_model": boolean(),
}
"""Arguments that StaQ and MDQN share (SB3's ``OffPolicyAlgorithm``), with SB3's meaning."""

STAQ_ARGUMENTS: dict[str, Rule] = {
    **OFF_POLICY_ARGUMENTS,
    "replay_buffer_class": subclass_of(LogitsCache),  # it stores the next states' logits
    "memory_size": integer(1),
    "policy_update_interval": integer(1),
    "kl_weight": number(0.0),
    "ent_weight_initial": number(0.0, low_open=True, note="tau = 0 makes the policy's logits infinite"),
    "ent_weight_final": number(0.0, low_open=True, note="tau = 0 makes the policy's logits infinite"),
    "ent_decay_steps": integer(0),
    "reward_scale": number(0.0, low_open=True),
    "epsilon": number(0.0, 1.0, note="a probability"),
    "behavior": one_of(*BEHAVIORS),
    "target_agg": one_of(*TARGET_AGGS),
    "target_update_interval": integer(1),
    "weight_correction": boolean(),
    "target_estimate": one_of(*TARGET_ESTIMATES),
    "stack_dtype": one_of(*STACK_DTYPES),
    "max_grad_norm": number(0.0, low_open=True, optional=True, note="None: no clipping"),
    "overlap_acting": boolean(optional=True, note="None: on for the CPU with >= 2 cores"),
    "overlap_targets": boolean(optional=True, note="None: on for the CPU with >= 2 cores"),
}
"""The rule of every argument of :class:`~staq_sb3.staq.StaQ`."""

MDQN_ARGUMENTS: dict[str, Rule] = {
    **OFF_POLICY_ARGUMENTS,
    "tau": number(0.0, 1.0, note="the Polyak coefficient of the target update; 1: a hard copy"),
    "n_steps": integer(1),
    "target_update_interval": integer(1),
    "exploration_fraction": number(0.0, 1.0),
    "exploration_initial_eps": number(0.0, 1.0),
    "exploration_final_eps": number(0.0, 1.0),
    "max_grad_norm": number(0.0, low_open=True),
    "temperature": number(0.0, low_open=True),
    "alpha": number(0.0),
    "l0": number(high=0.0),
}
"""The rule of every argument of :class:`~staq_sb3.mdqn.MDQN`."""


def staq_relations(arguments: dict[str, Any]) -> None:
    """What StaQ's arguments must satisfy together."""
    policy_kwargs = arguments["policy_kwargs"] or {}
    for own in ("memory_size", "stack_dtype"):
        if policy_kwargs.get(own, arguments[own]) != arguments[own]:
            raise invalid("policy_kwargs", policy_kwargs, f"{own} is StaQ's own argument, not a policy keyword")


def check_arguments(
    rules: dict[str, Rule], arguments: dict[str, Any], relations: Callable[[dict[str, Any]], None] | None = None
) -> dict[str, Any]:
    """Every argument through its rule (in ``rules``' order), then ``relations``; returns the checked values."""
    unknown = set(arguments) - set(rules)
    if unknown:
        raise TypeError(f"no validation rule for {sorted(unknown)}")
    checked = {name: rule(name, arguments[name]) for name, rule in rules.items() if name in arguments}
    if relations is not None:
        relations(checked)
    return checked


def validated(rules: dict[str, Rule], relations: Callable[[dict[str, Any]], None] | None = None) -> Callable[[F], F]:
    """Decorate a constructor: every argument (defaults included) is checked by its rule before the body runs,
    which then receives the checked values. At decoration, every parameter must have a rule and every rule a
    parameter (so that an argument added later cannot go unchecked)."""

    def decorate(init: F) -> F:
        signature = inspect.signature(init)
        names = set(signature.parameters) - {"self"}
        if names != set(rules):
            raise TypeError(
                f"{init.__qualname__}: parameters without a rule {sorted(names - set(rules))}, "
                f"rules without a parameter {sorted(set(rules) - names)}"
            )

        @functools.wraps(init)
        def wrapper(self: Any, *args: Any, **kwargs: Any) -> None:
            bound = signature.bind(self, *args, **kwargs)
            bound.apply_defaults()
            arguments = {name: value for name, value in bound.arguments.items() if name != "self"}
            init(self, **check_arguments(rules, arguments, relations))

        return wrapper  # type: ignore[return-value]

    return decorate


def check_discrete_action_space(algorithm: str, action_space: spaces.Space, min_actions: int = 1) -> None:
    """Refuse anything but a ``Discrete`` space of at least ``min_actions`` actions starting at 0
    (:class:`UnsupportedSpaceError`)."""
    if not isinstance(action_space, spaces.Discrete) or action_space.n < min_actions:
        raise UnsupportedSpaceError(
            f"action_space={action_space} is invalid: {algorithm} needs a Discrete action space of >= {min_actions} "
            "actions; for a continuous control task, discretise it (e.g. staq_sb3.envs.DiscretizedActionWrapper)"
        )
    if int(action_space.start) != 0:
        raise UnsupportedSpaceError(
            f"action_space={action_space} is invalid: {algorithm} indexes actions from 0, this space starts at "
            f"{int(action_space.start)}; shift it with a gymnasium ActionWrapper (action + {int(action_space.start)})"
        )


def check_mirror_descent_weights(
    eta: float,
    tau_bar: float,
    n_actions: int,
    memory_size: int,
    corrected: bool,
    tau_bar_name: str = "ent_weight_final",
) -> None:
    """Refuse (``ValueError``) a KL weight and an entropy weight whose mirror-descent step cannot be computed: the
    pushed network's weight ``alpha / (1 - beta^M)`` (or ``alpha``) must be a finite float32 number, with
    ``alpha = 1 / (eta + tau)``, ``beta = eta / (eta + tau)``, ``tau = tau_bar / log(n_actions)`` at its smallest.
    ``eta`` far above ``tau`` rounds ``beta`` to 1 (``1 - beta^M = 0``); a tiny ``eta + tau`` overflows ``alpha``."""
    tau = tau_bar / math.log(n_actions)
    alpha = 1.0 / (eta + tau) if eta + tau > 0 else math.inf
    beta = eta / (eta + tau) if eta + tau > 0 else 0.0
    weight = alpha
    if corrected:
        gap = 1.0 - beta**memory_size
        weight = alpha / gap if gap > 0 else math.inf
    if math.isfinite(weight) and weight < float(np.finfo(np.float32).max):
        return
    if corrected and beta == 1.0:
        raise invalid(
            "kl_weight",
            eta,
            f"beta = eta / (eta + tau) rounds to 1 with the smallest entropy weight tau = {tau:.3g} "
            f"(min(ent_weight_initial, ent_weight_final) / log({n_actions})), and the weight-corrected update divides "
            f"by 1 - beta^M = 0: expected kl_weight <= {1e12 * tau:.3g} (1e12 tau)",
        )
    raise invalid(
        tau_bar_name if eta == 0 else "kl_weight",
        tau_bar if eta == 0 else eta,
        f"the pushed network's weight 1 / ((eta + tau) (1 - beta^M)) = {weight:.3g} is beyond float32 (eta = {eta:g}, "
        f"tau = {tau:.3g}): expected kl_weight + tau >= {10 / float(np.finfo(np.float32).max):.3g}, e.g. "
        "ent_weight_initial and ent_weight_final >= 1e-6",
    )
