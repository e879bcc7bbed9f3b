"""File decoding: PFM, KITTI/Sintel/FallingThings/TartanAir/CREStereo/InStereo2K ground truth, images."""

import json
import os
import struct

import cv2
import numpy as np
import pytest

from selective_jax.data import DatasetError, frame_io


def _write_raw_pfm(path, magic, width, height, scale, values, endian):
    with open(path, "wb") as f:
        f.write(f"{magic}\n{width} {height}\n{scale}\n".encode())
        f.write(struct.pack(f"{endian}{len(values)}f", *values))


@pytest.mark.parametrize("scale, endian", [("-1.0", "<"), ("1.0", ">"), ("-0.5", "<")])
def test_read_pfm_decodes_endianness_and_bottom_up_rows(tmp_path, scale, endian):
    # File rows are bottom-up: the first stored row (7, 8, 9) is the image's last row.
    path = str(tmp_path / "a.pfm")
    _write_raw_pfm(path, "Pf", 3, 2, scale, [7, 8, 9, 1, 2, 3], endian)
    np.testing.assert_array_equal(frame_io.read_pfm(path), [[1, 2, 3], [7, 8, 9]])


def test_read_pfm_colour(tmp_path):
    path = str(tmp_path / "c.pfm")
    _write_raw_pfm(path, "PF", 1, 2, "-1", [10, 11, 12, 1, 2, 3], "<")
    out = frame_io.read_pfm(path)
    assert out.shape == (2, 1, 3) and out.dtype == np.float32
    np.testing.assert_array_equal(out[:, 0], [[1, 2, 3], [10, 11, 12]])


@pytest.mark.parametrize("little_endian", [True, False])
def test_write_pfm_layout_and_round_trip(tmp_path, little_endian):
    path = str(tmp_path / "w.pfm")
    array = np.array([[1.5, -2.0], [np.inf, 4.25], [5.0, 6.0]], np.float32)
    frame_io.write_pfm(path, array, little_endian=little_endian)
    raw = open(path, "rb").read()
    header = b"Pf\n2 3\n" + (b"-1.0\n" if little_endian else b"1.0\n")
    assert raw.startswith(header)
    stored = struct.unpack(("<" if little_endian else ">") + "6f", raw[len(header):])
    assert stored == (5.0, 6.0, np.inf, 4.25, 1.5, -2.0)
    np.testing.assert_array_equal(frame_io.read_pfm(path), array)


def test_pfm_errors_name_the_file(tmp_path):
    truncated = str(tmp_path / "truncated.pfm")
    _write_raw_pfm(truncated, "Pf", 4, 4, "-1", [0.0] * 10, "<")
    with pytest.raises(DatasetError, match=r"truncated\.pfm: truncated or malformed PFM: 40 data bytes, expected 64"):
        frame_io.read_pfm(truncated)
    bad_magic = tmp_path / "magic.pfm"
    bad_magic.write_bytes(b"P6\n2 2\n255\n")
    with pytest.raises(DatasetError, match=r"magic\.pfm: not a PFM file"):
        frame_io.read_pfm(str(bad_magic))
    bad_dims = tmp_path / "dims.pfm"
    bad_dims.write_bytes(b"Pf\n2 x\n-1\n" + b"\0" * 16)
    with pytest.raises(DatasetError, match=r"dims\.pfm: malformed PFM header"):
        frame_io.read_pfm(str(bad_dims))
    with pytest.raises(DatasetError, match=r"absent\.pfm: file not found"):
        frame_io.read_pfm(str(tmp_path / "absent.pfm"))


def test_dense_pfm_makes_inf_and_nan_invalid(tmp_path):
    path = str(tmp_path / "d.pfm")
    frame_io.write_pfm(path, np.array([[1.0, np.inf, np.nan, 2000.0, -np.inf, 0.5]], np.float32))
    disp, valid = frame_io.read_disp_pfm_dense(path)
    np.testing.assert_array_equal(valid, [[1, 0, 0, 0, 0, 1]])
    np.testing.assert_array_equal(disp, [[1.0, 0, 0, 0, 0, 0.5]])
    assert disp.dtype == valid.dtype == np.float32


def test_positive_pfm_middlebury(tmp_path):
    path = str(tmp_path / "disp0.pfm")
    frame_io.write_pfm(path, np.array([[0.0, np.inf, 3.5]], np.float32))
    disp, valid = frame_io.read_disp_pfm_positive(path)
    np.testing.assert_array_equal(valid, [[0, 0, 1]])
    np.testing.assert_array_equal(disp, [[0, 0, 3.5]])


def test_kitti_png(tmp_path):
    path = str(tmp_path / "000000_10.png")
    cv2.imwrite(path, np.array([[0, 256, 300, 65535]], np.uint16))
    disp, valid = frame_io.read_disp_kitti(path)
    np.testing.assert_array_equal(disp, [[0, 1.0, 1.171875, 255.99609375]])
    np.testing.assert_array_equal(valid, [[0, 1, 1, 1]])
    eight_bit = str(tmp_path / "8bit.png")
    cv2.imwrite(eight_bit, np.ones((2, 2), np.uint8))
    with pytest.raises(DatasetError, match=r"8bit\.png: KITTI disparity must be a 16-bit PNG"):
        frame_io.read_disp_kitti(eight_bit)


def test_sintel_rgb_disparity_and_occlusions(tmp_path):
    disp_dir, occ_dir = tmp_path / "disparities" / "alley_1", tmp_path / "occlusions" / "alley_1"
    os.makedirs(disp_dir)
    os.makedirs(occ_dir)
    rgb = np.array([[[1, 64, 0], [100, 0, 128], [2, 0, 0], [0, 0, 0]]], np.uint8)  # R, G, B
    cv2.imwrite(str(disp_dir / "frame_0001.png"), rgb[:, :, ::-1])
    cv2.imwrite(str(occ_dir / "frame_0001.png"), np.array([[0, 0, 255, 0]], np.uint8))
    disp, valid = frame_io.read_disp_sintel(str(disp_dir / "frame_0001.png"))
    # 4*1 + 64/64 = 5; 4*100 + 128/16384 (no uint8 wrap-around); occluded -> 0; zero -> invalid.
    np.testing.assert_allclose(disp, [[5.0, 400.0078125, 0.0, 0.0]], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(valid, [[1, 1, 0, 0]])


def test_fallingthings_depth_to_disparity(tmp_path):
    with open(tmp_path / "_camera_settings.json", "w") as f:
        json.dump({"camera_settings": [{"intrinsic_settings": {"fx": 768.1605}}, {"intrinsic_settings": {"fx": 1.0}}]}, f)
    path = str(tmp_path / "000000.left.depth.png")
    cv2.imwrite(path, np.array([[600, 0, 1200]], np.uint16))
    disp, valid = frame_io.read_disp_fallingthings(path)
    np.testing.assert_allclose(disp, [[768.1605, 0.0, 384.08025]], rtol=1e-6)
    np.testing.assert_array_equal(valid, [[1, 0, 1]])


def test_fallingthings_bad_settings_named(tmp_path):
    (tmp_path / "_camera_settings.json").write_text('{"camera_settings": []}')
    path = str(tmp_path / "x.left.depth.png")
    cv2.imwrite(path, np.ones((1, 1), np.uint16))
    with pytest.raises(DatasetError, match=r"_camera_settings\.json: expected camera_settings\[0\]"):
        frame_io.read_disp_fallingthings(path)


def test_tartanair_npy(tmp_path):
    path = str(tmp_path / "000000_left_depth.npy")
    np.save(path, np.array([[8.0, 0.0, np.nan, 0.04]], np.float32))
    disp, valid = frame_io.read_disp_tartanair(path)
    np.testing.assert_allclose(disp, [[10.0, 0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(valid, [[1, 0, 0, 0]])  # 80/0.04 = 2000 >= 1024 is invalid too
    truncated = tmp_path / "bad.npy"
    truncated.write_bytes(open(path, "rb").read()[:-5])
    with pytest.raises(DatasetError, match=r"bad\.npy: truncated or malformed \.npy"):
        frame_io.read_disp_tartanair(str(truncated))


def test_crestereo_and_instereo2k_scales(tmp_path):
    path = str(tmp_path / "d.png")
    cv2.imwrite(path, np.array([[0, 320, 250]], np.uint16))
    disp, valid = frame_io.read_disp_crestereo(path)
    np.testing.assert_allclose(disp, [[0.0, 10.0, 7.8125]])
    np.testing.assert_array_equal(valid, [[1, 1, 1]])  # dense: 0 is a valid disparity
    disp, valid = frame_io.read_disp_instereo2k(path)
    np.testing.assert_allclose(disp, [[0.0, 3.2, 2.5]], rtol=1e-6)
    np.testing.assert_array_equal(valid, [[0, 1, 1]])


def test_middeval3_valid_is_nocc_mask(tmp_path):
    frame_io.write_pfm(str(tmp_path / "disp0GT.pfm"), np.array([[1.0, 2.0, np.inf]], np.float32))
    cv2.imwrite(str(tmp_path / "mask0nocc.png"), np.array([[255, 128, 255]], np.uint8))
    disp, valid = frame_io.read_disp_middeval3(str(tmp_path / "disp0GT.pfm"))
    np.testing.assert_array_equal(valid, [[1, 0, 0]])
    np.testing.assert_array_equal(disp, [[1.0, 0, 0]])


def test_read_rgb_orders_channels_and_tiles_grey(tmp_path):
    cv2.imwrite(str(tmp_path / "c.png"), np.array([[[10, 20, 30]]], np.uint8))  # stored B, G, R
    np.testing.assert_array_equal(frame_io.read_rgb(str(tmp_path / "c.png")), [[[30, 20, 10]]])
    cv2.imwrite(str(tmp_path / "g.png"), np.array([[7, 9]], np.uint8))
    np.testing.assert_array_equal(frame_io.read_rgb(str(tmp_path / "g.png")), [[[7, 7, 7], [9, 9, 9]]])
    cv2.imwrite(str(tmp_path / "a.png"), np.array([[[1, 2, 3, 4]]], np.uint8))
    np.testing.assert_array_equal(frame_io.read_rgb(str(tmp_path / "a.png")), [[[3, 2, 1]]])


def test_truncated_png_is_named(tmp_path):
    good = str(tmp_path / "good.png")
    cv2.imwrite(good, np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8))
    (tmp_path / "cut.png").write_bytes(open(good, "rb").read()[:40])
    with pytest.raises(DatasetError, match=r"cut\.png: cannot decode image"):
        frame_io.read_rgb(str(tmp_path / "cut.png"))
    good_jpeg = str(tmp_path / "good.jpg")
    cv2.imwrite(good_jpeg, np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8))
    data = open(good_jpeg, "rb").read()
    assert frame_io.read_rgb(good_jpeg).shape == (64, 64, 3)
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match=r"cut\.jpg: truncated JPEG"):
        frame_io.read_rgb(str(tmp_path / "cut.jpg"))


def test_png_bytes_round_trip():
    rgb = np.random.default_rng(1).integers(0, 256, (5, 6, 3), dtype=np.uint8)
    np.testing.assert_array_equal(frame_io.decode_rgb_bytes(frame_io.encode_png(rgb), "r"), rgb)
    with pytest.raises(DatasetError, match=r"rec7: cannot decode image bytes"):
        frame_io.decode_rgb_bytes(b"not a png", "rec7")
