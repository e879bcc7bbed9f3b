"""The IGEV family (paper Sec. 3, Tab. 5): IGEV-Stereo and Selective-IGEV, as
:class:`~selective_jax.models.config.IGEVConfig` composes them.

Inputs are NHWC images with values in [0, 255]; the model predicts positive
disparity (left x minus right x), as the official code does.

1. Features (``parts.mobilenet.FeatureNetwork``) of both images at 1/4..1/32, with 1/2
   and 1/4 instance-normalised stems; the 1/4 stem is concatenated to the 1/4 features.
2. Descriptors (3x3 ``BasicConv_IN`` and a 1x1 conv) correlated group-wise into a
   cost volume, filtered into the geometry encoding volume (``parts.aggregation``), whose
   soft-argmin is the initial disparity at 1/4.
3. Context (``parts.encoders.ContextEncoder``, batch norm) -> hidden states and the
   recurrent context (``parts.context``: CSA for Selective-IGEV, per-gate biases for
   IGEV-Stereo).
4. Iterations (``parts.refinement``): look up the combined geometry encoding volume
   (``parts.geometry``) at the current disparity, update with the multi-level update
   block (``parts.update``), add the residual.
5. Learned upsampling: superpixel weights from the update block's 32-channel mask
   features and the 1/2 stem (``spx_2_gru``, ``spx_gru``), softmax over the 3x3
   neighbourhood, ``context_upsample``; the initial disparity has its own weights
   from the 1/4 features (``spx_4``, ``spx_2``, ``spx``).

Intermediates (``mutable=['intermediates']``): ``feature_left`` (4 levels),
``stem_2x``, ``match_left``, ``match_right``, ``gwc_volume`` (after the feature
attention), ``geo_volume``, ``net``, ``inp`` and ``att`` or ``cz``/``cr``/``cq``, and per
iteration ``lookup``, ``delta_disp`` and ``mask`` (the scaled mask features).
"""

from __future__ import annotations

from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.models.config import IGEVConfig, compute_dtype
from selective_jax.parts.aggregation import GWC_GROUPS, Hourglass, disparity_regression, group_correlation_volume
from selective_jax.parts.context import hidden_and_context
from selective_jax.parts.conv_blocks import BasicConv, Conv2x, FeatureAttention, conv_transpose
from selective_jax.parts.encoders import ContextEncoder
from selective_jax.parts.geometry import combined_geometry_volume
from selective_jax.parts.layers import Dtype, after, conv, instance_norm
from selective_jax.parts.mobilenet import FeatureNetwork
from selective_jax.parts.refinement import prepare_stereo_pair, refinement_scan
from selective_jax.parts.update import UpdateBlockSpec
from selective_jax.parts.upsample import context_upsample

FEATURE_FACTOR = 4  # the disparity is estimated at 1/4 resolution
SIZE_MULTIPLE = 32  # the feature network's coarsest level is 1/32
DESCRIPTOR_CHANNELS = 96


def size_multiple(config: IGEVConfig) -> int:
    """Image sizes must divide into the feature network's 1/32 level."""
    return SIZE_MULTIPLE


def conv_in_block(features: int, stride: int, name: str, dtype: Dtype) -> Callable[[jax.Array], jax.Array]:
    """``BasicConv_IN`` then a bias-free 3x3 conv, instance norm and ReLU: the official
    ``stem_2``, ``stem_4`` and ``spx_4`` sequentials, whose children ``<name>_0`` and
    ``<name>_1`` it builds in the calling module; the returned function applies them (to
    any number of maps, with the same parameters)."""
    first = BasicConv(features, kernel_size=3, stride=stride, padding=1, norm="instance", dtype=dtype, name=f"{name}_0")
    second = conv(features, kernel_size=3, padding=1, use_bias=False, dtype=dtype, name=f"{name}_1")
    return lambda x: nn.relu(instance_norm(second(first(x))))


class IGEVStereo(nn.Module):
    """An IGEV-family network.

    ``__call__`` returns, with ``test_mode=False``, ``{"disp_preds": (iters, B, H, W),
    "init_disp": (B, H, W)}``: the full-resolution disparity after every iteration and
    the upsampled initial disparity (both supervised by the official loss); with
    ``test_mode=True`` only the last prediction, (B, H, W), upsampled once.

    ``disp_init`` (B, H/4, W/4), positive, starts the iterations from a given
    disparity instead of the initial disparity of the geometry encoding volume, which
    ``init_disp`` still returns (the official forward takes a ``flow_init`` that it
    never uses). ``train=True`` is the
    official training mode after ``freeze_bn()``: the 3D batch norms use batch
    statistics and update their running averages, so apply it with
    ``mutable=['batch_stats']``; 2D batch norms are always frozen.
    """

    config: IGEVConfig = IGEVConfig()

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
        # Volumes, disparities and upsampling weights run in at least float32.
        real = jnp.promote_types(dtype, jnp.float32)
        images = jnp.concatenate([image1, image2], axis=0)

        # Every 2D norm is per sample (instance norm, frozen batch norm), so both
        # views go through the feature network as one batch; the stems go view by view:
        # the left's 1/2 map is kept for the upsampling of training's predictions, where
        # a slice of both views' map would keep the right's alive too (0.17 GiB at
        # 1984x2880); test mode computes it again after the iterations.
        features = FeatureNetwork(dtype, name="feature")(images)
        stem_2_block = conv_in_block(32, 2, "stem_2", dtype)
        stem_2 = [stem_2_block(image1), stem_2_block(image2)]
        stem_4_block = conv_in_block(48, 2, "stem_4", dtype)
        stem_4 = [stem_4_block(x) for x in stem_2]
        features[0] = jnp.concatenate([features[0], jnp.concatenate(stem_4, axis=0)], axis=-1)
        features_left = [f[:batch] for f in features]
        stem_2x = stem_2[0]

        match = BasicConv(DESCRIPTOR_CHANNELS, kernel_size=3, padding=1, norm="instance", dtype=dtype, name="conv")(features[0])
        match = conv(DESCRIPTOR_CHANNELS, kernel_size=1, padding=0, dtype=dtype, name="desc")(match)
        match_left, match_right = match[:batch], match[batch:]

        volume = group_correlation_volume(match_left, match_right, cfg.max_disp // FEATURE_FACTOR, GWC_GROUPS)
        volume = BasicConv(GWC_GROUPS, kernel_size=3, padding=1, norm="batch", ndim=3, dtype=dtype,
                           conv3d_lowering=cfg.conv3d_lowering, name="corr_stem")(
            volume.astype(dtype), train
        )
        volume = FeatureAttention(GWC_GROUPS, dtype, name="corr_feature_att")(volume, features_left[0])
        geo_volume = Hourglass(GWC_GROUPS, dtype, cfg.conv3d_lowering, name="cost_agg")(
            volume, features_left, train
        )
        logits = conv(1, kernel_size=3, use_bias=False, ndim=3, dtype=dtype, conv3d_lowering=cfg.conv3d_lowering,
                      name="classifier")(geo_volume)
        init_disp = disparity_regression(logits[..., 0].astype(real))
        for name, value in (
            ("feature_left", tuple(features_left)), ("stem_2x", stem_2x), ("match_left", match_left),
            ("match_right", match_right), ("gwc_volume", volume), ("geo_volume", geo_volume),
        ):
            self.sow("intermediates", name, value)

        # Superpixel weights of the initial disparity (built at init in any mode).
        if not test_mode or self.is_initializing():
            spx = conv_in_block(24, 1, "spx_4", dtype)(features_left[0])
            spx = Conv2x(32, "instance", dtype, name="spx_2")(spx, stem_2x)
            spx = conv_transpose(9, dtype=dtype, name="spx_0")(spx)
            init_weights = jax.nn.softmax(spx.astype(real), axis=-1)

        levels, _ = ContextEncoder(
            output_dims=(cfg.hidden_dims, cfg.hidden_dims),
            n_downsample=cfg.n_downsample,
            num_levels=cfg.n_gru_layers,
            dtype=dtype,
            name="cnet",
        )(images[:batch])
        net, context = hidden_and_context(self, levels, cfg.context, cfg.n_gru_layers, dtype)

        geometry = combined_geometry_volume(match_left, match_right, geo_volume, cfg.corr_levels)
        disp = init_disp
        if disp_init is not None:
            if disp_init.shape != init_disp.shape:
                raise ValueError(f"disp_init must have shape {init_disp.shape}, got {disp_init.shape}")
            disp = disp_init.astype(real)

        block = UpdateBlockSpec(cfg, "features", mask_scale=cfg.mask_feature_scale)
        height, width = init_disp.shape[1:]
        mask0 = jnp.zeros((batch, height, width, block.mask_channels), dtype)
        scan = refinement_scan(cfg, iters)(block, cfg.corr_radius, test_mode, dtype, name="refinement")
        (_, disp, mask_feat), per_iteration = scan((net, disp, mask0), context, geometry)

        spx_2_gru = Conv2x(32, "batch", dtype, name="spx_2_gru")
        spx_gru = conv_transpose(9, dtype=dtype, name="spx_gru_0")

        def upsample(disp, merged):
            weights = jax.nn.softmax(spx_gru(merged).astype(real), axis=-1)
            return context_upsample(disp, weights, FEATURE_FACTOR)

        if test_mode:
            # The left 1/2 stem again, from the image, after the iterations: kept through
            # them it would sit on the forward's peak (0.17 GiB at 1984x2880; the stem is
            # ~1 % of the forward's arithmetic). The same operations give the same map.
            stem_2x = stem_2_block(after(image1, disp))
            return upsample(disp, spx_2_gru(mask_feat, stem_2x))
        disps, mask_feats = per_iteration
        if cfg.unroll_iterations:
            # Unrolled iterations (the CPU training step) upsample one by one: XLA:CPU's
            # convolutions run a batch of these maps 2-3x slower per map than one map. The
            # stem's share of the merging conv is computed once.
            merged = spx_2_gru(list(mask_feats), stem_2x)
            disp_preds = jnp.stack([upsample(d, m) for d, m in zip(disps, merged)])
        else:
            # All iterations in one batch: (iters, B, ...) -> (iters * B, ...).
            merged = spx_2_gru(
                mask_feats.reshape(iters * batch, height, width, block.mask_channels), jnp.tile(stem_2x, (iters, 1, 1, 1))
            )
            disp_preds = upsample(disps.reshape(iters * batch, height, width), merged).reshape(iters, batch, *image1.shape[1:3])
        return {
            "disp_preds": disp_preds,
            "init_disp": context_upsample(init_disp, init_weights, FEATURE_FACTOR),
        }
