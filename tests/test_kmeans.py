"""K-means against scikit-learn's KMeans (same seeding scheme, one init) and NumPy checks."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sklearn.cluster import KMeans
from sklearn.datasets import make_blobs
from threadpoolctl import threadpool_limits

from sensorimotor_jax.kmeans import (
    KMeansState,
    fit_prototypes,
    kmeans_fit,
    kmeans_init,
    kmeans_update,
    nearest_prototype,
)
from sensorimotor_jax.retina import RetinaLayout

MAX_ITER = 100
N_SEEDS = 40  # one init lands in one local minimum: compare averages over many seeds
N_PER_RF = 400
SMALL_LAYOUT = RetinaLayout(grid=5, rf_size=6, decimation=(1, 2, 3), n_states=(8, 6, 4))

# Compiling K-means takes seconds on CPU, so tests share a few jitted entry points (and shapes).
TRACES = {"fit_prototypes": 0, "fit_one": 0}


@functools.partial(jax.jit, static_argnames=("k", "max_iter"))
def fit_many(keys, x, *, k, max_iter):
    """kmeans_fit for several keys at once (one compilation)."""
    return jax.vmap(lambda kk: kmeans_fit(kk, x, k=k, max_iter=max_iter))(keys)


@functools.partial(jax.jit, static_argnames=("k", "max_iter"))
def fit_one(key, x, *, k, max_iter):
    TRACES["fit_one"] += 1
    return kmeans_fit(key, x, k=k, max_iter=max_iter)


@functools.partial(jax.jit, static_argnames=("layout", "max_iter"))
def fit_prototypes_jit(key, samples, layout, max_iter):
    TRACES["fit_prototypes"] += 1
    return fit_prototypes(key, samples, layout, max_iter=max_iter)


update_jit = jax.jit(kmeans_update)


def sk_inertia(x, k, seed, max_iter=MAX_ITER):
    km = KMeans(n_clusters=k, n_init=1, init="k-means++", max_iter=max_iter, random_state=seed)
    with threadpool_limits(limits=1):  # OpenMP threads fight JAX's for 2 cores
        return km.fit(np.asarray(x, np.float64)).inertia_


def np_inertia(x, centroids):
    x, c = np.asarray(x, np.float64), np.asarray(centroids, np.float64)
    d2 = ((x[:, None, :] - c[None, :, :]) ** 2).sum(-1)
    return d2.min(axis=1).sum(), d2.argmin(axis=1)


# Two shapes only, (800, 3) and (800, 16) with k = 8, so that fit_many compiles twice.
def _blobs(rng):
    x, _ = make_blobs(
        800, n_features=3, centers=8, cluster_std=1.0, center_box=(-60, 60), random_state=int(rng.integers(1000))
    )
    return x, 8


def _uniform(rng):
    return rng.uniform(-1, 1, size=(800, 3)), 8


def _sensory_gauss(rng):
    """Like a sensory vector: scrambled pixels in [0, 255] with correlated structure."""
    base = rng.normal(128, 50, size=(800, 4)) @ rng.uniform(0, 0.5, size=(4, 16))
    return np.clip(base + rng.normal(0, 20, size=(800, 16)), 0, 255), 8


def _sensory_binary(rng):
    """Like a low-resolution RF over black/white squares: few distinct patterns plus affine maps."""
    raw = rng.choice([0.0, 255.0], size=(800, 16), p=[0.7, 0.3])
    raw[rng.uniform(size=800) < 0.5] = 0.0  # many uniform black views
    alpha = rng.uniform(-0.5, 1, size=16)
    beta = np.clip(-alpha * 255, 0, None) + rng.uniform(0, 30, size=16)
    return np.clip(alpha * raw + beta + rng.normal(0, 3, size=raw.shape), 0, 255), 8


DATASETS = {"blobs": _blobs, "uniform": _uniform, "sensory-gauss": _sensory_gauss, "sensory-binary": _sensory_binary}


@pytest.mark.parametrize("name", sorted(DATASETS))
def test_kmeans_fit_inertia_close_to_sklearn(name, key, rng):
    x, k = DATASETS[name](rng)
    x32 = jnp.asarray(x, jnp.float32)
    states = fit_many(jax.random.split(key, N_SEEDS), x32, k=k, max_iter=MAX_ITER)
    ours = np.asarray(states.inertia, np.float64)
    theirs = np.array([sk_inertia(x32, k, seed) for seed in range(N_SEEDS)])
    # Single inits land in different local minima; compare the averages over seeds.
    # Ours may be better; it must not be more than 2% worse.
    assert ours.mean() <= 1.02 * theirs.mean(), (ours, theirs)
    # The reported inertia and counts are those of the returned centres.
    for i in range(N_SEEDS):
        inertia, labels = np_inertia(x32, states.centroids[i])
        assert ours[i] == pytest.approx(inertia, rel=1e-4)
        np.testing.assert_array_equal(np.asarray(states.counts[i]), np.bincount(labels, minlength=k))
    assert states.centroids.shape == (N_SEEDS, k, x.shape[1])


@jax.jit
def _one_step_vs_fit(key, x):
    seeds = kmeans_init(key, x, 8)
    return seeds, kmeans_update(seeds, x), kmeans_fit(key, x, k=8, max_iter=1)


def test_kmeans_fit_respects_max_iter(key, rng):
    """With max_iter=1 the result is one Lloyd step from the seeds."""
    x, k = _uniform(rng)
    assert k == 8
    seeds, step, fitted = _one_step_vs_fit(key, jnp.asarray(x, jnp.float32))
    np.testing.assert_allclose(fitted.centroids, step.centroids, rtol=1e-6)
    assert float(fitted.inertia) < float(seeds.inertia)
    # The seeds are distinct data points.
    c = np.asarray(seeds.centroids, np.float64)
    d = ((c[:, None, :] - x.astype(np.float32).astype(np.float64)[None]) ** 2).sum(-1)
    assert np.all(d.min(axis=1) == 0)
    assert len(np.unique(d.argmin(axis=1))) == k


# --------------------------------------------------------------------- per-RF fitting
def _per_rf_blobs(rng, layout):
    """Per layer, (A_l, n, d_l) samples: each RF has its own N_l well-separated blobs."""
    out = []
    for layer in range(layout.n_layers):
        n_rf, d, k = len(layout.rfs_of_layer[layer]), layout.layer_dim(layer), layout.n_states[layer]
        rf_data = []
        for _ in range(n_rf):
            centres = rng.uniform(0, 255, size=(k, d))
            labels = rng.integers(0, k, size=N_PER_RF)
            rf_data.append(centres[labels] + rng.normal(0, 4, size=(N_PER_RF, d)))
        out.append(np.stack(rf_data).astype(np.float32))
    return tuple(out)


def test_fit_prototypes_per_rf_matches_sklearn(key, rng):
    layout = SMALL_LAYOUT
    samples = _per_rf_blobs(rng, layout)
    states = fit_prototypes_jit(key, samples, layout, MAX_ITER)
    assert len(states) == layout.n_layers
    for layer, (x, state) in enumerate(zip(samples, states, strict=True)):
        n_rf, k, d = x.shape[0], layout.n_states[layer], layout.layer_dim(layer)
        assert isinstance(state, KMeansState)
        assert state.centroids.shape == (n_rf, k, d)
        assert state.inertia.shape == (n_rf,)
        for a in range(n_rf):
            theirs = sk_inertia(x[a], k, seed=a)
            ours = float(state.inertia[a])
            assert ours <= 1.02 * theirs, (layer, a, ours, theirs)
            # Each RF's result belongs to that RF's data (no mixing across the batch).
            assert ours == pytest.approx(np_inertia(x[a], state.centroids[a])[0], rel=1e-4)


def test_fit_prototypes_uniform_data_per_layer(key, rng):
    """Unstructured data: per layer, the mean per-RF inertia over a few seeds is within 2% of sklearn's."""
    layout = SMALL_LAYOUT
    samples = tuple(
        rng.uniform(0, 255, size=(len(layout.rfs_of_layer[l]), N_PER_RF, layout.layer_dim(l))).astype(np.float32)
        for l in range(layout.n_layers)
    )
    n_rep = 4
    ours = [[] for _ in samples]
    for i in range(n_rep):
        for layer, state in enumerate(fit_prototypes_jit(jax.random.fold_in(key, i), samples, layout, MAX_ITER)):
            ours[layer].append(np.asarray(state.inertia, np.float64))
            x = samples[layer]
            for a in range(x.shape[0]):
                assert float(state.inertia[a]) == pytest.approx(np_inertia(x[a], state.centroids[a])[0], rel=1e-4)
    for layer, x in enumerate(samples):
        k = layout.n_states[layer]
        theirs = np.array([[sk_inertia(x[a], k, seed=100 * i + a) for a in range(x.shape[0])] for i in range(n_rep)])
        mine = np.stack(ours[layer])  # (n_rep, A_l)
        assert mine.mean() <= 1.02 * theirs.mean(), (layer, mine, theirs)


def test_fit_prototypes_no_retrace(key, rng):
    layout = SMALL_LAYOUT
    jax.block_until_ready(fit_prototypes_jit(key, _per_rf_blobs(rng, layout), layout, MAX_ITER))
    before = TRACES["fit_prototypes"]
    assert before >= 1
    for i in range(2):
        samples = _per_rf_blobs(rng, layout)
        # An equal but distinct layout object (built from lists) must hit the cache too.
        same = RetinaLayout(grid=5, rf_size=6, decimation=[1, 2, 3], n_states=[8, 6, 4])
        jax.block_until_ready(fit_prototypes_jit(jax.random.fold_in(key, i), samples, same, MAX_ITER))
    assert TRACES["fit_prototypes"] == before


def test_kmeans_fit_no_retrace(key, rng):
    x = jnp.asarray(rng.normal(size=(60, 4)), jnp.float32)  # the shapes of the degenerate-data tests
    fit_one(key, x, k=6, max_iter=20)
    before = TRACES["fit_one"]
    assert before >= 1
    for i in range(3):
        x = jnp.asarray(rng.normal(size=(60, 4)), jnp.float32)
        fit_one(jax.random.fold_in(key, i), x, k=6, max_iter=20)
    assert TRACES["fit_one"] == before


@pytest.mark.parametrize(
    "bad, match",
    [
        (lambda s: s[:2], r"samples for 3 layers"),
        (lambda s: (s[0], s[1][:7], s[2]), r"samples\[1\] must have shape"),
        (lambda s: (s[0], s[1], s[2][:, :, :3]), r"samples\[2\] must have shape"),
        (lambda s: (s[0][0], s[1], s[2]), r"samples\[0\] must have shape"),
        (lambda s: (s[1], s[0], s[2]), r"samples\[0\] must have shape"),
    ],
    ids=["n-layers", "n-rf", "dim", "2d", "swapped"],
)
def test_fit_prototypes_bad_shapes_raise(bad, match, key, rng):
    samples = _per_rf_blobs(rng, SMALL_LAYOUT)
    with pytest.raises(ValueError, match=match):
        fit_prototypes(key, bad(samples), SMALL_LAYOUT, max_iter=5)
    with pytest.raises(ValueError, match=match):  # and while tracing under jit
        jax.eval_shape(functools.partial(fit_prototypes, layout=SMALL_LAYOUT, max_iter=5), key, bad(samples))


# --------------------------------------------------------------------- degenerate data
@pytest.mark.parametrize("n_distinct", [1, 3])
def test_fewer_distinct_points_than_k(n_distinct, key, rng):
    points = rng.uniform(0, 255, size=(n_distinct, 4))
    x = jnp.asarray(points[rng.integers(0, n_distinct, size=60)], jnp.float32)
    state = fit_one(key, x, k=6, max_iter=20)
    assert np.all(np.isfinite(np.asarray(state.centroids)))
    assert float(state.inertia) == pytest.approx(0.0, abs=1e-2)
    assert int(state.counts.sum()) == 60
    # Every centre is one of the distinct points, and every point is a centre.
    d = ((np.asarray(state.centroids)[:, None] - points[None]) ** 2).sum(-1)
    assert np.all(d.min(axis=1) < 1e-3)
    assert np.all(d.min(axis=0) < 1e-3)


def test_empty_clusters_are_relocated(rng):
    """All centres start on one point: the k-1 empty ones move to the farthest points, in order."""
    x = rng.normal(size=(200, 3)).astype(np.float32)
    k = 5
    start = KMeansState(
        centroids=jnp.asarray(np.repeat(x[:1], k, axis=0)),
        counts=jnp.zeros(k, jnp.int32),
        inertia=jnp.asarray(np.inf, jnp.float32),
        shift=jnp.asarray(np.inf, jnp.float32),
    )
    new = update_jit(start, jnp.asarray(x))
    c = np.asarray(new.centroids)
    assert np.all(np.isfinite(c))
    d0 = ((x - x[0]) ** 2).sum(-1)
    farthest = np.argsort(-d0)[: k - 1]
    np.testing.assert_allclose(c[0], x.mean(axis=0), atol=1e-5)  # cluster 0 took every point
    np.testing.assert_array_equal(c[1:], x[farthest])
    inertia, labels = np_inertia(x, c)
    assert np.all(np.bincount(labels, minlength=k) > 0)  # no cluster is empty any more
    assert float(new.shift) == pytest.approx(((c - x[0]) ** 2).sum(), rel=1e-5)
    # counts and inertia describe the assignment that moved the centres (to the old ones).
    np.testing.assert_array_equal(np.asarray(new.counts), [len(x)] + [0] * (k - 1))
    assert float(new.inertia) == pytest.approx(d0.sum(), rel=1e-5)


def test_kmeans_update_moves_to_means(rng):
    """One Lloyd step against a NumPy Lloyd step."""
    x = rng.normal(size=(200, 3)).astype(np.float32)  # the shapes of the test above: one compilation
    c0 = x[[0, 40, 80, 120, 160]]
    state = KMeansState(jnp.asarray(c0), jnp.zeros(5, jnp.int32), jnp.asarray(0.0), jnp.asarray(0.0))
    new = update_jit(state, jnp.asarray(x))
    inertia, labels = np_inertia(x, c0)
    expected = np.stack([x[labels == j].mean(axis=0) for j in range(5)])
    np.testing.assert_allclose(np.asarray(new.centroids), expected, rtol=1e-5, atol=1e-6)
    assert float(new.inertia) == pytest.approx(inertia, rel=1e-5)


def test_constant_data(key):
    x = jnp.full((60, 4), 7.0, jnp.float32)  # same shapes as above: no new compilation
    state = fit_one(key, x, k=6, max_iter=20)
    np.testing.assert_allclose(np.asarray(state.centroids), 7.0)
    assert int(state.counts.sum()) == 60
    assert float(state.inertia) == 0.0


# --------------------------------------------------------------------- nearest prototype
@pytest.mark.parametrize("n_rf, t, k, d", [(1, 1, 1, 1), (3, 50, 4, 9), (16, 500, 10, 4)])
def test_nearest_prototype_matches_numpy(n_rf, t, k, d, rng):
    x = rng.uniform(0, 255, size=(n_rf, t, d)).astype(np.float32)
    c = rng.uniform(0, 255, size=(n_rf, k, d)).astype(np.float32)
    labels = np.asarray(nearest_prototype(jnp.asarray(x), jnp.asarray(c)))
    assert labels.shape == (n_rf, t)
    assert labels.dtype == np.int32
    d2 = ((x.astype(np.float64)[:, :, None, :] - c.astype(np.float64)[:, None, :, :]) ** 2).sum(-1)
    expected = d2.argmin(axis=-1)
    ordered = np.sort(d2, axis=-1)
    clear = (ordered[..., 1] - ordered[..., 0] > 1.0) if k > 1 else np.ones_like(expected, bool)
    np.testing.assert_array_equal(labels[clear], expected[clear])
    # Elsewhere (near ties, float32), the chosen prototype is still a nearest one.
    chosen = np.take_along_axis(d2, labels[..., None].astype(np.int64), axis=-1)[..., 0]
    np.testing.assert_allclose(chosen, ordered[..., 0], rtol=1e-4, atol=1.0)
    assert clear.mean() > 0.9


def test_nearest_prototype_recovers_fitted_labels(key, rng):
    """The states of the training data are the labels K-means assigned."""
    samples = _per_rf_blobs(rng, SMALL_LAYOUT)
    states = fit_prototypes_jit(key, samples, SMALL_LAYOUT, MAX_ITER)
    for x, state in zip(samples, states, strict=True):
        labels = np.asarray(nearest_prototype(jnp.asarray(x), state.centroids))
        for a in range(x.shape[0]):
            np.testing.assert_array_equal(np.bincount(labels[a], minlength=state.counts.shape[1]), state.counts[a])


def test_more_clusters_than_points_is_refused(key):
    x = jnp.zeros((5, 3))
    with pytest.raises(ValueError, match="k <= n"):
        kmeans_fit(key, x, k=6)
