"""From the context network's levels to the recurrent units' inputs (the "context" slot).

The context network gives each level a pair (hidden, context). The hidden state starts
as ``tanh(hidden)``; the context, ``relu(context)``, reaches the recurrent units by the
config's ``context``:

* ``"csa"`` (Contextual Spatial Attention, paper Sec. 3.3): the context times its CAE
  channel weights is concatenated into every unit's input, and the SAE turns it into
  the attention map that fuses an SRU's branches. One CAE and one SAE (``cam``,
  ``sam``) serve every level, as in the official models.
* ``"concat"``: the plain context concatenated into the input, no attention.
* ``"gate_biases"``: one 3x3 conv per level (``context_zqr_convs_<level>``) maps the
  context to three biases added to the GRU's z, r and q pre-activations, computed once
  before the iterations (RAFT-Stereo, IGEV-Stereo).
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.parts.attention import ChannelAttentionEnhancement, SpatialAttentionExtractor
from selective_jax.parts.layers import Dtype, conv


class RecurrentContext(NamedTuple):
    """Per level, finest first: ``inp`` (concatenated into the unit's input) or None,
    ``attention`` (B, H, W, 1) CSA maps or None, ``gate_biases`` (cz, cr, cq) or None."""

    inp: tuple[jax.Array, ...] | None = None
    attention: tuple[jax.Array, ...] | None = None
    gate_biases: tuple[tuple[jax.Array, jax.Array, jax.Array], ...] | None = None


def hidden_and_context(
    module: nn.Module,
    levels: Sequence[Sequence[jax.Array]],
    mode: str,
    n_gru_layers: int,
    dtype: Dtype,
) -> tuple[tuple[jax.Array, ...], RecurrentContext]:
    """The initial hidden states and the recurrent context of the context network's
    ``levels`` ((hidden, context) per level, finest first).

    Builds its layers (``cam``/``sam`` or ``context_zqr_convs_<level>``) in ``module``,
    the calling model, whose official names they keep, and sows ``net``, ``inp`` and
    ``att`` or ``cz``/``cr``/``cq`` (one entry per level) as intermediates.
    """
    net = tuple(jnp.tanh(hidden) for hidden, _ in levels)
    inp = tuple(nn.relu(context) for _, context in levels)
    module.sow("intermediates", "net", net)
    if mode == "gate_biases":
        module.sow("intermediates", "inp", inp)
        biases = []
        for level, context in enumerate(inp[:n_gru_layers]):
            channels = context.shape[-1]
            zqr = conv(3 * channels, kernel_size=3, dtype=dtype, name=f"context_zqr_convs_{level}")(context)
            biases.append(tuple(jnp.split(zqr, 3, axis=-1)))
        for index, gate in enumerate(("cz", "cr", "cq")):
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
