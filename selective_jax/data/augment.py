"""Training augmentation of stereo samples, as the official dense and sparse augmentors.

Reproduces ``FlowAugmentor`` (dense ground truth: Scene Flow, TartanAir, CREStereo, ...) and
``SparseFlowAugmentor`` (sparse ground truth: KITTI, Middlebury, ETH3D, ...) from the official
``core/utils/augmentor.py`` with the arguments ``train_stereo.py``/``fetch_dataloader`` pass:
photometric jitter, asymmetric colour, the eraser, random scale with stretch, y-jitter and a
random crop. Random draws come from a ``np.random.Generator`` that the pipeline seeds per record
and epoch, so every worker count gives the same batches. Flips are left out: no recipe uses them.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from selective_jax.data.frame_io import DENSE_MAX_DISPARITY
from selective_jax.errors import DatasetError

# As the official augmentor: the data workers are the parallelism, so OpenCV runs single-threaded
# in each (its own thread pool would oversubscribe the cores the workers already fill).
cv2.setNumThreads(0)


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """The training-argument side of the augmentors (official ``train_stereo.py`` defaults).

    ``min_scale``/``max_scale`` are log2 scale bounds (``--spatial_scale``); ``gamma`` is
    (gamma_min, gamma_max, gain_min, gain_max) (``--img_gamma``, identity by default);
    ``yjitter`` is ``not --noyjitter`` and only the dense augmentor uses it.
    """

    crop_size: tuple[int, int] = (320, 736)
    min_scale: float = -0.2
    max_scale: float = 0.4
    saturation_range: tuple[float, float] = (0.0, 1.4)
    gamma: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    yjitter: bool = True

    def __post_init__(self):
        if len(self.crop_size) != 2 or min(self.crop_size) < 1:
            raise DatasetError(f"crop_size must be (height, width) >= 1, got {self.crop_size}")
        if self.min_scale > self.max_scale:
            raise DatasetError(f"min_scale {self.min_scale} exceeds max_scale {self.max_scale}")


@dataclasses.dataclass(frozen=True)
class AugmentorConstants:
    """The fixed parameters that differ between the official dense and sparse augmentors."""

    brightness: float
    contrast: float
    hue: float
    asymmetric_color_prob: float
    spatial_prob: float  # probability of rescaling at all
    stretch_prob: float  # probability of independent x/y stretch
    max_stretch: float  # log2 bound of the stretch
    scale_margin: int  # the rescaled image exceeds the crop by at least this many pixels


DENSE = AugmentorConstants(brightness=0.4, contrast=0.4, hue=0.5 / 3.14, asymmetric_color_prob=0.2,
                           spatial_prob=1.0, stretch_prob=0.8, max_stretch=0.2, scale_margin=8)
SPARSE = AugmentorConstants(brightness=0.3, contrast=0.3, hue=0.3 / 3.14, asymmetric_color_prob=0.0,
                            spatial_prob=0.8, stretch_prob=0.0, max_stretch=0.0, scale_margin=1)
ERASER_PROB = 0.5
ERASER_SIZE = (50, 100)  # rectangle side range, upper bound exclusive
SPARSE_CROP_MARGIN = (20, 50)  # (y, x): the sparse crop's offset range overshoots by this, then clips


# ---------------------------------------------------------------------------- photometric


def _luma(rgb: np.ndarray) -> np.ndarray:
    """PIL's ``convert('L')``: ITU-R 601 weights in 16-bit fixed point."""
    r, g, b = (rgb[..., i].astype(np.uint32) for i in range(3))
    return ((r * 19595 + g * 38470 + b * 7471 + 0x8000) >> 16).astype(np.float32)


def _blend(degenerate: np.ndarray | float, image: np.ndarray, factor: float) -> np.ndarray:
    """PIL ``Image.blend(degenerate, image, factor)``: extrapolates, clips, truncates to uint8."""
    out = degenerate + factor * (image.astype(np.float32) - degenerate)
    return np.clip(out, 0, 255).astype(np.uint8)


def _adjust_hue(rgb: np.ndarray, factor: float) -> np.ndarray:
    """torchvision ``adjust_hue`` on PIL images: shift the 8-bit HSV hue by factor * 255, wrapping.

    Uses OpenCV's HSV conversion, which differs from PIL's 8-bit round trip by ~1 level on average.
    """
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV_FULL)
    shift = np.array(factor * 255).astype(np.int64) % 256
    hsv[..., 0] = ((hsv[..., 0].astype(np.int64) + shift) % 256).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB_FULL)


def color_jitter(image: np.ndarray, rng: np.random.Generator, *, brightness: float, contrast: float,
                 saturation_range: tuple[float, float], hue: float,
                 gamma: tuple[float, float, float, float]) -> np.ndarray:
    """torchvision ``ColorJitter`` then the official ``AdjustGamma``, on uint8 RGB.

    Brightness, contrast, saturation and hue factors are drawn as ColorJitter draws them and
    applied in a random order, each rounded to uint8 as PIL does between operations.
    """
    factors = {
        "brightness": rng.uniform(max(0.0, 1 - brightness), 1 + brightness),
        "contrast": rng.uniform(max(0.0, 1 - contrast), 1 + contrast),
        "saturation": rng.uniform(*saturation_range),
        "hue": rng.uniform(-hue, hue),
    }
    for op in np.array(list(factors))[rng.permutation(4)]:
        factor = factors[op]
        if op == "brightness":
            image = _blend(0.0, image, factor)
        elif op == "contrast":
            image = _blend(float(int(_luma(image).mean() + 0.5)), image, factor)
        elif op == "saturation":
            image = _blend(_luma(image)[..., None], image, factor)
        else:
            image = _adjust_hue(image, factor)
    gamma_min, gamma_max, gain_min, gain_max = gamma
    gain, exponent = rng.uniform(gain_min, gain_max), rng.uniform(gamma_min, gamma_max)
    if gain != 1.0 or exponent != 1.0:
        table = (255 + 1 - 1e-3) * gain * (np.arange(256) / 255.0) ** exponent
        image = np.clip(table, 0, 255).astype(np.uint8)[image]
    return image


def photometric(left: np.ndarray, right: np.ndarray, rng: np.random.Generator, constants: AugmentorConstants,
                config: AugmentConfig) -> tuple[np.ndarray, np.ndarray]:
    """Jitters both views alike (on the stacked pair, as the official), or apart with the
    asymmetric-colour probability."""
    jitter = dict(brightness=constants.brightness, contrast=constants.contrast,
                  saturation_range=config.saturation_range, hue=constants.hue, gamma=config.gamma)
    if rng.random() < constants.asymmetric_color_prob:
        return color_jitter(left, rng, **jitter), color_jitter(right, rng, **jitter)
    stacked = color_jitter(np.concatenate([left, right], axis=0), rng, **jitter)
    return stacked[: left.shape[0]], stacked[left.shape[0]:]


def erase(right: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The official eraser: with probability 0.5, 1-2 rectangles of the right view (50-99 px sides,
    anywhere) are filled with its mean colour, simulating occlusions."""
    if rng.random() >= ERASER_PROB:
        return right
    right = right.copy()
    height, width = right.shape[:2]
    mean_color = right.reshape(-1, 3).mean(axis=0)
    for _ in range(int(rng.integers(1, 3))):
        x0, y0 = int(rng.integers(0, width)), int(rng.integers(0, height))
        dx, dy = (int(v) for v in rng.integers(*ERASER_SIZE, size=2))
        right[y0:y0 + dy, x0:x0 + dx] = mean_color.astype(np.uint8)
    return right


# ---------------------------------------------------------------------------- spatial


@dataclasses.dataclass(frozen=True)
class SpatialParams:
    """One draw of the spatial augmentation: scales (1 if not rescaled) and crop corners."""

    scale_x: float
    scale_y: float
    resize: bool
    y0: int  # left-view (and disparity) crop row
    x0: int
    right_y0: int  # right-view crop row: y0 plus the y-jitter


def resized_shape(height: int, width: int, scale_x: float, scale_y: float) -> tuple[int, int]:
    """The size ``cv2.resize(..., fx=scale_x, fy=scale_y)`` produces (OpenCV rounds to nearest)."""
    return int(np.rint(height * scale_y)), int(np.rint(width * scale_x))


def _min_scale(height: int, width: int, crop_size: tuple[int, int], margin: int) -> float:
    return max((crop_size[0] + margin) / height, (crop_size[1] + margin) / width)


def draw_dense_spatial(rng: np.random.Generator, height: int, width: int, config: AugmentConfig) -> SpatialParams:
    """``FlowAugmentor.spatial_transform``: log2-uniform scale, 80% independent x/y stretch, scales
    floored so the image exceeds the crop by 8 px, then a crop 2 px inside the border whose right
    view moves by -2..2 rows (y-jitter), or a plain random crop."""
    c = DENSE
    ch, cw = config.crop_size
    scale_x = scale_y = 2.0 ** rng.uniform(config.min_scale, config.max_scale)
    if rng.random() < c.stretch_prob:
        scale_x *= 2.0 ** rng.uniform(-c.max_stretch, c.max_stretch)
        scale_y *= 2.0 ** rng.uniform(-c.max_stretch, c.max_stretch)
    floor = _min_scale(height, width, config.crop_size, c.scale_margin)
    scale_x, scale_y = max(scale_x, floor), max(scale_y, floor)
    h, w = resized_shape(height, width, scale_x, scale_y)
    if config.yjitter:
        y0 = int(rng.integers(2, h - ch - 2))
        x0 = int(rng.integers(2, w - cw - 2))
        right_y0 = y0 + int(rng.integers(-2, 3))
    else:
        y0 = int(rng.integers(0, h - ch))
        x0 = int(rng.integers(0, w - cw))
        right_y0 = y0
    return SpatialParams(scale_x, scale_y, True, y0, x0, right_y0)


def draw_sparse_spatial(rng: np.random.Generator, height: int, width: int, config: AugmentConfig) -> SpatialParams:
    """``SparseFlowAugmentor.spatial_transform``: one log2-uniform scale for both axes, floored to
    exceed the crop by 1 px, applied with probability 0.8 (always if the image is smaller than
    the crop); the crop's offset range overshoots by 20 rows / 50 columns and is clipped, which
    favours the image borders."""
    c = SPARSE
    ch, cw = config.crop_size
    scale = max(2.0 ** rng.uniform(config.min_scale, config.max_scale),
                _min_scale(height, width, config.crop_size, c.scale_margin))
    resize = rng.random() < c.spatial_prob or height < ch or width < cw
    if not resize:
        scale = 1.0
    h, w = resized_shape(height, width, scale, scale)
    margin_y, margin_x = SPARSE_CROP_MARGIN
    y0 = int(np.clip(rng.integers(0, h - ch + margin_y), 0, h - ch))
    x0 = int(np.clip(rng.integers(-margin_x, w - cw + margin_x), 0, w - cw))
    return SpatialParams(scale, scale, resize, y0, x0, y0)


def scatter_sparse_disparity(disp: np.ndarray, valid: np.ndarray, scale_x: float, scale_y: float,
                             out_shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """``resize_sparse_flow_map``: moves each valid point to its rounded scaled position, scaling
    its disparity by ``scale_x``; no interpolation, so no value mixes valid and invalid pixels.

    Unlike the official ``> 0`` bounds test, points landing on row or column 0 are kept.
    """
    ys, xs = np.nonzero(valid >= 1)
    xx = np.rint(xs * scale_x).astype(np.int64)
    yy = np.rint(ys * scale_y).astype(np.int64)
    inside = (xx >= 0) & (xx < out_shape[1]) & (yy >= 0) & (yy < out_shape[0])
    out_disp = np.zeros(out_shape, np.float32)
    out_valid = np.zeros(out_shape, np.float32)
    out_disp[yy[inside], xx[inside]] = disp[ys[inside], xs[inside]] * scale_x
    out_valid[yy[inside], xx[inside]] = 1.0
    return out_disp, out_valid


def apply_spatial(left: np.ndarray, right: np.ndarray, disp: np.ndarray, valid: np.ndarray,
                  params: SpatialParams, crop_size: tuple[int, int], *, sparse: bool) -> dict:
    """Rescales (bilinear images; disparity bilinear for dense, scattered for sparse) and crops.

    Dense: disparity is multiplied by ``scale_x`` and a pixel stays valid only where every
    bilinear neighbour was valid (where the official inf/1024 test would have caught it).
    """
    if params.resize:
        size = dict(dsize=None, fx=params.scale_x, fy=params.scale_y, interpolation=cv2.INTER_LINEAR)
        left, right = cv2.resize(left, **size), cv2.resize(right, **size)
        if sparse:
            disp, valid = scatter_sparse_disparity(disp, valid, params.scale_x, params.scale_y, left.shape[:2])
        else:
            disp = cv2.resize(disp, **size) * np.float32(params.scale_x)
            valid = ((cv2.resize(valid, **size) > 1 - 1e-4) & (np.abs(disp) < DENSE_MAX_DISPARITY)).astype(np.float32)
            disp = np.where(valid > 0, disp, np.float32(0.0))
    ch, cw = crop_size
    y0, x0, ry0 = params.y0, params.x0, params.right_y0
    if not (0 <= min(y0, ry0) and max(y0, ry0) + ch <= left.shape[0] and 0 <= x0 and x0 + cw <= left.shape[1]):
        raise DatasetError(f"crop {crop_size} at ({y0}, {x0}) does not fit an image of {left.shape[:2]}")
    return {
        "left": np.ascontiguousarray(left[y0:y0 + ch, x0:x0 + cw]),
        "right": np.ascontiguousarray(right[ry0:ry0 + ch, x0:x0 + cw]),
        "disp": np.ascontiguousarray(disp[y0:y0 + ch, x0:x0 + cw], dtype=np.float32),
        "valid": np.ascontiguousarray(valid[y0:y0 + ch, x0:x0 + cw], dtype=np.float32),
    }


# ---------------------------------------------------------------------------- whole augmentors


def augment_dense(sample: dict, rng: np.random.Generator, config: AugmentConfig) -> dict:
    """The official ``FlowAugmentor``: photometric (20% asymmetric), eraser, rescale with stretch,
    y-jitter crop. Returns ``{left, right, disp, valid}`` at ``config.crop_size``."""
    left, right = photometric(sample["left"], sample["right"], rng, DENSE, config)
    right = erase(right, rng)
    params = draw_dense_spatial(rng, *left.shape[:2], config)
    return apply_spatial(left, right, sample["disp"], sample["valid"], params, config.crop_size, sparse=False)


def augment_sparse(sample: dict, rng: np.random.Generator, config: AugmentConfig) -> dict:
    """The official ``SparseFlowAugmentor``: symmetric photometric, eraser, 80% rescale with
    sparse scattering, border-favouring crop. Returns ``{left, right, disp, valid}``."""
    left, right = photometric(sample["left"], sample["right"], rng, SPARSE, config)
    right = erase(right, rng)
    params = draw_sparse_spatial(rng, *left.shape[:2], config)
    return apply_spatial(left, right, sample["disp"], sample["valid"], params, config.crop_size, sparse=True)


def random_crop(sample: dict, rng: np.random.Generator, crop_size: tuple[int, int]) -> dict:
    """A plain random crop with no other augmentation (``augment=None``)."""
    height, width = sample["left"].shape[:2]
    ch, cw = crop_size
    if height < ch or width < cw:
        raise DatasetError(f"{sample.get('name', 'sample')}: image {height}x{width} smaller than crop {ch}x{cw}")
    y0, x0 = int(rng.integers(0, height - ch + 1)), int(rng.integers(0, width - cw + 1))
    return {key: np.ascontiguousarray(sample[key][y0:y0 + ch, x0:x0 + cw]) for key in ("left", "right", "disp", "valid")}
