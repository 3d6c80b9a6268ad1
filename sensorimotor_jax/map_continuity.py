"""The map of the visual field from the environment's continuity alone, with no saccade knowledge.

Neighbouring RFs see correlated content at the same instant (Pierce & Kuipers 1997; Olsson,
Nehaniv & Polani 2006), so an information distance between the RFs' simultaneous states
(:func:`information_distance`), embedded in 2-D (:func:`embed_distance`: classical MDS or
Isomap, then a stress fit), gives the layout; :func:`continuity_map` chains the two. The
layout is never read. Host NumPy (float64), except the stress fit, a jitted optax loop (the
only user of optax, imported when a map is first fitted). Its scores against the true layout
are :mod:`sensorimotor_jax.map_scores`'.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sensorimotor_jax.count_checks import as_sizes
from sensorimotor_jax.program_cache import stage

__all__ = ["ContinuityMap", "classical_mds", "continuity_map", "embed_distance", "information_distance",
           "isomap_distance"]


# --------------------------------------------------------------------------- the continuity map
class ContinuityMap(NamedTuple):
    """An embedding of the RFs from their information distance (see :func:`embed_distance`)."""

    positions: np.ndarray  # (A, 2) float64: the stress fit, centred, unit RMS radius
    initial_positions: np.ndarray  # (A, 2) float64: its initialisation, centred, unit RMS radius
    stress: float  # Kruskal stress-1 of positions with their fitted monotone transform
    initial_stress: float  # the same for initial_positions (transform fitted, points held)
    improved: bool  # stress < initial_stress: the fit beats its own initialisation
    init: str  # "isomap" or "mds": the initialisation used
    distance: np.ndarray  # (A, A) float64: the distance embedded


def _xlogx(x: np.ndarray) -> np.ndarray:
    return np.where(x > 0, x * np.log(np.where(x > 0, x, 1.0)), 0.0)


def information_distance(stay_counts, n_states: Sequence[int]) -> np.ndarray:
    """Normalised information distance between every two RFs, from their simultaneous states.

    Block (a, b) of ``stay_counts`` is the joint histogram of RF a's and RF b's states at the
    same instant (a 'stay' block: pre against pre). From its plug-in probabilities::

        d(a, b) = 1 - I(a; b) / H(a, b) = (H(a | b) + H(b | a)) / H(a, b)

    the variation of information (Crutchfield's information metric, the distance of Olsson,
    Nehaniv & Polani 2006) normalised by the joint entropy: a metric with values in [0, 1], 0
    when each RF's state determines the other's and 1 when they are independent. Natural log
    (the ratio does not depend on the base). The diagonal is 0; a pair whose block is empty or
    has H(a, b) = 0 (both RFs constant) is at distance 1 (no evidence of closeness). The
    result is symmetrised, ``(d + d^T) / 2`` (exact for a table whose block (b, a) is the
    transpose of block (a, b)).

    Args:
      stay_counts: (S, S) non-negative counts, S = sum(n_states) (floats allowed).
      n_states: the A per-RF numbers of states.

    Returns:
      (A, A) float64 distance.
    """
    sizes = as_sizes(n_states)
    s = int(sum(sizes))
    c = np.asarray(stay_counts)
    if c.ndim != 2 or c.shape != (s, s):
        raise ValueError(f"stay_counts must have shape (S, S) with S = sum(n_states) = {s}; got {c.shape}.")
    if c.dtype.kind not in "iuf":
        raise ValueError(f"stay_counts must be an integer or float array of counts; got dtype {c.dtype}.")
    whole = c.dtype.kind in "iu"
    c = c.astype(np.float64)
    if not (np.isfinite(c).all() and (c >= 0).all()):
        raise ValueError("stay_counts must be finite and >= 0 (joint counts of simultaneous states).")
    member = (np.repeat(np.arange(len(sizes)), sizes)[:, None] == np.arange(len(sizes))[None, :]).astype(np.float64)
    if whole and c.sum() < 2**53:
        # Sums of whole numbers below 2^53 are exact in any order: the products with member, without BLAS
        # (whose threads, on a busy machine, cost more than the sums).
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        row, col = np.add.reduceat(c, starts, axis=1), np.add.reduceat(c, starts, axis=0)
        total = np.add.reduceat(row, starts, axis=0)
    else:
        total = member.T @ c @ member  # (A, A): N of each block
        row = c @ member  # (S, A): row sums of block (a(i), b)
        col = member.T @ c  # (A, S): column sums of block (a, b(j))
    log_n = np.log(np.where(total > 0, total, 1.0))
    safe = np.where(total > 0, total, 1.0)
    h_ab = log_n - (member.T @ _xlogx(c) @ member) / safe
    h_a = log_n - (member.T @ _xlogx(row)) / safe
    h_b = log_n - (_xlogx(col) @ member) / safe
    mi = np.clip(h_a + h_b - h_ab, 0.0, None)
    ok = (total > 0) & (h_ab > 1e-12)
    d = np.where(ok, 1.0 - mi / np.where(ok, h_ab, 1.0), 1.0)
    d = np.clip((d + d.T) / 2, 0.0, 1.0)
    np.fill_diagonal(d, 0.0)
    return d


def _check_distance(distance) -> np.ndarray:
    d = np.asarray(distance, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] != d.shape[1] or d.shape[0] < 3:
        raise ValueError(f"distance must be an (A, A) matrix with A >= 3; got shape {d.shape}.")
    if not (np.isfinite(d).all() and (d >= 0).all()):
        raise ValueError("distance must be finite and >= 0.")
    if not np.allclose(d, d.T, rtol=1e-9, atol=1e-12):
        raise ValueError("distance must be symmetric; pass (d + d.T) / 2.")
    return d


def classical_mds(distance, dim: int = 2) -> np.ndarray:
    """Classical (Torgerson) multidimensional scaling.

    ``B = -1/2 J D^2 J`` (J the centring matrix); the embedding is the top ``dim`` eigenvectors
    of B scaled by the square roots of their eigenvalues (negative ones clipped to 0). Exact
    (up to a rigid motion) for Euclidean distances of points in ``dim`` dimensions.

    Args:
      distance: (A, A) symmetric distances.
      dim: embedding dimension.

    Returns:
      (A, dim) float64 points, centred.
    """
    d = _check_distance(distance)
    n = len(d)
    if not isinstance(dim, int | np.integer) or not 1 <= dim < n:
        raise ValueError(f"dim must be an integer in [1, {n}); got {dim!r}.")
    j = np.eye(n) - 1.0 / n
    b = -0.5 * j @ (d**2) @ j
    evals, evecs = np.linalg.eigh((b + b.T) / 2)
    top = np.argsort(evals)[::-1][:dim]
    return evecs[:, top] * np.sqrt(np.maximum(evals[top], 0.0))


def isomap_distance(distance, n_neighbors: int = 8) -> np.ndarray:
    """Geodesic distances of the symmetric k-nearest-neighbour graph (Isomap's, Tenenbaum et al. 2000).

    Each point links to its ``n_neighbors`` nearest (ties by index), both ways; distances are
    shortest paths (Floyd-Warshall). If the graph is disconnected, ``n_neighbors`` grows by one
    until it is connected.

    Args:
      distance: (A, A) symmetric distances.
      n_neighbors: k.

    Returns:
      (A, A) float64 geodesic distances.
    """
    d = _check_distance(distance)
    n = len(d)
    if not isinstance(n_neighbors, int | np.integer) or not 1 <= n_neighbors < n:
        raise ValueError(f"n_neighbors must be an integer in [1, {n}); got {n_neighbors!r}.")
    order = np.argsort(d + np.diag(np.full(n, np.inf)), axis=1, kind="stable")
    for k in range(int(n_neighbors), n):
        g = np.full((n, n), np.inf)
        rows = np.repeat(np.arange(n), k)
        cols = order[:, :k].ravel()
        g[rows, cols] = d[rows, cols]
        g = np.minimum(g, g.T)
        np.fill_diagonal(g, 0.0)
        for m in range(n):
            g = np.minimum(g, g[:, m : m + 1] + g[m : m + 1, :])
        if np.isfinite(g).all():
            return g
    raise AssertionError("unreachable: the complete graph is connected")


def _unit_rms(x: np.ndarray) -> np.ndarray:
    c = x - x.mean(axis=0)
    r = np.sqrt(np.mean(np.sum(c**2, axis=1)))
    return c / r if r > 0 else c


@functools.partial(stage, static_argnames=("steps", "learning_rate", "n_knots", "move"))
def _stress_fit(pairs_d, i, j, knots, x0, *, steps, learning_rate, n_knots, move):
    """Adam on Kruskal's stress of x against f(d), f piecewise linear with softplus slopes (f(0) = 0)."""
    import optax  # here, not at import: the package (plots, the scores) never loads it until a map is fitted

    seg = jnp.clip(pairs_d[:, None] - knots[None, :-1], 0.0, (knots[1:] - knots[:-1])[None, :])  # (P, n_knots)

    def stress2(params):
        x, theta = params
        f = seg @ jax.nn.softplus(theta)
        dx = jnp.sqrt(jnp.sum((x[i] - x[j]) ** 2, axis=1) + 1e-12)
        return jnp.sum((f - dx) ** 2) / jnp.sum(dx**2)

    opt = optax.adam(learning_rate)
    params = (x0, jnp.zeros(n_knots, x0.dtype))

    def loss(p):
        return stress2(p if move else (x0, p[1]))

    def step(carry, _):
        p, state = carry
        value, grad = jax.value_and_grad(loss)(p)
        updates, state = opt.update(grad, state, p)
        return (optax.apply_updates(p, updates), state), value

    (params, _), _ = jax.lax.scan(step, (params, opt.init(params)), None, length=steps)
    x = params[0] if move else x0
    return x, params[1], stress2((x, params[1]))


def embed_distance(
    distance,
    *,
    init: str = "auto",
    n_neighbors: int = 8,
    n_knots: int = 8,
    steps: int = 2000,
    learning_rate: float = 0.01,
) -> ContinuityMap:
    """Embed RFs in 2-D from a distance between them: a stress fit on a learned monotone transform.

    The fit minimises Kruskal's stress-1 (squared)::

        sum_{i<j} (f(d_ij) - |x_i - x_j|)^2 / sum_{i<j} |x_i - x_j|^2

    over the points x and a monotone non-decreasing f with f(0) = 0, piecewise linear between
    ``n_knots + 1`` knots at quantiles of the distances, its slopes the softplus of free
    parameters (non-metric MDS in a smooth, gradient-friendly form). Information distances
    saturate at 1 for RFs too far apart to share content; f maps the saturated values to a
    common large distance instead of distorting the near ones. Optimised by ``steps`` of
    optax's adam from an initialisation scaled to unit RMS radius:

    * ``"isomap"``: classical MDS of :func:`isomap_distance` (local distances chained);
    * ``"mds"``: classical MDS of the distance itself;
    * ``"auto"``: whichever of the two has the lower stress once f alone is fitted to it.

    The initialisation's stress is measured the same way (f fitted, points held), so
    ``improved`` says whether moving the points beat the initialisation on the fit's own
    objective; whether it is closer to the true layout is for the caller to check (e.g.
    :func:`procrustes_disparity` of both against the RF centres).

    Args:
      distance: (A, A) symmetric, non-negative distances (A >= 3), e.g. :func:`information_distance`.
      init: "auto", "isomap" or "mds".
      n_neighbors: k of the Isomap graph (at most A - 1).
      n_knots: pieces of f.
      steps: adam steps (for f alone, then for points and f together).
      learning_rate: adam's step size (the points have unit RMS radius).

    Returns:
      :class:`ContinuityMap`.
    """
    d = _check_distance(distance)
    if init not in ("auto", "isomap", "mds"):
        raise ValueError(f"init must be 'auto', 'isomap' or 'mds'; got {init!r}.")
    for name, v, lo in (("n_knots", n_knots, 1), ("steps", steps, 1)):
        if not isinstance(v, int | np.integer) or isinstance(v, bool) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}; got {v!r}.")
    if not (np.isfinite(learning_rate) and learning_rate > 0):
        raise ValueError(f"learning_rate must be a positive number; got {learning_rate!r}.")
    n = len(d)
    i, j = np.triu_indices(n, 1)
    pairs = d[i, j]
    if not pairs.max() > 0:
        raise ValueError("distance is 0 between every two RFs: nothing to embed.")
    knots = np.quantile(pairs, np.linspace(0.0, 1.0, int(n_knots) + 1))
    knots[0] = 0.0
    knots = np.maximum.accumulate(knots)
    # NumPy in, cast on the host: jnp.asarray of a host array (or a device cast) is a tiny program of its own.
    args = (pairs.astype(np.float32), i.astype(np.int32), j.astype(np.int32), knots.astype(np.float32))
    fit = functools.partial(_stress_fit, steps=int(steps), learning_rate=float(learning_rate), n_knots=int(n_knots))

    starts = {}
    if init in ("auto", "isomap"):
        if not isinstance(n_neighbors, int | np.integer) or isinstance(n_neighbors, bool) or n_neighbors < 1:
            raise ValueError(f"n_neighbors must be a positive integer; got {n_neighbors!r}.")
        starts["isomap"] = _unit_rms(classical_mds(isomap_distance(d, min(int(n_neighbors), n - 1))))
    if init in ("auto", "mds"):
        starts["mds"] = _unit_rms(classical_mds(d))
    scored = {name: float(fit(*args, x.astype(np.float32), move=False)[2]) for name, x in starts.items()}
    chosen = min(scored, key=lambda k: (scored[k], k != "isomap"))
    x, _, s2 = fit(*args, starts[chosen].astype(np.float32), move=True)
    stress, initial = float(np.sqrt(max(float(s2), 0.0))), float(np.sqrt(max(scored[chosen], 0.0)))
    return ContinuityMap(_unit_rms(np.asarray(x, np.float64)), starts[chosen], stress, initial, stress < initial,
                         chosen, d)


def continuity_map(stay_counts, n_states: Sequence[int], **options) -> ContinuityMap:
    """The continuity map: :func:`embed_distance` of the :func:`information_distance` of the stay counts.

    Args:
      stay_counts: (S, S) joint counts of every two RFs' states at the same instant.
      n_states: the A per-RF numbers of states.
      **options: passed to :func:`embed_distance`.

    Returns:
      :class:`ContinuityMap`.
    """
    return embed_distance(information_distance(stay_counts, n_states), **options)
