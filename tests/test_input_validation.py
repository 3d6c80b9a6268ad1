"""Bad values the library must refuse with a ValueError (issue 19: items 5, 6, 19 and 21)."""

import re

import numpy as np
import pytest

from sensorimotor_jax.features import connected_components, feature_groups, feature_matches
from sensorimotor_jax.retina import RetinaLayout, saccade_set
from sensorimotor_jax.sensor import Sensor

LAYOUT = RetinaLayout(grid=3, rf_size=4, decimation=(1, 2), n_states=(4, 3))


def random_sensor(layout: RetinaLayout, rng: np.random.Generator) -> Sensor:
    """A random sensor of ``layout`` whose |alpha| >= 0.2 (decoding is defined)."""
    r = layout.size_px
    beta = rng.uniform(0.0, 255.0, (r, r))
    alpha = rng.choice([-1.0, 1.0], (r, r)) * rng.uniform(0.2, 1.0, (r, r))
    perm = tuple(np.stack([rng.permutation(layout.layer_dim(l)) for _ in layout.rfs_of_layer[l]]).astype(np.int32)
                 for l in range(layout.n_layers))
    return Sensor(alpha, beta, perm)


def _world(seed=0):
    """Random counts, prototypes and a sensor for LAYOUT."""
    rng = np.random.default_rng(seed)
    sensor = random_sensor(LAYOUT, rng)
    saccades = saccade_set(LAYOUT)
    s = LAYOUT.total_states
    counts = rng.integers(0, 5, (len(saccades), s, s)).astype(np.int64)
    protos = tuple(rng.uniform(0, 255, (len(LAYOUT.rfs_of_layer[l]), LAYOUT.n_states[l], LAYOUT.layer_dim(l)))
                   for l in range(LAYOUT.n_layers))
    return counts, protos, sensor, saccades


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


# --------------------------------------------------------------------- item 19: sizes past the memory
def _budget_gib():
    from sensorimotor_jax.pipeline import memory_budget

    return memory_budget() / 2**30


@pytest.mark.parametrize("backend", ["numba", "onehot", "scatter"])
def test_counts_past_the_memory_are_one_value_error_giving_the_size(backend):
    from sensorimotor_jax.counts import counter, transition_counts

    pre, motor = np.zeros((2, 3), np.int32), np.zeros(2, np.int32)
    cells = 300000**2  # one saccade, (1, 300000, 300000)
    assert 4 * cells > 4 * _budget_gib() * 2**30 or pytest.fail("this host holds the table: raise n_states")
    with pytest.raises(ValueError, match=re.escape(f"(1, 300000, 300000) would take {4 * cells / 2**30:.4g} GiB")):
        transition_counts(pre, pre, motor, n_states=[100000] * 3, n_motors=1, backend=backend)
    with pytest.raises(ValueError, match=re.escape(f"(1, 300000, 300000) would take {8 * cells / 2**30:.4g} GiB")):
        counter([100000] * 3, 1, backend=backend)


@pytest.mark.parametrize("sizes", [(10**12, 8), (49, 10**12)])
def test_structure_map_past_the_memory_is_a_value_error_giving_the_size(sizes):
    from sensorimotor_jax.map_structure import coupling_support, structure_map

    n_rf, n_motors = sizes
    cp = np.array([[0, 0, 1], [1, 1, 2], [0, 2, 3], [1, 0, 2]])
    for fn in (structure_map, coupling_support):
        with pytest.raises(ValueError, match=rf"n_rf = {n_rf} RFs, n_motors = {n_motors} saccades .* GiB"):
            fn(cp, n_rf, n_motors)


def test_connected_components_past_the_memory_is_a_value_error_giving_the_size():
    for n in (10**9, 10**12):
        if 128 * n > _budget_gib() * 2**30:
            want = f"n_nodes = {n} nodes would take {128 * n / 2**30:.4g} GiB"
            with pytest.raises(ValueError, match=re.escape(want)):
                connected_components(n, [(0, 1)])


# --------------------------------------------------------------------- item 21: bad values refused
def test_argmax_couplings_refuses_a_min_score_that_is_not_a_finite_number():
    from sensorimotor_jax.map_structure import argmax_couplings

    score = np.random.default_rng(0).random((2, 3, 3))
    for bad in (np.nan, np.inf, -np.inf, "0.1", True):
        with pytest.raises(ValueError, match="min_score must be a finite number"):
            argmax_couplings(score, min_score=bad)
    cp, w = argmax_couplings(score, min_score=0.5)  # a finite threshold still works
    best = score.max(axis=2)
    assert len(cp) == int((best > 0.5).sum()) and np.all(w > 0.5)


@pytest.mark.parametrize("bad", [0, -1, 2.0, True, None])
def test_structure_map_refuses_max_rounds_below_one(bad):
    from sensorimotor_jax.map_structure import structure_map

    cp = np.array([[0, 0, 1], [1, 1, 2], [0, 2, 3], [1, 0, 2]])
    with pytest.raises(ValueError, match="max_rounds must be an integer >= 1"):
        structure_map(cp, 4, 2, max_rounds=bad)


def test_feature_groups_refuses_bad_shuffles_and_levels():
    counts, protos, sensor, saccades = _world()
    m = feature_matches(counts, protos, sensor, LAYOUT, saccades)
    for bad in (-1, 0, 2.5, True):
        with pytest.raises(ValueError, match="n_shuffles must be an integer >= 1"):
            feature_groups(m, LAYOUT, n_shuffles=bad)
    for bad in (np.nan, np.inf, "127"):
        with pytest.raises(ValueError, match="level must be a finite number"):
            feature_groups(m, LAYOUT, level=bad)
    feature_groups(m, LAYOUT, n_shuffles=1, level=100)


@pytest.mark.parametrize("n_nodes", [-1, 2.0, True, None])
def test_connected_components_refuses_a_bad_number_of_nodes(n_nodes):
    with pytest.raises(ValueError, match="n_nodes must be an integer >= 0"):
        connected_components(n_nodes, np.zeros((0, 2), np.int64))


def test_connected_components_refuses_fractional_or_misshapen_edges():
    with pytest.raises(ValueError, match="integer node indices"):
        connected_components(4, np.array([[0.0, 1.7]]))
    with pytest.raises(ValueError, match=r"shape \(E, 2\)"):
        connected_components(4, np.array([[0, 1, 2]]))
    np.testing.assert_array_equal(connected_components(0, []), np.zeros(0, np.int64))


# --------------------------------------------------------------------- item 6: the range of Counter.restore
@pytest.mark.parametrize("backend", ["numba", "onehot", "scatter"])
def test_restore_near_2_61_is_refused_instead_of_wrapping(backend):
    """Issue 19's repro: restore(2^61 - 1) then 2^30 more transitions wrapped to -2.3e18 (the int32
    high word). restore now takes at most 2^60, and from there 2^30 more transitions count exactly."""
    from sensorimotor_jax.counts import counter

    c = counter((2,), 1, backend=backend)
    one = (np.zeros((1, 1), np.int32), np.zeros((1, 1), np.int32), np.zeros(1, np.int32))
    for top in (2**61 - 1, 2**60 + 1):
        total = np.zeros(c.shape, np.int64)
        total[0, 0, 0] = top
        with pytest.raises(ValueError, match=r"not a count in \[0, 2\^60\]"):
            c.restore(total)
    total = np.zeros(c.shape, np.int64)
    total[0, 0, 0] = 2**60
    state = c.restore(total)
    for w in (2**30 - 1, 1, 2**29):  # three updates: a carry on the second and on the third
        state = c.update(state, *one, weight=np.array([w], np.int64))
    want = total.copy()
    want[0, 0, 0] += 2**30 + 2**29
    np.testing.assert_array_equal(c.total(state), want)
    assert c.n_seen(state) == 2**60 + 2**30 + 2**29


@pytest.mark.parametrize("backend", ["numba", "onehot", "scatter"])
def test_a_carry_past_2_61_raises_instead_of_wrapping(backend):
    """A state grown (here built by hand) to 2^61 raises on the carry that would wrap its high word."""
    import jax.numpy as jnp

    from sensorimotor_jax.counts import CountsState, counter

    c = counter((2,), 1, backend=backend)
    xp = np if backend == "numba" else jnp
    low = np.zeros(c.shape, np.int32)
    high = np.zeros(c.shape, np.int32)
    low[0, 1, 1], high[0, 1, 1] = 2**30, 2**31 - 1  # (2^31 - 1) 2^30 + 2^30 = 2^61
    state = CountsState(xp.asarray(low), xp.asarray(high), xp.asarray(np.int32(2**30 - 1)))
    one = (np.ones((1, 1), np.int32), np.ones((1, 1), np.int32), np.zeros(1, np.int32))
    assert c.total(state)[0, 1, 1] == 2**61
    with pytest.raises(ValueError, match="reached 2\\^61"):
        c.update(state, *one)
    low[0, 1, 1] = 2**30 - 1  # one below: the carry fits
    state = CountsState(xp.asarray(low), xp.asarray(high), xp.asarray(np.int32(2**30 - 1)))
    assert c.total(c.update(state, *one))[0, 1, 1] == 2**61


def test_feature_matches_checks_each_block_of_streamed_counts():
    """A StreamedCounts is checked block by block as it is read: a NaN in a kept block or in the store."""
    from sensorimotor_jax.retina import coupled_targets
    from sensorimotor_jax.streaming import StreamedCounts

    counts, protos, sensor, saccades = _world()
    off, ns = LAYOUT.state_offsets, LAYOUT.rf_n_states
    q, a = 0, int(np.flatnonzero(coupled_targets(LAYOUT, saccades)[0] >= 0)[0])
    b = int(coupled_targets(LAYOUT, saccades)[q, a])
    c = counts.astype(np.float64)
    c[q, off[a] + 1, off[b]] = np.nan
    store = StreamedCounts(c, LAYOUT.rf_n_states)
    with pytest.raises(ValueError, match=rf"counts\[{q}, {off[a] + 1}, {off[b]}\] = nan is not a count"):
        feature_matches(store, protos, sensor, LAYOUT, saccades)
    kept = StreamedCounts(counts.astype(np.float64), LAYOUT.rf_n_states,
                          {(q, a, b): c[q, off[a] : off[a] + ns[a], off[b] : off[b] + ns[b]]})
    with pytest.raises(ValueError, match="is not a count"):
        feature_matches(kept, protos, sensor, LAYOUT, saccades)
    good = feature_matches(StreamedCounts(counts, LAYOUT.rf_n_states), protos, sensor, LAYOUT, saccades)
    np.testing.assert_array_equal(good.predicted, feature_matches(counts, protos, sensor, LAYOUT, saccades).predicted)
