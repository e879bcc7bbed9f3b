"""Building blocks with PyTorch's numerical semantics, in NHWC.

The official code is PyTorch; these helpers reproduce the exact behaviour of the
PyTorch layers it uses (explicit symmetric padding, InstanceNorm2d without affine
parameters, BatchNorm2d in eval mode, GroupNorm, ``avg_pool2d`` counting padded zeros,
``interpolate(mode='bilinear', align_corners=True)``) so that converted official
weights give the official outputs.
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any

NORM_EPS = 1e-5  # PyTorch's default eps for BatchNorm2d / InstanceNorm2d.


CONV3D_LOWERINGS = ("auto", "conv3d", "conv2d")


def conv(
    features: int,
    *,
    kernel_size: int | Sequence[int] = 3,
    stride: int | Sequence[int] = 1,
    padding: int | Sequence[int] | None = None,
    use_bias: bool = True,
    groups: int = 1,
    dilation: int = 1,
    ndim: int = 2,
    dtype: Dtype = jnp.float32,
    conv3d_lowering: str = "auto",
    name: str | None = None,
) -> nn.Module:
    """``nn.Conv2d`` / ``nn.Conv3d`` with PyTorch's symmetric zero padding.

    ``kernel_size``, ``stride`` and ``padding`` take one int for every spatial axis
    or one value per axis; ``padding=None`` means ``kernel_size // 2``; ``groups`` and
    ``dilation`` as PyTorch's (``groups=C`` is a depthwise conv). Parameters are float32; ``dtype`` is
    the compute dtype. 3D convolutions are a :class:`Conv3d` (``conv3d_lowering``). Built
    inside a parent's ``@nn.compact``.
    """
    kernel = _per_axis(kernel_size, ndim)
    pad = tuple(k // 2 for k in kernel) if padding is None else _per_axis(padding, ndim)
    if ndim == 3:
        if groups != 1 or dilation != 1:
            raise ValueError(f"3D convolutions take groups=1 and dilation=1, got {groups} and {dilation}")
        return Conv3d(features, kernel, _per_axis(stride, ndim), pad, use_bias, dtype, conv3d_lowering, name=name)
    return nn.Conv(
        features,
        kernel,
        strides=_per_axis(stride, ndim),
        padding=[(p, p) for p in pad],
        use_bias=use_bias,
        feature_group_count=groups,
        kernel_dilation=_per_axis(dilation, ndim),
        dtype=dtype,
        param_dtype=jnp.float32,
        name=name,
    )


def resolve_conv3d_lowering(lowering: str) -> str:
    """``"auto"``: ``"conv2d"`` on CPU, where XLA's 3D convolution is slower than 2D ones
    over the depth taps (2.4x on an IGEV hourglass volume) and at full Middlebury size asks
    for a run-time workspace past the memory plan (``std::bad_alloc``); ``"conv3d"``
    elsewhere (cuDNN and TPUs run 3D convolutions natively)."""
    if lowering not in CONV3D_LOWERINGS:
        raise ValueError(f"conv3d_lowering must be one of {CONV3D_LOWERINGS}, got {lowering!r}")
    if lowering == "auto":
        return "conv2d" if jax.default_backend() == "cpu" else "conv3d"
    return lowering


def conv3d(x: jax.Array, kernel: jax.Array, strides: Sequence[int], padding: Sequence[int], lowering: str) -> jax.Array:
    """A 3D convolution, NDHWC with a DHWIO kernel, symmetric zero ``padding`` per axis.

    ``lowering`` "conv2d" (:func:`resolve_conv3d_lowering`): the sum over the kernel's
    depth taps of 2D convolutions of the depth-strided input planes, depth folded into
    the batch: the same products summed in another order.
    """
    if resolve_conv3d_lowering(lowering) == "conv3d":
        return jax.lax.conv_general_dilated(
            x, kernel, tuple(strides), [(p, p) for p in padding], dimension_numbers=("NDHWC", "DHWIO", "NDHWC")
        )
    depth_stride, depth_pad = strides[0], padding[0]
    x = jnp.pad(x, ((0, 0), (depth_pad, depth_pad), (0, 0), (0, 0), (0, 0)))
    batch, depth, height, width, channels = x.shape
    out_depth = (depth - kernel.shape[0]) // depth_stride + 1
    if out_depth < 1:
        raise ValueError(f"3D convolution of depth {depth} (padded) with a depth-{kernel.shape[0]} kernel")
    total = None
    for tap in range(kernel.shape[0]):
        planes = x[:, tap:tap + depth_stride * (out_depth - 1) + 1:depth_stride]
        y = jax.lax.conv_general_dilated(
            planes.reshape(batch * out_depth, height, width, channels), kernel[tap], tuple(strides[1:]),
            [(p, p) for p in padding[1:]], dimension_numbers=("NHWC", "HWIO", "NHWC"),
        )
        total = y if total is None else total + y
    return total.reshape(batch, out_depth, *total.shape[1:])


class Conv3d(nn.Module):
    """``nn.Conv3d`` (groups 1, dilation 1) with the parameters of Flax's ``nn.Conv``
    (``kernel`` (kd, kh, kw, in, out), ``bias``), lowered as :func:`conv3d`."""

    features: int
    kernel_size: tuple[int, int, int]
    strides: tuple[int, int, int]
    padding: tuple[int, int, int]
    use_bias: bool = True
    dtype: Dtype = jnp.float32
    lowering: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if x.ndim != 5:
            raise ValueError(f"Conv3d takes (batch, depth, height, width, channels), got shape {x.shape}")
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (*self.kernel_size, x.shape[-1], self.features), jnp.float32
        )
        y = conv3d(x.astype(self.dtype), kernel.astype(self.dtype), self.strides, self.padding, self.lowering)
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32).astype(self.dtype)
        return y


def _per_axis(value: int | Sequence[int], ndim: int) -> tuple[int, ...]:
    if isinstance(value, int):
        return (value,) * ndim
    value = tuple(value)
    if len(value) != ndim:
        raise ValueError(f"expected {ndim} values, got {value}")
    return value


def instance_norm(x: jax.Array, eps: float = NORM_EPS) -> jax.Array:
    """``nn.InstanceNorm2d/3d`` (affine=False): per sample and channel over space.

    Statistics are computed in at least float32 whatever the compute dtype.
    """
    axes = tuple(range(1, x.ndim - 1))
    x32 = x.astype(jnp.promote_types(x.dtype, jnp.float32))
    mean = jnp.mean(x32, axis=axes, keepdims=True)
    var = jnp.mean(jnp.square(x32 - mean), axis=axes, keepdims=True)
    return ((x32 - mean) * jax.lax.rsqrt(var + eps)).astype(x.dtype)


def frozen_batch_norm(*, dtype: Dtype = jnp.float32, name: str | None = None) -> nn.BatchNorm:
    """``nn.BatchNorm2d`` in eval mode. The official training calls ``freeze_bn()``,
    so 2D batch norm always normalises with its running statistics, while its affine
    parameters are still trained."""
    return nn.BatchNorm(
        use_running_average=True,
        momentum=0.9,
        epsilon=NORM_EPS,
        dtype=dtype,
        param_dtype=jnp.float32,
        name=name,
    )


def group_norm(groups: int, *, dtype: Dtype = jnp.float32, name: str | None = None) -> nn.GroupNorm:
    """``nn.GroupNorm(groups, C)`` (eps 1e-5, affine), statistics in float32 with the
    two-pass variance, as PyTorch computes it."""
    return nn.GroupNorm(
        num_groups=groups,
        epsilon=NORM_EPS,
        dtype=dtype,
        param_dtype=jnp.float32,
        use_fast_variance=False,
        name=name,
    )


def avg_pool(
    x: jax.Array, window: int, stride: int, padding: int = 0
) -> jax.Array:
    """``F.avg_pool2d`` with ``count_include_pad=True`` (its default), NHWC: the window
    sum over zero padding divided by the window size, as ``nn.avg_pool`` computes it
    (written out: jax2onnx replaces ``nn.avg_pool`` by one that takes no explicit padding)."""
    pads = ((0, 0), (padding, padding), (padding, padding), (0, 0))
    summed = jax.lax.reduce_window(x, 0.0, jax.lax.add, (1, window, window, 1), (1, stride, stride, 1), pads)
    return summed / (window * window)


def _align_corners_axis(x: jax.Array, axis: int, size: int) -> jax.Array:
    """Linear resampling of one axis to ``size`` samples, corners aligned."""
    in_size = x.shape[axis]
    if in_size == size:
        return x
    if size == 1 or in_size == 1:
        positions = jnp.zeros((size,), jnp.float32)
    else:
        positions = jnp.arange(size, dtype=jnp.float32) * ((in_size - 1) / (size - 1))
    lower = jnp.clip(jnp.floor(positions).astype(jnp.int32), 0, in_size - 1)
    upper = jnp.minimum(lower + 1, in_size - 1)
    frac = positions - lower.astype(jnp.float32)
    shape = [1] * x.ndim
    shape[axis] = size
    frac = frac.reshape(shape).astype(x.dtype)
    return jnp.take(x, lower, axis=axis) * (1 - frac) + jnp.take(x, upper, axis=axis) * frac


def resize_bilinear_align_corners(x: jax.Array, height: int, width: int) -> jax.Array:
    """``F.interpolate(x, (height, width), mode='bilinear', align_corners=True)``, NHWC."""
    x = _align_corners_axis(x, 1, height)
    return _align_corners_axis(x, 2, width)


def resize_nearest(x: jax.Array, size: Sequence[int]) -> jax.Array:
    """``F.interpolate(x, size, mode='nearest')`` over the spatial axes of NHWC / NDHWC.

    PyTorch's legacy 'nearest' picks source index ``floor(i * in / out)``.
    """
    for axis, out_size in zip(range(1, x.ndim - 1), size):
        in_size = x.shape[axis]
        if in_size != out_size:
            index = jnp.floor(jnp.arange(out_size) * (in_size / out_size)).astype(jnp.int32)
            x = jnp.take(x, jnp.minimum(index, in_size - 1), axis=axis)
    return x
