"""Model files saved by earlier code load and act as they did (tests/data, made by make_saved_models.py at
commit cfe1b96: stack layouts 2, MLP stacks, and 3, whole networks, both converted to today's on load)."""

from pathlib import Path

import numpy as np
import pytest
import torch as th
from rounding import assert_within, stack_reference
from templates import TinyEnv

from staq_sb3 import StaQ, kernels
from staq_sb3.policies import PreprocessedQNet

DATA = Path(__file__).parent / "data"
MODELS = ["mlp", "mlp_leaky", "dict_vector", "minatar", "batchnorm"]
SAVED_WITH = "AVX2"
"""The native kernel that computed the saved logits (make_saved_models.py ran on an AVX2 CPU)."""


@pytest.mark.parametrize("name", MODELS)
def test_a_model_saved_by_the_old_layouts_loads_and_acts_as_it_did(name):
    model = StaQ.load(DATA / f"{name}-cfe1b96.zip")
    saved = th.load(DATA / f"{name}-cfe1b96.pt", weights_only=True)
    assert model._n_policy_updates == saved["n_policy_updates"] == 4 and model.actor.full
    with th.no_grad():
        logits = model.policy.logits(saved["obs"])
    x = model.policy.preprocess(saved["obs"])
    _, xi_ref, _, xi_bound = stack_reference(model.actor, PreprocessedQNet(model.q_net), x)
    assert_within(logits, xi_ref, xi_bound, "today's")  # both equal the stored networks' to float32 rounding
    assert_within(saved["logits"], xi_ref, xi_bound, "the old code's")
    kernel = kernels.load()
    if name in ("mlp", "mlp_leaky", "dict_vector") and kernel is not None and kernel.isa == SAVED_WITH:
        assert model.actor.evaluator_name == "mlp"
        assert th.equal(logits, saved["logits"])  # the MLP path: the same kernel on the same weights, bit for bit
    # and it goes on learning, saving in today's layout
    model.set_env(TinyEnv(model.observation_space))
    model.learn(30, reset_num_timesteps=False)
    assert int(model.actor.layout_version) == 4 and int(model.policy.state_dict()["actor.layout_version"]) == 4
    assert "twin_targets.count" in model.policy.state_dict()


def test_an_old_file_is_a_current_model_after_a_save(tmp_path):
    model = StaQ.load(DATA / "mlp-cfe1b96.zip")
    model.save(tmp_path / "again")
    again = StaQ.load(tmp_path / "again")
    obs = np.random.default_rng(0).uniform(-1, 1, (6, 5)).astype(np.float32)
    np.testing.assert_array_equal(again.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
