"""The map of the visual field from the sensor's structure: RF positions recovered from couplings alone.

A detected coupling ``(q, a, b)`` (RF a's content lands on RF b under saccade q) says
``pos[b] - pos[a] = v_q``, with the saccade vectors ``v_q`` unknown too. :func:`structure_map`
solves for positions and saccade vectors jointly, robustly to wrong couplings; no
environmental structure is needed and the layout is never read. :func:`argmax_couplings`
picks the couplings from a (Q, A, A) score and :func:`coupling_support` counts the commuting
squares that confirm each. Small dense linear algebra on the host (NumPy, float64). Its
scores against the true layout are :mod:`sensorimotor_jax.map_scores`'.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sensorimotor_jax._checks import check_memory, is_integer, is_real
from sensorimotor_jax.union_find import components

__all__ = ["StructureMap", "argmax_couplings", "coupling_support", "structure_map"]


# --------------------------------------------------------------------------- the structure map
class StructureMap(NamedTuple):
    """RF positions and saccade vectors solved from couplings (see :func:`structure_map`)."""

    positions: np.ndarray  # (A, 2) float64: mean 0 and identity covariance over the placed RFs; 0 where unplaced
    saccade_vectors: np.ndarray  # (Q, 2) float64, in the positions' frame; NaN where no inlier coupling fixes it
    inliers: np.ndarray  # (K,) bool: the couplings the final fit satisfies exactly
    placed: np.ndarray  # (A,) bool: RFs located by the inliers


def _check_couplings(couplings, n_rf, n_motors, weights) -> tuple[np.ndarray, np.ndarray, int, int]:
    for name, v in (("n_rf", n_rf), ("n_motors", n_motors)):
        if not isinstance(v, int | np.integer) or isinstance(v, bool | np.bool_) or v < 1:
            raise ValueError(f"{name} must be a positive integer; got {v!r}.")
    cp = np.asarray(couplings)
    # The dense per-(q, a) tables of coupling_support and the per-RF and per-saccade arrays of the fit.
    k = len(cp) if cp.ndim else 0
    check_memory(8 * (4 * int(n_motors) * int(n_rf) + 8 * k * int(n_motors)) + 256 * (int(n_rf) + int(n_motors)),
                 f"the coupling tables of n_rf = {n_rf} RFs, n_motors = {n_motors} saccades and {k} couplings",
                 "pass the retina's numbers of RFs and saccades")
    if cp.ndim != 2 or cp.shape[1] != 3:
        raise ValueError(f"couplings must be a (K, 3) integer array of (q, a, b) rows; got shape {cp.shape}.")
    if cp.size and (cp.dtype.kind not in "iu" and not (cp.dtype.kind == "f" and np.all(cp == np.round(cp)))):
        raise ValueError(f"couplings must hold integers (saccade, RF, RF); got dtype {cp.dtype}.")
    cp = cp.astype(np.int64)
    limits = np.array([n_motors, n_rf, n_rf])
    bad = (cp < 0) | (cp >= limits)
    if bad.any():
        k, col = (int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"couplings[{k}] = {cp[k].tolist()}: column {col} must be in [0, {limits[col]}) "
                         f"(q < n_motors = {n_motors}, a and b < n_rf = {n_rf}).")
    if weights is None:
        w = np.ones(len(cp))
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (len(cp),):
            raise ValueError(f"weights must have shape ({len(cp)},), one per coupling; got {w.shape}.")
        if not (np.isfinite(w).all() and (w >= 0).all()):
            raise ValueError("weights must be finite and >= 0 (e.g. the coupling's MI or z, clipped at 0).")
    return cp, w, int(n_rf), int(n_motors)


def argmax_couplings(score, *, min_score: float | None = None, slab: int | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The strongest coupling of every (q, a): ``b = argmax_b score[q, a, b]``, with its score as weight.

    Args:
      score: (Q, A, A) dependence of RF a's state before saccade q and RF b's after it (e.g. the
        normalised MI, or the z of :func:`~sensorimotor_jax.block_statistics`): an array, or
        anything with ``shape`` and ``[q0:q1]`` slices (a field of a streamed run's statistics).
      min_score: keep only the (q, a) whose best score exceeds it (a finite number; None: keep all).
      slab: saccades read at a time (None: all Q).

    Returns:
      ``(couplings, weights)``: (K, 3) int64 rows (q, a, b), and (K,) float64 scores clipped at 0,
      as :func:`structure_map` takes them.
    """
    if min_score is not None and not is_real(min_score):
        raise ValueError(f"min_score must be a finite number or None (keep all); got {min_score!r}.")
    if not hasattr(score, "shape"):
        score = np.asarray(score)
    shape = tuple(score.shape)
    if len(shape) != 3 or shape[1] != shape[2] or shape[1] < 1:
        raise ValueError(f"score must have shape (Q, A, A); got {shape}.")
    slab = max(shape[0], 1) if slab is None else max(1, int(slab))
    b, best = np.zeros(shape[:2], np.int64), np.zeros(shape[:2], np.float64)
    for q0 in range(0, shape[0], slab):
        s = np.asarray(score[q0 : q0 + slab], dtype=np.float64)
        if not np.isfinite(s).all():
            raise ValueError("score holds NaN or infinite values.")
        b[q0 : q0 + slab] = np.argmax(s, axis=2)
        best[q0 : q0 + slab] = np.take_along_axis(s, b[q0 : q0 + slab, :, None], axis=2)[..., 0]
    keep = np.ones(best.shape, bool) if min_score is None else best > min_score
    q, a = np.nonzero(keep)
    return np.stack([q, a, b[q, a]], axis=1).astype(np.int64), np.maximum(best[q, a], 0.0)


_SUPPORT_ROWS = 1 << 20


def coupling_support(couplings, n_rf: int, n_motors: int) -> np.ndarray:
    """For each coupling, how many other saccades close a commuting square with it.

    Saccades are translations of the content, so any two commute: if ``(q, a, b)`` is a true
    coupling and ``q'`` moves a to d and b to c, then q moves d to c. Coupling ``(q, a, b)``
    gains one support per saccade ``q' != q`` for which couplings ``(q', a, d)``, ``(q, d, c)``
    and ``(q', b, c)`` exist for some d and c. A wrong coupling closes such a square only by
    chance. Uses the coupling set alone (no positions, no weights).

    Args:
      couplings: (K, 3) int rows (q, a, b).
      n_rf, n_motors: A and Q.

    Returns:
      (K,) int64 support, in [0, Q - 1].
    """
    cp, _, n_rf, n_motors = _check_couplings(couplings, n_rf, n_motors, None)
    if len(cp) == 0:
        return np.zeros(0, np.int64)
    uniq = np.unique(cp, axis=0)  # sorted by (q, a, b)
    keys = (uniq[:, 0] * n_rf + uniq[:, 1]) * n_rf + uniq[:, 2]
    head = uniq[:, 0] * n_rf + uniq[:, 1]  # CSR over (q, a): targets of each (q, a)
    start = np.searchsorted(head, np.arange(n_motors * n_rf), side="left")
    stop = np.searchsorted(head, np.arange(n_motors * n_rf), side="right")

    def expand(rows, q, a):
        """Repeat each row once per target d of (q[r], a[r]); return (rows, d)."""
        s, e = start[q * n_rf + a], stop[q * n_rf + a]
        n = e - s
        rep = np.repeat(np.arange(len(rows)), n)
        offset = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        return rows[rep], uniq[np.repeat(s, n) + offset, 2]

    def support(first: int, last: int) -> np.ndarray:
        """The support of couplings first..last-1 (each coupling's squares are its own)."""
        k = np.repeat(np.arange(first, last), n_motors)
        qp = np.tile(np.arange(n_motors), last - first)
        keep = qp != cp[k, 0]
        rows = np.stack([k[keep], qp[keep]], axis=1)  # (coupling, q')
        rows, d = expand(rows, rows[:, 1], cp[rows[:, 0], 1])  # d in T_q'(a)
        rows = np.concatenate([rows, d[:, None]], axis=1)
        rows, c = expand(rows, cp[rows[:, 0], 0], rows[:, 2])  # c in T_q(d)
        q_, b_ = rows[:, 1], cp[rows[:, 0], 2]
        want = (q_ * n_rf + b_) * n_rf + c  # is c in T_q'(b)?
        pos = np.minimum(np.searchsorted(keys, want), len(keys) - 1)
        hit = keys[pos] == want
        closed = np.unique(rows[hit][:, :2], axis=0)  # distinct (coupling, q')
        return np.bincount(closed[:, 0] - first, minlength=last - first).astype(np.int64)

    def support_of_maps(first: int, last: int) -> np.ndarray:
        """:func:`support` when each (q, a) has at most one target: a table lookup per (coupling, q')."""
        q, a, b = cp[first:last].T
        d = target[:, a]  # (Q, k): T_q'(a)
        c = np.where(d >= 0, target[q[None, :], np.maximum(d, 0)], -1)  # T_q(d)
        closed = (c >= 0) & (target[:, b] == c)
        closed[q, np.arange(last - first)] = False  # q' != q
        return closed.sum(axis=0).astype(np.int64)

    if (stop - start).max() <= 1:  # argmax couplings, for one: each (q, a) maps to one RF or none
        target = np.full(n_motors * n_rf, -1, np.int64)
        target[head] = uniq[:, 2]
        target = target.reshape(n_motors, n_rf)
        support = support_of_maps
    # In blocks of about _SUPPORT_ROWS (coupling, q') rows: all K Q at once is gigabytes at 21 x 21.
    step = max(1, _SUPPORT_ROWS // n_motors)
    return np.concatenate([support(i, min(i + step, len(cp))) for i in range(0, len(cp), step)])


def _mutual_best(cp, w, n_rf, n_motors) -> np.ndarray:
    """(K,) bool: couplings of positive weight strictly heavier than every other of their (q, a) and of their (q, b).

    Under one saccade distinct RFs' contents land on distinct RFs, so of several couplings
    sharing a source (q, a) or a target (q, b) at most one is true (a 'hub' target that
    many RFs seem to feed, as a high-entropy RF under a biased MI, is the typical case).
    """
    best = w > 0
    for col in (1, 2):
        group = cp[:, 0] * n_rf + cp[:, col]
        top = np.full(n_motors * n_rf, -np.inf)
        np.maximum.at(top, group[w > 0], w[w > 0])
        ties = np.zeros(n_motors * n_rf, np.int64)
        np.add.at(ties, group[w > 0], (w[w > 0] == top[group[w > 0]]).astype(np.int64))
        best &= (w == top[group]) & (ties[group] == 1)
    return best


def _largest_component(a: np.ndarray, b: np.ndarray, n_rf: int) -> np.ndarray:
    """(A,) bool: the RFs of the largest connected component of the graph with edges a-b (empty: none).

    Of equal largest components, the one holding the smallest RF.
    """
    if len(a) == 0:
        return np.zeros(n_rf, bool)
    roots = components(n_rf, a, b)
    touched = np.zeros(n_rf, bool)
    touched[a] = touched[b] = True
    sizes = np.bincount(roots[touched], minlength=n_rf)
    return touched & (roots == np.argmax(sizes))


def _median_vectors(cp, w, p, use, v, n_motors):
    """v[q] = weighted per-coordinate median of p[b] - p[a] over the couplings ``use`` of q (others kept)."""
    v = v.copy()
    diff = p[cp[:, 2]] - p[cp[:, 1]]
    for q in range(n_motors):
        m = use & (cp[:, 0] == q) & (w > 0)
        if m.any():
            for dim in range(2):
                x, wx = diff[m, dim], w[m]
                order = np.argsort(x)
                cum = np.cumsum(wx[order])
                v[q, dim] = x[order][np.searchsorted(cum, 0.5 * cum[-1])]
    return v


def _spectral_fit(cp, w, members, n_motors):
    """Least-squares positions of the RFs ``members`` from couplings among them, v eliminated.

    Minimises sum_k w_k |p[b_k] - p[a_k] - v[q_k]|^2 over v (v_q = weighted mean of p[b] - p[a])
    and over p with p centred and p^T p = identity: the two lowest eigenvectors, orthogonal to
    the constant, of the reduced quadratic form.
    """
    idx = np.flatnonzero(members)
    remap = -np.ones(len(members), np.int64)
    remap[idx] = np.arange(len(idx))
    n, m = len(cp), len(idx)
    if 8 * n * (m + n_motors) <= _DENSE_FORM_BYTES:
        diff = np.zeros((n, m))
        np.add.at(diff, (np.arange(n), remap[cp[:, 2]]), 1.0)
        np.add.at(diff, (np.arange(n), remap[cp[:, 1]]), -1.0)
        group = np.zeros((n, n_motors))
        group[np.arange(n), cp[:, 0]] = 1.0
        mass = group.T @ w
        mean_map = (group.T @ (w[:, None] * diff)) / np.where(mass > 0, mass, 1.0)[:, None]  # (Q, m): v = mean_map @ p
        resid = diff - group @ mean_map
        form = resid.T @ (w[:, None] * resid)
    else:  # the same form from sums over the couplings, in O(m^2 + Q m) memory (not O(n (m + Q)))
        form = _reduced_form(remap[cp[:, 1]], remap[cp[:, 2]], cp[:, 0], w, m, n_motors)
    basis = np.linalg.qr(np.concatenate([np.ones((m, 1)), np.eye(m)[:, : m - 1]], axis=1))[0][:, 1:]
    _, vec = np.linalg.eigh(basis.T @ form @ basis)
    p = np.zeros((len(members), 2))
    p[idx] = basis @ vec[:, :2] * np.sqrt(m)
    return p


_DENSE_FORM_BYTES = 1 << 28  # above this, _spectral_fit's dense (n, m + Q) design is summed sparsely


def _reduced_form(a: np.ndarray, b: np.ndarray, q: np.ndarray, w: np.ndarray, m: int, n_motors: int) -> np.ndarray:
    """The (m, m) quadratic form of :func:`_spectral_fit` with each v_q eliminated, from sums.

    With d_k = e_b - e_a, S_q = sum_{k in q} w_k d_k and mass_q = sum_{k in q} w_k, the form
    sum_k w_k (d_k - S_q / mass_q)(d_k - S_q / mass_q)^T is D - sum_q S_q S_q^T / mass_q, where
    D = sum_k w_k d_k d_k^T is the couplings' weighted graph Laplacian. The same numbers as
    the dense products up to float rounding (their sums run in another order).
    """
    s = np.zeros((n_motors, m))
    np.add.at(s, (q, b), w)
    np.add.at(s, (q, a), -w)
    mass = np.bincount(q, w, n_motors)
    lap = np.zeros((m, m))
    np.add.at(lap, (a, a), w)
    np.add.at(lap, (b, b), w)
    np.add.at(lap, (a, b), -w)
    np.add.at(lap, (b, a), -w)
    return lap - s.T @ (s / np.where(mass > 0, mass, 1.0)[:, None])


def _frame_pair(v: np.ndarray, known: np.ndarray) -> tuple[int, int] | None:
    """The two known saccade vectors spanning the largest area (None if all are parallel)."""
    ids = np.flatnonzero(known)
    if len(ids) < 2:
        return None
    vv = v[ids]
    area = np.abs(vv[:, None, 0] * vv[None, :, 1] - vv[:, None, 1] * vv[None, :, 0])
    i, j = np.unravel_index(np.argmax(area), area.shape)
    if not area[i, j] > 1e-9 * np.max(np.sum(vv**2, axis=1)):
        return None
    return int(ids[i]), int(ids[j])


_MAX_REFITS = 300  # per trimmed fit, then the placement is kept; paper runs and every-saccade runs need one


def _trimmed_fit(cp, w, inl, v, n_rf, n_motors, eps, tau=np.inf):
    """Joint least squares of p and v on the couplings ``inl``, trimmed until they agree exactly.

    The affine frame is fixed by holding the two saccade vectors of largest area at their
    current values (the others and every position are free). While a residual exceeds ``eps``,
    the couplings of each saccade with the largest studentised residuals |e_k| / sqrt(1 - h_kk)
    (a tenth of them, at least one) are dropped, where those are at least half the largest of
    all or off by more than ``tau`` (h: the leverage; a coupling of leverage 1 is never
    dropped, its residual is 0).
    Dropped couplings that the final, exact fit satisfies are inliers again.

    Returns (p, v, inl), p defined on the RFs the inliers touch (0 elsewhere), v NaN where no
    inlier fixes it; None when no exact subset is found within ``_MAX_REFITS`` refits.
    """
    candidates, inl = inl, inl.copy()
    for _ in range(_MAX_REFITS):
        idx = np.flatnonzero(inl)
        known = np.zeros(n_motors, bool)
        known[cp[idx, 0]] = True
        pair = _frame_pair(v, known & np.isfinite(v).all(axis=1))
        if pair is None or len(idx) == 0:
            return None
        q0, q1 = pair
        free_q = np.flatnonzero(known & (np.arange(n_motors) != q0) & (np.arange(n_motors) != q1))
        rf = np.zeros(n_rf, bool)
        rf[cp[idx, 1]] = rf[cp[idx, 2]] = True
        rf_ids = np.flatnonzero(rf)
        col_rf = -np.ones(n_rf, np.int64)
        col_rf[rf_ids] = np.arange(len(rf_ids))
        col_q = -np.ones(n_motors, np.int64)
        col_q[free_q] = len(rf_ids) + np.arange(len(free_q))
        n, m = len(idx), len(rf_ids) + len(free_q)
        fixed = np.isin(cp[idx, 0], [q0, q1])
        # The design, sparse: each row is +1 at b, -1 at a and -1 at its saccade (unless fixed).
        cols = np.stack([col_rf[cp[idx, 2]], col_rf[cp[idx, 1]], np.where(fixed, 0, col_q[cp[idx, 0]])], axis=1)
        vals = np.stack([np.ones(n), -np.ones(n), np.where(fixed, 0.0, -1.0)], axis=1)
        rhs = np.zeros((n, 2))
        rhs[fixed] = v[cp[idx[fixed], 0]]
        sw = np.sqrt(w[idx])[:, None]
        a_w, b_w = vals * sw, rhs * sw
        gram = sum(np.bincount(cols[:, i] * m + cols[:, j], a_w[:, i] * a_w[:, j], m * m)
                   for i in range(3) for j in range(3)).reshape(m, m)
        pinv = _gram_pinv(gram, len(rf_ids))
        z = pinv @ _design_t(cols, a_w, b_w, m)
        err = _design(cols, a_w, z) - b_w  # weighted residuals
        plain = np.linalg.norm(err, axis=1) / sw[:, 0]
        if plain.max() <= eps:
            for _ in range(2):  # iterative refinement: the final solve to full precision
                z = z - pinv @ _design_t(cols, a_w, _design(cols, a_w, z) - b_w, m)
            break
        lev = sum(a_w[:, i] * a_w[:, j] * pinv[cols[:, i], cols[:, j]] for i in range(3) for j in range(3))
        stud = np.linalg.norm(err, axis=1) / np.sqrt(np.maximum(1.0 - lev, 1e-12))
        stud[lev > 1.0 - 1e-9] = 0.0
        # The worst tenth (at least one) of each saccade's couplings within a factor 2 of the
        # worst of all go at once: some tens of refits, not one per outlier (which would take
        # thousands at 11 x 11, past _MAX_REFITS), and never most of one saccade's, whose vector
        # the others then fix.
        q = cp[idx, 0]
        bad = (stud >= 0.5 * stud.max()) | (plain > tau)
        order = np.lexsort((-stud, q))  # by saccade, worst first
        rank = np.arange(n) - np.searchsorted(q[order], q[order])  # rank within its saccade
        quota = np.maximum(1, np.bincount(q, minlength=n_motors) // 10)
        drop = order[(rank < quota[q[order]]) & bad[order]]
        inl[idx[drop]] = False
    else:  # no exact subset within the budget: this round keeps its placement (see _consensus)
        return None
    p = np.zeros((n_rf, 2))
    p[rf_ids] = z[: len(rf_ids)]
    v_new = np.full((n_motors, 2), np.nan)
    v_new[[q0, q1]] = v[[q0, q1]]
    v_new[free_q] = z[len(rf_ids):]
    # A coupling dropped with a batch but agreeing with the exact fit comes back.
    fixed_by_fit = rf[cp[:, 1]] & rf[cp[:, 2]] & np.isfinite(v_new[cp[:, 0]]).all(axis=1)
    back = candidates & ~inl & fixed_by_fit
    back[back] = np.linalg.norm(p[cp[back, 2]] - p[cp[back, 1]] - v_new[cp[back, 0]], axis=1) <= eps
    return p, v_new, inl | back


def _gram_pinv(gram: np.ndarray, n_positions: int) -> np.ndarray:
    """A generalised inverse of the design's Gram matrix whose fit, residuals and leverages
    are the pseudo-inverse's.

    The design is rank-deficient by the translation of the positions. Holding the first
    position at 0 removes one column that the others span, so the range (and with it every
    residual and leverage) is the same; the rest is then positive definite when the
    couplings connect every position, and Cholesky inverts it. Otherwise (more null
    directions), the eigendecomposition does.
    """
    m = len(gram)
    if n_positions >= 1 and m > 1:
        try:
            chol = np.linalg.cholesky(gram[1:, 1:])
        except np.linalg.LinAlgError:
            chol = None
        pivots = None if chol is None else np.diag(chol) ** 2
        if pivots is not None and pivots.min() > 1e-10 * pivots.max():  # not singular in floating point
            inv = np.linalg.inv(chol)
            pinv = np.zeros_like(gram)
            pinv[1:, 1:] = inv.T @ inv
            return pinv
    evals, evecs = np.linalg.eigh(gram)
    keep = evals > max(evals[-1], 1e-300) * 1e-12
    return (evecs[:, keep] / evals[keep]) @ evecs[:, keep].T


def _design(cols, vals, z):
    """A @ z for the sparse (n, m) design of rows ``vals`` at ``cols`` (n, 3)."""
    return sum(vals[:, i, None] * z[cols[:, i]] for i in range(cols.shape[1]))


def _design_t(cols, vals, r, m: int):
    """A^T @ r, (m, 2), for the sparse design of :func:`_design` and residuals r (n, 2)."""
    return np.stack([sum(np.bincount(cols[:, i], vals[:, i] * r[:, d], m) for i in range(cols.shape[1]))
                     for d in range(r.shape[1])], axis=1)


def _incidence(cp, w, n_rf) -> list[np.ndarray]:
    """Per RF, the indices of its couplings of positive weight to another RF."""
    k = np.flatnonzero((w > 0) & (cp[:, 1] != cp[:, 2]))
    rf = np.concatenate([cp[k, 1], cp[k, 2]])
    idx = np.concatenate([k, k])
    order = np.argsort(rf, kind="stable")
    return np.split(idx[order], np.searchsorted(rf[order], np.arange(1, n_rf)))


def _candidates(cp, w, p, v, placed, x, touch):
    """Positions of RF x proposed by its couplings to the other placed RFs, with their weights."""
    k = touch[x]
    k = k[np.isfinite(v[cp[k, 0]]).all(axis=1)]
    out, inc = k[(cp[k, 1] == x) & placed[cp[k, 2]]], k[(cp[k, 2] == x) & placed[cp[k, 1]]]
    pos = np.concatenate([p[cp[out, 2]] - v[cp[out, 0]], p[cp[inc, 1]] + v[cp[inc, 0]]])
    return pos, np.concatenate([w[out], w[inc]])


def _best_site(pos, wc, p, occupied, tau):
    """Among the candidate positions, the cluster (within tau) of most weight, ties to a free site.

    Returns ((weight, free), site) or None if there are no candidates.
    """
    if len(pos) == 0:
        return None
    dx, dy = (pos[:, None, d] - pos[None, :, d] for d in range(2))
    close = dx * dx + dy * dy < tau * tau
    score = close.astype(np.float64) @ wc
    best = None
    tied = np.flatnonzero(score >= score.max() * (1 - 1e-12))
    # Ties of the same cluster give the same site: each distinct cluster once, at its first tie.
    rows = close[tied]
    if (rows == rows[0]).all():  # one cluster (the usual case): no sort of the rows
        tied = tied[:1]
    else:
        tied = tied[np.sort(np.unique(np.packbits(rows, axis=1), axis=0, return_index=True)[1])]
    for i in tied:
        site = pos[close[i]].mean(axis=0)
        free = not np.any(np.linalg.norm(p[occupied] - site, axis=1) < tau)
        key = (float(score[i]), free)
        if best is None or key > best[0]:
            best = (key, site)
    return best


def _place(cp, w, p, v, placed, tau, touch):
    """Greedily place unplaced RFs, best-supported first, at their candidates' consensus."""
    p, placed = p.copy(), placed.copy()
    sites = {int(x): _best_site(*_candidates(cp, w, p, v, placed, x, touch), p, placed, tau)
             for x in np.flatnonzero(~placed)}
    while True:
        ready = [(site[0], x) for x, site in sites.items() if site is not None]
        if not ready:
            return p, placed
        _, x = max(ready)
        p[x], placed[x] = sites.pop(x)[1], True
        # the new RF changes the candidates of its neighbours and the freedom of sites near it
        near = set(cp[touch[x], 1].tolist()) | set(cp[touch[x], 2].tolist())
        near |= {y for y, site in sites.items() if site is not None and np.linalg.norm(site[1] - p[x]) < tau}
        for y in near & sites.keys():
            sites[y] = _best_site(*_candidates(cp, w, p, v, placed, y, touch), p, placed, tau)


def _relocate(cp, w, p, v, placed, tau, touch, sweeps: int = 5):
    """Move placed RFs whose couplings agree better on another site (ties to a free site)."""
    p = p.copy()
    for _ in range(sweeps):
        moved = False
        for x in np.flatnonzero(placed):
            pos, wc = _candidates(cp, w, p, v, placed, x, touch)
            others = placed.copy()
            others[x] = False
            best = _best_site(pos, wc, p, others, tau)
            if best is None:
                continue
            here = (float((np.linalg.norm(pos - p[x], axis=1) < tau) @ wc),
                    not np.any(np.linalg.norm(p[others] - p[x], axis=1) < tau))
            gain = best[0][0] - here[0]
            if gain > 1e-12 * max(best[0][0], 1.0) or (gain >= -1e-12 * max(best[0][0], 1.0) and best[0][1]
                                                        and not here[1]):
                p[x] = best[1]
                moved = True
        if not moved:
            break
    return p


def _consensus(cp, w, use, p, placed, v, tau, eps, max_rounds):
    """Rounds of placing, relocating and trimmed refitting from a start; returns (p, v, inliers, placed)."""
    n_rf, n_motors = len(p), len(v)
    p, placed, v = p.copy(), placed.copy(), v.copy()
    touch = _incidence(cp, w, n_rf)
    inl = np.zeros(len(cp), bool)
    for _ in range(max_rounds):
        p, placed = _place(cp, w, p, v, placed, tau, touch)
        p = _relocate(cp, w, p, v, placed, tau, touch)
        ok = use & placed[cp[:, 1]] & placed[cp[:, 2]] & np.isfinite(v[cp[:, 0]]).all(axis=1)
        resid = np.full(len(cp), np.inf)
        resid[ok] = np.linalg.norm(p[cp[ok, 2]] - p[cp[ok, 1]] - v[cp[ok, 0]], axis=1)
        new = ok & (resid < tau)
        new &= _largest_component(cp[new, 1], cp[new, 2], n_rf)[cp[:, 1]]
        fit = _trimmed_fit(cp, w, new, v, n_rf, n_motors, eps, tau)
        if fit is None:
            break
        p, v_fit, new = fit
        members = _largest_component(cp[new, 1], cp[new, 2], n_rf)
        new &= members[cp[:, 1]]
        v = np.where(np.isfinite(v_fit), v_fit, v)
        v = _median_vectors(cp, w, p, members[cp[:, 1]] & members[cp[:, 2]] & ~np.isfinite(v_fit).all(axis=1)[cp[:, 0]],
                            v, n_motors)
        stable = np.array_equal(new, inl) and members.all()
        inl, placed = new, members
        if stable:
            break
    return p, v, inl, placed


def _planar(p, placed) -> bool:
    """At least 3 placed RFs, not all on one line."""
    if placed.sum() < 3:
        return False
    evals = np.linalg.eigvalsh(np.cov(p[placed].T, bias=True))
    return bool(evals[0] > 1e-9 * evals[1])


def structure_map(couplings, n_rf: int, n_motors: int, weights=None, *, max_rounds: int = 20) -> StructureMap:
    """RF positions and saccade vectors from detected couplings, robust to wrong couplings.

    Each coupling ``(q, a, b)`` says ``pos[b] - pos[a] = v_q``. With the ``v_q`` unknown the
    equations are linear and homogeneous in (pos, v), the same system for each coordinate. For
    a connected set of true couplings whose saccades span the plane (e.g. the retina's 8
    layer-1 saccades), any f with ``f[b] - f[a] = g_q`` on every coupling has ``f[a + v_q] -
    f[a]`` constant in a along two independent directions, so f is affine in the true
    position: the solutions are exactly ``pos = M p_true + t``, ``v = M v_true`` for any 2x2
    matrix M and translation t. **The couplings fix the layout only up to an affine map** (a
    sheared, stretched grid explains them as well as the true one; a singular M, a projection
    onto a line, explains them too and is refused). Translation is fixed by mean 0 and M by
    whitening: the positions returned have identity covariance. That is the true layout up to
    a similarity (what :func:`procrustes_disparity` allows) exactly when the true layout's
    covariance is isotropic, as for any square grid of RFs or any layout with a rotational
    symmetry of order >= 3; for other layouts score with :func:`affine_disparity`.

    Robust fit, using that true couplings agree exactly (content displacements are exact):

    1. Seeds: couplings with :func:`coupling_support` >= 1 (a commuting square with another
       saccade) that are the strict heaviest of their (q, a) and of their (q, b) (under one
       saccade distinct RFs' contents land on distinct RFs, so a target many RFs seem to feed
       is a hub of wrong couplings), on their largest connected component (fallbacks: the
       supported couplings, then all). Weighted least squares on them with v eliminated and
       positions whitened (a spectral solution), and ``v_q`` from weighted medians.
    2. From two starts, the seed positions and a single RF (the best-connected seed), rounds
       until the inlier set stops changing: unplaced RFs are placed greedily, best-supported
       first, where most coupling weight agrees (candidates ``p[b] - v_q`` and ``p[a] + v_q``
       within ``tau``: half the median saccade length, but under 3/4 of the shortest saccades,
       so that a coupling to a neighbour of its true target is not within it; ties go to a site
       no other RF occupies, as distinct RFs are assumed at distinct places); placed RFs move where more weight
       agrees; inliers are the couplings within ``tau`` on the largest connected component;
       p and v are refitted on them by least squares (two saccade vectors held to fix the
       frame), dropping the coupling of largest studentised residual until every inlier
       agrees to ``1e-6`` of the saccade length.
    3. The start whose inliers weigh most (among those placing RFs in 2-D) is whitened.

    Measured on the 7x7 retina's 8 saccades with random wrong targets and unit weights: with
    30% wrong, exact (disparity ~1e-30) in each of 94 of 100 draws where every RF kept two
    true couplings (the other 6 leave an RF with one true coupling, ambiguous from couplings
    alone: weights such as the MI then decide); on the argmax-z couplings of 10 x 2e4 saccades
    in squares (20% wrong: the (q, a) whose content leaves the retina) and in noise (40%
    wrong), exact. On those of 10 x 10^5 saccades in squares with every saccade, exact in one
    refit at 7 x 7, 9 x 9, 11 x 11 and 21 x 21 (0.2, 0.4, 1.3 and about 40 s).

    Args:
      couplings: (K, 3) int rows (q, a, b), e.g. from :func:`argmax_couplings` or a
        significance test; duplicates and self-couplings are allowed (the latter are outliers).
      n_rf, n_motors: A and Q.
      weights: (K,) confidences >= 0 (e.g. MI or z clipped at 0); 0 ignores a coupling. None: 1.
      max_rounds: rounds of step 2 per start (>= 1).

    Returns:
      :class:`StructureMap`. RFs no inlier locates are ``placed = False`` and sit at the origin.

    Raises:
      ValueError: for malformed couplings or weights, ``max_rounds < 1``, sizes whose tables exceed
        the memory, or couplings that fix no 2-D layout (fewer than 3 RFs, saccades all parallel,
        or RFs all on a line).
    """
    if not is_integer(max_rounds) or max_rounds < 1:
        raise ValueError(f"max_rounds must be an integer >= 1; got {max_rounds!r}.")
    cp, w, n_rf, n_motors = _check_couplings(couplings, n_rf, n_motors, weights)
    if len(cp) == 0:
        raise ValueError("need at least 2 couplings of positive weight to place RFs.")
    given, w_given = cp, w
    cp, inverse = np.unique(given, axis=0, return_inverse=True)  # a repeated coupling counts once, weights summed
    inverse = inverse.ravel()
    w = np.bincount(inverse, w_given, len(cp))
    use = w > 0
    if use.sum() < 2:
        raise ValueError("need at least 2 couplings of positive weight to place RFs.")
    supported = np.zeros(len(cp), bool)
    supported[use] = coupling_support(cp[use], n_rf, n_motors) >= 1
    for seed in (supported & _mutual_best(cp, w, n_rf, n_motors), supported, use):
        members = _largest_component(cp[seed, 1], cp[seed, 2], n_rf)
        if members.sum() >= 3:
            break
    else:
        raise ValueError("the couplings connect fewer than 3 RFs: no 2-D layout to recover.")
    seed &= members[cp[:, 1]] & members[cp[:, 2]]
    p = _spectral_fit(cp[seed], w[seed], members, n_motors)
    placed = members.copy()
    both = placed[cp[:, 1]] & placed[cp[:, 2]]
    v = _median_vectors(cp, w, p, both, np.full((n_motors, 2), np.nan), n_motors)
    v = _median_vectors(cp, w, p, seed, v, n_motors)
    known = np.isfinite(v).all(axis=1)
    if _frame_pair(v, known) is None:
        raise ValueError("the couplings fix no 2-D layout: their saccade vectors are all parallel.")
    lengths = np.sort(np.linalg.norm(v[known], axis=1))
    step = float(np.median(lengths))
    # A coupling to a neighbour of its true target misses by one RF spacing, which half the median
    # saccade is not below once there are long saccades (every saccade: several spacings), so tau
    # is also held under the fourth shortest saccade (a square grid's four nearest moves).
    tau, eps = min(0.5 * step, 0.75 * float(lengths[min(3, len(lengths) - 1)])), 1e-6 * step
    degree = np.bincount(cp[seed, 1], w[seed], n_rf) + np.bincount(cp[seed, 2], w[seed], n_rf)
    core = np.zeros(n_rf, bool)
    core[np.argmax(degree)] = True
    runs = [_consensus(cp, w, use, start_p, start_placed, v, tau, eps, max_rounds)
            for start_p, start_placed in ((p, placed), (np.zeros((n_rf, 2)), core))]
    runs = [r for r in runs if _planar(r[0], r[3])]  # a projection onto a line also satisfies couplings
    if not runs:
        raise ValueError("the couplings fix no 2-D layout: the RFs they agree on are fewer than 3 or collinear.")
    p, v, inl, placed = max(runs, key=lambda r: w[r[2]].sum())  # most agreeing weight; ties to the first
    determined = np.zeros(n_motors, bool)
    determined[cp[inl, 0]] = True
    centre = p[placed].mean(axis=0)
    evals, evecs = np.linalg.eigh(np.cov((p[placed] - centre).T, bias=True))
    whiten = evecs @ np.diag(evals**-0.5) @ evecs.T
    positions = np.where(placed[:, None], (p - centre) @ whiten, 0.0)
    vectors = np.where(determined[:, None], v @ whiten, np.nan)
    return StructureMap(positions, vectors, inl[inverse] & (w_given > 0), placed)

