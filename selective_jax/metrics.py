"""Per-pair disparity metrics, as the official Selective-Stereo evaluation computes them.

Every function takes ``pred`` and ``gt`` (H, W) disparities in pixels and ``valid`` (H, W),
boolean or float (a pixel counts where ``valid >= 0.5``, the official rule), and
returns one float over the valid pixels:

* :func:`epe`: end-point error, the mean absolute disparity error in pixels.
* :func:`bad_fraction`: the fraction (0 to 1, not percent) of pixels whose error is
  strictly greater than a threshold. :func:`d1` (> 3 px, the official KITTI and Scene
  Flow "D1"), :func:`bad1` (> 1 px, the official ETH3D number) and :func:`bad2`
  (> 2 px, the official Middlebury number) fix the threshold.

A non-finite prediction (NaN or inf) at a valid pixel is an error of inf px: it counts
as wrong at every threshold and makes the EPE inf, so a broken model cannot score well
(``NaN > threshold`` is False, and a NaN mean is easily dropped); :func:`non_finite`
counts those pixels for the commands to report.

With no valid pixel every metric is NaN. Dataset-specific masks (the official code
also drops ground truth at or above 192 px for KITTI and Scene Flow, or occluded
pixels for ETH3D and Middlebury) are the caller's: fold them into ``valid``.
"""

from __future__ import annotations

import numpy as np

D1_THRESHOLD = 3.0


def absolute_error(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """The per-pixel error map ``|pred - gt|`` in float64, inf where it is not finite
    (every metric here and every evaluation protocol starts from it)."""
    pred, gt = np.asarray(pred), np.asarray(gt)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} differ in shape")
    with np.errstate(invalid="ignore"):
        error = np.abs(pred.astype(np.float64) - gt.astype(np.float64))
    return np.where(np.isnan(error), np.inf, error)


def non_finite(pred: np.ndarray, valid: np.ndarray) -> int:
    """How many valid pixels have a NaN or infinite prediction."""
    return int(np.count_nonzero(~np.isfinite(np.asarray(pred)) & (np.asarray(valid) >= 0.5)))


def _errors(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> np.ndarray:
    valid = np.asarray(valid)
    if valid.shape != np.shape(gt):
        raise ValueError(f"valid {valid.shape} and ground truth {np.shape(gt)} differ in shape")
    return absolute_error(pred, gt)[valid >= 0.5]


def epe(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> float:
    """Mean absolute disparity error over the valid pixels, in pixels."""
    errors = _errors(pred, gt, valid)
    return float(errors.mean()) if errors.size else float("nan")


def bad_fraction(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, threshold: float) -> float:
    """Fraction of valid pixels whose absolute error exceeds ``threshold`` pixels."""
    errors = _errors(pred, gt, valid)
    return float(np.mean(errors > threshold)) if errors.size else float("nan")


def d1(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> float:
    """Fraction of valid pixels off by more than 3 px."""
    return bad_fraction(pred, gt, valid, D1_THRESHOLD)


def bad1(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> float:
    """Fraction of valid pixels off by more than 1 px."""
    return bad_fraction(pred, gt, valid, 1.0)


def bad2(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> float:
    """Fraction of valid pixels off by more than 2 px."""
    return bad_fraction(pred, gt, valid, 2.0)


def pair_metrics(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> dict[str, float]:
    """All four metrics of one pair: ``{"epe", "d1", "bad1", "bad2"}`` (fractions, not percent)."""
    return {
        "epe": epe(pred, gt, valid),
        "d1": d1(pred, gt, valid),
        "bad1": bad1(pred, gt, valid),
        "bad2": bad2(pred, gt, valid),
    }
