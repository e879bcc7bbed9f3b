"""Reading and writing the files stereo datasets ship: PFM, 8/16-bit PNG, JPEG, NPY.

Every disparity decoder returns ``(disp, valid)`` with ``disp`` float32 (H, W), 0 where
invalid, and ``valid`` float32 in {0, 1}; inf/NaN disparities are always invalid. The
scale factors follow the official Selective-Stereo ``core/utils/frame_utils.py``.
"""

from __future__ import annotations

import json
import os
import re

import cv2
import numpy as np

from selective_jax import files
from selective_jax.errors import DatasetError

# The official loader marks dense ground truth with |disparity| >= 1024 as invalid.
DENSE_MAX_DISPARITY = 1024.0

_PFM_DIMS = re.compile(rb"^\s*(\d+)\s+(\d+)\s*$")


def _require_file(path: str) -> None:
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: file not found")


def read_pfm(path: str) -> np.ndarray:
    """Reads a PFM file as float32, (H, W) for ``Pf`` or (H, W, 3) for ``PF``, top row first.

    Follows the PFM convention the official ``readPFM`` decodes: a negative scale
    means little-endian data, a positive one big-endian; rows are stored bottom-up.
    """
    _require_file(path)
    with open(path, "rb") as f:
        magic = f.readline().rstrip()
        if magic not in (b"PF", b"Pf"):
            raise DatasetError(f"{path}: not a PFM file (header {magic[:16]!r}, expected 'PF' or 'Pf')")
        dims = _PFM_DIMS.match(f.readline())
        if dims is None:
            raise DatasetError(f"{path}: malformed PFM header (expected a 'width height' line)")
        width, height = int(dims.group(1)), int(dims.group(2))
        try:
            scale = float(f.readline().strip())
        except ValueError:
            raise DatasetError(f"{path}: malformed PFM header (expected a scale line)") from None
        if scale == 0.0:
            raise DatasetError(f"{path}: malformed PFM header (scale must be non-zero)")
        payload = f.read()
    channels = 3 if magic == b"PF" else 1
    expected = width * height * channels * 4
    if len(payload) != expected:
        raise DatasetError(
            f"{path}: truncated or malformed PFM: {len(payload)} data bytes, expected {expected} "
            f"for {width}x{height}x{channels}"
        )
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    data = np.frombuffer(payload, dtype=dtype).reshape((height, width, channels) if channels == 3 else (height, width))
    return np.ascontiguousarray(data[::-1]).astype(np.float32)


def write_pfm(path: str, array: np.ndarray, *, little_endian: bool = True) -> None:
    """Writes a (H, W) or (H, W, 3) array as PFM (top row of ``array`` = top of the image),
    atomically (:func:`selective_jax.files.write_bytes`)."""
    array = np.asarray(array, dtype=np.float32)
    if array.ndim == 2:
        magic = b"Pf"
    elif array.ndim == 3 and array.shape[2] == 3:
        magic = b"PF"
    else:
        raise DatasetError(f"{path}: PFM holds (H, W) or (H, W, 3) arrays, got shape {array.shape}")
    height, width = array.shape[:2]
    scale = b"-1.0" if little_endian else b"1.0"
    rows = array[::-1].astype("<f4" if little_endian else ">f4")
    files.write_bytes(path, magic + b"\n" + f"{width} {height}".encode() + b"\n" + scale + b"\n" + rows.tobytes())


def decode_image(encoded: bytes, flags: int, what: str) -> np.ndarray | None:
    """``cv2.imdecode`` of a file's bytes, None where they do not decode. OpenCV raises
    instead for an empty file and for a header that declares more pixels than it
    decodes (``CV_IO_MAX_IMAGE_PIXELS``, 2**30 by default): those become DatasetErrors
    naming ``what`` and saying so."""
    if not encoded:
        raise DatasetError(f"{what}: empty file (0 bytes); give a PNG or JPEG image")
    # libjpeg decodes a cut-off JPEG with a grey bottom and only a warning: require the end marker.
    if encoded[:2] == b"\xff\xd8" and b"\xff\xd9" not in encoded[-64:]:
        raise DatasetError(f"{what}: truncated JPEG (no end-of-image marker)")
    try:
        return cv2.imdecode(np.frombuffer(encoded, np.uint8), flags)
    except cv2.error as error:
        if "CV_IO_MAX_IMAGE_PIXELS" in str(error):
            raise DatasetError(
                f"{what}: its header declares more pixels than OpenCV decodes (CV_IO_MAX_IMAGE_PIXELS): the file "
                "is corrupt, or, for a real image that large, raise the limit with OPENCV_IO_MAX_IMAGE_PIXELS"
            ) from None
        raise DatasetError(f"{what}: cannot decode image ({str(error).strip().splitlines()[-1]})") from None


def _imread(path: str, flags: int) -> np.ndarray:
    _require_file(path)
    with open(path, "rb") as f:
        encoded = f.read()
    image = decode_image(encoded, flags, path)
    if image is None or image.size == 0:
        raise DatasetError(f"{path}: cannot decode image (truncated or not an image file)")
    return image


def read_rgb(path: str) -> np.ndarray:
    """Reads an image as uint8 (H, W, 3) RGB; grey images are repeated to 3 channels, alpha dropped.

    Matches the official ``StereoDataset`` (PIL -> uint8, grey tiled to 3 channels, ``[..., :3]``).
    """
    image = _imread(path, cv2.IMREAD_UNCHANGED)
    if image.dtype != np.uint8:
        raise DatasetError(f"{path}: expected an 8-bit image, got {image.dtype}")
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def decode_rgb_bytes(encoded: bytes, what: str) -> np.ndarray:
    """Decodes PNG/JPEG bytes to uint8 (H, W, 3) RGB; ``what`` names the record in errors."""
    image = decode_image(encoded, cv2.IMREAD_COLOR, what)
    if image is None:
        raise DatasetError(f"{what}: cannot decode image bytes (corrupt record)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def encode_png(rgb: np.ndarray) -> bytes:
    """Encodes uint8 (H, W, 3) RGB as PNG bytes (lossless, so decoding gives ``rgb`` back)."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise DatasetError(f"cannot PNG-encode an image of shape {rgb.shape}")
    return buf.tobytes()


def read_gray(path: str) -> np.ndarray:
    """Reads a single-channel image with its own bit depth (8 or 16 bit), as stored."""
    image = _imread(path, cv2.IMREAD_UNCHANGED)
    if image.ndim != 2:
        raise DatasetError(f"{path}: expected a single-channel image, got shape {image.shape}")
    return image


def read_mask_255(path: str) -> np.ndarray:
    """Reads a mask PNG where 255 marks the pixels in the mask (ETH3D/MiddEval3 ``mask0nocc.png``)."""
    image = _imread(path, cv2.IMREAD_UNCHANGED)
    if image.ndim == 3:
        image = image[:, :, 0]
    return (image == 255).astype(np.float32)


def finish_disparity(disp: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Makes inf/NaN invalid, sets invalid disparities to 0, returns float32 ``(disp, valid)``."""
    disp = np.asarray(disp, dtype=np.float32)
    valid = np.asarray(valid, dtype=bool) & np.isfinite(disp)
    return np.where(valid, disp, np.float32(0.0)).astype(np.float32), valid.astype(np.float32)


def dense_valid(disp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Official rule for dense ground truth: valid where |disparity| < 1024 (and finite)."""
    with np.errstate(invalid="ignore"):
        return finish_disparity(disp, np.abs(disp) < DENSE_MAX_DISPARITY)


def positive_valid(disp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Official rule for sparse ground truth stored with 0 = unknown: valid where disparity > 0."""
    with np.errstate(invalid="ignore"):
        return finish_disparity(disp, disp > 0)


def read_disp_pfm_dense(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Scene Flow / ETH3D / CARLA PFM disparity (official ``read_gen``): valid where |d| < 1024."""
    disp = read_pfm(path)
    if disp.ndim != 2:
        raise DatasetError(f"{path}: expected a single-channel ('Pf') disparity PFM")
    return dense_valid(disp)


def read_disp_pfm_positive(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Middlebury 2014/2021 ``disp0.pfm`` (official ``readDispMiddlebury``): valid where d > 0, finite."""
    disp = read_pfm(path)
    if disp.ndim != 2:
        raise DatasetError(f"{path}: expected a single-channel ('Pf') disparity PFM")
    return positive_valid(disp)


def read_disp_middeval3(path: str) -> tuple[np.ndarray, np.ndarray]:
    """MiddEval3 ``disp0GT.pfm``: the official reader takes ``mask0nocc.png == 255`` beside it as valid."""
    disp = read_pfm(path)
    if disp.ndim != 2:
        raise DatasetError(f"{path}: expected a single-channel ('Pf') disparity PFM")
    nocc = read_mask_255(os.path.join(os.path.dirname(path), "mask0nocc.png"))
    if nocc.shape != disp.shape:
        raise DatasetError(f"{path}: mask0nocc.png beside it has shape {nocc.shape}, disparity {disp.shape}")
    return finish_disparity(disp, nocc > 0)


def read_disp_kitti(path: str) -> tuple[np.ndarray, np.ndarray]:
    """KITTI 16-bit PNG: disparity = value / 256, 0 = invalid (official ``readDispKITTI``)."""
    raw = read_gray(path)
    if raw.dtype != np.uint16:
        raise DatasetError(f"{path}: KITTI disparity must be a 16-bit PNG, got {raw.dtype}")
    return positive_valid(raw.astype(np.float32) / 256.0)


def read_disp_middlebury_png(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Middlebury 2005/2006 ``disp1.png``: the stored value is the disparity, 0 = unknown."""
    return positive_valid(read_gray(path).astype(np.float32))


def read_disp_sintel(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Sintel stereo RGB-encoded disparity: d = 4 R + G / 2^6 + B / 2^14 (Sintel SDK ``disparity_read``).

    Valid where the occlusion mask beside it (``disparities`` -> ``occlusions``) is 0 and d > 0,
    as the official ``readDispSintelStereo``; unlike its uint8 product 4 R, R is widened first,
    so disparities of 256 px and more do not wrap around.
    """
    bgr = _imread(path, cv2.IMREAD_COLOR).astype(np.float64)
    disp = bgr[:, :, 2] * 4.0 + bgr[:, :, 1] / 2.0**6 + bgr[:, :, 0] / 2.0**14
    parts = path.split(os.sep)
    if "disparities" not in parts:
        raise DatasetError(f"{path}: Sintel disparity must lie in a 'disparities' folder")
    parts[len(parts) - 1 - parts[::-1].index("disparities")] = "occlusions"
    occluded = read_gray(os.sep.join(parts)) > 0
    return finish_disparity(disp, ~occluded & (disp > 0))


def read_disp_fallingthings(path: str) -> tuple[np.ndarray, np.ndarray]:
    """FallingThings depth PNG (cm): d = fx * 6 cm * 100 / depth, fx from ``_camera_settings.json``.

    Reproduces the official ``readDispFallingThings`` (baseline 6 cm, the first camera's fx);
    zero depth gives inf, which is invalid.
    """
    settings_path = os.path.join(os.path.dirname(path), "_camera_settings.json")
    _require_file(settings_path)
    try:
        with open(settings_path) as f:
            fx = float(json.load(f)["camera_settings"][0]["intrinsic_settings"]["fx"])
    except (ValueError, KeyError, IndexError, TypeError):
        raise DatasetError(
            f"{settings_path}: expected camera_settings[0].intrinsic_settings.fx in the JSON"
        ) from None
    depth = read_gray(path).astype(np.float32)
    with np.errstate(divide="ignore"):
        disp = (fx * 6.0 * 100.0) / depth
    return dense_valid(disp)


def read_disp_tartanair(path: str) -> tuple[np.ndarray, np.ndarray]:
    """TartanAir depth ``.npy`` (metres): d = 80 / depth (official: fx 320 px x baseline 0.25 m)."""
    _require_file(path)
    try:
        depth = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError):
        raise DatasetError(f"{path}: truncated or malformed .npy depth file") from None
    if depth.ndim != 2:
        raise DatasetError(f"{path}: expected a (H, W) depth array, got shape {depth.shape}")
    with np.errstate(divide="ignore"):
        disp = 80.0 / depth.astype(np.float32)
    return dense_valid(disp)


def read_disp_crestereo(path: str) -> tuple[np.ndarray, np.ndarray]:
    """CREStereo 16-bit PNG: disparity = value / 32, dense (official ``readDispCREStereo``)."""
    return dense_valid(read_gray(path).astype(np.float32) / 32.0)


def read_disp_instereo2k(path: str) -> tuple[np.ndarray, np.ndarray]:
    """InStereo2K 16-bit PNG: disparity = value / 100, 0 = invalid (official ``readDispInStereo2K``)."""
    return positive_valid(read_gray(path).astype(np.float32) / 100.0)
