"""oneDNN's convolutions on CPU (``parts/onednn.py``): what they compute, where they apply."""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selective_jax.parts import layers, onednn


def _float64_conv(x, weight, strides, padding, dilation):
    """The direct conv in float64: each kernel tap's window of the padded input times that tap."""
    (top, bottom), (left, right) = padding
    padded = np.pad(x, ((0, 0), (top, bottom), (left, right), (0, 0)))
    kh, kw = weight.shape[:2]
    out_h = (padded.shape[1] - dilation[0] * (kh - 1) - 1) // strides[0] + 1
    out_w = (padded.shape[2] - dilation[1] * (kw - 1) - 1) // strides[1] + 1
    total = 0.0
    for i, j in np.ndindex(kh, kw):
        rows = slice(i * dilation[0], i * dilation[0] + strides[0] * (out_h - 1) + 1, strides[0])
        columns = slice(j * dilation[1], j * dilation[1] + strides[1] * (out_w - 1) + 1, strides[1])
        total = total + np.einsum("nhwc,co->nhwo", padded[:, rows, columns], weight[i, j])
    return total


BFLOAT16_INSTRUCTIONS = onednn.has_bfloat16_kernels()


def _refused_without_bfloat16_instructions() -> bool:
    """On a CPU without AVX512-BF16 or AMX-BF16, where jaxlib's oneDNN bfloat16 conv stops
    the process with an illegal instruction (a Zen 3 VM), what a bfloat16 test can check is
    that :func:`onednn.onednn_conv2d` refuses bfloat16 with an error saying why: checked,
    and True. False on a CPU with them, where the test checks the conv itself."""
    if BFLOAT16_INSTRUCTIONS:
        return False
    x, kernel = jnp.zeros((1, 4, 4, 2), jnp.bfloat16), jnp.zeros((3, 3, 2, 2), jnp.bfloat16)
    with pytest.raises(ValueError, match="AVX512-BF16 or AMX-BF16"):
        onednn.onednn_conv2d(x, kernel, (1, 1), ((1, 1), (1, 1)), (1, 1))
    return True


@pytest.fixture
def bfloat16_kernels(monkeypatch):
    """The layers take oneDNN's bfloat16 convs whatever the CPU's instructions say of their
    speed (the tests that take this fixture check the refusal on a CPU without them)."""
    monkeypatch.setattr(onednn, "has_bfloat16_kernels", lambda: True)


def test_this_jaxlib_runs_onednn_convolutions():
    """jaxlib's x86 CPU builds (the suite's machines) link oneDNN: losing it would put every
    bfloat16 CPU conv back on XLA's."""
    assert onednn.available()


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
@pytest.mark.parametrize(
    "shape, kernel_size, strides, padding, dilation",
    [
        ((1, 8, 12, 128), (3, 3), (1, 1), ((1, 1), (1, 1)), (1, 1)),  # a gate conv
        ((2, 15, 17, 3), (7, 7), (2, 2), ((3, 3), (3, 3)), (1, 1)),  # an encoder's stem
        ((1, 9, 10, 16), (3, 1), (2, 1), ((1, 0), (0, 2)), (1, 1)),  # uneven everything
        ((1, 11, 13, 24), (3, 3), (1, 1), ((2, 2), (2, 2)), (2, 2)),  # dilated
        ((1, 6, 7, 32), (1, 1), (1, 1), ((0, 0), (0, 0)), (1, 1)),  # pointwise
    ],
)
def test_onednn_conv_is_the_direct_conv_rounded_once(dtype, shape, kernel_size, strides, padding, dilation):
    """Against the float64 conv of the same (rounded) inputs plus the bias: float32 within
    its rounding, bfloat16 within one bfloat16 rounding (accumulated in float32, bias
    included, rounded once)."""
    if dtype == jnp.bfloat16 and _refused_without_bfloat16_instructions():
        return
    rng = np.random.default_rng(3)
    in_channels, out_channels = shape[-1], 8
    x, weight, bias = (jnp.asarray(a, dtype) for a in (
        rng.standard_normal(shape),
        rng.standard_normal((*kernel_size, in_channels, out_channels)) / np.sqrt(np.prod(kernel_size) * in_channels),
        rng.standard_normal(out_channels)))
    expected = _float64_conv(*(np.asarray(a, np.float64) for a in (x, weight)), strides, padding, dilation)
    expected = expected + np.asarray(bias, np.float64)
    y = jax.jit(onednn.onednn_conv2d, static_argnums=(2, 3, 4))(x, weight, strides, padding, dilation, bias)
    assert y.dtype == dtype and y.shape == expected.shape
    rounding = (2.0**-8 if dtype == jnp.bfloat16 else 1e-6) * np.abs(expected) + 1e-6 * np.abs(expected).max()
    assert np.all(np.abs(np.asarray(y, np.float64) - expected) <= rounding)


@pytest.mark.parametrize("flags, fast", [("fpu avx2 avx512f avx512bw", False), ("avx512f avx512_bf16", True),
                                         ("amx_tile amx_bf16", True)])
def test_bfloat16_kernels_need_bfloat16_instructions(tmp_path, flags, fast):
    """AVX-512 alone is not enough; a missing cpuinfo (not Linux) is no."""
    (cpuinfo := tmp_path / "cpuinfo").write_text(f"processor\t: 0\nflags\t\t: {flags}\n")
    assert onednn.has_bfloat16_kernels(cpuinfo) is fast
    assert not onednn.has_bfloat16_kernels(tmp_path / "missing")


def test_a_bfloat16_conv2d_is_onednns_forward_and_xlas_differentiated(bfloat16_kernels):
    """On CPU, where nothing differentiates it, a bfloat16 :func:`layers.conv2d` (inside
    the iterations or not) is oneDNN's custom call, no XLA convolution, and no further
    from the float64 conv than XLA's (which rounds the conv, then its sum with the bias).
    Differentiated, and inside ``cpu_conv_forms(False)``, it is XLA's: the same outputs
    and gradients as XLA's conv."""
    if _refused_without_bfloat16_instructions():
        return
    rng = np.random.default_rng(7)
    inputs = tuple(jnp.asarray(a, jnp.bfloat16) for a in (
        rng.standard_normal((2, 7, 9, 64)), rng.standard_normal((3, 3, 64, 24)) / 24, rng.standard_normal(24)))
    same = ((1, 1), (1, 1))
    expected = _float64_conv(*(np.asarray(a, np.float64) for a in inputs[:2]), (1, 1), same, (1, 1))
    expected = expected + np.asarray(inputs[2], np.float64)

    def convolve(x, w, b):
        return layers.conv2d(x, w, (1, 1), same, bias=b)

    assert not layers.onednn_applies(*(a.astype(jnp.float32) for a in inputs[:2]))
    outputs = {}
    for name, forms in (("outside", None), ("iterations", True), ("off", False)):
        with contextlib.nullcontext() if forms is None else layers.cpu_conv_forms(forms):
            assert layers.onednn_applies(*inputs[:2]) is (forms is not False)
            forward = jax.jit(lambda *a: convolve(*a))  # a fresh function: jit reuses a trace
            text = forward.lower(*inputs).as_text()
            assert ("__onednn$convolution" in text) is (forms is not False)
            assert ("stablehlo.convolution" in text) is (forms is False)
            outputs[name] = forward(*inputs)
            y, vjp = jax.vjp(convolve, *inputs)
            out_grad = jnp.asarray(np.random.default_rng(8).standard_normal(expected.shape), jnp.bfloat16)
            outputs[name, "grads"] = (y, *vjp(out_grad))
    error = {name: np.abs(np.asarray(outputs[name], np.float64) - expected).max() for name in ("outside", "off")}
    assert error["outside"] <= error["off"]
    assert np.all(np.abs(np.asarray(outputs["iterations"], np.float64) - expected)
                  <= 2.0**-8 * np.abs(expected) + 1e-6 * np.abs(expected).max())
    for name in ("outside", "iterations"):
        for got, want in zip(outputs[name, "grads"], outputs["off", "grads"]):
            np.testing.assert_array_equal(np.asarray(got, np.float32), np.asarray(want, np.float32))


@pytest.mark.parametrize("addend_dtype, out_dtype", [(jnp.float32, jnp.float32), (jnp.float32, jnp.bfloat16),
                                                    (jnp.bfloat16, jnp.bfloat16)])
def test_the_addend_joins_the_sum_before_it_is_rounded(addend_dtype, out_dtype):
    """A bfloat16 conv plus its bias and an addend, rounded once to ``out_dtype``: float32
    within its rounding of the float64 sum, bfloat16 within one bfloat16 rounding; and
    under vmap, the input and addend batched together, the same per item."""
    if _refused_without_bfloat16_instructions():
        return
    rng = np.random.default_rng(11)
    x, weight, bias = (jnp.asarray(a, jnp.bfloat16) for a in (
        rng.standard_normal((3, 6, 7, 16)), rng.standard_normal((3, 3, 16, 8)) / 12, rng.standard_normal(8)))
    addend = jnp.asarray(rng.standard_normal((3, 6, 7, 8)) * 4, addend_dtype)
    same = ((1, 1), (1, 1))
    expected = (_float64_conv(*(np.asarray(a, np.float64) for a in (x, weight)), (1, 1), same, (1, 1))
                + np.asarray(bias, np.float64) + np.asarray(addend, np.float64))

    def convolve(x, addend):
        return onednn.onednn_conv2d(x, weight, (1, 1), same, (1, 1), bias, addend, out_dtype)

    y = jax.jit(convolve)(x, addend)
    per_item = jax.jit(jax.vmap(lambda x, a: convolve(x[None], a[None])[0]))(x, addend)
    assert y.dtype == out_dtype
    rounding = (2.0**-8 if out_dtype == jnp.bfloat16 else 1e-6) * np.abs(expected) + 1e-6 * np.abs(expected).max()
    assert np.all(np.abs(np.asarray(y, np.float64) - expected) <= rounding)
    np.testing.assert_array_equal(np.asarray(per_item, np.float32), np.asarray(y, np.float32))


def test_a_bfloat16_conv_of_concatenated_maps_chains_onednn_convs_and_builds_no_concatenation(bfloat16_kernels):
    """``layers.conv2d_of_concatenated`` in bfloat16 where nothing differentiates it: one
    oneDNN conv per part, each adding the float32 sum before it, no concatenation, within
    one bfloat16 rounding of the float64 conv of the concatenation (bias included).
    Differentiated: XLA's convs of the parts, the gradients those of the concatenation's
    conv."""
    if _refused_without_bfloat16_instructions():
        return
    rng = np.random.default_rng(13)
    parts = tuple(jnp.asarray(rng.standard_normal((1, 6, 9, c)), jnp.bfloat16) for c in (16, 24, 8))
    weight = jnp.asarray(rng.standard_normal((3, 3, 48, 12)) / 20, jnp.bfloat16)
    bias = jnp.asarray(rng.standard_normal(12), jnp.bfloat16)
    same = ((1, 1), (1, 1))
    whole = np.concatenate([np.asarray(p, np.float64) for p in parts], axis=-1)
    expected = _float64_conv(whole, np.asarray(weight, np.float64), (1, 1), same, (1, 1)) + np.asarray(bias, np.float64)

    def convolve(parts, w, b):
        return layers.conv2d_of_concatenated(parts, w, (1, 1), same, bias=b)

    text = jax.jit(convolve).lower(parts, weight, bias).as_text()
    assert text.count("__onednn$convolution") == 3 and "concatenate" not in text
    y = jax.jit(convolve)(parts, weight, bias)
    assert np.all(np.abs(np.asarray(y, np.float64) - expected) <= 2.0**-8 * np.abs(expected) + 1e-6 * np.abs(expected).max())
    out_grad = jnp.asarray(rng.standard_normal(expected.shape), jnp.bfloat16)
    grads = jax.vjp(convolve, parts, weight, bias)[1](out_grad)
    with layers.cpu_conv_forms(False):
        concatenated_grads = jax.vjp(lambda p, w, b: layers.conv2d(jnp.concatenate(p, axis=-1), w, (1, 1), same, bias=b),
                                     parts, weight, bias)[1](out_grad)
    for got, want in zip(jax.tree.leaves(grads), jax.tree.leaves(concatenated_grads)):
        np.testing.assert_allclose(np.asarray(got, np.float32), np.asarray(want, np.float32),
                                   rtol=2**-7, atol=2**-7 * np.abs(np.asarray(want, np.float32)).max())


@pytest.fixture
def fresh_probe():
    onednn.available.cache_clear()
    yield
    onednn.available.cache_clear()


def test_the_probe_of_an_unverified_jaxlib_runs_in_a_child(monkeypatch, fresh_probe):
    """A jaxlib this project has not checked is probed in a child process, with the same answer."""
    monkeypatch.setattr(onednn, "VERIFIED_JAXLIBS", ())
    assert onednn.available()


@pytest.mark.parametrize("misread", ["one-based dimensions", "transposed kernel", "unknown target"])
def test_a_jaxlib_that_reads_the_call_otherwise_keeps_xlas_convolutions(monkeypatch, fresh_probe, misread):
    """A child probing a config its jaxlib would read otherwise (the one-based dimensions
    of older XLA; a kernel's in and out swapped) aborts, or fails on a target it lacks:
    :func:`onednn.available` is False, and no conv is oneDNN's."""
    edit = {
        "one-based dimensions": "onednn._config = lambda *a, real=onednn._config: real(*a).replace("
                                "'[1, 2]', '[2, 3]').replace('[0, 1]', '[1, 2]')",
        "transposed kernel": "onednn._config = lambda *a, real=onednn._config: real(*a).replace("
                             "'\"input_feature_dim\": 2, \"output_feature_dim\": 3', "
                             "'\"input_feature_dim\": 3, \"output_feature_dim\": 2')",
        "unknown target": "onednn._TARGET = '__onednn$no_such_op'",
    }[misread]
    monkeypatch.setattr(onednn, "VERIFIED_JAXLIBS", ())
    monkeypatch.setattr(onednn, "CHILD_PROBE", f"from selective_jax.parts import onednn; {edit}; print(onednn._probe())")
    assert not onednn.available()
    assert not layers.onednn_applies(jnp.zeros((1, 4, 4, 8), jnp.bfloat16), jnp.zeros((3, 3, 8, 8), jnp.bfloat16))


# Three parts: three forward convs, three input gradients. Stride 2: the forward and the
# input gradient's 2x2, 2x1 and 1x2 phases (the 1x1 phase is a matrix product).
@pytest.mark.parametrize("channels, strides, onednn_convs", [((16, 24, 8), (1, 1), 6), ((24,), (2, 2), 4)])
def test_a_training_steps_float32_conv_is_onednns_forward_and_input_gradients(channels, strides, onednn_convs):
    """Inside ``onednn_step_convolutions`` (a one-device CPU training step) a float32 conv
    whose kernel gradient is "taps" is oneDNN's forward, each part adding the sum before it,
    and oneDNN's input gradients (a stride-1 conv of the output gradient with the kernel
    turned round; a strided one's stride phases), its kernel gradient matrix products: no
    XLA convolution. Its output and gradients are XLA's within float32 rounding, and the
    output within it of the float64 conv."""
    rng = np.random.default_rng(17)
    parts = tuple(jnp.asarray(rng.standard_normal((2, 8, 10, c)), jnp.float32) for c in channels)
    weight = jnp.asarray(rng.standard_normal((3, 3, sum(channels), 12)) / 20, jnp.float32)
    same = ((1, 1), (1, 1))
    expected = _float64_conv(np.concatenate([np.asarray(p, np.float64) for p in parts], axis=-1),
                             np.asarray(weight, np.float64), strides, same, (1, 1))
    out_grad = jnp.asarray(rng.standard_normal(expected.shape), jnp.float32)

    def gradients(onednn_convs):
        def vjp(parts, w):  # the settings hold where the backward pass is traced too
            with layers.prefer_tap_kernel_gradients(min_macs=0), layers.onednn_step_convolutions(onednn_convs):
                y, pullback = jax.vjp(lambda p, w: layers.conv2d_of_concatenated(p, w, strides, same), parts, w)
                return y, *pullback(out_grad)

        return jax.jit(vjp).lower(parts, weight).as_text(), jax.jit(vjp)(parts, weight)

    text, (y, part_grads, kernel_grad) = gradients(True)
    xla_text, (xla_y, xla_part_grads, xla_kernel_grad) = gradients(False)
    assert text.count("__onednn$convolution") == onednn_convs
    assert "stablehlo.convolution" not in text and "__onednn$convolution" not in xla_text
    scale = np.abs(expected).max()
    assert np.all(np.abs(np.asarray(y, np.float64) - expected) <= 1e-6 * np.abs(expected) + 1e-6 * scale)
    for got, want in zip((y, *part_grads, kernel_grad), (xla_y, *xla_part_grads, xla_kernel_grad)):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(np.asarray(want)).max())
