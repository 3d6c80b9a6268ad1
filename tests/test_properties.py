"""Property tests: transition counts and chunked accumulation against a NumPy reference."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from sensorimotor_jax.counts import counter, transition_counts

PROPERTY_BACKENDS = ("numba", "scatter")
# The scatter kernel compiles once per shape (about 0.3 s each), so keep the example count modest.
SETTINGS = settings(max_examples=25, deadline=None)


def reference(pre, post, motor, n_states, n_motors):
    """out[q, off_a + i, off_b + j] += 1 for every t, a, b: a plain triple loop, int64."""
    off = np.concatenate([[0], np.cumsum(n_states)[:-1]]).astype(np.int64)
    s = int(sum(n_states))
    out = np.zeros((n_motors, s, s), np.int64)
    for t in range(len(motor)):
        for a in range(len(n_states)):
            out[motor[t], off[a] + pre[t, a], off + post[t]] += 1
    return out


@st.composite
def transition_batches(draw, max_t=200):
    n_states = draw(st.lists(st.integers(1, 7), min_size=1, max_size=6))
    n_motors = draw(st.integers(1, 4))
    t = draw(st.integers(0, max_t))
    a = len(n_states)
    limit = np.asarray(n_states)
    pre = draw(arrays(np.int64, (t, a), elements=st.integers(0, 6))) % limit
    post = draw(arrays(np.int64, (t, a), elements=st.integers(0, 6))) % limit
    motor = draw(arrays(np.int64, (t,), elements=st.integers(0, n_motors - 1)))
    dtype = draw(st.sampled_from([np.int32, np.int64, np.uint8]))
    return tuple(n_states), n_motors, pre.astype(dtype), post.astype(dtype), motor.astype(dtype)


@pytest.mark.parametrize("backend", PROPERTY_BACKENDS)
@SETTINGS
@given(batch=transition_batches())
def test_transition_counts_property(backend, batch):
    n_states, n_motors, pre, post, motor = batch
    if len(motor) == 0:  # empty input is refused with a clear error
        with pytest.raises(ValueError, match="empty"):
            transition_counts(pre, post, motor, n_states=n_states, n_motors=n_motors, backend=backend)
        return
    out = transition_counts(pre, post, motor, n_states=n_states, n_motors=n_motors, backend=backend)
    expected = reference(pre.astype(np.int64), post.astype(np.int64), motor.astype(np.int64), n_states, n_motors)
    np.testing.assert_array_equal(np.asarray(out), expected)
    # Invariants: each saccade adds exactly A * A ones, one per (a, b) block.
    a = len(n_states)
    assert int(np.asarray(out, np.int64).sum()) == len(motor) * a * a


@pytest.mark.parametrize("backend", PROPERTY_BACKENDS)
@SETTINGS
@given(batch=transition_batches(), data=st.data())
def test_chunked_updates_equal_one_call(backend, batch, data):
    n_states, n_motors, pre, post, motor = batch
    t = len(motor)
    cuts = sorted(data.draw(st.lists(st.integers(0, t), max_size=5), label="cuts"))
    bounds = [0, *cuts, t]
    c = counter(n_states, n_motors, backend=backend)
    state = c.init()
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        state = c.update(state, pre[lo:hi], post[lo:hi], motor[lo:hi])
    assert c.n_seen(state) == t
    expected = reference(pre.astype(np.int64), post.astype(np.int64), motor.astype(np.int64), n_states, n_motors)
    np.testing.assert_array_equal(c.total(state), expected)
