"""The RAFT family (paper Sec. 3, Fig. 2): RAFT-Stereo, Selective-RAFT, the paper's
ablations, DLNR and Selective-DLNR (Tab. 5), as :class:`~selective_jax.models.config.RAFTConfig`
composes them.

1. Features of both views (``parts.encoders.FeatureEncoder``, instance norm, one batch),
   or, with ``shared_backbone``, the context network's trunk on both views and a
   residual block and a 3x3 conv (``conv2``); with the ``transformer`` encoder (DLNR),
   the extractor's 1/4 decoder input through ``volume_conv`` (a residual block, a 3x3 conv).
2. The all-pairs 1D correlation pyramid (``parts.correlation``).
3. Context (``parts.encoders.ContextEncoder``, or the transformer's context heads) ->
   hidden states and the recurrent context (``parts.context``: CSA, plain, or per-gate
   biases).
4. Iterations (``parts.refinement``) with the multi-level update block of the config's
   recurrent units (``parts.update``, ``parts.cells``: GRUs, LSTMs, SRUs), then convex
   upsampling.
5. DLNR only: the normalization refinement of the last prediction
   (``parts.normalization_refinement``), where the whole batch's prediction is positive.

Selective-DLNR (paper Tab. 5) has no official code; its construction, derived from the
paper and DLNR's code:

* "we just replace GRUs inside SRUs with LSTMs" (Sec. 4.3): each level's unit is an SRU
  whose two branches are ConvLSTMs, 1x1 and 3x3 (Selective-RAFT's kernels, Sec. 3.4),
  fused by the CSA attention map (Eq. 5), cell and hidden states alike;
* the context enters as in Selective-RAFT and Selective-IGEV, which drop their baselines'
  per-gate context convolutions for CSA (Sec. 3.3): ``cam(relu(c)) * relu(c)``
  concatenated into every branch's input, ``sam`` giving the attention map; DLNR's
  ``bias_convs`` are gone;
* everything else is DLNR's: the transformer extractor, the correlation pyramid, the
  2-channel motion encoder and flow head, the update of a lone level, the LSTM cell
  state overwritten as released, the normalization refinement.

That is 723,042 parameters more than DLNR (the 1x1 branches and the wider inputs, less
the bias convolutions, plus CSA): 58.10 M with the official code's never-called modules,
the paper's 58.09 M (57.37 M + 0.72 M).

Inputs are NHWC images with values in [0, 255]. The model predicts positive disparity
(left x minus right x). The official code represents disparity as a negative
x-displacement of the match in the right image; internally the match coordinates
follow that convention (``coords1 = x + official_disp``) and only the outputs are
negated.

Intermediates (``mutable=['intermediates']``) are sown in the positive convention:
``fmap1``, ``fmap2``, ``net``, ``inp`` and ``att`` or the gate biases (one per level),
per iteration (under ``refinement``) ``lookup``, ``delta_disp`` and ``mask`` (and the
LSTMs' ``cell<l>``, ``hidden<l>`` under ``refinement/update_block``), and the
transformer extractor's maps under ``extractor``.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.models.config import RAFTConfig, compute_dtype
from selective_jax.parts.context import hidden_and_context
from selective_jax.parts.correlation import MatchPyramid, OnTheFlyMatches, correlation_pyramid, correlation_volume
from selective_jax.parts.encoders import ContextEncoder, FeatureEncoder, ResidualBlock
from selective_jax.parts.layers import conv
from selective_jax.parts.normalization_refinement import NormalizationRefinement
from selective_jax.parts.refinement import prepare_stereo_pair, refinement_scan
from selective_jax.parts.transformer import TransformerExtractor
from selective_jax.parts.update import UpdateBlockSpec
from selective_jax.parts.upsample import convex_upsample

TRANSFORMER_SIZE_MULTIPLE = 32  # the extractor's latent level is at 1/32


def size_multiple(config: RAFTConfig) -> int:
    """Image sizes must divide into the context network's coarsest level."""
    if config.encoder == "transformer":
        return TRANSFORMER_SIZE_MULTIPLE
    return config.downsample_factor * 2 ** (config.computed_context_levels - 1)


def refine_final(refinement: nn.Module, disp: jax.Array, image1: jax.Array, image2: jax.Array):
    """DLNR's last step, as released: where the whole batch's prediction is positive (the
    official ``disp.max() < 0`` in its negative convention), ``disp + refinement(disp)``
    (the refinement returns a whole disparity, added to its input); else ``disp``.
    Returns the final prediction and whether the refinement fired. A conditional, so a
    forward whose refinement does not fire does not run the full-resolution hourglass;
    initialisation runs it unconditionally, to build its variables."""
    fired = jnp.min(disp) > 0

    def refined(module, disp):
        return disp + module(disp, image1, image2).astype(disp.dtype)

    def kept(module, disp):
        return disp

    if refinement.is_initializing():
        return refined(refinement, disp), fired
    return nn.cond(fired, refined, kept, refinement, disp), fired


class RAFTStereo(nn.Module):
    """A RAFT-family network.

    ``__call__`` returns, with ``test_mode=False``, ``{"disp_preds": (iters, B, H, W)}``:
    the full-resolution disparity after every iteration (what the sequence loss
    needs); with ``test_mode=True`` only the last one, (B, H, W), upsampled once.
    ``disp_init`` (B, H / 2**n_downsample, W / 2**n_downsample), positive, starts the
    iterations from a given disparity instead of zero. ``train`` is accepted for a
    signature shared with the IGEV family; it changes nothing here because the
    official training keeps every 2D batch norm frozen and uses no dropout.

    With ``final_refinement`` (DLNR) test mode returns the refined prediction, and the
    training outputs add ``final_disp`` (B, H, W), the forward's last prediction, and
    ``refinement_fired``: the official sequence loss then counts ``final_disp`` as one
    more prediction (:func:`~selective_jax.training.loss.sequence_loss`).
    """

    config: RAFTConfig = RAFTConfig()

    def context_and_features(self, images: jax.Array, batch: int, dtype) -> tuple[list, jax.Array]:
        """The context levels of the left images and the features of both (``images``:
        left then right, one batch), by the config's encoder."""
        cfg = self.config

        def feature_head(trunk, name):  # on a trunk shared with the context
            fmaps = ResidualBlock(trunk.shape[-1], "instance", 1, dtype, name=f"{name}_0")(trunk)
            return conv(cfg.feature_dim, kernel_size=3, padding=1, dtype=dtype, name=f"{name}_1")(fmaps)

        if cfg.encoder == "transformer":
            extractor = TransformerExtractor(cfg.transformer_width, cfg.transformer_blocks, dtype, name="extractor")
            levels, trunk = extractor(images, context_batch=batch)
            return levels, feature_head(trunk, "volume_conv")
        dims = (cfg.hidden_dim,) * 3
        context_network = ContextEncoder(
            output_dims=(dims, dims),
            norm=cfg.context_norm,
            n_downsample=cfg.n_downsample,
            num_levels=cfg.computed_context_levels,
            dtype=dtype,
            widths=cfg.encoder_dims,
            name="cnet",
        )
        if cfg.shared_backbone:
            levels, trunk = context_network(images, context_batch=batch)
            return levels, feature_head(trunk, "conv2")
        levels, _ = context_network(images[:batch])
        feature_network = FeatureEncoder(
            output_dim=cfg.feature_dim, n_downsample=cfg.n_downsample, dtype=dtype, widths=cfg.encoder_dims, name="fnet"
        )
        # One view at a time: its norms are per sample, so this is the official batched
        # call, with half the peak memory (full-resolution 64-channel maps at n_downsample 2).
        return levels, jnp.concatenate([feature_network(images[:batch]), feature_network(images[batch:])])

    @nn.compact
    def __call__(
        self,
        image1: jax.Array,
        image2: jax.Array,
        iters: int = 12,
        test_mode: bool = False,
        disp_init: jax.Array | None = None,
        train: bool = False,
    ) -> jax.Array | dict[str, jax.Array]:
        cfg = self.config
        dtype = compute_dtype(cfg.dtype)
        image1, image2 = prepare_stereo_pair(image1, image2, size_multiple(cfg), iters, dtype)
        batch = image1.shape[0]
        # Coordinates, correlation and upsampling run in at least float32.
        real = jnp.promote_types(dtype, jnp.float32)
        # Instance norm is per sample, so both views go through an encoder as one batch.
        images = jnp.concatenate([image1, image2], axis=0)

        levels, fmaps = self.context_and_features(images, batch, dtype)
        fmap1, fmap2 = fmaps[:batch], fmaps[batch:]
        self.sow("intermediates", "fmap1", fmap1)
        self.sow("intermediates", "fmap2", fmap2)
        net, context = hidden_and_context(self, levels, cfg.context, cfg.n_gru_layers, dtype, cfg.cell)
        if cfg.carry_cell_state:
            net = tuple((h, h) for h in net)  # the official LSTM starts from c = h

        height, width = fmap1.shape[1:3]
        coords0 = jnp.broadcast_to(jnp.arange(width, dtype=real), (batch, height, width))
        coords1 = coords0
        if disp_init is not None:
            if disp_init.shape != (batch, height, width):
                raise ValueError(
                    f"disp_init must have shape {(batch, height, width)}, got {disp_init.shape}"
                )
            coords1 = coords0 - disp_init.astype(real)
        if cfg.corr_implementation == "alt":
            volume = OnTheFlyMatches.build(fmap1, fmap2, cfg.corr_levels, coords0)
        else:
            volume = MatchPyramid(correlation_pyramid(correlation_volume(fmap1, fmap2), cfg.corr_levels), coords0)

        factor = cfg.downsample_factor
        block = UpdateBlockSpec(cfg, "convex", upsample_factor=factor, displacement_channels=cfg.motion_channels)
        mask0 = jnp.zeros((batch, height, width, block.mask_channels), dtype)
        scan = refinement_scan(cfg, iters)(block, cfg.corr_radius, test_mode, dtype, name="refinement")
        (_, coords1, mask), per_iteration = scan((net, coords1, mask0), context, volume)
        refinement = (
            NormalizationRefinement(dtype, name="normalizationRefinement")
            if cfg.final_refinement == "normalization" else None
        )
        if test_mode:
            disp = -convex_upsample(coords1 - coords0, mask, factor)
            return disp if refinement is None else refine_final(refinement, disp, image1, image2)[0]
        # All iterations in one batch: (iters, B, ...) -> (iters * B, ...).
        states, masks = per_iteration
        disp_preds = -convex_upsample(
            (states - coords0).reshape(iters * batch, height, width),
            masks.reshape(iters * batch, height, width, masks.shape[-1]),
            factor,
        )
        out = {"disp_preds": disp_preds.reshape(iters, batch, *disp_preds.shape[1:])}
        if refinement is not None:
            out["final_disp"], out["refinement_fired"] = refine_final(refinement, out["disp_preds"][-1], image1, image2)
        return out
