"""Pictures of predictions: colour-mapped disparity and CSA attention maps, with legends.

Every picture is uint8 (H, W', 3) RGB: the map at the input's size, and, with a legend, a
black strip to its right (W' > W) holding a colour bar with its values. A disparity map's
colours are set by a value range: fixed (``value_range``), so that colours mean the same
disparity across maps, or the map's own minimum and maximum, which the legend then states.

Attention maps (paper Sec. 3.3, Figs. 6 and 7) are in (0, 1) and always drawn on the
fixed range [0, 1]: the SRU weighs its small-kernel GRU by the map and its large-kernel
GRU by one minus the map, so bright means "prefers the small kernel" (fine detail,
edges) and dark "prefers the large kernel" (smooth, textureless regions).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from selective_jax import files

DISPARITY_COLORMAP = cv2.COLORMAP_TURBO
ATTENTION_COLORMAP = cv2.COLORMAP_INFERNO
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_TICKS = 5


def colorize(values: np.ndarray, vmin: float, vmax: float, colormap: int = DISPARITY_COLORMAP) -> np.ndarray:
    """(H, W) values -> (H, W, 3) uint8 RGB; values outside [vmin, vmax] are clipped and
    non-finite values are black."""
    values = np.asarray(values, np.float64)
    if not vmax > vmin:
        raise ValueError(f"the colour range needs vmax > vmin, got [{vmin}, {vmax}]")
    finite = np.isfinite(values)
    scaled = np.clip((np.where(finite, values, vmin) - vmin) / (vmax - vmin), 0.0, 1.0)
    bgr = cv2.applyColorMap(np.round(scaled * 255).astype(np.uint8), colormap)
    bgr[~finite] = 0
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def add_legend(
    picture: np.ndarray,
    vmin: float,
    vmax: float,
    ticks: Sequence[tuple[float, str]],
    title: str,
    colormap: int = DISPARITY_COLORMAP,
) -> np.ndarray:
    """The picture with a colour bar from ``vmin`` (bottom) to ``vmax`` (top) to its right.

    ``ticks`` are (value, label) pairs written beside the bar; ``title`` goes above it.
    """
    height = picture.shape[0]
    scale = float(np.clip(height / 700, 0.3, 1.0))
    thickness = 1 if scale < 0.7 else 2
    (_, text_height), _ = cv2.getTextSize("0", _FONT, scale, thickness)
    margin = max(4, text_height // 2 + 2)
    bar_width = max(8, height // 40)
    bar_top = margin + text_height + margin
    bar_bottom = height - margin - text_height // 2  # room for the lowest label, centred on its tick
    if bar_bottom - bar_top < 2 * text_height:
        raise ValueError(f"a picture {height} px high is too small for a legend")
    label_width = max(cv2.getTextSize(label, _FONT, scale, thickness)[0][0] for _, label in ticks)
    title_width = cv2.getTextSize(title, _FONT, scale, thickness)[0][0]
    width = max(margin + bar_width + margin + label_width, margin + title_width) + margin
    strip = np.zeros((height, width, 3), np.uint8)

    column = np.linspace(vmax, vmin, bar_bottom - bar_top)[:, None]
    strip[bar_top:bar_bottom, margin:margin + bar_width] = colorize(
        np.repeat(column, bar_width, axis=1), vmin, vmax, colormap
    )
    white = (255, 255, 255)
    cv2.putText(strip, title, (margin, margin + text_height), _FONT, scale, white, thickness, cv2.LINE_AA)
    for value, label in ticks:
        fraction = (vmax - value) / (vmax - vmin)
        y = int(round(bar_top + fraction * (bar_bottom - bar_top - 1)))
        x = margin + bar_width
        cv2.line(strip, (x, y), (x + margin // 2, y), white, 1)
        cv2.putText(strip, label, (x + margin, y + text_height // 2), _FONT, scale, white, thickness, cv2.LINE_AA)
    return np.concatenate([picture, strip], axis=1)


def auto_range(disparity: np.ndarray) -> tuple[float, float]:
    """The finite minimum and maximum of a map (widened to 1 px if it is constant)."""
    finite = np.asarray(disparity)[np.isfinite(disparity)]
    if finite.size == 0:
        return 0.0, 1.0
    lo, hi = float(finite.min()), float(finite.max())
    return (lo, hi) if hi > lo else (lo, lo + 1.0)


def _tick_label(value: float, span: float) -> str:
    decimals = 0 if span >= 10 else 1 if span >= 1 else 2
    return f"{value:.{decimals}f}"


def disparity_picture(
    disparity: np.ndarray, value_range: tuple[float, float] | None = None, legend: bool = True
) -> np.ndarray:
    """A colour-mapped (H, W) disparity, on ``value_range`` or its own range, with a legend."""
    vmin, vmax = value_range if value_range is not None else auto_range(disparity)
    picture = colorize(disparity, vmin, vmax)
    if not legend:
        return picture
    ticks = [(v, _tick_label(v, vmax - vmin)) for v in np.linspace(vmin, vmax, _TICKS)]
    return add_legend(picture, vmin, vmax, ticks, "disp px")


def attention_picture(attention: np.ndarray, legend: bool = True) -> np.ndarray:
    """An (H, W) CSA attention map in [0, 1]: bright = small kernel, dark = large kernel."""
    picture = colorize(attention, 0.0, 1.0, ATTENTION_COLORMAP)
    if not legend:
        return picture
    ticks = [(1.0, "1 small"), (0.5, "0.5"), (0.0, "0 large")]
    return add_legend(picture, 0.0, 1.0, ticks, "kernel", ATTENTION_COLORMAP)


def write_png(path: str | Path, rgb: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 RGB picture, creating its folder; atomically
    (:func:`selective_jax.files.write_bytes`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, encoded = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError(f"could not encode {path} as PNG")
    files.write_bytes(path, encoded.tobytes())
