"""Numerical parity with the official PyTorch code, on reference fixtures.

A fixture is a ``.json`` (meta, the official ``state_dict`` manifest) and an ``.npz``
beside it (inputs and the official outputs), in the format documented in the
project's ``tests/fixtures/README.md``; how each model's outputs line up with it is in
:mod:`selective_jax.models.official`. The harness builds the fixture's parameters by
its seeded rule, loads them through the checkpoint converter, runs the eval forward
and one training step, and compares every array the port produces::

    python -m selective_jax.parity tests/fixtures/selective_raft.json

It prints one row per array (max abs error, tolerance, pass) and exits 1 if any row
fails. Outputs are converted to the official layout and sign before comparison.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from selective_jax.convert import convert_state_dict, flax_target_for
from selective_jax.inference import Forward
from selective_jax.models.registry import ModelSpec, get_model_spec
from selective_jax.training.loss import valid_mask

FORWARD_TOL = 2e-4  # of max(1, max|ref|)
INFERENCE_FORWARD_ROW = "disp_up (inference.Forward)"  # the row beside the fixture's arrays
LOSS_RTOL = 1e-4
GRAD_NORM_RTOL = 1e-3
GRAD_TOL = 2e-2  # of max|ref|
# DLNR's gate terms reach +-350, so its bounded recurrent states carry more float32
# rounding (the fixture README's tolerances): absolute bounds by array-name prefix.
STATE_TOLERANCES = {"dlnr": (("net", 1e-3), ("cell", 5e-3), ("hidden", 5e-3))}


@dataclasses.dataclass(frozen=True)
class Fixture:
    meta: dict
    manifest: list
    arrays: Mapping[str, np.ndarray]

    @classmethod
    def load(cls, json_path: str | Path) -> "Fixture":
        json_path = Path(json_path)
        npz_path = json_path.with_suffix(".npz")
        if not json_path.exists() or not npz_path.exists():
            raise FileNotFoundError(f"a fixture needs {json_path} and {npz_path}")
        document = json.loads(json_path.read_text())
        with np.load(npz_path) as npz:
            arrays = {k: npz[k] for k in npz.files}
        return cls(document["meta"], document["manifest"], arrays)


def fixture_state_dict(manifest: list, seed: int, gains: Mapping[str, float] | None = None) -> dict[str, np.ndarray]:
    """The fixture's parameters, drawn in manifest order by the reference rule, then
    scaled by ``gains`` (the fixture's ``meta.param_gain``, DLNR only) in float32."""
    rng = np.random.default_rng(seed)
    state: dict[str, np.ndarray] = {}
    for key, shape, dtype, alias_of in manifest:
        shape = tuple(shape)
        if alias_of is not None:
            value = state[alias_of]
        elif not dtype.startswith("float"):
            value = np.zeros(shape, np.int64)
        elif key.endswith("running_mean"):
            value = 0.1 * rng.standard_normal(shape)
        elif key.endswith("running_var"):
            value = rng.uniform(0.5, 1.5, shape)
        elif len(shape) >= 2:
            value = rng.standard_normal(shape) * np.sqrt(2 / np.prod(shape[1:]))
        elif key.endswith("weight"):
            value = 1 + 0.1 * rng.standard_normal(shape)
        else:
            value = 0.1 * rng.standard_normal(shape)
        state[key] = value if value.dtype == np.int64 else value.astype(np.float32)
    for key, gain in (gains or {}).items():
        state[key] = state[key] * np.float32(gain)
    return state


@dataclasses.dataclass(frozen=True)
class Row:
    name: str
    error: float
    tolerance: float
    kind: str

    @property
    def passed(self) -> bool:
        return bool(np.isfinite(self.error) and self.error <= self.tolerance)


def _forward_row(name: str, port: np.ndarray, ref: np.ndarray, model: str) -> Row:
    if port.shape != ref.shape:
        return Row(f"{name} (shape {port.shape} vs {ref.shape})", float("inf"), 0.0, "forward")
    error = float(np.max(np.abs(port.astype(np.float64) - ref)))
    tolerance = FORWARD_TOL * max(1.0, float(np.max(np.abs(ref))))
    for prefix, absolute in STATE_TOLERANCES.get(model, ()):
        if name.startswith(prefix):
            tolerance = absolute
    return Row(name, error, tolerance, "forward")


def _inference_forward_row(spec: ModelSpec, config, variables, arrays: Mapping[str, np.ndarray], iters: int) -> Row:
    """Every iteration's disparity as :class:`~selective_jax.inference.Forward` computes it
    (its own program: the context's gate convs hoisted, XLA's compiler options) against
    ``disp_up`` (in the official sign); where the last count is refined (DLNR), the
    iterations before it."""
    forward = Forward(spec, config, range(1, iters + 1))
    disparity = forward(variables, arrays["image1"][None].astype(np.float32), arrays["image2"][None].astype(np.float32)).disparity[:, 0]
    adapter = spec.parity_adapter
    compared = iters - 1 if adapter.refinement is not None else iters
    official = adapter.disparity_sign * disparity[:compared]
    return _forward_row(INFERENCE_FORWARD_ROW, official, arrays["disp_up"][:compared], spec.name)


def _grad_rows(prefix: str, arrays: Mapping[str, np.ndarray], grads, spec: ModelSpec) -> list[Row]:
    """Rows for the fixture's ``<prefix><official key>`` gradients."""
    flat_grads = traverse_util.flatten_dict(grads)
    rows = []
    for name in sorted(k for k in arrays if k.startswith(prefix)):
        ref = arrays[name]
        target = flax_target_for(spec, name[len(prefix):], ref.ndim)
        grad = flat_grads.get(target.path) if target is not None else None
        if grad is None:
            rows.append(Row(f"{name} (no such parameter)", float("inf"), 0.0, "grad"))
            continue
        value = target.to_torch(np.asarray(grad))
        error = float(np.max(np.abs(value - ref))) if value.shape == ref.shape else float("inf")
        rows.append(Row(name, error, GRAD_TOL * float(np.max(np.abs(ref))), "grad"))
    return rows


def run_parity(fixture: Fixture, dtype: str = "float32", train: bool = True) -> list[Row]:
    """Every comparison the fixture allows, as table rows.

    ``dtype="float64"`` (needs ``jax_enable_x64``) runs the port in double precision:
    its distance to the official float32 outputs should then equal the official
    code's own float32-vs-float64 distance, which the fixture records.
    ``train=False`` skips the training step.
    """
    meta = fixture.meta
    spec: ModelSpec = get_model_spec(meta["model"])
    adapter = spec.parity_adapter
    config = spec.config_from_official(meta["arch"], dtype=dtype)
    real = jnp.float64 if dtype == "float64" else jnp.float32
    model = spec.build(config)
    state_dict = fixture_state_dict(fixture.manifest, meta["seed"], meta.get("param_gain"))
    variables = convert_state_dict(state_dict, spec, config)
    variables = jax.tree_util.tree_map(lambda a: jnp.asarray(a, real), variables)
    arrays = fixture.arrays
    image1 = jnp.asarray(arrays["image1"][None], real)
    image2 = jnp.asarray(arrays["image2"][None], real)

    rows = []
    port = adapter.forward(model, variables, image1, image2, meta["iters"])
    for name, value in port.items():
        if name in arrays:
            rows.append(_forward_row(name, value, arrays[name], spec.name))
    if dtype == "float32" and "disp_up" in arrays:
        rows.append(_inference_forward_row(spec, config, variables, arrays, meta["iters"]))
    if adapter.refinement is not None and "refine_in" in arrays:
        refine_in = jnp.asarray(arrays["refine_in"][None], real)
        refine_out = jax.jit(adapter.refinement, static_argnums=0)(model, variables, refine_in, image1, image2)
        rows.append(_forward_row("refine_out", np.asarray(refine_out)[0], arrays["refine_out"], spec.name))
    if not train:
        return rows

    params = variables["params"]
    others = {k: v for k, v in variables.items() if k != "params"}
    batch = {
        "image1": image1,
        "image2": image2,
        "disp": jnp.asarray(arrays["disp_gt"][None]),
        "valid": jnp.asarray(arrays["valid_gt"][None]),
    }
    # One compiled program, the batch as constants (dispatched op by op, DLNR's took minutes).
    # XLA's default convolutions here: IGEV-Stereo's feature-network gradient, fragile in
    # float32 (official._igev_train_loss), lands 2.8x its tolerance with the Eigen ones.
    loss, grads = jax.jit(lambda params: jax.value_and_grad(adapter.train_loss, argnums=1)(
        model, params, others, batch, meta["train_iters"], spec.loss_max_disp(config)
    ))(params)
    ref_loss = float(arrays["train_loss"])
    rows.append(Row("train_loss", abs(float(loss) - ref_loss), LOSS_RTOL * abs(ref_loss), "train"))
    # On the host: op by op on the device, each leaf's shape compiled its own ops (DLNR's 645
    # leaves: 8.5 of its parity run's 125 s).
    grads = jax.device_get(grads)
    grad_norm = float(np.sqrt(sum(np.sum(np.square(g, dtype=np.float64)) for g in jax.tree_util.tree_leaves(grads))))
    ref_norm = float(arrays["train_grad_norm"])
    rows.append(Row("train_grad_norm", abs(grad_norm - ref_norm), GRAD_NORM_RTOL * ref_norm, "train"))

    rows += _grad_rows("grad/", arrays, grads, spec)
    if adapter.refinement is not None and "refine_train_loss" in arrays:
        rows += _refinement_train_rows(adapter, model, params, others, batch, spec, config, arrays)
    return rows


def _refinement_train_rows(adapter, model, params, others, batch, spec: ModelSpec, config, arrays) -> list[Row]:
    """DLNR's refinement trained alone on ``-disp_gt``: the mean |error| over the loss's
    valid pixels, and its gradients."""
    mask = valid_mask(batch["disp"], batch["valid"], spec.loss_max_disp(config))

    def loss_fn(params):
        refined = adapter.refinement(model, {"params": params, **others}, -batch["disp"], batch["image1"], batch["image2"])
        return jnp.sum(jnp.where(mask, jnp.abs(refined + batch["disp"]), 0.0)) / jnp.sum(mask)

    loss, grads = jax.jit(jax.value_and_grad(loss_fn))(params)
    ref_loss = float(arrays["refine_train_loss"])
    rows = [Row("refine_train_loss", abs(float(loss) - ref_loss), LOSS_RTOL * abs(ref_loss), "train")]
    return rows + _grad_rows("refine_grad/", arrays, grads, spec)


def format_table(rows: list[Row], official_noise: Mapping[str, float] | None = None) -> str:
    """The parity table; ``official_noise`` (the fixture's float32-vs-float64 distances)
    adds a column that shows how far the official code is from itself."""
    official_noise = official_noise or {}
    width = max(len(r.name) for r in rows)
    lines = [f"{'array':<{width}}  {'max abs error':>13}  {'tolerance':>10}  {'official f32-f64':>16}  pass"]
    for r in rows:
        noise = official_noise.get(r.name)
        noise_text = f"{noise:16.3e}" if noise is not None else f"{'':16}"
        lines.append(
            f"{r.name:<{width}}  {r.error:13.3e}  {r.tolerance:10.3e}  {noise_text}  {'yes' if r.passed else 'NO'}"
        )
    failed = sum(not r.passed for r in rows)
    lines.append(f"{len(rows) - failed} passed, {failed} failed")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m selective_jax.parity",
        description="Compare the port with the official code's outputs on a reference fixture.",
    )
    parser.add_argument("fixture", help="the fixture's .json (its .npz lies beside it)")
    parser.add_argument(
        "--float64",
        action="store_true",
        help="run the eval forward in float64 and compare with the official float32 outputs",
    )
    args = parser.parse_args(argv)
    jax.config.update("jax_default_matmul_precision", "highest")
    if args.float64:
        jax.config.update("jax_enable_x64", True)
    fixture = Fixture.load(args.fixture)
    rows = run_parity(fixture, "float64" if args.float64 else "float32", train=not args.float64)
    print(format_table(rows, fixture.meta.get("float32_vs_float64_max_abs")))
    return 0 if all(r.passed for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
