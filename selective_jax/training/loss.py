"""The official sequence loss (paper Sec. 3.5, Eq. 7) and training metrics.

L = sum_i gamma^(N - i) |d_i - d_gt|_1 over valid pixels, with gamma = 0.9 adjusted to
0.9 ** (15 / (N - 1)) so that the weighting is the same for any iteration count.
Pixels count where ``valid >= 0.5`` and |d_gt| < max_disp; each term is the mean over
those pixels of the whole batch (pooled), as the official ``i_loss[valid].mean()``.
Selective-IGEV adds a smooth L1 term on its initial disparity; DLNR's refined
prediction, where its refinement fired, is one more prediction (N + 1 terms).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def valid_mask(disp_gt: jax.Array, valid: jax.Array, max_disp: float = 192.0) -> jax.Array:
    """Pixels supervised by the official loss: valid and |gt| below ``max_disp``."""
    return (valid >= 0.5) & (jnp.abs(disp_gt) < max_disp)


def _masked_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
    # An empty mask gives 0 rather than NaN, so a batch without valid pixels is harmless.
    return jnp.sum(jnp.where(mask, values, 0.0)) / jnp.maximum(jnp.sum(mask), 1)


def iteration_weights(n_predictions: int, gamma: float = 0.9) -> jax.Array:
    """gamma ** (15 / (N - 1)) raised to N - i - 1 for i = 0..N-1 (1.0 when N == 1)."""
    if n_predictions == 1:
        return jnp.ones((1,), jnp.float32)
    adjusted = gamma ** (15 / (n_predictions - 1))
    return jnp.asarray([adjusted ** (n_predictions - i - 1) for i in range(n_predictions)], jnp.float32)


def smooth_l1(x: jax.Array) -> jax.Array:
    """``F.smooth_l1_loss`` elementwise with beta = 1."""
    ax = jnp.abs(x)
    return jnp.where(ax < 1.0, 0.5 * ax * ax, ax - 0.5)


def sequence_loss(
    disp_preds: jax.Array,
    disp_gt: jax.Array,
    valid: jax.Array,
    *,
    init_disp: jax.Array | None = None,
    final_disp: jax.Array | None = None,
    refinement_fired: jax.Array | None = None,
    gamma: float = 0.9,
    max_disp: float = 192.0,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """disp_preds (N, B, H, W), disp_gt and valid (B, H, W), init_disp (B, H, W) or None.

    ``final_disp`` (B, H, W) with the boolean ``refinement_fired``: the official DLNR
    forward returns it as an N + 1-th prediction only where its refinement ran; the
    loss and the metrics are then those of the N + 1 predictions.

    Returns the loss and the official metrics of the last prediction: ``epe`` and the
    fractions of pixels with error under 1, 3 and 5 px.
    """
    if disp_preds.shape[1:] != disp_gt.shape or valid.shape != disp_gt.shape:
        raise ValueError(
            f"predictions {disp_preds.shape[1:]}, ground truth {disp_gt.shape} and valid "
            f"{valid.shape} must have the same (batch, height, width)"
        )
    mask = valid_mask(disp_gt, valid, max_disp)
    # At least float32 (bfloat16 predictions are upcast); float64 stays float64.
    loss_dtype = jnp.promote_types(disp_preds.dtype, jnp.float32)
    disp_preds = disp_preds.astype(loss_dtype)
    per_iteration = jax.vmap(lambda pred: _masked_mean(jnp.abs(pred - disp_gt), mask))(disp_preds)
    n = disp_preds.shape[0]
    loss = jnp.sum(iteration_weights(n, gamma) * per_iteration)
    last = disp_preds[-1]
    if final_disp is not None:
        final_disp = final_disp.astype(loss_dtype)
        with_final = jnp.append(per_iteration, _masked_mean(jnp.abs(final_disp - disp_gt), mask))
        loss = jnp.where(refinement_fired, jnp.sum(iteration_weights(n + 1, gamma) * with_final), loss)
        last = jnp.where(refinement_fired, final_disp, last)
    if init_disp is not None:
        loss = loss + _masked_mean(smooth_l1(init_disp.astype(loss_dtype) - disp_gt), mask)
    epe = jnp.abs(last - disp_gt)
    metrics = {
        "epe": _masked_mean(epe, mask),
        "1px": _masked_mean((epe < 1).astype(jnp.float32), mask),
        "3px": _masked_mean((epe < 3).astype(jnp.float32), mask),
        "5px": _masked_mean((epe < 5).astype(jnp.float32), mask),
    }
    return loss, metrics
