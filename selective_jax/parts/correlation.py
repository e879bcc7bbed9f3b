"""All-pairs 1D correlation pyramid and its lookup (paper Sec. 3.2, Eq. 2).

Rectified stereo matches along rows only, so the volume is (B, H, W1, W2): every
left pixel against every right pixel of its row. The pyramid average-pools the last
axis (kernel 2, stride 2, as ``F.avg_pool2d(corr, [1, 2], stride=[1, 2])``), and
the lookup takes 2r+1 taps around the current match at every level with linear
interpolation and zeros outside the row, which is what the official
``grid_sample(..., align_corners=True)`` on a one-row image computes.

:class:`OnTheFlyMatches` computes the same looked-up values without storing the volume
(RAFT-Stereo's ``alt`` correlation): the correlation is linear in the right features, so
pooling the volume along its last axis is correlating with right features pooled along
the width, and each tap is a dot product with the right features sampled at the match.
Memory falls from O(H W^2) to O(H W C); each iteration computes 2r+2 dot products of
C channels per level and pixel instead of gathering them.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


def correlation_volume(fmap1: jax.Array, fmap2: jax.Array) -> jax.Array:
    """Row-wise all-pairs correlation of NHWC features, divided by sqrt(C), in float32."""
    if fmap1.shape != fmap2.shape:
        raise ValueError(f"feature maps differ in shape: {fmap1.shape} vs {fmap2.shape}")
    dtype = jnp.promote_types(fmap1.dtype, jnp.float32)
    fmap1 = fmap1.astype(dtype)
    fmap2 = fmap2.astype(dtype)
    corr = jnp.einsum(
        "bhwc,bhvc->bhwv", fmap1, fmap2, precision=jax.lax.Precision.HIGHEST
    )
    return corr / jnp.sqrt(jnp.asarray(fmap1.shape[-1], dtype))


def pool_pairs(volume: jax.Array, axis: int = -1) -> jax.Array:
    """Average pairs along ``axis``, dropping an odd last element (floor mode)."""
    axis = axis % volume.ndim
    length = volume.shape[axis] // 2
    if length == 0:
        raise ValueError(
            "the correlation pyramid ran out of width: use fewer corr_levels or wider images"
        )
    pairs = jax.lax.slice_in_dim(volume, 0, 2 * length, axis=axis)
    pairs = pairs.reshape(*volume.shape[:axis], length, 2, *volume.shape[axis + 1:])
    return pairs.mean(axis=axis + 1)


def correlation_pyramid(volume: jax.Array, num_levels: int) -> tuple[jax.Array, ...]:
    """``num_levels`` volumes, each half as wide in the last axis as the one before."""
    levels = [volume]
    for _ in range(num_levels - 1):
        levels.append(pool_pairs(levels[-1]))
    return tuple(levels)


def lookup_row(volume: jax.Array, x: jax.Array, radius: int) -> jax.Array:
    """Sample ``volume[..., x + d]`` for d in -radius..radius, linearly, zeros outside.

    volume: (B, H, W, V); x: (B, H, W) positions in the last axis. Returns
    (B, H, W, 2*radius + 1). The taps are integer offsets, so all share one
    interpolation weight: one gather of 2*radius + 2 neighbours serves every tap.
    """
    length = volume.shape[-1]
    x0 = jnp.floor(x)
    weight = (x - x0)[..., None]
    index = x0.astype(jnp.int32)[..., None] + jnp.arange(-radius, radius + 2, dtype=jnp.int32)
    inside = (index >= 0) & (index < length)
    values = jnp.take_along_axis(volume, jnp.clip(index, 0, length - 1), axis=-1)
    values = jnp.where(inside, values, 0.0)
    return values[..., :-1] * (1.0 - weight) + values[..., 1:] * weight


def lookup_pooled_row(volume: jax.Array, x: jax.Array, radius: int, level: int) -> jax.Array:
    """:func:`lookup_row` of :func:`correlation_pyramid`'s ``level`` (V // 2**level
    entries, each ``level`` rounds of :func:`pool_pairs` over 2**level consecutive entries
    of level 0) from level 0 ``volume``, pooling only the entries under each looked-up tap:
    the stored level's values bit for bit. x is in the level's units."""
    factor = 2**level
    length = volume.shape[-1] // factor
    x0 = jnp.floor(x)
    weight = (x - x0)[..., None]
    index = x0.astype(jnp.int32)[..., None] + jnp.arange(-radius, radius + 2, dtype=jnp.int32)
    inside = (index >= 0) & (index < length)
    entries = jnp.clip(index, 0, length - 1)[..., None] * factor + jnp.arange(factor, dtype=jnp.int32)
    values = jnp.take_along_axis(volume, entries.reshape(*index.shape[:-1], -1), axis=-1).reshape(entries.shape)
    for _ in range(level):
        values = pool_pairs(values)
    values = jnp.where(inside, values[..., 0], 0.0)
    return values[..., :-1] * (1.0 - weight) + values[..., 1:] * weight


def lookup_pyramid(pyramid: tuple[jax.Array, ...], x: jax.Array, radius: int) -> jax.Array:
    """Taps of every level at ``x / 2**level``, concatenated level by level."""
    return jnp.concatenate(
        [lookup_row(level, x / 2**i, radius) for i, level in enumerate(pyramid)], axis=-1
    )


class MatchPyramid(NamedTuple):
    """The RAFT family's cost volume: the pyramid of :func:`correlation_pyramid`,
    looked up at the match x-coordinate in the right image. The refinement state is
    that coordinate, ``coords1 = coords0 - disparity`` (the official convention: the
    displacement ``coords1 - coords0`` is the negative disparity)."""

    levels: tuple[jax.Array, ...]
    coords0: jax.Array  # (B, H, W) pixel x-coordinates

    disparity_sign = -1.0  # disparity = sign * displacement

    def lookup(self, coords1: jax.Array, radius: int) -> jax.Array:
        return lookup_pyramid(self.levels, coords1, radius)

    def displacement(self, coords1: jax.Array) -> jax.Array:
        return coords1 - self.coords0


def pool_width(features: jax.Array) -> jax.Array:
    """Average pairs of columns of NHWC features, dropping an odd last one (the
    official ``F.avg_pool2d(fmap2, [1, 2], stride=[1, 2])``)."""
    width = features.shape[2] // 2
    if width == 0:
        raise ValueError("the correlation pyramid ran out of width: use fewer corr_levels or wider images")
    return features[:, :, : 2 * width].reshape(*features.shape[:2], width, 2, features.shape[3]).mean(axis=3)


def _sample_dot(fmap1: jax.Array, fmap2: jax.Array, index: jax.Array) -> jax.Array:
    """fmap1 (B, H, W, C) dotted with fmap2's column ``index`` (B, H, W) of the same row,
    zero for columns outside the row."""
    length = fmap2.shape[2]
    inside = (index >= 0) & (index < length)
    gathered = jnp.take_along_axis(fmap2, jnp.clip(index, 0, length - 1)[..., None], axis=2)
    return jnp.where(inside, jnp.einsum("bhwc,bhwc->bhw", fmap1, gathered, precision=jax.lax.Precision.HIGHEST), 0.0)


def _neighbour_dots(fmap1: jax.Array, fmap2: jax.Array, first: jax.Array, count: int) -> jax.Array:
    """(B, H, W, count): dot products with columns ``first``, ``first + 1``, ...; a map
    over the neighbours keeps one gathered feature map alive at a time."""
    dots = jax.lax.map(lambda k: _sample_dot(fmap1, fmap2, first + k), jnp.arange(count, dtype=jnp.int32))
    return jnp.moveaxis(dots, 0, -1)


class OnTheFlyMatches(NamedTuple):
    """:class:`MatchPyramid`'s lookups computed on the fly from the features (RAFT-Stereo's
    ``corr_implementation alt``; module docstring): ``fmap1`` and the right features
    pooled per level, float32, the match coordinate as state."""

    fmap1: jax.Array  # (B, H, W, C), already divided by sqrt(C)
    fmap2_levels: tuple[jax.Array, ...]
    coords0: jax.Array

    disparity_sign = -1.0

    @classmethod
    def build(cls, fmap1: jax.Array, fmap2: jax.Array, num_levels: int, coords0: jax.Array) -> "OnTheFlyMatches":
        dtype = jnp.promote_types(fmap1.dtype, jnp.float32)
        fmap1, fmap2 = fmap1.astype(dtype), fmap2.astype(dtype)
        levels = [fmap2]
        for _ in range(num_levels - 1):
            levels.append(pool_width(levels[-1]))
        return cls(fmap1 / jnp.sqrt(jnp.asarray(fmap1.shape[-1], dtype)), tuple(levels), coords0)

    def lookup(self, coords1: jax.Array, radius: int) -> jax.Array:
        taps = []
        for level, fmap2 in enumerate(self.fmap2_levels):
            x = coords1 / 2**level
            x0 = jnp.floor(x)
            weight = (x - x0)[..., None]
            values = _neighbour_dots(self.fmap1, fmap2, x0.astype(jnp.int32) - radius, 2 * radius + 2)
            taps.append(values[..., :-1] * (1.0 - weight) + values[..., 1:] * weight)
        return jnp.concatenate(taps, axis=-1)

    def displacement(self, coords1: jax.Array) -> jax.Array:
        return coords1 - self.coords0
