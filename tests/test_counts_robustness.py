"""Robustness of the counts: overflowing weights, out-of-range indices on every kernel (host,
``jit``, numba without validation), padded rows, checkify, and argument checks."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.experimental import checkify

from sensorimotor_jax import counts as counts_mod
from sensorimotor_jax.counts import (
    counter,
    default_backend,
    transition_counts,
    validate_transitions,
)

BACKENDS = ("numba", "scatter", "onehot")
JITTABLE = ("scatter", "onehot")


def ref_counts_dropping(pre, post, motor, n_states, n_motors, weight=None):
    """int64 loop over entries (t, a, b); an entry with an out-of-range motor, pre[t, a] or
    post[t, b] (or a negative weight) counts nothing."""
    pre, post, motor = (np.asarray(x).astype(object) for x in (pre, post, motor))  # no wrapping
    off = np.concatenate([[0], np.cumsum(n_states)[:-1]])
    s = int(sum(n_states))
    out = np.zeros((n_motors, s, s), np.int64)
    for t in range(len(motor)):
        w = 1 if weight is None else int(weight[t])
        if not 0 <= motor[t] < n_motors or w < 0:
            continue
        for a in range(len(n_states)):
            if not 0 <= pre[t, a] < n_states[a]:
                continue
            for b in range(len(n_states)):
                if 0 <= post[t, b] < n_states[b]:
                    out[motor[t], off[a] + pre[t, a], off[b] + post[t, b]] += w
    return out


# --------------------------------------------------------------------- defect 1: weights
ONE_CELL = dict(n_states=[1], n_motors=1)
OVERFLOWING = [
    pytest.param(np.array([2**63 - 1, 2], np.int64), id="int64-max-plus-2"),
    pytest.param(np.array([2**62] * 4, np.int64), id="4x2^62-sums-to-0"),
    pytest.param(np.array([2**63, 2**63], np.uint64), id="uint64-2^63"),
    pytest.param(np.array([2**31, 0], np.int64), id="one-past-int32"),
    pytest.param(np.array([2**32 + 1, 0], np.uint64), id="wraps-to-1-in-int32"),
]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("weight", OVERFLOWING)
def test_overflowing_weights_are_refused(backend, weight):
    """Used to return [[[1]]], [[[0]]], ... (int64 sum wrapped, then the int32 cast)."""
    _weight_refused_everywhere(backend, weight, r"weight\[0\] = \d+ is past 2\^31 - 1")


def _weight_refused_everywhere(backend, weight, match: str) -> None:
    """``weight`` on one cell is refused by transition_counts and by Counter.update, validated or not."""
    t = len(weight)
    p, m = np.zeros((t, 1), np.int32), np.zeros(t, np.int32)
    with pytest.raises(ValueError, match=match):
        transition_counts(p, p, m, **ONE_CELL, backend=backend, weight=weight)
    for validate in (True, False):
        c = counter([1], 1, backend=backend)
        with pytest.raises(ValueError, match=match):
            c.update(c.init(), p, p, m, weight=weight, validate=validate)


@pytest.mark.parametrize("backend", BACKENDS)
def test_refused_update_leaves_the_state_usable(backend):
    """A refused update used to leave n_seen negative, which disabled every later carry: three
    valid updates of weight 2^30 - 1 then totalled -1,073,741,826."""
    p, m = np.zeros((2, 1), np.int32), np.zeros(2, np.int32)
    c = counter([1], 1, backend=backend)
    state = c.init()
    with pytest.raises(ValueError):
        c.update(state, p, p, m, weight=np.array([2**63 - 1, 2]))
    assert c.n_seen(state) == 0 and int(state.since_carry) == 0
    for _ in range(3):
        state = c.update(state, p[:1], p[:1], m[:1], weight=np.array([2**30 - 1]))
    assert c.total(state)[0, 0, 0] == 3 * (2**30 - 1)
    assert c.n_seen(state) == 3 * (2**30 - 1)


@pytest.mark.parametrize("backend", BACKENDS)
def test_total_weight_limit_is_exact_at_the_boundary(backend):
    p, m = np.zeros((2, 1), np.int32), np.zeros(2, np.int32)
    out = transition_counts(p, p, m, **ONE_CELL, backend=backend, weight=np.array([2**30, 2**30 - 2], np.uint64))
    assert int(np.asarray(out)[0, 0, 0]) == 2**31 - 2
    with pytest.raises(ValueError, match="weights sum to 2\\^31 - 1 or more"):
        transition_counts(p, p, m, **ONE_CELL, backend=backend, weight=np.array([2**30, 2**30 - 1]))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.uint32, np.uint64, np.int8, np.int64])
def test_weights_of_every_integer_dtype(backend, dtype, rng):
    n_states, q = (3, 2), 2
    t = 40
    pre = rng.integers(0, n_states, size=(t, 2))
    post = rng.integers(0, n_states, size=(t, 2))
    motor = rng.integers(0, q, size=t)
    weight = rng.integers(0, min(np.iinfo(dtype).max, 2**20) + 1, size=t).astype(dtype)
    expected = ref_counts_dropping(pre, post, motor, n_states, q, weight)
    out = transition_counts(pre, post, motor, n_states=n_states, n_motors=q, backend=backend, weight=weight)
    np.testing.assert_array_equal(np.asarray(out), expected)


@pytest.mark.parametrize(
    "weight, match",
    [
        (np.ones(6, bool), "weight must be an integer array"),
        (np.ones(6, np.float64), "weight must be an integer array"),
        (np.ones(6, object), "weight must be an integer array"),
        (np.ones(6, "m8[s]"), "weight must be an integer array"),
        (np.ones((6, 1), np.int32), r"weight must have shape \(T,\)"),
        (np.ones(7, np.int32), r"weight must have shape \(T,\)"),
        ([1] * 6, r"weight must have shape \(T,\)"),
    ],
    ids=["bool", "float", "object", "timedelta", "2d", "long", "list"],
)
@pytest.mark.parametrize("validate", [True, False])
def test_bad_weights_raise_even_without_validation(weight, match, validate, rng):
    pre = rng.integers(0, 3, size=(6, 2))
    motor = np.zeros(6, np.int32)
    with pytest.raises(ValueError, match=match):
        c = counter((3, 3), 1, backend="scatter")
        c.update(c.init(), pre, pre, motor, weight=weight, validate=validate)


# --------------------------------------------------------------------- defect 2: numba kernel bounds
def _guarded_table(q, s):
    """A (Q, S, S) view into a larger zeroed array: a write past the view lands in the guard."""
    big = np.zeros((q + 2, s, s), np.int32)
    return big, big[1:-1]


def test_numba_kernel_never_writes_outside_its_table():
    """Out-of-range motor / row / column indices, negative ones included, are skipped (far ones:
    test_numba_without_validation_survives_a_far_motor, in a subprocess)."""
    from sensorimotor_jax._kernels.numba_counts import count_rows

    q, s = 2, 3
    good_rows = np.array([[0, 2]], np.int32)
    good_cols = np.array([[1, 2]], np.int32)
    bad = [  # (rows, cols, motor): one bad index each
        (good_rows, good_cols, q),
        (good_rows, good_cols, -1),
        (np.array([[s, 0]], np.int32), good_cols, 0),
        (np.array([[-1, 0]], np.int32), good_cols, 0),
        (good_rows, np.array([[1, s]], np.int32), 1),
        (good_rows, np.array([[-1, 1]], np.int32), 1),
    ]
    rows = np.concatenate([good_rows] + [r for r, _, _ in bad])
    cols = np.concatenate([good_cols] + [c for _, c, _ in bad])
    motor = np.array([1] + [m for _, _, m in bad], np.int32)
    weight = np.arange(1, len(motor) + 1, dtype=np.int32)
    big, out = _guarded_table(q, s)
    count_rows(rows, cols, motor, weight, out)
    assert not big[0].any() and not big[-1].any()
    expected = np.zeros((q, s, s), np.int64)
    for t in range(len(motor)):  # the in-range part of each row
        if not 0 <= motor[t] < q:
            continue
        for r in rows[t]:
            for c in cols[t]:
                if 0 <= r < s and 0 <= c < s:
                    expected[motor[t], r, c] += weight[t]
    np.testing.assert_array_equal(out, expected)
    assert expected.sum() > 0


NUMBA_FAR_SCRIPT = """
import numpy as np
from sensorimotor_jax.counts import counter
c = counter((2, 3), 2, backend="numba")
pre = np.array([[1, 2], [0, 0], [1, 1]], np.int32)
motor = np.array([1, 10**8, -5], np.int32)
state = c.update(c.init(), pre, pre, motor, validate=False)
total = c.total(state)
print("SUM", int(total.sum()), int(total[1].sum()))
"""


def test_numba_without_validation_survives_a_far_motor():
    """motor = 10^8 with validate=False used to write far past the table (exit 139)."""
    proc = subprocess.run([sys.executable, "-c", NUMBA_FAR_SCRIPT], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-2000:])
    assert "SUM 4 4" in proc.stdout


# --------------------------------------------------------------------- padding, on every backend
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("weighted", [False, True])
def test_padded_rows_are_ignored_without_validation(backend, weighted, rng):
    """Rows with motor = Q (weight 0, as exploration pads them; or any weight) count nothing."""
    n_states, q, t, pad = (3, 1, 4), 3, 50, 7
    pre = rng.integers(0, n_states, size=(t + pad, 3)).astype(np.int32)
    post = rng.integers(0, n_states, size=(t + pad, 3)).astype(np.int32)
    motor = rng.integers(0, q, size=t + pad).astype(np.int32)
    motor[t:] = q
    weight = None
    if weighted:
        weight = rng.integers(1, 300, size=t + pad).astype(np.int32)
        weight[t : t + 4] = 0
    expected = ref_counts_dropping(pre[:t], post[:t], motor[:t], n_states, q, None if weight is None else weight[:t])
    c = counter(n_states, q, backend=backend)
    state = c.update(c.init(), pre, post, motor, validate=False, weight=weight)
    np.testing.assert_array_equal(c.total(state), expected)
    with pytest.raises(ValueError, match=rf"motor\[{t}\] = {q} is out of range"):
        c.update(c.init(), pre, post, motor, weight=weight)


# --------------------------------------------------------------------- defect 10: out of range under jit
def _out_of_range_batch(rng, n_states, q):
    t = 64
    pre = rng.integers(0, n_states, size=(t, len(n_states))).astype(np.int32)
    post = rng.integers(0, n_states, size=(t, len(n_states))).astype(np.int32)
    motor = rng.integers(0, q, size=t).astype(np.int32)
    s = sum(n_states)
    pre[0, 0] = n_states[0]  # the first state of RF 1: same block row range, wrong RF
    pre[1, -1] = n_states[-1]  # the first row of the next saccade's block (flat index overflow)
    pre[2, 1] = -1
    post[3, 0] = n_states[0]
    post[4, -1] = s + 5
    post[5, 1] = -1
    motor[6] = q  # exploration's padding
    motor[7] = -1  # the last saccade's block, by negative indexing
    motor[8] = 10**6
    pre[9] = 2**31 - 1
    return pre, post, motor


@pytest.mark.parametrize("backend", JITTABLE)
@pytest.mark.parametrize("weighted", [False, True])
def test_out_of_range_entries_are_dropped_under_jit(backend, weighted, rng):
    """Under jit, validation cannot see values: the scatter kernel used to count them in
    another RF's or another saccade's block."""
    n_states, q = (3, 2, 4), 3
    pre, post, motor = _out_of_range_batch(rng, n_states, q)
    weight = rng.integers(0, 1000, size=len(motor)).astype(np.int32) if weighted else None
    if weighted:
        weight[10] = -3  # a negative weight drops its row
    expected = ref_counts_dropping(pre, post, motor, n_states, q, weight)
    fn = jax.jit(lambda p, o, m, w: transition_counts(p, o, m, n_states=n_states, n_motors=q, backend=backend,
                                                      weight=w))
    np.testing.assert_array_equal(np.asarray(fn(pre, post, motor, weight)), expected)


@pytest.mark.parametrize("backend", JITTABLE)
def test_out_of_range_entries_are_dropped_without_validation(backend, rng):
    """The same on concrete arrays with validate=False; int64 values past int32 must not wrap
    into range on the way to the device."""
    n_states, q = (3, 2, 4), 3
    pre, post, motor = (x.astype(np.int64) for x in _out_of_range_batch(rng, n_states, q))
    pre[11, 0] = 2**32 + 1  # wraps to 1 in int32
    motor[12] = 2**32  # wraps to 0
    expected = ref_counts_dropping(pre, post, motor, n_states, q)
    c = counter(n_states, q, backend=backend)
    state = c.update(c.init(), pre, post, motor, validate=False)
    np.testing.assert_array_equal(c.total(state), expected)


@pytest.mark.parametrize("backend", JITTABLE)
def test_checked_mode_raises_under_jit(backend, rng):
    n_states, q = (3, 2, 4), 3
    pre, post, motor = _out_of_range_batch(rng, n_states, q)
    weight = rng.integers(0, 1000, size=len(motor)).astype(np.int32)

    def count(p, o, m, w):
        return transition_counts(p, o, m, n_states=n_states, n_motors=q, backend=backend, weight=w, checked=True)

    fn = checkify.checkify(jax.jit(count))
    good = slice(13, None)
    err, out = fn(pre[good], post[good], motor[good], weight[good])
    err.throw()
    np.testing.assert_array_equal(np.asarray(out), ref_counts_dropping(pre[good], post[good], motor[good], n_states,
                                                                        q, weight[good]))
    cases = [  # (rows, message): each slice holds one kind of bad value
        (slice(0, 1), r"pre\[0, 0\] = 3 is out of range"),
        (slice(3, 4), r"post\[0, 0\] = 3 is out of range"),
        (slice(6, 7), r"motor\[0\] = 3 is out of range"),
        (slice(7, 8), r"motor\[0\] = -1 is out of range"),
    ]
    for sl, match in cases:
        err, _ = fn(pre[sl], post[sl], motor[sl], weight[sl])
        with pytest.raises(ValueError, match=match):  # checkify.JaxRuntimeError is a ValueError
            err.throw()
    neg = weight[good].copy()
    neg[2] = -1
    err, _ = fn(pre[good], post[good], motor[good], neg)
    with pytest.raises(ValueError, match=r"weight\[2\] = -1 is negative"):
        err.throw()
    big = np.full(len(neg), 2**30, np.int32)
    err, _ = fn(pre[good], post[good], motor[good], big)
    with pytest.raises(ValueError, match="the weights sum to 2\\^31 - 1 or more"):
        err.throw()
    with pytest.raises(ValueError, match="checkify"):  # checked=True without checkify says so
        jax.jit(count)(pre, post, motor, weight)


def test_numba_under_jit_is_refused():
    fn = jax.jit(lambda p: transition_counts(p, p, p[:, 0], n_states=(3,), n_motors=3, backend="numba"))
    with pytest.raises(ValueError, match="cannot run under jit"):
        fn(jnp.zeros((4, 1), jnp.int32))


# --------------------------------------------------------------------- issue 11: exactness of chunking
HEAVY_ROWS, HEAVY_WEIGHT = 200_002, 255  # 51,000,510: each device's share is past 2^24 / 255 rows


def _heavy_cell():
    pre = np.ones((HEAVY_ROWS, 1), np.int32)
    motor = np.zeros(HEAVY_ROWS, np.int32)
    weight = np.full(HEAVY_ROWS, HEAVY_WEIGHT, np.int32)
    return pre, motor, weight


@pytest.mark.parametrize("backend", BACKENDS)
def test_many_heavy_rows_in_one_cell(backend):
    pre, motor, weight = _heavy_cell()
    out = np.asarray(transition_counts(pre, pre, motor, n_states=[2], n_motors=1, backend=backend, weight=weight))
    assert out[0, 1, 1] == HEAVY_ROWS * HEAVY_WEIGHT == 51_000_510
    assert out.sum() == out[0, 1, 1]


@pytest.mark.parametrize("backend", JITTABLE)
def test_many_heavy_rows_in_one_cell_under_jit(backend):
    pre, motor, weight = _heavy_cell()
    fn = jax.jit(lambda p, m, w: transition_counts(p, p, m, n_states=[2], n_motors=1, backend=backend, weight=w))
    assert int(np.asarray(fn(pre, motor, weight))[0, 1, 1]) == 51_000_510


SHARDED_SCRIPT = """
import jax, numpy as np
from sensorimotor_jax.counts import counter, device_mesh, transition_counts
assert len(jax.devices()) == 2, jax.devices()
mesh = device_mesh(2)
rows, w = {rows}, {weight}
pre = np.ones((rows, 1), np.int32)
motor = np.zeros(rows, np.int32)
weight = np.full(rows, w, np.int32)
for backend in ("onehot", "scatter"):
    out = np.asarray(transition_counts(pre, pre, motor, n_states=[2], n_motors=1, backend=backend, mesh=mesh,
                                       weight=weight))
    print("ONECALL", backend, int(out[0, 1, 1]), int(out.sum()))
    # Padded rows (motor = Q, weight 0) and an odd T, through the stream without validation.
    p = np.concatenate([pre, np.zeros((3, 1), np.int32)])
    m = np.concatenate([motor, np.ones(3, np.int32)])
    ww = np.concatenate([weight, np.zeros(3, np.int32)])
    c = counter([2], 1, backend=backend, mesh=mesh)
    assert c.name == backend and c.mesh is mesh
    state = c.update(c.init(), p, p, m, weight=ww, validate=False)
    total = c.total(state)
    print("STREAM", backend, int(total[0, 1, 1]), int(total.sum()))
"""


def test_sharded_paths_are_exact_with_weights():
    """With 2 devices, onehot gave 51,000,512 instead of 51,000,510: each device multiplied its
    100,001 rows in one product, past float32's exact range."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    script = textwrap.dedent(SHARDED_SCRIPT.format(rows=HEAVY_ROWS, weight=HEAVY_WEIGHT))
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    expected = HEAVY_ROWS * HEAVY_WEIGHT
    for kind in ("ONECALL", "STREAM"):
        for backend in ("onehot", "scatter"):
            assert f"{kind} {backend} {expected} {expected}" in proc.stdout, proc.stdout


def test_onehot_chunks_every_product(monkeypatch, rng):
    """Shrink the chunk to a few rows so that a small batch spans several chunks and a remainder:
    the counts stay exact (the scan and the tail are both counted)."""
    monkeypatch.setattr(counts_mod, "_ONEHOT_MAX_T", 256 * 3)  # 3 weighted rows, 768 plain rows per chunk
    counts_mod._onehot_add.clear_cache()
    try:
        n_states, q = (3, 2), 2
        for t, weighted in ((10, True), (9, True), (2, True), (1600, False), (1536, False)):
            pre = rng.integers(0, n_states, size=(t, 2))
            post = rng.integers(0, n_states, size=(t, 2))
            motor = rng.integers(0, q, size=t)
            weight = rng.integers(0, 2**20, size=t) if weighted else None
            out = transition_counts(pre, post, motor, n_states=n_states, n_motors=q, backend="onehot", weight=weight)
            np.testing.assert_array_equal(np.asarray(out), ref_counts_dropping(pre, post, motor, n_states, q, weight))
    finally:
        counts_mod._onehot_add.clear_cache()


# --------------------------------------------------------------------- arguments
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n_states=(2.7, 3), n_motors=1), "n_states must be an integer; got 2.7"),
        (dict(n_states=(True, 3), n_motors=1), "n_states must be an integer; got True"),
        (dict(n_states=("2", 3), n_motors=1), "n_states must be an integer"),
        (dict(n_states=3, n_motors=1), "n_states must be a non-empty list"),
        (dict(n_states=(), n_motors=1), "n_states must be a non-empty list"),
        (dict(n_states=(2, -1), n_motors=1), "n_states must be a non-empty list of positive ints"),
        (dict(n_states=(2, 2**31), n_motors=1), "past the int32 state indices"),
        (dict(n_states=(2, 3), n_motors=-2), "n_motors must be >= 1"),
        (dict(n_states=(2, 3), n_motors=1.5), "n_motors must be an integer; got 1.5"),
        (dict(n_states=(2, 3), n_motors=None), "n_motors must be an integer"),
    ],
)
def test_bad_sizes_raise_everywhere(kwargs, match):
    pre = np.zeros((2, 2), np.int32)
    motor = np.zeros(2, np.int32)
    with pytest.raises(ValueError, match=match):
        transition_counts(pre, pre, motor, **kwargs)
    with pytest.raises(ValueError, match=match):
        validate_transitions(pre, pre, motor, **kwargs)
    with pytest.raises(ValueError, match=match):
        counter(kwargs["n_states"], kwargs["n_motors"])


def test_integral_float_sizes_are_accepted(rng):
    pre = rng.integers(0, 2, size=(5, 2))
    motor = np.zeros(5, np.int64)
    out = transition_counts(pre, pre, motor, n_states=(2.0, np.int16(2)), n_motors=np.float32(1.0), backend="scatter")
    np.testing.assert_array_equal(np.asarray(out), ref_counts_dropping(pre, pre, motor, (2, 2), 1))


@pytest.mark.parametrize("dtype", [bool, np.float16, object, "m8[s]", "M8[s]", np.complex64, "U1"])
def test_non_integer_states_are_refused(dtype):
    good = np.zeros((3, 2), np.int32)
    bad = np.zeros((3, 2)).astype(dtype)
    motor = np.zeros(3, np.int32)
    for validate in (True, False):
        with pytest.raises(ValueError, match="pre must be an integer array"):
            c = counter((2, 2), 1, backend="scatter")
            c.update(c.init(), bad, good, motor, validate=validate)
    with pytest.raises(ValueError, match="motor must be an integer array"):
        transition_counts(good, good, bad[:, 0], n_states=(2, 2), n_motors=1)


def test_transitions_near_2_31_are_refused_without_allocating():
    """T = 2^31 - 1 rows (zero-stride views: nothing is allocated) are refused from the shape."""
    pre = np.broadcast_to(np.zeros((1, 1), np.int8), (2**31 - 1, 1))
    motor = np.broadcast_to(np.zeros(1, np.int8), (2**31 - 1,))
    with pytest.raises(ValueError, match="at most 2\\^31 - 2 transitions"):
        transition_counts(pre, pre, motor, n_states=[1], n_motors=1)
    for validate in (True, False):
        with pytest.raises(ValueError, match="at most 2\\^31 - 2 transitions"):
            c = counter([1], 1)
            c.update(c.init(), pre, pre, motor, validate=validate)


@pytest.mark.parametrize(
    "total, match",
    [
        (np.full((1, 2, 2), -1, np.int64), r"total\[0, 0, 0\] = -1 is not a count"),
        (np.full((1, 2, 2), 2**62, np.int64), r"is not a count in \[0, 2\^60\]"),
        (np.zeros((1, 2, 3), np.int64), "total must have shape"),
        (np.zeros((1, 2, 2), np.float64), "total must be an integer array"),
    ],
)
@pytest.mark.parametrize("backend", BACKENDS)
def test_restore_refuses_bad_totals(total, match, backend):
    with pytest.raises(ValueError, match=match):
        counter((2,), 1, backend=backend).restore(total)


def test_restore_counts_saccades_past_int64_sums():
    """Near 2^60 in each of 16 cells sums past int64: the number of saccades still comes out exact."""
    total = np.full((4, 2, 2), 2**60, np.int64)
    total[0, 0, 0] -= 7
    total[1, 1, 1] -= 9
    c = counter((2,), 4, backend="scatter")
    assert c.n_seen(c.restore(total)) == 16 * 2**60 - 16


def test_default_backend_is_scatter_without_numba(monkeypatch):
    monkeypatch.setattr(counts_mod, "_numba_available", lambda: False)
    expected = "scatter" if jax.default_backend() == "cpu" else "onehot"
    assert default_backend() == expected
    assert counter((2,), 1).name == expected


@pytest.mark.parametrize("backend", ["numba", "scatter", "onehot"])
def test_padding_marked_by_n_valid_counts_in_no_total(backend):
    """A fixed-size batch whose rows from n_valid on are padding (motor = Q) gives the totals and
    n_seen of its valid rows alone; padding needs validate=False and no weight."""
    rng = np.random.default_rng(3)
    n_states, q, t, valid = (3, 4), 2, 50, 37
    pre = np.stack([rng.integers(0, n, t) for n in n_states], 1).astype(np.int32)
    post = np.stack([rng.integers(0, n, t) for n in n_states], 1).astype(np.int32)
    motor = rng.integers(0, q, t).astype(np.int32)
    motor[valid:] = q
    c = counter(n_states, q, backend=backend)
    padded = c.update(c.init(), pre, post, motor, validate=False, n_valid=valid)
    exact = c.update(c.init(), pre[:valid], post[:valid], motor[:valid])
    np.testing.assert_array_equal(c.total(padded), c.total(exact))
    assert c.n_seen(padded) == c.n_seen(exact) == valid
    # The carry budget is spent by the valid rows only (the old state's n_seen counter).
    assert int(padded.since_carry) == int(exact.since_carry) == valid
    for kw in (dict(validate=True), dict(validate=False, weight=np.ones(t, np.int32))):
        with pytest.raises(ValueError, match="n_valid"):
            c.update(c.init(), pre, post, motor, n_valid=valid, **kw)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [np.int8, np.int32, np.int64])
def test_a_weight_of_minus_one_is_refused(backend, dtype):
    """-1, the negative weight closest to valid, is refused like any other (the host check was
    only tested with -2)."""
    _weight_refused_everywhere(backend, np.array([1, -1, 1], dtype), r"weight\[1\] = -1 is negative")


@pytest.mark.parametrize("backend", JITTABLE)
def test_unsigned_values_past_int32_are_dropped_without_validation(backend, rng):
    """uint64 states and motors past int32 (2^32 + 1 would wrap to 1, 2^32 to 0) saturate and count
    nowhere, as their int64 twins do (test_out_of_range_entries_are_dropped_without_validation; numba
    makes no such promise without validation)."""
    n_states, q, t = (3, 2, 4), 3, 40
    pre = np.stack([rng.integers(0, n, t) for n in n_states], 1).astype(np.uint64)
    post = np.stack([rng.integers(0, n, t) for n in n_states], 1).astype(np.uint64)
    motor = rng.integers(0, q, t).astype(np.uint64)
    pre[0, 0] = 2**32 + 1
    post[1, 1] = 2**32 + 1
    motor[2] = 2**32
    pre[3, 2] = 2**63 + 2
    motor[4] = 2**64 - 1
    expected = ref_counts_dropping(pre, post, motor, n_states, q)
    c = counter(n_states, q, backend=backend)
    state = c.update(c.init(), pre, post, motor, validate=False)
    np.testing.assert_array_equal(c.total(state), expected)
