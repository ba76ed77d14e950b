"""The stacked Q-network: StaQ's actor (SPEC Sec. 3).

Up to ``M`` frozen MLPs of one architecture, stored as one tensor per layer with a leading slot
dimension, evaluated together with batched matrix products. It is a ring buffer: a push writes one
slot in place and, once full, overwrites the oldest.
"""

from __future__ import annotations

import itertools

import torch as th
from torch import nn

from staq_sb3 import kernels
from staq_sb3.epmd import PolicyUpdate

LAYOUT_VERSION = 2
"""Saved with the stack as the ``layout_version`` buffer. 2: ``weight_i`` is ``(slot, in, out)`` (``h @ W``)."""


def linear_layers(q_net: nn.Module) -> list[nn.Linear]:
    """The ``nn.Linear`` layers of an MLP Q-network, input to output."""
    return [m for m in q_net.modules() if isinstance(m, nn.Linear)]


class StackedQNet(nn.Module):
    """A ring buffer of up to ``capacity`` MLP Q-networks with scalar weights.

    Layer ``i`` of every slot lives in ``weight_i`` of shape ``(capacity, in_i, out_i)`` (layer output
    ``h @ W + b``: the transpose of ``nn.Linear.weight``, each slot's matrix contiguous, the layout the
    acting kernel streams) and ``bias_i`` of shape ``(capacity, out_i)``. The slot weights ``w_j``, the
    write position and the count are buffers too: ``state_dict()`` holds the whole stack (with a
    ``layout_version``, so a file of another layout fails to load) and ``.to(device)`` moves it.

    :param n_inputs: size of the (flattened) input.
    :param n_actions: number of actions (output size).
    :param net_arch: hidden layer sizes, e.g. ``[256, 256]``.
    :param capacity: ``M``, the maximum number of stored networks.
    :param activation_fn: activation between layers (as in the critic).
    """

    small_batch = 16
    """Batches up to this size take the native acting kernel on CPU (:mod:`staq_sb3.kernels`)."""

    def __init__(
        self,
        n_inputs: int,
        n_actions: int,
        net_arch: list[int],
        capacity: int,
        activation_fn: type[nn.Module] = nn.ReLU,
    ) -> None:
        super().__init__()
        if capacity < 1:
            raise ValueError(f"capacity (memory_size) must be >= 1, got {capacity}")
        self.n_inputs = n_inputs
        self.n_actions = n_actions
        self.net_arch = list(net_arch)
        self.capacity = capacity
        self.activation = activation_fn()
        sizes = [n_inputs, *self.net_arch, n_actions]
        self.n_layers = len(sizes) - 1
        for i, (n_in, n_out) in enumerate(itertools.pairwise(sizes)):
            self.register_buffer(f"weight_{i}", th.zeros(capacity, n_in, n_out))
            self.register_buffer(f"bias_{i}", th.zeros(capacity, n_out))
        self.register_buffer("slot_weights", th.zeros(capacity))
        self.register_buffer("pos", th.zeros((), dtype=th.long))  # next slot to write
        self.register_buffer("count", th.zeros((), dtype=th.long))  # networks stored
        self.register_buffer("layout_version", th.tensor(LAYOUT_VERSION))
        # Python mirrors of pos/count, so that no step of acting reads a device scalar
        self._pos = 0
        self._count = 0

    # -- ring bookkeeping ------------------------------------------------------------------
    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        version = state_dict.get(prefix + "layout_version")
        if version is not None and int(version) != LAYOUT_VERSION:
            raise ValueError(
                f"stacked Q-network saved with layout_version {int(version)}, this code reads {LAYOUT_VERSION}"
            )
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self._pos = int(self.pos)
        self._count = int(self.count)

    def __len__(self) -> int:
        return self._count

    @property
    def full(self) -> bool:
        return self._count == self.capacity

    def slot_order(self) -> list[int]:
        """Slot indices from the oldest to the newest stored network."""
        if not self.full:
            return list(range(self._count))
        return [(self._pos + i) % self.capacity for i in range(self.capacity)]

    @property
    def oldest_slot(self) -> int:
        if self._count == 0:
            raise IndexError("the stack is empty")
        return self._pos if self.full else 0

    @property
    def weights(self) -> th.Tensor:
        """Slot weights ``w_j``, shape ``(len,)``, ordered oldest to newest."""
        return self.slot_weights[self.slot_order()]

    def layer(self, i: int) -> tuple[th.Tensor, th.Tensor]:
        return getattr(self, f"weight_{i}"), getattr(self, f"bias_{i}")

    # -- updates ---------------------------------------------------------------------------
    @th.no_grad()
    def push(self, q_net: nn.Module, weight: float = 1.0) -> int:
        """Copy ``q_net``'s weights into the next slot (overwriting the oldest once full).

        :param q_net: an MLP with this stack's architecture (its ``nn.Linear`` layers are copied).
        :param weight: the slot weight of the pushed network.
        :return: the slot written.
        """
        layers = linear_layers(q_net)
        if len(layers) != self.n_layers:
            raise ValueError(f"q_net has {len(layers)} linear layers, the stack expects {self.n_layers}")
        slot = self._pos
        for i, lin in enumerate(layers):
            w, b = self.layer(i)
            if lin.weight.shape != w.shape[2:0:-1]:
                raise ValueError(
                    f"layer {i} of q_net has shape {tuple(lin.weight.shape)}, expected {tuple(w.shape[2:0:-1])}"
                )
            w[slot].copy_(lin.weight.T)
            b[slot].copy_(lin.bias)
        self.slot_weights[slot] = weight
        self._pos = (slot + 1) % self.capacity
        self._count = min(self._count + 1, self.capacity)
        self.pos.fill_(self._pos)
        self.count.fill_(self._count)
        return slot

    @th.no_grad()
    def apply_policy_update(self, update: PolicyUpdate, q_net: nn.Module) -> int:
        """Apply one EPMD step (:func:`staq_sb3.epmd.policy_update`): scale every weight, push ``q_net``.

        The evicted network, if any, is the oldest slot, which the push overwrites.
        """
        if update.evicts != self.full:
            raise ValueError("the update was computed for a stack of another length")
        self.slot_weights.mul_(update.scale)
        return self.push(q_net, update.new_weight)

    # -- evaluation ------------------------------------------------------------------------
    def _hidden(self, x: th.Tensor, slots: slice) -> th.Tensor:
        """Run the networks of ``slots`` on ``x`` ``(batch, n_inputs)``; returns ``(n_slots, batch, n_actions)``.

        Every layer is a batched product ``h_j @ W_j + b_j`` (the first one broadcasts the shared input).
        On CPU, batches up to :attr:`small_batch` take the native kernel, which streams each slot's
        weights once (acting is memory-bandwidth bound): with ReLU, all layers in one call, else one
        call per layer; elsewhere ``torch.baddbmm``.
        """
        layers = [(w[slots], b[slots]) for w, b in map(self.layer, range(self.n_layers))]
        h = x.flatten(1)
        native = 0 < h.shape[0] <= self.small_batch and kernels.supports(h, *(w for w, _ in layers))
        if native and isinstance(self.activation, nn.ReLU):
            return kernels.stack_mlp(h, layers, relu=True)
        h = h.unsqueeze(0)  # (1, batch, in): broadcast over the slots
        for i, (w, b) in enumerate(layers):
            if i > 0:
                h = self.activation(h)
            h = h.expand(w.shape[0], -1, -1)
            h = kernels.stack_linear(h, w, b) if native else th.baddbmm(b.unsqueeze(1), h, w)
        return h

    def q_values(self, x: th.Tensor) -> th.Tensor:
        """Per-network Q-values ``(len, batch, n_actions)``, ordered oldest to newest."""
        if self._count == 0:
            return x.new_zeros(0, x.shape[0], self.n_actions)
        q = self._hidden(x, slice(0, self._count))
        return q[self.slot_order()] if self.full else q

    def slot_q_values(self, slot: int, x: th.Tensor) -> th.Tensor:
        """Q-values of the network stored in ``slot``, ``(batch, n_actions)``."""
        return self._hidden(x, slice(slot, slot + 1))[0]

    def forward(self, x: th.Tensor) -> th.Tensor:
        """Logits ``xi(s) = sum_j w_j Q_j(s)``, shape ``(batch, n_actions)``; zeros for an empty stack."""
        if self._count == 0:
            return x.new_zeros(x.shape[0], self.n_actions)
        q = self._hidden(x, slice(0, self._count))
        return th.einsum("m,mba->ba", self.slot_weights[: self._count], q)

    def extra_repr(self) -> str:
        return f"n_inputs={self.n_inputs}, n_actions={self.n_actions}, net_arch={self.net_arch}, capacity={self.capacity}, len={len(self)}"
