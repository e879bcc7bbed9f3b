"""Selective-IGEV: parity with the official code, parameter count, converter, scan, layers."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from selective_jax import parity
from selective_jax.convert import CheckpointError, convert_state_dict, load_backbone, to_flax_layout
from selective_jax.errors import ConfigError
from selective_jax.models.config import IGEVConfig
from selective_jax.models.igev import IGEVStereo
from selective_jax.models.registry import get_model_spec
from selective_jax.parts.aggregation import group_correlation_volume
from selective_jax.parts.conv_blocks import BatchNorm3d, Conv2x, ConvTranspose
from selective_jax.parts.correlation import lookup_row
from selective_jax.parts.geometry import lookup_disparity_axis
from selective_jax.parts.layers import CONV3D_LOWERINGS, conv, conv3d
from selective_jax.parts.mobilenet import FEATURE_GROUPS, DepthwiseConv3x3
from tests.test_eval import random_variables

FIXTURE = Path(__file__).parent / "fixtures" / "selective_igev.json"
SELECTIVE_IGEV = get_model_spec("selective_igev")
INPUTS = ("image1", "image2", "disp_gt", "valid_gt")


@pytest.fixture(scope="module")
def igev_fixture():
    return parity.Fixture.load(FIXTURE)


@pytest.fixture(scope="module")
def parity_rows(igev_fixture, optimized_compilation):
    with optimized_compilation():
        return parity.run_parity(igev_fixture)


@pytest.fixture(scope="module")
def official_state(igev_fixture):
    return parity.fixture_state_dict(igev_fixture.manifest, igev_fixture.meta["seed"])


@pytest.fixture(scope="module")
def converted(official_state):
    return convert_state_dict(official_state, SELECTIVE_IGEV, SELECTIVE_IGEV.config())


def test_every_parity_row_passes(parity_rows):
    failed = [row for row in parity_rows if not row.passed]
    assert not failed, parity.format_table(parity_rows)


def test_parity_covers_every_array_of_the_fixture(parity_rows, igev_fixture):
    compared = {row.name for row in parity_rows}
    assert set(igev_fixture.arrays) - set(INPUTS) | {parity.INFERENCE_FORWARD_ROW} == compared


def test_fixture_arch_is_the_default_config(igev_fixture):
    assert SELECTIVE_IGEV.config_from_official(igev_fixture.meta["arch"]) == SELECTIVE_IGEV.config()


def test_trainable_parameter_count(igev_fixture):
    """13,140,932 as the paper and the official count: the Flax model holds all of them
    but the 16 of a BatchNorm3d that the official hourglass builds and never applies."""
    shapes = SELECTIVE_IGEV.variable_shapes(SELECTIVE_IGEV.config())
    count = sum(int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(shapes["params"]))
    unused = SELECTIVE_IGEV.keys.unused_prefixes(SELECTIVE_IGEV.config())
    never_applied = sum(
        int(np.prod(shape))
        for key, shape, _, alias in igev_fixture.manifest
        if key.startswith(unused) and key.endswith(("weight", "bias")) and alias is None
    )
    assert never_applied == 16
    assert count + never_applied == igev_fixture.meta["n_params"] == 13_140_932


def test_config_round_trips_through_json_and_validates():
    config = SELECTIVE_IGEV.config(hidden_dims=[96, 96, 96], max_disp=768, n_gru_layers=2)
    assert config.hidden_dims == (96, 96, 96)
    assert IGEVConfig(**json.loads(json.dumps(dataclasses.asdict(config)))) == config
    for bad, message in (
        ({"hidden_dims": (128, 64, 128)}, "three equal"),
        ({"max_disp": 200}, "multiple of 32"),
        ({"n_downsample": 3}, "n_downsample must be 2"),
        ({"large_kernel_size": 4}, "odd"),
    ):
        with pytest.raises(ConfigError, match=message):
            SELECTIVE_IGEV.config(**bad)


def test_converter_names_missing_unexpected_and_misshaped_keys(official_state):
    state = dict(official_state)
    del state["cost_agg.agg_0.1.conv.weight"]
    state["cost_agg.agg_9.0.conv.weight"] = np.zeros((8, 8, 1, 1, 1), np.float32)
    state["spx_gru.0.weight"] = np.zeros((64, 9, 3, 3), np.float32)
    with pytest.raises(CheckpointError) as error:
        convert_state_dict(state, SELECTIVE_IGEV, SELECTIVE_IGEV.config())
    message = str(error.value)
    assert "1 missing: params/cost_agg/agg_0_1/conv/kernel" in message
    assert "1 unexpected: cost_agg.agg_9.0.conv.weight" in message
    assert "1 mis-shaped: spx_gru.0.weight (64, 9, 3, 3) (expected (64, 9, 4, 4))" in message


def test_converter_flips_transposed_kernels(official_state, converted):
    torch_kernel = official_state["cost_agg.conv3_up.conv.weight"]  # (in, out, 4, 4, 4)
    flax_kernel = converted["params"]["cost_agg"]["conv3_up"]["conv"]["kernel"]
    np.testing.assert_array_equal(flax_kernel[3, 2, 0], torch_kernel[:, :, 0, 1, 3])


def _timm_state_dict(official_state):
    """An ImageNet-style mobilenetv2_100 state dict (timm's names) holding the fixture's
    backbone tensors, plus the parts of timm's model that the official code drops."""
    timm = {}
    for key, value in official_state.items():
        if not key.startswith("feature.") or key.startswith(("feature.deconv", "feature.conv4")):
            continue
        key = key[len("feature."):]
        if key.startswith("block"):
            group, position, index, rest = key[len("block"):].split(".", 3)
            stage = FEATURE_GROUPS[int(group)][int(position)]
            key = f"blocks.{stage}.{index}.{rest}"
        timm[key] = value
    timm["blocks.6.0.conv_pw.weight"] = np.ones((960, 160, 1, 1), np.float32)
    timm["conv_head.weight"] = np.ones((1280, 320, 1, 1), np.float32)
    for leaf in ("weight", "bias", "running_mean", "running_var"):
        timm[f"bn2.{leaf}"] = np.ones((1280,), np.float32)
    timm["classifier.weight"] = np.ones((1000, 1280), np.float32)
    timm["classifier.bias"] = np.ones((1000,), np.float32)
    return timm


def test_imagenet_backbone_loads_into_the_feature_network_alone(official_state, converted):
    timm = _timm_state_dict(official_state)
    assert "blocks.4.2.conv_pwl.weight" in timm  # the official block3.1.2
    zeros = jax.tree_util.tree_map(
        lambda leaf: np.zeros(leaf.shape, np.float32), SELECTIVE_IGEV.variable_shapes(SELECTIVE_IGEV.config())
    )
    loaded = traverse_util.flatten_dict(load_backbone(zeros, timm))
    reference = traverse_util.flatten_dict(converted)
    backbone = [path for path in loaded if path[1] == "feature" and not path[2].startswith(("deconv", "conv4"))]
    # stem, one depthwise-separable and 15 inverted-residual blocks: 48 convs, 48 batch norms
    assert len(backbone) == 48 + 48 * 4
    for path in backbone:
        np.testing.assert_array_equal(loaded[path], reference[path], err_msg="/".join(path))
    untouched = [path for path in loaded if path not in backbone]
    assert untouched and all(not np.any(loaded[path]) for path in untouched)


def test_imagenet_backbone_refuses_a_wrong_state_dict(official_state):
    timm = _timm_state_dict(official_state)
    del timm["blocks.3.2.bn2.running_var"]
    timm["blocks.2.0.conv_dw.weight"] = np.zeros((144, 1, 5, 5), np.float32)
    timm["stem.weight"] = np.zeros((1,), np.float32)
    variables = SELECTIVE_IGEV.variable_shapes(SELECTIVE_IGEV.config())
    with pytest.raises(CheckpointError) as error:
        load_backbone(variables, timm)
    message = str(error.value)
    assert "1 missing: batch_stats/feature/block3_0_2/bn2/var" in message
    assert "1 unexpected: stem.weight" in message
    assert "1 mis-shaped: blocks.2.0.conv_dw.weight (144, 1, 5, 5) (expected (144, 1, 3, 3))" in message


def _lowered_size(iters: int) -> int:
    config = SELECTIVE_IGEV.config()
    model = IGEVStereo(config)
    image = jnp.zeros((1, 32, 32, 3))
    variables = SELECTIVE_IGEV.variable_shapes(config)

    def forward(variables, image1, image2):
        return model.apply(variables, image1, image2, iters=iters)["disp_preds"]

    return len(jax.jit(forward).lower(variables, image, image).as_text())


def test_iterations_are_a_scan():
    assert _lowered_size(32) < 1.02 * _lowered_size(4)


def test_image_size_must_be_a_multiple_of_32():
    model = IGEVStereo(SELECTIVE_IGEV.config())
    image = jnp.zeros((1, 48, 64, 3))
    with pytest.raises(ValueError, match="not divisible by 32"):
        jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), image, image, iters=1))


@pytest.mark.parametrize("lowering", CONV3D_LOWERINGS[1:])
def test_conv3d_matches_pytorch_semantics(lowering):
    """Against a direct numpy correlation of Conv3d(kernel 3, stride 2, padding 1) and
    of a 1x1x1 conv, in both lowerings, with a PyTorch-layout (out, in, k, k, k) weight."""
    rng = np.random.default_rng(1)
    x = rng.standard_normal((2, 4, 7, 6, 5))  # (N, C_in, D, H, W)
    for kernel, stride, pad in ((3, 2, 1), (1, 1, 0)):
        weight = rng.standard_normal((3, 4, kernel, kernel, kernel))
        bias = rng.standard_normal(3)
        padded = np.pad(x, ((0, 0), (0, 0), *[(pad, pad)] * 3))
        out_size = [(n + 2 * pad - kernel) // stride + 1 for n in x.shape[2:]]
        expected = np.zeros((2, 3, *out_size))
        for d, h, w in np.ndindex(*out_size):
            patch = padded[:, :, stride * d:stride * d + kernel, stride * h:stride * h + kernel,
                           stride * w:stride * w + kernel]
            expected[:, :, d, h, w] = np.einsum("nidhw,oidhw->no", patch, weight) + bias
        layer = conv(3, kernel_size=kernel, stride=stride, padding=pad, ndim=3, conv3d_lowering=lowering)
        params = {"kernel": to_flax_layout(weight.astype(np.float32)), "bias": bias.astype(np.float32)}
        y = layer.apply({"params": params}, jnp.asarray(np.moveaxis(x, 1, -1), jnp.float32))
        np.testing.assert_allclose(np.moveaxis(np.asarray(y), -1, 1), expected, atol=1e-5)
    with pytest.raises(ValueError, match="conv3d_lowering must be one of"):
        conv(3, ndim=3, conv3d_lowering="conv1d").init(jax.random.PRNGKey(0), jnp.zeros((1, 3, 3, 3, 4)))


@pytest.mark.parametrize("kernel, stride, pad, depth", [(3, 1, 1, 6), (3, 2, 1, 7), (1, 1, 0, 4), (4, 1, 0, 9)])
def test_conv3d_in_blocks_of_planes_is_the_whole_volumes(kernel, stride, pad, depth):
    """The "conv2d" lowering computing its output planes in blocks (as for volumes past
    CONV3D_BLOCK_BYTES), batch 2: the same output and gradients as all planes at once, to
    float32 rounding of the gradients' scale (the blocks' loop takes the CPU's matrix-product
    kernel gradients, the whole volume XLA's: the same sums in another order)."""
    rng = np.random.default_rng(4)
    x = jnp.asarray(rng.standard_normal((2, depth, 5, 6, 3)), jnp.float32)
    weight = jnp.asarray(rng.standard_normal((kernel, 3, 3, 3, 4)), jnp.float32)
    out_depth = (depth + 2 * pad - kernel) // stride + 1
    plane_bytes = 4 * max(stride * 5 * 6 * 3, 5 * 6 * 4)  # per batch item

    def convolve(block_bytes):
        return lambda x, w: conv3d(x, w, (stride, 1, 1), (pad, 1, 1), "conv2d", block_bytes)

    whole, whole_vjp = jax.vjp(convolve(None), x, weight)
    out_grad = jnp.asarray(rng.standard_normal(whole.shape), jnp.float32)
    assert whole.shape[1] == out_depth
    for planes_per_block in sorted({1, out_depth // 2 or 1}):
        blocked, blocked_vjp = jax.vjp(convolve(planes_per_block * plane_bytes), x, weight)
        np.testing.assert_allclose(np.asarray(blocked), np.asarray(whole), rtol=1e-6, atol=1e-5)
        for got, want in zip(blocked_vjp(out_grad), whole_vjp(out_grad)):
            scale = float(np.abs(np.asarray(want)).max())
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=2e-6 * scale)


def test_depthwise_conv_is_the_grouped_convolution():
    """The shifted-product depthwise conv against XLA's grouped convolution, the same
    parameter, strides 1 and 2, even and odd sizes."""
    rng = np.random.default_rng(2)
    for shape, stride in (((2, 6, 8, 5), 1), ((1, 7, 9, 5), 2), ((1, 8, 6, 5), 2)):
        x = jnp.asarray(rng.standard_normal(shape), jnp.float32)
        layer = DepthwiseConv3x3(shape[-1], stride)
        variables = layer.init(jax.random.PRNGKey(0), x)
        grouped = jax.lax.conv_general_dilated(
            x, variables["params"]["kernel"], (stride, stride), [(1, 1), (1, 1)],
            dimension_numbers=("NHWC", "HWIO", "NHWC"), feature_group_count=shape[-1],
        )
        np.testing.assert_allclose(np.asarray(layer.apply(variables, x)), np.asarray(grouped), atol=1e-5)


def test_conv2x_of_several_maps_is_each_maps_with_the_skips_share_computed_once():
    """Every iteration's upsampling merges with one stem (IGEV's ``spx_2_gru``): given the
    maps as a list, Conv2x returns each one's result, the merging conv split into each
    map's share and the skip's, computed once (no conv of the concatenation)."""
    rng = np.random.default_rng(0)
    maps = [jnp.asarray(rng.standard_normal((1, 4, 6, 16)), jnp.float32) for _ in range(3)]
    skip = jnp.asarray(rng.standard_normal((1, 8, 12, 4)), jnp.float32)
    layer = Conv2x(8, "batch")
    variables = layer.init(jax.random.PRNGKey(0), maps[0], skip)
    together = layer.apply(variables, maps, skip)
    for m, out in zip(maps, together):
        np.testing.assert_allclose(out, layer.apply(variables, m, skip), rtol=1e-5, atol=2e-6)  # float32 sums
    jaxpr = jax.make_jaxpr(lambda maps: layer.apply(variables, maps, skip))(maps).jaxpr
    kernels = [e.invars[1].aval.shape for e in jaxpr.eqns if e.primitive.name == "conv_general_dilated"]
    merging = sorted(shape[2] for shape in kernels if shape[-1] == 16)  # 2 x 8 output channels
    assert merging == [4, 8, 8, 8]  # the skip's 4 channels once, each map's 8


@pytest.mark.parametrize("lowering", CONV3D_LOWERINGS[1:])
def test_transposed_conv_matches_pytorch_semantics(lowering):
    """Against a direct scatter-add of ConvTranspose3d(kernel 4, stride 2, padding 1)
    with a PyTorch-layout (in, out, k, k, k) weight, loaded through the converter, in
    both lowerings."""
    rng = np.random.default_rng(0)
    weight = rng.standard_normal((5, 3, 4, 4, 4))
    x = rng.standard_normal((1, 5, 3, 2, 4))  # (N, C_in, D, H, W)
    out = np.zeros((1, 3, 2 * 3 + 2, 2 * 2 + 2, 2 * 4 + 2))
    for d, h, w in np.ndindex(3, 2, 4):
        out[:, :, 2 * d : 2 * d + 4, 2 * h : 2 * h + 4, 2 * w : 2 * w + 4] += np.einsum(
            "ni,iodhw->nodhw", x[:, :, d, h, w], weight
        )
    expected = out[:, :, 1:-1, 1:-1, 1:-1]  # padding 1 crops one voxel per side
    layer = ConvTranspose(3, 4, 2, 1, use_bias=False, ndim=3, conv3d_lowering=lowering)
    kernel = to_flax_layout(weight.astype(np.float32), transposed_conv=True)
    y = layer.apply({"params": {"kernel": kernel}}, jnp.asarray(np.moveaxis(x, 1, -1), jnp.float32))
    np.testing.assert_allclose(np.moveaxis(np.asarray(y), -1, 1), expected, atol=1e-5)


@pytest.mark.parametrize("features", [9, 20])  # one convolution, one per phase (ONE_CONVOLUTION_MAX_FEATURES)
@pytest.mark.parametrize("kernel_size, stride, padding", [(4, 2, 1), (3, 1, 1), (6, 2, 2), (5, 3, 1), (2, 2, 0)])
def test_transposed_conv_2d_matches_pytorch_semantics(features, kernel_size, stride, padding):
    """Against a direct scatter-add of ConvTranspose2d with a PyTorch-layout (in, out,
    k, k) weight, loaded through the converter; narrow outputs take one convolution over
    all phases, wider ones one per phase."""
    rng = np.random.default_rng(1)
    weight = rng.standard_normal((5, features, kernel_size, kernel_size))
    x = rng.standard_normal((2, 5, 3, 4))  # (N, C_in, H, W)
    out = np.zeros((2, features, 2 * stride + kernel_size, 3 * stride + kernel_size))
    for h, w in np.ndindex(3, 4):
        out[:, :, stride * h:stride * h + kernel_size, stride * w:stride * w + kernel_size] += np.einsum(
            "ni,iohw->nohw", x[:, :, h, w], weight
        )
    expected = out[:, :, padding:out.shape[2] - padding, padding:out.shape[3] - padding]
    layer = ConvTranspose(features, kernel_size, stride, padding, use_bias=False)
    kernel = to_flax_layout(weight.astype(np.float32), transposed_conv=True)
    y = layer.apply({"params": {"kernel": kernel}}, jnp.asarray(np.moveaxis(x, 1, -1), jnp.float32))
    np.testing.assert_allclose(np.moveaxis(np.asarray(y), -1, 1), expected, atol=1e-5)


def test_unrolled_iterations_upsample_one_by_one_as_the_batched_ones():
    """Unrolled (the CPU training step) each iteration is upsampled alone, rolled all in
    one batch: the same predictions."""
    spec = SELECTIVE_IGEV
    arch = {"hidden_dims": (16, 16, 16), "n_gru_layers": 1, "corr_radius": 2, "max_disp": 32}
    rng = np.random.default_rng(2)
    left, right = (jnp.asarray(rng.uniform(0, 255, (1, 32, 64, 3)), jnp.float32) for _ in range(2))
    predictions = {}
    for unroll in (True, False):
        config = spec.config(**arch, unroll_iterations=unroll)
        model = spec.build(config)
        variables = random_variables(config, model="selective_igev")
        forward = jax.jit(lambda v, model=model: model.apply(v, left, right, iters=3)["disp_preds"])
        predictions[unroll] = np.asarray(forward(variables))
    assert predictions[True].shape == (3, 1, 32, 64) and np.ptp(predictions[True]) > 0
    np.testing.assert_allclose(predictions[True], predictions[False], rtol=1e-5, atol=1e-5)


def test_batch_norm_3d_trains_like_pytorch():
    """Batch statistics (biased variance) normalise; the running averages move by
    momentum 0.1 towards the batch mean and the unbiased variance."""
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2, 3, 4, 5, 6)) * 3 + 1
    layer = BatchNorm3d()
    variables = {
        "params": {"scale": np.full(6, 2.0, np.float32), "bias": np.full(6, 0.5, np.float32)},
        "batch_stats": {"mean": np.zeros(6, np.float32), "var": np.ones(6, np.float32)},
    }
    y, state = layer.apply(variables, jnp.asarray(x, jnp.float32), train=True, mutable=["batch_stats"])
    axes = (0, 1, 2, 3)
    mean, var = x.mean(axes), x.var(axes)
    np.testing.assert_allclose(np.asarray(y), (x - mean) / np.sqrt(var + 1e-5) * 2 + 0.5, atol=1e-4)
    np.testing.assert_allclose(state["batch_stats"]["mean"], 0.1 * mean, rtol=1e-5)
    n = x.size // 6
    np.testing.assert_allclose(state["batch_stats"]["var"], 0.9 + 0.1 * var * n / (n - 1), rtol=1e-5)
    eval_y = layer.apply(variables, jnp.asarray(x, jnp.float32))
    np.testing.assert_allclose(np.asarray(eval_y), x / np.sqrt(1 + 1e-5) * 2 + 0.5, rtol=1e-5)


def test_group_correlation_volume_is_the_official_loop_also_past_the_width():
    """The official ``build_gwc_volume`` loop in numpy, 12 disparities over 10 columns:
    the planes at d >= the width are zero."""
    rng = np.random.default_rng(3)
    left, right = (rng.standard_normal((2, 3, 10, 16)).astype(np.float32) for _ in range(2))
    expected = np.zeros((2, 12, 3, 10, 4), np.float32)
    grouped_left, grouped_right = left.reshape(2, 3, 10, 4, 4), right.reshape(2, 3, 10, 4, 4)
    for d in range(10):
        expected[:, d, :, d:] = (grouped_left[:, :, d:] * grouped_right[:, :, : 10 - d]).mean(-1)
    volume = group_correlation_volume(jnp.asarray(left), jnp.asarray(right), 12, 4)
    np.testing.assert_allclose(np.asarray(volume), expected, atol=1e-6)


def test_geometry_lookup_along_the_disparity_axis_equals_the_row_lookup():
    """The geometry volume stays (B, D, H, W, C); its taps equal ``lookup_row`` on the
    transposed (B, H, W, C, D) copy, inside, across the ends and outside the range."""
    rng = np.random.default_rng(4)
    volume = jnp.asarray(rng.standard_normal((2, 12, 3, 5, 8)), jnp.float32)
    disp = jnp.asarray(rng.uniform(-6.0, 18.0, (2, 3, 5)), jnp.float32)
    taps = lookup_disparity_axis(volume, disp, 4)
    expected = lookup_row(jnp.transpose(volume, (0, 2, 3, 4, 1)), disp[..., None], 4)
    assert taps.shape == (2, 3, 5, 8, 9)
    np.testing.assert_allclose(np.asarray(taps), np.asarray(expected), atol=1e-6)
    assert float(jnp.max(jnp.abs(taps))) > 0.1  # not all outside the range
