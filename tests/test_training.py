"""Training: the official schedule and loss, data parallelism, exact resumption."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import smoke
from selective_jax import parity
from selective_jax.convert import convert_state_dict
from selective_jax.errors import ConfigError
from selective_jax.inference import prefer_memory_scheduler
from selective_jax.models.registry import get_model_spec
from selective_jax.parts import layers
from selective_jax.training import distributed
from selective_jax.training import trainer as training
from selective_jax.training.loss import sequence_loss
from tests.test_eval import equations_in_loops, random_variables
from tests.test_models import _convolutions_by_kernel_gradient

SELECTIVE_RAFT = get_model_spec("selective_raft")

ROOT = Path(__file__).parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "selective_raft.json"


@pytest.mark.parametrize(
    "step, expected",
    [
        (0, 8.000000e-06),
        (1, 8.096000e-06),
        (1000, 1.040000e-04),
        (1999, 1.999040e-04),
        (2000, 2.000000e-04),
        (2001, 1.999990e-04),
        (100000, 1.010600e-04),
        (199999, 1.017592e-07),
        (200099, 8.000000e-10),
    ],
)
def test_onecycle_schedule_matches_pytorch(step, expected):
    schedule = training.onecycle_schedule(2e-4, 200_000 + 100)
    assert float(schedule(step)) == pytest.approx(expected, rel=2e-5)


def test_train_step_loss_and_gradient_norm_equal_the_official_step():
    fixture = parity.Fixture.load(FIXTURE)
    # Unrolled: the same function, and much faster on CPU (see IterativeConfig).
    config = SELECTIVE_RAFT.config_from_official(fixture.meta["arch"], unroll_iterations=True)
    variables = convert_state_dict(
        parity.fixture_state_dict(fixture.manifest, fixture.meta["seed"]), SELECTIVE_RAFT, config
    )
    schedule = training.onecycle_schedule(2e-4, 1000)
    trainer = training.Trainer(SELECTIVE_RAFT, config, fixture.meta["train_iters"], schedule)
    state = trainer.replicate(
        training.create_train_state(trainer.model, variables, training.make_optimizer(schedule))
    )
    arrays = fixture.arrays
    batch = {
        "left": arrays["image1"][None].astype(np.float32),
        "right": arrays["image2"][None].astype(np.float32),
        "disp": arrays["disp_gt"][None],
        "valid": arrays["valid_gt"][None],
    }
    batch = trainer.global_batch(batch)
    # Compiled as train.py compiles it.
    new_state, metrics = trainer.compile_step(state, batch)(state, batch)
    assert float(metrics["loss"]) == pytest.approx(float(arrays["train_loss"]), rel=1e-4)
    assert float(metrics["grad_norm"]) == pytest.approx(float(arrays["train_grad_norm"]), rel=1e-3)
    assert int(new_state.step) == 1 and int(new_state.bad_step) == -1
    # Clipped to norm 1 then AdamW: the first step moves each parameter by about lr.
    moved = jnp.abs(
        new_state.params["sam"]["samconv"]["kernel"] - variables["params"]["sam"]["samconv"]["kernel"]
    )
    assert 0.5 * float(schedule(0)) < float(jnp.max(moved)) < 1.5 * float(schedule(0))


TINY_ARCH = {
    "selective_raft": {"hidden_dim": 32, "n_gru_layers": 2, "corr_levels": 2, "corr_radius": 2,
                       "encoder_dims": (32, 48, 64), "feature_dim": 64},
    "selective_igev": {"hidden_dims": (16, 16, 16), "n_gru_layers": 1, "corr_radius": 2, "max_disp": 32},
}


def _tiny_variables(model: str, config) -> dict:
    """Initial variables drawn on the host from the model's variable shapes (traced, not
    compiled: compiling IGEV's init takes ~35 s, longer than the step these tests check);
    a host copy is never deleted by a step that donates the state built from it."""
    return random_variables(config, model=model)


def _tiny_trainer(train_iters: int = 2, model: str = "selective_raft", mesh=None, **options):
    spec = get_model_spec(model)
    config = spec.config(**{**TINY_ARCH[model], "unroll_iterations": True, **options})
    schedule = training.onecycle_schedule(1e-3, 200)
    trainer = training.Trainer(spec, config, train_iters, schedule, mesh=mesh)
    variables = _tiny_variables(model, config)
    state = trainer.replicate(
        training.create_train_state(trainer.model, variables, training.make_optimizer(schedule))
    )
    return trainer, state


def _synthetic_batch(seed: int, batch_size: int = 2):
    rng = np.random.default_rng(seed)
    left = rng.uniform(0, 255, (batch_size, 32, 64, 3)).astype(np.float32)
    return {
        "left": left,
        "right": np.roll(left, -2, axis=2),
        "disp": np.full((batch_size, 32, 64), 2.0, np.float32),
        "valid": np.ones((batch_size, 32, 64), np.float32),
    }


def test_remat_unrolling_and_hoisting_change_memory_and_time_not_the_gradient():
    batch = _synthetic_batch(4)
    results = {}
    for name, options in {
        "unrolled": {},
        "unrolled + remat": {"remat": True},
        "scanned + remat": {"remat": True, "unroll_iterations": False},
        "context convs in every iteration": {"hoist_context_convs": False},
    }.items():
        trainer, state = _tiny_trainer(**options)

        def loss_fn(params, model=trainer.model, batch_stats=state.batch_stats):
            out = model.apply({"params": params, "batch_stats": batch_stats}, batch["left"],
                              batch["right"], iters=2, train=True)
            return sequence_loss(out["disp_preds"], batch["disp"], batch["valid"])[0]

        loss, grads = jax.jit(jax.value_and_grad(loss_fn))(state.params)
        results[name] = (float(loss), jax.tree_util.tree_leaves(jax.device_get(grads)))
    loss, grads = results.pop("unrolled")
    scale = max(float(np.max(np.abs(g))) for g in grads)
    assert loss > 0 and scale > 0
    for name, (other_loss, other_grads) in results.items():
        assert other_loss == pytest.approx(loss, rel=1e-6), name
        for a, b in zip(grads, other_grads):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * scale, err_msg=name)


def test_the_training_step_takes_per_tap_kernel_gradients_on_cpu(monkeypatch):
    """A step is compiled once and run many times: on CPU a convolution's kernel gradient
    in it is the per-tap one (``layers.prefer_tap_kernel_gradients``) from
    ``layers.STEP_TAPS_MIN_MACS`` multiply-adds; the tiny model's are all below it. On one
    CPU device those convolutions' forward and input gradients are oneDNN's
    (``layers.onednn_step_convolutions``), all but the 1x1 ones (matrix products) and the
    strided ones' 1x1 stride phases; elsewhere XLA's."""
    def convolutions():
        trainer, state = _tiny_trainer()  # a new jitted step: a traced one is cached
        jaxpr = jax.make_jaxpr(trainer.step)(state, trainer.global_batch(_synthetic_batch(0)))
        return _convolutions_by_kernel_gradient(jaxpr.jaxpr)

    tiny = convolutions()
    assert tiny["taps"] == 0 and tiny["xla_kernel_gradients"] > 0, tiny
    monkeypatch.setattr(layers, "STEP_TAPS_MIN_MACS", 0)
    every = convolutions()
    on_cpu = jax.default_backend() == "cpu"
    assert (every["xla_kernel_gradients"] == 0) is on_cpu, every
    assert (every["onednn"] > 0) is on_cpu and (every["xla"] > 0) is not on_cpu, every


def _convolutions_in_loops(jaxpr) -> int:
    """The convolutions of a jaxpr inside its scans (any depth)."""
    return sum(eqn.primitive.name == "conv_general_dilated" for eqn in equations_in_loops(jaxpr))


def test_the_training_step_convolves_the_context_once_before_the_iterations():
    """``hoist_context_convs`` (True in the training step): per level and gate, the conv
    of the context leaves the iterations, with its input and kernel gradients: three
    convolutions per gate of each branch with XLA convolutions (on CPU the small branch's
    1x1 ones are matrix products)."""
    def in_loops(**options):
        trainer, state = _tiny_trainer(**options)
        return _convolutions_in_loops(jax.make_jaxpr(trainer.step)(state, trainer.global_batch(_synthetic_batch(0))).jaxpr)

    branches = 1 if jax.default_backend() == "cpu" else 2
    levels = TINY_ARCH["selective_raft"]["n_gru_layers"]
    assert in_loops(hoist_context_convs=False) - in_loops() == 3 * 3 * levels * branches


def test_non_finite_step_freezes_the_state_and_names_the_step(tmp_path):
    trainer, state = _tiny_trainer()
    state, _ = trainer.step(state, trainer.global_batch(_synthetic_batch(0)))
    good = jax.device_get(state.params)
    bad = _synthetic_batch(1)
    bad["left"][0, 3, 3, 0] = np.nan
    state, metrics = trainer.step(state, trainer.global_batch(bad))
    assert not np.isfinite(float(metrics["loss"]))
    state, _ = trainer.step(state, trainer.global_batch(_synthetic_batch(2)))
    assert int(state.bad_step) == 1
    np.testing.assert_array_equal(jax.device_get(state.params)["fnet"]["conv1"]["kernel"], good["fnet"]["conv1"]["kernel"])

    class Manager:
        def wait_until_finished(self):
            pass

        def latest_step(self):
            return 1

    with pytest.raises(training.NonFiniteError, match="at step 1; .*checkpoint is step 1"):
        training._stop_if_non_finite(state, Manager(), tmp_path)


def _run(script: str, extra_xla_flags: str = "") -> str:
    """Run ``script`` in a fresh Python process. It inherits the session's settings
    (``tests/conftest.py``): compiling without LLVM's optimisations, so the runs a test
    compares all compile alike, and the persistent compilation cache, so the runs below
    compile the same programs once. XLA's settings are train.py's: its memory-minimising
    schedule (under XLA's default one, in CI, device 0 of two held both threads of the
    pool at two all-reduces while device 1 waited for a thread) and the wait at a
    collective."""
    env = dict(os.environ, XLA_FLAGS=extra_xla_flags)
    prefer_memory_scheduler(env)
    distributed.allow_slow_cpu_collectives(env)
    result = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True, timeout=900
    )
    assert result.returncode == 0, result.stderr[-4000:]
    return result.stdout


def _one_step_on_one_and_two_devices(model: str, dtype: str = "float32", train_iters: int = 2) -> dict:
    """Gaps between one training step (the real optimizer) on a 1-device and a 2-device
    mesh, measured in a fresh process with 2 fake CPU devices. One pair per device: each
    device's batch statistics then differ from the global batch's. The two programs are
    compiled side by side (XLA compiles without the GIL), then each runs once."""
    script = f"""
import json, jax, numpy as np
from concurrent.futures import ThreadPoolExecutor
jax.config.update("jax_enable_x64", {dtype == "float64"})
from jax.sharding import Mesh
from tests.test_training import _convolutions_by_kernel_gradient, _tiny_trainer, _synthetic_batch
assert jax.device_count() == 2, jax.devices()
leaves = lambda tree: [np.asarray(x, np.float64) for x in jax.tree_util.tree_leaves(tree)]
cast = lambda tree: jax.tree_util.tree_map(lambda x: np.asarray(x, {dtype!r}), tree)
gap = lambda a, b: max([float(np.max(np.abs(x - y))) for x, y in zip(a, b)] or [0.0])
runs, forms = {{}}, {{}}
for n in (1, 2):
    trainer, state = _tiny_trainer({train_iters}, model={model!r}, dtype={dtype!r}, mesh=Mesh(np.asarray(jax.devices()[:n]), ("data",)))
    state = state.replace(params=cast(state.params), batch_stats=cast(state.batch_stats),
                          opt_state=state.tx.init(cast(state.params)))
    initial_stats = leaves(state.batch_stats)  # copied now: the step donates the state
    state = trainer.replicate(state)
    batch = trainer.global_batch(_synthetic_batch(3, batch_size=2))
    assert len(batch["left"].sharding.device_set) == n
    traced = trainer.step.trace(state, batch)
    forms[n] = _convolutions_by_kernel_gradient(traced.jaxpr.jaxpr)
    runs[n] = (traced.lower(), state, batch)
with ThreadPoolExecutor(2) as pool:
    compiled = dict(zip(runs, pool.map(lambda n: runs[n][0].compile(), runs)))
out = {{}}
for n, (_, state, batch) in runs.items():
    state, metrics = compiled[n](state, batch)
    assert jax.tree_util.tree_leaves(state.params)[0].dtype == {dtype!r}
    out[n] = (float(metrics["loss"]), leaves(state.params), leaves(state.batch_stats))
print(json.dumps({{"loss": out[1][0], "loss_gap": abs(out[1][0] - out[2][0]),
                  "param_gap": gap(out[1][1], out[2][1]), "stats_gap": gap(out[1][2], out[2][2]),
                  "stats_moved": gap(initial_stats, out[1][2]), "kernel_gradients": forms}}))
"""
    stdout = _run(script, "--xla_force_host_platform_device_count=2")
    gaps = json.loads(stdout.strip().splitlines()[-1])
    # The tiny model's kernel gradients are all under the bound: XLA's on one device, the
    # per-tap ones (matrix products, no convolution) on two (``training.step_taps_min_macs``).
    one, two = gaps.pop("kernel_gradients").values()
    assert one["xla_kernel_gradients"] > 0, one
    assert two["xla"] > 0 and two["xla_kernel_gradients"] == 0, two
    return gaps


def test_one_step_on_two_devices_equals_one_device():
    gaps = _one_step_on_one_and_two_devices("selective_raft")
    assert gaps["loss"] > 0
    assert gaps["loss_gap"] <= 1e-5
    assert gaps["param_gap"] <= 1e-5
    assert gaps["stats_moved"] == 0.0  # RAFT's 2D BatchNorm is frozen


def test_igev_step_on_two_devices_equals_one_device_in_float64():
    """IGEV's BatchNorm3d trains on batch statistics, which must come from the whole
    global batch, not from each device's half: the running averages and the step must
    not depend on the mesh. In float64: at this tiny size IGEV's float32 gradient carries
    ~2.5% rounding error (float64 sharded vs unsharded: 1.8e-14), which AdamW's first step,
    about lr * sign(gradient), turns into 2 * lr parameter differences. One recurrent
    iteration: the batch norms sit before the recurrence, and each unrolled iteration
    adds to a compile that dominates the test."""
    gaps = _one_step_on_one_and_two_devices("selective_igev", "float64", train_iters=1)
    assert gaps["loss"] > 0
    assert gaps["loss_gap"] <= 1e-10 * gaps["loss"]
    assert gaps["param_gap"] <= 1e-8
    assert gaps["stats_gap"] <= 1e-10
    assert gaps["stats_moved"] > 1e-4


def _resume_config(workdir: Path) -> str:
    return """
from configs import smoke
from selective_jax.training import trainer as training
config = smoke.get_config()
config.num_steps = 6
config.checkpoint_every = 2
config.log_every = 2
config.train_iters = 2
config.valid_iters = 1
config.data.num_pairs = 40
config.data.crop_size = (32, 64)
config.validation.num_pairs = 1
config.validation.height = 32
config.validation.width = 64
config.batch_size = 2
config.arch.corr_radius = 2
config.arch.n_gru_layers = 1
config.arch.corr_levels = 1
"""


def test_killed_run_resumes_to_the_same_result(tmp_path):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    base = _resume_config(tmp_path)
    dump = """
import jax, numpy as np, orbax.checkpoint as ocp
state = training.restore_variables(WORKDIR, training.initial_variables(
    training.get_model_spec(config.model), training.model_config_from(training.get_model_spec(config.model), config), config))
np.savez(WORKDIR / "params.npz", *[np.asarray(x) for x in jax.tree_util.tree_leaves(state["params"])])
"""
    _run(base + f"from pathlib import Path\nWORKDIR = Path({str(straight)!r})\n"
         "training.train_and_evaluate(config, WORKDIR)\n" + dump)
    # First process: stops after 3 steps (as if killed right after its checkpoint).
    _run(base + f"from pathlib import Path\nWORKDIR = Path({str(resumed)!r})\n"
         "training.train_and_evaluate(config, WORKDIR, until_step=3)\n")
    assert sorted(p.name for p in (resumed / "checkpoints").iterdir() if p.name.isdigit()) == ["2", "3"]
    # A fresh process on the same workdir resumes at step 3 and finishes.
    _run(base + f"from pathlib import Path\nWORKDIR = Path({str(resumed)!r})\n"
         "training.train_and_evaluate(config, WORKDIR)\n" + dump)
    with np.load(straight / "params.npz") as a, np.load(resumed / "params.npz") as b:
        assert a.files == b.files
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key])
    summary = json.loads((resumed / "summary.json").read_text())
    assert summary["steps"] == 6


def test_smoke_config_halves_the_validation_error(tmp_path, optimized_compilation):
    """The embedded default (``python train.py``: its network, data, batch and validation)
    learns: held-out EPE at least halves, here in 40 of its 150 steps (6.57 -> 2.58 px
    measured; 2.39 in 60) with one checkpoint; the steps are most of this test's time."""
    config = smoke.get_config()
    config.num_steps = config.checkpoint_every = 40
    with optimized_compilation():
        summary = training.train_and_evaluate(config, tmp_path / "smoke")
    assert summary["steps"] == 40
    assert summary["epe_after"] <= 0.5 * summary["epe_before"], summary
    assert json.loads((tmp_path / "smoke" / "config.json").read_text())["model"] == "selective_raft"


@pytest.mark.parametrize(
    "name, steps, crop_raft, crop_igev",
    [
        ("sceneflow", 200_000, (320, 720), (320, 736)),
        ("kitti", 50_000, (320, 720), (320, 736)),
        ("eth3d_stage1", 300_000, (384, 512), (384, 512)),
        ("eth3d_stage2", 90_000, (320, 720), (320, 736)),
        ("middlebury_stage1", 200_000, (384, 512), (384, 512)),
        ("middlebury_stage2", 100_000, (384, 768), (384, 768)),
    ],
)
def test_paper_recipes_build_for_both_models(name, steps, crop_raft, crop_igev):
    import importlib

    from selective_jax.models.registry import get_model_spec

    module = importlib.import_module(f"configs.{name}")
    assert "python train.py --config configs/" in module.__doc__
    for model, crop in (("selective_raft", crop_raft), ("selective_igev", crop_igev)):
        config = module.get_config(model)
        assert (config.num_steps, tuple(config.data.crop_size), config.batch_size) == (steps, crop, 8)
        assert (config.lr, config.weight_decay, config.train_iters) == (2e-4, 1e-5, 22)
        model_config = training.model_config_from(get_model_spec(model), config)
        if model == "selective_igev":
            assert model_config.max_disp == (768 if name == "middlebury_stage2" else 192)


def test_a_zero_length_warm_up_is_refused():
    """PyTorch's OneCycleLR divides by zero when pct_start * total_steps == 1; the rate
    would be NaN at step 0 and the first step would write NaN parameters."""
    with pytest.raises(ConfigError, match="zero-length warm-up"):
        training.onecycle_schedule(1e-3, 100)
