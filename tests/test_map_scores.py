"""The scores of a map of the visual field, each against a hand-built case or an independent reference."""

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import procrustes
from scipy.spatial.distance import pdist
from sklearn.linear_model import LinearRegression

from sensorimotor_jax import map_scores

GRID7 = np.stack(np.divmod(np.arange(49), 7), axis=1).astype(float)


# --------------------------------------------------------------------------- procrustes / affine
@pytest.mark.parametrize("n, k", [(2, 1), (5, 2), (49, 2), (30, 3)])
def test_procrustes_disparity_matches_scipy(rng, n, k):
    for _ in range(5):
        a, b = rng.normal(size=(n, k)), rng.normal(size=(n, k))
        assert map_scores.procrustes_disparity(a, b) == pytest.approx(procrustes(a, b)[2], abs=1e-12)


def test_procrustes_disparity_of_a_similarity_is_zero(rng):
    angle = 0.7
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    moved = 3.5 * GRID7 @ rot.T * np.array([1.0, -1.0]) + np.array([4.0, -2.0])  # rotation, reflection, scale
    assert map_scores.procrustes_disparity(GRID7, moved) < 1e-24
    assert map_scores.procrustes_disparity(GRID7, rng.normal(size=(49, 2))) > 0.5


def test_affine_disparity_is_one_minus_r2_and_zero_for_affine_images(rng):
    for _ in range(5):
        t, e = rng.normal(size=(20, 2)), rng.normal(size=(20, 3))
        a = (t - t.mean(0)) / np.linalg.norm(t - t.mean(0))
        fit = LinearRegression().fit(e, a).predict(e)
        assert map_scores.affine_disparity(t, e) == pytest.approx(np.sum((a - fit) ** 2), abs=1e-12)
        assert map_scores.affine_disparity(t, e[:, :2]) <= map_scores.procrustes_disparity(t, e[:, :2]) + 1e-12
    sheared = GRID7 @ np.array([[2.0, 0.7], [0.0, 0.4]]) + 5.0
    assert map_scores.affine_disparity(GRID7, sheared) < 1e-24
    assert map_scores.procrustes_disparity(GRID7, sheared) > 0.1


@pytest.mark.parametrize("fn", [map_scores.procrustes_disparity, map_scores.affine_disparity, map_scores.d_metric,
                                map_scores.d_topo])
def test_scores_refuse_bad_input(fn):
    with pytest.raises(ValueError, match="rows|shape"):
        fn(GRID7, GRID7[:10])
    with pytest.raises(ValueError, match="n >= 2"):
        fn(GRID7[:1], GRID7[:1])
    with pytest.raises(ValueError, match="NaN"):
        fn(GRID7, np.full((49, 2), np.nan))
    with pytest.raises(ValueError, match="distinct"):
        fn(np.ones((5, 2)), GRID7[:5])


# --------------------------------------------------------------------------- D_metric / D_topo
def test_d_metric_hand_built():
    line = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    # constant representation: the projection is the centroid, every projected distance 0
    assert map_scores.d_metric(line, np.zeros((3, 2))) == pytest.approx((1 + 1 + 2) / 3 / 2)
    # 4 points at x = 0..3, h = [0, 0, 1, 1]: x~ = 0.5 + 2h; |d~ - d| over the 6 pairs = 1,0,1,1,0,1
    four = np.stack([np.arange(4.0), np.zeros(4)], axis=1)
    assert map_scores.d_metric(four, np.array([[0.0], [0.0], [1.0], [1.0]])) == pytest.approx((4 / 6) / 3)
    # any affine image of the positions
    assert map_scores.d_metric(GRID7, GRID7 @ np.array([[1.0, 2.0, 0.5], [-3.0, 0.1, 0.0]]) + 7.0) < 1e-12


def test_d_topo_hand_built():
    line = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    # pairs (0,1), (0,2), (1,2): normalised distances 1/2, 1, 1/2 in both spaces
    assert map_scores.d_topo(line, line, alpha=1.0) == pytest.approx((math.exp(-0.5) + math.exp(-1.0)) / 3)
    assert map_scores.d_topo(line, line) == pytest.approx((math.exp(-25.0) + math.exp(-50.0)) / 3)
    assert map_scores.d_topo(line, line, alpha=0.0) == pytest.approx(2 / 3)
    # a similarity of the representation leaves it unchanged; a scrambled map is worse
    same = map_scores.d_topo(GRID7, GRID7)
    assert map_scores.d_topo(GRID7, -4.0 * GRID7[:, ::-1] + 1.0) == pytest.approx(same, rel=1e-12)
    scrambled = GRID7[np.random.default_rng(1).permutation(49)]
    assert map_scores.d_topo(GRID7, scrambled) > 3 * map_scores.d_topo(GRID7, GRID7)
    with pytest.raises(ValueError, match="alpha"):
        map_scores.d_topo(line, line, alpha=-1.0)


@settings(max_examples=20, deadline=None)
@given(n=st.integers(3, 12), m=st.integers(1, 3), seed=st.integers(0, 2**32 - 1))
def test_d_metric_and_d_topo_match_the_authors_recipe(n, m, seed):
    """Against the recipe of the authors' code: sklearn's LinearRegression and scipy's pdist, a float64 loop."""
    rng = np.random.default_rng(seed)
    p, h = rng.normal(size=(n, 2)), rng.normal(size=(n, m))
    fitted = LinearRegression(fit_intercept=True).fit(h, p).predict(h)
    d_p, d_fit, d_h = pdist(p), pdist(fitted), pdist(h)
    assert map_scores.d_metric(p, h) == pytest.approx(np.mean(np.abs(d_fit - d_p) / d_p.max()), rel=1e-9, abs=1e-12)
    loop = [np.linalg.norm(h[i] - h[j]) / d_h.max() * math.exp(-50.0 * np.linalg.norm(p[i] - p[j]) / d_p.max())
            for i, j in itertools.combinations(range(n), 2)]
    assert map_scores.d_topo(p, h) == pytest.approx(np.mean(loop), rel=1e-9, abs=1e-300)
