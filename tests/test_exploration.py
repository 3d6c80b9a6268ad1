"""Exploration: the state map is the per-view encoding, looked up."""

import jax.numpy as jnp
import numpy as np
import pytest

from sensorimotor_jax import RetinaLayout
from sensorimotor_jax.counts import counter
from sensorimotor_jax.exploration import Progress, explore, quantise, run_to_end, state_map, use_state_map
from sensorimotor_jax.sensor import init_sensor, readout_tables, sense

LAYOUT = RetinaLayout(grid=5, rf_size=6, decimation=(1, 2, 3), n_states=(8, 6, 4))


@pytest.fixture
def setup(key, rng):
    layout = LAYOUT
    readout = readout_tables(init_sensor(key, layout), layout)
    envs = jnp.asarray(rng.integers(0, 256, (2, 45, 53)), jnp.uint8)
    centroids = tuple(
        jnp.asarray(rng.uniform(0, 255, (len(layout.rfs_of_layer[l]), layout.n_states[l], layout.layer_dim(l))),
                    jnp.float32)
        for l in range(layout.n_layers)
    )
    return layout, readout, envs, centroids


@pytest.mark.parametrize("block", [1000, 97, 7])
def test_state_map_equals_nearest_prototype_of_each_view(setup, block):
    layout, readout, envs, centroids = setup
    smap = np.asarray(state_map(envs, jnp.int32(1), readout, centroids, layout=layout, block=block))
    assert smap.shape == (45 - 30 + 1, 53 - 30 + 1, layout.n_rf)
    # Independent reference: NumPy nearest prototype (float64) of every view, every RF.
    r, c = np.meshgrid(np.arange(smap.shape[0]), np.arange(smap.shape[1]), indexing="ij")
    pos = np.stack([r.ravel(), c.ravel()], 1)
    sensed = sense(readout, envs, jnp.ones(len(pos), jnp.int32), jnp.asarray(pos, jnp.int32))
    expected = np.empty((len(pos), layout.n_rf), np.int64)
    for layer, (x, cen) in enumerate(zip(sensed, centroids)):
        x, cen = np.asarray(x, np.float64), np.asarray(cen, np.float64)
        d2 = ((x[:, :, None, :] - cen[:, None, :, :]) ** 2).sum(-1)  # (A_l, T, k)
        expected[:, layout.rfs_of_layer[layer]] = d2.argmin(-1).T
    agree = smap.reshape(-1, layout.n_rf) == expected
    assert agree.mean() > 0.999  # float32 vs float64 may differ on near-ties only
    # And exactly what the per-view path (same float32 program) gives.
    np.testing.assert_array_equal(smap.reshape(-1, layout.n_rf), np.asarray(quantise(sensed, centroids, layout)))


def test_use_state_map_when_it_needs_fewer_views():
    positions = (128 - LAYOUT.size_px + 1) ** 2
    assert use_state_map(-(-positions // 2), 128, LAYOUT)
    assert not use_state_map(positions // 2 - 1, 128, LAYOUT)


SHIFTS = np.array([[0, 6], [6, 0], [-6, -6]], np.int32)


def _drive(setup, key, sink, states, progress=None, *, n_saccades=900, envs=None, **kw):
    """explore() of the fixture's environments: 200-saccade chunks, 5 per environment for 900 saccades."""
    layout, readout, all_envs, centroids = setup
    return explore(key, all_envs if envs is None else envs, readout, centroids, SHIFTS, layout, sink, progress,
                   n_saccades=n_saccades, chunk_size=200, margin=6, states=states, **kw)


def _snapshots(sink, drive):
    """Every Progress a driver yields, its counts read out as totals at once (later chunks consume
    the state's buffers, as a checkpoint copies them)."""
    return [p._replace(counts=sink.total(p.counts)) for p in drive]


def test_tallied_pairs_count_like_every_saccade_and_report_complete_counts(setup, key):
    """With a map, chunks tally (saccade, position) pairs; counted with weights, the totals equal
    the per-view path's, also at every mid-environment report, and a resumed run ends the same."""
    layout = setup[0]
    c = counter(layout.rf_n_states, 3)
    sensed = run_to_end(_drive(setup, key, c, False))
    sensed_total = c.total(sensed.counts)
    reports = _snapshots(c, _drive(setup, key, c, True, progress_every=2))
    mapped = reports[-1]
    np.testing.assert_array_equal(mapped.counts, sensed_total)
    assert (mapped.n_uniform, mapped.n_views) == (sensed.n_uniform, sensed.n_views)
    assert c.n_seen(c.restore(mapped.counts)) == c.n_seen(sensed.counts) == 2 * 900
    # 5 chunks per environment: reports after chunks 2 and 4, and at the end of each (chunk 0 of the next).
    positions = [(0, 2), (0, 4), (1, 0), (1, 2), (1, 4), (2, 0)]
    assert [(p.env, p.chunk) for p in reports] == positions
    # The sensing driver reports at the same points with the same counts.
    sensed_reports = _snapshots(c, _drive(setup, key, c, False, progress_every=2))
    assert [(p.env, p.chunk) for p in sensed_reports] == positions
    for a, b in zip(reports, sensed_reports, strict=True):
        np.testing.assert_array_equal(a.counts, b.counts)
        assert (a.n_uniform, a.n_views) == (b.n_uniform, b.n_views)
    mid = reports[1]  # environment 0, chunks 0-3 counted: its first 800 saccades, sensed one by one
    one = run_to_end(_drive(setup, key, c, False, envs=setup[2][:1], n_saccades=800))
    np.testing.assert_array_equal(mid.counts, c.total(one.counts))
    assert mid.n_views == 2 * 800
    # Resuming from that report gives the uninterrupted totals.
    resumed = run_to_end(_drive(setup, key, c, True, mid._replace(counts=c.restore(mid.counts))))
    np.testing.assert_array_equal(c.total(resumed.counts), sensed_total)
    assert (resumed.n_uniform, resumed.n_views) == (sensed.n_uniform, sensed.n_views)


def test_reports_every_chunk_and_resume_at_any_chunk_boundary(setup, key):
    """progress_every=1 yields a Progress after every chunk (its position the next chunk); resuming
    from any of them, with either driver, ends with the uninterrupted run's counts and tallies."""
    layout = setup[0]
    c = counter(layout.rf_n_states, 3, backend="scatter")
    full = run_to_end(_drive(setup, key, c, False))
    total = c.total(full.counts)
    every = _snapshots(c, _drive(setup, key, c, False, progress_every=1))
    expected = [(0, 1), (0, 2), (0, 3), (0, 4), (1, 0), (1, 1), (1, 2), (1, 3), (1, 4), (2, 0)]
    assert [(p.env, p.chunk) for p in every] == expected
    n_done = [200, 400, 600, 800, 900, 1100, 1300, 1500, 1700, 1800]
    assert [p.n_views for p in every] == [2 * n for n in n_done]
    assert [c.n_seen(c.restore(p.counts)) for p in every] == n_done
    np.testing.assert_array_equal(every[-1].counts, total)
    for i, p in enumerate(every):
        states = i % 2 == 0  # alternate the drivers
        start = p._replace(counts=c.restore(p.counts))
        end = run_to_end(_drive(setup, key, c, states, start), start)  # the last: nothing left to explore
        np.testing.assert_array_equal(c.total(end.counts), total, err_msg=f"resumed at {(p.env, p.chunk)}")
        assert (end.env, end.chunk, end.n_uniform, end.n_views) == (2, 0, full.n_uniform, full.n_views)


def test_explore_refuses_bad_sizes_at_once(setup, key):
    """explore returns a lazy driver, but checks its sizes when called, not on the first next()."""
    c = counter(setup[0].rf_n_states, 3)
    for kw, match in ((dict(n_saccades=0), "n_saccades"), (dict(chunk_size=0), "chunk_size")):
        with pytest.raises(ValueError, match=match):
            explore(key, setup[2], setup[1], setup[3], SHIFTS, setup[0], c, n_saccades=kw.get("n_saccades", 900),
                    chunk_size=kw.get("chunk_size", 200), margin=6)
    with pytest.raises(ValueError, match="too small"):
        explore(key, setup[2], setup[1], setup[3], SHIFTS, setup[0], c, n_saccades=900, chunk_size=200, margin=20)


def test_run_to_end_of_an_empty_driver_is_its_start():
    start = Progress(2, 0, None, 5, 10)
    assert run_to_end(iter(()), start) is start
    assert run_to_end(iter(())) is None


def test_histogram_transitions_against_a_loop(rng):
    from sensorimotor_jax.exploration import histogram_transitions

    hist = rng.integers(0, 3, (2, 5, 6)) * (rng.random((2, 5, 6)) < 0.4)
    states = rng.integers(0, 9, (7, 8, 4)).astype(np.int16)
    shifts = np.array([[1, 2], [2, 0]])
    pre, post, motor, weight, pos = histogram_transitions(hist, states, shifts)
    rows = sorted(zip(motor.tolist(), map(tuple, pos.tolist()), weight.tolist(), map(tuple, pre.tolist()),
                      map(tuple, post.tolist())))
    expected = []
    for q in range(2):
        for y in range(5):
            for x in range(6):
                if hist[q, y, x]:
                    dy, dx = shifts[q]
                    expected.append((q, (y, x), int(hist[q, y, x]), tuple(states[y, x].tolist()),
                                     tuple(states[y + dy, x + dx].tolist())))
    assert rows == expected
    assert np.all(np.diff(motor) >= 0)


@pytest.mark.parametrize("backend", ["numba", "scatter", "onehot"])
@pytest.mark.parametrize("states", [False, True], ids=["sensed", "mapped"])
def test_a_ragged_last_chunk_counts_only_its_saccades(setup, key, backend, states):
    """n_seen is the saccades explored on every kernel, though the last chunk is padded."""
    layout = setup[0]
    c = counter(layout.rf_n_states, 3, backend=backend)
    assert c.name == backend
    out = run_to_end(_drive(setup, key, c, states, n_saccades=450))
    assert (out.env, out.chunk, out.n_views) == (2, 0, 2 * 2 * 450)
    assert c.n_seen(out.counts) == 2 * 450
    assert c.total(out.counts).sum() == 2 * 450 * layout.n_rf**2


@pytest.mark.parametrize("states", [False, True], ids=["sensed", "mapped"])
def test_a_chunk_past_the_saccades_builds_programs_of_the_saccades(setup, key, monkeypatch, states):
    """chunk_size 5000 for 450 saccades: every program is built at 450 (what the memory
    estimate assumes), and the counts are those of chunk_size = n_saccades."""
    from sensorimotor_jax import exploration

    layout, readout, envs, centroids = setup
    sizes = []
    for name, size_arg in (("explore_chunk", "chunk_size"), ("saccade_histogram", "chunk_size"),
                           ("state_map", "block")):
        real = getattr(exploration, name)
        monkeypatch.setattr(exploration, name,
                            lambda *a, _real=real, _arg=size_arg, **kw: sizes.append(kw[_arg]) or _real(*a, **kw))
    c = counter(layout.rf_n_states, 3)

    def drive(chunk_size):
        return run_to_end(explore(key, envs, readout, centroids, SHIFTS, layout, c, n_saccades=450,
                                  chunk_size=chunk_size, margin=6, states=states))

    big = drive(5000)
    assert sizes and set(sizes) == {450}, sizes
    ref = drive(450)
    np.testing.assert_array_equal(c.total(big.counts), c.total(ref.counts))
    assert (big.env, big.chunk, big.n_uniform, big.n_views) == (ref.env, ref.chunk, ref.n_uniform, ref.n_views)


def test_the_schedule_rounds_a_long_chunk_to_the_devices():
    from sensorimotor_jax.exploration import schedule

    for chunk, multiple, expected in ((10**12, 1, 450), (10**12, 4, 452), (452, 4, 452), (200, 4, 200),
                                      (450, 1, 450), (7, 1, 7)):
        plan = schedule(450, chunk, [[45, 45]] * 2, LAYOUT, 6, multiple)
        assert plan.chunk_size == expected, (chunk, multiple, plan)
        assert plan.n_chunks == -(-450 // chunk)  # the same chunks, so the same saccades


@pytest.mark.parametrize("shape, size",
                         [((300, 400), 84), ((97, 61), 7), ((50, 50), 1), ((40, 33), 33), ((64, 90), 30)])
def test_uniform_view_map_against_every_window_in_numpy(shape, size):
    """The separable max/min windows give what the max and min over every size x size window give."""
    from numpy.lib.stride_tricks import sliding_window_view

    from sensorimotor_jax.exploration import uniform_view_map

    rng = np.random.default_rng(size)
    x = (rng.random(shape) < 0.002).astype(np.uint8) * 255
    x[: shape[0] // 2] = 7  # a uniform half, with a few specks
    x[rng.integers(0, shape[0], 3), rng.integers(0, shape[1], 3)] = 8
    windows = sliding_window_view(x, (size, size))
    want = windows.max(axis=(2, 3)) == windows.min(axis=(2, 3))
    got = np.asarray(uniform_view_map(jnp.asarray(x), size=size))
    np.testing.assert_array_equal(got, want)
    assert size == 1 or 0 < want.mean() < 1 or shape == (40, 33)  # both kinds of view occur
