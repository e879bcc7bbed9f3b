"""Architecture configuration: one frozen object per model.

Train, eval, predict and the parity harness all build a model from one of these, so
the architecture is described in one place. ``from_official_args`` reads the official
code's argparse names (as stored in a reference fixture's ``meta.arch``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax.numpy as jnp

# float64 (with jax_enable_x64) exists to check the port against the official float64 run.
_DTYPES = {
    "float32": jnp.float32,
    "bfloat16": jnp.bfloat16,
    "float16": jnp.float16,
    "float64": jnp.float64,
}


class ConfigError(ValueError):
    """An architecture option that the model cannot be built with."""


@dataclasses.dataclass(frozen=True)
class SelectiveRAFTConfig:
    """Selective-RAFT (paper Sec. 3). Defaults are the released model's.

    Attributes:
      hidden_dim: channels of the hidden state and of the context at every level.
      n_downsample: the features' resolution is 1 / 2**n_downsample (2: 1/4).
      n_gru_layers: number of SRU levels (1/4, 1/8, 1/16), 1 to 3.
      corr_levels: levels of the correlation pyramid.
      corr_radius: taps looked up on each side of the current match per level.
      small_kernel_size, large_kernel_size: the SRU's two ConvGRU kernels (Sec. 3.4).
      dtype: compute dtype ("float32" or "bfloat16"); parameters and the
        correlation volume stay float32.
      remat: rematerialise each refinement iteration in the backward pass. Measured
        on XLA:CPU at 320x736, batch 2, 22 iterations: the step's memory plan drops
        from 25.8 to 9.3 GiB with a rolled scan; unrolled, XLA's scheduler keeps the
        recomputed activations alive and the plan stays at ~23 GiB.
      unroll_iterations: compile the refinement scan fully unrolled. XLA:CPU runs
        convolutions inside loop bodies, and their gradients, many times slower
        than outside (jax-ml/jax#12868); unrolling restores CPU speed at the cost of
        compile time linear in the iteration count. Leave off on accelerators.
      encoder_dims: widths of the encoders' three residual stages; the official
        (64, 96, 128). Narrower encoders are for tiny test and smoke models.
      feature_dim: channels of the feature network's output (official 256).
    """

    hidden_dim: int = 128
    n_downsample: int = 2
    n_gru_layers: int = 3
    corr_levels: int = 4
    corr_radius: int = 4
    small_kernel_size: int = 1
    large_kernel_size: int = 3
    dtype: str = "float32"
    remat: bool = False
    unroll_iterations: bool = False
    encoder_dims: tuple[int, int, int] = (64, 96, 128)
    feature_dim: int = 256

    def __post_init__(self):
        object.__setattr__(self, "encoder_dims", tuple(self.encoder_dims))
        if len(self.encoder_dims) != 3:
            raise ConfigError(f"encoder_dims needs three widths, got {self.encoder_dims}")
        if not 1 <= self.n_gru_layers <= 3:
            raise ConfigError(f"n_gru_layers must be 1, 2 or 3, got {self.n_gru_layers}")
        if not 0 <= self.n_downsample <= 3:
            raise ConfigError(f"n_downsample must be 0 to 3, got {self.n_downsample}")
        if self.corr_levels < 1 or self.corr_radius < 0:
            raise ConfigError(
                f"corr_levels must be >= 1 and corr_radius >= 0, got "
                f"{self.corr_levels} and {self.corr_radius}"
            )
        if self.hidden_dim < 16 or self.hidden_dim % 16:
            raise ConfigError(
                f"hidden_dim must be a positive multiple of 16 (channel attention "
                f"reduces by 16), got {self.hidden_dim}"
            )
        for name in ("small_kernel_size", "large_kernel_size"):
            if getattr(self, name) % 2 != 1:
                raise ConfigError(f"{name} must be odd, got {getattr(self, name)}")
        compute_dtype(self.dtype)

    @property
    def downsample_factor(self) -> int:
        return 2**self.n_downsample

    @classmethod
    def from_official_args(cls, arch: Mapping[str, Any], **overrides) -> "SelectiveRAFTConfig":
        """Build from the official ``train_stereo.py`` argument names."""
        fields = {
            name: arch[name]
            for name in ("hidden_dim", "n_downsample", "n_gru_layers", "corr_levels", "corr_radius")
            if name in arch
        }
        if arch.get("mixed_precision"):
            fields["dtype"] = arch.get("precision_dtype", "bfloat16")
        fields.update(overrides)
        return cls(**fields)


def compute_dtype(name: str):
    """The jnp dtype for a config's ``dtype`` string."""
    try:
        return _DTYPES[name]
    except KeyError:
        raise ConfigError(f"dtype must be one of {sorted(_DTYPES)}, got {name!r}") from None


@dataclasses.dataclass(frozen=True)
class SelectiveIGEVConfig:
    """Selective-IGEV (paper Sec. 3 on IGEV-Stereo). Defaults are the released model's.

    Attributes:
      hidden_dims: hidden-state and context channels per GRU level, coarsest first
        as the official ``--hidden_dims`` (1/16, 1/8, 1/4). The official model shares
        one channel attention (CAE) built for 128 channels across levels, so the
        three must be equal (and a multiple of 16); released models use 128.
      n_downsample: the context network's resolution 1 / 2**n_downsample; the feature
        network works at 1/4, so only 2 is possible (the official argument exists).
      n_gru_layers: number of SRU levels (1/4, 1/8, 1/16), 1 to 3; the context
        network computes only these levels.
      corr_levels: levels of both pyramids of the combined geometry encoding volume.
      corr_radius: taps looked up on each side per level.
      max_disp: disparity range of the geometry encoding volume, max_disp / 4 at 1/4
        resolution (192; 768 for full-resolution Middlebury). A multiple of 32: the
        hourglass halves the disparity axis three times. Also the training loss's
        validity bound.
      small_kernel_size, large_kernel_size: the SRU's two ConvGRU kernels (Sec. 3.4).
      dtype: compute dtype ("float32" or "bfloat16"; "float64" for exactness checks);
        parameters, the volumes and the disparity stay in at least float32.
      remat: rematerialise each refinement iteration in the backward pass (at
        320x736, batch 2, 22 iterations on XLA:CPU: 29.0 -> 13.6 GiB with a rolled
        scan, no saving unrolled; see SelectiveRAFTConfig).
      unroll_iterations: compile the refinement scan fully unrolled (the CPU
        workaround described in SelectiveRAFTConfig).
    """

    hidden_dims: tuple[int, ...] = (128, 128, 128)
    n_downsample: int = 2
    n_gru_layers: int = 3
    corr_levels: int = 2
    corr_radius: int = 4
    max_disp: int = 192
    small_kernel_size: int = 1
    large_kernel_size: int = 3
    dtype: str = "float32"
    remat: bool = False
    unroll_iterations: bool = False

    def __post_init__(self):
        # JSON and argparse give lists; the frozen config keeps a hashable tuple.
        if isinstance(self.hidden_dims, (str, bytes)) or not hasattr(self.hidden_dims, "__iter__"):
            raise ConfigError(f"hidden_dims must be a sequence of 3 ints, got {self.hidden_dims!r}")
        object.__setattr__(self, "hidden_dims", tuple(int(d) for d in self.hidden_dims))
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
        if not 1 <= self.n_gru_layers <= 3:
            raise ConfigError(f"n_gru_layers must be 1, 2 or 3, got {self.n_gru_layers}")
        if self.corr_levels < 1 or self.corr_radius < 0:
            raise ConfigError(
                f"corr_levels must be >= 1 and corr_radius >= 0, got "
                f"{self.corr_levels} and {self.corr_radius}"
            )
        if self.max_disp < 32 or self.max_disp % 32:
            raise ConfigError(f"max_disp must be a positive multiple of 32, got {self.max_disp}")
        for name in ("small_kernel_size", "large_kernel_size"):
            if getattr(self, name) % 2 != 1:
                raise ConfigError(f"{name} must be odd, got {getattr(self, name)}")
        compute_dtype(self.dtype)

    @classmethod
    def from_official_args(cls, arch: Mapping[str, Any], **overrides) -> "SelectiveIGEVConfig":
        """Build from the official Selective-IGEV ``train_stereo.py`` argument names.

        ``corr_implementation``, ``shared_backbone`` and ``slow_fast_gru`` are accepted
        by the official scripts but unused by its model, so they are ignored here too.
        """
        fields = {
            name: arch[name]
            for name in ("hidden_dims", "n_downsample", "n_gru_layers", "corr_levels", "corr_radius", "max_disp")
            if name in arch
        }
        if arch.get("mixed_precision"):
            fields["dtype"] = arch.get("precision_dtype", "bfloat16")
        fields.update(overrides)
        return cls(**fields)
