"""Evaluation metrics for DIPN (push prediction) and GN (grasp success). Jittable jax.numpy.

DIPN errors are on per-slot world deltas (dx_m, dy_m, dyaw_rad), averaged over active slots,
each reported next to the "nothing moves" baseline (a prediction of zero motion), which is the
number a push predictor has to beat.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mjx_clutter import geometry


def _masked_mean(x: jax.Array, m: jax.Array) -> jax.Array:
    m = m.astype(jnp.float32)
    return (x * m).sum() / jnp.maximum(m.sum(), 1.0)


def pose_errors(pred: jax.Array, target: jax.Array) -> tuple[jax.Array, jax.Array]:
    """[..., 3] deltas -> ([...] position error mm, [...] |yaw error| deg, wrapped)."""
    pos_mm = 1000.0 * jnp.linalg.norm(pred[..., :2] - target[..., :2], axis=-1)
    rot_deg = jnp.rad2deg(jnp.abs(geometry.wrap_angle(pred[..., 2] - target[..., 2])))
    return pos_mm, rot_deg


def moved_mask(target: jax.Array, active: jax.Array, moved_pos_mm: float = 5.0,
               moved_rot_deg: float = 5.0) -> jax.Array:
    """[..., O] bool: active slots whose true motion ``target`` [..., O, 3] exceeds moved_pos_mm or
    moved_rot_deg (the population of the ``moved_*`` metrics)."""
    true_pos, true_rot = pose_errors(jnp.zeros_like(target), target)
    return active & ((true_pos > moved_pos_mm) | (true_rot > moved_rot_deg))


def dipn_metrics(pred: jax.Array, target: jax.Array, active: jax.Array, *,
                 pos_tol_mm: float = 10.0, rot_tol_deg: float = 10.0,
                 moved_pos_mm: float = 5.0, moved_rot_deg: float = 5.0) -> dict[str, jax.Array]:
    """Push-prediction accuracy over active slots, and over the moved ones.

    pred, target: [..., O, 3] (dx_m, dy_m, dyaw_rad); active [..., O] bool. Keys (each also with a
    ``baseline_`` twin for the zero-motion prediction): ``pos_err_mm`` (mean position error),
    ``rot_err_deg`` (mean |yaw error|), ``within_pos`` (share within pos_tol_mm), ``within_rot``
    (share within rot_tol_deg), ``within_both`` (share within both), and ``moved_pos_err_mm``,
    ``moved_rot_err_deg``, ``moved_within_both``: the same over the *moved* objects, those whose
    true motion exceeds moved_pos_mm or moved_rot_deg (most objects of a push do not move, so the
    all-object shares flatter any predictor); plus ``num_objects`` and ``num_moved``.
    """
    moved = moved_mask(target, active, moved_pos_mm, moved_rot_deg)
    out = {}
    for prefix, p in (("", pred), ("baseline_", jnp.zeros_like(target))):
        pos, rot = pose_errors(p, target)
        both = (pos <= pos_tol_mm) & (rot <= rot_tol_deg)
        out[prefix + "pos_err_mm"] = _masked_mean(pos, active)
        out[prefix + "rot_err_deg"] = _masked_mean(rot, active)
        out[prefix + "within_pos"] = _masked_mean(pos <= pos_tol_mm, active)
        out[prefix + "within_rot"] = _masked_mean(rot <= rot_tol_deg, active)
        out[prefix + "within_both"] = _masked_mean(both, active)
        out[prefix + "moved_pos_err_mm"] = _masked_mean(pos, moved)
        out[prefix + "moved_rot_err_deg"] = _masked_mean(rot, moved)
        out[prefix + "moved_within_both"] = _masked_mean(both, moved)
    out["num_objects"] = active.astype(jnp.float32).sum()
    out["num_moved"] = moved.astype(jnp.float32).sum()
    return out


def binary_auc(scores: jax.Array, labels: jax.Array, valid: jax.Array | None = None) -> jax.Array:
    """ROC AUC (Mann-Whitney U, ties count 1/2) of [N] scores against [N] bool labels.

    NaN when there are no positives or no negatives among the valid entries. O(N log N).
    """
    scores = jnp.asarray(scores, jnp.float32).reshape(-1)
    labels = jnp.asarray(labels).astype(bool).reshape(-1)
    valid = jnp.ones_like(labels) if valid is None else jnp.asarray(valid).astype(bool).reshape(-1)
    pos = labels & valid
    neg = ~labels & valid
    # Sorted scores of the negatives only (others pushed to +inf, beyond any finite score).
    neg_sorted = jnp.sort(jnp.where(neg, scores, jnp.inf))
    less = jnp.searchsorted(neg_sorted, scores, side="left")   # negatives strictly below
    leq = jnp.searchsorted(neg_sorted, scores, side="right")   # negatives <= score
    n_neg = neg.sum()
    leq = jnp.minimum(leq, n_neg)
    wins = less + 0.5 * (leq - less)
    n_pos = pos.sum()
    u = jnp.where(pos, wins, 0.0).sum()
    return jnp.where((n_pos > 0) & (n_neg > 0), u / (n_pos * n_neg), jnp.nan)


def gn_metrics(scores: jax.Array, labels: jax.Array, *, threshold: float = 0.5,
               valid: jax.Array | None = None) -> dict[str, jax.Array]:
    """Grasp-success prediction quality on executed grasps.

    scores [N] (GN value at the executed grasp), labels [N] bool (grasp succeeded), valid [N].
    ``accuracy`` of (score > threshold) vs label, ``precision`` at the threshold (NaN if nothing
    is predicted positive), ``recall``, ``auc``, ``positive_rate`` of the labels, ``num``.
    """
    scores = jnp.asarray(scores, jnp.float32).reshape(-1)
    labels = jnp.asarray(labels).astype(bool).reshape(-1)
    valid = jnp.ones_like(labels) if valid is None else jnp.asarray(valid).astype(bool).reshape(-1)
    pred = scores > threshold
    tp = (pred & labels & valid).sum()
    fp = (pred & ~labels & valid).sum()
    npos = (labels & valid).sum()
    return {
        "accuracy": _masked_mean(pred == labels, valid),
        "precision": jnp.where(tp + fp > 0, tp / jnp.maximum(tp + fp, 1), jnp.nan),
        "recall": jnp.where(npos > 0, tp / jnp.maximum(npos, 1), jnp.nan),
        "auc": binary_auc(scores, labels, valid),
        "positive_rate": _masked_mean(labels, valid),
        "num": valid.sum(),
    }
