"""The stacked Q-network: StaQ's actor (SPEC Sec. 3).

Up to ``M`` frozen Q-networks of one architecture, evaluated together. One ring (:class:`QStack`: the
slot weights ``w_j``, the write position, push, eviction of the oldest, ``q_values`` and the logits
``xi = sum_j w_j Q_j``) over two storage layouts:

- :class:`StackedQNet`: plain MLPs on flat features, one ``(slot, in, out)`` tensor per layer,
  evaluated with batched matrix products (and the native acting kernel on CPU);
- :class:`StackedModule`: whole networks of any architecture (a features extractor with its convolutions,
  BatchNorm, ... and a head), every parameter and buffer stored with a leading slot dimension and
  evaluated in one vectorised pass (``torch.func.vmap`` of ``functional_call`` on a template module).

:func:`make_stack` picks the layout for a template network.
"""

from __future__ import annotations

import copy
import itertools
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from typing import ClassVar

import torch as th
import torch.nn.functional as F
from stable_baselines3.common.torch_layers import NatureCNN
from torch import nn
from torch.func import functional_call, vmap

from staq_sb3 import kernels
from staq_sb3.epmd import PolicyUpdate
from staq_sb3.torch_layers import MinAtarCNN

LAYOUT_VERSION = 2
"""Saved with an MLP stack as the ``layout_version`` buffer. 2: ``weight_i`` is ``(slot, in, out)`` (``h @ W``)."""

MODULE_LAYOUT_VERSION = 3
"""Saved with a :class:`StackedModule` as ``layout_version``: every parameter and buffer ``(slot, *shape)``."""

StackInput = th.Tensor | dict[str, th.Tensor]


def linear_layers(q_net: nn.Module) -> list[nn.Linear]:
    """The ``nn.Linear`` layers of an MLP Q-network, input to output."""
    return [m for m in q_net.modules() if isinstance(m, nn.Linear)]


def batch_size_of(x: StackInput) -> int:
    """Number of observations in a batch (a tensor, or a dict of tensors for Dict spaces)."""
    return next(iter(x.values())).shape[0] if isinstance(x, Mapping) else x.shape[0]


def _any_tensor(x: StackInput) -> th.Tensor:
    return next(iter(x.values())) if isinstance(x, Mapping) else x


class QStack(nn.Module):
    """A ring buffer of up to ``capacity`` frozen Q-networks with scalar weights ``w_j``.

    The layout (how the networks are stored and run) is a subclass's: it writes a slot
    (:meth:`_write_slot`) and evaluates a contiguous range of slots (:meth:`_hidden`). The ring itself
    lives here: the slot weights, the write position and the count are buffers, so ``state_dict()``
    holds the whole stack (with a ``layout_version``: a file of another layout fails to load, and a
    ``count`` or ``pos`` out of range is refused) and ``.to(device)`` moves it.

    :param n_actions: number of actions (output size).
    :param capacity: ``M``, the maximum number of stored networks.
    """

    LAYOUT: ClassVar[int]

    def __init__(self, n_actions: int, capacity: int) -> None:
        super().__init__()
        if isinstance(capacity, bool) or not isinstance(capacity, numbers.Integral) or capacity < 1:
            raise ValueError(f"capacity={capacity!r} is invalid: expected an integer >= 1 (memory_size)")
        self.n_actions = int(n_actions)
        self.capacity = int(capacity)
        self.register_buffer("slot_weights", th.zeros(capacity))
        self.register_buffer("pos", th.zeros((), dtype=th.long))  # next slot to write
        self.register_buffer("count", th.zeros((), dtype=th.long))  # networks stored
        self.register_buffer("layout_version", th.tensor(self.LAYOUT))
        # Python mirrors of pos/count, so that no step of acting reads a device scalar
        self._pos = 0
        self._count = 0

    # -- the layout's part -----------------------------------------------------------------
    def _write_slot(self, slot: int, q_net: nn.Module) -> None:
        """Copy ``q_net`` into ``slot`` (validating its architecture)."""
        raise NotImplementedError

    def _hidden(self, x: StackInput, slots: slice) -> th.Tensor:
        """Q-values of the networks in ``slots`` on the batch ``x``: ``(n_slots, batch, n_actions)``."""
        raise NotImplementedError

    # -- ring bookkeeping ------------------------------------------------------------------
    def check_state_dict(self, state_dict: Mapping[str, th.Tensor], prefix: str = "") -> None:
        """Refuse (``ValueError``) a state dict of another layout or with ``count`` / ``pos`` out of range.

        Called by ``load_state_dict`` before anything is copied, and by a parent module (the policy) before
        it loads any of its children, so that a refused file changes nothing.
        """
        version = state_dict.get(prefix + "layout_version")
        if version is not None and int(version) != self.LAYOUT:
            raise ValueError(
                f"stacked Q-network saved with layout_version {int(version)}, this code reads {self.LAYOUT}"
            )
        count, pos = state_dict.get(prefix + "count"), state_dict.get(prefix + "pos")
        if count is not None and not 0 <= int(count) <= self.capacity:
            raise ValueError(f"count={int(count)} is invalid: expected an integer in [0, capacity={self.capacity}]")
        if pos is not None and not 0 <= int(pos) < self.capacity:
            raise ValueError(f"pos={int(pos)} is invalid: expected an integer in [0, capacity={self.capacity})")
        if count is not None and pos is not None and int(count) < self.capacity and int(pos) != int(count):
            raise ValueError(
                f"pos={int(pos)} is invalid: a stack holding count={int(count)} < capacity={self.capacity} "
                f"networks writes next at pos=count"
            )

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        self.check_state_dict(state_dict, prefix)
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
    def newest_slot(self) -> int:
        if self._count == 0:
            raise IndexError("the stack is empty")
        return (self._pos - 1) % self.capacity

    @property
    def weights(self) -> th.Tensor:
        """Slot weights ``w_j``, shape ``(len,)``, ordered oldest to newest."""
        return self.slot_weights[self.slot_order()]

    # -- updates ---------------------------------------------------------------------------
    @th.no_grad()
    def push(self, q_net: nn.Module, weight: float = 1.0) -> int:
        """Copy ``q_net`` into the next slot (overwriting the oldest once full).

        :param q_net: a network of this stack's architecture.
        :param weight: the slot weight of the pushed network.
        :return: the slot written.
        """
        slot = self._pos
        self._write_slot(slot, q_net)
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
    def q_values(self, x: StackInput) -> th.Tensor:
        """Per-network Q-values ``(len, batch, n_actions)``, ordered oldest to newest."""
        if self._count == 0:
            return _any_tensor(x).new_zeros(0, batch_size_of(x), self.n_actions)
        q = self._hidden(x, slice(0, self._count))
        return q[self.slot_order()] if self.full else q

    def slot_q_values(self, slot: int, x: StackInput) -> th.Tensor:
        """Q-values of the network stored in ``slot``, ``(batch, n_actions)``."""
        return self._hidden(x, slice(slot, slot + 1))[0]

    def forward(self, x: StackInput) -> th.Tensor:
        """Logits ``xi(s) = sum_j w_j Q_j(s)``, shape ``(batch, n_actions)``; zeros for an empty stack."""
        if self._count == 0:
            return _any_tensor(x).new_zeros(batch_size_of(x), self.n_actions)
        q = self._hidden(x, slice(0, self._count))
        return th.einsum("m,mba->ba", self.slot_weights[: self._count], q)


class StackedQNet(QStack):
    """The MLP layout: a ring of up to ``capacity`` MLP Q-networks on flat features.

    Layer ``i`` of every slot lives in ``weight_i`` of shape ``(capacity, in_i, out_i)`` (layer output
    ``h @ W + b``: the transpose of ``nn.Linear.weight``, each slot's matrix contiguous, the layout the
    acting kernel streams) and ``bias_i`` of shape ``(capacity, out_i)``.

    :param n_inputs: size of the (flattened) input.
    :param n_actions: number of actions (output size).
    :param net_arch: hidden layer sizes, e.g. ``[256, 256]``.
    :param capacity: ``M``, the maximum number of stored networks.
    :param activation_fn: activation between layers (as in the critic).
    """

    LAYOUT = LAYOUT_VERSION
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
        super().__init__(n_actions, capacity)
        self.n_inputs = n_inputs
        self.net_arch = list(net_arch)
        self.activation = activation_fn()
        sizes = [n_inputs, *self.net_arch, n_actions]
        self.n_layers = len(sizes) - 1
        for i, (n_in, n_out) in enumerate(itertools.pairwise(sizes)):
            self.register_buffer(f"weight_{i}", th.zeros(capacity, n_in, n_out))
            self.register_buffer(f"bias_{i}", th.zeros(capacity, n_out))

    def layer(self, i: int) -> tuple[th.Tensor, th.Tensor]:
        return getattr(self, f"weight_{i}"), getattr(self, f"bias_{i}")

    def _write_slot(self, slot: int, q_net: nn.Module) -> None:
        """Copy ``q_net``'s ``nn.Linear`` layers (an MLP of this stack's architecture) into ``slot``."""
        layers = linear_layers(q_net)
        if len(layers) != self.n_layers:
            raise ValueError(f"q_net has {len(layers)} linear layers, the stack expects {self.n_layers}")
        for i, lin in enumerate(layers):
            w, _ = self.layer(i)
            if lin.weight.shape != w.shape[2:0:-1]:
                raise ValueError(
                    f"layer {i} of q_net has shape {tuple(lin.weight.shape)}, expected {tuple(w.shape[2:0:-1])}"
                )
        for i, lin in enumerate(layers):
            w, b = self.layer(i)
            w[slot].copy_(lin.weight.T)
            b[slot].copy_(lin.bias)

    def _hidden(self, x: th.Tensor, slots: slice) -> th.Tensor:  # type: ignore[override]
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

    def extra_repr(self) -> str:
        return f"n_inputs={self.n_inputs}, n_actions={self.n_actions}, net_arch={self.net_arch}, capacity={self.capacity}, len={len(self)}"


def _slot_name(name: str) -> str:
    return "slot__" + name.replace(".", "__")


@dataclass(frozen=True)
class _Layer:
    """A convolution or linear layer of a :class:`ConvMLPPlan`: its parameters' names, then the activation."""

    weight: str
    bias: str
    activation: nn.Module | None
    stride: tuple[int, ...] = (1, 1)
    padding: tuple[int, ...] = (0, 0)


@dataclass(frozen=True)
class ConvMLPPlan:
    """How to run a stack of conv-body + MLP-head networks without ``vmap``: convolutions, then linear layers.

    :param channels_last: the observation is ``(batch, H, W, C)`` and is permuted first (``MinAtarCNN``)
    :param convs: the body's ``Conv2d`` layers, input to output, each followed by its activation
    :param linears: the ``Linear`` layers after the flattening (the extractor's, then the head's)
    """

    channels_last: bool
    convs: tuple[_Layer, ...]
    linears: tuple[_Layer, ...]


def _stateless(module: nn.Module) -> bool:
    return not any(True for _ in itertools.chain(module.parameters(), module.buffers()))


def _activate(h: th.Tensor, activation: nn.Module | None) -> th.Tensor:
    """``activation(h)`` for a freshly computed ``h`` (ReLU in place: no second tensor of that size)."""
    if activation is None:
        return h
    return h.relu_() if type(activation) is nn.ReLU else activation(h)


def conv_mlp_plan(net: nn.Module) -> ConvMLPPlan | None:
    """A :class:`ConvMLPPlan` for ``net`` if it is a features extractor of a known forward (SB3's ``NatureCNN``,
    ``MinAtarCNN``: ``linear(cnn(x))``) followed by a ``q_net`` MLP head, with plain convolutions (no groups,
    dilation or padding mode) and parameter-free activations; else None (the networks run with ``vmap``)."""
    extractor, head = getattr(net, "features_extractor", None), getattr(net, "q_net", None)
    if type(extractor) not in (NatureCNN, MinAtarCNN) or not isinstance(head, nn.Sequential):
        return None
    if any(True for _ in net.buffers()):
        return None
    cnn, linear = list(extractor.cnn), [*extractor.linear, *head]
    if not cnn or type(cnn[-1]) is not nn.Flatten or len(cnn) % 2 != 1 or len(linear) % 2 != 1:
        return None
    convs = []
    for i in range(0, len(cnn) - 1, 2):
        conv, act = cnn[i], cnn[i + 1]
        plain = type(conv) is nn.Conv2d and conv.groups == 1 and conv.dilation == (1, 1)
        if not plain or conv.padding_mode != "zeros" or conv.bias is None or isinstance(conv.padding, str):
            return None
        if not _stateless(act):
            return None
        prefix = f"features_extractor.cnn.{i}"
        convs.append(_Layer(f"{prefix}.weight", f"{prefix}.bias", act, tuple(conv.stride), tuple(conv.padding)))
    names = [f"features_extractor.linear.{i}" for i in range(len(extractor.linear))]
    names += [f"q_net.{i}" for i in range(len(head))]
    linears = []
    for i in range(0, len(linear), 2):
        layer, act = linear[i], (linear[i + 1] if i + 1 < len(linear) else None)
        if type(layer) is not nn.Linear or layer.bias is None or (act is not None and not _stateless(act)):
            return None
        linears.append(_Layer(f"{names[i]}.weight", f"{names[i]}.bias", act))
    return ConvMLPPlan(bool(getattr(extractor, "channels_last", False)), tuple(convs), tuple(linears))


class StackedModule(QStack):
    """The generic layout: a ring of up to ``capacity`` whole networks of any architecture.

    Every parameter and every buffer of the template (e.g. BatchNorm's running statistics and
    ``num_batches_tracked``) is stored as one buffer ``slot__<name>`` of shape ``(capacity, *shape)``; a push copies
    them all from the pushed network (matched by name). The networks are evaluated together with
    ``torch.func.vmap`` over ``functional_call`` of the template, which is kept in eval mode (stored
    networks are frozen: BatchNorm uses its running statistics, Dropout is off) and outside the module
    tree (it holds no tensors: its parameters live on the meta device).

    A conv body with an MLP head of a known forward (``NatureCNN``, ``MinAtarCNN``; :func:`conv_mlp_plan`)
    runs without ``vmap``, from the same buffers: the first convolution of every slot on the shared input is
    one matrix product over the input's patches (for small batches; one convolution with ``n_slots x C``
    output channels otherwise), the next ones are grouped convolutions (a group per slot), and the linear
    layers are batched products. Same results to float32 rounding, at a fraction of ``vmap``'s time on small
    batches (``benchmark.throughput --only conv``); :attr:`direct` = False forces ``vmap``.

    :param template: a module mapping a batch of stack inputs to Q-values ``(batch, n_actions)``; any
        module whose ``named_parameters()`` / ``named_buffers()`` have the template's names and shapes
        can be pushed.
    :param n_actions: number of actions (output size).
    :param capacity: ``M``, the maximum number of stored networks.
    :param chunk_size: at most this many (network, observation) pairs are evaluated in one vectorised
        call (bounds the activations' memory on large batches).
    """

    LAYOUT = MODULE_LAYOUT_VERSION

    def __init__(self, template: nn.Module, n_actions: int, capacity: int, chunk_size: int = 8192) -> None:
        super().__init__(n_actions, capacity)
        self.chunk_size = chunk_size
        template = copy.deepcopy(template).eval().requires_grad_(False)
        self._names: list[tuple[str, str]] = []  # (name in the network, buffer name here), parameters first
        for name, tensor in itertools.chain(template.named_parameters(), template.named_buffers()):
            self.register_buffer(_slot_name(name), tensor.new_zeros(capacity, *tensor.shape))
            self._names.append((name, _slot_name(name)))
        self._n_params = sum(1 for _ in template.named_parameters())
        self._plan = conv_mlp_plan(template)
        self.direct = self._plan is not None
        """Evaluate with the :class:`ConvMLPPlan` (when the template has one) rather than ``vmap``."""
        object.__setattr__(self, "_template", template.to("meta"))  # not a submodule: no state, no .train()

    def _sources(self, q_net: nn.Module) -> dict[str, th.Tensor]:
        return dict(itertools.chain(q_net.named_parameters(), q_net.named_buffers()))

    def _write_slot(self, slot: int, q_net: nn.Module) -> None:
        """Copy every parameter and buffer of ``q_net`` (matched by name) into ``slot``."""
        source = self._sources(q_net)
        expected = {name for name, _ in self._names}
        if set(source) != expected:
            missing, extra = sorted(expected - set(source)), sorted(set(source) - expected)
            raise ValueError(
                f"q_net's parameters and buffers differ from the stack's: missing {missing}, unexpected {extra}"
            )
        for name, key in self._names:
            stored = getattr(self, key)
            if source[name].shape != stored.shape[1:]:
                raise ValueError(
                    f"{name} of q_net has shape {tuple(source[name].shape)}, expected {tuple(stored.shape[1:])}"
                )
        for name, key in self._names:
            getattr(self, key)[slot].copy_(source[name])

    def _run(self, params: dict[str, th.Tensor], buffers: dict[str, th.Tensor], x: StackInput) -> th.Tensor:
        return functional_call(self._template, (params, buffers), (x,))

    def _hidden(self, x: StackInput, slots: slice) -> th.Tensor:
        """``vmap`` of the template over the stored networks of ``slots`` (in chunks), the input shared."""
        start, stop, _ = slots.indices(self.capacity)
        per_call = max(1, self.chunk_size // max(1, batch_size_of(x)))
        out = []
        for lo in range(start, stop, per_call):
            chunk = slice(lo, min(lo + per_call, stop))
            if self.direct and self._plan is not None and isinstance(x, th.Tensor):
                out.append(self._run_plan(self._plan, x, chunk))
                continue
            stacked = [(name, getattr(self, key)[chunk]) for name, key in self._names]
            params = dict(stacked[: self._n_params])
            buffers = dict(stacked[self._n_params :])
            out.append(vmap(self._run, in_dims=(0, 0, None))(params, buffers, x))
        return out[0] if len(out) == 1 else th.cat(out)

    im2col_limit = 1 << 22
    """The first convolution is a product over the input's patches while they hold at most this many floats."""

    def _run_plan(self, plan: ConvMLPPlan, x: th.Tensor, chunk: slice) -> th.Tensor:
        """The networks of ``chunk`` on the shared batch ``x``, by ``plan``: ``(n_slots, batch, n_actions)``."""

        def stored(name: str) -> th.Tensor:
            return getattr(self, _slot_name(name))[chunk]

        h = x.permute(0, 3, 1, 2) if plan.channels_last else x  # (batch, C, H, W)
        batch, n = h.shape[0], chunk.stop - chunk.start
        for i, conv in enumerate(plan.convs):
            w, b = stored(conv.weight), stored(conv.bias)  # (n, C_out, C_in, kh, kw), (n, C_out)
            c_out, c_in, kh, kw = w.shape[1:]
            if i > 0:  # a different input per slot: one group per slot
                h = F.conv2d(h, w.reshape(n * c_out, c_in, kh, kw), b.reshape(-1), conv.stride, conv.padding, groups=n)
            else:  # the shared input: every slot's filters are output channels of one convolution
                height = (h.shape[2] + 2 * conv.padding[0] - kh) // conv.stride[0] + 1
                width = (h.shape[3] + 2 * conv.padding[1] - kw) // conv.stride[1] + 1
                if batch * c_in * kh * kw * height * width <= self.im2col_limit:
                    patches = F.unfold(h, (kh, kw), padding=conv.padding, stride=conv.stride)  # (batch, C_in kh kw, L)
                    h = th.matmul(w.reshape(n * c_out, -1), patches).add_(b.reshape(1, -1, 1))
                    h = h.view(batch, n * c_out, height, width)
                else:
                    h = F.conv2d(h, w.reshape(n * c_out, c_in, kh, kw), b.reshape(-1), conv.stride, conv.padding)
            h = _activate(h, conv.activation)
        h = h.reshape(batch, n, -1).transpose(0, 1)  # (n, batch, C H W): each slot's flattened output
        for layer in plan.linears:
            h = th.baddbmm(stored(layer.bias).unsqueeze(1), h, stored(layer.weight).transpose(1, 2))
            h = _activate(h, layer.activation)
        return h

    def extra_repr(self) -> str:
        return f"template={type(self._template).__name__}, n_actions={self.n_actions}, capacity={self.capacity}, len={len(self)}"


def is_plain_mlp(q_net: nn.Module) -> tuple[int, list[int], type[nn.Module]] | None:
    """``(n_inputs, net_arch, activation_fn)`` if ``q_net`` is an ``nn.Sequential`` of ``nn.Linear`` layers
    separated by one parameter-free activation of one type (what SB3's ``create_mlp`` builds), else None."""
    if not isinstance(q_net, nn.Sequential) or len(q_net) == 0:
        return None
    layers, activations = list(q_net)[::2], list(q_net)[1::2]
    if len(layers) != len(activations) + 1 or not all(type(m) is nn.Linear for m in layers):
        return None
    if any(m.bias is None for m in layers) or any(list(m.parameters()) or list(m.buffers()) for m in activations):
        return None
    kinds = {type(m) for m in activations}
    if len(kinds) > 1:
        return None
    activation_fn = kinds.pop() if kinds else nn.ReLU
    if any(repr(m) != repr(activation_fn()) for m in activations):
        return None  # e.g. LeakyReLU(0.2): the MLP layout rebuilds the activation with its defaults
    return layers[0].in_features, [m.out_features for m in layers[:-1]], activation_fn


def make_stack(net: nn.Module, n_actions: int, capacity: int) -> QStack:
    """An empty stack for copies of ``net``: the MLP layout (:class:`StackedQNet`) when ``net`` is a plain
    MLP (:func:`is_plain_mlp`), else the generic one (:class:`StackedModule`)."""
    mlp = is_plain_mlp(net)
    if mlp is not None:
        n_inputs, net_arch, activation_fn = mlp
        return StackedQNet(n_inputs, n_actions, net_arch, capacity, activation_fn)
    return StackedModule(net, n_actions, capacity)
