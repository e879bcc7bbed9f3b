"""Large maps go by blocks of rows (``parts.layers``: maps of at least
``IN_PLACE_MIN_BYTES``, in steps of ``IN_PLACE_BLOCK_BYTES``): same-shape convolutions in
place, elementwise passes (``map_rows``), instance norm's statistics. The same outputs
and gradients as the whole-map computation, in less memory; here every map goes by rows,
a few rows per step."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selective_jax.parts import layers
from selective_jax.parts.cells import ConvLSTM, SelectiveRecurrentUnit
from selective_jax.parts.correlation import correlation_pyramid, lookup_pooled_row, lookup_row
from selective_jax.parts.encoders import ContextEncoder, FeatureEncoder
from selective_jax.parts.geometry import combined_geometry_volume, lookup_geometry


def by_rows(monkeypatch, rows_bytes: int) -> None:
    monkeypatch.setattr(layers, "IN_PLACE_MIN_BYTES", 1)
    monkeypatch.setattr(layers, "IN_PLACE_BLOCK_BYTES", rows_bytes)


def has_loop(function, *args) -> bool:
    jaxpr = str(jax.make_jaxpr(function)(*args))
    return "scan[" in jaxpr or "while[" in jaxpr


@pytest.mark.parametrize("use_bias", [True, False])
@pytest.mark.parametrize(
    "kernel, padding",
    [
        ((3, 3), ((1, 1), (1, 1))),
        ((7, 7), ((3, 3), (3, 3))),
        ((1, 1), ((0, 0), (0, 0))),
        ((3, 1), ((1, 1), (0, 0))),
        ((1, 3), ((0, 0), (0, 2))),  # one-sided column padding keeps the width too
    ],
)
def test_same_shape_conv_in_place_is_the_whole_conv(monkeypatch, kernel, padding, use_bias):
    """3 rows per step of a 12-row map: the first and last steps read zeros beyond the
    edge, the others the rows kept from the step before; the gradients are the whole
    conv's."""
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((2, 12, 10, 6)), jnp.float32)
    weight = jnp.asarray(rng.standard_normal((*kernel, 6, 6)), jnp.float32)
    bias = jnp.asarray(rng.standard_normal(6), jnp.float32) if use_bias else None
    out_grad = jnp.asarray(rng.standard_normal(x.shape), jnp.float32)

    def run(x, weight, bias):
        y, vjp = jax.vjp(lambda x, w, b: layers.conv2d(x, w, (1, 1), padding, bias=b), x, weight, bias)
        return y, vjp(out_grad)

    # A fresh function per jit: JAX reuses a function's trace, made before the patch.
    want, want_grads = jax.jit(lambda *a: run(*a))(x, weight, bias)
    by_rows(monkeypatch, 3 * x.nbytes // 12)
    assert has_loop(lambda x, w: layers.conv2d(x, w, (1, 1), padding), x, weight)
    got, got_grads = jax.jit(lambda *a: run(*a))(x, weight, bias)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-5)
    for got_grad, want_grad in zip(jax.tree_util.tree_leaves(got_grads), jax.tree_util.tree_leaves(want_grads)):
        np.testing.assert_allclose(np.asarray(got_grad), np.asarray(want_grad), rtol=1e-6, atol=1e-5)


def test_map_rows_broadcasts_a_one_row_operand(monkeypatch):
    rng = np.random.default_rng(1)
    x, y = (jnp.asarray(rng.standard_normal((2, 8, 5, 3)), jnp.float32) for _ in range(2))
    scale = jnp.asarray(rng.standard_normal((2, 1, 1, 3)), jnp.float32)

    def function(x, y, scale):
        return nn.relu(x * scale + y)

    by_rows(monkeypatch, 2 * x.nbytes // 8)
    assert has_loop(lambda *a: layers.map_rows(function, *a), x, y, scale)
    got = jax.jit(lambda *a: layers.map_rows(function, *a))(x, y, scale)
    np.testing.assert_allclose(np.asarray(got), np.asarray(jax.jit(function)(x, y, scale)), rtol=1e-6, atol=1e-6)
    grads = jax.grad(lambda *a: jnp.sum(layers.map_rows(function, *a) ** 2), argnums=(0, 1, 2))(x, y, scale)
    want = jax.grad(lambda *a: jnp.sum(function(*a) ** 2), argnums=(0, 1, 2))(x, y, scale)
    for got_grad, want_grad in zip(grads, want):
        np.testing.assert_allclose(np.asarray(got_grad), np.asarray(want_grad), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("large", [False, True])
def test_conv_of_concatenated_parts_is_the_concatenations_conv(monkeypatch, large):
    """Differentiated (the training step), or forward on a large map, a conv of parts is the
    sum of each part's conv, no concatenation built: the concatenation's conv's values and
    gradients (parts, kernel, bias); a forward on small maps convolves the concatenation."""
    rng = np.random.default_rng(4)
    parts = tuple(jnp.asarray(rng.standard_normal((2, 6, 7, c)), jnp.float32) for c in (4, 3, 5))
    kernel = jnp.asarray(rng.standard_normal((3, 3, 12, 6)), jnp.float32)
    bias = jnp.asarray(rng.standard_normal(6), jnp.float32)
    out_grad = jnp.asarray(rng.standard_normal((2, 6, 7, 6)), jnp.float32)
    padding = ((1, 1), (1, 1))

    def by_parts(parts, kernel, bias):
        return layers.conv2d_of_concatenated(parts, kernel, (1, 1), padding, bias=bias)

    def concatenated(parts, kernel, bias):
        return layers.conv2d(jnp.concatenate(parts, axis=-1), kernel, (1, 1), padding, bias=bias)

    def gradients(function):
        return jax.vjp(function, parts, kernel, bias)[1](out_grad)

    if large:
        by_rows(monkeypatch, 2 * parts[0].nbytes // 6)
    forward = str(jax.make_jaxpr(lambda *a: by_parts(*a))(parts, kernel, bias))
    assert ("concatenate" in forward) is not large
    assert "concatenate" not in str(jax.make_jaxpr(lambda: gradients(by_parts))())
    got, want = jax.jit(lambda *a: by_parts(*a))(parts, kernel, bias), jax.jit(concatenated)(parts, kernel, bias)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
    got_grads, want_grads = jax.jit(lambda: gradients(by_parts))(), jax.jit(lambda: gradients(concatenated))()
    for got_grad, want_grad in zip(jax.tree_util.tree_leaves(got_grads), jax.tree_util.tree_leaves(want_grads)):
        np.testing.assert_allclose(np.asarray(got_grad), np.asarray(want_grad), rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize(
    "unit",
    [
        SelectiveRecurrentUnit(fusion="attention"),
        SelectiveRecurrentUnit("separable", 3, "conv", 3, fusion="sum"),
        ConvLSTM(),
    ],
    ids=["sru-attention", "sru-separable-sum", "lstm"],
)
def test_recurrent_unit_on_large_input_parts_is_the_concatenated_one(monkeypatch, unit):
    """On large maps a cell's gate convs take [h, *x] as parts, each conv'd with its rows
    of the kernel and summed, never concatenated; the gate update and the SRU's fusion
    write in place: the small maps' values and gradients (inputs and weights)."""
    rng = np.random.default_rng(3)
    h = jnp.asarray(rng.standard_normal((2, 6, 7, 4)), jnp.float32)
    parts = tuple(jnp.asarray(rng.standard_normal((2, 6, 7, c)), jnp.float32) for c in (3, 5))
    attention = jax.nn.sigmoid(jnp.asarray(rng.standard_normal((2, 6, 7, 1)), jnp.float32))
    extra = (attention,) if isinstance(unit, SelectiveRecurrentUnit) else ()
    variables = unit.init(jax.random.PRNGKey(0), h, parts, *extra)

    def apply(variables, h, parts):
        out = unit.apply(variables, h, parts, *extra)
        return out if isinstance(out, tuple) else (out,)

    def run(variables, h, parts):
        out, vjp = jax.vjp(apply, variables, h, parts)
        return out, vjp(tuple(jnp.ones_like(o) for o in out))

    # A fresh function per trace: JAX reuses a function's trace, made before the patch.
    want, want_grads = jax.jit(lambda *a: run(*a))(variables, h, parts)
    assert "concatenate" in str(jax.make_jaxpr(lambda *a: apply(*a))(variables, h, parts))
    by_rows(monkeypatch, 2 * h.nbytes // 6)
    assert "concatenate" not in str(jax.make_jaxpr(lambda *a: apply(*a))(variables, h, parts))
    got, got_grads = jax.jit(lambda *a: run(*a))(variables, h, parts)
    for got_leaf, want_leaf in zip(jax.tree_util.tree_leaves((got, got_grads)), jax.tree_util.tree_leaves((want, want_grads))):
        np.testing.assert_allclose(np.asarray(got_leaf), np.asarray(want_leaf), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("shape", [(2, 12, 7, 5), (1, 6, 4, 5, 3)])  # 2D, and 3D (blocks of depth planes)
@pytest.mark.parametrize("relu", [False, True])
def test_instance_norm_by_rows_is_the_whole_maps(monkeypatch, shape, relu):
    """Its statistics summed by blocks of rows: the whole map's to float32 rounding."""
    rng = np.random.default_rng(2)
    x = jnp.asarray(3 + 2 * rng.standard_normal(shape), jnp.float32)
    want = layers.instance_norm(x, relu=relu)
    want_grad = jax.grad(lambda x: jnp.sum(layers.instance_norm(x, relu=relu) * x))(x)
    by_rows(monkeypatch, 2 * x.nbytes // shape[1])
    assert has_loop(lambda x: layers.instance_norm(x, relu=relu), x)
    got = jax.jit(lambda x: layers.instance_norm(x, relu=relu))(x)
    got_grad = jax.grad(lambda x: jnp.sum(layers.instance_norm(x, relu=relu) * x))(x)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(got_grad), np.asarray(want_grad), rtol=1e-5, atol=1e-5)
    assert relu == bool(np.all(np.asarray(got) >= 0))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_conv_and_frozen_batch_norm_are_flaxs_own(dtype):
    """``layers.Conv2d`` and ``layers.FrozenBatchNorm`` (which go by rows on large maps)
    have ``nn.Conv``'s and ``nn.BatchNorm``'s variables and initial values, and compute
    their outputs bit for bit."""
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.standard_normal((2, 5, 7, 6)), jnp.float32).astype(dtype)
    flax_conv = nn.Conv(4, (3, 3), strides=(2, 1), padding=[(1, 1), (1, 1)], kernel_dilation=(1, 2),
                        dtype=dtype, param_dtype=jnp.float32)
    ours = layers.conv(4, kernel_size=3, stride=(2, 1), padding=1, dilation=(1, 2), dtype=dtype)
    variables = flax_conv.init(jax.random.PRNGKey(1), x)
    assert jax.tree_util.tree_all(jax.tree_util.tree_map(
        lambda a, b: bool(jnp.array_equal(a, b)), ours.init(jax.random.PRNGKey(1), x), variables))
    np.testing.assert_array_equal(np.asarray(ours.apply(variables, x)), np.asarray(flax_conv.apply(variables, x)))

    flax_norm = nn.BatchNorm(use_running_average=True, epsilon=layers.NORM_EPS, dtype=dtype, param_dtype=jnp.float32)
    variables = jax.tree_util.tree_map(
        lambda a: jnp.asarray(rng.uniform(0.5, 2.0, a.shape), jnp.float32), flax_norm.init(jax.random.PRNGKey(0), x))
    norm = layers.frozen_batch_norm(dtype=dtype)
    assert jax.tree_util.tree_structure(norm.init(jax.random.PRNGKey(0), x)) == jax.tree_util.tree_structure(variables)
    want = flax_norm.apply(variables, x)
    np.testing.assert_array_equal(np.asarray(norm.apply(variables, x)), np.asarray(want))
    np.testing.assert_array_equal(np.asarray(norm.apply(variables, x, relu=True)), np.asarray(nn.relu(want)))


def test_frozen_batch_norm_by_rows_trains_its_affine_parameters(monkeypatch):
    """By rows, the gradients of the output with respect to ``scale`` and ``bias`` (the
    official training trains them) and to the input are the whole map's."""
    rng = np.random.default_rng(6)
    x = jnp.asarray(rng.standard_normal((2, 8, 5, 4)), jnp.float32)
    norm = layers.frozen_batch_norm()
    variables = jax.tree_util.tree_map(
        lambda a: jnp.asarray(rng.uniform(0.5, 2.0, a.shape), jnp.float32), norm.init(jax.random.PRNGKey(0), x))

    def gradients():
        def loss(params, x):
            return jnp.sum(norm.apply({**variables, "params": params}, x, relu=True) * x)
        return jax.grad(loss, argnums=(0, 1))(variables["params"], x)

    want = gradients()
    by_rows(monkeypatch, 2 * x.nbytes // 8)
    assert has_loop(lambda x: norm.apply(variables, x), x)
    for got_grad, want_grad in zip(jax.tree_util.tree_leaves(gradients()), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(np.asarray(got_grad), np.asarray(want_grad), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("encoder", ["fnet", "cnet"])
def test_encoders_by_rows_give_their_outputs(monkeypatch, encoder):
    """Instance norm (the feature network) and frozen batch norm (the context network),
    8 rows per step: the whole maps' outputs to float32 rounding."""
    dims = (32, 32, 32)
    module = FeatureEncoder(output_dim=32) if encoder == "fnet" else ContextEncoder(output_dims=(dims, dims))
    image = jnp.asarray(np.random.default_rng(4).uniform(-1, 1, (1, 64, 96, 3)), jnp.float32)
    variables = module.init(jax.random.PRNGKey(0), image)
    if encoder == "cnet":  # running statistics that are not the identity
        stats = np.random.default_rng(5)
        variables = {**variables, "batch_stats": jax.tree_util.tree_map_with_path(
            lambda path, a: jnp.asarray(stats.uniform(0.5, 1.5, a.shape) if path[-1].key == "var"
                                        else 0.1 * stats.standard_normal(a.shape), jnp.float32),
            variables["batch_stats"])}
    want = jax.tree_util.tree_leaves(jax.jit(lambda v, x: module.apply(v, x))(variables, image))
    by_rows(monkeypatch, 8 * 96 * 64 * 4)
    assert has_loop(lambda v, x: module.apply(v, x), variables, image)
    got = jax.tree_util.tree_leaves(jax.jit(lambda v, x: module.apply(v, x))(variables, image))
    for g, w in zip(got, want):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-5, atol=1e-5 * float(jnp.abs(w).max()))


def test_encoders_by_rows_keep_two_full_resolution_maps():
    """XLA's memory plan (its memory-minimising scheduler, as the command-line tools ask)
    of both encoders by rows at 128x192: at most 2.25 times a full-resolution 64-channel
    map, the input kept for the residual sum and the one each conv overwrites in place
    (whole maps: 4). In a fresh process, where XLA_FLAGS are read."""
    script = textwrap.dedent("""
        import json
        from selective_jax.inference import prefer_memory_scheduler
        prefer_memory_scheduler()
        import jax, jax.numpy as jnp
        from selective_jax.parts import layers
        from selective_jax.parts.encoders import ContextEncoder, FeatureEncoder
        layers.IN_PLACE_MIN_BYTES, layers.IN_PLACE_BLOCK_BYTES = 1, 8 * 192 * 64 * 4
        image = jax.ShapeDtypeStruct((1, 128, 192, 3), jnp.float32)
        plans = {}
        for name, module in (("fnet", FeatureEncoder()), ("cnet", ContextEncoder(output_dims=((128,) * 3,) * 2))):
            variables = jax.eval_shape(lambda: module.init(jax.random.PRNGKey(0), jnp.zeros((1, 64, 64, 3))))
            compiled = jax.jit(module.apply).lower(variables, image).compile()
            plans[name] = compiled.memory_analysis().temp_size_in_bytes / (128 * 192 * 64 * 4)
        print(json.dumps(plans))
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    plans = json.loads(result.stdout.strip().splitlines()[-1])
    assert max(plans.values()) <= 2.25, plans


def test_full_resolution_selective_igev_plans_under_its_memory_bound():
    """XLA's memory plan of Selective-IGEV's test-mode forward at Middlebury's full
    resolution (1984x2880, max_disp 768, 4 iterations; the memory scheduler, as the
    command-line tools ask): at most 4.8 GiB of temporaries (4.66 measured), which with the process's own
    ~0.7 GiB keeps its peak under half the official code's 11.5 GiB. The geometry
    volume and the correlation (2.04 and 0.96 GiB) are most of it; the 1/2 stem held
    through the iterations and the coarser states resized columns last (each consumer a
    transposed copy) had it at 5.06 GiB. Compiled only, in a fresh process."""
    script = textwrap.dedent("""
        import json
        from selective_jax.inference import prefer_memory_scheduler
        prefer_memory_scheduler()
        import jax, jax.numpy as jnp
        from selective_jax.models import get_model_spec
        spec = get_model_spec("selective_igev")
        config = spec.config(max_disp=768)
        model = spec.build(config)
        image = jax.ShapeDtypeStruct((1, 1984, 2880, 3), jnp.float32)
        forward = jax.jit(lambda v, a, b: model.apply(v, a, b, iters=4, test_mode=True))
        memory = forward.lower(spec.variable_shapes(config), image, image).compile().memory_analysis()
        print(json.dumps(memory.temp_size_in_bytes / 2**30))
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert json.loads(result.stdout.strip().splitlines()[-1]) <= 4.8


@pytest.mark.parametrize("shape", [(2, 5, 7, 3), (1, 4, 5, 6, 3)])  # 2D, 3D
def test_transposed_conv_in_place_is_its_stacked_phases(monkeypatch, shape):
    """A large transposed conv writes its output phases into one buffer by a loop: the
    phases' stacked and interleaved values, and their gradients."""
    from selective_jax.parts import conv_blocks

    monkeypatch.setattr(conv_blocks, "ONE_CONVOLUTION_MAX_FEATURES", 0)  # small: the phases, stacked
    rng = np.random.default_rng(7)
    x = jnp.asarray(rng.standard_normal(shape), jnp.float32)
    module = conv_blocks.ConvTranspose(4, ndim=len(shape) - 2)
    variables = module.init(jax.random.PRNGKey(0), x)

    def run():
        y, vjp = jax.vjp(lambda v, x: module.apply(v, x), variables, x)
        return jax.jit(lambda v, x: module.apply(v, x))(variables, x), vjp(jnp.ones_like(y))

    want, want_grads = run()
    monkeypatch.setattr(layers, "IN_PLACE_MIN_BYTES", 1)
    assert "cond[" in str(jax.make_jaxpr(lambda v, x: module.apply(v, x))(variables, x))
    got, got_grads = run()
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    for got_grad, want_grad in zip(jax.tree_util.tree_leaves(got_grads), jax.tree_util.tree_leaves(want_grads)):
        np.testing.assert_allclose(np.asarray(got_grad), np.asarray(want_grad), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("level", [1, 2, 3])
def test_pooled_row_lookup_is_the_stored_levels(level):
    """A correlation level's taps pooled from level 0 under each tap are the stored
    level's, bit for bit: positions inside, at both edges, outside, fractional, over an
    odd width (each level drops its odd last entry)."""
    rng = np.random.default_rng(level)
    volume = jnp.asarray(rng.standard_normal((2, 3, 5, 29)), jnp.float32)  # levels 29, 14, 7, 3
    x = jnp.asarray(rng.uniform(-6.0, 34.0 / 2**level, (2, 3, 5)), jnp.float32)
    x = x.at[0, 0, :3].set(jnp.asarray([0.0, 0.5, 29 // 2**level - 1]))
    want = lookup_row(correlation_pyramid(volume, level + 1)[level], x, 2)
    got = jax.jit(lookup_pooled_row, static_argnums=(2, 3))(volume, x, 2, level)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_large_geometry_volume_pools_its_levels_at_the_taps(monkeypatch):
    """A large geometry volume keeps level 0 of both pyramids only; their coarser levels'
    taps, pooled from level 0 under each tap, are the stored pyramids' (positions inside,
    at the edges and outside every level, fractional), and so are the gradients: the
    geometry's bit for bit, the correlation's, computed after the volume, to float32
    rounding (XLA fuses the dependency's zero into the product)."""
    rng = np.random.default_rng(0)
    geo = jnp.asarray(rng.standard_normal((2, 24, 3, 8, 4)), jnp.float32)  # D = 24: levels 24, 12, 6, 3
    left, right = (jnp.asarray(rng.standard_normal((2, 3, 8, 6)), jnp.float32) for _ in range(2))
    disp = jnp.asarray(rng.uniform(-6.0, 30.0, (2, 3, 8)), jnp.float32).at[0, 0, :3].set(jnp.asarray([0.0, 23.0, 8.5]))
    out_grad = jnp.asarray(rng.standard_normal((2, 3, 8, 4 * 5 * 5)), jnp.float32)

    def run(geo):
        stored = [sum(level is not None for level in pyramid) for pyramid in combined_geometry_volume(left, right, geo, 4)]
        features, vjp = jax.vjp(lambda g: lookup_geometry(combined_geometry_volume(left, right, g, 4), disp, 2), geo)
        return stored, features, vjp(out_grad)[0]

    # A fresh function per jit: JAX reuses a function's trace, made before the patch.
    stored, want, want_grad = jax.jit(lambda g: run(g))(geo)
    assert stored == [4, 4]
    monkeypatch.setattr(layers, "IN_PLACE_MIN_BYTES", 1)
    stored, got, got_grad = jax.jit(lambda g: run(g))(geo)
    assert stored == [1, 1]
    got, want = (np.asarray(x).reshape(2, 3, 8, 4, 4 + 1, 5) for x in (got, want))  # levels, [C, corr], taps
    np.testing.assert_array_equal(got[..., :4, :], want[..., :4, :])
    np.testing.assert_allclose(got[..., 4, :], want[..., 4, :], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(got_grad), np.asarray(want_grad), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("batch", [1, 2])
def test_volume_conv_norm_and_attention_in_place_are_the_whole_volumes(monkeypatch, batch):
    """A large cost volume through a same-shape 3D conv (in place, 3 of 12 planes per step:
    each batch item's first and last steps read zeros past its ends), batch norm and
    LeakyReLU in one pass, a biased same-shape 3D conv and the feature attention's product
    over it: the whole volumes' values and gradients."""
    from selective_jax.parts.conv_blocks import BasicConv, FeatureAttention

    class VolumeBlock(nn.Module):
        @nn.compact
        def __call__(self, volume, features):
            volume = BasicConv(6, ndim=3, conv3d_lowering="conv2d", name="stem")(volume)
            volume = layers.Conv3d(6, (3, 3, 3), (1, 1, 1), (1, 1, 1), lowering="conv2d", name="biased")(volume)
            return FeatureAttention(6, name="attention")(volume, features)

    rng = np.random.default_rng(5)
    volume = jnp.asarray(rng.standard_normal((batch, 12, 5, 7, 6)), jnp.float32)
    features = jnp.asarray(rng.standard_normal((batch, 5, 7, 16)), jnp.float32)
    module = VolumeBlock()
    variables = module.init(jax.random.PRNGKey(0), volume, features)
    variables = jax.tree_util.tree_map(lambda v: v + jnp.asarray(rng.uniform(0.1, 0.5, v.shape), v.dtype), variables)

    def run():
        y, vjp = jax.vjp(lambda v, a, b: module.apply(v, a, b), variables, volume, features)
        return jax.jit(lambda v, a, b: module.apply(v, a, b))(variables, volume, features), vjp(jnp.ones_like(y))

    want, want_grads = run()
    by_rows(monkeypatch, 2 * 5 * 7 * 6 * 4)
    monkeypatch.setattr(layers, "CONV3D_BLOCK_BYTES", 3 * 5 * 7 * 6 * 4)
    assert has_loop(lambda v, a, b: module.apply(v, a, b), variables, volume, features)
    got, got_grads = run()
    scale = float(jnp.abs(want).max())
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-6 * scale)
    for got_grad, want_grad in zip(jax.tree_util.tree_leaves(got_grads), jax.tree_util.tree_leaves(want_grads)):
        np.testing.assert_allclose(np.asarray(got_grad), np.asarray(want_grad), rtol=1e-5, atol=1e-5 * float(jnp.abs(want_grad).max()))
