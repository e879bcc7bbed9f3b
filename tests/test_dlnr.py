"""DLNR and Selective-DLNR (paper Tab. 5): DLNR's parity with its official code, its
official parameter count, the released behaviours reproduced (and the option that
changes one), the layers checked against PyTorch, and Selective-DLNR end to end."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from flax import traverse_util

from selective_jax import convert, evaluation, parity, predict
from selective_jax.errors import ConfigError
from selective_jax.models.raft import refine_final
from selective_jax.models.registry import get_model_spec
from selective_jax.parts.cells import ConvLSTM
from selective_jax.parts.normalization_refinement import NormalizationRefinement, warp_right_to_left
from selective_jax.parts.transformer import pixel_shuffle, pixel_unshuffle
from selective_jax.training import trainer
from selective_jax.training.loss import sequence_loss
from tests.test_eval import random_variables, sceneflow_tree

FIXTURE = Path(__file__).parent / "fixtures" / "dlnr.json"
INPUTS = ("image1", "image2", "disp_gt", "valid_gt", "refine_in")


@pytest.fixture(scope="module")
def fixture():
    return parity.Fixture.load(FIXTURE)


@pytest.fixture(scope="module")
def rows(fixture, optimized_compilation):
    with optimized_compilation():
        return parity.run_parity(fixture)


def test_dlnr_passes_every_parity_row(rows):
    failed = [row for row in rows if not row.passed]
    assert not failed, parity.format_table(rows)


def test_dlnr_parity_covers_every_array_of_the_fixture(fixture, rows):
    assert set(fixture.arrays) - set(INPUTS) | {parity.INFERENCE_FORWARD_ROW} == {row.name for row in rows}


def test_dlnr_fixture_arch_is_the_registered_default(fixture):
    spec = get_model_spec("dlnr")
    assert spec.config_from_official(fixture.meta["arch"]) == spec.config()


def test_dlnr_holds_the_official_parameters_but_two_modules_it_never_calls(fixture):
    """The official count (57.37 M) includes the extractor's ``refinement`` stage and
    ``output`` conv, which its forward never calls and the port does not build."""
    spec = get_model_spec("dlnr")
    unused = spec.keys.unused_prefixes(spec.config())
    never_called = sum(
        int(np.prod(shape)) for key, shape, dtype, alias in fixture.manifest
        if alias is None and key.startswith(unused) and not key.endswith(("running_mean", "running_var"))
    )
    assert never_called == 828_196
    assert spec.count_parameters() + never_called == fixture.meta["n_params"] == 57_378_681


def test_dlnr_is_told_from_its_keys(fixture):
    state = parity.fixture_state_dict(fixture.manifest, fixture.meta["seed"])
    assert convert.identify_model(state, "dlnr.pth").name == "dlnr"


# ---------------------------------------------------------- the released behaviours


def test_the_lstm_cell_state_is_overwritten_by_the_hidden_state_unless_carried():
    rng = np.random.default_rng(0)
    h = jnp.asarray(np.tanh(rng.standard_normal((1, 4, 6, 8))), jnp.float32)
    c = jnp.asarray(rng.standard_normal((1, 4, 6, 8)), jnp.float32)
    x = jnp.asarray(rng.standard_normal((1, 4, 6, 5)), jnp.float32)
    cell = ConvLSTM()
    variables = cell.init(jax.random.PRNGKey(0), h, x)
    released = cell.apply(variables, h, x)  # the official forward: c = h
    for ours, theirs in zip(released, cell.apply(variables, (h, h), x)):
        np.testing.assert_array_equal(ours, theirs)
    carried_c, carried_h = cell.apply(variables, (c, h), x)
    assert np.max(np.abs(carried_h - released[1])) > 1e-2
    # the LSTM equations, one pixel: c' = c f + i g, h' = o tanh(c')
    params = variables["params"]
    hx = jnp.concatenate([h, x], -1)

    def gate(name):
        return jax.lax.conv_general_dilated(hx, params[name]["kernel"], (1, 1), "SAME",
                                            dimension_numbers=("NHWC", "HWIO", "NHWC")) + params[name]["bias"]

    expected_c = c * jax.nn.sigmoid(gate("conv_ft")) + jax.nn.sigmoid(gate("conv_it")) * jnp.tanh(gate("conv_c_t"))
    np.testing.assert_allclose(carried_c, expected_c, atol=1e-5)
    np.testing.assert_allclose(carried_h, jax.nn.sigmoid(gate("conv_ot")) * jnp.tanh(expected_c), atol=1e-5)


TINY_DLNR = dict(transformer_width=16, hidden_dim=32, transformer_blocks=(1, 1, 1, 1), feature_dim=32,
                 n_gru_layers=2, corr_levels=2, corr_radius=2, unroll_iterations=True)


def _images(seed: int = 0, size=(32, 64)):
    rng = np.random.default_rng(seed)
    left = rng.integers(0, 256, (1, *size, 3)).astype(np.uint8)
    return left, np.roll(left, -2, axis=2)


def test_carry_cell_state_changes_the_prediction_and_needs_lstms():
    spec = get_model_spec("dlnr")
    config = spec.config(**TINY_DLNR)
    variables = random_variables(config)
    left, right = _images()
    outputs = [
        jax.jit(lambda v, c=c: spec.build(c).apply(v, left, right, iters=2, test_mode=True))(variables)
        for c in (config, dataclasses.replace(config, carry_cell_state=True))
    ]
    assert np.max(np.abs(np.asarray(outputs[0]) - np.asarray(outputs[1]))) > 1e-4
    with pytest.raises(ConfigError, match="carry_cell_state is an LSTM option"):
        get_model_spec("raft_stereo").config(carry_cell_state=True)


def test_the_refinement_runs_only_where_the_whole_batch_is_positive():
    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.uniform(-1, 1, (2, 32, 64, 3)), jnp.float32)
    disp = jnp.asarray(rng.uniform(1, 8, (2, 32, 64)), jnp.float32)
    refinement = NormalizationRefinement()
    variables = jax.jit(refinement.init)(jax.random.PRNGKey(0), disp, images, images)

    final = jax.jit(lambda d: refine_final(refinement.bind(variables), d, images, images))

    refined, fired = final(disp)
    assert bool(fired)
    np.testing.assert_allclose(refined, disp + refinement.apply(variables, disp, images, images), rtol=1e-6)
    one_zero = disp.at[1, 5, 7].set(0.0)  # one pixel of the second pair: nothing is refined
    kept, fired = final(one_zero)
    assert not bool(fired)
    np.testing.assert_array_equal(kept, one_zero)


def test_the_warp_reads_the_official_grid():
    """``disp_warp``: a grid normalised by W - 1 and H - 1, sampled with
    ``align_corners=False`` and border padding."""
    rng = np.random.default_rng(0)
    right = rng.uniform(-1, 1, (1, 12, 20, 3)).astype(np.float32)
    disp = rng.uniform(0, 6, (1, 12, 20)).astype(np.float32)
    ours = warp_right_to_left(jnp.asarray(right), jnp.asarray(disp))
    h, w = disp.shape[1:]
    x = np.arange(w)[None, None, :] - disp
    y = np.broadcast_to(np.arange(h)[None, :, None], x.shape).astype(np.float32)
    grid = np.stack([2 * (x / (w - 1)) - 1, 2 * (y / (h - 1)) - 1], axis=-1).astype(np.float32)
    theirs = torch.nn.functional.grid_sample(
        torch.from_numpy(np.moveaxis(right, -1, 1)), torch.from_numpy(grid), mode="bilinear", padding_mode="border",
        align_corners=False,
    ).numpy()
    np.testing.assert_allclose(np.moveaxis(np.asarray(ours), -1, 1), theirs, atol=1e-5)


def test_pixel_shuffles_match_pytorch():
    x = np.random.default_rng(0).standard_normal((2, 8, 12, 3)).astype(np.float32)
    unshuffled = pixel_unshuffle(jnp.asarray(x), 4)
    theirs = torch.nn.PixelUnshuffle(4)(torch.from_numpy(np.moveaxis(x, -1, 1))).numpy()
    np.testing.assert_array_equal(np.moveaxis(np.asarray(unshuffled), -1, 1), theirs)
    np.testing.assert_array_equal(pixel_shuffle(unshuffled, 4), x)


def test_the_refined_prediction_joins_the_sequence_loss_only_when_it_fired():
    rng = np.random.default_rng(0)
    gt = jnp.asarray(rng.uniform(0, 20, (1, 8, 8)), jnp.float32)
    valid = jnp.ones_like(gt)
    preds = jnp.asarray(rng.uniform(0, 20, (4, 1, 8, 8)), jnp.float32)
    final = jnp.asarray(rng.uniform(0, 20, (1, 8, 8)), jnp.float32)
    fired, _ = sequence_loss(preds, gt, valid, final_disp=final, refinement_fired=jnp.asarray(True))
    not_fired, _ = sequence_loss(preds, gt, valid, final_disp=final, refinement_fired=jnp.asarray(False))
    np.testing.assert_allclose(fired, sequence_loss(jnp.concatenate([preds, final[None]]), gt, valid)[0], rtol=1e-6)
    np.testing.assert_allclose(not_fired, sequence_loss(preds, gt, valid)[0], rtol=1e-6)


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"shared_backbone": True}, "the transformer encoder has no such option"),
        ({"hidden_dim": 64}, "needs hidden_dim 128"),
        ({"large_cell": "conv"}, "must both be 'lstm' or neither"),
    ],
)
def test_options_that_do_not_fit_the_transformer_or_the_lstms_are_refused(fields, message):
    with pytest.raises(ConfigError, match=message):
        get_model_spec("selective_dlnr").config(**fields)


# ---------------------------------------------------------------- Selective-DLNR


def test_selective_dlnr_trains_a_step_evaluates_and_predicts(tmp_path):
    spec = get_model_spec("selective_dlnr")
    config = spec.config(**TINY_DLNR)
    schedule = trainer.onecycle_schedule(1e-3, 200)
    steps = trainer.Trainer(spec, config, 1, schedule)
    variables = random_variables(config)
    before = traverse_util.flatten_dict(variables["params"])
    state = steps.replicate(trainer.create_train_state(steps.model, variables, trainer.make_optimizer(schedule)))
    left, right = _images(size=(32, 32))
    batch = {"left": np.concatenate([left, left]), "right": np.concatenate([right, right]),
             "disp": np.full((2, 32, 32), 2.0, np.float32), "valid": np.ones((2, 32, 32), np.float32)}
    state, metrics = steps.step(state, steps.global_batch(batch))
    assert np.isfinite(float(metrics["loss"])) and int(state.bad_step) == -1
    after = traverse_util.flatten_dict(jax.device_get(state.params))
    for branch in ("small_gru", "large_gru"):  # both LSTM branches of the finest SRU learn
        key = ("refinement", "update_block", "gru04", branch, "conv_ft", "kernel")
        assert np.max(np.abs(after[key] - before[key])) > 0
    assert not any(k[0].startswith("bias_convs") for k in after) and ("cam", "fc_0", "kernel") in after

    checkpoint = tmp_path / "selective_dlnr.msgpack"
    convert.save_checkpoint(checkpoint, spec, config, jax.device_get({"params": state.params, "batch_stats": state.batch_stats}))
    sceneflow_tree(tmp_path / "sf", [np.full((32, 32), 2.0, np.float32)], left=left[0])
    assert evaluation.main(["--checkpoint", str(checkpoint), "--dataset", "sceneflow", "--root", str(tmp_path / "sf"),
                            "--iters", "2", "--output", str(tmp_path / "eval.json"), "--no-progress"]) == 0
    result = json.loads((tmp_path / "eval.json").read_text())
    assert result["model"] == "selective_dlnr" and np.isfinite(result["results"]["2"]["epe"])

    image = tmp_path / "sf/frames_finalpass/TEST/A/0000/left/0000.png"
    assert predict.main(["--checkpoint", str(checkpoint), "--left", str(image), "--right",
                         str(image).replace("left", "right"), "--iters", "2", "--outputs", "npy", "attention",
                         "--output-dir", str(tmp_path / "out"), "--no-legend"]) == 0
    assert np.load(tmp_path / "out/npy/0000.npy").shape == (32, 32)
    assert sorted(p.name for p in (tmp_path / "out").glob("attention/*.png")) == ["0000.gru04.png", "0000.gru08.png"]
