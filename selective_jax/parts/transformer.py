"""DLNR's feature and context network: the channel-attention transformer U-Net
(official ``Channel_Attention_Transformer_Extractor``, a Restormer; DLNR, CVPR 2023).

The image is pixel-unshuffled to 1/4 (48 channels) and embedded (``width``, 64); an
encoder of transformer blocks at 1/4, 1/8, 1/16 and a latent level at 1/32 (64, 128, 256,
512 channels; ``blocks`` 4, 6, 6, 8; 1, 2, 4, 8 heads) and a decoder back up to 1/4 with skip
connections. Resolution changes are a 3x3 conv and a pixel (un)shuffle by 2. Each block
is ``x + attention(norm(x))`` then ``x + feed_forward(norm(x))``, where the attention is
across channels (a ``c x c`` map per head, the "transposed" attention of Restormer), so
its cost is linear in the number of pixels.

The network returns, per level (1/4, 1/8, 1/16), the pair (hidden, context) of the first
half of the batch (the left images), and the 1/4 decoder input of the whole batch, from
which the matching features are computed. The official code builds a ``refinement``
stage and an ``output`` conv that its forward never calls; they are not built here.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.parts.layers import Dtype, conv

LAYER_NORM_EPS = 1e-5
NORMALIZE_EPS = 1e-12  # F.normalize's
FFN_EXPANSION = 2.66
EMBED_DIM = 64
BLOCKS = (4, 6, 6, 8)  # per level; the decoder stages take their level's count
HEADS = (1, 2, 4, 8)
UNSHUFFLE = 4  # the input's pixel unshuffle: the network starts at 1/4


def pixel_unshuffle(x: jax.Array, factor: int) -> jax.Array:
    """``nn.PixelUnshuffle``, NHWC: (B, H, W, C) -> (B, H/f, W/f, C*f*f), output
    channel ``c*f*f + i*f + j`` from the pixel at offset (i, j), as PyTorch orders it."""
    batch, height, width, channels = x.shape
    x = x.reshape(batch, height // factor, factor, width // factor, factor, channels)
    x = x.transpose(0, 1, 3, 5, 2, 4)
    return x.reshape(batch, height // factor, width // factor, channels * factor * factor)


def pixel_shuffle(x: jax.Array, factor: int) -> jax.Array:
    """``nn.PixelShuffle``, NHWC: the inverse of :func:`pixel_unshuffle`."""
    batch, height, width, channels = x.shape
    out = channels // (factor * factor)
    x = x.reshape(batch, height, width, out, factor, factor)
    x = x.transpose(0, 1, 4, 2, 5, 3)
    return x.reshape(batch, height * factor, width * factor, out)


class ChannelLayerNorm(nn.Module):
    """Layer norm over the channels of each pixel, with bias (official
    ``WithBias_LayerNorm``: biased variance, eps 1e-5), statistics in float32."""

    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        channels = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (channels,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (channels,), jnp.float32)
        x32 = x.astype(jnp.promote_types(x.dtype, jnp.float32))
        mean = jnp.mean(x32, axis=-1, keepdims=True)
        var = jnp.mean(jnp.square(x32 - mean), axis=-1, keepdims=True)
        y = (x32 - mean) / jnp.sqrt(var + LAYER_NORM_EPS) * scale + bias
        return y.astype(self.dtype)


def _l2_normalize(x: jax.Array, axis: int) -> jax.Array:
    norm = jnp.sqrt(jnp.sum(jnp.square(x), axis=axis, keepdims=True))
    return x / jnp.maximum(norm, NORMALIZE_EPS)


class ChannelAttention(nn.Module):
    """Multi-head attention across channels (official ``Attention``): a 1x1 and a
    depthwise 3x3 conv give q, k, v; per head, q and k are L2-normalised over the
    pixels, ``softmax(q k^T * temperature)`` (c x c) mixes the channels of v."""

    heads: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        batch, height, width, channels = x.shape
        temperature = self.param("temperature", nn.initializers.ones, (self.heads, 1, 1), jnp.float32)
        qkv = conv(3 * channels, kernel_size=1, padding=0, use_bias=False, dtype=self.dtype, name="qkv")(x)
        qkv = conv(
            3 * channels, kernel_size=3, padding=1, use_bias=False, groups=3 * channels, dtype=self.dtype,
            name="qkv_dwconv",
        )(qkv)

        def per_head(t):  # (B, H, W, heads * c) -> (B, heads, c, H * W)
            return t.reshape(batch, height * width, self.heads, channels // self.heads).transpose(0, 2, 3, 1)

        q, k, v = (per_head(t) for t in jnp.split(qkv, 3, axis=-1))
        q, k = _l2_normalize(q, -1), _l2_normalize(k, -1)
        attn = jnp.einsum("bncp,bndp->bncd", q, k) * temperature.astype(self.dtype)
        out = jnp.einsum("bncd,bndp->bncp", jax.nn.softmax(attn, axis=-1), v)
        out = out.transpose(0, 3, 1, 2).reshape(batch, height, width, channels)
        return conv(channels, kernel_size=1, padding=0, use_bias=False, dtype=self.dtype, name="project_out")(out)


class GatedFeedForward(nn.Module):
    """The gated depthwise feed-forward network (official ``FeedForward``): a 1x1 conv
    to 2 * int(2.66 C), a depthwise 3x3, ``gelu(x1) * x2`` (exact GELU), a 1x1 back."""

    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        channels = x.shape[-1]
        hidden = int(channels * FFN_EXPANSION)
        x = conv(2 * hidden, kernel_size=1, padding=0, use_bias=False, dtype=self.dtype, name="project_in")(x)
        x = conv(
            2 * hidden, kernel_size=3, padding=1, use_bias=False, groups=2 * hidden, dtype=self.dtype, name="dwconv"
        )(x)
        x1, x2 = jnp.split(x, 2, axis=-1)
        x = jax.nn.gelu(x1, approximate=False) * x2
        return conv(channels, kernel_size=1, padding=0, use_bias=False, dtype=self.dtype, name="project_out")(x)


class TransformerBlock(nn.Module):
    """``x + attn(norm1(x))``, then ``x + ffn(norm2(x))`` (official ``TransformerBlock``)."""

    heads: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = x + ChannelAttention(self.heads, self.dtype, name="attn")(ChannelLayerNorm(self.dtype, name="norm1")(x))
        return x + GatedFeedForward(self.dtype, name="ffn")(ChannelLayerNorm(self.dtype, name="norm2")(x))


class TransformerExtractor(nn.Module):
    """The whole extractor (module docstring). Submodules keep the official names
    (``encoder_level1_0`` .. ``decoder_level1_copy_3``, ``down1_2``, ``up4_3``, ...).

    ``__call__(images, context_batch)`` on images in [-1, 1] (both views as one batch)
    returns ``(levels, features)``: ``levels[l] = (hidden, context)`` at 1/4, 1/8, 1/16
    for the first ``context_batch`` images (2 * ``width`` channels each), and the 1/4
    decoder input (2 * ``width`` channels) of every image. The official network is
    ``width`` 64 with ``blocks`` (4, 6, 6, 8); narrower ones are for tests. Intermediates ``enc1``, ``enc2``, ``enc3``,
    ``latent``, ``dec3``, ``dec2`` and ``features`` (every image).
    """

    width: int = EMBED_DIM
    blocks: tuple[int, int, int, int] = BLOCKS
    dtype: Dtype = jnp.float32

    def stage(self, x: jax.Array, name: str, level: int) -> jax.Array:
        """The blocks of encoder level ``level`` (0: 1/4 .. 3: latent), or of the decoder
        stage with its block and head counts (the 1/4 decoder stages work at 2 * width)."""
        for index in range(self.blocks[level]):
            x = TransformerBlock(HEADS[level], self.dtype, name=f"{name}_{index}")(x)
        return x

    def resample(self, x: jax.Array, name: str, down: bool) -> jax.Array:
        """Official ``Downsample`` / ``Upsample``: a bias-free 3x3 conv to C/2 (2C), then a
        pixel unshuffle (shuffle) by 2."""
        channels = x.shape[-1] // 2 if down else 2 * x.shape[-1]
        x = conv(channels, kernel_size=3, padding=1, use_bias=False, dtype=self.dtype, name=name)(x)
        return pixel_unshuffle(x, 2) if down else pixel_shuffle(x, 2)

    @nn.compact
    def __call__(
        self, images: jax.Array, context_batch: int
    ) -> tuple[list[tuple[jax.Array, jax.Array]], jax.Array]:
        def reduce(name: str, features: int) -> nn.Conv:
            return conv(features, kernel_size=1, padding=0, use_bias=False, dtype=self.dtype, name=name)

        x = pixel_unshuffle(images, UNSHUFFLE)
        x = conv(self.width, kernel_size=3, padding=1, use_bias=False, dtype=self.dtype, name="patch_embed")(x)
        enc1 = self.stage(x, "encoder_level1", 0)
        enc2 = self.stage(self.resample(enc1, "down1_2", True), "encoder_level2", 1)
        enc3 = self.stage(self.resample(enc2, "down2_3", True), "encoder_level3", 2)
        latent = self.stage(self.resample(enc3, "down3_4", True), "latent", 3)

        x = jnp.concatenate([self.resample(latent, "up4_3", False), enc3], axis=-1)
        x = reduce("reduce_chan_level3", 4 * self.width)(x)
        # One conv gives both the 1/16 hidden state and context (official ``outputs16``).
        level16 = reduce("output16", 2 * self.width)(x[:context_batch])
        dec3 = self.stage(x, "decoder_level3", 2)

        x = jnp.concatenate([self.resample(dec3, "up3_2", False), enc2], axis=-1)
        reduce_level2 = reduce("reduce_chan_level2", 2 * self.width)
        level08 = (reduce_level2(x[:context_batch]), reduce("reduce_chan_level2_copy", 2 * self.width)(x[:context_batch]))
        dec2 = self.stage(reduce_level2(x), "decoder_level2", 1)

        features = jnp.concatenate([self.resample(dec2, "up2_1", False), enc1], axis=-1)
        left = features[:context_batch]
        level04 = (self.stage(left, "decoder_level1", 0), self.stage(left, "decoder_level1_copy", 0))
        maps = {"enc1": enc1, "enc2": enc2, "enc3": enc3, "latent": latent, "dec3": dec3, "dec2": dec2, "features": features}
        for name, value in maps.items():
            self.sow("intermediates", name, value)
        return [level04, level08, (level16, level16)], features

