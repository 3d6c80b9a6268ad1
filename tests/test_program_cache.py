"""The traced-program cache: same outputs as jax.jit, reused from disk, keyed on what matters."""

import functools
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sensorimotor_jax import program_cache
from sensorimotor_jax.kmeans import KMeansState, fit_prototypes
from sensorimotor_jax.retina import RetinaLayout


@pytest.fixture
def cache_dir(tmp_path):
    program_cache.enable(tmp_path / "programs")
    yield tmp_path / "programs"
    program_cache.enable(None)


def _scaled(x, *, factor, offset):
    return KMeansState(x * factor + offset, jnp.zeros(3, jnp.int32), jnp.sum(x), jnp.max(x))


def test_outputs_equal_jit_and_a_new_stage_reads_the_file(cache_dir, rng):
    x = jnp.asarray(rng.standard_normal((3, 4)), jnp.float32)
    expected = jax.jit(_scaled, static_argnames="factor")(x, factor=2, offset=0.5)
    before = program_cache.stats()
    first = program_cache.stage(_scaled, static_argnames=("factor",))(x, factor=2, offset=0.5)
    assert len(list(cache_dir.glob("*.jaxexport"))) == 1
    # A new stage object (as in a new process) finds the program on disk.
    again = program_cache.stage(_scaled, static_argnames=("factor",))(x, factor=2, offset=0.5)
    after = program_cache.stats()
    assert (after["misses"] - before["misses"], after["hits"] - before["hits"]) == (1, 1)
    for out in (first, again):
        assert isinstance(out, KMeansState)
        for a, b in zip(out, expected, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_static_values_shapes_and_dtypes_give_new_programs(cache_dir, rng):
    f = program_cache.stage(_scaled, static_argnames=("factor",))
    x = jnp.asarray(rng.standard_normal((3, 4)), jnp.float32)
    f(x, factor=2, offset=0.5)
    f(x, factor=3, offset=0.5)
    f(x[:2], factor=3, offset=0.5)
    f(x.astype(jnp.float16), factor=3, offset=0.5)
    assert len(list(cache_dir.glob("*.jaxexport"))) == 4
    np.testing.assert_array_equal(np.asarray(f(x, factor=3, offset=0.0).centroids), np.asarray(x * 3))


def test_unreadable_file_is_traced_again(cache_dir, rng, caplog):
    x = jnp.asarray(rng.standard_normal((3, 4)), jnp.float32)
    program_cache.stage(_scaled, static_argnames=("factor",))(x, factor=2, offset=0.5)
    (path,) = cache_dir.glob("*.jaxexport")
    path.write_bytes(b"not a program")
    with caplog.at_level(logging.WARNING, logger="sensorimotor_jax.program_cache"):
        out = program_cache.stage(_scaled, static_argnames=("factor",))(x, factor=2, offset=0.5)
    assert "could not read" in caplog.text
    np.testing.assert_array_equal(np.asarray(out.centroids), np.asarray(x * 2 + 0.5))
    assert path.read_bytes() != b"not a program"  # rewritten


def test_undescribable_static_arguments_bypass_the_cache(cache_dir, rng):
    def apply(x, *, fn):
        return fn(x)

    before = program_cache.stats()["bypassed"]
    out = program_cache.stage(apply, static_argnames=("fn",))(jnp.ones(3), fn=lambda v: v + 1)
    np.testing.assert_array_equal(np.asarray(out), np.full(3, 2.0))
    assert program_cache.stats()["bypassed"] == before + 1
    assert not list(cache_dir.glob("*.jaxexport"))


def test_describe_is_stable_for_partials_and_layouts():
    from sensorimotor_jax.environment import squares_environment

    a = functools.partial(squares_environment, size=128, n_squares=5)
    b = functools.partial(squares_environment, n_squares=5, size=128)
    assert program_cache._describe(a) == program_cache._describe(b) is not None
    assert program_cache._describe(functools.partial(squares_environment, size=64)) != program_cache._describe(a)
    assert program_cache._describe(RetinaLayout()) != program_cache._describe(RetinaLayout(n_states=(60, 30, 20, 12)))
    assert program_cache._describe(lambda k: k) is None


def test_kmeans_stage_from_disk_equals_jit(cache_dir, rng, key):
    layout = RetinaLayout(grid=3, rf_size=4, decimation=(1, 2), n_states=(5, 3))
    samples = tuple(jnp.asarray(rng.uniform(0, 255, (len(layout.rfs_of_layer[l]), 300, layout.layer_dim(l))),
                                jnp.float32) for l in range(layout.n_layers))
    expected = jax.jit(fit_prototypes, static_argnames=("layout", "max_iter"))(key, samples, layout, max_iter=20)
    for _ in range(2):  # traced and saved, then read back by a fresh stage
        got = program_cache.stage(fit_prototypes, static_argnames=("layout", "max_iter"))(
            key, samples, layout=layout, max_iter=20)
        for g, e in zip(got, expected, strict=True):
            np.testing.assert_array_equal(np.asarray(g.centroids), np.asarray(e.centroids))


def test_unwritable_directory_only_costs_the_cache(tmp_path, rng, caplog):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with caplog.at_level(logging.WARNING, logger="sensorimotor_jax.program_cache"):
        program_cache.enable(blocker / "programs")
    try:
        assert program_cache.directory() is None and "program cache off" in caplog.text
        x = jnp.asarray(rng.standard_normal((3, 4)), jnp.float32)
        out = program_cache.stage(_scaled, static_argnames=("factor",))(x, factor=2, offset=0.5)
        np.testing.assert_array_equal(np.asarray(out.centroids), np.asarray(x * 2 + 0.5))
    finally:
        program_cache.enable(None)


def test_failed_write_still_returns_the_result(cache_dir, rng, caplog, monkeypatch):
    from pathlib import Path

    def refuse(self, data):
        raise OSError("disk full")

    monkeypatch.setattr(Path, "write_bytes", refuse)
    x = jnp.asarray(rng.standard_normal((3, 4)), jnp.float32)
    with caplog.at_level(logging.WARNING, logger="sensorimotor_jax.program_cache"):
        out = program_cache.stage(_scaled, static_argnames=("factor",))(x, factor=2, offset=0.5)
    assert "could not write" in caplog.text
    np.testing.assert_array_equal(np.asarray(out.centroids), np.asarray(x * 2 + 0.5))
    assert not list(cache_dir.iterdir())


@pytest.mark.parametrize("cached", [True, False])
def test_prepare_compiles_ahead_and_the_call_does_not_trace_again(tmp_path, rng, cached):
    program_cache.enable(tmp_path / "programs" if cached else None)
    traces = []

    def scaled(x, *, factor, offset):
        traces.append(x.shape)
        return _scaled(x, factor=factor, offset=offset)

    try:
        f = program_cache.stage(scaled, static_argnames=("factor",))
        before = program_cache.stats()["prepared"]
        f.prepare(jax.ShapeDtypeStruct((3, 4), jnp.float32), factor=2, offset=0.5)
        assert program_cache.stats()["prepared"] == before + 1 and len(traces) == 1
        x = jnp.asarray(rng.standard_normal((3, 4)), jnp.float32)
        out = f(x, factor=2, offset=0.5)
        assert len(traces) == 1  # the prepared program ran
        np.testing.assert_array_equal(np.asarray(out.centroids), np.asarray(x * 2 + 0.5))
        f(x[:2], factor=2, offset=0.5)  # other shapes still trace as usual
        assert len(traces) == 2
    finally:
        program_cache.enable(None)


def test_a_call_during_prepare_on_another_thread_waits_for_it(cache_dir, rng):
    import threading

    traces = []
    started = threading.Event()

    def slow(x):
        traces.append(1)
        started.set()
        threading.Event().wait(0.3)  # still tracing when the call arrives
        return x * 3.0

    f = program_cache.stage(slow)
    x = jnp.asarray(rng.standard_normal(5), jnp.float32)
    thread = threading.Thread(target=f.prepare, args=(jax.ShapeDtypeStruct((5,), jnp.float32),))
    thread.start()
    started.wait(5)
    out = f(x)
    thread.join()
    assert len(traces) == 1
    np.testing.assert_array_equal(np.asarray(out), np.asarray(x * 3.0))


def test_enable_prunes_the_least_recently_used_programs(tmp_path, rng):
    import os

    directory = tmp_path / "programs"
    program_cache.enable(directory)
    try:
        f = program_cache.stage(_scaled, static_argnames=("factor",))
        x = jnp.asarray(rng.standard_normal((3, 4)), jnp.float32)
        paths = {}
        for factor in (1, 2, 3):
            before = set(directory.glob("*.jaxexport"))
            f(x, factor=factor, offset=0.5)
            (paths[factor],) = set(directory.glob("*.jaxexport")) - before
        for age, factor in enumerate((3, 2, 1)):  # last used: factor 3 longest ago
            os.utime(paths[factor], (1e9 + 1000 * age, 1e9 + 1000 * age))
        # Reading a program from disk marks it used, so factor 2's is now the oldest.
        program_cache.stage(_scaled, static_argnames=("factor",))(x, factor=3, offset=0.5)
        keep = paths[1].stat().st_size + paths[3].stat().st_size
        program_cache.enable(directory, max_bytes=keep)
        assert set(directory.glob("*.jaxexport")) == {paths[1], paths[3]}
        program_cache.enable(directory, max_bytes=0)
        assert not list(directory.glob("*.jaxexport"))
    finally:
        program_cache.enable(None)
