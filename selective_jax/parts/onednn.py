"""oneDNN's 2D convolution on CPU, through the custom call XLA:CPU's own runtime executes.

jaxlib's CPU backend links oneDNN and runs a ``__onednn$convolution`` custom call with a
``onednn_conv_config`` backend config as a oneDNN primitive on XLA's intra-op thread pool
(the op XLA's oneDNN rewriter emits, which the pip builds leave off). Its bfloat16
kernels take bfloat16 in and out and accumulate in float32, where XLA's own convolution
converts both operands to float32 and back; PyTorch's CPU convolutions are oneDNN's.
:func:`available` checks once per process, against ``lax.conv_general_dilated``, that
this jaxlib runs it as configured here: a jaxlib without it (another platform, another
encoding of the config, which may abort the process that runs it) keeps XLA's
convolutions.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np
from jax.extend.core import Primitive
from jax.extend.mlir import ir
from jax.extend.mlir.dialects import stablehlo
from jax.interpreters import batching, mlir

Dtype = Any
NHWC_HWIO = ("NHWC", "HWIO", "NHWC")  # the dimension numbers of every 2D conv here
_TARGET = "__onednn$convolution"
PROBE_TOLERANCE = 1e-4  # of the output's scale: float32 rounding apart, a misread config is off by O(1)
VERIFIED_JAXLIBS = ("0.10.2",)  # read the config as written here (tests/test_onednn.py): probed in process
CHILD_PROBE = "from selective_jax.parts import onednn; print(onednn._probe())"
CHILD_PROBE_TIMEOUT_S = 300


def _output_size(size: int, kernel: int, stride: int, pad: tuple[int, int], dilation: int) -> int:
    return (size + pad[0] + pad[1] - dilation * (kernel - 1) - 1) // stride + 1


def _abstract(x, kernel, *extras, strides, padding, dilation, with_bias, out_dtype):
    batch, height, width, _ = x.shape
    kh, kw, _, out = kernel.shape
    sizes = [_output_size(*args) for args in zip((height, width), (kh, kw), strides, padding, dilation)]
    return jax.core.ShapedArray((batch, *sizes, out), out_dtype)


def _config(strides, padding, dilation, with_bias: bool, with_addend: bool) -> str:
    """The backend config of an NHWC-by-HWIO conv: dimensions counted from 0; strides,
    pads and dilations as XLA's (the runtime makes a dilation d oneDNN's d - 1); oneDNN
    post-ops add the bias and the addend (the operands after the kernel, in that order)
    before the output is rounded."""
    data = {"batch_dim": 0, "feature_dim": 3, "spatial_dims": [1, 2]}
    return json.dumps({"onednn_conv_config": {
        "dims": 4,
        "input": {"dims": 4, "data": data},
        "kernel": {"dims": 4, "filter": {"input_feature_dim": 2, "output_feature_dim": 3, "spatial_dims": [0, 1]}},
        "output": {"dims": 4, "data": data},
        "window": {
            "pad_left": [lo for lo, _ in padding],
            "pad_right": [hi for _, hi in padding],
            "strides": list(strides),
            "window_dilations": list(dilation),
        },
        "feature_groups": 1,
        "fusions": {"ops": ["BIAS"] * with_bias + ["BINARY_ADD"] * with_addend},
    }})


def _row_major(rank: int) -> ir.Attribute:
    return ir.DenseIntElementsAttr.get(np.arange(rank - 1, -1, -1, dtype=np.int64), type=ir.IndexType.get())


def _lowering(ctx, *operands, strides, padding, dilation, with_bias, out_dtype):
    (aval,) = ctx.avals_out
    with_addend = len(operands) > 2 + with_bias
    op = stablehlo.CustomCallOp.build_generic(
        results=[mlir.aval_to_ir_type(ctx.module_context, aval)],
        operands=list(operands),
        attributes={
            "call_target_name": ir.StringAttr.get(_TARGET),
            "has_side_effect": ir.BoolAttr.get(False),
            "backend_config": ir.StringAttr.get(_config(strides, padding, dilation, with_bias, with_addend)),
            "api_version": ir.IntegerAttr.get(ir.IntegerType.get_signless(32), 1),
            "called_computations": ir.ArrayAttr.get([]),
            "operand_layouts": ir.ArrayAttr.get([_row_major(a.ndim) for a in ctx.avals_in]),
            "result_layouts": ir.ArrayAttr.get([_row_major(4)]),
        },
    )
    return op.results


def _reference(x, kernel, *extras, strides, padding, dilation, with_bias, out_dtype):
    """What the primitive computes, as XLA's conv in float32."""
    y = jax.lax.conv_general_dilated(x.astype(jnp.float32), kernel.astype(jnp.float32), strides, padding,
                                     rhs_dilation=dilation, dimension_numbers=NHWC_HWIO)
    return sum((e.astype(jnp.float32) for e in extras), y).astype(out_dtype)


def _batched(args, dims, **params):
    """vmap: the input batched, and the addend too where there is one, folds into the
    conv's batch; anything else batched (the kernel, the bias, the addend alone) takes
    XLA's conv (:func:`_reference`)."""
    x, kernel, *extras = args
    x_dim, kernel_dim, *extra_dims = dims
    with_addend = len(extras) > params["with_bias"]
    bias_dims, addend_dims = extra_dims[:params["with_bias"]], extra_dims[params["with_bias"]:]
    if x_dim is None or kernel_dim is not None or any(d is not None for d in bias_dims) or None in addend_dims:
        return jax.vmap(functools.partial(_reference, **params), in_axes=dims)(*args), 0

    def fold(a, dim):
        a = jnp.moveaxis(a, dim, 0)
        return a.reshape(-1, *a.shape[2:])

    addend = [fold(extras[-1], addend_dims[0])] if with_addend else []
    y = _conv_p.bind(fold(x, x_dim), kernel, *extras[:params["with_bias"]], *addend, **params)
    return y.reshape(x.shape[x_dim], -1, *y.shape[1:]), 0


def _impl(*operands, **params):
    """Outside jit: compiled, as the primitive only lowers."""
    return jax.jit(functools.partial(_conv_p.bind, **params))(*operands)


_conv_p = Primitive("onednn_conv2d")
_conv_p.def_impl(_impl)
_conv_p.def_abstract_eval(_abstract)
mlir.register_lowering(_conv_p, _lowering, platform="cpu")
batching.primitive_batchers[_conv_p] = _batched


def onednn_conv2d(
    x: jax.Array,
    kernel: jax.Array,
    strides: Sequence[int],
    padding: Sequence[tuple[int, int]],
    dilation: Sequence[int],
    bias: jax.Array | None = None,
    addend: jax.Array | None = None,
    out_dtype: Dtype | None = None,
) -> jax.Array:
    """``lax.conv_general_dilated`` (NHWC input, HWIO kernel, groups 1) plus ``bias``
    (out,) and ``addend`` (the output's shape, float32 or the input's dtype), if given, as
    oneDNN's forward convolution: accumulated in float32 with both and rounded once to
    ``out_dtype`` (default: the input's; float32 keeps a partial sum unrounded). Input,
    kernel and bias in one dtype, float32 or bfloat16. CPU only, not differentiable:
    callers pair it with XLA's conv for gradients (``layers.where_not_differentiated``)."""
    if x.ndim != 4 or kernel.ndim != 4 or x.shape[-1] != kernel.shape[2]:
        raise ValueError(f"onednn_conv2d takes an NHWC input and an HWIO kernel of its channels, "
                         f"got shapes {x.shape} and {kernel.shape}")
    if bias is not None and bias.shape != kernel.shape[-1:]:
        raise ValueError(f"onednn_conv2d takes a bias of shape {kernel.shape[-1:]}, got {bias.shape}")
    if len({x.dtype, kernel.dtype, x.dtype if bias is None else bias.dtype}) != 1:
        raise ValueError(f"onednn_conv2d takes an input, kernel and bias of one dtype, got {x.dtype}, {kernel.dtype}"
                         + ("" if bias is None else f", {bias.dtype}"))
    if x.dtype == jnp.bfloat16 and not _CPU_HAS_BFLOAT16_INSTRUCTIONS():
        raise ValueError("onednn_conv2d in bfloat16 needs a CPU with AVX512-BF16 or AMX-BF16 (without them jaxlib's "
                         "oneDNN stops the process with an illegal instruction); use lax.conv_general_dilated")
    padding = tuple((int(lo), int(hi)) for lo, hi in padding)
    params = dict(strides=tuple(strides), padding=padding, dilation=tuple(dilation), with_bias=bias is not None,
                  out_dtype=jnp.dtype(x.dtype if out_dtype is None else out_dtype))
    if addend is not None:
        expected = _abstract(x, kernel, **params).shape
        if addend.shape != expected or addend.dtype not in (jnp.float32, x.dtype):
            raise ValueError(f"onednn_conv2d adds an addend of the output's shape {expected} in float32 or "
                             f"{x.dtype}, got {addend.shape} {addend.dtype}")
    operands = [x, kernel, *([] if bias is None else [bias]), *([] if addend is None else [addend])]
    return _conv_p.bind(*operands, **params)


def _probe() -> bool:
    """Two small convs against XLA's, each within ``PROBE_TOLERANCE`` of the output's
    scale: strided with uneven padding, a bias and an addend (every post-op the layers
    use); dilated. False on an error raised. Evaluated eagerly, also when asked while a
    function is traced. A jaxlib that reads the config otherwise may abort the process
    instead (oneDNN's checks)."""
    rng = np.random.default_rng(0)
    x, kernel, bias, addend = (np.asarray(rng.standard_normal(shape), np.float32)
                               for shape in ((2, 9, 11, 8), (3, 3, 8, 5), (5,), (2, 4, 12, 5)))
    cases = [((2, 1), ((1, 0), (2, 1)), (1, 1), bias, addend), ((1, 1), ((2, 2), (2, 2)), (2, 2), None, None)]
    try:
        with jax.ensure_compile_time_eval():
            for strides, padding, dilation, b, a in cases:
                ours = onednn_conv2d(jnp.asarray(x), jnp.asarray(kernel), strides, padding, dilation,
                                     *(None if v is None else jnp.asarray(v) for v in (b, a)))
                theirs = jax.lax.conv_general_dilated(x, kernel, strides, padding, rhs_dilation=dilation,
                                                      dimension_numbers=NHWC_HWIO)
                theirs = theirs + sum(v for v in (b, a) if v is not None)
                error = float(jnp.max(jnp.abs(ours - theirs)) / jnp.max(jnp.abs(theirs)))
                if not error <= PROBE_TOLERANCE:
                    return False
    except Exception:  # noqa: BLE001 -- any failure to compile or run it means "not available"
        return False
    return True


def _probe_in_child() -> bool:
    """:func:`_probe` in a child process, which an abort ends instead of this one."""
    try:
        child = subprocess.run([sys.executable, "-c", CHILD_PROBE], capture_output=True, text=True,
                               timeout=CHILD_PROBE_TIMEOUT_S, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    except (OSError, subprocess.TimeoutExpired):
        return False
    return child.returncode == 0 and child.stdout.strip().endswith("True")


@functools.cache
def has_bfloat16_kernels(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    """Whether the CPU has the instructions of oneDNN's fast bfloat16 convolutions,
    AVX512-BF16 or AMX-BF16 (flags in Linux's ``cpuinfo``; elsewhere: no). Without them oneDNN falls back to
    slow kernels: torch's bfloat16 forward under CPU autocast took over 14 minutes on a
    Zen 3 VM (AVX2 only), 21 s on a Zen 4 one."""
    try:
        words = cpuinfo.read_text().split()
    except OSError:
        return False
    return "avx512_bf16" in words or "amx_bf16" in words


# The CPU's own answer, which tests that make the layers choose oneDNN (by replacing
# ``has_bfloat16_kernels``) cannot change.
_CPU_HAS_BFLOAT16_INSTRUCTIONS = has_bfloat16_kernels


@functools.cache
def available() -> bool:
    """Whether this process's CPU backend runs :func:`onednn_conv2d` as XLA's conv
    computes it (:func:`_probe`): in this process for a jaxlib whose reading of the config
    this project's tests check (``VERIFIED_JAXLIBS``), in a child process for any other
    (:func:`_probe_in_child`, a few seconds once per process); False off CPU."""
    if jax.default_backend() != "cpu":
        return False
    return _probe() if jaxlib.__version__ in VERIFIED_JAXLIBS else _probe_in_child()
