"""The structure map on perfect and corrupted couplings, and its parts against loops."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from sensorimotor_jax import map_scores, map_structure
from sensorimotor_jax.retina import RetinaLayout, coupled_targets, saccade_set

GRID7 = np.stack(np.divmod(np.arange(49), 7), axis=1).astype(float)


def true_couplings(layout, kind="layer1"):
    sac = saccade_set(layout, kind)
    target = coupled_targets(layout, sac)
    q, a = np.nonzero(target >= 0)
    return np.stack([q, a, target[q, a]], axis=1), sac


def corrupt(cp, n_rf, frac, rng):
    """Replace the target of a fraction of the couplings by a random other RF; returns (couplings, wrong)."""
    out = cp.copy()
    wrong = rng.random(len(cp)) < frac
    out[wrong, 2] = (out[wrong, 2] + rng.integers(1, n_rf, wrong.sum())) % n_rf
    return out, wrong


def true_degree(cp, wrong, n_rf):
    ok = ~wrong
    return np.bincount(cp[ok, 1], minlength=n_rf) + np.bincount(cp[ok, 2], minlength=n_rf)


# --------------------------------------------------------------------------- couplings
def test_argmax_couplings_matches_a_loop(rng):
    score = rng.normal(size=(3, 5, 5))
    cp, w = map_structure.argmax_couplings(score)
    rows = [(q, a, int(np.argmax(score[q, a]))) for q in range(3) for a in range(5)]
    assert cp.tolist() == [list(r) for r in rows]
    np.testing.assert_array_equal(w, [max(score[q, a].max(), 0.0) for q in range(3) for a in range(5)])
    cp, w = map_structure.argmax_couplings(score, min_score=1.0)
    assert (score[cp[:, 0], cp[:, 1], cp[:, 2]] > 1.0).all() and (w > 1.0).all()
    with pytest.raises(ValueError, match="shape"):
        map_structure.argmax_couplings(score[0])


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_rf=st.integers(2, 7), n_motors=st.integers(1, 4), k=st.integers(0, 40),
       block_rows=st.sampled_from([1, 3, 17, 1 << 20]), one_target=st.booleans())
def test_coupling_support_matches_brute_force(seed, n_rf, n_motors, k, block_rows, one_target):
    # block_rows: the couplings' squares are found a block at a time (bounded memory at 21 x 21).
    # one_target: each (q, a) has at most one target (argmax couplings), which a table lookup serves.
    map_structure._SUPPORT_ROWS, saved = block_rows, map_structure._SUPPORT_ROWS
    try:
        _check_support(seed, n_rf, n_motors, k, one_target)
    finally:
        map_structure._SUPPORT_ROWS = saved


def _check_support(seed, n_rf, n_motors, k, one_target=False):
    rng = np.random.default_rng(seed)
    cp = np.stack([rng.integers(0, n_motors, k), rng.integers(0, n_rf, k), rng.integers(0, n_rf, k)], axis=1)
    if one_target:  # keep one target per (q, a), and repeat some rows (duplicates are allowed)
        cp = cp[np.unique(cp[:, :2], axis=0, return_index=True)[1]]
        cp = np.concatenate([cp, cp[: len(cp) // 3]])
    links = {tuple(c) for c in cp.tolist()}

    def targets(q, a):
        return {b for (qq, aa, b) in links if (qq, aa) == (q, a)}

    want = [sum(any(c in targets(qp, b) for d in targets(qp, a) for c in targets(q, d))
                for qp in range(n_motors) if qp != q) for q, a, b in cp.tolist()]
    np.testing.assert_array_equal(map_structure.coupling_support(cp.reshape(-1, 3), n_rf, n_motors), want)


def test_coupling_support_of_true_couplings_counts_the_squares_inside_the_retina():
    layout = RetinaLayout(grid=5, rf_size=2, decimation=(1, 1, 1), n_states=(2, 2, 2))
    cp, sac = true_couplings(layout)
    support = map_structure.coupling_support(cp, layout.n_rf, len(sac))
    inside = lambda rc: (0 <= rc[0] < 5) and (0 <= rc[1] < 5)  # noqa: E731
    for (q, a, _), s in zip(cp.tolist(), support.tolist()):
        start = layout.rf_rowcol[a]
        # square a -> a + v_q' -> a + v_q' + v_q, with a + v_q + v_q' inside too
        want = sum(inside(start + sac[qp]) and inside(start + sac[qp] + sac[q]) for qp in range(len(sac)) if qp != q)
        assert s == want


# --------------------------------------------------------------------------- the structure map
def test_structure_map_from_perfect_couplings_is_exact():
    layout = RetinaLayout()
    cp, sac = true_couplings(layout)
    m = map_structure.structure_map(cp, layout.n_rf, len(sac))
    true = layout.rf_rowcol.astype(float)
    assert map_scores.procrustes_disparity(true, m.positions) < 1e-9
    assert m.inliers.all() and m.placed.all()
    np.testing.assert_allclose(m.positions.mean(0), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cov(m.positions.T, bias=True), np.eye(2), atol=1e-12)
    np.testing.assert_allclose(m.positions[cp[:, 2]] - m.positions[cp[:, 1]], m.saccade_vectors[cp[:, 0]], atol=1e-9)
    # positions and saccade vectors share one frame: the same similarity maps both onto the truth
    both_true = np.concatenate([true - true.mean(0), sac.astype(float)])
    assert map_scores.procrustes_disparity(both_true, np.concatenate([m.positions, m.saccade_vectors])) < 1e-9


@pytest.mark.parametrize("grid, kind", [(5, "all"), (9, "layer1")])
def test_structure_map_other_retinas(grid, kind):
    layout = RetinaLayout(grid=grid, rf_size=1, decimation=(1,) * ((grid + 1) // 2), n_states=(2,) * ((grid + 1) // 2))
    cp, sac = true_couplings(layout, kind)
    m = map_structure.structure_map(cp, layout.n_rf, len(sac))
    assert map_scores.procrustes_disparity(layout.rf_rowcol, m.positions) < 1e-9


def test_structure_map_with_30_percent_wrong_couplings_is_exact():
    layout = RetinaLayout()
    cp, sac = true_couplings(layout)
    bad, wrong = corrupt(cp, layout.n_rf, 0.3, np.random.default_rng(7))
    assert 0.25 < wrong.mean() < 0.35 and true_degree(cp, wrong, 49).min() >= 2
    m = map_structure.structure_map(bad, layout.n_rf, len(sac))
    assert map_scores.procrustes_disparity(layout.rf_rowcol, m.positions) < 1e-3
    np.testing.assert_array_equal(m.inliers, ~wrong)  # exactly the true couplings agree
    assert m.placed.all()
    # least squares on every coupling, without the robust rounds, is far off
    plain = map_structure._spectral_fit(bad, np.ones(len(bad)), np.ones(49, bool), len(sac))
    assert map_scores.procrustes_disparity(layout.rf_rowcol, plain) > 0.05


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_rf=st.integers(2, 12), n_motors=st.integers(1, 6), k=st.integers(1, 80))
def test_reduced_form_from_sums_is_the_dense_form(seed, n_rf, n_motors, k):
    """What a large spectral fit sums in O(m^2 + Q m) memory: the dense design's form, in a float64 loop."""
    rng = np.random.default_rng(seed)
    q, a, b = rng.integers(0, n_motors, k), rng.integers(0, n_rf, k), rng.integers(0, n_rf, k)
    w = rng.uniform(0, 3, k) * (rng.random(k) > 0.2)
    d = np.zeros((k, n_rf))
    for i in range(k):
        d[i, b[i]] += 1.0
        d[i, a[i]] -= 1.0
    want = np.zeros((n_rf, n_rf))
    for g in range(n_motors):
        rows = q == g
        if w[rows].sum() > 0:
            mean = (w[rows, None] * d[rows]).sum(axis=0) / w[rows].sum()
            for i in np.flatnonzero(rows):
                want += w[i] * np.outer(d[i] - mean, d[i] - mean)
    got = map_structure._reduced_form(a, b, q, w, n_rf, n_motors)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * max(1.0, np.abs(want).max()))


def test_structure_map_from_the_summed_form_is_exact_too(monkeypatch):
    """Past _DENSE_FORM_BYTES (21 x 21 with every saccade: 1.3 GB of dense design) the seed fit sums its form;
    the map is as exact, with 30% wrong couplings."""
    layout = RetinaLayout()
    cp, sac = true_couplings(layout)
    bad, wrong = corrupt(cp, layout.n_rf, 0.3, np.random.default_rng(7))
    monkeypatch.setattr(map_structure, "_DENSE_FORM_BYTES", 0)
    m = map_structure.structure_map(bad, layout.n_rf, len(sac))
    assert map_scores.procrustes_disparity(layout.rf_rowcol, m.positions) < 1e-3
    np.testing.assert_array_equal(m.inliers, ~wrong)
    cp5, sac5 = true_couplings(RetinaLayout(grid=5, rf_size=1, decimation=(1, 1, 1), n_states=(2, 2, 2)), "all")
    m5 = map_structure.structure_map(cp5, 25, len(sac5))
    assert map_scores.procrustes_disparity(RetinaLayout(grid=5, rf_size=1, decimation=(1, 1, 1),
                                                n_states=(2, 2, 2)).rf_rowcol, m5.positions) < 1e-9


def test_structure_map_refits_a_few_times_however_many_outliers(monkeypatch):
    """The trimmed fit dropped one coupling per refit: 411 refits for the 1083 wrong couplings
    of a 9 x 9 retina with every saccade, more than 10 minutes at 11 x 11. It now drops the worst
    tenth of each saccade's at once, and still finds exactly the true couplings."""
    layout = RetinaLayout(grid=9, rf_size=1, decimation=(1,) * 5, n_states=(2,) * 5)
    cp, sac = true_couplings(layout, "all")
    bad, wrong = corrupt(cp, layout.n_rf, 0.3, np.random.default_rng(7))
    calls = []
    pinv = map_structure._gram_pinv  # one call per refit
    monkeypatch.setattr(map_structure, "_gram_pinv", lambda *a, **k: calls.append(1) or pinv(*a, **k))
    m = map_structure.structure_map(bad, layout.n_rf, len(sac))
    assert len(calls) < 60, f"{len(calls)} refits for {wrong.sum()} wrong couplings"
    np.testing.assert_array_equal(m.inliers, ~wrong)
    assert map_scores.procrustes_disparity(layout.rf_rowcol, m.positions) < 1e-9


def _best_site_loop(pos, wc, p, occupied, tau):
    """_best_site in plain loops: each candidate's cluster (within tau) and its weight; of the heaviest, the first
    whose site is free of the occupied RFs, else the first."""
    if len(pos) == 0:
        return None
    members = [[j for j in range(len(pos)) if math.dist(pos[i], pos[j]) < tau] for i in range(len(pos))]
    score = [math.fsum(wc[j] for j in m) for m in members]
    best = None
    for i in range(len(pos)):
        if score[i] >= max(score) * (1 - 1e-12):
            site = pos[members[i]].mean(axis=0)
            key = (score[i], all(math.dist(p[o], site) >= tau for o in np.flatnonzero(occupied)))
            if best is None or key > best[0]:
                best = (key, site)
    return best


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(0, 30), n_sites=st.integers(1, 4), spread=st.sampled_from([0.0,
       1e-9, 0.3]))
def test_best_site_matches_a_loop(seed, k, n_sites, spread):
    """Candidates in a few clusters (exact, tight or loose), weights of a few exact values (ties between clusters)."""
    rng = np.random.default_rng(seed)
    sites = rng.permutation(16)[:n_sites, None] // [4, 1] % 4 * 1.0  # distinct sites of a 4 x 4 grid
    if rng.random() < 0.5:  # clusters of equal weight: the tie goes to the first free site
        pos, wc = np.repeat(sites, k // n_sites + 1, axis=0), np.ones(n_sites * (k // n_sites + 1))
    else:
        pos, wc = sites[rng.integers(0, n_sites, k)], rng.choice([0.5, 1.0, 2.0], k)  # sums exact in any order
    pos = pos + spread * rng.standard_normal(pos.shape)
    p = np.concatenate([sites[:2], rng.integers(0, 4, (6 - len(sites[:2]), 2))]).astype(float)
    occupied = rng.random(6) < 0.5
    got, want = map_structure._best_site(pos, wc, p, occupied, 0.6), _best_site_loop(pos, wc, p, occupied, 0.6)
    if want is None:
        assert got is None
    else:
        assert got[0] == want[0]
        np.testing.assert_allclose(got[1], want[1], rtol=0, atol=1e-12)


def near_miss(cp, layout, frac, rng):
    """Move the target of a fraction of the couplings to a grid neighbour of it (not the source): (couplings, wrong)."""
    out, wrong = cp.copy(), np.zeros(len(cp), bool)
    rc, g = layout.rf_rowcol, layout.grid
    for i in np.flatnonzero(rng.random(len(cp)) < frac):
        r, c = rc[cp[i, 2]] + [(0, 1), (1, 0), (0, -1), (-1, 0)][rng.integers(4)]
        if 0 <= r < g and 0 <= c < g and r * g + c != cp[i, 1]:
            out[i, 2], wrong[i] = r * g + c, True
    return out, wrong


@pytest.mark.parametrize("grid", [9, 11])
def test_structure_map_with_every_saccade_drops_near_misses_at_once(grid, monkeypatch):
    """With every saccade the median saccade spans several RFs. Half of it (the old tolerance) let a coupling to a
    neighbour of its true target count as agreeing, the trimmed fit then spent its 300 refits on them, and the map
    of 9 x 9 and larger retinas with every saccade was the placement only (disparity 1e-2 at 11 x 11, 150 s of the
    21 x 21 run). The tolerance is held under the shortest saccades, and one refit is exact."""
    layout = RetinaLayout(grid=grid, rf_size=1, decimation=(1,) * ((grid + 1) // 2), n_states=(2,) * ((grid + 1) // 2))
    cp, sac = true_couplings(layout, "all")
    bad, wrong = near_miss(cp, layout, 0.3, np.random.default_rng(grid))
    assert 0.2 < wrong.mean() < 0.3
    calls = []
    pinv = map_structure._gram_pinv  # one call per refit
    monkeypatch.setattr(map_structure, "_gram_pinv", lambda *a, **k: calls.append(1) or pinv(*a, **k))
    m = map_structure.structure_map(bad, layout.n_rf, len(sac))
    np.testing.assert_array_equal(m.inliers, ~wrong)
    assert map_scores.procrustes_disparity(layout.rf_rowcol, m.positions) < 1e-20
    assert len(calls) <= 8, f"{len(calls)} refits"


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(seed=st.integers(0, 2**32 - 1), frac=st.floats(0.05, 0.3))
def test_structure_map_recovers_the_layout_whenever_two_true_couplings_per_rf_survive(seed, frac):
    layout = RetinaLayout()
    cp, sac = true_couplings(layout)
    bad, wrong = corrupt(cp, layout.n_rf, frac, np.random.default_rng(seed))
    assume(true_degree(cp, wrong, 49).min() >= 2)  # else an RF is ambiguous from the couplings alone
    m = map_structure.structure_map(bad, layout.n_rf, len(sac))
    assert map_scores.procrustes_disparity(layout.rf_rowcol, m.positions) < 1e-3


def test_structure_map_ignores_a_hub_of_wrong_couplings():
    """Many RFs seem to feed one RF (a biased MI favours a high-entropy target): one per (q, a) is wrong."""
    layout = RetinaLayout()
    cp, sac = true_couplings(layout)
    rng = np.random.default_rng(3)
    bad = cp.copy()
    hub = rng.random(len(cp)) < 0.35
    bad[hub, 2] = layout.fovea
    m = map_structure.structure_map(bad, layout.n_rf, len(sac))
    assert map_scores.procrustes_disparity(layout.rf_rowcol, m.positions) < 1e-3


@pytest.mark.parametrize("score", ["z", "nmi"])
def test_structure_map_on_the_argmax_couplings_of_a_noise_run(score):
    """Regression: the argmax couplings of every (q, a) from a pipeline run (7x7 retina, 8 saccades, noise, 10
    environments x 2e4 saccades; z or plug-in NMI), unweighted. 40% (nmi: 47%) are wrong: the 80 (q, a) whose
    content leaves the retina, and, for nmi, nearly all the rest into the fovea (a hub). Without the mutual-best
    seeds the nmi map fails (disparity 0.8); without the growth from one RF the z map does (0.02)."""
    rows = np.load(__file__.rsplit("/", 1)[0] + "/data/visual_field_noise_argmax.npz")
    k = np.arange(392)
    cp = np.stack([k // 49, k % 49, rows[f"{score}_b"].astype(np.int64)], axis=1)
    layout = RetinaLayout()
    correct = coupled_targets(layout, saccade_set(layout))[cp[:, 0], cp[:, 1]] == cp[:, 2]
    assert 0.5 < correct.mean() < 0.62
    m = map_structure.structure_map(cp, 49, 8)
    assert map_scores.procrustes_disparity(layout.rf_rowcol, m.positions) < 1e-3
    assert not (m.inliers & ~correct).any()


def test_structure_map_weights_decide_and_zero_weight_is_ignored(rng):
    layout = RetinaLayout()
    cp, sac = true_couplings(layout)
    bad, wrong = corrupt(cp, layout.n_rf, 0.45, np.random.default_rng(11))
    w = np.where(wrong, rng.uniform(0.0, 0.3, len(cp)), rng.uniform(0.5, 1.0, len(cp)))
    m = map_structure.structure_map(bad, layout.n_rf, len(sac), w)
    assert map_scores.procrustes_disparity(layout.rf_rowcol, m.positions) < 1e-3
    # garbage at weight 0 changes nothing
    junk = np.stack([rng.integers(0, 8, 50), rng.integers(0, 49, 50), rng.integers(0, 49, 50)], axis=1)
    again = map_structure.structure_map(np.concatenate([cp, junk]), 49, 8,
                                        np.concatenate([np.ones(len(cp)), np.zeros(50)]))
    exact = map_structure.structure_map(cp, 49, 8)
    np.testing.assert_allclose(again.positions, exact.positions, atol=1e-9)
    assert not again.inliers[len(cp):].any()


def test_structure_map_counts_a_repeated_coupling_once():
    layout = RetinaLayout()
    cp, sac = true_couplings(layout)
    bad, wrong = corrupt(cp, layout.n_rf, 0.3, np.random.default_rng(7))
    twice = np.concatenate([bad, bad[:100]])
    m = map_structure.structure_map(twice, layout.n_rf, len(sac))
    assert map_scores.procrustes_disparity(layout.rf_rowcol, m.positions) < 1e-3
    np.testing.assert_array_equal(m.inliers, np.concatenate([~wrong, ~wrong[:100]]))


def test_structure_map_fixes_an_anisotropic_layout_only_up_to_an_affine_map():
    """A 3 x 9 block of RFs: the couplings cannot tell it from a square; whitening squeezes it."""
    rows, cols = np.divmod(np.arange(27), 9)
    rc = np.stack([rows, cols], axis=1)
    index = {tuple(x): i for i, x in enumerate(rc.tolist())}
    sac = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0)]
    cp = [(q, a, index[(r + dr, c + dc)]) for q, (dr, dc) in enumerate(sac) for a, (r, c) in enumerate(rc.tolist())
          if (r + dr, c + dc) in index]
    m = map_structure.structure_map(np.array(cp), 27, len(sac))
    assert map_scores.affine_disparity(rc, m.positions) < 1e-9
    assert map_scores.procrustes_disparity(rc, m.positions) > 0.1


def test_structure_map_refuses_bad_input():
    cp, _ = true_couplings(RetinaLayout())
    with pytest.raises(ValueError, match=r"\(K, 3\)"):
        map_structure.structure_map(cp[:, :2], 49, 8)
    with pytest.raises(ValueError, match="column 1"):
        map_structure.structure_map(np.array([[0, 49, 1], [0, 1, 2]]), 49, 8)
    with pytest.raises(ValueError, match="integers"):
        map_structure.structure_map(cp + 0.5, 49, 8)
    with pytest.raises(ValueError, match="weights"):
        map_structure.structure_map(cp, 49, 8, -np.ones(len(cp)))
    with pytest.raises(ValueError, match="weights must have shape"):
        map_structure.structure_map(cp, 49, 8, np.ones(3))
    with pytest.raises(ValueError, match="n_rf"):
        map_structure.structure_map(cp, 0, 8)
    chain = np.array([[0, a, a + 1] for a in range(9)])  # one saccade along a line of RFs
    with pytest.raises(ValueError, match="2-D"):
        map_structure.structure_map(chain, 10, 1)


def test_the_gram_inverse_gives_the_pseudo_inverse_fit(rng):
    """Residuals and leverages from _gram_pinv (Cholesky with one position held) equal those of
    the Moore-Penrose pseudo-inverse (numpy.linalg.pinv of the design), connected or not."""
    for n_rf, n_q, connected in ((12, 5, True), (12, 5, False)):
        rows = []
        for _ in range(60):
            a, b = rng.choice(n_rf // (1 if connected else 2), 2, replace=False)
            if not connected and rng.random() < 0.5:
                a, b = a + n_rf // 2, b + n_rf // 2  # two components
            rows.append((rng.integers(n_q), a, b))
        design = np.zeros((len(rows), n_rf + n_q))
        for k, (q, a, b) in enumerate(rows):
            design[k, b] += 1
            design[k, a] -= 1
            design[k, n_rf + q] = -1
        w = rng.random(len(rows)) + 0.5
        a_w = design * np.sqrt(w)[:, None]
        rhs = rng.standard_normal((len(rows), 2)) * np.sqrt(w)[:, None]
        ref = np.linalg.pinv(a_w)
        mine = map_structure._gram_pinv(a_w.T @ a_w, n_rf)
        np.testing.assert_allclose(a_w @ (mine @ (a_w.T @ rhs)), a_w @ (ref @ rhs), atol=1e-8)
        np.testing.assert_allclose(np.einsum("ij,jk,ik->i", a_w, mine, a_w), np.diag(a_w @ ref), atol=1e-8)


def test_structure_map_within_a_refit_budget_keeps_its_placement(monkeypatch):
    """When no exact subset is found within the refit budget (here none at all), the map is the
    consensus placement: close, not exact, and no error."""
    layout = RetinaLayout(grid=7, rf_size=1, decimation=(1,) * 4, n_states=(2,) * 4)
    cp, sac = true_couplings(layout, "all")
    bad, wrong = corrupt(cp, layout.n_rf, 0.3, np.random.default_rng(7))
    monkeypatch.setattr(map_structure, "_MAX_REFITS", 0)
    m = map_structure.structure_map(bad, layout.n_rf, len(sac))
    assert m.placed.all() and m.inliers.sum() < (~wrong).sum()  # the fit gave up: fewer inliers
    assert map_scores.procrustes_disparity(layout.rf_rowcol, m.positions) < 0.05
