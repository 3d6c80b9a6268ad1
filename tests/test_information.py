"""Normalised mutual information and the predictive model against float64 NumPy and sklearn."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sklearn.metrics import mutual_info_score

from sensorimotor_jax.information import normalized_mutual_information, predictive_block, predictive_model
from sensorimotor_jax.retina import RetinaLayout

# Eager JAX compiles every primitive for every new shape; one jit per shape is much cheaper.
nmi_jit = jax.jit(normalized_mutual_information, static_argnames="n_states")
predictive_jit = jax.jit(predictive_model, static_argnames="n_states")


# --------------------------------------------------------------------- references
def counts_from_transitions(pre, post, motor, n_states, n_motors, weights=None):
    """(Q, S, S) counts by one int64/float64 bincount over combined indices (independent of counts.py)."""
    pre, post, motor = (np.asarray(x, np.int64) for x in (pre, post, motor))
    off = np.concatenate([[0], np.cumsum(n_states)[:-1]]).astype(np.int64)
    s = int(np.sum(n_states))
    idx = (motor[:, None, None] * s + (pre + off)[:, :, None]) * s + (post + off)[:, None, :]
    w = None if weights is None else np.broadcast_to(np.asarray(weights, np.float64)[:, None, None], idx.shape).ravel()
    out = np.bincount(idx.ravel(), weights=w, minlength=n_motors * s * s).reshape(n_motors, s, s)
    return out.astype(np.int64)


def blocks(n_states):
    edges = np.concatenate([[0], np.cumsum(n_states)])
    return [slice(int(edges[a]), int(edges[a + 1])) for a in range(len(n_states))]


def ref_nmi_loop(counts, n_states):
    """Per block, in float64: joint p_ij, marginals, H(b), H(b|a); 0 where H(b) = 0 or no data."""
    counts = np.asarray(counts, np.float64)
    sl = blocks(n_states)
    a_n = len(n_states)
    out = np.zeros((counts.shape[0], a_n, a_n))
    for q in range(counts.shape[0]):
        for a in range(a_n):
            for b in range(a_n):
                block = counts[q, sl[a], sl[b]]
                n = block.sum()
                if n == 0:
                    continue
                p = block / n
                p_i = p.sum(axis=1)
                p_j = p.sum(axis=0)
                h_b = -np.sum(p_j[p_j > 0] * np.log(p_j[p_j > 0]))
                nz = p > 0
                cond = p / np.where(p_i > 0, p_i, 1.0)[:, None]  # p(j | i)
                h_b_given_a = -np.sum(p[nz] * np.log(cond[nz]))
                if h_b > 1e-12:
                    out[q, a, b] = (h_b - h_b_given_a) / h_b
    return out


def ref_nmi_sklearn(counts, n_states):
    """sklearn's plug-in MI of each block's contingency table, over H(b) from the column marginal."""
    counts = np.asarray(counts, np.int64)
    sl = blocks(n_states)
    a_n = len(n_states)
    out = np.zeros((counts.shape[0], a_n, a_n))
    for q in range(counts.shape[0]):
        for a in range(a_n):
            for b in range(a_n):
                block = counts[q, sl[a], sl[b]]
                if block.sum() == 0:
                    continue
                p_j = block.sum(axis=0) / block.sum()
                p_j = p_j[p_j > 0]
                h_b = float(-(p_j * np.log(p_j)).sum())
                if h_b > 1e-12:
                    out[q, a, b] = mutual_info_score(None, None, contingency=block) / h_b
    return out


def dependent_transitions(rng, t, n_states, n_motors, noise=0.3):
    """Saccade q moves RF a's content to RF (a + q + 1) % A (state folded into its range), plus noise."""
    n = np.asarray(n_states)
    a_n = len(n)
    pre = rng.integers(0, n[None, :], size=(t, a_n))
    motor = rng.integers(0, n_motors, size=t)
    src = (np.arange(a_n)[None, :] - motor[:, None] - 1) % a_n
    post = np.take_along_axis(pre, src, axis=1) % n[None, :]
    flip = rng.uniform(size=post.shape) < noise
    post = np.where(flip, rng.integers(0, n[None, :], size=post.shape), post)
    return pre, post, motor


def weighted_dense_counts(rng, n_states, n_motors, n_configs=3000, max_weight=10**6):
    """Random dense, consistent count tables: random joint configurations with large random weights."""
    pre, post, motor = dependent_transitions(rng, n_configs, n_states, n_motors, noise=0.8)
    weights = rng.integers(1, max_weight, size=n_configs)
    return counts_from_transitions(pre, post, motor, n_states, n_motors, weights)


RAGGED = [
    pytest.param((3,), 1, id="A1"),
    pytest.param((2, 3), 2, id="A2"),
    pytest.param((4, 1, 3, 5), 3, id="A4-with-1-state"),
    pytest.param((6, 2, 5, 3, 4, 7), 4, id="A6"),
]


def test_reference_on_known_values():
    """Perfect coupling gives 1, independence gives 0, in the reference itself."""
    copy = np.array([[[5, 0], [0, 5]]])
    assert ref_nmi_loop(copy, (2,))[0, 0, 0] == pytest.approx(1.0)
    indep = np.array([[[4, 4], [2, 2]]])
    assert ref_nmi_loop(indep, (2,))[0, 0, 0] == pytest.approx(0.0, abs=1e-12)
    half = np.array([[[1, 1, 0, 0], [0, 0, 1, 1]]]).reshape(1, 2, 4)  # a=2 states, b=4 states
    full = np.zeros((1, 6, 6), np.int64)
    full[0, :2, 2:] = half[0]
    full[0, :2, :2] = np.diag([2, 2])
    full[0, 2:, :2] = half[0].T
    full[0, 2:, 2:] = np.eye(4, dtype=np.int64)
    # H(b) = log 4 and H(b|a) = log 2 for b = RF 1 given a = RF 0.
    assert ref_nmi_loop(full, (2, 4))[0, 0, 1] == pytest.approx(0.5)
    np.testing.assert_allclose(ref_nmi_loop(full, (2, 4)), ref_nmi_sklearn(full, (2, 4)), atol=1e-12)


# --------------------------------------------------------------------- NMI
@pytest.mark.parametrize("n_states, n_motors", RAGGED)
def test_nmi_matches_references_on_transitions(n_states, n_motors, rng):
    pre, post, motor = dependent_transitions(rng, 4000, n_states, n_motors)
    counts = counts_from_transitions(pre, post, motor, n_states, n_motors)
    out = nmi_jit(jnp.asarray(counts, jnp.int32), n_states=n_states)
    a_n = len(n_states)
    assert out.shape == (n_motors, a_n, a_n)
    assert out.dtype == jnp.float32
    out = np.asarray(out, np.float64)
    np.testing.assert_allclose(out, ref_nmi_loop(counts, n_states), atol=1e-6, rtol=0)
    np.testing.assert_allclose(out, ref_nmi_sklearn(counts, n_states), atol=1e-6, rtol=0)
    assert np.all((out >= 0) & (out <= 1))


@pytest.mark.parametrize("max_weight", [1000, 10**7])
@pytest.mark.parametrize("n_states, n_motors", RAGGED)
def test_nmi_matches_references_on_dense_tables(n_states, n_motors, max_weight, rng):
    counts = weighted_dense_counts(rng, n_states, n_motors, max_weight=max_weight)
    assert np.all(counts[:, : n_states[0]].sum(axis=1) > 0)  # dense: every state of every RF occurs
    out = np.asarray(nmi_jit(counts.astype(np.float32), n_states=n_states), np.float64)
    np.testing.assert_allclose(out, ref_nmi_loop(counts, n_states), atol=1e-6, rtol=0)
    assert np.all((out >= 0) & (out <= 1))
    if max_weight > 1000:
        # Cells past 2^24 (inexact in float32) and totals past 2^31 (so the input is float32,
        # as in the pipeline). sklearn's int64 product of marginals would overflow here.
        assert counts.max() > 2**24 and counts[0, : n_states[0], : n_states[0]].sum() > 2**31
    else:
        np.testing.assert_allclose(out, ref_nmi_sklearn(counts, n_states), atol=1e-6, rtol=0)


@pytest.mark.parametrize("n", [1, 2, 5, 9])
def test_nmi_single_rf_arbitrary_table(n, rng):
    """With one RF, any (Q, N, N) table is a valid count table."""
    counts = rng.integers(0, 1000, size=(3, n, n))
    counts[1] = 0
    counts[2] *= rng.uniform(size=(n, n)) < 0.3  # sparse
    out = np.asarray(nmi_jit(jnp.asarray(counts), n_states=(n,)), np.float64)
    np.testing.assert_allclose(out, ref_nmi_loop(counts, (n,)), atol=1e-6, rtol=0)
    np.testing.assert_allclose(out, ref_nmi_sklearn(counts, (n,)), atol=1e-6, rtol=0)


def test_nmi_coupled_pairs_are_one_and_independent_pairs_near_zero(rng):
    n_states, q = (4, 4, 4), 2
    pre, post, motor = dependent_transitions(rng, 20000, n_states, q, noise=0.0)
    counts = counts_from_transitions(pre, post, motor, n_states, q)
    out = np.asarray(nmi_jit(counts, n_states=n_states))
    for qq in range(q):
        for a in range(3):
            b = (a + qq + 1) % 3
            assert out[qq, a, b] == pytest.approx(1.0, abs=1e-5)
            for other in set(range(3)) - {b}:
                assert out[qq, a, other] < 0.01


def test_nmi_zero_for_constant_rf_and_unperformed_saccade(rng):
    n_states, q = (3, 4, 2), 3
    pre, post, motor = dependent_transitions(rng, 2000, n_states, q, noise=0.2)
    post[:, 1] = 2  # RF 1 never changes after a saccade: H(S^1 | m_q) = 0
    motor[motor == 2] = 0  # saccade 2 is never performed
    counts = counts_from_transitions(pre, post, motor, n_states, q)
    out = np.asarray(nmi_jit(counts, n_states=n_states))
    assert not np.isnan(out).any()
    np.testing.assert_array_equal(out[:, :, 1], 0.0)
    np.testing.assert_array_equal(out[2], 0.0)
    assert out[0].max() > 0.1  # the rest is not trivially zero
    np.testing.assert_allclose(out, ref_nmi_loop(counts, n_states), atol=1e-6)


@pytest.mark.parametrize("seed", range(4))
def test_nmi_zero_for_constant_rf_with_large_counts(seed):
    """Regression: with counts past 2^24, float32 rounding of the marginals left a ~1e-7 entropy for
    an RF that never changes, and the NMI of its column came out anywhere in [0, 1]."""
    rng = np.random.default_rng(seed)
    n_states, q = (4, 1, 3, 5), 3  # RF 1 has a single state
    pre, post, motor = dependent_transitions(rng, 3000, n_states, q, noise=0.8)
    post[:, 2] = 1  # RF 2 has three states but never leaves state 1
    counts = counts_from_transitions(pre, post, motor, n_states, q, rng.integers(1, 10**6, size=3000))
    assert counts.max() > 2**24
    out = np.asarray(nmi_jit(counts.astype(np.float32), n_states=n_states), np.float64)
    np.testing.assert_array_equal(out[:, :, 1], 0.0)
    np.testing.assert_array_equal(out[:, :, 2], 0.0)
    np.testing.assert_allclose(out, ref_nmi_loop(counts, n_states), atol=1e-6, rtol=0)


def test_nmi_all_zero_counts():
    out = np.asarray(normalized_mutual_information(jnp.zeros((2, 5, 5), jnp.int32), n_states=(2, 3)))
    np.testing.assert_array_equal(out, np.zeros((2, 2, 2)))


@pytest.mark.parametrize(
    "n_states, n_motors, t",
    [pytest.param((2, 3), 1, 50, id="tiny"), pytest.param(RetinaLayout().rf_n_states, 8, 3000, id="paper-size")],
)
def test_nmi_under_jit(n_states, n_motors, t, rng):
    pre, post, motor = dependent_transitions(rng, t, n_states, n_motors)
    counts = counts_from_transitions(pre, post, motor, n_states, n_motors)
    fn = jax.jit(normalized_mutual_information, static_argnames="n_states")
    out = np.asarray(fn(jnp.asarray(counts, jnp.int32), n_states=tuple(n_states)), np.float64)
    assert out.shape == (n_motors, len(n_states), len(n_states))
    np.testing.assert_allclose(out, ref_nmi_loop(counts, n_states), atol=1e-6, rtol=0)
    # A second call with new values of the same shape reuses the compiled function.
    size = fn._cache_size()
    counts2 = counts_from_transitions(*dependent_transitions(rng, t, n_states, n_motors), n_states, n_motors)
    out2 = np.asarray(fn(jnp.asarray(counts2, jnp.int32), n_states=tuple(n_states)), np.float64)
    assert fn._cache_size() == size
    np.testing.assert_allclose(out2, ref_nmi_loop(counts2, n_states), atol=1e-6, rtol=0)


@pytest.mark.parametrize(
    "shape",
    [(5, 5), (1, 5, 6), (1, 6, 5), (2, 4, 4), (1, 1, 5, 5)],
)
@pytest.mark.parametrize("fn", [normalized_mutual_information, predictive_model], ids=["nmi", "predictive"])
def test_bad_counts_shape_raises(fn, shape):
    with pytest.raises(ValueError, match="counts must have shape"):
        fn(jnp.zeros(shape, jnp.int32), n_states=(2, 3))


# --------------------------------------------------------------------- predictive model
def ref_predictive(counts, n_states):
    counts = np.asarray(counts, np.float64)
    sl = blocks(n_states)
    out = np.zeros_like(counts)
    for q in range(counts.shape[0]):
        for sa in sl:
            for b, sb in enumerate(sl):
                block = counts[q, sa, sb]
                for i in range(block.shape[0]):
                    n = block[i].sum()
                    out[q, sa.start + i, sb] = block[i] / n if n > 0 else 1.0 / n_states[b]
    return out


@pytest.mark.parametrize("n_states, n_motors", RAGGED)
def test_predictive_model(n_states, n_motors, rng):
    pre, post, motor = dependent_transitions(rng, 300, n_states, n_motors)
    pre[:, 0] = np.minimum(pre[:, 0], n_states[0] - 2) if n_states[0] > 1 else 0  # last state of RF 0 unseen
    motor[motor == n_motors - 1] = 0  # the last saccade is never performed (when Q > 1)
    counts = counts_from_transitions(pre, post, motor, n_states, n_motors)
    model = np.asarray(predictive_jit(jnp.asarray(counts, jnp.int32), n_states=n_states), np.float64)
    assert model.shape == counts.shape
    assert not np.isnan(model).any()
    np.testing.assert_allclose(model, ref_predictive(counts, n_states), atol=1e-6)
    sl = blocks(n_states)
    for b, sb in enumerate(sl):
        np.testing.assert_allclose(model[:, :, sb].sum(axis=2), 1.0, atol=1e-6)
        for sa in sl:
            unseen = counts[:, sa, sb].sum(axis=2) == 0  # (Q, N^a)
            np.testing.assert_allclose(model[:, sa, sb][unseen], 1.0 / n_states[b], atol=1e-7)
    if n_states[0] > 1:  # the unseen state of RF 0 has uniform rows in every block
        last = n_states[0] - 1
        assert counts[:, last].sum() == 0
        np.testing.assert_allclose(model[:, last, : n_states[0]], 1.0 / n_states[0], atol=1e-7)


def test_predictive_model_under_jit(rng):
    n_states, q = (5, 2, 3), 2
    counts = counts_from_transitions(*dependent_transitions(rng, 500, n_states, q), n_states, q)
    fn = jax.jit(predictive_model, static_argnames="n_states")
    out = np.asarray(fn(jnp.asarray(counts, jnp.int32), n_states=n_states), np.float64)
    np.testing.assert_allclose(out, ref_predictive(counts, n_states), atol=1e-6)


def test_predictive_block_equals_slice(rng):
    n_states, q = (4, 1, 3), 2
    pre, post, motor = dependent_transitions(rng, 60, n_states, q)
    counts = jnp.asarray(counts_from_transitions(pre, post, motor, n_states, q), jnp.int32)
    model = np.asarray(predictive_model(counts, n_states=n_states))
    sl = blocks(n_states)
    for qq in range(q):
        for a, sa in enumerate(sl):
            for b, sb in enumerate(sl):
                block = np.asarray(predictive_block(counts, qq, a, b, n_states=n_states))
                assert block.shape == (n_states[a], n_states[b])
                np.testing.assert_allclose(block, model[qq, sa, sb], atol=1e-7)


# --------------------------------------------------------------------- invalid counts
def test_predictive_block_of_host_counts_is_the_device_programs_bit_for_bit(rng):
    """Host counts are read on the host (a NumPy array, no device program per block shape) with the
    device program's values bit for bit: skewed counts, never-seen rows, float and int tables; row
    sums past 2^24 (where float32 sums round by order) keep the device program."""
    device_block = jax.jit(predictive_block, static_argnums=(1, 2, 3), static_argnames="n_states")  # one program each
    for trial, n_states in enumerate([(1, 7, 23), tuple(int(v) for v in rng.integers(2, 40, 3))]):
        s = sum(n_states)
        counts = rng.integers(0, int(10 ** rng.integers(2, 6)), (2, s, s)) * (rng.random((2, s, s)) < 0.6)
        counts[:, 1 : 1 + n_states[1] // 2] = 0  # rows never seen
        host = counts.astype(np.float32) if trial % 2 else counts
        for q in (trial,):
            for a in range(3):
                for b in range(3):
                    got = predictive_block(host, q, a, b, n_states=n_states)
                    want = np.asarray(device_block(jnp.asarray(host), q, a, b, n_states=n_states))
                    assert isinstance(got, np.ndarray) and got.dtype == np.float32
                    np.testing.assert_array_equal(got, want)
    big = np.full((1, 4, 4), 2**23, np.int64)  # row sums of 2^24
    out = predictive_block(big, 0, 0, 0, n_states=(4,))
    assert isinstance(out, jax.Array)
    np.testing.assert_array_equal(np.asarray(out), np.full((4, 4), 0.25, np.float32))


def _valid_counts(rng):
    n_states, q = (2, 3), 2
    return counts_from_transitions(*dependent_transitions(rng, 200, n_states, q), n_states, q), n_states


@pytest.mark.parametrize("fn", [normalized_mutual_information, predictive_model], ids=["nmi", "predictive"])
@pytest.mark.parametrize(
    "value, dtype, match",
    [
        (-1, np.int64, r"counts\[1, 2, 4\] = -1 is not a count"),
        (-0.5, np.float32, r"counts\[1, 2, 4\] = -0.5 is not a count"),
        (np.inf, np.float32, r"counts\[1, 2, 4\] = inf is not a count"),
        (np.nan, np.float64, r"counts\[1, 2, 4\] = nan is not a count"),
        (2.5, np.float64, r"counts\[1, 2, 4\] = 2.5 is not a count"),
        (2.0**63, np.float64, r"is not a count \(a whole number in \[0, 2\^63\)\)"),
        (2**63, np.uint64, r"is not a count"),
    ],
    ids=["negative", "negative-float", "inf", "nan", "fraction", "2^63", "uint64-2^63"],
)
def test_invalid_counts_are_refused(fn, value, dtype, match, rng):
    """One negative cell used to drive an NMI block to 1.0, the predictive model returned -0.5,
    and inf gave NaN."""
    counts, n_states = _valid_counts(rng)
    counts = counts.astype(dtype)
    counts[1, 2, 4] = value
    with pytest.raises(ValueError, match=match):
        fn(counts, n_states=n_states)
    if dtype != np.uint64:  # without 64-bit JAX, jnp.asarray would wrap it
        with pytest.raises(ValueError, match=match):
            fn(jnp.asarray(counts), n_states=n_states)


@pytest.mark.parametrize("dtype", [bool, np.complex64, object, "m8[s]"])
@pytest.mark.parametrize("fn", [normalized_mutual_information, predictive_model], ids=["nmi", "predictive"])
def test_counts_of_other_dtypes_are_refused(fn, dtype):
    with pytest.raises(ValueError, match="counts must be an integer or float array"):
        fn(np.zeros((1, 5, 5)).astype(dtype), n_states=(2, 3))


@pytest.mark.parametrize("fn", [normalized_mutual_information, predictive_model], ids=["nmi", "predictive"])
@pytest.mark.parametrize(
    "n_states, match",
    [((), "non-empty"), ((2.7, 2.3), "got 2.7"), ((5, 0), "positive"), (5, "non-empty list"), ((True, 4), "True")],
)
def test_bad_n_states_raise(fn, n_states, match):
    """Empty n_states used to raise IndexError; 2.7 was truncated to 2."""
    with pytest.raises(ValueError, match=match):
        fn(np.zeros((1, 5, 5), np.int32), n_states=n_states)


def test_largest_counts_give_finite_values():
    """int64 totals up to 2^63 - 1 (and float64 just below 2^63) stay finite in float32."""
    counts = np.zeros((1, 2, 2), np.int64)
    counts[0, 0, 0] = 2**63 - 1
    counts[0, 1, 1] = 2**62
    for c in (counts, counts.astype(np.float64) * (1 - 2**-52)):
        out = np.asarray(normalized_mutual_information(c, n_states=(2,)))
        assert np.isfinite(out).all() and out[0, 0, 0] == pytest.approx(1.0, abs=1e-6)
        assert np.isfinite(np.asarray(predictive_model(c, n_states=(2,)))).all()


def test_float32_totals_of_the_pipeline_are_accepted(rng):
    """pipeline.run passes float32 totals past 2^31: whole numbers, so valid counts."""
    counts, n_states = _valid_counts(rng)
    counts = counts * 2**30
    out = np.asarray(normalized_mutual_information(counts.astype(np.float32), n_states=n_states), np.float64)
    np.testing.assert_allclose(out, ref_nmi_loop(counts, n_states), atol=1e-6)


def test_invalid_counts_under_jit_are_not_checked(rng):
    """Documented: under jit the values are unknown; shape and dtype are still checked."""
    counts, n_states = _valid_counts(rng)
    counts[0, 0, 0] = -1
    assert nmi_jit(jnp.asarray(counts, jnp.int32), n_states=n_states).shape == (2, 2, 2)
    with pytest.raises(ValueError, match="counts must be an integer or float array"):
        nmi_jit(jnp.asarray(counts > 0), n_states=n_states)


@pytest.mark.parametrize(
    "q, a, b, match",
    [(2, 0, 0, r"q = 2 is out of range \[0, 2\)"), (-1, 0, 0, "q = -1"), (0, 2, 0, "a = 2"), (0, 0, -1, "b = -1"),
     (0.5, 0, 0, "q must be an integer")],
)
def test_predictive_block_refuses_bad_indices(q, a, b, match, rng):
    counts, n_states = _valid_counts(rng)
    with pytest.raises(ValueError, match=match):
        predictive_block(counts, q, a, b, n_states=n_states)


def test_predictive_block_refuses_invalid_counts(rng):
    counts, n_states = _valid_counts(rng)
    counts[1, 3, 1] = -4
    with pytest.raises(ValueError, match=r"counts\[1, 3, 1\] = -4 is not a count"):
        predictive_block(counts, 1, 1, 0, n_states=n_states)
    np.testing.assert_allclose(np.asarray(predictive_block(counts, 0, 1, 0, n_states=n_states)),
                               ref_predictive(counts, n_states)[0, 2:, :2], atol=1e-7)
