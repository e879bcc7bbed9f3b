"""Selective-RAFT: parity with the official code, architecture options, shape checks."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selective_jax import parity
from selective_jax.convert import convert_state_dict
from selective_jax.errors import ConfigError
from selective_jax.models import official
from selective_jax.models.config import RAFTConfig
from selective_jax.models.raft import RAFTStereo
from selective_jax.models.registry import get_model_spec
from selective_jax.parts.correlation import (
    MatchPyramid,
    OnTheFlyMatches,
    correlation_pyramid,
    correlation_volume,
    lookup_pyramid,
)
from tests.test_eval import random_variables

FIXTURE = Path(__file__).parent / "fixtures" / "selective_raft.json"
SELECTIVE_RAFT = get_model_spec("selective_raft")


@pytest.fixture(scope="module")
def raft_fixture():
    return parity.Fixture.load(FIXTURE)


@pytest.fixture(scope="module")
def parity_rows(raft_fixture, optimized_compilation):
    with optimized_compilation():
        return parity.run_parity(raft_fixture)


def test_every_parity_row_passes(parity_rows):
    failed = [row for row in parity_rows if not row.passed]
    assert not failed, parity.format_table(parity_rows)


def test_parity_covers_every_array_the_model_produces(parity_rows, raft_fixture):
    compared = {row.name for row in parity_rows}
    produced = {
        k for k in raft_fixture.arrays if k not in ("image1", "image2", "disp_gt", "valid_gt")
    }
    assert produced | {parity.INFERENCE_FORWARD_ROW} <= compared


def test_parity_detects_a_wrong_parameter(raft_fixture):
    """The harness is not vacuous: perturbing one official tensor breaks the forward rows."""
    manifest = raft_fixture.manifest
    state = parity.fixture_state_dict(manifest, raft_fixture.meta["seed"])
    state["update_block.disp_head.conv2.bias"] = state["update_block.disp_head.conv2.bias"] + 0.5
    config = SELECTIVE_RAFT.config_from_official(raft_fixture.meta["arch"])
    variables = convert_state_dict(state, SELECTIVE_RAFT, config)
    image1 = jnp.asarray(raft_fixture.arrays["image1"][None], jnp.float32)
    image2 = jnp.asarray(raft_fixture.arrays["image2"][None], jnp.float32)
    arrays = official.RAFT_PARITY.forward(RAFTStereo(config), variables, image1, image2, 2)
    ref = raft_fixture.arrays["delta_disp"][:2]
    assert np.max(np.abs(arrays["delta_disp"] - ref)) > 0.4


def test_trainable_parameter_count():
    shapes = SELECTIVE_RAFT.variable_shapes(SELECTIVE_RAFT.config())
    count = sum(int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(shapes["params"]))
    assert count == 11_654_706


def test_fixture_arch_is_the_default_config(raft_fixture):
    assert SELECTIVE_RAFT.config_from_official(raft_fixture.meta["arch"]) == SELECTIVE_RAFT.config()


def _lowered_size(iters: int) -> int:
    model = RAFTStereo(SELECTIVE_RAFT.config())
    image = jnp.zeros((1, 32, 32, 3))
    variables = SELECTIVE_RAFT.variable_shapes(SELECTIVE_RAFT.config())

    def forward(variables, image1, image2):
        return model.apply(variables, image1, image2, iters=iters, test_mode=True)

    return len(jax.jit(forward).lower(variables, image, image).as_text())


def test_iterations_are_a_scan_not_an_unrolled_loop():
    size4, size32 = _lowered_size(4), _lowered_size(32)
    # An unrolled loop would grow by ~28 update blocks (hundreds of kB of HLO).
    assert size32 < 1.02 * size4, (size4, size32)


@pytest.fixture(scope="module")
def tiny_variables():
    config = SELECTIVE_RAFT.config()
    # Drawn on the host: initialising the full model op by op took 37 s.
    return RAFTStereo(config), random_variables(config)


def test_test_mode_equals_last_training_prediction(tiny_variables):
    """Also where test mode computes the upsampling mask only at the last iteration."""
    model, variables = tiny_variables
    rng = np.random.default_rng(0)
    image1 = jnp.asarray(rng.uniform(0, 255, (1, 32, 64, 3)), jnp.float32)
    image2 = jnp.asarray(np.roll(np.asarray(image1), -3, axis=2))
    final, state = model.apply(variables, image1, image2, iters=3, test_mode=True, mutable=["intermediates"])
    sequence, trained = model.apply(variables, image1, image2, iters=3, mutable=["intermediates"])
    assert sequence["disp_preds"].shape == (3, 1, 32, 64)
    assert final.shape == (1, 32, 64)
    np.testing.assert_allclose(final, sequence["disp_preds"][-1], atol=1e-5)
    test_masks = state["intermediates"]["refinement"]["mask"][0]
    train_masks = trained["intermediates"]["refinement"]["mask"][0]
    assert not np.any(test_masks[:-1]) and np.all(np.any(train_masks != 0, axis=(1, 2, 3, 4)))
    np.testing.assert_allclose(test_masks[-1], train_masks[-1], atol=1e-6)


def test_disp_init_is_where_the_first_lookup_happens(tiny_variables):
    """With ``disp_init`` d, the first iteration samples the correlation at x - d."""
    model, variables = tiny_variables
    rng = np.random.default_rng(1)
    image1 = jnp.asarray(rng.uniform(0, 255, (1, 32, 64, 3)), jnp.float32)
    image2 = jnp.asarray(rng.uniform(0, 255, (1, 32, 64, 3)), jnp.float32)
    disp_init = jnp.asarray(rng.uniform(0, 6, (1, 8, 16)), jnp.float32)
    _, state = model.apply(
        variables, image1, image2, iters=1, test_mode=True, disp_init=disp_init,
        mutable=["intermediates"],
    )
    inter = state["intermediates"]
    pyramid = correlation_pyramid(
        correlation_volume(inter["fmap1"][0], inter["fmap2"][0]), model.config.corr_levels
    )
    x = jnp.arange(16, dtype=jnp.float32) - disp_init
    expected = lookup_pyramid(pyramid, x, model.config.corr_radius)
    np.testing.assert_allclose(inter["refinement"]["lookup"][0][0], expected, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="disp_init must have shape"):
        model.apply(variables, image1, image2, iters=1, disp_init=jnp.zeros((1, 4, 4)))


def test_on_the_fly_lookups_equal_the_stored_pyramid():
    """RAFT-Stereo's ``alt`` correlation: the same taps without the volume, at every level
    (an odd width at 1/2 and 1/4 drops its last column, as the pooling does), inside and
    outside the row."""
    rng = np.random.default_rng(0)
    fmap1, fmap2 = (jnp.asarray(rng.standard_normal((2, 6, 37, 32)), jnp.float32) for _ in range(2))
    coords0 = jnp.broadcast_to(jnp.arange(37, dtype=jnp.float32), (2, 6, 37))
    coords1 = coords0 - jnp.asarray(rng.uniform(-3, 30, (2, 6, 37)), jnp.float32)
    stored = MatchPyramid(correlation_pyramid(correlation_volume(fmap1, fmap2), 3), coords0).lookup(coords1, 4)
    on_the_fly = OnTheFlyMatches.build(fmap1, fmap2, 3, coords0).lookup(coords1, 4)
    assert on_the_fly.shape == stored.shape == (2, 6, 37, 27)
    np.testing.assert_allclose(on_the_fly, stored, atol=2e-6)
    spec = get_model_spec("raft_stereo")
    assert spec.config_from_official({"corr_implementation": "alt_cuda"}).corr_implementation == "alt"
    assert spec.config_from_official({"corr_implementation": "reg_cuda"}).corr_implementation == "reg"


@pytest.mark.parametrize(
    "shape1, shape2, message",
    [
        ((1, 32, 64, 3), (1, 32, 48, 3), "differ in shape"),
        ((1, 40, 64, 3), (1, 40, 64, 3), "not divisible by 16"),
        ((1, 32, 64), (1, 32, 64), "NHWC RGB"),
        ((1, 32, 64, 1), (1, 32, 64, 1), "NHWC RGB"),
    ],
)
def test_bad_input_shapes_are_refused(tiny_variables, shape1, shape2, message):
    model, variables = tiny_variables
    with pytest.raises(ValueError, match=message):
        model.apply(variables, jnp.zeros(shape1), jnp.zeros(shape2), iters=1)


@pytest.mark.parametrize(
    "options",
    [
        {"n_gru_layers": 1},
        {"n_gru_layers": 2, "corr_levels": 2, "corr_radius": 3},
        {"n_downsample": 3, "hidden_dim": 64, "small_kernel_size": 3, "large_kernel_size": 5},
    ],
)
def test_architecture_options_build_and_run(options):
    config = SELECTIVE_RAFT.config(**options)
    model = RAFTStereo(config)
    size = 2 * SELECTIVE_RAFT.size_multiple(config)
    image = jnp.full((1, size, size, 3), 128.0)
    variables = model.init(jax.random.PRNGKey(0), image, image, iters=1)
    out = model.apply(variables, image, image, iters=2)["disp_preds"]
    assert out.shape == (2, 1, size, size)
    assert np.all(np.isfinite(out))
    kernel = variables["params"]["refinement"]["update_block"]["encoder"]["convc1"]["kernel"]
    assert kernel.shape[2] == config.corr_levels * (2 * config.corr_radius + 1)


@pytest.mark.parametrize(
    "options, message",
    [
        ({"n_gru_layers": 4}, "n_gru_layers"),
        ({"hidden_dim": 100}, "multiple of 16"),
        ({"small_kernel_size": 2}, "odd"),
        ({"dtype": "int8"}, "dtype"),
    ],
)
def test_invalid_configs_are_refused(options, message):
    with pytest.raises(ConfigError, match=message):
        SELECTIVE_RAFT.config(**options)


def test_fixture_manifest_matches_the_model_with_one_gru_level(raft_fixture):
    """With n_gru_layers=1 the official block never runs gru04: its checkpoint tensors
    (for the 1-level input width) are accepted and dropped, the rest must fit."""
    config = SELECTIVE_RAFT.config(n_gru_layers=1)
    expected = SELECTIVE_RAFT.variable_shapes(config)
    assert "gru04" not in expected["params"]["refinement"]["update_block"]
    assert "gru08" not in expected["params"]["refinement"]["update_block"]
    state = {
        k: v
        for k, v in parity.fixture_state_dict(raft_fixture.manifest, 0).items()
        if not k.startswith(("update_block.gru08.", "update_block.gru16."))
    }
    variables = convert_state_dict(state, SELECTIVE_RAFT, config)
    assert "gru04" not in variables["params"]["refinement"]["update_block"]


def test_config_json_round_trip():
    config = SELECTIVE_RAFT.config(n_gru_layers=2, dtype="bfloat16")
    assert RAFTConfig(**json.loads(json.dumps(config.__dict__))) == config


def windowed_kernel_gradient(x, out_grad, kernel, stride, padding, dilation):
    """A 2D conv's kernel gradient in float64: per tap, the (padded, strided) input window
    it meets times the output gradient, summed over batch and pixels."""
    padded = np.pad(x, ((0, 0), *padding, (0, 0)))
    out_h, out_w = out_grad.shape[1:3]
    expected = np.zeros((*kernel, x.shape[-1], out_grad.shape[-1]))
    for i, j in np.ndindex(*kernel):
        top, left = i * dilation[0], j * dilation[1]
        window = padded[:, top:top + stride[0] * (out_h - 1) + 1:stride[0], left:left + stride[1] * (out_w - 1) + 1:stride[1]]
        expected[i, j] = np.einsum("nhwc,nhwo->co", window, out_grad)
    return expected


@pytest.mark.parametrize("form", ["per_tap", "patches", "patches_by_rows"])
@pytest.mark.parametrize(
    "in_channels, out_channels, kernel, stride, padding, dilation",
    [
        (5, 7, (3, 3), (1, 1), ((1, 1), (1, 1)), (1, 1)),  # the window copy is of the input
        (6, 6, (3, 3), (1, 1), ((1, 1), (1, 1)), (1, 1)),
        (9, 4, (3, 3), (1, 1), ((1, 1), (1, 1)), (1, 1)),  # ... of the output gradient
        (9, 4, (3, 5), (1, 1), ((0, 1), (2, 1)), (1, 1)),
        (9, 4, (3, 3), (1, 1), ((2, 2), (2, 2)), (2, 2)),
        (4, 6, (7, 7), (2, 2), ((3, 3), (3, 3)), (1, 1)),
        (9, 4, (3, 3), (2, 1), ((1, 0), (0, 1)), (1, 1)),
        (6, 3, (1, 1), (1, 1), ((0, 0), (0, 0)), (1, 1)),
    ],
)
def test_conv_kernel_gradient_by_taps_is_the_convolutions_gradient(
    monkeypatch, form, in_channels, out_channels, kernel, stride, padding, dilation
):
    """The "taps" kernel gradient (CPU's training default), per tap or by patches (of the
    input, or of the output gradient where the conv narrows; all at once, or one row at a
    time), against a float64 numpy sum of the input window each tap meets times the output
    gradient; the forward is XLA's own, so equal to the "xla" lowering's, and so is the input
    gradient (by stride phases where the conv is strided: the same sums to float32 rounding)."""
    from selective_jax.parts import layers

    monkeypatch.setattr(layers, "PATCH_MAX_COLUMNS", 0 if form == "per_tap" else layers.PATCH_MAX_COLUMNS)
    monkeypatch.setattr(layers, "PATCH_BLOCK_BYTES", 1 if form == "patches_by_rows" else layers.PATCH_BLOCK_BYTES)
    rng = np.random.default_rng(3)
    x = rng.standard_normal((2, 11, 13, in_channels))
    weight = rng.standard_normal((*kernel, in_channels, out_channels))

    def convolve(kernel_gradient):
        return lambda x, w: layers.conv2d(x, w, stride, padding, dilation, kernel_gradient)

    inputs = jnp.asarray(x, jnp.float32), jnp.asarray(weight, jnp.float32)
    out_grad = rng.standard_normal(jax.eval_shape(convolve("xla"), *inputs).shape)

    def run(kernel_gradient):
        outputs, vjp = jax.vjp(convolve(kernel_gradient), *inputs)
        return outputs, *vjp(jnp.asarray(out_grad, jnp.float32))

    y_taps, x_grad_taps, kernel_grad_taps = run("taps")
    y_xla, x_grad_xla, kernel_grad_xla = run("xla")
    expected = windowed_kernel_gradient(x, out_grad, kernel, stride, padding, dilation)
    scale = np.abs(expected).max()
    np.testing.assert_allclose(np.asarray(kernel_grad_taps), expected, atol=2e-6 * scale)
    np.testing.assert_allclose(np.asarray(kernel_grad_xla), expected, atol=2e-6 * scale)
    np.testing.assert_array_equal(np.asarray(y_taps), np.asarray(y_xla))
    assert_input_gradient_matches(x_grad_taps, x_grad_xla, stride)


def assert_input_gradient_matches(got, xla, stride):
    """Equal to XLA's input gradient; by stride phases (a strided conv) to float32 rounding."""
    if stride == (1, 1):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(xla))
    else:
        np.testing.assert_allclose(np.asarray(got), np.asarray(xla), atol=1e-6 * np.abs(np.asarray(xla)).max())


@pytest.mark.parametrize("form", ["per_tap", "patches", "patches_by_rows"])
@pytest.mark.parametrize(
    "part_channels, out_channels, kernel, stride, padding, dilation",
    [
        ((3, 4, 2), 4, (3, 3), (1, 1), ((1, 1), (1, 1)), (1, 1)),  # patches of the output gradient
        ((3, 4, 2), 12, (3, 3), (1, 1), ((1, 1), (1, 1)), (1, 1)),  # ... of the input parts
        ((5, 4), 3, (3, 5), (1, 1), ((0, 1), (2, 1)), (1, 1)),
        ((5, 4), 3, (3, 3), (1, 1), ((2, 2), (2, 2)), (2, 2)),
        ((5, 4), 3, (3, 3), (2, 1), ((1, 0), (0, 1)), (1, 1)),
        ((3, 4), 2, (1, 1), (1, 1), ((0, 0), (0, 0)), (1, 1)),
    ],
)
def test_conv_of_parts_kernel_gradient_by_taps_is_the_convolutions_gradient(
    monkeypatch, form, part_channels, out_channels, kernel, stride, padding, dilation
):
    """A conv of parts (a recurrent gate's) under the "taps" kernel gradient takes one
    kernel gradient for its whole kernel, the parts side by side (one loop of patches, not
    one per part), against a float64 numpy sum over the concatenation's tap windows; the
    forward and the parts' input gradients are those of the parts' XLA convolutions."""
    from selective_jax.parts import layers

    monkeypatch.setattr(layers, "PATCH_MAX_COLUMNS", 0 if form == "per_tap" else layers.PATCH_MAX_COLUMNS)
    monkeypatch.setattr(layers, "PATCH_BLOCK_BYTES", 1 if form == "patches_by_rows" else layers.PATCH_BLOCK_BYTES)
    rng = np.random.default_rng(5)
    parts = [rng.standard_normal((2, 11, 13, c)) for c in part_channels]
    weight = rng.standard_normal((*kernel, sum(part_channels), out_channels))
    inputs = tuple(jnp.asarray(x, jnp.float32) for x in parts), jnp.asarray(weight, jnp.float32)

    def convolve(parts, w):
        return layers.conv2d_of_concatenated(parts, w, stride, padding, dilation)

    out_grad = rng.standard_normal(jax.eval_shape(convolve, *inputs).shape)

    def run(taps):
        def gradients():
            with layers.prefer_tap_kernel_gradients(taps):
                outputs, vjp = jax.vjp(convolve, *inputs)
                return outputs, *vjp(jnp.asarray(out_grad, jnp.float32))

        loops = str(jax.make_jaxpr(gradients)()).count("scan[")
        return loops, jax.jit(gradients)()

    taps_loops, (y_taps, x_grads_taps, kernel_grad_taps) = run(True)
    _, (y_xla, x_grads_xla, _) = run(False)
    assert taps_loops == (form != "per_tap" and kernel != (1, 1))
    expected = windowed_kernel_gradient(np.concatenate(parts, axis=-1), out_grad, kernel, stride, padding, dilation)
    np.testing.assert_allclose(np.asarray(kernel_grad_taps), expected, atol=2e-6 * np.abs(expected).max())
    np.testing.assert_array_equal(np.asarray(y_taps), np.asarray(y_xla))
    for got, want in zip(x_grads_taps, x_grads_xla):
        assert_input_gradient_matches(got, want, stride)


@pytest.mark.parametrize(
    "kernel, stride, padding, size",
    [
        ((3, 3), (2, 2), ((1, 1), (1, 1)), (12, 14)),  # the encoders' downsampling convs
        ((3, 3), (2, 2), ((1, 1), (1, 1)), (11, 13)),  # odd sizes: phases of unequal rows
        ((7, 7), (2, 2), ((3, 3), (3, 3)), (12, 10)),  # a stem
        ((3, 3), (2, 1), ((1, 0), (0, 1)), (9, 8)),
        ((3, 3), (3, 3), ((0, 2), (1, 1)), (13, 13)),
        ((2, 2), (4, 4), ((0, 0), (1, 0)), (9, 9)),  # a stride beyond the kernel: pixels no tap meets
    ],
)
def test_strided_conv_input_gradient_by_stride_phases_is_the_convolutions(kernel, stride, padding, size):
    """A strided conv's input gradient by stride phases (``layers._strided_input_gradient``,
    the CPU training step's) against XLA's float64 one, the output gradient dilated by the
    stride: the same sums."""
    from selective_jax.parts import layers

    with jax.enable_x64(True):
        rng = np.random.default_rng(6)
        weight = jnp.asarray(rng.standard_normal((*kernel, 3, 5)))
        x = jnp.zeros((2, *size, 3), jnp.float64)
        convolve = lambda x: jax.lax.conv_general_dilated(x, weight, stride, padding, dimension_numbers=("NHWC", "HWIO", "NHWC"))  # noqa: E731
        out_grad = jnp.asarray(rng.standard_normal(jax.eval_shape(convolve, x).shape))
        expected = jax.vjp(convolve, x)[1](out_grad)[0]
        got = layers._strided_input_gradient(out_grad, weight, x.shape, stride, padding)
        assert got.shape == expected.shape and got.dtype == expected.dtype
        np.testing.assert_allclose(np.asarray(got), np.asarray(expected), rtol=0, atol=1e-12)


@pytest.mark.parametrize("stride, padding", [((1, 1), ((0, 0), (0, 0))), ((2, 2), ((0, 0), (0, 0))), ((2, 1), ((1, 0), (0, 2)))])
def test_cpu_pointwise_conv_is_a_matrix_product_with_the_convolutions_values(stride, padding):
    """On CPU a 1x1 conv is a product over the channels (``layers._pointwise_conv2d``; no
    XLA convolution in it): its output, input gradient and kernel gradient are a float64
    numpy sum over the (padded, strided) pixels'."""
    from selective_jax.parts import layers

    rng = np.random.default_rng(4)
    x, weight = rng.standard_normal((2, 9, 11, 6)), rng.standard_normal((1, 1, 6, 5))
    convolve = lambda x, w: layers.conv2d(x, w, stride, padding, kernel_gradient="xla")  # noqa: E731
    inputs = jnp.asarray(x, jnp.float32), jnp.asarray(weight, jnp.float32)
    primitives = {e.primitive.name for e in jax.make_jaxpr(convolve)(*inputs).jaxpr.eqns}
    assert ("conv_general_dilated" in primitives) is (jax.default_backend() != "cpu"), primitives
    pixels = np.pad(x, ((0, 0), *padding, (0, 0)))[:, ::stride[0], ::stride[1]]
    out_grad = rng.standard_normal((*pixels.shape[:3], 5))
    y, vjp = jax.vjp(convolve, *inputs)
    x_grad, kernel_grad = vjp(jnp.asarray(out_grad, jnp.float32))
    padded_grad = np.zeros(np.pad(x, ((0, 0), *padding, (0, 0))).shape)
    padded_grad[:, ::stride[0], ::stride[1]] = out_grad @ weight[0, 0].T
    (top, bottom), (left, right) = padding
    expected_x_grad = padded_grad[:, top:padded_grad.shape[1] - bottom, left:padded_grad.shape[2] - right]
    for got, expected in [(y, pixels @ weight[0, 0]), (x_grad, expected_x_grad),
                          (kernel_grad, np.einsum("nhwc,nhwo->co", pixels, out_grad)[None, None])]:
        np.testing.assert_allclose(np.asarray(got), expected, atol=2e-6 * np.abs(expected).max())


@pytest.mark.parametrize(
    "batch, height, width, in_channels, out_channels",
    [(1, 8, 12, 128, 64), (2, 7, 9, 160, 96)],  # odd sizes: a tile row and column beyond the edge, cropped
)
def test_cpu_gate_conv_is_winograd_forward_and_xla_differentiated(batch, height, width, in_channels, out_channels):
    """Where nothing differentiates it, a wide 3x3 same conv on CPU is Winograd's F(2x2,
    3x3) (``layers.winograd_applies``): no XLA convolution in it, and within float32
    rounding of a float64 direct conv, as XLA's own is. Differentiated, it is XLA's
    conv, outputs and gradients the same as with Winograd off."""
    from selective_jax.parts import layers

    rng = np.random.default_rng(5)
    x = rng.standard_normal((batch, height, width, in_channels))
    weight = rng.standard_normal((3, 3, in_channels, out_channels)) / np.sqrt(9 * in_channels)
    bias = rng.standard_normal(out_channels)
    padded = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    expected = bias + sum(np.einsum("nhwc,co->nhwo", padded[:, i:i + height, j:j + width], weight[i, j])
                          for i, j in np.ndindex(3, 3))
    inputs = tuple(jnp.asarray(a, jnp.float32) for a in (x, weight, bias))
    same = ((1, 1), (1, 1))

    def convolve(x, w, b):
        return layers.conv2d(x, w, (1, 1), same, bias=b)

    on_cpu = jax.default_backend() == "cpu"
    assert not layers.winograd_applies(inputs[0], inputs[1], (1, 1), same, (1, 1))  # outside the iterations
    with layers.cpu_conv_forms():
        assert layers.winograd_applies(inputs[0], inputs[1], (1, 1), same, (1, 1)) is on_cpu
        assert ("convolution" not in jax.jit(convolve).lower(*inputs).as_text()) is on_cpu
        winograd = jax.jit(lambda *a: convolve(*a))(*inputs)
        y, vjp = jax.vjp(convolve, *inputs)
        grads = vjp(out_grad := jnp.asarray(rng.standard_normal(expected.shape), jnp.float32))
    with layers.cpu_conv_forms(False), layers.cpu_conv_forms():  # off holds inside
        direct_forward = jax.jit(lambda *a: convolve(*a))  # a fresh function: jit reuses a trace
        assert "convolution" in direct_forward.lower(*inputs).as_text()
        direct = direct_forward(*inputs)
        direct_grads = jax.vjp(convolve, *inputs)[1](out_grad)
    scale = np.abs(expected).max()
    np.testing.assert_allclose(np.asarray(direct), expected, atol=2e-6 * scale)
    np.testing.assert_allclose(np.asarray(winograd), expected, atol=2e-6 * scale)
    np.testing.assert_array_equal(np.asarray(y), np.asarray(direct))
    for got, want in zip(grads, direct_grads):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


@pytest.mark.parametrize(
    "change",
    ["stride", "padding", "narrow", "bfloat16", "large"],
)
def test_other_convs_stay_xlas(monkeypatch, change):
    from selective_jax.parts import layers

    gate = x, weight = jnp.zeros((1, 8, 8, 128)), jnp.zeros((3, 3, 128, 64))
    strides, padding = (1, 1), ((1, 1), (1, 1))
    if change == "stride":
        strides = (2, 2)
    elif change == "padding":
        padding = ((0, 0), (0, 0))
    elif change == "narrow":
        x, weight = jnp.zeros((1, 8, 8, 64)), jnp.zeros((3, 3, 64, 64))
    elif change == "bfloat16":
        x, weight = x.astype(jnp.bfloat16), weight.astype(jnp.bfloat16)
    else:
        monkeypatch.setattr(layers, "CPU_CONV_FORM_MAX_INPUT_BYTES", x.nbytes - 1)
    with layers.cpu_conv_forms():
        assert layers.winograd_applies(*gate, (1, 1), ((1, 1), (1, 1)), (1, 1)) is (
            jax.default_backend() == "cpu" and change != "large")
        assert not layers.winograd_applies(x, weight, strides, padding, (1, 1))
