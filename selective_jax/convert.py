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
import difflib
import json
import os
import re
import sys
from pathlib import Path
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, traverse_util

from selective_jax import files
from selective_jax.errors import CheckpointError, ConfigError, UserError
from selective_jax.models import official
from selective_jax.models.registry import MODELS, ModelSpec, get_model_spec
from selective_jax.parts.mobilenet import is_backbone_module, timm_key_to_official

CHECKPOINT_FORMAT = "selective-jax/1"
_MAX_LISTED = 12
# Weights load as float32. Wider floats lose nothing a model needs; narrower ones only
# where asked (allow_reduced_precision); anything else (an int32 tensor gives an all-zero
# disparity) is refused.
FULL_PRECISION = ("float32", "float64")
REDUCED_PRECISION = ("float16", "bfloat16")
# Official arguments that set the compute dtype (official.config_fields) besides each
# model's own official_args.
PRECISION_ARGS = ("mixed_precision", "precision_dtype")
_DAMAGED = "the file is damaged or from another version of selective-jax: convert or save it again"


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
        tensor = tensor.detach().cpu()
        if str(tensor.dtype) == "torch.bfloat16":  # numpy has no bfloat16: keep it as ml_dtypes'
            return tensor.float().numpy().astype(jnp.bfloat16)
        return tensor.numpy()
    return np.asarray(tensor)


def check_weights(arrays: Mapping[str, Any], source: str, allow_reduced_precision: bool = False) -> None:
    """Refuse weights that would load as wrong numbers, naming their keys: non-float
    tensors (cast to float32 they load silently, and int32 weights give an all-zero
    disparity), NaN or inf values (a diverged or damaged run), and float16/bfloat16 ones
    unless ``allow_reduced_precision``. BatchNorm's ``num_batches_tracked`` counters are
    integers by design and never loaded."""
    not_float, non_finite, reduced = [], [], []
    for key, value in arrays.items():
        if key.endswith("num_batches_tracked"):
            continue
        array = np.asarray(value)
        dtype = array.dtype.name
        if dtype not in FULL_PRECISION + REDUCED_PRECISION:
            not_float.append(f"{key} ({dtype})")
            continue
        if dtype in REDUCED_PRECISION:
            reduced.append(f"{key} ({dtype})")
        if not np.isfinite(array.astype(np.float32)).all():
            non_finite.append(key)
    problems = [f"{len(names)} {what}: {_listing(names)}" for what, names in (
        ("not floating point", not_float), ("holding NaN or inf", non_finite)) if names]
    if problems:
        raise CheckpointError(f"{source}: weights refused, {'; '.join(problems)}. The file is damaged, from a "
                              "diverged run or not a model's weights: use another checkpoint")
    if reduced and not allow_reduced_precision:
        raise CheckpointError(
            f"{source}: {len(reduced)} tensors in reduced precision: {_listing(reduced)}. To load them as float32 "
            "anyway, convert the file once: python -m selective_jax.convert IN OUT --allow-reduced-precision"
        )


def _flat_arrays(variables: Mapping) -> dict[str, Any]:
    return {"/".join(path): value for path, value in traverse_util.flatten_dict(dict(variables)).items()}


def load_torch_state_dict(path: str | Path, allow_reduced_precision: bool = False) -> dict[str, np.ndarray]:
    """Read an official ``.pth`` with the optional torch dependency; its tensors must pass
    :func:`check_weights`."""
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
    arrays = {k: _as_numpy(v) for k, v in state.items() if hasattr(v, "detach")}
    check_weights(arrays, str(path), allow_reduced_precision)
    return arrays


def save_checkpoint(path: str | Path, spec: ModelSpec, config: Any, variables: Mapping) -> None:
    """Write variables with their model name and config, loadable without torch."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "model": spec.name,
        "config": json.dumps(dataclasses.asdict(config)),
        "variables": jax.tree_util.tree_map(np.asarray, dict(variables)),
    }
    try:
        files.write_bytes(path, serialization.msgpack_serialize(payload))
    except OSError as error:
        raise CheckpointError(files.write_problem(path, error)) from None


def check_field_types(config_cls: type, fields: Mapping[str, Any], what: str) -> None:
    """Refuse config values of the wrong type, naming the option (``what`` + its name):
    JSON and config files give any type, and a wrong one fails deep inside the model
    (a string where a number belongs) or not at all (any non-empty string is true)."""
    defaults = {field.name: field.default for field in dataclasses.fields(config_cls)}
    for name, value in fields.items():
        default = defaults.get(name, dataclasses.MISSING)
        if default is not dataclasses.MISSING and not _same_kind(value, default):
            raise ConfigError(f"{what}{name} must be {_kind(default)}, got {value!r}")


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _same_kind(value: Any, default: Any) -> bool:
    if isinstance(default, bool):
        return isinstance(value, bool)
    if isinstance(default, int):
        return _is_int(value)
    if isinstance(default, float):
        return _is_int(value) or isinstance(value, (float, np.floating))
    if isinstance(default, str):
        return isinstance(value, str)
    if isinstance(default, tuple):
        return isinstance(value, (list, tuple)) and all(_is_int(v) for v in value)
    return True


def _kind(default: Any) -> str:
    if isinstance(default, bool):
        return "true or false"
    if isinstance(default, int):
        return "an integer"
    if isinstance(default, float):
        return "a number"
    if isinstance(default, str):
        return "a string"
    return "a list of integers"


def config_from_arch(spec: ModelSpec, arch: Any) -> Any:
    """The config of the official ``train_stereo.py`` arguments ``arch`` (``--arch``).

    Refuses what the official scripts would not take and this port would otherwise
    ignore or fail on late: not a JSON object, a name no official script has (a typo
    such as ``hiden_dim``), a value of the wrong type."""
    _require_object(arch)
    known = {name for other in MODELS.values() for name in other.official_args} | set(PRECISION_ARGS)
    unknown = sorted(set(arch) - known)
    if unknown:
        hints = [f"{name!r} (did you mean {close[0]!r}?)" if (close := difflib.get_close_matches(name, known, 1))
                 else repr(name) for name in unknown]
        raise ConfigError(f"--arch has no official option {', '.join(hints)}; {spec.name} reads "
                          f"{', '.join((*spec.official_args, *PRECISION_ARGS))}")
    try:
        fields = official.config_fields(arch, spec.official_args, spec.family.name)
    except UserError:
        raise
    except (TypeError, ValueError) as error:
        raise ConfigError(f"--arch: {error}; give the official options their official types") from None
    check_field_types(spec.config_cls, fields, "--arch ")
    return spec.config(**fields)


def _require_object(arch: Any) -> None:
    if not isinstance(arch, Mapping):
        raise ConfigError(f"--arch must be a JSON object of official options, e.g. '{{\"n_gru_layers\": 2}}', got {arch!r}")


def load_official(
    path: str | Path,
    model: str | None = None,
    arch: Mapping[str, Any] | None = None,
    config: Any = None,
    allow_reduced_precision: bool = False,
) -> tuple[ModelSpec, Any, dict]:
    """An official ``.pth`` as (spec, config, variables).

    ``model`` None: told from the checkpoint's keys (:func:`identify_model`). The config is
    ``config``, else the model's with the official arguments ``arch`` (e.g.
    ``{"n_gru_layers": 2}``, :func:`config_from_arch`). A checkpoint of another released
    model than ``model`` is named as such. Weights must pass :func:`check_weights`.
    """
    if arch is not None:
        _require_object(arch)  # before reading the file
    state = load_torch_state_dict(path, allow_reduced_precision)
    spec = identify_model(state, str(path)) if model is None else get_model_spec(model)
    config = config if config is not None else config_from_arch(spec, arch or {})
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
    Weights must pass :func:`check_weights`.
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
    absent = [field for field in ("model", "config", "variables") if field not in payload]
    if absent:
        raise CheckpointError(f"{path}: the checkpoint has no {' or '.join(absent)} field; {_DAMAGED}")
    if payload["model"] not in MODELS:
        raise CheckpointError(f"{path} holds a model this version does not know, {payload['model']!r}; {_DAMAGED}")
    spec = get_model_spec(payload["model"])
    if model is not None and model != spec.name:
        raise CheckpointError(f"{path} holds a {spec.name} checkpoint, not {model}: pass --model {spec.name} or leave it out")
    stored, defaulted = _stored_config(path, spec, payload["config"])
    config = config or stored
    variables = payload["variables"]
    if not isinstance(variables, dict):
        raise CheckpointError(f"{path}: its variables are not a tree of arrays; {_DAMAGED}")
    check_weights(_flat_arrays(variables), str(path))
    _check_tree(path, spec, config, variables, defaulted if config is stored else [])
    return spec, config, variables


def _stored_config(path: Path, spec: ModelSpec, text: Any) -> tuple[Any, list[str]]:
    """A converted checkpoint's config, and the fields it lacks, taken at their defaults:
    a field added to the port after the file was written keeps its old behaviour so
    (where the weights no longer fit, :func:`_check_tree` names the missing fields).
    What no version writes is refused: bad JSON, unknown fields, wrong types."""
    try:
        fields = json.loads(text)
    except (TypeError, json.JSONDecodeError) as error:
        raise CheckpointError(f"{path}: its stored config is not valid JSON ({error}); {_DAMAGED}") from None
    if not isinstance(fields, dict):
        raise CheckpointError(f"{path}: its stored config is not a JSON object; {_DAMAGED}")
    names = [field.name for field in dataclasses.fields(spec.config_cls)]
    unknown = sorted(set(fields) - set(names))
    if unknown:
        raise CheckpointError(f"{path}: its stored config has keys {spec.name} does not know: "
                              f"{', '.join(unknown)}; {_DAMAGED}")
    try:
        check_field_types(spec.config_cls, fields, f"{path}: its stored config's ")
        config = spec.config_cls(**fields)
    except ConfigError as error:
        raise CheckpointError(f"{error}; {_DAMAGED}") from None
    return config, [name for name in names if name not in fields]


def _check_tree(path: Path, spec: ModelSpec, config: Any, variables: Mapping, defaulted: list[str]) -> None:
    expected = {
        k: tuple(v.shape)
        for k, v in traverse_util.flatten_dict(dict(spec.variable_shapes(config))).items()
    }
    found = {k: tuple(np.shape(v)) for k, v in traverse_util.flatten_dict(dict(variables)).items()}
    if expected != found:
        missing = ["/".join(k) for k in expected if k not in found]
        extra = ["/".join(k) for k in found if k not in expected]
        shaped = ["/".join(k) for k in expected if k in found and expected[k] != found[k]]
        cause = (f"its stored config lacks {', '.join(defaulted)} (taken at the default{'s' * (len(defaulted) > 1)}); "
                 if defaulted else "")
        raise CheckpointError(
            f"{path} does not fit {spec.name} with {config}: {cause}missing {_listing(missing) or 'none'}; "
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
    parser.add_argument("--allow-reduced-precision", action="store_true",
                        help="accept float16/bfloat16 tensors (stored as float32); refused by default")
    args = parser.parse_args(argv)
    try:
        arch = _parse_arch(args.arch)
        _check_output(Path(args.input), Path(args.output))
        replaced = Path(args.output).is_file()
        spec, config, variables = load_official(args.input, args.model, arch,
                                                allow_reduced_precision=args.allow_reduced_precision)
        save_checkpoint(args.output, spec, config, variables)
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    n = sum(np.size(v) for v in jax.tree_util.tree_leaves(variables.get("params", {})))
    print(f"wrote {args.output}{' (replaced the file that was there)' * replaced}: {spec.name}, {n:,} parameters")
    return 0


def _parse_arch(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise ConfigError(f"--arch is not valid JSON ({error}): give an object such as '{{\"n_gru_layers\": 2}}'") from None


def _check_output(source: Path, output: Path) -> None:
    """Refuse an output that would destroy the input or cannot be written, before the
    conversion."""
    if output.resolve() == source.resolve() or (output.exists() and source.exists() and os.path.samefile(output, source)):
        raise CheckpointError(f"the output {output} is the input checkpoint: converting onto it would destroy "
                              "the official file; give another output path, e.g. model.msgpack")
    problem = files.output_problem(output, "the output")
    if problem:
        raise CheckpointError(problem)


if __name__ == "__main__":
    sys.exit(main())
