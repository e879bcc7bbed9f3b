"""Readers on tiny dataset trees written the way each dataset ships its files."""

import json
import os

import cv2
import numpy as np
import pytest

from selective_jax.data import DatasetError, frame_io
from selective_jax.data.readers import DATASET_NAMES, build_dataset

H, W = 4, 6
_rng = np.random.default_rng(1234)


def _rgb(path, ext_ok=(".png", ".jpg")):
    """Writes a random RGB image (lossless PNG; JPEG is decoded back to learn its pixels)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    rgb = _rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    cv2.imwrite(str(path), rgb[:, :, ::-1])
    assert os.path.splitext(path)[1] in ext_ok
    return rgb if str(path).endswith(".png") else cv2.imread(str(path))[:, :, ::-1]


def _png16(path, values):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    cv2.imwrite(str(path), np.asarray(values, np.uint16))


def _pfm(path, values):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    frame_io.write_pfm(str(path), np.asarray(values, np.float32))


def _disp_values(offset):
    return np.arange(H * W, dtype=np.float32).reshape(H, W) / 4 + offset


def _check(source, expected):
    """expected: list of (name, left, right, disp, valid[, nocc]) in reader order."""
    assert len(source) == len(expected)
    for i, (name, left, right, disp, valid, *nocc) in enumerate(expected):
        sample = source[i]
        assert sample["name"] == name
        np.testing.assert_array_equal(sample["left"], left)
        np.testing.assert_array_equal(sample["right"], right)
        np.testing.assert_array_equal(sample["disp"], disp)
        np.testing.assert_array_equal(sample["valid"], valid)
        assert sample["left"].dtype == np.uint8 and sample["disp"].dtype == np.float32
        assert sample["valid"].dtype == np.float32
        if nocc:
            np.testing.assert_array_equal(sample["nocc"], nocc[0])
        else:
            assert "nocc" not in sample


ONES = np.ones((H, W), np.float32)
ZEROS = np.zeros((H, W), np.float32)


def test_sceneflow_train_test_and_passes(tmp_path):
    root = tmp_path
    frames = {
        "TRAIN/A/0000/left/0006.png": 1, "TRAIN/A/0000/left/0007.png": 2,  # FlyingThings3D
        "TRAIN/a_rain_of_stones_x2/left/0000.png": 3,  # Monkaa
        "TRAIN/15mm_focallength/scene_forwards/fast/left/0001.png": 4,  # Driving
        "TEST/B/0150/left/0010.png": 5,
    }
    images = {}
    for rel, offset in frames.items():
        for dstype in ("frames_finalpass", "frames_cleanpass"):
            images[dstype, rel] = (_rgb(f"{root}/{dstype}/{rel}"), _rgb(f"{root}/{dstype}/{rel.replace('left', 'right')}"))
        disp = _disp_values(offset)
        disp[0, 0] = np.inf
        _pfm(f"{root}/disparity/{rel[:-4]}.pfm", disp)
    valid = ONES.copy()
    valid[0, 0] = 0

    def expected(dstype, rels):
        out = []
        for rel in rels:
            disp = _disp_values(frames[rel])
            disp[0, 0] = 0
            out.append((f"sceneflow/{dstype}/{rel}", *images[dstype, rel], disp, valid))
        return out

    train = list(frames)[:4]  # things, monkaa, driving: the official order
    _check(build_dataset("sceneflow", str(root), "training"), expected("frames_finalpass", train))
    _check(build_dataset("sceneflow", str(root), "train", dstype="frames_cleanpass"), expected("frames_cleanpass", train))
    _check(build_dataset("things_test", str(root)), expected("frames_finalpass", [list(frames)[4]]))
    assert build_dataset("sceneflow", str(root)).sparse is False


def test_sceneflow_missing_disparity_named(tmp_path):
    _rgb(f"{tmp_path}/frames_finalpass/TRAIN/A/0000/left/0006.png")
    _rgb(f"{tmp_path}/frames_finalpass/TRAIN/A/0000/right/0006.png")
    missing = os.path.join(tmp_path, "disparity/TRAIN/A/0000/left/0006.pfm")
    with pytest.raises(DatasetError, match=f"sceneflow: missing {missing}; expected layout: "):
        build_dataset("sceneflow", str(tmp_path))


@pytest.mark.parametrize("year, dirs", [(2012, ("colored_0", "colored_1", "disp_occ")),
                                        (2015, ("image_2", "image_3", "disp_occ_0"))])
def test_kitti(tmp_path, year, dirs):
    left_dir, right_dir, disp_dir = dirs
    train, test = [], []
    for i in range(2):
        name = f"{i:06d}_10.png"
        left, right = _rgb(f"{tmp_path}/training/{left_dir}/{name}"), _rgb(f"{tmp_path}/training/{right_dir}/{name}")
        _rgb(f"{tmp_path}/training/{left_dir}/{i:06d}_11.png")  # the other frame of the flow pair: not a stereo sample
        raw = np.full((H, W), 256 * (i + 1), np.uint16)
        raw[1, 2] = 0
        _png16(f"{tmp_path}/training/{disp_dir}/{name}", raw)
        valid = ONES.copy()
        valid[1, 2] = 0
        train.append((f"kitti{year}/training/{left_dir}/{name}", left, right, valid * (i + 1), valid))
        tl, tr = _rgb(f"{tmp_path}/testing/{left_dir}/{name}"), _rgb(f"{tmp_path}/testing/{right_dir}/{name}")
        test.append((f"kitti{year}/testing/{left_dir}/{name}", tl, tr, ZEROS, ZEROS))
    _check(build_dataset(f"kitti{year}", str(tmp_path), "training"), train)
    _check(build_dataset(f"kitti{year}", str(tmp_path), "testing"), test)
    assert build_dataset(f"kitti{year}", str(tmp_path)).sparse is True


def test_eth3d_with_nocc(tmp_path):
    expected = []
    for scene in ("delivery_area_1l", "playground_1l"):
        left = _rgb(f"{tmp_path}/two_view_training/{scene}/im0.png")
        right = _rgb(f"{tmp_path}/two_view_training/{scene}/im1.png")
        disp = _disp_values(2.0)
        disp[3, 5] = np.inf
        _pfm(f"{tmp_path}/two_view_training_gt/{scene}/disp0GT.pfm", disp)
        mask = np.full((H, W), 255, np.uint8)
        mask[0] = 0
        cv2.imwrite(f"{tmp_path}/two_view_training_gt/{scene}/mask0nocc.png", mask)
        valid = ONES.copy()
        valid[3, 5] = 0
        disp[3, 5] = 0
        nocc = ONES.copy()
        nocc[0] = 0
        expected.append((f"eth3d/two_view_training/{scene}/im0.png", left, right, disp, valid, nocc))
    _check(build_dataset("eth3d", str(tmp_path)), expected)
    tl, tr = _rgb(f"{tmp_path}/two_view_test/lakeside_1l/im0.png"), _rgb(f"{tmp_path}/two_view_test/lakeside_1l/im1.png")
    _check(build_dataset("eth3d", str(tmp_path), "test"), [("eth3d/two_view_test/lakeside_1l/im0.png", tl, tr, ZEROS, ZEROS, ZEROS)])


@pytest.mark.parametrize("year", ["2005", "2006"])
def test_middlebury_2005_2006_all_lightings(tmp_path, year):
    scene = f"{tmp_path}/{year}/Art"
    raw = np.full((H, W), 40, np.uint8)
    raw[2, 2] = 0
    os.makedirs(scene)
    cv2.imwrite(f"{scene}/disp1.png", raw)
    valid = ONES.copy()
    valid[2, 2] = 0
    expected = []
    for view in ("", "Illum1/Exp0/", "Illum3/Exp2/"):
        left, right = _rgb(f"{scene}/{view}view1.png"), _rgb(f"{scene}/{view}view5.png")
        expected.append((f"middlebury_{year}/{year}/Art/{view}view1.png", left, right, valid * 40, valid))
    _check(build_dataset(f"middlebury_{year}", str(tmp_path)), expected)


def test_middlebury_2014_and_2021(tmp_path):
    scene = f"{tmp_path}/2014/Adirondack-perfect"
    left = _rgb(f"{scene}/im0.png")
    rights = {s: _rgb(f"{scene}/im1{s}.png") for s in ("", "E", "L")}
    disp = _disp_values(1.0)
    disp[0, 1] = np.inf
    _pfm(f"{scene}/disp0.pfm", disp)
    valid = ONES.copy()
    valid[0, 1] = 0
    disp[0, 1] = 0
    _check(build_dataset("middlebury_2014", str(tmp_path)),
           [(f"middlebury_2014/2014/Adirondack-perfect/im1{s}.png", left, rights[s], disp, valid) for s in ("E", "L", "")])

    scene21 = f"{tmp_path}/2021/data/artroom1"
    l21, r21 = _rgb(f"{scene21}/im0.png"), _rgb(f"{scene21}/im1.png")
    amb = [(_rgb(f"{scene21}/ambient/L0/im0e{k}.png"), _rgb(f"{scene21}/ambient/L0/im1e{k}.png")) for k in range(2)]
    _pfm(f"{scene21}/disp0.pfm", _disp_values(3.0))
    _check(build_dataset("middlebury_2021", str(tmp_path)),
           [("middlebury_2021/2021/data/artroom1/im0.png", l21, r21, _disp_values(3.0), ONES)]
           + [(f"middlebury_2021/2021/data/artroom1/ambient/L0/im0e{k}.png", *amb[k], _disp_values(3.0), ONES)
              for k in range(2)])


@pytest.mark.parametrize("resolution", ["F", "H", "Q"])
def test_middeval3(tmp_path, resolution):
    scene = f"{tmp_path}/MiddEval3/training{resolution}/Motorcycle"
    left, right = _rgb(f"{scene}/im0.png"), _rgb(f"{scene}/im1.png")
    _pfm(f"{scene}/disp0GT.pfm", _disp_values(5.0))
    mask = np.full((H, W), 255, np.uint8)
    mask[:, 0] = 128  # occluded
    cv2.imwrite(f"{scene}/mask0nocc.png", mask)
    nocc = ONES.copy()
    nocc[:, 0] = 0
    # The official reader uses the non-occluded mask as the valid mask.
    _check(build_dataset(f"middeval3_{resolution}", str(tmp_path)),
           [(f"middeval3_{resolution}/MiddEval3/training{resolution}/Motorcycle/im0.png", left, right,
             _disp_values(5.0) * nocc, nocc, nocc)])
    test_scene = f"{tmp_path}/MiddEval3/test{resolution}/Plants"
    tl, tr = _rgb(f"{test_scene}/im0.png"), _rgb(f"{test_scene}/im1.png")
    _check(build_dataset(f"middeval3_{resolution}", str(tmp_path), "test"),
           [(f"middeval3_{resolution}/MiddEval3/test{resolution}/Plants/im0.png", tl, tr, ZEROS, ZEROS, ZEROS)])


def test_sintel_both_passes(tmp_path):
    expected = {"clean": [], "final": []}
    for frame in ("frame_0001.png", "frame_0002.png"):
        code = np.zeros((H, W, 3), np.uint8)
        code[..., 0] = 3  # R: 12 px
        code[..., 1] = 32  # G: 0.5 px
        os.makedirs(f"{tmp_path}/training/disparities/alley_1", exist_ok=True)
        cv2.imwrite(f"{tmp_path}/training/disparities/alley_1/{frame}", code[:, :, ::-1])
        occ = np.zeros((H, W), np.uint8)
        occ[0, :3] = 255
        os.makedirs(f"{tmp_path}/training/occlusions/alley_1", exist_ok=True)
        cv2.imwrite(f"{tmp_path}/training/occlusions/alley_1/{frame}", occ)
        valid = ONES.copy()
        valid[0, :3] = 0
        for render_pass in ("clean", "final"):
            left = _rgb(f"{tmp_path}/training/{render_pass}_left/alley_1/{frame}")
            right = _rgb(f"{tmp_path}/training/{render_pass}_right/alley_1/{frame}")
            expected[render_pass].append((f"sintel/training/{render_pass}_left/alley_1/{frame}", left, right, valid * 12.5, valid))
    _check(build_dataset("sintel", str(tmp_path)), expected["clean"] + expected["final"])
    _check(build_dataset("sintel", str(tmp_path), passes=("final",)), expected["final"])


def test_fallingthings_mixed_and_single(tmp_path):
    expected = []
    for folder, fx in (("mixed/kitchen_0", 500.0), ("single/002_master_chef_can_16k/kitchen_0", 600.0)):
        os.makedirs(f"{tmp_path}/{folder}")
        with open(f"{tmp_path}/{folder}/_camera_settings.json", "w") as f:
            json.dump({"camera_settings": [{"intrinsic_settings": {"fx": fx}}]}, f)
        left, right = _rgb(f"{tmp_path}/{folder}/000000.left.jpg"), _rgb(f"{tmp_path}/{folder}/000000.right.jpg")
        depth = np.full((H, W), 3000, np.uint16)
        depth[0, 0] = 0
        _png16(f"{tmp_path}/{folder}/000000.left.depth.png", depth)
        valid = ONES.copy()
        valid[0, 0] = 0
        expected.append((f"fallingthings/{folder}/000000.left.jpg", left, right, valid * np.float32(fx * 600 / 3000), valid))
    _check(build_dataset("fallingthings", str(tmp_path)), expected)


def test_tartanair(tmp_path):
    seq = f"{tmp_path}/abandonedfactory/abandonedfactory/Easy/P000"
    expected = []
    for n in ("000000", "000001"):
        left, right = _rgb(f"{seq}/image_left/{n}_left.png"), _rgb(f"{seq}/image_right/{n}_right.png")
        os.makedirs(f"{seq}/depth_left", exist_ok=True)
        np.save(f"{seq}/depth_left/{n}_left_depth.npy", np.full((H, W), 4.0, np.float32))
        expected.append((f"tartanair/abandonedfactory/abandonedfactory/Easy/P000/image_left/{n}_left.png", left, right, ONES * 20, ONES))
    _check(build_dataset("tartanair", str(tmp_path)), expected)


def test_crestereo(tmp_path):
    expected = []
    for subset in ("hole", "tree"):
        left, right = _rgb(f"{tmp_path}/{subset}/abc_left.jpg"), _rgb(f"{tmp_path}/{subset}/abc_right.jpg")
        _png16(f"{tmp_path}/{subset}/abc_left.disp.png", np.full((H, W), 64, np.uint16))
        expected.append((f"crestereo/{subset}/abc_left.jpg", left, right, ONES * 2, ONES))
    source = build_dataset("crestereo", str(tmp_path))
    _check(source, expected)
    assert source.sparse is False


def test_instereo2k_train_and_test_folders(tmp_path):
    expected = []
    for scene in ("test/000001", "train/part1/000005"):
        left, right = _rgb(f"{tmp_path}/{scene}/left.png"), _rgb(f"{tmp_path}/{scene}/right.png")
        raw = np.full((H, W), 1234, np.uint16)
        raw[3, 3] = 0
        _png16(f"{tmp_path}/{scene}/left_disp.png", raw)
        valid = ONES.copy()
        valid[3, 3] = 0
        expected.append((f"instereo2k/{scene}/left.png", left, right, valid * np.float32(12.34), valid))
    _check(build_dataset("instereo2k", str(tmp_path)), expected)


def test_carla(tmp_path):
    left, right = _rgb(f"{tmp_path}/trainingF/Town01_0/im0.png"), _rgb(f"{tmp_path}/trainingF/Town01_0/im1.png")
    _pfm(f"{tmp_path}/trainingF/Town01_0/disp0GT.pfm", _disp_values(7.0))
    _check(build_dataset("carla", str(tmp_path)), [("carla/trainingF/Town01_0/im0.png", left, right, _disp_values(7.0), ONES)])


def test_missing_root_names_path_and_layout(tmp_path):
    missing = str(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match=f"kitti2015: root {missing} is not a folder; expected layout: "
                                           r"<root>/training/\{image_2,image_3\}"):
        build_dataset("kitti2015", missing)


@pytest.mark.parametrize("name", DATASET_NAMES)
def test_misarranged_root_names_pattern_and_layout(tmp_path, name):
    # A KITTI 2015 tree where every reader but kitti2015 finds nothing.
    _rgb(f"{tmp_path}/training/image_2/000000_10.png")
    _rgb(f"{tmp_path}/training/image_3/000000_10.png")
    _png16(f"{tmp_path}/training/disp_occ_0/000000_10.png", np.ones((H, W)))
    if name == "kitti2015":
        assert len(build_dataset(name, str(tmp_path))) == 1
        return
    reported = "sceneflow" if name == "things_test" else name  # the Scene Flow reader's TEST split
    with pytest.raises(DatasetError, match=f"{reported}: no pairs under {tmp_path} matching .*; expected layout: <root>/"):
        build_dataset(name, str(tmp_path))


def test_missing_right_image_named(tmp_path):
    _rgb(f"{tmp_path}/trainingF/s/im0.png")
    _pfm(f"{tmp_path}/trainingF/s/disp0GT.pfm", ONES)
    with pytest.raises(DatasetError, match=f"carla: missing {tmp_path}/trainingF/s/im1.png"):
        build_dataset("carla", str(tmp_path))


def test_bad_files_named_at_read_time(tmp_path):
    _rgb(f"{tmp_path}/trainingF/s/im0.png")
    _rgb(f"{tmp_path}/trainingF/s/im1.png")
    _pfm(f"{tmp_path}/trainingF/s/disp0GT.pfm", np.ones((H + 1, W)))
    source = build_dataset("carla", str(tmp_path))
    with pytest.raises(DatasetError, match=r"disp0GT\.pfm: disparity shape \(5, 6\) differs from the image's \(4, 6\)"):
        source[0]
    with open(f"{tmp_path}/trainingF/s/disp0GT.pfm", "r+b") as f:
        f.truncate(30)
    with pytest.raises(DatasetError, match=r"disp0GT\.pfm: truncated or malformed PFM"):
        source[0]
    with pytest.raises(IndexError):
        source[1]


def test_unknown_name_and_split():
    with pytest.raises(DatasetError, match="unknown dataset 'kitti'; known: sceneflow, things_test, kitti2012"):
        build_dataset("kitti", "/tmp")
    with pytest.raises(DatasetError, match="carla: unknown split 'test'; use one of training, train"):
        build_dataset("carla", "/tmp", "test")
