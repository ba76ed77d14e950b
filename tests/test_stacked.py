import copy
import itertools

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from templates import TEMPLATES, randomize
from torch import nn

from staq_sb3.epmd import apply_to_weights, mirror_descent_coefficients, policy_update
from staq_sb3.stacked import StackedModule, StackedQNet

N_IN, N_ACT, ARCH = 4, 3, [8, 8]


def make_mlp(seed: int) -> nn.Sequential:
    th.manual_seed(seed)
    return nn.Sequential(nn.Linear(N_IN, 8), nn.ReLU(), nn.Linear(8, 8), nn.ReLU(), nn.Linear(8, N_ACT))


def test_empty_stack_gives_zero_logits():
    stack = StackedQNet(N_IN, N_ACT, ARCH, capacity=3)
    assert len(stack) == 0 and stack.capacity == 3
    assert th.equal(stack(th.randn(5, N_IN)), th.zeros(5, N_ACT))
    assert stack.q_values(th.randn(5, N_IN)).shape == (0, 5, N_ACT)


def test_q_values_equal_the_pushed_networks():
    stack = StackedQNet(N_IN, N_ACT, ARCH, capacity=4)
    nets = [make_mlp(i) for i in range(3)]
    for net in nets:
        stack.push(net, weight=1.0)
    x = th.randn(6, N_IN)
    q = stack.q_values(x)
    assert q.shape == (3, 6, N_ACT)
    for j, net in enumerate(nets):
        assert th.allclose(q[j], net(x), atol=1e-6)


def test_ring_buffer_keeps_order_across_wrap_around():
    M = 3
    stack = StackedQNet(N_IN, N_ACT, ARCH, capacity=M)
    nets = [make_mlp(i) for i in range(8)]
    x = th.randn(2, N_IN)
    for k, net in enumerate(nets):
        stack.push(net, weight=float(k))
        kept = nets[max(0, k + 1 - M) : k + 1]
        assert len(stack) == len(kept)
        assert stack.weights.tolist() == [float(j) for j in range(max(0, k + 1 - M), k + 1)]
        q = stack.q_values(x)
        for j, net_j in enumerate(kept):
            assert th.allclose(q[j], net_j(x), atol=1e-6)


def test_push_writes_in_place():
    stack = StackedQNet(N_IN, N_ACT, ARCH, capacity=2)
    ptrs = [t.data_ptr() for t in stack.buffers()]
    for i in range(5):
        stack.push(make_mlp(i))
    assert [t.data_ptr() for t in stack.buffers()] == ptrs


def closed_form_logits(qs, x, tau, eta, M, weight_correction):
    """Paper Eq. 14 (and its vanilla counterpart) for constant tau, computed from the formula directly."""
    alpha, beta = mirror_descent_coefficients(tau, eta)
    kept = qs[-M:]
    total = th.zeros(x.shape[0], N_ACT)
    for i, net in enumerate(reversed(kept)):  # i = 0 is the newest
        total += beta**i * net(x)
    coefficient = alpha / (1 - beta**M) if weight_correction else alpha
    return coefficient * total


@pytest.mark.parametrize("weight_correction", [True, False])
@pytest.mark.parametrize("n_pushes", [2, 4, 9])  # below, at and beyond capacity (eviction)
def test_logits_equal_closed_form(weight_correction, n_pushes):
    tau, eta, M = 0.4, 3.0, 4
    stack = StackedQNet(N_IN, N_ACT, ARCH, capacity=M)
    nets = [make_mlp(i) for i in range(n_pushes)]
    for net in nets:
        update = policy_update(stack.weights, tau=tau, eta=eta, memory_size=M, weight_correction=weight_correction)
        expected_weights = apply_to_weights(stack.weights, update)
        stack.apply_policy_update(update, net)
        assert th.allclose(stack.weights, expected_weights)
    x = th.randn(7, N_IN)
    with th.no_grad():
        expected = closed_form_logits(nets, x, tau, eta, M, weight_correction)
        assert th.allclose(stack(x), expected, atol=1e-5)


def test_full_stack_of_one_q_gives_soft_optimal_logits():
    """Weights of a full weight-corrected stack sum to 1/tau: equal stored Q's give xi = Q / tau."""
    tau, eta, M = 0.25, 10.0, 5
    stack = StackedQNet(N_IN, N_ACT, ARCH, capacity=M)
    net = make_mlp(0)
    for _ in range(M):
        stack.apply_policy_update(policy_update(stack.weights, tau=tau, eta=eta, memory_size=M), net)
    x = th.randn(3, N_IN)
    with th.no_grad():
        assert th.allclose(stack(x), net(x) / tau, atol=1e-4)


def test_state_dict_restores_the_whole_stack():
    stack = StackedQNet(N_IN, N_ACT, ARCH, capacity=3)
    for i in range(5):
        stack.push(make_mlp(i), weight=0.1 * i)
    clone = StackedQNet(N_IN, N_ACT, ARCH, capacity=3)
    clone.load_state_dict(stack.state_dict())
    assert len(clone) == 3 and clone.slot_order() == stack.slot_order()
    x = th.randn(4, N_IN)
    assert th.equal(clone(x), stack(x))
    assert clone.push(make_mlp(9)) == stack.push(make_mlp(9))


def test_push_rejects_another_architecture():
    stack = StackedQNet(N_IN, N_ACT, ARCH, capacity=2)
    with pytest.raises(ValueError, match="layer"):
        stack.push(nn.Sequential(nn.Linear(N_IN, 16), nn.ReLU(), nn.Linear(16, 8), nn.ReLU(), nn.Linear(8, N_ACT)))
    with pytest.raises(ValueError, match="capacity=0 is invalid"):
        StackedQNet(N_IN, N_ACT, ARCH, capacity=0)


def test_stack_memory_is_its_raw_weight_bytes():
    stack = StackedQNet(11, 7, [256, 256], capacity=10)
    raw = 10 * 4 * (11 * 256 + 256 + 256 * 256 + 256 + 256 * 7 + 7)
    stored = sum(t.numel() * t.element_size() for t in stack.buffers())
    assert raw <= stored <= 1.01 * raw


def test_state_dict_of_another_layout_fails_to_load():
    """A file without the layout version (the first, nn.Linear layout) or with another one is refused."""
    stack = StackedQNet(N_IN, N_ACT, ARCH, capacity=2)
    state = stack.state_dict()
    old = {k: v for k, v in state.items() if k != "layout_version"}
    with pytest.raises(RuntimeError, match="layout_version"):
        StackedQNet(N_IN, N_ACT, ARCH, capacity=2).load_state_dict(old)
    state["layout_version"] = th.tensor(1)
    with pytest.raises(ValueError, match="layout_version 1"):
        StackedQNet(N_IN, N_ACT, ARCH, capacity=2).load_state_dict(state)


def test_weights_are_stored_input_major():
    """``weight_i[slot]`` is the pushed layer's ``nn.Linear.weight`` transposed: ``(in, out)``."""
    stack = StackedQNet(N_IN, N_ACT, ARCH, capacity=2)
    net = make_mlp(3)
    slot = stack.push(net)
    for i, lin in enumerate(m for m in net if isinstance(m, nn.Linear)):
        w, b = stack.layer(i)
        assert th.equal(w[slot], lin.weight.T) and th.equal(b[slot], lin.bias)


# -- every layout, over the template networks (tests/templates.py) ------------------------------------
def close(a: th.Tensor, b: th.Tensor) -> bool:
    """Equal up to float32 rounding (a vmapped convolution sums in another order than a single one)."""
    return th.allclose(a, b, rtol=1e-5, atol=1e-6 * max(1.0, float(b.abs().max())))


def pushed_critics(policy, n: int, stack=None, weights=None):
    """Push ``n`` random critics (eval-mode copies returned, oldest first) on ``stack`` (the actor)."""
    stack = policy.actor if stack is None else stack
    critics = []
    for k in range(n):
        randomize(policy, seed=100 + k)
        stack.push(policy.q_net, 1.0 if weights is None else weights[k])
        critics.append(copy.deepcopy(policy.q_net).eval())
    return critics


def test_layout_follows_the_critic(template):
    """MLP critics on a parameter-free extractor keep the MLP layout (native kernel); others store whole networks."""
    policy = template.make_policy()
    expected = StackedQNet if template.name == "mlp" else StackedModule
    assert type(policy.actor) is expected and type(policy.q_net_targets) is expected
    assert policy.q_net_targets.capacity == 2 and policy.actor.capacity == 3


@pytest.mark.parametrize("n_pushes", [2, 3, 7])  # below, at and beyond capacity (eviction)
def test_q_values_equal_the_pushed_networks_in_ring_order(template, n_pushes):
    policy = template.make_policy(memory_size=3)
    critics = pushed_critics(policy, n_pushes, weights=[float(k) for k in range(n_pushes)])
    kept = critics[-3:]
    obs = template.sample_obs(policy, 6)
    with th.no_grad():
        q = policy.actor.q_values(policy.features(obs))
        assert q.shape == (len(kept), 6, 3) and len(policy.actor) == len(kept)
        assert policy.actor.weights.tolist() == [float(k) for k in range(n_pushes)][-3:]
        for j, critic in enumerate(kept):
            assert close(q[j], critic(obs)), j
            slot = policy.actor.slot_order()[j]
            assert close(policy.actor.slot_q_values(slot, policy.features(obs)), critic(obs))
        assert close(policy.actor(policy.features(obs)), th.einsum("m,mba->ba", policy.actor.weights, q))


@pytest.mark.parametrize("weight_correction", [True, False])
def test_logits_equal_closed_form_for_every_layout(template, weight_correction):
    tau, eta, M = 0.4, 3.0, 3
    policy = template.make_policy(memory_size=M)
    critics = []
    for k in range(5):
        update = policy_update(
            policy.actor.weights, tau=tau, eta=eta, memory_size=M, weight_correction=weight_correction
        )
        randomize(policy, seed=k)
        policy.actor.apply_policy_update(update, policy.q_net)
        critics.append(copy.deepcopy(policy.q_net).eval())
    obs = template.sample_obs(policy, 4)
    alpha, beta = mirror_descent_coefficients(tau, eta)
    with th.no_grad():
        total = sum(beta**i * net(obs) for i, net in enumerate(reversed(critics[-M:])))
        expected = (alpha / (1 - beta**M) if weight_correction else alpha) * total
        assert close(policy.logits(obs), expected)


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
        q1, q2 = (policy.actor.q_values(policy.features(obs))[0] for _ in range(2))
        assert th.equal(q1, q2)  # no dropout
        assert close(q1, stored(obs)) and q1.abs().max() > 0.1
        batch_norm = next(m for m in stored.modules() if isinstance(m, nn.BatchNorm1d))
        assert int(batch_norm.num_batches_tracked) == 1
        assert not close(q1, policy.q_net.eval()(obs))  # the online critic's statistics moved on


def test_module_stack_holds_every_parameter_and_buffer():
    policy = TEMPLATES["batchnorm"].make_policy()
    stored = {k for k in policy.actor.state_dict() if k.startswith("slot__")}
    expected = {"slot__" + k.replace(".", "__") for k in policy.q_net.state_dict()}
    assert stored == expected and any("running_var" in k for k in stored)


def test_state_dict_restores_the_whole_stack_for_every_layout(template):
    policy = template.make_policy(memory_size=3)
    pushed_critics(policy, 5, weights=[0.1 * k for k in range(5)])
    clone = template.make_policy(memory_size=3, seed=1).actor
    clone.load_state_dict(policy.actor.state_dict())
    assert len(clone) == 3 and clone.slot_order() == policy.actor.slot_order()
    obs = template.sample_obs(policy, 4)
    with th.no_grad():
        assert th.equal(clone(policy.features(obs)), policy.actor(policy.features(obs)))
    assert clone.push(policy.q_net) == policy.actor.push(policy.q_net)


def test_push_writes_in_place_for_every_layout(template):
    policy = template.make_policy(memory_size=2)
    ptrs = [t.data_ptr() for t in policy.actor.buffers()]
    pushed_critics(policy, 3)
    assert [t.data_ptr() for t in policy.actor.buffers()] == ptrs


def test_stack_memory_is_the_raw_bytes_of_its_networks(template):
    """Stack bytes / raw bytes (parameters and buffers) of M networks <= 1.1 (issue 11)."""
    M = 20
    policy = template.make_policy(memory_size=M)
    stored = policy.actor if isinstance(policy.actor, StackedModule) else policy.q_net.q_net
    raw = M * sum(t.numel() * t.element_size() for t in itertools.chain(stored.parameters(), stored.buffers()))
    if isinstance(policy.actor, StackedModule):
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
    pushed_critics(policy, 1, stack=template.make_policy(memory_size=3).actor)  # another stack, unaffected
    with pytest.raises(ValueError, match=message):
        policy.actor.load_state_dict({**before, **{k: state[k] for k in ("count", "pos")}})
    assert len(policy.actor) == 2 and all(th.equal(v, before[k]) for k, v in policy.actor.state_dict().items())


def test_state_dict_of_another_layout_version_fails_to_load(template):
    policy = template.make_policy()
    state = policy.actor.state_dict()
    state["layout_version"] = th.tensor(1)
    with pytest.raises(ValueError, match="layout_version 1"):
        policy.actor.load_state_dict(state)


def test_mlp_and_module_stacks_refuse_each_others_state():
    mlp, module = TEMPLATES["mlp"].make_policy().actor, TEMPLATES["batchnorm"].make_policy().actor
    with pytest.raises(ValueError, match="layout_version"):
        module.load_state_dict(mlp.state_dict())
    with pytest.raises(ValueError, match="layout_version"):
        mlp.load_state_dict(module.state_dict())


def test_module_stack_rejects_a_network_of_another_architecture():
    policy = TEMPLATES["cnn"].make_policy()
    other = TEMPLATES["cnn"].make_policy().q_net
    other.q_net[-1] = nn.Linear(other.q_net[-1].in_features, 5)
    with pytest.raises(ValueError, match="shape"):
        policy.actor.push(other)
    with pytest.raises(ValueError, match="missing"):
        policy.actor.push(TEMPLATES["batchnorm"].make_policy().q_net)
    assert len(policy.actor) == 0


# -- the direct (no-vmap) evaluation of conv-body + MLP-head stacks ---------------------------------------
def test_conv_stacks_run_without_vmap_and_agree_with_it(template):
    """NatureCNN and MinAtarCNN critics run by their ConvMLPPlan, with vmap's results (to float32 rounding),
    on small batches (the patch product) and large ones (one convolution with every slot's filters)."""
    policy = template.make_policy(memory_size=3)
    stack = policy.actor
    assert getattr(stack, "direct", False) == (template.name in ("cnn", "minatar"))
    if not getattr(stack, "direct", False):
        return
    pushed_critics(policy, 3, weights=[0.5, 1.0, 2.0])
    for batch in (1, 5):
        x = policy.features(template.sample_obs(policy, batch))
        with th.no_grad():
            direct_q, direct_logits = stack.q_values(x), stack(x)
            stack.im2col_limit = 0  # the large-batch branch
            conv_q = stack.q_values(x)
            stack.im2col_limit, stack.direct = StackedModule.im2col_limit, False
            vmap_q, vmap_logits = stack.q_values(x), stack(x)
            stack.direct = True
        scale = float(vmap_q.abs().max())
        assert scale > 0
        th.testing.assert_close(direct_q, vmap_q, rtol=1e-5, atol=1e-5 * scale)
        th.testing.assert_close(conv_q, vmap_q, rtol=1e-5, atol=1e-5 * scale)
        th.testing.assert_close(direct_logits, vmap_logits, rtol=1e-5, atol=1e-5 * scale)


def test_conv_plan_is_only_made_for_forwards_it_knows():
    from stable_baselines3.common.torch_layers import NatureCNN

    from staq_sb3.stacked import conv_mlp_plan

    image = spaces.Box(0, 255, (1, 36, 36), np.uint8)

    class Net(nn.Module):
        def __init__(self, extractor: nn.Module) -> None:
            super().__init__()
            self.features_extractor, self.q_net = extractor, nn.Sequential(nn.Linear(16, 3))

    plan = conv_mlp_plan(Net(NatureCNN(image, features_dim=16)))
    assert plan is not None and len(plan.convs) == 3 and len(plan.linears) == 2 and not plan.channels_last
    assert [c.stride for c in plan.convs] == [(4, 4), (2, 2), (1, 1)]

    class OwnForward(NatureCNN):  # a subclass may change forward(): not ours to reorder
        def forward(self, observations: th.Tensor) -> th.Tensor:
            return super().forward(observations) * 2

    assert conv_mlp_plan(Net(OwnForward(image, features_dim=16))) is None
    grouped = NatureCNN(spaces.Box(0, 255, (2, 36, 36), np.uint8), features_dim=16)
    grouped.cnn[0] = nn.Conv2d(2, 32, 8, stride=4, groups=2)
    assert conv_mlp_plan(Net(grouped)) is None
    with_norm = NatureCNN(image, features_dim=16)
    with_norm.cnn[1] = nn.BatchNorm2d(32)  # an activation slot holding state
    assert conv_mlp_plan(Net(with_norm)) is None
