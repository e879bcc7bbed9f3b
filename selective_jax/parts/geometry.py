"""The combined geometry encoding volume (IGEV Sec. 3.3; official ``core/geometry.py``).

Two pyramids, each pooled by 2 along its last axis per level (``avg_pool2d`` [1, 2],
floor mode):

* the geometry encoding volume (the hourglass output), per pixel C = 8 channels over
  max_disp / 4 disparities, looked up at the current disparity d;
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

from selective_jax.parts.correlation import lookup_row, pool_last_axis


class CombinedGeometryVolume(NamedTuple):
    """geometry[i]: (B, H, W, C, D / 2**i); correlation[i]: (B, H, W, W / 2**i).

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
    geometry = [jnp.transpose(geo_volume.astype(real), (0, 2, 3, 4, 1))]
    correlation = [all_pairs_correlation(match_left, match_right)]
    for _ in range(num_levels - 1):
        geometry.append(pool_last_axis(geometry[-1]))
        correlation.append(pool_last_axis(correlation[-1]))
    return CombinedGeometryVolume(tuple(geometry), tuple(correlation))


def lookup_geometry(volume: CombinedGeometryVolume, disp: jax.Array, radius: int) -> jax.Array:
    """Features at disparity ``disp`` (B, H, W): (B, H, W, levels * (C + 1) * (2r+1))."""
    batch, height, width = disp.shape
    match_x = jnp.arange(width, dtype=disp.dtype) - disp
    features = []
    for i, (geometry, correlation) in enumerate(zip(volume.geometry, volume.correlation)):
        scale = 2.0**i
        taps = lookup_row(geometry, (disp / scale)[..., None], radius)  # (B, H, W, C, 2r+1)
        features.append(taps.reshape(batch, height, width, -1))
        features.append(lookup_row(correlation, match_x / scale, radius))
    return jnp.concatenate(features, axis=-1)
