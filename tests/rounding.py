"""Tolerances from float32 rounding, for tests that compare float32 evaluations of the same network outputs.

A float32 dot product of ``n`` terms (any summation order, FMA or not, blocked as BLAS does) is within
``gamma(n) * sum |a_i b_i|`` of the exact one, ``gamma(n) = n u / (1 - n u)``, ``u = 2**-24`` (Higham,
*Accuracy and Stability of Numerical Algorithms*, Sec. 3.1). So every linear or convolution layer ``l`` of a
network adds a local error of at most ``e_l = gamma(n_l + 1) * (|W_l| |h_{l-1}| + |b_l|)`` (``n_l`` its fan-in),
and a normalisation layer ``4 u |z_l|``; to first order the output moves by ``sum_l J_l e_l``, ``J_l`` the
Jacobian of the output in the layer's output. :func:`forward_bound` computes ``sum_l |J_l| e_l`` in float64,
with the network's own activations and masks (autograd), entry by entry: a bound that holds on any CPU,
whatever kernels it picks, and is tight enough that a wrong weight, slot or layer is far above it
(``tests/test_stacked.py::test_the_rounding_bound_catches_a_real_error``).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from torch import nn

from staq_sb3.stacked import QStack

U = 2.0**-24
"""The unit roundoff of float32."""


def gamma(n: int) -> float:
    return n * U / (1 - n * U)


def _float64(x: th.Tensor | Mapping[str, th.Tensor]) -> th.Tensor | dict[str, th.Tensor]:
    if isinstance(x, Mapping):
        return {k: v.double() for k, v in x.items()}
    return x.double()


class _KinkThrough(th.autograd.Function):
    """A ReLU-family activation whose derivative is 1 where its input is near the kink: there, rounding may put
    the float32 input on the other side, and the error passes through (the activation is 1-Lipschitz)."""

    @staticmethod
    def forward(ctx: Any, z: th.Tensor, out: th.Tensor, near: th.Tensor) -> th.Tensor:
        ctx.save_for_backward(z, near)
        return out.detach().clone()

    @staticmethod
    def backward(ctx: Any, grad: th.Tensor) -> tuple[th.Tensor, None, None]:
        z, near = ctx.saved_tensors
        return grad * ((z > 0) | near).to(grad.dtype), None, None


KINK_MARGIN = 1e-4
"""Inputs of a ReLU within this fraction of the largest one of their layer count as near the kink (the float32
error at a layer's input is ~1e-6 of its scale in these tests: a margin 100 times that)."""


def forward_bound(net: nn.Module, x: th.Tensor | Mapping[str, th.Tensor]) -> th.Tensor:
    """How far a float32 evaluation of ``net(x)`` ``(batch, n_out)`` can be from the exact value, entry by entry
    (first order in ``u``; see the module docstring). ``x`` is what ``net`` takes (a tensor or a dict of them)."""
    net = copy.deepcopy(net).double().eval().requires_grad_(False)
    local: list[tuple[th.Tensor, th.Tensor]] = []  # (a layer's output, its local error bound)

    def hook(module: nn.Module, inputs: tuple[th.Tensor, ...], out: th.Tensor) -> th.Tensor:
        (h,) = inputs
        if isinstance(module, nn.Linear):
            n = module.in_features + 1
            mag = F.linear(h.detach().abs(), module.weight.abs(), None if module.bias is None else module.bias.abs())
        elif isinstance(module, nn.modules.conv._ConvNd):
            n = module.in_channels // module.groups * int(np.prod(module.kernel_size)) + 1
            bias = None if module.bias is None else module.bias.abs()
            mag = module._conv_forward(h.detach().abs(), module.weight.abs(), bias)
        else:  # a normalisation layer: a few elementwise operations
            n, mag = 4, out.detach().abs()
        local.append((out, gamma(n) * mag))  # the output is differentiated in this layer's output
        return out

    def kink(module: nn.Module, inputs: tuple[th.Tensor, ...], out: th.Tensor) -> th.Tensor:
        (z,) = inputs
        near = z.detach().abs() <= KINK_MARGIN * z.detach().abs().amax()
        return _KinkThrough.apply(z, out, near)

    kinds = (nn.Linear, nn.modules.conv._ConvNd, nn.modules.batchnorm._BatchNorm, nn.LayerNorm, nn.GroupNorm)
    handles = [m.register_forward_hook(hook) for m in net.modules() if isinstance(m, kinds)]
    relus = (nn.ReLU, nn.LeakyReLU, nn.RReLU, nn.ReLU6)
    handles += [m.register_forward_hook(kink) for m in net.modules() if isinstance(m, relus)]
    try:
        with th.enable_grad():
            x64 = _float64(x)
            for t in x64.values() if isinstance(x64, dict) else [x64]:
                t.requires_grad_(True)  # so that every layer's output is in the graph
            out = net(x64)
            bound = th.zeros_like(out)
            for a in range(out.shape[1]):
                grads = th.autograd.grad(out[:, a].sum(), [z for z, _ in local], retain_graph=True)
                for (_, e), g in zip(local, grads, strict=True):
                    bound[:, a] += (g.abs() * e).flatten(1).sum(dim=1)
    finally:
        for handle in handles:
            handle.remove()
    return bound.detach()


@th.no_grad()
def slot_networks(stack: QStack, template: nn.Module) -> list[nn.Module]:
    """The stack's stored networks, oldest first, as float64 copies of ``template`` (the stack's own layout
    undone: ``nn.Linear`` weights transposed back)."""
    linear = {f"{name}.weight" for name, m in template.named_modules() if isinstance(m, nn.Linear)}
    nets = []
    for slot in stack.slot_order():
        net = copy.deepcopy(template).double().eval()
        stored = stack.stored(slice(slot, slot + 1))
        own = dict(net.named_parameters()) | dict(net.named_buffers())
        for name, t in stored.items():
            value = t[0].T if name in linear else t[0]
            own[name].copy_(value.to(own[name].dtype))
        nets.append(net)
    return nets


@th.no_grad()
def stack_reference(stack: QStack, template: nn.Module, x: th.Tensor | Mapping[str, th.Tensor]):
    """``(q, xi, q_bound, xi_bound)``: the stored networks' Q-values ``(len, batch, n_actions)`` and the logits,
    computed in float64 from the stored tensors, and how far float32 evaluations of them can be."""
    nets = slot_networks(stack, template)
    q = th.stack([net(_float64(x)) for net in nets])
    q_bound = th.stack([forward_bound(net, x) for net in nets])
    w = stack.weights.double()
    xi = th.einsum("m,mba->ba", w, q)
    # the weighted sum: each term's error, scaled, and the sum's own rounding over len + 1 terms
    xi_bound = th.einsum("m,mba->ba", w.abs(), q_bound) + gamma(len(nets) + 1) * th.einsum(
        "m,mba->ba", w.abs(), q.abs()
    )
    return q, xi, q_bound, xi_bound


def assert_within(actual: th.Tensor, expected: th.Tensor, bound: th.Tensor, what: str = "") -> None:
    """``|actual - expected| <= bound`` entry by entry (``expected`` and ``bound`` in float64), with the worst entry."""
    error = (actual.double() - expected.double()).abs()
    excess = error - bound.double()
    worst = int(excess.argmax())
    assert bool((excess <= 0).all()), (
        f"{what}: error {float(error.flatten()[worst]):.3g} above the float32 rounding bound "
        f"{float(bound.flatten()[worst]):.3g} (entry {worst}, value {float(expected.flatten()[worst]):.4g})"
    )
