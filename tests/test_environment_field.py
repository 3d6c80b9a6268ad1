"""Noise fields: white noise computed per pixel, and their exploration.

References: a NumPy ``uint32`` implementation of the hash written from its published
constants, SciPy's chi-square tests of uniformity and independence, the gather path
(:func:`sense` on a field's materialised corner), the NumPy oracle's nearest prototypes
(tests/numpy_oracle.py), and a Monte Carlo count of repeated positions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import numpy_oracle as oracle
import pytest
from scipy import stats

from sensorimotor_jax import ExperimentConfig, RetinaLayout, run, saccade_set
from sensorimotor_jax.counts import counter
from sensorimotor_jax.environment import FIELD_SIDE, NoiseField, NoiseFields, field_pixels, field_view_pixels
from sensorimotor_jax.exploration import _draws, _tiled, expected_repeat_fraction, explore, explore_chunk, run_to_end
from sensorimotor_jax.pipeline import RunOptions, check_config
from sensorimotor_jax.retina import position_range, saccade_shifts_px
from sensorimotor_jax.sensor import init_sensor, readout_tables
from sensorimotor_jax.worlds import image_pixels

LAYOUT = RetinaLayout(5, 6, (1, 2, 3), (8, 6, 4))


numpy_pixels = oracle.field_pixels


def test_field_pixels_match_a_numpy_hash():
    rng = np.random.default_rng(0)
    rows, cols = rng.integers(0, FIELD_SIDE, (2, 10_000))
    for seed in rng.integers(0, 2**32, (3, 2), dtype=np.uint64).astype(np.uint32):
        got = np.asarray(field_pixels(jnp.asarray(seed), jnp.asarray(rows, jnp.int32), jnp.asarray(cols, jnp.int32)))
        np.testing.assert_array_equal(got, numpy_pixels(seed, rows, cols))


def field_seeds(key, n: int) -> np.ndarray:
    """(n, 2) uint32: the keys of the fields of ``NoiseField(...).environments(key, n)``."""
    fields = NoiseField(8).environments(key, n)
    return np.stack([np.asarray(fields.world(e)) for e in range(n)])


def test_noise_field_corner_is_the_field_and_seeds_follow_the_environment_keys():
    key = jax.random.key(4)
    fields = NoiseField(40).environments(key, 3)
    seeds = field_seeds(key, 3)
    r = np.arange(40)
    for e in range(3):
        np.testing.assert_array_equal(fields.image(e), numpy_pixels(seeds[e], r[:, None], r[None, :]))
        # field e is drawn from the e-th key of split(key, n), as generated environments are
        want = np.asarray(jax.random.bits(jax.random.split(key, 3)[e], (2,), jnp.uint32))
        np.testing.assert_array_equal(seeds[e], want)
    assert not np.array_equal(fields.image(0), fields.image(1))
    assert fields.extents.tolist() == [[FIELD_SIDE, FIELD_SIDE]] * 3 and not fields.state_maps


@pytest.mark.parametrize("bad", [0, -3, FIELD_SIDE + 1, 2.5])
def test_noise_field_refuses_bad_sizes(bad):
    with pytest.raises(ValueError, match="size"):
        NoiseField(bad)


def _independence_p(a: np.ndarray, b: np.ndarray) -> float:
    """G-test p-value of the 16 x 16 table of two pixel samples' top 4 bits."""
    table = np.zeros((16, 16))
    np.add.at(table, (a >> 4, b >> 4), 1)
    return stats.chi2_contingency(table, lambda_="log-likelihood", correction=False)[1]


def _field_p_values(pixels, rng, n: int = 1 << 17) -> list[float]:
    """Uniformity of single pixels and independence of pixel pairs at every kind of offset a
    retina spans (neighbours, across RFs, a whole retina apart, mirrored, far away), and
    across two fields at the same place."""
    r = rng.integers(100, FIELD_SIDE - 100, n)
    c = rng.integers(100, FIELD_SIDE - 100, n)
    base = pixels(0, r, c)
    ps = [stats.chisquare(np.bincount(base, minlength=256))[1]]
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1), (0, 2), (2, 0), (0, 12), (12, 0), (6, 6), (83, 83),
                   (-83, 83), (0, 64), (64, 0), (0, 96)):
        ps.append(_independence_p(base, pixels(0, r + dy, c + dx)))
    ps.append(_independence_p(base, pixels(1, r, c)))
    return ps


def test_field_pixels_are_uniform_and_pairwise_independent():
    seeds = np.asarray(field_seeds(jax.random.key(0), 2))

    def pixels(field, r, c):
        return np.asarray(field_pixels(jnp.asarray(seeds[field]), jnp.asarray(r, jnp.int32), jnp.asarray(c, jnp.int32)))

    ps = _field_p_values(pixels, np.random.default_rng(1))
    assert min(ps) > 1e-3 / len(ps), ps  # Bonferroni at 1e-3


def test_the_independence_test_rejects_a_weak_hash():
    """The same test on a field whose hash mixes too little (one multiply, no shifts) fails."""
    def weak(field, r, c):
        with np.errstate(over="ignore"):
            x = ((r.astype(np.uint32) << np.uint32(16)) | c.astype(np.uint32)) * np.uint32(0x9E3779B1 + 2 * field)
        return (x >> np.uint32(24)).astype(np.uint8)

    assert min(_field_p_values(weak, np.random.default_rng(1))) < 1e-12


def _setup():
    key = jax.random.key(0)
    sensor = init_sensor(key, LAYOUT)
    readout = readout_tables(sensor, LAYOUT)
    cents = tuple(jax.random.uniform(jax.random.fold_in(key, layer), (len(rfs), LAYOUT.n_states[layer],
                                                                       LAYOUT.layer_dim(layer)), maxval=255.0)
                  for layer, rfs in enumerate(LAYOUT.rfs_of_layer))
    return readout, cents


def test_field_view_pixels_equal_image_pixels_on_the_materialised_corner():
    readout, _ = _setup()
    fields = NoiseField(64).environments(jax.random.key(2), 2)
    rng = np.random.default_rng(3)
    pos = jnp.asarray(rng.integers(0, 64 - LAYOUT.size_px + 1, (300, 2)), jnp.int32)
    for e in range(2):
        for rows, cols in zip(readout.rows, readout.cols, strict=True):
            got = field_view_pixels(fields.world(e), pos, rows, cols)
            want = image_pixels(jnp.asarray(fields.image(e)), pos, rows, cols)
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_explore_field_chunk_matches_a_numpy_oracle():
    """Positions and saccades from the shared draws; pixels, vectors and nearest prototypes in NumPy."""
    readout, cents = _setup()
    shifts = saccade_shifts_px(LAYOUT, saccade_set(LAYOUT, "layer1"))
    lo, hi = position_range(FIELD_SIDE, LAYOUT, int(np.abs(shifts).max()))
    key, seeds = jax.random.key(5), field_seeds(jax.random.key(6), 3)
    t, start, n_valid = 5000, 7000, 4321  # > 2 tiles, the last one padded; a masked tail
    got = explore_chunk(key, jnp.asarray(seeds[2]), None, readout, cents, jnp.asarray(shifts, jnp.int32),
                        jnp.int32(start), jnp.int32(n_valid), jnp.array([hi, hi], jnp.int32),
                        pixels=field_view_pixels, layout=LAYOUT, chunk_size=t, lo=lo)
    pos, motor = (np.asarray(x) for x in _draws(key, jnp.int32(start), t, lo, (hi, hi), len(shifts)))
    seed = seeds[2]
    lay = oracle.Layout(LAYOUT.grid, LAYOUT.rf_size, LAYOUT.decimation, LAYOUT.n_states)

    tables = [tuple(np.asarray(x) for x in layer) for layer in zip(*readout, strict=True)]

    def states(p):
        return oracle.quantise(oracle.sense_field(tables, seed, p), [np.asarray(x) for x in cents], lay)

    np.testing.assert_array_equal(np.asarray(got.pre), states(pos))
    np.testing.assert_array_equal(np.asarray(got.post), states(pos + shifts[motor]))
    want_motor = np.where(np.arange(t) < n_valid, motor, len(shifts))
    np.testing.assert_array_equal(np.asarray(got.motor), want_motor)
    assert int(got.n_uniform) == 0


@pytest.mark.parametrize("t", [1, 7, 2048, 2049, 5000])
def test_tiled_equals_untiled(t):
    x = jnp.asarray(np.random.default_rng(t).integers(0, 1000, (t, 2)), jnp.int32)

    def fn(p):
        return p[:, 0] * 3 + p[:, 1], jnp.stack([p[:, 1], p[:, 0]], axis=1)

    for got, want in zip(_tiled(fn, x), fn(x), strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def _explore_setup():
    """(readout, prototypes, shifts, scatter counter, two field corners' stand-ins) for explore() on fields."""
    readout, cents = _setup()
    shifts = saccade_shifts_px(LAYOUT, saccade_set(LAYOUT, "layer1"))
    sink = counter(LAYOUT.rf_n_states, len(shifts), backend="scatter")
    return readout, cents, shifts, sink


def _fields(key, n: int = 2) -> NoiseFields:
    return NoiseField(64).environments(key, n)


def test_field_exploration_counts_do_not_depend_on_the_chunk_size():
    readout, cents, shifts, sink = _explore_setup()
    key, envs = jax.random.key(7), _fields(jax.random.key(8))
    totals = []
    for chunk in (3000, 1234):
        p = run_to_end(explore(key, envs, readout, cents, shifts, LAYOUT, sink, n_saccades=6000, chunk_size=chunk,
                               margin=int(np.abs(shifts).max())))
        totals.append(sink.total(p.counts))
    np.testing.assert_array_equal(*totals)
    assert totals[0].sum() == 2 * 6000 * LAYOUT.n_rf**2


def test_explore_refuses_a_state_map_for_a_field():
    readout, cents, shifts, sink = _explore_setup()
    kw = dict(n_saccades=10, chunk_size=10, margin=int(np.abs(shifts).max()))
    with pytest.raises(ValueError, match="state map"):
        explore(jax.random.key(0), _fields(jax.random.key(0)), readout, cents, shifts, LAYOUT, sink, states=True,
                **kw)


@pytest.mark.parametrize("n, p", [(1, 10), (50, 10), (1000, 5000), (3000, 400), (10, 1)])
def test_expected_repeat_fraction_against_monte_carlo(n, p):
    rng = np.random.default_rng(n + p)
    fractions = [1 - len(np.unique(rng.integers(0, p, n))) / n for _ in range(400)]
    assert abs(np.mean(fractions) - expected_repeat_fraction(n, p)) <= 4 * np.std(fractions) / 20 + 1e-12


def test_the_draws_repeat_as_expected():
    """The exploration's own positions over a small range repeat at the uniform rate."""
    lo, hi, n = 10, 39, 2000  # 900 positions
    fractions = []
    for e in range(60):
        pos, _ = _draws(jax.random.fold_in(jax.random.key(1), e), jnp.int32(0), n, lo, hi, 8)
        flat = np.asarray(pos[:, 0]) * 1000 + np.asarray(pos[:, 1])
        fractions.append(1 - len(np.unique(flat)) / n)
    assert abs(np.mean(fractions) - expected_repeat_fraction(n, 900)) <= 4 * np.std(fractions) / np.sqrt(60)


def _tiny_field_config(**kw) -> ExperimentConfig:
    return ExperimentConfig(layout=LAYOUT, environment=NoiseField(64), n_environments=2, n_saccades=3000,
                            chunk_size=1500, kmeans_samples=800, search_trials=50, n_fixations=500, **kw)


@pytest.mark.integration
def test_a_field_run_end_to_end():
    result = run(_tiny_field_config(), jax.random.key(0), options=RunOptions(counts_backend="scatter"))
    m = result.metrics
    assert m["n_saccades_total"] == 6000 and int(result.counts.sum()) == 6000 * LAYOUT.n_rf**2
    assert m["uniform_view_fraction"] is None  # not counted in a field
    shifts = saccade_shifts_px(LAYOUT, saccade_set(LAYOUT, "layer1"))
    lo, hi = position_range(FIELD_SIDE, LAYOUT, int(np.abs(shifts).max()))
    assert m["view_repeat_fraction_expected"] == pytest.approx(3000 / (2 * (hi - lo + 1) ** 2), rel=1e-3)
    assert result.envs.n == 2 and result.envs.shapes.tolist() == [[64, 64]] * 2
    for name in ("structure_recovery", "structure_recovery_significance", "structure_recovery_miller_madow"):
        assert 0.0 <= m[f"{name}_cross_resolution"] <= 1.0 and 0.0 <= m[f"{name}_same_resolution"] <= 1.0


def test_check_config_refuses_a_state_map_for_a_field():
    with pytest.raises(ValueError, match="state map"):
        check_config(_tiny_field_config(), RunOptions(state_map=True))


def test_a_field_exploration_resumes_from_any_report_to_the_same_counts():
    readout, cents, shifts, sink = _explore_setup()
    key, envs = jax.random.key(9), _fields(jax.random.key(10))
    kw = dict(n_saccades=3000, chunk_size=1000, margin=int(np.abs(shifts).max()))
    # the totals at each report, as the pipeline reads them (a report's state is consumed by the next update)
    reports = [p._replace(counts=sink.total(p.counts)) for p in
               explore(key, envs, readout, cents, shifts, LAYOUT, sink, progress_every=1, **kw)]
    want = reports[-1].counts
    for mid in (reports[0], reports[3]):  # within the first field, and within the second
        mid = mid._replace(counts=sink.restore(mid.counts))
        end = run_to_end(explore(key, envs, readout, cents, shifts, LAYOUT, sink, mid, **kw))
        np.testing.assert_array_equal(sink.total(end.counts), want)
        assert (end.env, end.chunk, end.n_views) == (2, 0, 2 * 2 * 3000)
