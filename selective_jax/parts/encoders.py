"""Residual feature and context networks of the RAFT family (paper Sec. 3.1).

Both are RAFT-Stereo's residual encoders (``BasicEncoder``, ``MultiBasicEncoder``): a
7x7 stem, three stages of two residual blocks (64, 96, 128 channels) and, for the context
network, two more stages that give the 1/8 and 1/16 levels. IGEV-Stereo's and
Selective-IGEV's context networks are the same. Module names follow the official ``state_dict`` keys with
list indices joined by '_' (``layer1.0.conv1`` -> ``layer1_0/conv1``).
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.parts.layers import Dtype, conv, frozen_batch_norm, group_norm, instance_norm, map_rows

# Group norm as the official: groups of 8 channels in residual blocks, 8 groups in the stem.
CHANNELS_PER_GROUP = 8
STEM_GROUPS = 8


def _normalize(module: nn.Module, norm: str, name: str, x: jax.Array, groups: int, relu: bool = False) -> jax.Array:
    """The block's norm, then a ReLU if ``relu`` (in the norm's pass where it has one)."""
    if norm == "instance":
        return instance_norm(x, relu=relu)
    if norm == "batch":
        return frozen_batch_norm(dtype=module.dtype, name=name)(x, relu=relu)
    if norm == "group":
        x = group_norm(groups, dtype=module.dtype, name=name)(x)
    elif norm != "none":
        raise ValueError(f"unknown norm {norm!r}")
    return nn.relu(x) if relu else x


class ResidualBlock(nn.Module):
    """Two 3x3 convs with norm and ReLU, and a 1x1 projection shortcut when the
    stride or the width changes (official ``ResidualBlock``)."""

    features: int
    norm: str = "instance"
    stride: int = 1
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        groups = self.features // CHANNELS_PER_GROUP
        y = conv(self.features, kernel_size=3, stride=self.stride, padding=1, dtype=self.dtype, name="conv1")(x)
        y = _normalize(self, self.norm, "norm1", y, groups, relu=True)
        y = conv(self.features, kernel_size=3, padding=1, dtype=self.dtype, name="conv2")(y)
        y = _normalize(self, self.norm, "norm2", y, groups, relu=True)
        if self.stride != 1 or x.shape[-1] != self.features:
            x = conv(self.features, kernel_size=1, stride=self.stride, padding=0, dtype=self.dtype, name="downsample_0")(x)
            x = _normalize(self, self.norm, "norm3", x, groups)
        return map_rows(lambda y, x: nn.relu(x + y), y, x)


class _ResidualTrunk(nn.Module):
    """Stem and the three residual stages shared by both encoders (1/2**n_downsample).

    ``widths`` are the stages' channels, the official (64, 96, 128) by default.
    """

    norm: str
    n_downsample: int
    dtype: Dtype
    widths: Sequence[int]

    def stem_and_stages(self, x: jax.Array) -> jax.Array:
        ds = self.n_downsample
        w1, w2, w3 = self.widths
        x = conv(w1, kernel_size=7, stride=1 + (ds > 2), padding=3, dtype=self.dtype, name="conv1")(x)
        x = _normalize(self, self.norm, "norm1", x, STEM_GROUPS, relu=True)
        x = self.stage(x, "layer1", w1, 1)
        x = self.stage(x, "layer2", w2, 1 + (ds > 1))
        return self.stage(x, "layer3", w3, 1 + (ds > 0))

    def stage(self, x: jax.Array, name: str, features: int, stride: int) -> jax.Array:
        x = ResidualBlock(features, self.norm, stride, self.dtype, name=f"{name}_0")(x)
        return ResidualBlock(features, self.norm, 1, self.dtype, name=f"{name}_1")(x)


class FeatureEncoder(_ResidualTrunk):
    """The feature network (official ``BasicEncoder``): instance norm, 256-d at 1/4."""

    output_dim: int = 256
    norm: str = "instance"
    n_downsample: int = 2
    dtype: Dtype = jnp.float32
    widths: Sequence[int] = (64, 96, 128)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = self.stem_and_stages(x)
        return conv(self.output_dim, kernel_size=1, padding=0, dtype=self.dtype, name="conv2")(x)


class ContextEncoder(_ResidualTrunk):
    """The context network (official ``MultiBasicEncoder``), batch norm.

    Returns, for each of ``num_levels`` levels (1/4, 1/8, 1/16 with n_downsample 2),
    one map per entry of ``output_dims``: ``output_dims[k][level]`` channels. In the
    official code entry 0 is the hidden state and entry 1 the context.
    """

    output_dims: Sequence[Sequence[int]] = ((128, 128, 128), (128, 128, 128))
    norm: str = "batch"
    n_downsample: int = 2
    num_levels: int = 3
    dtype: Dtype = jnp.float32
    widths: Sequence[int] = (64, 96, 128)

    @nn.compact
    def __call__(
        self, x: jax.Array, context_batch: int | None = None
    ) -> tuple[list[list[jax.Array]], jax.Array]:
        trunk = self.stem_and_stages(x)
        x = trunk if context_batch is None else trunk[:context_batch]
        # The official heads are named by the levels of RAFT-Stereo's n_downsample=3.
        levels = [self.heads(x, "outputs08", 0)]
        if self.num_levels >= 2:
            x = self.stage(x, "layer4", self.widths[-1], 2)
            levels.append(self.heads(x, "outputs16", 1))
        if self.num_levels >= 3:
            x = self.stage(x, "layer5", self.widths[-1], 2)
            levels.append(self.heads(x, "outputs32", 2))
        return levels, trunk

    def heads(self, x: jax.Array, name: str, level: int) -> list[jax.Array]:
        outputs = []
        for k, dims in enumerate(self.output_dims):
            features = dims[len(dims) - 1 - level]
            if level < 2:
                y = ResidualBlock(self.widths[-1], self.norm, 1, self.dtype, name=f"{name}_{k}_0")(x)
                outputs.append(conv(features, kernel_size=3, padding=1, dtype=self.dtype, name=f"{name}_{k}_1")(y))
            else:
                outputs.append(conv(features, kernel_size=3, padding=1, dtype=self.dtype, name=f"{name}_{k}")(x))
        return outputs
