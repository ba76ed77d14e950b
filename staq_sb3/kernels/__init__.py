"""Native CPU kernel for acting with the stacked Q-network (optional, with a torch fallback).

Acting evaluates every stored network on a handful of observations: the cost is reading M weight
matrices once. torch's batched products (MKL) reach ~1/3 of the read bandwidth there for batches of
2-16 rows, and a layer-by-layer pass writes every slot's activations out and reads them back.
``stack_mlp.c`` runs all layers of one slot with the activations in L1 (register-blocked FMA loops,
ReLU fused) and prefetches the next slot's weights while it computes. It is compiled on first use
with the system C compiler (``$CC``, else ``cc``) for the CPU's vector extension (AVX-512 or AVX2,
as reported by ``torch.backends.cpu.get_cpu_capability()``), cached under ``$STAQ_SB3_CACHE``
(default ``~/.cache/staq_sb3``) and called through ``ctypes``, which releases the GIL, so StaQ's
acting worker thread runs it beside the gradient step.

The weights and biases may be float32, float16 or bfloat16 (:data:`DTYPES`; one dtype for all layers),
the input and output are float32: half weights are converted to float32 in registers as they are read
and accumulated as float32 weights are, so acting reads half the bytes and gives exactly what the kernel
gives on the weights converted to float32. float16 needs F16C on AVX2 CPUs (read from CPUID by the
compiled library, :attr:`_Kernel.dtypes`); without it, :func:`supports` is False for float16 weights.

Without a compiler, on another architecture, or with ``STAQ_SB3_NATIVE=0``, :func:`load` returns
None, :func:`supports` is False and the caller uses ``torch.baddbmm``: results agree to float32
rounding (the tests bound the difference), and a NaN or inf propagates as in torch (the kernel's ReLU
keeps NaN: non-finite observation in, non-finite logits out, on both paths).
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path

import torch as th

SOURCE = Path(__file__).with_name("stack_mlp.c")


def _prefetch_setting(default: int = 1) -> int:
    value = os.environ.get("STAQ_SB3_PREFETCH", "").strip()
    if not value:
        return default
    if not value.isdigit():
        warnings.warn(f"STAQ_SB3_PREFETCH={value!r} is not a whole number >= 0; using {default}", stacklevel=2)
        return default
    return int(value)


PREFETCH_AHEAD = _prefetch_setting()
"""Slots the kernel's software prefetch runs ahead of the slot it computes (``$STAQ_SB3_PREFETCH``,
default 1; 0: hardware prefetch only)."""
MAX_LAYERS = 16
"""The most linear layers one kernel call takes (``MAX_LAYERS`` in ``stack_mlp.c``)."""
FLAGS = {"AVX512": ["-mavx512f", "-mfma", "-DSTAQ_AVX512"], "AVX2": ["-mavx2", "-mfma", "-mf16c", "-DSTAQ_AVX2"]}
DTYPES = {th.float32: 0, th.float16: 1, th.bfloat16: 2}
"""Weight dtypes the kernel reads, with their code in ``stack_mlp.c`` (``F32``, ``F16``, ``BF16``)."""


class _Kernel:
    """The compiled library for ``isa``; ``fn`` is its ``staq_stack_mlp``, ``dtypes`` the weight dtypes it
    runs on this CPU (float16 on AVX2 only with F16C; AVX-512F converts float16 itself)."""

    def __init__(self, path: Path, isa: str) -> None:
        self.isa = isa
        lib = ctypes.CDLL(str(path))
        self.fn = lib.staq_stack_mlp
        self.fn.restype = ctypes.c_int
        self.fn.argtypes = (
            [ctypes.c_int] * 3 + [ctypes.c_void_p] * 4 + [ctypes.c_long, ctypes.c_void_p] + [ctypes.c_int] * 3
        )
        f16c = isa == "AVX512" or bool(lib.staq_has_f16c())
        self.dtypes = frozenset(dtype for dtype in DTYPES if dtype != th.float16 or f16c)


def vector_isa() -> str | None:
    """``"AVX512"``, ``"AVX2"`` or None (no kernel for this CPU)."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return None
    capability = th.backends.cpu.get_cpu_capability()
    if capability.startswith("AVX512"):
        return "AVX512"
    if capability == "AVX2":
        return "AVX2"
    return None


def cache_dir() -> Path:
    """Where the compiled kernel is cached: ``$STAQ_SB3_CACHE``, default ``~/.cache/staq_sb3``."""
    return Path(os.environ.get("STAQ_SB3_CACHE", Path.home() / ".cache" / "staq_sb3"))


def compile_kernel(isa: str, directory: Path | None = None) -> Path:
    """Compile ``stack_mlp.c`` for ``isa`` (cached by source, flags and compiler); returns the ``.so``.

    :raises RuntimeError: no C compiler, or it failed (its output is in the message).
    """
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        raise RuntimeError("no C compiler found (set CC)")
    flags = ["-O3", "-shared", "-fPIC", "-std=c11", *FLAGS[isa]]
    source = SOURCE.read_bytes()
    key = hashlib.sha256(source + " ".join([compiler, *flags]).encode()).hexdigest()[:16]
    directory = cache_dir() if directory is None else directory
    target = directory / f"stack_mlp-{isa.lower()}-{key}.so"
    if target.exists():
        return target
    directory.mkdir(parents=True, exist_ok=True)
    # compile to a private name, then rename: concurrent processes never load a half-written file
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=directory)
    os.close(fd)
    try:
        proc = subprocess.run([compiler, *flags, str(SOURCE), "-o", tmp], capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"{compiler} failed:\n{proc.stderr.strip()}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


@functools.cache
def load() -> _Kernel | None:
    """The kernel for this CPU, compiled on first call; None when unavailable or disabled."""
    if os.environ.get("STAQ_SB3_NATIVE", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    isa = vector_isa()
    if isa is None:
        return None
    try:
        return _Kernel(compile_kernel(isa), isa)
    except (RuntimeError, OSError) as err:
        warnings.warn(f"staq_sb3: native acting kernel unavailable, using torch ({err})", stacklevel=2)
        return None


_enabled = True


@contextlib.contextmanager
def native(enabled: bool) -> Iterator[None]:
    """Turn the kernel on or off inside a ``with`` block (benchmarks time both paths side by side)."""
    global _enabled
    previous, _enabled = _enabled, enabled
    try:
        yield
    finally:
        _enabled = previous


def supports(x: th.Tensor, *weights: th.Tensor) -> bool:
    """Whether the kernel can run the layers ``weights`` on ``x``: a kernel is loaded, everything on the CPU
    without grad, ``x`` float32 and the weights of one dtype that the kernel runs on this CPU
    (float32, bfloat16, and float16 where the CPU converts it: ``load().dtypes``)."""
    kernel = load() if _enabled else None
    if kernel is None or x.dtype != th.float32:
        return False
    dtype = weights[0].dtype if weights else th.float32
    return (
        dtype in kernel.dtypes
        and all(w.dtype == dtype for w in weights)
        and all(t.device.type == "cpu" and not t.requires_grad for t in (x, *weights))
    )


def stack_mlp(x: th.Tensor, layers: list[tuple[th.Tensor, th.Tensor]], relu: bool = True) -> th.Tensor:
    """Every slot's MLP on its input: ``h_{l+1}[m] = act(h_l[m] @ W_l[m] + b_l[m])``, no act after the last.

    :param x: ``(batch, in)``, shared by all slots, or ``(M, batch, in)``, one input per slot; float32.
    :param layers: ``(weight, bias)`` per layer, ``(M, in_l, out_l)`` and ``(M, out_l)``, every weight and
        bias of one dtype: float32, float16 or bfloat16 (read as such, accumulated in float32).
    :param relu: ReLU between layers (else the identity).
    :return: ``(M, batch, out)`` of the last layer, float32.

    Call only where :func:`supports` holds. Inputs are made contiguous (the stack's buffers already are).
    """
    kernel = load()
    assert kernel is not None
    if not 1 <= len(layers) <= MAX_LAYERS:
        raise ValueError(f"the kernel takes 1 to {MAX_LAYERS} layers, got {len(layers)}")
    if x.dtype != th.float32:
        raise ValueError(f"x.dtype={x.dtype} is invalid: the kernel takes float32 inputs")
    dtype = layers[0][0].dtype
    for i, (w, b) in enumerate(layers):
        if w.dtype != dtype or b.dtype != dtype:
            raise ValueError(
                f"dtypes do not match at layer {i}: weight {w.dtype}, bias {b.dtype}; every weight and bias "
                f"must have layer 0's weight dtype {dtype}"
            )
    if dtype not in kernel.dtypes:
        allowed = ", ".join(sorted(str(d) for d in kernel.dtypes))
        raise ValueError(f"weight dtype={dtype} is invalid for the {kernel.isa} kernel on this CPU: allowed {allowed}")
    n_slots = layers[0][0].shape[0]
    if x.dim() == 3 and x.stride(0) == 0:
        x = x[0]  # an input broadcast over the slots: read it once
    shared = x.dim() == 2
    if not shared and (x.dim() != 3 or x.shape[0] != n_slots):
        raise ValueError(f"x must be (batch, in) or ({n_slots}, batch, in), got {tuple(x.shape)}")
    x = x.contiguous()
    batch, sizes = x.shape[-2], [x.shape[-1]]
    weights, biases = [], []
    for i, (w, b) in enumerate(layers):
        if w.dim() != 3 or w.shape[:2] != (n_slots, sizes[-1]) or b.shape != (n_slots, w.shape[2]):
            raise ValueError(
                f"shapes do not match at layer {i}: input width {sizes[-1]}, weight {tuple(w.shape)}, "
                f"bias {tuple(b.shape)}, {n_slots} slots"
            )
        sizes.append(w.shape[2])
        weights.append(w.contiguous())
        biases.append(b.contiguous())
    out = x.new_empty(n_slots, batch, sizes[-1])  # float32, as x
    rc = kernel.fn(
        n_slots,
        batch,
        len(layers),
        (ctypes.c_int * len(sizes))(*sizes),
        (ctypes.c_void_p * len(weights))(*(w.data_ptr() for w in weights)),
        (ctypes.c_void_p * len(biases))(*(b.data_ptr() for b in biases)),
        x.data_ptr(),
        0 if shared else batch * sizes[0],
        out.data_ptr(),
        int(relu),
        PREFETCH_AHEAD,
        DTYPES[dtype],
    )
    if rc == -2:
        raise MemoryError("native kernel: could not allocate its activation buffers")
    if rc != 0:
        raise ValueError(f"native kernel refused the sizes {sizes} for {n_slots} slots, batch {batch}")
    return out


def stack_linear(h: th.Tensor, weight: th.Tensor, bias: th.Tensor) -> th.Tensor:
    """One layer, ``bias[m] + h[m] @ weight[m]`` for every slot ``m``: ``(M, B, I), (M, I, O), (M, O) -> (M, B, O)``.

    Call only where :func:`supports` holds.
    """
    return stack_mlp(h, [(weight, bias)], relu=False)
