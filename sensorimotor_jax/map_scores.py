"""Scores of a map of the visual field against the true RF centres.

:func:`procrustes_disparity` (as ``scipy.spatial.procrustes``) and :func:`procrustes_align`,
:func:`affine_disparity`, and :func:`d_metric` / :func:`d_topo` (Laflaquiere & Garcia Ortiz,
NeurIPS 2019). The maps themselves are :mod:`sensorimotor_jax.map_structure` and
:mod:`sensorimotor_jax.map_continuity`. Small dense linear algebra on the host (NumPy, float64).
"""

from __future__ import annotations

import numpy as np

__all__ = ["affine_disparity", "d_metric", "d_topo", "procrustes_align", "procrustes_disparity"]


# --------------------------------------------------------------------------- input checks
def _check_points(x, name: str) -> np.ndarray:
    """(n, k) finite float64 copy of ``x``; ValueError otherwise."""
    try:
        kind = np.asarray(x).dtype.kind
        if kind not in "iufO":  # complex would lose its imaginary part, bool and text are no coordinates
            raise TypeError(kind)
        arr = np.array(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be an (n, k) array of numbers; got {type(x).__name__}.") from err
    if arr.ndim != 2 or arr.shape[0] < 2 or arr.shape[1] < 1:
        raise ValueError(f"{name} must be an (n, k) array with n >= 2 points; got shape {arr.shape}.")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} holds NaN or infinite values; pass finite coordinates.")
    return _unit_scale(arr)


_SCALE_WINDOW = (2.0**-32, 2.0**32)


def _unit_scale(x: np.ndarray) -> np.ndarray:
    """``x`` as is when its largest |value| lies in [2^-32, 2^32], else times the power of two
    that brings it into [0.5, 1) (exact).

    Every score here is invariant to a scale of either argument. Past that window, squares
    would overflow or underflow (from about 1e150 or 1e-150) and a least-squares design
    [x, 1] would lose x's columns to the rank cut-off (from about 1e13 or 1e-13); inside it,
    the scores are computed from the input itself, as before.
    """
    top = float(np.max(np.abs(x)))
    if top == 0.0 or _SCALE_WINDOW[0] <= top <= _SCALE_WINDOW[1]:
        return x
    return np.ldexp(x, -int(np.frexp(top)[1]))


def _check_pair(true, estimate, same_width: bool) -> tuple[np.ndarray, np.ndarray]:
    t = _check_points(true, "true")
    e = _check_points(estimate, "estimate")
    if t.shape[0] != e.shape[0] or (same_width and t.shape != e.shape):
        want = f"shape {t.shape}" if same_width else f"{t.shape[0]} rows"
        raise ValueError(f"estimate has shape {e.shape}; expected {want} (one row per point of true).")
    return t, e


def _standardise(x: np.ndarray, name: str) -> np.ndarray:
    """Centred, with unit Frobenius norm (as scipy.spatial.procrustes); ValueError if all points coincide."""
    c = x - x.mean(axis=0)
    norm = np.linalg.norm(c)
    if not norm > 0 or not np.any(x != x[0]):  # equal rows leave the mean's rounding in c
        raise ValueError(f"{name} must contain more than one distinct point.")
    return c / norm


def _pdist(x: np.ndarray) -> np.ndarray:
    """Euclidean distances of the pairs i < j, in the order of np.triu_indices (as scipy's pdist)."""
    i, j = np.triu_indices(len(x), 1)
    return np.sqrt(np.sum((x[i] - x[j]) ** 2, axis=1))


# --------------------------------------------------------------------------- scores
def procrustes_disparity(true, estimate) -> float:
    """Procrustes disparity between two configurations, as ``scipy.spatial.procrustes`` defines it.

    Both are centred and scaled to unit Frobenius norm; ``estimate`` is then rotated (or
    reflected) and scaled to fit ``true`` best, and the disparity is the sum of squared
    differences left: ``1 - (sum of the singular values of true^T estimate)^2`` for the
    standardised matrices. It is symmetric, in [0, 1], and 0 exactly when ``estimate`` is a
    similarity transform (translation, rotation, reflection, scale) of ``true``.

    Args:
      true: (n, k) reference points (n >= 2, not all equal).
      estimate: (n, k) points, row i matched to row i of ``true``.

    Returns:
      The disparity (float).
    """
    a, fitted = procrustes_align(true, estimate)
    return float(np.sum((a - fitted) ** 2))


def procrustes_align(true, estimate) -> tuple[np.ndarray, np.ndarray]:
    """``true`` standardised (centred, unit Frobenius norm) and ``estimate`` fitted onto it by
    the best similarity transform, as in :func:`procrustes_disparity` (e.g. to draw a map over
    the layout).

    Returns:
      ((n, k), (n, k)) float64: the standardised ``true`` and the fitted ``estimate``.
    """
    t, e = _check_pair(true, estimate, same_width=True)
    a, b = _standardise(t, "true"), _standardise(e, "estimate")
    u, s, vt = np.linalg.svd(a.T @ b)
    return a, b @ (u @ vt).T * s.sum()


def affine_disparity(true, estimate) -> float:
    """Disparity after the best affine map: the share of ``true``'s spread no affine image of ``estimate`` explains.

    ``true`` is standardised as in :func:`procrustes_disparity`; ``[estimate, 1]`` is fitted to
    it by least squares and the residual sum of squares is returned (``1 - R^2``). It is at
    most :func:`procrustes_disparity`, and 0 when ``estimate`` is any affine image of ``true``
    of full rank; :func:`structure_map` determines positions up to such a map (see there).

    Args:
      true: (n, k) reference points (not all equal).
      estimate: (n, m) points, row i matched to row i of ``true``.

    Returns:
      The disparity (float in [0, 1]).
    """
    t, e = _check_pair(true, estimate, same_width=False)
    a = _standardise(t, "true")
    design = np.concatenate([e - e.mean(axis=0), np.ones((len(e), 1))], axis=1)
    coef = np.linalg.lstsq(design, a, rcond=None)[0]
    return float(np.sum((a - design @ coef) ** 2))


def _affine_projection(target: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """The least-squares affine image of ``origin`` in ``target``'s space (a linear regression with intercept)."""
    design = np.concatenate([origin, np.ones((len(origin), 1))], axis=1)
    return design @ np.linalg.lstsq(design, target, rcond=None)[0]


def d_metric(true, representation) -> float:
    """Metric dissimilarity D_metric between the true positions and a representation of them.

    Laflaquiere & Garcia Ortiz, "Unsupervised Emergence of Egocentric Spatial Structure from
    Sensorimotor Prediction", NeurIPS 2019, as computed by the authors' code
    (github.com/alaflaquiere/learn-spatial-structure, ``Networks.py``,
    ``compute_weighted_affine_errors_in_P`` with weight 0, the curve the paper's figures label
    D_metric)::

        p~ = the least-squares affine projection of the representation h into P
        D_metric = mean_{i<j} | |p~_i - p~_j| - |p_i - p_j| | / max_{k<l} |p_k - p_l|

    0 when the representation is an affine image of the positions; invariant to any affine
    map of the representation. (The mean runs over the unordered pairs i < j, as scipy's
    ``pdist`` there; a mean over all N^2 ordered pairs would be (N - 1) / N times this.)

    Args:
      true: (n, k) true positions p (not all equal).
      representation: (n, m) representation h, row i for point i.

    Returns:
      D_metric (float >= 0).
    """
    p, h = _check_pair(true, representation, same_width=False)
    d_p = _pdist(p)
    if not d_p.max() > 0:
        raise ValueError("true must contain more than one distinct point.")
    d_fit = _pdist(_affine_projection(p, h))
    return float(np.mean(np.abs(d_fit - d_p)) / d_p.max())


def d_topo(true, representation, *, alpha: float = 50.0) -> float:
    """Topological dissimilarity D_topo between the true positions and a representation of them.

    Laflaquiere & Garcia Ortiz, NeurIPS 2019, as computed by the authors' code
    (github.com/alaflaquiere/learn-spatial-structure, ``Networks.py``,
    ``compute_topology_error_in_H`` with weight 50, the curve the paper's figures label
    D_topo)::

        D_topo = mean_{i<j} (|h_i - h_j| / max_{k<l} |h_k - h_l|) * exp(-alpha |p_i - p_j| / max_{k<l} |p_k - p_l|)

    Small when points close in P are close in the representation; invariant to a similarity
    of the representation (not to every affine map). It is not 0 for a perfect map: for
    ``representation = true`` it is ``mean(r exp(-alpha r))`` with ``r`` the normalised true
    distances.

    Args:
      true: (n, k) true positions p (not all equal).
      representation: (n, m) representation h (not all equal).
      alpha: the weight's decay (50 in the paper).

    Returns:
      D_topo (float >= 0).
    """
    p, h = _check_pair(true, representation, same_width=False)
    if not np.isfinite(alpha) or alpha < 0:
        raise ValueError(f"alpha must be a finite number >= 0; got {alpha!r}.")
    d_p, d_h = _pdist(p), _pdist(h)
    if not d_p.max() > 0 or not d_h.max() > 0:
        raise ValueError("true and representation must each contain more than one distinct point.")
    return float(np.mean(d_h / d_h.max() * np.exp(-alpha * d_p / d_p.max())))

