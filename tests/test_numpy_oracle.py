"""The whole pipeline against an independent NumPy implementation, end to end, at a tiny size.

``sensorimotor_jax.run(config, key)`` and the NumPy oracle
(:func:`numpy_oracle.run_with_draws`, in tests/) explore the same saccades and must
agree: identical counts, the same MI up to float32 rounding, the same structure and search
metrics, the same uniform-view fraction.

What the two share, and only that:

* the random numbers: :func:`library_draws` below draws them with ``jax.random`` from the
  run's key exactly as the library's documented key tree does (``split(key, 7)`` into
  sensor, environments, K-means views, K-means, exploration, search environment, search;
  saccade t of environment e from ``fold_in(fold_in(k_explore, e), t)``). It calls no
  ``sensorimotor_jax`` function; only square sides and corners, the sensor's U[0, 255] and
  U[0, 1) maps and pixel orders, view positions, saccade indices and search targets;
* the K-means prototypes: K-means from a random seeding is not reproducible bit for bit
  under another summation order, so the oracle explores with the library's prototypes, and
  the test checks that they are a K-means solution of the oracle's own K-means views (a
  float64 Lloyd step from them moves them by less than the library's stopping tolerance).

Independent (NumPy, in float64, written from docs/model.md): painting the squares, the saccade set
and its order, the sensor's gather tables and affine maps, the position range, sensing,
nearest prototypes, the blocked-bincount counts, MI, the search policy and trials, the
uniform-view test and the metrics.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import numpy_oracle as oracle_lib
import pytest

from sensorimotor_jax import ExperimentConfig, RetinaLayout, run, saccade_set, squares_environment
from sensorimotor_jax.pipeline import RunOptions

ENV = dict(size=96, n_squares=20, min_side=2, max_side=9)
ENVIRONMENT = functools.partial(squares_environment, **ENV)  # one object: jit keys a partial by identity
SIZES = oracle_lib.Config(grid=5, rf_size=6, decimation=(1, 2, 3), n_states=(8, 6, 4), env_size=ENV["size"],
                       n_environments=2, n_saccades=2_500, chunk_size=1_000, kmeans_samples=1_500, search_trials=300)


def library_run(key, *, state_map: bool, prototypes=None):
    """``sensorimotor_jax.run`` of the oracle's configuration, with or without state maps."""
    c = SIZES
    config = ExperimentConfig(
        layout=RetinaLayout(c.grid, c.rf_size, c.decimation, c.n_states),
        environment=ENVIRONMENT, n_environments=c.n_environments,
        n_saccades=c.n_saccades, chunk_size=c.chunk_size, kmeans_samples=c.kmeans_samples,
        kmeans_max_iter=c.kmeans_max_iter, kmeans_tol=c.kmeans_tol, search_trials=c.search_trials)
    return run(config, key, options=RunOptions(state_map=state_map), prototypes=prototypes, progress_bar=False)


def library_draws(key, c: oracle_lib.Config = SIZES) -> oracle_lib.Draws:
    """Every random number of :func:`library_run` with ``key``, drawn from the same keys."""
    return jax.tree.map(np.asarray, _draw_program(c)(key))


@functools.cache
def _draw_program(c: oracle_lib.Config):
    """One jitted program drawing :func:`library_draws` (instead of one program per eager op)."""
    layout = oracle_lib.Layout(c.grid, c.rf_size, c.decimation, c.n_states)
    q = len(layout.saccades)
    margin = int(np.abs(layout.saccades).max()) * c.rf_size
    lo, hi = margin, c.env_size - layout.size_px - margin
    n_candidates = int((oracle_lib.coupled(layout, layout.saccades) == layout.fovea).any(axis=0).sum())
    n_sq, size = ENV["n_squares"], ENV["size"]

    def squares(k):
        k_side, k_pos = jax.random.split(k)
        return (jax.random.randint(k_side, (n_sq,), ENV["min_side"], ENV["max_side"] + 1),
                jax.random.randint(k_pos, (n_sq, 2), -ENV["max_side"] + 1, size))

    def saccades(k_env):
        keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(k_env, jnp.arange(c.n_saccades))
        low, high = jnp.array([lo, lo, 0]), jnp.array([hi + 1, hi + 1, q])
        return jax.vmap(lambda k: jax.random.randint(k, (3,), low, high))(keys)

    @jax.jit
    def draw(key):
        k_sensor, k_envs, k_samples, _, k_explore, k_search_env, k_search = jax.random.split(key, 7)
        env_sides, env_corners = jax.vmap(squares)(jax.random.split(k_envs, c.n_environments))
        k_beta, k_alpha, k_perm = jax.random.split(k_sensor, 3)
        r = layout.size_px
        perms = tuple(
            jax.vmap(lambda kk, d=(c.rf_size // c.decimation[layer]) ** 2: jax.random.permutation(kk, d))(
                jax.random.split(k, len(layout.rfs[layer])))
            for layer, k in enumerate(jax.random.split(k_perm, layout.n_layers)))
        k_env, k_pos = jax.random.split(k_samples)
        explore = jax.vmap(lambda e: saccades(jax.random.fold_in(k_explore, e)))(jnp.arange(c.n_environments))
        k_trial_pos, k_rf = jax.random.split(k_search)
        return oracle_lib.Draws(
            env_sides, env_corners, *squares(k_search_env),
            jax.random.uniform(k_beta, (r, r), minval=0.0, maxval=255.0), jax.random.uniform(k_alpha, (r, r)), perms,
            jax.random.randint(k_env, (c.kmeans_samples,), 0, c.n_environments),
            jax.random.randint(k_pos, (c.kmeans_samples, 2), lo, hi + 1), explore[..., :2], explore[..., 2],
            jax.random.randint(k_trial_pos, (c.search_trials, 2), lo, hi + 1),
            jax.random.randint(k_rf, (c.search_trials,), 0, n_candidates))

    return draw


def lloyd_shift(x: np.ndarray, centroids: np.ndarray) -> float:
    """Squared movement of the centres (k, d) under one float64 Lloyd step on x (n, d); an empty
    cluster stays put."""
    x, c = np.asarray(x, np.float64), np.asarray(centroids, np.float64)
    labels = np.argmin(((x[:, None, :] - c[None]) ** 2).sum(-1), axis=1)
    sums = np.zeros_like(c)
    np.add.at(sums, labels, x)
    n = np.bincount(labels, minlength=len(c))[:, None]
    new = np.where(n > 0, sums / np.maximum(n, 1), c)
    return float(((new - c) ** 2).sum())


@pytest.fixture(scope="module", params=[7, pytest.param(8, marks=pytest.mark.integration)])  # a second seed
def key(request):
    return jax.random.key(request.param)


@pytest.fixture(scope="module")
def per_view(key):
    """The library's run sensing every view (no state map); K-means fitted by the library."""
    return library_run(key, state_map=False)


@pytest.fixture(scope="module")
def oracle(key, per_view):
    return oracle_lib.run_with_draws(SIZES, library_draws(key), prototypes=per_view.prototypes)


def test_saccade_set_and_order_match_the_oracle():
    layout = RetinaLayout(SIZES.grid, SIZES.rf_size, SIZES.decimation, SIZES.n_states)
    np.testing.assert_array_equal(saccade_set(layout, "layer1"), np.asarray(oracle_lib.PAPER_SACCADES))


def test_environments_match(per_view, oracle):
    envs = per_view.envs
    np.testing.assert_array_equal(np.stack([envs.image(e) for e in range(envs.n)]), oracle["envs"])


def test_prototypes_are_a_kmeans_solution_of_the_oracle_views(per_view, oracle):
    # The library stops when the squared shift is at most tol * the mean per-feature variance.
    for layer, (x, c) in enumerate(zip(oracle["samples"], per_view.prototypes, strict=True)):
        assert c.shape == (x.shape[0], SIZES.n_states[layer], x.shape[2])
        for rf in range(x.shape[0]):
            threshold = SIZES.kmeans_tol * float(np.var(np.asarray(x[rf], np.float64), axis=0).mean())
            assert lloyd_shift(x[rf], c[rf]) <= threshold, (layer, rf)


@pytest.mark.parametrize("state_map", [False, True])
def test_counts_identical(per_view, oracle, key, state_map):
    result = per_view if not state_map else library_run(key, state_map=True, prototypes=per_view.prototypes)
    assert result.counts.dtype == np.int64
    np.testing.assert_array_equal(result.counts, oracle["counts"])
    assert result.counts.sum() == SIZES.n_environments * SIZES.n_saccades * (SIZES.grid ** 2) ** 2


def test_mutual_information_and_structure_metrics(per_view, oracle):
    np.testing.assert_allclose(per_view.mutual_information, oracle["mi"], rtol=0, atol=1e-5)
    for name in ("structure_recovery", "n_coupled", "n_transitions"):
        assert per_view.metrics[name] == oracle["metrics"][name], name
    for name in ("coupled_mi_mean", "uncoupled_mi_mean"):
        assert math.isclose(per_view.metrics[name], oracle["metrics"][name], rel_tol=0, abs_tol=1e-6), name
    # Not a vacuous comparison: the tiny run does learn the structure.
    assert oracle["metrics"]["structure_recovery"] > 0.9


def test_search_and_uniform_views(per_view, oracle):
    trials, ref = per_view.search, oracle["search"]
    for name, ref_name in (("target_rf", "target_rf"), ("target", "target"), ("chosen_rf", "chosen_rf"),
                           ("reached", "reached"), ("success", "success"), ("uniform_target", "uniform")):
        np.testing.assert_array_equal(np.asarray(getattr(trials, name)), ref[ref_name], err_msg=name)
    for name in ("search_success_rate", "search_success_rate_nontrivial", "uniform_target_fraction",
                 "uniform_view_fraction"):
        assert per_view.metrics[name] == oracle["metrics"][name], name
