"""Fuzz of the public counts and information API with arbitrary dtypes, shapes, values and weights.

The only outcomes allowed are the exact result (counts: an int64 np.add.at; NMI: a float64
loop; the predictive model: a float64 division) or a ``ValueError``: never a crash, a wrong
number or another exception. Whether an input is valid is decided here, from the documented
contract, independently of the code under test.
"""

import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from test_input_validation import random_sensor

from sensorimotor_jax.counts import counter, transition_counts
from sensorimotor_jax.information import normalized_mutual_information, predictive_block, predictive_model
from sensorimotor_jax.map_scores import procrustes_disparity
from sensorimotor_jax.statistics import BlockStatistics, benjamini_yekutieli, block_statistics

BACKENDS = ("numba", "scatter", "onehot")
# Few shapes, so that the jitted kernels compile a bounded number of programs.
GOOD_N_STATES = [(1,), (3,), (2, 3), (1, 2, 2)]
BAD_N_STATES = [(), (0,), (2.7,), (3, -1), (True, 2), 3, "ab", None, (2, None)]
GOOD_Q = [1, 2]
BAD_Q = [0, -1, 1.5, None, True, "2"]
LENGTHS = [0, 1, 3, 8]
INT_DTYPES = [np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32, np.uint64]
OTHER_DTYPES = [np.bool_, np.float32, np.float64, object]
EDGES = [-1, -(2**31), 2**31 - 1, 2**31, 2**32 + 1, 2**62, 2**63 - 1, 2**64 - 1, 127, 128, 255, 256, 10**8]
WEIGHT_EDGES = [0, 1, 255, 256, 2**16, 2**24 + 1, 2**30 - 1, 2**30, 2**31 - 2, 2**31 - 1, 2**31, 2**32 + 1, 2**62,
                2**63 - 1, 2**64 - 1, -1, -(2**63)]
SETTINGS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# --------------------------------------------------------------------- strategies
def _coin(draw, p) -> bool:
    """True with probability about ``p`` (a drawn float would favour 0 and 1)."""
    return draw(st.sampled_from(range(100))) < 100 * p


def _fits(value, dtype) -> bool:
    dtype = np.dtype(dtype)
    if dtype.kind in "iu":
        info = np.iinfo(dtype)
        return info.min <= value <= info.max
    if dtype.kind == "b":
        return value in (0, 1)
    return True


def _array(values, dtype, shape):
    """values (Python ints that fit ``dtype``) as an array of ``dtype`` and ``shape``."""
    if not values:
        return np.zeros(shape, dtype)
    if dtype is object:
        out = np.empty(len(values), object)
        out[:] = values
        return out.reshape(shape)
    if np.dtype(dtype).kind == "f":
        return np.array(values, np.float64).astype(dtype).reshape(shape)
    return np.array(values, dtype=dtype).reshape(shape)


@st.composite
def int_arrays(draw, shape, limits, dtype, edges=EDGES, p_edge=0.1):
    """An array of ``shape`` and ``dtype``: mostly values in [0, limit) of its column (``limits``
    broadcasts against the last axis), sometimes an edge value that fits the dtype."""
    size = int(np.prod(shape))
    limits = np.broadcast_to(np.asarray(limits), shape).reshape(-1)
    fitting = [e for e in edges if _fits(e, dtype)] or [0]
    top = np.iinfo(dtype).max if np.dtype(dtype).kind in "iu" else 2**62
    values = []
    for i in range(size):
        if _coin(draw, p_edge):
            values.append(draw(st.sampled_from(fitting)))
        else:
            values.append(draw(st.integers(0, min(max(int(limits[i]) - 1, 0), top))))
    if np.dtype(dtype).kind == "f" and size and draw(st.booleans()):
        out = _array(values, dtype, shape)
        out.reshape(-1)[draw(st.integers(0, size - 1))] += 0.5  # a fractional state
        return out
    if np.dtype(dtype).kind == "b":
        values = [v % 2 for v in values]
    return _array(values, dtype, shape)


@st.composite
def transition_inputs(draw, p_bad=0.05):
    """(n_states, n_motors, pre, post, motor, weight); ``p_bad``: the chance of each kind of bad
    size, shape or dtype (values past the ranges are drawn either way)."""
    n_states = draw(st.sampled_from(GOOD_N_STATES)) if not _coin(draw, 2 * p_bad) else \
        draw(st.sampled_from(BAD_N_STATES))
    n_motors = draw(st.sampled_from(GOOD_Q)) if not _coin(draw, 2 * p_bad) else draw(st.sampled_from(BAD_Q))
    t = draw(st.sampled_from(LENGTHS if p_bad else LENGTHS[1:]))
    a = len(n_states) if isinstance(n_states, tuple) and n_states else 1
    limits = np.asarray([n if isinstance(n, int) and n > 0 else 2 for n in n_states]) \
        if isinstance(n_states, tuple) and n_states else np.asarray([2])
    q_limit = n_motors if isinstance(n_motors, int) and n_motors > 0 else 2
    dtypes = INT_DTYPES if not _coin(draw, 3 * p_bad) else INT_DTYPES + OTHER_DTYPES
    shape_pre = (t, a) if not _coin(draw, p_bad) else draw(st.sampled_from([(t, a + 1), (t,), (t + 1, a)]))
    shape_post = (t, a) if not _coin(draw, p_bad) else \
        draw(st.sampled_from([(t, a + 1), (max(t - 1, 0), a)]))
    shape_motor = (t,) if not _coin(draw, p_bad) else draw(st.sampled_from([(t, 1), (t + 1,)]))
    p_edge = draw(st.sampled_from([0.0, 0.0, 0.0, 0.05, 0.3]))
    pre = draw(int_arrays(shape_pre, limits if len(shape_pre) == 2 and shape_pre[1] == a else 2,
                          draw(st.sampled_from(dtypes)), p_edge=p_edge))
    post = draw(int_arrays(shape_post, limits if len(shape_post) == 2 and shape_post[1] == a else 2,
                           draw(st.sampled_from(dtypes)), p_edge=p_edge))
    motor = draw(int_arrays(shape_motor, q_limit, draw(st.sampled_from(dtypes)), p_edge=p_edge))
    weight = None
    if draw(st.booleans()):
        shape_w = (t,) if not _coin(draw, p_bad) else draw(st.sampled_from([(t + 1,), (t, 1)]))
        weight = draw(int_arrays(shape_w, 1000, draw(st.sampled_from(dtypes)), edges=WEIGHT_EDGES,
                                 p_edge=draw(st.sampled_from([0.0, 0.0, 0.2, 0.6]))))
    return n_states, n_motors, pre, post, motor, weight


# --------------------------------------------------------------------- the contract
def _is_size(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _valid_structure(n_states, n_motors, pre, post, motor, weight, *, empty_ok):
    """Everything documented except the state values: True if the call must not raise for it."""
    if not isinstance(n_states, tuple) or not n_states or not all(_is_size(n) and n >= 1 for n in n_states):
        return False
    if not (_is_size(n_motors) and n_motors >= 1):
        return False
    a = len(n_states)
    if pre.ndim != 2 or post.ndim != 2 or motor.ndim != 1 or pre.shape[1] != a or post.shape[1] != a:
        return False
    t = pre.shape[0]
    if post.shape[0] != t or motor.shape[0] != t or (t == 0 and not empty_ok):
        return False
    arrays = (pre, post, motor) if weight is None else (pre, post, motor, weight)
    if not all(x.dtype.kind in "iu" for x in arrays):
        return False
    if weight is not None:
        w = weight.astype(object)
        if weight.shape != (t,) or any(v < 0 or v > 2**31 - 1 for v in w):
            return False
    return True


def _states_in_range(n_states, n_motors, pre, post, motor) -> bool:
    pre, post, motor = (x.astype(object) for x in (pre, post, motor))
    limit = np.asarray(n_states, object)
    return bool(np.all((motor >= 0) & (motor < n_motors)) and np.all((pre >= 0) & (pre < limit))
                and np.all((post >= 0) & (post < limit)))


def ref_counts(pre, post, motor, n_states, n_motors, weight=None):
    """int64 np.add.at over every (t, a, b)."""
    pre, post, motor = (np.asarray(x, np.int64) for x in (pre, post, motor))
    t, a = pre.shape
    off = np.concatenate([[0], np.cumsum(n_states)[:-1]]).astype(np.int64)
    s = int(np.sum(n_states))
    w = np.ones(t, np.int64) if weight is None else np.asarray(weight, np.int64)
    out = np.zeros((n_motors, s, s), np.int64)
    idx_q = np.broadcast_to(motor[:, None, None], (t, a, a))
    idx_r = np.broadcast_to((pre + off)[:, :, None], (t, a, a))
    idx_c = np.broadcast_to((post + off)[:, None, :], (t, a, a))
    np.add.at(out, (idx_q, idx_r, idx_c), np.broadcast_to(w[:, None, None], (t, a, a)))
    return out


def ref_counts_dropping(pre, post, motor, n_states, n_motors, weight=None):
    """The same, with every entry whose motor, pre[t, a] or post[t, b] is out of range dropped."""
    pre, post, motor = (np.asarray(x).astype(object) for x in (pre, post, motor))
    limit = np.asarray(n_states, object)
    ok_r = (pre >= 0) & (pre < limit)
    ok_c = (post >= 0) & (post < limit)
    ok_m = (motor >= 0) & (motor < n_motors)
    if weight is not None:
        ok_m &= np.asarray(weight).astype(object) >= 0
    t, a = pre.shape
    out = np.zeros((n_motors, int(sum(n_states)), int(sum(n_states))), np.int64)
    off = np.concatenate([[0], np.cumsum(n_states)[:-1]])
    for i in range(t):
        for x in range(a):
            for y in range(a):
                if ok_m[i] and ok_r[i, x] and ok_c[i, y]:
                    out[motor[i], off[x] + pre[i, x], off[y] + post[i, y]] += 1 if weight is None else int(weight[i])
    return out


def _total(weight, t) -> int:
    return t if weight is None else int(np.sum(weight.astype(object)))


# --------------------------------------------------------------------- counts
@pytest.mark.parametrize("backend", BACKENDS)
@SETTINGS
@given(case=transition_inputs())
def test_transition_counts_is_exact_or_refuses(backend, case):
    n_states, n_motors, pre, post, motor, weight = case
    valid = (_valid_structure(n_states, n_motors, pre, post, motor, weight, empty_ok=False)
             and _states_in_range(n_states, n_motors, pre, post, motor) and _total(weight, pre.shape[0]) <= 2**31 - 2)
    event("valid" if valid else "refused")
    if not valid:
        with pytest.raises(ValueError):
            transition_counts(pre, post, motor, n_states=n_states, n_motors=n_motors, backend=backend, weight=weight)
        return
    out = transition_counts(pre, post, motor, n_states=n_states, n_motors=n_motors, backend=backend, weight=weight)
    assert out.dtype == np.int32
    np.testing.assert_array_equal(np.asarray(out), ref_counts(pre, post, motor, n_states, n_motors, weight))


@pytest.mark.parametrize("backend", BACKENDS)
@SETTINGS
@given(case=transition_inputs(), validate=st.booleans(), cut=st.integers(0, 8))
def test_counter_update_is_exact_or_refuses(backend, case, validate, cut):
    """Two updates (the batch cut in two); without validation only in-range states are drawn
    (with out-of-range ones, see test_unchecked_out_of_range_is_dropped)."""
    n_states, n_motors, pre, post, motor, weight = case
    structure = _valid_structure(n_states, n_motors, pre, post, motor, weight, empty_ok=True)
    in_range = structure and _states_in_range(n_states, n_motors, pre, post, motor)
    if structure and not in_range and not validate:
        return
    cut = min(cut, pre.shape[0])
    parts = [(slice(0, cut)), slice(cut, None)]
    valid = in_range and all(_total(None if weight is None else weight[p], len(motor[p])) < 2**30 for p in parts)
    event("valid" if valid else "refused")
    try:
        c = counter(n_states, n_motors, backend=backend)
        state = c.init()
    except ValueError:
        assert not valid
        return
    if not valid:
        with pytest.raises(ValueError):
            for p in parts:
                state = c.update(state, pre[p], post[p], motor[p], validate=validate,
                                 weight=None if weight is None else weight[p])
        return
    for p in parts:
        state = c.update(state, pre[p], post[p], motor[p], validate=validate,
                         weight=None if weight is None else weight[p])
    np.testing.assert_array_equal(c.total(state), ref_counts(pre, post, motor, n_states, n_motors, weight))
    assert c.n_seen(state) == _total(weight, pre.shape[0])


@pytest.mark.parametrize("backend", ("scatter", "onehot"))
@settings(max_examples=20, deadline=None)
@given(case=transition_inputs(p_bad=0.0), jit=st.booleans())
def test_unchecked_out_of_range_is_dropped(backend, case, jit):
    """Values the kernels cannot refuse (under jit, or validate=False): out-of-range entries are
    dropped, never counted elsewhere; nothing else changes."""
    n_states, n_motors, pre, post, motor, weight = case
    if not _valid_structure(n_states, n_motors, pre, post, motor, None, empty_ok=False):
        return
    if weight is not None and (weight.dtype.kind not in "iu" or weight.shape != motor.shape
                               or any(not -(2**31) <= v <= 2**31 - 1 for v in weight.astype(object))
                               or int(np.abs(weight.astype(np.float64)).sum()) > 2**29):
        weight = None  # only the states and motors are fuzzed here
    event("jit" if jit else "validate=False")
    expected = ref_counts_dropping(pre, post, motor, n_states, n_motors, weight)
    if jit:
        fn = jax.jit(lambda p, o, m, w: transition_counts(p, o, m, n_states=n_states, n_motors=n_motors,
                                                          backend=backend, weight=w))
        as_jax = [None if x is None else np.asarray(x).astype(np.int32) for x in (pre, post, motor, weight)]
        if not all(np.array_equal(x, y) for x, y in zip(as_jax, (pre, post, motor, weight), strict=True)
                   if x is not None):
            return  # a value past int32 cannot reach a jitted function without 64-bit JAX
        out = np.asarray(fn(*as_jax))
    else:
        w = None if weight is None else np.where(weight < 0, 0, weight)  # concrete weights are always checked
        expected = ref_counts_dropping(pre, post, motor, n_states, n_motors, w)
        c = counter(n_states, n_motors, backend=backend)
        state = c.update(c.init(), pre, post, motor, validate=False, weight=w)
        out = c.total(state)
    np.testing.assert_array_equal(out, expected)


# --------------------------------------------------------------------- information
def ref_nmi(counts, n_states):
    """Per block, in float64: (H(b) - H(b|a)) / H(b); 0 where H(b) = 0 or the block is empty."""
    counts = np.asarray(counts, np.float64)
    edges = np.concatenate([[0], np.cumsum(n_states)])
    a_n = len(n_states)
    out = np.zeros((counts.shape[0], a_n, a_n))
    for q in range(counts.shape[0]):
        for a in range(a_n):
            for b in range(a_n):
                block = counts[q, edges[a] : edges[a + 1], edges[b] : edges[b + 1]]
                n = block.sum()
                if n == 0:
                    continue
                p = block / n
                p_i, p_j = p.sum(axis=1), p.sum(axis=0)
                h_b = -np.sum(p_j[p_j > 0] * np.log(p_j[p_j > 0]))
                nz = p > 0
                h_b_a = -np.sum(p[nz] * np.log((p / np.where(p_i > 0, p_i, 1.0)[:, None])[nz]))
                if h_b > 1e-12:
                    out[q, a, b] = (h_b - h_b_a) / h_b
    return out


def ref_predictive(counts, n_states):
    counts = np.asarray(counts, np.float64)
    edges = np.concatenate([[0], np.cumsum(n_states)])
    out = np.zeros_like(counts)
    for a in range(len(n_states)):
        for b in range(len(n_states)):
            block = counts[:, edges[a] : edges[a + 1], edges[b] : edges[b + 1]]
            row = block.sum(axis=2, keepdims=True)
            out[:, edges[a] : edges[a + 1], edges[b] : edges[b + 1]] = np.where(
                row > 0, block / np.where(row > 0, row, 1.0), 1.0 / n_states[b])
    return out


BAD_CELLS = [-1, -0.5, 0.5, np.inf, -np.inf, np.nan, 2.0**63, 1e300]


@st.composite
def count_tables(draw):
    """(counts, n_states, valid): a table of transition counts (every block of a saccade with the
    same marginals) in some dtype, maybe with a bad cell, a bad shape or bad sizes."""
    n_states = draw(st.sampled_from(GOOD_N_STATES))
    q = draw(st.sampled_from(GOOD_Q))
    a, s = len(n_states), sum(n_states)
    if a == 1 and draw(st.booleans()):  # one RF: any table is a table of transitions
        counts = np.asarray(draw(st.lists(st.integers(0, 1000), min_size=q * s * s, max_size=q * s * s)),
                            np.int64).reshape(q, s, s)
    else:
        t = draw(st.integers(0, 12))
        pre = np.asarray(draw(st.lists(st.tuples(*[st.integers(0, n - 1) for n in n_states]), min_size=t,
                                       max_size=t)), np.int64).reshape(t, a)
        post = np.asarray(draw(st.lists(st.tuples(*[st.integers(0, n - 1) for n in n_states]), min_size=t,
                                        max_size=t)), np.int64).reshape(t, a)
        motor = np.asarray(draw(st.lists(st.integers(0, q - 1), min_size=t, max_size=t)), np.int64)
        weight = np.asarray(draw(st.lists(st.integers(0, 50), min_size=t, max_size=t)), np.int64)
        counts = ref_counts(pre, post, motor, n_states, q, weight)
    valid = True
    dtype = draw(st.sampled_from(INT_DTYPES + OTHER_DTYPES + [np.float16, np.complex64]))
    if np.dtype(dtype).kind in "iu" and counts.max(initial=0) > np.iinfo(dtype).max:
        dtype = np.int64
    if np.dtype(dtype) == np.float16 and counts.max(initial=0) > 2048:
        dtype = np.float32  # float16 holds every integer up to 2048 only
    counts = counts.astype(dtype)
    if np.dtype(dtype).kind not in "iuf":
        valid = False
    corrupt = draw(st.sampled_from(["none"] * 6 + ["cell", "shape", "n_states"]))
    if corrupt == "cell":
        bad = draw(st.sampled_from(BAD_CELLS))
        if np.dtype(dtype).kind == "f" or (np.dtype(dtype).kind == "i" and bad == -1):  # past float16: inf
            idx = tuple(draw(st.integers(0, d - 1)) for d in counts.shape)
            counts[idx] = bad
            valid = False
    elif corrupt == "shape":
        counts = counts[:, :, :-1] if draw(st.booleans()) else counts[0]
        valid = False
    elif corrupt == "n_states":
        n_states = draw(st.sampled_from(BAD_N_STATES + [tuple(n + 1 for n in n_states)]))
        valid = False
    return counts, n_states, valid


@SETTINGS
@given(table=count_tables(), which=st.sampled_from(["nmi", "predictive"]))
def test_information_is_exact_or_refuses(table, which):
    counts, n_states, valid = table
    fn = normalized_mutual_information if which == "nmi" else predictive_model
    event("valid" if valid else "refused")
    if not valid:
        with pytest.raises(ValueError):
            fn(counts, n_states=n_states)
        return
    out = np.asarray(fn(counts, n_states=n_states), np.float64)
    ref = (ref_nmi if which == "nmi" else ref_predictive)(counts.astype(np.float64), n_states)
    assert np.isfinite(out).all()
    # float32 against float64: ~1e-7 per operation. These tables stay below 2^24 per cell and a
    # ratio of 1000 between cells; more skewed tables lose more digits in float32 (an independent
    # 5 x 5 table of cells 0..95 gave 2.02e-6 for its exact 0).
    np.testing.assert_allclose(out, ref, atol=4e-6 if which == "nmi" else 1e-6, rtol=0)


def _whole_counts(x) -> bool:
    """Whether every cell is a count: a whole number in [0, 2^63), of an integer or float dtype."""
    if x.dtype.kind not in "iuf":
        return False
    v = x.astype(object).ravel() if x.dtype.kind in "iu" else x.astype(np.float64).ravel()
    if x.dtype.kind == "f":
        return bool(np.all(np.isfinite(v) & (v == np.floor(v)) & (v >= 0) & (v < 2.0**63)))
    return all(0 <= int(c) < 2**63 for c in v)


@SETTINGS
@given(table=count_tables(), data=st.data())
def test_predictive_block_is_exact_or_refuses(table, data):
    """Only block (q, a, b) is read, so only its cells must be counts; sizes, shape and dtype as the table's."""
    counts, n_states, _ = table
    good_sizes = isinstance(n_states, tuple) and bool(n_states) and all(_is_size(n) and n > 0 for n in n_states)
    sizes = n_states if good_sizes else (1,)
    q_top = counts.shape[0] - 1 if counts.ndim == 3 else 0
    good_q, bad_q = [0, q_top, float(q_top)], [-1, q_top + 1, 0.5, True]
    q = data.draw(st.sampled_from(good_q if not _coin(data.draw, 0.2) else bad_q))
    a = data.draw(st.sampled_from([0, len(sizes) - 1] if not _coin(data.draw, 0.1) else [len(sizes), -1]))
    b = data.draw(st.sampled_from([0, len(sizes) - 1] if not _coin(data.draw, 0.1) else [len(sizes), 1.0]))
    valid = good_sizes and counts.ndim == 3 and counts.shape[1:] == (sum(sizes),) * 2 and counts.dtype.kind in "iuf"
    index_ok = (not isinstance(q, bool) and float(q).is_integer() and 0 <= q < counts.shape[0]
                and 0 <= a < len(sizes) and 0 <= b < len(sizes))
    valid = valid and index_ok
    if valid:
        q, a, b = int(q), int(a), int(b)
        edges = np.concatenate([[0], np.cumsum(n_states)])
        cells = counts[q, edges[a] : edges[a + 1], edges[b] : edges[b + 1]]
        valid = _whole_counts(cells)
    event("valid" if valid else "refused")
    if not valid:
        with pytest.raises(ValueError):
            predictive_block(counts, q, a, b, n_states=n_states)
        return
    want = ref_predictive(counts.astype(np.float64), n_states)[q, edges[a] : edges[a + 1], edges[b] : edges[b + 1]]
    np.testing.assert_allclose(np.asarray(predictive_block(counts, q, a, b, n_states=n_states), np.float64), want,
                               atol=1e-6, rtol=0)


# --------------------------------------------------------------------- statistics and scores
def ref_block_g(counts, n_states):
    """(dof, g) per block in float64: (K_a - 1)(K_b - 1) over the observed states, 2 sum n log(n N / (n_i n_j))."""
    counts = np.asarray(counts, np.float64)
    edges = np.concatenate([[0], np.cumsum(n_states)])
    a_n = len(n_states)
    dof, g = np.zeros((counts.shape[0], a_n, a_n), np.int64), np.zeros((counts.shape[0], a_n, a_n))
    for q in range(counts.shape[0]):
        for a in range(a_n):
            for b in range(a_n):
                n = counts[q, edges[a] : edges[a + 1], edges[b] : edges[b + 1]]
                rows, cols, total = n.sum(axis=1), n.sum(axis=0), n.sum()
                dof[q, a, b] = max(int((rows > 0).sum()) - 1, 0) * max(int((cols > 0).sum()) - 1, 0)
                if dof[q, a, b]:
                    nz = n > 0
                    with np.errstate(divide="ignore", invalid="ignore"):  # 0 / 0 off the observed cells
                        g[q, a, b] = 2 * np.sum(n[nz] * np.log((n * total / np.outer(rows, cols))[nz]))
    return dof, g


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(table=count_tables())
def test_block_statistics_is_exact_or_refuses(table):
    import scipy.stats

    counts, n_states, valid = table
    event("valid" if valid else "refused")
    if not valid:
        with pytest.raises(ValueError):
            block_statistics(counts, n_states)
        return
    out = block_statistics(counts, n_states)
    dof, g = ref_block_g(counts, n_states)
    np.testing.assert_array_equal(np.asarray(out.dof), dof)
    np.testing.assert_allclose(np.asarray(out.g, np.float64), g, rtol=1e-4, atol=1e-3)
    want_p = np.where(dof > 0, scipy.stats.chi2.sf(np.asarray(out.g, np.float64), np.maximum(dof, 1)), 1.0)
    np.testing.assert_allclose(np.asarray(out.p_value, np.float64), want_p, rtol=1e-4, atol=1e-6)
    for field in out:
        assert np.isfinite(np.asarray(field)).all()


P_GRID = [0.0, 1 / 1024, 1 / 64, 0.03125, 0.25, 0.5, 1.0]  # exact in float32
BAD_P = [-0.5, 1.5, np.nan, np.inf]


@SETTINGS
@given(data=st.data())
def test_benjamini_yekutieli_is_exact_or_refuses(data):
    shape = data.draw(st.sampled_from([(0,), (1,), (5,), (2, 3)]))
    size = int(np.prod(shape))
    p = np.asarray(data.draw(st.lists(st.sampled_from(P_GRID), min_size=size, max_size=size)), np.float64)
    dtype = data.draw(st.sampled_from([np.float64, np.float32, np.float16, np.int64] if not _coin(data.draw, 0.15)
                                      else [np.bool_, np.complex64, object]))
    if size and _coin(data.draw, 0.15):
        p[data.draw(st.integers(0, size - 1))] = data.draw(st.sampled_from(BAD_P))
    if np.dtype(dtype).kind in "iub":
        p = np.round(np.nan_to_num(p, nan=-1.0, posinf=2.0, neginf=-1.0))
    p = p.astype(dtype).reshape(shape)
    # The contract, on the array as passed: real numbers in [0, 1].
    valid = p.dtype.kind in "iuf" and bool(np.all((p.astype(np.float64) >= 0) & (p.astype(np.float64) <= 1)))
    alpha = data.draw(st.sampled_from([0.01, 0.05, 0.2] if not _coin(data.draw, 0.15) else [0.0, 1.0, -0.1, np.nan]))
    valid &= 0 < alpha < 1
    tested = None
    if data.draw(st.booleans()):
        tested = np.asarray(data.draw(st.lists(st.booleans(), min_size=size, max_size=size)), bool).reshape(shape)
        if _coin(data.draw, 0.1):
            tested = tested.astype(np.int8) if data.draw(st.booleans()) else np.ones(size + 1, bool)
            valid = False
    event("valid" if valid else "refused")
    if not valid:
        with pytest.raises(ValueError):
            benjamini_yekutieli(p, alpha=alpha, tested=tested)
        return
    got = np.asarray(benjamini_yekutieli(p, alpha=alpha, tested=tested))
    # Reference: the step-up rule in float64 over the tested p-values.
    keep = np.ones(shape, bool) if tested is None else tested
    flat, use = p.astype(np.float64).ravel(), keep.ravel()
    m = int(use.sum())
    want = np.zeros(size, bool)
    if m:
        c_m = np.sum(1.0 / np.arange(1, m + 1))
        order = np.sort(flat[use])
        ok = [k for k in range(1, m + 1) if order[k - 1] <= k * alpha / (m * c_m)]
        if ok:
            want = use & (flat <= order[max(ok) - 1])
    # float32 thresholds can differ from float64 ones only for p within 1e-6 of k alpha / (m c(m)).
    near = [abs(order[k - 1] - k * alpha / (m * c_m)) < 1e-6 for k in range(1, m + 1)] if m else []
    if not any(near):
        np.testing.assert_array_equal(got.ravel(), want)


@st.composite
def point_pairs(draw):
    """(true, estimate, valid): (n, k) points, maybe of a bad shape, dtype or value."""
    n = draw(st.sampled_from([1, 2, 3, 6]))
    k = draw(st.sampled_from([1, 2, 3]))
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    t = rng.normal(size=(n, k)) * 10.0 ** draw(st.sampled_from([-300, -20, 0, 20, 300]))
    e = rng.normal(size=(n, k)) * 10.0 ** draw(st.sampled_from([-300, 0, 300]))
    valid = n >= 2
    change = draw(st.sampled_from(["none"] * 5 + ["nan", "inf", "shape", "width", "coincide", "complex", "text"]))
    if change in ("nan", "inf"):
        e[draw(st.integers(0, n - 1)), 0] = np.nan if change == "nan" else np.inf
        valid = False
    elif change == "shape":
        e, valid = e[:-1], False
    elif change == "width":
        e, valid = np.concatenate([e, e[:, :1]], axis=1), False
    elif change == "coincide":
        t, valid = np.broadcast_to(t[:1], t.shape).copy(), False
    elif change == "complex":
        e, valid = e + 1j, False
    elif change == "text":
        e, valid = np.full(e.shape, "x"), False
    return t, e, valid


@SETTINGS
@given(case=point_pairs())
def test_procrustes_disparity_is_exact_or_refuses(case):
    import scipy.spatial

    t, e, valid = case
    event("valid" if valid else "refused")
    if not valid:
        with pytest.raises(ValueError):
            procrustes_disparity(t, e)
        return
    scale = lambda x: x / np.max(np.abs(x))  # noqa: E731 (scipy squares its input: unit scale first)
    want = scipy.spatial.procrustes(scale(t), scale(e))[2] if np.ptp(e, axis=0).any() else 1.0
    assert abs(procrustes_disparity(t, e) - want) < 1e-12


# --------------------------------------------------------------------- feature_matches
FM_LAYOUT = None


def _fm_layout():
    global FM_LAYOUT
    if FM_LAYOUT is None:
        from sensorimotor_jax.retina import RetinaLayout

        FM_LAYOUT = RetinaLayout(grid=3, rf_size=4, decimation=(1, 2), n_states=(3, 2))
    return FM_LAYOUT


@st.composite
def feature_inputs(draw):
    """(counts, prototypes, sensor, saccades, valid) for a small layout, maybe corrupted."""
    from sensorimotor_jax.retina import saccade_set

    lay = _fm_layout()
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    sensor = random_sensor(lay, rng)
    saccades = saccade_set(lay)
    s = lay.total_states
    counts = rng.integers(0, 4, (len(saccades), s, s)) * (rng.random((len(saccades), s, 1)) < 0.8)
    protos = [rng.uniform(0, 255, (len(lay.rfs_of_layer[l]), lay.n_states[l], lay.layer_dim(l)))
              for l in range(lay.n_layers)]
    valid = True
    dtype = draw(st.sampled_from([np.int64, np.int32, np.uint8, np.float32, np.float64, np.bool_, np.complex64,
                                  object]))
    counts = counts.astype(dtype)
    valid &= np.dtype(dtype).kind in "iuf"
    change = draw(st.sampled_from(["none"] * 6 + ["cell", "proto", "proto_dtype", "shape", "saccades"]))
    if change == "cell" and np.dtype(dtype).kind in "fi":
        bad = draw(st.sampled_from(BAD_CELLS if np.dtype(dtype).kind == "f" else [-1]))
        counts[tuple(draw(st.integers(0, d - 1)) for d in counts.shape)] = bad
        valid = False
    elif change == "proto":
        layer = draw(st.integers(0, lay.n_layers - 1))
        protos[layer][0, 0, draw(st.integers(0, lay.layer_dim(layer) - 1))] = draw(
            st.sampled_from([np.nan, np.inf, -np.inf]))
        valid = False
    elif change == "proto_dtype":
        protos[1] = protos[1].astype(draw(st.sampled_from([np.complex128, np.bool_, object])))
        valid = False
    elif change == "shape":
        counts, valid = counts[:, :-1], False
    elif change == "saccades":
        saccades, valid = saccades + 0.5, False
    return counts, tuple(protos), sensor, saccades, valid


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=feature_inputs(), min_count=st.sampled_from([1, 2]))
def test_feature_matches_is_exact_or_refuses(case, min_count):
    from sensorimotor_jax.features import feature_matches, reduce_patches

    counts, protos, sensor, saccades, valid = case
    lay = _fm_layout()
    event("valid" if valid else "refused")
    if not valid:
        with pytest.raises(ValueError):
            feature_matches(counts, protos, sensor, lay, saccades, min_count=min_count)
        return
    m = feature_matches(counts, protos, sensor, lay, saccades, min_count=min_count)
    # Reference: every coupled block by grid geometry, in (q, a) order; argmax / argmin by loops.
    off, ns, c = lay.state_offsets, lay.rf_n_states, np.asarray(counts, np.float64)
    pred, true, seen = [], [], []
    for q, (dr, dc) in enumerate(saccades):
        for a in range(lay.n_rf):
            row, col = divmod(a, lay.grid)
            if not (0 <= row + dr < lay.grid and 0 <= col + dc < lay.grid):
                continue
            b = (row + dr) * lay.grid + col + dc
            k = max(lay.decimation[lay.layer_of_rf[a]], lay.decimation[lay.layer_of_rf[b]])
            for i in range(ns[a]):
                cells = c[q, off[a] + i, off[b] : off[b] + ns[b]]
                pred.append(int(np.argmax(cells)))
                seen.append(int(cells.sum()))
                ra = reduce_patches(m.patches[a][i], k)
                d = [np.sqrt(np.mean((ra - reduce_patches(m.patches[b][j], k)) ** 2)) for j in range(ns[b])]
                true.append(int(np.argmin(d)))
    np.testing.assert_array_equal(m.predicted, pred)
    np.testing.assert_array_equal(m.true, true)
    np.testing.assert_array_equal(m.row_count, seen)
    np.testing.assert_array_equal(m.scored, np.asarray(seen) >= min_count)


@SETTINGS
@given(data=st.data())
def test_coupled_targets_is_exact_or_refuses(data):
    from sensorimotor_jax.retina import coupled_targets

    lay = _fm_layout()
    q = data.draw(st.sampled_from([0, 1, 4]))
    dtype = data.draw(st.sampled_from(INT_DTYPES if not _coin(data.draw, 0.15) else OTHER_DTYPES))
    shape = (q, 2) if not _coin(data.draw, 0.1) else data.draw(st.sampled_from([(q,), (q, 3), (1, q, 2)]))
    saccades = data.draw(int_arrays(shape, 4, dtype, p_edge=0.3))
    narrow = np.dtype(dtype).kind == "i" or (np.dtype(dtype).kind == "u" and np.dtype(dtype).itemsize < 8)
    if narrow and _coin(data.draw, 0.5):  # negative displacements too (int64 may wrap: the array is the input)
        saccades = saccades.astype(np.int64) - 2
    valid = saccades.ndim == 2 and saccades.shape[1] == 2 and (saccades.dtype.kind in "iu" or saccades.size == 0)
    event("valid" if valid else "refused")
    if not valid:
        with pytest.raises(ValueError):
            coupled_targets(lay, saccades)
        return
    want = np.full((len(saccades), lay.n_rf), -1)
    for k, (dr, dc) in enumerate(saccades.astype(object)):  # Python ints: no wrap
        for a in range(lay.n_rf):
            r, c = divmod(a, lay.grid)
            if 0 <= r + dr < lay.grid and 0 <= c + dc < lay.grid:
                want[k, a] = (r + dr) * lay.grid + c + dc
    np.testing.assert_array_equal(coupled_targets(lay, saccades), want)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_structure_map_is_exact_or_refuses(data):
    """All true couplings of a grid: positions exactly an affine image of it. Other valid couplings:
    a map or a ValueError (they may fix no layout). Malformed input: a ValueError."""
    from sensorimotor_jax.map_scores import affine_disparity
    from sensorimotor_jax.map_structure import structure_map
    from sensorimotor_jax.retina import coupled_targets, saccade_set

    lay = _fm_layout()
    sac = saccade_set(lay)
    tgt = coupled_targets(lay, sac)
    true = np.array([[(q, a, int(tgt[q, a])) for a in range(lay.n_rf) if tgt[q, a] >= 0] for q in range(len(sac))],
                    dtype=object)
    cp = np.asarray([row for rows in true for row in rows], np.int64)
    n_rf, n_motors, weights, max_rounds = lay.n_rf, len(sac), None, 20
    complete, valid = True, True
    change = data.draw(st.sampled_from(["none"] * 3 + ["drop", "wrong", "dtype", "range", "weights", "sizes",
                                                       "rounds", "shape"]))
    if change == "drop":
        keep = np.asarray(data.draw(st.lists(st.booleans(), min_size=len(cp), max_size=len(cp))), bool)
        cp, complete = cp[keep], keep.all()
    elif change == "wrong":
        cp[data.draw(st.integers(0, len(cp) - 1)), 2] = data.draw(st.integers(0, lay.n_rf - 1))
        complete = False
    elif change == "dtype":
        cp = cp.astype(data.draw(st.sampled_from([np.float64, np.int32, np.uint8, np.bool_, np.complex64])))
        if cp.dtype.kind == "f":
            cp[0, 0] += 0.5
        valid = cp.dtype.kind in "iu"
    elif change == "range":
        cp[data.draw(st.integers(0, len(cp) - 1)), data.draw(st.integers(0, 2))] = data.draw(
            st.sampled_from([-1, lay.n_rf + len(sac), 2**40]))
        valid = False
    elif change == "weights":
        weights = np.ones(len(cp))
        weights[data.draw(st.integers(0, len(cp) - 1))] = data.draw(st.sampled_from([np.nan, -1.0, np.inf]))
        valid = False
    elif change == "sizes":
        n_rf, n_motors = data.draw(st.sampled_from([(0, n_motors), (n_rf, -1), (2.0, n_motors), (n_rf, True)]))
        valid = False
    elif change == "rounds":
        max_rounds, valid = data.draw(st.sampled_from([0, -1, 2.5, None])), False
    elif change == "shape":
        cp, valid = cp[:, :2], False
    event(change if not valid else ("exact" if complete else "valid"))
    if not valid:
        with pytest.raises(ValueError):
            structure_map(cp, n_rf, n_motors, weights, max_rounds=max_rounds)
        return
    try:
        m = structure_map(cp, n_rf, n_motors, weights, max_rounds=max_rounds)
    except ValueError:
        assert not complete  # every true coupling fixes the layout
        return
    assert m.positions.shape == (lay.n_rf, 2) and np.isfinite(m.positions).all()
    assert m.inliers.shape == (len(cp),) and m.placed.shape == (lay.n_rf,)
    if complete:
        centres = lay.rf_rowcol.astype(np.float64)
        assert m.placed.all() and m.inliers.all()
        assert affine_disparity(centres, m.positions) < 1e-20


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_decode_vector_is_exact_or_refuses(data):
    """The vector an RF senses on a known patch (encoded here, by loops) decodes to that patch."""
    from sensorimotor_jax.sensor import decode_vector

    lay = _fm_layout()
    rng = np.random.default_rng(data.draw(st.integers(0, 2**16)))
    sensor = random_sensor(lay, rng)
    alpha, beta, perm = sensor.alpha, sensor.beta, sensor.perm
    rf = data.draw(st.integers(0, lay.n_rf - 1))
    layer = int(lay.layer_of_rf[rf])
    k, side = lay.decimation[layer], lay.rf_size // lay.decimation[layer]
    patch = np.kron(rng.uniform(1.0, 254.0, (side, side)), np.ones((k, k)))  # one value per sensed block
    pos = int(np.searchsorted(lay.rfs_of_layer[layer], rf))
    px = lay.sample_pixels(layer)[pos]
    origin = lay.rf_rowcol[rf] * lay.rf_size
    vector = np.array([alpha[tuple(px[j])] * patch[tuple(px[j] - origin)] + beta[tuple(px[j])]
                       for j in perm[layer][pos]])
    valid, min_abs_alpha = True, 0.05
    change = data.draw(st.sampled_from(["none"] * 4 + ["rf", "nan", "shape", "dtype", "alpha"]))
    if change == "rf":
        rf, valid = data.draw(st.sampled_from([-1, lay.n_rf, 1.0, True, None])), False
    elif change == "nan":
        vector[data.draw(st.integers(0, len(vector) - 1))] = data.draw(st.sampled_from([np.nan, np.inf]))
        valid = False
    elif change == "shape":
        vector, valid = data.draw(st.sampled_from([vector[:-1], vector[None], np.append(vector, 1.0)])), False
    elif change == "dtype":
        vector, valid = vector.astype(data.draw(st.sampled_from([np.complex128, np.bool_, object, str]))), False
    elif change == "alpha":
        min_abs_alpha, valid = data.draw(st.sampled_from([0.0, -1.0, np.nan, np.inf])), False
    else:
        vector = vector.astype(data.draw(st.sampled_from([np.float64, np.float32])))
    event(change)
    if not valid:
        with pytest.raises(ValueError):
            decode_vector(sensor, lay, rf, vector, min_abs_alpha=min_abs_alpha)
        return
    tol = 1e-9 if vector.dtype == np.float64 else 1e-3  # float32 holds the vector to ~3e-5 of 255
    np.testing.assert_allclose(decode_vector(sensor, lay, rf, vector), patch, atol=tol / 0.2, rtol=0)


# --------------------------------------------------------------------- sensor, K-means, exploration, search, metrics
# One small retina, few shapes (the jitted kernels compile per shape), modest max_examples.
FEW = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
BAD_KEYS = [3, None, np.zeros(2, np.float32), np.zeros(3, np.uint32), np.zeros((2, 2), np.uint32)]


def _key(draw):
    """(key, valid): a typed or raw key, or sometimes a bad one."""
    seed = draw(st.integers(0, 2**16))
    if _coin(draw, 0.1):
        return draw(st.sampled_from(BAD_KEYS)), False
    return (jax.random.key(seed) if draw(st.booleans()) else jax.random.PRNGKey(seed)), True


def _random_sensor(rng):
    from sensorimotor_jax.sensor import Sensor

    s = random_sensor(_fm_layout(), rng)
    return Sensor(s.alpha.astype(np.float32), s.beta.astype(np.float32), s.perm)


def _ref_tables(sensor):
    """Per layer (rows, cols, alpha, beta), (A_l, d_l) each, by loops over the RFs."""
    lay = _fm_layout()
    out = []
    for l in range(lay.n_layers):
        px = np.stack([lay.sample_pixels(l)[i][np.asarray(sensor.perm[l])[i]] for i in range(len(lay.rfs_of_layer[l]))])
        r, c = px[..., 0], px[..., 1]
        out.append((r, c, np.asarray(sensor.alpha, np.float64)[r, c], np.asarray(sensor.beta, np.float64)[r, c]))
    return out


def _corrupt(draw, x, kinds="f"):
    """(x, valid): x, or x with a NaN / inf cell, another dtype or another rank."""
    change = draw(st.sampled_from(["none"] * 5 + ["nan", "dtype", "rank"]))
    if change == "nan" and x.size and np.asarray(x).dtype.kind == "f":
        x = np.array(x)
        x.reshape(-1)[draw(st.integers(0, x.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        return x, False
    if change == "dtype":
        bad = [np.complex64, np.bool_, object] + ([np.int32, np.uint64] if kinds == "f" else [np.float32])
        x = np.asarray(x).astype(draw(st.sampled_from(bad)))
        return x, x.dtype.kind in kinds  # another real dtype is fine where the kinds allow it
    if change == "rank":
        return (np.asarray(x)[None] if draw(st.booleans()) else np.asarray(x)[..., 0]), False
    return x, True


@FEW
@given(data=st.data())
def test_init_sensor_and_readout_tables_are_exact_or_refuse(data):
    from sensorimotor_jax.sensor import init_sensor, readout_tables

    lay = _fm_layout()
    key, valid = _key(data.draw)
    if not valid:
        with pytest.raises(ValueError):
            init_sensor(key, lay)
        return
    sensor = init_sensor(key, lay)
    a, b = np.asarray(sensor.alpha, np.float64), np.asarray(sensor.beta, np.float64)
    assert a.shape == b.shape == (lay.size_px,) * 2
    assert (b >= 0).all() and (b <= 255).all() and (b + 255 * a >= -1e-3).all() and (b + 255 * a <= 255 + 1e-3).all()
    for l in range(lay.n_layers):
        np.testing.assert_array_equal(np.sort(np.asarray(sensor.perm[l]), axis=1),
                                      np.broadcast_to(np.arange(lay.layer_dim(l)), sensor.perm[l].shape))
    change = data.draw(st.sampled_from(["none"] * 4 + ["alpha", "perm_value", "perm", "layers"]))
    valid = True
    if change == "alpha":
        alpha, valid = _corrupt(data.draw, np.asarray(sensor.alpha))
        if data.draw(st.booleans()):
            alpha, valid = np.asarray(sensor.alpha)[:-1], False
        sensor = sensor._replace(alpha=alpha)
    elif change == "perm_value":
        perm = np.array(sensor.perm[1], np.int64)
        perm[data.draw(st.integers(0, perm.shape[0] - 1)), 0] = data.draw(st.sampled_from([-1, 4, 2**40, 1]))
        sensor, valid = sensor._replace(perm=(sensor.perm[0], perm)), np.array_equal(np.sort(perm, axis=1),
                                                                                     np.sort(sensor.perm[1], axis=1))
    elif change == "perm":
        perm, valid = _corrupt(data.draw, np.asarray(sensor.perm[0]), kinds="iu")
        sensor = sensor._replace(perm=(perm, sensor.perm[1]))
    elif change == "layers":
        sensor, valid = sensor._replace(perm=sensor.perm[:1]), False
    event(change if not valid else "valid")
    if not valid:
        with pytest.raises(ValueError):
            readout_tables(sensor, lay)
        return
    ro = readout_tables(sensor, lay)
    for l, (r, c, al, be) in enumerate(_ref_tables(sensor)):
        np.testing.assert_array_equal(ro.rows[l], r)
        np.testing.assert_array_equal(ro.cols[l], c)
        np.testing.assert_array_equal(np.asarray(ro.alpha[l], np.float64), al)
        np.testing.assert_array_equal(np.asarray(ro.beta[l], np.float64), be)


ENV_SHAPE = (2, 16, 16)


@FEW
@given(data=st.data(), which=st.sampled_from(["sense", "sense_views"]))
def test_sense_is_exact_or_refuses(data, which):
    from sensorimotor_jax.sensor import readout_tables, sense, sense_views

    lay = _fm_layout()
    rng = np.random.default_rng(data.draw(st.integers(0, 2**16)))
    sensor = _random_sensor(rng)
    ro, ref = readout_tables(sensor, lay), _ref_tables(sensor)
    t = data.draw(st.sampled_from([1, 4]))
    envs = rng.integers(0, 256, ENV_SHAPE).astype(data.draw(st.sampled_from([np.uint8, np.float32])))
    top = ENV_SHAPE[1] - lay.size_px
    env_index = rng.integers(0, ENV_SHAPE[0], t)
    position = rng.integers(0, top + 1, (t, 2))
    envs0, valid = envs, True
    change = data.draw(st.sampled_from(["none"] * 4 + ["envs", "index", "position", "shape"]))
    if change == "envs":
        envs, valid = _corrupt(data.draw, envs, kinds="iuf")
        if envs.dtype.kind in "iu" and envs.ndim == 3:
            valid = True  # any integer image is a real one
    elif change == "index" and which == "sense":
        env_index[0], valid = data.draw(st.sampled_from([-1, ENV_SHAPE[0], 2**40])), False
        if data.draw(st.booleans()):
            env_index, valid = env_index.astype(data.draw(st.sampled_from([np.float64, np.bool_, np.uint64]))), \
                env_index.astype(np.float64).max() < 2**40 and data.draw(st.just(False))
    elif change == "position" and which == "sense":
        reach = ENV_SHAPE[1] - 1 - max(int(r.max()) for r, *_ in ref)  # the last row the sampled pixels allow
        position[-1, data.draw(st.integers(0, 1))], valid = data.draw(st.sampled_from([-1, reach + 1, 2**33])), False
    elif change == "shape":
        position, valid = position[:, :1], False
    views = np.stack([envs0[e, p[0]:p[0] + lay.size_px, p[1]:p[1] + lay.size_px]
                      for e, p in zip(env_index.astype(np.int64) % ENV_SHAPE[0],
                                      np.clip(position.reshape(t, -1)[:, [0, -1]], 0, top))])
    if which == "sense_views":
        if change == "envs":  # the same corruption, on the views
            views, valid = _corrupt(data.draw, views, kinds="iuf")
            valid = valid or (views.dtype.kind in "iu" and views.ndim == 3)
        elif change == "shape":
            views = views[:, :-2]
    event(change if not valid else "valid")
    call = (lambda: sense(ro, envs, env_index, position)) if which == "sense" else (lambda: sense_views(ro, views))
    if not valid:
        with pytest.raises(ValueError):
            call()
        return
    out = call()
    for l, (r, c, al, be) in enumerate(ref):
        want = al[:, None, :] * views[:, r, c].astype(np.float64).transpose(1, 0, 2) + be[:, None, :]
        np.testing.assert_allclose(np.asarray(out[l], np.float64), want, rtol=1e-6, atol=1e-4)


def _ref_nearest(x, c):
    """(labels, clear): float64 argmin over the centres; clear where the best beats the second by a margin."""
    d = ((np.asarray(x, np.float64)[..., :, None, :] - np.asarray(c, np.float64)[..., None, :, :]) ** 2).sum(-1)
    s = np.sort(d, axis=-1)
    clear = s[..., 1] - s[..., 0] > 1e-3 * (1 + s[..., 0]) if d.shape[-1] > 1 else np.ones(s.shape[:-1], bool)
    return np.argmin(d, axis=-1), clear


@FEW
@given(data=st.data())
def test_quantise_is_exact_or_refuses(data):
    from sensorimotor_jax.exploration import quantise

    lay = _fm_layout()
    rng = np.random.default_rng(data.draw(st.integers(0, 2**16)))
    t = data.draw(st.sampled_from([1, 5]))
    sensed = [rng.uniform(0, 255, (len(lay.rfs_of_layer[l]), t, lay.layer_dim(l))).astype(np.float32)
              for l in range(lay.n_layers)]
    cents = [rng.uniform(0, 255, (len(lay.rfs_of_layer[l]), lay.n_states[l], lay.layer_dim(l))).astype(np.float32)
             for l in range(lay.n_layers)]
    valid, change = True, data.draw(st.sampled_from(["none"] * 3 + ["sensed", "centroids", "t", "d", "layers"]))
    layer = data.draw(st.integers(0, lay.n_layers - 1))
    if change == "sensed":
        sensed[layer], valid = _corrupt(data.draw, sensed[layer])
    elif change == "centroids":
        cents[layer], valid = _corrupt(data.draw, cents[layer])
    elif change == "t" and t > 1:
        sensed[layer], valid = sensed[layer][:, :-1], False
    elif change == "d":
        cents[layer], valid = cents[layer][..., :-1], False
    elif change == "layers":
        sensed, valid = sensed[:1], False
    event(change if not valid else "valid")
    if not valid:
        with pytest.raises(ValueError):
            quantise(tuple(sensed), tuple(cents), lay)
        return
    got = np.asarray(quantise(tuple(sensed), tuple(cents), lay))
    assert got.shape == (t, lay.n_rf)
    for l in range(lay.n_layers):
        want, clear = _ref_nearest(sensed[l], cents[l])
        cols = got[:, lay.rfs_of_layer[l]].T  # (A_l, T)
        np.testing.assert_array_equal(cols[clear], want[clear])


def _ref_assign(x, c):
    d = ((x[:, None, :] - c[None, :, :]) ** 2).sum(-1)
    return np.argmin(d, axis=1), d


def _ref_lloyd(x, c):
    """One float64 Lloyd step: means of the assigned points, the i-th empty cluster on the i-th farthest point."""
    labels, d = _ref_assign(x, c)
    k = len(c)
    counts = np.bincount(labels, minlength=k)
    new = np.array([x[labels == j].mean(axis=0) if counts[j] else np.zeros(x.shape[1]) for j in range(k)])
    far = np.argsort(-d.min(axis=1), kind="stable")
    for rank, j in enumerate(np.flatnonzero(counts == 0)):
        new[j] = x[far[rank]]
    return new, counts, d.min(axis=1).sum()


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), which=st.sampled_from(["init", "update", "fit"]))
def test_kmeans_is_exact_or_refuses(data, which):
    from sensorimotor_jax.kmeans import KMeansState, kmeans_fit, kmeans_init, kmeans_update

    rng = np.random.default_rng(data.draw(st.integers(0, 2**16)))
    n, d = data.draw(st.sampled_from([(6, 2), (10, 3)]))
    x = rng.normal(size=(n, d)).astype(np.float32)
    k = data.draw(st.sampled_from([1, 3]))
    key, valid = _key(data.draw)
    if which == "update":
        valid = True
    change = data.draw(st.sampled_from(["none"] * 4 + ["x", "k", "options", "centres"]))
    max_iter, tol = 5, 1e-4
    if change == "x":
        x, ok = _corrupt(data.draw, x)
        valid &= ok
        if data.draw(st.booleans()) and ok:
            x = x[:0]
            valid = False
    elif change == "k":
        k, valid = data.draw(st.sampled_from([0, -1, n + 1, 2.0, True])), False if which != "update" else valid
    elif change == "options" and which == "fit":
        max_iter, tol, valid = *data.draw(st.sampled_from([(-1, 1e-4), (2.5, 1e-4), (5, np.nan), (5, -1.0)])), False
    centres = rng.normal(size=(3, d)).astype(np.float32)
    if change == "centres" and which == "update":
        centres, valid = _corrupt(data.draw, centres)
        if valid:
            centres, valid = centres[:, :1], False
    if data.draw(st.booleans()):
        x = jnp.asarray(x) if x.dtype != object else x
    event(change if not valid else "valid")
    state = KMeansState(centres, np.zeros(3, np.int32), np.float32(0), np.float32(0))
    call = {"init": lambda: kmeans_init(key, x, k), "update": lambda: kmeans_update(state, x),
            "fit": lambda: kmeans_fit(key, x, k=k, max_iter=max_iter, tol=tol)}[which]
    if not valid:
        with pytest.raises(ValueError):
            call()
        return
    out = call()
    x64 = np.asarray(x, np.float64)
    if which == "update":
        new, counts, inertia = _ref_lloyd(x64, centres.astype(np.float64))
        np.testing.assert_allclose(np.asarray(out.centroids, np.float64), new, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(out.counts, counts)
        np.testing.assert_allclose(float(out.inertia), inertia, rtol=1e-5)
        return
    c = np.asarray(out.centroids, np.float64)
    assert c.shape == (k, d) and np.isfinite(c).all()
    if which == "init":  # every seed is a data point
        assert all((np.abs(x64 - row).max(axis=1) == 0).any() for row in c)
    labels, dist = _ref_assign(x64, c)  # counts and inertia are those of the final centres
    np.testing.assert_array_equal(out.counts, np.bincount(labels, minlength=k))
    np.testing.assert_allclose(float(out.inertia), dist.min(axis=1).sum(), rtol=1e-4, atol=1e-5)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_fit_prototypes_is_exact_or_refuses(data):
    from sensorimotor_jax.kmeans import fit_prototypes

    lay = _fm_layout()
    rng = np.random.default_rng(data.draw(st.integers(0, 2**16)))
    samples = [rng.uniform(0, 255, (len(lay.rfs_of_layer[l]), 6, lay.layer_dim(l))).astype(np.float32)
               for l in range(lay.n_layers)]
    key, valid = _key(data.draw)
    change = data.draw(st.sampled_from(["none"] * 3 + ["samples", "few", "layers", "options"]))
    max_iter, tol, layer = 3, 1e-4, data.draw(st.integers(0, lay.n_layers - 1))
    if change == "samples":
        samples[layer], ok = _corrupt(data.draw, samples[layer])
        valid &= ok
    elif change == "few":
        samples[0], valid = samples[0][:, :2], False  # 3 states, 2 samples
    elif change == "layers":
        samples, valid = samples[:1], False
    elif change == "options":
        max_iter, tol, valid = *data.draw(st.sampled_from([(-1, 1e-4), (3, np.nan)])), False
    event(change if not valid else "valid")
    if not valid:
        with pytest.raises(ValueError):
            fit_prototypes(key, tuple(samples), lay, max_iter=max_iter, tol=tol)
        return
    out = fit_prototypes(key, tuple(samples), lay, max_iter=max_iter, tol=tol)
    for l, state in enumerate(out):
        c = np.asarray(state.centroids, np.float64)
        assert c.shape == (len(lay.rfs_of_layer[l]), lay.n_states[l], lay.layer_dim(l)) and np.isfinite(c).all()
        for i in range(c.shape[0]):  # counts and inertia: those of each RF's final centres
            labels, dist = _ref_assign(samples[l][i].astype(np.float64), c[i])
            np.testing.assert_array_equal(state.counts[i], np.bincount(labels, minlength=lay.n_states[l]))
            np.testing.assert_allclose(float(state.inertia[i]), dist.min(axis=1).sum(), rtol=1e-4)


def _explore_setup(rng):
    from sensorimotor_jax.retina import saccade_set
    from sensorimotor_jax.sensor import readout_tables

    lay = _fm_layout()
    ro = readout_tables(_random_sensor(rng), lay)
    cents = tuple(rng.uniform(0, 255, (len(lay.rfs_of_layer[l]), lay.n_states[l], lay.layer_dim(l)))
                  .astype(np.float32) for l in range(lay.n_layers))
    shifts = (saccade_set(lay) * lay.rf_size).astype(np.int32)
    envs = rng.integers(0, 256, (2, 24, 24)).astype(np.uint8)  # 12 px retina plus 4 px saccades each way
    return lay, ro, cents, shifts, envs


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_explore_is_exact_or_refuses(data):
    """Every saccade of every environment adds A^2 transitions: the total is E n_saccades A^2, in range."""
    from sensorimotor_jax.exploration import explore, run_to_end

    rng = np.random.default_rng(data.draw(st.integers(0, 2**16)))
    lay, ro, cents, shifts, envs = _explore_setup(rng)
    margin, n_saccades = int(np.abs(shifts).max()), data.draw(st.sampled_from([3, 5]))
    key, valid = _key(data.draw)
    change = data.draw(st.sampled_from(["none"] * 3 + ["shifts", "beyond", "sizes", "envs", "centroids"]))
    if change == "shifts":
        shifts, ok = _corrupt(data.draw, shifts, kinds="iu")
        valid &= ok
    elif change == "beyond":
        shifts = shifts.copy()
        shifts[0, 0], valid = margin + 1, False  # the retina would leave the environment
    elif change == "sizes":
        n_saccades, valid = data.draw(st.sampled_from([0, -1, 2.5, None])), False
    elif change == "envs":
        envs, ok = _corrupt(data.draw, envs, kinds="iuf")
        valid &= ok or (envs.dtype.kind in "iub" and envs.ndim == 3)  # bool images are 0 / 255 (images.py)
    elif change == "centroids":
        cents, valid = (cents[0][:, :1], cents[1]), False
    event(change if not valid else "valid")
    c = counter(lay.rf_n_states, len(shifts), backend="scatter")
    call = lambda: run_to_end(explore(key, envs, ro, cents, shifts, lay, c, n_saccades=n_saccades,  # noqa: E731
                                      chunk_size=4, margin=margin, states=False))
    if not valid:
        with pytest.raises(ValueError):
            call()
        return
    progress = call()
    total = c.total(progress.counts)
    assert total.sum() == envs.shape[0] * n_saccades * lay.n_rf**2
    assert progress.n_views == 2 * envs.shape[0] * n_saccades
    off = lay.state_offsets
    for a in range(lay.n_rf):  # every RF: n_saccades per environment in its own row and column block
        block = total[:, off[a]:off[a] + lay.rf_n_states[a], :]
        assert block.sum() == envs.shape[0] * n_saccades * lay.n_rf


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_explore_chunk_is_exact_or_refuses(data):
    """The states are those of quantise(sense(...)) at some positions: in range; saccades past n_valid get Q."""
    from sensorimotor_jax.exploration import explore_chunk, uniform_view_map

    rng = np.random.default_rng(data.draw(st.integers(0, 2**16)))
    lay, ro, cents, shifts, envs = _explore_setup(rng)
    margin, chunk = int(np.abs(shifts).max()), 4
    lo, hi = margin, envs.shape[1] - lay.size_px - margin
    key, valid = _key(data.draw)
    n_valid = data.draw(st.integers(0, chunk))
    change = data.draw(st.sampled_from(["none"] * 3 + ["shifts", "envs", "centroids"]))
    world = envs[1]
    # A jitted chunk: an object array fails at the jit boundary (JAX's TypeError, before any of
    # its code runs) and NaN is a traced value, so only dtypes and shapes are fuzzed here.
    if change == "shifts":
        shifts, ok = _corrupt(data.draw, shifts, kinds="iu")
        valid &= ok
        shifts = shifts if shifts.dtype != object else shifts.astype(np.float32)
    elif change == "envs":
        bad, ok = _corrupt(data.draw, np.asarray(envs[1]), kinds="iuf")
        if bad.dtype.kind != "f" or np.isfinite(bad).all():  # NaN: a traced value, left to the eager API
            world = bad if bad.dtype != object else bad.astype(np.complex64)
            valid &= ok or (world.dtype.kind in "iu" and world.ndim == 2)
    elif change == "centroids":
        cents, valid = (cents[0], cents[1][..., :-1]), False
    event(change if not valid else "valid")
    umap = uniform_view_map(np.asarray(envs[1], np.uint8), size=lay.size_px) if valid else np.zeros((13, 13), bool)
    call = lambda: explore_chunk(key, world, umap, ro, cents, shifts, jnp.int32(0), jnp.int32(n_valid),  # noqa: E731
                                 jnp.array([hi, hi], jnp.int32), layout=lay, chunk_size=chunk, lo=lo)
    if not valid:
        with pytest.raises(ValueError):
            call()
        return
    out = call()
    lim = np.asarray(lay.rf_n_states)
    for s in (out.pre, out.post):
        assert s.shape == (chunk, lay.n_rf) and (np.asarray(s) >= 0).all() and (np.asarray(s) < lim).all()
    m = np.asarray(out.motor)
    assert (m[:n_valid] < len(shifts)).all() and (m[n_valid:] == len(shifts)).all()
    assert 0 <= int(out.n_uniform) <= 2 * n_valid


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_search_is_exact_or_refuses(data):
    """search_policy against loops over the layout; run_search's trials obey their documented rules."""
    from sensorimotor_jax.retina import coupled_targets, saccade_set
    from sensorimotor_jax.search import run_search, search_policy

    rng = np.random.default_rng(data.draw(st.integers(0, 2**16)))
    lay, ro, cents, shifts, envs = _explore_setup(rng)
    sac = saccade_set(lay)
    q, s = len(sac), lay.total_states
    mi = rng.uniform(size=(q, lay.n_rf, lay.n_rf))
    counts = rng.integers(0, 5, (q, s, s))
    valid, change = True, data.draw(st.sampled_from(["none"] * 3 + ["mi", "counts", "saccades"]))
    if change == "mi":
        mi, valid = _corrupt(data.draw, mi, kinds="iuf")
        valid = valid or mi.dtype.kind in "iu" and mi.ndim == 3
    elif change == "counts":
        counts, valid = (counts[:, :-1] if data.draw(st.booleans()) else counts.astype(np.complex64)), False
    elif change == "saccades":
        sac, valid = sac + 0.5, False
    event("policy " + (change if not valid else "valid"))
    if not valid:
        with pytest.raises(ValueError):
            search_policy(mi, counts, lay, sac)
        return
    pol = search_policy(mi, counts, lay, sac)
    tgt = coupled_targets(lay, sac)
    cand = [a for a in range(lay.n_rf) if (tgt[:, a] == lay.fovea).any()]
    np.testing.assert_array_equal(pol.candidates, cand)
    np.testing.assert_array_equal(pol.saccade, [int(np.argmax(mi[:, a, lay.fovea])) for a in cand])
    edges = np.concatenate([[0], np.cumsum(lay.rf_n_states)])
    for i, (a, qa) in enumerate(zip(cand, np.asarray(pol.saccade))):
        want = ref_predictive(counts, lay.rf_n_states)[qa, edges[a]:edges[a + 1], edges[lay.fovea]:edges[lay.fovea + 1]]
        np.testing.assert_allclose(np.asarray(pol.prob[i, :len(want)], np.float64), want, atol=1e-6)
    # run_search: a few draws of its own inputs
    key, valid = _key(data.draw)
    k_max, n_trials = data.draw(st.sampled_from([1, 3])), 5
    margin = int(np.abs(shifts).max())
    env, lo, hi = envs[0], margin, envs.shape[1] - lay.size_px - margin
    change = data.draw(st.sampled_from(["none"] * 3 + ["k", "range", "env", "shifts"]))
    if change == "k":
        k_max, valid = data.draw(st.sampled_from([0, -1, 2.0, True])), False
    elif change == "range":
        lo, hi, valid = *data.draw(st.sampled_from([(-1, hi), (lo, envs.shape[1]), (hi, lo - 1)])), False
    elif change == "env":
        env, valid = data.draw(st.sampled_from([envs, env.astype(np.complex64), env > 3])), False
    elif change == "shifts":
        shifts, valid = data.draw(st.sampled_from([shifts + 0.5, shifts[:, :1]])), False
    event("search " + (change if not valid else "valid"))
    call = lambda: run_search(key, env, ro, cents, shifts, pol, layout=lay, n_trials=n_trials, lo=lo,  # noqa: E731
                              hi=hi, max_saccades=k_max)
    if not valid:
        with pytest.raises(ValueError):
            call()
        return
    tr = jax.tree.map(np.asarray, call())
    assert np.isin(tr.target_rf, cand).all() and ((tr.start >= lo) & (tr.start <= hi)).all()
    np.testing.assert_array_equal(tr.success, tr.reached == tr.target)
    np.testing.assert_array_equal(tr.chosen_path[:, 0], tr.chosen_rf)
    assert ((tr.steps >= 0) & (tr.steps <= k_max)).all() and tr.chosen_path.shape == (n_trials, k_max)
    assert all(np.isin(row[:st_], cand).all() and (row[st_:] == -1).all() or not sc
               for row, st_, sc in zip(tr.chosen_path, tr.steps, tr.success))


def _ref_recovery(score, lay, sac):
    """(all, same, cross) fraction of coupled (q, a) whose argmax over b is b*, by loops."""
    from sensorimotor_jax.retina import coupled_targets

    tgt = coupled_targets(lay, sac)
    dec = [lay.decimation[lay.layer_of_rf[a]] for a in range(lay.n_rf)]
    hits = {"": [], "same": [], "cross": []}
    for q in range(len(sac)):
        for a in range(lay.n_rf):
            b = tgt[q, a]
            if b >= 0:
                hit = int(np.argmax(score[q, a])) == b
                hits[""].append(hit)
                hits["same" if dec[a] == dec[b] else "cross"].append(hit)
    return tuple(float(np.mean(h)) if h else 0.0 for h in hits.values())


@FEW
@given(data=st.data())
def test_structure_and_search_metrics_are_exact_or_refuse(data):
    from sensorimotor_jax.metrics import search_metrics, structure_metrics
    from sensorimotor_jax.retina import coupled_targets, saccade_set
    from sensorimotor_jax.search import SearchTrials

    lay = _fm_layout()
    rng = np.random.default_rng(data.draw(st.integers(0, 2**16)))
    sac = saccade_set(lay)
    mi = rng.uniform(size=(len(sac), lay.n_rf, lay.n_rf))
    change = data.draw(st.sampled_from(["none"] * 3 + ["mi", "shape", "saccades"]))
    valid = True
    if change == "mi":
        mi, valid = _corrupt(data.draw, mi, kinds="iuf")
        valid = valid or (mi.dtype.kind in "iu" and mi.ndim == 3)
    elif change == "shape":
        mi, valid = data.draw(st.sampled_from([mi[:, :-1], mi[:-1], mi[0]])), False
    elif change == "saccades":
        sac, valid = sac[:, :1], False
    event("structure " + (change if not valid else "valid"))
    if not valid:
        with pytest.raises(ValueError):
            structure_metrics(mi, lay, sac)
    else:
        out = structure_metrics(mi, lay, sac)
        tgt = coupled_targets(lay, sac)
        coupled = np.zeros(mi.shape, bool)
        for q, a in zip(*np.nonzero(tgt >= 0)):
            coupled[q, a, tgt[q, a]] = True
        r, same, cross = _ref_recovery(mi.astype(np.float64), lay, sac)
        assert (out["structure_recovery"], out["structure_recovery_same_resolution"],
                out["structure_recovery_cross_resolution"]) == (r, same, cross)
        assert out["n_coupled"] == coupled.sum()
        np.testing.assert_allclose([out["coupled_mi_mean"], out["uncoupled_mi_mean"]],
                                   [mi.astype(np.float64)[coupled].mean(), mi.astype(np.float64)[~coupled].mean()],
                                   rtol=1e-12)
    n, k = data.draw(st.sampled_from([(1, 1), (6, 3)]))
    steps = rng.integers(0, k + 1, n)
    success = (rng.random(n) < 0.5) & (steps > 0)
    uniform = rng.random(n) < 0.3
    path = np.where(np.arange(k)[None] < steps[:, None], 1, -1)
    fields = dict(success=success, uniform_target=uniform, steps=steps, chosen_path=path)
    valid, change = True, data.draw(st.sampled_from(["none"] * 3 + list(fields) + ["empty"]))
    if change in fields:
        fields[change], valid = data.draw(st.sampled_from([fields[change][:-1], fields[change].astype(np.float32),
                                                           fields[change][None]])), False
        if change == "steps" and fields[change].dtype.kind == "f" and fields[change].ndim == 1 and n == 1:
            valid = False
    elif change == "empty":
        fields = {f: v[:0] for f, v in fields.items()}
        valid = False
    trials = SearchTrials(*(np.zeros(n, int) for _ in range(4)), fields["success"], fields["uniform_target"],
                          np.zeros((n, 2), int), fields["steps"], fields["chosen_path"])
    event("search " + (change if not valid else "valid"))
    if not valid:
        with pytest.raises(ValueError):
            search_metrics(trials)
        return
    out = search_metrics(trials)
    by_step = [sum(bool(s) and t <= j for s, t in zip(success, steps)) / n for j in range(1, k + 1)]
    nt = [i for i in range(n) if not uniform[i]]
    assert out["search_success_rate"] == success.sum() / n and out["search_success_by_step"] == by_step
    assert out["search_success_rate_nontrivial"] == (sum(success[i] for i in nt) / len(nt) if nt else 0.0)
    assert out["search_success_by_step_nontrivial"] == (
        [sum(bool(success[i]) and steps[i] <= j for i in nt) / len(nt) for j in range(1, k + 1)] if nt else [0.0] * k)
    assert out["uniform_target_fraction"] == uniform.sum() / n and out["search_trials"] == n


@FEW
@given(data=st.data())
def test_coupling_metrics_is_exact_or_refuses(data):
    from sensorimotor_jax.metrics import coupling_metrics
    from sensorimotor_jax.retina import coupled_targets, saccade_set

    lay = _fm_layout()
    rng = np.random.default_rng(data.draw(st.integers(0, 2**16)))
    sac = saccade_set(lay)
    shape = (len(sac), lay.n_rf, lay.n_rf)
    p_value = rng.choice(P_GRID, shape)
    fields = dict(nmi_miller_madow=rng.uniform(size=shape), z=rng.normal(size=shape), p_value=p_value,
                  dof=rng.integers(0, 3, shape))
    alpha = 0.05
    change = data.draw(st.sampled_from(["none"] * 4 + list(fields) + ["alpha"]))
    valid = True
    if change in fields:
        fields[change], valid = _corrupt(data.draw, fields[change], kinds="iu" if change == "dof" else "iuf")
        v = fields[change]
        valid = valid or (v.ndim == 3 and v.dtype.kind in ("iu" if change == "dof" else "iuf")
                          and (change != "p_value" or ((v >= 0) & (v <= 1)).all()))
        if valid:
            fields[change], valid = v[:, :-1], False
    elif change == "alpha":
        alpha, valid = data.draw(st.sampled_from([0.0, 1.0, np.nan])), False
    stats = BlockStatistics(**{f: fields.get(f, np.zeros(shape)) for f in BlockStatistics._fields})
    event(change if not valid else "valid")
    if not valid:
        with pytest.raises(ValueError):
            coupling_metrics(stats, lay, sac, alpha=alpha)
        return
    out = coupling_metrics(stats, lay, sac, alpha=alpha)
    for name, field in (("miller_madow", "nmi_miller_madow"), ("significance", "z")):
        r, same, cross = _ref_recovery(fields[field].astype(np.float64), lay, sac)
        key = f"structure_recovery_{name}"
        assert (out[key], out[key + "_same_resolution"], out[key + "_cross_resolution"]) == (r, same, cross)
    tested = fields["dof"] > 0
    m = int(tested.sum())
    c_m = np.sum(1.0 / np.arange(1, m + 1))
    order = np.sort(p_value[tested])
    ok = [k for k in range(1, m + 1) if order[k - 1] <= k * alpha / (m * c_m)]
    detected = tested & (p_value <= order[max(ok) - 1]) if ok else np.zeros(shape, bool)
    tgt = coupled_targets(lay, sac)
    coupled = np.zeros(shape, bool)
    for q, a in zip(*np.nonzero(tgt >= 0)):
        coupled[q, a, tgt[q, a]] = True
    hits = int((detected & coupled).sum())
    assert out["coupling_graph"] == np.argwhere(detected).tolist() and out["n_couplings_tested"] == m
    assert out["coupling_precision"] == (hits / detected.sum() if detected.any() else 1.0)
    assert out["coupling_recall"] == hits / coupled.sum()


def ref_information_distance(c, n_states):
    """(A, A) float64 1 - I / H per block by loops, 1 where a block is empty or has H = 0; symmetrised."""
    edges = np.concatenate([[0], np.cumsum(n_states)])
    a_n = len(n_states)
    d = np.ones((a_n, a_n))
    for a in range(a_n):
        for b in range(a_n):
            n = np.asarray(c, np.float64)[edges[a]:edges[a + 1], edges[b]:edges[b + 1]]
            if n.sum() == 0:
                continue
            p = n / n.sum()
            h = lambda v: -np.sum(v[v > 0] * np.log(v[v > 0]))  # noqa: E731
            h_ab = h(p.ravel())
            if h_ab > 1e-12:
                d[a, b] = 1 - (h(p.sum(1)) + h(p.sum(0)) - h_ab) / h_ab
    np.fill_diagonal(d, 0.0)
    return np.clip((d + d.T) / 2, 0, 1)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_continuity_map_is_exact_or_refuses(data):
    from sensorimotor_jax.map_continuity import continuity_map

    rng = np.random.default_rng(data.draw(st.integers(0, 2**16)))
    n_states = (2, 3, 2, 2)
    s = sum(n_states)
    c = rng.integers(0, 20, (s, s)) * (rng.random((s, s)) < 0.7)
    c = (c + c.T).astype(data.draw(st.sampled_from([np.int64, np.uint8, np.float64, np.float32])))
    options, valid = {"steps": 3}, True
    change = data.draw(st.sampled_from(["none"] * 3 + ["counts", "negative", "shape", "n_states", "options"]))
    if change == "counts":
        c, ok = _corrupt(data.draw, c, kinds="iuf")
        valid = ok or (c.dtype.kind in "iu" and c.ndim == 2)
    elif change == "negative":
        c = c.astype(np.int64)
        c[0, 1], valid = -1, False
    elif change == "shape":
        c, valid = c[:-1], False
    elif change == "n_states":
        n_states, valid = data.draw(st.sampled_from([(2, 3, 2), (2, 3, 2, 2.5), (2, 3, 2, 0), ()])), False
    elif change == "options":
        options, valid = data.draw(st.sampled_from([{"steps": 0}, {"n_knots": 0}, {"init": "pca"},
                                                    {"steps": 3, "learning_rate": np.nan}])), False
    event(change if not valid else "valid")
    if not valid:
        with pytest.raises(ValueError):
            continuity_map(c, n_states, **options)
        return
    out = continuity_map(c, n_states, **options)
    want = ref_information_distance(c, n_states)
    np.testing.assert_allclose(out.distance, want, atol=1e-12)
    assert out.positions.shape == (len(n_states), 2) and np.isfinite(out.positions).all()


# --------------------------------------------------------------------- every public function
# Public names that take no arrays: classes and constants, and functions of sizes, keys, configs
# or layouts only. Every other name of __all__ must have a fuzz test above, in FUZZED.
NO_ARRAYS = {
    "BACKENDS", "BlockStatistics", "Counter", "CountsState", "ExperimentConfig", "KMeansState", "Readout",
    "RetinaLayout", "RunOptions", "RunResult", "SearchPolicy", "SearchTrials", "Sensor",
    "make_environments", "noise_environment", "squares_environment", "saccade_set", "run", "warmup",
}
FUZZED = {
    "transition_counts": test_transition_counts_is_exact_or_refuses,
    "counter": test_counter_update_is_exact_or_refuses,  # Counter.update's arrays
    "normalized_mutual_information": test_information_is_exact_or_refuses,
    "predictive_model": test_information_is_exact_or_refuses,
    "predictive_block": test_predictive_block_is_exact_or_refuses,
    "benjamini_yekutieli": test_benjamini_yekutieli_is_exact_or_refuses,
    "block_statistics": test_block_statistics_is_exact_or_refuses,
    "procrustes_disparity": test_procrustes_disparity_is_exact_or_refuses,
    "coupled_targets": test_coupled_targets_is_exact_or_refuses,
    "structure_map": test_structure_map_is_exact_or_refuses,
    "decode_vector": test_decode_vector_is_exact_or_refuses,
    "init_sensor": test_init_sensor_and_readout_tables_are_exact_or_refuse,
    "readout_tables": test_init_sensor_and_readout_tables_are_exact_or_refuse,
    "sense": test_sense_is_exact_or_refuses,
    "sense_views": test_sense_is_exact_or_refuses,
    "quantise": test_quantise_is_exact_or_refuses,
    "kmeans_init": test_kmeans_is_exact_or_refuses,
    "kmeans_update": test_kmeans_is_exact_or_refuses,
    "kmeans_fit": test_kmeans_is_exact_or_refuses,
    "fit_prototypes": test_fit_prototypes_is_exact_or_refuses,
    "explore": test_explore_is_exact_or_refuses,
    "explore_chunk": test_explore_chunk_is_exact_or_refuses,
    "search_policy": test_search_is_exact_or_refuses,
    "run_search": test_search_is_exact_or_refuses,
    "structure_metrics": test_structure_and_search_metrics_are_exact_or_refuse,
    "search_metrics": test_structure_and_search_metrics_are_exact_or_refuse,
    "coupling_metrics": test_coupling_metrics_is_exact_or_refuses,
    "continuity_map": test_continuity_map_is_exact_or_refuses,
}
# Take arrays and have no fuzz entry yet (issue 19, left for a later round): shrink this set.
NOT_YET_FUZZED: set[str] = set()


def test_every_public_name_is_fuzzed_or_takes_no_arrays():
    import sensorimotor_jax

    names = set(sensorimotor_jax.__all__)
    assert not (NO_ARRAYS & set(FUZZED)) and not (NOT_YET_FUZZED & (NO_ARRAYS | set(FUZZED)))
    missing = names - NO_ARRAYS - set(FUZZED) - NOT_YET_FUZZED
    assert not missing, f"public names with no fuzz test: {sorted(missing)}; add one, or to NO_ARRAYS if no arrays"
    stale = (NO_ARRAYS | set(FUZZED) | NOT_YET_FUZZED) - names
    assert not stale, f"names no longer public: {sorted(stale)}"
    for name in NO_ARRAYS:  # nothing that takes arrays hides here: classes, constants, or no array parameter
        obj = getattr(sensorimotor_jax, name)  # (a PRNG key is no data array)
        assert isinstance(obj, type | tuple | dict) or not any(
            ("Array" in str(p.annotation) or "ndarray" in str(p.annotation)) and p.name != "key"
            for p in inspect.signature(obj).parameters.values()), name
