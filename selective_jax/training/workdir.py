"""A training workdir's safeguards: the config checked before any work, a resume that
keeps to the run's config, and a resume that survives a damaged newest checkpoint.

* :func:`check_config`: values no run can use (``num_steps`` 0 would "train" nothing
  and report success) are refused, naming the ``--config.KEY``.
* :func:`check_resume`: a workdir keeps the config it was started with (``config.json``).
  Resuming with another network (``model`` and the architecture options, resolved over
  the model's preset) is refused: the weights would not fit. Resuming with another
  recipe (schedule, data, loss...) is refused too, unless ``--config.allow_changes``:
  the steps before and after would mix two runs. Run settings that change nothing
  learned (:data:`RUN_SETTINGS`) may change freely. Allowed changes are recorded in
  ``config_history.json`` with the step they apply from and the config they replace.
* :func:`restore_newest`: the newest checkpoint that restores. A step that does not (a
  truncated file) is moved to ``corrupt_checkpoints/`` (kept: nothing is deleted), which
  also lets the run save that step anew, and the step before it is used.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any, Callable, Mapping

import orbax.checkpoint as ocp

from selective_jax import files
from selective_jax.errors import CheckpointError, ConfigError
from selective_jax.models.registry import get_model_spec

CONFIG_FILE = "config.json"
HISTORY_FILE = "config_history.json"
CORRUPT_FOLDER = "corrupt_checkpoints"
# Keys (and key prefixes) that change how a run is carried out, not what it learns.
RUN_SETTINGS = ("log_every", "checkpoint_every", "keep_checkpoints", "eval_every", "allow_changes",
                "data.worker_count", "data.roots", "validation.root", "arch.remat", "arch.unroll_iterations",
                "arch.iteration_lowering", "arch.hoist_context_convs", "arch.conv3d_lowering")
# Architecture options that change no weight: compared as recipe (dtype) or run settings.
_NOT_ARCHITECTURE = ("dtype", "remat", "unroll_iterations", "iteration_lowering", "hoist_context_convs", "conv3d_lowering")
_POSITIVE = ("num_steps", "batch_size", "train_iters", "valid_iters", "log_every", "checkpoint_every",
             "keep_checkpoints")


# ------------------------------------------------------------------------------ values


def check_config(config) -> None:
    """Refuse values no run can use, before any work, naming the ``--config.KEY``."""
    for key in _POSITIVE:
        if not _is_int(config.get(key)) or config.get(key) < 1:
            raise ConfigError(f"--config.{key} must be a positive integer, got {config.get(key)!r}")
    if not _is_int(config.get("eval_every")) or config.eval_every < 0:
        raise ConfigError(f"--config.eval_every must be 0 (never) or a positive integer, got {config.get('eval_every')!r}")
    for key, least in (("lr", 0.0), ("clip_norm", 0.0)):
        if not _is_number(config.get(key)) or not config.get(key) > least:
            raise ConfigError(f"--config.{key} must be a positive number, got {config.get(key)!r}")
    for key in ("weight_decay", "max_disp"):
        if not _is_number(config.get(key)) or config.get(key) < 0:
            raise ConfigError(f"--config.{key} must be a number >= 0, got {config.get(key)!r}")
    crop = tuple(config.data.crop_size)
    if len(crop) != 2 or not all(_is_int(side) and side > 0 for side in crop):
        raise ConfigError(f"--config.data.crop_size must be two positive integers (height, width), got {crop}")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return (_is_int(value) or isinstance(value, float)) and math.isfinite(value)


def prepare(workdir: Path) -> None:
    """Create the workdir; a file in its place is refused."""
    if workdir.exists() and not workdir.is_dir():
        raise ConfigError(f"--workdir {workdir} is a file: give a folder (a new one starts a run, an old one resumes it)")
    try:
        workdir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ConfigError(f"--workdir {workdir}: cannot create it ({error.strerror or error}); choose another folder") from None


# ---------------------------------------------------------------------------- resuming


def as_json(config) -> dict[str, Any]:
    """A run config as ``config.json`` holds it (tuples become lists)."""
    return json.loads(config.to_json_best_effort())


def architecture(config: Mapping[str, Any]) -> dict[str, Any]:
    """The network a run config (as JSON) trains: its model and every option that shapes
    the weights, resolved over the model's preset (so ``{}`` and the preset's values
    compare equal)."""
    spec = get_model_spec(config["model"])
    fields = dataclasses.asdict(spec.config(**config.get("arch", {})))
    return {"model": spec.name, **{f"arch.{key}": value for key, value in fields.items() if key not in _NOT_ARCHITECTURE}}


def recipe(config: Mapping[str, Any]) -> dict[str, Any]:
    """Every other key of a run config (as JSON), dotted, less the run settings."""
    return {key: value for key, value in _flatten(config).items()
            if not _within(key, ("model", "arch")) or key == "arch.dtype"
            if not _within(key, RUN_SETTINGS)}


def _within(key: str, prefixes: tuple[str, ...]) -> bool:
    return any(key == prefix or key.startswith(f"{prefix}.") for prefix in prefixes)


def _flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, Mapping) and value:
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def differences(before: Mapping[str, Any], after: Mapping[str, Any]) -> dict[str, tuple[Any, Any]]:
    """key -> (before, after) where they differ (``None`` for a key one side lacks)."""
    return {key: (before.get(key), after.get(key)) for key in sorted(set(before) | set(after))
            if before.get(key) != after.get(key)}


def _listing(changes: Mapping[str, tuple[Any, Any]]) -> str:
    return ", ".join(f"{key} {old!r} -> {new!r}" for key, (old, new) in changes.items())


def stored_config(workdir: Path) -> dict[str, Any] | None:
    """The workdir's ``config.json``, or None for a new workdir."""
    path = workdir / CONFIG_FILE
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ConfigError(f"{path} cannot be read ({error}): restore it, or start the run in a new --workdir") from None


def check_architecture(workdir: Path, config, what: str = "--config") -> None:
    """Refuse a config whose network is not the one the workdir trains."""
    stored = stored_config(workdir)
    if stored is None:
        return
    before, after = architecture(stored), architecture(as_json(config))
    if before["model"] != after["model"]:  # the options of two models differ wholesale
        before, after = {"model": before["model"]}, {"model": after["model"]}
    changes = differences(before, after)
    if changes:
        raise ConfigError(f"{workdir} trains another network than {what} gives ({_listing(changes)}): give the "
                          "config it was trained with, or use a new --workdir for the new network")


def check_resume(workdir: Path, config) -> dict[str, tuple[Any, Any]]:
    """Compare ``config`` with the workdir's (module docstring) before any work; returns
    the recipe changes it allows (empty for a new workdir), for :func:`record_config`."""
    stored = stored_config(workdir)
    if stored is None:
        return {}
    check_architecture(workdir, config)
    changes = differences(recipe(stored), recipe(as_json(config)))
    if changes and not config.get("allow_changes", False):
        raise ConfigError(f"{workdir} was trained with another recipe ({_listing(changes)}): give its config, pass "
                          "--config.allow_changes=True to continue it with these changes (they are recorded), "
                          "or use a new --workdir")
    return changes


def record_config(workdir: Path, config, changes: Mapping[str, tuple[Any, Any]], step: int) -> None:
    """Write ``config.json``; a resume with allowed changes first appends the config it
    replaces, the changes and the step they apply from to ``config_history.json``."""
    if changes:
        history_path = workdir / HISTORY_FILE
        history = json.loads(history_path.read_text()) if history_path.exists() else []
        history.append({"from_step": step, "changes": {key: {"before": old, "after": new}
                                                       for key, (old, new) in changes.items()},
                        "previous_config": stored_config(workdir)})
        files.write_text(history_path, json.dumps(history, indent=2))
        print(f"resuming {workdir} at step {step} with recipe changes ({_listing(changes)}); recorded in {history_path}")
    files.write_text(workdir / CONFIG_FILE, config.to_json_best_effort(indent=2))


def restore_newest(manager: ocp.CheckpointManager, workdir: Path, restore: Callable[[int], Any],
                   is_main: bool = True) -> tuple[int, Any]:
    """``(step, restore(step))`` for the newest step that restores, or ``(0, None)``
    without checkpoints. Newer steps that fail are moved to ``corrupt_checkpoints/``
    (by process 0), each with a warning line; if none restores, nothing is moved."""
    failures = []
    for step in sorted(manager.all_steps(), reverse=True):
        try:
            restored = restore(step)
        except Exception as error:  # orbax and tensorstore raise many types for damaged files
            failures.append((step, first_line(error)))
            continue
        if failures and is_main:
            for failed, reason in failures:
                moved = _set_aside(workdir, failed)
                print(f"warning: checkpoint step {failed} in {workdir} does not restore ({reason}); moved it to "
                      f"{moved} and resumed from step {step}", file=sys.stderr)
            manager.reload()
        return step, restored
    if failures:
        raise CheckpointError(
            f"no checkpoint in {workdir / 'checkpoints'} restores ("
            + "; ".join(f"step {step}: {reason}" for step, reason in failures)
            + "): move that folder aside to start the run over"
        )
    return 0, None


def _set_aside(workdir: Path, step: int) -> Path:
    """Move a checkpoint step out of orbax's folder (which would refuse to save that step
    again, and may delete old steps), keeping it for inspection."""
    folder = workdir / CORRUPT_FOLDER
    folder.mkdir(exist_ok=True)
    target, copy = folder / str(step), 1
    while target.exists():
        target, copy = folder / f"{step}.{copy}", copy + 1
    (workdir / "checkpoints" / str(step)).rename(target)
    return target


def first_line(error: Exception, limit: int = 300) -> str:
    """The first line of the message of an exception's root cause: orbax wraps the
    reader's error (say, a byte range beyond a truncated file) in pages of context."""
    while error.__cause__ is not None:
        error = error.__cause__
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    text = lines[0] if lines else type(error).__name__
    return text if len(text) <= limit else text[:limit] + "..."
