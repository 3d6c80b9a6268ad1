"""One place decides jit: each kernel is a plain function under one ``stage``, and its buffer
donation takes effect on every path (plain jit, a program traced and saved, one read from disk)."""

import importlib
import inspect
import pkgutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sensorimotor_jax
from sensorimotor_jax import exploration, program_cache
from sensorimotor_jax.retina import RetinaLayout, position_range

# Kernels the library and its users call jitted; each must be staged exactly once.
STAGED = {
    "sensorimotor_jax.exploration.uniform_view_map", "sensorimotor_jax.exploration.state_map",
    "sensorimotor_jax.exploration.explore_chunk", "sensorimotor_jax.exploration.saccade_histogram",
    "sensorimotor_jax.search.run_search", "sensorimotor_jax.pipeline._run_search", "sensorimotor_jax.pipeline._fit",
}
HIST_STATICS = ("chunk_size", "lo")
LAYOUT = RetinaLayout(grid=5, rf_size=6, decimation=(1, 2, 3), n_states=(8, 6, 4))


def _module_stages() -> dict[str, object]:
    """Every module-level callable made by ``stage`` in the package, by qualified name."""
    found = {}
    for info in pkgutil.walk_packages(sensorimotor_jax.__path__, "sensorimotor_jax."):
        if info.name.endswith("__main__"):  # runs the app
            continue
        module = importlib.import_module(info.name)
        for name, value in vars(module).items():
            if callable(value) and hasattr(value, "prepare") and hasattr(value, "__wrapped__"):
                found[f"{info.name}.{name}"] = value
    return found


def test_every_stage_wraps_a_plain_function():
    stages = _module_stages()
    assert STAGED <= set(stages), sorted(STAGED - set(stages))
    for name, staged in stages.items():
        inner = staged.__wrapped__
        assert inspect.isfunction(inner) and not isinstance(inner, jax.stages.Wrapped), (name, type(inner))
        assert not hasattr(inner, "lower") and not hasattr(inner, "prepare"), name  # neither jitted nor staged


def test_stage_refuses_a_jitted_function_and_restages_a_staged_one():
    def plain(x, *, k):
        return x * k

    with pytest.raises(ValueError, match="already jitted"):
        program_cache.stage(jax.jit(plain, static_argnames="k"), static_argnames="k")
    with pytest.raises(ValueError, match="both static and donated"):
        program_cache.stage(plain, static_argnames="k", donate_argnames="k")
    again = program_cache.stage(program_cache.stage(plain, static_argnames="k"), static_argnames="k")
    assert again.__wrapped__ is plain
    np.testing.assert_array_equal(np.asarray(again(jnp.arange(3.0), k=2.0)), [0.0, 2.0, 4.0])


@pytest.fixture
def histogram_setup(key):
    """A saccade tally problem on a 47 x 50 environment (an 18 x 21 position grid, Q = 3)."""
    envs = jnp.zeros((1, 47, 50), jnp.uint8)
    lo, hi = position_range(47, LAYOUT, 6)
    shifts = jnp.asarray([[0, 6], [6, 0], [-6, -6]], jnp.int32)
    return jax.random.fold_in(key, 0), envs, shifts, lo, hi


def _reference_tally(env_key, envs, shifts, lo, hi, start, n_valid, chunk):
    """NumPy tally of the (saccade, position) pairs of a chunk, from the draws
    :func:`explore_chunk` makes (the randomness is shared; the tally is NumPy's)."""
    ph, pw = envs.shape[1] - LAYOUT.size_px + 1, envs.shape[2] - LAYOUT.size_px + 1
    pos, motor = (np.asarray(x) for x in exploration._draws(env_key, jnp.int32(start), chunk, lo, hi, len(shifts)))
    keep = np.arange(chunk) < n_valid
    tally = np.zeros((len(shifts), ph, pw), np.int64)
    np.add.at(tally, (motor[keep], pos[keep, 0], pos[keep, 1]), 1)
    return tally


def test_the_staged_saccade_histogram_consumes_its_tally_on_every_path(histogram_setup, tmp_path):
    """The tally buffer is donated (deleted after the call) with the cache off, on a miss, on a
    hit by a fresh stage reading the file, and through ``prepare``; the output is the NumPy tally
    of the same draws, bit for bit the same on every path."""
    env_key, envs, shifts, lo, hi = histogram_setup
    chunk, start, n_valid = 64, 128, 50  # a masked tail
    shape = (3, 18, 21)
    base = np.random.default_rng(7).integers(0, 5, shape).astype(np.int32)
    expected = base + _reference_tally(env_key, envs, shifts, lo, hi, start, n_valid, chunk)
    args = (env_key, None, jnp.int32(start), jnp.int32(n_valid), jnp.array([hi, hi], jnp.int32))
    statics = dict(chunk_size=chunk, lo=lo)

    def fresh():  # as a new process builds it
        return program_cache.stage(exploration.saccade_histogram.__wrapped__, static_argnames=HIST_STATICS,
                                   donate_argnames="hist")

    def check(f, path, prepare=False):
        hist = jnp.asarray(base)
        if prepare:
            f.prepare(env_key, jax.ShapeDtypeStruct(shape, jnp.int32), *args[2:], **statics)
        out = f(args[0], hist, *args[2:], **statics)
        assert hist.is_deleted(), path
        np.testing.assert_array_equal(np.asarray(out), expected, err_msg=path)
        assert out.dtype == jnp.int32

    staged = exploration.saccade_histogram
    check(staged, "cache off")
    program_cache.enable(tmp_path / "programs")
    try:
        before = program_cache.stats()
        check(staged, "cache on, traced and saved")
        assert program_cache.stats()["misses"] == before["misses"] + 1
        assert len(list((tmp_path / "programs").glob("*.jaxexport"))) == 1
        before = program_cache.stats()
        check(fresh(), "cache on, read from disk")
        check(fresh(), "cache on, read from disk and prepared", prepare=True)
        assert program_cache.stats()["hits"] == before["hits"] + 2
        assert program_cache.stats()["errors"] == before["errors"]
    finally:
        program_cache.enable(None)
    check(fresh(), "cache off, prepared", prepare=True)
    # The donation is in the program itself: its argument aliases the output.
    lowered = staged.lower(args[0], jax.ShapeDtypeStruct(shape, jnp.int32), *args[2:], **statics).as_text()
    assert "tf.aliasing_output" in lowered



def _mix(a, b, k, c, *, scale):
    return a * k + b, b - c * scale, c + a


@settings(max_examples=20, deadline=None)
@given(donated=st.sets(st.sampled_from("abc")), n_positional=st.integers(0, 4), k=st.integers(-3, 3),
       scale=st.integers(-3, 3), cached=st.booleans())
def test_any_way_of_passing_arguments_keeps_statics_and_donation(donated, n_positional, k, scale, cached):
    """Arguments by position or keyword, any donated subset, cache off or a miss then a hit by a
    fresh stage: the outputs are NumPy's, exactly the donated inputs are deleted, nothing fails."""
    import tempfile

    rng = np.random.default_rng((k + 3) * 7 + scale + 3)
    values = {n: rng.integers(-50, 50, (2, 3)).astype(np.int32) for n in "abc"}
    expected = _mix(values["a"], values["b"], k, values["c"], scale=scale)
    names = ["a", "b", "k", "c"]

    def call(f):
        given_ = {n: jnp.asarray(v) for n, v in values.items()}
        full = {**given_, "k": k}
        out = f(*[full[n] for n in names[:n_positional]], **{n: full[n] for n in names[n_positional:]}, scale=scale)
        for got, want in zip(out, expected, strict=True):
            np.testing.assert_array_equal(np.asarray(got), want)
        assert {n for n, v in given_.items() if v.is_deleted()} == donated

    def fresh():
        return program_cache.stage(_mix, static_argnames=("k", "scale"), donate_argnames=tuple(sorted(donated)))

    if not cached:
        call(fresh())
        return
    with tempfile.TemporaryDirectory() as directory:
        program_cache.enable(directory)
        try:
            before = program_cache.stats()
            call(fresh())
            call(fresh())
            after = program_cache.stats()
        finally:
            program_cache.enable(None)
    assert {n: after[n] - before[n] for n in ("misses", "hits", "errors")} == {"misses": 1, "hits": 1, "errors": 0}
