"""Fuzz of the public counts and information API with arbitrary dtypes, shapes, values and weights.

The only outcomes allowed are the exact result (counts: an int64 np.add.at; NMI: a float64
loop; the predictive model: a float64 division) or a ``ValueError``: never a crash, a wrong
number or another exception. Whether an input is valid is decided here, from the documented
contract, independently of the code under test.
"""

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from sensorimotor_jax.counts import counter, transition_counts
from sensorimotor_jax.information import normalized_mutual_information, predictive_model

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
    # ratio of 1000 between cells; more skewed tables lose more digits in float32.
    np.testing.assert_allclose(out, ref, atol=2e-6 if which == "nmi" else 1e-6, rtol=0)
