"""The geometry encoding volume of IGEV-Stereo (IGEV Sec. 3.2), used by Selective-IGEV.

A group-wise correlation volume of the 1/4 descriptors (8 groups, max_disp / 4
disparities) is filtered by a 3D conv stem and feature-guided attention, then by a 3D
hourglass (three stride-2 3D conv stages, two transposed-conv stages with skip
aggregation, and feature attention from the left image's 1/8, 1/16 and 1/32
features at every scale). The result, the geometry encoding volume, gives the initial
disparity by a 3D classifier, a softmax over disparities and soft-argmin regression.

Volumes are NDHWC: (batch, disparity, height, width, channels).
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.parts.conv_blocks import BasicConv, FeatureAttention
from selective_jax.parts.layers import Dtype

GWC_GROUPS = 8


def group_correlation_volume(left: jax.Array, right: jax.Array, num_disparities: int, groups: int) -> jax.Array:
    """Official ``build_gwc_volume``: at disparity d, the mean over each group of
    channels of ``left(x) * right(x - d)``, zero where x < d.

    left, right (B, H, W, C) -> (B, num_disparities, H, W, groups), in at least float32.
    """
    if left.shape != right.shape:
        raise ValueError(f"descriptors differ in shape: {left.shape} vs {right.shape}")
    batch, height, width, channels = left.shape
    if channels % groups:
        raise ValueError(f"{channels} descriptor channels do not split into {groups} groups")
    real = jnp.promote_types(left.dtype, jnp.float32)
    shape = (batch, height, width, groups, channels // groups)
    left = left.astype(real).reshape(shape)
    right = right.astype(real).reshape(shape)
    # right(x - d), zero where x < d: one copy of right padded with D - 1 zero columns,
    # sliced per disparity in a loop, so that one shifted copy is alive at a time (XLA
    # materialises every slice of an unrolled version before the products: 26 GiB at
    # full Middlebury resolution). Nothing compares d with the width, which may be
    # symbolic (jax.export); remat keeps the slices out of the gradient's residuals.
    padded = jnp.pad(right, ((0, 0), (0, 0), (num_disparities - 1, 0), (0, 0), (0, 0)))

    @jax.checkpoint
    def plane(d: jax.Array) -> jax.Array:
        shifted = jax.lax.dynamic_slice_in_dim(padded, num_disparities - 1 - d, width, axis=2)
        return jnp.mean(left * shifted, axis=-1)

    return jnp.moveaxis(jax.lax.map(plane, jnp.arange(num_disparities)), 0, 1)


def disparity_regression(logits: jax.Array) -> jax.Array:
    """Softmax over disparities and its expectation: (B, D, H, W) -> (B, H, W)."""
    prob = jax.nn.softmax(logits, axis=1)
    values = jnp.arange(logits.shape[1], dtype=logits.dtype)
    return jnp.sum(prob * values[:, None, None], axis=1)


class Hourglass(nn.Module):
    """The official ``hourglass`` cost aggregation, ``in_channels`` = 8.

    Down: (2c, 1/8 features), (4c, 1/16), (6c, 1/32), each two 3x3x3 ``BasicConv``
    (the first stride 2) and a feature attention. Up: a 4x4x4 stride-2 transposed
    ``BasicConv`` concatenated with the skip, three ``BasicConv`` (1x1x1, 3x3x3,
    3x3x3) and a feature attention, twice; then a plain transposed conv to 8 channels
    (no norm, no activation). Every 3D batch norm is trained with batch statistics.
    ``conv3d_lowering``: how its 3D convolutions are computed (:func:`~selective_jax.parts.layers.conv3d`).
    """

    in_channels: int = 8
    dtype: Dtype = jnp.float32
    conv3d_lowering: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array, features: Sequence[jax.Array], train: bool = False) -> jax.Array:
        c = self.in_channels

        def conv3d(y, out, name, kernel=3, stride=1, deconv=False):
            return BasicConv(
                out, kernel_size=kernel, stride=stride, padding=kernel // 2 if not deconv else 1, norm="batch",
                deconv=deconv, ndim=3, dtype=self.dtype, conv3d_lowering=self.conv3d_lowering, name=name,
            )(y, train)

        def attend(y, feature, name):
            return FeatureAttention(y.shape[-1], self.dtype, name=name)(y, feature)

        def down(y, out, name):
            return conv3d(conv3d(y, out, f"{name}_0", stride=2), out, f"{name}_1")

        def aggregate(y, out, name):
            y = conv3d(y, out, f"{name}_0", kernel=1)
            return conv3d(conv3d(y, out, f"{name}_1"), out, f"{name}_2")

        conv1 = attend(down(x, 2 * c, "conv1"), features[1], "feature_att_8")
        conv2 = attend(down(conv1, 4 * c, "conv2"), features[2], "feature_att_16")
        conv3 = attend(down(conv2, 6 * c, "conv3"), features[3], "feature_att_32")

        up = conv3d(conv3, 4 * c, "conv3_up", kernel=4, stride=2, deconv=True)
        conv2 = aggregate(jnp.concatenate([up, conv2], axis=-1), 4 * c, "agg_0")
        conv2 = attend(conv2, features[2], "feature_att_up_16")

        up = conv3d(conv2, 2 * c, "conv2_up", kernel=4, stride=2, deconv=True)
        conv1 = aggregate(jnp.concatenate([up, conv1], axis=-1), 2 * c, "agg_1")
        conv1 = attend(conv1, features[1], "feature_att_up_8")

        # The official conv1_up builds a BatchNorm3d but applies neither it nor an activation.
        return BasicConv(
            8, kernel_size=4, stride=2, padding=1, norm="none", deconv=True, ndim=3, activation=False,
            dtype=self.dtype, conv3d_lowering=self.conv3d_lowering, name="conv1_up",
        )(conv1)
