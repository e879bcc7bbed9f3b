"""The multi-level update block: one refinement step over the recurrent levels (paper
Fig. 3, Sec. 3.4), for every network of the paper.

Levels are updated coarsest first (1/16, 1/8, 1/4 with n_downsample 2), each unit's
input being the concatenation of, in this order: its level's context (unless the
context enters as gate biases), the finer hidden state pooled (3x3 average pool, stride
2, padding 1), the coarser hidden state resized (bilinear, align_corners=True); at the
finest level the motion features (looked-up cost and current disparity) take the place
of the pooled finer state. The finest hidden state then gives the disparity residual
(:class:`DispHead`) and the upsampling mask: RAFT's convex weights (x0.25, as the
official code, to balance gradients) or IGEV's 32 mask features.

A level's state is its hidden state, or ``(cell, hidden)`` for LSTM units that carry
their cell state (see :class:`~selective_jax.parts.cells.ConvLSTM`). The context is the
one input every iteration shares: the units' gate convs are told so (``constant_inputs``),
and may take its conv from before the iterations (``layers.Conv2d``).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.parts.cells import recurrent_unit
from selective_jax.parts.context import RecurrentContext
from selective_jax.parts.layers import Dtype, avg_pool, conv, resize_bilinear_align_corners

LEVEL_NAMES = ("gru04", "gru08", "gru16")  # the official Selective names, finest first
MOTION_FEATURES = 128  # the motion encoder's output channels, displacement included
CONVEX_MASK_HIDDEN = 256
MASK_FEATURES = 32  # IGEV's mask features
CONVEX_MASK_SCALE = 0.25


class MotionEncoder(nn.Module):
    """Encodes the looked-up cost and the current displacement (official
    ``BasicMotionEncoder``); the displacement is appended to its 128 - C channels.

    ``displacement_channels`` 1: the disparity (Selective-RAFT, the IGEV family); 2:
    RAFT-Stereo's optical-flow layout, the disparity and a y displacement that is
    always zero.
    """

    displacement_channels: int = 1
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, disp: jax.Array, cost: jax.Array) -> jax.Array:
        if self.displacement_channels == 2:
            disp = jnp.concatenate([disp, jnp.zeros_like(disp)], axis=-1)
        c = nn.relu(conv(64, kernel_size=1, padding=0, dtype=self.dtype, name="convc1")(cost))
        c = nn.relu(conv(64, kernel_size=3, dtype=self.dtype, name="convc2")(c))
        d = nn.relu(conv(64, kernel_size=7, dtype=self.dtype, name="convf1")(disp))
        d = nn.relu(conv(64, kernel_size=3, dtype=self.dtype, name="convf2")(d))
        features = MOTION_FEATURES - disp.shape[-1]
        out = nn.relu(conv(features, kernel_size=3, dtype=self.dtype, name="conv")(jnp.concatenate([c, d], -1)))
        return jnp.concatenate([out, disp], axis=-1)


class DispHead(nn.Module):
    """Two 3x3 convs from the finest hidden state to the residual (official ``DispHead``,
    or RAFT-Stereo's ``FlowHead`` with ``features=2``, whose y channel is discarded)."""

    features: int = 1
    hidden_dim: int = 256
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, h: jax.Array) -> jax.Array:
        x = nn.relu(conv(self.hidden_dim, kernel_size=3, dtype=self.dtype, name="conv1")(h))
        return conv(self.features, kernel_size=3, dtype=self.dtype, name="conv2")(x)


def hidden_of(state) -> jax.Array:
    """The hidden state of a level's state (``h`` or ``(c, h)``)."""
    return state[1] if isinstance(state, tuple) else state


def pool2x(x: jax.Array) -> jax.Array:
    """Downsampling between levels: 3x3 average pool, stride 2, padding 1."""
    return avg_pool(x, 3, 2, 1)


def resize_like(x: jax.Array, target: jax.Array) -> jax.Array:
    """Upsampling between levels: bilinear, align_corners=True."""
    return resize_bilinear_align_corners(x, target.shape[1], target.shape[2])


@dataclasses.dataclass(frozen=True)
class UpdateBlockSpec:
    """What distinguishes one network's update block (hashable, a module field).

    ``config``: the family config (its recurrent slots, ``n_gru_layers``,
    ``update_lone_level``, ``slow_fast_gru``). ``mask``: ``"convex"`` (9 * factor**2
    weights for ``upsample_factor``) or ``"features"`` (IGEV's 32 channels) times
    ``mask_scale``. ``displacement_channels``: of the motion encoder and the head.
    """

    config: object
    mask: str = "convex"
    upsample_factor: int = 4
    mask_scale: float = CONVEX_MASK_SCALE
    displacement_channels: int = 1

    @property
    def mask_channels(self) -> int:
        return 9 * self.upsample_factor**2 if self.mask == "convex" else MASK_FEATURES


def level_schedule(n_levels: int, update_lone_level: bool, slow_fast: bool) -> list[tuple[int, ...]]:
    """The levels each pass of one refinement step updates, in order (coarsest first).

    The last pass is the full update; ``slow_fast`` first updates the 1/16 level alone,
    then 1/16 and 1/8 (RAFT-Stereo's ``--slow_fast_gru``)."""
    passes = []
    if slow_fast and n_levels == 3:
        passes.append((2,))
    if slow_fast and n_levels >= 2:
        passes.append((2, 1) if n_levels == 3 else (1,))
    full = [level for level in (2, 1) if level < n_levels]
    if n_levels > 1 or update_lone_level:
        full.append(0)
    passes.append(tuple(full))
    return passes


class MultiLevelUpdateBlock(nn.Module):
    """One refinement step over the levels (official ``BasicMultiUpdateBlock`` and
    ``BasicSelectiveMultiUpdateBlock`` of every network).

    Returns the new states (finest first), the upsampling mask (scaled) and the
    residual at the finest level (``displacement_channels`` channels). LSTM units sow
    each level's returned ``cell<level>`` and ``hidden<level>``.

    ``mask_wanted`` (a traced bool, or None for always): the mask head runs only where
    it is true, zeros otherwise. In test mode only the last iteration's mask is upsampled
    with, and RAFT's convex-mask head is ~12 % of an iteration's arithmetic.
    """

    spec: UpdateBlockSpec
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(
        self,
        net: Sequence[jax.Array],
        context: RecurrentContext,
        cost: jax.Array,
        disp: jax.Array,
        mask_wanted: jax.Array | None = None,
    ) -> tuple[tuple[jax.Array, ...], jax.Array, jax.Array]:
        cfg = self.spec.config
        n_levels = cfg.n_gru_layers
        units = {level: recurrent_unit(cfg, self.dtype, LEVEL_NAMES[level]) for level in range(n_levels)}
        net = list(net)

        def coarser(level: int) -> list[jax.Array]:
            if level + 1 == n_levels:
                return []
            return [resize_like(hidden_of(net[level + 1]), hidden_of(net[level]))]

        def finer(level: int) -> jax.Array:
            return pool2x(hidden_of(net[level - 1]))

        def update(level: int, *inputs: jax.Array) -> None:
            own = [context.inp[level]] if context.inp is not None else []
            x = (*own, *inputs)
            if cfg.recurrent_unit == "sru":
                side = None if context.attention is None else context.attention[level]
            else:
                side = None if context.gate_biases is None else context.gate_biases[level]
            state = units[level](net[level], x, side, constant_inputs=len(own))
            if isinstance(state, tuple):
                self.sow("intermediates", f"cell{level}", state[0])
                self.sow("intermediates", f"hidden{level}", state[1])
                state = state if cfg.carry_cell_state else state[1]
            net[level] = state

        *pre_passes, full_pass = level_schedule(n_levels, cfg.update_lone_level, cfg.slow_fast_gru)
        for levels in pre_passes:
            for level in levels:
                update(level, finer(level), *coarser(level))
        for level in full_pass:
            if level:
                update(level, finer(level), *coarser(level))
        # The official blocks encode the motion even where no unit takes it (one level, Selective).
        motion = MotionEncoder(self.spec.displacement_channels, self.dtype, name="encoder")(disp, cost)
        if 0 in full_pass:
            update(0, motion, *coarser(0))

        finest = hidden_of(net[0])
        delta = DispHead(self.spec.displacement_channels, dtype=self.dtype, name="disp_head")(finest)
        if mask_wanted is None or self.is_initializing():
            mask = self.mask_head(finest)
        else:
            mask = nn.cond(
                mask_wanted, MultiLevelUpdateBlock.mask_head,
                lambda _, h: jnp.zeros((*h.shape[:-1], self.spec.mask_channels), self.dtype), self, finest,
            )
        return tuple(net), mask, delta

    def mask_head(self, finest: jax.Array) -> jax.Array:
        """The scaled upsampling mask from the finest hidden state."""
        if self.spec.mask == "convex":
            mask = nn.relu(conv(CONVEX_MASK_HIDDEN, kernel_size=3, dtype=self.dtype, name="mask_0")(finest))
            mask = conv(self.spec.mask_channels, kernel_size=1, padding=0, dtype=self.dtype, name="mask_2")(mask)
        else:
            mask = nn.relu(conv(self.spec.mask_channels, kernel_size=3, dtype=self.dtype, name="mask_feat_4_0")(finest))
        return self.spec.mask_scale * mask
