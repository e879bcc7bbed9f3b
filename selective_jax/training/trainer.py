"""Training: the official recipe (optimizer, schedule, loss), data-parallel over a mesh,
and a workdir that resumes exactly.

``train_step(state, batch)`` is a pure function, jitted once with explicit shardings:
the global batch is split across every device on the mesh's ``data`` axis and the
state is replicated. Metrics stay on the device until a log step.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from pathlib import Path
from typing import Any, Mapping

import flax.linen as nn
import grain
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
import tqdm
from flax import traverse_util
from flax.training import train_state
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from tensorboardX import SummaryWriter

from selective_jax import files, metrics
from selective_jax.convert import check_field_types, check_weights, load_backbone, load_checkpoint, load_torch_state_dict
from selective_jax.data.mixtures import build_mixture
from selective_jax.data.pipeline import make_train_iterator
from selective_jax.data.readers import build_dataset
from selective_jax.data.synthetic import SyntheticStereo
from selective_jax.errors import CheckpointError, ConfigError
from selective_jax.inference import Forward, pad_to_multiple, release_freed_host_memory, unpad
from selective_jax.models.registry import ModelSpec, get_model_spec
from selective_jax.parts import layers
from selective_jax.training import workdir as workdirs
from selective_jax.training.loss import sequence_loss

BATCH_KEYS = ("left", "right", "disp", "valid")


class NonFiniteError(RuntimeError):
    """A non-finite loss or gradient; the run stops, keeping the last good checkpoint."""


def onecycle_schedule(
    max_lr: float,
    total_steps: int,
    pct_start: float = 0.01,
    div_factor: float = 25.0,
    final_div_factor: float = 1e4,
) -> optax.Schedule:
    """PyTorch's ``OneCycleLR(anneal_strategy='linear', cycle_momentum=False)`` exactly.

    The official training builds it with ``total_steps = num_steps + 100``. The rate
    rises linearly from max_lr / div_factor at step 0 to max_lr at step
    ``pct_start * total_steps - 1``, then falls linearly to
    max_lr / div_factor / final_div_factor at step ``total_steps - 1``.
    (``optax.linear_onecycle_schedule`` has different phase boundaries.)
    """
    initial = max_lr / div_factor
    final = initial / final_div_factor
    warmup_end = float(pct_start * total_steps) - 1
    last = float(total_steps - 1)
    if warmup_end == 0:
        # PyTorch divides by zero here; the rate would be NaN at step 0.
        raise ConfigError(
            f"a one-cycle schedule of {total_steps} steps with pct_start {pct_start} has a zero-length "
            f"warm-up: train for more or fewer steps"
        )

    def schedule(step):
        step = jnp.asarray(step, jnp.float32)
        rising = initial + (max_lr - initial) * step / warmup_end
        # Measured from the end, so float32 keeps its precision down to the last step.
        falling = final + (max_lr - final) * (last - step) / (last - warmup_end)
        return jnp.where(step <= warmup_end, rising, falling)

    return schedule


def make_optimizer(
    schedule: optax.Schedule, weight_decay: float = 1e-5, clip_norm: float = 1.0
) -> optax.GradientTransformation:
    """The official optimizer: ``clip_grad_norm_(1.0)`` then ``AdamW(eps=1e-8)``.

    PyTorch's AdamW decays every parameter (biases and norm scales too), as here.
    """
    return optax.chain(
        optax.clip_by_global_norm(clip_norm),
        optax.adamw(schedule, b1=0.9, b2=0.999, eps=1e-8, weight_decay=weight_decay),
    )


class TrainState(train_state.TrainState):
    """Parameters, optimizer state and batch statistics; ``bad_step`` is the first step
    whose loss or gradient was non-finite (-1 while all are finite). From that step on
    the state no longer changes, so nothing non-finite is ever saved."""

    batch_stats: Any = None
    bad_step: jax.Array = None


def create_train_state(
    model: nn.Module,
    variables: Mapping[str, Any],
    optimizer: optax.GradientTransformation,
) -> TrainState:
    return TrainState.create(
        apply_fn=model.apply,
        params=variables["params"],
        batch_stats=variables.get("batch_stats", {}),
        tx=optimizer,
        bad_step=jnp.asarray(-1, jnp.int32),
    )


def train_step(
    state: TrainState,
    batch: Mapping[str, jax.Array],
    *,
    train_iters: int,
    schedule: optax.Schedule,
    max_disp: float = 192.0,
    taps_min_macs: int = 0,
    onednn_convs: bool = False,
) -> tuple[TrainState, dict[str, jax.Array]]:
    """One optimizer step on the official sequence loss. Pure; jit it once.

    ``taps_min_macs``: on CPU, the convolutions whose kernel gradient takes at least this
    many multiply-adds compute it as matrix products (``layers.prefer_tap_kernel_gradients``;
    :func:`step_taps_min_macs`); ``onednn_convs``: their forward and input gradients as
    oneDNN's convolutions, where it runs (``layers.onednn_step_convolutions``; one device)."""

    def loss_fn(params):
        out, updates = state.apply_fn(
            {"params": params, "batch_stats": state.batch_stats},
            batch["left"],
            batch["right"],
            iters=train_iters,
            train=True,
            mutable=["batch_stats"],
        )
        loss, metrics = sequence_loss(
            out["disp_preds"], batch["disp"], batch["valid"], init_disp=out.get("init_disp"),
            final_disp=out.get("final_disp"), refinement_fired=out.get("refinement_fired"), max_disp=max_disp,
        )
        return loss, (metrics, updates.get("batch_stats", state.batch_stats))

    with layers.prefer_tap_kernel_gradients(min_macs=taps_min_macs), layers.onednn_step_convolutions(onednn_convs):
        (loss, (metrics, batch_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    grad_norm = optax.tree.norm(grads)
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm) & (state.bad_step < 0)
    updated = state.apply_gradients(grads=grads, batch_stats=batch_stats)
    # A non-finite step freezes the state (and remembers where) instead of writing NaNs.
    frozen = state.replace(bad_step=jnp.where(state.bad_step < 0, state.step, state.bad_step))
    new_state = jax.tree_util.tree_map(
        lambda new, old: jnp.where(finite, new, old), updated, frozen
    )
    metrics = dict(metrics, loss=loss, grad_norm=grad_norm, learning_rate=schedule(state.step))
    return new_state, metrics


def step_taps_min_macs(n_devices: int) -> int:
    """The kernel-gradient bound of :func:`train_step` on ``n_devices``: on one device
    ``layers.STEP_TAPS_MIN_MACS`` (below it either form takes a millisecond or two and the
    per-tap one compiles longer: a tiny model's step 35 -> 19 s); on several, every
    convolution (0). With XLA's kernel gradients under the bound, a float64 Selective-IGEV
    step on two fake CPU devices hung in two of two clean-clone CI runs (the second time
    the two devices waited at different collectives, a collective permute and an
    all-reduce, for 600 s); with the per-tap ones everywhere it has not."""
    return layers.STEP_TAPS_MIN_MACS if n_devices == 1 else 0


def training_model_config(model_config: Any) -> Any:
    """The architecture the training step compiles: ``unroll_iterations=None`` resolved
    for the backend (unrolled on CPU, whose rolled-loop convolution gradients are slow),
    ``hoist_context_convs=None`` to True (see ``IterativeConfig``). The same parameters
    and arithmetic either way, summed in another order."""
    resolved = {}
    if model_config.unroll_iterations is None:
        resolved["unroll_iterations"] = jax.default_backend() == "cpu"
    if model_config.hoist_context_convs is None:
        resolved["hoist_context_convs"] = True
    return dataclasses.replace(model_config, **resolved)


@dataclasses.dataclass
class Trainer:
    """Holds the mesh, the shardings and the jitted step for one run."""

    spec: ModelSpec
    model_config: Any
    train_iters: int
    schedule: optax.Schedule
    max_disp: float = 192.0
    mesh: Mesh = None

    def __post_init__(self):
        self.model = self.spec.build(training_model_config(self.model_config))
        if self.mesh is None:
            self.mesh = Mesh(np.asarray(jax.devices()), ("data",))
        self.replicated = NamedSharding(self.mesh, P())
        self.data_sharding = NamedSharding(self.mesh, P("data"))
        step = functools.partial(
            train_step, train_iters=self.train_iters, schedule=self.schedule, max_disp=self.max_disp,
            taps_min_macs=step_taps_min_macs(self.mesh.devices.size), onednn_convs=self.mesh.devices.size == 1,
        )
        self.step = jax.jit(
            step,
            in_shardings=(self.replicated, self.data_sharding),
            out_shardings=(self.replicated, self.replicated),
            donate_argnums=0,
        )

    def compile_step(self, state: TrainState, batch: Mapping[str, jax.Array]):
        """The step compiled for ``state`` and ``batch`` (their shapes and shardings), with the
        compiler's freed memory then returned to the system
        (:func:`~selective_jax.inference.release_freed_host_memory`): compiling
        Selective-IGEV's 22-iteration CPU step leaves 2.4 GiB free in the C heap, on top of
        which the step's 15.4 GiB of buffers would otherwise be placed."""
        compiled = self.step.lower(state, batch).compile()
        release_freed_host_memory()
        return compiled

    def replicate(self, tree):
        return jax.device_put(tree, self.replicated)

    def global_batch(self, local_batch: Mapping[str, np.ndarray]) -> dict[str, jax.Array]:
        """This process's share of the batch -> one array sharded over every device."""
        n_devices = self.mesh.devices.size
        global_size = local_batch["left"].shape[0] * jax.process_count()
        if global_size % n_devices:
            raise ValueError(
                f"the global batch ({global_size}) must divide over {n_devices} devices"
            )
        return {
            key: jax.make_array_from_process_local_data(
                self.data_sharding, np.asarray(local_batch[key], np.float32)
            )
            for key in BATCH_KEYS
        }


def validate(forward: Forward, variables, samples) -> dict[str, float]:
    """Mean per-pair EPE and D1 (> 3 px) over ``samples`` (dicts of left/right/disp/valid),
    each pair's pixels counted where ``valid`` (the loss's validity mask folded in), and
    ``non_finite``: the counted pixels predicted NaN or inf (errors of inf px, so a
    broken model's EPE is inf, not dropped by the mean; a pair without counted pixels is)."""
    epes, d1s, non_finite = [], [], 0
    for sample in samples:
        pred = _predict_sample(forward, variables, sample)
        epes.append(metrics.epe(pred, sample["disp"], sample["valid"]))
        d1s.append(metrics.d1(pred, sample["disp"], sample["valid"]))
        non_finite += metrics.non_finite(pred, sample["valid"])
    return {"epe": float(np.nanmean(epes)), "d1": float(np.nanmean(d1s)), "non_finite": non_finite}


def validation_masks(samples: list[dict], max_disp: float) -> list[dict]:
    """Samples whose ``valid`` also drops |gt| >= max_disp, as the loss does."""
    return [dict(s, valid=((np.asarray(s["valid"]) >= 0.5) & (np.abs(s["disp"]) < max_disp)).astype(np.float32))
            for s in samples]


def mean_metrics(history: list[Mapping[str, jax.Array]]) -> dict[str, float]:
    """Fetch accumulated per-step metrics from the device (once) and average them."""
    fetched = jax.device_get(history)
    return {key: float(np.mean([m[key] for m in fetched])) for key in fetched[0]}


def write_json(path: Path, payload: Mapping[str, Any]) -> None:
    files.write_text(path, json.dumps(payload, indent=2, sort_keys=True))


class Throughput:
    """Steps per second between log steps."""

    def __init__(self):
        self.time = time.perf_counter()
        self.step = None

    def rate(self, step: int) -> float | None:
        """None at the first log step: its interval holds the compile."""
        now = time.perf_counter()
        rate = None if self.step is None else (step - self.step) / (now - self.time)
        self.time, self.step = now, step
        return rate


def model_config_from(spec: ModelSpec, config) -> Any:
    """The model's config: its registry preset with the run config's ``arch`` on top
    (each option's type checked: a config file may give any)."""
    arch = {key: config.arch[key] for key in config.arch}
    check_field_types(spec.config_cls, arch, "--config.arch.")
    return spec.config(**arch)


def loss_max_disp(spec: ModelSpec, model_config, config) -> float:
    """The loss's bound on |gt|: the run config's ``max_disp``, or (0) the official training's."""
    return float(config.max_disp) or spec.loss_max_disp(model_config)


def initial_variables(spec: ModelSpec, model_config, config) -> dict:
    """Fresh parameters (seeded), or ``config.init_from``: a converted checkpoint, an
    official ``.pth`` or another run's workdir (its newest checkpoint).
    ``config.init_backbone`` (an ImageNet ``mobilenetv2_100`` state dict, timm's names)
    initialises Selective-IGEV's backbone."""
    variables = spec.init(model_config, config.seed)
    if config.get("init_backbone"):
        # The official IGEV training starts its MobileNetV2 from ImageNet weights.
        variables = load_backbone(variables, load_torch_state_dict(config.init_backbone))
    if not config.init_from:
        return variables
    source = Path(config.init_from)
    if source.is_dir():
        restored = restore_variables(source, variables)
    else:
        _, _, restored = load_checkpoint(source, model=spec.name, config=model_config)
    return jax.tree_util.tree_map(jnp.asarray, dict(restored))


def checkpoint_manager(workdir: Path, config) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(
        max_to_keep=config.keep_checkpoints, enable_async_checkpointing=True, create=True
    )
    return ocp.CheckpointManager(workdir.absolute() / "checkpoints", options=options)


def restore_variables(workdir: Path, like: Mapping[str, Any]) -> dict:
    """Parameters and batch statistics of another run's newest checkpoint, which must
    restore into ``like`` (a CheckpointError says why not) and pass ``check_weights``."""
    with ocp.CheckpointManager(Path(workdir).absolute() / "checkpoints") as manager:
        step = manager.latest_step()
        if step is None:
            raise FileNotFoundError(f"init_from={workdir} holds no checkpoint")
        where = f"checkpoint step {step} in {workdir}"
        try:
            restored = manager.restore(
                step, args=ocp.args.Composite(state=ocp.args.PyTreeRestore(partial_restore=True, item={
                    "params": like["params"], "batch_stats": like.get("batch_stats", {})}))
            )
        except Exception as error:  # orbax and tensorstore raise many types
            raise CheckpointError(f"{where} does not restore ({workdirs.first_line(error)}): is it damaged, or of "
                                  "another network than the config gives?") from None
    variables = dict(restored["state"])
    _check_restored_shapes(where, variables, like)
    check_weights({"/".join(k): v for k, v in traverse_util.flatten_dict(variables).items()}, where)
    return variables


def _check_restored_shapes(where: str, variables: Mapping, like: Mapping) -> None:
    """Orbax restores a checkpoint of another network as it is, mis-shaped for ``like``."""
    found = {k: np.shape(v) for k, v in traverse_util.flatten_dict(dict(variables)).items()}
    expected = {k: np.shape(v) for k, v in traverse_util.flatten_dict(
        {"params": like["params"], "batch_stats": like.get("batch_stats", {})}).items()}
    wrong = ["/".join(k) for k, shape in expected.items() if found.get(k) != shape]
    if wrong:
        shown = ", ".join(wrong[:6]) + (f", ... ({len(wrong) - 6} more)" if len(wrong) > 6 else "")
        raise CheckpointError(f"{where} does not fit the config's network (missing or mis-shaped: {shown}): "
                              "give the config it was trained with")


def train_source(config):
    """The training data of a config: the synthetic generator or a recipe's mixture."""
    data = config.data
    if data.source == "synthetic":
        return SyntheticStereo(data.num_pairs, data.height, data.width, seed=config.seed, max_disp=data.max_disp)
    return build_mixture(data.source, dict(data.roots))


def validation_samples(config) -> list[dict]:
    """The held-out pairs validated at ``eval_every`` steps and before and after training."""
    val = config.validation
    if val.dataset == "synthetic":
        data = config.data
        source = SyntheticStereo(val.num_pairs, val.height, val.width, seed=config.seed + 10_000, max_disp=data.max_disp)
    else:
        root = val.root or config.data.roots.get(val.root_key, "")
        if not root:
            raise ValueError(
                f"validation on {val.dataset} needs its folder: --config.validation.root=DIR "
                f"or --config.data.roots.{val.root_key}=DIR"
            )
        source = build_dataset(val.dataset, root, val.split or None)
    count = len(source) if val.num_pairs <= 0 else min(val.num_pairs, len(source))
    return [source[i] for i in range(count)]


def train_and_evaluate(config, workdir: str | Path, until_step: int | None = None) -> dict[str, float]:
    """Train by ``config`` in ``workdir``, resuming from its newest checkpoint if any.

    ``until_step`` stops this process after that step (with a checkpoint), e.g. to fit
    a scheduler's time limit; running again continues the same run. Returns the
    validation end-point error before and (once the run is complete) after training.
    The config is checked, and compared with the workdir's, before any work
    (:mod:`selective_jax.training.workdir`).
    """
    workdir = Path(workdir)
    workdirs.check_config(config)
    workdirs.prepare(workdir)
    spec = get_model_spec(config.model)
    model_config = model_config_from(spec, config)
    changes = workdirs.check_resume(workdir, config)
    if config.batch_size % jax.process_count():
        raise ConfigError(f"--config.batch_size {config.batch_size} must divide over {jax.process_count()} processes")
    schedule = onecycle_schedule(config.lr, config.num_steps + 100)
    max_disp = loss_max_disp(spec, model_config, config)
    trainer = Trainer(spec, model_config, config.train_iters, schedule, max_disp)
    optimizer = make_optimizer(schedule, config.weight_decay, config.clip_norm)
    variables = initial_variables(spec, model_config, config)
    state = trainer.replicate(create_train_state(trainer.model, variables, optimizer))
    iterator = make_train_iterator(
        train_source(config),
        batch_size=config.batch_size // jax.process_count(),
        crop_size=tuple(config.data.crop_size),
        augment=config.data.augment,
        seed=config.seed,
        worker_count=config.data.worker_count,
        spatial_scale=tuple(config.data.spatial_scale),
        saturation_range=tuple(config.data.saturation_range),
        gamma=tuple(config.data.gamma),
        yjitter=config.data.yjitter,
    )
    manager = checkpoint_manager(workdir, config)
    abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, state)

    def restore(step: int):
        return manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract), data=grain.checkpoint.CheckpointRestore(iterator)))["state"]

    is_main = jax.process_index() == 0
    start, restored = workdirs.restore_newest(manager, workdir, restore, is_main)
    if start:
        state = restored
    if is_main:
        workdirs.record_config(workdir, config, changes, start)
    writer = SummaryWriter(str(workdir / "tensorboard")) if is_main else None
    forward = Forward(spec, model_config, config.valid_iters)
    samples = validation_masks(validation_samples(config), max_disp)
    summary_path = workdir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    if "epe_before" not in summary:
        before = validate(forward, _eval_variables(state), samples)
        summary.update(epe_before=before["epe"], d1_before=before["d1"], non_finite_before=before["non_finite"])
        if is_main:
            write_json(summary_path, summary)
    if is_main:
        print(f"{spec.name}: steps {start}..{config.num_steps}, validation EPE before training "
              f"{summary['epe_before']:.3f}{_non_finite_note(summary.get('non_finite_before', 0))}")

    history: list = []
    speed = Throughput()
    stop = config.num_steps if until_step is None else min(until_step, config.num_steps)
    progress = tqdm.tqdm(range(start, stop), initial=start, total=config.num_steps,
                         disable=not is_main, dynamic_ncols=True)
    compiled_step = None
    for step in progress:
        batch = trainer.global_batch(next(iterator))
        if compiled_step is None:
            compiled_step = trainer.compile_step(state, batch)
        state, metrics = compiled_step(state, batch)
        history.append(metrics)
        done = step + 1
        last = done == stop
        if done % config.log_every == 0 or last:
            _stop_if_non_finite(state, manager, workdir)
            means = mean_metrics(history)
            history = []
            rate = speed.rate(done)
            if rate is not None:  # a NaN in TensorBoard would read as a diverged run
                means["steps_per_second"] = rate
            progress.set_postfix(loss=f"{means['loss']:.3f}", epe=f"{means['epe']:.3f}")
            if writer:
                for key, value in means.items():
                    writer.add_scalar(f"train/{key}", value, done)
        if done % config.checkpoint_every == 0 or last:
            _stop_if_non_finite(state, manager, workdir)
            manager.save(done, args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), data=grain.checkpoint.CheckpointSave(iterator)))
        if config.eval_every and done % config.eval_every == 0 and done < config.num_steps:
            result = validate(forward, _eval_variables(state), samples)
            if writer:
                writer.add_scalar("validation/epe", result["epe"], done)
                writer.add_scalar("validation/d1", result["d1"], done)
                _log_prediction(writer, forward, _eval_variables(state), samples[0], done)
    manager.wait_until_finished()
    manager.close()
    if stop < config.num_steps:
        return summary
    after = validate(forward, _eval_variables(state), samples)
    summary.update(epe_after=after["epe"], d1_after=after["d1"], non_finite_after=after["non_finite"],
                   steps=config.num_steps)
    if writer:
        writer.add_scalar("validation/epe", after["epe"], config.num_steps)
        writer.add_scalar("validation/d1", after["d1"], config.num_steps)
        writer.close()
        write_json(summary_path, summary)
        print(f"validation EPE before training {summary['epe_before']:.3f}, after {after['epe']:.3f} "
              f"(D1 {summary['d1_before']:.3f} -> {after['d1']:.3f}){_non_finite_note(after['non_finite'])}; "
              f"workdir {workdir}")
    return summary


def _non_finite_note(count: int) -> str:
    return f" ({count} validation pixels predicted NaN or inf, each counted as an error of inf px)" if count else ""


def _eval_variables(state: TrainState) -> dict:
    return {"params": state.params, "batch_stats": state.batch_stats}


def _stop_if_non_finite(state: TrainState, manager: ocp.CheckpointManager, workdir: Path) -> None:
    bad = int(jax.device_get(state.bad_step))
    if bad >= 0:
        manager.wait_until_finished()
        raise NonFiniteError(
            f"non-finite loss or gradient at step {bad}; stopped without saving it. The last good "
            f"checkpoint is step {manager.latest_step()} in {workdir}"
        )


def _predict_sample(forward: Forward, variables, sample) -> np.ndarray:
    """One sample's (H, W) disparity: padded for the model, cropped back."""
    left, padding = pad_to_multiple(np.asarray(sample["left"])[None], forward.multiple)
    right, _ = pad_to_multiple(np.asarray(sample["right"])[None], forward.multiple)
    return unpad(forward(variables, left, right).disparity[0, 0], padding)


def _log_prediction(writer, forward: Forward, variables, sample, step: int) -> None:
    pred = _predict_sample(forward, variables, sample)
    scale = max(float(np.max(sample["disp"])), 1e-6)
    writer.add_image("validation/disparity", np.clip(pred / scale, 0, 1), step, dataformats="HW")
    writer.add_image("validation/ground_truth", np.clip(sample["disp"] / scale, 0, 1), step, dataformats="HW")
