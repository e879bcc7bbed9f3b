"""Training mixtures: the official multipliers and the concatenation arithmetic."""

import os

import cv2
import numpy as np
import pytest

from selective_jax.data import DatasetError
from selective_jax.data.frame_io import write_pfm
from selective_jax.data.mixtures import ALIASES, RECIPES, MixtureSource, build_mixture, get_recipe


class Named:
    def __init__(self, tag, size):
        self.tag, self.size = tag, size

    def __len__(self):
        return self.size

    def __getitem__(self, i):
        if not 0 <= i < self.size:
            raise IndexError(i)
        return {"name": f"{self.tag}{i}"}


def test_concatenation_with_multipliers():
    mixture = MixtureSource([(Named("a", 2), 3), (Named("b", 3), 1), (Named("c", 1), 2)])
    assert len(mixture) == 2 * 3 + 3 + 2
    assert [mixture[i]["name"] for i in range(len(mixture))] == ["a0", "a1"] * 3 + ["b0", "b1", "b2"] + ["c0", "c0"]
    with pytest.raises(IndexError):
        mixture[11]
    with pytest.raises(DatasetError, match="is empty"):
        MixtureSource([(Named("e", 0), 1)])


def _multipliers(name):
    return [(c.dataset, c.multiplier) for c in get_recipe(name).components]


def test_official_multipliers():
    # fetch_dataloader in the official core/stereo_datasets.py.
    assert _multipliers("sceneflow") == [("sceneflow", 1)]
    assert _multipliers("kitti") == [("kitti2012", 1), ("kitti2015", 1)]
    assert _multipliers("eth3d_train") == [("tartanair", 1), ("sceneflow", 1), ("sintel", 50), ("eth3d", 1000),
                                           ("instereo2k", 100), ("crestereo", 2)]
    assert _multipliers("eth3d_finetune") == [("eth3d", 1000), ("instereo2k", 10), ("crestereo", 1)]
    assert _multipliers("middlebury_train") == [
        ("tartanair", 1), ("sceneflow", 1), ("fallingthings", 1), ("instereo2k", 50), ("carla", 50), ("crestereo", 1),
        ("middlebury_2005", 200), ("middlebury_2006", 200), ("middlebury_2014", 200), ("middlebury_2021", 200),
        ("middeval3_H", 200)]
    assert _multipliers("middlebury_finetune") == [
        ("crestereo", 1), ("instereo2k", 50), ("carla", 50), ("middlebury_2005", 200), ("middlebury_2006", 200),
        ("middlebury_2014", 200), ("middlebury_2021", 200), ("middeval3_H", 200), ("middeval3_F", 200),
        ("fallingthings", 5)]
    assert dict(get_recipe("sceneflow").components[0].options) == {"dstype": "frames_finalpass"}


def test_stage_settings_from_the_readme():
    assert [(RECIPES[n].num_steps, RECIPES[n].crop_size) for n in RECIPES] == [
        (200_000, None), (50_000, None), (300_000, (384, 512)), (90_000, None), (200_000, (384, 512)),
        (100_000, (384, 768))]
    assert RECIPES["middlebury_stage2"].max_disp == 768
    assert all(r.batch_size == 8 for r in RECIPES.values())
    assert set(ALIASES.values()) <= set(RECIPES)


def _write_kitti(root, count, left_dir, right_dir, disp_dir):
    for i in range(count):
        for d in (left_dir, right_dir):
            os.makedirs(f"{root}/training/{d}", exist_ok=True)
            cv2.imwrite(f"{root}/training/{d}/{i:06d}_10.png", np.full((4, 6, 3), i, np.uint8))
        os.makedirs(f"{root}/training/{disp_dir}", exist_ok=True)
        cv2.imwrite(f"{root}/training/{disp_dir}/{i:06d}_10.png", np.full((4, 6), 256, np.uint16))


def test_build_kitti_mixture(tmp_path):
    _write_kitti(tmp_path / "k12", 2, "colored_0", "colored_1", "disp_occ")
    _write_kitti(tmp_path / "k15", 3, "image_2", "image_3", "disp_occ_0")
    mixture = build_mixture("kitti", {"kitti2012": str(tmp_path / "k12"), "kitti2015": str(tmp_path / "k15")})
    assert len(mixture) == 5
    names = [mixture[i]["name"] for i in range(5)]
    assert names[:2] == ["kitti2012/training/colored_0/000000_10.png", "kitti2012/training/colored_0/000001_10.png"]
    assert names[4] == "kitti2015/training/image_2/000002_10.png"
    assert all(mixture[i]["sparse"] for i in range(5))


def test_build_eth3d_stage2_counts(tmp_path):
    eth, ins, cre = tmp_path / "eth3d", tmp_path / "instereo2k", tmp_path / "crestereo"
    for scene in ("s1", "s2"):
        os.makedirs(eth / "two_view_training" / scene)
        os.makedirs(eth / "two_view_training_gt" / scene)
        for view in ("im0", "im1"):
            cv2.imwrite(str(eth / "two_view_training" / scene / f"{view}.png"), np.zeros((4, 6, 3), np.uint8))
        cv2.imwrite(str(eth / "two_view_training_gt" / scene / "mask0nocc.png"), np.full((4, 6), 255, np.uint8))
        write_pfm(str(eth / "two_view_training_gt" / scene / "disp0GT.pfm"), np.ones((4, 6)))
    os.makedirs(ins / "test" / "000001")
    for name in ("left", "right"):
        cv2.imwrite(str(ins / "test" / "000001" / f"{name}.png"), np.zeros((4, 6, 3), np.uint8))
    cv2.imwrite(str(ins / "test" / "000001" / "left_disp.png"), np.ones((4, 6), np.uint16))
    os.makedirs(cre / "tree")
    for name in ("a_left.jpg", "a_right.jpg"):
        cv2.imwrite(str(cre / "tree" / name), np.zeros((4, 6, 3), np.uint8))
    cv2.imwrite(str(cre / "tree" / "a_left.disp.png"), np.ones((4, 6), np.uint16))
    mixture = build_mixture("eth3d_finetune", {"eth3d": str(eth), "instereo2k": str(ins), "crestereo": str(cre)})
    assert len(mixture) == 2 * 1000 + 1 * 10 + 1
    assert mixture[1999]["name"] == "eth3d/two_view_training/s2/im0.png"
    assert mixture[2000]["name"] == mixture[2009]["name"] == "instereo2k/test/000001/left.png"
    assert mixture[2010]["name"] == "crestereo/tree/a_left.jpg" and mixture[2010]["sparse"] is False


def test_missing_roots_and_unknown_recipe():
    with pytest.raises(DatasetError, match="mixture 'kitti' needs roots for: kitti2015"):
        build_mixture("kitti", {"kitti2012": "/x"})
    with pytest.raises(DatasetError, match="unknown mixture 'eth3d'"):
        get_recipe("eth3d")
