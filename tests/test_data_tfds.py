"""TFDS: a prepared array_record dataset reads back equal to the folder reader (no TensorFlow)."""

import os

import cv2
import numpy as np
import pytest

from selective_jax.data import DatasetError, frame_io, tfds_builders
from selective_jax.data.pipeline import make_train_iterator
from selective_jax.data.readers import build_dataset

KEYS = ("left", "right", "disp", "valid")


def _kitti2015(root, rng):
    for split in ("training", "testing"):
        for i in range(3):
            for d in ("image_2", "image_3"):
                os.makedirs(f"{root}/{split}/{d}", exist_ok=True)
                cv2.imwrite(f"{root}/{split}/{d}/{i:06d}_10.png", rng.integers(0, 256, (30, 50, 3), dtype=np.uint8))
            if split == "training":
                os.makedirs(f"{root}/training/disp_occ_0", exist_ok=True)
                raw = rng.integers(0, 60000, (30, 50)).astype(np.uint16)
                raw[rng.random((30, 50)) < 0.5] = 0
                cv2.imwrite(f"{root}/training/disp_occ_0/{i:06d}_10.png", raw)


def _eth3d(root, rng):
    for scene in ("delivery_area_1l", "facade_1s"):
        os.makedirs(f"{root}/two_view_training/{scene}")
        os.makedirs(f"{root}/two_view_training_gt/{scene}")
        for view in ("im0", "im1"):
            cv2.imwrite(f"{root}/two_view_training/{scene}/{view}.png", rng.integers(0, 256, (20, 28), dtype=np.uint8))
        disp = rng.uniform(0, 40, (20, 28)).astype(np.float32)
        disp[rng.random((20, 28)) < 0.2] = np.inf
        frame_io.write_pfm(f"{root}/two_view_training_gt/{scene}/disp0GT.pfm", disp)
        cv2.imwrite(f"{root}/two_view_training_gt/{scene}/mask0nocc.png",
                    np.where(rng.random((20, 28)) < 0.8, 255, 0).astype(np.uint8))


def _by_name(source):
    return {source[i]["name"]: source[i] for i in range(len(source))}


def _assert_same(prepared, folder):
    assert len(prepared) == len(folder)
    expected = _by_name(folder)
    for name, sample in _by_name(prepared).items():
        reference = expected[name]
        assert set(sample) == set(reference)
        for key in KEYS + (("nocc",) if "nocc" in reference else ()):
            assert sample[key].dtype == reference[key].dtype
            np.testing.assert_array_equal(sample[key], reference[key])
        assert sample["sparse"] == reference["sparse"]


def test_kitti_train_and_test_read_back_equal(tmp_path):
    root, data_dir = tmp_path / "kitti15", str(tmp_path / "tfds")
    _kitti2015(root, np.random.default_rng(0))
    tfds_builders.prepare("kitti2015", str(root), data_dir, ("train", "test"))
    _assert_same(tfds_builders.data_source("kitti2015", "train", data_dir), build_dataset("kitti2015", str(root), "training"))
    _assert_same(tfds_builders.data_source("kitti2015", "test", data_dir), build_dataset("kitti2015", str(root), "testing"))


def test_eth3d_with_nocc_and_inf_reads_back_equal(tmp_path):
    root, data_dir = tmp_path / "eth3d", str(tmp_path / "tfds")
    _eth3d(root, np.random.default_rng(1))
    tfds_builders.main(["--dataset", "eth3d", "--root", str(root), "--data_dir", data_dir])
    prepared = tfds_builders.data_source("eth3d", "train", data_dir)
    folder = build_dataset("eth3d", str(root))
    _assert_same(prepared, folder)
    assert prepared[0]["left"].shape == (20, 28, 3)  # grey images come back as RGB

    # The same grain pipeline streams it: the batches hold the folder reader's samples.
    batches = list(make_train_iterator(prepared, batch_size=1, crop_size=None, augment=None, seed=0, num_epochs=1,
                                       shard_index=0, shard_count=1))
    expected = sorted(folder[i]["disp"].tobytes() for i in range(len(folder)))
    assert sorted(b["disp"][0].tobytes() for b in batches) == expected
    augmented = next(make_train_iterator(prepared, batch_size=2, crop_size=(16, 20), augment="sparse", seed=0,
                                         shard_index=0, shard_count=1))
    assert augmented["left"].shape == (2, 16, 20, 3) and np.isfinite(augmented["disp"]).all()


def test_errors(tmp_path):
    with pytest.raises(DatasetError, match=r"selective_stereo/kitti2012: no prepared split 'train' under .*"
                                           r"prepare it with: python -m selective_jax\.data\.tfds_builders"):
        tfds_builders.data_source("kitti2012", "train", str(tmp_path))
    with pytest.raises(DatasetError, match="carla: no split test; it has train"):
        tfds_builders.prepare("carla", str(tmp_path), str(tmp_path / "out"), ("train", "test"))
    with pytest.raises(DatasetError, match=f"carla: no pairs under {tmp_path} matching trainingF/\\*/im0.png"):
        tfds_builders.prepare("carla", str(tmp_path), str(tmp_path / "out"))
    with pytest.raises(SystemExit, match="error: carla: root .*nowhere is not a folder"):
        tfds_builders.main(["--dataset", "carla", "--root", str(tmp_path / "nowhere"), "--data_dir", str(tmp_path)])
