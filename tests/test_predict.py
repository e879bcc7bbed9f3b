"""The prediction command: parity on the reference pairs, any image size, batching,
outputs, bad input, bfloat16, the shipped example, and the per-pair metrics."""

from __future__ import annotations

from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from skimage import data as skimage_data

from selective_jax import metrics, visualize
from selective_jax.data import frame_io
from selective_jax.inference import Padding, pad_to_multiple, padding_for, unpad
from selective_jax.parity import FORWARD_TOL, Fixture, fixture_state_dict
from selective_jax.predict import (
    StereoPair,
    load_predictor,
    main,
    make_demo_checkpoint,
    pairs_from_files,
    predict_pairs,
)

FIXTURES = Path(__file__).parent / "fixtures"

# bfloat16 is compared with the official float32 disparity, which the float32 port
# matches to 2e-3 px. bfloat16 keeps 8 significant bits (relative rounding 2**-9). The
# fixture's network is random-weighted: nothing trained smooths its updates, and 8
# recurrent iterations compound the rounding, so single pixels move by several px (we
# measure a mean error of 1.45% of max|disparity| and 0.5% of pixels off by more than
# 3 px). The bounds are about twice that; a broken bfloat16 path (zero, unpadded or
# mis-scaled output) is an order of magnitude further away: the reference's own mean
# |disparity| is 26% of its maximum.
BF16_MEAN_ERROR_OF_MAX = 0.03
BF16_OFF_BY_3PX_FRACTION = 0.02


@pytest.fixture(scope="module")
def raft_fixture() -> Fixture:
    return Fixture.load(FIXTURES / "selective_raft.json")


@pytest.fixture(scope="module")
def raft_reference(raft_fixture) -> np.ndarray:
    """The official final disparity, made positive."""
    return -raft_fixture.arrays["disp_up"][-1]


def tolerance(reference: np.ndarray) -> float:
    return FORWARD_TOL * max(1.0, float(np.max(np.abs(reference))))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return make_demo_checkpoint(tmp_path_factory.mktemp("checkpoint") / "raft_demo.msgpack")


def write_rgb(path: Path, rgb: np.ndarray) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return str(path)


@pytest.fixture(scope="module")
def predictor(checkpoint, raft_fixture):
    return load_predictor(checkpoint, iters=raft_fixture.meta["iters"])


@pytest.mark.parametrize("model, official_sign", [("selective_raft", -1.0), ("selective_igev", 1.0)])
def test_command_on_the_fixture_pair_gives_the_official_disparity(model, official_sign, checkpoint, tmp_path):
    fixture = Fixture.load(FIXTURES / f"{model}.json")
    reference = official_sign * fixture.arrays["disp_up"][-1]  # positive disparity
    if model != "selective_raft":
        checkpoint = make_demo_checkpoint(tmp_path / f"{model}.msgpack", model)
    left = write_rgb(tmp_path / "pair" / "left.png", fixture.arrays["image1"])
    right = write_rgb(tmp_path / "pair" / "right.png", fixture.arrays["image2"])
    out = tmp_path / "out"
    code = main([
        "--checkpoint", str(checkpoint), "--model", model, "--left", left, "--right", right,
        "--iters", str(fixture.meta["iters"]), "--output-dir", str(out),
        "--outputs", "npy", "pfm", "kitti", "color", "attention",
    ])
    assert code == 0
    disparity = np.load(out / "npy" / "left.npy")
    assert disparity.shape == reference.shape
    assert np.max(np.abs(disparity - reference)) <= tolerance(reference)

    np.testing.assert_array_equal(frame_io.read_pfm(str(out / "pfm" / "left.pfm")), disparity)
    kitti = cv2.imread(str(out / "kitti" / "left.png"), cv2.IMREAD_UNCHANGED)
    assert kitti.dtype == np.uint16
    # KITTI PNGs hold round(256 d), and cannot hold the negative disparities of random weights.
    np.testing.assert_array_equal(kitti, np.clip(np.round(disparity.astype(np.float64) * 256), 0, 65535))

    color = cv2.imread(str(out / "color" / "left.png"))
    assert color.shape[0] == 96 and color.shape[1] > 128  # the map and its legend
    for level in ("gru04", "gru08", "gru16"):
        assert cv2.imread(str(out / "attention" / f"left.{level}.png")).shape[0] == 96


def test_attention_maps_are_the_official_ones_finest_first(checkpoint, raft_fixture):
    predictor = load_predictor(checkpoint, iters=raft_fixture.meta["iters"], attention=True)
    arrays = raft_fixture.arrays
    _, maps = predictor.run_padded(arrays["image1"][None], arrays["image2"][None])
    assert len(maps) == 3
    for level, attention in enumerate(maps):
        ref = arrays[f"att{level}"][0, 0]
        assert attention[0].shape == ref.shape
        assert np.max(np.abs(attention[0] - ref)) <= FORWARD_TOL


def test_padding_follows_the_official_evaluation():
    assert padding_for(96, 128) == Padding(0, 0, 0, 0)
    assert padding_for(101, 203) == Padding(13, 14, 10, 11)  # the odd pixel goes bottom / right
    assert padding_for(375, 1242) == Padding(4, 5, 3, 3)  # KITTI 2015 -> 384x1248
    image = np.arange(5 * 7 * 3, dtype=np.uint8).reshape(5, 7, 3)
    padded, padding = pad_to_multiple(image, 4)
    assert padded.shape == (8, 8, 3)
    np.testing.assert_array_equal(padded[0], padded[padding.top])  # edge rows replicated
    np.testing.assert_array_equal(padded[:, -1], padded[:, -1 - padding.right])
    np.testing.assert_array_equal(unpad(np.moveaxis(padded, -1, 0), padding), np.moveaxis(image, -1, 0))


def test_odd_size_comes_back_at_its_size_and_equals_padding_by_hand(checkpoint, tmp_path):
    motorcycle_left, motorcycle_right, _ = skimage_data.stereo_motorcycle()
    left = cv2.resize(motorcycle_left, (203, 101), interpolation=cv2.INTER_AREA)
    right = cv2.resize(motorcycle_right, (203, 101), interpolation=cv2.INTER_AREA)
    out = tmp_path / "out"
    code = main([
        "--checkpoint", str(checkpoint), "--left", write_rgb(tmp_path / "l.png", left),
        "--right", write_rgb(tmp_path / "r.png", right), "--iters", "2",
        "--output-dir", str(out), "--outputs", "npy",
    ])
    assert code == 0
    disparity = np.load(out / "npy" / "l.npy")
    assert disparity.shape == (101, 203)

    predictor = load_predictor(checkpoint, iters=2)
    model = predictor.spec.build(predictor.config)
    widths = ((13, 14), (10, 11), (0, 0))  # 101x203 -> 128x224
    by_hand = jax.jit(lambda v, a, b: model.apply(v, a, b, iters=2, test_mode=True))(
        predictor._variables,
        jnp.asarray(np.pad(left, widths, mode="edge")[None], jnp.float32),
        jnp.asarray(np.pad(right, widths, mode="edge")[None], jnp.float32),
    )
    by_hand = np.asarray(by_hand)[0, 13:13 + 101, 10:10 + 203]
    assert np.max(np.abs(disparity - by_hand)) <= 1e-5 * max(1.0, float(np.max(np.abs(by_hand))))


def test_pairs_of_one_padded_shape_share_batches_and_one_compilation(predictor, raft_fixture, raft_reference):
    arrays = raft_fixture.arrays
    full = StereoPair("full", arrays["image1"], arrays["image2"])
    cropped = StereoPair("cropped", arrays["image1"][3:93, 4:124], arrays["image2"][3:93, 4:124])  # 90x120 -> 96x128
    results = list(predict_pairs(predictor, [full, cropped, full], batch_size=2, progress=False))
    assert predictor.compiled_shapes == ((2, 96, 128, 3),)  # the last, short batch is filled up
    assert [r.pair.name for r in results] == ["full", "cropped", "full"]
    assert results[1].prediction.disparity.shape == (90, 120)
    for result in (results[0], results[2]):
        assert np.max(np.abs(result.prediction.disparity - raft_reference)) <= tolerance(raft_reference)


def test_bfloat16_stays_within_its_bound_of_float32(checkpoint, raft_fixture, raft_reference):
    predictor = load_predictor(checkpoint, iters=raft_fixture.meta["iters"], precision="bfloat16")
    assert predictor.config.dtype == "bfloat16"
    disparity = predictor.predict(raft_fixture.arrays["image1"], raft_fixture.arrays["image2"]).disparity
    error = np.abs(disparity - raft_reference)
    assert np.all(np.isfinite(disparity))
    assert error.mean() <= BF16_MEAN_ERROR_OF_MAX * np.max(np.abs(raft_reference))
    assert np.mean(error > 3.0) <= BF16_OFF_BY_3PX_FRACTION
    assert error.mean() > tolerance(raft_reference)  # float32 is within this everywhere: bfloat16 ran


def test_example_motorcycle_predicts_and_scores_the_shipped_pair(checkpoint, tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["--checkpoint", str(checkpoint), "--example", "motorcycle", "--iters", "1",
                 "--output-dir", str(out), "--outputs", "npy", "color"])
    assert code == 0
    disparity = np.load(out / "npy" / "motorcycle.npy")
    assert disparity.shape == (500, 741)
    assert cv2.imread(str(out / "color" / "motorcycle.png")).shape[0] == 500
    _, _, gt = skimage_data.stereo_motorcycle()
    valid = np.isfinite(gt)
    expected = metrics.pair_metrics(disparity, np.where(valid, gt, 0), valid)
    printed = capsys.readouterr().out
    assert (
        f"motorcycle: EPE {expected['epe']:.3f} px, D1 (>3 px) {100 * expected['d1']:.2f}%, "
        f"bad-1 {100 * expected['bad1']:.2f}%, bad-2 {100 * expected['bad2']:.2f}%"
    ) in printed


def test_outputs_are_named_after_the_left_images_relative_path(tmp_path):
    files = {}
    for scene in ("Motorcycle", "Piano"):
        for view in ("im0", "im1"):
            files[scene, view] = write_rgb(tmp_path / scene / f"{view}.png", np.zeros((4, 4, 3), np.uint8))
    pairs = pairs_from_files([str(tmp_path / "*" / "im0.png")], [str(tmp_path / "*" / "im1.png")])
    assert [p.name for p in pairs] == ["Motorcycle/im0", "Piano/im0"]
    assert [p.right for p in pairs] == [files["Motorcycle", "im1"], files["Piano", "im1"]]


# ------------------------------------------------------------------------- bad input


def _bad_input_cases(tmp: Path, checkpoint: Path) -> dict[str, tuple[list[str], list[str]]]:
    """Case -> (arguments, text the one error line must hold: the file and what to do)."""
    rgb = np.full((32, 48, 3), 120, np.uint8)
    left = write_rgb(tmp / "left.png", rgb)
    right = write_rgb(tmp / "right.png", rgb)
    smaller = write_rgb(tmp / "small" / "right.png", rgb[:30])
    gray = str(tmp / "gray.png")
    cv2.imwrite(gray, rgb[..., 0])
    deep = str(tmp / "deep.png")
    cv2.imwrite(deep, rgb.astype(np.uint16) * 256)
    rgba = str(tmp / "rgba.png")
    cv2.imwrite(rgba, np.concatenate([rgb, rgb[..., :1]], axis=-1))
    broken = tmp / "broken.png"
    broken.write_bytes(b"\x89PNG\r\n\x1a\n" + b"not really a png" * 8)
    extra = write_rgb(tmp / "more" / "z_left.png", rgb)
    ckpt = ["--checkpoint", str(checkpoint)]
    return {
        "size mismatch": (ckpt + ["--left", left, "--right", smaller], [smaller, "30x48", left, "32x48", "one size"]),
        "grayscale": (ckpt + ["--left", gray, "--right", right], [gray, "grayscale", "convert"]),
        "16-bit": (ckpt + ["--left", deep, "--right", right], [deep, "uint16", "8 bits per channel"]),
        "rgba": (ckpt + ["--left", rgba, "--right", right], [rgba, "RGBA", "without alpha"]),
        "unreadable": (ckpt + ["--left", str(broken), "--right", right], [str(broken), "cannot be decoded"]),
        "empty glob": (ckpt + ["--left", str(tmp / "none" / "*.png"), "--right", right],
                       [str(tmp / "none" / "*.png"), "matches no files"]),
        "unequal numbers": (ckpt + ["--left", left, extra, "--right", right],
                            ["--left gives 2 files but --right gives 1", extra, "equally many"]),
        "other model": (ckpt + ["--model", "selective_igev", "--left", left, "--right", right],
                        [str(checkpoint), "holds a selective_raft checkpoint, not selective_igev", "--model selective_raft"]),
    }


BAD_INPUTS = ["size mismatch", "grayscale", "16-bit", "rgba", "unreadable", "empty glob", "unequal numbers", "other model"]


@pytest.mark.parametrize("case", BAD_INPUTS)
def test_bad_input_gives_one_line_that_names_the_file(case, checkpoint, tmp_path, capsys):
    argv, expected = _bad_input_cases(tmp_path, checkpoint)[case]
    code = main(argv + ["--output-dir", str(tmp_path / "out"), "--iters", "1"])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for text in expected:
        assert text in lines[0]


def test_an_official_checkpoint_of_the_other_model_is_named(tmp_path, capsys):
    import torch  # imported here: only this test needs the optional torch dependency

    igev = Fixture.load(FIXTURES / "selective_igev.json")
    state = fixture_state_dict(igev.manifest, igev.meta["seed"])
    pth = tmp_path / "igev_sceneflow.pth"
    torch.save({key: torch.from_numpy(np.asarray(value)) for key, value in state.items()}, pth)
    code = main(["--checkpoint", str(pth), "--model", "selective_raft", "--example", "motorcycle"])
    assert code == 2
    assert capsys.readouterr().err.strip() == (
        f"error: --checkpoint {pth} is a selective_igev checkpoint, not selective_raft: pass --model selective_igev"
    )


# --------------------------------------------------------------------------- metrics


def test_metrics_by_hand():
    gt = np.zeros((2, 3), np.float32)
    pred = np.array([[0.0, 1.5, 2.5], [3.0, 3.5, 100.0]], np.float32)
    valid = np.array([[1, 1, 1], [1, 1, 0]], np.float32)  # the 100 px error is not counted
    assert metrics.epe(pred, gt, valid) == pytest.approx((0 + 1.5 + 2.5 + 3 + 3.5) / 5)
    assert metrics.bad1(pred, gt, valid) == pytest.approx(4 / 5)
    assert metrics.bad2(pred, gt, valid) == pytest.approx(3 / 5)
    assert metrics.d1(pred, gt, valid) == pytest.approx(1 / 5)  # exactly 3 px is not "> 3 px"
    assert np.isnan(metrics.epe(pred, gt, np.zeros_like(valid)))


def test_a_fixed_colour_range_gives_one_colour_per_disparity():
    near = np.full((64, 64), 5.0)
    near[:, 32:] = 40.0
    far = np.full((64, 64), 5.0)
    far[:, 32:] = 10.0
    fixed = [visualize.disparity_picture(d, (0.0, 50.0), legend=False) for d in (near, far)]
    np.testing.assert_array_equal(fixed[0][0, 0], fixed[1][0, 0])  # 5 px alike in both maps
    assert not np.array_equal(fixed[0][0, -1], fixed[1][0, -1])  # 40 px and 10 px differ
    own = [visualize.disparity_picture(d, legend=False) for d in (near, far)]
    np.testing.assert_array_equal(own[0][0, -1], own[1][0, -1])  # each map's own maximum: alike
    with_legend = visualize.disparity_picture(near, (0.0, 50.0))
    assert with_legend.shape[0] == 64 and with_legend.shape[1] > 64
    np.testing.assert_array_equal(with_legend[:, :64], fixed[0])
