"""StaQ's policies (MlpPolicy, CnnPolicy, MultiInputPolicy, custom extractors): the contract of issue 11.

Every test runs over the ``template`` fixture (mlp / cnn / dict / batchnorm, see ``tests/templates.py``)
unless it is about one network.
"""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor, NatureCNN
from stable_baselines3.common.vec_env import DummyVecEnv
from templates import GRID, TEMPLATES, VECTOR, BatchNormExtractor, TinyEnv, randomize
from torch import nn

from staq_sb3 import MinAtarCNN, StaQ
from staq_sb3.buffers import DictLogitsReplayBuffer, LogitsReplayBuffer
from staq_sb3.policies import CnnPolicy, MlpPolicy, MultiInputPolicy
from staq_sb3.stacked import StackedModule, StackedQNet

FAST = dict(
    learning_starts=20,
    batch_size=8,
    buffer_size=200,
    policy_update_interval=20,
    target_update_interval=5,
    memory_size=2,
    ent_decay_steps=1000,
)


def make_model(template, seed: int = 0, env=None, **kwargs) -> StaQ:
    policy_kwargs = {"net_arch": [16], **template.policy_kwargs}
    return StaQ(template.policy, env or template.env(), seed=seed, policy_kwargs=policy_kwargs, **{**FAST, **kwargs})


def close(a: th.Tensor, b: th.Tensor) -> bool:
    return th.allclose(a, b, rtol=1e-5, atol=1e-5 * max(1.0, float(b.abs().max())))


def stored_next_observations(model: StaQ, env_index: int = 0):
    """The replay buffer's next observations of env ``env_index``, as a torch batch."""
    buffer = model.replay_buffer
    obs = buffer.stored_next_observations()
    obs = {k: v[:, env_index] for k, v in obs.items()} if isinstance(obs, dict) else obs[:, env_index]
    return model.policy.obs_to_tensor(obs)[0]


class CheckedStaQ(StaQ):
    """StaQ that checks, right after each push, that the newest slot's Q-values are the critic's."""

    def _policy_update(self) -> None:
        super()._policy_update()
        obs = stored_next_observations(self)
        with th.no_grad():
            newest = self.actor.slot_q_values(self.actor.newest_slot, self.policy.features(obs))
            assert not self.q_net.training  # the pushed network is the eval-mode critic
            assert close(newest, self.q_net(obs))
            assert float(newest.abs().max()) > 0  # a trained critic, not the zero-initialised one
        self.checks = getattr(self, "checks", 0) + 1


def test_aliases_and_default_extractors_are_sb3_dqns():
    assert StaQ.policy_aliases == {"MlpPolicy": MlpPolicy, "CnnPolicy": CnnPolicy, "MultiInputPolicy": MultiInputPolicy}
    cnn = TEMPLATES["cnn"].make_policy()
    assert isinstance(cnn.q_net.features_extractor, NatureCNN) and cnn.normalize_images
    assert TEMPLATES["dict"].make_policy().features_extractor_class is CombinedExtractor
    default = CnnPolicy(cnn.observation_space, spaces.Discrete(3), lambda _: 1e-3, memory_size=1)
    assert default.net_arch == [] and default.q_net.features_dim == 512  # SB3's DQN CnnPolicy
    assert MlpPolicy(VECTOR, spaces.Discrete(3), lambda _: 1e-3, memory_size=1).net_arch == [256, 256]  # the paper's


def test_cnn_policy_on_a_minatar_grid_uses_the_minatar_network():
    """MinAtar's 10x10xC grids are not images for SB3 (not uint8): CnnPolicy takes MinAtarCNN (one 3x3 conv, 16
    channels, 128 units), channels last, and stores whole networks."""
    policy = CnnPolicy(GRID, spaces.Discrete(3), lambda _: 1e-3, memory_size=1)
    extractor = policy.q_net.features_extractor
    assert isinstance(extractor, MinAtarCNN) and policy.net_arch == [] and extractor.features_dim == 128
    conv = extractor.cnn[0]
    assert (conv.in_channels, conv.out_channels, conv.kernel_size) == (4, 16, (3, 3))
    assert isinstance(policy.actor, StackedModule)
    model = StaQ("CnnPolicy", TinyEnv(GRID), **FAST, policy_kwargs={"features_extractor_kwargs": {"features_dim": 8}})
    model.learn(60)
    assert model._n_policy_updates == 2


def test_logits_are_the_weighted_sum_of_the_stacked_q_values(template):
    """``policy.logits(obs) = sum_j w_j Q_j(s)`` from ``actor.q_values(features(obs))`` and ``actor.weights``."""
    model = make_model(template).learn(90)
    assert model._n_policy_updates == 3 and len(model.actor) == 2
    obs = stored_next_observations(model)
    with th.no_grad():
        q = model.actor.q_values(model.policy.features(obs))
        expected = th.einsum("m,mba->ba", model.actor.weights, q)
        assert q.shape == (2, len(expected), 3) and float(expected.abs().max()) > 0
        assert close(model.policy.logits(obs), expected)


def test_newest_slot_equals_the_critic_right_after_every_push(template):
    model = CheckedStaQ(
        template.policy, template.env(), seed=1, policy_kwargs={"net_arch": [16], **template.policy_kwargs}, **FAST
    )
    model.learn(90)
    assert model.checks == 3


def test_cached_next_state_logits_equal_a_direct_forward_pass(template):
    """After several evicting policy updates, with two envs (rows written before and after the evictions)."""
    env = DummyVecEnv([template.env, template.env])
    model = make_model(template, env=env).learn(150)
    assert model._n_policy_updates >= 6 and len(model.actor) == 2
    for e in range(2):
        with th.no_grad():
            direct = model.policy.logits(stored_next_observations(model, e))
        cached = model.replay_buffer.next_logits[: model.replay_buffer.size(), e]
        assert float(direct.abs().max()) > 0.01
        assert close(cached, direct)


def test_state_dict_holds_the_whole_stack(template):
    model = make_model(template).learn(70)
    state = model.policy.state_dict()
    for prefix, stack in (("actor.", model.actor), ("q_net_targets.", model.q_net_targets)):
        assert {prefix + k for k in stack.state_dict()} <= state.keys()
    fresh = make_model(template, seed=3).policy
    fresh.load_state_dict(state)
    obs = stored_next_observations(model)
    with th.no_grad():
        assert th.equal(fresh.logits(obs), model.policy.logits(obs))
        assert th.equal(
            fresh.q_net_targets.q_values(fresh.features(obs)), model.q_net_targets.q_values(model.policy.features(obs))
        )


def test_save_load_continue_is_identical(template, tmp_path):
    model = make_model(template).learn(50)
    model.save(tmp_path / "staq")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = StaQ.load(tmp_path / "staq", env=template.env())
    loaded.load_replay_buffer(tmp_path / "buffer")
    assert type(loaded.actor) is type(model.actor) and loaded.actor.slot_order() == model.actor.slot_order()
    for m in (model, loaded):  # same environment and random state for both
        env = DummyVecEnv([template.env])
        env.seed(5)
        m.set_env(env)
        m.set_random_seed(7)
        m.learn(50, reset_num_timesteps=False)
    assert loaded._n_policy_updates == model._n_policy_updates == 4
    a, b = model.policy.state_dict(), loaded.policy.state_dict()
    assert a.keys() == b.keys() and all(th.equal(a[k], b[k]) for k in a)
    assert th.equal(model.replay_buffer.next_logits, loaded.replay_buffer.next_logits)


def test_online_critic_trains_in_train_mode_and_is_evaluated_in_eval_mode():
    """BatchNorm/Dropout: the critic's gradient steps run in train mode; the cache refresh and every
    stacked network (actor, targets) in eval mode."""
    model = make_model(TEMPLATES["batchnorm"])
    batch_norm = next(m for m in model.q_net.modules() if isinstance(m, nn.BatchNorm1d))
    calls: list[tuple[bool, int]] = []
    batch_norm.register_forward_pre_hook(lambda module, args: calls.append((module.training, args[0].shape[0])))
    model.learn(60)
    train_calls = [n for training, n in calls if training]
    eval_calls = [n for training, n in calls if not training]
    assert len(train_calls) == model._n_updates and set(train_calls) == {FAST["batch_size"]}
    assert len(eval_calls) >= model._n_policy_updates == 2  # the refreshes of the cache
    obs = stored_next_observations(model)
    model.policy.set_training_mode(True)
    with th.no_grad():
        assert th.equal(model.policy.logits(obs), model.policy.logits(obs))  # the stack never runs Dropout


def test_mlp_policy_on_a_vector_dict_space_keeps_the_mlp_layout():
    """CombinedExtractor of vector spaces has no parameters: the stacks store MLPs on its features."""
    space = spaces.Dict({"a": VECTOR, "b": spaces.Box(0.0, 1.0, (2,), np.float32)})
    model = StaQ("MultiInputPolicy", TinyEnv(space), **FAST, policy_kwargs={"net_arch": [8]}).learn(50)
    assert isinstance(model.actor, StackedQNet) and model.actor.n_inputs == 7
    obs = stored_next_observations(model)
    with th.no_grad():
        assert close(model.replay_buffer.next_logits[: model.replay_buffer.size(), 0], model.policy.logits(obs))


def test_mlp_policy_on_a_dict_space_names_multi_input_policy():
    space = spaces.Dict({"a": VECTOR})
    with pytest.raises(ValueError, match="MultiInputPolicy"):  # SB3's own check, as for DQN
        StaQ("MlpPolicy", TinyEnv(space), **FAST)
    with pytest.raises(ValueError, match="use MultiInputPolicy"):  # the policy alone refuses it too
        MlpPolicy(space, spaces.Discrete(3), lambda _: 1e-3, memory_size=1)


def test_replay_buffer_class_must_match_the_observation_space():
    space = spaces.Dict({"a": VECTOR})
    with pytest.raises(ValueError, match="replay_buffer_class=.*DictLogitsReplayBuffer"):
        StaQ("MultiInputPolicy", TinyEnv(space), **FAST, replay_buffer_class=LogitsReplayBuffer)
    with pytest.raises(ValueError, match="replay_buffer_class=.*expected a subclass of LogitsReplayBuffer"):
        StaQ("MlpPolicy", TinyEnv(VECTOR), **FAST, replay_buffer_class=DictLogitsReplayBuffer)


class ShapeChangingExtractor(BaseFeaturesExtractor):
    """Returns one more feature at every call."""

    def __init__(self, observation_space: spaces.Box) -> None:
        super().__init__(observation_space, features_dim=5)
        self.linear = nn.Linear(5, 8)
        self.calls = 0

    def forward(self, observations: th.Tensor) -> th.Tensor:
        self.calls += 1
        return self.linear(observations)[:, : 4 + self.calls]


class WrongDimExtractor(BaseFeaturesExtractor):
    """Declares features_dim=4 and returns 5 features, without parameters (the MLP layout)."""

    def __init__(self, observation_space: spaces.Box) -> None:
        super().__init__(observation_space, features_dim=4)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return observations


@pytest.mark.parametrize("extractor", [ShapeChangingExtractor, WrongDimExtractor])
def test_extractor_whose_output_shape_is_not_features_dim_is_refused(extractor):
    with pytest.raises(ValueError, match=f"features_extractor_class={extractor.__name__} is invalid"):
        StaQ("MlpPolicy", TinyEnv(VECTOR), **FAST, policy_kwargs={"features_extractor_class": extractor})


def test_batchnorm_extractor_is_a_supported_custom_extractor():
    policy = MlpPolicy(VECTOR, spaces.Discrete(3), lambda _: 1e-3, features_extractor_class=BatchNormExtractor)
    randomize(policy, 0)
    assert isinstance(policy.actor, StackedModule) and not policy.stores_mlps


@pytest.mark.skipif(not th.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("name", ["cnn", "dict", "batchnorm"])
def test_whole_network_stacks_train_on_cuda(name):
    template = TEMPLATES[name]
    model = make_model(template, device="cuda").learn(70)
    assert all(t.is_cuda for t in model.actor.buffers()) and len(model.actor) == 2
    obs = stored_next_observations(model)
    with th.no_grad():
        assert close(model.replay_buffer.next_logits[: model.replay_buffer.size(), 0], model.policy.logits(obs))


def test_a_model_refuses_parameters_with_a_corrupt_stack_and_keeps_its_own(template):
    """Issue 12: ``count > capacity`` or ``pos`` out of range, through SB3's ``set_parameters`` (as ``load``)."""
    model = make_model(template)
    model.actor.push(model.q_net, 1.0)
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    randomize(model.policy, seed=0)
    other = {k: v.clone() for k, v in model.policy.state_dict().items()}  # another critic: nothing may load
    model.policy.load_state_dict(before)
    for key, value in (("actor.count", 3), ("actor.pos", 2), ("q_net_targets.pos", -1)):
        corrupt = {**other, key: th.tensor(value)}
        with pytest.raises(ValueError, match=f"{key.split('.')[1]}={value} is invalid"):
            model.set_parameters({"policy": corrupt})
        after = model.policy.state_dict()
        assert all(th.equal(after[k], before[k]) for k in before), key
    assert len(model.actor) == 1
    model.learn(30)  # still trains
