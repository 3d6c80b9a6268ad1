"""Bad values the library must refuse with a ValueError (issue 19: items 5, 6, 19 and 21)."""

import numpy as np
import pytest

from sensorimotor_jax.features import connected_components, feature_groups, feature_matches
from sensorimotor_jax.retina import RetinaLayout, saccade_set
from sensorimotor_jax.sensor import Sensor

LAYOUT = RetinaLayout(grid=3, rf_size=4, decimation=(1, 2), n_states=(4, 3))


def _world(seed=0):
    """Random counts, prototypes and a sensor for LAYOUT (|alpha| >= 0.2: decoding is defined)."""
    rng = np.random.default_rng(seed)
    r = LAYOUT.size_px
    beta = rng.uniform(0.0, 255.0, (r, r))
    alpha = rng.choice([-1.0, 1.0], (r, r)) * rng.uniform(0.2, 1.0, (r, r))
    perm = tuple(np.stack([rng.permutation(LAYOUT.layer_dim(l)) for _ in LAYOUT.rfs_of_layer[l]]).astype(np.int32)
                 for l in range(LAYOUT.n_layers))
    saccades = saccade_set(LAYOUT)
    s = LAYOUT.total_states
    counts = rng.integers(0, 5, (len(saccades), s, s)).astype(np.int64)
    protos = tuple(rng.uniform(0, 255, (len(LAYOUT.rfs_of_layer[l]), LAYOUT.n_states[l], LAYOUT.layer_dim(l)))
                   for l in range(LAYOUT.n_layers))
    return counts, protos, Sensor(alpha, beta, perm), saccades


# --------------------------------------------------------------------- item 5: feature_matches
@pytest.mark.parametrize("bad", ["nan", "inf", "bool", "fraction", "negative", "complex", "object", "huge"])
def test_feature_matches_refuses_counts_that_are_not_counts(bad):
    counts, protos, sensor, saccades = _world()
    c = counts.astype(np.float64)
    if bad == "nan":
        c[1, 2, 3] = np.nan
    elif bad == "inf":
        c[0, 0, 0] = np.inf
    elif bad == "bool":
        c = counts > 2
    elif bad == "fraction":
        c[2, 1, 1] += 0.5
    elif bad == "negative":
        c = counts.copy()
        c[0, 1, 2] = -1
    elif bad == "complex":
        c = counts.astype(np.complex128)
    elif bad == "object":
        c = counts.astype(object)
    else:
        c[0, 0, 0] = 2.0**63
    with pytest.raises(ValueError, match="counts"):
        feature_matches(c, protos, sensor, LAYOUT, saccades)
    feature_matches(counts.astype(np.float32), protos, sensor, LAYOUT, saccades)  # whole floats are counts


@pytest.mark.parametrize("bad", ["nan", "inf", "complex", "bool", "object"])
def test_feature_matches_refuses_prototypes_that_are_not_finite_reals(bad):
    counts, protos, sensor, saccades = _world()
    p = protos[1].copy()
    if bad == "nan":
        p[0, 1, 2] = np.nan
    elif bad == "inf":
        p[0, 0, 0] = -np.inf
    elif bad == "complex":
        p = p + 1j
    elif bad == "bool":
        p = p > 100
    else:
        p = p.astype(object)
    with pytest.raises(ValueError, match=r"prototypes\[1\]"):
        feature_matches(counts, (protos[0], p), sensor, LAYOUT, saccades)


def test_feature_matches_refuses_fractional_saccades():
    counts, protos, sensor, saccades = _world()
    with pytest.raises(ValueError, match="saccades must be a"):
        feature_matches(counts, protos, sensor, LAYOUT, saccades + 0.5)
