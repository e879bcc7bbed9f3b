"""From the context network's levels to the recurrent units' inputs (the "context" slot).

The context network gives each level a pair (hidden, context). The hidden state starts
as ``tanh(hidden)``; the context, ``relu(context)``, reaches the recurrent units by the
config's ``context``:

* ``"csa"`` (Contextual Spatial Attention, paper Sec. 3.3): the context times its CAE
  channel weights is concatenated into every unit's input, and the SAE turns it into
  the attention map that fuses an SRU's branches. One CAE and one SAE (``cam``,
  ``sam``) serve every level, as in the official models.
* ``"concat"``: the plain context concatenated into the input, no attention.
* ``"gate_biases"``: one 3x3 conv per level maps the context to one bias per gate,
  added to the cell's pre-activations, computed once before the iterations: a GRU's z,
  r, q (RAFT-Stereo's and IGEV-Stereo's ``context_zqr_convs_<level>``), an LSTM's i, f,
  c, o (DLNR's ``bias_convs_<level>``).
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.parts.attention import ChannelAttentionEnhancement, SpatialAttentionExtractor
from selective_jax.parts.cells import GATE_BIAS_CONVS, GATE_BIASES
from selective_jax.parts.layers import Dtype, conv


class RecurrentContext(NamedTuple):
    """Per level, finest first: ``inp`` (concatenated into the unit's input) or None,
    ``attention`` (B, H, W, 1) CSA maps or None, ``gate_biases`` (one per gate) or None."""

    inp: tuple[jax.Array, ...] | None = None
    attention: tuple[jax.Array, ...] | None = None
    gate_biases: tuple[tuple[jax.Array, ...], ...] | None = None


def hidden_and_context(
    module: nn.Module,
    levels: Sequence[Sequence[jax.Array]],
    mode: str,
    n_gru_layers: int,
    dtype: Dtype,
    cell: str = "gru",
) -> tuple[tuple[jax.Array, ...], RecurrentContext]:
    """The initial hidden states and the recurrent context of the context network's
    ``levels`` ((hidden, context) per level, finest first) for ``cell`` ("gru" or "lstm").

    Builds its layers (``cam``/``sam`` or the gate-bias convs) in ``module``, the calling
    model, whose official names they keep, and sows ``net``, ``inp`` and ``att`` or the
    gate biases (``cz``/``cr``/``cq``, ``bi``/``bf``/``bc``/``bo``; one entry per level).
    """
    net = tuple(jnp.tanh(hidden) for hidden, _ in levels)
    inp = tuple(nn.relu(context) for _, context in levels)
    module.sow("intermediates", "net", net)
    if mode == "gate_biases":
        module.sow("intermediates", "inp", inp)
        gates = GATE_BIASES[cell]
        biases = []
        for level, context in enumerate(inp[:n_gru_layers]):
            channels = context.shape[-1]
            terms = conv(len(gates) * channels, kernel_size=3, dtype=dtype, name=f"{GATE_BIAS_CONVS[cell]}_{level}")(context)
            biases.append(tuple(jnp.split(terms, len(gates), axis=-1)))
        for index, gate in enumerate(gates):
            module.sow("intermediates", gate, tuple(b[index] for b in biases))
        return net, RecurrentContext(gate_biases=tuple(biases))
    if mode == "concat":
        module.sow("intermediates", "inp", inp)
        return net, RecurrentContext(inp=inp)
    if mode == "csa":
        cam = ChannelAttentionEnhancement(dtype=dtype, name="cam")
        sam = SpatialAttentionExtractor(dtype=dtype, name="sam")
        inp = tuple(cam(c) * c for c in inp)
        attention = tuple(sam(c) for c in inp)
        module.sow("intermediates", "inp", inp)
        module.sow("intermediates", "att", attention)
        return net, RecurrentContext(inp=inp, attention=attention)
    raise ValueError(f"unknown context {mode!r}")
