"""What the project knows about each official PyTorch code base: its argument names,
its ``state_dict`` names, and how its outputs line up with the port's.

This is the edge between the two layouts: the checkpoint converter reads the key tables
(:class:`CheckpointKeys`), the parity harness the adapters (:class:`ParityAdapter`), and
nothing else in the project sees PyTorch's names, layout (NCHW) or sign convention.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from typing import Any, Callable, Mapping

import jax
import numpy as np

from selective_jax.errors import ConfigError
from selective_jax.models.config import compute_dtype
from selective_jax.parts import layers
from selective_jax.parts.normalization_refinement import NormalizationRefinement
from selective_jax.parts.refinement import normalize_image
from selective_jax.training.loss import sequence_loss

# The official train_stereo.py arguments each code base's model reads (others are accepted
# by the scripts and unused by the models).
SELECTIVE_RAFT_ARGS = ("hidden_dim", "n_downsample", "n_gru_layers", "corr_levels", "corr_radius")
RAFT_STEREO_ARGS = (
    "hidden_dims", "n_downsample", "n_gru_layers", "corr_levels", "corr_radius",
    "context_norm", "shared_backbone", "slow_fast_gru", "corr_implementation",
)
IGEV_ARGS = ("hidden_dims", "n_downsample", "n_gru_layers", "corr_levels", "corr_radius", "max_disp")
# DLNR's train_stereo.py also has --shared_backbone and --slow_fast_gru; its model reads neither.
DLNR_ARGS = ("hidden_dims", "n_downsample", "n_gru_layers", "corr_levels", "corr_radius", "corr_implementation")
# RAFT-Stereo's correlation implementations: all compute the same lookup ("alt" on the fly,
# "*_cuda" as CUDA kernels); "alt*" maps onto the port's on-the-fly lookup, the others onto
# its stored pyramid.
CORR_IMPLEMENTATIONS = ("reg", "alt", "reg_cuda", "alt_cuda")


def config_fields(arch: Mapping[str, Any], names: tuple[str, ...], family: str) -> dict[str, Any]:
    """Config fields from the official ``train_stereo.py`` arguments ``names`` in ``arch``."""
    fields = {name: arch[name] for name in names if name in arch}
    implementation = fields.pop("corr_implementation", "reg")
    if implementation not in CORR_IMPLEMENTATIONS:
        raise ConfigError(f"corr_implementation must be one of {', '.join(CORR_IMPLEMENTATIONS)}, got {implementation!r}")
    if implementation.startswith("alt"):
        fields["corr_implementation"] = "alt"
    if family == "raft" and "hidden_dims" in fields:
        dims = [int(d) for d in fields.pop("hidden_dims")]
        if len(set(dims)) != 1:
            raise ConfigError(
                f"hidden_dims must be three equal numbers (the official context convolutions pair "
                f"the finest context with the coarsest width), got {dims}"
            )
        fields["hidden_dim"] = dims[0]
    if arch.get("mixed_precision"):
        fields["dtype"] = arch.get("precision_dtype", "bfloat16")
    return fields


# ------------------------------------------------------------------------ state_dict names


# Official residual blocks register one norm as both ``norm3`` and ``downsample.1``.
_NORM3_ALIAS = (r"\.downsample\.1\.", ".norm3.")


@dataclasses.dataclass(frozen=True)
class CheckpointKeys:
    """How one code base's ``state_dict`` keys map onto the port's variables.

    Attributes:
      module_prefixes: official top-level module name -> Flax path prefix, where
        they differ (the update block lives inside the scanned refinement step).
      key_renames: (regex, replacement) applied in order to official keys before
        mapping: keys that alias another tensor (``downsample.1`` is ``norm3``), and
        modules the port names differently.
      transposed_convs: regexes of official module paths that are transposed convs.
      unused_prefixes: config -> official key prefixes the official forward never uses
        (their tensors exist in checkpoints but not in the Flax model).
      verbatim_leaves: parameter names other than weight/bias, copied as they are.
    """

    module_prefixes: Mapping[str, tuple[str, ...]] = dataclasses.field(
        default_factory=lambda: {"update_block": ("refinement", "update_block")}
    )
    key_renames: tuple[tuple[str, str], ...] = (_NORM3_ALIAS,)
    transposed_convs: tuple[str, ...] = ()
    unused_prefixes: Callable[[Any], tuple[str, ...]] = lambda config: ()
    verbatim_leaves: tuple[str, ...] = ()

    def is_transposed_conv(self, module_path: str) -> bool:
        return any(re.fullmatch(pattern, module_path) for pattern in self.transposed_convs)


def _one_eighth_base_renames(unit: str) -> tuple[tuple[str, str], ...]:
    """RAFT-Stereo (``gru``) and DLNR (``lstm``) name their units after a 1/8 base
    (``<unit>08`` runs at 1/4 with n_downsample 2) and their head after optical flow;
    applied in order, each name moves once onto the port's level names."""
    levels = (("08", "04"), ("16", "08"), ("32", "16"))
    return (
        *((rf"^update_block\.{unit}{old}\.", f"update_block.gru{new}.") for old, new in levels),
        (r"^update_block\.flow_head\.", "update_block.disp_head."),
    )


def _selective_raft_unused(config) -> tuple[str, ...]:
    # With one GRU level the official block never calls gru04.
    return ("update_block.gru04.",) if config.n_gru_layers == 1 else ()


def _raft_stereo_unused(config) -> tuple[str, ...]:
    # The official model always builds three context levels and three GRUs.
    unused = []
    if config.n_gru_layers < 3:
        unused += ["cnet.layer5.", "cnet.outputs32.", "update_block.gru32."]
    if config.n_gru_layers < 2:
        unused += ["cnet.layer4.", "cnet.outputs16.", "update_block.gru16."]
    return tuple(unused)


def _igev_unused(config, *, builds_every_gru: bool) -> tuple[str, ...]:
    # The hourglass's last transposed conv builds a BatchNorm3d it never applies; the
    # context network always builds all three levels but computes n_gru_layers; IGEV-Stereo
    # builds all three GRUs, Selective-IGEV those it runs (but gru04 with one level).
    unused = ["cost_agg.conv1_up.bn."]
    if config.n_gru_layers < 3:
        unused += ["cnet.layer5.", "cnet.outputs16."] + (["update_block.gru16."] if builds_every_gru else [])
    if config.n_gru_layers < 2:
        unused += ["cnet.layer4.", "cnet.outputs08."]
        unused += ["update_block.gru08."] if builds_every_gru else ["update_block.gru04."]
    return tuple(unused)


SELECTIVE_RAFT_KEYS = CheckpointKeys(unused_prefixes=_selective_raft_unused)

RAFT_STEREO_KEYS = CheckpointKeys(
    key_renames=(_NORM3_ALIAS, *_one_eighth_base_renames("gru")),
    unused_prefixes=_raft_stereo_unused,
)

_IGEV_RENAMES = (
    _NORM3_ALIAS,
    # The shared context encoder names its heads by RAFT-Stereo's levels, one step
    # coarser than IGEV's (applied in this order, each name moves once).
    (r"^cnet\.outputs16\.", "cnet.outputs32."),
    (r"^cnet\.outputs08\.", "cnet.outputs16."),
    (r"^cnet\.outputs04\.", "cnet.outputs08."),
    # IGEV's motion encoder calls its disparity convs convd*, RAFT's convf*.
    (r"^update_block\.encoder\.convd", "update_block.encoder.convf"),
)
_IGEV_TRANSPOSED = (
    r"feature\.deconv(32_16|16_8|8_4)\.conv1\.conv",
    r"spx_2(_gru)?\.conv1\.conv",
    r"spx(_gru)?\.0",
    r"cost_agg\.conv[123]_up\.conv",
)
SELECTIVE_IGEV_KEYS = CheckpointKeys(
    key_renames=_IGEV_RENAMES,
    transposed_convs=_IGEV_TRANSPOSED,
    unused_prefixes=functools.partial(_igev_unused, builds_every_gru=False),
)
IGEV_STEREO_KEYS = CheckpointKeys(
    key_renames=_IGEV_RENAMES,
    transposed_convs=_IGEV_TRANSPOSED,
    unused_prefixes=functools.partial(_igev_unused, builds_every_gru=True),
)


def _dlnr_unused(config) -> tuple[str, ...]:
    # The extractor builds a refinement stage and an output conv its forward never calls;
    # the update block always builds three LSTMs.
    unused = ["extractor.refinement.", "extractor.output."]
    if config.n_gru_layers < 3:
        unused.append("update_block.lstm32.")
    if config.n_gru_layers < 2:
        unused.append("update_block.lstm16.")
    return tuple(unused)


DLNR_KEYS = CheckpointKeys(
    key_renames=(
        _NORM3_ALIAS,
        # The extractor registers its context heads twice (outputsNN lists hold the same
        # modules); both names land on one Flax module.
        (r"^extractor\.outputs04\.0\.", "extractor.decoder_level1."),
        (r"^extractor\.outputs04\.1\.", "extractor.decoder_level1_copy."),
        (r"^extractor\.outputs08\.0\.", "extractor.reduce_chan_level2."),
        (r"^extractor\.outputs08\.1\.", "extractor.reduce_chan_level2_copy."),
        (r"^extractor\.outputs16\.[01]\.", "extractor.output16."),
        # Wrapper modules the port does not have: patch_embed.proj, Downsample/Upsample's
        # body.0, LayerNorm's body.
        (r"\.patch_embed\.proj\.", ".patch_embed."),
        (r"\.body\.0\.", "."),
        (r"\.(norm[12])\.body\.", r".\1."),
        *_one_eighth_base_renames("lstm"),
    ),
    transposed_convs=(r"normalizationRefinement\.deconv[1-4][ab]\.conv1\.conv",),
    unused_prefixes=_dlnr_unused,
    verbatim_leaves=("temperature",),
)


# --------------------------------------------------------------------------- parity adapters


def nchw(x: jax.Array) -> np.ndarray:
    """NHWC (or NDHWC) -> PyTorch's channel-first layout."""
    return np.moveaxis(np.asarray(x), -1, 1)


@dataclasses.dataclass(frozen=True)
class ParityAdapter:
    """How one family's outputs line up with a fixture's arrays.

    ``forward``: (model, variables, image1, image2, iters) -> {fixture name: array in
    the official layout and sign}. ``train_loss``: (model, params, other variables,
    batch, iters, max_disp) -> scalar loss of the official training step.
    ``disparity_sign``: the sign of the official disparity (the RAFTs predict negative
    disparity; the port's is positive).
    """

    forward: Callable[..., dict[str, np.ndarray]]
    train_loss: Callable[..., jax.Array]
    disparity_sign: int
    refinement: Callable[..., jax.Array] | None = None
    """DLNR: (model, variables, disp, image1, image2) -> the final refinement alone on a
    disparity in the official sign (the fixture's ``refine_in`` -> ``refine_out``)."""


# Per-level intermediates of parts.context: each becomes <name><level> in a fixture.
_LEVEL_ARRAYS = ("net", "inp", "att", "cz", "cr", "cq", "bi", "bf", "bc", "bo")


def _level_arrays(inter: Mapping[str, Any]) -> dict[str, np.ndarray]:
    return {
        f"{name}{level}": nchw(value)
        for name in _LEVEL_ARRAYS if name in inter
        for level, value in enumerate(inter[name][0])
    }


def _jit_forward(fn: Callable) -> Callable:
    """``jax.jit`` for a parity forward (op-by-op dispatch is slow), on CPU with Eigen's
    convolutions (:func:`layers.eigen_convolutions`), as :class:`~selective_jax.inference.Forward`
    compiles images from 384x512. The fixture's 2e-4 tolerance on the tanh hidden states,
    whose pre-activations reach ~400, needs their accuracy (RAFT-Stereo's 1/16 hidden
    state: 1.5e-4 this way, 1.9e-4 op by op). This chooses arithmetic only: ``--float64``
    is the exactness check.
    """
    return jax.jit(fn, compiler_options=layers.eigen_convolutions())


def _intermediates_forward(model, variables, image1, image2, iters):
    apply = _jit_forward(functools.partial(model.apply, iters=iters, test_mode=False, mutable=["intermediates"]))
    out, state = apply(variables, image1, image2)
    return out, state["intermediates"]


def _raft_forward(model, variables, image1, image2, iters) -> dict[str, np.ndarray]:
    return _raft_arrays(*_intermediates_forward(model, variables, image1, image2, iters))


def _raft_arrays(out, inter) -> dict[str, np.ndarray]:
    step = inter["refinement"]
    return {
        # The official RAFTs predict negative disparity.
        "disp_up": -np.asarray(out["disp_preds"])[:, 0],
        "delta_disp": -np.asarray(step["delta_disp"][0])[:, 0],
        "lookup0": nchw(step["lookup"][0][0]),
        "lookup_last": nchw(step["lookup"][0][-1]),
        "mask_last": nchw(step["mask"][0][-1]),
        "fmap1": nchw(inter["fmap1"][0]),
        "fmap2": nchw(inter["fmap2"][0]),
        **_level_arrays(inter),
    }


def _raft_train_loss(model, params, others, batch, iters, max_disp):
    out = model.apply({"params": params, **others}, batch["image1"], batch["image2"], iters=iters, train=True)
    # The official RAFTs train on -disp_gt; the absolute errors and the mask are the same.
    return sequence_loss(
        out["disp_preds"], batch["disp"], batch["valid"], final_disp=out.get("final_disp"),
        refinement_fired=out.get("refinement_fired"), max_disp=max_disp,
    )[0]


_EXTRACTOR_ARRAYS = {
    "enc1": "ext_enc1", "enc2": "ext_enc2", "enc3": "ext_enc3", "latent": "ext_latent",
    "dec3": "ext_dec3", "dec2": "ext_dec2", "features": "ext_v",
}


def _dlnr_forward(model, variables, image1, image2, iters) -> dict[str, np.ndarray]:
    out, inter = _intermediates_forward(model, variables, image1, image2, iters)
    arrays = _raft_arrays(out, inter)
    arrays["disp_final"] = -np.asarray(out["final_disp"])[0]
    for name, fixture_name in _EXTRACTOR_ARRAYS.items():
        arrays[fixture_name] = nchw(inter["extractor"][name][0])
    block = inter["refinement"]["update_block"]
    for level in range(model.config.n_gru_layers):
        for state in ("cell", "hidden"):
            per_iteration = block[f"{state}{level}"][0]
            arrays[f"{state}{level}_first"] = nchw(per_iteration[0])
            arrays[f"{state}{level}_last"] = nchw(per_iteration[-1])
    return arrays


def _dlnr_refinement(model, variables, disp, image1, image2) -> jax.Array:
    own = {collection: tree["normalizationRefinement"] for collection, tree in variables.items()}
    module = NormalizationRefinement(compute_dtype(model.config.dtype))
    # The official sign: the input and the output are negative disparities.
    return disp - module.apply(own, -disp, normalize_image(image1), normalize_image(image2))


def _igev_forward(model, variables, image1, image2, iters) -> dict[str, np.ndarray]:
    apply = _jit_forward(functools.partial(model.apply, iters=iters, test_mode=False, mutable=["intermediates"]))
    out, state = apply(variables, image1, image2)
    inter = state["intermediates"]
    step = inter["refinement"]
    arrays = {
        "init_disp_up": np.asarray(out["init_disp"])[:, None],
        "disp_up": np.asarray(out["disp_preds"])[:, 0],
        "delta_disp": np.asarray(step["delta_disp"][0])[:, 0],
        "lookup0": nchw(step["lookup"][0][0]),
        "lookup_last": nchw(step["lookup"][0][-1]),
        "mask_last": nchw(step["mask"][0][-1]),
        **_level_arrays(inter),
    }
    for name in ("stem_2x", "match_left", "match_right", "gwc_volume", "geo_volume"):
        arrays[name] = nchw(inter[name][0])
    for level, value in enumerate(inter["feature_left"][0]):
        arrays[f"feature_left{level}"] = nchw(value)
    return arrays


def _igev_train_loss(model, params, others, batch, iters, max_disp):
    def loss(params, others, batch):
        # Training mode updates the 3D batch norms' running averages; the loss ignores them.
        out, _ = model.apply(
            {"params": params, **others}, batch["image1"], batch["image2"], iters=iters,
            train=True, mutable=["batch_stats"],
        )
        return sequence_loss(
            out["disp_preds"], batch["disp"], batch["valid"], init_disp=out["init_disp"], max_disp=max_disp,
        )[0]

    # Forward and loss compiled as one program, the batch and the running statistics
    # as constants. The float32 gradient of the feature network's 1/32 transposed conv
    # is fragile on XLA:CPU: on a fixture with n_gru_layers=2, corr_levels=3 and
    # corr_radius=3 it lands 1.1x the official code's own float32-float64 distance
    # this way, 11x with the loss dispatched op by op or the batch passed as jit
    # arguments (the float64 port matches the official float64 gradient either way).
    return jax.jit(lambda params: loss(params, others, batch))(params)


RAFT_PARITY = ParityAdapter(_raft_forward, _raft_train_loss, disparity_sign=-1)
DLNR_PARITY = ParityAdapter(_dlnr_forward, _raft_train_loss, disparity_sign=-1, refinement=_dlnr_refinement)
IGEV_PARITY = ParityAdapter(_igev_forward, _igev_train_loss, disparity_sign=1)
