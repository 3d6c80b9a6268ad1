"""The map scores are scale-invariant in floating point too (issue 19, item 6).

procrustes_disparity(t, t * 1e160) was 1.0000000000000002 and d_metric / d_topo NaN at 1e300:
squares overflowed. Every score is compared, over scales 1e-300..1e300 of either argument, with
a float64 reference on the unscaled points (scipy.spatial.procrustes, or NumPy written here).
"""

import numpy as np
import pytest
import scipy.spatial
from scipy.spatial.distance import pdist

from sensorimotor_jax.map_scores import affine_disparity, d_metric, d_topo, procrustes_disparity

SCALES = [1e-300, 1e-200, 1e-160, 1e-100, 1e-20, 1e-12, 1e-3, 1.0, 7.5, 1e3, 1e12, 1e20, 1e100, 1e160, 1e200, 1e300]


def _ref_affine_fit(p, h):
    """p's least-squares affine image of h: mean(p) + the projection onto h's centred columns (by QR)."""
    q, _ = np.linalg.qr(h - h.mean(axis=0))
    return p.mean(axis=0) + q @ (q.T @ (p - p.mean(axis=0)))


def ref_d_metric(p, h):
    d_p, d_fit = pdist(p), pdist(_ref_affine_fit(p, h))
    return np.mean(np.abs(d_fit - d_p)) / d_p.max()


def ref_d_topo(p, h, alpha=50.0):
    d_p, d_h = pdist(p), pdist(h)
    return np.mean(d_h / d_h.max() * np.exp(-alpha * d_p / d_p.max()))


def ref_affine_disparity(t, e):
    a = (t - t.mean(axis=0)) / np.linalg.norm(t - t.mean(axis=0))
    return float(np.sum((a - _ref_affine_fit(a, e)) ** 2))


REFERENCES = {
    procrustes_disparity: lambda t, e: scipy.spatial.procrustes(t, e)[2],
    affine_disparity: ref_affine_disparity,
    d_metric: ref_d_metric,
    d_topo: ref_d_topo,
}


def _points(seed):
    rng = np.random.default_rng(seed)
    t = rng.normal(size=(12, 2)) * rng.uniform(0.5, 3.0)
    e = t @ rng.normal(size=(2, 2)) + rng.normal(scale=rng.choice([0.05, 0.5, 2.0]), size=t.shape)
    return t, e


@pytest.mark.parametrize("fn", list(REFERENCES), ids=lambda f: f.__name__)
@pytest.mark.parametrize("seed", range(4))
def test_scores_are_the_same_at_every_scale(fn, seed):
    t, e = _points(seed)
    want = REFERENCES[fn](t, e)
    assert 1e-4 < want < 2  # a case that tells scales apart
    for s_true in SCALES:
        for s_est in (SCALES if seed == 0 else [s_true]):
            got = fn(t * s_true, e * s_est)
            assert abs(got - want) < 1e-12, (fn.__name__, s_true, s_est, got, want)


def test_the_issue_repro_is_zero():
    t = np.random.default_rng(5).normal(size=(9, 2))
    assert procrustes_disparity(t, t * 1e160) < 1e-15
    assert procrustes_disparity(t * 1e-300, t) < 1e-15
    for s in (1e-300, 1e300):
        assert d_metric(t * s, t * s) < 1e-15
        assert abs(d_topo(t * s, t * s) - ref_d_topo(t, t)) < 1e-15
