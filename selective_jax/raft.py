"""Selective-RAFT (paper Sec. 3, Fig. 2): RAFT-Stereo with CSA and SRUs.

Inputs are NHWC images with values in [0, 255]. The model predicts positive
disparity (left x minus right x). The official code represents disparity as a
negative x-displacement of the match in the right image; internally the match
coordinates follow that convention (``coords1 = x + official_disp``) and only the
outputs are negated.

Intermediates (``mutable=['intermediates']``) are sown in the same positive
convention: ``fmap1``, ``fmap2``, ``net``, ``inp``, ``att`` (one per GRU level),
and per iteration ``lookup``, ``delta_disp`` and ``mask``.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.attention import ChannelAttentionEnhancement, SpatialAttentionExtractor
from selective_jax.config import SelectiveRAFTConfig, compute_dtype
from selective_jax.correlation import correlation_pyramid, correlation_volume, lookup_pyramid
from selective_jax.encoders import ContextEncoder, FeatureEncoder
from selective_jax.update import SelectiveMultiUpdateBlock
from selective_jax.upsample import convex_upsample

CONTEXT_LEVELS = 3  # the official context network always computes all three levels


def size_multiple(config: SelectiveRAFTConfig) -> int:
    """Image sizes must divide into the context network's coarsest level."""
    return config.downsample_factor * 2 ** (CONTEXT_LEVELS - 1)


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
            f"(selective_jax.predict pads by edge replication and crops back)"
        )


def prepare_stereo_pair(
    image1: jax.Array, image2: jax.Array, multiple: int, iters: int, dtype
) -> tuple[jax.Array, jax.Array]:
    """Check a pair at the model boundary and scale it from [0, 255] to [-1, 1]
    (the official ``2 * (image / 255) - 1``), computed in at least float32."""
    check_stereo_pair(image1, image2, multiple)
    if iters < 1:
        raise ValueError(f"iters must be at least 1, got {iters}")
    real = jnp.promote_types(dtype, jnp.float32)
    return tuple((2 * (image.astype(real) / 255.0) - 1.0).astype(dtype) for image in (image1, image2))


class RefinementStep(nn.Module):
    """One iteration: look up the pyramid at the current match, update, upsample.

    Scanned over iterations with ``nn.scan``. The match coordinates are cut from the
    gradient at the start of each step, as the official ``coords1.detach()``.
    """

    config: SelectiveRAFTConfig
    test_mode: bool = False

    @nn.compact
    def __call__(self, carry, inp, att, pyramid, coords0):
        cfg = self.config
        dtype = compute_dtype(cfg.dtype)
        net, coords1, _ = carry
        coords1 = jax.lax.stop_gradient(coords1)
        corr = lookup_pyramid(pyramid, coords1, cfg.corr_radius)
        official_disp = (coords1 - coords0)[..., None]
        net, mask, delta = SelectiveMultiUpdateBlock(
            hidden_dim=cfg.hidden_dim,
            n_gru_layers=cfg.n_gru_layers,
            small_kernel_size=cfg.small_kernel_size,
            large_kernel_size=cfg.large_kernel_size,
            upsample_factor=cfg.downsample_factor,
            dtype=dtype,
            name="update_block",
        )(net, inp, corr.astype(dtype), official_disp.astype(dtype), att)
        delta = delta[..., 0].astype(coords1.dtype)
        coords1 = coords1 + delta
        self.sow("intermediates", "lookup", corr)
        self.sow("intermediates", "delta_disp", -delta)
        self.sow("intermediates", "mask", mask)
        if self.test_mode:
            return (net, coords1, mask), None
        disp_up = -convex_upsample(coords1 - coords0, mask, cfg.downsample_factor)
        return (net, coords1, mask), disp_up


def refinement_scan(step: type[nn.Module], cfg, iters: int, n_broadcast: int) -> type[nn.Module]:
    """``step`` iterated ``iters`` times with nn.scan: shared parameters, per-iteration
    intermediates, ``n_broadcast`` loop-invariant inputs after the carry; ``cfg.remat``
    and ``cfg.unroll_iterations`` choose rematerialisation and unrolling."""
    if cfg.remat:
        # Inside a rolled scan XLA cannot merge the recomputation with the forward
        # pass; unrolled it can, which would silently undo the remat.
        step = nn.remat(step, prevent_cse=cfg.unroll_iterations)
    return nn.scan(
        step,
        variable_broadcast="params",
        variable_axes={"intermediates": 0},
        split_rngs={"params": False},
        in_axes=(nn.broadcast,) * n_broadcast,
        length=iters,
        unroll=iters if cfg.unroll_iterations else 1,
    )


class SelectiveRAFT(nn.Module):
    """Selective-RAFT.

    ``__call__`` returns, with ``test_mode=False``, ``{"disp_preds": (iters, B, H, W)}``:
    the full-resolution disparity after every iteration (what the sequence loss
    needs); with ``test_mode=True`` only the last one, (B, H, W), upsampled once.
    ``disp_init`` (B, H / 2**n_downsample, W / 2**n_downsample), positive, starts the
    iterations from a given disparity instead of zero. ``train`` is accepted for a
    signature shared with Selective-IGEV; it changes nothing here because the
    official training keeps every 2D batch norm frozen and uses no dropout.
    """

    config: SelectiveRAFTConfig = SelectiveRAFTConfig()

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

        # Instance norm is per sample, so both views go through the encoder as one batch.
        fmaps = FeatureEncoder(
            output_dim=cfg.feature_dim,
            n_downsample=cfg.n_downsample,
            dtype=dtype,
            widths=cfg.encoder_dims,
            name="fnet",
        )(jnp.concatenate([image1, image2], axis=0))
        fmap1, fmap2 = fmaps[:batch], fmaps[batch:]
        self.sow("intermediates", "fmap1", fmap1)
        self.sow("intermediates", "fmap2", fmap2)
        pyramid = correlation_pyramid(correlation_volume(fmap1, fmap2), cfg.corr_levels)

        dims = (cfg.hidden_dim,) * CONTEXT_LEVELS
        levels = ContextEncoder(
            output_dims=(dims, dims),
            n_downsample=cfg.n_downsample,
            num_levels=CONTEXT_LEVELS,
            dtype=dtype,
            widths=cfg.encoder_dims,
            name="cnet",
        )(image1)
        net = tuple(jnp.tanh(hidden) for hidden, _ in levels)
        cam = ChannelAttentionEnhancement(dtype=dtype, name="cam")
        sam = SpatialAttentionExtractor(dtype=dtype, name="sam")
        inp = [nn.relu(context) for _, context in levels]
        inp = tuple(cam(c) * c for c in inp)
        att = tuple(sam(c) for c in inp)
        for name, values in (("net", net), ("inp", inp), ("att", att)):
            self.sow("intermediates", name, values)

        height, width = fmap1.shape[1:3]
        coords0 = jnp.broadcast_to(jnp.arange(width, dtype=real), (batch, height, width))
        coords1 = coords0
        if disp_init is not None:
            if disp_init.shape != (batch, height, width):
                raise ValueError(
                    f"disp_init must have shape {(batch, height, width)}, got {disp_init.shape}"
                )
            coords1 = coords0 - disp_init.astype(real)

        scan = refinement_scan(RefinementStep, cfg, iters, n_broadcast=4)
        mask0 = jnp.zeros(
            (batch, height, width, 9 * cfg.downsample_factor**2), dtype
        )
        (_, coords1, mask), disp_ups = scan(cfg, test_mode, name="refinement")(
            (net, coords1, mask0), inp, att, pyramid, coords0
        )
        if test_mode:
            return -convex_upsample(coords1 - coords0, mask, cfg.downsample_factor)
        return {"disp_preds": disp_ups}
