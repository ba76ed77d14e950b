"""The stacked Q-network (staq_sb3/stacked.py): the ring, its storage, its evaluators, its mode.

Comparisons of two float32 computations use the bound of ``tests/rounding.py`` (fan-in, depth, magnitude),
so that they hold on any CPU; :func:`test_the_rounding_bound_catches_a_real_error` shows what it still catches.
"""

import copy
import threading

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from rounding import assert_within, forward_bound, stack_reference
from templates import TEMPLATES, MLPNet, mlp_net, mlp_stack, randomize
from torch import nn

from staq_sb3 import stacked
from staq_sb3.epmd import apply_to_weights, mirror_descent_coefficients, policy_update
from staq_sb3.policies import PreprocessedQNet, StaQPolicy
from staq_sb3.stacked import LAYOUT_VERSION, ConvMLPEvaluator, QStack, TwinTargets

N_IN, N_ACT, ARCH = 4, 3, [8, 8]


def make_mlp(seed: int) -> MLPNet:
    return mlp_net(seed, N_IN, ARCH, N_ACT)


def test_empty_stack_gives_zero_logits():
    stack = mlp_stack(N_IN, N_ACT, ARCH, capacity=3)
    assert len(stack) == 0 and stack.capacity == 3
    assert th.equal(stack(th.randn(5, N_IN)), th.zeros(5, N_ACT))
    assert stack.q_values(th.randn(5, N_IN)).shape == (0, 5, N_ACT)


def test_ring_buffer_keeps_order_across_wrap_around():
    M = 3
    stack = mlp_stack(N_IN, N_ACT, ARCH, capacity=M)
    nets = [make_mlp(i) for i in range(8)]
    x = th.randn(2, N_IN)
    for k, net in enumerate(nets):
        stack.push(net, weight=float(k))
        kept = nets[max(0, k + 1 - M) : k + 1]
        assert len(stack) == len(kept)
        assert stack.weights.tolist() == [float(j) for j in range(max(0, k + 1 - M), k + 1)]
        q = stack.q_values(x)
        with th.no_grad():
            for j, net_j in enumerate(kept):
                assert_within(q[j], net_j.double()(x.double()), forward_bound(net_j, x), f"slot {j}")


def test_push_writes_in_place():
    stack = mlp_stack(N_IN, N_ACT, ARCH, capacity=2)
    ptrs = [t.data_ptr() for t in stack.buffers()]
    for i in range(5):
        stack.push(make_mlp(i))
    assert [t.data_ptr() for t in stack.buffers()] == ptrs


def closed_form_logits(qs, x, tau, eta, M, weight_correction):
    """Paper Eq. 14 (and its vanilla counterpart) for constant tau, computed from the formula directly in float64."""
    alpha, beta = mirror_descent_coefficients(tau, eta)
    kept = qs[-M:]
    total = th.zeros(x.shape[0], N_ACT, dtype=th.float64)
    with th.no_grad():
        for i, net in enumerate(reversed(kept)):  # i = 0 is the newest
            total += beta**i * copy.deepcopy(net).double()(x.double())
    coefficient = alpha / (1 - beta**M) if weight_correction else alpha
    return coefficient * total


@pytest.mark.parametrize("weight_correction", [True, False])
@pytest.mark.parametrize("n_pushes", [2, 4, 9])  # below, at and beyond capacity (eviction)
def test_logits_equal_closed_form(weight_correction, n_pushes):
    tau, eta, M = 0.4, 3.0, 4
    stack = mlp_stack(N_IN, N_ACT, ARCH, capacity=M)
    nets = [make_mlp(i) for i in range(n_pushes)]
    for net in nets:
        update = stack.plan(tau=tau, eta=eta, weight_correction=weight_correction)
        expected_weights = apply_to_weights(stack.weights, update)
        stack.apply_policy_update(update, net)
        assert th.allclose(stack.weights, expected_weights)
    x = th.randn(7, N_IN)
    _, _, _, xi_bound = stack_reference(stack, MLPNet(N_IN, N_ACT, ARCH), x)
    with th.no_grad():
        expected = closed_form_logits(nets, x, tau, eta, M, weight_correction)
        # the weights themselves are float32 roundings of the formula's: a relative 4u each, on |w| |Q|
        assert_within(stack(x), expected, 3 * xi_bound + 1e-6 * expected.abs().max(), "closed form")


def test_plan_reads_the_memory_size_from_the_stack():
    stack = mlp_stack(N_IN, N_ACT, ARCH, capacity=3)
    plan = stack.plan(tau=0.5, eta=2.0)
    _, beta = mirror_descent_coefficients(0.5, 2.0)
    assert plan.new_weight == pytest.approx((1 - beta) / 0.5 / (1 - beta**3))  # alpha / (1 - beta^M), M = 3
    assert plan == policy_update(stack.weights, tau=0.5, eta=2.0, memory_size=3)


def test_full_stack_of_one_q_gives_soft_optimal_logits():
    """Weights of a full weight-corrected stack sum to 1/tau: equal stored Q's give xi = Q / tau."""
    tau, eta, M = 0.25, 10.0, 5
    stack = mlp_stack(N_IN, N_ACT, ARCH, capacity=M)
    net = make_mlp(0)
    for _ in range(M):
        stack.apply_policy_update(stack.plan(tau=tau, eta=eta), net)
    assert float(stack.weights.sum()) == pytest.approx(1 / tau, rel=1e-6)
    x = th.randn(3, N_IN)
    _, _, _, xi_bound = stack_reference(stack, MLPNet(N_IN, N_ACT, ARCH), x)
    with th.no_grad():
        expected = net.double()(x.double()) / tau
    assert_within(stack(x), expected, xi_bound + 1e-6 * expected.abs(), "soft optimal logits")


def test_twin_targets_return_both_networks_q_values():
    targets = TwinTargets(MLPNet(N_IN, N_ACT, ARCH), N_ACT)
    nets = [make_mlp(i) for i in range(3)]
    for net in nets:
        targets.update(net)
    x = th.randn(5, N_IN)
    q = targets(x)
    assert q.shape == (2, 5, N_ACT) and targets.capacity == 2
    with th.no_grad():
        for j, net in enumerate(nets[1:]):  # the older, then the newer
            assert_within(q[j], net.double()(x.double()), forward_bound(net, x), f"target {j}")


def test_push_rejects_another_architecture():
    stack = mlp_stack(N_IN, N_ACT, ARCH, capacity=2)
    with pytest.raises(ValueError, match="shape"):
        stack.push(MLPNet(N_IN, N_ACT, [16, 8]))
    with pytest.raises(ValueError, match="missing"):
        stack.push(MLPNet(N_IN, N_ACT, [8]))
    with pytest.raises(ValueError, match="capacity=0 is invalid"):
        mlp_stack(N_IN, N_ACT, ARCH, capacity=0)
    with pytest.raises(ValueError, match="dtype='float64' is invalid"):
        mlp_stack(N_IN, N_ACT, ARCH, capacity=1, dtype="float64")
    assert len(stack) == 0


def test_weights_are_stored_input_major():
    """An ``nn.Linear`` weight is stored transposed, ``(slot, in, out)`` (the layout ``h @ W`` streams)."""
    stack = mlp_stack(N_IN, N_ACT, ARCH, capacity=2)
    net = make_mlp(3)
    slot = stack.push(net)
    stored = stack.stored(slice(slot, slot + 1))
    for name, lin in net.named_modules():
        if isinstance(lin, nn.Linear):
            assert th.equal(stored[f"{name}.weight"][0], lin.weight.T)
            assert th.equal(stored[f"{name}.bias"][0], lin.bias)
    assert {k for k in stack.state_dict() if k.startswith("slot__")} == {
        "slot__q_net__0__weight", "slot__q_net__0__bias", "slot__q_net__2__weight", "slot__q_net__2__bias",
        "slot__q_net__4__weight", "slot__q_net__4__bias",
    }  # fmt: skip


def test_stack_memory_is_its_raw_weight_bytes():
    stack = mlp_stack(11, 7, [256, 256], capacity=10)
    raw = 10 * 4 * (11 * 256 + 256 + 256 * 256 + 256 + 256 * 7 + 7)
    stored = sum(t.numel() * t.element_size() for t in stack.buffers())
    assert raw <= stored <= 1.01 * raw


def test_state_dict_of_an_unknown_layout_fails_to_load():
    stack = mlp_stack(N_IN, N_ACT, ARCH, capacity=2)
    state = stack.state_dict()
    assert int(state["layout_version"]) == LAYOUT_VERSION
    state["layout_version"] = th.tensor(1)
    with pytest.raises(ValueError, match="layout_version 1"):
        mlp_stack(N_IN, N_ACT, ARCH, capacity=2).load_state_dict(state)


def test_state_dict_of_another_memory_size_names_both():
    stack = mlp_stack(N_IN, N_ACT, ARCH, capacity=3)
    with pytest.raises(ValueError, match="memory_size=5 is invalid for this file: its stack has memory_size=3"):
        mlp_stack(N_IN, N_ACT, ARCH, capacity=5).load_state_dict(stack.state_dict())


# -- every template network (tests/templates.py) --------------------------------------------------------------
def pushed_critics(policy, n: int, stack=None, weights=None):
    """Push ``n`` random critics on ``stack`` (the actor); their eval-mode copies, oldest first."""
    stack = policy.actor if stack is None else stack
    critics = []
    for k in range(n):
        randomize(policy, seed=100 + k)
        stack.push(policy.q_net, 1.0 if weights is None else weights[k])
        critics.append(copy.deepcopy(policy.q_net).eval())
    return critics


def template_of(policy: StaQPolicy) -> PreprocessedQNet:
    return PreprocessedQNet(copy.deepcopy(policy.q_net))


def test_the_evaluator_follows_the_critic(template):
    """MLP critics on a parameter-free extractor take the MLP evaluator (native kernel), conv bodies of a known
    forward the conv one; every other critic runs with vmap, which every stack also offers."""
    policy = template.make_policy()
    expected = {"mlp": "mlp", "cnn": "conv", "dict": "vmap", "batchnorm": "vmap", "minatar": "conv"}[template.name]
    assert policy.actor.evaluator_name == expected and policy.twin_targets.evaluator_name == expected
    assert "vmap" in policy.actor.available_evaluators
    assert policy.twin_targets.capacity == 2 and policy.actor.capacity == 3


@pytest.mark.parametrize("n_pushes", [2, 3, 7])  # below, at and beyond capacity (eviction)
def test_q_values_equal_the_pushed_networks_in_ring_order(template, n_pushes):
    """On every available evaluator, within the float32 rounding of each network (any CPU)."""
    policy = template.make_policy(memory_size=3)
    critics = pushed_critics(policy, n_pushes, weights=[float(k) for k in range(n_pushes)])
    kept = critics[-3:]
    x = policy.preprocess(template.sample_obs(policy, 6))
    q_ref, xi_ref, q_bound, xi_bound = stack_reference(policy.actor, template_of(policy), x)
    assert policy.actor.weights.tolist() == [float(k) for k in range(n_pushes)][-3:]
    for evaluator in policy.actor.available_evaluators:
        policy.actor.use(evaluator)
        with th.no_grad():
            q = policy.actor.q_values(x)
            assert q.shape == (len(kept), 6, 3) and len(policy.actor) == len(kept)
            for j in range(len(kept)):
                assert_within(q[j], q_ref[j], q_bound[j], f"{evaluator}, slot {j}")
                slot = policy.actor.slot_order()[j]
                assert_within(policy.actor.slot_q_values(slot, x), q_ref[j], q_bound[j], f"{evaluator}, slot {slot}")
            assert_within(policy.actor(x), xi_ref, xi_bound, f"{evaluator}, logits")
    # the stored networks are the critics as they were pushed (their own forward, in eval mode)
    with th.no_grad():
        obs = template.sample_obs(policy, 6)
        for j, critic in enumerate(kept):
            assert_within(critic(obs), q_ref[j], q_bound[j], f"critic {j}")
            assert float(q_ref[j].abs().max()) > 0.01


@pytest.mark.parametrize("weight_correction", [True, False])
def test_logits_equal_closed_form_for_every_template(template, weight_correction):
    tau, eta, M = 0.4, 3.0, 3
    policy = template.make_policy(memory_size=M)
    critics = []
    for k in range(5):
        update = policy.actor.plan(tau=tau, eta=eta, weight_correction=weight_correction)
        randomize(policy, seed=k)
        policy.actor.apply_policy_update(update, policy.q_net)
        critics.append(copy.deepcopy(policy.q_net).eval())
    obs = template.sample_obs(policy, 4)
    x = policy.preprocess(obs)
    _, _, _, xi_bound = stack_reference(policy.actor, template_of(policy), x)
    alpha, beta = mirror_descent_coefficients(tau, eta)
    with th.no_grad():
        q64 = [PreprocessedQNet(copy.deepcopy(net)).double() for net in critics[-M:]]
        x64 = {k: v.double() for k, v in x.items()} if isinstance(x, dict) else x.double()
        total = sum(beta**i * net(x64) for i, net in enumerate(reversed(q64)))
        expected = (alpha / (1 - beta**M) if weight_correction else alpha) * total
        assert_within(policy.logits(obs), expected, 3 * xi_bound + 1e-6 * expected.abs().max(), "closed form")


def test_stored_networks_run_in_eval_mode_with_the_pushed_buffers():
    """A BatchNorm/Dropout critic pushed in train mode is stored with its running statistics and runs in eval mode."""
    template = TEMPLATES["batchnorm"]
    policy = template.make_policy()
    randomize(policy, seed=0)
    obs = template.sample_obs(policy, 8)
    policy.set_training_mode(True)
    with th.no_grad():
        policy.q_net(obs)  # train mode: the running statistics move
        policy.actor.push(policy.q_net)
        stored = copy.deepcopy(policy.q_net).eval()
        policy.q_net(obs)  # they move again after the push: the stack keeps its copy
        policy.train(True)  # nn.Module.train on the whole policy does not reach the stored networks
        x = policy.preprocess(obs)
        q1, q2 = (policy.actor.q_values(x)[0] for _ in range(2))
        assert th.equal(q1, q2)  # no dropout
        body = PreprocessedQNet(stored)
        assert_within(q1, copy.deepcopy(body).double()(x.double()), forward_bound(body, x), "stored network")
        assert q1.abs().max() > 0.1
        batch_norm = next(m for m in stored.modules() if isinstance(m, nn.BatchNorm1d))
        assert int(batch_norm.num_batches_tracked) == 1
        assert not th.allclose(q1, policy.q_net.eval()(obs))  # the online critic's statistics moved on


def test_the_stack_stays_in_eval_mode():
    policy = TEMPLATES["batchnorm"].make_policy()
    for stack in (policy.actor, policy.twin_targets):
        stack.train(True)
        policy.set_training_mode(True)
        policy.train(True)
        assert not stack.training and not any(m.training for m in stack.modules())


class DropoutExtractor(nn.Module):
    """A parameter-free extractor whose output depends on the mode (issue 21)."""

    def __init__(self, features_dim: int) -> None:
        super().__init__()
        self.features_dim = features_dim
        self.drop = nn.Dropout(0.5)

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.drop(x.flatten(1))


@pytest.mark.parametrize(("activation", "extractor"), [(nn.RReLU, nn.Flatten), (nn.ReLU, DropoutExtractor)])
def test_mode_dependent_parameter_free_modules_run_in_eval_mode(activation, extractor):
    """An RReLU head (random slopes in train mode) and a Dropout extractor are parameter-free, so the MLP evaluator
    takes them: the stored Q equals the critic in eval mode, and is the same in train and eval mode, call after call."""
    th.manual_seed(0)
    critic = MLPNet(N_IN, N_ACT, ARCH, activation)
    critic.features_extractor = extractor(N_IN) if extractor is DropoutExtractor else extractor()
    for p in critic.parameters():
        p.data.normal_(0.0, 0.5)
    stack = QStack(critic, N_ACT, capacity=2)
    assert stack.evaluator_name == "mlp"
    critic.train(True)
    stack.push(critic, weight=1.0)
    x = th.randn(6, N_IN)
    with th.no_grad():
        reference = copy.deepcopy(critic).eval().double()(x.double())
        bound = forward_bound(copy.deepcopy(critic).eval(), x)
        outputs = []
        for mode in (True, False, True):
            stack.train(mode)
            critic.train(mode)
            outputs += [stack(x), stack.q_values(x)[0]]
    assert all(th.equal(outputs[0], o) for o in outputs)
    assert_within(outputs[0], reference, bound, "stored network in eval mode")


def test_module_stack_holds_every_parameter_and_buffer():
    policy = TEMPLATES["batchnorm"].make_policy()
    stored = {k for k in policy.actor.state_dict() if k.startswith("slot__")}
    expected = {"slot__" + k.replace(".", "__") for k in policy.q_net.state_dict()}
    assert stored == expected and any("running_var" in k for k in stored)


def test_state_dict_restores_the_whole_stack_for_every_template(template):
    policy = template.make_policy(memory_size=3)
    pushed_critics(policy, 5, weights=[0.1 * k for k in range(5)])
    clone = template.make_policy(memory_size=3, seed=1).actor
    clone.load_state_dict(policy.actor.state_dict())
    assert len(clone) == 3 and clone.slot_order() == policy.actor.slot_order()
    x = policy.preprocess(template.sample_obs(policy, 4))
    with th.no_grad():
        assert th.equal(clone(x), policy.actor(x))
    assert clone.push(policy.q_net) == policy.actor.push(policy.q_net)


def test_push_writes_in_place_for_every_template(template):
    policy = template.make_policy(memory_size=2)
    ptrs = [t.data_ptr() for t in policy.actor.buffers()]
    pushed_critics(policy, 3)
    assert [t.data_ptr() for t in policy.actor.buffers()] == ptrs


def test_stack_memory_is_the_raw_bytes_of_its_networks(template):
    """Stack bytes / raw bytes (parameters and buffers) of M networks <= 1.1 (issue 11)."""
    M = 20
    policy = template.make_policy(memory_size=M)
    raw = M * sum(t.numel() * t.element_size() for t in policy.q_net.state_dict().values())
    stack = sum(t.numel() * t.element_size() for t in policy.actor.buffers())
    assert raw <= stack <= 1.1 * raw


@pytest.mark.parametrize(
    ("count", "pos", "message"),
    [(4, 0, "count=4"), (-1, 0, "count=-1"), (3, 3, "pos=3"), (3, -1, "pos=-1"), (1, 2, "pos=2")],
)
def test_corrupt_ring_state_is_refused_and_leaves_the_stack_as_it_was(template, count, pos, message):
    """count > capacity, pos out of range, or pos != count below capacity: ValueError on load (issue 12)."""
    policy = template.make_policy(memory_size=3)
    pushed_critics(policy, 2)
    state = policy.actor.state_dict()
    before = {k: v.clone() for k, v in state.items()}
    state["count"], state["pos"] = th.tensor(count), th.tensor(pos)
    with pytest.raises(ValueError, match=message):
        policy.actor.load_state_dict({**before, **{k: state[k] for k in ("count", "pos")}})
    assert len(policy.actor) == 2 and all(th.equal(v, before[k]) for k, v in policy.actor.state_dict().items())


def test_a_stack_of_another_architecture_is_refused_before_anything_is_copied():
    small = TEMPLATES["mlp"].make_policy(memory_size=3)
    pushed_critics(small, 2)
    other = StaQPolicy(small.observation_space, small.action_space, lambda _: 1e-3, memory_size=3, net_arch=[8])
    pushed_critics(other, 1)
    before = {k: v.clone() for k, v in other.actor.state_dict().items()}
    with pytest.raises(ValueError, match="shape"):
        other.actor.load_state_dict(small.actor.state_dict())
    assert all(th.equal(v, before[k]) for k, v in other.actor.state_dict().items())


def test_module_stack_rejects_a_network_of_another_architecture():
    policy = TEMPLATES["cnn"].make_policy()
    other = TEMPLATES["cnn"].make_policy().q_net
    other.q_net[-1] = nn.Linear(other.q_net[-1].in_features, 5)
    with pytest.raises(ValueError, match="shape"):
        policy.actor.push(other)
    with pytest.raises(ValueError, match="missing"):
        policy.actor.push(TEMPLATES["batchnorm"].make_policy().q_net)
    assert len(policy.actor) == 0


@pytest.mark.parametrize("name", ["mlp", "cnn"])
def test_the_rounding_bound_catches_a_real_error(name):
    """The stack as it is passes; real errors do not. The bound is worst case (every rounding error of every unit
    adding up), about 4e-6 of |xi| on the MLP template and 1e-2 on the NatureCNN one: a slot weight off by 1e-4,
    or (both) two stored networks in each other's slots, an eviction that left the oldest network's term in."""
    template = TEMPLATES[name]
    policy = template.make_policy(memory_size=3)
    pushed_critics(policy, 3, weights=[0.5, 1.0, 2.0])
    stack = policy.actor
    x = policy.preprocess(template.sample_obs(policy, 4))
    _, xi_ref, _, xi_bound = stack_reference(stack, template_of(policy), x)

    def caught() -> bool:
        with th.no_grad():
            try:
                assert_within(stack(x), xi_ref, xi_bound)
            except AssertionError as error:
                return "above the float32 rounding bound" in str(error)
        return False

    assert not caught()
    state = {k: v.clone() for k, v in stack.state_dict().items()}
    if name == "mlp":
        stack.slot_weights[stack.newest_slot] *= 1 + 1e-4
        assert caught()
    stack.load_state_dict(state)
    with th.no_grad():
        stack.slot_weights[[0, 2]] = stack.slot_weights[[2, 0]]  # two networks in each other's slots
    assert caught()
    stack.load_state_dict(state)
    stack.push(policy.q_net, 0.0)  # a fourth network of weight 0 evicts the oldest ...
    stack.slot_weights[stack.newest_slot] = state["slot_weights"][stack.newest_slot]  # ... whose term stays in
    assert caught()


# -- the conv evaluator --------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["cnn", "minatar"])
def test_conv_stacks_run_without_vmap_on_small_and_large_batches(name):
    """NatureCNN and MinAtarCNN critics run by the conv evaluator within float32 rounding, on small batches (the
    patch product) and large ones (one convolution with every slot's filters)."""
    template = TEMPLATES[name]
    policy = template.make_policy(memory_size=3)
    stack = policy.actor
    assert stack.evaluator_name == "conv"
    pushed_critics(policy, 3, weights=[0.5, 1.0, 2.0])
    conv = stack._evaluators["conv"]
    for batch in (1, 5):
        x = policy.preprocess(template.sample_obs(policy, batch))
        q_ref, xi_ref, q_bound, xi_bound = stack_reference(stack, template_of(policy), x)
        with th.no_grad():
            assert_within(stack.q_values(x), q_ref, q_bound, "patch product")
            assert_within(stack(x), xi_ref, xi_bound, "logits")
            conv.im2col_limit = 0  # the large-batch branch
            try:
                assert_within(stack.q_values(x), q_ref, q_bound, "one convolution")
            finally:
                conv.im2col_limit = ConvMLPEvaluator.im2col_limit


def test_conv_evaluator_is_only_made_for_forwards_it_knows():
    from stable_baselines3.common.torch_layers import NatureCNN

    image = spaces.Box(0, 255, (1, 36, 36), np.uint8)

    class Net(nn.Module):
        def __init__(self, extractor: nn.Module) -> None:
            super().__init__()
            self.features_extractor, self.q_net = extractor, nn.Sequential(nn.Linear(16, 3))

    plan = ConvMLPEvaluator.of(Net(NatureCNN(image, features_dim=16)))
    assert plan is not None and len(plan.convs) == 3 and len(plan.linears) == 2 and not plan.channels_last
    assert [c.stride for c in plan.convs] == [(4, 4), (2, 2), (1, 1)]

    class OwnForward(NatureCNN):  # a subclass may change forward(): not ours to reorder
        def forward(self, observations: th.Tensor) -> th.Tensor:
            return super().forward(observations) * 2

    assert ConvMLPEvaluator.of(Net(OwnForward(image, features_dim=16))) is None
    grouped = NatureCNN(spaces.Box(0, 255, (2, 36, 36), np.uint8), features_dim=16)
    grouped.cnn[0] = nn.Conv2d(2, 32, 8, stride=4, groups=2)
    assert ConvMLPEvaluator.of(Net(grouped)) is None
    with_norm = NatureCNN(image, features_dim=16)
    with_norm.cnn[1] = nn.BatchNorm2d(32)  # an activation slot holding state
    assert ConvMLPEvaluator.of(Net(with_norm)) is None


def test_use_refuses_an_evaluator_the_template_has_not():
    stack = TEMPLATES["batchnorm"].make_policy().actor
    with pytest.raises(ValueError, match="evaluator='mlp' is invalid"):
        stack.use("mlp")


# -- half-precision storage ------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", ["float16", "bfloat16"])
def test_a_half_stack_stores_the_critic_rounded_once_and_evaluates_in_float32(template, dtype):
    policy = template.make_policy(memory_size=3)
    half = QStack(template_of(policy), 3, capacity=3, dtype=dtype)
    pushed_critics(policy, 3, stack=half, weights=[0.5, 1.0, 2.0])
    floats = [t for k, t in half.state_dict().items() if k.startswith("slot__") and t.is_floating_point()]
    assert floats and all(t.dtype == getattr(th, dtype) for t in floats)
    x = policy.preprocess(template.sample_obs(policy, 5))
    _, xi_ref, _, xi_bound = stack_reference(half, template_of(policy), x)  # the rounded networks
    for evaluator in half.available_evaluators:
        half.use(evaluator)
        with th.no_grad():
            assert half(x).dtype == th.float32
            assert_within(half(x), xi_ref, xi_bound, f"{dtype}, {evaluator}")


@pytest.mark.parametrize("dtype", ["float16", "bfloat16"])
def test_the_torch_paths_convert_a_half_stack_pass_by_pass_into_one_buffer_per_thread(template, dtype, monkeypatch):
    """A batch above the native kernel's takes the torch paths: one slot per pass or all in one, the same
    logits (the rounded networks' to float32 rounding); the conversions reuse one buffer of one pass's size
    per thread; a float32 stack is never copied; a copy of the stack starts with no buffer."""
    policy = template.make_policy(memory_size=4)
    half = QStack(template_of(policy), 3, capacity=4, dtype=dtype)
    pushed_critics(policy, 4, stack=half)
    x = policy.preprocess(template.sample_obs(policy, 20))
    _, xi_ref, _, xi_bound = stack_reference(half, template_of(policy), x)
    slot_floats = sum(
        t[0].numel() for k, t in half.state_dict().items() if k.startswith("slot__") and t.is_floating_point()
    )
    for name in half.available_evaluators:
        half.use(name)
        scratch = half._evaluators[name].scratch
        with th.no_grad():
            monkeypatch.setattr(stacked, "HALF_PASS_BYTES", 1)  # one slot per pass
            one_by_one = half(x)
            buffer = scratch._local.buffer
            assert buffer.numel() <= slot_floats, name
            assert th.equal(half(x), one_by_one) and scratch._local.buffer.data_ptr() == buffer.data_ptr(), name
            monkeypatch.setattr(stacked, "HALF_PASS_BYTES", 1 << 40)  # every slot in one pass
            at_once = half(x)
            seen = []
            thread = threading.Thread(target=lambda: (half(x), seen.append(scratch._local.buffer.data_ptr())))
            thread.start()
            thread.join()
            assert seen and seen[0] != scratch._local.buffer.data_ptr(), name  # the worker's own buffer
            copied = copy.deepcopy(half)
            assert not hasattr(copied._evaluators[name].scratch._local, "buffer")
            assert th.equal(copied(x), at_once), name
        assert_within(one_by_one, xi_ref, xi_bound, f"{dtype}, {name}, one slot per pass")
        assert_within(at_once, xi_ref, xi_bound, f"{dtype}, {name}, one pass")
    full = QStack(template_of(policy), 3, capacity=4)
    pushed_critics(policy, 2, stack=full)
    for name in full.available_evaluators:
        full.use(name)
        with th.no_grad():
            full(x)
        assert not hasattr(full._evaluators[name].scratch._local, "buffer"), name


class _WeightOut(nn.Module):
    """A network whose output is one of its own weights, broadcast over the batch."""

    def __init__(self) -> None:
        super().__init__()
        self.b = nn.Parameter(th.zeros(2))

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.b.expand(x.shape[0], 2)


@pytest.mark.parametrize("evaluator", ["vmap", "loop"])
@pytest.mark.parametrize("pass_bytes", [1, 1 << 40], ids=["slot-per-pass", "one-pass"])
def test_a_half_stack_whose_network_returns_a_weight_keeps_every_output(evaluator, pass_bytes, monkeypatch):
    """An output that is a view of the float32 scratch buffer is copied before the next pass, or the next call
    on the thread (the cache refresh keeps the evicted network's Q-values while it evaluates the staged one),
    overwrites it."""
    half = QStack(_WeightOut(), 2, capacity=3, dtype="float16")
    net = _WeightOut()
    for i in range(3):
        with th.no_grad():
            net.b.copy_(th.tensor([float(i), 10.0 + i]))
        half.push(net)
    half.use(evaluator)
    monkeypatch.setattr(stacked, "HALF_PASS_BYTES", pass_bytes)
    x = th.randn(1, 3)
    with th.no_grad():
        q = half.q_values(x)
        oldest = half.slot_q_values(0, x)
        staged = half.staged_q_values(half.stage(net), x)
        newest = half.slot_q_values(2, x)
    expected = th.tensor([[0.0, 10.0], [1.0, 11.0], [2.0, 12.0]])  # oldest to newest
    assert th.equal(q.reshape(3, 2), expected), q
    assert th.equal(oldest.reshape(2), expected[0]) and th.equal(newest.reshape(2), expected[2]), (oldest, newest)
    assert th.equal(staged.reshape(2), expected[2]), staged


def test_half_stack_bytes_are_half_of_float32():
    policy = TEMPLATES["cnn"].make_policy(memory_size=4)
    full = sum(t.numel() * t.element_size() for t in policy.actor.buffers())
    half = QStack(template_of(policy), 3, capacity=4, dtype="float16")
    assert sum(t.numel() * t.element_size() for t in half.buffers()) <= 0.51 * full


def test_two_forwards_of_every_template_are_identical(template):
    policy = template.make_policy(memory_size=3)
    pushed_critics(policy, 3)
    x = policy.preprocess(template.sample_obs(policy, 7))
    for evaluator in policy.actor.available_evaluators:
        policy.actor.use(evaluator)
        with th.no_grad():
            assert th.equal(policy.actor(x), policy.actor(x)), evaluator
