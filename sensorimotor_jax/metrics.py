"""Scalar summaries of a learned model against the ground truth of the layout."""

from __future__ import annotations

import numpy as np

from sensorimotor_jax.retina import RetinaLayout, coupled_targets
from sensorimotor_jax.search import SearchTrials

__all__ = ["structure_metrics", "search_metrics"]


def structure_metrics(mutual_information: np.ndarray, layout: RetinaLayout, saccades: np.ndarray) -> dict:
    """How well the MI matrices reveal which RF receives which RF's content.

    Args:
      mutual_information: (Q, A, A) normalised MI.
      layout: the retina.
      saccades: (Q, 2) content displacements.

    Returns:
      dict with ``structure_recovery`` (fraction of coupled (q, a) whose row argmax is
      b*), ``coupled_mi_mean`` (mean of mi[q, a, b*]), ``uncoupled_mi_mean`` (mean over
      every other (q, a, b)), and ``n_coupled``.
    """
    mi = np.asarray(mutual_information, np.float64)
    target = coupled_targets(layout, saccades)
    q, a = np.nonzero(target >= 0)
    b = target[q, a]
    coupled = np.zeros(mi.shape, bool)
    coupled[q, a, b] = True
    return {
        "structure_recovery": float(np.mean(np.argmax(mi[q, a], axis=1) == b)),
        "coupled_mi_mean": float(mi[coupled].mean()),
        "uncoupled_mi_mean": float(mi[~coupled].mean()),
        "n_coupled": int(len(q)),
    }


def search_metrics(trials: SearchTrials) -> dict:
    """Success rates of a batch of search trials.

    Returns:
      dict with ``search_success_rate``, ``search_success_rate_nontrivial`` (over trials
      whose target patch is not uniform; NaN-free: 0.0 when there are none) and
      ``uniform_target_fraction``.
    """
    success = np.asarray(trials.success)
    uniform = np.asarray(trials.uniform_target)
    nontrivial = ~uniform
    return {
        "search_success_rate": float(success.mean()),
        "search_success_rate_nontrivial": float(success[nontrivial].mean()) if nontrivial.any() else 0.0,
        "uniform_target_fraction": float(uniform.mean()),
        "search_trials": int(success.size),
    }
