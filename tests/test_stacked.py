import pytest
import torch as th
from torch import nn

from staq_sb3.epmd import apply_to_weights, mirror_descent_coefficients, policy_update
from staq_sb3.stacked import StackedQNet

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
    with pytest.raises(ValueError, match="capacity"):
        StackedQNet(N_IN, N_ACT, ARCH, capacity=0)


def test_stack_memory_is_its_raw_weight_bytes():
    stack = StackedQNet(11, 7, [256, 256], capacity=10)
    raw = 10 * 4 * (11 * 256 + 256 + 256 * 256 + 256 + 256 * 7 + 7)
    stored = sum(t.numel() * t.element_size() for t in stack.buffers())
    assert raw <= stored <= 1.01 * raw


def test_state_dict_of_another_layout_fails_to_load():
    """A file without the layout version (session-1 nn.Linear layout) or with another one is refused."""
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
