"""Procedural stereo pairs with exact disparity, so that everything runs with no download.

A scene is a stack of layers seen by a rectified pair: a slanted textured background plane and
a few textured shapes (ellipses, rotated rectangles, triangles), each on its own fronto-parallel
or slanted disparity plane d(u, y) = a + b u + c y, u being the left-image column. A layer's
texture is a continuous function of (u, y), so the right image at column x_r shows, per layer,
the point u with u - d(u, y) = x_r, and the nearest covering layer (largest d) wins in each view.
Ground truth is therefore exact; pixels hidden in the right view or projecting outside it are
invalid.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from selective_jax.errors import DatasetError

_PAD = 2  # texture columns kept left of u = 0 for bilinear sampling


@dataclasses.dataclass(frozen=True)
class _Layer:
    a: float  # disparity plane d(u, y) = a + b u + c y
    b: float
    c: float
    shape: str  # "all", "ellipse", "rectangle" or "triangle"
    params: tuple  # (cx, cy, rx, ry, cos, sin[, triangle vertex angles])
    row0: int  # the layer lies in rows row0 .. row0 + texture rows; its texture covers them
    texture: np.ndarray  # (rows, W + max_disp + margin, 3) float32, column j is u = j - _PAD

    def disparity(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self.a + self.b * u + self.c * y

    def source_column(self, x_right: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The left column u that this layer's plane maps to right column x_right: u - d(u, y) = x_right."""
        return (x_right + self.a + self.c * y) / (1.0 - self.b)

    def covers(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Whether (u, y) lies on the layer; u and y are (H, W) grids whose row r has y = r."""
        out = np.zeros(u.shape, bool)
        r0, r1 = self.row0, self.row0 + self.texture.shape[0]
        u, y = u[r0:r1], y[r0:r1]
        inside = (u >= 1 - _PAD) & (u <= self.texture.shape[1] - _PAD - 2)
        if self.shape != "all":
            cx, cy, rx, ry, cos, sin = self.params[:6]
            du, dy = u - cx, y - cy
            p = du * cos + dy * sin
            q = dy * cos - du * sin
            if self.shape == "ellipse":
                inside &= (p / rx) ** 2 + (q / ry) ** 2 <= 1.0
            elif self.shape == "rectangle":
                inside &= (np.abs(p) <= rx) & (np.abs(q) <= ry)
            else:  # triangle with vertices at the given polar angles, radius rx
                vx, vy = rx * np.cos(self.params[6]), rx * np.sin(self.params[6])
                for i in range(3):
                    x0, y0, x1, y1 = vx[i], vy[i], vx[(i + 1) % 3], vy[(i + 1) % 3]
                    inside &= (x1 - x0) * (q - y0) - (y1 - y0) * (p - x0) >= 0
        out[r0:r1] = inside
        return out

    def sample(self, u: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Texture colour at continuous column u on integer rows, linear in u (in float, exactly,
        where cv2.remap would snap u to a 1/32 px grid)."""
        col = u + _PAD
        c0 = np.floor(col).astype(np.int64)
        r = rows.astype(np.int64) - self.row0
        frac = (col - c0)[:, None]
        return self.texture[r, c0] * (1 - frac) + self.texture[r, c0 + 1] * frac


def _texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Coloured noise at a coarse and a fine scale, sometimes with stripes: matchable at every pixel."""
    base = rng.uniform(40, 215, size=3)
    texture = np.empty((height, width, 3), np.float32)
    texture[:] = base
    for cell, amplitude, interpolation in ((rng.uniform(10, 40), rng.uniform(20, 60), cv2.INTER_CUBIC),
                                           (rng.uniform(1.5, 4.0), rng.uniform(15, 45), cv2.INTER_LINEAR)):
        grid = rng.uniform(-1, 1, size=(int(height / cell) + 2, int(width / cell) + 2, 3)).astype(np.float32)
        texture += amplitude * cv2.resize(grid, (width, height), interpolation=interpolation)
    if rng.random() < 0.3:
        period, angle = rng.uniform(6, 30), rng.uniform(0, np.pi)
        phase = (2 * np.pi / period) * (np.arange(width, dtype=np.float32)[None, :] * np.cos(angle)
                                        + np.arange(height, dtype=np.float32)[:, None] * np.sin(angle))
        stripes = np.sin(phase)
        texture += (rng.uniform(15, 40) * stripes)[:, :, None]
    return np.clip(texture, 0, 255)


def _plane(rng: np.random.Generator, centre_disp: float, cx: float, cy: float, extent: float,
           slanted: bool) -> tuple[float, float, float]:
    """A plane with disparity ``centre_disp`` at (cx, cy) varying by at most +-25% over ``extent`` px."""
    if not slanted:
        return centre_disp, 0.0, 0.0
    limit = min(0.3, 0.25 * centre_disp / max(extent, 1.0))
    b = rng.uniform(-limit, limit) / 2
    c = rng.uniform(-limit, limit) / 2
    return centre_disp - b * cx - c * cy, b, c


def _layers(rng: np.random.Generator, height: int, width: int, max_disp: float) -> list[_Layer]:
    texture_width = width + int(np.ceil(max_disp)) + 2 * _PAD + 4
    half_diagonal = 0.5 * float(np.hypot(height, width + max_disp))
    background = _plane(rng, rng.uniform(0.05, 0.2) * max_disp, width / 2, height / 2, half_diagonal, True)
    layers = [_Layer(*background, "all", (), 0, _texture(rng, height, texture_width))]
    for _ in range(int(rng.integers(2, 7))):
        size = min(height, width)
        rx, ry = rng.uniform(0.08, 0.35, size=2) * size
        cx, cy = rng.uniform(0, width), rng.uniform(0, height)
        shape = ("ellipse", "rectangle", "triangle")[int(rng.integers(3))]
        angle = rng.uniform(0, np.pi)
        params: tuple = (cx, cy, rx, ry, np.float32(np.cos(angle)), np.float32(np.sin(angle)))
        if shape == "triangle":
            params += (rng.uniform(0, 2 * np.pi) + np.array([0, 2 * np.pi / 3, 4 * np.pi / 3]) + rng.uniform(-0.4, 0.4, 3),)
        reach = float(np.hypot(rx, ry))  # bounds every shape's extent from its centre
        plane = _plane(rng, rng.uniform(0.25, 0.8) * max_disp, cx, cy, reach, rng.random() < 0.5)
        row0, row1 = max(0, int(np.floor(cy - reach))), min(height, int(np.ceil(cy + reach)) + 1)
        layers.append(_Layer(*plane, shape, params, row0, _texture(rng, row1 - row0, texture_width)))
    return layers


def _front_layer(layers: list[_Layer], depth_of, covers_of) -> tuple[np.ndarray, np.ndarray]:
    """Index and disparity of the nearest covering layer per pixel (largest disparity wins)."""
    best = np.full(np.shape(depth_of(layers[0])), -np.inf)
    index = np.zeros(best.shape, np.int64)
    for k, layer in enumerate(layers):
        d = np.where(covers_of(layer), depth_of(layer), -np.inf)
        nearer = d > best
        best = np.where(nearer, d, best)
        index = np.where(nearer, k, index)
    return index, best


def _render_left(layers: list[_Layer], index: np.ndarray) -> np.ndarray:
    """Left pixels sit on integer columns u = x, so they read texture samples directly."""
    height, width = index.shape
    image = np.zeros((height, width, 3), np.float32)
    for k, layer in enumerate(layers):
        r0, r1 = layer.row0, layer.row0 + layer.texture.shape[0]
        where = index[r0:r1] == k
        image[r0:r1][where] = layer.texture[:, _PAD:_PAD + width][where]
    return np.round(image).astype(np.uint8)


def _render_right(layers: list[_Layer], index: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    image = np.zeros(index.shape + (3,), np.float32)
    for k, layer in enumerate(layers):
        where = index == k
        if where.any():
            image[where] = layer.sample(layer.source_column(x[where], y[where]), y[where])
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def make_pair(seed: int, height: int, width: int, max_disp: float = 64.0) -> dict:
    """A rectified stereo pair with exact disparity, deterministic by ``seed``.

    Returns ``{name, left, right, disp, valid, sparse}``: uint8 RGB images, float32 disparity
    (0 where invalid) and a float32 valid mask that excludes pixels occluded in the right view
    or projecting left of it. Disparities lie in (0, max_disp].
    """
    if height < 8 or width < 8:
        raise DatasetError(f"synthetic pair size {height}x{width} too small; use at least 8x8")
    if not max_disp >= 1:
        raise DatasetError(f"synthetic max_disp must be >= 1, got {max_disp}")
    rng = np.random.default_rng(seed)
    layers = _layers(rng, height, width, float(max_disp))
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)

    # Left view: the layer nearest the camera at each pixel.
    left_index, disp = _front_layer(layers, lambda layer: layer.disparity(x, y), lambda layer: layer.covers(x, y))
    left = _render_left(layers, left_index)

    # Right view: per layer, the left column that lands on each right column.
    right_index, _ = _front_layer(layers, lambda layer: layer.source_column(x, y) - x,
                                  lambda layer: layer.covers(layer.source_column(x, y), y))
    right = _render_right(layers, right_index, x, y)

    # A left pixel is matched if it lands inside the right image and no nearer layer covers it there.
    x_right = x - disp
    occluded = np.zeros(disp.shape, bool)
    for k, layer in enumerate(layers):
        u = layer.source_column(x_right, y)
        occluded |= (left_index != k) & layer.covers(u, y) & (u - x_right > disp + 1e-6)
    valid = (x_right >= 0) & ~occluded
    return {
        "name": f"synthetic/{seed}",
        "left": left,
        "right": right,
        "disp": np.where(valid, disp, 0.0).astype(np.float32),
        "valid": valid.astype(np.float32),
        "sparse": False,
    }


class SyntheticStereo:
    """Random-access source of ``num_pairs`` synthetic pairs; pair i is fixed by (seed, i)."""

    def __init__(self, num_pairs: int, height: int, width: int, seed: int = 0, max_disp: float = 64.0):
        if num_pairs < 1:
            raise DatasetError(f"SyntheticStereo needs num_pairs >= 1, got {num_pairs}")
        self.num_pairs = num_pairs
        self.height = height
        self.width = width
        self.seed = seed
        self.max_disp = max_disp

    def __len__(self) -> int:
        return self.num_pairs

    def __repr__(self) -> str:
        return f"SyntheticStereo({self.num_pairs}, {self.height}, {self.width}, seed={self.seed})"

    def pair_seed(self, index: int) -> int:
        return int(np.random.SeedSequence(self.seed, spawn_key=(index,)).generate_state(1)[0])

    def __getitem__(self, index: int) -> dict:
        index = int(index)
        if not 0 <= index < self.num_pairs:
            raise IndexError(f"SyntheticStereo: index {index} out of range for {self.num_pairs} pairs")
        sample = make_pair(self.pair_seed(index), self.height, self.width, self.max_disp)
        sample["name"] = f"synthetic/{self.seed}/{index}"
        return sample
