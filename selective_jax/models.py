"""The registry of models: how each is built, configured and named in official checkpoints.

Train, eval, predict, the converter and the parity harness look models up here by the
official name (``selective_raft``, ``selective_igev``).
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any, Callable, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp

from selective_jax.config import SelectiveIGEVConfig, SelectiveRAFTConfig
from selective_jax import igev, raft


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """What the rest of the project needs to know about one model.

    Attributes:
      name: the official model name, as in a fixture's ``meta.model``.
      config_cls: its frozen architecture config; ``from_official_args`` reads the
        official argparse names.
      build: config -> the Flax module.
      size_multiple: image height and width must be multiples of this.
      module_prefixes: official top-level module name -> Flax path prefix, where
        they differ (the update block lives inside the scanned refinement step).
      key_renames: (regex, replacement) applied to official keys before mapping; used
        for keys that alias another tensor (e.g. ``downsample.1`` is ``norm3``).
      transposed_convs: regexes of official module paths that are transposed convs.
      unused_prefixes: config -> official key prefixes that the official forward
        never uses (their tensors exist in checkpoints but not in the Flax model).
    """

    name: str
    config_cls: type
    build: Callable[[Any], nn.Module]
    size_multiple: Callable[[Any], int]
    module_prefixes: Mapping[str, tuple[str, ...]] = dataclasses.field(default_factory=dict)
    key_renames: tuple[tuple[str, str], ...] = ()
    transposed_convs: tuple[str, ...] = ()
    unused_prefixes: Callable[[Any], tuple[str, ...]] = lambda config: ()

    def variable_shapes(self, config) -> Any:
        """The model's variables as ShapeDtypeStructs, without allocating them."""
        model = self.build(config)
        multiple = self.size_multiple(config)
        image = jnp.zeros((1, multiple * 2, multiple * 2, 3), jnp.float32)
        return jax.eval_shape(
            lambda: model.init(jax.random.PRNGKey(0), image, image, iters=1, test_mode=True)
        )

    def is_transposed_conv(self, module_path: str) -> bool:
        return any(re.fullmatch(pattern, module_path) for pattern in self.transposed_convs)


def _raft_unused(config: SelectiveRAFTConfig) -> tuple[str, ...]:
    # With one GRU level the official update block never calls gru04.
    return ("update_block.gru04.",) if config.n_gru_layers == 1 else ()


SELECTIVE_RAFT = ModelSpec(
    name="selective_raft",
    config_cls=SelectiveRAFTConfig,
    build=raft.SelectiveRAFT,
    size_multiple=raft.size_multiple,
    module_prefixes={"update_block": ("refinement", "update_block")},
    key_renames=((r"\.downsample\.1\.", ".norm3."),),
    unused_prefixes=_raft_unused,
)



def _igev_unused(config: SelectiveIGEVConfig) -> tuple[str, ...]:
    # The hourglass's last transposed conv builds a BatchNorm3d it never applies; the
    # context network always builds all three levels but computes n_gru_layers; with
    # one GRU level the update block never calls gru04.
    unused = ["cost_agg.conv1_up.bn."]
    if config.n_gru_layers < 3:
        unused += ["cnet.layer5.", "cnet.outputs16."]
    if config.n_gru_layers < 2:
        unused += ["cnet.layer4.", "cnet.outputs08.", "update_block.gru04."]
    return tuple(unused)


SELECTIVE_IGEV = ModelSpec(
    name="selective_igev",
    config_cls=SelectiveIGEVConfig,
    build=igev.SelectiveIGEV,
    size_multiple=igev.size_multiple,
    module_prefixes={"update_block": ("refinement", "update_block")},
    key_renames=(
        (r"\.downsample\.1\.", ".norm3."),
        # The shared context encoder names its heads by Selective-RAFT's levels, one
        # step coarser than IGEV's (applied in this order, each name moves once).
        (r"^cnet\.outputs16\.", "cnet.outputs32."),
        (r"^cnet\.outputs08\.", "cnet.outputs16."),
        (r"^cnet\.outputs04\.", "cnet.outputs08."),
        # IGEV's motion encoder calls its disparity convs convd*, RAFT's convf*.
        (r"^update_block\.encoder\.convd", "update_block.encoder.convf"),
    ),
    transposed_convs=(
        r"feature\.deconv(32_16|16_8|8_4)\.conv1\.conv",
        r"spx_2(_gru)?\.conv1\.conv",
        r"spx(_gru)?\.0",
        r"cost_agg\.conv[123]_up\.conv",
    ),
    unused_prefixes=_igev_unused,
)

MODELS: dict[str, ModelSpec] = {SELECTIVE_RAFT.name: SELECTIVE_RAFT, SELECTIVE_IGEV.name: SELECTIVE_IGEV}


def get_model_spec(name: str) -> ModelSpec:
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; choose one of {sorted(MODELS)}") from None
