"""transition_counts and the CountsState accumulator against independent NumPy references."""

import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sensorimotor_jax import counts as counts_mod
from sensorimotor_jax.counts import (
    Counter,
    CountsState,
    NumbaCounter,
    OnehotCounter,
    ScatterCounter,
    counter,
    transition_counts,
)

BACKENDS = ("numba", "scatter", "onehot")
JITTABLE = ("scatter", "onehot")


# --------------------------------------------------------------------- references
def ref_counts_blocks(pre, post, motor, n_states, n_motors):
    """Block by block with np.add.at: out[q, off_a + i, off_b + j] for each (q, a, b)."""
    pre, post, motor = (np.asarray(x, np.int64) for x in (pre, post, motor))
    edges = np.concatenate([[0], np.cumsum(n_states)]).astype(np.int64)
    s = int(edges[-1])
    out = np.zeros((n_motors, s, s), np.int64)
    for q in range(n_motors):
        sel = motor == q
        for a in range(len(n_states)):
            for b in range(len(n_states)):
                block = np.zeros((n_states[a], n_states[b]), np.int64)
                np.add.at(block, (pre[sel, a], post[sel, b]), 1)
                out[q, edges[a] : edges[a + 1], edges[b] : edges[b + 1]] = block
    return out


def ref_counts_bincount(pre, post, motor, n_states, n_motors):
    """One bincount over combined (q, global row, global col) indices, in int64."""
    pre, post, motor = (np.asarray(x, np.int64) for x in (pre, post, motor))
    off = np.concatenate([[0], np.cumsum(n_states)[:-1]]).astype(np.int64)
    s = int(np.sum(n_states))
    rows, cols = pre + off[None, :], post + off[None, :]
    idx = (motor[:, None, None] * s + rows[:, :, None]) * s + cols[:, None, :]
    return np.bincount(idx.ravel(), minlength=n_motors * s * s).reshape(n_motors, s, s)


def random_transitions(rng, t, n_states, n_motors, dtype=np.int32):
    n = np.asarray(n_states)
    pre = rng.integers(0, n[None, :], size=(t, len(n))).astype(dtype)
    post = rng.integers(0, n[None, :], size=(t, len(n))).astype(dtype)
    motor = rng.integers(0, n_motors, size=t).astype(dtype)
    return pre, post, motor


CASES = [  # (T, n_states, n_motors)
    pytest.param(1, (1,), 1, id="T1-A1-N1"),
    pytest.param(3, (2,), 1, id="tiny-A1"),
    pytest.param(5, (3, 1, 4), 2, id="tiny-ragged"),
    pytest.param(257, (5, 2, 7, 1, 3), 3, id="small-ragged"),
    pytest.param(2048, (4, 4, 2), 2, id="T=scatter-block"),
    pytest.param(2049, (4, 4, 2), 2, id="T=scatter-block+1"),
    pytest.param(5000, (9, 3, 6, 6, 2, 11, 1), 5, id="batched-ragged"),
]


def test_references_agree(rng):
    """The two references are independent; check them against each other once."""
    n_states, q = (3, 1, 5, 2), 3
    pre, post, motor = random_transitions(rng, 400, n_states, q)
    np.testing.assert_array_equal(
        ref_counts_blocks(pre, post, motor, n_states, q), ref_counts_bincount(pre, post, motor, n_states, q)
    )
    # A hand-checked example: RF 0 has 2 states, RF 1 has 3.
    pre = np.array([[1, 2], [1, 0]])
    post = np.array([[0, 1], [1, 2]])
    motor = np.array([0, 0])
    ref = ref_counts_blocks(pre, post, motor, (2, 3), 1)[0]
    expected = np.zeros((5, 5), np.int64)
    expected[1, 0] += 1  # t=0, a=0 (i=1), b=0 (j=0)
    expected[1, 2 + 1] += 1  # t=0, a=0, b=1 (j=1)
    expected[2 + 2, 0] += 1  # t=0, a=1 (i=2), b=0
    expected[2 + 2, 2 + 1] += 1  # t=0, a=1, b=1
    expected[1, 1] += 1  # t=1, a=0 (i=1), b=0 (j=1)
    expected[1, 2 + 2] += 1  # t=1, a=0, b=1 (j=2)
    expected[2 + 0, 1] += 1  # t=1, a=1 (i=0), b=0
    expected[2 + 0, 2 + 2] += 1  # t=1, a=1, b=1
    np.testing.assert_array_equal(ref, expected)


# --------------------------------------------------------------------- one call
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("t, n_states, n_motors", CASES)
def test_transition_counts_matches_reference(backend, t, n_states, n_motors, rng):
    pre, post, motor = random_transitions(rng, t, n_states, n_motors)
    out = transition_counts(pre, post, motor, n_states=n_states, n_motors=n_motors, backend=backend)
    s = sum(n_states)
    assert out.shape == (n_motors, s, s)
    assert out.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(out), ref_counts_bincount(pre, post, motor, n_states, n_motors))
    if t <= 300:
        np.testing.assert_array_equal(np.asarray(out), ref_counts_blocks(pre, post, motor, n_states, n_motors))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [np.uint8, np.int16, np.int64, "jax"])
def test_transition_counts_input_types(backend, dtype, rng):
    n_states, q = (6, 2, 3), 4
    pre, post, motor = random_transitions(rng, 300, n_states, q, np.int64)
    ref = ref_counts_bincount(pre, post, motor, n_states, q)
    if dtype == "jax":
        pre, post, motor = (jnp.asarray(x, jnp.int32) for x in (pre, post, motor))
    else:
        pre, post, motor = (x.astype(dtype) for x in (pre, post, motor))
    out = transition_counts(pre, post, motor, n_states=list(n_states), n_motors=q, backend=backend)
    np.testing.assert_array_equal(np.asarray(out), ref)


def test_auto_backend_matches_reference(rng):
    n_states, q = (4, 7), 2
    pre, post, motor = random_transitions(rng, 100, n_states, q)
    out = transition_counts(pre, post, motor, n_states=n_states, n_motors=q)
    np.testing.assert_array_equal(np.asarray(out), ref_counts_bincount(pre, post, motor, n_states, q))


def test_dependent_transitions(rng):
    """Structured data (post is a shifted copy of pre) concentrates counts; all kernels agree."""
    n_states, q = (5, 5, 5, 5), 2
    pre, _, motor = random_transitions(rng, 1000, n_states, q)
    post = np.where(motor[:, None] == 0, np.roll(pre, 1, axis=1), pre)
    ref = ref_counts_bincount(pre, post, motor, n_states, q)
    for backend in BACKENDS:
        out = transition_counts(pre, post, motor, n_states=n_states, n_motors=q, backend=backend)
        np.testing.assert_array_equal(np.asarray(out), ref)
    # Saccade 1 keeps every RF: the (a, a) blocks are diagonal.
    assert np.count_nonzero(ref[1, :5, :5] - np.diag(np.diag(ref[1, :5, :5]))) == 0


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n_states, n_motors", [((1,), 1), ((3, 1, 2), 4)])
def test_empty_batch_is_rejected_but_a_noop_in_a_stream(backend, n_states, n_motors):
    a = len(n_states)
    pre = np.zeros((0, a), np.int32)
    with pytest.raises(ValueError, match="empty"):
        transition_counts(pre, pre, np.zeros(0, np.int32), n_states=n_states, n_motors=n_motors, backend=backend)
    c = counter(n_states, n_motors, backend=backend)
    state = c.update(c.init(), pre, pre, np.zeros(0, np.int32))
    s = sum(n_states)
    assert c.total(state).shape == (n_motors, s, s)
    assert not c.total(state).any()
    assert c.n_seen(state) == 0


@pytest.mark.parametrize("backend", JITTABLE)
@pytest.mark.parametrize("t, n_states, n_motors", [CASES[2], CASES[4], CASES[6]])
def test_transition_counts_under_jit(backend, t, n_states, n_motors, rng):
    pre, post, motor = random_transitions(rng, t, n_states, n_motors)
    fn = jax.jit(lambda p, o, m: transition_counts(p, o, m, n_states=n_states, n_motors=n_motors, backend=backend))
    out = fn(jnp.asarray(pre), jnp.asarray(post), jnp.asarray(motor))
    np.testing.assert_array_equal(np.asarray(out), ref_counts_bincount(pre, post, motor, n_states, n_motors))


@pytest.mark.parametrize("backend", JITTABLE)
@pytest.mark.filterwarnings("ignore:Some donated buffers were not usable")
def test_vmap_over_batches(backend, rng):
    """Kernels are pure: vmapping over independent batches gives each batch's counts."""
    n_states, q = (3, 2), 2
    batches = [random_transitions(rng, 64, n_states, q) for _ in range(3)]
    pre, post, motor = (jnp.asarray(np.stack(x)) for x in zip(*batches, strict=True))
    fn = jax.vmap(lambda p, o, m: transition_counts(p, o, m, n_states=n_states, n_motors=q, backend=backend))
    out = np.asarray(fn(pre, post, motor))
    for i, (p, o, m) in enumerate(batches):
        np.testing.assert_array_equal(out[i], ref_counts_bincount(p, o, m, n_states, q))


@pytest.mark.parametrize("backend, kernel", [("scatter", "_scatter_add"), ("onehot", "_onehot_add")])
def test_no_retrace_on_same_shapes(backend, kernel, rng):
    jitted = getattr(counts_mod, kernel)
    n_states, q = (3, 5, 2, 2), 3
    pre, post, motor = random_transitions(rng, 77, n_states, q)
    transition_counts(pre, post, motor, n_states=n_states, n_motors=q, backend=backend)
    size = jitted._cache_size()
    for _ in range(3):
        pre, post, motor = random_transitions(rng, 77, n_states, q)
        out = transition_counts(pre, post, motor, n_states=list(n_states), n_motors=q, backend=backend)
        np.testing.assert_array_equal(np.asarray(out), ref_counts_bincount(pre, post, motor, n_states, q))
    assert jitted._cache_size() == size


# --------------------------------------------------------------------- bad input
N_STATES = (3, 1, 4)


def _good(rng, t=6):
    return random_transitions(rng, t, N_STATES, 2)


def _bad_inputs(rng):
    pre, post, motor = _good(rng)
    cases = {}
    cases["pre-too-many-rf"] = ((np.zeros((6, 4), np.int32), post, motor), r"pre must have shape \(T, A\)")
    cases["pre-too-few-rf"] = ((pre[:, :2], post, motor), r"pre must have shape \(T, A\)")
    cases["pre-1d"] = ((pre[:, 0], post, motor), r"pre must have shape")
    cases["post-wrong-rf"] = ((pre, post[:, :1], motor), r"post must have shape")
    cases["motor-2d"] = ((pre, post, motor[:, None]), r"motor must have shape \(T,\)")
    cases["mismatched-T-post"] = ((pre, post[:5], motor), r"same length T")
    cases["mismatched-T-motor"] = ((pre, post, motor[:4]), r"same length T")
    cases["float-pre"] = ((pre.astype(np.float32), post, motor), r"pre must be an integer array")
    cases["float-post"] = ((pre, post.astype(np.float64), motor), r"post must be an integer array")
    cases["float-motor"] = ((pre, post, motor.astype(np.float32)), r"motor must be an integer array")
    cases["bool-motor"] = ((pre, post, motor > 0), r"motor must be an integer array")
    neg = pre.copy()
    neg[2, 2] = -1
    cases["pre-negative"] = ((neg, post, motor), r"pre\[2, 2\] = -1 is out of range")
    high = post.copy()
    high[4, 1] = 1  # RF 1 has a single state
    cases["post-equal-n_states"] = ((pre, high, motor), r"post\[4, 1\] = 1 is out of range")
    high = pre.copy()
    high[0, 2] = 4
    cases["pre-equal-n_states"] = ((high, post, motor), r"pre\[0, 2\] = 4 is out of range")
    big = post.copy()
    big[5, 0] = 100
    cases["post-far-out"] = ((pre, big, motor), r"post\[5, 0\] = 100")
    m = motor.copy()
    m[3] = 2
    cases["motor-equal-n_motors"] = ((pre, post, m), r"motor\[3\] = 2 is out of range")
    m = motor.copy()
    m[1] = -1
    cases["motor-negative"] = ((pre, post, m), r"motor\[1\] = -1 is out of range")
    return cases


BAD_IDS = sorted(_bad_inputs(np.random.default_rng(0)))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("case", BAD_IDS)
def test_bad_input_raises(backend, case, rng):
    (pre, post, motor), match = _bad_inputs(rng)[case]
    with pytest.raises(ValueError, match=match):
        transition_counts(pre, post, motor, n_states=N_STATES, n_motors=2, backend=backend)
    c = counter(N_STATES, 2, backend=backend)
    with pytest.raises(ValueError, match=match):
        c.update(c.init(), pre, post, motor)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n_states=(), n_motors=1), "n_states"),
        (dict(n_states=(3, 0), n_motors=1), "n_states"),
        (dict(n_states=(3, 2), n_motors=0), "n_motors"),
        (dict(n_states=(3, 2), n_motors=1, backend="cuda"), "backend"),
    ],
)
def test_bad_arguments_raise(kwargs, match):
    pre = np.zeros((2, 2), np.int32)
    with pytest.raises(ValueError, match=match):
        transition_counts(pre, pre, np.zeros(2, np.int32), **kwargs)


@pytest.mark.parametrize("backend", JITTABLE)
def test_bad_shapes_raise_under_jit(backend, rng):
    pre, post, motor = _good(rng)
    fn = jax.jit(lambda p, o, m: transition_counts(p, o, m, n_states=N_STATES, n_motors=2, backend=backend))
    with pytest.raises(ValueError, match="pre must have shape"):
        fn(jnp.asarray(pre[:, :2]), jnp.asarray(post), jnp.asarray(motor))
    with pytest.raises(ValueError, match="same length T"):
        fn(jnp.asarray(pre), jnp.asarray(post[:3]), jnp.asarray(motor))


# --------------------------------------------------------------------- accumulation
@pytest.mark.parametrize("backend", BACKENDS)
def test_chunking_gives_identical_totals(backend, rng):
    n_states, q = (4, 1, 3, 6), 3
    t = 3000
    pre, post, motor = random_transitions(rng, t, n_states, q)
    ref = ref_counts_bincount(pre, post, motor, n_states, q)
    chunkings = [
        [t],
        [1000, 1000, 1000],
        [0, 1, 2047, 0, 952],
        list(np.diff(np.r_[0, np.sort(rng.choice(np.arange(1, t), 6, replace=False)), t])),
    ]
    for sizes in chunkings:
        assert sum(sizes) == t
        c = counter(n_states, q, backend=backend)
        assert c.name == backend
        state = c.init()
        start = 0
        for size in sizes:
            sl = slice(start, start + int(size))
            state = c.update(state, pre[sl], post[sl], motor[sl])
            start += int(size)
        total = c.total(state)
        assert total.dtype == np.int64
        assert c.n_seen(state) == t
        np.testing.assert_array_equal(total, ref, err_msg=f"chunks {sizes}")


@pytest.mark.parametrize("backend", BACKENDS)
def test_counter_init_is_zero(backend):
    c = counter((2, 3), 4, backend=backend)
    state = c.init()
    total = c.total(state)
    assert total.shape == (4, 5, 5) == c.shape
    assert not total.any()
    assert c.n_seen(state) == 0
    # Before any carry the high words are an all-zero int32 array (the old state had None there).
    high = np.asarray(state.high)
    assert high.shape == (4, 5, 5) and high.dtype == np.int32 and not high.any()
    assert np.shape(state.since_carry) == () and int(state.since_carry) == 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_restore_round_trip(backend, rng):
    n_states = (2, 3)
    total = rng.integers(0, 2**45, size=(2, 5, 5), dtype=np.int64)
    total[0, 0, 0] = 0
    total[1, 2, 3] = 2**30 - 1
    total[1, 3, 3] = 2**30
    total[1, 4, 4] = 2**31
    c = counter(n_states, 2, backend=backend)
    state = c.restore(total)
    np.testing.assert_array_equal(c.total(state), total)


@pytest.mark.parametrize("backend", BACKENDS)
def test_exact_past_2_31_per_cell(backend, rng):
    """Resume from totals above 2^31 (low part near 2^30) and keep counting exactly."""
    n_states, q = (2, 3), 2
    s = sum(n_states)
    base = np.zeros((q, s, s), np.int64)
    base[0, 1, 0] = 3 * 2**31 + 5
    base[0, 1, 2 + 1] = 3 * 2**31 + 2**30 - 7  # low part 2^30 - 7
    base[1, 0, 0] = 2**30 - 1
    base[1, 4, 4] = 2**33 + 2**30 - 1
    pre, post, motor = random_transitions(rng, 500, n_states, q)
    pre[:100] = [1, 2]
    post[:100] = [0, 1]
    motor[:100] = 0
    c = counter(n_states, q, backend=backend)
    state = c.restore(base)
    for lo in range(0, 500, 125):
        state = c.update(state, pre[lo : lo + 125], post[lo : lo + 125], motor[lo : lo + 125])
    expected = base + ref_counts_bincount(pre, post, motor, n_states, q)
    total = c.total(state)
    np.testing.assert_array_equal(total, expected)
    assert total[0, 1, 0] > 3 * 2**31 + 100
    assert total.sum() > 2**33


@pytest.mark.parametrize("backend", BACKENDS)
def test_carry_prevents_int32_overflow(backend, rng):
    """A low part close to 2^31 with ``since_carry`` near 2^30 must carry before adding."""
    n_states, q = (2, 2), 1
    s = sum(n_states)
    base = np.zeros((q, s, s), np.int64)
    base[0, 1, 1] = 6 * 2**30
    c = counter(n_states, q, backend=backend)
    state = c.restore(base)
    low = np.asarray(state.low).copy()
    low[0, 1, 1] = 2**31 - 30  # a legal low part: at most 2^30 - 1 + since_carry
    xp = np if backend == "numba" else jnp
    state = state._replace(low=xp.asarray(low), since_carry=xp.int32(2**30 - 10))
    expected = base.copy()
    expected[0, 1, 1] += 2**31 - 30
    pre = np.ones((50, 2), np.int32)
    post = np.array([[1, 0]] * 50, np.int32)
    motor = np.zeros(50, np.int32)
    state = c.update(state, pre, post, motor)
    state = c.update(state, pre, post, motor)
    expected += 2 * ref_counts_bincount(pre, post, motor, n_states, q)
    np.testing.assert_array_equal(c.total(state), expected)
    assert c.total(state)[0, 1, 1] == 8 * 2**30 + 70


@pytest.mark.parametrize("backend", BACKENDS)
def test_narrow_totals_are_the_totals_in_int32_while_they_fit(backend, rng):
    """total(narrow=True): the int64 totals' values, int32 while every high word is zero, int64 after a
    carry into them; always an array of its own (counting on does not change it, nor it the state)."""
    n_states, q = (3, 4), 2
    c = counter(n_states, q, backend=backend)
    state = c.init()
    for big in (0, 5 * 2**30):
        base = np.zeros((q, 7, 7), np.int64)
        base[1, 0, 3] = big
        state = c.restore(base)
        pre = rng.integers(0, n_states, (300, 2)).astype(np.int32)
        post = rng.integers(0, n_states, (300, 2)).astype(np.int32)
        motor = rng.integers(0, q, 300).astype(np.int32)
        state = c.update(state, pre, post, motor)
        wide, narrow = c.total(state), c.total(state, narrow=True)
        assert wide.dtype == np.int64 and narrow.dtype == (np.int64 if big else np.int32)
        np.testing.assert_array_equal(narrow, base + ref_counts_bincount(pre, post, motor, n_states, q))
        kept = narrow.copy()
        narrow[:] = -1
        np.testing.assert_array_equal(c.total(state), wide)
        state = c.update(state, pre, post, motor)
        np.testing.assert_array_equal(narrow, -1)
        assert not np.shares_memory(c.total(state, narrow=True), np.asarray(state.low))
        np.testing.assert_array_equal(c.total(state, narrow=True) - kept, ref_counts_bincount(pre, post, motor,
                                                                                               n_states, q))


def test_counts_state_fields():
    c = counter([3, 2], 2, backend="scatter")
    assert isinstance(c, Counter) and isinstance(c, ScatterCounter)
    assert (c.n_states, c.n_motors, c.shape, c.mesh) == ((3, 2), 2, (2, 5, 5), None)
    state = c.init()
    assert isinstance(state, CountsState)
    assert CountsState._fields == ("low", "high", "since_carry")
    assert state.low.shape == state.high.shape == (2, 5, 5)


@pytest.mark.parametrize("backend, cls", [("numba", NumbaCounter), ("onehot", OnehotCounter),
                                          ("scatter", ScatterCounter)])
def test_counter_subclass_per_backend(backend, cls):
    c = counter((2, 3), 2, backend=backend)
    assert type(c) is cls and c.name == backend
    assert repr(c) == f"{cls.__name__}(n_states=(2, 3), n_motors=2, mesh=None)"


# --------------------------------------------------------------------- Counter: jit, scan, pytree state
def ref_counts_weighted(pre, post, motor, n_states, n_motors, weight=None):
    """np.add.at over every RF pair (a, b) of the int64 weights (1 without): the weighted reference."""
    pre, post, motor = (np.asarray(x, np.int64) for x in (pre, post, motor))
    w = np.ones(len(motor), np.int64) if weight is None else np.asarray(weight, np.int64)
    off = np.concatenate([[0], np.cumsum(n_states)[:-1]]).astype(np.int64)
    s = int(np.sum(n_states))
    out = np.zeros((n_motors, s, s), np.int64)
    for a in range(len(n_states)):
        for b in range(len(n_states)):
            np.add.at(out, (motor, off[a] + pre[:, a], off[b] + post[:, b]), w)
    return out


JIT_N_STATES, JIT_Q, JIT_T, JIT_BATCHES = (3, 2, 4), 3, 64, 5
CELL = (0, 1, 3 + 1)  # (q, row, col) hit by the first rows of the first batch: RF 0 state 1 -> RF 1 state 1


def _jit_batches(rng, weighted):
    """JIT_BATCHES batches of JIT_T random transitions; the first 40 rows of batch 0 all hit CELL."""
    n = JIT_BATCHES * JIT_T
    pre, post, motor = random_transitions(rng, n, JIT_N_STATES, JIT_Q)
    pre[:40, 0], post[:40, 1], motor[:40] = 1, 1, 0
    weight = rng.integers(0, 1000, n).astype(np.int32) if weighted else None
    if weighted:
        weight[:40] = rng.integers(1, 1000, 40)
    return pre, post, motor, weight


def _near_carry_state(rng, c):
    """A state one update away from a carry: since_carry = 2^30 - 10, low[CELL] = 2^31 - 30 (legal:
    low <= 2^30 - 1 + since_carry), other low words below 2^30, random high words; and its int64
    value, computed from the words (independent of Counter.total)."""
    low = rng.integers(0, 2**30, c.shape).astype(np.int32)
    low[CELL] = 2**31 - 30
    high = rng.integers(0, 8, c.shape).astype(np.int32)
    value = (high.astype(np.int64) << 30) + low
    return CountsState(jnp.asarray(low), jnp.asarray(high), jnp.int32(2**30 - 10)), value


@pytest.mark.parametrize("seed", [101, 102])
@pytest.mark.parametrize("backend", JITTABLE)
@pytest.mark.parametrize("weighted", [False, True], ids=["plain", "weighted"])
@pytest.mark.parametrize("start", ["zero", "near-carry"])
def test_update_under_jit_and_scan_matches_numpy(backend, weighted, start, rng):
    """Counter.update inside jax.jit (one batch at a time) and inside lax.scan (all batches): the
    exact counts of a NumPy reference. From "near-carry", adding the first batch without a carry
    would wrap low[CELL] past 2^31 - 1: the traced carry (lax.cond) must run first."""
    c = counter(JIT_N_STATES, JIT_Q, backend=backend)
    pre, post, motor, weight = _jit_batches(rng, weighted)
    expected = ref_counts_weighted(pre, post, motor, JIT_N_STATES, JIT_Q, weight)
    n_total = len(motor) if weight is None else int(weight.sum())

    def initial():
        if start == "zero":
            return c.init(), np.zeros(c.shape, np.int64)
        return _near_carry_state(np.random.default_rng(7), c)

    split = [x if x is None else x.reshape(JIT_BATCHES, JIT_T, *x.shape[1:]) for x in (pre, post, motor, weight)]

    # jit, batch by batch
    step = jax.jit(lambda st, p, o, m, w: c.update(st, p, o, m, weight=w))
    state, base = initial()
    high0 = int(np.asarray(state.high)[CELL])
    for i in range(JIT_BATCHES):
        state = step(state, *(x if x is None else x[i] for x in split))
        if i == 0 and start == "near-carry":  # the carry happened, before the batch was added
            assert int(state.since_carry) == (JIT_T if weight is None else int(weight[:JIT_T].sum()))
            assert int(np.asarray(state.high)[CELL]) == high0 + 1
    np.testing.assert_array_equal(c.total(state), base + expected)
    assert all(isinstance(leaf, jax.Array) for leaf in jax.tree.leaves(state))
    assert c.n_seen(state) == c.n_seen(c.restore(base)) + n_total

    # lax.scan over the batches, the state as the carry
    def body(st, batch):
        p, o, m, w = batch
        return c.update(st, p, o, m, weight=w), None

    state, base = initial()
    state, _ = jax.jit(lambda st, xs: jax.lax.scan(body, st, xs))(state, tuple(split))
    np.testing.assert_array_equal(c.total(state), base + expected)
    assert int(state.since_carry) == n_total  # near-carry: carried before batch 0, so only these batches


@pytest.mark.parametrize("backend", JITTABLE)
def test_scan_carries_in_the_middle_of_a_scan(backend, rng):
    """since_carry so close to 2^30 that the third of five batches carries; the totals stay exact."""
    c = counter(JIT_N_STATES, JIT_Q, backend=backend)
    pre, post, motor, _ = _jit_batches(rng, False)
    state, base = _near_carry_state(np.random.default_rng(8), c)
    low = np.asarray(state.low).copy()
    low[CELL] = 2**30 + 5  # legal with since_carry below: at most 2^30 - 1 + since_carry
    state = CountsState(jnp.asarray(low), state.high, jnp.int32(2**30 - 1 - 2 * JIT_T - JIT_T // 2))
    base[CELL] = (int(np.asarray(state.high)[CELL]) << 30) + int(low[CELL])
    split = tuple(x.reshape(JIT_BATCHES, JIT_T, *x.shape[1:]) for x in (pre, post, motor))

    def body(st, batch):
        st = c.update(st, *batch)
        return st, st.since_carry

    state, since = jax.jit(lambda st, xs: jax.lax.scan(body, st, xs))(state, split)
    np.testing.assert_array_equal(c.total(state), base + ref_counts_weighted(pre, post, motor, JIT_N_STATES, JIT_Q))
    start = 2**30 - 1 - 2 * JIT_T - JIT_T // 2
    np.testing.assert_array_equal(np.asarray(since), [start + JIT_T, start + 2 * JIT_T, JIT_T, 2 * JIT_T, 3 * JIT_T])


@pytest.mark.parametrize("backend", BACKENDS)
def test_state_is_arrays_only(backend, rng):
    """The state is a pytree of arrays (np.ndarray or jax.Array), as made by init and restore, and
    int32 leaves of the documented shapes after updates."""
    c = counter((2, 3), 2, backend=backend)
    total = rng.integers(0, 2**40, c.shape)
    for state in (c.init(), c.restore(total)):
        leaves = jax.tree.leaves(state)
        assert len(leaves) == 3
        assert all(isinstance(leaf, (np.ndarray, jax.Array)) for leaf in leaves), [type(x) for x in leaves]
        assert [np.shape(x) for x in leaves] == [c.shape, c.shape, ()]
        assert all(np.asarray(x).dtype == np.int32 for x in leaves)
    pre, post, motor = random_transitions(rng, 30, (2, 3), 2)
    state = c.update(c.restore(total), pre, post, motor)
    leaves = jax.tree.leaves(state)
    assert [np.shape(x) for x in leaves] == [c.shape, c.shape, ()]
    assert all(np.asarray(x).dtype == np.int32 for x in leaves)
    assert all(isinstance(leaf, (np.ndarray, jax.Array)) for leaf in leaves), [type(x) for x in leaves]
    np.testing.assert_array_equal(c.total(state), total + ref_counts_weighted(pre, post, motor, (2, 3), 2))


@pytest.mark.parametrize("backend", BACKENDS)
def test_total_and_restore_round_trip_past_2_31(backend, rng):
    """c.restore(c.total(state)) holds the same totals, the same n_seen, and keeps counting exactly,
    on a state past 2^31 per cell that carried along the way."""
    n_states, q = (2, 3), 2
    c = counter(n_states, q, backend=backend)
    base = rng.integers(0, 2**45, size=c.shape, dtype=np.int64)
    base[0, 1, 1], base[0, 1, 2], base[1, 4, 4] = 2**31, 2**31 - 1, 3 * 2**31 + 2**30 - 1
    pre, post, motor = random_transitions(rng, 40, n_states, q)
    weight = rng.integers(2**23, 2**24, 40).astype(np.int32)  # about 2^29 per update: 4 updates carry
    state = c.restore(base)
    for _ in range(4):
        state = c.update(state, pre, post, motor, weight=weight)
    one = ref_counts_weighted(pre, post, motor, n_states, q, weight)
    total = c.total(state)
    assert total.dtype == np.int64 and total.max() > 2**31
    np.testing.assert_array_equal(total, base + 4 * one)
    n_seen = c.n_seen(state)
    again = c.restore(total)
    np.testing.assert_array_equal(c.total(again), total)
    assert c.n_seen(again) == n_seen == c.n_seen(c.restore(base)) + 4 * int(weight.sum())
    again = c.update(again, pre, post, motor, weight=weight)
    np.testing.assert_array_equal(c.total(again), base + 5 * one)
    top = np.zeros(c.shape, np.int64)  # the largest total restore takes
    top[1, 2, 3] = 2**60
    np.testing.assert_array_equal(c.total(c.restore(top)), top)


@pytest.mark.parametrize("validate", [True, False])
def test_numba_update_under_jit_is_refused(validate, rng):
    """The numba counter runs on host arrays: under jit or scan its update raises a ValueError that
    names the jittable backends, not a tracer error."""
    c = counter((2, 3), 2, backend="numba")
    pre, post, motor = random_transitions(rng, 8, (2, 3), 2)
    match = r"numba backend .* cannot run under jit.*scatter.*onehot"
    with pytest.raises(ValueError, match=match):
        jax.jit(lambda st, p, o, m: c.update(st, p, o, m, validate=validate))(c.init(), pre, post, motor)
    with pytest.raises(ValueError, match=match):  # only the state traced
        jax.jit(lambda st: c.update(st, pre, post, motor, validate=validate))(c.init())
    with pytest.raises(ValueError, match=match):  # only the batch traced
        state = c.init()
        jax.jit(lambda p: c.update(state, p, post, motor, validate=validate).low)(pre)
    with pytest.raises(ValueError, match=match):
        jax.lax.scan(lambda st, b: (c.update(st, *b, validate=validate), None), c.init(),
                     (pre[None], post[None], motor[None]))
    state = c.update(c.init(), pre, post, motor)  # and it still counts outside jit
    np.testing.assert_array_equal(c.total(state), ref_counts_weighted(pre, post, motor, (2, 3), 2))


# --------------------------------------------------------------------- large counts
T_BIG = 2**24 + 3


@pytest.mark.parametrize("backend", BACKENDS)
def test_cell_past_2_24_is_exact(backend):
    """float32 accumulation would stop at 2^24; the kernels must not."""
    pre = np.ones((T_BIG, 1), np.int32)
    pre[0] = 0
    post = np.zeros((T_BIG, 1), np.int32)
    post[-1] = 1
    motor = np.zeros(T_BIG, np.int32)
    out = np.asarray(transition_counts(pre, post, motor, n_states=[2], n_motors=2, backend=backend))
    expected = np.zeros((2, 2, 2), np.int64)
    expected[0, 0, 0] = 1
    expected[0, 1, 0] = T_BIG - 2  # 2^24 + 1: not a float32
    expected[0, 1, 1] = 1
    assert float(np.float32(expected[0, 1, 0])) != expected[0, 1, 0]
    np.testing.assert_array_equal(out, expected)


@pytest.mark.slow
def test_total_past_2_31_numba():
    """T * A * A > 2^31 counted transitions in one call and in a CountsState (about 30 s)."""
    a = 12
    pre = np.zeros((T_BIG, a), np.int32)
    pre[:, 0] = 1
    pre[:5, 0] = 0
    post = np.zeros((T_BIG, a), np.int32)
    motor = np.zeros(T_BIG, np.int32)
    n_states = [2] * a
    out = np.asarray(transition_counts(pre, post, motor, n_states=n_states, n_motors=1, backend="numba"))
    expected = np.zeros((1, 2 * a, 2 * a), np.int64)
    expected[0, 0::2, 0::2] = T_BIG
    expected[0, 0, 0::2] = 5
    expected[0, 1, 0::2] = T_BIG - 5
    np.testing.assert_array_equal(out, expected)
    assert out.astype(np.int64).sum() == T_BIG * a * a > 2**31
    c = counter(n_states, 1, backend="numba")
    state = c.update(c.init(), pre, post, motor)
    np.testing.assert_array_equal(c.total(state), expected)
    assert c.n_seen(state) == T_BIG


def test_scatter_refuses_tables_past_its_int32_index():
    with pytest.raises(ValueError, match="2\\^30 cells"):
        counter([20_000, 20_000], 1, backend="scatter").init()  # 12.8 GB: past the index, not the memory
    with pytest.raises(ValueError, match="2\\^30 cells"):  # 2^30: dropped entries need room past the table
        counter([2**14, 2**14], 1, backend="scatter").init()
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="2\\^30 cells"):  # before scanning and copying 8 GB (30 s)
        counter([2**15], 1, backend="scatter").restore(
            np.broadcast_to(np.zeros((1, 1, 1), np.int64), (1, 2**15, 2**15)))
    assert time.perf_counter() - t0 < 5


# --------------------------------------------------------------------- weights
def _weighted_case(rng, t, n_states, n_motors, max_weight):
    pre, post, motor = random_transitions(rng, t, n_states, n_motors)
    weight = rng.integers(0, max_weight + 1, size=t).astype(np.int32)
    # Reference: each transition repeated weight[t] times, counted unweighted.
    rep = np.repeat(np.arange(t), weight)
    expected = ref_counts_bincount(pre[rep], post[rep], motor[rep], n_states, n_motors)
    return pre, post, motor, weight, expected


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("max_weight", [1, 7, 300, 70_000])  # 300 and 70000: two and three bf16 digits
def test_weighted_counts_equal_repeated_transitions(backend, max_weight, rng):
    n_states, q = (3, 1, 4, 2), 3
    pre, post, motor, weight, expected = _weighted_case(rng, 40, n_states, q, max_weight)
    out = transition_counts(pre, post, motor, n_states=n_states, n_motors=q, backend=backend, weight=weight)
    np.testing.assert_array_equal(np.asarray(out), expected)
    c = counter(n_states, q, backend=backend)
    state = c.update(c.init(), pre, post, motor, weight=weight)
    np.testing.assert_array_equal(c.total(state), expected)
    assert c.n_seen(state) == int(weight.sum())


@pytest.mark.parametrize("backend", JITTABLE)
def test_weighted_counts_under_jit(backend, rng):
    n_states, q = (2, 3), 2
    pre, post, motor, weight, expected = _weighted_case(rng, 30, n_states, q, 1000)
    fn = jax.jit(lambda p, o, m, w: transition_counts(p, o, m, n_states=n_states, n_motors=q, backend=backend,
                                                      weight=w))
    np.testing.assert_array_equal(np.asarray(fn(pre, post, motor, weight)), expected)


@pytest.mark.parametrize(
    "weight, match",
    [
        (np.ones(5, np.int32), r"weight must have shape \(T,\) = \(6,\)"),
        (np.ones(6, np.float32), "weight must be an integer array"),
        (np.array([1, 1, -2, 1, 1, 1], np.int32), r"weight\[2\] = -2 is negative"),
    ],
    ids=["length", "dtype", "negative"],
)
def test_bad_weights_raise(weight, match, rng):
    pre, post, motor = _good(rng)
    with pytest.raises(ValueError, match=match):
        transition_counts(pre, post, motor, n_states=N_STATES, n_motors=2, weight=weight)
    with pytest.raises(ValueError, match=match):
        c = counter(N_STATES, 2)
        c.update(c.init(), pre, post, motor, weight=weight)


def test_weights_past_the_carry_limit_are_refused(rng):
    pre, post, motor = _good(rng)
    weight = np.full(6, 2**28, np.int32)  # total 1.5 * 2^30
    with pytest.raises(ValueError, match="total weight"):
        c = counter(N_STATES, 2)
        c.update(c.init(), pre, post, motor, weight=weight)


def test_restore_recovers_the_number_of_saccades(rng):
    n_states, q = (3, 1, 4), 2
    pre, post, motor = random_transitions(rng, 123, n_states, q)
    c = counter(n_states, q)
    state = c.update(c.init(), pre, post, motor)
    assert c.n_seen(c.restore(c.total(state))) == c.n_seen(state) == 123


def _resident_mib() -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="reads Linux's /proc/self/status")
def test_a_fresh_host_state_is_not_resident_until_counted():
    """The high words of a host counter's state are written only on a carry, so a new state's
    pages stay unmapped: 128 MB less under a 15x15 slab's peak (NumPy's zeros_like wrote them)."""
    from sensorimotor_jax.counts import NumbaCounter

    NumbaCounter((2,), 1).init()  # load the kernel first (numba's own memory)
    s = 4096  # (2, S, S) int32: 128 MiB per word
    before = _resident_mib()
    state = NumbaCounter((s,), 2).init()
    grown = _resident_mib() - before
    assert state.high.shape == (2, s, s) and not state.high.any()
    assert grown < 32, f"a fresh state made {grown:.0f} MiB resident"


# --------------------------------------------------------------------- state-map lookups
@pytest.mark.parametrize("backend", BACKENDS)
def test_update_mapped_counts_the_map_lookups(rng, backend):
    """update_mapped (rows looked up in a state map, in batches) against a float64-free loop over
    the saccades: each (motor, y, x, weight) row adds weight to every (pre a, post b) cell."""
    n_states, q, ph, pw = (3, 5, 2), 4, 7, 6
    states = np.stack([rng.integers(0, n, (ph, pw)) for n in n_states], axis=-1).astype(np.int16)
    shifts = np.array([[0, 1], [1, 0], [-1, -1], [2, -2]], np.int32)
    t = 40
    motor = rng.integers(0, q, t).astype(np.int32)
    y = np.array([rng.integers(max(0, -shifts[m, 0]), ph - max(0, shifts[m, 0])) for m in motor])
    x = np.array([rng.integers(max(0, -shifts[m, 1]), pw - max(0, shifts[m, 1])) for m in motor])
    weight = rng.integers(1, 9, t).astype(np.int32)
    off = np.concatenate([[0], np.cumsum(n_states)[:-1]])
    s = sum(n_states)
    want = np.zeros((q, s, s), np.int64)
    for m, yy, xx, w in zip(motor, y, x, weight, strict=True):
        pre, post = states[yy, xx], states[yy + shifts[m, 0], xx + shifts[m, 1]]
        for a in range(len(n_states)):
            for b in range(len(n_states)):
                want[m, off[a] + pre[a], off[b] + post[b]] += w
    c = counter(n_states, q, backend=backend)
    state = c.update_mapped(c.init(), states, motor, y, x, weight, shifts, block=7)  # a ragged last batch
    np.testing.assert_array_equal(c.total(state), want)
    # On top of earlier totals.
    again = c.update_mapped(state, states, motor, y, x, weight, shifts, block=t)
    np.testing.assert_array_equal(c.total(again), 2 * want)


@pytest.mark.parametrize("backend", BACKENDS)
def test_update_mapped_carries_before_a_low_word_would_wrap(backend):
    """A cell at 2^31 - 3 in the low words with the carry budget spent: update_mapped carries into
    the high words before adding (the exact total, not a wrapped int32)."""
    c = counter((2,), 1, backend=backend)
    low = np.zeros((1, 2, 2), np.int32)
    low[0, 1, 0] = 2**31 - 3
    xp = np if backend == "numba" else jnp
    state = CountsState(xp.asarray(low), xp.zeros((1, 2, 2), np.int32), xp.asarray(2**30 - 1, np.int32))
    states = np.array([[[1], [0]]], np.int16)  # (1, 2, 1): state 1 at x = 0, state 0 at x = 1
    one = np.zeros(1, np.int32)
    state = c.update_mapped(state, states, one, one, one, np.array([10], np.int32), np.array([[0, 1]]), block=1)
    total = c.total(state)
    assert total[0, 1, 0] == 2**31 - 3 + 10 and total.sum() == 2**31 - 3 + 10
