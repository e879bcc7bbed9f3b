"""Augmentation invariants: crop size, disparity scaled with the image, sparse scattering,
y-jitter bounds, the eraser, and PIL-equal photometric primitives."""

import cv2
import numpy as np
import pytest
from PIL import Image, ImageEnhance

from selective_jax.data import augment as A
from selective_jax.data.synthetic import make_pair

CROP = (48, 80)
CONFIG = A.AugmentConfig(crop_size=CROP)


def _sample(height, width, disp_value=10.0, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "left": rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
        "right": rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
        "disp": np.full((height, width), disp_value, np.float32),
        "valid": np.ones((height, width), np.float32),
        "sparse": False,
    }


@pytest.mark.parametrize("augment", [A.augment_dense, A.augment_sparse])
@pytest.mark.parametrize("shape", [(60, 100), (30, 50), (200, 90), (48, 80)])
def test_output_is_crop_sized_for_any_input(augment, shape):
    rng = np.random.default_rng(1)
    for _ in range(10):
        out = augment(_sample(*shape), rng, CONFIG)
        assert set(out) == {"left", "right", "disp", "valid"}
        assert out["left"].shape == out["right"].shape == CROP + (3,)
        assert out["disp"].shape == out["valid"].shape == CROP
        assert out["left"].dtype == np.uint8 and out["disp"].dtype == out["valid"].dtype == np.float32
        assert set(np.unique(out["valid"])) <= {0.0, 1.0}
        assert np.all(out["disp"][out["valid"] == 0] == 0)


def test_dense_disparity_scales_with_the_image_width():
    rng = np.random.default_rng(2)
    sample = _sample(60, 100, disp_value=10.0)
    for _ in range(20):
        params = A.draw_dense_spatial(rng, 60, 100, CONFIG)
        out = A.apply_spatial(sample["left"], sample["right"], sample["disp"], sample["valid"], params, CROP, sparse=False)
        np.testing.assert_allclose(out["disp"], 10.0 * params.scale_x, rtol=1e-5)
        assert np.all(out["valid"] == 1)
        # Floors: the rescaled image exceeds the crop by 8 px in both directions.
        assert 60 * params.scale_y >= CROP[0] + 8 - 1e-6 and 100 * params.scale_x >= CROP[1] + 8 - 1e-6


def test_dense_scale_and_stretch_ranges():
    rng = np.random.default_rng(3)
    big = A.AugmentConfig(crop_size=(8, 8))  # no floor in play
    draws = [A.draw_dense_spatial(rng, 400, 400, big) for _ in range(400)]
    sx = np.log2([p.scale_x for p in draws])
    sy = np.log2([p.scale_y for p in draws])
    assert sx.min() >= -0.2 - 0.2 - 1e-9 and sx.max() <= 0.4 + 0.2 + 1e-9
    stretched = np.abs(sx - sy) > 1e-12
    assert 0.7 < stretched.mean() < 0.9  # 80% stretch probability
    assert np.abs(sx - sy).max() <= 0.4 + 1e-9


def test_dense_augmentation_keeps_stereo_geometry():
    # Rescale + crop of an exact synthetic pair: the right view warped by the output disparity
    # still reproduces the left view; a wrongly scaled disparity does not.
    pair = make_pair(4, 96, 160, max_disp=24.0)
    config = A.AugmentConfig(crop_size=(64, 112), yjitter=False)
    rng = np.random.default_rng(5)

    def error(out, factor):
        yy, xx = np.mgrid[0:64, 0:112].astype(np.float32)
        warped = cv2.remap(out["right"].astype(np.float32), xx - out["disp"] * factor, yy, cv2.INTER_LINEAR)
        inside = (out["valid"] > 0) & (xx - out["disp"] * factor >= 0)
        return np.abs(warped - out["left"]).mean(-1)[inside].mean()

    for _ in range(5):
        params = A.draw_dense_spatial(rng, 96, 160, config)
        out = A.apply_spatial(pair["left"], pair["right"], pair["disp"], pair["valid"], params, config.crop_size, sparse=False)
        assert error(out, 1.0) < 4.0
        if abs(params.scale_x - 1) > 0.15:
            assert error(out, 1.0 / params.scale_x) > 1.5 * error(out, 1.0)


def test_dense_invalid_pixels_stay_invalid_after_resize():
    sample = _sample(60, 100)
    sample["valid"][20:30, 40:50] = 0
    sample["disp"][20:30, 40:50] = 0
    params = A.SpatialParams(1.7, 1.7, True, 0, 0, 0)
    out = A.apply_spatial(sample["left"], sample["right"], sample["disp"], sample["valid"], params, (102, 170), sparse=False)
    # Every output pixel whose bilinear support touches the hole is invalid; the rest hold 10 * 1.7.
    hole = cv2.resize(1 - sample["valid"], None, fx=1.7, fy=1.7, interpolation=cv2.INTER_LINEAR) > 0
    np.testing.assert_array_equal(out["valid"] == 0, hole)
    np.testing.assert_allclose(out["disp"][~hole], 17.0, rtol=1e-5)


def test_yjitter_moves_only_the_right_crop_by_at_most_2_rows():
    rng = np.random.default_rng(6)
    sample = _sample(60, 100)
    sample["right"] = sample["left"].copy()
    offsets = set()
    for _ in range(60):
        params = A.draw_dense_spatial(rng, 60, 100, CONFIG)
        out = A.apply_spatial(sample["left"], sample["right"], sample["disp"], sample["valid"], params, CROP, sparse=False)
        shift = params.right_y0 - params.y0
        offsets.add(shift)
        assert params.y0 >= 2 and params.x0 >= 2
        resized = cv2.resize(sample["left"], None, fx=params.scale_x, fy=params.scale_y, interpolation=cv2.INTER_LINEAR)
        np.testing.assert_array_equal(out["right"], resized[params.right_y0:params.right_y0 + CROP[0], params.x0:params.x0 + CROP[1]])
    assert offsets == {-2, -1, 0, 1, 2}
    no_jitter = A.AugmentConfig(crop_size=CROP, yjitter=False)
    assert all(p.right_y0 == p.y0 for p in (A.draw_dense_spatial(rng, 60, 100, no_jitter) for _ in range(30)))


def test_resized_shape_matches_opencv():
    rng = np.random.default_rng(7)
    image = np.zeros((37, 91, 3), np.uint8)
    for _ in range(50):
        sx, sy = rng.uniform(0.5, 2.5, 2)
        assert cv2.resize(image, None, fx=sx, fy=sy).shape[:2] == A.resized_shape(37, 91, sx, sy)


def test_sparse_scatter_moves_valid_points_only():
    rng = np.random.default_rng(8)
    disp = rng.uniform(1, 50, (30, 40)).astype(np.float32)
    valid = (rng.random((30, 40)) < 0.3).astype(np.float32)
    disp *= valid
    # Upscaling: every valid point lands on its own pixel, with disparity times the x scale.
    out_disp, out_valid = A.scatter_sparse_disparity(disp, valid, 2.0, 2.0, (60, 80))
    assert out_valid.sum() == valid.sum()
    ys, xs = np.nonzero(valid)
    np.testing.assert_array_equal(out_valid[2 * ys, 2 * xs], 1)
    np.testing.assert_allclose(out_disp[2 * ys, 2 * xs], 2.0 * disp[ys, xs])
    assert np.all(out_disp[out_valid == 0] == 0)
    # Downscaling: fewer points, each carrying a scaled original value, never a blend.
    out_disp, out_valid = A.scatter_sparse_disparity(disp, valid, 0.45, 0.45, (14, 18))
    assert 0 < out_valid.sum() <= valid.sum()
    originals = set(np.round(disp[valid > 0] * np.float32(0.45), 4))
    assert set(np.round(out_disp[out_valid > 0], 4)) <= originals


def test_sparse_spatial_keeps_images_and_ground_truth_aligned():
    rng = np.random.default_rng(9)
    sample = _sample(60, 100)
    # Encode each pixel's column in the disparity: after scattering, an output pixel's value
    # divided by the scale is the column it came from, which must match the image column.
    sample["disp"] = np.tile(np.arange(1, 101, dtype=np.float32), (60, 1))
    sample["valid"][::3] = 0
    sample["disp"][::3] = 0
    for _ in range(20):
        params = A.draw_sparse_spatial(rng, 60, 100, CONFIG)
        out = A.apply_spatial(sample["left"], sample["right"], sample["disp"], sample["valid"], params, CROP, sparse=True)
        cols = np.nonzero(out["valid"])[1]
        source_col = out["disp"][out["valid"] > 0] / params.scale_x - 1
        np.testing.assert_allclose(source_col * params.scale_x, cols + params.x0, atol=0.5 + 1e-4)
        assert params.scale_x == params.scale_y  # no stretch in the sparse augmentor


def test_sparse_rescale_probability_and_border_crop():
    rng = np.random.default_rng(10)
    draws = [A.draw_sparse_spatial(rng, 100, 200, CONFIG) for _ in range(500)]
    assert 0.74 < np.mean([p.resize for p in draws]) < 0.86
    unscaled = [p for p in draws if not p.resize]
    # Offsets overshoot the range and are clipped: the far border is hit often.
    assert np.mean([p.x0 == 200 - CROP[1] for p in unscaled]) > 0.15
    assert np.mean([p.y0 == 100 - CROP[0] for p in unscaled]) > 0.15
    assert all(p.scale_x == 1.0 for p in unscaled)


def test_eraser_changes_only_right_rectangles_to_its_mean_colour():
    rng = np.random.default_rng(11)
    right = np.random.default_rng(0).integers(0, 256, (200, 300, 3), dtype=np.uint8)
    mean = right.reshape(-1, 3).mean(0).astype(np.uint8)
    erased = 0
    for _ in range(40):
        out = A.erase(right, rng)
        changed = np.any(out != right, axis=-1)
        if changed.any():
            erased += 1
            np.testing.assert_array_equal(out[changed], np.broadcast_to(mean, (changed.sum(), 3)))
            rows, cols = np.nonzero(changed)
            assert rows.max() - rows.min() < 200 and cols.max() - cols.min() < 300
    assert 10 < erased < 30  # probability 0.5


def test_photometric_primitives_equal_pil():
    rgb = np.random.default_rng(12).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    pil = Image.fromarray(rgb)
    np.testing.assert_array_equal(A._luma(rgb), np.asarray(pil.convert("L"), np.float32))
    for factor in (0.3, 1.0, 1.37):
        np.testing.assert_array_equal(A._blend(0.0, rgb, factor), np.asarray(ImageEnhance.Brightness(pil).enhance(factor)))
        np.testing.assert_array_equal(A._blend(A._luma(rgb)[..., None], rgb, factor),
                                      np.asarray(ImageEnhance.Color(pil).enhance(factor)))
        mean = float(int(A._luma(rgb).mean() + 0.5))
        np.testing.assert_array_equal(A._blend(mean, rgb, factor), np.asarray(ImageEnhance.Contrast(pil).enhance(factor)))


def _pil_adjust_hue(rgb, factor):
    """torchvision's adjust_hue for PIL images: 8-bit HSV hue plus uint8(factor * 255), wrapping."""
    h, s, v = Image.fromarray(rgb).convert("HSV").split()
    hue = np.array(h, np.uint8)
    with np.errstate(over="ignore"):
        hue += np.array(factor * 255).astype(np.uint8)
    return np.asarray(Image.merge("HSV", (Image.fromarray(hue, "L"), s, v)).convert("RGB"))


def test_hue_shift_close_to_pil():
    # OpenCV's HSV round trip differs from PIL's 8-bit one by about a level on average.
    rgb = np.random.default_rng(14).integers(0, 256, (40, 50, 3), dtype=np.uint8)
    for factor in (0.0, 0.1, -0.15, 0.5):
        diff = np.abs(A._adjust_hue(rgb, factor).astype(int) - _pil_adjust_hue(rgb, factor).astype(int))
        assert diff.mean() < 1.5 and np.percentile(diff, 99) <= 8
    red = np.array([[[255, 0, 0]]], np.uint8)
    np.testing.assert_array_equal(A._adjust_hue(red, 0.0), red)
    np.testing.assert_allclose(A._adjust_hue(red, 0.5)[0, 0], [0, 255, 255], atol=4)  # half turn: cyan


def test_symmetric_photometric_treats_both_views_alike():
    rng = np.random.default_rng(13)
    image = np.random.default_rng(1).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    for _ in range(20):
        left, right = A.photometric(image, image, rng, A.SPARSE, CONFIG)  # sparse: never asymmetric
        np.testing.assert_array_equal(left, right)
    differ = sum(not np.array_equal(*A.photometric(image, image, rng, A.DENSE, CONFIG)) for _ in range(200))
    assert 20 < differ < 60  # dense: 20% asymmetric


def test_gamma_table():
    rgb = np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, -1)
    rng = np.random.default_rng(0)
    out = A.color_jitter(rgb, rng, brightness=0.0, contrast=0.0, saturation_range=(1.0, 1.0), hue=0.0,
                         gamma=(2.0, 2.0, 1.0, 1.0))
    expected = np.floor((256 - 1e-3) * (np.arange(256) / 255.0) ** 2).astype(np.uint8)
    np.testing.assert_array_equal(out[..., 0].reshape(-1), expected)
