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


def reference_mlp(x: th.Tensor, layers: list[tuple[th.Tensor, th.Tensor]], relu: bool) -> th.Tensor:
    """Every slot's MLP in float64; ``x`` is ``(batch, in)`` (shared) or ``(M, batch, in)``."""
    n_slots = layers[0][0].shape[0]
    h = x.double().expand(n_slots, *x.shape[-2:])
    for i, (w, b) in enumerate(layers):
        if i > 0 and relu:
            h = h.clamp_min(0)
        h = th.einsum("mbi,mio->mbo", h, w.double()) + b.double().unsqueeze(1)
    return h.float()


@needs_kernel
@pytest.mark.parametrize("batch", [1, 2, 3, 5, 7, 8, 9, 11, 15, 16])
@pytest.mark.parametrize(("n_in", "n_out"), [(11, 256), (256, 256), (37, 48), (64, 16), (256, 7), (5, 3), (20, 45)])
def test_stack_linear_matches_float64_reference(batch, n_in, n_out):
    """Every path (8/4/2/1 rows; wide, 1-vector and masked tail outputs) is exact to fp32 rounding."""
    th.manual_seed(batch * 1000 + n_in)
    n_slots = 5
    h, w, b = th.randn(n_slots, batch, n_in), th.randn(n_slots, n_in, n_out) / n_in**0.5, th.randn(n_slots, n_out)
    out = kernels.stack_linear(h, w, b)
    assert out.shape == (n_slots, batch, n_out)
    ref = reference_mlp(h, [(w, b)], relu=False)
    assert th.allclose(out, ref, rtol=1e-5, atol=1e-5 * n_in**0.5)
    # and to the torch fallback the stack would otherwise use
    assert th.allclose(out, th.baddbmm(b.unsqueeze(1), h, w), rtol=1e-5, atol=1e-5)


@needs_kernel
def test_stack_linear_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="shapes"):
        kernels.stack_linear(th.randn(2, 3, 8), th.randn(2, 9, 16), th.randn(2, 16))


def random_layers(seed: int, n_slots: int, sizes: list[int]) -> list[tuple[th.Tensor, th.Tensor]]:
    th.manual_seed(seed)
    return [(th.randn(n_slots, a, b) / a**0.5, th.randn(n_slots, b)) for a, b in itertools.pairwise(sizes)]


MLP_SIZES = [[11, 256, 256, 7], [5, 3], [37, 48, 20, 45, 16], [3, 64, 1], [256, 17, 9, 300, 33, 2]]


@needs_kernel
@pytest.mark.parametrize("batch", [1, 2, 3, 7, 8, 12, 16])
@pytest.mark.parametrize("sizes", MLP_SIZES, ids=lambda s: "x".join(map(str, s)))
@pytest.mark.parametrize("relu", [True, False])
def test_stack_mlp_matches_float64_reference(batch, sizes, relu):
    """The fused pass (all layers of a slot in one call, ReLU in the kernel) for shared and per-slot inputs."""
    layers = random_layers(batch + len(sizes), 6, sizes)
    x = th.randn(batch, sizes[0])
    for inputs in (x, x.expand(6, -1, -1), th.randn(6, batch, sizes[0])):
        out = kernels.stack_mlp(inputs, layers, relu=relu)
        assert out.shape == (6, batch, sizes[-1])
        width = max(sizes) ** 0.5
        assert th.allclose(out, reference_mlp(inputs, layers, relu), rtol=1e-5, atol=2e-5 * width)


@needs_kernel
@pytest.mark.parametrize("ahead", [0, 1, 2, 5, 100])
def test_prefetch_distance_does_not_change_the_result(monkeypatch, ahead):
    layers = random_layers(0, 5, [11, 64, 64, 7])
    x = th.randn(3, 11)
    expected = kernels.stack_mlp(x, layers)
    monkeypatch.setattr(kernels, "PREFETCH_AHEAD", ahead)
    assert th.equal(kernels.stack_mlp(x, layers), expected)


@needs_kernel
def test_avx2_build_matches_the_reference(monkeypatch, tmp_path):
    """The AVX2 variant (fewer registers, other block shapes), run on this CPU when it has AVX2."""
    if kernels.vector_isa() not in ("AVX512", "AVX2"):
        pytest.skip("no AVX2 on this CPU")
    avx2 = kernels._Kernel(kernels.compile_kernel("AVX2", tmp_path), "AVX2")
    monkeypatch.setattr(kernels, "load", lambda: avx2)
    for batch, sizes in itertools.product([1, 3, 8, 13], MLP_SIZES[:3]):
        layers = random_layers(batch, 4, sizes)
        x = th.randn(batch, sizes[0])
        ref = reference_mlp(x, layers, relu=True)
        assert th.allclose(kernels.stack_mlp(x, layers), ref, rtol=1e-5, atol=2e-5 * max(sizes) ** 0.5)


def non_finite_inputs(batch: int, n_in: int) -> th.Tensor:
    """``(batch, n_in)`` normal rows, with a NaN in row 0, +inf in row 1 and -inf in row 2 (where they exist)."""
    x = th.randn(batch, n_in)
    for row, value in zip(range(batch), (float("nan"), float("inf"), float("-inf"))):
        x[row, row % n_in] = value
    return x


@needs_kernel
@pytest.mark.parametrize("isa", ["native", "AVX2"])
@pytest.mark.parametrize("batch", [1, 3, 8, 13])
def test_stack_mlp_propagates_nan_and_inf_as_the_float64_reference(monkeypatch, tmp_path, isa, batch):
    """A NaN (or an inf that becomes one) before a ReLU stays NaN, as with torch.relu: a max-based ReLU
    that returns 0 for NaN would hide a bad observation behind finite logits."""
    if isa == "AVX2":
        avx2 = kernels._Kernel(kernels.compile_kernel("AVX2", tmp_path), "AVX2")
        monkeypatch.setattr(kernels, "load", lambda: avx2)
    for sizes in MLP_SIZES[:3]:
        layers = random_layers(batch, 4, sizes)
        x = non_finite_inputs(batch, sizes[0])
        out, ref = kernels.stack_mlp(x, layers), reference_mlp(x, layers, relu=True)
        assert th.equal(out.isnan(), ref.isnan()) and th.equal(out.isinf(), ref.isinf())
        assert out[:, 0].isnan().all()  # the NaN row: NaN everywhere
        finite = ref.isfinite()
        assert th.allclose(out[finite], ref[finite], rtol=1e-5, atol=2e-5 * max(sizes) ** 0.5)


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


def test_supports_only_cpu_fp32_without_grad():
    h, w = th.randn(2, 3, 8), th.randn(2, 8, 7)
    expected = kernels.load() is not None
    assert kernels.supports(h, w) == expected
    assert not kernels.supports(h.double(), w.double())
    assert not kernels.supports(h.requires_grad_(), w)
    assert not kernels.supports(th.randn(2, 3), w, w.double())  # every layer is checked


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
    code = "from staq_sb3 import kernels; print(kernels.load())"
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={"STAQ_SB3_NATIVE": "0", "PATH": "/usr/bin:/bin"},
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "None"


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
