"""Selective-IGEV (paper Sec. 3, Table 7): IGEV-Stereo with CSA and SRUs.

Inputs are NHWC images with values in [0, 255]; the model predicts positive
disparity (left x minus right x), as the official code does.

1. Features (``mobilenet.FeatureNetwork``) of both images at 1/4..1/32, with 1/2 and
   1/4 instance-normalised stems; the 1/4 stem is concatenated to the 1/4 features.
2. Descriptors (3x3 ``BasicConv_IN`` and a 1x1 conv) correlated group-wise into a
   cost volume, filtered into the geometry encoding volume (``aggregation``), whose
   soft-argmin is the initial disparity at 1/4.
3. Context (``encoders.ContextEncoder``, batch norm) gives each GRU level its hidden
   state (tanh) and its context, through CAE and SAE (``attention``) as in
   Selective-RAFT.
4. Iterations (``nn.scan``): look up the combined geometry encoding volume
   (``geometry``) at the current disparity, update with the Selective multi-level
   update block, add the residual.
5. Learned upsampling: superpixel weights from the update block's 32-channel mask
   features and the 1/2 stem (``spx_2_gru``, ``spx_gru``), softmax over the 3x3
   neighbourhood, ``context_upsample``; the initial disparity has its own weights
   from the 1/4 features (``spx_4``, ``spx_2``, ``spx``).

Intermediates (``mutable=['intermediates']``): ``feature_left`` (4 levels),
``stem_2x``, ``match_left``, ``match_right``, ``gwc_volume`` (after the feature
attention), ``geo_volume``, ``net``, ``inp``, ``att``, and per iteration ``lookup``,
``delta_disp`` and ``mask_feat`` (x0.25 applied).
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.aggregation import GWC_GROUPS, Hourglass, disparity_regression, group_correlation_volume
from selective_jax.attention import ChannelAttentionEnhancement, SpatialAttentionExtractor
from selective_jax.config import SelectiveIGEVConfig, compute_dtype
from selective_jax.conv_blocks import BasicConv, Conv2x, FeatureAttention, conv_transpose
from selective_jax.encoders import ContextEncoder
from selective_jax.geometry import CombinedGeometryVolume, combined_geometry_volume, lookup_geometry
from selective_jax.layers import Dtype, conv, instance_norm
from selective_jax.mobilenet import FeatureNetwork
from selective_jax.raft import prepare_stereo_pair, refinement_scan
from selective_jax.update import DispHead, MotionEncoder, SelectiveConvGRU, pool2x, resize_like
from selective_jax.upsample import neighbourhood_3x3

FEATURE_FACTOR = 4  # the disparity is estimated at 1/4 resolution
SIZE_MULTIPLE = 32  # the feature network's coarsest level is 1/32
MASK_FEATURES = 32  # channels of the update block's mask features
DESCRIPTOR_CHANNELS = 96


def size_multiple(config: SelectiveIGEVConfig) -> int:
    """Image sizes must divide into the feature network's 1/32 level."""
    return SIZE_MULTIPLE


def context_upsample(disp: jax.Array, weights: jax.Array) -> jax.Array:
    """Official ``context_upsample`` of a 1/4 disparity, scaled by 4 to full resolution.

    disp (B, h, w), weights (B, 4h, 4w, 9) (softmax over the last axis) -> (B, 4h, 4w):
    each pixel is the weighted sum of the zero-padded 3x3 neighbourhood (``F.unfold``
    order) of its parent pixel (nearest upsampling of the unfolded taps).
    """
    batch, height, width = disp.shape
    factor = FEATURE_FACTOR
    if weights.shape != (batch, factor * height, factor * width, 9):
        raise ValueError(
            f"upsampling weights have shape {weights.shape}, expected "
            f"{(batch, factor * height, factor * width, 9)}"
        )
    taps = neighbourhood_3x3(factor * disp)  # (B, h, w, 9)
    weights = weights.reshape(batch, height, factor, width, factor, 9)
    up = jnp.sum(weights * taps[:, :, None, :, None, :], axis=-1)
    return up.reshape(batch, factor * height, factor * width)


def conv_in_block(x: jax.Array, features: int, stride: int, name: str, dtype: Dtype) -> jax.Array:
    """``BasicConv_IN`` then a bias-free 3x3 conv, instance norm and ReLU: the official
    ``stem_2``, ``stem_4`` and ``spx_4`` sequentials, whose children ``<name>_0`` and
    ``<name>_1`` it builds in the calling module."""
    x = BasicConv(features, 3, stride, 1, "instance", dtype=dtype, name=f"{name}_0")(x)
    x = conv(features, 3, 1, 1, use_bias=False, dtype=dtype, name=f"{name}_1")(x)
    return nn.relu(instance_norm(x))


class IGEVUpdateBlock(nn.Module):
    """One refinement step over the GRU levels (official Selective-IGEV
    ``BasicSelectiveMultiUpdateBlock``).

    As Selective-RAFT's block: the SRUs update 1/16, 1/8, then 1/4 (the 1/4 level only
    when a coarser one exists), the motion encoder sees the looked-up geometry
    features and the disparity, a ``DispHead`` gives the residual. Instead of a convex
    upsampling mask it returns 32-channel mask features (3x3 conv, ReLU, x0.25) for
    the superpixel upsampling. ``hidden_dims`` is coarsest first, as the official.
    """

    hidden_dims: Sequence[int] = (128, 128, 128)
    n_gru_layers: int = 3
    small_kernel_size: int = 1
    large_kernel_size: int = 3
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(
        self,
        net: Sequence[jax.Array],
        inp: Sequence[jax.Array],
        geo_features: jax.Array,
        disp: jax.Array,
        att: Sequence[jax.Array],
    ) -> tuple[tuple[jax.Array, ...], jax.Array, jax.Array]:
        def sru(name, level):
            return SelectiveConvGRU(
                self.hidden_dims[2 - level], self.small_kernel_size, self.large_kernel_size,
                self.dtype, name=name,
            )

        net = list(net)
        levels = self.n_gru_layers
        if levels == 3:
            net[2] = sru("gru16", 2)(att[2], net[2], inp[2], pool2x(net[1]))
        if levels >= 2:
            coarser = [resize_like(net[2], net[1])] if levels == 3 else []
            net[1] = sru("gru08", 1)(att[1], net[1], inp[1], pool2x(net[0]), *coarser)

        # The official encoder names its disparity convs convd1/convd2 (convf* here).
        motion = MotionEncoder(self.dtype, name="encoder")(disp, geo_features)
        motion = jnp.concatenate([inp[0], motion], axis=-1)
        if levels > 1:
            net[0] = sru("gru04", 0)(att[0], net[0], motion, resize_like(net[1], net[0]))

        delta_disp = DispHead(256, self.dtype, name="disp_head")(net[0])
        mask_feat = nn.relu(conv(MASK_FEATURES, 3, dtype=self.dtype, name="mask_feat_4_0")(net[0]))
        return tuple(net), 0.25 * mask_feat, delta_disp


class RefinementStep(nn.Module):
    """One iteration: look up the combined volume at the current disparity, update.

    Scanned over iterations with ``nn.scan``. The disparity is cut from the gradient
    at the start of each step, as the official ``disp.detach()``. Emits the new
    disparity and mask features for the upsampling, which runs once on all
    iterations after the scan (it does not feed back into the loop).
    """

    config: SelectiveIGEVConfig
    test_mode: bool = False

    @nn.compact
    def __call__(self, carry, inp, att, volume: CombinedGeometryVolume):
        cfg = self.config
        dtype = compute_dtype(cfg.dtype)
        net, disp, _ = carry
        disp = jax.lax.stop_gradient(disp)
        geo_features = lookup_geometry(volume, disp, cfg.corr_radius)
        net, mask_feat, delta = IGEVUpdateBlock(
            hidden_dims=cfg.hidden_dims,
            n_gru_layers=cfg.n_gru_layers,
            small_kernel_size=cfg.small_kernel_size,
            large_kernel_size=cfg.large_kernel_size,
            dtype=dtype,
            name="update_block",
        )(net, inp, geo_features.astype(dtype), disp[..., None].astype(dtype), att)
        disp = disp + delta[..., 0].astype(disp.dtype)
        self.sow("intermediates", "lookup", geo_features)
        self.sow("intermediates", "delta_disp", delta[..., 0])
        self.sow("intermediates", "mask_feat", mask_feat)
        if self.test_mode:
            return (net, disp, mask_feat), None
        return (net, disp, mask_feat), (disp, mask_feat)


class SelectiveIGEV(nn.Module):
    """Selective-IGEV.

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

    config: SelectiveIGEVConfig = SelectiveIGEVConfig()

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
        # views go through the feature network and the stems as one batch.
        features = FeatureNetwork(dtype, name="feature")(images)
        stem_2 = conv_in_block(images, 32, 2, "stem_2", dtype)
        stem_4 = conv_in_block(stem_2, 48, 2, "stem_4", dtype)
        features[0] = jnp.concatenate([features[0], stem_4], axis=-1)
        features_left = [f[:batch] for f in features]
        stem_2x = stem_2[:batch]

        match = BasicConv(DESCRIPTOR_CHANNELS, 3, 1, 1, "instance", dtype=dtype, name="conv")(features[0])
        match = conv(DESCRIPTOR_CHANNELS, 1, padding=0, dtype=dtype, name="desc")(match)
        match_left, match_right = match[:batch], match[batch:]

        volume = group_correlation_volume(match_left, match_right, cfg.max_disp // FEATURE_FACTOR, GWC_GROUPS)
        volume = BasicConv(GWC_GROUPS, 3, 1, 1, "batch", ndim=3, dtype=dtype, name="corr_stem")(
            volume.astype(dtype), train
        )
        volume = FeatureAttention(GWC_GROUPS, dtype, name="corr_feature_att")(volume, features_left[0])
        geo_volume = Hourglass(GWC_GROUPS, dtype, name="cost_agg")(volume, features_left, train)
        logits = conv(1, 3, use_bias=False, ndim=3, dtype=dtype, name="classifier")(geo_volume)
        init_disp = disparity_regression(logits[..., 0].astype(real))
        for name, value in (
            ("feature_left", tuple(features_left)), ("stem_2x", stem_2x), ("match_left", match_left),
            ("match_right", match_right), ("gwc_volume", volume), ("geo_volume", geo_volume),
        ):
            self.sow("intermediates", name, value)

        # Superpixel weights of the initial disparity (built at init in any mode).
        if not test_mode or self.is_initializing():
            spx = conv_in_block(features_left[0], 24, 1, "spx_4", dtype)
            spx = Conv2x(32, "instance", dtype, name="spx_2")(spx, stem_2x)
            spx = conv_transpose(9, dtype=dtype, name="spx_0")(spx)
            init_weights = jax.nn.softmax(spx.astype(real), axis=-1)

        levels = ContextEncoder(
            output_dims=(cfg.hidden_dims, cfg.hidden_dims),
            n_downsample=cfg.n_downsample,
            num_levels=cfg.n_gru_layers,
            dtype=dtype,
            name="cnet",
        )(images[:batch])
        net = tuple(jnp.tanh(hidden) for hidden, _ in levels)
        cam = ChannelAttentionEnhancement(dtype=dtype, name="cam")
        sam = SpatialAttentionExtractor(dtype=dtype, name="sam")
        inp = [nn.relu(context) for _, context in levels]
        inp = tuple(cam(c) * c for c in inp)
        att = tuple(sam(c) for c in inp)
        for name, values in (("net", net), ("inp", inp), ("att", att)):
            self.sow("intermediates", name, values)

        geometry = combined_geometry_volume(match_left, match_right, geo_volume, cfg.corr_levels)
        disp = init_disp
        if disp_init is not None:
            if disp_init.shape != init_disp.shape:
                raise ValueError(f"disp_init must have shape {init_disp.shape}, got {disp_init.shape}")
            disp = disp_init.astype(real)

        scan = refinement_scan(RefinementStep, cfg, iters, n_broadcast=3)
        height, width = init_disp.shape[1:]
        mask0 = jnp.zeros((batch, height, width, MASK_FEATURES), dtype)
        (_, disp, mask_feat), per_iteration = scan(cfg, test_mode, name="refinement")(
            (net, disp, mask0), inp, att, geometry
        )

        spx_2_gru = Conv2x(32, "batch", dtype, name="spx_2_gru")
        spx_gru = conv_transpose(9, dtype=dtype, name="spx_gru_0")

        def upsample(disp, mask_feat, stem):
            weights = jax.nn.softmax(spx_gru(spx_2_gru(mask_feat, stem)).astype(real), axis=-1)
            return context_upsample(disp, weights)

        if test_mode:
            return upsample(disp, mask_feat, stem_2x)
        # All iterations in one batch: (iters, B, ...) -> (iters * B, ...).
        disps, mask_feats = per_iteration
        disp_preds = upsample(
            disps.reshape(iters * batch, height, width),
            mask_feats.reshape(iters * batch, height, width, MASK_FEATURES),
            jnp.tile(stem_2x, (iters, 1, 1, 1)),
        )
        return {
            "disp_preds": disp_preds.reshape(iters, batch, *disp_preds.shape[1:]),
            "init_disp": context_upsample(init_disp, init_weights),
        }
