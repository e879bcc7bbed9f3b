"""The registry of models: every network of the paper as a family and a preset.

Train, eval, predict, the converter and the parity harness look models up here by name.
A model is data: a family (its config class and Flax module), a preset (the config
fields that make it this network), what the official code names its tensors and
arguments, and how its outputs compare with the official ones. A new network of an
existing family is a new entry; ``python -m selective_jax.models`` prints the table.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from selective_jax.errors import ConfigError
from selective_jax.models import igev, official, raft
from selective_jax.models.config import IGEVConfig, RAFTConfig


@dataclasses.dataclass(frozen=True)
class Family:
    """Networks built by one module from one config class."""

    name: str
    config_cls: type
    module: type[nn.Module]
    size_multiple: Callable[[Any], int]
    parity: official.ParityAdapter


RAFT = Family("raft", RAFTConfig, raft.RAFTStereo, raft.size_multiple, official.RAFT_PARITY)
IGEV = Family("igev", IGEVConfig, igev.IGEVStereo, igev.size_multiple, official.IGEV_PARITY)


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """One named network.

    Attributes:
      name: the registry name (the official ``meta.model`` of a parity fixture).
      title: as the paper writes it.
      family: its :class:`Family`.
      preset: config fields over the family's defaults that make this network.
      paper: where the paper reports it, and what (table, parameters in M).
      official_args: the official ``train_stereo.py`` arguments its code reads.
      keys: the official ``state_dict`` names (:class:`official.CheckpointKeys`).
      released: whether official checkpoints exist (the models a ``.pth`` is
        recognised as by its keys).
      train_max_disp: the official training's validity bound on |gt| (px); None: the
        config's ``max_disp`` (the IGEV family).
      parity: how its outputs line up with a fixture, where not its family's.
    """

    name: str
    title: str
    family: Family
    preset: Mapping[str, Any]
    paper: str
    official_args: tuple[str, ...]
    keys: official.CheckpointKeys
    released: bool = False
    train_max_disp: float | None = 192.0
    parity: official.ParityAdapter | None = None

    @property
    def config_cls(self) -> type:
        return self.family.config_cls

    @property
    def parity_adapter(self) -> official.ParityAdapter:
        return self.parity or self.family.parity

    def config(self, **fields) -> Any:
        """This network's config, with ``fields`` (architecture options) on top."""
        unknown = sorted(set(fields) - {f.name for f in dataclasses.fields(self.config_cls)})
        if unknown:
            raise ConfigError(f"{self.name} has no architecture option {', '.join(map(repr, unknown))}")
        values = {**self.preset, **fields}
        return self.config_cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})

    def config_from_official(self, arch: Mapping[str, Any], **fields) -> Any:
        """The config of an official ``train_stereo.py`` argument set (a fixture's ``meta.arch``)."""
        return self.config(**{**official.config_fields(arch, self.official_args, self.family.name), **fields})

    def build(self, config) -> nn.Module:
        return self.family.module(config)

    def size_multiple(self, config) -> int:
        return self.family.size_multiple(config)

    def loss_max_disp(self, config) -> float:
        return float(config.max_disp) if self.train_max_disp is None else self.train_max_disp

    def variable_shapes(self, config) -> Any:
        """The model's variables as ShapeDtypeStructs, without allocating them."""
        return _variable_shapes(self.family, config)

    def init(self, config, seed: int = 0) -> dict:
        """Fresh variables, seeded (compiled: initialising op by op is slow).

        On CPU the program compiles without LLVM's optimisations: it runs once, and each
        parameter's random draw is a loop of its own (Selective-IGEV's 166), which XLA:CPU
        otherwise takes 76 s to compile (26 s so, and 1 s to run instead of 0.2). The
        values are the optimised program's to float32 rounding (a few ulps of the
        truncated normals), the same from run to run. Inside a trace (``jax.eval_shape``) it
        is a nested jit, which takes no compiler options.
        """
        model = self.build(config)
        image = jnp.zeros(_init_image_shape(self.family, config), jnp.float32)
        rng = jax.random.PRNGKey(seed)
        top_level = not isinstance(rng, jax.core.Tracer)
        options = _CPU_FAST_COMPILE if top_level and jax.default_backend() == "cpu" else None
        init = jax.jit(lambda rng: model.init(rng, image, image, iters=1, test_mode=True), compiler_options=options)
        return init(rng)

    def count_parameters(self, config=None) -> int:
        """Trainable parameters of the Flax model."""
        shapes = self.variable_shapes(config if config is not None else self.config())
        return sum(int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(shapes["params"]))


# XLA:CPU's debug options for a program compiled to run once.
_CPU_FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def _init_image_shape(family: Family, config) -> tuple[int, int, int, int]:
    """The smallest images every level of the model and its pyramid fit (variables do not
    depend on the image size): 64 px per correlation level in width, the coarsest of
    the size multiple and 32 otherwise."""
    side = 2 * math.lcm(family.size_multiple(config), 32)
    return (1, side, max(side, 16 * 2**config.corr_levels), 3)


@functools.lru_cache(maxsize=64)
def _variable_shapes(family: Family, config) -> Any:
    # Traced once per architecture: the converter, the loaders and the counts all ask.
    model = family.module(config)
    image = jnp.zeros(_init_image_shape(family, config), jnp.float32)
    return jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), image, image, iters=1, test_mode=True))


_SELECTIVE_RAFT = dict(
    family=RAFT, official_args=official.SELECTIVE_RAFT_ARGS, keys=official.SELECTIVE_RAFT_KEYS,
)
_BASELINE = dict(context="gate_biases", recurrent_unit="gru", update_lone_level=True)
# DLNR's slots: the transformer extractor, RAFT-Stereo's 2-channel motion and head, the
# normalization refinement; Selective-DLNR swaps its LSTMs for an SRU of two LSTMs with CSA.
_DLNR = dict(
    family=RAFT, official_args=official.DLNR_ARGS, keys=official.DLNR_KEYS, train_max_disp=700.0,
    parity=official.DLNR_PARITY,
)
_DLNR_SLOTS = dict(encoder="transformer", motion_channels=2, update_lone_level=True, final_refinement="normalization")

MODELS: dict[str, ModelSpec] = {
    spec.name: spec
    for spec in (
        ModelSpec(
            "raft_stereo", "RAFT-Stereo", RAFT,
            dict(_BASELINE, context_levels=0, motion_channels=2),
            "baseline of Tab. 1, 5, 6, 7; 11.12 M",
            official.RAFT_STEREO_ARGS, official.RAFT_STEREO_KEYS, released=True, train_max_disp=700.0,
        ),
        ModelSpec("selective_raft", "Selective-RAFT", preset={}, paper="Tab. 1, 5, 6, 7; 11.65 M",
                  released=True, **_SELECTIVE_RAFT),
        ModelSpec("selective_raft_sum", "SRU (no CSA)", preset=dict(context="concat", fusion="sum"),
                  paper="Tab. 1 row 'SRU'; 11.65 M", **_SELECTIVE_RAFT),
        ModelSpec("selective_raft_contrary", "SRU + CSA (contrary)", preset=dict(fusion="contrary"),
                  paper="Tab. 1 row 'SRU+CSA (Contrary)'; 11.65 M", **_SELECTIVE_RAFT),
        ModelSpec("selective_raft_k1_sep5", "Selective-RAFT 1x1 + 1x5",
                  preset=dict(large_cell="separable", large_kernel_size=5),
                  paper="Tab. 7 row '1x1 + 1x5'", **_SELECTIVE_RAFT),
        ModelSpec("selective_raft_k3_sep5", "Selective-RAFT 3x3 + 1x5",
                  preset=dict(small_kernel_size=3, large_cell="separable", large_kernel_size=5),
                  paper="Tab. 7 row '3x3 + 1x5'", **_SELECTIVE_RAFT),
        ModelSpec(
            "dlnr", "DLNR", preset=dict(_DLNR_SLOTS, context="gate_biases", recurrent_unit="lstm"),
            paper="baseline of Tab. 5; 57.37 M", released=True, **_DLNR,
        ),
        ModelSpec(
            "selective_dlnr", "Selective-DLNR", preset=dict(_DLNR_SLOTS, small_cell="lstm", large_cell="lstm"),
            paper="Tab. 5; 58.09 M", **_DLNR,
        ),
        ModelSpec(
            "igev_stereo", "IGEV-Stereo", IGEV, dict(_BASELINE, mask_feature_scale=1.0),
            "baseline of Tab. 5, 6; 12.60 M", official.IGEV_ARGS, official.IGEV_STEREO_KEYS,
            released=True, train_max_disp=None,
        ),
        ModelSpec(
            "selective_igev", "Selective-IGEV", IGEV, {}, "Tab. 5, 6; 13.14 M", official.IGEV_ARGS,
            official.SELECTIVE_IGEV_KEYS, released=True, train_max_disp=None,
        ),
    )
}


def get_model_spec(name: str) -> ModelSpec:
    try:
        return MODELS[name]
    except KeyError:
        raise ConfigError(f"unknown model {name!r}; choose one of {', '.join(sorted(MODELS))}") from None
