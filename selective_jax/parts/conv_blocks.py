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

import functools
import itertools
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.parts.layers import (
    NORM_EPS,
    Dtype,
    conv,
    conv2d,
    conv3d,
    frozen_batch_norm,
    instance_norm,
    large_map_rows,
    map_rows,
    resize_nearest,
    where_not_differentiated,
)

# A 2D transposed conv of at most this many output channels is one convolution with its
# phases as output channels: IGEV's 9-channel upsampling weights take one 3x3 conv to 36
# channels instead of four 2x2 ones to 9, 2.25x the products but on XLA:CPU a 5x faster
# forward and 2x faster gradients (8x160x368, 64 -> 9); at 32 outputs the phases win.
ONE_CONVOLUTION_MAX_FEATURES = 16
LEAKY_SLOPE = 0.01  # nn.LeakyReLU()'s default negative slope
BN_MOMENTUM = 0.1  # PyTorch's: running = (1 - momentum) * running + momentum * batch
NORMS = ("batch", "instance", "none")


class ConvTranspose(nn.Module):
    """``nn.ConvTranspose2d`` / ``nn.ConvTranspose3d`` with PyTorch's ``padding``.

    PyTorch's output, of size ``(in - 1) * stride - 2 * padding + kernel_size``, is
    the input dilated by the stride, padded by ``kernel_size - 1 - padding`` and
    correlated with the spatially flipped kernel. The kernel is stored flipped, in the
    layout of Flax's ``nn.ConvTranspose`` (``transpose_kernel=False``): (*k, in, out).

    Computed as ``stride ** ndim`` stride-1 convolutions, one per output phase (the
    output pixels ``stride * m + r``), each with the taps of the kernel that meet
    input pixels, interleaved: the same sums as the dilated form without multiplying
    the inserted zeros, and without input-dilated convolutions, which XLA:CPU runs
    on a slow path. A 2D one with few outputs (``ONE_CONVOLUTION_MAX_FEATURES``) is
    one convolution over a window that covers every phase's, the phases as output
    channels (zeros where a phase has no tap): the same sums.

    ``conv3d_lowering`` (3D only): how each phase's 3D convolution is computed
    (:func:`~selective_jax.parts.layers.conv3d`).
    """

    features: int
    kernel_size: int = 4
    stride: int = 2
    padding: int = 1
    use_bias: bool = True
    ndim: int = 2
    dtype: Dtype = jnp.float32
    conv3d_lowering: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k, s, p, nd = self.kernel_size, self.stride, self.padding, self.ndim
        if k < s or (k - 2 * p) % s or not 0 <= p <= k - 1:
            raise ValueError(
                f"transposed conv with kernel {k}, stride {s}, padding {p} is not supported: "
                f"needs kernel >= stride, 0 <= padding < kernel and (kernel - 2 * padding) "
                f"divisible by the stride"
            )
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (k,) * nd + (x.shape[-1], self.features), jnp.float32
        )
        x, kernel = x.astype(self.dtype), kernel.astype(self.dtype)
        sizes = x.shape[1:-1]
        # Phase r of an axis: output pixels s*m + r take kernel taps j0, j0 + s, ...
        # from input pixels m + offset, m + offset + 1, ... (dilated-form padding k-1-p).
        dilated_pad = k - 1 - p
        first_tap = [(dilated_pad - r) % s for r in range(s)]
        offset = [(r + first_tap[r] - dilated_pad) // s for r in range(s)]
        taps = [len(range(first_tap[r], k, s)) for r in range(s)]
        per_phase = [((n - 1) * s - 2 * p + k) // s for n in sizes]
        pad_lo = max(0, -min(offset))
        pads = [
            (pad_lo, max(0, max(m + offset[r] + taps[r] - 1 for r in range(s)) - n))
            for n, m in zip(sizes, per_phase)
        ]
        x = jnp.pad(x, [(0, 0), *pads, (0, 0)])
        phases = list(itertools.product(range(s), repeat=nd))

        def phase_kernel(phase, kernel):
            return kernel[tuple(slice(first_tap[r], None, s) for r in phase)]

        def phase_output(phase, x, kernel):
            window = tuple(
                slice(pad_lo + offset[r], pad_lo + offset[r] + m + taps[r] - 1)
                for r, m in zip(phase, per_phase)
            )
            sub_kernel = phase_kernel(phase, kernel)
            if nd == 3:
                return conv3d(x[(slice(None), *window)], sub_kernel, (1,) * 3, (0,) * 3, self.conv3d_lowering)
            return conv2d(x[(slice(None), *window)], sub_kernel)

        batch, channels = x.shape[0], self.features
        interleaved = (batch, *(a for m in per_phase for a in (m, s)), channels)  # (B, m0, s, m1, s, ..., C)

        def stacked(x, kernel):
            # (s**nd, B, *m, C) -> (B, m0, s, m1, s, ..., C)
            y = jnp.stack([phase_output(phase, x, kernel) for phase in phases])
            y = y.reshape((s,) * nd + (batch, *per_phase, channels))
            return y.transpose([nd] + [a for d in range(nd) for a in (nd + 1 + d, d)] + [2 * nd + 1])

        def in_place(x, kernel):
            # Phase (r0, r1, ...) is the box [:, :, r0, :, r1, ..., :] of the interleaved
            # output, written in place by a loop over the phases: stacked and transposed,
            # the output would be in memory twice over (2 GiB each at full resolution).
            starts = jnp.asarray([[a for r in phase for a in (0, r)] for phase in phases], jnp.int32)
            branches = [functools.partial(phase_output, phase) for phase in phases]

            def write(index, y):
                box = jax.lax.switch(index, branches, x, kernel)
                box = box.reshape(batch, *(a for m in per_phase for a in (m, 1)), channels)
                return jax.lax.dynamic_update_slice(y, box, (0, *starts[index], 0))

            return jax.lax.fori_loop(0, len(phases), write, jnp.zeros(interleaved, x.dtype))

        def one_convolution(x, kernel):
            # Every phase from one window that covers all of theirs, each phase's taps
            # placed in it (zeros elsewhere), the phases side by side as output channels.
            low = min(offset)
            size = max(o + t for o, t in zip(offset, taps)) - low
            phase_kernels = []
            for phase in phases:
                place = [(offset[r] - low, size - offset[r] + low - taps[r]) for r in phase]
                phase_kernels.append(jnp.pad(phase_kernel(phase, kernel), [*place, (0, 0), (0, 0)]))
            window = tuple(slice(pad_lo + low, pad_lo + low + m + size - 1) for m in per_phase)
            y = conv2d(x[(slice(None), *window)], jnp.concatenate(phase_kernels, axis=-1))
            y = y.reshape(batch, *per_phase, *(s,) * nd, channels)  # phases in product order
            return y.transpose([0] + [a for d in range(nd) for a in (1 + d, 1 + nd + d)] + [1 + 2 * nd])

        large = large_map_rows(jax.ShapeDtypeStruct(interleaved, x.dtype)) is not None
        if nd == 2 and channels <= ONE_CONVOLUTION_MAX_FEATURES and not large:
            y = one_convolution(x, kernel)
        elif not large:
            y = stacked(x, kernel)
        else:
            y = where_not_differentiated(stacked, in_place)(x, kernel)
        y = y.reshape(batch, *(m * s for m in per_phase), channels)
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros, (channels,), jnp.float32).astype(self.dtype)
        return y


def conv_transpose(
    features: int,
    *,
    kernel_size: int = 4,
    stride: int = 2,
    padding: int = 1,
    use_bias: bool = True,
    ndim: int = 2,
    dtype: Dtype = jnp.float32,
    conv3d_lowering: str = "auto",
    name: str | None = None,
) -> ConvTranspose:
    """A :class:`ConvTranspose`, with the argument order of :func:`layers.conv`."""
    return ConvTranspose(features, kernel_size, stride, padding, use_bias, ndim, dtype, conv3d_lowering, name=name)


def _channel_mean(x: jax.Array) -> jax.Array:
    """Mean over every axis but the last (channels), summed in stages: each innermost
    row first, then the row sums, rather than one sequential float32 sum of a whole
    cost volume (~10^4-10^5 terms per channel). PyTorch's CPU sums cascade too."""
    total = x
    for axis in reversed(range(x.ndim - 1)):
        total = jnp.sum(total, axis=axis)
    return total / (x.size // x.shape[-1])


@jax.custom_vjp
def batch_norm_with_batch_stats(x: jax.Array, scale: jax.Array, bias: jax.Array):
    """Training-mode batch norm over every axis but the last: (y, mean, biased var).

    The gradient is PyTorch's closed form, ``scale * invstd * (g - mean(g) - xhat *
    mean(g * xhat))``; mean and var are returned for the running averages only and
    are not differentiated (their cotangents are ignored).
    """
    return _batch_norm_forward(x, scale, bias)[0]


def _batch_norm_forward(x, scale, bias):
    mean = _channel_mean(x)
    var = _channel_mean(jnp.square(x - mean))
    inv_std = jax.lax.rsqrt(var + NORM_EPS)
    x_hat = (x - mean) * inv_std
    return (x_hat * scale + bias, mean, var), (x_hat, inv_std, scale)


def _batch_norm_backward(residuals, cotangents):
    x_hat, inv_std, scale = residuals
    g = cotangents[0]
    grad_bias = _channel_mean(g)
    grad_scale = _channel_mean(g * x_hat)
    grad_x = scale * inv_std * (g - grad_bias - x_hat * grad_scale)
    count = x_hat.size // x_hat.shape[-1]
    return grad_x, grad_scale * count, grad_bias * count


batch_norm_with_batch_stats.defvjp(_batch_norm_forward, _batch_norm_backward)


class BatchNorm3d(nn.Module):
    """``nn.BatchNorm3d`` (eps 1e-5, momentum 0.1).

    Eval: normalise with the running statistics. Training (``train=True``, with
    ``batch_stats`` mutable): normalise with the batch mean and biased variance over
    (batch, depth, height, width), and update the running averages with the batch mean
    and the *unbiased* variance, as PyTorch does (Flax's own BatchNorm would store the
    biased one). Statistics are computed in at least float32. A LeakyReLU of
    ``negative_slope``, if given, follows; in eval, over a large volume, in the same pass
    (:func:`~selective_jax.parts.layers.map_rows`).
    """

    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False, negative_slope: float | None = None) -> jax.Array:
        channels = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (channels,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (channels,), jnp.float32)
        running_mean = self.variable("batch_stats", "mean", jnp.zeros, (channels,), jnp.float32)
        running_var = self.variable("batch_stats", "var", jnp.ones, (channels,), jnp.float32)
        real = jnp.promote_types(x.dtype, jnp.float32)
        scale, bias = scale.astype(real), bias.astype(real)
        activate = (lambda y: y) if negative_slope is None else functools.partial(nn.leaky_relu, negative_slope=negative_slope)
        if not train:
            mean, var = running_mean.value.astype(real), running_var.value.astype(real)

            def normalize(x, mean, var, scale, bias):
                return activate(((x.astype(real) - mean) * jax.lax.rsqrt(var + NORM_EPS) * scale + bias).astype(self.dtype))

            per_channel = (1,) * (x.ndim - 1) + (channels,)
            return map_rows(normalize, x, *(a.reshape(per_channel) for a in (mean, var, scale, bias)))
        y, mean, var = batch_norm_with_batch_stats(x.astype(real), scale, bias)
        if not self.is_initializing():
            count = x.size // channels
            unbiased = jax.lax.stop_gradient(var) * (count / max(count - 1, 1))
            running_mean.value = (1 - BN_MOMENTUM) * running_mean.value + BN_MOMENTUM * jax.lax.stop_gradient(mean)
            running_var.value = (1 - BN_MOMENTUM) * running_var.value + BN_MOMENTUM * unbiased
        return activate(y.astype(self.dtype))


class BasicConv(nn.Module):
    """Bias-free conv (or transposed conv), norm, LeakyReLU (official ``BasicConv`` /
    ``BasicConv_IN``). Submodules are named as the official ``conv`` and ``bn``.

    ``norm``: "batch" (BatchNorm2d frozen, BatchNorm3d trained as the official
    training does), "instance" or "none"; ``ndim`` 2 or 3; ``negative_slope`` 0 is a
    ReLU (DLNR's ``BasicConv``); ``conv3d_lowering``: a 3D conv's
    (:func:`~selective_jax.parts.layers.conv3d`).
    """

    features: int
    kernel_size: int = 3
    stride: int = 1
    padding: int = 1
    norm: str = "batch"
    deconv: bool = False
    ndim: int = 2
    activation: bool = True
    dilation: int = 1
    negative_slope: float = LEAKY_SLOPE
    dtype: Dtype = jnp.float32
    conv3d_lowering: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array | Sequence, train: bool = False):
        """``x``: a map, or a 2D conv's inputs (``layers.Conv2d``: concatenated; one may be a
        sequence of maps, and the result is then a list)."""
        if self.norm not in NORMS:
            raise ValueError(f"norm must be one of {NORMS}, got {self.norm!r}")
        options = dict(kernel_size=self.kernel_size, stride=self.stride, padding=self.padding, use_bias=False,
                       ndim=self.ndim, dtype=self.dtype, conv3d_lowering=self.conv3d_lowering, name="conv")
        if self.deconv:
            x = conv_transpose(self.features, **options)(x)
        else:
            x = conv(self.features, **options, dilation=self.dilation)(*((x,) if isinstance(x, jax.Array) else x))
        if self.norm == "batch":
            norm = BatchNorm3d(self.dtype, name="bn") if self.ndim == 3 else frozen_batch_norm(dtype=self.dtype, name="bn")

        def finish(x):
            if self.norm == "instance":
                x = instance_norm(x)
            elif self.norm == "batch" and self.ndim == 3:
                slope = self.negative_slope if self.activation else None
                return norm(x, train, negative_slope=slope)  # one pass over a volume
            elif self.norm == "batch":
                x = norm(x)
            return nn.leaky_relu(x, self.negative_slope) if self.activation else x

        return [finish(y) for y in x] if isinstance(x, list) else finish(x)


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
    def __call__(self, x: jax.Array | Sequence[jax.Array], skip: jax.Array):
        """``x``: a map, or a sequence of maps each merged with ``skip`` (a list then: the
        skip's share of the merging conv is computed once)."""
        upsample = BasicConv(
            self.features, kernel_size=4, stride=2, padding=1, norm=self.norm, deconv=True, dtype=self.dtype, name="conv1"
        )

        def upsampled(x):
            x = upsample(x)
            return resize_nearest(x, skip.shape[1:3]) if x.shape[1:3] != skip.shape[1:3] else x

        merge = BasicConv(2 * self.features, kernel_size=3, padding=1, norm=self.norm, dtype=self.dtype, name="conv2")
        if isinstance(x, jax.Array):
            return merge(jnp.concatenate([upsampled(x), skip], axis=-1))
        return merge(([upsampled(m) for m in x], skip))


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
            features.shape[-1] // 2, kernel_size=1, padding=0, norm="batch", dtype=self.dtype, name="feat_att_0"
        )(features)
        gate = conv(self.cost_channels, kernel_size=1, padding=0, dtype=self.dtype, name="feat_att_1")(gate)
        return map_rows(jnp.multiply, cost, nn.sigmoid(gate)[:, None])  # over a large volume, in place
