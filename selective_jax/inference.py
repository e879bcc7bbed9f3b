"""One layer for inference, used by prediction, evaluation and training's validation.

* :func:`load_model`: any checkpoint kind (a converted ``.msgpack``, an official ``.pth``
  whose model is told from its keys, a training workdir with its config) ->
  :class:`LoadedModel` (spec, config, variables).
* Padding as the official evaluation's ``InputPadder`` (mode ``sintel``, ``divis_by=32``):
  edge replication up to the next multiple, split evenly with the odd pixel at the
  bottom and right (:func:`pad_to_multiple`, :func:`unpad`).
* :class:`Forward`: the test-mode forward compiled once per padded batch shape, for one
  iteration count or a sweep, optionally returning the CSA attention maps.

The iteration sweep runs the forward once with the largest count in training-output
mode, which upsamples and returns the disparity after every iteration; the disparity
after iteration k is the one a k-iteration test-mode run returns (the recurrence does
not depend on the total). A single count uses the test-mode forward, as the official code.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import math
import os
import time
import warnings
from pathlib import Path
from typing import Any, Mapping, MutableMapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from selective_jax.convert import load_checkpoint
from selective_jax.errors import CheckpointError, ConfigError, UserError
from selective_jax.models.config import compute_dtype
from selective_jax.models.registry import ModelSpec, get_model_spec
from selective_jax.parts import layers, refinement
from selective_jax.training import host_memory

PAD_MULTIPLE = 32  # the official evaluation and demo pad to multiples of 32


MEMORY_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
# The most the forward keeps of the context's gate convs through its iterations
# (Selective-RAFT and -IGEV: 47 MiB at 384x512, 343 MiB at 992x1440; at 1984x2880
# 1.37 GiB, which the full-resolution forward, held to half the official code's memory,
# cannot spare).
HOISTED_CONTEXT_MAX_BYTES = 512 * 2**20


def prefer_memory_scheduler(environ: MutableMapping[str, str] = os.environ) -> None:
    """Ask XLA:CPU for its memory-minimising scheduler instead of the default
    concurrency-optimised one, unless ``XLA_FLAGS`` already chooses. XLA's plan of a
    full-resolution Middlebury forward (1984x2880, 4 iterations) drops from 9.97 to 4.32
    GiB (Selective-RAFT) and from 15.8 to 7.4 GiB (Selective-IGEV, max_disp 768); at
    384x512 both schedules plan the same memory (Selective-IGEV: identical outputs).

    XLA reads ``XLA_FLAGS`` once, when JAX starts its backend, and ignores this option
    per compilation (jax 0.10.2), so the command-line tools call this first; the flag
    means nothing to other backends. ``benchmarks/forward_memory.py`` prints the plans."""
    default_xla_flag(MEMORY_SCHEDULER_FLAG, environ)


def default_xla_flag(flag: str, environ: MutableMapping[str, str] = os.environ) -> None:
    """Add ``--name=value`` to ``XLA_FLAGS`` unless they already set ``name``: the user's
    choice stands. Takes effect only before JAX starts its backend."""
    name = flag.lstrip("-").split("=")[0]
    flags = environ.get("XLA_FLAGS", "")
    if name not in flags:
        environ["XLA_FLAGS"] = f"{flags} {flag}".strip()


# ---------------------------------------------------------------------------- padding


@dataclasses.dataclass(frozen=True)
class Padding:
    """Pixels added on each side of an image."""

    top: int
    bottom: int
    left: int
    right: int


def padding_multiple(spec: ModelSpec, config: Any) -> int:
    """What a model's inputs are padded to: 32 and the model's own size multiple."""
    return math.lcm(PAD_MULTIPLE, spec.size_multiple(config))


def padding_for(height: int, width: int, multiple: int = PAD_MULTIPLE) -> Padding:
    """The official evaluation's padding: up to the next multiple, half on each side,
    the odd pixel at the bottom and at the right."""
    pad_h, pad_w = -height % multiple, -width % multiple
    return Padding(pad_h // 2, pad_h - pad_h // 2, pad_w // 2, pad_w - pad_w // 2)


def pad_to_multiple(image: np.ndarray, multiple: int = PAD_MULTIPLE) -> tuple[np.ndarray, Padding]:
    """Pad (..., H, W, C) images by edge replication to multiples of ``multiple``."""
    padding = padding_for(image.shape[-3], image.shape[-2], multiple)
    widths = [(0, 0)] * (image.ndim - 3) + [
        (padding.top, padding.bottom),
        (padding.left, padding.right),
        (0, 0),
    ]
    return np.pad(image, widths, mode="edge"), padding


def unpad(array: np.ndarray, padding: Padding) -> np.ndarray:
    """Crop the padding off (..., H, W) maps."""
    height, width = array.shape[-2:]
    return array[..., padding.top:height - padding.bottom, padding.left:width - padding.right]


# ---------------------------------------------------------------------------- loading


@dataclasses.dataclass(frozen=True)
class LoadedModel:
    spec: ModelSpec
    config: Any
    variables: Any


def load_model(
    checkpoint: str | Path,
    model: str | None = None,
    *,
    run_config: Any = None,
    arch: Mapping[str, Any] | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> LoadedModel:
    """A model and its weights from a checkpoint of any kind.

    ``checkpoint``: a converted ``.msgpack`` (carries its model and config), an official
    ``.pth`` (``model`` or told from its keys; ``arch``: the official arguments it was
    trained with) or a training workdir (``run_config``: the ml_collections config it
    was trained with; its newest checkpoint is used). ``model``, when given, must be
    the checkpoint's. ``overrides``: config fields to change that keep the weights'
    shapes (``dtype``, ``max_disp``, ``remat``...).
    """
    path = Path(checkpoint)
    if path.is_dir():
        spec, config, variables = _load_workdir(path, model, run_config)
    else:
        if run_config is not None:
            raise CheckpointError("--config is for a training workdir; a checkpoint file carries its own config")
        spec, config, variables = load_checkpoint(path, model=model, arch=arch)
    if overrides:
        config = spec.config(**{**dataclasses.asdict(config), **overrides})
    return LoadedModel(spec, config, variables)


def _load_workdir(path: Path, model: str | None, run_config: Any) -> tuple[ModelSpec, Any, Any]:
    from selective_jax.training import trainer, workdir  # orbax and grain: only for workdirs

    if run_config is None:
        raise CheckpointError(f"--checkpoint {path} is a training workdir: also give the --config it was trained "
                              "with, e.g. --config configs/sceneflow.py:selective_igev")
    if not (path / "checkpoints").is_dir():
        raise CheckpointError(f"--checkpoint {path} holds no checkpoints/ folder; give a training workdir, "
                              "a converted .msgpack or an official .pth")
    spec = get_model_spec(run_config.model)
    if model is not None and model != spec.name:
        raise CheckpointError(f"the run config trains {spec.name}, not --model {model}")
    config = trainer.model_config_from(spec, run_config)
    try:
        workdir.check_architecture(path, run_config)
    except ConfigError as error:
        raise CheckpointError(f"--checkpoint {error}") from None
    like = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), spec.variable_shapes(config))
    try:
        with warnings.catch_warnings():
            # Orbax notes that it reads the shardings from the files: right for one process.
            warnings.filterwarnings("ignore", message="Sharding info not provided when restoring")
            variables = trainer.restore_variables(path, like)
    except FileNotFoundError:
        raise CheckpointError(f"--checkpoint {path}: its checkpoints/ folder holds no checkpoint") from None
    return spec, config, variables


# ---------------------------------------------------------------------------- forward


def release_freed_host_memory() -> None:
    """Return the C heap's free memory to the operating system (jemalloc's arenas purged
    where the process runs on it, :mod:`selective_jax.training.host_memory`; else glibc's
    ``malloc_trim``; nothing elsewhere). XLA:CPU's compiler frees memory it keeps in the
    heap (0.2-0.3 GiB for a full-resolution forward, 2.4 GiB for Selective-IGEV's unrolled
    training step), beside which the program's buffers are allocated anew: trimmed after
    compiling, the run's peak resident memory is that much lower."""
    if host_memory.running_on_jemalloc():  # 4096: MALLCTL_ARENAS_ALL, every arena
        ctypes.CDLL(None).mallctl(b"arena.4096.purge", None, None, None, ctypes.c_size_t(0))
        return
    try:
        trim = ctypes.CDLL("libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return
    trim(0)


@dataclasses.dataclass(frozen=True)
class ForwardResult:
    """``disparity`` (len(iters), B, H, W) float32, positive; ``attention``: one (B, h, w)
    map per recurrent level, finest first, at its own resolution (empty unless asked
    for); ``seconds``: the compiled forward alone, inputs on the device, until ready."""

    disparity: np.ndarray
    attention: tuple[np.ndarray, ...]
    seconds: float


class Forward:
    """A model's test-mode forward, compiled once per (batch, height, width, 3) shape and
    input dtype, for the iteration counts ``iters`` (one count, or a sweep).

    Inputs are images in [0, 255] whose size is a multiple of ``multiple``; the weights
    are an argument, so changing them (training's validation) compiles nothing new. On
    CPU, from 384x512, a float32 forward's convolutions are Eigen's (:func:`~selective_jax.parts.layers.forward_compiler_options`).
    In a sweep, a final refinement (DLNR) applies to the largest count only, as a
    test-mode forward of that count; the smaller counts are the unrefined iterations.
    With ``hoist_context_convs`` unset, the recurrent units' gate convs of the context
    run once before the iterations where their outputs take at most
    :data:`HOISTED_CONTEXT_MAX_BYTES` (:func:`~selective_jax.parts.refinement.hoisting_budget`),
    else in every iteration, as the official code: the same products summed in another
    order (Selective-RAFT's float32 forward at 384x512, 32 iterations: 22.8 -> 18.8 s).
    """

    def __init__(self, spec: ModelSpec, config: Any, iters: int | Sequence[int], attention: bool = False):
        iters = (iters,) if isinstance(iters, int) else tuple(iters)
        if not iters or min(iters) < 1:
            raise UserError(f"--iters must be positive counts, got {list(iters)}")
        if attention and not config.has_attention:
            raise UserError(f"{spec.name} has no CSA attention maps: drop 'attention' from --outputs")
        self.spec = spec
        self.config = config
        self.iters = tuple(sorted(set(iters)))
        self.attention = attention
        self.multiple = padding_multiple(spec, config)
        self._budgeted_hoisting = config.hoist_context_convs is None
        self._model = spec.build(dataclasses.replace(config, hoist_context_convs=True) if self._budgeted_hoisting else config)
        self._compiled: dict[tuple[tuple[int, ...], str], Any] = {}
        self.compile_seconds: dict[str, float] = {}

    @property
    def mode(self) -> str:
        if len(self.iters) == 1:
            return f"test mode, {self.iters[0]} iteration{'s' * (self.iters[0] != 1)}"
        return f"one {max(self.iters)}-iteration forward returning every iteration's disparity"

    @property
    def attention_levels(self) -> int:
        """How many recurrent levels use an attention map (the units that run)."""
        return self.config.n_gru_layers

    @property
    def compiled_shapes(self) -> tuple[tuple[int, ...], ...]:
        """The padded (batch, height, width, 3) shapes compiled so far."""
        return tuple(shape for shape, _ in self._compiled)

    def _apply(self, variables, left, right):
        left, right = left.astype(jnp.float32), right.astype(jnp.float32)
        mutable = ["intermediates"] if self.attention else False
        if len(self.iters) == 1:
            out = self._model.apply(variables, left, right, iters=self.iters[0], test_mode=True, mutable=mutable)
            disparity, state = out if self.attention else (out, None)
            disparity = disparity[None]
        else:
            out = self._model.apply(variables, left, right, iters=max(self.iters), test_mode=False, mutable=mutable)
            outputs, state = out if self.attention else (out, None)
            disparity = outputs["disp_preds"][jnp.asarray([k - 1 for k in self.iters])]
            if "final_disp" in outputs:  # DLNR refines its last prediction (the largest count)
                disparity = disparity.at[-1].set(outputs["final_disp"])
        maps = ()
        if self.attention:
            (levels,) = state["intermediates"]["att"]
            maps = tuple(level[..., 0].astype(jnp.float32) for level in levels[: self.attention_levels])
        return disparity.astype(jnp.float32), maps

    @staticmethod
    def _key(shape: Sequence[int], dtype) -> tuple[tuple[int, ...], str]:
        return tuple(shape), np.dtype(dtype).name

    def is_compiled(self, shape: Sequence[int], dtype=np.uint8) -> bool:
        return self._key(shape, dtype) in self._compiled

    def _trace(self, variables, shape: Sequence[int], dtype):
        """The jitted forward traced for images of ``shape`` and ``dtype``, inside the
        hoisting budget where the config leaves hoisting unset."""
        image = jax.ShapeDtypeStruct(tuple(shape), dtype)
        hoisting = refinement.hoisting_budget(HOISTED_CONTEXT_MAX_BYTES) if self._budgeted_hoisting else contextlib.nullcontext()
        with hoisting:
            return jax.jit(self._apply).trace(variables, image, image)

    def compile(self, variables, shape: Sequence[int], dtype=np.uint8) -> None:
        """Compile for images of ``shape`` (B, H, W, 3) and ``dtype``, timing it."""
        start = time.perf_counter()
        options = layers.forward_compiler_options(*shape[1:3], compute_dtype(self.config.dtype))
        self._compiled[self._key(shape, dtype)] = self._trace(variables, shape, dtype).lower().compile(compiler_options=options)
        self.compile_seconds["x".join(map(str, shape[1:3]))] = time.perf_counter() - start
        release_freed_host_memory()

    def __call__(self, variables, left: np.ndarray, right: np.ndarray) -> ForwardResult:
        if left.ndim != 4 or left.shape[-1] != 3 or left.shape != right.shape:
            raise UserError(
                f"the forward takes two (batch, height, width, 3) arrays of one shape, got "
                f"{left.shape} and {right.shape}"
            )
        height, width = left.shape[1:3]
        if height % self.multiple or width % self.multiple:
            raise UserError(f"{height}x{width} is not a multiple of {self.multiple}: pad it first (pad_to_multiple)")
        if not self.is_compiled(left.shape, left.dtype):
            self.compile(variables, left.shape, left.dtype)
        left_device, right_device = jax.device_put(left), jax.device_put(right)
        jax.block_until_ready((left_device, right_device))
        start = time.perf_counter()
        try:
            disparity, maps = jax.block_until_ready(
                self._compiled[self._key(left.shape, left.dtype)](variables, left_device, right_device)
            )
        except jax.errors.JaxRuntimeError as error:
            first_line = str(error).strip().splitlines()[0]
            raise UserError(
                f"the model failed on a batch of shape {left.shape} ({first_line}); "
                "try a smaller batch, a smaller image or --precision bfloat16"
            ) from None
        seconds = time.perf_counter() - start
        return ForwardResult(np.asarray(disparity), tuple(np.asarray(m) for m in maps), seconds)
