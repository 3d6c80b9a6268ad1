"""End-to-end: a small run recovers the structure, and runs are reproducible."""

import functools

import jax
import numpy as np
import pytest

from sensorimotor_jax import ExperimentConfig, RetinaLayout, run, squares_environment
from sensorimotor_jax.pipeline import RunOptions, check_config, check_options
from sensorimotor_jax.retina import position_range, saccade_shifts_px

TINY = RetinaLayout(grid=5, rf_size=6, decimation=(1, 2, 3), n_states=(8, 6, 4))


# One object for every tiny config: jit keys static arguments by identity for a partial, so a new
# partial per config would trace every program of a run again (~6 s a run).
TINY_ENVIRONMENT = functools.partial(squares_environment, size=128, n_squares=32, min_side=2, max_side=10)


def tiny_config(**kw):
    base = dict(
        layout=TINY,
        environment=TINY_ENVIRONMENT,
        n_environments=2,
        n_saccades=8000,
        chunk_size=2000,
        kmeans_samples=2000,
        search_trials=200,
    )
    base.update(kw)
    return ExperimentConfig(**base)


@pytest.fixture(scope="module")
def tiny_result():
    return run(tiny_config(), jax.random.key(0), progress_bar=False)


def test_small_run_recovers_structure(tiny_result):
    m = tiny_result.metrics
    assert m["structure_recovery"] == 1.0
    assert m["coupled_mi_mean"] > 3 * m["uncoupled_mi_mean"]
    assert m["search_success_rate"] > 0.8
    assert 0.0 <= m["uniform_view_fraction"] < 0.5
    q, s, _ = tiny_result.counts.shape
    assert (q, s) == (8, TINY.total_states)
    # Each saccade contributes A * A transitions.
    assert tiny_result.counts.sum() == 2 * 8000 * TINY.n_rf**2
    assert np.isfinite(tiny_result.mutual_information).all()


def test_same_seed_same_results(tiny_result):
    again = run(tiny_config(), jax.random.key(0), progress_bar=False)
    np.testing.assert_array_equal(again.counts, tiny_result.counts)
    np.testing.assert_array_equal(again.mutual_information, tiny_result.mutual_information)
    assert again.metrics == tiny_result.metrics


def test_the_search_beside_the_grounding_gives_the_sequential_results(tiny_result):
    """The search runs on a thread beside the grounding, or before it when each stage's peak is
    measured: the same trials and metrics, and the timings in the stages' order either way."""
    from sensorimotor_jax.pipeline import RunOptions

    in_turn = run(tiny_config(), jax.random.key(0), progress_bar=False, options=RunOptions(stage_peaks=True))
    for field in tiny_result.search._fields:
        np.testing.assert_array_equal(getattr(in_turn.search, field), getattr(tiny_result.search, field))
    assert in_turn.metrics == tiny_result.metrics
    stages = ["environments", "kmeans", "exploration", "information", "search", "grounding"]
    for result in (tiny_result, in_turn):
        assert [k for k in result.timings if not k.startswith("warmup_")] == stages
        assert list(result.peak_rss_mib) == stages


def test_chunking_does_not_change_counts(tiny_result):
    # Keys are per saccade, so another chunk size (with a ragged last chunk) draws the same saccades.
    other = run(tiny_config(chunk_size=1500), jax.random.key(0), prototypes=tiny_result.prototypes,
                progress_bar=False)
    np.testing.assert_array_equal(other.counts, tiny_result.counts)


@pytest.mark.parametrize("state_map", [False, True])
def test_state_map_gives_the_same_counts(tiny_result, state_map):
    # tiny_result takes the automatic choice (a map: 2 x 8000 views > 99^2 positions).
    other = run(tiny_config(), jax.random.key(0), options=RunOptions(state_map=state_map),
                prototypes=tiny_result.prototypes, progress_bar=False)
    np.testing.assert_array_equal(other.counts, tiny_result.counts)
    assert other.metrics["uniform_view_fraction"] == tiny_result.metrics["uniform_view_fraction"]


def test_on_progress_gets_the_totals_and_resuming_from_them_gives_the_same_counts(tiny_result):
    """on_progress(progress, env_done, prototypes) after every chunk (progress_every=1), with the
    int64 totals as progress.counts; run(resume=...) from a mid-environment and an environment
    boundary, on other kernels, ends with the uninterrupted counts."""
    reports = []
    res = run(tiny_config(), jax.random.key(0), prototypes=tiny_result.prototypes, progress_bar=False,
              progress_every=1, on_progress=lambda p, done, protos: reports.append((p, done, protos)))
    np.testing.assert_array_equal(res.counts, tiny_result.counts)
    # 4 chunks of 2000 per environment: the position is the next chunk; env_done at each environment's end.
    assert [(p.env, p.chunk, done) for p, done, _ in reports] == [
        (0, 1, False), (0, 2, False), (0, 3, False), (1, 0, True), (1, 1, False), (1, 2, False), (1, 3, False),
        (2, 0, True)]
    s = TINY.total_states
    for i, (p, _, protos) in enumerate(reports):
        # int32 while the totals fit (all of them here), an array of its own
        assert isinstance(p.counts, np.ndarray) and p.counts.dtype == np.int32 and p.counts.shape == (8, s, s)
        assert p.counts.sum() == 2000 * (i + 1) * TINY.n_rf**2 and p.n_views == 2 * 2000 * (i + 1)
        for a, b in zip(protos, tiny_result.prototypes, strict=True):
            np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(reports[-1][0].counts, tiny_result.counts)
    for i, options in ((2, RunOptions(counts_backend="scatter", state_map=False)), (3, RunOptions("onehot"))):
        resumed = run(tiny_config(), jax.random.key(0), options=options, resume=reports[i][0],
                      prototypes=tiny_result.prototypes, progress_bar=False)
        np.testing.assert_array_equal(resumed.counts, tiny_result.counts)
        assert resumed.metrics["uniform_view_fraction"] == tiny_result.metrics["uniform_view_fraction"]


@pytest.mark.parametrize("backend", ["scatter", "onehot"])
def test_backends_agree(tiny_result, backend):
    # A ragged last chunk (8000 = 5 x 1500 + 500) exercises the masked saccades too.
    other = run(tiny_config(chunk_size=1500), jax.random.key(0), options=RunOptions(counts_backend=backend),
                prototypes=tiny_result.prototypes, progress_bar=False)
    np.testing.assert_array_equal(other.counts, tiny_result.counts)


def test_all_saccades_search_uses_every_rf():
    res = run(tiny_config(saccades="all", n_saccades=24000, chunk_size=4000), jax.random.key(1), progress_bar=False)
    assert res.saccades.shape == (TINY.n_rf - 1, 2)
    # At this toy scale a few long-range pairs lose to neighbours of b* (squares are
    # larger than the 6px RFs); the paper-scale check is in the slow tests.
    assert res.metrics["structure_recovery"] >= 0.95
    assert set(np.unique(res.search.target_rf)) == set(range(TINY.n_rf)) - {TINY.fovea}


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(n_saccades=0), "n_saccades"),
        (dict(kmeans_samples=5), "ExperimentConfig.kmeans_samples"),
        (dict(environment=functools.partial(squares_environment, size=32)), "too small"),
        (dict(saccades="diagonal"), "saccades"),
    ],
)
def test_impossible_configs_fail_fast(kw, match):
    with pytest.raises(ValueError, match=match):
        check_config(tiny_config(**kw))


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(counts_backend="cuda"), "counts_backend"),
        (dict(devices=99), "devices"),
        (dict(devices=1.5), "devices"),
        (dict(state_map="maybe"), "state_map"),
        (dict(stage_peaks="yes"), "stage_peaks"),
    ],
)
def test_impossible_options_fail_fast(kw, match):
    with pytest.raises(ValueError, match=match):
        check_options(RunOptions(**kw))


SHARDED_SCRIPT = """
import functools, sys, jax, numpy as np
sys.path.insert(0, {tests!r})
from test_pipeline import tiny_config
from sensorimotor_jax import program_cache, run
from sensorimotor_jax.pipeline import RunOptions
assert len(jax.devices()) == 2, jax.devices()
program_cache.enable({cache!r})  # as the app runs: stage outputs come from exported programs
import dataclasses
from sensorimotor_jax.environment import NoiseField
field = dataclasses.replace(tiny_config(), environment=NoiseField(64))
# tallied pairs, every view sensed on its device, and a noise field's views computed on it
for config, state_map in ((tiny_config(), True), (tiny_config(), False), (field, None)):
    one = run(config, jax.random.key(0), options=RunOptions("scatter", 1, state_map), progress_bar=False)
    two = run(config, jax.random.key(0), options=RunOptions("auto", 2, state_map), progress_bar=False)
    np.testing.assert_array_equal(one.counts, two.counts)
    np.testing.assert_array_equal(one.mutual_information, two.mutual_information)
    assert one.metrics == two.metrics
    print("IDENTICAL", state_map, one.counts.sum())
"""


@pytest.mark.integration
def test_two_devices_give_identical_counts(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    script = SHARDED_SCRIPT.format(tests=str(Path(__file__).parent), cache=str(tmp_path / "programs"))
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("IDENTICAL") == 3


def test_all_black_environment_gives_finite_values(key):
    """Degenerate data through the kernels: one distinct view, constant states, no NaN."""
    import jax.numpy as jnp

    from sensorimotor_jax import (
        counter,
        fit_prototypes,
        init_sensor,
        normalized_mutual_information,
        predictive_model,
        quantise,
        readout_tables,
        sense,
    )
    from sensorimotor_jax.pipeline import check_distinct_samples

    envs = jnp.zeros((1, 64, 64), jnp.uint8)
    readout = readout_tables(init_sensor(key, TINY), TINY)
    pos = jnp.asarray(np.random.default_rng(0).integers(6, 28, size=(500, 2)), jnp.int32)
    samples = sense(readout, envs, jnp.zeros(500, jnp.int32), pos)
    with pytest.raises(ValueError, match="distinct sensory vectors"):  # the app refuses such a run
        check_distinct_samples(samples, TINY)
    centroids = [s.centroids for s in fit_prototypes(key, samples, TINY, max_iter=10)]
    assert all(np.isfinite(np.asarray(c)).all() for c in centroids)
    states = quantise(samples, centroids, TINY)
    motor = jnp.asarray(np.random.default_rng(1).integers(0, 8, size=500), jnp.int32)
    c = counter(TINY.rf_n_states, 8)
    counts = c.total(c.update(c.init(), states, states, motor))
    mi = np.asarray(normalized_mutual_information(counts, n_states=TINY.rf_n_states))
    p = np.asarray(predictive_model(counts, n_states=TINY.rf_n_states))
    assert np.isfinite(mi).all() and np.isfinite(p).all()
    np.testing.assert_array_equal(mi, 0.0)  # nothing ever changes: H(S^b | m_q) = 0 everywhere


@pytest.mark.integration
def test_kmeans_program_prepared_ahead_is_the_one_that_runs(tmp_path, monkeypatch):
    # run() compiles K-means on a thread from the shapes the sampler will give; if those
    # shapes (or any part of the key) differed, the call would trace and export it again.
    from sensorimotor_jax import program_cache

    exported = []
    real_export = jax.export.export

    def counting_export(fun, *a, **kw):
        exported.append(getattr(fun, "__name__", repr(fun)))
        return real_export(fun, *a, **kw)

    monkeypatch.setattr(jax.export, "export", counting_export)
    program_cache.enable(tmp_path / "programs")
    try:
        # A K-means setting no other test uses: its program is not in memory yet.
        res = run(tiny_config(kmeans_max_iter=37), jax.random.key(0), progress_bar=False)
    finally:
        program_cache.enable(None)
    assert exported.count("fit_prototypes") == 1, exported
    assert res.metrics["structure_recovery"] == 1.0


def test_block_statistics_and_the_coupling_graph_reach_the_result(tiny_result):
    """The run's statistics are those of its counts, and its coupling graph is scipy's
    Benjamini-Yekutieli decision over the testable blocks."""
    from scipy.stats import false_discovery_control

    from sensorimotor_jax import block_statistics, coupled_targets

    layout = tiny_result.config.layout
    again = block_statistics(tiny_result.counts.astype(np.float32), n_states=layout.rf_n_states)
    np.testing.assert_allclose(np.asarray(again.z), tiny_result.statistics.z, rtol=1e-5, atol=1e-5)
    p, tested = tiny_result.statistics.p_value, tiny_result.statistics.dof > 0
    keep = np.zeros(p.shape, bool)
    keep[tested] = false_discovery_control(p[tested].astype(np.float64), method="by") <= 0.01
    assert sorted(map(list, np.argwhere(keep))) == sorted(tiny_result.coupling_graph)
    target = coupled_targets(layout, tiny_result.saccades)
    true = {(q, a, int(b)) for (q, a), b in np.ndenumerate(target) if b >= 0}
    found = {tuple(g) for g in tiny_result.coupling_graph}
    m = tiny_result.metrics
    assert m["coupling_recall"] == len(true & found) / len(true)
    assert m["coupling_precision"] == len(true & found) / len(found)
    assert m["structure_recovery_significance"] == 1.0 and m["structure_recovery_miller_madow"] == 1.0


def test_feature_matches_reach_the_result(tiny_result):
    """The run's feature-match metrics are those of feature_matches on its own outputs, above chance."""
    from sensorimotor_jax.features import feature_matches

    r = tiny_result
    again = feature_matches(r.counts, r.prototypes, r.sensor, r.config.layout, r.saccades)
    for key in ("feature_match_accuracy", "feature_match_accuracy_fine_to_coarse",
                "feature_match_accuracy_coarse_to_fine"):
        assert r.metrics[key] == again.summary[key]
    assert r.metrics["feature_match_accuracy"] > 2 * r.metrics["feature_match_chance"]
    assert 0.0 < r.metrics["feature_group_purity"] <= 1.0


def test_stay_counts_are_the_joint_states_of_the_fixations(tiny_result):
    """The stay block counts every pair of RFs' states at the same fixation: a NumPy tally of
    the fixations' states, symmetric, with diagonal self-blocks."""
    import jax.numpy as jnp

    from sensorimotor_jax.exploration import fixation_states
    from sensorimotor_jax.pipeline import stage_keys
    from sensorimotor_jax.sensor import readout_tables

    r, config = tiny_result, tiny_result.config
    layout = config.layout
    stay = r.grounding["stay_counts"]
    s, off = layout.total_states, np.asarray(layout.state_offsets)
    assert stay.shape == (s, s) and stay.dtype == np.int64
    np.testing.assert_array_equal(stay, stay.T)
    readout = readout_tables(r.sensor, layout=layout)
    margin = int(np.abs(saccade_shifts_px(layout, r.saccades)).max())
    lo, hi = position_range(int(r.envs.shapes[0, 0]), layout, margin)
    key = stage_keys(jax.random.key(0)).fixations  # its own stage key
    expected = np.zeros((s, s), np.int64)
    for e in range(config.n_environments):
        st = np.asarray(fixation_states(jax.random.fold_in(key, e), jnp.asarray(r.envs.image(e)), readout,
                                        tuple(jnp.asarray(p) for p in r.prototypes), jnp.array([hi, hi]),
                                        layout=layout, n=config.n_fixations, lo=lo)) + off[None, :]
        np.add.at(expected, (np.repeat(st, st.shape[1], axis=1).ravel(), np.tile(st, (1, st.shape[1])).ravel()), 1)
    np.testing.assert_array_equal(stay, expected)
    for a in range(layout.n_rf):
        block = stay[off[a]:off[a] + layout.rf_n_states[a], off[a]:off[a] + layout.rf_n_states[a]]
        assert np.count_nonzero(block - np.diag(np.diag(block))) == 0
        assert block.sum() == config.n_environments * config.n_fixations


def test_maps_of_the_visual_field_reach_the_result(tiny_result):
    """The run's map scores are those of its own maps against the true RF centres."""
    from sensorimotor_jax import map_scores

    r = tiny_result
    true = np.asarray(r.config.layout.rf_rowcol, np.float64)
    for name in ("structure", "continuity"):
        positions = r.grounding[f"{name}_map"].positions
        assert r.metrics[f"map_disparity_{name}"] == map_scores.procrustes_disparity(true, positions)
    assert r.metrics["map_disparity_structure"] < 1e-3
    assert isinstance(r.metrics["map_continuity_improved"], bool)


def test_background_job_returns_its_value_and_raises_its_error_in_the_caller():
    from sensorimotor_jax.pipeline import _in_background

    assert _in_background(sorted, [3, 1, 2]).result() == [1, 2, 3]
    job = _in_background(int, "not a number")
    with pytest.raises(ValueError, match="invalid literal"):
        job.result()
