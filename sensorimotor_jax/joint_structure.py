"""The structure from the whole layout: every coupled RF predicted from the structure map, with its confidence.

A rule that scores one block (q, a, b) at a time misses a coupling whose own block is too
weak to show it. The structure map (:func:`~sensorimotor_jax.map_structure.structure_map`)
is fitted to all the couplings at once, so it predicts those too: under saccade q the
content of RF a lands at ``pos[a] + v_q``, on the RF found there, or on none.

**Assumption:** the RFs lie in a plane and each saccade shifts the view by one vector (the
same for every RF). No grid, ring order or RF size is assumed. Where that fails (the
saccades are not translations, or there is no signal) the fit explains few of the couplings
the data show, and :func:`joint_structure` says so with its consistency score and predicts
nothing. Small dense arrays on the host (NumPy, float64).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sensorimotor_jax._checks import is_real
from sensorimotor_jax.statistics import benjamini_yekutieli

__all__ = ["JointStructure", "strongest_couplings", "predict_targets", "joint_structure"]

MIN_CONSISTENCY = 0.5  # below it the translation model is rejected and nothing is predicted
TOLERANCE = 0.5  # a predicted position hits an RF within this many median nearest-neighbour spacings


class JointStructure(NamedTuple):
    """The joint rule's predictions (see :func:`joint_structure`); Q saccades, A RFs."""

    target: np.ndarray  # (Q, A) int64: the RF predicted to receive RF a's content under saccade q; -1: none
    residual: np.ndarray  # (Q, A) float64: |pos[a] + v_q - pos[target]| in spacings; NaN where no RF is near
    support: np.ndarray  # (Q, A) int64: fewest agreeing couplings fixing pos[a], pos[target] and v_q; 0: none
    confidence: np.ndarray  # (Q, A) float64 in [0, 1]; 0 where nothing is predicted
    consistency: float  # the weighted share of the data's couplings the fit reproduces, in [0, 1] (0: none given)
    accepted: bool  # consistency >= min_consistency (else target -1, residual NaN, support and confidence 0)


def strongest_couplings(stats, *, alpha: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """The couplings the data show: the argmax-z (q, a, b) of every (q, a) whose block is significant.

    The same couplings as :func:`~sensorimotor_jax.metrics.coupling_metrics`' ``coupling_strongest``
    (Benjamini-Yekutieli at false discovery rate ``alpha`` over the blocks with ``dof > 0``),
    for statistics in memory.

    Args:
      stats: a :class:`~sensorimotor_jax.statistics.BlockStatistics` ((Q, A, A) fields ``z``,
        ``p_value`` and ``dof``).
      alpha: in (0, 1).

    Returns:
      ``(couplings, weights)``: (K, 3) int64 rows (q, a, b) sorted, and (K,) float64 z clipped at 0.
    """
    z = np.asarray(stats.z, np.float64)
    if z.ndim != 3 or z.shape[1] != z.shape[2]:
        raise ValueError(f"stats.z must have shape (Q, A, A); got {z.shape}.")
    graph = np.asarray(benjamini_yekutieli(np.asarray(stats.p_value), alpha=alpha, tested=np.asarray(stats.dof) > 0))
    b = np.argmax(z, axis=2)
    q, a = np.nonzero(np.take_along_axis(graph, b[..., None], axis=2)[..., 0])
    return (np.stack([q, a, b[q, a]], axis=1).astype(np.int64).reshape(-1, 3),
            np.maximum(z[q, a, b[q, a]], 0.0))


def predict_targets(structure, *, tolerance: float = TOLERANCE) -> tuple[np.ndarray, np.ndarray]:
    """The RF at ``pos[a] + v_q`` for every (q, a), from the geometry of a structure map alone.

    Args:
      structure: a :class:`~sensorimotor_jax.map_structure.StructureMap` (A placed or unplaced
        RFs, Q saccade vectors, NaN where undetermined).
      tolerance: how close, in median nearest-neighbour spacings of the placed RFs, the
        predicted position must be to a placed RF (> 0).

    Returns:
      ``(target, residual)``: (Q, A) int64, the nearest placed RF or -1 (a unplaced, v_q
      undetermined, no placed RF within the tolerance or several); (Q, A) float64, its distance in
      spacings, NaN where -1.
    """
    if not (is_real(tolerance) and float(tolerance) > 0):
        raise ValueError(f"tolerance must be a number > 0 (in RF spacings); got {tolerance!r}.")
    pos = np.asarray(structure.positions, np.float64)
    vec = np.asarray(structure.saccade_vectors, np.float64)
    placed = np.asarray(structure.placed, bool)
    if pos.ndim != 2 or pos.shape[1] != 2 or vec.ndim != 2 or vec.shape[1] != 2 or placed.shape != pos.shape[:1]:
        raise ValueError(f"structure must hold (A, 2) positions, (Q, 2) saccade_vectors and (A,) placed; got "
                         f"{pos.shape}, {vec.shape} and {placed.shape}.")
    n_q, n_rf = len(vec), len(pos)
    target = np.full((n_q, n_rf), -1, np.int64)
    residual = np.full((n_q, n_rf), np.nan)
    sites = np.flatnonzero(placed)
    if len(sites) < 2:
        return target, residual
    gaps = np.linalg.norm(pos[sites, None] - pos[None, sites], axis=2)
    np.fill_diagonal(gaps, np.inf)
    spacing = float(np.median(gaps.min(axis=1)))
    if not spacing > 1e-9 * float(np.max(np.abs(pos[sites]))):  # RFs collapsed onto each other: no places to tell
        return target, residual
    q, a = np.nonzero(placed[None, :] & np.isfinite(vec).all(axis=1)[:, None])
    landing = pos[a] + vec[q]  # (n, 2)
    dist = np.linalg.norm(landing[:, None] - pos[None, sites], axis=2) / spacing
    best = np.argmin(dist, axis=1)
    near = dist[np.arange(len(q)), best]
    hit = (near <= float(tolerance)) & ((dist <= float(tolerance)).sum(axis=1) == 1)  # one RF there, not several
    target[q[hit], a[hit]] = sites[best[hit]]
    residual[q[hit], a[hit]] = near[hit]
    return target, residual


def joint_structure(structure, couplings, weights=None, *, min_consistency: float = MIN_CONSISTENCY,
                    tolerance: float = TOLERANCE) -> JointStructure:
    """The joint rule: each (q, a)'s coupled RF from the structure map, checked against the data's couplings.

    The consistency score is the weighted share of ``couplings`` (what the data show, e.g.
    the strongest coupling of every (q, a) that the coupling graph holds, weighted by its z)
    whose target is the map's prediction. Translations explain all of them but the (q, a)
    whose content leaves the retina; random one-to-one maps or no signal explain few. Below ``min_consistency``
    the translation model is rejected: nothing is predicted. A prediction's confidence is
    ``consistency * s / (s + 1) * (1 - residual / tolerance)``, with s its support: the fewest
    agreeing couplings that touch RF a, that touch the target RF, and of saccade q.

    Args:
      structure: the :class:`~sensorimotor_jax.map_structure.StructureMap` of the couplings.
      couplings: (K, 3) int rows (q, a, b) the data show (K may be 0: consistency 0).
      weights: (K,) finite weights >= 0 of the couplings (e.g. z clipped at 0); None: 1 each.
      min_consistency: in [0, 1]; 0 accepts any fit.
      tolerance: as in :func:`predict_targets`.

    Returns:
      :class:`JointStructure`.
    """
    if not (is_real(min_consistency) and 0.0 <= float(min_consistency) <= 1.0):
        raise ValueError(f"min_consistency must be in [0, 1]; got {min_consistency!r}.")
    target, residual = predict_targets(structure, tolerance=tolerance)
    n_q, n_rf = target.shape
    cp = np.asarray(couplings)
    cp = np.zeros((0, 3), np.int64) if cp.size == 0 else cp
    if cp.ndim != 2 or cp.shape[1] != 3 or cp.dtype.kind not in "iu":
        raise ValueError(f"couplings must be a (K, 3) integer array of (q, a, b) rows; got shape {cp.shape}, "
                         f"dtype {cp.dtype}.")
    cp = cp.astype(np.int64)
    if ((cp < 0) | (cp >= np.array([n_q, n_rf, n_rf]))).any():
        raise ValueError(f"couplings must have q < {n_q} saccades and a, b < {n_rf} RFs, as the structure map.")
    w = np.ones(len(cp)) if weights is None else np.asarray(weights, np.float64)
    if w.shape != (len(cp),) or not (np.isfinite(w).all() and (w >= 0).all()):
        raise ValueError(f"weights must be ({len(cp)},) finite and >= 0, one per coupling; got shape {w.shape}.")
    agree = target[cp[:, 0], cp[:, 1]] == cp[:, 2]
    total = float(w.sum())
    consistency = float(w[agree].sum()) / total if total > 0 else 0.0
    ok = cp[agree]
    by_rf = np.bincount(ok[:, 1], minlength=n_rf) + np.bincount(ok[:, 2], minlength=n_rf)
    by_q = np.bincount(ok[:, 0], minlength=n_q)
    q, a = np.nonzero(target >= 0)
    support = np.zeros((n_q, n_rf), np.int64)
    support[q, a] = np.minimum(np.minimum(by_rf[a], by_rf[target[q, a]]), by_q[q])
    confidence = np.zeros((n_q, n_rf))
    s = support[q, a]
    confidence[q, a] = consistency * s / (s + 1.0) * np.clip(1.0 - residual[q, a] / float(tolerance), 0.0, 1.0)
    accepted = consistency >= float(min_consistency) and total > 0
    if not accepted:
        target = np.full_like(target, -1)
        residual = np.full_like(residual, np.nan)
        confidence[:] = 0.0
        support[:] = 0
    return JointStructure(target, residual, support, confidence, consistency, bool(accepted))
