"""One reader per stereo dataset, on the folder layout the dataset ships in.

Each reader finds every pair under ``root`` the way the official Selective-Stereo
``core/stereo_datasets.py`` globs it, checks that each pair's right image and ground truth
exist, and returns a :class:`FolderSource`: a random-access source (``len``, ``[i]``) of
sample dicts that grain reads directly. Ground truth is decoded by ``frame_io``.
"""

from __future__ import annotations

import dataclasses
import functools
import glob
import os
from typing import Callable

import numpy as np

from selective_jax.data import frame_io
from selective_jax.errors import DatasetError

DisparityReader = Callable[[str], "tuple[np.ndarray, np.ndarray]"]

# Expected layouts, quoted in errors and in docs/datasets.md.
LAYOUTS = {
    "sceneflow": "<root>/{frames_finalpass,frames_cleanpass}/{TRAIN,TEST}/... with FlyingThings3D at "
    "TRAIN/{A,B,C}/<seq>/{left,right}/*.png, Monkaa at TRAIN/<scene>/{left,right}/*.png, Driving at "
    "TRAIN/<focal>/<direction>/<speed>/{left,right}/*.png, and the same tree under <root>/disparity/ with .pfm files",
    "kitti2012": "<root>/training/{colored_0,colored_1}/*_10.png, <root>/training/disp_occ/*_10.png, "
    "<root>/testing/{colored_0,colored_1}/*_10.png",
    "kitti2015": "<root>/training/{image_2,image_3}/*_10.png, <root>/training/disp_occ_0/*_10.png, "
    "<root>/testing/{image_2,image_3}/*_10.png",
    "eth3d": "<root>/two_view_training/<scene>/{im0,im1}.png, "
    "<root>/two_view_training_gt/<scene>/{disp0GT.pfm,mask0nocc.png}, <root>/two_view_test/<scene>/{im0,im1}.png",
    "middlebury_2005": "<root>/2005/<scene>/disp1.png with {view1,view5}.png and/or "
    "Illum{1,2,3}/Exp{0,1,2}/{view1,view5}.png",
    "middlebury_2006": "<root>/2006/<scene>/disp1.png with {view1,view5}.png and/or "
    "Illum{1,2,3}/Exp{0,1,2}/{view1,view5}.png",
    "middlebury_2014": "<root>/2014/<scene>/{im0.png,im1.png,disp0.pfm} and optionally im1E.png, im1L.png",
    "middlebury_2021": "<root>/2021/data/<scene>/{im0.png,im1.png,disp0.pfm} and optionally "
    "ambient/L0/{im0e<k>,im1e<k>}.png",
    "middeval3": "<root>/MiddEval3/training<F|H|Q>/<scene>/{im0.png,im1.png,disp0GT.pfm,mask0nocc.png}, "
    "<root>/MiddEval3/test<F|H|Q>/<scene>/{im0,im1}.png",
    "sintel": "<root>/training/{clean,final}_{left,right}/<scene>/frame_*.png, "
    "<root>/training/{disparities,occlusions}/<scene>/frame_*.png",
    "fallingthings": "<root>/<mixed|single>/<scene>/*.left.jpg or <root>/single/<object>/<scene>/*.left.jpg, "
    "each with *.right.jpg, *.left.depth.png and _camera_settings.json beside it",
    "tartanair": "<root>/<env>/<env>/<Easy|Hard>/<P###>/{image_left,image_right}/<n>_{left,right}.png and "
    "depth_left/<n>_left_depth.npy",
    "crestereo": "<root>/<subset>/<n>_left.jpg with <n>_right.jpg and <n>_left.disp.png",
    "instereo2k": "<root>/train/<part>/<scene>/{left,right,left_disp}.png and <root>/test/<scene>/{left,right,left_disp}.png",
    "carla": "<root>/trainingF/<scene>/{im0.png,im1.png,disp0GT.pfm}",
}

_TRAINING = ("training", "train")
_TEST = ("test", "testing")


@dataclasses.dataclass(frozen=True)
class PairRecord:
    """Where one stereo pair lives. ``disp`` is None for test splits, which ship no ground truth."""

    name: str
    left: str
    right: str
    disp: str | None
    nocc: str | None = None


class FolderSource:
    """Random-access source of samples decoded from files.

    ``source[i]`` is ``{name, left, right, disp, valid, sparse}`` plus ``nocc`` where
    ``with_nocc``; ``sparse`` says whether the official code trains on it with the sparse
    augmentor. Test splits give disp = valid = 0.
    """

    def __init__(self, dataset: str, records: list[PairRecord], read_disparity: DisparityReader,
                 *, sparse: bool, with_nocc: bool = False):
        self.dataset = dataset
        self.records = records
        self.read_disparity = read_disparity
        self.sparse = sparse
        self.with_nocc = with_nocc

    def __len__(self) -> int:
        return len(self.records)

    def __repr__(self) -> str:
        return f"FolderSource({self.dataset!r}, {len(self)} pairs, sparse={self.sparse})"

    def __getitem__(self, index: int) -> dict:
        index = int(index)
        if not 0 <= index < len(self.records):
            raise IndexError(f"{self.dataset}: index {index} out of range for {len(self.records)} pairs")
        record = self.records[index]
        left = frame_io.read_rgb(record.left)
        right = frame_io.read_rgb(record.right)
        if right.shape != left.shape:
            raise DatasetError(f"{record.right}: shape {right.shape} differs from the left image's {left.shape}")
        if record.disp is None:
            disp = np.zeros(left.shape[:2], np.float32)
            valid = np.zeros(left.shape[:2], np.float32)
        else:
            disp, valid = self.read_disparity(record.disp)
            if disp.shape != left.shape[:2]:
                raise DatasetError(f"{record.disp}: disparity shape {disp.shape} differs from the image's {left.shape[:2]}")
        sample = {"name": record.name, "left": left, "right": right, "disp": disp, "valid": valid,
                  "sparse": self.sparse}
        if self.with_nocc:
            if record.nocc is None:
                sample["nocc"] = np.zeros(left.shape[:2], np.float32)
            else:
                sample["nocc"] = frame_io.read_mask_255(record.nocc)
                if sample["nocc"].shape != left.shape[:2]:
                    raise DatasetError(f"{record.nocc}: mask shape {sample['nocc'].shape} differs from the image's")
        return sample


# ---------------------------------------------------------------------------- helpers


def _check_root(dataset: str, root: str, layout_key: str | None = None) -> str:
    if not os.path.isdir(root):
        raise DatasetError(f"{dataset}: root {root} is not a folder; expected layout: {LAYOUTS[layout_key or dataset]}")
    return os.path.abspath(root)


def _glob(root: str, pattern: str) -> list[str]:
    return sorted(glob.glob(os.path.join(glob.escape(root), pattern)))


def _no_pairs(dataset: str, root: str, patterns: str, layout_key: str | None = None) -> DatasetError:
    return DatasetError(
        f"{dataset}: no pairs under {root} matching {patterns}; expected layout: {LAYOUTS[layout_key or dataset]}"
    )


def _require(dataset: str, path: str, layout_key: str | None = None) -> str:
    if not os.path.isfile(path):
        raise DatasetError(f"{dataset}: missing {path}; expected layout: {LAYOUTS[layout_key or dataset]}")
    return path


def _replace_dir(path: str, old: str, new: str) -> str:
    """Replaces the last folder named ``old`` in ``path`` (never a substring of a file name)."""
    parts = path.split(os.sep)
    for i in range(len(parts) - 2, -1, -1):
        if parts[i] == old:
            parts[i] = new
            return os.sep.join(parts)
    raise DatasetError(f"{path}: expected a '{old}' folder in the path")


def _rel(root: str, path: str) -> str:
    return os.path.relpath(path, root).replace(os.sep, "/")


def _split(dataset: str, split: str | None, allowed: tuple[tuple[str, ...], ...]) -> str:
    """Returns the canonical split name (the first of its synonyms)."""
    if split is None:
        return allowed[0][0]
    for synonyms in allowed:
        if split in synonyms:
            return synonyms[0]
    names = ", ".join(s for synonyms in allowed for s in synonyms)
    raise DatasetError(f"{dataset}: unknown split {split!r}; use one of {names}")


# ---------------------------------------------------------------------------- readers


def scene_flow(root: str, split: str | None = None, *, dstype: str = "frames_finalpass") -> FolderSource:
    """Scene Flow: TRAIN = FlyingThings3D + Monkaa + Driving, TEST = FlyingThings3D TEST.

    Official ``SceneFlowDatasets``: left images globbed per subset, right images under
    ``right``, disparity under ``disparity`` with ``.pfm``; dense, valid where |d| < 1024.
    """
    dataset = "sceneflow"
    root = _check_root(dataset, root)
    split = _split(dataset, split, (_TRAINING, _TEST))
    if dstype not in ("frames_finalpass", "frames_cleanpass"):
        raise DatasetError(f"{dataset}: dstype must be frames_finalpass or frames_cleanpass, got {dstype!r}")
    if split == "training":
        # FlyingThings3D, Monkaa, Driving: told apart by their depth below TRAIN.
        patterns = [f"{dstype}/TRAIN/*/*/left/*.png", f"{dstype}/TRAIN/*/left/*.png", f"{dstype}/TRAIN/*/*/*/left/*.png"]
    else:
        patterns = [f"{dstype}/TEST/*/*/left/*.png"]
    records = []
    for pattern in patterns:
        for left in _glob(root, pattern):
            rel = os.path.relpath(left, os.path.join(root, dstype))
            right = _require(dataset, _replace_dir(left, "left", "right"))
            disp = _require(dataset, os.path.splitext(os.path.join(root, "disparity", rel))[0] + ".pfm")
            records.append(PairRecord(f"{dataset}/{_rel(root, left)}", left, right, disp))
    if not records:
        raise _no_pairs(dataset, root, " or ".join(patterns))
    return FolderSource(dataset, records, frame_io.read_disp_pfm_dense, sparse=False)


def kitti(root: str, split: str | None = None, *, year: int) -> FolderSource:
    """KITTI 2012 (``colored_0/1``, ``disp_occ``) or 2015 (``image_2/3``, ``disp_occ_0``), frames ``*_10``.

    Official ``KITTI``: sparse, 16-bit PNG / 256 with 0 invalid. ``root`` is the year's folder.
    """
    dataset = f"kitti{year}"
    if year not in (2012, 2015):
        raise DatasetError(f"kitti: year must be 2012 or 2015, got {year}")
    root = _check_root(dataset, root)
    split = _split(dataset, split, (_TRAINING, _TEST))
    left_dir, right_dir, disp_dir = ("colored_0", "colored_1", "disp_occ") if year == 2012 else ("image_2", "image_3", "disp_occ_0")
    pattern = f"{'training' if split == 'training' else 'testing'}/{left_dir}/*_10.png"
    records = []
    for left in _glob(root, pattern):
        right = _require(dataset, _replace_dir(left, left_dir, right_dir))
        disp = _require(dataset, _replace_dir(left, left_dir, disp_dir)) if split == "training" else None
        records.append(PairRecord(f"{dataset}/{_rel(root, left)}", left, right, disp))
    if not records:
        raise _no_pairs(dataset, root, pattern)
    return FolderSource(dataset, records, frame_io.read_disp_kitti, sparse=True)


def eth3d(root: str, split: str | None = None) -> FolderSource:
    """ETH3D two-view: ``im0``/``im1`` with ``disp0GT.pfm`` (inf = unknown) and ``mask0nocc.png``.

    Official ``ETH3D``: sparse augmentor, disparity read as dense PFM (valid where |d| < 1024).
    Samples carry ``nocc`` (mask0nocc == 255; 0 on the test split), which the official evaluation ANDs in.
    """
    dataset = "eth3d"
    root = _check_root(dataset, root)
    split = _split(dataset, split, (_TRAINING, _TEST))
    pattern = f"two_view_{split}/*/im0.png"
    records = []
    for left in _glob(root, pattern):
        scene = os.path.basename(os.path.dirname(left))
        right = _require(dataset, os.path.join(os.path.dirname(left), "im1.png"))
        disp = nocc = None
        if split == "training":
            gt_dir = os.path.join(root, "two_view_training_gt", scene)
            disp = _require(dataset, os.path.join(gt_dir, "disp0GT.pfm"))
            nocc = _require(dataset, os.path.join(gt_dir, "mask0nocc.png"))
        records.append(PairRecord(f"{dataset}/{_rel(root, left)}", left, right, disp, nocc))
    if not records:
        raise _no_pairs(dataset, root, pattern)
    return FolderSource(dataset, records, frame_io.read_disp_pfm_dense, sparse=True, with_nocc=True)


def middlebury(root: str, split: str | None = None, *, year: str) -> FolderSource:
    """Middlebury 2005/2006 (``disp1.png``, all illuminations/exposures), 2014 (``im1``/``im1E``/``im1L``),
    2021 (plus ``ambient/L0`` exposures), as the official ``Middlebury`` lists them; sparse, d > 0 valid.

    Lighting variants that are absent are skipped (the official code lists them unchecked).
    ``root`` is the Middlebury folder holding ``2005/``, ``2006/``, ``2014/``, ``2021/``.
    """
    dataset = f"middlebury_{year}"
    root = _check_root(dataset, root)
    _split(dataset, split, (_TRAINING,))
    records = []
    if year in ("2005", "2006"):
        pattern = f"{year}/*/disp1.png"
        for disp in _glob(root, pattern):
            scene = os.path.dirname(disp)
            views = [""] + [f"Illum{i}/Exp{e}/" for i in "123" for e in "012"]
            for view in views:
                left = os.path.join(scene, view, "view1.png")
                if os.path.isfile(left):
                    right = _require(dataset, os.path.join(scene, view, "view5.png"))
                    records.append(PairRecord(f"{dataset}/{_rel(root, left)}", left, right, disp))
        reader = frame_io.read_disp_middlebury_png
    elif year == "2014":
        pattern = "2014/*/im0.png"
        for left in _glob(root, pattern):
            scene = os.path.dirname(left)
            disp = _require(dataset, os.path.join(scene, "disp0.pfm"))
            _require(dataset, os.path.join(scene, "im1.png"))
            for suffix in ("E", "L", ""):
                right = os.path.join(scene, f"im1{suffix}.png")
                if os.path.isfile(right):
                    records.append(PairRecord(f"{dataset}/{_rel(root, right)}", left, right, disp))
        reader = frame_io.read_disp_pfm_positive
    elif year == "2021":
        pattern = "2021/data/*/im0.png"
        for left in _glob(root, pattern):
            scene = os.path.dirname(left)
            disp = _require(dataset, os.path.join(scene, "disp0.pfm"))
            right = _require(dataset, os.path.join(scene, "im1.png"))
            records.append(PairRecord(f"{dataset}/{_rel(root, left)}", left, right, disp))
            for exposure in "0123":
                ambient_left = os.path.join(scene, "ambient", "L0", f"im0e{exposure}.png")
                if os.path.isfile(ambient_left):
                    ambient_right = _require(dataset, os.path.join(scene, "ambient", "L0", f"im1e{exposure}.png"))
                    records.append(PairRecord(f"{dataset}/{_rel(root, ambient_left)}", ambient_left, ambient_right, disp))
        reader = frame_io.read_disp_pfm_positive
    else:
        raise DatasetError(f"middlebury: year must be 2005, 2006, 2014 or 2021, got {year!r}")
    if not records:
        raise _no_pairs(dataset, root, pattern)
    return FolderSource(dataset, records, reader, sparse=True)


def middeval3(root: str, split: str | None = None, *, resolution: str) -> FolderSource:
    """MiddEval3 at full (F), half (H) or quarter (Q) resolution.

    Official ``Middlebury(split='MiddEval3')``: sparse; ``disp0GT.pfm`` with ``mask0nocc.png == 255``
    as the valid mask (``readDispMiddlebury``); samples also carry it as ``nocc`` (0 on the test split).
    ``root`` is the Middlebury folder holding ``MiddEval3/``.
    """
    dataset = f"middeval3_{resolution}"
    if resolution not in ("F", "H", "Q"):
        raise DatasetError(f"middeval3: resolution must be F, H or Q, got {resolution!r}")
    root = _check_root(dataset, root, "middeval3")
    split = _split(dataset, split, (_TRAINING, _TEST))
    pattern = f"MiddEval3/{'training' if split == 'training' else 'test'}{resolution}/*/im0.png"
    records = []
    for left in _glob(root, pattern):
        scene = os.path.dirname(left)
        right = _require(dataset, os.path.join(scene, "im1.png"), "middeval3")
        disp = nocc = None
        if split == "training":
            disp = _require(dataset, os.path.join(scene, "disp0GT.pfm"), "middeval3")
            nocc = _require(dataset, os.path.join(scene, "mask0nocc.png"), "middeval3")
        records.append(PairRecord(f"{dataset}/{_rel(root, left)}", left, right, disp, nocc))
    if not records:
        raise _no_pairs(dataset, root, pattern, "middeval3")
    return FolderSource(dataset, records, frame_io.read_disp_middeval3, sparse=True, with_nocc=True)


def sintel(root: str, split: str | None = None, *, passes: tuple[str, ...] = ("clean", "final")) -> FolderSource:
    """Sintel stereo training set, both passes by default, as the official ``SintelStereo``; sparse,
    disparity RGB-encoded, valid where not occluded and d > 0."""
    dataset = "sintel"
    root = _check_root(dataset, root)
    _split(dataset, split, (_TRAINING,))
    records = []
    for render_pass in passes:
        if render_pass not in ("clean", "final"):
            raise DatasetError(f"{dataset}: passes are 'clean' and 'final', got {render_pass!r}")
        for left in _glob(root, f"training/{render_pass}_left/*/frame_*.png"):
            right = _require(dataset, _replace_dir(left, f"{render_pass}_left", f"{render_pass}_right"))
            disp = _require(dataset, _replace_dir(left, f"{render_pass}_left", "disparities"))
            _require(dataset, _replace_dir(left, f"{render_pass}_left", "occlusions"))
            records.append(PairRecord(f"{dataset}/{_rel(root, left)}", left, right, disp))
    if not records:
        raise _no_pairs(dataset, root, "training/{clean,final}_left/*/frame_*.png")
    return FolderSource(dataset, records, frame_io.read_disp_sintel, sparse=True)


def falling_things(root: str, split: str | None = None) -> FolderSource:
    """FallingThings (official ``FallingThings``): dense, disparity from depth and fx."""
    dataset = "fallingthings"
    root = _check_root(dataset, root)
    _split(dataset, split, (_TRAINING,))
    patterns = ["*/*/*left.jpg", "*/*/*/*left.jpg"]
    records = []
    for pattern in patterns:
        for left in _glob(root, pattern):
            stem = left[: -len("left.jpg")]
            right = _require(dataset, stem + "right.jpg")
            disp = _require(dataset, stem + "left.depth.png")
            _require(dataset, os.path.join(os.path.dirname(left), "_camera_settings.json"))
            records.append(PairRecord(f"{dataset}/{_rel(root, left)}", left, right, disp))
    if not records:
        raise _no_pairs(dataset, root, " or ".join(patterns))
    return FolderSource(dataset, records, frame_io.read_disp_fallingthings, sparse=False)


def tartanair(root: str, split: str | None = None) -> FolderSource:
    """TartanAir (official ``TartanAir``): dense, disparity = 80 / depth."""
    dataset = "tartanair"
    root = _check_root(dataset, root)
    _split(dataset, split, (_TRAINING,))
    pattern = "*/*/*/*/image_left/*_left.png"
    records = []
    for left in _glob(root, pattern):
        stem = os.path.basename(left)[: -len("_left.png")]
        sequence = os.path.dirname(os.path.dirname(left))
        right = _require(dataset, os.path.join(sequence, "image_right", f"{stem}_right.png"))
        disp = _require(dataset, os.path.join(sequence, "depth_left", f"{stem}_left_depth.npy"))
        records.append(PairRecord(f"{dataset}/{_rel(root, left)}", left, right, disp))
    if not records:
        raise _no_pairs(dataset, root, pattern)
    return FolderSource(dataset, records, frame_io.read_disp_tartanair, sparse=False)


def crestereo(root: str, split: str | None = None) -> FolderSource:
    """CREStereo synthetic set (official ``CREStereoDataset``): dense, 16-bit PNG / 32."""
    dataset = "crestereo"
    root = _check_root(dataset, root)
    _split(dataset, split, (_TRAINING,))
    pattern = "*/*_left.jpg"
    records = []
    for left in _glob(root, pattern):
        stem = left[: -len("_left.jpg")]
        right = _require(dataset, stem + "_right.jpg")
        disp = _require(dataset, stem + "_left.disp.png")
        records.append(PairRecord(f"{dataset}/{_rel(root, left)}", left, right, disp))
    if not records:
        raise _no_pairs(dataset, root, pattern)
    return FolderSource(dataset, records, frame_io.read_disp_crestereo, sparse=False)


def instereo2k(root: str, split: str | None = None) -> FolderSource:
    """InStereo2K, train and test folders together as the official ``InStereo2K``: sparse, PNG / 100."""
    dataset = "instereo2k"
    root = _check_root(dataset, root)
    _split(dataset, split, (_TRAINING,))
    patterns = ["train/*/*/left.png", "test/*/left.png"]
    records = []
    for left in sorted(_glob(root, patterns[0]) + _glob(root, patterns[1])):
        scene = os.path.dirname(left)
        right = _require(dataset, os.path.join(scene, "right.png"))
        disp = _require(dataset, os.path.join(scene, "left_disp.png"))
        records.append(PairRecord(f"{dataset}/{_rel(root, left)}", left, right, disp))
    if not records:
        raise _no_pairs(dataset, root, " or ".join(patterns))
    return FolderSource(dataset, records, frame_io.read_disp_instereo2k, sparse=True)


def carla(root: str, split: str | None = None) -> FolderSource:
    """CARLA HR-VS (official ``CARLA``): dense PFM disparity, valid where |d| < 1024."""
    dataset = "carla"
    root = _check_root(dataset, root)
    _split(dataset, split, (_TRAINING,))
    pattern = "trainingF/*/im0.png"
    records = []
    for left in _glob(root, pattern):
        scene = os.path.dirname(left)
        right = _require(dataset, os.path.join(scene, "im1.png"))
        disp = _require(dataset, os.path.join(scene, "disp0GT.pfm"))
        records.append(PairRecord(f"{dataset}/{_rel(root, left)}", left, right, disp))
    if not records:
        raise _no_pairs(dataset, root, pattern)
    return FolderSource(dataset, records, frame_io.read_disp_pfm_dense, sparse=False)


def _things_test(root: str, split: str | None = None, **kw) -> FolderSource:
    return scene_flow(root, "test" if split is None else split, **kw)


_BUILDERS: dict[str, Callable[..., FolderSource]] = {
    "sceneflow": scene_flow,
    "things_test": _things_test,
    "kitti2012": lambda root, split=None, **kw: kitti(root, split, year=2012, **kw),
    "kitti2015": lambda root, split=None, **kw: kitti(root, split, year=2015, **kw),
    "eth3d": eth3d,
    **{f"middlebury_{y}": functools.partial(middlebury, year=y) for y in ("2005", "2006", "2014", "2021")},
    **{f"middeval3_{r}": functools.partial(middeval3, resolution=r) for r in "FHQ"},
    "sintel": sintel,
    "fallingthings": falling_things,
    "tartanair": tartanair,
    "crestereo": crestereo,
    "instereo2k": instereo2k,
    "carla": carla,
}

DATASET_NAMES = tuple(_BUILDERS)


def build_dataset(name: str, root: str, split: str | None = None, **kw) -> FolderSource:
    """Builds the reader for dataset ``name`` (one of ``DATASET_NAMES``) over ``root``.

    ``split`` defaults to ``training`` (``test`` for ``things_test``); ``kw`` are the reader's
    options (``dstype`` for Scene Flow, ``passes`` for Sintel).
    """
    if name not in _BUILDERS:
        raise DatasetError(f"unknown dataset {name!r}; known: {', '.join(DATASET_NAMES)}")
    return _BUILDERS[name](root, split, **kw)
