"""The registry's networks as compositions of one set of parts: the baselines' parity
with their official code, every model's parameter count, the fusions of the ablations,
the baselines' official options, and telling a checkpoint's model from its keys."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from flax import traverse_util
from jax.extend.core import ClosedJaxpr, Jaxpr

from selective_jax import convert, evaluation, parity, predict
from selective_jax.errors import CheckpointError, ConfigError
from selective_jax.models import official
from selective_jax.models.__main__ import format_table
from selective_jax.models.registry import MODELS, get_model_spec
from selective_jax.parts import layers
from selective_jax.parts.cells import ConvGRU, SelectiveRecurrentUnit
from selective_jax.parts.context import RecurrentContext
from selective_jax.parts.layers import group_norm
from selective_jax.parts.update import MultiLevelUpdateBlock, UpdateBlockSpec
from selective_jax.training import trainer
from tests.test_eval import random_variables, sceneflow_tree

FIXTURES = Path(__file__).parent / "fixtures"
INPUTS = ("image1", "image2", "disp_gt", "valid_gt")
BASELINES = ("raft_stereo", "igev_stereo")
RELEASED = ("raft_stereo", "selective_raft", "igev_stereo", "selective_igev")
# A BatchNorm3d the official IGEV hourglass builds and never applies (8 weights, 8 biases).
IGEV_NEVER_APPLIED = 16


@pytest.fixture(scope="module", params=BASELINES)
def baseline(request, optimized_compilation):
    fixture = parity.Fixture.load(FIXTURES / f"{request.param}.json")
    with optimized_compilation():
        return fixture, parity.run_parity(fixture)


def test_baselines_pass_every_parity_row(baseline):
    _, rows = baseline
    failed = [row for row in rows if not row.passed]
    assert not failed, parity.format_table(rows)


def test_baseline_parity_covers_every_array_of_the_fixture(baseline):
    fixture, rows = baseline
    assert set(fixture.arrays) - set(INPUTS) | {parity.INFERENCE_FORWARD_ROW} == {row.name for row in rows}


@pytest.mark.parametrize("name", BASELINES)
def test_baseline_fixture_arch_is_the_registered_default(name):
    fixture = parity.Fixture.load(FIXTURES / f"{name}.json")
    spec = get_model_spec(name)
    assert spec.config_from_official(fixture.meta["arch"]) == spec.config()


# ---------------------------------------------------------------------- parameter counts


def _gru_weights(inputs: int, kernel: tuple[int, int], hidden: int = 128) -> int:
    """Parameters of one GRU update: three gate convs from hidden + input channels."""
    return 3 * ((hidden + inputs) * kernel[0] * kernel[1] * hidden + hidden)


# Input channels of Selective-RAFT's SRUs besides the hidden state (paper Sec. 3.4):
# 1/4: context, motion features, upsampled 1/8 state; 1/8: context, pooled 1/4 and
# upsampled 1/16 states; 1/16: context and the pooled 1/8 state.
SRU_INPUTS = (3 * 128, 3 * 128, 2 * 128)
CSA = 128 * 8 + 8 * 128 + 2 * 7 * 7  # CAE's bias-free MLP 128 -> 8 -> 128 and SAE's 7x7 conv
SELECTIVE_RAFT = 11_654_706  # the official count (fixture meta.n_params; paper 11.65 M)


def _sep5_over_conv(small: int, inputs: int) -> int:
    """What replacing an SRU's 3x3 large branch by a (1,5)+(5,1) separable GRU, and its
    1x1 small branch by a ``small`` x ``small`` GRU, adds."""
    sep = _gru_weights(inputs, (1, 5)) + _gru_weights(inputs, (5, 1))
    return sep - _gru_weights(inputs, (3, 3)) + _gru_weights(inputs, (small, small)) - _gru_weights(inputs, (1, 1))


def _lstm_weights(inputs: int, kernel: int, hidden: int = 128) -> int:
    """Parameters of one ConvLSTM: four gate convs from hidden + input channels."""
    return 4 * ((hidden + inputs) * kernel * kernel * hidden + hidden)


# DLNR's official count less the extractor's refinement stage and output conv, which its
# forward never calls (tests/test_dlnr.py). Its LSTMs' inputs besides the hidden state:
# 1/4: motion features and the upsampled 1/8 state; 1/8: pooled 1/4, upsampled 1/16;
# 1/16: the pooled 1/8 state. Selective-DLNR concatenates the context (128) into each,
# runs a 1x1 and a 3x3 LSTM, and has CSA instead of the per-gate bias convs.
DLNR = 57_378_681 - 828_196
DLNR_LSTM_INPUTS = (2 * 128, 2 * 128, 128)
DLNR_BIAS_CONVS = 3 * (128 * 4 * 128 * 9 + 4 * 128)
SELECTIVE_DLNR = DLNR - DLNR_BIAS_CONVS + CSA + sum(
    _lstm_weights(n + 128, 1) + _lstm_weights(n + 128, 3) - _lstm_weights(n, 3) for n in DLNR_LSTM_INPUTS
)

EXPECTED_PARAMETERS = {
    "raft_stereo": 11_116_176,  # fixture meta.n_params, paper 11.12 M
    "selective_raft": SELECTIVE_RAFT,
    "selective_raft_sum": SELECTIVE_RAFT - CSA,  # no CAE, no SAE
    "selective_raft_contrary": SELECTIVE_RAFT,  # the same weights, fused the other way
    "selective_raft_k1_sep5": SELECTIVE_RAFT + sum(_sep5_over_conv(1, n) for n in SRU_INPUTS),
    "selective_raft_k3_sep5": SELECTIVE_RAFT + sum(_sep5_over_conv(3, n) for n in SRU_INPUTS),
    "igev_stereo": 12_598_114 - IGEV_NEVER_APPLIED,  # paper 12.60 M
    "selective_igev": 13_140_932 - IGEV_NEVER_APPLIED,  # paper 13.14 M
    "dlnr": DLNR,  # paper 57.37 M with the two modules never called
    "selective_dlnr": SELECTIVE_DLNR,  # paper 58.09 M with them: 58.10 M here
}


def test_every_registered_model_has_its_parameter_count():
    assert set(EXPECTED_PARAMETERS) == set(MODELS)
    counts = {name: spec.count_parameters() for name, spec in MODELS.items()}
    assert counts == EXPECTED_PARAMETERS


@pytest.mark.parametrize("name", ["raft_stereo", "igev_stereo"])
def test_baseline_counts_are_the_official_ones(name):
    fixture = parity.Fixture.load(FIXTURES / f"{name}.json")
    extra = IGEV_NEVER_APPLIED if name.startswith("igev") else 0
    assert get_model_spec(name).count_parameters() + extra == fixture.meta["n_params"]


def test_model_table_lists_every_model_with_its_count():
    table = format_table()
    for name, count in EXPECTED_PARAMETERS.items():
        line = next(line for line in table.splitlines() if line.startswith(name + " "))
        assert f"{count:,}" in line


# ----------------------------------------------------------------------------- fusions


def _sru_inputs(seed: int = 0):
    rng = np.random.default_rng(seed)
    h = jnp.asarray(np.tanh(rng.standard_normal((1, 6, 8, 16))), jnp.float32)
    x = jnp.asarray(rng.standard_normal((1, 6, 8, 24)), jnp.float32)
    attention = jnp.asarray(rng.uniform(0, 1, (1, 6, 8, 1)), jnp.float32)
    return h, x, attention


def test_sum_fusion_is_the_sum_of_the_two_branches():
    h, x, attention = _sru_inputs()
    sru = SelectiveRecurrentUnit(fusion="sum")
    variables = sru.init(jax.random.PRNGKey(0), h, x)
    params = variables["params"]
    small = ConvGRU(1).apply({"params": params["small_gru"]}, h, x)
    large = ConvGRU(3).apply({"params": params["large_gru"]}, h, x)
    np.testing.assert_allclose(sru.apply(variables, h, x), small + large, rtol=1e-6, atol=1e-6)
    # ... and with CSA the attention map weighs them (Eq. 5).
    fused = SelectiveRecurrentUnit(fusion="attention").apply(variables, h, x, attention)
    np.testing.assert_allclose(fused, attention * small + (1 - attention) * large, rtol=1e-6, atol=1e-6)


def _swap_branches(tree):
    if isinstance(tree, dict):
        if set(tree) == {"small_gru", "large_gru"}:
            return {"small_gru": tree["large_gru"], "large_gru": tree["small_gru"]}
        return {key: _swap_branches(value) for key, value in tree.items()}
    return tree


def test_contrary_equals_attention_fusion_with_kernels_and_branches_swapped():
    """CSA contrary with kernels (s, l) is the normal fusion with kernels (l, s) and the two
    branches' parameters swapped, (1-A) h_s + A h_l = A h_l + (1-A) h_s: one refinement
    step of the multi-level update block, every level."""
    contrary = get_model_spec("selective_raft_contrary").config(hidden_dim=16)
    normal = dataclasses.replace(contrary, fusion="attention", small_kernel_size=3, large_kernel_size=1)
    rng = np.random.default_rng(0)
    shapes = [(1, 8 // 2**level, 16 // 2**level) for level in range(3)]
    net = [jnp.asarray(np.tanh(rng.standard_normal((*s, 16))), jnp.float32) for s in shapes]
    context = RecurrentContext(
        inp=tuple(jnp.asarray(rng.standard_normal((*s, 16)), jnp.float32) for s in shapes),
        attention=tuple(jnp.asarray(rng.uniform(0, 1, (*s, 1)), jnp.float32) for s in shapes),
    )
    cost = jnp.asarray(rng.standard_normal((*shapes[0], 36)), jnp.float32)
    disp = jnp.asarray(rng.standard_normal((*shapes[0], 1)), jnp.float32)

    def step(config, variables=None):
        block = MultiLevelUpdateBlock(UpdateBlockSpec(config))
        variables = variables or block.init(jax.random.PRNGKey(0), net, context, cost, disp)
        return variables, block.apply(variables, net, context, cost, disp)

    variables, (hidden, mask, delta) = step(contrary)
    _, (swapped_hidden, swapped_mask, swapped_delta) = step(normal, _swap_branches(variables))
    for ours, theirs in zip((*hidden, mask, delta), (*swapped_hidden, swapped_mask, swapped_delta)):
        np.testing.assert_allclose(ours, theirs, rtol=1e-6, atol=1e-6)
    _, (plain_hidden, _, _) = step(dataclasses.replace(contrary, fusion="attention"), variables)
    assert np.max(np.abs(plain_hidden[0] - hidden[0])) > 1e-3  # the fusion matters


@pytest.mark.parametrize(
    "model, fields, message",
    [
        ("selective_raft", {"fusion": "attention", "context": "concat"}, "needs context 'csa'"),
        ("raft_stereo", {"context": "csa"}, "nothing to fuse"),
        ("selective_raft", {"context": "gate_biases"}, "takes its context in the input"),
        ("selective_raft", {"large_cell": "lstm"}, "must both be 'lstm' or neither"),
        ("selective_raft", {"large_cell": "gru"}, "large_cell must be one of"),
        ("selective_raft", {"hiden_dim": 64}, "no architecture option 'hiden_dim'"),
        ("raft_stereo", {"context_norm": "layer"}, "context_norm must be one of"),
        ("selective_igev", {"unroll_iterations": "yes"}, "unroll_iterations must be true, false or null"),
    ],
)
def test_slot_combinations_that_do_not_compose_are_refused(model, fields, message):
    with pytest.raises(ConfigError, match=message):
        get_model_spec(model).config(**fields)


@pytest.mark.parametrize("name", ["selective_raft", "selective_igev", "dlnr"])
def test_the_training_step_unrolls_on_cpu_and_hoists_the_context_convs_unless_the_config_says(name):
    spec = get_model_spec(name)
    assert spec.config().unroll_iterations is None  # the rolled scan, outside training
    assert trainer.training_model_config(spec.config()).unroll_iterations is (jax.default_backend() == "cpu")
    step_model = trainer.Trainer(spec, spec.config(), 4, trainer.onecycle_schedule(2e-4, 1000)).model
    assert step_model.config.unroll_iterations is (jax.default_backend() == "cpu")
    for choice in (True, False):
        assert trainer.training_model_config(spec.config(unroll_iterations=choice)).unroll_iterations is choice
        assert trainer.training_model_config(spec.config(hoist_context_convs=choice)).hoist_context_convs is choice
    assert spec.config().hoist_context_convs is None and step_model.config.hoist_context_convs is True


def test_the_tools_set_their_xla_flags_unless_xla_flags_choose(monkeypatch):
    """Every tool's memory scheduler, and train.py's 10 minutes' wait at a CPU collective."""
    from selective_jax.inference import MEMORY_SCHEDULER_FLAG, prefer_memory_scheduler
    from selective_jax.training.distributed import CPU_COLLECTIVE_TIMEOUT_FLAG, allow_slow_cpu_collectives

    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_thunk_runtime=true")
    prefer_memory_scheduler()
    allow_slow_cpu_collectives()
    assert os.environ["XLA_FLAGS"].split() == [
        "--xla_cpu_use_thunk_runtime=true", MEMORY_SCHEDULER_FLAG, CPU_COLLECTIVE_TIMEOUT_FLAG
    ]
    chosen = "--xla_cpu_enable_concurrency_optimized_scheduler=true --xla_cpu_collective_call_terminate_timeout_seconds=5"
    monkeypatch.setenv("XLA_FLAGS", chosen)
    prefer_memory_scheduler()
    allow_slow_cpu_collectives()
    assert os.environ["XLA_FLAGS"] == chosen
    environ: dict = {}
    allow_slow_cpu_collectives(environ)
    assert environ == {"XLA_FLAGS": CPU_COLLECTIVE_TIMEOUT_FLAG}


# ------------------------------------------------------------------ baselines' options


TINY = dict(hidden_dim=32, encoder_dims=(16, 16, 32), feature_dim=32, unroll_iterations=True)


def _images(size: int = 64):
    rng = np.random.default_rng(0)
    image1 = jnp.asarray(rng.uniform(0, 255, (1, size, 2 * size, 3)), jnp.float32)
    return image1, jnp.roll(image1, -3, axis=2)


def _predict(spec, config, variables, iters: int = 2):
    image1, image2 = _images()
    return jax.jit(lambda v: spec.build(config).apply(v, image1, image2, iters=iters)["disp_preds"])(variables)


def test_kernel_gradient_auto_is_taps_on_cpu_where_preferred():
    on_cpu = "taps" if jax.default_backend() == "cpu" else "xla"
    assert layers.resolve_kernel_gradient("auto") == "xla"
    with layers.prefer_tap_kernel_gradients():
        assert layers.resolve_kernel_gradient("auto") == on_cpu
        with layers.prefer_tap_kernel_gradients(False):  # an unrolled loop inside the step
            assert layers.resolve_kernel_gradient("auto") == on_cpu
        assert layers.resolve_kernel_gradient("xla") == "xla"
    with layers.prefer_tap_kernel_gradients(False):
        assert layers.resolve_kernel_gradient("auto") == "xla"
    with layers.prefer_tap_kernel_gradients(min_macs=100):  # a training step
        assert [layers.resolve_kernel_gradient("auto", macs) for macs in (99, 100, None)] == ["xla", on_cpu, on_cpu]
        with layers.prefer_tap_kernel_gradients():  # a rolled loop inside it: every conv
            assert layers.resolve_kernel_gradient("auto", 1) == on_cpu
        with layers.prefer_tap_kernel_gradients(False):
            assert layers.resolve_kernel_gradient("auto", 99) == "xla"
    assert layers.resolve_kernel_gradient("taps", 1) == "taps"
    with pytest.raises(ValueError, match="kernel_gradient must be one of"):
        layers.resolve_kernel_gradient("im2col")


def _convolutions_by_kernel_gradient(jaxpr, counts=None) -> dict[str, int]:
    """In a jaxpr: per-tap ``custom_vjp`` convolutions ("taps", as a forward pass holds
    them: a ``custom_vjp`` of one convolution, XLA's or oneDNN's), other convolutions
    ("xla"), and of those XLA's kernel gradients ("xla_kernel_gradients": the input
    convolved with its batch and channel axes swapped); oneDNN's convolutions outside
    those ("onednn"). Other ``custom_vjp`` calls (a Winograd forward) are searched."""
    counts = {"taps": 0, "xla": 0, "xla_kernel_gradients": 0, "onednn": 0} if counts is None else counts
    for eqn in jaxpr.eqns:
        primal = eqn.params.get("call_jaxpr")
        if eqn.primitive.name.startswith("custom_vjp") and [e.primitive.name for e in primal.jaxpr.eqns] in (
                ["conv_general_dilated"], ["onednn_conv2d"]):
            counts["taps"] += 1
            continue
        counts["onednn"] += eqn.primitive.name == "onednn_conv2d"
        if eqn.primitive.name == "conv_general_dilated":
            counts["xla"] += 1
            counts["xla_kernel_gradients"] += eqn.params["dimension_numbers"].lhs_spec[0] != 0
        for param in eqn.params.values():
            for sub in param if isinstance(param, (list, tuple)) else [param]:
                if isinstance(sub, (ClosedJaxpr, Jaxpr)):
                    _convolutions_by_kernel_gradient(getattr(sub, "jaxpr", sub), counts)
    return counts


@pytest.mark.parametrize("strides, padding, dilation", [
    ((1, 1), ((1, 1), (1, 1)), (1, 1)), ((2, 2), ((1, 1), (1, 1)), (1, 1)), ((1, 2), ((0, 2), (2, 1)), (2, 1))])
def test_a_conv_takes_per_tap_kernel_gradients_from_its_multiply_adds(strides, padding, dilation):
    """The bound compares the kernel gradient's multiply-adds: every output pixel (of
    XLA's own output shape) times the kernel's taps and channels."""
    x, kernel = jnp.zeros((2, 9, 12, 4)), jnp.zeros((3, 3, 4, 5))
    out = jax.lax.conv_general_dilated(x, kernel, strides, padding, rhs_dilation=dilation,
                                       dimension_numbers=("NHWC", "HWIO", "NHWC")).shape
    macs = out[0] * out[1] * out[2] * 3 * 3 * 4 * 5
    for bound, taps in ((macs, jax.default_backend() == "cpu"), (macs + 1, False)):
        with layers.prefer_tap_kernel_gradients(min_macs=bound):
            jaxpr = jax.make_jaxpr(lambda x, k: layers.conv2d(x, k, strides, padding, dilation))(x, kernel)
        assert _convolutions_by_kernel_gradient(jaxpr.jaxpr)["taps"] == taps, (bound, macs)


@pytest.mark.parametrize("iteration_lowering", ["scan", "lax_scan"])
def test_the_rolled_scan_and_the_training_step_take_per_tap_kernel_gradients_on_cpu(iteration_lowering):
    """XLA:CPU's own kernel gradients are 7-60x slower inside a rolled loop: there the
    update block's convolutions are the per-tap ``custom_vjp``, the encoders' are XLA's;
    inside ``prefer_tap_kernel_gradients`` (the training step) every one is; unrolled
    outside it, none."""
    spec = get_model_spec("selective_raft")
    image1, image2 = _images(32)

    def convolutions(unroll, training_step=False):
        config = spec.config(**{**TINY, "unroll_iterations": unroll}, iteration_lowering=iteration_lowering)
        variables = jax.eval_shape(lambda: spec.init(config))

        def forward(variables):
            with layers.prefer_tap_kernel_gradients(training_step):
                return spec.build(config).apply(variables, image1, image2, iters=2)["disp_preds"]

        return _convolutions_by_kernel_gradient(jax.make_jaxpr(forward)(variables).jaxpr)

    on_cpu = jax.default_backend() == "cpu"
    assert convolutions(True)["taps"] == 0
    rolled = convolutions(False)
    assert (rolled["taps"] > 0 and rolled["xla"] > 0) is on_cpu
    step = convolutions(True, training_step=True)
    assert (step["taps"] > 0 and step["xla"] == 0) is on_cpu


@pytest.mark.parametrize(
    "options",
    [
        {"n_gru_layers": 1, "context_norm": "instance", "n_downsample": 3},
        {"n_gru_layers": 2, "corr_levels": 3, "corr_radius": 3, "shared_backbone": True, "context_norm": "group"},
    ],
)
def test_raft_stereo_official_options_build_and_run(options):
    spec = get_model_spec("raft_stereo")
    config = spec.config(**TINY, **options)
    variables = spec.init(config)
    out = _predict(spec, config, variables)
    assert out.shape == (2, 1, 64, 128) and np.all(np.isfinite(out))
    params = variables["params"]
    assert ("fnet" in params) != config.shared_backbone
    levels = [k for k in params["refinement"]["update_block"] if k.startswith("gru")]
    assert len(levels) == config.n_gru_layers
    assert len([k for k in params if k.startswith("context_zqr_convs_")]) == config.n_gru_layers


def test_slow_fast_gru_updates_the_coarse_levels_more_often():
    spec = get_model_spec("raft_stereo")
    config = spec.config(**TINY)
    variables = spec.init(config)
    plain = _predict(spec, config, variables, iters=1)
    fast = _predict(spec, dataclasses.replace(config, slow_fast_gru=True), variables, iters=1)
    assert np.max(np.abs(fast - plain)) > 1e-4  # same weights, the coarse levels updated 3 and 2 times


def test_group_norm_matches_pytorch():
    rng = np.random.default_rng(0)
    x = (rng.standard_normal((2, 5, 6, 16)) * 3 + 1).astype(np.float32)
    scale, bias = rng.uniform(0.5, 1.5, 16).astype(np.float32), rng.standard_normal(16).astype(np.float32)
    ours = group_norm(2).apply({"params": {"scale": scale, "bias": bias}}, jnp.asarray(x))
    reference = torch.nn.GroupNorm(2, 16)
    with torch.no_grad():
        reference.weight.copy_(torch.from_numpy(scale))
        reference.bias.copy_(torch.from_numpy(bias))
        theirs = reference(torch.from_numpy(np.moveaxis(x, -1, 1))).numpy()
    np.testing.assert_allclose(np.moveaxis(np.asarray(ours), -1, 1), theirs, atol=2e-6)


# ------------------------------------------------------------------- telling the model


@pytest.fixture(scope="module")
def official_states():
    states = {}
    for name in RELEASED:
        fixture = parity.Fixture.load(FIXTURES / f"{name}.json")
        states[name] = parity.fixture_state_dict(fixture.manifest, fixture.meta["seed"])
    return states


def test_each_released_model_is_told_from_its_keys(official_states):
    for name, state in official_states.items():
        assert convert.identify_model(state, name).name == name


def test_a_state_dict_of_no_model_names_the_closest(official_states):
    state = dict(official_states["raft_stereo"])
    del state["context_zqr_convs.0.weight"]
    with pytest.raises(CheckpointError, match=r"fits no released model .* closest: raft_stereo \(1 keys differ\)"):
        convert.identify_model(state, "x.pth")


def test_convert_without_model_tells_it_and_a_wrong_model_is_named(tmp_path, official_states, capsys):
    pth = tmp_path / "igev.pth"
    torch.save({k: torch.from_numpy(np.asarray(v)) for k, v in official_states["igev_stereo"].items()}, pth)
    out = tmp_path / "igev.msgpack"
    assert convert.main([str(pth), str(out)]) == 0
    spec, config, variables = convert.load_checkpoint(out)
    assert spec.name == "igev_stereo" and config == spec.config()
    assert convert.main([str(pth), str(tmp_path / "x.msgpack"), "--model", "selective_igev"]) == 2
    assert "is a igev_stereo checkpoint, not selective_igev: pass --model igev_stereo" in capsys.readouterr().err


def test_official_options_load_a_checkpoint_of_that_shape(official_states):
    """The harness and the loaders hold for any option set of the official code: a RAFT-Stereo
    checkpoint trained with two GRU levels carries all three levels' tensors (unused ones
    too) and loads with those options."""
    spec = get_model_spec("raft_stereo")
    config = spec.config_from_official({"n_gru_layers": 2, "hidden_dims": [128] * 3})
    expected = traverse_util.flatten_dict(dict(spec.variable_shapes(config)))
    state = {}
    for key, value in official_states["raft_stereo"].items():
        if key.startswith("update_block.gru16."):  # its input is 128 wide with two levels
            value = value[:, :256] if value.ndim == 4 and value.shape[1] == 384 else value
        if key.startswith("context_zqr_convs.2."):
            continue
        state[key] = value
    variables = convert.convert_state_dict(state, spec, config)
    assert set(traverse_util.flatten_dict(variables)) == set(expected)
    assert official.RAFT_STEREO_KEYS.unused_prefixes(config) == ("cnet.layer5.", "cnet.outputs32.", "update_block.gru32.")


# ------------------------------------------------------------- ablations end to end

ABLATIONS = ("selective_raft_sum", "selective_raft_contrary", "selective_raft_k1_sep5", "selective_raft_k3_sep5")
TINY_ABLATION = dict(hidden_dim=16, n_gru_layers=2, corr_levels=2, corr_radius=2, encoder_dims=(16, 16, 16),
                     feature_dim=16, unroll_iterations=True)


@pytest.mark.parametrize("name", ABLATIONS)
def test_ablation_trains_a_step_evaluates_and_predicts(name, tmp_path, capsys):
    spec = get_model_spec(name)
    config = spec.config(**TINY_ABLATION)
    schedule = trainer.onecycle_schedule(1e-3, 200)
    steps = trainer.Trainer(spec, config, 1, schedule)
    variables = random_variables(config)  # drawn on the host: compiling the init costs more than the step
    before = traverse_util.flatten_dict(variables["params"])
    state = steps.replicate(trainer.create_train_state(steps.model, variables, trainer.make_optimizer(schedule)))
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (2, 32, 64, 3)).astype(np.uint8)
    batch = {"left": left, "right": np.roll(left, -2, axis=2), "disp": np.full((2, 32, 64), 2.0, np.float32),
             "valid": np.ones((2, 32, 64), np.float32)}
    state, metrics = steps.step(state, steps.global_batch(batch))
    assert np.isfinite(float(metrics["loss"])) and int(state.bad_step) == -1
    after = traverse_util.flatten_dict(jax.device_get(state.params))
    for branch in ("small_gru", "large_gru"):  # both branches of the finest SRU learn
        key = next(k for k in before if k[2:4] == ("gru04", branch))
        assert np.max(np.abs(after[key] - before[key])) > 0

    checkpoint = tmp_path / f"{name}.msgpack"
    convert.save_checkpoint(checkpoint, spec, config, jax.device_get({"params": state.params, "batch_stats": state.batch_stats}))
    sceneflow_tree(tmp_path / "sf", [np.full((32, 64), 2.0, np.float32)], left=left[0])
    assert evaluation.main(["--checkpoint", str(checkpoint), "--dataset", "sceneflow", "--root", str(tmp_path / "sf"),
                            "--iters", "2", "--output", str(tmp_path / "eval.json"), "--no-progress"]) == 0
    result = json.loads((tmp_path / "eval.json").read_text())
    assert result["model"] == name and np.isfinite(result["results"]["2"]["epe"])

    image = tmp_path / "sf/frames_finalpass/TEST/A/0000/left/0000.png"
    pair = ["--left", str(image), "--right", str(image).replace("left", "right")]
    outputs = ["npy", "attention"] if config.has_attention else ["npy"]
    assert predict.main(["--checkpoint", str(checkpoint), *pair, "--iters", "2", "--outputs", *outputs,
                         "--output-dir", str(tmp_path / "out"), "--no-legend"]) == 0
    assert np.load(tmp_path / "out/npy/0000.npy").shape == (32, 64)
    pictures = sorted(p.name for p in (tmp_path / "out").glob("attention/*.png"))
    assert pictures == (["0000.gru04.png", "0000.gru08.png"] if config.has_attention else [])
    if not config.has_attention:
        assert predict.main(["--checkpoint", str(checkpoint), *pair, "--outputs", "attention"]) == 2
        assert "has no CSA attention maps" in capsys.readouterr().err
