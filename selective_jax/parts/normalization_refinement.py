"""DLNR's normalization refinement (official ``NormalizationRefinement``, CVPR 2023 Sec. 3.4):
a full-resolution hourglass that corrects the final disparity from the photometric
error of the right image warped by it.

The disparity is normalised to a width of 1024 px (``d * 1024 / W``), the right image
warped to the left view, and the hourglass (stride-2 convs to 1/16, transposed convs
back, twice, with skips; batch norm frozen as in the official training, ReLU) predicts
a residual: ``refined = leaky_relu(d * 1024 / W + residual) * W / 1024``.

Reproduced as released, in the port's positive-disparity convention:

* the module's output, a whole disparity, is *added* to its input by the official
  forward (``disp + refine(disp)``), so the refined prediction is about twice the input
  unless the network learnt otherwise; :func:`refine_disparity` does the same;
* its warp normalises the sampling grid by ``W - 1`` and ``H - 1`` but samples with
  ``align_corners=False`` (border padding), so it reads pixel ``x * W / (W - 1) - 0.5``
  and row ``y * H / (H - 1) - 0.5`` rather than ``x`` and ``y``: the warped image is also
  resampled slightly in both axes (:func:`warp_right_to_left`).

Sizes must divide by 16.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.parts.conv_blocks import BasicConv
from selective_jax.parts.layers import Dtype, conv, frozen_batch_norm

NORMALIZED_WIDTH = 1024.0
STEM_SLOPE = 0.2  # the stems' nn.LeakyReLU(0.2)
OUTPUT_SLOPE = 0.01  # F.leaky_relu's default, on the refined disparity
SIZE_MULTIPLE = 16
WIDTHS = (32, 48, 64, 96, 128)  # channels at 1, 1/2, .., 1/16


def _bilinear_border(image: jax.Array, x: jax.Array, y: jax.Array) -> jax.Array:
    """``grid_sample(bilinear, padding_mode='border')`` at pixel coordinates: image
    (B, H, W, C), x and y (B, H, W), clamped to the image, then interpolated."""
    height, width = image.shape[1:3]
    x = jnp.clip(x, 0.0, width - 1.0)
    y = jnp.clip(y, 0.0, height - 1.0)
    x0, y0 = jnp.floor(x), jnp.floor(y)
    wx, wy = (x - x0)[..., None], (y - y0)[..., None]
    x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)
    x1, y1 = jnp.minimum(x0 + 1, width - 1), jnp.minimum(y0 + 1, height - 1)
    batch = jnp.arange(image.shape[0])[:, None, None]

    def at(yy, xx):
        return image[batch, yy, xx]

    top = at(y0, x0) * (1 - wx) + at(y0, x1) * wx
    bottom = at(y1, x0) * (1 - wx) + at(y1, x1) * wx
    return top * (1 - wy) + bottom * wy


def warp_right_to_left(right: jax.Array, disp: jax.Array) -> jax.Array:
    """The official ``disp_warp``: the right image (B, H, W, C) sampled at x - disp
    (disp (B, H, W), positive), with its grid normalisation (module docstring)."""
    height, width = right.shape[1:3]
    dtype = jnp.promote_types(disp.dtype, jnp.float32)
    x = jnp.arange(width, dtype=dtype)[None, None, :] - disp.astype(dtype)
    y = jnp.broadcast_to(jnp.arange(height, dtype=dtype)[None, :, None], x.shape)

    def resample(coord, size):
        # normalised by size - 1 (align_corners=True), unnormalised as align_corners=False
        grid = 2 * (coord / (size - 1)) - 1
        return ((grid + 1) * size - 1) / 2

    return _bilinear_border(right.astype(dtype), resample(x, width), resample(y, height))


def _basic_conv(features: int, dtype: Dtype, name: str, **kwargs) -> BasicConv:
    # The refinement's BasicConv uses ReLU: a leaky ReLU of slope 0.
    return BasicConv(features, norm="batch", negative_slope=0.0, dtype=dtype, name=name, **kwargs)


class SkipMerge(nn.Module):
    """Official ``Conv2x`` as the refinement uses it: a stride-2 conv (3x3) or transposed
    conv (4x4) to ``features``, concatenated with the skip input, and a 3x3 conv."""

    features: int
    deconv: bool = False
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, skip: jax.Array) -> jax.Array:
        x = _basic_conv(
            self.features, self.dtype, "conv1", kernel_size=4 if self.deconv else 3, stride=2, padding=1,
            deconv=self.deconv,
        )(x)
        if x.shape != skip.shape:
            raise ValueError(f"refinement skip shapes differ: {x.shape} vs {skip.shape} (sizes must divide by 16)")
        return _basic_conv(self.features, self.dtype, "conv2", kernel_size=3, padding=1)(jnp.concatenate([x, skip], -1))


class NormalizationRefinement(nn.Module):
    """The refinement network (module docstring). ``__call__(disp, left, right)``:
    disp (B, H, W) positive at full resolution, images in [-1, 1]; returns the refined
    disparity (B, H, W), which the official forward adds to ``disp``."""

    dtype: Dtype = jnp.float32

    def stem(self, x: jax.Array, name: str) -> jax.Array:
        """Official ``conv2d``: a bias-free 3x3 conv, frozen batch norm, LeakyReLU(0.2)
        (``<name>_0``, ``<name>_1``)."""
        x = conv(16, kernel_size=3, padding=1, use_bias=False, dtype=self.dtype, name=f"{name}_0")(x.astype(self.dtype))
        return nn.leaky_relu(frozen_batch_norm(dtype=self.dtype, name=f"{name}_1")(x), STEM_SLOPE)

    @nn.compact
    def __call__(self, disp: jax.Array, left: jax.Array, right: jax.Array) -> jax.Array:
        width = disp.shape[-1]
        real = jnp.promote_types(disp.dtype, jnp.float32)
        disp = disp.astype(real)
        error = warp_right_to_left(right, disp) - left.astype(real)
        normalized = disp * (NORMALIZED_WIDTH / width)
        x = jnp.concatenate(
            [self.stem(jnp.concatenate([error, left.astype(real)], -1), "conv1"), self.stem(normalized[..., None], "conv2")],
            axis=-1,
        )
        x = _basic_conv(32, self.dtype, "conv_start", kernel_size=3, padding=2, dilation=2)(x)
        # An hourglass to 1/16 and back, down again and up again; each level's skip is
        # the last map computed at that level (official rem0..rem4).
        skips = [x]
        for level, dilation in zip(range(1, 5), (1, 1, 2, 2)):
            x = _basic_conv(
                WIDTHS[level], self.dtype, f"conv{level}a", kernel_size=3, stride=2, padding=dilation, dilation=dilation
            )(x)
            skips.append(x)
        for level in reversed(range(4)):
            x = skips[level] = SkipMerge(WIDTHS[level], True, self.dtype, name=f"deconv{level + 1}a")(x, skips[level])
        for level in range(1, 5):
            x = SkipMerge(WIDTHS[level], False, self.dtype, name=f"conv{level}b")(x, skips[level])
            skips[level] = x
        for level in reversed(range(4)):
            x = SkipMerge(WIDTHS[level], True, self.dtype, name=f"deconv{level + 1}b")(x, skips[level])
        residual = conv(1, kernel_size=3, padding=1, dtype=self.dtype, name="final_conv")(x)[..., 0].astype(real)
        refined = nn.leaky_relu(normalized + residual, OUTPUT_SLOPE)
        return refined * (width / NORMALIZED_WIDTH)
