"""The information distance, its embeddings and the continuity map on synthetic fields."""

import itertools

import numpy as np
import pytest
from scipy.sparse.csgraph import shortest_path

from sensorimotor_jax import map_continuity, map_scores

GRID7 = np.stack(np.divmod(np.arange(49), 7), axis=1).astype(float)


# --------------------------------------------------------------------------- distances and embeddings
def _one_hot_stay_counts(states, n_levels):
    t, a = states.shape
    x = np.zeros((t, a * n_levels), np.float32)
    x[np.arange(t)[:, None], np.arange(a)[None, :] * n_levels + states] = 1.0
    return (x.T @ x).astype(np.float64)


def _entropy(p):
    p = p[p > 0]
    return float(-np.sum(p * np.log(p)))


def test_information_distance_matches_a_loop(rng):
    sizes = (2, 3, 4, 1)
    s = sum(sizes)
    states = np.stack([rng.integers(0, n, 500) for n in sizes], axis=1)
    states[:, 2] = np.where(rng.random(500) < 0.7, states[:, 1], states[:, 2])  # a dependent pair
    off = np.concatenate([[0], np.cumsum(sizes)])
    counts = np.zeros((s, s))
    for row in states:
        g = off[:-1] + row
        counts[np.ix_(g, g)] += 1
    d = map_continuity.information_distance(counts, sizes)
    for a, b in itertools.product(range(4), repeat=2):
        joint = np.zeros((sizes[a], sizes[b]))
        np.add.at(joint, (states[:, a], states[:, b]), 1.0)
        p = joint / joint.sum()
        h_ab = _entropy(p.ravel())
        want = 0.0 if a == b else (1.0 - (_entropy(p.sum(1)) + _entropy(p.sum(0)) - h_ab) / h_ab if h_ab > 0 else 1.0)
        assert d[a, b] == pytest.approx(want, abs=1e-12), (a, b)
    assert d[1, 2] < 0.8 and d[0, 1] > 0.95


def test_information_distance_extremes():
    sizes = (3, 3)
    same = np.zeros((6, 6))
    for i in range(3):
        for b in (0, 3):
            for c in (0, 3):
                same[b + i, c + i] = 10
    assert map_continuity.information_distance(same, sizes)[0, 1] == pytest.approx(0.0, abs=1e-12)
    p = np.array([1.0, 2.0, 3.0])
    indep = np.zeros((6, 6))
    indep[:3, 3:] = np.outer(p, p)
    indep[3:, :3] = np.outer(p, p)
    indep[:3, :3] = np.diag(p * 6)
    indep[3:, 3:] = np.diag(p * 6)
    assert map_continuity.information_distance(indep, sizes)[0, 1] == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(ValueError, match=r"\(S, S\)"):
        map_continuity.information_distance(np.zeros((5, 5)), sizes)
    with pytest.raises(ValueError, match=">= 0"):
        map_continuity.information_distance(-indep, sizes)


def test_classical_mds_is_exact_for_euclidean_distances(rng):
    x = rng.normal(size=(30, 2))
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    assert map_scores.procrustes_disparity(x, map_continuity.classical_mds(d)) < 1e-20
    with pytest.raises(ValueError, match="symmetric"):
        map_continuity.classical_mds(d + np.triu(np.ones_like(d)))


def test_isomap_distance_matches_scipy_shortest_paths(rng):
    x = rng.normal(size=(25, 2))
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    k = 5
    order = np.argsort(d + np.diag(np.full(25, np.inf)), axis=1, kind="stable")[:, :k]
    graph = np.zeros_like(d)
    rows = np.repeat(np.arange(25), k)
    graph[rows, order.ravel()] = d[rows, order.ravel()]
    graph = np.maximum(graph, graph.T)
    want = shortest_path(graph, directed=False)
    if np.isfinite(want).all():
        np.testing.assert_allclose(map_continuity.isomap_distance(d, k), want, rtol=1e-12)
    line = np.abs(np.arange(8.0)[:, None] - np.arange(8.0)[None, :])
    np.testing.assert_allclose(map_continuity.isomap_distance(line, 1), line)  # a chain of nearest neighbours


def test_embed_distance_recovers_a_grid_from_a_saturating_distance():
    true_d = np.linalg.norm(GRID7[:, None] - GRID7[None], axis=-1)
    exact = map_continuity.embed_distance(true_d)
    assert map_scores.procrustes_disparity(GRID7, exact.positions) < 1e-4
    saturating = 1.0 - np.exp(-true_d / 1.5)  # monotone, saturates like an information distance
    m = map_continuity.embed_distance(saturating, init="mds")
    assert map_scores.procrustes_disparity(GRID7, m.positions) < 1e-3
    initial = map_scores.procrustes_disparity(GRID7, m.initial_positions)
    assert map_scores.procrustes_disparity(GRID7, m.positions) < initial
    assert m.improved and m.stress < m.initial_stress and m.init == "mds"
    np.testing.assert_allclose(np.mean(np.sum(m.positions**2, axis=1)), 1.0, rtol=1e-9)
    with pytest.raises(ValueError, match="init"):
        map_continuity.embed_distance(true_d, init="pca")


def test_embed_distance_compiles_once_per_size_and_takes_three_points():
    d = np.linalg.norm(GRID7[:, None] - GRID7[None], axis=-1)
    map_continuity.embed_distance(d, steps=50)
    before = map_continuity._stress_fit._cache_size()
    map_continuity.embed_distance(d * 2.0, steps=50)
    assert map_continuity._stress_fit._cache_size() == before
    tri = np.array([[0.0, 1.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 0.0]])
    m = map_continuity.embed_distance(tri, steps=200)
    assert map_scores.procrustes_disparity(map_continuity.classical_mds(tri), m.positions) < 1e-3


def _smooth_field_states(rng, t, length, n_levels=6):
    """States of a 7x7 grid of RFs seeing a Gaussian random field of correlation length ``length`` (RF units)."""
    d2 = np.sum((GRID7[:, None] - GRID7[None]) ** 2, axis=-1)
    cov = np.exp(-d2 / (2 * length**2)) if length > 0 else np.eye(49)
    values = rng.standard_normal((t, 49)) @ np.linalg.cholesky(cov + 1e-9 * np.eye(49)).T
    return np.digitize(values, np.quantile(values, np.linspace(0, 1, n_levels + 1)[1:-1]))


def test_continuity_map_recovers_the_layout_of_a_smooth_field_and_not_of_white_noise():
    rng = np.random.default_rng(0)
    smooth = map_continuity.continuity_map(_one_hot_stay_counts(_smooth_field_states(rng, 20_000, 1.5), 6), [6] * 49)
    fit = map_scores.procrustes_disparity(GRID7, smooth.positions)
    start = map_scores.procrustes_disparity(GRID7, smooth.initial_positions)
    assert fit <= 0.02 and fit < start and smooth.improved
    noise = map_continuity.continuity_map(_one_hot_stay_counts(_smooth_field_states(rng, 20_000, 0.0), 6), [6] * 49)
    assert map_scores.procrustes_disparity(GRID7, noise.positions) > 0.3  # nothing to learn: no layout


def test_information_distance_of_whole_counts_is_the_float_tables_bit_for_bit():
    """Integer counts have their block sums taken without BLAS (exact in any order): the same
    distance, bit for bit, as the same table given as floats (the matrix products)."""
    rng = np.random.default_rng(11)
    for _ in range(5):
        sizes = [int(v) for v in rng.integers(1, 30, rng.integers(3, 12))]
        s = sum(sizes)
        c = rng.integers(0, 5000, (s, s)) * (rng.random((s, s)) < 0.4)
        c = c + c.T
        np.testing.assert_array_equal(map_continuity.information_distance(c, sizes),
                                      map_continuity.information_distance(c.astype(np.float64), sizes))
