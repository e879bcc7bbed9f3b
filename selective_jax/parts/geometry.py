"""The combined geometry encoding volume (IGEV Sec. 3.3; official ``core/geometry.py``).

Two pyramids, each pooled by 2 along its disparity (or right-column) axis per level
(``avg_pool2d`` [1, 2], floor mode):

* the geometry encoding volume (the hourglass output), per pixel C = 8 channels over
  max_disp / 4 disparities, looked up at the current disparity d; kept in the
  hourglass's (B, D, H, W, C) layout, since a transposed copy of it would be the largest
  buffer of a full-resolution forward (2 GiB at Middlebury's 1984x2880, max_disp 768);
* the all-pairs correlation of the 1/4 descriptors (a plain dot product, not divided
  by sqrt(C) as in RAFT), per pixel over every right-image column, looked up at the
  match x - d.

At level i both are sampled at 2r+1 integer offsets around ``position / 2**i``
(linear interpolation, zeros outside, as the official ``grid_sample(...,
align_corners=True)``) and concatenated per level as [geometry (C * (2r+1), channel
major), correlation (2r+1)]: ``corr_levels * (C + 1) * (2r+1)`` features.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from selective_jax.parts.correlation import lookup_row, pool_pairs


class CombinedGeometryVolume(NamedTuple):
    """geometry[i]: (B, D / 2**i, H, W, C); correlation[i]: (B, H, W, W / 2**i).

    The IGEV family's cost volume; the refinement state is the (positive) disparity."""

    geometry: tuple[jax.Array, ...]
    correlation: tuple[jax.Array, ...]

    disparity_sign = 1.0  # disparity = sign * displacement

    def lookup(self, disp: jax.Array, radius: int) -> jax.Array:
        return lookup_geometry(self, disp, radius)

    def displacement(self, disp: jax.Array) -> jax.Array:
        return disp


def all_pairs_correlation(left: jax.Array, right: jax.Array) -> jax.Array:
    """Row-wise dot products of NHWC descriptors: (B, H, W, W), in at least float32."""
    real = jnp.promote_types(left.dtype, jnp.float32)
    return jnp.einsum(
        "bhwc,bhvc->bhwv", left.astype(real), right.astype(real), precision=jax.lax.Precision.HIGHEST
    )


def combined_geometry_volume(
    match_left: jax.Array, match_right: jax.Array, geo_volume: jax.Array, num_levels: int
) -> CombinedGeometryVolume:
    """Both pyramids. geo_volume is the hourglass output (B, D, H, W, C)."""
    real = jnp.promote_types(geo_volume.dtype, jnp.float32)
    geometry = [geo_volume.astype(real)]
    correlation = [all_pairs_correlation(match_left, match_right)]
    for _ in range(num_levels - 1):
        geometry.append(pool_pairs(geometry[-1], axis=1))
        correlation.append(pool_pairs(correlation[-1]))
    return CombinedGeometryVolume(tuple(geometry), tuple(correlation))


def lookup_disparity_axis(geometry: jax.Array, disp: jax.Array, radius: int) -> jax.Array:
    """:func:`~selective_jax.parts.correlation.lookup_row` along the disparity axis of a
    (B, D, H, W, C) volume: the C channels at ``disp + d`` for d in -radius..radius,
    linearly, zeros outside. disp (B, H, W) -> (B, H, W, C, 2r+1)."""
    length = geometry.shape[1]
    x0 = jnp.floor(disp)
    weight = (disp - x0)[..., None, None]
    offsets = jnp.arange(-radius, radius + 2, dtype=jnp.int32)[:, None, None]
    index = x0.astype(jnp.int32)[:, None] + offsets  # (B, 2r+2, H, W)
    inside = (index >= 0) & (index < length)
    values = jnp.take_along_axis(geometry, jnp.clip(index, 0, length - 1)[..., None], axis=1)
    values = jnp.moveaxis(jnp.where(inside[..., None], values, 0.0), 1, -1)  # (B, H, W, C, 2r+2)
    return values[..., :-1] * (1.0 - weight) + values[..., 1:] * weight


def lookup_geometry(volume: CombinedGeometryVolume, disp: jax.Array, radius: int) -> jax.Array:
    """Features at disparity ``disp`` (B, H, W): (B, H, W, levels * (C + 1) * (2r+1))."""
    batch, height, width = disp.shape
    match_x = jnp.arange(width, dtype=disp.dtype) - disp
    features = []
    for i, (geometry, correlation) in enumerate(zip(volume.geometry, volume.correlation)):
        scale = 2.0**i
        taps = lookup_disparity_axis(geometry, disp / scale, radius)
        features.append(taps.reshape(batch, height, width, -1))
        features.append(lookup_row(correlation, match_x / scale, radius))
    return jnp.concatenate(features, axis=-1)
