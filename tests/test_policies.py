"""StaQ's policies (MlpPolicy, CnnPolicy, MultiInputPolicy, custom extractors): the contract of issue 11.

Every test runs over the ``template`` fixture (mlp / cnn / dict / batchnorm, see ``tests/templates.py``)
unless it is about one network.
"""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from rounding import assert_within, stack_reference
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor, NatureCNN
from stable_baselines3.common.vec_env import DummyVecEnv
from templates import GRID, TEMPLATES, VECTOR, BatchNormExtractor, TinyEnv, randomize
from torch import nn

from staq_sb3 import MinAtarCNN, StaQ
from staq_sb3.buffers import DictLogitsReplayBuffer, LogitsReplayBuffer
from staq_sb3.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, PreprocessedQNet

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


def direct_logits_and_bound(model: StaQ, obs) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """``(xi computed now, its float64 reference, the float32 rounding bound)`` on a batch of observations."""
    x = model.policy.preprocess(obs)
    _, xi_ref, _, xi_bound = stack_reference(model.actor, PreprocessedQNet(model.q_net), x)
    with th.no_grad():
        return model.policy.logits(obs), xi_ref, xi_bound


def n_updates_bound(model: StaQ, obs) -> th.Tensor:
    """How far the cache may be from the float64 reference after the model's policy updates: each refresh
    ``beta xi + w Q_new - w_old Q_old`` rounds its three terms (3u each) and evaluates two networks, each
    within the stack's bound; the errors of older refreshes shrink by beta at each later one (<= 1 here)."""
    _, xi_ref, _, xi_bound = stack_reference(model.actor, PreprocessedQNet(model.q_net), model.policy.preprocess(obs))
    return model._n_policy_updates * (2 * xi_bound + 6 * 2.0**-24 * xi_ref.abs().max(dim=1, keepdim=True).values)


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
        x = self.policy.preprocess(obs)
        q_ref, _, q_bound, _ = stack_reference(self.actor, PreprocessedQNet(self.q_net), x)
        with th.no_grad():
            newest = self.actor.slot_q_values(self.actor.newest_slot, x)
            assert_within(newest, q_ref[-1], q_bound[-1], "newest slot")
            critic = self.q_net.training
            self.q_net.eval()
            assert_within(self.q_net(obs), q_ref[-1], q_bound[-1], "the critic in eval mode")  # what was pushed
            self.q_net.train(critic)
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
    assert policy.actor.evaluator_name == "conv"
    model = StaQ("CnnPolicy", TinyEnv(GRID), **FAST, policy_kwargs={"features_extractor_kwargs": {"features_dim": 8}})
    model.learn(60)
    assert model._n_policy_updates == 2


def test_logits_are_the_weighted_sum_of_the_stacked_q_values(template):
    """``policy.logits(obs) = sum_j w_j Q_j(s)`` from ``actor.q_values(preprocess(obs))`` and ``actor.weights``."""
    model = make_model(template).learn(90)
    assert model._n_policy_updates == 3 and len(model.actor) == 2
    obs = stored_next_observations(model)
    logits, xi_ref, xi_bound = direct_logits_and_bound(model, obs)
    with th.no_grad():
        q = model.actor.q_values(model.policy.preprocess(obs))
    assert q.shape == (2, len(logits), 3) and float(xi_ref.abs().max()) > 0
    assert th.equal(logits, th.einsum("m,mba->ba", model.actor.weights, q))
    assert_within(logits, xi_ref, xi_bound, "logits")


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
        obs = stored_next_observations(model, e)
        _, xi_ref, _ = direct_logits_and_bound(model, obs)
        cached = model.replay_buffer.next_logits[: model.replay_buffer.size(), e]
        assert float(xi_ref.abs().max()) > 0.01
        assert_within(cached, xi_ref, n_updates_bound(model, obs), f"cache of env {e}")


def test_state_dict_holds_the_whole_stack(template):
    model = make_model(template).learn(70)
    state = model.policy.state_dict()
    for prefix, stack in (("actor.", model.actor), ("twin_targets.", model.twin_targets)):
        assert {prefix + k for k in stack.state_dict()} <= state.keys()
    fresh = make_model(template, seed=3).policy
    fresh.load_state_dict(state)
    obs = stored_next_observations(model)
    with th.no_grad():
        assert th.equal(fresh.logits(obs), model.policy.logits(obs))
        x = model.policy.preprocess(obs)
        assert th.equal(fresh.twin_targets(x), model.twin_targets(x))


def test_save_load_continue_is_identical(template, tmp_path):
    model = make_model(template).learn(50)
    model.save(tmp_path / "staq")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = StaQ.load(tmp_path / "staq", env=template.env())
    loaded.load_replay_buffer(tmp_path / "buffer")
    assert loaded.actor.evaluator_name == model.actor.evaluator_name
    assert loaded.actor.slot_order() == model.actor.slot_order()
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


def test_online_critic_runs_only_for_its_gradient_steps_and_in_train_mode():
    """BatchNorm/Dropout: the online critic is run by its gradient steps only (train mode, minibatch size); the
    cache refresh evaluates the pushed network as the stack holds it (eval mode), and so do acting and targets."""
    model = make_model(TEMPLATES["batchnorm"])
    batch_norm = next(m for m in model.q_net.modules() if isinstance(m, nn.BatchNorm1d))
    calls: list[tuple[bool, int]] = []
    batch_norm.register_forward_pre_hook(lambda module, args: calls.append((module.training, args[0].shape[0])))
    model.learn(60)
    assert model._n_policy_updates == 2
    assert calls == [(True, FAST["batch_size"])] * model._n_updates
    obs = stored_next_observations(model)
    model.policy.set_training_mode(True)
    with th.no_grad():
        assert th.equal(model.policy.logits(obs), model.policy.logits(obs))  # the stack never runs Dropout


def test_mlp_policy_on_a_vector_dict_space_keeps_the_mlp_layout():
    """CombinedExtractor of vector spaces has no parameters: the stacks store MLPs on its features."""
    space = spaces.Dict({"a": VECTOR, "b": spaces.Box(0.0, 1.0, (2,), np.float32)})
    model = StaQ("MultiInputPolicy", TinyEnv(space), **FAST, policy_kwargs={"net_arch": [8]}).learn(50)
    assert model.actor.evaluator_name == "mlp" and model.actor.stored()["q_net.0.weight"].shape[1] == 7
    obs = stored_next_observations(model)
    cached = model.replay_buffer.next_logits[: model.replay_buffer.size(), 0]
    assert_within(cached, direct_logits_and_bound(model, obs)[1], n_updates_bound(model, obs), "cache")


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
    assert policy.actor.evaluator_name == "vmap"


@pytest.mark.skipif(not th.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("name", ["cnn", "dict", "batchnorm"])
def test_whole_network_stacks_train_on_cuda(name):
    template = TEMPLATES[name]
    model = make_model(template, device="cuda").learn(70)
    assert all(t.is_cuda for t in model.actor.buffers()) and len(model.actor) == 2
    obs = stored_next_observations(model)
    cached = model.replay_buffer.next_logits[: model.replay_buffer.size(), 0]
    assert_within(cached, direct_logits_and_bound(model, obs)[1], n_updates_bound(model, obs), "cache")


def test_a_model_refuses_parameters_with_a_corrupt_stack_and_keeps_its_own(template):
    """Issue 12: ``count > capacity`` or ``pos`` out of range, through SB3's ``set_parameters`` (as ``load``)."""
    model = make_model(template)
    model.actor.push(model.q_net, 1.0)
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    randomize(model.policy, seed=0)
    other = {k: v.clone() for k, v in model.policy.state_dict().items()}  # another critic: nothing may load
    model.policy.load_state_dict(before)
    for key, value in (("actor.count", 3), ("actor.pos", 2), ("twin_targets.pos", -1)):
        corrupt = {**other, key: th.tensor(value)}
        with pytest.raises(ValueError, match=f"{key.split('.')[1]}={value} is invalid"):
            model.set_parameters({"policy": corrupt})
        after = model.policy.state_dict()
        assert all(th.equal(after[k], before[k]) for k in before), key
    assert len(model.actor) == 1
    model.learn(30)  # still trains


# -- which extractor CnnPolicy takes (issue 22) -------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [bool, np.uint8])
def test_minatar_grids_are_recognised_by_what_they_are(dtype):
    grid = spaces.Box(0, 1, (10, 10, 4), dtype)
    policy = CnnPolicy(grid, spaces.Discrete(3), lambda _: 1e-3, memory_size=1)
    assert isinstance(policy.q_net.features_extractor, MinAtarCNN) and policy.q_net.features_extractor.channels_last


def test_a_normalised_channel_first_image_is_refused_with_sb3s_message_or_read_with_its_channels():
    image = spaces.Box(0, 1, (3, 36, 36), np.float32)
    with pytest.raises(AssertionError, match="normalize_images=False"):
        StaQ("CnnPolicy", TinyEnv(image), **FAST)
    model = StaQ("CnnPolicy", TinyEnv(image), **FAST, policy_kwargs={"normalize_images": False})
    extractor = model.q_net.features_extractor
    assert isinstance(extractor, NatureCNN) and extractor.cnn[0].in_channels == 3  # channels first, as SB3 reads it
    for grid in (spaces.Box(0.0, 1.0, (10, 10, 4), np.float32), spaces.Box(0, 1, (1, 36, 36), np.float32)):
        with pytest.raises(AssertionError, match="NatureCNN"):  # not MinAtar's grid, not an image: SB3 says so
            StaQ("CnnPolicy", TinyEnv(grid), **FAST)


@pytest.mark.parametrize("normalize_images", [True, False])
def test_sb3s_own_image_like_input_test_passes_for_staq(normalize_images):
    """SB3's tests/test_cnn.py::test_image_like_input, with StaQ."""
    from stable_baselines3.common.envs import FakeImageEnv
    from stable_baselines3.common.vec_env import VecNormalize

    env = FakeImageEnv(screen_height=36, screen_width=36, n_channels=1, channel_first=True, discrete=True)
    vec_env = VecNormalize(DummyVecEnv([lambda: env]))
    kwargs = dict(
        policy_kwargs=dict(normalize_images=normalize_images, features_extractor_kwargs=dict(features_dim=32)),
        seed=1,
        buffer_size=250,
    )
    if normalize_images:
        with pytest.raises(AssertionError):
            StaQ("CnnPolicy", vec_env, **kwargs).learn(128)
    else:
        StaQ("CnnPolicy", vec_env, **kwargs).learn(128)


def test_an_extractor_vmap_cannot_batch_is_evaluated_slot_by_slot():
    """A GRU extractor: vmap has no batching rule for it, so the stacks use the loop evaluator (with a warning)."""
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class GRUExtractor(BaseFeaturesExtractor):
        def __init__(self, observation_space: spaces.Box) -> None:
            super().__init__(observation_space, features_dim=8)
            self.gru = nn.GRU(1, 8, batch_first=True)

        def forward(self, observations: th.Tensor) -> th.Tensor:
            return self.gru(observations.unsqueeze(-1))[0][:, -1]

    with pytest.warns(UserWarning, match="vmap cannot batch"):
        model = StaQ("MlpPolicy", TinyEnv(VECTOR), **FAST, policy_kwargs={"features_extractor_class": GRUExtractor})
    assert model.actor.evaluator_name == model.twin_targets.evaluator_name == "loop"
    model.learn(90)
    obs = stored_next_observations(model)
    cached = model.replay_buffer.next_logits[: model.replay_buffer.size(), 0]
    assert_within(cached, direct_logits_and_bound(model, obs)[1], n_updates_bound(model, obs), "cache")
