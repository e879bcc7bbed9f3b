"""Building blocks with PyTorch's numerical semantics, in NHWC.

The official code is PyTorch; these helpers reproduce the exact behaviour of the
PyTorch layers it uses (explicit symmetric padding, InstanceNorm2d without affine
parameters, BatchNorm2d in eval mode, GroupNorm, ``avg_pool2d`` counting padded zeros,
``interpolate(mode='bilinear', align_corners=True)``) so that converted official
weights give the official outputs.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import math
from typing import Any, Iterator, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from selective_jax.parts import onednn

Dtype = Any

NORM_EPS = 1e-5  # PyTorch's default eps for BatchNorm2d / InstanceNorm2d.


CONV3D_LOWERINGS = ("auto", "conv3d", "conv2d")
CONV3D_BLOCK_BYTES = 256 * 2**20  # the planes of output (per batch item) a "conv2d"-lowered 3D conv computes at once
KERNEL_GRADIENTS = ("auto", "xla", "taps")
PATCH_MAX_COLUMNS = 3456  # kernel taps x the windowed operand's channels (3x3 x 384) up to which "taps" takes its patches form
PATCH_BLOCK_BYTES = 4 * 2**20  # the patches one step of that form builds
IN_PLACE_MIN_BYTES = 128 * 2**20  # the maps from which same-shape convs, map_rows and norms go by blocks of rows
IN_PLACE_BLOCK_BYTES = 32 * 2**20  # the rows of such a map one step takes
STEP_TAPS_MIN_MACS = 2**24  # kernel-gradient multiply-adds from which a one-device training step's convs take "taps"
# the bound from which "auto" takes "taps" where traced (None: nowhere)
_TAPS_MIN_MACS = contextvars.ContextVar("prefer_tap_kernel_gradients", default=None)
WINOGRAD_MIN_CHANNELS = (128, 64)  # (in, out) from which a CPU 3x3 conv is a Winograd one
CPU_CONV_FORM_MAX_INPUT_BYTES = 64 * 2**20  # the largest input a Winograd conv takes (its transformed one is 4x)
_CPU_CONV_FORMS = contextvars.ContextVar("cpu_conv_forms", default=None)
_ONEDNN_STEP_CONVS = contextvars.ContextVar("onednn_step_convolutions", default=False)
LOOP_INVARIANTS = "loop_invariants"  # the collection of the convs of loop-invariant inputs (Conv2d)
# XLA:CPU compiles convolutions to Eigen's kernels instead of its default YNNPACK fusions.
_EIGEN_CONVOLUTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}
EIGEN_FORWARD_MIN_PIXELS = 384 * 512  # the smallest forward measured faster with them


def eigen_convolutions() -> dict[str, str] | None:
    """Compiler options for XLA:CPU's Eigen convolutions instead of its default YNNPACK
    kernels (None off CPU), which accumulate float32 less accurately (a 3x3, 128-channel
    conv of values ~50: max error 1.6e-4 against 2.5e-4; PyTorch's CPU kernels 0.7e-4)."""
    return _EIGEN_CONVOLUTIONS if jax.default_backend() == "cpu" else None


def forward_compiler_options(height: int, width: int, dtype: Dtype = jnp.float32) -> dict[str, str] | None:
    """A forward program's options for (padded) images of ``height`` x ``width`` computed
    in ``dtype``: a bfloat16 forward keeps XLA's defaults, whose YNNPACK matrix products
    (the correlations) take bfloat16 (Eigen's convert them to float32: a bfloat16
    12288x3456 by 3456x128 product 48 against 202 ms on a Zen 4 VM); its convolutions are
    oneDNN's (:func:`onednn_applies`). A float32 forward takes
    :func:`eigen_convolutions` from ``EIGEN_FORWARD_MIN_PIXELS``, where they ran faster on
    the 2-core VMs (Selective-RAFT's forward at 384x512, 32 iterations, 18.0 -> 15.5 s;
    Selective-IGEV's 14.9 -> 13.3 s; Selective-IGEV at full resolution 260 -> 150 s, peak
    7.85 -> 6.96 GiB), else XLA's defaults: the tests' tiny models on small images ran
    slower with them (the smoke training test 115 -> 129 s, its two validation forwards
    the only difference). Training steps keep YNNPACK: there the two ran alike at 8
    iterations (Selective-IGEV: 36.1 and 30.3 s against 30.7 and 32.8 s) and Eigen's lost
    at 22 (82.6 s, peak 17.70 GiB against 104.1 s, 18.48 GiB, one process each), and
    IGEV-Stereo's float32 gradient parity holds with YNNPACK's only (``parity.run_parity``)."""
    if jnp.dtype(dtype) == jnp.bfloat16:
        return None
    return eigen_convolutions() if height * width >= EIGEN_FORWARD_MIN_PIXELS else None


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
    the compute dtype. Groups-1 2D convolutions are a :class:`Conv2d`, 3D ones a :class:`Conv3d`
    (``conv3d_lowering``), grouped ones Flax's ``nn.Conv``. Built
    inside a parent's ``@nn.compact``.
    """
    kernel = _per_axis(kernel_size, ndim)
    pad = tuple(k // 2 for k in kernel) if padding is None else _per_axis(padding, ndim)
    if ndim == 3:
        if groups != 1 or dilation != 1:
            raise ValueError(f"3D convolutions take groups=1 and dilation=1, got {groups} and {dilation}")
        return Conv3d(features, kernel, _per_axis(stride, ndim), pad, use_bias, dtype, conv3d_lowering, name=name)
    if groups == 1:
        return Conv2d(features, kernel, _per_axis(stride, ndim), pad, _per_axis(dilation, ndim), use_bias, dtype, name=name)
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


class Conv2d(nn.Module):
    """``nn.Conv2d`` (groups 1) with the parameters of Flax's ``nn.Conv`` (``kernel``
    (kh, kw, in, out), lecun-normal; ``bias``, zeros), computed by :func:`conv2d`, which
    adds the bias itself: inside its loop where it runs in place."""

    features: int
    kernel_size: tuple[int, int]
    strides: tuple[int, int]
    padding: tuple[int, int]
    dilation: tuple[int, int] = (1, 1)
    use_bias: bool = True
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, *inputs: jax.Array | Sequence[jax.Array], constant: Sequence[bool] = ()):
        """The conv of ``inputs`` concatenated along their channels (one input: the conv of it).

        One input may be a sequence of maps: then a list, each map's conv with the other
        inputs, whose share (with the bias) is computed once (IGEV's upsampling of every
        iteration's prediction, merged with one stem). ``constant``: per input, whether
        it is the same in every iteration of the loop that calls this conv (a recurrent
        cell's context). Where the :data:`LOOP_INVARIANTS` collection is mutable (not in
        initialisation), the conv of those inputs (with the bias) is computed and stored
        there; where it holds that conv, it is read from there and only the other inputs
        are convolved (``refinement.py`` computes it once before the iterations).
        Elsewhere ``constant`` changes nothing."""
        each = [i for i, x in enumerate(inputs) if not isinstance(x, jax.Array)]
        if len(each) > 1 or (each and any(constant)):
            raise ValueError("Conv2d takes one sequence of maps at most, and no constant inputs beside it")
        shapes = [x.shape if isinstance(x, jax.Array) else [m.shape for m in x] for x in inputs]
        maps = [m for x in inputs for m in ([x] if isinstance(x, jax.Array) else x)]
        if not inputs or not maps or any(x.ndim != 4 for x in maps):
            raise ValueError(f"Conv2d takes (batch, height, width, channels) maps, got shapes {shapes}")
        if len({x.shape[:-1] for x in maps}) != 1 or (each and len({m.shape for m in inputs[each[0]]}) != 1):
            raise ValueError(f"Conv2d concatenates maps of one size, got shapes {shapes}")
        if constant and len(constant) != len(inputs):
            raise ValueError(f"constant names {len(constant)} inputs, the conv takes {len(inputs)}")
        channels = [(x if isinstance(x, jax.Array) else x[0]).shape[-1] for x in inputs]
        kernel, bias = _kernel_and_bias(self, sum(channels))
        if each:
            shared = tuple(i != each[0] for i in range(len(inputs)))
            rows = _kernel_rows(kernel, channels)
            fixed = self._conv(*_part(inputs, rows, shared, True, self.dtype), bias)
            return [map_rows(jnp.add, self._conv([m.astype(self.dtype)], rows[each[0]], None), fixed)
                    for m in inputs[each[0]]]
        hoisted = any(constant) and not self.is_initializing() and (
            self.has_variable(LOOP_INVARIANTS, "output") or self.is_mutable_collection(LOOP_INVARIANTS)
        )
        if not hoisted:
            return self._conv([x.astype(self.dtype) for x in inputs], kernel, bias)
        rows = _kernel_rows(kernel, channels)
        if self.has_variable(LOOP_INVARIANTS, "output"):
            fixed = self.get_variable(LOOP_INVARIANTS, "output")
        else:
            fixed = self._conv(*_part(inputs, rows, constant, True, self.dtype), bias)
            self.put_variable(LOOP_INVARIANTS, "output", fixed)
        if all(constant):
            return fixed
        return map_rows(jnp.add, self._conv(*_part(inputs, rows, constant, False, self.dtype), None), fixed)

    def _conv(self, inputs, kernel, bias):
        padding = [(p, p) for p in self.padding]
        if len(inputs) == 1:
            return conv2d(inputs[0], kernel, self.strides, padding, self.dilation, bias=bias)
        return conv2d_of_concatenated(inputs, kernel, self.strides, padding, self.dilation, bias=bias)


def _kernel_rows(kernel: jax.Array, channels: Sequence[int]) -> list[jax.Array]:
    """A kernel's input rows, split by the channels of the inputs they take."""
    starts = np.cumsum([0, *channels])
    return [kernel[:, :, start:stop] for start, stop in zip(starts[:-1], starts[1:])]


def _part(inputs, rows, flags, which: bool, dtype):
    """The inputs whose flag is ``which`` (in ``dtype``) and their kernel rows, side by side."""
    chosen = [i for i, flag in enumerate(flags) if flag == which]
    return [inputs[i].astype(dtype) for i in chosen], jnp.concatenate([rows[i] for i in chosen], axis=2)


def _kernel_and_bias(module: nn.Module, in_channels: int) -> tuple[jax.Array, jax.Array | None]:
    """A conv module's ``kernel`` (*kernel_size, in, out), lecun-normal, and ``bias`` (out,),
    zeros, or None without ``use_bias``: float32 parameters in ``module.dtype``, as
    ``nn.Conv`` makes them."""
    shape = (*module.kernel_size, in_channels, module.features)
    kernel = module.param("kernel", nn.initializers.lecun_normal(), shape, jnp.float32).astype(module.dtype)
    if not module.use_bias:
        return kernel, None
    return kernel, module.param("bias", nn.initializers.zeros, (module.features,), jnp.float32).astype(module.dtype)


@contextlib.contextmanager
def prefer_tap_kernel_gradients(prefer: bool = True, min_macs: int = 0) -> Iterator[None]:
    """When ``prefer``, convolutions traced inside whose kernel gradient takes at least
    ``min_macs`` multiply-adds take ``kernel_gradient`` "auto" as "taps" on CPU
    (:func:`resolve_kernel_gradient`): the training step, compiled once and run many
    times (from :data:`STEP_TAPS_MIN_MACS`), and the body of a rolled loop (every one).
    Nested, the lower bound holds inside. A trace-time setting: enter it inside the
    jitted function."""
    current = _TAPS_MIN_MACS.get()
    if prefer:
        current = min_macs if current is None else min(current, min_macs)
    token = _TAPS_MIN_MACS.set(current)
    try:
        yield
    finally:
        _TAPS_MIN_MACS.reset(token)


def resolve_kernel_gradient(kernel_gradient: str, macs: int | None = None) -> str:
    """``"auto"``: ``"taps"`` on CPU inside :func:`prefer_tap_kernel_gradients` for a
    kernel gradient of ``macs`` multiply-adds (None: unknown, as with symbolic sizes) at
    least its bound, ``"xla"`` otherwise. XLA:CPU computes a 2D convolution's kernel
    gradient as a convolution whose window is the whole image, at 10-70 GFLOP/s (a 3x3
    64 -> 64 conv at 320x736: 0.7-2 s against a 0.22 s forward), and 7-60x slower again
    inside a rolled loop (jax-ml/jax#12868), small maps too; as matrix products (one per
    kernel tap, or per block of rows of input patches where a tap has few channels) it
    runs 1.1-3x faster at training sizes and as fast inside loops, but costs 0.1-0.9 s
    more to compile per convolution. Outside loops, below :data:`STEP_TAPS_MIN_MACS`
    (2**24) multiply-adds, either form takes a millisecond or two (a 3x3 16 -> 16 conv at
    2x8x16: 0.69 against 0.57 ms, compiled in 0.15 against 0.30 s): the tiny models of
    tests, whose training step compiles in 19 instead of 35 s, and at training sizes a few
    heads and coarse 1x1 convs. cuDNN and TPUs have their own kernels."""
    if kernel_gradient not in KERNEL_GRADIENTS:
        raise ValueError(f"kernel_gradient must be one of {KERNEL_GRADIENTS}, got {kernel_gradient!r}")
    if kernel_gradient == "auto":
        least = _TAPS_MIN_MACS.get()
        preferred = least is not None and (macs is None or macs >= least)
        return "taps" if jax.default_backend() == "cpu" and preferred else "xla"
    return kernel_gradient


def _kernel_gradient_macs(x, kernel, strides, padding, dilation) -> int | None:
    """Multiply-adds of a 2D conv's kernel gradient (as of its forward); None for symbolic sizes."""
    if not has_concrete_sizes(x):
        return None
    batch, height, width, _ = x.shape
    kh, kw, cin, cout = kernel.shape
    out = [(size + lo + hi - d * (k - 1) - 1) // s + 1
           for size, (lo, hi), d, k, s in zip((height, width), padding, dilation, (kh, kw), strides)]
    return batch * out[0] * out[1] * kh * kw * cin * cout


def conv2d(
    x: jax.Array,
    kernel: jax.Array,
    strides: Sequence[int] = (1, 1),
    padding: Sequence[tuple[int, int]] = ((0, 0), (0, 0)),
    dilation: Sequence[int] = (1, 1),
    kernel_gradient: str = "auto",
    bias: jax.Array | None = None,
) -> jax.Array:
    """A 2D convolution, NHWC with an HWIO kernel (groups 1): ``lax.conv_general_dilated``
    forward and input gradient; ``kernel_gradient`` "taps"
    (:func:`resolve_kernel_gradient`) computes the kernel gradient as, for each tap
    (i, j), the product of the output gradient and the input window that tap meets,
    summed over batch and space: the same products summed in another order, accumulated
    in at least float32. ``bias`` (out,), if given, is added to the output. A large
    same-shape conv runs in place (:func:`_conv2d_in_place`); where nothing
    differentiates it, a CPU conv is oneDNN's in bfloat16 (:func:`onednn_applies`) and in
    the refinement iterations a Winograd one in float32 (:func:`winograd_applies`)."""
    strides, dilation = tuple(strides), tuple(dilation)
    padding = tuple((int(lo), int(hi)) for lo, hi in padding)
    whole = _whole_conv2d(x, kernel, strides, padding, dilation, kernel_gradient)
    rows = _in_place_conv_rows(x, kernel, strides, padding, dilation)
    if rows is not None:
        return where_not_differentiated(whole, functools.partial(_conv2d_in_place, padding=padding, rows=rows))(x, kernel, bias)
    if onednn_applies(x, kernel):
        onednn_conv = functools.partial(_onednn_conv2d, strides=strides, padding=padding, dilation=dilation)
        return where_not_differentiated(whole, onednn_conv)(x, kernel, bias)
    if winograd_applies(x, kernel, strides, padding, dilation):
        return where_not_differentiated(whole, _winograd_conv2d)(x, kernel, bias)
    return whole(x, kernel, bias)


def conv2d_of_concatenated(
    inputs: Sequence[jax.Array],
    kernel: jax.Array,
    strides: Sequence[int] = (1, 1),
    padding: Sequence[tuple[int, int]] = ((0, 0), (0, 0)),
    dilation: Sequence[int] = (1, 1),
    bias: jax.Array | None = None,
) -> jax.Array:
    """:func:`conv2d` of ``inputs`` concatenated along their channels: where it is
    differentiated or the concatenation would be a large map (:func:`is_large_map`), the sum
    of each input's conv with its rows of the kernel (:func:`_conv2d_by_parts`), the
    concatenation never built. A recurrent cell's gates take [h, x]: at full resolution
    Selective-IGEV's 1/4 level concatenated 512 channels, 0.68 GiB, per gate and branch, and
    a training step kept every iteration's concatenations for its backward pass beside the
    parts they copy (Selective-RAFT's 4-iteration step at 320x736: plan 4.96 -> 4.22 GiB, as
    fast). Elsewhere (a forward on small maps) one conv of the concatenation, as fast and
    open to Winograd's form (:func:`winograd_applies`), or where oneDNN's convs apply
    (:func:`onednn_applies`) a chain of them, each adding the partial sum before it
    (:func:`_onednn_conv2d_by_parts`)."""
    strides, dilation = tuple(strides), tuple(dilation)
    padding = tuple((int(lo), int(hi)) for lo, hi in padding)
    by_parts = functools.partial(_conv2d_by_parts, strides=strides, padding=padding, dilation=dilation)
    shape = (*inputs[0].shape[:-1], sum(x.shape[-1] for x in inputs))
    if is_large_map(jax.ShapeDtypeStruct(shape, inputs[0].dtype)):
        return by_parts(tuple(inputs), kernel, bias)

    if all(onednn_applies(x, kernel) for x in inputs):
        forward = functools.partial(_onednn_conv2d_by_parts, strides=strides, padding=padding, dilation=dilation)
    else:
        def forward(inputs, kernel, bias):
            return conv2d(jnp.concatenate(inputs, axis=-1), kernel, strides, padding, dilation, bias=bias)

    return where_not_differentiated(by_parts, forward)(tuple(inputs), kernel, bias)


def _conv2d_by_parts(inputs, kernel, bias, strides, padding, dilation):
    """The sum over ``inputs`` of each one's conv with its rows of ``kernel``: the same
    products per output pixel as the conv of their concatenation, summed in another order.
    The kernel rows of every input after the first depend on the sum so far (:func:`after`):
    one partial output is alive at a time, and inside a loop a constant input's conv (the
    context's) is not hoisted out of it, its output alive across the loop. Where the
    kernel gradient is "taps" (:func:`resolve_kernel_gradient`, for the whole conv's
    size), one for the whole kernel (:func:`_conv2d_parts_tap_gradient`)."""
    macs = [_kernel_gradient_macs(x, rows, strides, padding, dilation)
            for x, rows in zip(inputs, _kernel_rows(kernel, [x.shape[-1] for x in inputs]))]
    if resolve_kernel_gradient("auto", None if None in macs else sum(macs)) == "taps":
        total = _conv2d_parts_tap_gradient(tuple(inputs), kernel, strides, padding, dilation)
    else:
        total = _sum_of_part_convs(inputs, kernel, _lax_conv2d, strides, padding, dilation)
    return total if bias is None else map_rows(jnp.add, total, bias.reshape(1, 1, 1, -1))


def _sum_of_part_convs(inputs, kernel, part_conv, strides, padding, dilation):
    """``part_conv(x, rows, ...)`` of each input and its kernel rows, summed in order, each
    after the sum before it (:func:`_conv2d_by_parts`)."""
    total = None
    for x, part in zip(inputs, _kernel_rows(kernel, [x.shape[-1] for x in inputs])):
        part = part if total is None else after(part, total)
        y = part_conv(x, part, strides, padding, dilation)
        total = y if total is None else map_rows(jnp.add, total, y)
    return total


def _lax_conv2d(x, kernel, strides, padding, dilation):
    """``lax.conv_general_dilated``, NHWC/HWIO; on CPU a 1x1 kernel's conv is a matrix
    product over the channels (:func:`_pointwise_conv2d`)."""
    if kernel.shape[:2] == (1, 1) and jax.default_backend() == "cpu":
        return _pointwise_conv2d(x, kernel, strides, padding)
    return jax.lax.conv_general_dilated(
        x, kernel, strides, padding, rhs_dilation=dilation, dimension_numbers=onednn.NHWC_HWIO
    )


def _pointwise_conv2d(x, kernel, strides, padding):
    """A 1x1 conv as the product of the (padded, strided) pixels and the kernel's one
    tap: the same products per output pixel. XLA:CPU's 1x1 convolutions run at half its
    matrix products' speed forward and a quarter for the gradients (128 -> 128 at
    80x184: 6.6 against 3.1 ms forward, 30.9 against 7.9 ms for both gradients); in a
    training step the two ran alike, and the step's plan took less memory (Selective-IGEV,
    22 iterations: 12.54 -> 11.15 GiB). Accumulated in at least float32: XLA:CPU's products
    of bfloat16 to bfloat16 convert both to float32, its products to float32 take them as
    they are (on a Zen 4 VM a 12288x1152 by 1152x128 one, 65 against 18 ms)."""
    if any(lo or hi for lo, hi in padding):
        x = _pad_spatial(x, padding)
    x = x[:, ::strides[0], ::strides[1]]
    accumulate = jnp.promote_types(x.dtype, jnp.float32)
    return jax.lax.dot_general(x, kernel[0, 0], (((3,), (0,)), ((), ())), preferred_element_type=accumulate).astype(x.dtype)


def _whole_conv2d(x, kernel, strides, padding, dilation, kernel_gradient="auto"):
    """:func:`_conv2d_whole` ``(x, kernel, bias)`` with the kernel gradient resolved for
    this conv's size (:func:`resolve_kernel_gradient`): no in-place or Winograd form."""
    kernel_gradient = resolve_kernel_gradient(kernel_gradient, _kernel_gradient_macs(x, kernel, strides, padding, dilation))
    return functools.partial(
        _conv2d_whole, strides=strides, padding=padding, dilation=dilation, kernel_gradient=kernel_gradient
    )


def _conv2d_whole(x, kernel, bias, strides, padding, dilation, kernel_gradient):
    if kernel_gradient == "taps":
        y = _conv2d_parts_tap_gradient((x,), kernel, strides, padding, dilation)
    else:
        y = _lax_conv2d(x, kernel, strides, padding, dilation)
    # In place on a large output: XLA:CPU writes an elementwise result to a new buffer.
    return y if bias is None else map_rows(jnp.add, y, bias.reshape(1, 1, 1, -1))


def where_not_differentiated(whole, other):
    """``other`` (computing what ``whole`` does, in less memory or time) where nothing
    differentiates it, else ``whole``, forward and backward: a differentiated ``whole``
    keeps its inputs for the backward pass anyway, so a loop over blocks would save no
    memory, and a loop's own reverse pass would keep every step's carry (a Winograd conv:
    :func:`winograd_applies`)."""
    function = jax.custom_vjp(other)
    function.defvjp(lambda *args: jax.vjp(whole, *args), lambda vjp, grad: vjp(grad))
    return function


def after(x: jax.Array, dependency: jax.Array) -> jax.Array:
    """``x``, computed after ``dependency``: plus a zero made from one of its entries (NaN
    where that entry is NaN; no gradient). XLA:CPU removes optimisation barriers before
    it schedules, so only a data dependency orders two computations."""
    first = dependency[(0,) * dependency.ndim]
    zero = jax.lax.stop_gradient(jnp.minimum(jnp.abs(first), 0.0)).astype(x.dtype)
    return x + zero


def has_concrete_sizes(x: jax.Array) -> bool:
    """``x``'s sizes are integers, not jax.export's symbolic ones (which compare with no limit)."""
    return all(isinstance(size, int) for size in x.shape)


def _nbytes(x: jax.Array) -> int:
    return math.prod(x.shape) * jnp.dtype(x.dtype).itemsize


def is_large_map(x: jax.Array) -> bool:
    """``x`` takes at least ``IN_PLACE_MIN_BYTES`` and its sizes are concrete
    (:func:`has_concrete_sizes`)."""
    return has_concrete_sizes(x) and _nbytes(x) >= IN_PLACE_MIN_BYTES


def large_map_rows(x: jax.Array, least: int = 1) -> int | None:
    """Where ``x`` is large (:func:`is_large_map`): the most rows (axis 1), a divisor of
    their number and at least ``least``, taking at most ``IN_PLACE_BLOCK_BYTES``; else None."""
    if not is_large_map(x):
        return None
    nbytes = _nbytes(x)
    rows, row_bytes = x.shape[1], nbytes // x.shape[1]
    fits = [r for r in range(least, rows + 1) if rows % r == 0 and r * row_bytes <= IN_PLACE_BLOCK_BYTES]
    return max(fits) if fits else None


def map_rows(function, first: jax.Array, *others: jax.Array) -> jax.Array:
    """``function(first, *others)``, an elementwise function that returns ``first``'s shape,
    of ``others`` of ``first``'s shape or broadcast against it with one row. Where
    ``first`` is large (:func:`large_map_rows`) and the result has its dtype, a loop over blocks of rows writes
    each block's result over ``first``'s: the result is computed once, in ``first``'s buffer
    where ``first`` is not used again, while XLA would recompute a cheap elementwise result
    inside each consumer it fuses into, keeping that result's inputs (whole maps) alive."""
    rows = large_map_rows(first)
    if rows is None or jax.eval_shape(function, first, *others).dtype != first.dtype:
        return function(first, *others)

    def blocked(first, *others):
        def block(index, out):
            top = index * rows
            inputs = [
                jax.lax.dynamic_slice_in_dim(a, top, rows, axis=1) if a.shape[1] == first.shape[1] else a
                for a in (out, *others)
            ]
            return jax.lax.dynamic_update_slice_in_dim(out, function(*inputs).astype(first.dtype), top, axis=1)

        return jax.lax.fori_loop(0, first.shape[1] // rows, block, first)

    return where_not_differentiated(function, blocked)(first, *others)


def _in_place_conv_rows(x, kernel, strides, padding, dilation) -> int | None:
    """The output rows per step where :func:`_conv2d_in_place` applies: a stride-1,
    undilated conv whose output has the input's shape (odd kernel height, symmetric row
    padding) and a large input (:func:`large_map_rows`, at least the row padding); else None."""
    kh, kw, in_channels, out_channels = kernel.shape
    same_shape = (
        strides == (1, 1) and dilation == (1, 1) and in_channels == out_channels
        and padding[0] == ((kh - 1) // 2,) * 2 and sum(padding[1]) == kw - 1
    )
    return large_map_rows(x, max(padding[0][0], 1)) if same_shape else None


def _conv2d_in_place(x, kernel, bias, padding, rows):
    """A same-shape stride-1 conv (:func:`_in_place_conv_rows`) computed by a loop over
    blocks of ``rows`` output rows, each written over the input rows it replaces: the
    input's buffer becomes the output's where the input is not used again (XLA updates a
    loop's carry in place), so a full-resolution 64-channel map (1.4 GiB at 1984x2880)
    is not alive twice. A block reads the input rows it covers, the ``padding`` rows
    below (not yet overwritten) and the ones above, kept from the block before. The
    products per output pixel are the whole conv's."""
    batch, height, width, channels = x.shape
    halo = padding[0][0]
    blocks = height // rows

    def block(index, carry):
        out, previous = carry
        top = index * rows
        above = previous[:, rows:rows + halo]
        inputs = jax.lax.dynamic_slice_in_dim(out, top, rows, axis=1)
        below = jax.lax.dynamic_slice_in_dim(out, jnp.minimum(top + rows, height - halo), halo, axis=1)
        below = jnp.where(index < blocks - 1, below, jnp.zeros_like(below))
        window = jnp.concatenate([above, inputs, below], axis=1)
        rows_out = _forward_conv2d(window, kernel, (1, 1), ((0, 0), padding[1]), (1, 1), bias)
        # The window is carried, and the next block's rows above cut from it: cut from
        # the input, they would be read after the update, which XLA keeps apart by
        # copying the whole carry.
        return jax.lax.dynamic_update_slice_in_dim(out, rows_out.astype(x.dtype), top, axis=1), window

    first = jnp.zeros((batch, rows + 2 * halo, width, channels), x.dtype)
    return jax.lax.fori_loop(0, blocks, block, (x, first))[0]


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _conv2d_parts_tap_gradient(inputs, kernel, strides, padding, dilation):
    """The conv of ``inputs`` concatenated, by parts (:func:`_conv2d_by_parts`; one input:
    its conv), whose kernel gradient is "taps": one for the whole kernel
    (:func:`_tap_kernel_gradient`), the parts sharing their output gradient, which each
    part's own would cut into windows again. Inside :func:`onednn_step_convolutions` the
    forward and the input gradients are oneDNN's convolutions where they apply
    (:func:`_step_conv_by_parts`)."""
    return _step_conv_by_parts(inputs, kernel, strides, padding, dilation)


def _conv2d_parts_tap_gradient_fwd(inputs, kernel, strides, padding, dilation):
    return _step_conv_by_parts(inputs, kernel, strides, padding, dilation), (inputs, kernel)


def _conv2d_parts_tap_gradient_bwd(strides, padding, dilation, residuals, out_grad):
    inputs, kernel = residuals
    x_grads = _input_gradients(inputs, kernel, strides, padding, dilation, out_grad)
    kernel_grad = _tap_kernel_gradient(inputs, out_grad, kernel.shape, strides, padding, dilation)
    return tuple(x_grads), kernel_grad.astype(kernel.dtype)


_conv2d_parts_tap_gradient.defvjp(_conv2d_parts_tap_gradient_fwd, _conv2d_parts_tap_gradient_bwd)


def _input_gradients(inputs, kernel, strides, padding, dilation, out_grad) -> list[jax.Array]:
    """The input gradient of each input's conv with its rows of ``kernel``: XLA's, or for
    a strided conv of more than one tap its stride phases' (:func:`_strided_input_gradient`)."""
    grads = []
    for x, rows in zip(inputs, _kernel_rows(kernel, [x.shape[-1] for x in inputs])):
        if strides != (1, 1) and dilation == (1, 1) and rows.shape[:2] != (1, 1):
            grads.append(_strided_input_gradient(out_grad, rows, x.shape, strides, padding))
            continue
        flipped_padding = tuple((k - 1 - lo, k - 1 - hi) for k, (lo, hi) in zip(rows.shape[:2], padding))
        if (strides == (1, 1) and dilation == (1, 1) and min(min(pad) for pad in flipped_padding) >= 0
                and _onednn_float32_applies(out_grad, rows)):
            # A stride-1 conv's input gradient is the conv of the output gradient with the
            # kernel turned round (taps flipped, in and out swapped), padded by k - 1 - p.
            flipped = rows[::-1, ::-1].transpose(0, 1, 3, 2)
            grads.append(onednn.onednn_conv2d(out_grad, flipped, (1, 1), flipped_padding, (1, 1)))
            continue
        _, input_vjp = jax.vjp(lambda x, rows=rows: _lax_conv2d(x, rows, strides, padding, dilation), x)
        grads.append(input_vjp(out_grad)[0])
    return grads


def _phase_taps(phase: int, stride: int, size: int, pad_lo: int) -> tuple[list[int], int]:
    """Along one axis of a conv of ``stride`` and kernel ``size``, the input pixels
    ``stride * m + phase`` meet the taps ``t0 + stride * u`` at the outputs ``m + shift - u``:
    those taps, last first, and ``shift``."""
    first = (phase + pad_lo) % stride
    return list(range(first, size, stride))[::-1], (phase + pad_lo - first) // stride


def _strided_input_gradient(out_grad, kernel, in_shape, strides, padding):
    """The input gradient of a strided undilated conv (NHWC, HWIO ``kernel``) by stride
    phases: the input pixels of one phase (``strides * m + phase``) each meet the output
    gradient through the same few taps, so their gradient is a stride-1 conv of the output
    gradient with those taps (a 3x3 stride-2 kernel: 2x2, 2x1, 1x2 and 1x1 ones), and the
    phases interleaved are the whole gradient: the same products summed per input pixel.
    XLA:CPU's is a convolution of the output gradient dilated by the stride, on one core:
    a 3x3 stride-2 64 -> 96 conv at 320x736, 248-312 against 147-166 ms; 96 -> 128 at
    160x368, 65-90 against 44-65 ms."""
    batch, in_h, in_w, in_channels = in_shape
    per_axis = tuple(zip(strides, kernel.shape[:2], padding, (in_h, in_w), out_grad.shape[1:3]))
    rows = [-(-size // stride) for stride, _, _, size, _ in per_axis]  # per phase, the last one padded
    phases = []
    for phase_h in range(strides[0]):
        row = []
        for phase_w in range(strides[1]):
            taps, pads, counts = [], [], []
            for phase, (stride, size, (pad_lo, _), in_size, out_size) in zip((phase_h, phase_w), per_axis):
                axis_taps, shift = _phase_taps(phase, stride, size, pad_lo)
                count = -(-(in_size - phase) // stride)
                low = len(axis_taps) - 1 - shift
                taps.append(axis_taps)
                pads.append((low, count + len(axis_taps) - 1 - out_size - low))
                counts.append(count)
            if taps[0] and taps[1]:
                sub_kernel = kernel[np.array(taps[0])][:, np.array(taps[1])].transpose(0, 1, 3, 2)
                gradient = _step_conv(_pad_spatial(out_grad, pads), sub_kernel, (1, 1), ((0, 0), (0, 0)), (1, 1))
            else:  # a stride beyond the kernel: pixels no tap meets
                gradient = jnp.zeros((batch, *counts, in_channels), out_grad.dtype)
            row.append(jnp.pad(gradient, ((0, 0), (0, rows[0] - counts[0]), (0, rows[1] - counts[1]), (0, 0))))
        phases.append(jnp.stack(row, axis=3))
    interleaved = jnp.stack(phases, axis=2).reshape(batch, rows[0] * strides[0], rows[1] * strides[1], in_channels)
    return interleaved[:, :in_h, :in_w]


def _shifts_out_grad(strides, in_channels: int, out_channels: int) -> bool:
    """Whether a kernel gradient cuts its per-tap windows from the output gradient (a
    stride-1 conv that narrows: fewer channels to copy) rather than from the input."""
    return strides == (1, 1) and out_channels < in_channels


def _tap_kernel_gradient(inputs, out_grad, kernel_shape, strides, padding, dilation):
    """The "taps" kernel gradient of the conv of ``inputs`` concatenated (their channels
    in order, ``kernel_shape`` the whole kernel's): by patches where the windowed operand's
    taps x channels are at most ``PATCH_MAX_COLUMNS``, else one product per tap and input."""
    kh, kw, in_channels, out_channels = kernel_shape
    windowed = out_channels if _shifts_out_grad(strides, in_channels, out_channels) else in_channels
    if 1 < kh * kw and kh * kw * windowed <= PATCH_MAX_COLUMNS:
        return _kernel_gradient_by_patches(inputs, out_grad, kernel_shape, strides, padding, dilation)
    return jnp.concatenate([
        _kernel_gradient_by_taps(x, out_grad, (kh, kw, x.shape[-1], out_channels), strides, padding, dilation)
        for x in inputs
    ], axis=2)


def _pad_spatial(array, pads):
    """``array`` (NHWC) zero-padded by ``pads`` ((lo, hi) per spatial axis)."""
    return jax.lax.pad(array, jnp.zeros((), array.dtype), ((0, 0, 0), (*pads[0], 0), (*pads[1], 0), (0, 0, 0)))


def _strided_window(array, top, left, size, step):
    """``array[:, top + step[0] * a, left + step[1] * b]`` for ``a, b`` in ``size``."""
    return array[:, top:top + step[0] * (size[0] - 1) + 1:step[0], left:left + step[1] * (size[1] - 1) + 1:step[1]]


def _kernel_gradient_by_taps(x, out_grad, kernel_shape, strides, padding, dilation):
    """``sum over batch and output pixels p of x[s * p + tap] (outer) out_grad[p]``, one
    matrix product per tap. The operand shifted per tap is a window copy; with stride 1
    that can be the output gradient instead of the input (``out_grad[q - tap]`` against
    ``x[q]``), the one with fewer channels, which moves less memory."""
    kh, kw, in_channels, out_channels = kernel_shape
    _, out_h, out_w, _ = out_grad.shape
    _, in_h, in_w, _ = x.shape
    accumulate = jnp.promote_types(x.dtype, jnp.float32)

    def windows(array, pads, starts, size, step):
        padded = _pad_spatial(array, pads)
        for top, left in starts:
            yield _strided_window(padded, top, left, size, step)

    taps = [(i * dilation[0], j * dilation[1]) for i in range(kh) for j in range(kw)]
    shift_out_grad = _shifts_out_grad(strides, in_channels, out_channels)
    if shift_out_grad:
        # out_grad[q - tap + pad_lo], zero outside the output, for every input pixel q.
        low = [(k - 1) * d - p[0] for k, d, p in zip((kh, kw), dilation, padding)]
        high = [p[0] + n - m for p, n, m in zip(padding, (in_h, in_w), (out_h, out_w))]
        starts = [(low[0] + padding[0][0] - top, low[1] + padding[1][0] - left) for top, left in taps]
        shifted = windows(out_grad, tuple(zip(low, high)), starts, (in_h, in_w), (1, 1))
        fixed, channels = x.reshape(-1, in_channels), out_channels
    else:
        shifted = windows(x, padding, taps, (out_h, out_w), strides)
        fixed, channels = out_grad.reshape(-1, out_channels), in_channels
    # Each product is (out, in): the output gradient's rows on the left, XLA:CPU's fast order.
    products = []
    for window in shifted:
        window = window.reshape(-1, channels)
        lhs, rhs = (window, fixed) if shift_out_grad else (fixed, window)
        products.append(jax.lax.dot_general(lhs, rhs, (((0,), (0,)), ((), ())), preferred_element_type=accumulate))
    return jnp.stack(products).reshape(kh, kw, out_channels, in_channels).transpose(0, 1, 3, 2)


def _kernel_gradient_by_patches(inputs, out_grad, kernel_shape, strides, padding, dilation):
    """:func:`_kernel_gradient_by_taps` of the conv of ``inputs`` concatenated, where the
    windowed operand's kernel taps x channels are at most ``PATCH_MAX_COLUMNS``: a loop
    over blocks of rows, each one product of the windowed operand's patches (every tap's
    window side by side, ``PATCH_BLOCK_BYTES`` at most) and the other operand's block,
    summed. The windows are cut from the output gradient where the conv narrows
    (:func:`_shifts_out_grad`: ``out_grad[q - tap]`` against ``x[q]``, blocks of input rows),
    else from the input (blocks of output rows); the inputs are concatenated block by block.
    A per-tap product with few channels on both sides runs far below the CPU's speed
    (a 7x7 3 -> 64 convolution at 320x736: 0.7 s against 0.09 s; 3x3 64 -> 64: 0.7 against
    0.4 s), and so does one of 128 (3x3 128 -> 128 at 80x184: 74-76 against 34-53 ms);
    all patches at once would be the operand times the taps in memory (and ran slower: 96
    ms). Patches of the output gradient serve a conv by parts at once: a recurrent gate's
    3x3 conv of three 128-channel parts to 128 at 80x184, 105-115 ms as three kernel
    gradients by input patches against 82-84 ms; 512 -> 128, 125-138 ms per tap against
    106-111 ms."""
    kh, kw, in_channels, out_channels = kernel_shape
    batch, out_h, out_w, _ = out_grad.shape
    _, in_h, in_w, _ = inputs[0].shape
    accumulate = jnp.promote_types(inputs[0].dtype, jnp.float32)
    shift_out_grad = _shifts_out_grad(strides, in_channels, out_channels)
    if shift_out_grad:
        # Tap (i, j) meets out_grad[q - tap + pad_lo] at input pixel q: the padded output
        # gradient's rows from (kh - 1 - i) * dilation on, for each block of input rows.
        low = [(k - 1) * d - p[0] for k, d, p in zip((kh, kw), dilation, padding)]
        high = [p[0] + n - m for p, n, m in zip(padding, (in_h, in_w), (out_h, out_w))]
        windowed, fixed = (_pad_spatial(out_grad, tuple(zip(low, high))),), inputs
        block_h, block_w, step, channels = in_h, in_w, (1, 1), out_channels
        offsets = [((kh - 1 - i) * dilation[0], (kw - 1 - j) * dilation[1]) for i in range(kh) for j in range(kw)]
    else:
        windowed, fixed = tuple(_pad_spatial(x, padding) for x in inputs), (out_grad,)
        block_h, block_w, step, channels = out_h, out_w, strides, in_channels
        offsets = [(i * dilation[0], j * dilation[1]) for i in range(kh) for j in range(kw)]
    row_bytes = batch * block_w * kh * kw * channels * out_grad.dtype.itemsize
    rows = max([r for r in range(1, block_h + 1) if block_h % r == 0 and r * row_bytes <= PATCH_BLOCK_BYTES] or [1])
    span = step[0] * (rows - 1) + dilation[0] * (kh - 1) + 1  # the windowed operand's rows one block reads

    def concatenated(arrays):
        return arrays[0] if len(arrays) == 1 else jnp.concatenate(arrays, axis=-1)

    def add_block(index, total):
        block = concatenated([jax.lax.dynamic_slice_in_dim(a, index * rows * step[0], span, axis=1) for a in windowed])
        others = concatenated([jax.lax.dynamic_slice_in_dim(a, index * rows, rows, axis=1) for a in fixed])
        windows = [_strided_window(block, top, left, (rows, block_w), step) for top, left in offsets]
        patches = jnp.concatenate(windows, axis=-1).reshape(-1, kh * kw * channels)
        others = others.reshape(-1, others.shape[-1])
        lhs, rhs = (patches, others) if shift_out_grad else (others, patches)
        return total + jax.lax.dot_general(lhs, rhs, (((0,), (0,)), ((), ())), preferred_element_type=accumulate)

    shape = (kh * kw * out_channels, in_channels) if shift_out_grad else (out_channels, kh * kw * in_channels)
    total = jax.lax.fori_loop(0, block_h // rows, add_block, jnp.zeros(shape, accumulate))
    if shift_out_grad:
        return total.reshape(kh, kw, out_channels, in_channels).transpose(0, 1, 3, 2)
    return total.reshape(out_channels, kh, kw, in_channels).transpose(1, 2, 3, 0)


@contextlib.contextmanager
def cpu_conv_forms(enabled: bool = True) -> Iterator[None]:
    """Whether convolutions traced inside may take the CPU forms: Winograd's in float32
    (:func:`winograd_applies`), where on, and oneDNN's in bfloat16 (:func:`onednn_applies`)
    unless off. The refinement iterations turn it on (``refinement.py``: their
    convolutions run once per iteration; an encoder's run once, at sizes where Winograd's
    transformed input would add to the peak memory of a full-resolution forward). Off, it
    holds inside: every 2D convolution is then XLA's, as for an exported program, whose
    runtime has its own. A trace-time setting: enter it around the tracing."""
    token = _CPU_CONV_FORMS.set(enabled and _CPU_CONV_FORMS.get() is not False)
    try:
        yield
    finally:
        _CPU_CONV_FORMS.reset(token)


def onednn_applies(x: jax.Array, kernel: jax.Array) -> bool:
    """Whether :func:`conv2d` computes a conv as oneDNN's (:func:`onednn.onednn_conv2d`)
    where nothing differentiates it: on CPU where this jaxlib runs it
    (:func:`onednn.available`), input and kernel in bfloat16 on a CPU with bfloat16
    instructions (:func:`onednn.has_bfloat16_kernels`), concrete sizes, not inside
    ``cpu_conv_forms(False)``. XLA:CPU has no bfloat16 convolution: it converts the input
    and kernel to float32 and back; oneDNN's bfloat16 kernels ran 2.4-3.8x faster on a
    Zen 4 VM (3x3, 384 -> 128 at 96x128: 27.6 against 73.1 ms; 64 -> 64 at 384x512: 36.9
    against 139.9), as fast as torch's. GPUs and TPUs keep XLA's."""
    return (
        x.dtype == jnp.bfloat16 and kernel.dtype == jnp.bfloat16 and onednn.has_bfloat16_kernels()
        and _onednn_runs(x)
    )


def _onednn_runs(x: jax.Array) -> bool:
    """On CPU where this jaxlib runs oneDNN's convolution (:func:`onednn.available`), for an
    input of concrete sizes, not inside ``cpu_conv_forms(False)``."""
    return (
        _CPU_CONV_FORMS.get() is not False and jax.default_backend() == "cpu" and has_concrete_sizes(x)
        and onednn.available()
    )


@contextlib.contextmanager
def onednn_step_convolutions(enabled: bool = True) -> Iterator[None]:
    """Whether the float32 convolutions traced inside whose kernel gradient is "taps"
    (:func:`resolve_kernel_gradient`: a one-device CPU training step's) compute their
    forward and input gradients as oneDNN's convolutions where they apply
    (:func:`_onednn_float32_applies`). On a 2-core Zen 5 VM, one conv at 80x184, medians of
    nine: forward 3x3 128 -> 127 19.8 -> 13.2 ms, the input gradient of a recurrent gate's
    (384 -> 128) 46.7 -> 37.8 ms; Selective-IGEV's 22-iteration step at 320x736 22.8 -> 21.3 s
    (both compiled in one process, alternated, three rounds: 0.93-0.94x, the same loss). XLA's
    and oneDNN's float32 kernels round alike (~1e-6 of the output's scale apart). Off in a
    step sharded over several devices, whose partitioner does not know the custom call. A
    program with it cannot enter jax's persistent compilation cache (``onednn``). A
    trace-time setting: enter it inside the jitted function."""
    token = _ONEDNN_STEP_CONVS.set(enabled)
    try:
        yield
    finally:
        _ONEDNN_STEP_CONVS.reset(token)


def _onednn_float32_applies(x: jax.Array, kernel: jax.Array) -> bool:
    """Inside :func:`onednn_step_convolutions`, a float32 input and kernel of more than one
    tap (a 1x1 conv is a matrix product already) where oneDNN's convolution runs
    (:func:`_onednn_runs`)."""
    return (
        _ONEDNN_STEP_CONVS.get() and x.dtype == jnp.float32 and kernel.dtype == jnp.float32
        and kernel.shape[:2] != (1, 1) and _onednn_runs(x)
    )


def _step_conv(x, kernel, strides, padding, dilation):
    """One conv of the training step's "taps" convs: oneDNN's where it applies
    (:func:`_onednn_float32_applies`), else :func:`_lax_conv2d`."""
    if _onednn_float32_applies(x, kernel):
        return onednn.onednn_conv2d(x, kernel, strides, padding, dilation)
    return _lax_conv2d(x, kernel, strides, padding, dilation)


def _step_conv_by_parts(inputs, kernel, strides, padding, dilation):
    """:func:`_sum_of_part_convs` of :func:`_lax_conv2d`, or where oneDNN's apply to every
    part (:func:`_onednn_float32_applies`) their chain, each adding the float32 sum before it
    (:func:`_onednn_conv2d_by_parts`: no separate additions)."""
    if all(_onednn_float32_applies(x, kernel) for x in inputs):
        return _onednn_conv2d_by_parts(inputs, kernel, None, strides, padding, dilation)
    return _sum_of_part_convs(inputs, kernel, _lax_conv2d, strides, padding, dilation)


def _onednn_conv2d(x, kernel, bias, strides, padding, dilation):
    return onednn.onednn_conv2d(x, kernel, strides, padding, dilation, bias)


def _onednn_conv2d_by_parts(inputs, kernel, bias, strides, padding, dilation):
    """The conv of ``inputs`` concatenated along their channels, as oneDNN's conv of each
    input with its kernel rows, each adding the float32 partial sum of the ones before
    (the last one the bias too) and rounding once, at the end: no concatenation is
    written and read (Selective-IGEV's gate inputs: 6 per iteration, 5-7 ms each, in
    bfloat16 at 384x512)."""
    total = None
    parts = list(zip(inputs, _kernel_rows(kernel, [x.shape[-1] for x in inputs])))
    for index, (x, part) in enumerate(parts):
        last = index == len(parts) - 1
        total = onednn.onednn_conv2d(x, part, strides, padding, dilation, bias if last else None, total,
                                     None if last else jnp.float32)
    return total


def _forward_conv2d(x, kernel, strides, padding, dilation, bias=None):
    """A conv nothing differentiates (the in-place forms' blocks): oneDNN's where it
    applies (:func:`onednn_applies`), else XLA's; plus ``bias``."""
    if onednn_applies(x, kernel):
        return _onednn_conv2d(x, kernel, bias, strides, padding, dilation)
    y = _lax_conv2d(x, kernel, strides, padding, dilation)
    return y if bias is None else y + bias


def winograd_applies(x, kernel, strides, padding, dilation) -> bool:
    """Whether :func:`conv2d` computes a conv as Winograd's F(2x2, 3x3)
    (:func:`_winograd_3x3`) where nothing differentiates it: inside
    :func:`cpu_conv_forms` (the refinement iterations), on CPU, in float32, a
    stride-1 undilated 3x3 conv padded by 1 with at least ``WINOGRAD_MIN_CHANNELS``
    (in, out) and an input of concrete sizes within ``CPU_CONV_FORM_MAX_INPUT_BYTES`` (the
    recurrent cells' gate convs, not a full-resolution forward's finest levels).
    XLA:CPU's convolutions and its batched matrix products run at about the same
    80-100 GFLOP/s on the 2-core VMs, and Winograd's form takes 16 products for each 2x2
    outputs where the direct one takes 36. Differentiated (the training step), the conv
    stays XLA's: there Winograd's forward and input gradient gained little and took more
    memory. cuDNN chooses its
    own algorithms, Winograd's among them: GPUs and TPUs keep XLA's."""
    if not _CPU_CONV_FORMS.get() or jax.default_backend() != "cpu" or not has_concrete_sizes(x):
        return False
    return (
        x.dtype == jnp.float32 and kernel.dtype == jnp.float32 and kernel.shape[:2] == (3, 3)
        and tuple(strides) == (1, 1) and tuple(dilation) == (1, 1) and tuple(padding) == ((1, 1), (1, 1))
        and kernel.shape[2] >= WINOGRAD_MIN_CHANNELS[0] and kernel.shape[3] >= WINOGRAD_MIN_CHANNELS[1]
        and _nbytes(x) <= CPU_CONV_FORM_MAX_INPUT_BYTES
    )


# Winograd's minimal filtering F(2, 3) (Lavin & Gray, "Fast Algorithms for Convolutional
# Neural Networks", 2016): output = A^T [(G g) * (B^T d)] for an input tile d of 4 and a
# filter g of 3; in 2D, A^T [(G g G^T) * (B^T d B)] A per 4x4 tile, its 2x2 outputs.
_WINOGRAD_INPUT = np.array([[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]])  # B^T
_WINOGRAD_KERNEL = np.array([[1, 0, 0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0, 0, 1]], np.float32)  # G
_WINOGRAD_OUTPUT = np.array([[1, 1, 1, 0], [0, 1, -1, -1]])  # A^T


def _combine(coefficients, terms):
    """``sum(c * t)`` over the nonzero coefficients, each +-1: additions only."""
    total = None
    for coefficient, term in zip(coefficients, terms):
        if coefficient:
            term = term if coefficient > 0 else -term
            total = term if total is None else total + term
    return total


def _winograd_3x3(x, kernel):
    """The stride-1 3x3 conv padded by 1, as Winograd's F(2x2, 3x3): the input cut into
    4x4 tiles two pixels apart (an odd size padded by one more row or column, cropped
    after), each transformed by B^T . B (additions), 16 batched matrix products over the
    channels with the transformed kernel G . G^T, and each product's 2x2 outputs by
    A^T . A (additions). The same sums as the direct conv in another order: float32
    rounding apart (about 1e-6 of the output's scale)."""
    batch, height, width, channels = x.shape
    tiles_h, tiles_w = -(-height // 2), -(-width // 2)
    padded = jnp.pad(x, ((0, 0), (1, 2 * tiles_h - height + 1), (1, 2 * tiles_w - width + 1), (0, 0)))
    rows = [jax.lax.slice_in_dim(padded, r, r + 2 * tiles_h - 1, 2, axis=1) for r in range(4)]
    transformed = []
    for row_coefficients in _WINOGRAD_INPUT:
        row = _combine(row_coefficients, rows)
        columns = [jax.lax.slice_in_dim(row, c, c + 2 * tiles_w - 1, 2, axis=2) for c in range(4)]
        transformed += [_combine(column_coefficients, columns) for column_coefficients in _WINOGRAD_INPUT]
    transformed = jnp.stack(transformed).reshape(16, batch * tiles_h * tiles_w, channels)
    kernel_tiles = jnp.einsum("ia,jb,abco->ijco", _WINOGRAD_KERNEL, _WINOGRAD_KERNEL, kernel).reshape(16, channels, -1)
    products = jnp.einsum("tpc,tco->tpo", transformed, kernel_tiles).reshape(4, 4, batch, tiles_h, tiles_w, -1)
    outputs = []
    for row_coefficients in _WINOGRAD_OUTPUT:
        row = [_combine(row_coefficients, products[:, j]) for j in range(4)]
        outputs.append(jnp.stack([_combine(column_coefficients, row) for column_coefficients in _WINOGRAD_OUTPUT], axis=3))
    out = jnp.stack(outputs, axis=2).reshape(batch, 2 * tiles_h, 2 * tiles_w, -1)
    return out[:, :height, :width]


def _winograd_conv2d(x, kernel, bias):
    y = _winograd_3x3(x, kernel)
    return y if bias is None else y + bias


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


def conv3d(
    x: jax.Array, kernel: jax.Array, strides: Sequence[int], padding: Sequence[int], lowering: str,
    block_bytes: int | None = None,
) -> jax.Array:
    """A 3D convolution, NDHWC with a DHWIO kernel, symmetric zero ``padding`` per axis.

    ``lowering`` "conv2d" (:func:`resolve_conv3d_lowering`): the sum over the kernel's
    depth taps of 2D convolutions of the depth-strided input planes, depth folded into
    the batch: the same products summed in another order. Where the output's planes take
    more than ``block_bytes`` (default ``CONV3D_BLOCK_BYTES``), they are computed in
    blocks by a loop, each block from the input planes it reads (zeros past either end):
    then neither a padded copy of the volume nor a depth-shifted copy per tap is alive,
    which at full Middlebury resolution are 2 GiB each. A large same-shape stride-1 one
    overwrites its input where nothing differentiates it (:func:`_conv3d_in_place`).
    """
    if resolve_conv3d_lowering(lowering) == "conv3d":
        return jax.lax.conv_general_dilated(
            x, kernel, tuple(strides), [(p, p) for p in padding], dimension_numbers=("NDHWC", "DHWIO", "NDHWC")
        )
    depth_stride, depth_pad = strides[0], padding[0]
    batch, depth, height, width, channels = x.shape
    out_depth = (depth + 2 * depth_pad - kernel.shape[0]) // depth_stride + 1
    if out_depth < 1:
        raise ValueError(f"3D convolution of depth {depth + 2 * depth_pad} (padded) with a depth-{kernel.shape[0]} kernel")
    limit = CONV3D_BLOCK_BYTES if block_bytes is None else block_bytes
    per_block = _planes_per_block(x, kernel, strides, padding, out_depth, limit)
    whole = functools.partial(_conv3d_by_blocks, strides=strides, padding=padding, per_block=per_block)
    same_shape = (
        tuple(strides) == (1, 1, 1) and kernel.shape[3] == kernel.shape[4]
        and all(2 * p + 1 == k for p, k in zip(padding, kernel.shape[:3]))
    )
    if same_shape and per_block < out_depth and per_block >= depth_pad and is_large_map(x):
        return where_not_differentiated(
            whole, functools.partial(_conv3d_in_place, padding=padding, per_block=per_block)
        )(x, kernel)
    return whole(x, kernel)


def _conv3d_by_blocks(x, kernel, strides, padding, per_block):
    """:func:`conv3d` "conv2d", ``per_block`` output planes at a time."""
    depth_stride, depth_pad = strides[0], padding[0]
    batch, depth, height, width, channels = x.shape
    out_depth = (depth + 2 * depth_pad - kernel.shape[0]) // depth_stride + 1
    if per_block == out_depth:
        padded = jnp.pad(x, ((0, 0), (depth_pad, depth_pad), (0, 0), (0, 0), (0, 0)))
        return _conv3d_over_depth_taps(padded, kernel, strides, padding)
    blocks = out_depth // per_block
    window = (per_block - 1) * depth_stride + kernel.shape[0]
    flat = x.reshape(batch * depth, height, width, channels)

    def block(index):
        item, first = index // blocks, (index % blocks) * per_block * depth_stride - depth_pad
        planes = first + jnp.arange(window)
        inside = ((planes >= 0) & (planes < depth))[:, None, None, None]
        window_planes = jnp.where(inside, jnp.take(flat, item * depth + jnp.clip(planes, 0, depth - 1), axis=0), 0)
        return _conv3d_over_depth_taps(window_planes[None], kernel, strides, padding)[0]

    with prefer_tap_kernel_gradients():  # a rolled loop
        out = jax.lax.map(block, jnp.arange(batch * blocks))
    return out.reshape(batch, out_depth, *out.shape[2:])


def _conv3d_in_place(x, kernel, padding, per_block):
    """A same-shape stride-1 3D conv of a large volume by a loop over blocks of
    ``per_block`` output planes, each written over the input planes it replaces (as
    :func:`_conv2d_in_place` does with rows): the volume (2 GiB at full Middlebury
    resolution) is not alive twice. A block reads its planes, the ``padding[0]`` planes
    after it (not yet overwritten) and the ones before, kept from the block before; zeros
    past either end of each batch item's volume. The products and their order are
    :func:`_conv3d_over_depth_taps`'s."""
    batch, depth, height, width, channels = x.shape
    halo = padding[0]
    blocks = depth // per_block
    pads = [(p, p) for p in padding[1:]]

    def block(index, carry):
        out, own_planes = carry
        item, top = index // blocks, (index % blocks) * per_block
        first_block, last_block = index % blocks == 0, index % blocks == blocks - 1
        preceding = jnp.where(first_block, 0.0, own_planes[per_block - halo:][None]).astype(x.dtype)
        planes = jax.lax.dynamic_slice(out, (item, top, 0, 0, 0), (1, per_block, height, width, channels))
        following = jax.lax.dynamic_slice(
            out, (item, jnp.minimum(top + per_block, depth - halo), 0, 0, 0), (1, halo, height, width, channels)
        )
        following = jnp.where(last_block, 0.0, following).astype(x.dtype)
        window = jnp.concatenate([preceding, planes, following], axis=1)[0]
        tap_planes = [window[tap:tap + per_block] for tap in range(kernel.shape[0])]
        total = _sum_over_depth_taps(tap_planes, kernel, lambda planes, k: _forward_conv2d(planes, k, (1, 1), pads, (1, 1)))
        # The centre tap's input, the block's own planes, is carried (the next block's
        # planes before are its last ones): an input of a product, it is read from the
        # volume before the update. Anything read from the volume that does not feed the
        # update would make XLA copy the whole volume every step.
        return jax.lax.dynamic_update_slice(out, total[None].astype(x.dtype), (item, top, 0, 0, 0)), tap_planes[halo]

    last = jnp.zeros((per_block, height, width, channels), x.dtype)
    return jax.lax.fori_loop(0, batch * blocks, block, (x, last))[0]


def _planes_per_block(x, kernel, strides, padding, out_depth: int, limit: int) -> int:
    """The most output planes of one batch item, a divisor of ``out_depth``, whose input
    and output planes take at most ``limit`` bytes; all of them for a symbolic size
    (jax.export), which cannot be compared with the limit."""
    if not has_concrete_sizes(x):
        return out_depth
    _, _, height, width, channels = x.shape
    out_h, out_w = [(n + 2 * p - k) // s + 1 for n, p, k, s in zip((height, width), padding[1:], kernel.shape[1:3], strides[1:])]
    plane_bytes = x.dtype.itemsize * max(strides[0] * height * width * channels, out_h * out_w * kernel.shape[-1])
    return max([n for n in range(1, out_depth + 1) if out_depth % n == 0 and n * plane_bytes <= limit] or [1])


def _conv3d_over_depth_taps(padded: jax.Array, kernel: jax.Array, strides: Sequence[int], padding: Sequence[int]):
    """:func:`conv3d` "conv2d" of an input already zero-padded in depth."""
    depth_stride = strides[0]
    batch, depth, height, width, channels = padded.shape
    out_depth = (depth - kernel.shape[0]) // depth_stride + 1
    tap_planes = [
        padded[:, tap:tap + depth_stride * (out_depth - 1) + 1:depth_stride].reshape(batch * out_depth, height, width, channels)
        for tap in range(kernel.shape[0])
    ]
    pads = [(p, p) for p in padding[1:]]
    total = _sum_over_depth_taps(tap_planes, kernel, lambda planes, k: conv2d(planes, k, strides[1:], pads))
    return total.reshape(batch, out_depth, *total.shape[1:])


def _sum_over_depth_taps(tap_planes, kernel, convolve):
    """The sum over the kernel's depth taps, in order, of ``convolve`` of each tap's input
    planes with that tap's 2D kernel."""
    total = None
    for tap, planes in enumerate(tap_planes):
        y = convolve(planes, kernel[tap])
        total = y if total is None else total + y
    return total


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
        kernel, bias = _kernel_and_bias(self, x.shape[-1])
        y = conv3d(x.astype(self.dtype), kernel, self.strides, self.padding, self.lowering)
        return y if bias is None else map_rows(jnp.add, y, bias.reshape(1, 1, 1, 1, -1))


def _per_axis(value: int | Sequence[int], ndim: int) -> tuple[int, ...]:
    if isinstance(value, int):
        return (value,) * ndim
    value = tuple(value)
    if len(value) != ndim:
        raise ValueError(f"expected {ndim} values, got {value}")
    return value


def instance_norm(x: jax.Array, eps: float = NORM_EPS, relu: bool = False) -> jax.Array:
    """``nn.InstanceNorm2d/3d`` (affine=False): per sample and channel over space, then
    a ReLU if ``relu`` (in the same pass over a large map, :func:`map_rows`).

    Statistics are computed in at least float32 whatever the compute dtype.
    """
    axes = tuple(range(1, x.ndim - 1))
    real = jnp.promote_types(x.dtype, jnp.float32)

    def moments(x):
        x32 = x.astype(real)
        mean = jnp.mean(x32, axis=axes, keepdims=True)
        return mean, jnp.mean(jnp.square(x32 - mean), axis=axes, keepdims=True)

    def normalize(x, mean, var):
        y = ((x.astype(real) - mean) * jax.lax.rsqrt(var + eps)).astype(x.dtype)
        return nn.relu(y) if relu else y

    rows = large_map_rows(x)
    if rows is None:
        return normalize(x, *moments(x))
    return map_rows(normalize, x, *where_not_differentiated(moments, functools.partial(_moments_by_rows, rows=rows))(x))


def _moments_by_rows(x: jax.Array, rows: int) -> tuple[jax.Array, jax.Array]:
    """:func:`instance_norm`'s mean and variance of a large ``x``, each a loop of sums
    over blocks of ``rows``: XLA:CPU's reductions take their input whole, so the
    variance's ``x - mean`` would be a second map the size of ``x``."""
    axes = tuple(range(1, x.ndim - 1))
    real = jnp.promote_types(x.dtype, jnp.float32)
    count = x.size // (x.shape[0] * x.shape[-1])

    def total(term):
        def add_block(index, acc):
            block = jax.lax.dynamic_slice_in_dim(x, index * rows, rows, axis=1).astype(real)
            return acc + jnp.sum(term(block), axis=axes, keepdims=True)

        zeros = jnp.zeros((x.shape[0],) + (1,) * len(axes) + (x.shape[-1],), real)
        return jax.lax.fori_loop(0, x.shape[1] // rows, add_block, zeros)

    mean = total(lambda block: block) / count
    return mean, total(lambda block: jnp.square(block - mean)) / count


def frozen_batch_norm(*, dtype: Dtype = jnp.float32, name: str | None = None) -> FrozenBatchNorm:
    """``nn.BatchNorm2d`` in eval mode. The official training calls ``freeze_bn()``,
    so 2D batch norm always normalises with its running statistics, while its affine
    parameters are still trained."""
    return FrozenBatchNorm(dtype=dtype, name=name)


class FrozenBatchNorm(nn.Module):
    """Flax's ``nn.BatchNorm(use_running_average=True)``, its variables (``params``
    ``scale``, ``bias``; ``batch_stats`` ``mean``, ``var``) and its arithmetic, then a
    ReLU if ``relu``; over a large map in one pass (:func:`map_rows`)."""

    epsilon: float = NORM_EPS
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, relu: bool = False) -> jax.Array:
        features = (x.shape[-1],)
        mean = self.variable("batch_stats", "mean", lambda shape: jnp.zeros(shape, jnp.float32), features).value
        var = self.variable("batch_stats", "var", lambda shape: jnp.ones(shape, jnp.float32), features).value
        scale = self.param("scale", nn.initializers.ones, features, jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, features, jnp.float32)
        multiplier = jax.lax.rsqrt(var + self.epsilon) * scale

        def normalize(x, mean, multiplier, bias):
            y = ((x - mean) * multiplier + bias).astype(self.dtype)
            return nn.relu(y) if relu else y

        per_channel = (1,) * (x.ndim - 1) + features
        return map_rows(normalize, x, *(a.reshape(per_channel) for a in (mean, multiplier, bias)))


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
    """``F.interpolate(x, (height, width), mode='bilinear', align_corners=True)``, NHWC.

    Columns first, as PyTorch's kernel lerps: the last pass then gathers rows, whose
    result XLA writes in NHWC, where a last pass over columns comes out width-major and
    each consumer reads its own transposed copy (at the 1/4 level of a 1984x2880 forward,
    two 0.17 GiB maps on the peak)."""
    x = _align_corners_axis(x, 2, width)
    return _align_corners_axis(x, 1, height)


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
