"""Disparity from stereo image pairs: the prediction command and its library functions.

Command line (``selective-jax-predict`` is the same)::

    python -m selective_jax.predict --checkpoint sceneflow.msgpack \\
        --left 'scenes/*/im0.png' --right 'scenes/*/im1.png' --outputs color pfm

    python -m selective_jax.predict --checkpoint demo.msgpack --example motorcycle \\
        --outputs color attention

    python -m selective_jax.predict --backend onnxruntime --onnx selective_igev.onnx \\
        --left 'scenes/*/im0.png' --right 'scenes/*/im1.png' --outputs color pfm

``--backend onnxruntime`` runs a file of ``python -m selective_jax.export --format onnx``
(its model, iterations, batch and padded size fixed at export) through onnxruntime's CPU
provider instead of the JAX model, with the same inputs, padding, outputs and metrics.

Images of any size are padded to a multiple of 32 by edge replication, split evenly
between the two sides with the odd pixel at the bottom and right (the official
evaluation's ``InputPadder``, mode ``sintel``, ``divis_by=32``), predicted, and cropped
back, so every output has its input's size. The model is compiled once per padded
shape; consecutive pairs with one padded shape go through in batches.

Library use::

    predictor = load_predictor("sceneflow.msgpack", iters=32)
    prediction = predictor.predict(left_rgb, right_rgb)   # (H, W, 3) uint8 each
    prediction.disparity                                   # (H, W) float32, positive

Every output kind goes to its own folder under ``--output-dir``, named after the left
image (its path relative to the folder all left images share, without the suffix):
``color/NAME.png`` (colour map with a legend), ``npy/NAME.npy`` (float32),
``pfm/NAME.pfm`` (Middlebury / ETH3D submission format), ``kitti/NAME.png`` (16-bit,
disparity x 256: KITTI submission format) and ``attention/NAME.gru04.png`` etc. (the CSA
attention map of each GRU level, finest first; paper Figs. 6 and 7). Two left images that
would share a name (``a.png`` and ``a.jpg``) are refused, and so are outputs that exist
already, unless ``--overwrite``; every file is written atomically.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import glob
import math
import os
import sys
from pathlib import Path
from typing import Any, Iterator, Sequence

import cv2
import jax
import numpy as np
from tqdm import tqdm

from selective_jax import files, metrics, visualize
from selective_jax.convert import convert_state_dict, save_checkpoint
from selective_jax.data import frame_io
from selective_jax.errors import DatasetError, UserError
from selective_jax.inference import Forward, Padding, load_model, pad_to_multiple, prefer_memory_scheduler, unpad
from selective_jax.models.registry import MODELS, ModelSpec, get_model_spec

OUTPUT_KINDS = ("color", "npy", "pfm", "kitti", "attention")
EXAMPLES = ("motorcycle",)
KITTI_SCALE = 256.0
FIXTURES = Path(__file__).resolve().parent.parent / "tests" / "fixtures"


class PredictError(UserError):
    """Input the command cannot predict from; the message is one line naming the file
    (or flag) and what to do."""


# -------------------------------------------------------------------------- predictor


@dataclasses.dataclass(frozen=True)
class Prediction:
    """``disparity`` (..., H, W) float32, positive (left x minus right x); ``attention``:
    one (..., H, W) map in [0, 1] per GRU level, finest first, or None if not asked for."""

    disparity: np.ndarray
    attention: tuple[np.ndarray, ...] | None = None


class Predictor:
    """A model with its weights and a :class:`~selective_jax.inference.Forward`, compiled
    once per padded batch shape and reused.

    ``attention=True`` also returns the CSA attention maps (the model's
    ``intermediates/att``), upsampled bilinearly to the image size. ``max_disp``: the
    range asked for (``--max-disp``), refused for images narrower than it.
    """

    def __init__(self, spec: ModelSpec, config: Any, variables: Any, iters: int = 32, attention: bool = False,
                 max_disp: int | None = None):
        if iters < 1:
            raise PredictError(f"--iters must be at least 1, got {iters}")
        self.spec = spec
        self.config = config
        self.iters = iters
        self.attention = attention
        self.max_disp = max_disp
        self.forward = Forward(spec, config, iters, attention)
        self.multiple = self.forward.multiple
        self._variables = jax.device_put(variables)

    @property
    def compiled_shapes(self) -> tuple[tuple[int, ...], ...]:
        """The padded (batch, height, width, 3) shapes compiled so far."""
        return self.forward.compiled_shapes

    @property
    def attention_levels(self) -> int:
        return self.forward.attention_levels

    def is_compiled(self, shape: tuple[int, ...], dtype: np.dtype) -> bool:
        return self.forward.is_compiled(shape, dtype)

    def run_padded(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """Predict (B, H, W, 3) images whose size is already a multiple of ``self.multiple``.

        Returns the disparity (B, H, W) and the attention maps at their own resolution
        (B, H / 4, W / 4) etc. (empty without ``attention``).
        """
        width = left.shape[-2]
        if self.max_disp is not None and self.max_disp > width:
            # The cost volume, and its compilation time, grow with the range: a huge one
            # never finishes compiling or exhausts the memory.
            raise PredictError(
                f"--max-disp {self.max_disp} exceeds the width of the images ({width} px, padded): a disparity "
                f"cannot be larger than the image; give at most {width}"
            )
        try:
            result = self.forward(self._variables, left, right)
        except UserError as error:
            raise PredictError(str(error)) from None
        return result.disparity[0], result.attention

    def predict(self, left: np.ndarray, right: np.ndarray) -> Prediction:
        """Predict (H, W, 3) or (B, H, W, 3) RGB images in [0, 255] of any size."""
        single = left.ndim == 3
        left_batch, right_batch = (left[None], right[None]) if single else (left, right)
        if left_batch.shape != right_batch.shape:
            raise PredictError(f"left and right images differ in shape: {left.shape} vs {right.shape}")
        left_padded, padding = pad_to_multiple(left_batch, self.multiple)
        right_padded, _ = pad_to_multiple(right_batch, self.multiple)
        disparity, maps = self.run_padded(left_padded, right_padded)
        prediction = crop_prediction(disparity, maps, padding, self.attention)
        if single:
            attention = None if prediction.attention is None else tuple(a[0] for a in prediction.attention)
            return Prediction(prediction.disparity[0], attention)
        return prediction


def crop_prediction(
    disparity: np.ndarray, maps: Sequence[np.ndarray], padding: Padding, attention: bool
) -> Prediction:
    """Padded outputs (..., Hp, Wp) and attention maps at their own resolution -> the
    input's size: maps are resized bilinearly to (Hp, Wp), then all are cropped."""
    if not attention:
        return Prediction(unpad(disparity, padding))
    size = disparity.shape[-2:]
    upsampled = tuple(_resize_maps(level, size) for level in maps)
    return Prediction(unpad(disparity, padding), tuple(unpad(level, padding) for level in upsampled))


def _resize_maps(maps: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of (..., h, w) maps to (..., *size)."""
    flat = maps.reshape(-1, *maps.shape[-2:])
    resized = [cv2.resize(m, (size[1], size[0]), interpolation=cv2.INTER_LINEAR) for m in flat]
    return np.stack(resized).reshape(*maps.shape[:-2], *size)


def load_predictor(
    checkpoint: str | Path,
    model: str | None = None,
    iters: int = 32,
    precision: str = "float32",
    max_disp: int | None = None,
    attention: bool = False,
) -> Predictor:
    """A Predictor from a converted checkpoint or an official ``.pth`` (its model told from
    its keys unless ``model`` says it).

    ``precision`` sets the config's compute dtype (the weights stay float32);
    ``max_disp`` sets the config's ``max_disp`` where the model has one (the IGEV family),
    at most the images' width."""
    try:
        loaded = load_model(checkpoint, model)
        overrides: dict[str, Any] = {"dtype": precision}
        if max_disp is not None and hasattr(loaded.config, "max_disp"):
            overrides["max_disp"] = max_disp
        else:
            max_disp = None
        config = dataclasses.replace(loaded.config, **overrides)
        return Predictor(loaded.spec, config, loaded.variables, iters=iters, attention=attention, max_disp=max_disp)
    except PredictError:
        raise
    except UserError as error:
        message = str(error)
        # Most checkpoint messages start with the path already.
        raise PredictError(f"--checkpoint {message}" if message.startswith(str(checkpoint))
                           else f"--checkpoint {checkpoint}: {message}") from None


# ---------------------------------------------------------------------------- inputs


@contextlib.contextmanager
def _quiet_opencv():
    """OpenCV logs its own warnings for undecodable files; the error we raise says it once."""
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(level)


def read_image(path: str) -> np.ndarray:
    """An 8-bit RGB image as uint8 (H, W, 3); other kinds are refused with what to do."""
    if not os.path.isfile(path):
        raise PredictError(f"{path}: no such file; check the path")
    with _quiet_opencv():
        try:
            image = frame_io.decode_image(Path(path).read_bytes(), cv2.IMREAD_UNCHANGED, path)
        except DatasetError as error:
            raise PredictError(str(error)) from None
    if image is None:
        raise PredictError(f"{path}: cannot be decoded as an image (corrupt, truncated or not an image); give a PNG or JPEG")
    return check_rgb(image, path, bgr=True)


def check_rgb(image: np.ndarray, what: str, bgr: bool = False) -> np.ndarray:
    """Refuse anything but 8-bit 3-channel images; OpenCV's BGR order is turned to RGB."""
    if image.dtype != np.uint8:
        raise PredictError(
            f"{what}: {image.dtype} image; the networks take 8-bit RGB: convert it to 8 bits per channel"
        )
    channels = 1 if image.ndim == 2 else image.shape[-1]
    if image.ndim not in (2, 3) or channels not in (1, 3, 4):
        raise PredictError(f"{what}: an image of shape {image.shape} is not an RGB picture")
    if channels == 1:
        raise PredictError(
            f"{what}: grayscale image; the networks take RGB: convert both images to 3-channel RGB"
        )
    if channels == 4:
        raise PredictError(f"{what}: RGBA image (alpha channel); save it as RGB without alpha")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if bgr else image


def read_ground_truth(path: str) -> tuple[np.ndarray, np.ndarray]:
    """(disparity, valid) from a PFM (valid where finite and below 1024 px, the official
    rule for dense ground truth) or a KITTI 16-bit PNG (value / 256, 0 = invalid)."""
    suffix = Path(path).suffix.lower()
    try:
        if suffix == ".pfm":
            return frame_io.read_disp_pfm_dense(path)
        if suffix == ".png":
            return frame_io.read_disp_kitti(path)
    except DatasetError as error:
        raise PredictError(str(error)) from None
    raise PredictError(f"{path}: --gt takes PFM or KITTI 16-bit PNG disparity files")


def expand_paths(patterns: Sequence[str], flag: str) -> list[str]:
    """Files and globs (``**`` recurses) -> sorted file paths."""
    paths: set[str] = set()
    for pattern in patterns:
        if glob.has_magic(pattern):
            matches = [p for p in glob.glob(pattern, recursive=True) if os.path.isfile(p)]
            if not matches:
                raise PredictError(
                    f"{flag} {pattern!r} matches no files; check the pattern (and quote it for the shell)"
                )
            paths.update(matches)
        elif os.path.isdir(pattern):
            raise PredictError(f"{flag} {pattern} is a folder; give image files or a glob such as '{pattern}/*.png'")
        elif not os.path.isfile(pattern):
            raise PredictError(f"{flag} {pattern}: no such file; check the path")
        else:
            paths.add(pattern)
    return sorted(paths)


@dataclasses.dataclass(frozen=True)
class StereoPair:
    """One pair to predict: files (paths) or arrays, and optionally its ground truth.

    ``name`` is where its outputs go under each output folder (``a/b`` -> ``color/a/b.png``).
    """

    name: str
    left: str | np.ndarray
    right: str | np.ndarray
    gt: str | tuple[np.ndarray, np.ndarray] | None = None

    def _describe(self, side: str) -> str:
        image = getattr(self, side)
        return image if isinstance(image, str) else f"{self.name} ({side} image)"

    def load_images(self) -> tuple[np.ndarray, np.ndarray]:
        images = []
        for side in ("left", "right"):
            image = getattr(self, side)
            images.append(read_image(image) if isinstance(image, str) else check_rgb(image, self._describe(side)))
        left, right = images
        if left.shape != right.shape:
            raise PredictError(
                f"{self._describe('right')}: {right.shape[0]}x{right.shape[1]} but its left image "
                f"{self._describe('left')} is {left.shape[0]}x{left.shape[1]}; a rectified pair has one size: "
                "check that the files pair up (sorted order) or resize both alike"
            )
        return left, right

    def load_ground_truth(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray] | None:
        if self.gt is None:
            return None
        disparity, valid = read_ground_truth(self.gt) if isinstance(self.gt, str) else self.gt
        if disparity.shape != shape:
            where = self.gt if isinstance(self.gt, str) else f"{self.name} (ground truth)"
            raise PredictError(
                f"{where}: ground truth is {disparity.shape[0]}x{disparity.shape[1]} but "
                f"{self._describe('left')} is {shape[0]}x{shape[1]}; give the left image's ground truth"
            )
        return disparity, valid


def _output_names(paths: Sequence[str]) -> list[str]:
    """Paths relative to the folder they all share, without suffixes, as output names;
    two paths with one name (``a.png``, ``a.jpg``) are refused: one's outputs would
    replace the other's."""
    absolute = [os.path.abspath(p) for p in paths]
    common = os.path.commonpath([os.path.dirname(p) for p in absolute])
    names = [Path(os.path.relpath(p, common)).with_suffix("").as_posix() for p in absolute]
    first: dict[str, str] = {}
    for path, name in zip(paths, names):
        if name in first:
            raise PredictError(
                f"--left {first[name]} and {path} would both write outputs named {name!r}: rename one, "
                "or predict them in separate runs with separate --output-dir"
            )
        first[name] = path
    return names


def _unpaired(flag_a: str, a: list[str], flag_b: str, b: list[str]) -> PredictError:
    longer_flag, longer = (flag_a, a) if len(a) > len(b) else (flag_b, b)
    first_extra = longer[min(len(a), len(b))]
    return PredictError(
        f"{flag_a} gives {len(a)} files but {flag_b} gives {len(b)} (first without a partner: "
        f"{longer_flag} {first_extra}); files pair up in sorted order, so give equally many"
    )


def pairs_from_files(
    left: Sequence[str], right: Sequence[str], gt: Sequence[str] | None = None
) -> list[StereoPair]:
    """Pair left and right files (and ground truth) in sorted order."""
    lefts, rights = expand_paths(left, "--left"), expand_paths(right, "--right")
    if len(lefts) != len(rights):
        raise _unpaired("--left", lefts, "--right", rights)
    gts: list[str | None] = [None] * len(lefts)
    if gt:
        gts = expand_paths(gt, "--gt")
        if len(gts) != len(lefts):
            raise _unpaired("--left", lefts, "--gt", gts)
    return [StereoPair(*paths) for paths in zip(_output_names(lefts), lefts, rights, gts)]


def example_pairs(name: str) -> list[StereoPair]:
    """A pair that ships with a library: ``motorcycle`` is the Middlebury 2014 Motorcycle
    pair (500x741) and its ground truth from scikit-image."""
    if name != "motorcycle":
        raise PredictError(f"--example {name}: unknown; choose one of {', '.join(EXAMPLES)}")
    try:
        from skimage import data
    except ImportError:
        raise PredictError("--example motorcycle reads the pair from scikit-image: pip install scikit-image") from None
    left, right, disparity = data.stereo_motorcycle()
    valid = np.isfinite(disparity) & (disparity > 0)
    gt = (np.where(valid, disparity, 0).astype(np.float32), valid.astype(np.float32))
    return [StereoPair("motorcycle", left, right, gt)]


# --------------------------------------------------------------------------- running


@dataclasses.dataclass(frozen=True)
class PairResult:
    pair: StereoPair
    prediction: Prediction  # (H, W) maps
    ground_truth: tuple[np.ndarray, np.ndarray] | None


@dataclasses.dataclass(frozen=True)
class _PaddedPair:
    pair: StereoPair
    left: np.ndarray
    right: np.ndarray
    padding: Padding
    ground_truth: tuple[np.ndarray, np.ndarray] | None


def predict_pairs(
    predictor: Predictor, pairs: Sequence[StereoPair], batch_size: int = 1, progress: bool = True
) -> Iterator[PairResult]:
    """Predict pairs in order, batching consecutive pairs of one padded shape.

    Every batch has ``min(batch_size, len(pairs))`` samples, a short one being filled up
    with copies of its last pair, so each padded image size is compiled once.
    """
    if batch_size < 1:
        raise PredictError(f"--batch-size must be at least 1, got {batch_size}")
    batch_len = min(batch_size, len(pairs))
    bar = tqdm(total=len(pairs), unit="pair", disable=None if progress else True, file=sys.stderr)
    pending: list[_PaddedPair] = []

    def flush() -> Iterator[PairResult]:
        fill = [pending[-1]] * (batch_len - len(pending))
        left_batch = np.stack([p.left for p in pending + fill])
        right_batch = np.stack([p.right for p in pending + fill])
        if not predictor.is_compiled(left_batch.shape, left_batch.dtype):
            bar.set_postfix_str(f"compiling for {'x'.join(map(str, left_batch.shape[:3]))}")
        disparity, maps = predictor.run_padded(left_batch, right_batch)
        bar.set_postfix_str("")
        for index, padded in enumerate(pending):
            prediction = crop_prediction(
                disparity[index], tuple(m[index] for m in maps), padded.padding, predictor.attention
            )
            yield PairResult(padded.pair, prediction, padded.ground_truth)
            bar.update(1)
        pending.clear()

    try:
        for pair in pairs:
            left, right = pair.load_images()
            ground_truth = pair.load_ground_truth(left.shape[:2])
            left_padded, padding = pad_to_multiple(left, predictor.multiple)
            right_padded, _ = pad_to_multiple(right, predictor.multiple)
            if pending and pending[0].left.shape != left_padded.shape:
                yield from flush()
            pending.append(_PaddedPair(pair, left_padded, right_padded, padding, ground_truth))
            if len(pending) == batch_len:
                yield from flush()
        if pending:
            yield from flush()
    finally:
        bar.close()


def write_kitti_png(path: str | Path, disparity: np.ndarray) -> None:
    """KITTI submission format: uint16 PNG of round(disparity x 256), clipped to [0, 65535]."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    scaled = np.clip(np.round(np.asarray(disparity, np.float64) * KITTI_SCALE), 0, np.iinfo(np.uint16).max)
    ok, encoded = cv2.imencode(".png", scaled.astype(np.uint16))
    if not ok:
        raise PredictError(f"{path}: could not encode the PNG")
    files.write_bytes(path, encoded.tobytes())


def level_names(predictor: Predictor) -> list[str]:
    """``gru04``, ``gru08``, ``gru16``: the official names of the GRU levels, by their
    downsampling factor."""
    finest = 2 ** predictor.config.n_downsample
    return [f"gru{finest * 2**level:02d}" for level in range(predictor.attention_levels)]


def output_paths(name: str, output_dir: str | Path, kinds: Sequence[str], levels: Sequence[str] = ()) -> dict[str, list[Path]]:
    """Where each kind of output of the pair ``name`` goes (attention: a file per level)."""
    suffixes = {"color": [".png"], "npy": [".npy"], "pfm": [".pfm"], "kitti": [".png"],
                "attention": [f".{level}.png" for level in levels]}
    return {kind: [Path(output_dir) / kind / f"{name}{suffix}" for suffix in suffixes[kind]] for kind in kinds}


def write_outputs(
    result: PairResult,
    output_dir: str | Path,
    kinds: Sequence[str],
    color_range: tuple[float, float] | None = None,
    legend: bool = True,
    levels: Sequence[str] = (),
) -> list[Path]:
    """Write the pair's chosen outputs (each atomically); returns their paths."""
    name = result.pair.name
    disparity = result.prediction.disparity
    paths = output_paths(name, output_dir, kinds, levels)
    written: list[Path] = []

    def target(kind: str, index: int = 0) -> Path:
        path = paths[kind][index]
        written.append(path)  # first: a failing mkdir is reported with its path
        path.parent.mkdir(parents=True, exist_ok=True)
        return path

    try:
        if "color" in kinds:
            visualize.write_png(target("color"), visualize.disparity_picture(disparity, color_range, legend))
        if "npy" in kinds:
            files.write_npy(target("npy"), disparity.astype(np.float32))
        if "pfm" in kinds:
            frame_io.write_pfm(str(target("pfm")), disparity)
        if "kitti" in kinds:
            write_kitti_png(target("kitti"), disparity)
        if "attention" in kinds:
            for index, attention in enumerate(result.prediction.attention[: len(levels)]):
                visualize.write_png(target("attention", index), visualize.attention_picture(attention, legend))
    except ValueError as error:  # a picture too small for its legend
        raise PredictError(f"{name}: {error}; pass --no-legend") from None
    except OSError as error:
        raise PredictError(f"{files.write_problem(written[-1], error)} (--output-dir)") from None
    return written


def existing_outputs(pairs: Sequence[StereoPair], output_dir: str | Path, kinds: Sequence[str],
                     levels: Sequence[str]) -> list[Path]:
    """The outputs of ``pairs`` that exist already (checked before predicting)."""
    return [path for pair in pairs for paths in output_paths(pair.name, output_dir, kinds, levels).values()
            for path in paths if path.exists()]


def format_metrics(name: str, values: dict[str, float], non_finite: int = 0) -> str:
    """One pair's metrics (or their mean); ``non_finite``: its valid pixels predicted NaN
    or inf, which every metric counts as errors of inf px."""
    line = (
        f"{name}: EPE {values['epe']:.3f} px, D1 (>3 px) {100 * values['d1']:.2f}%, "
        f"bad-1 {100 * values['bad1']:.2f}%, bad-2 {100 * values['bad2']:.2f}%"
    )
    return line + (f"; {non_finite} valid pixels predicted NaN or inf, each counted as an error" if non_finite else "")


def make_demo_checkpoint(path: str | Path, model: str = "selective_raft") -> Path:
    """Write a RANDOM-weighted checkpoint, not a trained model: the reference fixture's
    seeded parameters, loaded through the converter as an official checkpoint would be,
    or, for a model without a fixture (the ablations), its seeded initialisation."""
    spec = get_model_spec(model)
    fixture_path = FIXTURES / f"{model}.json"
    if fixture_path.exists():
        from selective_jax.parity import Fixture, fixture_state_dict

        fixture = Fixture.load(fixture_path)
        config = spec.config_from_official(fixture.meta["arch"])
        try:
            state_dict = fixture_state_dict(fixture.manifest, fixture.meta["seed"], fixture.meta.get("param_gain"))
            variables = convert_state_dict(state_dict, spec, config)
        except UserError as error:
            raise PredictError(f"{fixture_path}: {error}") from None
    else:
        config = spec.config()
        variables = spec.init(config)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(path, spec, config, variables)
    return Path(path)


# ------------------------------------------------------------------------ command line


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m selective_jax.predict",
        description="Predict disparity maps from rectified stereo pairs with any registered model "
                    "(python -m selective_jax.models lists them).",
    )
    inputs = parser.add_argument_group("input")
    inputs.add_argument("--left", nargs="+", metavar="FILE_OR_GLOB", help="left images (files or quoted globs)")
    inputs.add_argument("--right", nargs="+", metavar="FILE_OR_GLOB", help="right images, paired with --left in sorted order")
    inputs.add_argument("--gt", nargs="+", metavar="FILE_OR_GLOB",
                        help="ground-truth disparity per pair (PFM or KITTI 16-bit PNG): prints EPE, D1 (>3 px), bad-1, bad-2")
    inputs.add_argument("--example", choices=EXAMPLES,
                        help="predict a pair that ships with scikit-image (Middlebury 2014 Motorcycle, 500x741, with ground truth)")
    model = parser.add_argument_group("model")
    model.add_argument("--checkpoint", metavar="PATH",
                       help="a converted checkpoint (.msgpack, from python -m selective_jax.convert) or an official .pth (needs torch)")
    model.add_argument("--model", choices=sorted(MODELS),
                       help="the registered model; read from a converted checkpoint, told from an official .pth's keys")
    model.add_argument("--iters", type=int, help="refinement iterations (default 32, the official evaluation's; "
                       "an ONNX file's are fixed at export)")
    model.add_argument("--max-disp", type=int, metavar="PX",
                       help="the IGEV family: range of its geometry encoding volume (config max_disp; default the checkpoint's, 192). "
                            "The RAFT family has no such limit and ignores it for prediction. For both, the default colour range "
                            "becomes [0, PX]")
    model.add_argument("--precision", choices=("float32", "bfloat16"), default="float32",
                       help="compute dtype (weights stay float32; coordinates and correlation run in float32)")
    model.add_argument("--batch-size", type=int, default=1, help="pairs per batch (consecutive pairs of one padded size)")
    model.add_argument("--backend", choices=("jax", "onnxruntime"), default="jax",
                       help="jax (the model from --checkpoint) or onnxruntime (CPU): run the --onnx file")
    model.add_argument("--onnx", metavar="FILE", help="with --backend onnxruntime: a file written by "
                       "python -m selective_jax.export --format onnx (its model, iterations and size are fixed)")
    output = parser.add_argument_group("output")
    output.add_argument("--output-dir", default="predictions", help="where outputs go, one folder per kind (default: predictions)")
    output.add_argument("--outputs", nargs="+", choices=OUTPUT_KINDS, default=["color"], metavar="KIND",
                        help="any of: color (colour map PNG), npy (float32), pfm (Middlebury/ETH3D), "
                             "kitti (16-bit PNG x 256), attention (CSA map per GRU level). Default: color")
    output.add_argument("--color-range", nargs=2, type=float, metavar=("MIN", "MAX"),
                        help="fixed colour range in px so that maps compare (default: each map's own range, shown by its legend)")
    output.add_argument("--no-legend", action="store_true", help="pictures without the colour bar")
    output.add_argument("--overwrite", action="store_true",
                        help="replace outputs that exist already (refused by default, before predicting)")
    parser.add_argument("--make-demo-checkpoint", metavar="PATH",
                        help="write a RANDOM-weighted checkpoint for --model (the test fixture's parameters, not a trained "
                             "model) to try the command without the official weights, and exit")
    return parser


def _check_arguments(args: argparse.Namespace) -> None:
    if args.backend == "onnxruntime":
        _check_onnx_arguments(args)
    elif args.onnx:
        raise PredictError("--onnx FILE runs with --backend onnxruntime; add it (or give --checkpoint for the JAX model)")
    elif args.checkpoint is None:
        raise PredictError("--checkpoint is required (a converted .msgpack or an official .pth; "
                           "--make-demo-checkpoint PATH writes a random-weighted one to try the command)")
    if args.example and (args.left or args.right or args.gt):
        raise PredictError("--example predicts its own pair: leave out --left, --right and --gt")
    if not args.example and not (args.left and args.right):
        raise PredictError("give --left and --right image files or globs, or --example motorcycle")
    if args.color_range and not all(math.isfinite(value) for value in args.color_range):
        raise PredictError(f"--color-range MIN MAX must be finite numbers of px, got {args.color_range}")
    if args.color_range and not args.color_range[1] > args.color_range[0]:
        raise PredictError(f"--color-range MIN MAX needs MAX > MIN, got {args.color_range}")
    output_dir = Path(args.output_dir)
    existing = next(path for path in (output_dir, *output_dir.parents) if path.exists())
    if not existing.is_dir():
        where = "" if existing == output_dir else f": {existing} is a file, not a folder"
        raise PredictError(f"--output-dir {output_dir}{where or ' is a file'}; give a folder (it is created if missing)")
    if args.max_disp is not None and args.max_disp <= 0:
        raise PredictError(f"--max-disp must be positive, got {args.max_disp}")


def _check_onnx_arguments(args: argparse.Namespace) -> None:
    if not args.onnx:
        raise PredictError("--backend onnxruntime runs an exported file: give --onnx FILE "
                           "(python -m selective_jax.export --format onnx writes one)")
    fixed = [flag for flag, given in (("--checkpoint", args.checkpoint), ("--model", args.model),
                                      ("--max-disp", args.max_disp), ("--precision", args.precision != "float32"))
             if given]
    if fixed:
        raise PredictError(f"{', '.join(fixed)}: an ONNX file has its model, weights, range and precision fixed at "
                           "export; leave them out with --backend onnxruntime")
    if "attention" in args.outputs:
        raise PredictError("--outputs attention: an ONNX file returns the disparity only; use the JAX backend")


def load_onnx_predictor(path: str | Path, iters: int | None = None):
    """An :class:`~selective_jax.export.OnnxPredictor` for ``--backend onnxruntime``."""
    from selective_jax.export import OnnxPredictor  # onnxruntime: only for this backend

    predictor = OnnxPredictor(path)
    if iters is not None and iters != predictor.iters:
        raise PredictError(f"--iters {iters}: {path} runs {predictor.iters} iterations, fixed at export; "
                           f"leave out --iters or export again with --iters {iters}")
    return predictor


def main(argv: list[str] | None = None) -> int:
    prefer_memory_scheduler()  # full-resolution pairs fit in half the memory
    args = build_parser().parse_args(argv)
    try:
        if args.make_demo_checkpoint:
            path = make_demo_checkpoint(args.make_demo_checkpoint, args.model or "selective_raft")
            print(f"wrote {path}: RANDOM weights (the reference fixture's seeded parameters), not a trained "
                  "model; for real disparity maps convert the official .pth with python -m selective_jax.convert")
            return 0
        _check_arguments(args)
        pairs = example_pairs(args.example) if args.example else pairs_from_files(args.left, args.right, args.gt)
        if args.backend == "onnxruntime":
            predictor = load_onnx_predictor(args.onnx, args.iters)
            name, iters, precision = predictor.name, predictor.iters, f"{predictor.precision}, onnxruntime"
        else:
            predictor = load_predictor(
                args.checkpoint, args.model, 32 if args.iters is None else args.iters, args.precision, args.max_disp,
                attention="attention" in args.outputs,
            )
            name, iters, precision = predictor.spec.name, predictor.iters, args.precision
        color_range = tuple(args.color_range) if args.color_range else (
            (0.0, float(args.max_disp)) if args.max_disp else None
        )
        levels = level_names(predictor) if predictor.attention else []
        existing = existing_outputs(pairs, args.output_dir, args.outputs, levels)
        if existing and not args.overwrite:
            raise PredictError(
                f"{len(existing)} output file{'s' * (len(existing) != 1)} exist already, e.g. {existing[0]}: "
                "pass --overwrite to replace them, or choose another --output-dir"
            )
        print(f"{name}, {iters} iterations, {precision}: "
              f"{len(pairs)} pair{'s' * (len(pairs) != 1)} -> {args.output_dir}")
        scores, non_finite = [], []
        for result in predict_pairs(predictor, pairs, args.batch_size):
            write_outputs(result, args.output_dir, args.outputs, color_range, not args.no_legend, levels)
            if result.ground_truth is not None:
                values = metrics.pair_metrics(result.prediction.disparity, *result.ground_truth)
                scores.append(values)
                non_finite.append(metrics.non_finite(result.prediction.disparity, result.ground_truth[1]))
                tqdm.write(format_metrics(result.pair.name, values, non_finite[-1]), file=sys.stdout)
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if len(scores) > 1:
        mean = {key: float(np.mean([s[key] for s in scores])) for key in scores[0]}
        print(format_metrics(f"mean of {len(scores)} pairs", mean, sum(non_finite)))
    folders = ", ".join(str(Path(args.output_dir) / kind) + "/" for kind in args.outputs)
    replaced = f" (replaced {len(existing)} existing file{'s' * (len(existing) != 1)})" if existing else ""
    print(f"wrote {len(pairs)} pair{'s' * (len(pairs) != 1)} to {folders}{replaced}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
