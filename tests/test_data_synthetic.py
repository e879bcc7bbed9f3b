"""The procedural generator: exact disparity, occlusions, determinism."""

import cv2
import numpy as np
import pytest

from selective_jax.data import DatasetError
from selective_jax.data.synthetic import SyntheticStereo, make_pair


def _photometric_error(pair, offset=0.0):
    """Mean |left - right warped by (disp + offset)| over valid pixels, bilinear in x."""
    left = pair["left"].astype(np.float32)
    right = pair["right"].astype(np.float32)
    height, width = pair["disp"].shape
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    warped = cv2.remap(right, xx - pair["disp"] - offset, yy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return float(np.abs(warped - left).mean(axis=-1)[pair["valid"] > 0].mean())


def test_types_shapes_and_range():
    pair = make_pair(0, 60, 90, max_disp=20.0)
    assert pair["left"].shape == pair["right"].shape == (60, 90, 3)
    assert pair["left"].dtype == pair["right"].dtype == np.uint8
    assert pair["disp"].shape == pair["valid"].shape == (60, 90)
    assert pair["disp"].dtype == pair["valid"].dtype == np.float32
    assert set(np.unique(pair["valid"])) <= {0.0, 1.0}
    valid = pair["valid"] > 0
    assert 0.6 < valid.mean() < 1.0  # some occluded / out-of-view pixels, most matched
    assert pair["disp"][valid].min() > 0 and pair["disp"][valid].max() <= 20.0
    assert np.all(pair["disp"][~valid] == 0)


def test_deterministic_by_seed():
    a, b, c = make_pair(5, 40, 50), make_pair(5, 40, 50), make_pair(6, 40, 50)
    for key in ("left", "right", "disp", "valid"):
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["left"], c["left"])


@pytest.mark.parametrize("seed", range(4))
def test_disparity_explains_the_right_view(seed):
    # The right image warped by the ground truth reproduces the left one (up to interpolation
    # of the texture), while a disparity 1 px off does not.
    pair = make_pair(seed, 80, 120, max_disp=32.0)
    exact = _photometric_error(pair)
    assert exact < 2.5
    assert _photometric_error(pair, 1.0) > 2.5 * exact
    assert _photometric_error(pair, -1.0) > 2.5 * exact


@pytest.mark.parametrize("seed", range(3))
def test_valid_pixels_are_not_hidden_by_nearer_surfaces(seed):
    # Two neighbouring valid pixels of one surface (disparities within 0.5 px) cover, in the
    # right view, the interval between their projections x - d. A valid pixel of a farther
    # surface (disparity smaller by > 1 px) must not project into such an interval: it would
    # be hidden there.
    pair = make_pair(seed, 80, 120, max_disp=32.0)
    hidden_checked = 0
    for row in range(80):
        d, v = pair["disp"][row], pair["valid"][row] > 0
        x = np.arange(120)
        same = v[:-1] & v[1:] & (np.abs(d[:-1] - d[1:]) < 0.5)
        lo, hi = (x - d)[:-1][same], (x - d)[1:][same]
        near = np.minimum(d[:-1], d[1:])[same]
        projected, farther = (x - d)[v], d[v]
        inside = (projected[None, :] > lo[:, None]) & (projected[None, :] < hi[:, None])
        assert not np.any(inside & (farther[None, :] < near[:, None] - 1))
        hidden_checked += int((farther[None, :] < near[:, None] - 1).sum())
    assert hidden_checked > 0
    in_view_invalid = (pair["valid"][:, 40:] == 0).mean()
    assert in_view_invalid > 0.005  # there are occlusions to find


def test_out_of_view_pixels_invalid():
    pair = make_pair(3, 50, 80, max_disp=30.0)
    cols = np.arange(80)[None, :].repeat(50, 0)
    # A valid pixel's match x - d must lie inside the right image.
    assert np.all(cols[pair["valid"] > 0] - pair["disp"][pair["valid"] > 0] >= 0)
    # The leftmost column sees only surfaces with positive disparity: never matched.
    assert np.all(pair["valid"][:, 0] == 0)


def test_source_random_access():
    source = SyntheticStereo(5, 30, 40, seed=9)
    assert len(source) == 5
    first, again = source[2], SyntheticStereo(5, 30, 40, seed=9)[2]
    np.testing.assert_array_equal(first["disp"], again["disp"])
    assert first["name"] == "synthetic/9/2"
    assert not np.array_equal(source[1]["left"], source[2]["left"])
    assert not np.array_equal(SyntheticStereo(5, 30, 40, seed=10)[2]["left"], first["left"])
    with pytest.raises(IndexError):
        source[5]


def test_bad_arguments():
    with pytest.raises(DatasetError, match="synthetic pair size 4x100 too small"):
        make_pair(0, 4, 100)
    with pytest.raises(DatasetError, match="num_pairs >= 1"):
        SyntheticStereo(0, 10, 10)
