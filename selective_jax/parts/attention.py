"""Contextual Spatial Attention (CSA, paper Sec. 3.3).

CSA turns the context of each GRU level into an attention map in (0, 1) that tells
the Selective Recurrent Unit where high-frequency (small-kernel) information is
needed. It has two parts, both derived from CBAM:

* Channel Attention Enhancement (CAE): spatial average and max pooling, one shared
  bias-free MLP C -> C/16 -> C, summed and squashed by a sigmoid; the context is
  multiplied by these channel weights.
* Spatial Attention Extractor (SAE): channel mean and max, a bias-free 7x7 conv,
  sigmoid.

The official models hold one CAE and one SAE and apply the same two to every level.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.parts.layers import Dtype, conv


class ChannelAttentionEnhancement(nn.Module):
    """CAE: per-channel weights M_c in (0, 1) of shape (B, 1, 1, C)."""

    reduction: int = 16
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, context: jax.Array) -> jax.Array:
        channels = context.shape[-1]
        if channels % self.reduction:
            raise ValueError(
                f"CAE needs channels divisible by {self.reduction}, got {channels}"
            )
        squeeze = conv(channels // self.reduction, kernel_size=1, use_bias=False, dtype=self.dtype, name="fc_0")
        expand = conv(channels, kernel_size=1, use_bias=False, dtype=self.dtype, name="fc_2")

        def mlp(pooled):
            return expand(nn.relu(squeeze(pooled)))

        avg = jnp.mean(context, axis=(1, 2), keepdims=True)
        peak = jnp.max(context, axis=(1, 2), keepdims=True)
        return nn.sigmoid(mlp(avg) + mlp(peak))


class SpatialAttentionExtractor(nn.Module):
    """SAE: the attention map A of shape (B, H, W, 1)."""

    kernel_size: int = 7
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, context: jax.Array) -> jax.Array:
        pooled = jnp.concatenate(
            [jnp.mean(context, axis=-1, keepdims=True), jnp.max(context, axis=-1, keepdims=True)],
            axis=-1,
        )
        logits = conv(1, kernel_size=self.kernel_size, use_bias=False, dtype=self.dtype, name="samconv")(pooled)
        return nn.sigmoid(logits)
