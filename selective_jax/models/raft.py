"""The RAFT family (paper Sec. 3, Fig. 2): RAFT-Stereo, Selective-RAFT and the paper's
ablations, as :class:`~selective_jax.models.config.RAFTConfig` composes them.

1. Features of both views (``parts.encoders.FeatureEncoder``, instance norm, one batch),
   or, with ``shared_backbone``, the context network's trunk on both views and a
   residual block and a 3x3 conv (``conv2``).
2. The all-pairs 1D correlation pyramid (``parts.correlation``).
3. Context (``parts.encoders.ContextEncoder``) -> hidden states and the recurrent
   context (``parts.context``: CSA, plain, or RAFT-Stereo's per-gate biases).
4. Iterations (``parts.refinement``) with the multi-level update block of the config's
   recurrent units (``parts.update``, ``parts.cells``), then convex upsampling.

Inputs are NHWC images with values in [0, 255]. The model predicts positive disparity
(left x minus right x). The official code represents disparity as a negative
x-displacement of the match in the right image; internally the match coordinates
follow that convention (``coords1 = x + official_disp``) and only the outputs are
negated.

Intermediates (``mutable=['intermediates']``) are sown in the positive convention:
``fmap1``, ``fmap2``, ``net``, ``inp`` and ``att`` or ``cz``/``cr``/``cq`` (one per
level), and per iteration (under ``refinement``) ``lookup``, ``delta_disp`` and ``mask``.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.models.config import RAFTConfig, compute_dtype
from selective_jax.parts.context import hidden_and_context
from selective_jax.parts.correlation import MatchPyramid, correlation_pyramid, correlation_volume
from selective_jax.parts.encoders import ContextEncoder, FeatureEncoder, ResidualBlock
from selective_jax.parts.layers import conv
from selective_jax.parts.refinement import prepare_stereo_pair, refinement_scan
from selective_jax.parts.update import UpdateBlockSpec
from selective_jax.parts.upsample import convex_upsample


def size_multiple(config: RAFTConfig) -> int:
    """Image sizes must divide into the context network's coarsest level."""
    return config.downsample_factor * 2 ** (config.computed_context_levels - 1)


class RAFTStereo(nn.Module):
    """A RAFT-family network.

    ``__call__`` returns, with ``test_mode=False``, ``{"disp_preds": (iters, B, H, W)}``:
    the full-resolution disparity after every iteration (what the sequence loss
    needs); with ``test_mode=True`` only the last one, (B, H, W), upsampled once.
    ``disp_init`` (B, H / 2**n_downsample, W / 2**n_downsample), positive, starts the
    iterations from a given disparity instead of zero. ``train`` is accepted for a
    signature shared with the IGEV family; it changes nothing here because the
    official training keeps every 2D batch norm frozen and uses no dropout.
    """

    config: RAFTConfig = RAFTConfig()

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
            fmaps = ResidualBlock(trunk.shape[-1], "instance", 1, dtype, name="conv2_0")(trunk)
            fmaps = conv(cfg.feature_dim, kernel_size=3, padding=1, dtype=dtype, name="conv2_1")(fmaps)
        else:
            levels, _ = context_network(image1)
            fmaps = FeatureEncoder(
                output_dim=cfg.feature_dim, n_downsample=cfg.n_downsample, dtype=dtype,
                widths=cfg.encoder_dims, name="fnet",
            )(images)
        fmap1, fmap2 = fmaps[:batch], fmaps[batch:]
        self.sow("intermediates", "fmap1", fmap1)
        self.sow("intermediates", "fmap2", fmap2)
        net, context = hidden_and_context(self, levels, cfg.context, cfg.n_gru_layers, dtype)

        height, width = fmap1.shape[1:3]
        coords0 = jnp.broadcast_to(jnp.arange(width, dtype=real), (batch, height, width))
        coords1 = coords0
        if disp_init is not None:
            if disp_init.shape != (batch, height, width):
                raise ValueError(
                    f"disp_init must have shape {(batch, height, width)}, got {disp_init.shape}"
                )
            coords1 = coords0 - disp_init.astype(real)
        volume = MatchPyramid(correlation_pyramid(correlation_volume(fmap1, fmap2), cfg.corr_levels), coords0)

        factor = cfg.downsample_factor
        block = UpdateBlockSpec(cfg, "convex", upsample_factor=factor, displacement_channels=cfg.motion_channels)
        mask0 = jnp.zeros((batch, height, width, 9 * factor**2), dtype)
        scan = refinement_scan(cfg, iters)(block, cfg.corr_radius, test_mode, dtype, name="refinement")
        (_, coords1, mask), per_iteration = scan((net, coords1, mask0), context, volume)
        if test_mode:
            return -convex_upsample(coords1 - coords0, mask, factor)
        # All iterations in one batch: (iters, B, ...) -> (iters * B, ...).
        states, masks = per_iteration
        disp_preds = -convex_upsample(
            (states - coords0).reshape(iters * batch, height, width),
            masks.reshape(iters * batch, height, width, masks.shape[-1]),
            factor,
        )
        return {"disp_preds": disp_preds.reshape(iters, batch, *disp_preds.shape[1:])}
