"""Architecture configuration: one frozen object per network family.

Every network of the paper runs one loop (encode both views, build a cost volume, then
iterate look-up, recurrent update, disparity residual, and upsample); a config names the
part that fills each slot. :class:`RAFTConfig` covers RAFT-Stereo, Selective-RAFT, the
paper's ablations, DLNR and Selective-DLNR, :class:`IGEVConfig` IGEV-Stereo and Selective-IGEV. Their defaults are
the Selective models'; the model registry (:mod:`selective_jax.models.registry`) holds one
preset per named network. Train, eval, predict and the parity harness all build a model
from one of these, so the architecture is described in one place.

The recurrent slots, shared by both families (paper Sec. 3.3-3.4, Tab. 1, 7):

* ``context``: how each level's context reaches its recurrent unit. ``"csa"``: channel
  attention (CAE) on the context, which is concatenated into the unit's input, and the
  spatial attention map (SAE) that fuses an SRU's branches (the Selective models);
  ``"concat"``: the plain context concatenated into the input, no attention (the
  SRU-without-CSA ablation); ``"gate_biases"``: one convolution per level turns the
  context into per-gate biases added to the GRU's z, r and q pre-activations
  (RAFT-Stereo's and IGEV-Stereo's ``context_zqr_convs``; DLNR's ``bias_convs``, one per
  LSTM gate).
* ``recurrent_unit``: ``"sru"``, two cells (small and large kernel) fused; ``"gru"``, one
  3x3 ConvGRU (RAFT-Stereo, IGEV-Stereo); ``"lstm"``, one 3x3 ConvLSTM (DLNR).
* ``small_cell``/``large_cell`` with ``small_kernel_size``/``large_kernel_size``: an SRU
  branch is a ConvGRU (``"conv"``, k x k), a separable ConvGRU (``"separable"``, a (1, k)
  GRU then a (k, 1) GRU, the official ``RaftSepConvGRU``) or a k x k ConvLSTM (``"lstm"``,
  Selective-DLNR: "we just replace GRUs inside SRUs with LSTMs", Sec. 4.3).
* ``carry_cell_state``: LSTM units only. The released DLNR overwrites every LSTM cell
  state with the hidden state (it passes one list as both), so each step starts from
  ``c = h``; that is the default. True carries the cell state as an LSTM means to.
* ``fusion``: ``"attention"`` ``A*h_s + (1-A)*h_l`` (Eq. 5), ``"contrary"``
  ``(1-A)*h_s + A*h_l`` (Tab. 1's inverted weights), ``"sum"`` ``h_s + h_l`` (Tab. 1's SRU
  without CSA).
* ``update_lone_level``: with one GRU level, whether its unit runs at all. The released
  Selective code updates the finest level only when a coarser one exists (so with
  ``n_gru_layers=1`` the hidden state never changes); RAFT-Stereo and IGEV-Stereo update it.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from selective_jax.errors import ConfigError
from selective_jax.parts.layers import CONV3D_LOWERINGS

# float64 (with jax_enable_x64) exists to check the port against the official float64 run.
_DTYPES = {
    "float32": jnp.float32,
    "bfloat16": jnp.bfloat16,
    "float16": jnp.float16,
    "float64": jnp.float64,
}
CONTEXTS = ("csa", "concat", "gate_biases")
RECURRENT_UNITS = ("sru", "gru", "lstm")
CELLS = ("conv", "separable", "lstm")
FUSIONS = ("attention", "contrary", "sum")
CONTEXT_NORMS = ("batch", "instance", "group", "none")
ENCODERS = ("residual", "transformer")
FINAL_REFINEMENTS = ("none", "normalization")
CORR_IMPLEMENTATIONS = ("reg", "alt")
ITERATION_LOWERINGS = ("scan", "lax_scan")


def compute_dtype(name: str):
    """The jnp dtype for a config's ``dtype`` string."""
    try:
        return _DTYPES[name]
    except KeyError:
        raise ConfigError(f"dtype must be one of {sorted(_DTYPES)}, got {name!r}") from None


def _choice(config, name: str, choices: tuple[str, ...]) -> None:
    value = getattr(config, name)
    if value not in choices:
        raise ConfigError(f"{name} must be one of {', '.join(choices)}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class IterativeConfig:
    """The slots and options every iterative network shares (module docstring).

    Attributes:
      n_gru_layers: number of recurrent levels (1/4, 1/8, 1/16 with n_downsample 2), 1 to 3.
      corr_levels: levels of the correlation pyramid.
      corr_radius: taps looked up on each side of the current match per level.
      context, recurrent_unit, small_cell, large_cell, small_kernel_size,
        large_kernel_size, fusion, update_lone_level, carry_cell_state: the recurrent slots.
      slow_fast_gru: before each full update, update the coarser levels once more
        (the 1/16 level alone, then 1/16 and 1/8), as RAFT-Stereo's ``--slow_fast_gru``.
      dtype: compute dtype ("float32" or "bfloat16"; "float64" for exactness checks);
        parameters, the cost volumes and the disparity stay in at least float32.
      remat: rematerialise each refinement iteration in the backward pass. Measured
        on XLA:CPU at 320x736, batch 2, 22 iterations: the step's memory plan drops
        from 25.8 to 9.3 GiB (Selective-RAFT) and 29.0 to 13.6 GiB (Selective-IGEV)
        with a rolled scan; unrolled, XLA's scheduler keeps the recomputed activations
        alive and the plan stays where it was.
      unroll_iterations: compile the refinement scan fully unrolled (True), rolled
        (False), or None: rolled, except in the training step on CPU, which unrolls.
        XLA:CPU runs convolution kernel gradients inside loop bodies many times slower
        than outside (jax-ml/jax#12868: a Selective-RAFT step at 320x736 took over an
        hour rolled). With the per-tap kernel gradients of ``layers.conv2d`` (on CPU in
        the training step and in rolled loops) a rolled 4-iteration step takes 59.7 s
        against 39.3 s unrolled, so CPU training still unrolls, at compile time linear
        in the iteration count; a rolled forward is as fast and compiles in a time
        independent of it. Accelerators need unrolling nowhere.
      iteration_lowering: how the refinement iterations are traced: "scan" (Flax's
        ``nn.scan``, the default) or "lax_scan", a plain ``jax.lax.scan`` applying the
        same step to its variables (the same parameters and outputs, but the steps'
        intermediates are not collected). The ONNX export sets "lax_scan": jax2onnx
        traces with a patched ``jnp.shape`` that nn.scan cannot take, and converts a
        ``lax.scan`` to one ONNX ``Loop`` (``selective_jax.export``).
      hoist_context_convs: compute the recurrent units' gate convs of the context (the
        input every iteration shares) once before the iterations (True; the iterations
        are then traced as with "lax_scan"); in every iteration, as the official code
        (False); or None: True in the training step and, where the hoisted outputs take
        at most ``inference.HOISTED_CONTEXT_MAX_BYTES``, in ``inference.Forward``; False
        elsewhere. Differentiated, the iterations' gradients of those convs are summed
        into one input and one kernel gradient each instead of one per iteration (the
        context is a quarter to a third of a gate's input). A forward computes them once
        instead of in every iteration (Selective-RAFT's and -IGEV's 32-iteration
        forwards at 384x512 ran 13-20 % faster) but keeps them alive through the loop
        (3 gates x 2 branches of 128-channel maps per level: 47 MiB at 384x512, 1.37
        GiB at full Middlebury resolution).
    """


    n_gru_layers: int = 3
    corr_levels: int = 4
    corr_radius: int = 4
    context: str = "csa"
    recurrent_unit: str = "sru"
    small_cell: str = "conv"
    large_cell: str = "conv"
    small_kernel_size: int = 1
    large_kernel_size: int = 3
    fusion: str = "attention"
    update_lone_level: bool = False
    carry_cell_state: bool = False
    slow_fast_gru: bool = False
    dtype: str = "float32"
    remat: bool = False
    unroll_iterations: bool | None = None
    iteration_lowering: str = "scan"
    hoist_context_convs: bool | None = None

    def __post_init__(self):
        for name in ("unroll_iterations", "hoist_context_convs"):
            if getattr(self, name) not in (None, True, False):
                raise ConfigError(f"{name} must be true, false or null, got {getattr(self, name)!r}")
        if not 1 <= self.n_gru_layers <= 3:
            raise ConfigError(f"n_gru_layers must be 1, 2 or 3, got {self.n_gru_layers}")
        if self.corr_levels < 1 or self.corr_radius < 0:
            raise ConfigError(
                f"corr_levels must be >= 1 and corr_radius >= 0, got "
                f"{self.corr_levels} and {self.corr_radius}"
            )
        _choice(self, "context", CONTEXTS)
        _choice(self, "recurrent_unit", RECURRENT_UNITS)
        _choice(self, "small_cell", CELLS)
        _choice(self, "large_cell", CELLS)
        _choice(self, "fusion", FUSIONS)
        _choice(self, "iteration_lowering", ITERATION_LOWERINGS)
        for name in ("small_kernel_size", "large_kernel_size"):
            if getattr(self, name) < 1 or getattr(self, name) % 2 != 1:
                raise ConfigError(f"{name} must be a positive odd number, got {getattr(self, name)}")
        if self.recurrent_unit == "sru" and self.context == "gate_biases":
            raise ConfigError(
                "an SRU takes its context in the input (its branches have different kernels): "
                "use context 'csa' or 'concat' with recurrent_unit 'sru'"
            )
        if self.recurrent_unit == "sru" and self.fusion != "sum" and self.context != "csa":
            raise ConfigError(
                f"fusion {self.fusion!r} weights the SRU's branches by the CSA attention map: "
                f"it needs context 'csa' (got {self.context!r}); use fusion 'sum' without CSA"
            )
        if self.context == "csa" and self.recurrent_unit != "sru":
            raise ConfigError(
                f"context 'csa' makes an attention map for an SRU's fusion; a single cell has "
                f"nothing to fuse: use context 'gate_biases' or 'concat' with recurrent_unit {self.recurrent_unit!r}"
            )
        if self.recurrent_unit == "sru" and (self.small_cell == "lstm") != (self.large_cell == "lstm"):
            raise ConfigError(
                f"an SRU fuses two states of one kind: small_cell and large_cell must both be 'lstm' "
                f"or neither (got {self.small_cell!r} and {self.large_cell!r})"
            )
        if self.carry_cell_state and self.cell != "lstm":
            raise ConfigError("carry_cell_state is an LSTM option: use recurrent_unit 'lstm' or SRU cells 'lstm'")
        compute_dtype(self.dtype)

    @property
    def cell(self) -> str:
        """The kind of the recurrent cells: "lstm" or "gru" (ConvGRUs of any kernel)."""
        if self.recurrent_unit == "lstm" or (self.recurrent_unit == "sru" and self.small_cell == "lstm"):
            return "lstm"
        return "gru"

    @property
    def has_attention(self) -> bool:
        """Whether the model computes CSA attention maps (and can draw them)."""
        return self.context == "csa"


@dataclasses.dataclass(frozen=True)
class RAFTConfig(IterativeConfig):
    """RAFT-Stereo's family (paper Sec. 3): residual encoders, the all-pairs 1D
    correlation pyramid, the multi-level update block, convex upsampling. Defaults are
    Selective-RAFT's.

    Attributes:
      hidden_dim: channels of the hidden state and of the context at every level. The
        official ``--hidden_dims`` (RAFT-Stereo) must be three equal numbers: its
        context convolutions pair the finest context with the coarsest width.
      n_downsample: the features' resolution is 1 / 2**n_downsample (2: 1/4).
      context_norm: the context network's norm ("batch", frozen as in the official
        training; "instance", "group", "none"), RAFT-Stereo's ``--context_norm``.
      shared_backbone: one residual trunk for context and features (RAFT-Stereo's
        ``--shared_backbone``): both images go through the context network's trunk,
        and a residual block and a 3x3 conv give the features.
      encoder_dims: widths of the encoders' three residual stages; the official
        (64, 96, 128). Narrower encoders are for tiny test and smoke models.
      feature_dim: channels of the feature network's output (official 256).
      context_levels: levels the context network computes (the coarsest sets the size
        multiple). 0: ``n_gru_layers`` (RAFT-Stereo); the released Selective-RAFT always
        computes all 3.
      motion_channels: channels of the displacement fed to the motion encoder: 1 (the
        disparity, Selective-RAFT) or 2 (RAFT-Stereo's optical-flow layout, x and a
        y that is always 0); the head predicts as many.
      encoder: "residual" (the encoders above) or "transformer": DLNR's channel-attention
        transformer U-Net, one network for the context (its three levels) and, through
        ``volume_conv`` (a residual block and a 3x3 conv to ``feature_dim``), the
        features; its context has 2 * transformer_width channels, so hidden_dim must be
        that (128); n_downsample must be 2, and the residual encoders' options
        (context_norm, shared_backbone, encoder_dims, context_levels) do not apply.
      transformer_width, transformer_blocks: the transformer's embedding width and
        blocks per level (official 64 and (4, 6, 6, 8)); narrower ones are for tests.
      corr_implementation: "reg", the stored all-pairs pyramid, or "alt": the same lookups
        computed on the fly from the features (RAFT-Stereo's ``alt``), O(H W C) memory
        instead of O(H W^2), for full-resolution images.
      final_refinement: "none", or "normalization": DLNR's normalization refinement of
        the last prediction, run as released only when the whole batch's final
        prediction is positive (``parts.normalization_refinement``).
    """


    hidden_dim: int = 128
    n_downsample: int = 2
    context_norm: str = "batch"
    shared_backbone: bool = False
    encoder_dims: tuple[int, int, int] = (64, 96, 128)
    feature_dim: int = 256
    context_levels: int = 3
    motion_channels: int = 1
    encoder: str = "residual"
    transformer_width: int = 64
    transformer_blocks: tuple[int, int, int, int] = (4, 6, 6, 8)
    final_refinement: str = "none"
    corr_implementation: str = "reg"

    def __post_init__(self):
        object.__setattr__(self, "encoder_dims", tuple(self.encoder_dims))
        object.__setattr__(self, "transformer_blocks", tuple(self.transformer_blocks))
        super().__post_init__()
        _choice(self, "encoder", ENCODERS)
        _choice(self, "final_refinement", FINAL_REFINEMENTS)
        _choice(self, "corr_implementation", CORR_IMPLEMENTATIONS)
        if self.encoder == "transformer":
            self._check_transformer_encoder()
        if len(self.encoder_dims) != 3:
            raise ConfigError(f"encoder_dims needs three widths, got {self.encoder_dims}")
        if not 0 <= self.n_downsample <= 3:
            raise ConfigError(f"n_downsample must be 0 to 3, got {self.n_downsample}")
        _choice(self, "context_norm", CONTEXT_NORMS)
        if self.hidden_dim < 16 or self.hidden_dim % 16:
            raise ConfigError(
                f"hidden_dim must be a positive multiple of 16 (channel attention "
                f"reduces by 16), got {self.hidden_dim}"
            )
        if self.context_norm == "group" and min(self.encoder_dims) % 8:
            raise ConfigError(f"group norm takes groups of 8 channels: encoder_dims {self.encoder_dims}")
        if self.context_levels not in (0, 1, 2, 3) or 0 < self.context_levels < self.n_gru_layers:
            raise ConfigError(
                f"context_levels must be 0 (n_gru_layers) or between n_gru_layers and 3, got {self.context_levels}"
            )
        if self.motion_channels not in (1, 2):
            raise ConfigError(f"motion_channels must be 1 or 2, got {self.motion_channels}")

    def _check_transformer_encoder(self) -> None:
        if self.hidden_dim != 2 * self.transformer_width or self.n_downsample != 2:
            raise ConfigError(
                f"the transformer encoder gives 2 * transformer_width ({2 * self.transformer_width}) context "
                f"channels at 1/4: it needs hidden_dim {2 * self.transformer_width} and n_downsample 2, got "
                f"{self.hidden_dim} and {self.n_downsample}"
            )
        if len(self.transformer_blocks) != 4 or min(self.transformer_blocks) < 1:
            raise ConfigError(f"transformer_blocks needs 4 positive counts, got {self.transformer_blocks}")
        defaults = {f.name: f.default for f in dataclasses.fields(RAFTConfig)}
        residual_only = [
            name for name in ("context_norm", "shared_backbone", "encoder_dims", "context_levels")
            if getattr(self, name) != defaults[name]
        ]
        if residual_only:
            raise ConfigError(
                f"{', '.join(residual_only)} configure the residual encoders; the transformer encoder has no such option"
            )

    @property
    def downsample_factor(self) -> int:
        return 2**self.n_downsample

    @property
    def computed_context_levels(self) -> int:
        return self.context_levels or self.n_gru_layers


@dataclasses.dataclass(frozen=True)
class IGEVConfig(IterativeConfig):
    """IGEV-Stereo's family (paper Sec. 3 on IGEV-Stereo): MobileNetV2 features, the
    combined geometry encoding volume, the multi-level update block, superpixel
    upsampling. Defaults are Selective-IGEV's.

    Attributes:
      hidden_dims: hidden-state and context channels per GRU level, coarsest first
        as the official ``--hidden_dims`` (1/16, 1/8, 1/4). The official models share
        one channel attention (CAE) built for 128 channels across levels, or pair the
        finest context with the coarsest width, so the three must be equal (and a
        multiple of 16); released models use 128.
      n_downsample: the context network's resolution 1 / 2**n_downsample; the feature
        network works at 1/4, so only 2 is possible (the official argument exists).
      max_disp: disparity range of the geometry encoding volume, max_disp / 4 at 1/4
        resolution (192; 768 for full-resolution Middlebury). A multiple of 32: the
        hourglass halves the disparity axis three times. Also the training loss's
        validity bound.
      mask_feature_scale: factor on the update block's 32-channel mask features
        (Selective-IGEV 0.25, to balance gradients as RAFT's mask; IGEV-Stereo 1).
      conv3d_lowering: how the cost volume's 3D convolutions are computed: "conv3d"
        (XLA's), "conv2d" (each as a sum of 2D convolutions over its depth taps, the same
        products summed in another order) or "auto" (the default: "conv2d" on CPU,
        "conv3d" elsewhere; :func:`~selective_jax.parts.layers.resolve_conv3d_lowering`).
        The ONNX export sets "conv2d": jax2onnx converts no ``lax`` 3D convolution.
    """


    corr_levels: int = 2
    hidden_dims: tuple[int, ...] = (128, 128, 128)
    n_downsample: int = 2
    max_disp: int = 192
    mask_feature_scale: float = 0.25
    conv3d_lowering: str = "auto"

    def __post_init__(self):
        # JSON and argparse give lists; the frozen config keeps a hashable tuple.
        if isinstance(self.hidden_dims, (str, bytes)) or not hasattr(self.hidden_dims, "__iter__"):
            raise ConfigError(f"hidden_dims must be a sequence of 3 ints, got {self.hidden_dims!r}")
        object.__setattr__(self, "hidden_dims", tuple(int(d) for d in self.hidden_dims))
        super().__post_init__()
        dims = self.hidden_dims
        if len(dims) != 3:
            raise ConfigError(f"hidden_dims must have 3 entries (1/16, 1/8, 1/4), got {dims}")
        if len(set(dims)) != 1 or dims[0] < 16 or dims[0] % 16:
            raise ConfigError(
                f"hidden_dims must be three equal positive multiples of 16 (one channel "
                f"attention, reducing by 16, serves every level), got {dims}"
            )
        if self.n_downsample != 2:
            raise ConfigError(
                f"n_downsample must be 2 (the feature network's 1/4 resolution), got {self.n_downsample}"
            )
        if self.max_disp < 32 or self.max_disp % 32:
            raise ConfigError(f"max_disp must be a positive multiple of 32, got {self.max_disp}")
        _choice(self, "conv3d_lowering", CONV3D_LOWERINGS)
