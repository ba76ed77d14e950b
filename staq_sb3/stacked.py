"""The stacked Q-network: StaQ's actor (SPEC Sec. 3).

A :class:`QStack` is a ring of up to ``M`` frozen copies of one *template* network (the critic: its
features extractor and head, on preprocessed observations), with scalar weights ``w_j``; its forward pass
is ``xi = sum_j w_j Q_j``. Two things are kept apart:

- **storage**: every parameter and buffer of the template, under the template's own names, with a leading
  slot dimension (``slot__<name>`` buffers of shape ``(capacity, *shape)``; the weight of an ``nn.Linear``
  is kept transposed, ``(capacity, in, out)``, the layout batched products ``h @ W`` and the native acting
  kernel stream). The stack always runs its networks in eval mode: ``train()`` cannot switch it.
- **evaluation**: a strategy chosen once from the template (:func:`evaluators`), a pure function of
  (stored tensors, input) -> Q-values ``(n_slots, batch, n_actions)``:

  - :class:`MLPEvaluator`: a parameter-free extractor (``FlattenExtractor``, ``CombinedExtractor`` of vector
    spaces, ...) then an MLP head: batched products, the native kernel (:mod:`staq_sb3.kernels`) on CPU;
  - :class:`ConvMLPEvaluator`: a conv body of a known forward (``NatureCNN``, ``MinAtarCNN``) then linear
    layers, without ``vmap``;
  - :class:`VmapEvaluator`: anything else, ``torch.func.vmap`` of ``functional_call`` on the template;
  - :class:`LoopEvaluator`: what ``vmap`` cannot batch (recurrent layers, data-dependent branches), one
    ``functional_call`` per slot (:meth:`QStack.probe` picks it).

:class:`TwinTargets` is the critic's pair of hard-updated target networks, a ring of two.
"""

from __future__ import annotations

import copy
import itertools
import numbers
import threading
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch as th
import torch.nn.functional as F
from stable_baselines3.common.torch_layers import NatureCNN
from torch import nn
from torch.func import functional_call, vmap

from staq_sb3 import kernels
from staq_sb3.epmd import PolicyUpdate, policy_update
from staq_sb3.torch_layers import MinAtarCNN

LAYOUT_VERSION = 4
"""Saved with every stack as ``layout_version``: ``slot__<name>`` buffers ``(capacity, *shape)`` for every
parameter and buffer of the template, ``nn.Linear`` weights transposed. Files of layouts 2 (MLP stacks:
``weight_i`` ``(capacity, in, out)``, ``bias_i``) and 3 (whole networks, untransposed) are converted on load."""

STACK_DTYPES: dict[str, th.dtype] = {"float32": th.float32, "float16": th.float16, "bfloat16": th.bfloat16}
"""What the stored networks' floating-point tensors may be kept in (``stack_dtype``)."""

StackInput = th.Tensor | dict[str, th.Tensor]
Stored = Mapping[str, th.Tensor]
"""A network's (or several slots') tensors by template name, in the storage's layout and dtype."""


def batch_size_of(x: StackInput) -> int:
    """Number of observations in a batch (a tensor, or a dict of tensors for Dict spaces)."""
    return next(iter(x.values())).shape[0] if isinstance(x, Mapping) else x.shape[0]


def _any_tensor(x: StackInput) -> th.Tensor:
    return next(iter(x.values())) if isinstance(x, Mapping) else x


def _stateless(module: nn.Module) -> bool:
    return not any(True for _ in itertools.chain(module.parameters(), module.buffers()))


def _slot_key(name: str) -> str:
    return "slot__" + name.replace(".", "__")


HALF_PASS_BYTES = 1 << 22
"""The torch paths evaluate a half-precision stack in passes of slots whose float32 copies hold at most this many
bytes (at least one slot), converted into one reused buffer per thread (:class:`Float32Scratch`): a fresh float32
copy of a whole stack at every step (160 MB for MinAtar CNNs, M = 300) cost more in page faults than the
product itself and made a float16 stack 3x slower than a float32 one. A float32 stack is not copied."""


def available_memory() -> int | None:
    """Bytes of memory this machine can still give (``MemAvailable`` of ``/proc/meminfo``), or None where unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def check_stack_fits(capacity: int, per_network: int, dtype: str) -> None:
    """Refuse (``ValueError``, naming ``memory_size``) a stack larger than the memory available, before allocating it."""
    needed, available = capacity * per_network, available_memory()
    if available is not None and needed > available:
        raise ValueError(
            f"memory_size={capacity} is invalid: the stack would take {needed / 1e9:.3g} GB ({capacity} networks of "
            f"{per_network / 1e6:.3g} MB in {dtype}), more than the {available / 1e9:.3g} GB of memory available; "
            f"expected memory_size <= {max(1, available // max(1, per_network))} here (or a smaller network, or "
            "stack_dtype='float16' / 'bfloat16' for half the bytes)"
        )


def check_representable(name: str, tensor: th.Tensor, dtype: th.dtype) -> None:
    """Refuse (``ValueError``) a finite tensor that ``dtype`` (a half stack's) would turn inf: naming the tensor,
    its largest magnitude, the dtype and what to use instead. Nothing is written."""
    if (
        not tensor.is_floating_point()
        or not dtype.is_floating_point
        or th.finfo(dtype).max >= th.finfo(tensor.dtype).max
    ):
        return
    finite = tensor[th.isfinite(tensor)]
    if finite.numel() == 0:
        return
    largest = float(finite.abs().max())
    if largest > th.finfo(dtype).max:
        alternative = "bfloat16 (float32's range) or float32" if dtype == th.float16 else "float32"
        raise StateDictError(
            f"{name} holds {largest:.6g}, beyond {str(dtype).removeprefix('torch.')}'s largest value "
            f"{th.finfo(dtype).max:.6g}: a stack of that dtype would store inf. Use stack_dtype={alternative}, or "
            "scale the rewards down (reward_scale)"
        )


class StateDictError(ValueError, RuntimeError):
    """A state dict that does not fit a stack or a policy, refused before anything is written.

    Both a ``ValueError`` (this package's errors for bad input) and a ``RuntimeError`` (what torch's
    ``load_state_dict`` and SB3's tests expect of a strict load with missing or unexpected keys)."""


class Float32Scratch:
    """Float32 copies of half-precision weights, written pass after pass into one buffer per thread (the acting
    worker and the main thread may evaluate a stack at once), grown to the largest pass and then reused. A copy
    of the object (``copy.deepcopy``, ``pickle``) starts empty."""

    def __init__(self) -> None:
        self._local = threading.local()

    def __reduce__(self) -> tuple[type, tuple[()]]:
        return (type(self), ())

    def detached(self, t: th.Tensor) -> th.Tensor:
        """``t``, copied if it is a view of this thread's buffer (a network whose output is one of its weights),
        which the next pass overwrites."""
        buffer = getattr(self._local, "buffer", None)
        if buffer is not None and t.untyped_storage().data_ptr() == buffer.untyped_storage().data_ptr():
            return t.clone()
        return t

    def float32(self, tensors: Stored) -> Stored:
        """``tensors`` with every floating-point one not in float32 replaced by a float32 copy in the buffer
        (valid until this thread's next call)."""
        convert = [k for k, t in tensors.items() if t.is_floating_point() and t.dtype != th.float32]
        if not convert:
            return tensors
        first = tensors[convert[0]]
        size = sum(tensors[k].numel() for k in convert)
        buffer = getattr(self._local, "buffer", None)
        if buffer is None or buffer.numel() < size or buffer.device != first.device:
            buffer = self._local.buffer = th.empty(size, dtype=th.float32, device=first.device)
        out, offset = dict(tensors), 0
        for k in convert:
            t = tensors[k]
            out[k] = buffer[offset : offset + t.numel()].view(t.shape).copy_(t)
            offset += t.numel()
        return out


def _slots_per_pass(stored: Stored, n_slots: int, limit: int) -> int:
    """Slots per pass: at most ``limit``, and for a half-precision storage at most :data:`HALF_PASS_BYTES` of
    float32 copies of its weights."""
    half = [t for t in stored.values() if t.is_floating_point() and t.dtype != th.float32]
    if half:
        limit = min(limit, max(1, HALF_PASS_BYTES // (4 * sum(t[0].numel() for t in half))))
    return max(1, min(n_slots, limit))


def _in_passes(run: Callable[[Stored], th.Tensor], stored: Stored, per_pass: int) -> th.Tensor:
    """``run`` on consecutive slot ranges of ``stored`` of ``per_pass`` slots each, concatenated over the slots."""
    n_slots = next(iter(stored.values())).shape[0]
    if per_pass >= n_slots:
        return run(stored)
    return th.cat([run({k: v[lo : lo + per_pass] for k, v in stored.items()}) for lo in range(0, n_slots, per_pass)])


# -- evaluators: (stored tensors, x) -> (n_slots, batch, n_actions) ------------------------------------------
Evaluator = Callable[[Stored, StackInput], th.Tensor]


class MLPEvaluator:
    """A parameter-free features extractor, then an MLP head of ``nn.Linear`` layers with parameter-free
    activations between them (what SB3's ``create_mlp`` builds): one batched product per layer.

    On CPU, batches up to :attr:`small_batch` take the native kernel, which streams each slot's weights once
    (acting is memory-bandwidth bound): all layers in one call when every activation is ``nn.ReLU``, else
    one call per layer; elsewhere ``torch.baddbmm``. The extractor and activations are the template's own
    modules, in eval mode (a ``Dropout`` is off, an ``RReLU`` uses its fixed slope).
    """

    small_batch = 16
    """Batches up to this size take the native acting kernel on CPU (:mod:`staq_sb3.kernels`)."""

    def __init__(self, extractor: nn.Module, layers: list[tuple[str, str]], activations: list[nn.Module]) -> None:
        self.extractor = extractor
        self.layers = layers  # (weight name, bias name), input to output
        self.activations = activations  # between layers: len(layers) - 1
        self.relu = all(type(a) is nn.ReLU for a in activations)
        self.scratch = Float32Scratch()

    @classmethod
    def of(cls, template: nn.Module) -> MLPEvaluator | None:
        extractor, head = getattr(template, "features_extractor", None), getattr(template, "q_net", None)
        if extractor is None or not _stateless(extractor) or not isinstance(head, nn.Sequential) or len(head) % 2 != 1:
            return None
        modules = list(head)
        linears, activations = modules[::2], modules[1::2]
        if not all(type(m) is nn.Linear and m.bias is not None for m in linears):
            return None
        if not all(_stateless(m) for m in activations):
            return None
        layers = [(f"q_net.{2 * i}.weight", f"q_net.{2 * i}.bias") for i in range(len(linears))]
        return cls(extractor, layers, activations)

    def __call__(self, stored: Stored, x: StackInput) -> th.Tensor:
        h = self.extractor(x).flatten(1)
        layers = [(stored[w], stored[b]) for w, b in self.layers]  # (n, in, out), (n, out)
        native = 0 < h.shape[0] <= self.small_batch and kernels.supports(h, *(w for w, _ in layers))
        if native and self.relu:
            return kernels.stack_mlp(h, layers, relu=True)
        if native:
            return self._layers(h, layers, kernels.stack_linear)
        mlp = {name: stored[name] for pair in self.layers for name in pair}
        n_slots = layers[0][0].shape[0]

        def run(part: Stored) -> th.Tensor:
            part = self.scratch.float32(part)
            converted = [(part[w], part[b]) for w, b in self.layers]
            return self._layers(h, converted, lambda h, w, b: th.baddbmm(b.unsqueeze(1), h, w))

        return _in_passes(run, mlp, _slots_per_pass(mlp, n_slots, n_slots))

    def _layers(self, h: th.Tensor, layers: list[tuple[th.Tensor, th.Tensor]], linear: Callable) -> th.Tensor:
        h = h.unsqueeze(0)  # (1, batch, in): broadcast over the slots
        for i, (w, b) in enumerate(layers):
            if i > 0:
                h = self.activations[i - 1](h)
            h = linear(h.expand(w.shape[0], -1, -1), w, b)
        return h


@dataclass(frozen=True)
class _Layer:
    """A convolution or linear layer of a :class:`ConvMLPEvaluator`: its parameters' names, then the activation."""

    weight: str
    bias: str
    activation: nn.Module | None
    stride: tuple[int, ...] = (1, 1)
    padding: tuple[int, ...] = (0, 0)


def _activate(h: th.Tensor, activation: nn.Module | None) -> th.Tensor:
    """``activation(h)`` for a freshly computed ``h`` (ReLU in place: no second tensor of that size)."""
    if activation is None:
        return h
    return h.relu_() if type(activation) is nn.ReLU else activation(h)


class ConvMLPEvaluator:
    """A conv body with an MLP head of a known forward (SB3's ``NatureCNN``, ``MinAtarCNN``: ``linear(cnn(x))``,
    then the ``q_net`` head), run without ``vmap``: the first convolution of every slot on the shared input is
    one matrix product over the input's patches (small batches; one convolution with ``n_slots x C`` output
    channels otherwise), the next ones are grouped convolutions (a group per slot), the linear layers batched
    products. vmap's results to float32 rounding, at a fraction of its time on small batches.

    :param channels_last: the observation is ``(batch, H, W, C)`` and is permuted first (``MinAtarCNN``)
    :param convs: the body's ``Conv2d`` layers, input to output, each followed by its activation
    :param linears: the ``Linear`` layers after the flattening (the extractor's, then the head's)
    :param chunk_size: at most this many (network, observation) pairs per pass (bounds the activations' memory)
    """

    im2col_limit = 1 << 22
    """The first convolution is a product over the input's patches while they hold at most this many floats."""

    def __init__(
        self, channels_last: bool, convs: tuple[_Layer, ...], linears: tuple[_Layer, ...], chunk_size: int = 8192
    ) -> None:
        self.channels_last, self.convs, self.linears, self.chunk_size = channels_last, convs, linears, chunk_size
        self.scratch = Float32Scratch()

    @classmethod
    def of(cls, template: nn.Module, chunk_size: int = 8192) -> ConvMLPEvaluator | None:
        extractor, head = getattr(template, "features_extractor", None), getattr(template, "q_net", None)
        if type(extractor) not in (NatureCNN, MinAtarCNN) or not isinstance(head, nn.Sequential):
            return None
        if any(True for _ in template.buffers()):
            return None
        cnn, linear = list(extractor.cnn), [*extractor.linear, *head]
        if len(cnn) < 3 or type(cnn[-1]) is not nn.Flatten or len(cnn) % 2 != 1 or len(linear) % 2 != 1:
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
        return cls(bool(getattr(extractor, "channels_last", False)), tuple(convs), tuple(linears), chunk_size)

    def __call__(self, stored: Stored, x: StackInput) -> th.Tensor:
        assert isinstance(x, th.Tensor), "a conv stack takes a tensor of images"
        n_slots = next(iter(stored.values())).shape[0]
        per_pass = _slots_per_pass(stored, n_slots, self.chunk_size // max(1, x.shape[0]))
        return _in_passes(lambda part: self._run(self.scratch.float32(part), x), stored, per_pass)

    def _run(self, stored: Stored, x: th.Tensor) -> th.Tensor:
        h = x.permute(0, 3, 1, 2) if self.channels_last else x  # (batch, C, H, W)
        batch = h.shape[0]
        for i, conv in enumerate(self.convs):
            w, b = stored[conv.weight], stored[conv.bias]  # (n, C_out, C_in, kh, kw)
            n, c_out, c_in, kh, kw = w.shape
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
        for layer in self.linears:
            w, b = stored[layer.weight], stored[layer.bias]  # (n, in, out), (n, out)
            h = _activate(th.baddbmm(b.unsqueeze(1), h, w), layer.activation)
        return h


class VmapEvaluator:
    """Any network: ``torch.func.vmap`` of ``functional_call`` on the template (kept in eval mode, its tensors on
    the meta device) over the slots, the input shared, in passes of at most ``chunk_size`` (network,
    observation) pairs."""

    def __init__(self, template: nn.Module, transposed: frozenset[str], n_params: int, chunk_size: int = 8192) -> None:
        self.template, self.transposed, self.n_params, self.chunk_size = template, transposed, n_params, chunk_size
        self.scratch = Float32Scratch()

    def _network(self, params: dict[str, th.Tensor], buffers: dict[str, th.Tensor], x: StackInput) -> th.Tensor:
        return functional_call(self.template, (params, buffers), (x,))

    def __call__(self, stored: Stored, x: StackInput) -> th.Tensor:
        names = list(stored)  # parameters first, then buffers (the storage's order)
        n_slots = stored[names[0]].shape[0]

        def run(part: Stored) -> th.Tensor:
            part, views = self.scratch.float32(part), {}
            for name in names:
                t = part[name]
                views[name] = t.transpose(1, 2) if name in self.transposed else t  # the template's own shape
            params = {k: views[k] for k in names[: self.n_params]}
            buffers = {k: views[k] for k in names[self.n_params :]}
            return self.scratch.detached(vmap(self._network, in_dims=(0, 0, None))(params, buffers, x))

        return _in_passes(run, stored, _slots_per_pass(stored, n_slots, self.chunk_size // max(1, batch_size_of(x))))


class LoopEvaluator(VmapEvaluator):
    """Any network ``vmap`` cannot batch (a recurrent layer, a data-dependent branch, ``.item()``): one
    ``functional_call`` of the template per slot. Exact, and as slow as ``M`` separate forward passes."""

    def __call__(self, stored: Stored, x: StackInput) -> th.Tensor:
        names = list(stored)
        out = []
        for j in range(stored[names[0]].shape[0]):
            part, views = self.scratch.float32({name: stored[name][j] for name in names}), {}
            for name in names:
                t = part[name]
                views[name] = t.T if name in self.transposed else t
            params = {k: views[k] for k in names[: self.n_params]}
            buffers = {k: views[k] for k in names[self.n_params :]}
            out.append(self.scratch.detached(self._network(params, buffers, x)))
        return th.stack(out)


def evaluators(template: nn.Module, chunk_size: int = 8192) -> dict[str, Evaluator]:
    """The strategies that can evaluate stacks of ``template``, fastest first (``loop`` always can; ``vmap`` can
    for most networks, :meth:`QStack.probe` finds out)."""
    transposed = frozenset(f"{name}.weight" for name, m in template.named_modules() if isinstance(m, nn.Linear))
    n_params = sum(1 for _ in template.parameters())
    found: dict[str, Evaluator | None] = {
        "mlp": MLPEvaluator.of(template),
        "conv": ConvMLPEvaluator.of(template, chunk_size),
        "vmap": VmapEvaluator(template, transposed, n_params, chunk_size),
        "loop": LoopEvaluator(template, transposed, n_params, chunk_size),
    }
    return {name: e for name, e in found.items() if e is not None}


# -- the ring -------------------------------------------------------------------------------------------------
class QStack(nn.Module):
    """A ring buffer of up to ``capacity`` frozen copies of ``template`` with scalar weights ``w_j``.

    The slot weights, the write position and the count are buffers beside the stored networks, so
    ``state_dict()`` holds the whole stack and ``.to(device)`` moves it; a file of another layout fails to
    load, one with ``count`` / ``pos`` out of range is refused before anything is copied.

    A push copies every parameter and buffer of a network with the template's names and shapes (e.g. the
    online critic); floating-point tensors are rounded once to ``dtype``. An EPMD step is planned
    (:meth:`plan`), its network staged (:meth:`stage`, evaluable with :meth:`staged_q_values` before it is
    stored) and then committed (:meth:`commit`); :meth:`apply_policy_update` does all three.

    :param template: the network to store copies of: a module mapping a batch of stack inputs (preprocessed
        observations) to Q-values ``(batch, n_actions)``. It is deep-copied and kept in eval mode.
    :param n_actions: number of actions (output size).
    :param capacity: ``M``, the maximum number of stored networks.
    :param dtype: ``"float32"`` (default), ``"float16"`` or ``"bfloat16"``: what the stored networks' floating
        tensors are kept in; they are evaluated in float32.
    :param chunk_size: at most this many (network, observation) pairs per vectorised pass (conv and vmap).
    """

    def __init__(
        self, template: nn.Module, n_actions: int, capacity: int, dtype: str = "float32", chunk_size: int = 8192
    ) -> None:
        super().__init__()
        if isinstance(capacity, bool) or not isinstance(capacity, numbers.Integral) or capacity < 1:
            raise ValueError(f"capacity={capacity!r} is invalid: expected an integer >= 1 (memory_size)")
        if dtype not in STACK_DTYPES:
            raise ValueError(f"dtype={dtype!r} is invalid: expected one of {tuple(STACK_DTYPES)} (stack_dtype)")
        self.n_actions, self.capacity, self.dtype = int(n_actions), int(capacity), dtype
        template = copy.deepcopy(template).eval().requires_grad_(False)
        linear_weights = {f"{name}.weight" for name, m in template.named_modules() if isinstance(m, nn.Linear)}
        self._names: list[str] = []  # parameters first, then buffers
        self._shapes: dict[str, tuple[int, ...]] = {}  # the template's shape of each
        self._transposed = frozenset(linear_weights)
        tensors = list(itertools.chain(template.named_parameters(), template.named_buffers()))
        per_network = sum(
            t.numel() * (STACK_DTYPES[dtype].itemsize if t.is_floating_point() else t.element_size())
            for _, t in tensors
        )
        check_stack_fits(capacity, per_network, dtype)
        for name, t in tensors:
            shape = tuple(t.shape)
            stored_shape = shape[::-1] if name in linear_weights else shape
            stored_dtype = STACK_DTYPES[dtype] if t.is_floating_point() else t.dtype
            self.register_buffer(_slot_key(name), th.zeros(capacity, *stored_shape, dtype=stored_dtype))
            self._names.append(name)
            self._shapes[name] = shape
        self.register_buffer("slot_weights", th.zeros(capacity))
        self.register_buffer("pos", th.zeros((), dtype=th.long))  # next slot to write
        self.register_buffer("count", th.zeros((), dtype=th.long))  # networks stored
        self.register_buffer("layout_version", th.tensor(LAYOUT_VERSION))
        # Python mirrors of pos/count, so that no step of acting reads a device scalar
        self._pos = 0
        self._count = 0
        self._template = template.to("meta")  # only the modules' code: its tensors live here, with a slot dim
        self._evaluators = evaluators(self._template, chunk_size)
        self.evaluator_name = next(iter(self._evaluators))
        """Which strategy evaluates the stack (``"mlp"``, ``"conv"``, ``"vmap"`` or ``"loop"``; :meth:`use`)."""
        self.train(False)

    def __setattr__(self, name: str, value: Any) -> None:
        if name == "_template":  # not a submodule: no state_dict entries, no .to(), no .train()
            object.__setattr__(self, name, value)
        else:
            super().__setattr__(name, value)

    # -- mode and evaluation strategy ---------------------------------------------------------------
    def train(self, mode: bool = True) -> QStack:
        """Stored networks are frozen: the stack stays in eval mode whatever ``mode`` (SPEC Sec. 3)."""
        return super().train(False)

    @property
    def available_evaluators(self) -> tuple[str, ...]:
        return tuple(self._evaluators)

    def probe(self, q_net: nn.Module, x: StackInput) -> None:
        """Evaluate ``q_net`` (staged, on a sample batch ``x``) with the chosen strategy; where ``vmap`` cannot batch
        the network, use ``loop`` instead (with a warning: each slot is then a forward pass of its own)."""
        staged = self.stage(q_net)
        try:
            with th.no_grad():
                self.staged_q_values(staged, x)
        except Exception as error:  # vmap's batching rules (RuntimeError), data-dependent control flow, ...
            if self.evaluator_name != "vmap":
                raise
            warnings.warn(
                f"staq_sb3: torch.func.vmap cannot batch the stored {type(self._template).__name__} networks "
                f"({type(error).__name__}: {str(error).splitlines()[0][:200]}); they are evaluated one by one",
                UserWarning,
                stacklevel=3,
            )
            self.use("loop")
            with th.no_grad():
                self.staged_q_values(staged, x)  # and loop must work: the network itself runs on x

    def use(self, evaluator: str) -> None:
        """Evaluate with another available strategy (``vmap`` always is; benchmarks and tests compare them)."""
        if evaluator not in self._evaluators:
            raise ValueError(f"evaluator={evaluator!r} is invalid: expected one of {self.available_evaluators}")
        self.evaluator_name = evaluator

    # -- storage -------------------------------------------------------------------------------------
    def stored(self, slots: slice | None = None) -> dict[str, th.Tensor]:
        """The stored tensors of ``slots`` (all slots by default) by template name, in the storage's layout."""
        slots = slice(None) if slots is None else slots
        return {name: getattr(self, _slot_key(name))[slots] for name in self._names}

    def stage(self, q_net: nn.Module) -> dict[str, th.Tensor]:
        """``q_net`` as it would be stored (validated, in the storage's layout and dtype), one slot of it.

        :raises ValueError: ``q_net``'s parameters and buffers differ in names or shapes from the template's.
        """
        source = dict(itertools.chain(q_net.named_parameters(), q_net.named_buffers()))
        if set(source) != set(self._names):
            missing, extra = sorted(set(self._names) - set(source)), sorted(set(source) - set(self._names))
            raise ValueError(
                f"q_net's parameters and buffers differ from the stack's: missing {missing}, unexpected {extra}"
            )
        for name in self._names:
            if tuple(source[name].shape) != self._shapes[name]:
                raise ValueError(
                    f"{name} of q_net has shape {tuple(source[name].shape)}, expected {self._shapes[name]}"
                )
        staged = {}
        for name in self._names:
            t = source[name].detach()
            t = t.T if name in self._transposed else t
            stored_dtype = getattr(self, _slot_key(name)).dtype
            check_representable(f"q_net's {name}", t, stored_dtype)
            staged[name] = t.to(stored_dtype, copy=True).contiguous().unsqueeze(0)
        return staged

    def staged_q_values(self, staged: Stored, x: StackInput) -> th.Tensor:
        """Q-values ``(batch, n_actions)`` of a staged network, computed as the stack computes its slots'."""
        return self._evaluators[self.evaluator_name](staged, x)[0]

    # -- ring bookkeeping ------------------------------------------------------------------------------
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

    # -- updates ----------------------------------------------------------------------------------------
    def plan(self, *, tau: float, eta: float, weight_correction: bool = True) -> PolicyUpdate:
        """The EPMD step (:func:`staq_sb3.epmd.policy_update`) for this stack: ``M`` is its capacity."""
        return policy_update(
            self.weights, tau=tau, eta=eta, memory_size=self.capacity, weight_correction=weight_correction
        )

    @th.no_grad()
    def commit(self, staged: Stored, weight: float, scale: float = 1.0) -> int:
        """Scale every stored weight by ``scale``, then write ``staged`` into the next slot (overwriting the
        oldest once full) with ``weight``. Only in-place copies of validated tensors: nothing here can fail.

        :return: the slot written.
        """
        slot = self._pos
        if scale != 1.0:
            self.slot_weights.mul_(scale)
        for name in self._names:
            getattr(self, _slot_key(name))[slot].copy_(staged[name][0])
        self.slot_weights[slot] = weight
        self._pos = (slot + 1) % self.capacity
        self._count = min(self._count + 1, self.capacity)
        self.pos.fill_(self._pos)
        self.count.fill_(self._count)
        return slot

    @th.no_grad()
    def push(self, q_net: nn.Module, weight: float = 1.0) -> int:
        """Copy ``q_net`` into the next slot with ``weight`` (overwriting the oldest once full); the slot written."""
        return self.commit(self.stage(q_net), weight)

    @th.no_grad()
    def apply_policy_update(self, update: PolicyUpdate, q_net: nn.Module) -> int:
        """Apply one EPMD step (:meth:`plan`): scale every weight, push ``q_net``; the evicted network, if
        any, is the oldest slot, which the push overwrites."""
        if update.evicts != self.full:
            raise ValueError("the update was computed for a stack of another length")
        return self.commit(self.stage(q_net), update.new_weight, update.scale)

    # -- evaluation ------------------------------------------------------------------------------------
    def _evaluate(self, x: StackInput, slots: slice) -> th.Tensor:
        return self._evaluators[self.evaluator_name](self.stored(slots), x)

    def q_values(self, x: StackInput) -> th.Tensor:
        """Per-network Q-values ``(len, batch, n_actions)``, ordered oldest to newest."""
        if self._count == 0:
            return _any_tensor(x).new_zeros(0, batch_size_of(x), self.n_actions)
        q = self._evaluate(x, slice(0, self._count))
        return q[self.slot_order()] if self.full else q

    def slot_q_values(self, slot: int, x: StackInput) -> th.Tensor:
        """Q-values of the network stored in ``slot``, ``(batch, n_actions)``."""
        return self._evaluate(x, slice(slot, slot + 1))[0]

    def forward(self, x: StackInput) -> th.Tensor:
        """Logits ``xi(s) = sum_j w_j Q_j(s)``, shape ``(batch, n_actions)``; zeros for an empty stack."""
        if self._count == 0:
            return _any_tensor(x).new_zeros(batch_size_of(x), self.n_actions)
        q = self._evaluate(x, slice(0, self._count))
        return th.einsum("m,mba->ba", self.slot_weights[: self._count], q)

    # -- state dicts -----------------------------------------------------------------------------------
    def check_state_dict(self, state_dict: Mapping[str, th.Tensor], prefix: str = "") -> None:
        """Refuse (:class:`StateDictError`) a state dict of another layout, of other shapes, or with ``count`` / ``pos``
        out of range. Called before anything is copied (by ``load_state_dict`` and by the policy, before it
        loads any of its children), so that a refused file changes nothing."""
        version = state_dict.get(prefix + "layout_version")
        if version is not None and int(version) not in (2, 3, LAYOUT_VERSION):
            raise StateDictError(
                f"stacked Q-network saved with layout_version {int(version)}, this code reads 2, 3 and {LAYOUT_VERSION}"
            )
        capacity = state_dict.get(prefix + "slot_weights")
        if capacity is not None and capacity.shape != (self.capacity,):
            raise StateDictError(
                f"memory_size={self.capacity} is invalid for this file: its stack has memory_size={capacity.shape[0]}"
                " (load the model as saved, without overriding memory_size)"
            )
        count, pos = state_dict.get(prefix + "count"), state_dict.get(prefix + "pos")
        if count is not None and not 0 <= int(count) <= self.capacity:
            raise StateDictError(f"count={int(count)} is invalid: expected an integer in [0, capacity={self.capacity}]")
        if pos is not None and not 0 <= int(pos) < self.capacity:
            raise StateDictError(f"pos={int(pos)} is invalid: expected an integer in [0, capacity={self.capacity})")
        if count is not None and pos is not None and int(count) < self.capacity and int(pos) != int(count):
            raise StateDictError(
                f"pos={int(pos)} is invalid: a stack holding count={int(count)} < capacity={self.capacity} "
                f"networks writes next at pos=count"
            )
        weights = state_dict.get(prefix + "slot_weights")
        if count is not None and weights is not None and weights.shape == (self.capacity,):
            if int(count) < self.capacity and bool((weights[int(count) :] != 0).any()):
                raise StateDictError(
                    f"count={int(count)} is invalid: slots beyond it hold non-zero weights (a stack of more networks)"
                )
            if not bool(th.isfinite(weights).all()):
                raise StateDictError("slot_weights is invalid: it holds NaN or inf")
        converted = self.converted_state_dict(state_dict, prefix)
        own = self.state_dict()
        for key, value in own.items():
            theirs = converted.get(prefix + key)
            if theirs is not None and tuple(theirs.shape) != tuple(value.shape):
                raise StateDictError(
                    f"{prefix}{key} has shape {tuple(theirs.shape)} in the file, this stack's is {tuple(value.shape)} "
                    "(a stack of another architecture)"
                )
            if theirs is not None and key.startswith("slot__"):
                check_representable(f"{prefix}{key}", theirs, value.dtype)

    def converted_state_dict(self, state_dict: Mapping[str, th.Tensor], prefix: str = "") -> dict[str, th.Tensor]:
        """``state_dict`` with this stack's entries (under ``prefix``) in the current layout: files of layout 2
        (MLP stacks) and 3 (whole networks, untransposed) are converted; the current layout is returned as is."""
        version = state_dict.get(prefix + "layout_version")
        out = dict(state_dict)
        if version is None or int(version) == LAYOUT_VERSION:
            return out
        if int(version) == 2:
            linear = [n[: -len(".weight")] for n in self._names if n in self._transposed]
            for i, module in enumerate(linear):
                for old, new in ((f"weight_{i}", f"{module}.weight"), (f"bias_{i}", f"{module}.bias")):
                    if prefix + old in out:
                        out[prefix + _slot_key(new)] = out.pop(prefix + old)
        else:  # 3: the template's own shapes
            for name in self._transposed:
                key = prefix + _slot_key(name)
                if key in out:
                    out[key] = out[key].transpose(1, 2).contiguous()
        out[prefix + "layout_version"] = th.tensor(LAYOUT_VERSION)
        return out

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        self.check_state_dict(state_dict, prefix)
        converted = self.converted_state_dict(state_dict, prefix)
        for key in [k for k in state_dict if k.startswith(prefix)]:  # the parent's dict: converted in place
            del state_dict[key]
        state_dict.update({k: v for k, v in converted.items() if k.startswith(prefix)})
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self._pos = int(self.pos)
        self._count = int(self.count)

    def extra_repr(self) -> str:
        return (
            f"template={type(self._template).__name__}, n_actions={self.n_actions}, capacity={self.capacity}, "
            f"len={len(self)}, dtype={self.dtype}, evaluator={self.evaluator_name}"
        )


class TwinTargets(QStack):
    """The critic's two target networks, updated *hard* (SPEC Sec. 5): a ring of the two most recent
    snapshots of the online critic, evaluated together. :meth:`update` is "the older takes the newer's
    weights, the newer takes the online critic's"; the forward pass returns both networks' Q-values,
    ``(2, batch, n_actions)`` (oldest first), for the target to aggregate (mean or min)."""

    def __init__(self, template: nn.Module, n_actions: int) -> None:
        super().__init__(template, n_actions, capacity=2)

    def check_state_dict(self, state_dict: Mapping[str, th.Tensor], prefix: str = "") -> None:
        """As :meth:`QStack.check_state_dict`; the targets are always two networks (``count`` 2)."""
        count = state_dict.get(prefix + "count")
        if count is not None and int(count) != 2:
            raise StateDictError(f"count={int(count)} is invalid: twin targets hold two networks")
        super().check_state_dict(state_dict, prefix)

    def update(self, q_net: nn.Module) -> None:
        """Hard update: ``q_net`` overwrites the older snapshot."""
        self.push(q_net, 1.0)

    def forward(self, x: StackInput) -> th.Tensor:  # type: ignore[override]
        """Q-values of both target networks, ``(2, batch, n_actions)``, oldest first."""
        return self.q_values(x)
