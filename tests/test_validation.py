"""Constructor arguments of StaQ and MDQN are checked up front, in one style (staq_sb3/validation.py)."""

import inspect
import math
import re

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.buffers import ReplayBuffer

from staq_sb3 import StaQ
from staq_sb3.mdqn import MDQN
from staq_sb3.validation import MDQN_ARGUMENTS, STAQ_ARGUMENTS, UnsupportedSpaceError, integer, validated

NAN, INF = float("nan"), float("inf")

# (argument, bad value) refused by both algorithms
COMMON_BAD = [
    ("learning_rate", "1e-4"),
    ("learning_rate", NAN),
    ("learning_rate", 0.0),
    ("learning_rate", True),
    ("buffer_size", 0),
    ("buffer_size", 1000.0),
    ("learning_starts", -1),
    ("batch_size", "32"),
    ("batch_size", 2.5),
    ("batch_size", True),
    ("gamma", "0.99"),
    ("gamma", 1.5),
    ("gamma", NAN),
    ("train_freq", 0),
    ("train_freq", "1"),
    ("train_freq", (1, "epoch")),
    ("train_freq", (True, "step")),
    ("gradient_steps", -2),
    ("gradient_steps", 1.0),
    ("optimize_memory_usage", 1),
    ("stats_window_size", 0),
    ("tensorboard_log", 3),
    ("policy_kwargs", [("net_arch", [8])]),
    ("replay_buffer_kwargs", "x"),
    ("verbose", True),
    ("seed", -1),
    ("seed", 1.5),
    ("device", 0),
    ("policy", None),
]
STAQ_BAD = [
    ("memory_size", 0),
    ("memory_size", True),
    ("memory_size", 2.5),
    ("policy_update_interval", True),
    ("policy_update_interval", 0),
    ("kl_weight", "20"),
    ("kl_weight", -1.0),
    ("kl_weight", INF),
    ("ent_weight_initial", 0.0),
    ("ent_weight_final", NAN),
    ("ent_decay_steps", -1),
    ("ent_decay_steps", 1e5),
    ("reward_scale", NAN),
    ("reward_scale", "10"),
    ("reward_scale", 0.0),
    ("epsilon", 1.5),
    ("epsilon", NAN),
    ("behavior", "boltzmann"),
    ("behavior", 1),
    ("target_agg", "max"),
    ("target_update_interval", 0),
    ("weight_correction", 1),
    ("target_estimate", "mc"),
    ("stack_dtype", "float64"),
    ("stack_dtype", "half"),
    ("max_grad_norm", "x"),
    ("max_grad_norm", 0.0),
    ("max_grad_norm", INF),
    ("overlap_acting", "yes"),
    ("overlap_targets", 1),
    ("replay_buffer_class", ReplayBuffer),  # stores no logits
    ("replay_buffer_class", "LogitsReplayBuffer"),
]
MDQN_BAD = [
    ("tau", 1.5),
    ("tau", "1"),
    ("n_steps", 0),
    ("target_update_interval", 0),
    ("exploration_fraction", 2.0),
    ("exploration_initial_eps", -0.1),
    ("exploration_final_eps", NAN),
    ("max_grad_norm", None),  # DQN always clips
    ("max_grad_norm", -1.0),
    ("temperature", 0.0),
    ("temperature", True),
    ("temperature", "0.03"),
    ("temperature", NAN),
    ("alpha", -0.5),
    ("alpha", INF),
    ("l0", 0.5),
    ("replay_buffer_class", dict),
]
CASES = [(StaQ, name, value) for name, value in COMMON_BAD + STAQ_BAD]
CASES += [(MDQN, name, value) for name, value in COMMON_BAD + MDQN_BAD]


@pytest.mark.parametrize(("algo", "name", "value"), CASES, ids=lambda v: getattr(v, "__name__", repr(v)))
def test_bad_argument_raises_value_error_naming_argument_value_and_range(algo, name, value):
    with pytest.raises(ValueError, match=rf"^{re.escape(f'{name}={value!r} is invalid: expected ')}\w") as error:
        algo(**{"policy": "MlpPolicy", "env": "CartPole-v1", name: value})
    assert not isinstance(error.value, UnsupportedSpaceError)


def test_an_unquoted_zoo_string_that_eval_made_a_builtin_is_refused_with_the_quoting_to_use():
    # `--hyperparams target_agg:min` reaches StaQ as the builtin `min` (the zoo eval()s each value).
    with pytest.raises(ValueError, match=re.escape("quote the string: target_agg:\"'min'\"")):
        StaQ("MlpPolicy", "CartPole-v1", target_agg=min)


def test_numpy_scalars_are_accepted_as_plain_python_values():
    model = StaQ(
        "MlpPolicy",
        "CartPole-v1",
        kl_weight=np.float32(10),
        batch_size=np.int64(32),
        gamma=np.float64(0.9),
        memory_size=np.int32(3),
        reward_scale=np.float32(2.5),
        weight_correction=np.bool_(False),
        train_freq=[np.int64(2), "step"],  # a list, as from a yml file
        max_grad_norm=np.float32(1),
        _init_setup_model=False,
    )
    assert (model.kl_weight, model.batch_size, model.gamma, model.memory_size) == (10.0, 32, 0.9, 3)
    assert type(model.kl_weight) is float and type(model.batch_size) is int and type(model.memory_size) is int
    assert model.weight_correction is False and type(model.reward_scale) is float
    assert model.train_freq == (2, "step") and type(model.max_grad_norm) is float
    mdqn = MDQN("MlpPolicy", "CartPole-v1", temperature=np.float32(0.05), alpha=np.float64(0.5), batch_size=np.int64(8))
    assert type(mdqn.temperature) is float and mdqn.batch_size == 8 and type(mdqn.batch_size) is int
    assert math.isclose(mdqn.temperature, 0.05, rel_tol=1e-6)


def test_schedules_and_optional_values_are_accepted():
    model = StaQ("MlpPolicy", "CartPole-v1", learning_rate=lambda progress: 1e-3 * progress, seed=0, max_grad_norm=None)
    assert model.lr_schedule(1.0) == pytest.approx(1e-3)
    MDQN("MlpPolicy", "CartPole-v1", learning_rate=lambda progress: 1e-3, gradient_steps=-1, train_freq=(1, "episode"))


@pytest.mark.parametrize("algo", [StaQ, MDQN])
def test_gradient_steps_zero_collects_without_training_as_in_sb3(algo):
    """SB3's meaning (its own tests use it): collect, take no gradient step."""
    kwargs = {"learning_starts": 10, "buffer_size": 100, "policy_update_interval": 20} if algo is StaQ else {}
    model = algo("MlpPolicy", "CartPole-v1", gradient_steps=0, seed=0, **kwargs).learn(60)
    assert model._n_updates == 0 and model.replay_buffer.size() == 60


@pytest.mark.parametrize(("algo", "rules"), [(StaQ, STAQ_ARGUMENTS), (MDQN, MDQN_ARGUMENTS)])
def test_every_constructor_argument_has_a_rule(algo, rules):
    assert set(inspect.signature(algo.__init__).parameters) - {"self"} == set(rules)


def test_a_constructor_argument_without_a_rule_is_refused_at_definition():
    with pytest.raises(TypeError, match=r"without a rule \['unchecked'\]"):

        class Model:
            @validated({"checked": integer(0)})
            def __init__(self, checked: int = 0, unchecked: int = 0) -> None:
                pass


class MultiDiscreteEnv(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, (2,))
    action_space = gym.spaces.MultiDiscrete([2, 3])


@pytest.mark.parametrize("algo", [StaQ, MDQN])
@pytest.mark.parametrize("env", ["Pendulum-v1", MultiDiscreteEnv], ids=["Box", "MultiDiscrete"])
def test_unsupported_action_space_is_an_assertion_error_as_in_sb3_and_a_value_error(algo, env):
    env = env() if isinstance(env, type) else env
    for expected in (AssertionError, ValueError):  # SB3's users catch AssertionError
        with pytest.raises(expected, match=r"action_space=.* is invalid: .*needs a Discrete action space"):
            algo("MlpPolicy", env)
