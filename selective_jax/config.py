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
      remat: rematerialise each refinement iteration in the backward pass.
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

    def __post_init__(self):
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
