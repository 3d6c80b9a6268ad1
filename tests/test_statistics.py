"""block_statistics against scipy's G test, a float64 loop, closed-form chi2 tails, and calibration on null data."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import optimize, special, stats

from sensorimotor_jax.information import normalized_mutual_information
from sensorimotor_jax.statistics import BlockStatistics, _chi2_test, block_statistics

# One table shape for most tests, so that block_statistics compiles few programs.
N_STATES = (3, 4, 2, 5)
S = sum(N_STATES)
Q = 3
EDGES = np.concatenate([[0], np.cumsum(N_STATES)])
FIELDS = ("nmi", "nmi_miller_madow", "mi", "mi_miller_madow", "g", "dof", "p_value", "log_p", "z")


def block(counts, q, a, b):
    return np.asarray(counts, np.float64)[q, EDGES[a] : EDGES[a + 1], EDGES[b] : EDGES[b + 1]]


# --------------------------------------------------------------------- references
def ref_block(table):
    """Every statistic of one contingency table, in float64, from the textbook formulas."""
    t = np.asarray(table, np.float64)
    n = t.sum()
    out = dict.fromkeys(FIELDS, 0.0)
    out.update(p_value=1.0, dof=0)
    if n == 0:
        return out
    n_i, n_j = t.sum(axis=1), t.sum(axis=0)
    k_a, k_b, k_ab = int((n_i > 0).sum()), int((n_j > 0).sum()), int((t > 0).sum())
    nz = t > 0
    e = np.outer(n_i, n_j) / n
    g = 2.0 * np.sum(t[nz] * np.log(t[nz] / e[nz]))
    dof = (k_a - 1) * (k_b - 1)
    pj = n_j[n_j > 0] / n
    h_b = -np.sum(pj * np.log(pj))
    mi = g / (2 * n) if dof else 0.0
    mi_mm = mi + (k_a + k_b - k_ab - 1) / (2 * n)
    out.update(g=g if dof else 0.0, dof=dof, mi=mi, mi_miller_madow=mi_mm)
    if k_b > 1:
        out["nmi"] = min(max(mi / h_b, 0.0), 1.0)
        out["nmi_miller_madow"] = min(max(mi_mm / (h_b + (k_b - 1) / (2 * n)), -1.0), 1.0)
    if dof:
        out.update(p_value=stats.chi2.sf(g, dof), log_p=closed_form_logsf(g, dof), z=ref_z(g, dof))
    return out


def ref_z(g, dof):
    """z with P(Z >= z) = P(chi2_dof >= g): scipy's isf / ppf where float64 holds the tail, else
    the root of log_ndtr(-z) = log p."""
    sf = stats.chi2.sf(g, dof)
    if sf > 0.5:
        return stats.norm.ppf(stats.chi2.cdf(g, dof))
    if sf > 1e-300:
        return stats.norm.isf(sf)
    log_p = closed_form_logsf(g, dof)
    return optimize.brentq(lambda t: special.log_ndtr(-t) - log_p, 0, 1e6, rtol=1e-14)


def ref_loop(counts, n_states=N_STATES):
    """ref_block over every (q, a, b): a dict of (Q, A, A) float64 arrays."""
    edges = np.concatenate([[0], np.cumsum(n_states)])
    a_n = len(n_states)
    out = {k: np.zeros((counts.shape[0], a_n, a_n)) for k in FIELDS}
    for q in range(counts.shape[0]):
        for a in range(a_n):
            for b in range(a_n):
                r = ref_block(np.asarray(counts)[q, edges[a] : edges[a + 1], edges[b] : edges[b + 1]])
                for k in FIELDS:
                    out[k][q, a, b] = r[k]
    return out


def transitions_table(rng, n_transitions, coupling=0.6):
    """(Q, S, S) counts of random transitions (marginals shared by all blocks of a saccade), by
    np.add.at; RF b's post state copies RF (b+1)'s pre state (mod its size) with prob ``coupling``."""
    a_n = len(N_STATES)
    out = np.zeros((Q, S, S), np.int64)
    for q in range(Q):
        pre = np.stack([rng.integers(0, n, n_transitions) for n in N_STATES], 1)
        post = np.stack([rng.integers(0, n, n_transitions) for n in N_STATES], 1)
        for b in range(a_n):
            copy = rng.random(n_transitions) < coupling
            post[copy, b] = pre[copy, (b + 1) % a_n] % N_STATES[b]
        rows = (pre + EDGES[:-1])[:, :, None]
        cols = (post + EDGES[:-1])[:, None, :]
        np.add.at(out[q], (np.broadcast_to(rows, (n_transitions, a_n, a_n)),
                           np.broadcast_to(cols, (n_transitions, a_n, a_n))), 1)
    return out


@pytest.fixture(scope="module")
def sparse_table():
    """Random blocks (each with its own marginals), zero rows and columns, and an unperformed saccade."""
    rng = np.random.default_rng(7)
    counts = rng.integers(0, 30, (Q, S, S)) * (rng.random((Q, S, S)) < 0.6)
    counts[:, 1, :] = 0  # state 1 of RF 0 never seen before a saccade
    counts[:, :, 5] = 0  # state 2 of RF 1 never seen after one
    counts[2] = 0  # saccade 2 never performed
    counts[1, EDGES[2] : EDGES[3], :] = 0  # under saccade 1 RF 2 is always in its state 0
    counts[1, EDGES[2], :] = rng.integers(1, 9, S)
    counts[0, EDGES[3] :, EDGES[2] : EDGES[3]] = [[2, 1], [1, 1], [1, 1], [1, 1], [1, 1]]  # nearly independent
    return counts


def as_np(stats_):
    return {k: np.asarray(getattr(stats_, k), np.float64) for k in stats_._fields}


# --------------------------------------------------------------------- against scipy / float64
def test_g_test_matches_scipy_chi2_contingency(sparse_table):
    got = as_np(block_statistics(sparse_table, N_STATES))
    n_compared = 0
    for q in range(Q):
        for a in range(len(N_STATES)):
            for b in range(len(N_STATES)):
                t = block(sparse_table, q, a, b)
                t = t[t.sum(axis=1) > 0][:, t.sum(axis=0) > 0]  # scipy refuses empty rows / columns
                if min(t.shape, default=0) < 2:
                    assert got["dof"][q, a, b] == 0 and got["g"][q, a, b] == 0 and got["p_value"][q, a, b] == 1
                    continue
                r = stats.chi2_contingency(t, lambda_="log-likelihood", correction=False)
                assert got["dof"][q, a, b] == r.dof
                np.testing.assert_allclose(got["g"][q, a, b], r.statistic, rtol=2e-6)
                np.testing.assert_allclose(got["p_value"][q, a, b], r.pvalue, rtol=2e-5, atol=1e-12)
                n_compared += 1
    assert n_compared > 20


def test_every_field_matches_float64_loop(sparse_table):
    got, ref = as_np(block_statistics(sparse_table, N_STATES)), ref_loop(sparse_table)
    for k in ("nmi_miller_madow", "mi", "mi_miller_madow"):
        np.testing.assert_allclose(got[k], ref[k], rtol=1e-5, atol=1e-7, err_msg=k)
    np.testing.assert_array_equal(got["dof"], ref["dof"])
    np.testing.assert_allclose(got["log_p"], ref["log_p"], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(got["z"], ref["z"], rtol=1e-5, atol=2e-6)
    assert (ref["mi_miller_madow"] < 0).any()  # the case that must not be clipped


def test_the_runs_nmi_is_the_textbook_one_on_transition_counts(rng):
    """The plug-in NMI is normalized_mutual_information's alone (block_statistics has none)."""
    counts = transitions_table(rng, 3000)
    nmi = normalized_mutual_information(counts, n_states=N_STATES)
    np.testing.assert_allclose(nmi, ref_loop(counts)["nmi"], atol=1e-6)
    assert float(jnp.max(nmi)) > 0.2  # the coupled blocks are there
    assert set(block_statistics(counts, N_STATES)._fields) == set(FIELDS) - {"nmi"}


def test_float32_keeps_g_at_a_billion_transitions():
    """Near independence G is a sum of cancelling terms of size ~sqrt(n_ij); 2 N MI from the plain
    float32 sum of n_ij log(n_ij / e_ij) is off by tens there (normalized_mutual_information's MI
    gives 58.6 for 76.0 on a 10 x 10 block), the e_ij phi(n_ij / e_ij) sum by about 1e-3."""
    rng = np.random.default_rng(3)
    counts = np.zeros((Q, S, S), np.float32)
    for q in range(Q):
        for a in range(len(N_STATES)):
            for b in range(len(N_STATES)):
                pa, pb = rng.dirichlet(np.ones(N_STATES[a]) * 3), rng.dirichlet(np.ones(N_STATES[b]) * 3)
                joint = np.outer(pa, pb)
                if (q, a, b) == (0, 1, 3):  # one strongly dependent block
                    joint = np.eye(4, 5) * 0.9 / 4 + 0.1 / 20
                t = rng.multinomial(int(1e9), joint.ravel()).reshape(joint.shape)
                counts[q, EDGES[a] : EDGES[a + 1], EDGES[b] : EDGES[b + 1]] = t
    got, ref = as_np(block_statistics(counts, N_STATES)), ref_loop(counts.astype(np.float64))
    np.testing.assert_allclose(got["g"], ref["g"], rtol=1e-5, atol=1e-2)
    np.testing.assert_allclose(got["p_value"], ref["p_value"], atol=5e-3)  # dp/dG is large at small G, dof 1
    upper = ref["z"] > 0  # where detection happens z is well conditioned in G
    np.testing.assert_allclose(got["z"][upper], ref["z"][upper], rtol=1e-6, atol=2e-3)
    assert ref["g"][0, 1, 3] > 1e8 and ref["g"][1].max() < 200  # both regimes are covered


# --------------------------------------------------------------------- chi2 tail
_chi2_jit = jax.jit(_chi2_test)


def chi2_test(g, dof, size=512):
    """_chi2_test on float32 copies, padded to one length (one compiled program for the tests)."""
    n = len(g)
    g, dof = (np.pad(np.asarray(v, np.float32), (0, size - n)) for v in (g, dof))
    return tuple(np.asarray(v, np.float64)[:n] for v in _chi2_jit(g, dof))


def closed_form_logsf(g, dof):
    """log P(chi2_dof >= g) by the finite sums of the chi2 survival function (exact for any g)."""
    x = g / 2.0
    if x == 0:
        return 0.0
    if dof % 2 == 0:
        i = np.arange(dof // 2)
        return -x + special.logsumexp(i * np.log(x) - special.gammaln(i + 1))
    i = np.arange(1, (dof - 1) // 2 + 1)
    terms = np.concatenate([[np.log(2.0) + special.log_ndtr(-np.sqrt(2.0 * x))],
                            -x + (i - 0.5) * np.log(x) - special.gammaln(i + 0.5)])
    return special.logsumexp(terms)


def test_p_log_p_and_z_against_scipy_and_closed_forms():
    dofs, gs = [], []
    for dof in (1, 2, 3, 7, 12, 57, 281, 1711, 3481):
        lower = stats.chi2.ppf(np.logspace(-18, np.log10(0.5), 12), dof)  # G > 1e-37 (float32) at dof 1
        upper = stats.chi2.isf(np.exp(-np.logspace(-6, 2.8, 25)), dof)
        far = np.logspace(np.log10(dof + 2000), 9.6, 10)
        g = np.float32(np.concatenate([lower, upper, far]))
        dofs.append(np.full(g.shape, dof))
        gs.append(g)
    dof, g = np.concatenate(dofs), np.concatenate(gs).astype(np.float64)
    p, log_p, z = chi2_test(g, dof)
    ref_log_p = np.array([closed_form_logsf(gi, int(d)) for gi, d in zip(g, dof, strict=True)])
    scipy_log_p = stats.chi2.logsf(g, dof)
    finite = np.isfinite(scipy_log_p) & (scipy_log_p > -700)
    np.testing.assert_allclose(ref_log_p[finite], scipy_log_p[finite], rtol=1e-9, atol=1e-12)  # the reference
    assert (ref_log_p < -1e6).sum() > 20  # far past where float32 p, and float64 scipy, underflow
    np.testing.assert_allclose(log_p, ref_log_p, rtol=3e-6, atol=1e-7)
    ok = ref_log_p > -80
    np.testing.assert_allclose(p[ok], np.exp(ref_log_p[ok]), rtol=1e-4)
    # z: scipy's isf / ppf where float64 holds p, else the root of log_ndtr(-z) = log p.
    upper = ref_log_p <= np.log(0.5)
    z_ref = np.array([ref_z(gi, int(d)) for gi, d in zip(g, dof, strict=True)])
    np.testing.assert_allclose(z, z_ref, rtol=3e-6, atol=3e-5)
    assert (~upper).sum() > 50
    assert z.max() > 3e4 and z.min() < -8.5


def test_untestable_and_degenerate_values():
    p, log_p, z = chi2_test([0.0, 0.0, 5.0, 0.0, 1e-30, 1e20, 1e37], [0.0, 1.0, 0.0, 3481.0, 1.0, 3.0, 1e6])
    np.testing.assert_array_equal(p, [1, 1, 1, 1, 1, 0, 0])
    np.testing.assert_allclose(log_p, [0, 0, 0, 0, -8e-16, -5e19, -5e36], rtol=1e-6, atol=1e-16)
    np.testing.assert_allclose(z[5:], [1e10, np.sqrt(1e37)], rtol=1e-6)  # z^2 ~ G once G >> dof
    assert z[0] == 0 and z[2] == 0  # dof = 0: nothing tested
    assert -13.1 < z[1] < -12.9 and -13.1 < z[3] < -12.9  # P(chi2 <= 0) = 0: the documented clamp


# --------------------------------------------------------------------- calibration
def test_calibrated_on_independent_states():
    """Null data with fixed, uneven marginals: p-values uniform, Miller-Madow unbiased, plug-in biased."""
    rng = np.random.default_rng(11)
    n_states, n, q_n = (5, 4), 2000, 400
    pa, pb = np.array([0.3, 0.25, 0.2, 0.15, 0.1]), np.array([0.4, 0.3, 0.2, 0.1])
    counts = np.zeros((q_n, 9, 9), np.int64)
    for q in range(q_n):
        pre = np.stack([rng.choice(5, n, p=pa), 5 + rng.choice(4, n, p=pb)], 1)
        post = np.stack([rng.choice(5, n, p=pa), 5 + rng.choice(4, n, p=pb)], 1)
        for a in range(2):
            for b in range(2):
                np.add.at(counts[q], (pre[:, a], post[:, b]), 1)
    res = block_statistics(counts, n_states)
    p = np.concatenate([np.asarray(res.p_value)[:, 0, 1], np.asarray(res.p_value)[:, 1, 0]])  # 800 independent
    assert stats.kstest(p, "uniform").pvalue > 1e-3
    assert np.all(np.asarray(res.dof)[:, [0, 1], [1, 0]] == 12)
    mi = np.concatenate([np.asarray(res.mi)[:, 0, 1], np.asarray(res.mi)[:, 1, 0]])
    mm = np.concatenate([np.asarray(res.mi_miller_madow)[:, 0, 1], np.asarray(res.mi_miller_madow)[:, 1, 0]])
    se = mi.std() / np.sqrt(mi.size)
    bias = 12 / (2 * n)  # (K_a - 1)(K_b - 1) / 2N
    assert bias > 20 * se  # the plug-in bias is plainly measurable here
    assert abs(mm.mean()) < 4 * se
    assert abs(mi.mean() - bias) < 4 * se


# --------------------------------------------------------------------- edges, input, jit
def test_no_data_constant_rf_and_input_forms(sparse_table):
    res = block_statistics(sparse_table, N_STATES)
    for k in res._fields:
        v = np.asarray(getattr(res, k))
        assert v.shape == (Q, 4, 4) and np.isfinite(v).all(), k
        expect = 1.0 if k == "p_value" else 0.0
        np.testing.assert_array_equal(v[2], expect, err_msg=k)  # saccade never performed
        np.testing.assert_array_equal(v[1, 2, :], expect, err_msg=k)  # RF 2 constant before saccade 1
    assert res.dof.dtype == jnp.int32 and res.g.dtype == jnp.float32
    as_float = block_statistics(sparse_table.astype(np.float32), N_STATES)
    as_jax = block_statistics(jnp.asarray(sparse_table, jnp.int32), n_states=list(N_STATES))
    for k in res._fields:
        np.testing.assert_array_equal(getattr(as_float, k), getattr(res, k), err_msg=k)
        np.testing.assert_array_equal(getattr(as_jax, k), getattr(res, k), err_msg=k)


@pytest.mark.parametrize(
    ("counts", "n_states", "match"),
    [
        (np.zeros((2, S, S - 1), np.int64), N_STATES, "shape"),
        (np.zeros((S, S), np.int64), N_STATES, "shape"),
        (np.full((1, S, S), -1), N_STATES, "not a count"),
        (np.full((1, S, S), np.nan, np.float32), N_STATES, "not a count"),
        (np.full((1, S, S), 0.5, np.float32), N_STATES, "not a count"),
        (np.zeros((1, S, S), bool), N_STATES, "dtype"),
        (np.zeros((1, S, S), np.int64), (3, 0, 2, 5), "n_states"),
    ],
)
def test_bad_input_raises(counts, n_states, match):
    with pytest.raises(ValueError, match=match):
        block_statistics(counts, n_states)


def test_jit_traces_once(sparse_table, rng):
    traces = []

    @jax.jit
    def f(c):
        traces.append(1)
        return block_statistics(c, N_STATES)

    a = f(jnp.asarray(sparse_table, jnp.int32))
    b = f(jnp.asarray(rng.integers(0, 5, (Q, S, S)), jnp.int32))
    assert len(traces) == 1 and isinstance(a, BlockStatistics)
    np.testing.assert_allclose(a.g, block_statistics(sparse_table, N_STATES).g, rtol=1e-6)
    assert np.isfinite(np.asarray(b.z)).all()


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), scale=st.sampled_from([1, 50, 10**4, 10**7]),
       density=st.floats(0.05, 1.0))
def test_random_tables_float64_loop_and_invariants(seed, scale, density):
    rng = np.random.default_rng(seed)
    counts = (rng.integers(0, scale + 1, (Q, S, S)) * (rng.random((Q, S, S)) < density)).astype(np.int64)
    res = as_np(block_statistics(counts, N_STATES))
    ref = ref_loop(counts)
    for k in res:
        assert np.isfinite(res[k]).all(), k
    np.testing.assert_array_equal(res["dof"], ref["dof"])
    np.testing.assert_allclose(res["g"], ref["g"], rtol=2e-5, atol=1e-4)
    for k in ("nmi_miller_madow", "mi", "mi_miller_madow"):
        np.testing.assert_allclose(res[k], ref[k], rtol=2e-5, atol=2e-6, err_msg=k)
    np.testing.assert_allclose(res["log_p"], ref["log_p"], rtol=2e-5, atol=1e-6)
    upper = ref["z"] > 0  # z of G << dof is ill-conditioned in G (G = 1e-13 or 0 at dof 1: z = -5 or -inf)
    np.testing.assert_allclose(res["z"][upper], ref["z"][upper], rtol=2e-5, atol=1e-5)
    assert (np.abs(res["nmi_miller_madow"]) <= 1).all()
    assert (res["g"] >= 0).all() and (0 <= res["p_value"]).all() and (res["p_value"] <= 1).all()
    # Relabelling the states of every RF changes no statistic.
    perm = np.concatenate([e + rng.permutation(n) for e, n in zip(EDGES[:-1], N_STATES, strict=True)])
    shuffled = as_np(block_statistics(counts[:, perm][:, :, perm], N_STATES))
    for k in res:
        np.testing.assert_allclose(shuffled[k], res[k], rtol=1e-5, atol=1e-6, err_msg=k)


def test_log_p_at_the_dofs_of_the_stirling_series_against_scipy():
    """dof 20 to 40 (a = dof / 2 just past 10, where the Stirling series replaces the direct
    form and its 1/a^3 term still counts): log_p to the documented 3e-6 relative."""
    dofs, gs = [], []
    for dof in (20, 24, 30, 38):
        lower = stats.chi2.ppf(np.logspace(-18, np.log10(0.5), 12), dof)
        upper = stats.chi2.isf(np.exp(-np.logspace(-6, 2.8, 25)), dof)
        g = np.float32(np.concatenate([lower, upper]))
        dofs.append(np.full(g.shape, dof))
        gs.append(g)
    dof, g = np.concatenate(dofs), np.concatenate(gs).astype(np.float64)
    _, log_p, _ = chi2_test(g, dof)
    np.testing.assert_allclose(log_p, stats.chi2.logsf(g, dof), rtol=3e-6, atol=1e-12)
