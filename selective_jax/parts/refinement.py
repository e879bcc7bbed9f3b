"""The refinement loop every network shares, and the checks at a model's boundary.

An iteration looks the cost volume up at the current state, updates the hidden states
with the multi-level update block and adds the residual to the state (paper Sec. 3.4).
The volume decides what the state is (:class:`~selective_jax.parts.correlation.MatchPyramid`:
the match coordinate, RAFT; :class:`~selective_jax.parts.geometry.CombinedGeometryVolume`:
the disparity, IGEV): it provides ``lookup(state, radius)``, ``displacement(state)`` (what
the motion encoder sees) and ``disparity_sign``. The iterations are an ``nn.scan`` with
shared parameters; the state is cut from the gradient at the start of each one, as the
official ``coords1.detach()`` / ``disp.detach()``. ``config.iteration_lowering``
"lax_scan" runs the same step as a plain ``jax.lax.scan`` over its variables instead (the
same parameters and outputs), for tracers that Flax's lifted scan does not take (the ONNX
export: jax2onnx patches ``jnp.shape``, which nn.scan needs concrete), and for the training
step, which computes the recurrent units' convs of the context once before the iterations
(``config.hoist_context_convs``).
"""

from __future__ import annotations

import contextlib
import contextvars
import math
from typing import Callable, Iterator

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.parts.context import RecurrentContext
from selective_jax.parts.layers import LOOP_INVARIANTS, Dtype, cpu_conv_forms, prefer_tap_kernel_gradients
from selective_jax.parts.update import MultiLevelUpdateBlock, UpdateBlockSpec

_HOISTING_MAX_BYTES: contextvars.ContextVar[int | None] = contextvars.ContextVar("hoisting_max_bytes", default=None)


@contextlib.contextmanager
def hoisting_budget(max_bytes: int) -> Iterator[None]:
    """Refinement loops traced inside hoist the convs of the context
    (``config.hoist_context_convs``) only where their outputs, alive through the loop,
    take at most ``max_bytes``; beyond it they convolve the context in every iteration. A
    trace-time setting (the forward's: ``inference.Forward``)."""
    token = _HOISTING_MAX_BYTES.set(max_bytes)
    try:
        yield
    finally:
        _HOISTING_MAX_BYTES.reset(token)


def _within_hoisting_budget(invariants) -> bool:
    budget = _HOISTING_MAX_BYTES.get()
    if budget is None:
        return True
    leaves = jax.tree_util.tree_leaves(invariants)
    return sum(math.prod(x.shape) * x.dtype.itemsize for x in leaves) <= budget


@contextlib.contextmanager
def _iteration_convolutions(unroll: bool) -> Iterator[None]:
    """The iterations' trace-time convolution settings: per-tap kernel gradients in a
    rolled loop, Winograd convolutions (float32) on CPU where nothing differentiates them."""
    with prefer_tap_kernel_gradients(not unroll), cpu_conv_forms():
        yield


class RefinementStep(nn.Module):
    """One iteration. The carry is (hidden states, state, mask); per iteration it emits
    (state, mask) for the upsampling, which runs after the scan on all iterations at
    once (it does not feed back into the loop), or nothing in test mode, where only the
    last iteration (``last``, scanned) computes its mask, the one upsampled with.

    Intermediates per iteration: ``lookup`` (the looked-up cost), ``delta_disp`` (the
    residual as a positive disparity) and ``mask``.
    """

    block: UpdateBlockSpec
    radius: int
    test_mode: bool = False
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, carry, context: RecurrentContext, volume, last: jax.Array):
        net, state, _ = carry
        state = jax.lax.stop_gradient(state)
        cost = volume.lookup(state, self.radius)
        displacement = volume.displacement(state)[..., None]
        net, mask, delta = MultiLevelUpdateBlock(self.block, self.dtype, name="update_block")(
            net, context, cost.astype(self.dtype), displacement.astype(self.dtype), last if self.test_mode else None
        )
        delta = delta[..., 0].astype(state.dtype)
        state = state + delta
        self.sow("intermediates", "lookup", cost)
        self.sow("intermediates", "delta_disp", volume.disparity_sign * delta)
        self.sow("intermediates", "mask", mask)
        return (net, state, mask), None if self.test_mode else (state, mask)


class _FunctionalScan:
    """nn.scan's calling convention, ``(carry, *broadcast) -> (carry, stacked outputs)``,
    as a ``jax.lax.scan`` whose body applies the step, unbound, to the bound step's
    variables: the same parameters (at the step's path, where nn.scan keeps them too),
    no lifted transform. Initialisation calls the bound step once to build them.
    ``hoist``: a step is first traced for the convs of loop-invariant inputs it stores in
    :data:`~selective_jax.parts.layers.LOOP_INVARIANTS`, which the iterations then read
    (inside :func:`hoisting_budget`, where they fit it)."""

    def __init__(self, step: nn.Module, length: int, remat: bool, unroll: bool, hoist: bool = False):
        self.step, self.length, self.remat, self.unroll, self.hoist = step, length, remat, unroll, hoist

    def __call__(self, carry, *broadcast):
        first = None
        last = last_iteration_flags(self.length)
        if self.step.is_initializing():
            carry, first = self.step(carry, *broadcast, last[0])
            last = last[1:]
            if not last.shape[0]:
                return carry, None if first is None else jax.tree_util.tree_map(lambda x: x[None], first)
        variables = {name: tree for name, tree in self.step.variables.items() if name != "intermediates"}
        unbound = self.step.clone(parent=None, name=None)
        if self.hoist and not self.step.is_initializing():
            # One step traced only for what it stores: the rest of it is dead code.
            _, invariants = unbound.apply(variables, carry, *broadcast, last[0], mutable=[LOOP_INVARIANTS])
            if _within_hoisting_budget(invariants):
                variables = {**variables, **invariants}

        def body(carry, is_last):
            return unbound.apply(variables, carry, *broadcast, is_last)

        if self.remat:
            body = jax.checkpoint(body, prevent_cse=self.unroll)
        length = last.shape[0]
        with _iteration_convolutions(self.unroll):
            carry, outputs = jax.lax.scan(body, carry, last, unroll=length if self.unroll else 1)
        if first is not None:
            outputs = jax.tree_util.tree_map(lambda x, xs: jnp.concatenate([x[None], xs]), first, outputs)
        return carry, outputs


def refinement_scan(config, iters: int) -> Callable[..., Callable]:
    """:class:`RefinementStep` iterated ``iters`` times with nn.scan: shared parameters,
    per-iteration intermediates, the context and the volume broadcast; ``config.remat``
    and ``config.unroll_iterations`` choose rematerialisation and unrolling.

    Called as the step's constructor; the result is called as the scan,
    ``(carry, context, volume) -> (carry, per-iteration outputs)``. With
    ``config.iteration_lowering`` "lax_scan" it is a ``jax.lax.scan`` over the step
    applied to its variables (:class:`_FunctionalScan`): the same parameter tree and
    outputs, remat and unrolling alike, but the steps' intermediates are not collected.
    ``config.hoist_context_convs`` takes that form too, and computes the convs of the
    context, the input every iteration shares, once before the iterations: a step is
    traced with :data:`~selective_jax.parts.layers.LOOP_INVARIANTS` mutable for what its
    gate convs store there (``layers.Conv2d``), and the iterations read it."""
    if config.iteration_lowering == "lax_scan" or config.hoist_context_convs:
        return lambda *args, **kwargs: _FunctionalScan(
            RefinementStep(*args, **kwargs), iters, config.remat, bool(config.unroll_iterations),
            bool(config.hoist_context_convs),
        )
    step = RefinementStep
    if config.remat:
        # Inside a rolled scan XLA cannot merge the recomputation with the forward
        # pass; unrolled it can, which would silently undo the remat.
        step = nn.remat(step, prevent_cse=bool(config.unroll_iterations))
    scan = nn.scan(
        step,
        variable_broadcast="params",
        variable_axes={"intermediates": 0},
        split_rngs={"params": False},
        in_axes=(nn.broadcast, nn.broadcast, 0),
        length=iters,
        unroll=iters if config.unroll_iterations else 1,
    )

    def build(*args, **kwargs):
        scanned = scan(*args, **kwargs)

        def run(carry, context, volume):
            with _iteration_convolutions(bool(config.unroll_iterations)):
                return scanned(carry, context, volume, last_iteration_flags(iters))

        return run

    return build


def last_iteration_flags(iters: int) -> jax.Array:
    """The scanned ``last`` input of :class:`RefinementStep`: true at the final iteration."""
    return jnp.arange(iters) == iters - 1


def check_stereo_pair(image1: jax.Array, image2: jax.Array, multiple: int) -> None:
    """Shape checks at the model boundary, with messages that say what to do."""
    if image1.ndim != 4 or image1.shape[-1] != 3:
        raise ValueError(
            f"expected NHWC RGB images of shape (batch, height, width, 3), got {image1.shape}"
        )
    if image1.shape != image2.shape:
        raise ValueError(
            f"left and right images differ in shape: {image1.shape} vs {image2.shape}"
        )
    height, width = image1.shape[1:3]
    if height % multiple or width % multiple:
        raise ValueError(
            f"image size {height}x{width} is not divisible by {multiple}: pad it first "
            f"(selective_jax.inference pads by edge replication and crops back)"
        )


def prepare_stereo_pair(
    image1: jax.Array, image2: jax.Array, multiple: int, iters: int, dtype
) -> tuple[jax.Array, jax.Array]:
    """Check a pair at the model boundary and scale it from [0, 255] to [-1, 1]
    (the official ``2 * (image / 255) - 1``), computed in at least float32."""
    check_stereo_pair(image1, image2, multiple)
    if iters < 1:
        raise ValueError(f"iters must be at least 1, got {iters}")
    return normalize_image(image1, dtype), normalize_image(image2, dtype)


def normalize_image(image: jax.Array, dtype=jnp.float32) -> jax.Array:
    """[0, 255] -> [-1, 1], the official ``2 * (image / 255) - 1``, computed in at least float32."""
    real = jnp.promote_types(dtype, jnp.float32)
    return (2 * (jnp.asarray(image, real) / 255.0) - 1.0).astype(dtype)
