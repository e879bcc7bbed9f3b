"""Selective-IGEV's feature network: MobileNetV2-100 and an upsampling path (IGEV Sec. 3.1).

The official ``Feature`` takes timm's ``mobilenetv2_100`` (ImageNet weights): its
stem (3x3 stride-2 conv, batch norm, ReLU6) and its first six stages of
inverted-residual blocks, grouped into five blocks that end at 1/2, 1/4, 1/8, 1/16
and 1/32 resolution. Three ``Conv2x`` steps with instance norm then upsample from
1/32 to 1/4, each concatenating the backbone feature of that scale, and a 3x3
instance-normalised conv finishes the 1/4 level. Outputs: 48 channels at 1/4, 64 at
1/8, 192 at 1/16 and 160 at 1/32.

timm's blocks, by the names of its state dict:

* depthwise-separable (stage 0): ``conv_dw`` 3x3 depthwise, ``bn1``, ReLU6,
  ``conv_pw`` 1x1, ``bn2`` (no activation);
* inverted residual: ``conv_pw`` 1x1 expansion, ``bn1``, ReLU6, ``conv_dw`` 3x3
  depthwise (carries the stride), ``bn2``, ReLU6, ``conv_pwl`` 1x1 projection,
  ``bn3`` (no activation);

both with an identity shortcut when the stride is 1 and the width is unchanged.
Convs are bias-free with symmetric padding ``kernel // 2`` (timm's default padding);
every batch norm is frozen (the official training calls ``freeze_bn()``).
"""

from __future__ import annotations

import re

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.parts.conv_blocks import BasicConv, Conv2x
from selective_jax.parts.layers import Dtype, conv, frozen_batch_norm

STEM_CHANNELS = 32

# timm's arch_def for mobilenetv2_100: (block kind, repeats, first stride, expansion, channels).
MOBILENETV2_100_STAGES = (
    ("ds", 1, 1, 1, 16),
    ("ir", 2, 2, 6, 24),
    ("ir", 3, 2, 6, 32),
    ("ir", 4, 2, 6, 64),
    ("ir", 3, 1, 6, 96),
    ("ir", 3, 2, 6, 160),
    ("ir", 1, 1, 6, 320),
)

# The official Feature slices timm's blocks at [1, 2, 3, 5, 6]: its block k holds these
# timm stages (stage 6, 320 channels, is not used).
FEATURE_GROUPS = ((0,), (1,), (2,), (3, 4), (5,))

# Keys of an ImageNet state dict that the feature network does not take: the last
# stage and the classification head.
_IMAGENET_ONLY = re.compile(r"(blocks\.6|conv_head|bn2|classifier)\.")


def relu6(x: jax.Array) -> jax.Array:
    return jnp.clip(x, 0, 6)


def depthwise_conv(channels: int, stride: int, *, dtype: Dtype, name: str) -> "DepthwiseConv3x3":
    """3x3 depthwise conv, padding 1, no bias (timm ``create_conv2d`` with groups=channels)."""
    return DepthwiseConv3x3(channels, stride, dtype, name=name)


class DepthwiseConv3x3(nn.Module):
    """A 3x3 depthwise conv, padding 1, no bias, with the parameter of Flax's grouped
    ``nn.Conv`` (``kernel`` (3, 3, 1, C)), computed as nine shifted products summed: one
    fused loop, where XLA:CPU's grouped convolution ran these at ~0.3 GFLOP/s (1.2 s of
    Selective-IGEV's 384x512 forward)."""

    channels: int
    stride: int = 1
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if x.shape[-1] != self.channels:
            raise ValueError(f"depthwise conv of {self.channels} channels got input of shape {x.shape}")
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (3, 3, 1, self.channels), jnp.float32)
        x, kernel = x.astype(self.dtype), kernel.astype(self.dtype)
        s = self.stride
        height, width = ((n + 2 - 3) // s + 1 for n in x.shape[1:3])
        padded = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
        total = None
        for a in range(3):
            for b in range(3):
                tap = padded[:, a:a + s * (height - 1) + 1:s, b:b + s * (width - 1) + 1:s] * kernel[a, b, 0]
                total = tap if total is None else total + tap
        return total


class DepthwiseSeparable(nn.Module):
    """timm ``DepthwiseSeparableConv`` as in mobilenetv2_100's first stage."""

    features: int
    stride: int = 1
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        y = depthwise_conv(x.shape[-1], self.stride, dtype=self.dtype, name="conv_dw")(x)
        y = relu6(frozen_batch_norm(dtype=self.dtype, name="bn1")(y))
        y = conv(self.features, kernel_size=1, padding=0, use_bias=False, dtype=self.dtype, name="conv_pw")(y)
        y = frozen_batch_norm(dtype=self.dtype, name="bn2")(y)
        return x + y if self.stride == 1 and x.shape[-1] == self.features else y


class InvertedResidual(nn.Module):
    """timm ``InvertedResidual`` (MobileNetV2's block, no squeeze-excitation)."""

    features: int
    stride: int = 1
    expansion: int = 6
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        mid = x.shape[-1] * self.expansion
        y = conv(mid, kernel_size=1, padding=0, use_bias=False, dtype=self.dtype, name="conv_pw")(x)
        y = relu6(frozen_batch_norm(dtype=self.dtype, name="bn1")(y))
        y = depthwise_conv(mid, self.stride, dtype=self.dtype, name="conv_dw")(y)
        y = relu6(frozen_batch_norm(dtype=self.dtype, name="bn2")(y))
        y = conv(self.features, kernel_size=1, padding=0, use_bias=False, dtype=self.dtype, name="conv_pwl")(y)
        y = frozen_batch_norm(dtype=self.dtype, name="bn3")(y)
        return x + y if self.stride == 1 and x.shape[-1] == self.features else y


def feature_position(stage: int) -> tuple[int, int] | None:
    """(official block, position in it) of timm's stage, or None for stage 6."""
    for group, stages in enumerate(FEATURE_GROUPS):
        if stage in stages:
            return group, stages.index(stage)
    return None


def official_block_name(stage: int, index: int) -> str:
    """Flax name of timm's ``blocks.<stage>.<index>`` in the official Feature:
    ``block<block>.<position>.<index>`` with the digits joined by '_'."""
    group, position = feature_position(stage)
    return f"block{group}_{position}_{index}"


def timm_key_to_official(key: str) -> str | None:
    """An ImageNet ``mobilenetv2_100`` key (timm names) -> the official Selective-IGEV key.

    ``conv_stem.weight`` -> ``feature.conv_stem.weight``; ``blocks.4.1.conv_pw.weight``
    -> ``feature.block3.1.1.conv_pw.weight``. None for keys the official feature
    network does not take (stage 6 and the classification head). Other keys are
    prefixed unchanged, so that the loader reports them as unexpected.
    """
    if _IMAGENET_ONLY.match(key):
        return None
    match = re.fullmatch(r"blocks\.(\d+)\.(\d+)\.(.+)", key)
    position = feature_position(int(match[1])) if match else None
    if position is None:
        return f"feature.{key}"
    return f"feature.block{position[0]}.{position[1]}.{match[2]}.{match[3]}"


def is_backbone_module(name: str) -> bool:
    """Whether a child of the feature network comes from MobileNetV2 (and from an
    ImageNet checkpoint) rather than from IGEV's upsampling path."""
    return name in ("conv_stem", "bn1") or re.fullmatch(r"block\d+_\d+_\d+", name) is not None


class FeatureNetwork(nn.Module):
    """The official ``Feature``: features at 1/4, 1/8, 1/16 and 1/32 (48, 64, 192 and
    160 channels). Module names follow the official keys."""

    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> list[jax.Array]:
        x = conv(STEM_CHANNELS, kernel_size=3, stride=2, padding=1, use_bias=False, dtype=self.dtype, name="conv_stem")(x)
        x = relu6(frozen_batch_norm(dtype=self.dtype, name="bn1")(x))
        scales = []
        for stages in FEATURE_GROUPS:
            for stage in stages:
                kind, repeats, stride, expansion, features = MOBILENETV2_100_STAGES[stage]
                for index in range(repeats):
                    block_stride = stride if index == 0 else 1
                    name = official_block_name(stage, index)
                    if kind == "ds":
                        x = DepthwiseSeparable(features, block_stride, self.dtype, name=name)(x)
                    else:
                        x = InvertedResidual(features, block_stride, expansion, self.dtype, name=name)(x)
            scales.append(x)
        _, x4, x8, x16, x32 = scales
        x16 = Conv2x(x16.shape[-1], "instance", self.dtype, name="deconv32_16")(x32, x16)
        x8 = Conv2x(x8.shape[-1], "instance", self.dtype, name="deconv16_8")(x16, x8)
        x4 = Conv2x(x4.shape[-1], "instance", self.dtype, name="deconv8_4")(x8, x4)
        x4 = BasicConv(x4.shape[-1], kernel_size=3, padding=1, norm="instance", dtype=self.dtype, name="conv4")(x4)
        return [x4, x8, x16, x32]
