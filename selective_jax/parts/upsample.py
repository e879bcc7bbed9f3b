"""Learned upsampling of a low-resolution disparity: RAFT's convex upsampling and IGEV's
superpixel (context) upsampling.

Each full-resolution pixel is a convex combination (softmax weights predicted by the
update block's mask head) of the 3x3 low-resolution neighbourhood of its parent
pixel, with the disparity scaled by the upsampling factor.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def neighbourhood_3x3(x: jax.Array) -> jax.Array:
    """(B, H, W) -> (B, H, W, 9): zero-padded 3x3 neighbours in row-major order,
    the order of ``F.unfold(x, [3, 3], padding=1)``."""
    height, width = x.shape[1:3]
    padded = jnp.pad(x, ((0, 0), (1, 1), (1, 1)))
    return jnp.stack(
        [padded[:, i : i + height, j : j + width] for i in range(3) for j in range(3)], axis=-1
    )


def convex_upsample(disp: jax.Array, mask: jax.Array, factor: int) -> jax.Array:
    """disp (B, h, w), mask (B, h, w, 9 * factor**2) -> (B, h * factor, w * factor).

    The mask's channels are ordered (tap, row offset, column offset), as the official
    ``mask.view(N, 1, 9, factor, factor, H, W)``.
    """
    batch, height, width = disp.shape
    if mask.shape != (batch, height, width, 9 * factor**2):
        raise ValueError(
            f"upsampling mask has shape {mask.shape}, expected {(batch, height, width, 9 * factor**2)}"
        )
    dtype = jnp.promote_types(disp.dtype, jnp.float32)
    weights = jax.nn.softmax(
        mask.astype(dtype).reshape(batch, height, width, 9, factor, factor), axis=3
    )
    taps = neighbourhood_3x3(factor * disp.astype(dtype))
    up = jnp.sum(weights * taps[..., None, None], axis=3)  # (B, h, w, factor, factor)
    return up.transpose(0, 1, 3, 2, 4).reshape(batch, height * factor, width * factor)


def context_upsample(disp: jax.Array, weights: jax.Array, factor: int) -> jax.Array:
    """IGEV's ``context_upsample`` of a low-resolution disparity, scaled by ``factor``.

    disp (B, h, w), weights (B, factor*h, factor*w, 9) (softmax over the last axis) ->
    (B, factor*h, factor*w): each pixel is the weighted sum of the zero-padded 3x3
    neighbourhood (``F.unfold`` order) of its parent pixel (nearest upsampling of the
    unfolded taps).
    """
    batch, height, width = disp.shape
    if weights.shape != (batch, factor * height, factor * width, 9):
        raise ValueError(
            f"upsampling weights have shape {weights.shape}, expected "
            f"{(batch, factor * height, factor * width, 9)}"
        )
    taps = neighbourhood_3x3(factor * disp)  # (B, h, w, 9)
    weights = weights.reshape(batch, height, factor, width, factor, 9)
    up = jnp.sum(weights * taps[:, :, None, :, None, :], axis=-1)
    return up.reshape(batch, factor * height, factor * width)
