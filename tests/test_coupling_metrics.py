"""Benjamini-Yekutieli against scipy, and coupling_metrics on hand-built and simulated cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from sensorimotor_jax.metrics import coupling_metrics, structure_metrics
from sensorimotor_jax.retina import RetinaLayout, coupled_targets, saccade_set
from sensorimotor_jax.statistics import (
    BlockStatistics,
    benjamini_yekutieli,
    benjamini_yekutieli_cutoff,
    block_statistics,
)

SIZE = 300  # one p-value array length, so that the jitted procedure compiles once
by_jit = jax.jit(benjamini_yekutieli, static_argnames="alpha")


def scipy_by(p, tested, alpha):
    """Rejections by scipy's BY-adjusted p-values over the tested entries only."""
    out = np.zeros(p.shape, bool)
    if tested.any():
        out[tested] = stats.false_discovery_control(p[tested], method="by") <= alpha
    return out


# --------------------------------------------------------------------- Benjamini-Yekutieli
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_signal=st.integers(0, SIZE), alpha=st.sampled_from([0.01, 0.05, 0.2]),
       frac_tested=st.sampled_from([1.0, 0.7, 0.05, 0.0]))
def test_by_matches_scipy(seed, n_signal, alpha, frac_tested):
    rng = np.random.default_rng(seed)
    p = rng.random(SIZE)
    p[:n_signal] = rng.random(n_signal) ** rng.uniform(2, 12)  # a spread of true effects
    p[rng.random(SIZE) < 0.1] = 0.0  # underflowed p-values
    p[rng.random(SIZE) < 0.1] = 1.0
    p = rng.permutation(p).astype(np.float32)  # float32 as block_statistics gives them
    tested = rng.random(SIZE) < frac_tested
    got = np.asarray(by_jit(p, alpha=alpha, tested=tested))
    np.testing.assert_array_equal(got, scipy_by(p.astype(np.float64), tested, alpha))
    if not tested.all():
        everything = np.ones(SIZE, bool)
        np.testing.assert_array_equal(benjamini_yekutieli(p, alpha=alpha), scipy_by(p, everything, alpha))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_signal=st.integers(0, SIZE), alpha=st.sampled_from([0.01, 0.05, 0.2]),
       frac_tested=st.sampled_from([1.0, 0.7, 0.05, 0.0]), dtype=st.sampled_from([np.float32, np.float64]))
def test_by_cutoff_from_the_low_p_values_alone_matches_scipy(seed, n_signal, alpha, frac_tested, dtype):
    # What a streamed run keeps (the tested p-values <= alpha, and how many were tested)
    # decides the procedure exactly.
    rng = np.random.default_rng(seed)
    p = rng.random(SIZE)
    p[:n_signal] = rng.random(n_signal) ** rng.uniform(2, 12)
    p[rng.random(SIZE) < 0.1] = 0.0
    p = rng.permutation(p).astype(dtype)
    tested = rng.random(SIZE) < frac_tested
    low = rng.permutation(p[tested & (p <= alpha)])
    cutoff = benjamini_yekutieli_cutoff(low, int(tested.sum()), alpha=alpha)
    np.testing.assert_array_equal(tested & (p <= cutoff), scipy_by(p.astype(np.float64), tested, alpha))


def test_by_cutoff_refuses_what_cannot_be_candidates():
    with pytest.raises(ValueError, match="at most alpha"):
        benjamini_yekutieli_cutoff(np.array([0.001, 0.02]), 10, alpha=0.01)
    with pytest.raises(ValueError, match="no more than"):
        benjamini_yekutieli_cutoff(np.array([0.001, 0.002]), 1, alpha=0.01)
    assert benjamini_yekutieli_cutoff(np.zeros(0), 5, alpha=0.01) == -np.inf


def test_by_is_exact_at_the_threshold_with_millions_of_tests():
    """p-values sitting at their step-up thresholds, among 2e6 tests: scipy (float64) rejects
    them all. The float32 thresholds rejected none (and 11 x 11 with every saccade lost 2 of
    420,766 detections so); the concrete procedure is float64 now."""
    m, alpha, n_low = 2_000_000, 0.01, 1000
    k = np.arange(1, n_low + 1)
    threshold = k * alpha / (m * np.sum(1.0 / np.arange(1, m + 1)))
    low = threshold.astype(np.float32)
    low = np.where(low.astype(np.float64) > threshold, np.nextafter(low, np.float32(0)), low)
    p = np.random.default_rng(0).permutation(
        np.concatenate([low, np.random.default_rng(1).uniform(0.05, 1, m - n_low).astype(np.float32)]))
    want = scipy_by(p.astype(np.float64), np.ones(m, bool), alpha)
    assert want.sum() == n_low
    np.testing.assert_array_equal(np.asarray(benjamini_yekutieli(p, alpha=alpha)), want)


def test_by_by_hand():
    # m = 4, c(4) = 25/12: thresholds k * 0.05 / (4 * 25/12) = 0.006 k.
    p = np.array([[0.005, 0.5], [0.013, 0.0179]])  # 0.005 <= 0.006, 0.013 > 0.012 but 0.0179 <= 0.018
    np.testing.assert_array_equal(benjamini_yekutieli(p, alpha=0.05), [[True, False], [True, True]])
    np.testing.assert_array_equal(benjamini_yekutieli(np.array([0.0061, 0.9]), alpha=0.01 * 1.5), [False, False])
    # The same first p-value alone (m = 1, c = 1) is rejected; untested entries are no hypotheses.
    np.testing.assert_array_equal(benjamini_yekutieli(p, alpha=0.05, tested=np.array([[True, False], [False, False]])),
                                  [[True, False], [False, False]])
    assert benjamini_yekutieli(np.zeros((0,)), alpha=0.1).shape == (0,)


@pytest.mark.parametrize(
    ("p", "kwargs", "match"),
    [
        (np.array([0.5, 1.5]), {}, "probability"),
        (np.array([0.5, np.nan]), {}, "probability"),
        (np.array([0.5, 0.1]), {"alpha": 0.0}, "alpha"),
        (np.array([0.5, 0.1]), {"alpha": 1.0}, "alpha"),
        (np.array([0.5, 0.1]), {"tested": np.array([True])}, "tested"),
        (np.array([0.5, 0.1]), {"tested": np.array([1, 0])}, "tested"),
    ],
)
def test_by_bad_input_raises(p, kwargs, match):
    with pytest.raises(ValueError, match=match):
        benjamini_yekutieli(p, **kwargs)


# --------------------------------------------------------------------- coupling_metrics
LAYOUT = RetinaLayout(grid=3, rf_size=2, decimation=(1, 1), n_states=(3, 3))
SACCADES = saccade_set(LAYOUT)
TARGET = coupled_targets(LAYOUT, SACCADES)  # (8, 9)
A = LAYOUT.n_rf


def hand_stats(p, z, nmi_mm, dof):
    zeros = np.zeros((len(SACCADES), A, A), np.float32)
    return BlockStatistics(np.asarray(nmi_mm, np.float32), zeros, zeros, zeros, np.asarray(dof, np.int32),
                           np.asarray(p, np.float32), np.log(np.asarray(p, np.float32)), np.asarray(z, np.float32))


def test_coupling_metrics_by_hand():
    q, a = np.nonzero(TARGET >= 0)
    b = TARGET[q, a]
    n_true = len(q)
    assert n_true == 40  # 6 for each diagonal saccade, 4 for each other
    shape = (len(SACCADES), A, A)
    p = np.ones(shape)
    p[q, a, b] = 1e-12
    p[q[0], a[0], b[0]] = 0.5  # one coupling missed
    p[0, 0, 5] = 1e-12  # one false coupling found (TARGET[0, 0] = -1: RF 0 leaves the retina)
    dof = np.ones(shape, int)
    dof[1, 2, 2] = 0  # untestable: not a hypothesis
    z = np.zeros(shape)
    z[q, a, b] = 5.0
    z[q[1], a[1], (b[1] + 1) % A] = 6.0  # one row whose argmax of z is wrong
    nmi_mm = np.full(shape, -0.5)
    nmi_mm[q, a, b] = 0.3
    nmi_mm[q[2:4], a[2:4], (b[2:4] + 2) % A] = 0.9  # two rows whose argmax of nmi_mm is wrong
    m = coupling_metrics(hand_stats(p, z, nmi_mm, dof), LAYOUT, SACCADES)
    assert m["n_couplings_tested"] == np.prod(shape) - 1
    assert m["n_couplings_detected"] == n_true  # n_true - 1 true + 1 false
    assert m["coupling_precision"] == pytest.approx((n_true - 1) / n_true)
    assert m["coupling_recall"] == pytest.approx((n_true - 1) / n_true)
    assert m["structure_recovery_significance"] == pytest.approx((n_true - 1) / n_true)
    assert m["structure_recovery_miller_madow"] == pytest.approx((n_true - 2) / n_true)
    expected_graph = sorted([[int(i), int(j), int(k)] for i, j, k in zip(q[1:], a[1:], b[1:], strict=True)]
                            + [[0, 0, 5]])
    assert m["coupling_graph"] == expected_graph
    assert all(type(v) is int for t in m["coupling_graph"] for v in t)  # JSON-ready
    assert m["coupling_alpha"] == 0.01

    # Nothing detected: precision 1 (no false discovery), recall 0.
    none = coupling_metrics(hand_stats(np.ones(shape), z, nmi_mm, dof), LAYOUT, SACCADES)
    assert none["coupling_precision"] == 1.0 and none["coupling_recall"] == 0.0 and none["coupling_graph"] == []


def test_coupling_metrics_bad_shape():
    s = hand_stats(np.ones((8, A, A)), np.zeros((8, A, A)), np.zeros((8, A, A)), np.ones((8, A, A)))
    with pytest.raises(ValueError, match=r"stats\.nmi_miller_madow has shape"):
        coupling_metrics(s, LAYOUT, SACCADES[:3])
    with pytest.raises(ValueError, match="alpha"):
        coupling_metrics(s, LAYOUT, SACCADES, alpha=2.0)


def simulated_counts(rng, n_transitions, leak=0.0):
    """(Q, S, S) counts where RF b* receives RF a's state under saccade q (a copy, or with
    probability ``leak`` a fresh state), every other post-saccadic state fresh and independent."""
    n_states = LAYOUT.rf_n_states
    s, off = sum(n_states), LAYOUT.state_offsets
    counts = np.zeros((len(SACCADES), s, s), np.int64)
    for q in range(len(SACCADES)):
        pre = rng.integers(0, 3, (n_transitions, A))
        post = rng.integers(0, 3, (n_transitions, A))
        for a in np.flatnonzero(TARGET[q] >= 0):
            keep = rng.random(n_transitions) >= leak
            post[keep, TARGET[q, a]] = pre[keep, a]
        rows = np.broadcast_to((pre + off)[:, :, None], (n_transitions, A, A))
        cols = np.broadcast_to((post + off)[:, None, :], (n_transitions, A, A))
        np.add.at(counts[q], (rows, cols), 1)
    return counts


def test_coupling_metrics_on_simulated_couplings():
    """Copied states on the true couplings, independent states elsewhere: every rule recovers the graph."""
    counts = simulated_counts(np.random.default_rng(5), 3000, leak=0.7)
    m = coupling_metrics(block_statistics(counts, LAYOUT.rf_n_states), LAYOUT, SACCADES)
    assert m["coupling_recall"] == 1.0 and m["coupling_precision"] == 1.0
    assert m["structure_recovery_significance"] == 1.0 and m["structure_recovery_miller_madow"] == 1.0
    assert m["n_couplings_tested"] == len(SACCADES) * A * A
    q, a = np.nonzero(TARGET >= 0)
    assert m["coupling_graph"] == sorted([[int(i), int(j), int(TARGET[i, j])] for i, j in zip(q, a, strict=True)])


def test_coupling_metrics_under_the_null_controls_false_discoveries():
    """No coupling at all (every state fresh): BY at 0.01 detects at most a rare false coupling."""
    counts = simulated_counts(np.random.default_rng(6), 500, leak=1.0)
    stats_ = block_statistics(counts, LAYOUT.rf_n_states)
    m = coupling_metrics(stats_, LAYOUT, SACCADES)
    assert m["n_couplings_detected"] <= 1 and m["coupling_recall"] <= 1 / 40
    assert float(jnp.min(stats_.p_value)) > 1e-7  # the null holds: nothing stands out


def test_by_counts_only_the_tested_entries_in_c_m():
    """m = 1 tested hypothesis: c(1) = 1 and the threshold is alpha itself, so 0.04 <= 0.05 is
    rejected (c(2) = 1.5, from counting the untested entry, would give 0.033 and reject nothing)."""
    got = benjamini_yekutieli(np.array([0.04, 0.5]), alpha=0.05, tested=np.array([True, False]))
    np.testing.assert_array_equal(got, [True, False])
    np.testing.assert_array_equal(got, scipy_by(np.array([0.04, 0.5]), np.array([True, False]), 0.05))
    # m = 3 of 6: c(3) = 11/6, thresholds k * 0.05 / (3 * 11/6) = 0.00909 k: all three are below theirs.
    # c(4) = 25/12 would give 0.008 k, above none of them.
    p = np.array([0.0085, 0.9, 0.0175, 0.3, 0.026, 0.5])
    tested = np.array([True, False, True, False, True, False])
    got = benjamini_yekutieli(p, alpha=0.05, tested=tested)
    np.testing.assert_array_equal(got, tested)
    np.testing.assert_array_equal(got, scipy_by(p, tested, 0.05))


def test_precision_and_recall_differ_by_hand():
    """One miss and two false detections: precision 39/41 and recall 39/40 (the hand case above
    has precision = recall, so it cannot tell them apart)."""
    q, a = np.nonzero(TARGET >= 0)
    b = TARGET[q, a]
    shape = (len(SACCADES), A, A)
    p = np.ones(shape)
    p[q, a, b] = 1e-12
    p[q[5], a[5], b[5]] = 0.5  # the miss
    p[0, 0, 5] = p[0, 0, 6] = 1e-12  # two false detections: RF 0 leaves the retina under saccade 0
    zeros = np.zeros(shape)
    m = coupling_metrics(hand_stats(p, zeros, zeros, np.ones(shape, int)), LAYOUT, SACCADES)
    assert len(q) == 40 and m["n_couplings_detected"] == 41
    assert m["coupling_precision"] == pytest.approx(39 / 41)
    assert m["coupling_recall"] == pytest.approx(39 / 40)


MIXED = RetinaLayout(grid=3, rf_size=2, decimation=(1, 2), n_states=(3, 3))  # fovea (RF 4) fine, the ring coarse


@pytest.mark.parametrize("right_on", ["same", "cross"])
def test_resolution_classes_of_structure_recovery(right_on):
    """Scores whose row argmax is b* on every same-resolution coupling (ring to ring) and wrong on
    every cross-resolution one (to or from the fovea), or the mirror: 1.0 and 0.0 (or 0.0 and 1.0)."""
    saccades = saccade_set(MIXED)
    target = coupled_targets(MIXED, saccades)
    q, a = np.nonzero(target >= 0)
    b = target[q, a]
    same = (a == 4) == (b == 4)  # both in the ring (the fovea never lands on itself)
    assert same.sum() and (~same).sum() and ((a == 4) & ~same).sum() and ((b == 4) & ~same).sum()
    right = same if right_on == "same" else ~same
    score = np.zeros((len(saccades), MIXED.n_rf, MIXED.n_rf))
    score[q, a, np.where(right, b, (b + 1) % MIXED.n_rf)] = 1.0
    want = {"": right.mean(), "_same_resolution": float(right_on == "same"),
            "_cross_resolution": float(right_on == "cross")}
    got = structure_metrics(score, MIXED, saccades)
    ones = np.ones(score.shape)
    got_c = coupling_metrics(hand_stats(ones, score, score, ones.astype(int)), MIXED, saccades)
    for suffix, value in want.items():
        assert got["structure_recovery" + suffix] == pytest.approx(value), suffix
        assert got_c["structure_recovery_significance" + suffix] == pytest.approx(value), suffix
        assert got_c["structure_recovery_miller_madow" + suffix] == pytest.approx(value), suffix


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), slab=st.integers(1, 9))
def test_coupling_metrics_read_slab_by_slab_are_the_whole(seed, slab):
    """Statistics read a few saccades at a time (as a streamed run's store is) give the same
    metrics and graph, bit for bit, as the whole arrays."""
    counts = simulated_counts(np.random.default_rng(seed), 300, leak=float(np.random.default_rng(seed).uniform()))
    stats_ = jax.tree.map(np.asarray, block_statistics(counts, LAYOUT.rf_n_states))
    assert coupling_metrics(stats_, LAYOUT, SACCADES, slab=slab) == coupling_metrics(stats_, LAYOUT, SACCADES)


def _structure_means_reference(mi, layout, saccades):
    """The two MI means as the metrics took them in one float64 pass over masked copies."""
    target = coupled_targets(layout, saccades)
    mi64 = np.asarray(mi, np.float64)
    coupled = np.zeros(mi64.shape, bool)
    q, a = np.nonzero(target >= 0)
    coupled[q, a, target[q, a]] = True
    return float(mi64[coupled].mean()), float(mi64[~coupled].mean()), np.argmax(mi64, axis=2)


def test_structure_metrics_in_slabs_of_saccades_bit_for_bit_in_one_and_in_bounded_memory(monkeypatch):
    """At 21 x 21 with every saccade the one-pass means took a float64 copy of the (Q, A, A) MI and
    another of its uncoupled cells: 1.4 GB above the run's peak, the largest of the whole run."""
    import tracemalloc

    import sensorimotor_jax.metrics as metrics

    layout = RetinaLayout(grid=15, rf_size=1, decimation=(1,) * 8, n_states=(2,) * 8)
    saccades = saccade_set(layout, "all")
    mi = np.random.default_rng(0).random((len(saccades), layout.n_rf, layout.n_rf), dtype=np.float32)
    coupled_mean, uncoupled_mean, argmax = _structure_means_reference(mi, layout, saccades)
    whole = structure_metrics(mi, layout, saccades)  # 11.3e6 cells: one slab, NumPy's mean as before
    assert (whole["coupled_mi_mean"], whole["uncoupled_mi_mean"]) == (coupled_mean, uncoupled_mean)
    q, a = np.nonzero(coupled_targets(layout, saccades) >= 0)
    assert whole["structure_recovery"] == np.mean(argmax[q, a] == coupled_targets(layout, saccades)[q, a])
    monkeypatch.setattr(metrics, "_MEAN_CELLS", 8 * layout.n_rf**2, raising=False)  # slabs of 8 saccades
    tracemalloc.start()
    try:
        sliced = structure_metrics(mi, layout, saccades)
        peak = tracemalloc.get_traced_memory()[1]  # the finite check's (Q, A, A) bool is a quarter of the MI
    finally:
        tracemalloc.stop()
    assert sliced["coupled_mi_mean"] == coupled_mean
    assert sliced["uncoupled_mi_mean"] == pytest.approx(uncoupled_mean, rel=1e-13)
    assert {k: v for k, v in sliced.items() if "mi_mean" not in k} == \
        {k: v for k, v in whole.items() if "mi_mean" not in k}
    assert peak < 0.4 * mi.nbytes, f"{peak / 2**20:.1f} MiB for {mi.nbytes / 2**20:.1f} MiB of MI"
