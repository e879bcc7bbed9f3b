"""Evaluation protocols: metrics on crafted predictions with errors known by construction,
each protocol's aggregation against a hand computation, the Canny edge split, the padded
and swept forward, and ``eval.py`` end to end on a tiny tree of every dataset layout."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
from flax import traverse_util

from selective_jax import evaluation, inference
from selective_jax.convert import save_checkpoint
from selective_jax.data import frame_io
from selective_jax.evaluation import (
    aggregate,
    canny_edges,
    eth3d_protocol,
    kitti_protocol,
    middlebury_protocol,
    pair_stats,
    sceneflow_protocol,
)
from selective_jax.inference import Forward
from selective_jax.models.registry import get_model_spec

REPO = Path(__file__).resolve().parent.parent
TINY_RAFT = get_model_spec("selective_raft").config(hidden_dim=32, n_gru_layers=2, corr_levels=2, corr_radius=2,
                                encoder_dims=(32, 48, 64), feature_dim=64)
# Not multiples of 32: padded to 64x96, 9 rows on top, 10 at the bottom, 13 on each side.
H, W = 45, 70


# ------------------------------------------------------------------ crafted predictions


def sample(gt, valid=None, nocc=None, left=None, name="pair"):
    gt = np.asarray(gt, np.float32)
    out = {"name": name, "disp": gt, "valid": np.ones_like(gt) if valid is None else np.asarray(valid, np.float32)}
    if nocc is not None:
        out["nocc"] = np.asarray(nocc, np.float32)
    if left is not None:
        out["left"] = left
    return out


def score(protocol, pairs):
    """pairs: (pred, sample) -> the protocol's aggregated metrics."""
    stats = [pair_stats(protocol, s["name"], pred, s["disp"], protocol.regions(s)) for pred, s in pairs]
    return aggregate(protocol, stats)


def integer_gt(shape, seed=0, high=150):
    # Integer disparities: gt +- an integer offset is exact in float32, so "> 1 px" is decidable.
    return np.random.default_rng(seed).integers(1, high, shape).astype(np.float32)


@pytest.mark.parametrize("make", [sceneflow_protocol, lambda: kitti_protocol(2015)])
def test_constant_offsets(make):
    protocol = make()
    gt = integer_gt((6, 8))
    for offset, epe, over1, over3 in [(0.5, 0.5, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0), (2.0, 2.0, 100.0, 0.0),
                                      (-3.0, 3.0, 100.0, 0.0), (4.0, 4.0, 100.0, 100.0)]:
        result = score(protocol, [(gt + offset, sample(gt))])
        assert result["epe"] == pytest.approx(epe)
        assert result["d1"] == pytest.approx(over3)  # strictly above 3 px
        if "bad1" in result:
            assert result["bad1"] == pytest.approx(over1)  # strictly above 1 px


def test_outliers_in_known_pixels_eth3d_and_middlebury():
    gt = integer_gt((5, 10), seed=1)
    pred = gt + 0.25
    pred[1, 2] += 1.0  # error 1.25: bad-1, not bad-2
    pred[3, 4] -= 2.0  # error 1.75: bad-1, not bad-2
    pred[4, 9] += 7.75  # error 8: both
    ones = np.ones_like(gt)
    eth3d = score(eth3d_protocol(), [(pred, sample(gt, nocc=ones))])
    middlebury = score(middlebury_protocol("F"), [(pred, sample(gt, nocc=ones))])
    assert eth3d["bad1"] == pytest.approx(100 * 3 / 50)
    assert middlebury["bad2"] == pytest.approx(100 * 1 / 50)
    expected_epe = (47 * 0.25 + 1.25 + 1.75 + 8.0) / 50
    assert eth3d["epe"] == pytest.approx(expected_epe) and middlebury["epe"] == pytest.approx(expected_epe)


@pytest.mark.parametrize("protocol", [eth3d_protocol(), middlebury_protocol("H")])
def test_occluded_and_invalid_pixels_do_not_count(protocol):
    gt = np.full((4, 5), 10.0, np.float32)
    pred = gt + 0.5
    nocc, valid = np.ones_like(gt), np.ones_like(gt)
    pred[0, :] = 500.0
    nocc[0, :] = 0  # occluded row: a 490 px error that must not count
    pred[1, 0] = -100.0
    valid[1, 0] = 0  # no ground truth there
    result = score(protocol, [(pred, sample(gt, valid, nocc))])
    assert result["epe"] == pytest.approx(0.5)
    assert result[protocol.metrics[0].key] == 0.0


def test_ground_truth_at_or_above_192_is_excluded_for_sceneflow_and_kitti_only():
    gt = np.array([[191.0, 192.0, 500.0, 10.0]], np.float32)
    pred = gt + np.array([[2.0, 50.0, 80.0, 4.0]], np.float32)
    for protocol in (sceneflow_protocol(), kitti_protocol(2012)):
        result = score(protocol, [(pred, sample(gt))])
        assert result["epe"] == pytest.approx(3.0)  # (2 + 4) / 2: 192 and 500 dropped
        assert result["d1"] == pytest.approx(50.0)
    nocc = np.ones_like(gt)
    assert score(eth3d_protocol(), [(pred, sample(gt, nocc=nocc))])["epe"] == pytest.approx(136 / 4)
    assert score(middlebury_protocol(), [(pred, sample(gt, nocc=nocc))])["epe"] == pytest.approx(136 / 4)


def test_kitti_benchmark_d1_needs_both_3px_and_5_percent_over_all_valid_pixels():
    gt = np.array([[100.0, 100.0, 20.0, 250.0, 10.0]], np.float32)
    error = np.array([[4.0, 6.0, 4.0, 20.0, 0.0]], np.float32)
    # 4 px on 100 px is under 5 %: an official D1 outlier, not a benchmark one; the 250 px
    # pixel is out of the official mask (>= 192) but in the benchmark's.
    result = score(kitti_protocol(2015), [(gt + error, sample(gt))])
    assert result["d1"] == pytest.approx(100 * 3 / 4)
    assert result["d1_kitti"] == pytest.approx(100 * 3 / 5)
    assert result["epe"] == pytest.approx(14 / 4)


def test_kitti_aggregation_epe_per_image_d1_pooled():
    # Pair A: 4 pixels, errors 1, 1, 1, 5 (EPE 2, one outlier); pair B: 1 pixel, error 4.
    gt_a, gt_b = np.full((1, 4), 50.0, np.float32), np.full((1, 1), 50.0, np.float32)
    pred_a = gt_a + np.array([[1, 1, 1, 5]], np.float32)
    result = score(kitti_protocol(2015), [(pred_a, sample(gt_a)), (gt_b + 4, sample(gt_b))])
    assert result["epe"] == pytest.approx((2.0 + 4.0) / 2)  # not pooled: 12 / 5
    assert result["d1"] == pytest.approx(100 * 2 / 5)  # not per image: (25 + 100) / 2
    assert result["d1_kitti"] == pytest.approx(100 * 2 / 5)


def test_eth3d_and_middlebury_aggregate_per_image():
    gt_a, gt_b = np.full((2, 5), 30.0, np.float32), np.full((1, 2), 30.0, np.float32)
    err_a = np.zeros((2, 5), np.float32)
    err_a[0, 0] = 2.5  # one bad-1 and bad-2 pixel of 10
    pairs = [(gt_a + err_a, sample(gt_a, nocc=np.ones_like(gt_a))), (gt_b + 1.5, sample(gt_b, nocc=np.ones_like(gt_b)))]
    eth3d = score(eth3d_protocol(), pairs)
    assert eth3d["epe"] == pytest.approx((0.25 + 1.5) / 2)
    assert eth3d["bad1"] == pytest.approx((10.0 + 100.0) / 2)
    middlebury = score(middlebury_protocol(), pairs)
    assert middlebury["bad2"] == pytest.approx((10.0 + 0.0) / 2)


def test_sceneflow_aggregates_per_batch_of_8_then_nanmean():
    # Pairs 0..7 (the first batch): pair 0 has 3 pixels of error 4, pairs 1..7 one pixel of
    # error 1. Pair 8 (a short second batch): 2 pixels, errors 2 and 6. Pair 9 (also in the
    # second batch) has no valid pixel. A batch with no valid pixel at all is skipped.
    pairs = []
    gt3, gt1, gt2 = np.full((1, 3), 20.0, np.float32), np.full((1, 1), 20.0, np.float32), np.full((1, 2), 20.0, np.float32)
    pairs.append((gt3 + 4, sample(gt3)))
    pairs += [(gt1 + 1, sample(gt1)) for _ in range(7)]
    pairs.append((gt2 + np.array([[2, 6]], np.float32), sample(gt2)))
    pairs.append((gt1 + 9, sample(gt1, valid=np.zeros_like(gt1))))
    batch1_epe, batch2_epe = (12 + 7) / 10, 8 / 2
    batch1_d1, batch2_d1 = 100 * 3 / 10, 100 * 1 / 2
    batch1_bad1, batch2_bad1 = 100 * 3 / 10, 100 * 2 / 2
    result = score(sceneflow_protocol(), pairs)
    assert result["epe"] == pytest.approx((batch1_epe + batch2_epe) / 2)
    assert result["d1"] == pytest.approx((batch1_d1 + batch2_d1) / 2)
    assert result["bad1"] == pytest.approx((batch1_bad1 + batch2_bad1) / 2)
    empty_batches = [(gt1 + 1, sample(gt1)) for _ in range(8)] + [(gt1, sample(gt1, valid=np.zeros_like(gt1)))]
    assert score(sceneflow_protocol(), empty_batches)["epe"] == pytest.approx(1.0)


def test_per_image_protocols_are_nan_when_a_pair_has_no_counted_pixel():
    # The official np.mean over pairs propagates the NaN of a pair without pixels.
    gt = np.full((2, 2), 5.0, np.float32)
    pairs = [(gt + 1, sample(gt, nocc=np.ones_like(gt))), (gt, sample(gt, nocc=np.zeros_like(gt)))]
    assert math.isnan(score(eth3d_protocol(), pairs)["epe"])


# ------------------------------------------------------------------------- edge split


def rectangle_image(top=10, bottom=34, left=20, right=49):
    """Black (H, W) RGB image with a white rectangle over rows top..bottom, cols left..right."""
    image = np.zeros((H, W, 3), np.uint8)
    image[top:bottom + 1, left:right + 1] = 255
    return image


def border_band(width=2, top=10, bottom=34, left=20, right=49):
    """Pixels within ``width`` px of the rectangle's border, inside or out."""
    rows, cols = np.mgrid[:H, :W]
    outer = (rows >= top - width) & (rows <= bottom + width) & (cols >= left - width) & (cols <= right + width)
    inner = (rows >= top + width) & (rows <= bottom - width) & (cols >= left + width) & (cols <= right - width)
    return outer & ~inner


def test_canny_edges_follow_the_rectangle_border_of_the_grey_left_image():
    image = rectangle_image()
    edges = canny_edges(image)
    assert edges.dtype == bool and edges.shape == (H, W)
    assert not (edges & ~border_band(width=1)).any()  # nothing away from the border
    for side in (edges[8:12, 25:45], edges[32:37, 25:45], edges[15:30, 18:22], edges[15:30, 47:52]):
        assert side.any()  # every side is found
    # No 8-bit image has a 3x3 Sobel L1 gradient |gx| + |gy| above 2 * 4 * 255 = 2040.
    assert not canny_edges(image, (2100.0, 2200.0)).any()
    # Colour only in the red channel: grey is 0.299 * R, edges still there.
    red = image.copy()
    red[..., 1:] = 0
    assert canny_edges(red).any()


def test_edge_split_counts_edges_and_non_edges_apart():
    image = rectangle_image()
    band = border_band()
    gt = np.full((H, W), 20.0, np.float32)
    error = np.where(band, 3.0, 0.5).astype(np.float32)  # every Canny edge lies in the band
    edges = cv2.Canny(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), 100, 200) > 0
    n_edges, n_band = int(edges.sum()), int(band.sum())
    assert n_edges > 0 and not (edges & ~band).any()
    result = score(sceneflow_protocol(edge_regions=True), [(gt + error, sample(gt, left=image))])
    assert result["edges/epe"] == pytest.approx(3.0)
    assert result["edges/bad1"] == pytest.approx(100.0)
    n_rest = H * W - n_edges
    assert result["non_edges/epe"] == pytest.approx((3.0 * (n_band - n_edges) + 0.5 * (H * W - n_band)) / n_rest)
    assert result["non_edges/bad1"] == pytest.approx(100 * (n_band - n_edges) / n_rest)
    assert result["epe"] == pytest.approx((3.0 * n_band + 0.5 * (H * W - n_band)) / (H * W))


# ---------------------------------------------------------------------------- forward


def random_variables(config, seed=0, model="selective_raft"):
    """Random weights (kernels ~ N(0, 1 / fan_in)), unit norm scales and variances, drawn
    on the host from ``model``'s traced variable shapes (compiling an init costs more than
    the steps the tests run)."""
    rng = np.random.default_rng(seed)
    shapes = traverse_util.flatten_dict(dict(get_model_spec(model).variable_shapes(config)))
    variables = {}
    for path, shape in shapes.items():
        if path[-1] == "kernel":
            value = rng.normal(0, 1 / math.sqrt(math.prod(shape.shape[:-1])), shape.shape)
        elif path[-1] in ("scale", "var"):
            value = np.ones(shape.shape)
        else:
            value = np.zeros(shape.shape)
        variables[path] = value.astype(shape.dtype)
    return traverse_util.unflatten_dict(variables)


def test_sweep_forward_pads_crops_and_matches_separate_runs():
    spec = get_model_spec("selective_raft")
    variables = random_variables(TINY_RAFT)
    rng = np.random.default_rng(3)
    left = rng.integers(0, 256, (1, H, W, 3), dtype=np.uint8)
    right = np.roll(left, -3, axis=2)
    padded_left = np.pad(left, ((0, 0), (9, 10), (13, 13), (0, 0)), mode="edge")
    padded_right = np.pad(right, ((0, 0), (9, 10), (13, 13), (0, 0)), mode="edge")
    model = spec.build(TINY_RAFT)
    separate = {k: np.asarray(jax.jit(lambda v, a, b, k=k: model.apply(v, a, b, iters=k, test_mode=True))(
        variables, padded_left.astype(np.float32), padded_right.astype(np.float32)))[:, 9:54, 13:83]
        for k in (1, 2)}
    assert np.abs(separate[2] - separate[1]).max() > 1e-3  # the second iteration changes something

    sweep = Forward(spec, TINY_RAFT, [2, 1])
    assert sweep.iters == (1, 2) and sweep.multiple == 32
    source = [{"name": "pair", "left": left[0], "right": right[0], "disp": np.zeros((H, W), np.float32),
               "valid": np.ones((H, W), np.float32)}]
    result = evaluation.evaluate(sceneflow_protocol(), source, sweep, variables, progress=False)
    assert sweep.compile_seconds.keys() == {"64x96"}
    for k in (1, 2):
        # With zero ground truth the EPE is the mean |prediction| over the |gt| < 192 mask.
        assert result.results[k]["epe"] == pytest.approx(np.abs(separate[k]).mean(), rel=1e-4)
    swept = sweep(variables, padded_left, padded_right)
    assert swept.disparity.shape == (2, 1, 64, 96) and swept.seconds > 0
    for index, k in enumerate((1, 2)):
        np.testing.assert_allclose(swept.disparity[index][:, 9:54, 13:83], separate[k], atol=1e-3)
    single = Forward(spec, TINY_RAFT, 2)
    np.testing.assert_allclose(single(variables, padded_left, padded_right).disparity[0][:, 9:54, 13:83],
                               separate[2], atol=1e-3)


def _multiply_adds(eqn) -> int:
    """Of a convolution or matrix product; 0 for anything else."""
    out = math.prod(eqn.outvars[0].aval.shape)
    if eqn.primitive.name == "conv_general_dilated":
        kernel = eqn.invars[1].aval.shape
        return out * math.prod(kernel) // kernel[eqn.params["dimension_numbers"].rhs_spec[0]]
    if eqn.primitive.name == "dot_general":
        (contracting, _), _ = eqn.params["dimension_numbers"]
        return out * math.prod(eqn.invars[0].aval.shape[d] for d in contracting)
    return 0


def equations_in_loops(jaxpr, inside: bool = False):
    """The equations of a jaxpr inside its scans (any depth)."""
    for eqn in jaxpr.eqns:
        if inside:
            yield eqn
        for param in eqn.params.values():
            for sub in param if isinstance(param, (list, tuple)) else [param]:
                if isinstance(sub, (jax.extend.core.ClosedJaxpr, jax.extend.core.Jaxpr)):
                    yield from equations_in_loops(getattr(sub, "jaxpr", sub), inside or eqn.primitive.name == "scan")


def test_the_forward_convolves_the_context_once_where_its_convs_fit_the_budget(monkeypatch):
    """``hoist_context_convs`` unset: the forward's iterations leave out the context's share
    of every gate conv (computed once before them) while those outputs fit
    ``HOISTED_CONTEXT_MAX_BYTES``; beyond it the iterations are those of the official order."""
    spec = get_model_spec("selective_raft")
    variables = random_variables(TINY_RAFT)
    shape = (1, 64, 96, 3)

    def in_loops(config):
        jaxpr = Forward(spec, config, 2)._trace(variables, shape, np.uint8).jaxpr.jaxpr
        return sum(map(_multiply_adds, equations_in_loops(jaxpr)))

    official_order = in_loops(dataclasses.replace(TINY_RAFT, hoist_context_convs=False, iteration_lowering="lax_scan"))
    assert in_loops(TINY_RAFT) < official_order
    monkeypatch.setattr(inference, "HOISTED_CONTEXT_MAX_BYTES", 0)
    assert in_loops(TINY_RAFT) == official_order


def test_the_forward_compiles_large_float32_images_with_eigen_convolutions_the_rest_with_ynnpack():
    """Float32 from 384x512: Eigen's convolutions; smaller, or in bfloat16 (whose iterations'
    convs are YNNPACK products of bfloat16), XLA:CPU's default YNNPACK fusions."""
    spec = get_model_spec("selective_raft")
    variables = spec.init(TINY_RAFT)
    small, large = (1, 64, 96, 3), (1, 384, 512, 3)
    program = {}
    for dtype, shapes in (("float32", (small, large)), ("bfloat16", (large,))):
        forward = Forward(spec, dataclasses.replace(TINY_RAFT, dtype=dtype), 1)
        for shape in shapes:
            forward.compile(variables, shape)
            program[dtype, shape] = forward._compiled[forward._key(shape, np.uint8)].as_text()
    assert "ynn_fusion" in program["float32", small]  # XLA:CPU's default: the convolutions are YNNPACK fusions
    assert "ynn_fusion" not in program["float32", large] and " convolution(" in program["float32", large]
    assert "ynn_fusion" in program["bfloat16", large]


# ---------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def zero_checkpoint(tmp_path_factory) -> Path:
    """A tiny Selective-RAFT with every weight 0: every update is 0, so it predicts
    disparity 0 everywhere and each error is the ground truth itself."""
    spec = get_model_spec("selective_raft")
    zeros = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), spec.variable_shapes(TINY_RAFT))
    path = tmp_path_factory.mktemp("checkpoint") / "zero_raft.msgpack"
    save_checkpoint(path, spec, TINY_RAFT, zeros)
    return path


def write_rgb(path: Path, rgb=None, shape=(H, W)):
    path.parent.mkdir(parents=True, exist_ok=True)
    if rgb is None:
        rgb = np.random.default_rng(len(str(path))).integers(0, 256, (*shape, 3), dtype=np.uint8)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def write_pfm(path: Path, disp):
    path.parent.mkdir(parents=True, exist_ok=True)
    frame_io.write_pfm(str(path), np.asarray(disp, np.float32))


def write_png(path: Path, values, dtype):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.asarray(values, dtype))


def table_rows(out: str) -> list[list[str]]:
    """The cells of the printed table's rows (header first), without the rule line."""
    return [[cell.strip() for cell in line.split("|")[1:-1]]
            for line in out.splitlines() if line.startswith("| ")]


def run_eval(args, tmp_path, capsys) -> tuple[dict, str]:
    output = tmp_path / "result.json"
    assert evaluation.main([*map(str, args), "--output", str(output), "--no-progress"]) == 0
    return json.loads(output.read_text()), capsys.readouterr().out


def sceneflow_tree(root: Path, gts, left=None):
    for index, gt in enumerate(gts):
        rel = f"TEST/A/0000/left/{index:04d}"
        write_rgb(root / f"frames_finalpass/{rel}.png", left)
        write_rgb(root / f"frames_finalpass/{rel.replace('left', 'right')}.png", left)
        write_pfm(root / f"disparity/{rel}.pfm", gt)


def test_sceneflow_end_to_end_per_batch_and_192_cut(zero_checkpoint, tmp_path, capsys):
    gts = [np.ones((H, W), np.float32) for _ in range(9)]
    gts[0][:5] = 500.0  # valid (< 1024) but out of the |gt| < 192 mask
    gts[0][5, 0] = np.inf  # invalid
    gts[8][:, :35], gts[8][:, 35:] = 2.0, 250.0
    sceneflow_tree(tmp_path / "sf", gts)
    result, out = run_eval(["--model", "selective_raft", "--checkpoint", zero_checkpoint, "--dataset", "sceneflow",
                            "--root", tmp_path / "sf", "--iters", 1], tmp_path, capsys)
    # Batch 1 (pairs 0-7): every counted error is 1. Batch 2 (pair 8): every counted error is 2.
    assert result["results"]["1"] == pytest.approx({"epe": 1.5, "bad1": 50.0, "d1": 0.0})
    assert result["pairs"] == 9 and result["reader"] == "things_test"
    assert [p["pixels"]["all"] for p in result["per_pair"]][:2] == [H * W - 5 * W - 1, H * W]
    assert result["timing"]["timed_pairs"] == 9 and result["timing"]["seconds_per_pair_mean"] > 0
    assert result["timing"]["device"] == evaluation.device_description()
    assert table_rows(out) == [["Model", "EPE (px)", ">1px (%)", ">3px (%)"], ["selective_raft", "1.500", "50.00", "0.00"]]
    assert "Scene Flow (FlyingThings3D TEST, finalpass): selective_raft, 9 pairs, 1 iteration" in out


@pytest.mark.parametrize("year, dirs", [(2012, ("colored_0", "colored_1", "disp_occ")),
                                        (2015, ("image_2", "image_3", "disp_occ_0"))])
def test_kitti_end_to_end(zero_checkpoint, tmp_path, capsys, year, dirs):
    root = tmp_path / f"kitti{year}"
    left_dir, right_dir, disp_dir = dirs
    raw_a, raw_b = np.zeros((H, W), np.uint16), np.zeros((H, W), np.uint16)
    raw_a[0, :10], raw_a[1, :5], raw_a[2, 0] = 2 * 256, 4 * 256, 200 * 256
    raw_b[0, :4] = 256
    for index, raw in enumerate((raw_a, raw_b)):
        name = f"{index:06d}_10.png"
        write_rgb(root / "training" / left_dir / name)
        write_rgb(root / "training" / right_dir / name)
        write_png(root / "training" / disp_dir / name, raw, np.uint16)
    result, out = run_eval(["--checkpoint", zero_checkpoint, "--dataset", f"kitti{year}", "--root", root],
                           tmp_path, capsys)
    # EPE per image: (10 * 2 + 5 * 4) / 15 and 1; D1 pooled: the 5 pixels of 4 px among 19
    # (the 200 px pixel is cut); D1-all pooled over all 20 valid pixels, the 200 px one included.
    assert result["results"]["32"]["epe"] == pytest.approx((40 / 15 + 1) / 2)
    assert result["results"]["32"]["d1"] == pytest.approx(100 * 5 / 19)
    assert result["results"]["32"]["d1_kitti"] == pytest.approx(100 * 6 / 20)
    assert table_rows(out) == [["Model", "EPE (px)", "D1 >3px (%)", "D1-all >3px&>5% (%)"],
                               ["selective_raft", "1.833", "26.32", "30.00"]]


def test_eth3d_end_to_end_two_image_sizes(zero_checkpoint, tmp_path, capsys):
    root = tmp_path / "eth3d"
    scenes = {}
    gt_a, nocc_a = np.full((H, W), np.inf, np.float32), np.full((H, W), 255, np.uint8)
    gt_a[0, :20], gt_a[1, :10], gt_a[2, 0] = 0.5, 2.0, 300.0  # 300 px counts: no 192 cut
    gt_a[3, :5], nocc_a[3, :5] = 100.0, 0  # occluded
    scenes["courtyard"] = (gt_a, nocc_a)
    gt_b, nocc_b = np.full((40, 60), np.inf, np.float32), np.full((40, 60), 255, np.uint8)
    gt_b[0, :5] = 3.0
    scenes["delivery_area"] = (gt_b, nocc_b)
    for scene, (gt, nocc) in scenes.items():
        write_rgb(root / f"two_view_training/{scene}/im0.png", shape=gt.shape)
        write_rgb(root / f"two_view_training/{scene}/im1.png", shape=gt.shape)
        write_pfm(root / f"two_view_training_gt/{scene}/disp0GT.pfm", gt)
        write_png(root / f"two_view_training_gt/{scene}/mask0nocc.png", nocc, np.uint8)
    result, out = run_eval(["--checkpoint", zero_checkpoint, "--dataset", "eth3d", "--root", root, "--iters", 2],
                           tmp_path, capsys)
    assert result["results"]["2"]["epe"] == pytest.approx((330 / 31 + 3.0) / 2)
    assert result["results"]["2"]["bad1"] == pytest.approx((100 * 11 / 31 + 100.0) / 2)
    assert result["timing"]["compile_seconds"].keys() == {"64x96", "64x64"}
    assert table_rows(out) == [["Model", "Bad 1.0 (%)", "EPE (px)"], ["selective_raft", "67.74", "6.823"]]


def test_middlebury_end_to_end(zero_checkpoint, tmp_path, capsys):
    root = tmp_path / "middlebury"
    gt_a, nocc_a = np.full((H, W), np.inf, np.float32), np.zeros((H, W), np.uint8)
    gt_a[0, :8], gt_a[1, :2], gt_a[2, 0] = 1.0, 5.0, 400.0
    nocc_a[:3] = 255
    gt_a[4, :5], nocc_a[4, :5] = 50.0, 128  # occluded (MiddEval3 marks them 128)
    gt_b, nocc_b = np.full((H, W), np.inf, np.float32), np.zeros((H, W), np.uint8)
    gt_b[0, :4], nocc_b[0, :4] = 3.0, 255
    for scene, gt, nocc in (("Adirondack", gt_a, nocc_a), ("Jadeplant", gt_b, nocc_b)):
        folder = root / "MiddEval3" / "trainingF" / scene
        write_rgb(folder / "im0.png")
        write_rgb(folder / "im1.png")
        write_pfm(folder / "disp0GT.pfm", gt)
        write_png(folder / "mask0nocc.png", nocc, np.uint8)
    result, out = run_eval(["--checkpoint", zero_checkpoint, "--dataset", "middlebury", "--root", root, "--iters", 1],
                           tmp_path, capsys)
    assert result["reader"] == "middeval3_F"
    assert result["results"]["1"]["epe"] == pytest.approx((418 / 11 + 3.0) / 2)
    assert result["results"]["1"]["bad2"] == pytest.approx((100 * 3 / 11 + 100.0) / 2)
    assert table_rows(out) == [["Model", "Bad 2.0 (%)", "EPE (px)"], ["selective_raft", "63.64", "20.500"]]


def test_workdir_with_its_config(tmp_path, capsys):
    spec = get_model_spec("selective_raft")
    zeros = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), spec.variable_shapes(TINY_RAFT))
    workdir = tmp_path / "run"
    with ocp.CheckpointManager((workdir / "checkpoints").absolute()) as manager:
        manager.save(5, args=ocp.args.Composite(state=ocp.args.StandardSave(dict(zeros))))
        manager.wait_until_finished()
    config = tmp_path / "tiny.py"
    config.write_text(
        "import ml_collections\n\n\ndef get_config(model='selective_raft'):\n"
        "    return ml_collections.ConfigDict({'model': model, 'arch': {'hidden_dim': 32, 'n_gru_layers': 2, "
        "'corr_levels': 2, 'corr_radius': 2, 'encoder_dims': [32, 48, 64], 'feature_dim': 64}})\n")
    gt = np.full((H, W), 7.0, np.float32)
    sceneflow_tree(tmp_path / "sf", [gt])
    result, _ = run_eval(["--checkpoint", workdir, "--config", f"{config}:selective_raft", "--dataset", "sceneflow",
                          "--root", tmp_path / "sf", "--iters", 1], tmp_path, capsys)
    assert result["results"]["1"] == pytest.approx({"epe": 7.0, "bad1": 100.0, "d1": 100.0})
    assert result["config"]["hidden_dim"] == 32


def test_eval_script_edges_and_iteration_sweep(zero_checkpoint, tmp_path):
    """``python eval.py`` itself: the Canny split (table tab:edge) with a sweep (tab:number)."""
    image = rectangle_image()
    band = border_band()
    gt = np.where(band, 3.0, 1.0).astype(np.float32)
    sceneflow_tree(tmp_path / "sf", [gt], left=image)
    output = tmp_path / "edges.json"
    completed = subprocess.run(
        [sys.executable, "eval.py", "--checkpoint", str(zero_checkpoint), "--dataset", "sceneflow", "--root",
         str(tmp_path / "sf"), "--regions", "edges", "--iters", "1", "2", "--output", str(output)],
        cwd=REPO, capture_output=True, text=True, timeout=300)
    assert completed.returncode == 0, completed.stderr
    edges = cv2.Canny(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), 100, 200) > 0
    n_edges, n_band, n = int(edges.sum()), int(band.sum()), H * W
    assert n_band == 29 * 34 - 21 * 26 and not (edges & ~band).any()
    expected = {
        "epe": (3 * n_band + (n - n_band)) / n, "bad1": 100 * n_band / n, "d1": 0.0,
        "edges/epe": 3.0, "edges/bad1": 100.0,
        "non_edges/epe": (3 * (n_band - n_edges) + (n - n_band)) / (n - n_edges),
        "non_edges/bad1": 100 * (n_band - n_edges) / (n - n_edges),
    }
    result = json.loads(output.read_text())
    assert result["results"]["1"] == pytest.approx(expected) and result["results"]["2"] == pytest.approx(expected)
    assert result["region_fractions"]["edges"] == pytest.approx(n_edges / n)
    assert "one 2-iteration forward returning every iteration's disparity" in result["timing"]["forward"]
    rows = table_rows(completed.stdout)
    assert rows[0] == ["selective_raft: iterations", "1", "2"]
    assert rows[1] == ["EPE (px)", "1.279", "1.279"]  # 4030 / 3150
    assert rows[2] == [">1px (%)", "13.97", "13.97"]  # 440 / 3150
    assert rows[4] == ["Edges EPE (px)", "3.000", "3.000"] and rows[5] == ["Edges >1px (%)", "100.00", "100.00"]
    assert [row[0] for row in rows[3:]] == [">3px (%)", "Edges EPE (px)", "Edges >1px (%)", "Non-Edges EPE (px)",
                                            "Non-Edges >1px (%)"]
    assert f"edges: {100 * n_edges / n:.2f}% of the counted pixels" in completed.stdout.splitlines()


# ------------------------------------------------------------------------ bad input


def test_bad_input_is_one_error_line_with_status_2(zero_checkpoint, tmp_path):
    completed = subprocess.run(
        [sys.executable, "eval.py", "--checkpoint", str(zero_checkpoint), "--dataset", "kitti2015",
         "--root", str(tmp_path / "nowhere")], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert completed.returncode == 2
    assert completed.stderr.startswith("error: kitti2015: root ") and completed.stderr.count("\n") == 1
    assert "Traceback" not in completed.stderr and completed.stdout == ""


@pytest.mark.parametrize("args, message", [
    (["--dataset", "sintel"], "argument --dataset: invalid choice: 'sintel'"),
    (["--model", "selective_igev"], "holds a selective_raft checkpoint, not selective_igev"),
    (["--regions", "edges", "--dataset", "eth3d"], "--regions edges is the paper's split of Scene Flow"),
    (["--iters", "0"], "--iters must be positive counts"),
])
def test_bad_arguments(zero_checkpoint, tmp_path, capsys, args, message):
    sceneflow_tree(tmp_path / "sf", [np.ones((H, W), np.float32)])
    flags = {"--checkpoint": str(zero_checkpoint), "--dataset": "sceneflow", "--root": str(tmp_path / "sf")}
    flags.update(zip(args[::2], args[1::2]))
    assert evaluation.main([item for flag in flags.items() for item in flag]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1


def test_workdir_needs_its_config_and_a_checkpoint(zero_checkpoint, tmp_path, capsys):
    sceneflow_tree(tmp_path / "sf", [np.ones((H, W), np.float32)])
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    common = ["--dataset", "sceneflow", "--root", str(tmp_path / "sf")]
    assert evaluation.main(["--checkpoint", str(tmp_path / "run"), *common]) == 2
    assert "is a training workdir: also give the --config" in capsys.readouterr().err
    assert evaluation.main(["--checkpoint", str(tmp_path / "run"), "--config",
                            str(REPO / "configs" / "smoke.py"), *common]) == 2
    assert "holds no checkpoint" in capsys.readouterr().err
    assert evaluation.main(["--checkpoint", str(tmp_path / "missing.msgpack"), *common]) == 2
    assert "does not exist" in capsys.readouterr().err
