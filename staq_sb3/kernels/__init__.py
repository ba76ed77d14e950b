"""Native CPU kernel for acting with the stacked Q-network (optional, with a torch fallback).

Acting evaluates every stored network on a handful of observations: the cost is reading M weight
matrices once. torch's batched products (MKL) reach ~1/3 of the read bandwidth there for batches of
2-16 rows; ``stack_linear.c`` streams each slot once with a register-blocked FMA loop and prefetches
the next slot. It is compiled on first use with the system C compiler (``$CC``, else ``cc``) for the
CPU's vector extension (AVX-512 or AVX2, as reported by ``torch.backends.cpu.get_cpu_capability()``),
cached under ``$STAQ_SB3_CACHE`` (default ``~/.cache/staq_sb3``) and called through ``ctypes``,
which releases the GIL, so StaQ's acting worker thread runs it beside the gradient step.

Without a compiler, on another architecture, or with ``STAQ_SB3_NATIVE=0``, :func:`load` returns
None, :func:`supports` is False and the caller uses ``torch.baddbmm``: results agree to float32 rounding (the tests
bound the difference).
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

SOURCE = Path(__file__).with_name("stack_linear.c")
PREFETCH_AHEAD = int(os.environ.get("STAQ_SB3_PREFETCH", 65536))
"""Floats the kernel's software prefetch runs ahead of the slot it computes (0: hardware prefetch only)."""
FLAGS = {"AVX512": ["-mavx512f", "-mfma", "-DSTAQ_AVX512"], "AVX2": ["-mavx2", "-mfma", "-DSTAQ_AVX2"]}


class _Kernel:
    """The compiled library for ``isa``; ``fn`` is its ``staq_stack_linear``."""

    def __init__(self, path: Path, isa: str) -> None:
        self.isa = isa
        self.fn = ctypes.CDLL(str(path)).staq_stack_linear
        self.fn.restype = ctypes.c_int
        self.fn.argtypes = [ctypes.c_int] * 4 + [ctypes.c_void_p] * 4 + [ctypes.c_long]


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
    return Path(os.environ.get("STAQ_SB3_CACHE", Path.home() / ".cache" / "staq_sb3"))


def compile_kernel(isa: str, directory: Path | None = None) -> Path:
    """Compile ``stack_linear.c`` for ``isa`` (cached by source, flags and compiler); returns the ``.so``.

    :raises RuntimeError: no C compiler, or it failed (its output is in the message).
    """
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        raise RuntimeError("no C compiler found (set CC)")
    flags = ["-O3", "-shared", "-fPIC", "-std=c11", *FLAGS[isa]]
    source = SOURCE.read_bytes()
    key = hashlib.sha256(source + " ".join([compiler, *flags]).encode()).hexdigest()[:16]
    directory = cache_dir() if directory is None else directory
    target = directory / f"stack_linear-{isa.lower()}-{key}.so"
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


def supports(h: th.Tensor, weight: th.Tensor) -> bool:
    """Whether :func:`stack_linear` can run ``h @ weight`` (a kernel is loaded; CPU fp32 tensors, no grad)."""
    return (
        _enabled
        and load() is not None
        and h.device.type == "cpu"
        and h.dtype == weight.dtype == th.float32
        and not (h.requires_grad or weight.requires_grad)
    )


def stack_linear(h: th.Tensor, weight: th.Tensor, bias: th.Tensor) -> th.Tensor:
    """``bias[m] + h[m] @ weight[m]`` for every slot ``m``: ``(M, B, I), (M, I, O), (M, O) -> (M, B, O)``.

    Call only where :func:`supports` holds. Inputs are made contiguous (the stack's buffers already are).
    """
    kernel = load()
    assert kernel is not None
    h, weight, bias = h.contiguous(), weight.contiguous(), bias.contiguous()
    n_slots, batch, n_in = h.shape
    n_out = weight.shape[2]
    if weight.shape != (n_slots, n_in, n_out) or bias.shape != (n_slots, n_out):
        raise ValueError(
            f"shapes do not match: h {tuple(h.shape)}, weight {tuple(weight.shape)}, bias {tuple(bias.shape)}"
        )
    out = h.new_empty(n_slots, batch, n_out)
    rc = kernel.fn(
        n_slots, batch, n_out, n_in, weight.data_ptr(), bias.data_ptr(), h.data_ptr(), out.data_ptr(), PREFETCH_AHEAD
    )
    if rc != 0:
        raise ValueError(f"native kernel refused the shapes: h {tuple(h.shape)}, weight {tuple(weight.shape)}")
    return out
