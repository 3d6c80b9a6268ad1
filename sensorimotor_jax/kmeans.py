"""Lloyd's K-means with greedy k-means++ seeding, in JAX, batched over the RFs of a layer.

One RF's problem is written for one data matrix and mapped (``lax.map``) over the RFs
of a layer (they share k and d), so no RF is padded to another layer's size. A map
rather than ``vmap``: each RF then runs only its own Lloyd steps (under ``vmap`` every
RF of a layer ran as many as the slowest), and XLA:CPU compiles the unbatched distance
step better, with identical centres (benchmarks/NOTES.md v7).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int, PRNGKeyArray

from sensorimotor_jax._checks import check_array, check_key, is_integer, is_real
from sensorimotor_jax.retina import RetinaLayout

__all__ = [
    "KMeansState",
    "kmeans_init",
    "kmeans_update",
    "kmeans_fit",
    "fit_prototypes",
    "nearest_prototype",
]


class KMeansState(NamedTuple):
    """K-means state for one data matrix (leading batch axes are added by ``vmap`` or ``lax.map``).

    centroids: (k, d) float32 cluster centres.
    counts: (k,) int32 points assigned to each centre.
    inertia: () float32 sum of squared distances of points to their centre.
    shift: () float32 squared movement of the centres in the last update.
    """

    centroids: Float[Array, "k d"]
    counts: Int[Array, " k"]
    inertia: Float[Array, ""]
    shift: Float[Array, ""]


_SMALL_D = 8  # below this, XLA:CPU's batched dot is slower than an unrolled multiply-add (NOTES.md v4)


def _dot(x: Array, c: Array) -> Array:
    """(..., n, d) x (..., k, d) -> (..., n, k) inner products; unrolled over small d."""
    d = x.shape[-1]
    if d <= _SMALL_D:
        return sum(x[..., :, j, None] * c[..., None, :, j] for j in range(d))
    return jnp.einsum("...nd,...kd->...nk", x, c)


def _sq_distances(x: Array, x_sq: Array, c: Array) -> Array:
    """(n, k) squared Euclidean distances, clipped at 0."""
    c_sq = jnp.sum(c * c, axis=-1)
    return jnp.maximum(x_sq[:, None] - 2.0 * _dot(x, c) + c_sq[None, :], 0.0)


def kmeans_init(key: PRNGKeyArray, x: Float[Array, "n d"], k: int) -> KMeansState:
    """Greedy k-means++ seeding (as in scikit-learn: 2 + floor(ln k) trials per centre).

    When every point already coincides with a centre (fewer distinct points than k),
    later centres are drawn uniformly, so duplicates appear instead of NaNs.

    Args:
      key: PRNG key.
      x: (n, d) data.
      k: number of clusters (static).

    Returns:
      A :class:`KMeansState` with the seeds; counts and inertia are for those seeds.

    Raises:
      ValueError: for a bad key, an ``x`` that is not a finite (n, d) float array (values
        checked on concrete input only), or a k that is not an integer in [1, n].
    """
    check_key(key)
    x = jnp.asarray(check_array("x", x, (None, None)))
    n, d = x.shape
    if not is_integer(k) or not 1 <= k <= n:
        raise ValueError(f"k-means needs an integer 1 <= k <= n points; got k = {k} for {n} points.")
    n_trials = 2 + int(math.log(k))
    x_sq = jnp.sum(x * x, axis=-1)
    k_first, k_rest = jax.random.split(key)
    first = jax.random.randint(k_first, (), 0, n)
    centroids = jnp.zeros((k, d), x.dtype).at[0].set(x[first])
    d2 = _sq_distances(x, x_sq, x[first][None])[:, 0]

    def add_centre(i, carry):
        centroids, d2 = carry
        # Draw candidates with probability proportional to d2 by inverting its CDF
        # (uniform draws when every point already sits on a centre).
        cdf = jnp.cumsum(d2)
        total = cdf[-1]
        k_u, k_fallback = jax.random.split(jax.random.fold_in(k_rest, i))
        u = jax.random.uniform(k_u, (n_trials,), dtype=cdf.dtype) * total
        by_cdf = jnp.clip(jnp.searchsorted(cdf, u, side="right"), 0, n - 1)
        cand = jnp.where(total > 0, by_cdf, jax.random.randint(k_fallback, (n_trials,), 0, n))
        cand_d2 = jnp.minimum(d2[None, :], _sq_distances(x[cand], x_sq[cand], x).astype(d2.dtype))
        best = jnp.argmin(jnp.sum(cand_d2, axis=1))
        return centroids.at[i].set(x[cand[best]]), cand_d2[best]

    centroids, d2 = jax.lax.fori_loop(1, k, add_centre, (centroids, d2))
    return _assign(x, x_sq, centroids, shift=jnp.asarray(jnp.inf, x.dtype))


def _assign(x, x_sq, centroids, shift) -> KMeansState:
    dist = _sq_distances(x, x_sq, centroids)
    labels = jnp.argmin(dist, axis=1)
    counts = jnp.zeros(centroids.shape[0], jnp.int32).at[labels].add(1)
    inertia = jnp.sum(jnp.min(dist, axis=1))
    return KMeansState(centroids, counts, inertia, shift)


def kmeans_update(state: KMeansState, x: Float[Array, "n d"]) -> KMeansState:
    """One Lloyd iteration: assign points, move centres to their means.

    An empty cluster is moved onto the point that lies farthest from its own centre
    (the i-th empty cluster onto the i-th farthest point), as scikit-learn does.

    Args:
      state: current state.
      x: (n, d) data.

    Returns:
      The new state: moved centres, with ``counts`` and ``inertia`` of the assignment
      that moved them (to the *previous* centres, as in scikit-learn's iteration log),
      so one update costs one distance computation. :func:`kmeans_fit` reports the
      inertia of its final centres.

    Raises:
      ValueError: for an ``x`` that is not a finite (n, d) float array with n >= k and the
        centres' d, or centres that are not a finite (k, d) float array (values checked on
        concrete input only).
    """
    centroids = check_array("state.centroids", state.centroids, (None, None))
    k, d = centroids.shape
    x = jnp.asarray(check_array("x", x, (None, d)))
    if x.shape[0] < k:
        raise ValueError(f"x has {x.shape[0]} points, fewer than the k = {k} centres.")
    x_sq = jnp.sum(x * x, axis=-1)
    dist = _sq_distances(x, x_sq, state.centroids)
    labels = jnp.argmin(dist, axis=1)
    # Segment sums cost O(n d), a one-hot product O(n k d).
    sums = jax.ops.segment_sum(x, labels, num_segments=k)
    counts = jax.ops.segment_sum(jnp.ones_like(x_sq), labels, num_segments=k)
    means = sums / jnp.maximum(counts, 1.0)[:, None]
    empty = counts == 0
    _, far = jax.lax.top_k(jnp.min(dist, axis=1), k)
    rank = jnp.cumsum(empty) - 1
    new = jnp.where(empty[:, None], x[far[jnp.clip(rank, 0, k - 1)]], means)
    shift = jnp.sum((new - state.centroids) ** 2)
    inertia = jnp.sum(jnp.min(dist, axis=1))
    return KMeansState(new, counts.astype(jnp.int32), inertia, shift)


def kmeans_fit(
    key: PRNGKeyArray,
    x: Float[Array, "n d"],
    *,
    k: int,
    max_iter: int = 100,
    tol: float = 1e-4,
) -> KMeansState:
    """K-means++ seeding, then Lloyd iterations until the centres stop moving.

    Stops when the squared centre shift is at most ``tol`` times the mean per-feature
    variance of ``x`` (scikit-learn's criterion) or after ``max_iter`` iterations.

    Args:
      key: PRNG key.
      x: (n, d) data.
      k: number of clusters (static).
      max_iter: maximum number of Lloyd iterations (static).
      tol: relative tolerance on the centre shift.

    Returns:
      The final :class:`KMeansState`.

    Raises:
      ValueError: as :func:`kmeans_init`, and for a ``max_iter`` that is not an integer >= 0
        or a ``tol`` that is not a finite number >= 0.
    """
    _check_fit_options(max_iter, tol)
    threshold = tol * jnp.mean(jnp.var(x, axis=0))

    def cond(carry):
        i, state = carry
        return (i < max_iter) & (state.shift > threshold)

    def body(carry):
        i, state = carry
        return i + 1, kmeans_update(state, x)

    _, state = jax.lax.while_loop(cond, body, (0, kmeans_init(key, x, k)))
    return _assign(x, jnp.sum(x * x, axis=-1), state.centroids, state.shift)


def _check_fit_options(max_iter, tol) -> None:
    if not is_integer(max_iter) or max_iter < 0:
        raise ValueError(f"max_iter must be an integer >= 0; got {max_iter!r}.")
    if not isinstance(tol, jax.core.Tracer) and (not is_real(tol) or tol < 0):
        raise ValueError(f"tol must be a finite number >= 0; got {tol!r}.")


def fit_prototypes(
    key: PRNGKeyArray,
    samples: tuple[Float[Array, "rf n d"], ...],
    layout: RetinaLayout,
    *,
    max_iter: int = 100,
    tol: float = 1e-4,
) -> tuple[KMeansState, ...]:
    """Cluster every RF's samples into that RF's states, layer by layer.

    Jittable with ``layout`` and ``max_iter`` static.

    Args:
      key: PRNG key.
      samples: per layer, (A_l, n, d_l) sensory vectors (RF axis first).
      layout: the retina (gives k per layer).
      max_iter, tol: see :func:`kmeans_fit`.

    Returns:
      Per layer, a :class:`KMeansState` with leading axis A_l
      (centroids (A_l, N_l, d_l)).

    Raises:
      ValueError: for a bad key or options, or samples that are not, per layer, a finite
        (A_l, n, d_l) float array with n >= N_l (values checked on concrete input only).
    """
    check_key(key)
    _check_fit_options(max_iter, tol)
    if not isinstance(samples, tuple | list) or len(samples) != layout.n_layers:
        raise ValueError(f"need a tuple of samples for {layout.n_layers} layers; got "
                         f"{len(samples) if isinstance(samples, tuple | list) else type(samples).__name__}.")
    for layer, x in enumerate(samples):  # check every layer before fitting any
        x = check_array(f"samples[{layer}]", x, (len(layout.rfs_of_layer[layer]), None, layout.layer_dim(layer)))
        if x.shape[1] < layout.n_states[layer]:
            raise ValueError(f"samples[{layer}] has {x.shape[1]} samples per RF, fewer than the "
                             f"{layout.n_states[layer]} states of layer {layer}.")
    out = []
    for layer, (x, k_layer) in enumerate(zip(samples, jax.random.split(key, layout.n_layers))):
        n_rf = len(layout.rfs_of_layer[layer])
        fit = functools.partial(kmeans_fit, k=layout.n_states[layer], max_iter=max_iter, tol=tol)
        out.append(jax.lax.map(lambda kx, fit=fit: fit(*kx), (jax.random.split(k_layer, n_rf), x)))
    return tuple(out)


def nearest_prototype(
    x: Float[Array, "rf t d"], centroids: Float[Array, "rf k d"]
) -> Int[Array, "rf t"]:
    """Index of the nearest centre for each vector, batched over RFs (RF axis first).

    Args:
      x: (A_l, T, d) vectors.
      centroids: (A_l, k, d) centres.

    Returns:
      (A_l, T) int32 labels.
    """
    c_sq = jnp.sum(centroids * centroids, axis=-1)  # (A_l, k)
    score = c_sq[:, None, :] - 2.0 * _dot(x, centroids)
    return jnp.argmin(score, axis=-1).astype(jnp.int32)
