"""The Selective Recurrent Unit and the multi-level update block (paper Sec. 3.4).

An SRU runs two ConvGRUs on the same input, one with a small kernel (high-frequency
detail: edges, thin objects) and one with a large kernel (smooth regions), and
fuses them with the CSA attention map A (Eq. 5):

    h = A * h_small + (1 - A) * h_large.

Unlike RAFT-Stereo, the context is concatenated into the GRU input x rather than
split into per-gate biases. The multi-level block (Fig. 3) updates the 1/16, 1/8 and
1/4 levels in that order, passing hidden states between adjacent levels.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.layers import Dtype, avg_pool, conv, resize_bilinear_align_corners


class ConvGRU(nn.Module):
    """A convolutional GRU (Eq. 4); all three gates share one kernel size."""

    hidden_dim: int
    kernel_size: int = 3
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, h: jax.Array, x: jax.Array) -> jax.Array:
        def gate(name):
            return conv(self.hidden_dim, self.kernel_size, dtype=self.dtype, name=name)

        hx = jnp.concatenate([h, x], axis=-1)
        z = nn.sigmoid(gate("convz")(hx))
        r = nn.sigmoid(gate("convr")(hx))
        q = jnp.tanh(gate("convq")(jnp.concatenate([r * h, x], axis=-1)))
        return (1 - z) * h + z * q


class SelectiveConvGRU(nn.Module):
    """The SRU (Eq. 5): small- and large-kernel GRUs fused by the attention map."""

    hidden_dim: int
    small_kernel_size: int = 1
    large_kernel_size: int = 3
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, attention: jax.Array, h: jax.Array, *inputs: jax.Array) -> jax.Array:
        x = jnp.concatenate(inputs, axis=-1)
        small = ConvGRU(self.hidden_dim, self.small_kernel_size, self.dtype, name="small_gru")(h, x)
        large = ConvGRU(self.hidden_dim, self.large_kernel_size, self.dtype, name="large_gru")(h, x)
        return small * attention + large * (1 - attention)


class MotionEncoder(nn.Module):
    """Encodes the looked-up correlation and the current disparity (official
    ``BasicMotionEncoder``); the disparity is appended as the 128th channel."""

    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, disp: jax.Array, corr: jax.Array) -> jax.Array:
        c = nn.relu(conv(64, 1, padding=0, dtype=self.dtype, name="convc1")(corr))
        c = nn.relu(conv(64, 3, dtype=self.dtype, name="convc2")(c))
        d = nn.relu(conv(64, 7, dtype=self.dtype, name="convf1")(disp))
        d = nn.relu(conv(64, 3, dtype=self.dtype, name="convf2")(d))
        out = nn.relu(conv(127, 3, dtype=self.dtype, name="conv")(jnp.concatenate([c, d], -1)))
        return jnp.concatenate([out, disp], axis=-1)


class DispHead(nn.Module):
    """Two 3x3 convs from the 1/4 hidden state to the disparity residual."""

    hidden_dim: int = 256
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, h: jax.Array) -> jax.Array:
        x = nn.relu(conv(self.hidden_dim, 3, dtype=self.dtype, name="conv1")(h))
        return conv(1, 3, dtype=self.dtype, name="conv2")(x)


def pool2x(x: jax.Array) -> jax.Array:
    """Downsampling between GRU levels: 3x3 average pool, stride 2, padding 1."""
    return avg_pool(x, 3, 2, 1)


def resize_like(x: jax.Array, target: jax.Array) -> jax.Array:
    """Upsampling between GRU levels: bilinear, align_corners=True."""
    return resize_bilinear_align_corners(x, target.shape[1], target.shape[2])


class SelectiveMultiUpdateBlock(nn.Module):
    """One refinement step over the GRU levels (official ``BasicSelectiveMultiUpdateBlock``).

    Returns the new hidden states (finest first), the upsampling mask (already
    scaled by 0.25 as the official code does to balance gradients) and the
    disparity residual at the finest level.
    """

    hidden_dim: int = 128
    n_gru_layers: int = 3
    small_kernel_size: int = 1
    large_kernel_size: int = 3
    upsample_factor: int = 4
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(
        self,
        net: Sequence[jax.Array],
        inp: Sequence[jax.Array],
        corr: jax.Array,
        disp: jax.Array,
        att: Sequence[jax.Array],
    ) -> tuple[tuple[jax.Array, ...], jax.Array, jax.Array]:
        def sru(name):
            return SelectiveConvGRU(
                self.hidden_dim, self.small_kernel_size, self.large_kernel_size, self.dtype, name=name
            )

        net = list(net)
        levels = self.n_gru_layers
        if levels == 3:
            net[2] = sru("gru16")(att[2], net[2], inp[2], pool2x(net[1]))
        if levels >= 2:
            coarser = [resize_like(net[2], net[1])] if levels == 3 else []
            net[1] = sru("gru08")(att[1], net[1], inp[1], pool2x(net[0]), *coarser)

        motion = MotionEncoder(self.dtype, name="encoder")(disp, corr)
        motion = jnp.concatenate([inp[0], motion], axis=-1)
        # The official block updates the finest level only when a coarser one
        # exists: with n_gru_layers == 1 its hidden state keeps its initial value.
        if levels > 1:
            net[0] = sru("gru04")(att[0], net[0], motion, resize_like(net[1], net[0]))

        delta_disp = DispHead(256, self.dtype, name="disp_head")(net[0])
        mask = nn.relu(conv(256, 3, dtype=self.dtype, name="mask_0")(net[0]))
        mask = conv(9 * self.upsample_factor**2, 1, padding=0, dtype=self.dtype, name="mask_2")(mask)
        return tuple(net), 0.25 * mask, delta_disp
