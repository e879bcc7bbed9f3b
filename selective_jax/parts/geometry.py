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

A large geometry volume (:func:`~selective_jax.parts.layers.is_large_map`: at full
resolution, not at training or KITTI sizes) keeps only level 0 of both pyramids: a coarser
level's looked-up entries are pooled from level 0's entries under them, by the same pairs
in the same order, so the features are the stored pyramids' bit for bit (each lookup
gathers 2**i entries per tap at level i instead of one; at Middlebury's 1984x2880 the
correlation's levels 1-3 would take 0.84 GiB). And the correlation is then
computed after the geometry volume (:func:`~selective_jax.parts.layers.after`), not while
the group-wise volume and the first 3D conv's output, 2 GiB each at Middlebury's
1984x2880 (max_disp 768), are alive beside each other. XLA's plan of that forward: 7.38 -> 6.31 GiB with both (7.22 with only
the first, 7.34 with only the second: its buffers are placed by size, and a volume alive
across the 2 GiB pair sits above both for the rest of the forward).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from selective_jax.parts.correlation import lookup_pooled_row, lookup_row, pool_pairs
from selective_jax.parts.layers import after, is_large_map


class CombinedGeometryVolume(NamedTuple):
    """geometry[i]: (B, D / 2**i, H, W, C); correlation[i]: (B, H, W, W / 2**i). A level
    that is None (a large volume's above level 0) is pooled from level 0 at the
    looked-up taps.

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
    """Both pyramids (a large geometry volume: their level 0 only, the correlation
    computed after it). geo_volume is the hourglass output (B, D, H, W, C)."""
    real = jnp.promote_types(geo_volume.dtype, jnp.float32)
    geometry = [geo_volume.astype(real)]
    large = is_large_map(geometry[0])
    if large:
        match_left, match_right = after(match_left, geo_volume), after(match_right, geo_volume)
    correlation = [all_pairs_correlation(match_left, match_right)]
    for level in range(1, num_levels):
        if geo_volume.shape[1] < 2**level:
            raise ValueError("the geometry pyramid ran out of disparities: use fewer corr_levels or a larger max_disp")
        if match_right.shape[2] < 2**level:
            raise ValueError("the correlation pyramid ran out of width: use fewer corr_levels or wider images")
        geometry.append(None if large else pool_pairs(geometry[-1], axis=1))
        correlation.append(None if large else pool_pairs(correlation[-1]))
    return CombinedGeometryVolume(tuple(geometry), tuple(correlation))


def lookup_disparity_axis(geometry: jax.Array, disp: jax.Array, radius: int) -> jax.Array:
    """:func:`~selective_jax.parts.correlation.lookup_row` along the disparity axis of a
    (B, D, H, W, C) volume: the C channels at ``disp + d`` for d in -radius..radius,
    linearly, zeros outside. disp (B, H, W) -> (B, H, W, C, 2r+1)."""
    length = geometry.shape[1]
    offsets = jnp.arange(-radius, radius + 2, dtype=jnp.int32)[:, None, None]
    index = jnp.floor(disp).astype(jnp.int32)[:, None] + offsets  # (B, 2r+2, H, W)
    inside = (index >= 0) & (index < length)
    values = jnp.take_along_axis(geometry, jnp.clip(index, 0, length - 1)[..., None], axis=1)
    values = jnp.moveaxis(jnp.where(inside[..., None], values, 0.0), 1, -1)  # (B, H, W, C, 2r+2)
    return _between_taps(values, disp)


def _between_taps(values: jax.Array, disp: jax.Array) -> jax.Array:
    """The entries at ``floor(disp) - r .. floor(disp) + r + 1`` (last axis, 2r+2) ->
    linearly at ``disp + d`` for d in -r..r (2r+1)."""
    weight = (disp - jnp.floor(disp))[..., None, None]
    return values[..., :-1] * (1.0 - weight) + values[..., 1:] * weight


def lookup_pooled_disparity_axis(geometry: jax.Array, disp: jax.Array, radius: int, level: int) -> jax.Array:
    """:func:`lookup_disparity_axis` of the pyramid's ``level`` (D // 2**level entries,
    each ``level`` rounds of :func:`pool_pairs` over 2**level consecutive entries of level
    0) from level 0 ``geometry``, pooling only the entries under each looked-up tap. disp
    is in the level's units. A map over the 2r+2 taps gathers one tap's entries at a time."""
    factor = 2**level
    length = geometry.shape[1] // factor
    first = jnp.floor(disp).astype(jnp.int32) - radius
    under = jnp.arange(factor, dtype=jnp.int32)[:, None, None]

    def tap(offset: jax.Array) -> jax.Array:
        index = first + offset
        inside = (index >= 0) & (index < length)
        entries = jnp.clip(index, 0, length - 1)[:, None] * factor + under  # (B, 2**level, H, W)
        values = jnp.take_along_axis(geometry, entries[..., None], axis=1)
        for _ in range(level):
            values = pool_pairs(values, axis=1)
        return jnp.where(inside[..., None], values[:, 0], 0.0)  # (B, H, W, C)

    values = jnp.moveaxis(jax.lax.map(tap, jnp.arange(2 * radius + 2, dtype=jnp.int32)), 0, -1)
    return _between_taps(values, disp)


def lookup_geometry(volume: CombinedGeometryVolume, disp: jax.Array, radius: int) -> jax.Array:
    """Features at disparity ``disp`` (B, H, W): (B, H, W, levels * (C + 1) * (2r+1))."""
    batch, height, width = disp.shape
    match_x = jnp.arange(width, dtype=disp.dtype) - disp
    features = []
    for i, (geometry, correlation) in enumerate(zip(volume.geometry, volume.correlation)):
        scale = 2.0**i
        if geometry is not None:
            taps = lookup_disparity_axis(geometry, disp / scale, radius)
        else:
            taps = lookup_pooled_disparity_axis(volume.geometry[0], disp / scale, radius, i)
        features.append(taps.reshape(batch, height, width, -1))
        if correlation is not None:
            features.append(lookup_row(correlation, match_x / scale, radius))
        else:
            features.append(lookup_pooled_row(volume.correlation[0], match_x / scale, radius, i))
    return jnp.concatenate(features, axis=-1)
