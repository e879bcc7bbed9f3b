"""Official PyTorch checkpoints -> Flax variables, and the project's checkpoint file.

The conversion is driven by the Flax model's own variable tree: every official key is
mapped to one Flax leaf, transposed once from PyTorch's layout, and checked against the
shape the model expects. Missing, unexpected and mis-shaped keys are refused with a
message that names them.

Key mapping: the ``module.`` prefix that ``nn.DataParallel`` leaves is stripped; list
indices join the preceding name (``layer1.0.conv1`` -> ``layer1_0/conv1``); ``weight``
is a conv ``kernel`` (2D+ tensors: (O, I, *k) -> (*k, I, O); transposed convs
(I, O, *k) -> (*k, I, O) with the spatial axes flipped, the layout of Flax's
``nn.ConvTranspose`` with its default ``transpose_kernel=False``) or a norm ``scale`` (1D); ``running_mean``/``running_var``
go to ``batch_stats`` as ``mean``/``var``; ``num_batches_tracked`` is dropped; other
parameters a code base declares (``CheckpointKeys.verbatim_leaves``, e.g. DLNR's attention
``temperature``) keep their name and layout.

Command line::

    python -m selective_jax.convert sceneflow.pth sceneflow.msgpack --model selective_raft
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
from pathlib import Path
from typing import Any, Mapping

import jax
import numpy as np
from flax import serialization, traverse_util

from selective_jax.errors import CheckpointError, UserError
from selective_jax.models.registry import MODELS, ModelSpec, get_model_spec
from selective_jax.parts.mobilenet import is_backbone_module, timm_key_to_official

CHECKPOINT_FORMAT = "selective-jax/1"
_MAX_LISTED = 12


@dataclasses.dataclass(frozen=True)
class FlaxTarget:
    """Where one official tensor goes."""

    collection: str
    path: tuple[str, ...]
    transposed_conv: bool = False
    verbatim: bool = False

    def to_flax(self, array: np.ndarray) -> np.ndarray:
        return array if self.verbatim else to_flax_layout(array, self.transposed_conv)

    def to_torch(self, array: np.ndarray) -> np.ndarray:
        return array if self.verbatim else to_torch_layout(array, self.transposed_conv)


def strip_data_parallel(state_dict: Mapping[str, Any]) -> dict[str, Any]:
    """Remove the ``module.`` prefix that ``nn.DataParallel`` adds to every key."""
    return {k[len("module."):] if k.startswith("module.") else k: v for k, v in state_dict.items()}


def official_key_to_target(spec: ModelSpec, key: str) -> FlaxTarget | None:
    """The Flax leaf for an official key, or None for keys without one."""
    for pattern, replacement in spec.keys.key_renames:
        key = re.sub(pattern, replacement, key)
    *modules, leaf = key.split(".")
    if leaf == "num_batches_tracked":
        return None
    parts: list[str] = []
    for part in modules:
        if part.isdigit() and parts:
            parts[-1] = f"{parts[-1]}_{part}"
        else:
            parts.append(part)
    if parts and parts[0] in spec.keys.module_prefixes:
        parts = [*spec.keys.module_prefixes[parts[0]], *parts[1:]]
    transposed = spec.keys.is_transposed_conv(".".join(modules))
    if leaf == "running_mean":
        return FlaxTarget("batch_stats", (*parts, "mean"))
    if leaf == "running_var":
        return FlaxTarget("batch_stats", (*parts, "var"))
    if leaf == "bias":
        return FlaxTarget("params", (*parts, "bias"))
    if leaf == "weight":
        return FlaxTarget("params", (*parts, "weight"), transposed)
    if leaf in spec.keys.verbatim_leaves:
        return FlaxTarget("params", (*parts, leaf), verbatim=True)
    raise CheckpointError(f"checkpoint key {key!r} has a leaf name this converter does not know")


def _resolve_weight(target: FlaxTarget, ndim: int) -> FlaxTarget:
    if target.path[-1] != "weight":
        return target
    leaf = "kernel" if ndim >= 2 else "scale"
    return dataclasses.replace(target, path=(*target.path[:-1], leaf))


def to_flax_layout(array: np.ndarray, transposed_conv: bool = False) -> np.ndarray:
    """PyTorch (O, I, *k) -> Flax (*k, I, O); for transposed convs (I, O, *k) -> (*k, I, O)
    with the kernel flipped in space: PyTorch's transposed conv correlates the dilated
    input with the flipped kernel, Flax's (``transpose_kernel=False``) with the kernel
    as stored."""
    if array.ndim < 2:
        return array
    spatial = tuple(range(2, array.ndim))
    if transposed_conv:
        return np.transpose(np.flip(array, spatial), (*spatial, 0, 1))
    return np.transpose(array, (*spatial, 1, 0))


def to_torch_layout(array: np.ndarray, transposed_conv: bool = False) -> np.ndarray:
    """The inverse of :func:`to_flax_layout` (for comparing gradients with the official code)."""
    if array.ndim < 2:
        return array
    n = array.ndim
    if transposed_conv:
        return np.flip(np.transpose(array, (n - 2, n - 1, *range(n - 2))), tuple(range(2, n)))
    return np.transpose(array, (n - 1, n - 2, *range(n - 2)))


def flax_target_for(spec: ModelSpec, key: str, ndim: int) -> FlaxTarget | None:
    """The resolved Flax leaf (``kernel`` or ``scale`` decided by the tensor's rank)."""
    target = official_key_to_target(spec, key)
    return None if target is None else _resolve_weight(target, ndim)


def _listing(names) -> str:
    names = sorted(names)
    shown = ", ".join(names[:_MAX_LISTED])
    return shown + (f", ... ({len(names) - _MAX_LISTED} more)" if len(names) > _MAX_LISTED else "")


@dataclasses.dataclass(frozen=True)
class StateDictMatch:
    """How an official ``state_dict`` fits a model: the converted variables and every key
    that does not fit (missing, unexpected, mis-shaped, aliases holding different values)."""

    variables: dict[str, Any]
    missing: tuple[str, ...] = ()
    unexpected: tuple[str, ...] = ()
    misshaped: tuple[str, ...] = ()
    conflicting: tuple[str, ...] = ()

    @property
    def mismatches(self) -> int:
        return len(self.missing) + len(self.unexpected) + len(self.misshaped) + len(self.conflicting)

    def problems(self) -> list[str]:
        return [
            f"{len(names)} {what}: {_listing(names)}"
            for what, names in (
                ("missing", self.missing), ("unexpected", self.unexpected), ("mis-shaped", self.misshaped),
                ("aliases with different values", self.conflicting),
            )
            if names
        ]


def match_state_dict(state_dict: Mapping[str, Any], spec: ModelSpec, config: Any) -> StateDictMatch:
    """Map every official key onto the model's variables (see :func:`convert_state_dict`)."""
    state_dict = strip_data_parallel(state_dict)
    expected = {
        (collection, *path): leaf.shape
        for collection, tree in spec.variable_shapes(config).items()
        for path, leaf in traverse_util.flatten_dict(tree).items()
    }
    unused = spec.keys.unused_prefixes(config)
    converted: dict[tuple[str, ...], np.ndarray] = {}
    source_key: dict[tuple[str, ...], str] = {}
    unexpected, misshaped, conflicting = [], [], []
    misshaped_targets = set()
    for key, tensor in state_dict.items():
        array = _as_numpy(tensor)
        try:
            target = flax_target_for(spec, key, array.ndim)
        except CheckpointError:
            unexpected.append(key)
            continue
        if target is None or key.startswith(unused):
            continue
        flat = (target.collection, *target.path)
        if flat not in expected:
            unexpected.append(key)
            continue
        value = target.to_flax(array).astype(np.float32)
        if value.shape != tuple(expected[flat]):
            misshaped.append(f"{key} {tuple(array.shape)} (expected {_torch_shape(expected[flat], target)})")
            misshaped_targets.add(flat)
            continue
        if flat in converted:
            if not np.array_equal(converted[flat], value):
                conflicting.append(f"{source_key[flat]} / {key}")
            continue
        converted[flat] = value
        source_key[flat] = key
    missing = [
        "/".join(flat) for flat in expected if flat not in converted and flat not in misshaped_targets
    ]
    return StateDictMatch(
        traverse_util.unflatten_dict(converted), tuple(missing), tuple(unexpected), tuple(misshaped), tuple(conflicting)
    )


def convert_state_dict(
    state_dict: Mapping[str, Any], spec: ModelSpec, config: Any
) -> dict[str, Any]:
    """Official ``state_dict`` (tensors or numpy arrays) -> ``{'params', 'batch_stats'}``.

    Raises CheckpointError naming every missing, unexpected or mis-shaped key, and
    keys that alias one tensor in the official model but hold different values.
    """
    match = match_state_dict(state_dict, spec, config)
    if match.mismatches:
        raise CheckpointError(
            f"checkpoint does not match {spec.name} with {config}: " + "; ".join(match.problems())
            + ". Check --model and the architecture options against the checkpoint."
        )
    return match.variables


def identify_model(state_dict: Mapping[str, Any], source: str) -> ModelSpec:
    """The released model whose official ``state_dict`` this is, told by its keys and
    shapes with each model's default options (the key sets of the code bases differ).

    Raises CheckpointError naming the closest candidates when none fits exactly.
    """
    fits = []
    for spec in (s for s in MODELS.values() if s.released):
        fits.append((match_state_dict(state_dict, spec, spec.config()).mismatches, spec.name))
    fits.sort()
    exact = [name for mismatches, name in fits if mismatches == 0]
    if len(exact) == 1:
        return get_model_spec(exact[0])
    if exact:
        raise CheckpointError(f"{source} fits {', '.join(exact)} alike: say which with --model")
    closest = ", ".join(f"{name} ({mismatches} keys differ)" for mismatches, name in fits[:2])
    raise CheckpointError(
        f"{source} fits no released model with its default options; closest: {closest}. Pass --model "
        f"and --arch with the options it was trained with (e.g. '{{\"n_gru_layers\": 2}}')"
    )


def _torch_shape(flax_shape, target: FlaxTarget) -> tuple[int, ...]:
    return tuple(target.to_torch(np.empty(flax_shape, np.uint8)).shape)


def _as_numpy(tensor: Any) -> np.ndarray:
    if hasattr(tensor, "detach"):  # a torch tensor
        return tensor.detach().cpu().numpy()
    return np.asarray(tensor)


def load_torch_state_dict(path: str | Path) -> dict[str, np.ndarray]:
    """Read an official ``.pth`` with the optional torch dependency."""
    try:
        import torch
    except ImportError:
        raise CheckpointError(
            f"reading {path} needs PyTorch: pip install 'selective-jax[torch]', or convert it "
            "once elsewhere with python -m selective_jax.convert"
        ) from None
    try:
        state = torch.load(str(path), map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path} does not exist") from None
    except Exception as error:  # torch raises many types for corrupt files
        raise CheckpointError(f"could not read {path} as a PyTorch checkpoint: {error}") from None
    for wrapper in ("state_dict", "model"):
        if isinstance(state, dict) and isinstance(state.get(wrapper), dict):
            state = state[wrapper]
    if not isinstance(state, dict):
        raise CheckpointError(f"{path} holds a {type(state).__name__}, not a state_dict")
    return {k: v.detach().cpu().numpy() for k, v in state.items() if hasattr(v, "detach")}


def save_checkpoint(path: str | Path, spec: ModelSpec, config: Any, variables: Mapping) -> None:
    """Write variables with their model name and config, loadable without torch."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "model": spec.name,
        "config": json.dumps(dataclasses.asdict(config)),
        "variables": jax.tree_util.tree_map(np.asarray, dict(variables)),
    }
    Path(path).write_bytes(serialization.msgpack_serialize(payload))


def load_official(
    path: str | Path, model: str | None = None, arch: Mapping[str, Any] | None = None, config: Any = None
) -> tuple[ModelSpec, Any, dict]:
    """An official ``.pth`` as (spec, config, variables).

    ``model`` None: told from the checkpoint's keys (:func:`identify_model`). The config is
    ``config``, else the model's with the official arguments ``arch`` (e.g.
    ``{"n_gru_layers": 2}``). A checkpoint of another released model than ``model`` is
    named as such.
    """
    if arch is not None and not isinstance(arch, Mapping):
        raise CheckpointError(f"--arch must be a JSON object of official options, e.g. '{{\"n_gru_layers\": 2}}', got {arch!r}")
    state = load_torch_state_dict(path)
    spec = identify_model(state, str(path)) if model is None else get_model_spec(model)
    config = config if config is not None else spec.config_from_official(arch or {})
    match = match_state_dict(state, spec, config)
    if not match.mismatches:
        return spec, config, match.variables
    if model is not None:
        try:
            other = identify_model(state, str(path))
        except CheckpointError:
            other = None
        if other is not None and other.name != spec.name:
            raise CheckpointError(f"{path} is a {other.name} checkpoint, not {spec.name}: pass --model {other.name}")
    raise CheckpointError(
        f"{path} does not match {spec.name} with {config}: " + "; ".join(match.problems())
        + ". Check --model and the architecture options (--arch) against the checkpoint."
    )


def load_checkpoint(
    path: str | Path, model: str | None = None, config: Any = None, arch: Mapping[str, Any] | None = None
) -> tuple[ModelSpec, Any, dict]:
    """Load a converted checkpoint (``.msgpack``) or an official ``.pth``.

    ``model`` (a registry name), when given, must match the checkpoint; for a ``.pth``
    without it the model is told from the keys. ``config`` defaults to the one stored
    in the file (for ``.pth``: the model's, with the official arguments ``arch``).
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if path.suffix in (".pth", ".pt"):
        return load_official(path, model, arch, config)
    try:
        payload = serialization.msgpack_restore(path.read_bytes())
    except Exception as error:
        raise CheckpointError(f"{path} is not a selective-jax checkpoint ({error})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a selective-jax checkpoint (no {CHECKPOINT_FORMAT} header)")
    spec = get_model_spec(payload["model"])
    if model is not None and model != spec.name:
        raise CheckpointError(f"{path} holds a {spec.name} checkpoint, not {model}: pass --model {spec.name} or leave it out")
    try:
        stored = spec.config_cls(**json.loads(payload["config"]))
    except (TypeError, json.JSONDecodeError) as error:
        raise CheckpointError(f"{path}: its stored config does not fit {spec.name} ({error})") from None
    config = config or stored
    variables = payload["variables"]
    _check_tree(path, spec, config, variables)
    return spec, config, variables


def _check_tree(path: Path, spec: ModelSpec, config: Any, variables: Mapping) -> None:
    expected = {
        k: tuple(v.shape)
        for k, v in traverse_util.flatten_dict(dict(spec.variable_shapes(config))).items()
    }
    found = {k: tuple(np.shape(v)) for k, v in traverse_util.flatten_dict(dict(variables)).items()}
    if expected != found:
        missing = ["/".join(k) for k in expected if k not in found]
        extra = ["/".join(k) for k in found if k not in expected]
        shaped = ["/".join(k) for k in expected if k in found and expected[k] != found[k]]
        raise CheckpointError(
            f"{path} does not fit {spec.name} with {config}: missing {_listing(missing) or 'none'}; "
            f"unexpected {_listing(extra) or 'none'}; mis-shaped {_listing(shaped) or 'none'}"
        )


def load_backbone(variables: Mapping, state_dict: Mapping[str, Any]) -> dict:
    """Load an ImageNet ``mobilenetv2_100`` state dict (timm's key names) into the
    MobileNetV2 backbone of Selective-IGEV alone: the official training starts from it.

    ``variables`` are the model's (e.g. from ``init``); the result is a copy with every
    backbone leaf (``feature/conv_stem``, ``feature/bn1``, ``feature/block*``, params
    and batch statistics) replaced and every other leaf kept. The last stage and the
    classification head (``blocks.6``, ``conv_head``, ``bn2``, ``classifier``), which
    the official feature network drops, are ignored. Raises CheckpointError naming
    missing, unexpected and mis-shaped keys.
    """
    spec = get_model_spec("selective_igev")  # every IGEV-family model names its backbone alike
    flat = traverse_util.flatten_dict(dict(variables))
    backbone = {path for path in flat if path[1:2] == ("feature",) and is_backbone_module(path[2])}
    if not backbone:
        raise CheckpointError("these variables have no Selective-IGEV feature backbone")
    loaded: dict[tuple[str, ...], np.ndarray] = {}
    unexpected, misshaped, misshaped_targets = [], [], set()
    for key, tensor in strip_data_parallel(state_dict).items():
        official = timm_key_to_official(key)
        array = _as_numpy(tensor)
        target = None if official is None else flax_target_for(spec, official, array.ndim)
        if target is None:
            continue
        path = (target.collection, *target.path)
        if path not in backbone:
            unexpected.append(key)
            continue
        value = to_flax_layout(array, target.transposed_conv).astype(np.float32)
        expected = tuple(np.shape(flat[path]))
        if value.shape != expected:
            misshaped.append(f"{key} {tuple(array.shape)} (expected {_torch_shape(expected, target)})")
            misshaped_targets.add(path)
            continue
        loaded[path] = value
    missing = ["/".join(p) for p in sorted(backbone) if p not in loaded and p not in misshaped_targets]
    problems = [
        f"{len(names)} {what}: {_listing(names)}"
        for what, names in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped))
        if names
    ]
    if problems:
        raise CheckpointError("not a mobilenetv2_100 state dict for the backbone: " + "; ".join(problems))
    return traverse_util.unflatten_dict({**flat, **loaded})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m selective_jax.convert",
        description="Convert an official PyTorch checkpoint (.pth) into a selective-jax checkpoint.",
    )
    parser.add_argument("input", help="official checkpoint (.pth)")
    parser.add_argument("output", help="where to write the converted checkpoint (.msgpack)")
    parser.add_argument("--model", choices=sorted(MODELS),
                        help="the registered model; default: told from the checkpoint's keys")
    parser.add_argument(
        "--arch", default="{}", help='architecture options as JSON, official names, e.g. \'{"n_gru_layers": 2}\''
    )
    args = parser.parse_args(argv)
    try:
        spec, config, variables = load_official(args.input, args.model, json.loads(args.arch))
        save_checkpoint(args.output, spec, config, variables)
    except (UserError, json.JSONDecodeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    n = sum(np.size(v) for v in jax.tree_util.tree_leaves(variables.get("params", {})))
    print(f"wrote {args.output}: {spec.name}, {n:,} parameters")
    return 0


if __name__ == "__main__":
    sys.exit(main())
