"""Recurrent cells and the Selective Recurrent Unit (paper Sec. 3.4, Eqs. 4-5).

* :class:`ConvGRU`: the convolutional GRU (Eq. 4) with one kernel for its three gates
  and, optionally, per-gate context biases added to the z, r and q pre-activations
  (RAFT-Stereo's ``cz``, ``cr``, ``cq``).
* :class:`SeparableConvGRU`: a (1, k) GRU update followed by a (k, 1) one on the same
  input (the official ``SepConvGRU`` / ``RaftSepConvGRU``).
* :class:`ConvLSTM`: DLNR's convolutional LSTM, optionally with per-gate context biases
  (DLNR's ``bi``, ``bf``, ``bc``, ``bo``); its state is ``(cell, hidden)``.
* :class:`SelectiveRecurrentUnit`: two cells on the same input, a small-kernel branch
  (high-frequency detail: edges, thin objects) and a large-kernel one (smooth regions),
  fused (Eq. 5 and the paper's ablations, Tab. 1):

      attention  h = A * h_small + (1 - A) * h_large
      contrary   h = (1 - A) * h_small + A * h_large
      sum        h = h_small + h_large

:func:`recurrent_unit` builds a level's unit from a family config.
"""

from __future__ import annotations

import functools
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.parts.layers import Dtype, conv, map_rows

BASELINE_KERNEL_SIZE = 3  # RAFT-Stereo's, IGEV-Stereo's and DLNR's cells
# Per-gate context biases, in the order the official context convolutions split them,
# and the official name of those convolutions.
GATE_BIASES = {"gru": ("cz", "cr", "cq"), "lstm": ("bi", "bf", "bc", "bo")}
GATE_BIAS_CONVS = {"gru": "context_zqr_convs", "lstm": "bias_convs"}


def input_parts(x: jax.Array | Sequence[jax.Array]) -> tuple[jax.Array, ...]:
    """A cell's input: one map, or maps whose channels are concatenated in order (the gate
    convs take them as parts, ``layers.conv2d_of_concatenated``)."""
    return (x,) if isinstance(x, jax.Array) else tuple(x)


def constant_parts(x: Sequence[jax.Array], constant_inputs: int) -> tuple[bool, ...]:
    """The ``constant`` flags of a gate conv on ``(h, *x)`` whose first ``constant_inputs``
    parts of ``x`` are the same in every iteration (``layers.Conv2d``)."""
    return (False, *(index < constant_inputs for index in range(len(x))))


def _gru_update(
    h: jax.Array,
    x: jax.Array | Sequence[jax.Array],
    kernel_size: Sequence[int],
    suffix: str,
    dtype: Dtype,
    gate_biases: Sequence[jax.Array] | None = None,
    constant_inputs: int = 0,
) -> jax.Array:
    """One GRU update whose gate convs ``convz<suffix>``, ``convr<suffix>``, ``convq<suffix>``
    are built in the calling module; the first ``constant_inputs`` parts of ``x`` are the
    same in every iteration (:func:`constant_parts`)."""
    x = input_parts(x)
    constant = constant_parts(x, constant_inputs)

    def gate(name):
        module = conv(h.shape[-1], kernel_size=tuple(kernel_size), dtype=dtype, name=f"{name}{suffix}")
        return functools.partial(module, constant=constant)

    def biased(pre_activation, index):
        return pre_activation if gate_biases is None else pre_activation + gate_biases[index]

    z = nn.sigmoid(biased(gate("convz")(h, *x), 0))
    r = nn.sigmoid(biased(gate("convr")(h, *x), 1))
    q = jnp.tanh(biased(gate("convq")(r * h, *x), 2))
    # Computed once (in q's buffer, a large map): fused into each consumer, it would keep z and q alive.
    return map_rows(lambda q, z, h: (1 - z) * h + z * q, q, z, h)


class ConvGRU(nn.Module):
    """A convolutional GRU (Eq. 4); all three gates share one k x k kernel.

    ``gate_biases``: (cz, cr, cq), each like ``h``, added to the gates' pre-activations;
    ``constant_inputs``: the leading parts of ``x`` that every iteration shares
    (:func:`constant_parts`), as for every cell.
    """

    kernel_size: int = 3
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(
        self, h: jax.Array, x: jax.Array | Sequence[jax.Array], gate_biases: Sequence[jax.Array] | None = None,
        constant_inputs: int = 0,
    ) -> jax.Array:
        return _gru_update(h, x, (self.kernel_size,) * 2, "", self.dtype, gate_biases, constant_inputs)


class SeparableConvGRU(nn.Module):
    """A (1, k) GRU update, then a (k, 1) one (official ``RaftSepConvGRU``; gates
    ``convz1``.. and ``convz2``..)."""

    kernel_size: int = 5
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(
        self, h: jax.Array, x: jax.Array | Sequence[jax.Array], gate_biases: Sequence[jax.Array] | None = None,
        constant_inputs: int = 0,
    ) -> jax.Array:
        if gate_biases is not None:
            raise ValueError("the separable ConvGRU takes its context in the input, not as gate biases")
        h = _gru_update(h, x, (1, self.kernel_size), "1", self.dtype, constant_inputs=constant_inputs)
        return _gru_update(h, x, (self.kernel_size, 1), "2", self.dtype, constant_inputs=constant_inputs)


class ConvLSTM(nn.Module):
    """DLNR's convolutional LSTM (official ``LSTM``): gates ``conv_it``, ``conv_ft``,
    ``conv_c_t``, ``conv_ot`` on ``[h, x]``, each with an optional context bias
    (``gate_biases`` (bi, bf, bc, bo)); returns ``(c, h)``.

    ``state`` is ``(c, h)``, or only ``h``: the released DLNR passes one list as both
    its cell and hidden states, so every returned cell state is overwritten by the
    hidden state and each step starts from ``c = h`` (reproduced by default; the
    ``carry_cell_state`` option of the model configs keeps the two apart).
    """

    kernel_size: int = 3
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(
        self, state: jax.Array | tuple[jax.Array, jax.Array], x: jax.Array | Sequence[jax.Array],
        gate_biases: Sequence[jax.Array] | None = None, constant_inputs: int = 0,
    ) -> tuple[jax.Array, jax.Array]:
        c, h = state if isinstance(state, tuple) else (state, state)
        x = input_parts(x)
        constant = constant_parts(x, constant_inputs)

        def gate(name, index):
            gate_conv = conv(h.shape[-1], kernel_size=self.kernel_size, dtype=self.dtype, name=name)
            pre_activation = gate_conv(h, *x, constant=constant)
            return pre_activation if gate_biases is None else pre_activation + gate_biases[index]

        forget = nn.sigmoid(gate("conv_ft", 1))
        write = nn.sigmoid(gate("conv_it", 0))
        candidate = jnp.tanh(gate("conv_c_t", 2))
        c = c * forget + write * candidate
        h = nn.sigmoid(gate("conv_ot", 3)) * jnp.tanh(c)
        return c, h


def make_cell(kind: str, kernel_size: int, dtype: Dtype, name: str) -> nn.Module:
    """A ``"conv"`` (:class:`ConvGRU`), ``"separable"`` (:class:`SeparableConvGRU`) or
    ``"lstm"`` (:class:`ConvLSTM`) cell."""
    cell = {"conv": ConvGRU, "separable": SeparableConvGRU, "lstm": ConvLSTM}[kind]
    return cell(kernel_size, dtype, name=name)


def fuse(fusion: str, small, large, attention: jax.Array | None):
    """Combine an SRU's two branches (module docstring); ``attention`` (B, H, W, 1) in (0, 1).
    LSTM branches fuse their cell and hidden states alike."""
    if isinstance(small, tuple):
        return tuple(fuse(fusion, s, g, attention) for s, g in zip(small, large))
    if fusion == "sum":
        return map_rows(jnp.add, small, large)
    if attention is None:
        raise ValueError(f"fusion {fusion!r} needs the CSA attention map")
    if fusion == "attention":
        return map_rows(lambda s, g, a: s * a + g * (1 - a), small, large, attention)
    if fusion == "contrary":
        return map_rows(lambda s, g, a: s * (1 - a) + g * a, small, large, attention)
    raise ValueError(f"unknown fusion {fusion!r}")


class SelectiveRecurrentUnit(nn.Module):
    """The SRU (Eq. 5): two cells (``small_gru``, ``large_gru``) on one input, fused.
    With LSTM cells (Selective-DLNR) both branches start from the same ``(c, h)``."""

    small_cell: str = "conv"
    small_kernel_size: int = 1
    large_cell: str = "conv"
    large_kernel_size: int = 3
    fusion: str = "attention"
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(
        self, state, x: jax.Array | Sequence[jax.Array], attention: jax.Array | None = None, constant_inputs: int = 0,
    ):
        small = make_cell(self.small_cell, self.small_kernel_size, self.dtype, "small_gru")(state, x, None, constant_inputs)
        large = make_cell(self.large_cell, self.large_kernel_size, self.dtype, "large_gru")(state, x, None, constant_inputs)
        return fuse(self.fusion, small, large, attention)


def recurrent_unit(config, dtype: Dtype, name: str) -> nn.Module:
    """A level's unit by the config's ``recurrent_unit``: an SRU, or the baselines' ConvGRU
    or ConvLSTM."""
    if config.recurrent_unit == "gru":
        return ConvGRU(BASELINE_KERNEL_SIZE, dtype, name=name)
    if config.recurrent_unit == "lstm":
        return ConvLSTM(BASELINE_KERNEL_SIZE, dtype, name=name)
    return SelectiveRecurrentUnit(
        config.small_cell, config.small_kernel_size, config.large_cell, config.large_kernel_size,
        config.fusion, dtype, name=name,
    )
