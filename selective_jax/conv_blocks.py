"""IGEV-Stereo's convolution blocks (official ``core/submodule.py``), NHWC / NDHWC.

* ``BasicConv``: a bias-free conv or transposed conv (2D or 3D), a norm, and
  ``nn.LeakyReLU()`` (negative slope 0.01). The official ``BasicConv`` uses batch norm,
  ``BasicConv_IN`` instance norm (no affine parameters, so no checkpoint keys).
* ``Conv2x``: a 4x4 stride-2 transposed ``BasicConv``, nearest-resized to the skip
  input where the shapes differ, concatenated with it, and a 3x3 ``BasicConv``.
* ``FeatureAttention``: the official ``FeatureAtt``, a per-pixel, per-channel sigmoid
  gate of a cost volume computed from 2D image features.
* ``BatchNorm3d``: ``nn.BatchNorm3d`` with PyTorch's training semantics.

Batch norm follows the official training after ``freeze_bn()``: every 2D batch norm
normalises with its running statistics, while 3D batch norm uses batch statistics in
training and updates its running averages.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.layers import NORM_EPS, Dtype, conv, frozen_batch_norm, instance_norm, resize_nearest

LEAKY_SLOPE = 0.01  # nn.LeakyReLU()'s default negative slope
BN_MOMENTUM = 0.1  # PyTorch's: running = (1 - momentum) * running + momentum * batch
NORMS = ("batch", "instance", "none")


def conv_transpose(
    features: int,
    kernel_size: int = 4,
    stride: int = 2,
    padding: int = 1,
    *,
    use_bias: bool = True,
    ndim: int = 2,
    dtype: Dtype = jnp.float32,
    name: str | None = None,
) -> nn.ConvTranspose:
    """``nn.ConvTranspose2d`` / ``nn.ConvTranspose3d`` with PyTorch's ``padding``.

    PyTorch's output size is ``(in - 1) * stride - 2 * padding + kernel_size``: the
    input dilated by the stride, padded by ``kernel_size - 1 - padding`` on each side
    and correlated with the spatially flipped kernel, which is what Flax computes with
    ``transpose_kernel=True``. The kernel is stored as (*k, out, in).
    """
    if padding > kernel_size - 1:
        raise ValueError(f"padding {padding} must be below the kernel size {kernel_size}")
    pad = kernel_size - 1 - padding
    return nn.ConvTranspose(
        features,
        (kernel_size,) * ndim,
        strides=(stride,) * ndim,
        padding=[(pad, pad)] * ndim,
        use_bias=use_bias,
        transpose_kernel=True,
        dtype=dtype,
        param_dtype=jnp.float32,
        name=name,
    )


class BatchNorm3d(nn.Module):
    """``nn.BatchNorm3d`` (eps 1e-5, momentum 0.1).

    Eval: normalise with the running statistics. Training (``train=True``, with
    ``batch_stats`` mutable): normalise with the batch mean and biased variance over
    (batch, depth, height, width), and update the running averages with the batch mean
    and the *unbiased* variance, as PyTorch does (Flax's own BatchNorm would store the
    biased one). Statistics are computed in at least float32.
    """

    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        channels = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (channels,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (channels,), jnp.float32)
        running_mean = self.variable("batch_stats", "mean", jnp.zeros, (channels,), jnp.float32)
        running_var = self.variable("batch_stats", "var", jnp.ones, (channels,), jnp.float32)
        real = jnp.promote_types(x.dtype, jnp.float32)
        x32 = x.astype(real)
        if train:
            axes = tuple(range(x.ndim - 1))
            mean = jnp.mean(x32, axis=axes)
            var = jnp.mean(jnp.square(x32 - mean), axis=axes)
            if not self.is_initializing():
                count = x.size // channels
                unbiased = var * (count / max(count - 1, 1))
                running_mean.value = (1 - BN_MOMENTUM) * running_mean.value + BN_MOMENTUM * jax.lax.stop_gradient(mean)
                running_var.value = (1 - BN_MOMENTUM) * running_var.value + BN_MOMENTUM * jax.lax.stop_gradient(unbiased)
        else:
            mean, var = running_mean.value.astype(real), running_var.value.astype(real)
        y = (x32 - mean) * jax.lax.rsqrt(var + NORM_EPS) * scale.astype(real) + bias.astype(real)
        return y.astype(self.dtype)


class BasicConv(nn.Module):
    """Bias-free conv (or transposed conv), norm, LeakyReLU (official ``BasicConv`` /
    ``BasicConv_IN``). Submodules are named as the official ``conv`` and ``bn``.

    ``norm``: "batch" (BatchNorm2d frozen, BatchNorm3d trained as the official
    training does), "instance" or "none"; ``ndim`` 2 or 3.
    """

    features: int
    kernel_size: int = 3
    stride: int = 1
    padding: int = 1
    norm: str = "batch"
    deconv: bool = False
    ndim: int = 2
    activation: bool = True
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        if self.norm not in NORMS:
            raise ValueError(f"norm must be one of {NORMS}, got {self.norm!r}")
        make = conv_transpose if self.deconv else conv
        x = make(
            self.features, self.kernel_size, self.stride, self.padding,
            use_bias=False, ndim=self.ndim, dtype=self.dtype, name="conv",
        )(x)
        if self.norm == "instance":
            x = instance_norm(x)
        elif self.norm == "batch" and self.ndim == 3:
            x = BatchNorm3d(self.dtype, name="bn")(x, train)
        elif self.norm == "batch":
            x = frozen_batch_norm(dtype=self.dtype, name="bn")(x)
        if self.activation:
            x = nn.leaky_relu(x, LEAKY_SLOPE)
        return x


class Conv2x(nn.Module):
    """Upsample by 2 and merge a skip connection (official ``Conv2x`` / ``Conv2x_IN``
    with ``deconv=True, concat=True, keep_concat=True``, the only form IGEV uses).

    A 4x4 stride-2 transposed ``BasicConv`` to ``features`` channels, nearest resize to
    the skip input's size where they differ, concatenation with the skip input, and a
    3x3 ``BasicConv`` to ``2 * features`` channels. 2D only, so every norm is frozen
    or instance norm.
    """

    features: int
    norm: str = "batch"
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, skip: jax.Array) -> jax.Array:
        x = BasicConv(self.features, 4, 2, 1, self.norm, deconv=True, dtype=self.dtype, name="conv1")(x)
        if x.shape[1:3] != skip.shape[1:3]:
            x = resize_nearest(x, skip.shape[1:3])
        x = jnp.concatenate([x, skip], axis=-1)
        return BasicConv(2 * self.features, 3, 1, 1, self.norm, dtype=self.dtype, name="conv2")(x)


class FeatureAttention(nn.Module):
    """Feature-guided excitation of a cost volume (official ``FeatureAtt``).

    ``gate = sigmoid(conv1x1(BasicConv1x1(features)))`` has one weight per pixel and
    cost-volume channel, shared by every disparity: cost (B, D, H, W, C) times gate
    (B, 1, H, W, C).
    """

    cost_channels: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, cost: jax.Array, features: jax.Array) -> jax.Array:
        gate = BasicConv(
            features.shape[-1] // 2, 1, 1, 0, "batch", dtype=self.dtype, name="feat_att_0"
        )(features)
        gate = conv(self.cost_channels, 1, padding=0, dtype=self.dtype, name="feat_att_1")(gate)
        return nn.sigmoid(gate)[:, None] * cost
