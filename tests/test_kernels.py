import itertools
import subprocess
import sys

import pytest
import torch as th
from rounding import assert_within, stack_reference
from templates import MLPNet, mlp_net, mlp_stack
from torch import nn

from staq_sb3 import kernels

needs_kernel = pytest.mark.skipif(
    kernels.load() is None, reason="no native kernel on this machine (no compiler or ISA)"
)
DTYPES = [th.float32, th.float16, th.bfloat16]
"""The weight dtypes the kernel reads (inputs and outputs stay float32)."""
U = 2.0**-24
"""The unit roundoff of float32."""


def gamma(n: int) -> float:
    """``gamma_n = n u / (1 - n u)``: the relative error bound of a float32 sum of ``n`` rounded terms."""
    return n * U / (1 - n * U)


def exact_and_bound(x: th.Tensor, layers: list[tuple[th.Tensor, th.Tensor]], relu: bool) -> tuple[th.Tensor, th.Tensor]:
    """Every slot's MLP in float64 on the weights as float32 (a half weight converts exactly), and a bound
    on the error of any float32 evaluation of it, for any summation order, with or without FMA.

    One layer's float32 result on its float32 input ``h`` is within ``gamma_{n+1} (|h| |W| + |b|)`` of
    the exact one (``n`` products and the bias: ``n + 1`` terms, ``n`` the fan-in). Through the layers
    (ReLU is 1-Lipschitz and ``|relu(h)| <= |h|``): with ``a_l = a_{l-1} |W_l| + |b_l|``, ``a_0 = |x|``,
    the error is at most ``E_l = (1 + gamma) E_{l-1} |W_l| + gamma a_l``, ``E_0 = 0``. All in float64.
    ``x`` is ``(batch, in)`` (shared) or ``(M, batch, in)``; returns two ``(M, batch, out)`` tensors.
    """
    n_slots = layers[0][0].shape[0]
    h = x.double().expand(n_slots, *x.shape[-2:])
    size = h.abs()
    bound = th.zeros_like(h)
    for i, (w, b) in enumerate(layers):
        w64, b64 = w.float().double(), b.float().double()
        if i > 0 and relu:
            h = h.clamp_min(0)  # keeps NaN, as torch.relu
        g = gamma(w.shape[1] + 1)
        h = th.einsum("mbi,mio->mbo", h, w64) + b64.unsqueeze(1)
        size = th.einsum("mbi,mio->mbo", size, w64.abs()) + b64.abs().unsqueeze(1)
        bound = (1 + g) * th.einsum("mbi,mio->mbo", bound, w64.abs()) + g * size
    return h, bound


def torch_mlp(x: th.Tensor, layers: list[tuple[th.Tensor, th.Tensor]], relu: bool) -> th.Tensor:
    """The torch path: ``baddbmm`` layer by layer in float32 on the weights converted to float32."""
    n_slots = layers[0][0].shape[0]
    h = x.expand(n_slots, *x.shape[-2:])
    for i, (w, b) in enumerate(layers):
        if i > 0 and relu:
            h = th.relu(h)
        h = th.baddbmm(b.float().unsqueeze(1), h, w.float())
    return h


def within_bound(out: th.Tensor, exact: th.Tensor, bound: th.Tensor) -> bool:
    """Whether ``out`` has NaN and inf where ``exact`` has them and is within ``bound`` of it elsewhere."""
    if out.shape != exact.shape or not th.equal(out.isnan(), exact.isnan()) or not th.equal(out.isinf(), exact.isinf()):
        return False
    finite = exact.isfinite()
    return bool(((out.double() - exact)[finite].abs() <= bound[finite]).all())


def within_rounding(out: th.Tensor, x: th.Tensor, layers: list[tuple[th.Tensor, th.Tensor]], relu: bool) -> bool:
    """Whether ``out`` is a float32 evaluation of the MLP (within :func:`exact_and_bound`)."""
    return within_bound(out, *exact_and_bound(x, layers, relu))


def assert_matches_torch(out: th.Tensor, x: th.Tensor, layers: list[tuple[th.Tensor, th.Tensor]], relu: bool) -> None:
    """The kernel's ``out`` and the torch path are float32 evaluations of the same MLP: both within the
    rounding bound of the exact result, so within twice that bound of each other."""
    exact, bound = exact_and_bound(x, layers, relu)
    ref = torch_mlp(x, layers, relu)
    assert within_bound(out, exact, bound), f"max |out - exact| / bound {((out - exact).abs() / bound).max()}"
    assert within_bound(ref, exact, bound)  # the bound holds for torch as well
    finite = exact.isfinite()
    assert ((out.double() - ref.double())[finite].abs() <= 2 * bound[finite]).all()


def random_layers(
    seed: int, n_slots: int, sizes: list[int], dtype: th.dtype = th.float32
) -> list[tuple[th.Tensor, th.Tensor]]:
    """``(M, in, out)`` weights of scale ``1 / sqrt(in)`` and ``(M, out)`` biases, stored as ``dtype``."""
    th.manual_seed(seed)
    return [
        ((th.randn(n_slots, a, b) / a**0.5).to(dtype), th.randn(n_slots, b).to(dtype))
        for a, b in itertools.pairwise(sizes)
    ]


def as_float32(layers: list[tuple[th.Tensor, th.Tensor]]) -> list[tuple[th.Tensor, th.Tensor]]:
    return [(w.float(), b.float()) for w, b in layers]


@pytest.fixture(scope="module")
def avx2_kernel(tmp_path_factory) -> kernels._Kernel:
    """The AVX2 build (fewer registers, other block shapes, F16C loads), which an AVX-512 CPU runs too;
    compiled once for this module."""
    if kernels.vector_isa() not in ("AVX512", "AVX2"):
        pytest.skip("no AVX2 on this CPU")
    return kernels._Kernel(kernels.compile_kernel("AVX2", tmp_path_factory.mktemp("avx2")), "AVX2")


def skip_unless_runs(kernel: kernels._Kernel | None, dtype: th.dtype) -> None:
    if kernel is not None and dtype not in kernel.dtypes:
        pytest.skip(f"the {kernel.isa} kernel does not run {dtype} here (float16 without F16C)")


@needs_kernel
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("batch", [1, 2, 3, 5, 7, 8, 9, 11, 15, 16])
@pytest.mark.parametrize(("n_in", "n_out"), [(11, 256), (256, 256), (37, 48), (64, 16), (256, 7), (5, 3), (20, 45)])
def test_stack_linear_matches_torch_to_float32_rounding(batch, n_in, n_out, dtype):
    """Every path (8/4/2/1 rows; wide, 1-vector and masked tail outputs) for each weight dtype."""
    skip_unless_runs(kernels.load(), dtype)
    th.manual_seed(batch * 1000 + n_in)
    n_slots = 5
    h = th.randn(n_slots, batch, n_in)
    ((w, b),) = random_layers(batch * 1000 + n_in, n_slots, [n_in, n_out], dtype)
    out = kernels.stack_linear(h, w, b)
    assert out.shape == (n_slots, batch, n_out) and out.dtype == th.float32
    assert_matches_torch(out, h, [(w, b)], relu=False)


@needs_kernel
def test_stack_linear_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="shapes"):
        kernels.stack_linear(th.randn(2, 3, 8), th.randn(2, 9, 16), th.randn(2, 16))


MLP_SIZES = [[11, 256, 256, 7], [5, 3], [37, 48, 20, 45, 16], [3, 64, 1], [256, 17, 9, 300, 33, 2]]


@needs_kernel
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("batch", [1, 2, 3, 7, 8, 12, 16])
@pytest.mark.parametrize("sizes", MLP_SIZES, ids=lambda s: "x".join(map(str, s)))
@pytest.mark.parametrize("relu", [True, False])
def test_stack_mlp_matches_torch_to_float32_rounding(batch, sizes, relu, dtype):
    """The fused pass (all layers of a slot in one call, ReLU in the kernel) for shared and per-slot inputs."""
    skip_unless_runs(kernels.load(), dtype)
    layers = random_layers(batch + len(sizes), 6, sizes, dtype)
    x = th.randn(batch, sizes[0])
    for inputs in (x, x.expand(6, -1, -1), th.randn(6, batch, sizes[0])):
        out = kernels.stack_mlp(inputs, layers, relu=relu)
        assert out.shape == (6, batch, sizes[-1])
        assert_matches_torch(out, inputs, layers, relu)


@needs_kernel
@pytest.mark.parametrize("isa", ["native", "AVX2"])
@pytest.mark.parametrize("dtype", [th.float16, th.bfloat16], ids=str)
def test_half_weights_give_the_float32_kernel_result_bit_for_bit(monkeypatch, request, isa, dtype):
    """Half weights convert exactly and accumulate as float32 weights do (same FMAs, same order): the result
    equals the float32 kernel's on the converted weights exactly, for every batch 1..16 and odd widths."""
    if isa == "AVX2":
        avx2 = request.getfixturevalue("avx2_kernel")
        monkeypatch.setattr(kernels, "load", lambda: avx2)
    skip_unless_runs(kernels.load(), dtype)
    for batch, sizes in itertools.product(range(1, 17), MLP_SIZES):
        layers = random_layers(batch, 3, sizes, dtype)
        for x in (th.randn(batch, sizes[0]), th.randn(3, batch, sizes[0])):
            assert th.equal(kernels.stack_mlp(x, layers), kernels.stack_mlp(x, as_float32(layers)))


def drop_last_input(layers: list[tuple[th.Tensor, th.Tensor]]) -> list[tuple[th.Tensor, th.Tensor]]:
    w, b = layers[-1]
    w = w.clone()
    w[:, -1] = 0
    return [*layers[:-1], (w, b)]


def drop_tail(layers: list[tuple[th.Tensor, th.Tensor]]) -> list[tuple[th.Tensor, th.Tensor]]:
    """The last layer with its last output (in the masked tail where the width is odd) zeroed."""
    w, b = layers[-1]
    w, b = w.clone(), b.clone()
    w[..., -1], b[..., -1] = 0, 0
    return [*layers[:-1], (w, b)]


def drop_bias(layers: list[tuple[th.Tensor, th.Tensor]]) -> list[tuple[th.Tensor, th.Tensor]]:
    return [(w, th.zeros_like(b)) for w, b in layers]


def other_half(layers: list[tuple[th.Tensor, th.Tensor]]) -> list[tuple[th.Tensor, th.Tensor]]:
    """The same 16 bits read as the other half type (float16 as bfloat16 and back)."""
    other = {th.float16: th.bfloat16, th.bfloat16: th.float16}
    return [(w.view(other[w.dtype]), b.view(other[b.dtype])) for w, b in layers]


@needs_kernel
@pytest.mark.parametrize("dtype", [th.float16, th.bfloat16], ids=str)
@pytest.mark.parametrize("bug", [drop_last_input, drop_tail, drop_bias, other_half], ids=lambda f: f.__name__)
def test_rounding_bound_catches_a_wrong_kernel(dtype, bug):
    """The tolerance is tight enough to fail on real errors: a kernel that skips the last input row, the
    masked tail or the bias, or converts the 16 bits as the other half type, is out of the bound (shown by
    running the kernel on weights so altered and checking it against the true ones)."""
    skip_unless_runs(kernels.load(), dtype)
    if bug is other_half:
        skip_unless_runs(kernels.load(), th.float16)
    for batch, sizes in itertools.product([1, 5, 8], [[11, 256, 256, 7], [37, 48, 20, 45]]):
        layers = random_layers(batch, 4, sizes, dtype)
        x = th.randn(batch, sizes[0])
        assert within_rounding(kernels.stack_mlp(x, layers), x, layers, relu=True)
        assert not within_rounding(kernels.stack_mlp(x, bug(layers)), x, layers, relu=True)


_GUARD_PAGE_SCRIPT = """
import ctypes, mmap, os, sys, torch as th
from staq_sb3 import kernels
libc = ctypes.CDLL(None, use_errno=True)
keep = []

def before_guard_page(t):
    # a copy of t that ends where an inaccessible page begins: a read past its end faults
    size = t.numel() * t.element_size()
    pages = -(-size // mmap.PAGESIZE) + 1
    buf = mmap.mmap(-1, pages * mmap.PAGESIZE)
    guard = ctypes.addressof(ctypes.c_char.from_buffer(buf)) + (pages - 1) * mmap.PAGESIZE
    assert libc.mprotect(ctypes.c_void_p(guard), mmap.PAGESIZE, 0) == 0  # PROT_NONE
    copy = th.frombuffer(buf, dtype=t.dtype, count=t.numel(), offset=(pages - 1) * mmap.PAGESIZE - size)
    keep.append(buf)
    return copy.view(t.shape).copy_(t)

dtype = getattr(th, sys.argv[1])
for sizes in ([5, 12, 3], [9, 20, 1], [4, 33, 17]):
    th.manual_seed(0)
    layers = [(th.randn(3, a, b).to(dtype), th.randn(3, b).to(dtype)) for a, b in zip(sizes, sizes[1:])]
    guarded = [(before_guard_page(w), before_guard_page(b)) for w, b in layers]
    for batch in (1, 3, 8):
        x = th.randn(batch, sizes[0])
        assert th.equal(kernels.stack_mlp(x, guarded), kernels.stack_mlp(x, layers))
print("ok", flush=True)
os._exit(0)
"""


@needs_kernel
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="mprotect through libc: Linux")
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_masked_tail_reads_nothing_past_the_weights(dtype):
    """Weights and biases whose last byte is followed by an inaccessible page: the tail of the last rows
    (no 16-bit masked load: a full load where it stays inside the array, a padded copy at its end) reads
    nothing past them (a process that did would die of SIGSEGV)."""
    skip_unless_runs(kernels.load(), dtype)
    name = str(dtype).removeprefix("torch.")
    proc = subprocess.run([sys.executable, "-c", _GUARD_PAGE_SCRIPT, name], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", (proc.returncode, proc.stderr[-2000:])


@needs_kernel
@pytest.mark.parametrize("ahead", [0, 1, 2, 5, 100])
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_prefetch_distance_does_not_change_the_result(monkeypatch, ahead, dtype):
    skip_unless_runs(kernels.load(), dtype)
    layers = random_layers(0, 5, [11, 64, 64, 7], dtype)
    for x in (th.randn(3, 11), th.randn(12, 11)):
        expected = kernels.stack_mlp(x, layers)
        monkeypatch.setattr(kernels, "PREFETCH_AHEAD", ahead)
        assert th.equal(kernels.stack_mlp(x, layers), expected)
        monkeypatch.undo()


@needs_kernel
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_avx2_build_matches_torch(monkeypatch, avx2_kernel, dtype):
    """The AVX2 variant (fewer registers, other block shapes), run on this CPU when it has AVX2."""
    avx2 = avx2_kernel
    skip_unless_runs(avx2, dtype)
    monkeypatch.setattr(kernels, "load", lambda: avx2)
    for batch, sizes in itertools.product([1, 3, 8, 13], MLP_SIZES[:3]):
        layers = random_layers(batch, 4, sizes, dtype)
        x = th.randn(batch, sizes[0])
        assert_matches_torch(kernels.stack_mlp(x, layers), x, layers, relu=True)


def non_finite_inputs(batch: int, n_in: int) -> th.Tensor:
    """``(batch, n_in)`` normal rows, with a NaN in row 0, +inf in row 1 and -inf in row 2 (where they exist)."""
    x = th.randn(batch, n_in)
    for row, value in zip(range(batch), (float("nan"), float("inf"), float("-inf"))):
        x[row, row % n_in] = value
    return x


@needs_kernel
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("isa", ["native", "AVX2"])
@pytest.mark.parametrize("batch", [1, 3, 8, 13])
def test_stack_mlp_propagates_nan_and_inf_as_torch(monkeypatch, request, isa, batch, dtype):
    """A NaN (or an inf that becomes one) before a ReLU stays NaN, as with torch.relu: a max-based ReLU
    that returns 0 for NaN would hide a bad observation behind finite logits."""
    if isa == "AVX2":
        avx2 = request.getfixturevalue("avx2_kernel")
        monkeypatch.setattr(kernels, "load", lambda: avx2)
    skip_unless_runs(kernels.load(), dtype)
    for sizes in MLP_SIZES[:3]:
        layers = random_layers(batch, 4, sizes, dtype)
        x = non_finite_inputs(batch, sizes[0])
        out = kernels.stack_mlp(x, layers)
        assert out[:, 0].isnan().all()  # the NaN row: NaN everywhere
        assert_matches_torch(out, x, layers, relu=True)  # NaN and inf where torch has them, the rest within rounding


@pytest.mark.parametrize("batch", [1, 3, 16, 20])
def test_stack_gives_non_finite_logits_on_both_paths(batch):
    """The native path (batch <= 16) and the torch path agree: non-finite observation in, non-finite logits out."""
    stack = mlp_stack(11, 7, [64, 32], capacity=4)
    for seed in range(4):
        stack.push(mlp_net(seed, 11, [64, 32], 7), weight=0.5)
    x = non_finite_inputs(batch, 11)
    logits = stack(x)
    with kernels.native(False):
        expected = stack(x)
    assert th.equal(logits.isfinite(), expected.isfinite())
    assert not logits[: min(batch, 3)].isfinite().any()  # every action of a NaN/inf row
    if batch > 3:
        _, xi_ref, _, xi_bound = stack_reference(stack, MLPNet(11, 7, [64, 32]), x[3:])
        assert_within(logits[3:], xi_ref, xi_bound, "native")
        assert_within(expected[3:], xi_ref, xi_bound, "torch")


@needs_kernel
def test_stack_mlp_rejects_bad_inputs():
    layers = random_layers(0, 3, [4, 8, 2])
    with pytest.raises(ValueError, match="layer 1"):
        kernels.stack_mlp(th.randn(2, 4), [layers[0], (th.randn(3, 9, 2), th.randn(3, 2))])
    with pytest.raises(ValueError, match="x must be"):
        kernels.stack_mlp(th.randn(5, 2, 4), layers)
    with pytest.raises(ValueError, match="1 to 16 layers"):
        kernels.stack_mlp(th.randn(2, 4), [])


@needs_kernel
def test_stack_mlp_rejects_mixed_or_unsupported_dtypes():
    layers = random_layers(0, 3, [4, 8, 2])
    (w0, b0), (w1, b1) = layers
    with pytest.raises(ValueError, match="dtypes do not match at layer 1: weight torch.bfloat16"):
        kernels.stack_mlp(th.randn(2, 4), [(w0, b0), (w1.bfloat16(), b1)])
    with pytest.raises(ValueError, match="dtypes do not match at layer 0: weight torch.bfloat16, bias torch.float32"):
        kernels.stack_mlp(th.randn(2, 4), [(w0.bfloat16(), b0), (w1.bfloat16(), b1.bfloat16())])
    with pytest.raises(ValueError, match="dtype=torch.float64 is invalid"):
        kernels.stack_mlp(th.randn(2, 4), [(w.double(), b.double()) for w, b in layers])
    with pytest.raises(ValueError, match=r"x.dtype=torch.float16 is invalid"):
        kernels.stack_mlp(th.randn(2, 4).half(), layers)


@needs_kernel
def test_float16_needs_f16c(monkeypatch):
    """Without F16C (an AVX2 CPU that lacks it) float16 weights are not the kernel's: supports is False, so
    the stack takes torch, and a direct call says why."""
    kernel = kernels.load()
    monkeypatch.setattr(kernel, "dtypes", kernel.dtypes - {th.float16})
    x, w = th.randn(3, 8), th.randn(2, 8, 4)
    assert not kernels.supports(x, w.half())
    assert kernels.supports(x, w.bfloat16()) and kernels.supports(x, w)
    with pytest.raises(ValueError, match="dtype=torch.float16 is invalid for the"):
        kernels.stack_mlp(x, [(w.half(), th.zeros(2, 4).half())])


@needs_kernel
def test_f16c_detection_agrees_with_the_operating_system():
    """The library's CPUID check (float16 on AVX2 only with F16C) says what Linux reports in /proc/cpuinfo."""
    kernel = kernels.load()
    try:
        with open("/proc/cpuinfo") as f:
            flags = next(line.split(":", 1)[1].split() for line in f if line.startswith("flags"))
    except (OSError, StopIteration):
        pytest.skip("no /proc/cpuinfo flags here")
    assert (th.float16 in kernel.dtypes) == ("f16c" in flags or kernel.isa == "AVX512")
    assert {th.float32, th.bfloat16} <= kernel.dtypes


def test_supports_cpu_float32_input_and_one_weight_dtype_without_grad():
    h, w = th.randn(2, 3, 8), th.randn(2, 8, 7)
    kernel = kernels.load()
    for dtype in DTYPES:
        expected = kernel is not None and dtype in kernel.dtypes
        assert kernels.supports(h, w.to(dtype), w.to(dtype)) == expected
    assert not kernels.supports(h.double(), w.double())
    assert not kernels.supports(h.half(), w.half())  # the input is float32 whatever the weights
    assert not kernels.supports(h.requires_grad_(), w)
    assert not kernels.supports(th.randn(2, 3), w, w.double())  # every layer is checked
    assert not kernels.supports(th.randn(2, 3), w, w.bfloat16())  # one dtype for all layers


@pytest.mark.parametrize("batch", [1, 8, 16, 17, 64])
def test_stack_on_both_paths_equals_the_pushed_networks(batch):
    """Small batches (native kernel where available) and large ones (torch) give each network's Q."""
    stack = mlp_stack(11, 7, [64, 32], capacity=4)
    nets = [mlp_net(i, 11, [64, 32], 7) for i in range(6)]  # wraps around
    for net in nets:
        stack.push(net, weight=0.5)
    x = th.randn(batch, 11)
    q_ref, xi_ref, q_bound, xi_bound = stack_reference(stack, MLPNet(11, 7, [64, 32]), x)
    assert_within(stack.q_values(x), q_ref, q_bound, "Q-values")
    assert_within(stack(x), xi_ref, xi_bound, "logits")
    with th.no_grad():
        for j, net in enumerate(nets[-4:]):
            assert_within(net(x), q_ref[j], q_bound[j], f"network {j}")  # the stored ones are the pushed ones


@pytest.mark.parametrize("activation", [nn.ReLU, nn.Tanh])
def test_stack_activation_on_both_paths(activation):
    """ReLU runs fused in the kernel; other activations run per layer in torch between kernel calls."""
    th.manual_seed(0)
    net = MLPNet(5, 3, [32, 16], activation)
    stack = mlp_stack(5, 3, [32, 16], capacity=3, activation=activation)
    for _ in range(3):
        stack.push(net, weight=1.0)
    for batch in (1, 8, 40):
        x = th.randn(batch, 5)
        q_ref, xi_ref, q_bound, xi_bound = stack_reference(stack, net, x)
        assert_within(stack.q_values(x), q_ref, q_bound, "Q-values")
        with kernels.native(False):
            assert_within(stack(x), xi_ref, xi_bound, "logits, torch")
        with th.no_grad():
            assert_within(net(x), q_ref[0], q_bound[0], "the network")


def test_empty_batch_gives_empty_logits():
    stack = mlp_stack(3, 2, [8], capacity=2)
    stack.push(mlp_net(0, 3, [8], 2))
    assert stack(th.zeros(0, 3)).shape == (0, 2)
    assert stack.q_values(th.zeros(0, 3)).shape == (1, 0, 2)


def test_fallback_without_compiler_warns_and_matches(tmp_path):
    """With no usable compiler the kernel is unavailable (one warning) and the stack still works."""
    code = (
        "import warnings, torch as th\n"
        "from staq_sb3 import kernels\n"
        "import sys; sys.path.insert(0, 'tests')\n"
        "from templates import mlp_stack\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    warnings.simplefilter('always')\n"
        "    assert kernels.load() is None\n"
        "assert kernels.vector_isa() is None or any('unavailable' in str(w.message) for w in caught), caught\n"
        "stack = mlp_stack(3, 2, [32], capacity=2)\n"
        "print(stack(th.randn(4, 3)).shape)\n"
    )
    env = {"CC": "/bin/false", "STAQ_SB3_CACHE": str(tmp_path), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    assert "torch.Size([4, 2])" in proc.stdout


def test_disabled_by_environment_variable():
    code = (
        "import torch as th\nfrom staq_sb3 import kernels\nx, w = th.randn(2, 4), th.randn(3, 4, 5)\n"
        "print(kernels.load(), [kernels.supports(x, w.to(d)) for d in (th.float32, th.float16, th.bfloat16)])"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={"STAQ_SB3_NATIVE": "0", "PATH": "/usr/bin:/bin"},
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "None [False, False, False]"


@pytest.mark.parametrize(("value", "expected", "warns"), [("0", 0, False), ("-1", 1, True), ("x", 1, True)])
def test_prefetch_setting_from_the_environment(value, expected, warns):
    code = (
        "import warnings; warnings.simplefilter('always')\nfrom staq_sb3 import kernels; print(kernels.PREFETCH_AHEAD)"
    )
    env = {"STAQ_SB3_PREFETCH": value, "PATH": "/usr/bin:/bin"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == str(expected)
    assert ("not a whole number" in proc.stderr) == warns


@needs_kernel
def test_compile_is_cached_by_source_and_flags(tmp_path):
    isa = kernels.load().isa
    first = kernels.compile_kernel(isa, tmp_path)
    mtime = first.stat().st_mtime_ns
    assert kernels.compile_kernel(isa, tmp_path) == first and first.stat().st_mtime_ns == mtime
    assert [p.name for p in tmp_path.iterdir()] == [first.name]  # no temporary file left behind


def test_native_switch_restores_the_previous_state():
    h, w = th.randn(2, 3, 8), th.randn(2, 8, 16)
    before = kernels.supports(h, w)
    with kernels.native(False):
        assert not kernels.supports(h, w)
        with kernels.native(True):
            assert kernels.supports(h, w) == (kernels.load() is not None)
    assert kernels.supports(h, w) == before
