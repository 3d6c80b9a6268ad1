"""The counting seams: a backend defined here, registered through the registry, is used by
``counter``, ``transition_counts`` and the streaming without any other file changing; and
dense and store-backed counts read through one table interface."""

import jax
import numpy as np
import pytest

from sensorimotor_jax import counts as counts_mod
from sensorimotor_jax.counts import BACKENDS, Counter, backend_names, counter, register_backend, transition_counts
from sensorimotor_jax.streaming import DenseCounts, Spool, StreamedCounts, count_slabs, count_table


class AddAtCounter(Counter):
    """The smallest backend: a host NumPy table filled with np.add.at."""

    name = "test_add_at"
    jittable = False
    host_only = True
    shardable = False

    @classmethod
    def zeros(cls, shape):
        return np.zeros(shape, np.int32)

    @classmethod
    def add(cls, low, pre, post, motor, weight, *, n_states, n_motors, mesh=None):
        pre, post, motor = (np.asarray(x, np.int64) for x in (pre, post, motor))
        w = np.ones(len(motor), np.int64) if weight is None else np.asarray(weight, np.int64)
        keep = (motor >= 0) & (motor < n_motors) & (w > 0)  # padding (motor = Q, weight 0) counts nothing
        off = np.concatenate([[0], np.cumsum(n_states)[:-1]])
        rows, cols = (pre + off)[keep], (post + off)[keep]
        np.add.at(low, (motor[keep, None, None], rows[:, :, None], cols[:, None, :]),
                  w[keep, None, None].astype(np.int32))
        return low


@pytest.fixture
def add_at():
    register_backend(AddAtCounter)
    yield AddAtCounter.name
    BACKENDS.pop(AddAtCounter.name)


def ref_float64(pre, post, motor, n_states, n_motors, weight=None):
    """A float64 loop over saccades and RF pairs."""
    s = int(sum(n_states))
    edges = np.concatenate([[0], np.cumsum(n_states)])
    out = np.zeros((n_motors, s, s), np.float64)
    for t in range(len(motor)):
        for a in range(len(n_states)):
            for b in range(len(n_states)):
                out[motor[t], edges[a] + pre[t, a], edges[b] + post[t, b]] += 1.0 if weight is None else weight[t]
    return out


def transitions(rng, t, n_states, n_motors):
    n = np.asarray(n_states)
    pre = rng.integers(0, n, size=(t, len(n))).astype(np.int32)
    post = rng.integers(0, n, size=(t, len(n))).astype(np.int32)
    return pre, post, rng.integers(0, n_motors, size=t).astype(np.int32)


N_STATES, Q = (3, 1, 4, 2), 5


def test_a_registered_backend_is_picked_by_name_and_counts_exactly(add_at, rng):
    assert add_at in backend_names() and backend_names()[0] == "auto"
    pre, post, motor = transitions(rng, 300, N_STATES, Q)
    weight = rng.integers(0, 4, size=300).astype(np.int32)
    c = counter(N_STATES, Q, backend=add_at)
    assert type(c) is AddAtCounter
    state = c.update(c.init(), pre[:100], post[:100], motor[:100])
    state = c.update(state, pre[100:], post[100:], motor[100:], weight=weight[100:])
    want = ref_float64(pre, post, motor, N_STATES, Q, np.concatenate([np.ones(100), weight[100:]]))
    np.testing.assert_array_equal(c.total(state), want)
    assert c.n_seen(state) == want[:, :3, :3].sum()
    # One call, and a padded batch (motor = Q, weight 0) through the stream without validation.
    np.testing.assert_array_equal(np.asarray(transition_counts(pre, post, motor, n_states=N_STATES, n_motors=Q,
                                                               backend=add_at)),
                                  ref_float64(pre, post, motor, N_STATES, Q))
    padded = c.update(c.init(), np.vstack([pre, pre[:7]]), np.vstack([post, post[:7]]),
                      np.concatenate([motor, np.full(7, Q, np.int32)]), validate=False, n_valid=300)
    np.testing.assert_array_equal(c.total(padded), ref_float64(pre, post, motor, N_STATES, Q))


def test_the_counters_attributes_decide_not_its_name(add_at, rng):
    pre, post, motor = transitions(rng, 20, N_STATES, Q)
    fn = jax.jit(lambda p, q, m: transition_counts(p, q, m, n_states=N_STATES, n_motors=Q, backend=add_at))
    with pytest.raises(ValueError, match="test_add_at backend counts concrete host arrays"):
        fn(pre, post, motor)

    class TwoDevices:  # only the size of a mesh is read before the refusal
        size = 2

    with pytest.raises(ValueError, match="test_add_at backend counts on the host and cannot be sharded"):
        counts_mod._resolve(add_at, TwoDevices())
    with pytest.raises(ValueError, match="test_add_at"):  # the unknown-name message lists the registry
        counter(N_STATES, Q, backend="no_such_backend")


def test_the_streaming_counts_with_a_registered_backend(add_at, rng, tmp_path):
    pre, post, motor = transitions(rng, 400, N_STATES, Q)
    spool = Spool(tmp_path / "spool", N_STATES, Q, slab_size=2)
    state = spool.update(spool.init(), pre, post, motor)
    want = ref_float64(pre, post, motor, N_STATES, Q)
    for q0, q1, table in count_slabs(spool, state, backend=add_at, block=64):
        np.testing.assert_array_equal(table[: q1 - q0], want[q0:q1])
        assert not table[q1 - q0 :].any()


def test_register_backend_refuses_what_is_not_a_backend():
    with pytest.raises(ValueError, match="Counter subclass"):
        register_backend(dict)

    class Auto(Counter):
        name = "auto"

    with pytest.raises(ValueError, match="name other than"):
        register_backend(Auto)
    assert "auto" not in BACKENDS


def test_auto_reads_the_registry_attributes(monkeypatch):
    # On CPU, auto takes the first available backend that prefers the CPU: numba when installed, else scatter.
    want = "numba" if BACKENDS["numba"].available() else "scatter"
    assert counts_mod.default_backend() == want
    monkeypatch.setattr(BACKENDS["numba"], "available", classmethod(lambda cls: False))
    assert counts_mod.default_backend() == "scatter"


# --------------------------------------------------------------------- one count-table interface
def test_dense_and_streamed_counts_read_alike(rng):
    pre, post, motor = transitions(rng, 200, N_STATES, Q)
    want = ref_float64(pre, post, motor, N_STATES, Q).astype(np.int64)
    dense = count_table(want, N_STATES)
    streamed = StreamedCounts(want.copy(), N_STATES)  # any (Q, S, S) array-like stands for the store
    assert isinstance(dense, DenseCounts) and dense.in_memory and not streamed.in_memory
    assert count_table(streamed) is streamed
    edges = np.concatenate([[0], np.cumsum(N_STATES)])
    for table in (dense, streamed):
        assert table.shape == want.shape and table.dtype == want.dtype and table.ndim == 3
        table.check()
        np.testing.assert_array_equal(np.asarray(table), want)
        for q, a, b in ((0, 0, 0), (4, 2, 3), (2, 3, 1)):
            np.testing.assert_array_equal(table.block(q, a, b),
                                          want[q, edges[a] : edges[a + 1], edges[b] : edges[b + 1]])


def test_the_tables_check_what_they_hold():
    bad = np.zeros((2, 4, 4), np.int64)
    bad[1, 2, 3] = -1
    with pytest.raises(ValueError, match=r"counts\[1, 2, 3\] = -1"):
        count_table(bad, (2, 2)).check()
    streamed = StreamedCounts(bad, (2, 2))
    streamed.check()  # the dtype only: a store is checked block by block as it is read
    with pytest.raises(ValueError, match=r"counts\[1, 2, 3\] = -1"):
        streamed.block(1, 1, 1)
    with pytest.raises(ValueError, match="without n_states"):
        count_table(bad).block(0, 0, 0)
