"""The traced-program cache: same outputs as jax.jit, reused from disk, keyed on what matters."""

import ast
import dataclasses
import functools
import logging
import os
import subprocess
import sys
import typing
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sensorimotor_jax import program_cache
from sensorimotor_jax.kmeans import KMeansState, fit_prototypes
from sensorimotor_jax.retina import RetinaLayout

LOGGER = "sensorimotor_jax.program_cache"
PACKAGE = Path(program_cache.__file__).resolve().parent


@pytest.fixture(autouse=True)
def fresh_warning(monkeypatch):
    """Each test starts as a new process would: the cache has not warned yet."""
    monkeypatch.setattr(program_cache, "_WARNED", False, raising=False)


def _warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == LOGGER and r.levelno >= logging.WARNING]


def _assert_equal(got, expected):
    """Same tree structure (NamedTuple types included), leaves equal bit for bit."""
    assert jax.tree.structure(got) == jax.tree.structure(expected)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(expected), strict=True):
        assert np.asarray(a).dtype == np.asarray(b).dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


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
    assert program_cache.describe(a) == program_cache.describe(b) is not None
    assert program_cache.describe(functools.partial(squares_environment, size=64)) != program_cache.describe(a)
    assert program_cache.describe(RetinaLayout()) != program_cache.describe(RetinaLayout(n_states=(60, 30, 20, 12)))
    assert program_cache.describe(lambda k: k) is None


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


class _Pair(typing.NamedTuple):  # registered by no module: the cache registers it when met
    a: jax.Array
    b: jax.Array


def _swap(p, *, k):
    return _Pair(p.b * k, {"sum": p.a + k})


def test_namedtuples_no_module_registered_are_saved_and_read_back(cache_dir):
    x = _Pair(jnp.arange(3.0), jnp.ones(3))
    expected = jax.jit(_swap, static_argnames="k")(x, k=2.0)
    before = program_cache.stats()
    for _ in range(2):  # saved, then read back by a fresh stage
        _assert_equal(program_cache.stage(_swap, static_argnames=("k",))(x, k=2.0), expected)
    after = program_cache.stats()
    assert {k: after[k] - before[k] for k in ("misses", "hits", "errors")} == {"misses": 1, "hits": 1, "errors": 0}


def _damaged_copies(good: bytes):
    """(label, bytes): one flipped bit in each field of the header, in the type names, in the
    payload and at 50 seeded places of the file; truncations (down to empty); appended garbage."""
    rng = np.random.default_rng(2024)
    header = program_cache._HEADER.size
    names = int.from_bytes(good[header - 4:header], "little")  # the header's last field
    assert names > 0  # _scaled returns a KMeansState
    fields = np.cumsum([0, 8, 4, 8, 32, 4, names, len(good) - header - names])  # magic ... names, payload
    assert fields[-1] == len(good)
    for lo, hi in zip(fields[:-1], fields[1:], strict=True):
        pos = int(rng.integers(lo, hi))
        yield f"byte {pos} of the field at {lo}", _flip(good, pos, int(rng.integers(8)))
    for pos in sorted(rng.choice(len(good), 50, replace=False)):
        yield f"byte {pos}", _flip(good, int(pos), int(rng.integers(8)))
    for n in (0, 1, header - 1, header, len(good) // 2, len(good) - 1):
        yield f"first {n} bytes", good[:n]
    yield "one byte appended", good + b"\0"
    yield "garbage appended", good + rng.bytes(100)


def _flip(data: bytes, pos: int, bit: int) -> bytes:
    out = bytearray(data)
    out[pos] ^= 1 << bit
    return bytes(out)


def test_every_damaged_file_is_dropped_and_traced_again_with_one_warning(cache_dir, rng, caplog):
    x = jnp.asarray(rng.standard_normal((3, 4)), jnp.float32)
    expected = jax.jit(_scaled, static_argnames="factor")(x, factor=2, offset=0.5)
    program_cache.stage(_scaled, static_argnames=("factor",))(x, factor=2, offset=0.5)
    (path,) = cache_dir.glob("*.jaxexport")
    good = path.read_bytes()
    n = 0
    with caplog.at_level(logging.DEBUG, logger=LOGGER):
        for label, bad in _damaged_copies(good):
            path.write_bytes(bad)
            before = program_cache.stats()
            out = program_cache.stage(_scaled, static_argnames=("factor",))(x, factor=2, offset=0.5)  # a later run
            after = program_cache.stats()
            _assert_equal(out, expected)
            assert (after["errors"] - before["errors"], after["hits"] - before["hits"]) == (1, 0), label
            assert path.read_bytes() == good, label  # replaced by the program traced again
            n += 1
    assert n == 7 + 50 + 8
    (warning,) = _warnings(caplog)  # one per process; the rest at debug level
    assert "could not read" in warning and path.name in warning
    assert sum("could not read" in r.getMessage() for r in caplog.records) == n


END_TO_END = """
import sys
import jax, jax.numpy as jnp, numpy as np
from sensorimotor_jax import program_cache
from sensorimotor_jax.kmeans import KMeansState

def scaled(x, *, factor):
    return KMeansState(x * factor, jnp.zeros(3, jnp.int32), jnp.sum(x), jnp.max(x))

program_cache.enable(sys.argv[1])
out = program_cache.stage(scaled, static_argnames=("factor",))(jnp.arange(12.0).reshape(3, 4), factor=2)
assert type(out) is KMeansState
print(repr([np.asarray(v).tolist() for v in out]))
print({k: v for k, v in program_cache.stats().items() if k in ("hits", "misses", "errors")})
"""


@pytest.mark.integration
def test_a_later_process_survives_a_flipped_bit(tmp_path):
    def run():
        proc = subprocess.run([sys.executable, "-c", END_TO_END, str(tmp_path / "programs")], capture_output=True,
                              text=True, timeout=300, env=dict(os.environ, JAX_PLATFORMS="cpu"))
        assert proc.returncode == 0, proc.stderr[-3000:]
        values, counts = proc.stdout.strip().splitlines()[-2:]
        return eval(values), eval(counts), proc.stderr

    x = np.arange(12.0, dtype=np.float32).reshape(3, 4)
    expected = [(2 * x).tolist(), [0, 0, 0], float(x.sum()), float(x.max())]
    assert run()[:2] == (expected, {"hits": 0, "misses": 1, "errors": 0})
    (path,) = (tmp_path / "programs").glob("*.jaxexport")
    good = path.read_bytes()
    path.write_bytes(_flip(good, len(good) // 2, 3))
    values, counts, stderr = run()
    assert (values, counts) == (expected, {"hits": 0, "misses": 1, "errors": 1})
    assert stderr.count("program cache:") == 1 and "checksum" in stderr
    assert path.read_bytes() == good
    assert run()[:2] == (expected, {"hits": 1, "misses": 0, "errors": 0})


def _sound_file_with_a_broken_program(good: bytes, x) -> bytes:
    """``good`` with a byte of its StableHLO changed so that the module fails to load, and the
    header's checksum recomputed: only the first call can tell."""
    names, payload = program_cache._unpack(good)
    payload = bytes(payload)
    module = jax.export.deserialize(bytearray(payload)).mlir_module_serialized
    start = payload.find(module)
    assert start > 0
    for pos in range(start + len(module) - 1, start, -7):
        bad = _flip(payload, pos, 4)
        try:
            jax.jit(jax.export.deserialize(bytearray(bad)).call)(x, offset=0.5)
        except Exception as e:
            if "StableHLO" in str(e):
                return program_cache._pack(names, bad)
    raise AssertionError("no byte of the module breaks it")


@pytest.mark.parametrize("prepared", [False, True])
def test_a_program_that_fails_on_its_first_call_falls_back_to_jit(cache_dir, rng, caplog, prepared):
    x = jnp.asarray(rng.standard_normal((3, 4)), jnp.float32)
    expected = jax.jit(_scaled, static_argnames="factor")(x, factor=2, offset=0.5)
    program_cache.stage(_scaled, static_argnames=("factor",))(x, factor=2, offset=0.5)
    (path,) = cache_dir.glob("*.jaxexport")
    path.write_bytes(_sound_file_with_a_broken_program(path.read_bytes(), x))
    f = program_cache.stage(_scaled, static_argnames=("factor",))
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        if prepared:
            f.prepare(jax.ShapeDtypeStruct((3, 4), jnp.float32), factor=2, offset=0.5)
        for _ in range(2):
            _assert_equal(f(x, factor=2, offset=0.5), expected)
    (warning,) = _warnings(caplog)
    assert ("could not compile" if prepared else "could not run") in warning
    assert not path.exists()  # dropped; the next process traces it again


@pytest.mark.parametrize("broken", ["export", "serialize", "deserialize"])
def test_any_failure_to_export_or_load_falls_back_to_jit_with_one_warning(cache_dir, rng, caplog, monkeypatch,
                                                                         broken):
    x = jnp.asarray(rng.standard_normal((3, 4)), jnp.float32)
    if broken == "deserialize":  # files that are sound, but cannot be loaded here
        for factor in (2, 3):
            program_cache.stage(_scaled, static_argnames=("factor",))(x, factor=factor, offset=0.5)

    def fail(*args, **kwargs):
        raise RuntimeError("arbitrary failure")

    owner = jax.export.Exported if broken == "serialize" else jax.export
    monkeypatch.setattr(owner, broken, fail)
    f = program_cache.stage(_scaled, static_argnames=("factor",))
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        for factor in (2, 3):  # two programs, two failures, one warning
            expected = jax.jit(_scaled, static_argnames="factor")(x, factor=factor, offset=0.5)
            _assert_equal(f(x, factor=factor, offset=0.5), expected)
    (warning,) = _warnings(caplog)
    assert "arbitrary failure" in warning
    files = list(cache_dir.glob("*.jaxexport"))
    assert len(files) == (2 if broken == "deserialize" else 0)


def test_program_cache_imports_no_other_library_module():
    tree = ast.parse((PACKAGE / "program_cache.py").read_text())
    imported = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    imported += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    assert not [m for m in imported if m and m.split(".")[0] == "sensorimotor_jax"], imported


ISOLATED = """
import sys, types, typing
package = types.ModuleType("sensorimotor_jax")  # the package without its __init__, which imports everything
package.__path__ = [sys.argv[1]]
sys.modules["sensorimotor_jax"] = package
from sensorimotor_jax import program_cache
import jax, jax.numpy as jnp, numpy as np

class Pair(typing.NamedTuple):
    a: jax.Array
    b: jax.Array

def swap(p, *, k):
    return Pair(p.b * k, (p.a + k, None))

program_cache.enable(sys.argv[2])
x = Pair(jnp.arange(3.0), jnp.ones(3))
for _ in range(2):
    out = program_cache.stage(swap, static_argnames=("k",))(x, k=2.0)
    assert type(out) is Pair and out.b[1] is None, out
    np.testing.assert_array_equal(out.a, np.full(3, 2.0))
    np.testing.assert_array_equal(out.b[0], np.arange(3.0) + 2)
print({k: v for k, v in program_cache.stats().items() if k in ("hits", "misses", "errors")})
print(sorted(m for m in sys.modules if m.split(".")[0] == "sensorimotor_jax"))
"""


def test_program_cache_alone_saves_and_reads_any_namedtuple(tmp_path):
    """In a fresh interpreter that never runs the package's __init__: the cache loads no other
    module of the library, and a NamedTuple of the caller's own goes to disk and back."""
    counts = []
    for _ in range(2):  # the second process reads both programs from disk
        proc = subprocess.run([sys.executable, "-c", ISOLATED, str(PACKAGE), str(tmp_path / "programs")],
                              capture_output=True, text=True, timeout=300, env=dict(os.environ, JAX_PLATFORMS="cpu"))
        assert proc.returncode == 0, proc.stderr[-3000:]
        stats, modules = proc.stdout.strip().splitlines()[-2:]
        assert eval(modules) == ["sensorimotor_jax", "sensorimotor_jax.program_cache"]
        counts.append(eval(stats))
    assert counts == [{"hits": 1, "misses": 1, "errors": 0}, {"hits": 2, "misses": 0, "errors": 0}]


# ------------------------------------------------------------------ donation and positional statics
def _accumulate(x, total, *, k):
    return total + x * k


def _consume(f, x, k, by_keyword, prepare=False):
    """Call f on a fresh ``total`` (by keyword or position); (output, whether total was deleted, x was)."""
    total = jnp.arange(x.size, dtype=jnp.int32).reshape(x.shape)
    if prepare:
        spec = jax.ShapeDtypeStruct(x.shape, x.dtype)  # passed as the call passes total
        if by_keyword:
            f.prepare(x, total=spec, k=k)
        else:
            f.prepare(x, spec, k=k)
    out = f(x, total=total, k=k) if by_keyword else f(x, total, k=k)
    return np.asarray(out), total.is_deleted(), x.is_deleted()


@pytest.mark.parametrize("by_keyword", [False, True])
def test_donated_arguments_are_consumed_on_every_path(tmp_path, by_keyword):
    """Cache off, off and prepared, traced and saved, read by a fresh stage, read and prepared:
    the donated buffer is deleted, the others are not, and the output is the integer sum."""
    x = jnp.asarray(np.arange(12).reshape(3, 4) - 5, jnp.int32)
    expected = np.arange(12).reshape(3, 4) + 3 * np.asarray(x)

    def fresh():
        return program_cache.stage(_accumulate, static_argnames="k", donate_argnames="total")

    paths = [("off", fresh(), False), ("off, prepared", fresh(), True)]
    for name, f, prepare in paths:
        out, donated, kept = _consume(f, x, 3, by_keyword, prepare)
        assert donated and not kept, name
        np.testing.assert_array_equal(out, expected, err_msg=name)
    program_cache.enable(tmp_path / "programs")
    try:
        before = program_cache.stats()
        for name, prepare in [("miss", False), ("hit", False), ("hit, prepared", True)]:
            out, donated, kept = _consume(fresh(), x, 3, by_keyword, prepare)
            assert donated and not kept, name
            np.testing.assert_array_equal(out, expected, err_msg=name)
        after = program_cache.stats()
        assert {k: after[k] - before[k] for k in ("misses", "hits", "errors")} == {"misses": 1, "hits": 2, "errors": 0}
    finally:
        program_cache.enable(None)


def test_donation_is_part_of_the_key(cache_dir):
    x = jnp.ones((2, 3), jnp.int32)
    donating = program_cache.stage(_accumulate, static_argnames="k", donate_argnames="total")
    plain = program_cache.stage(_accumulate, static_argnames="k")
    assert _consume(donating, x, 2, False)[1]
    assert not _consume(plain, x, 2, False)[1]  # not the donating program read back
    assert len(list(cache_dir.glob("*.jaxexport"))) == 2


def _power(x, k, total):
    return total + x**k


def test_static_arguments_passed_by_position_are_keyed_and_read_back(cache_dir):
    """``f(x, 2, total)`` with ``k`` static: each value of ``k`` is its own program on disk, read back
    by a fresh stage without an error, and ``total`` (after the static) is still donated."""
    x = jnp.asarray([1, 2, 3], jnp.int32)
    before = program_cache.stats()
    for _ in range(2):  # traced and saved, then read back by a fresh stage
        f = program_cache.stage(_power, static_argnames="k", donate_argnames="total")
        for k in (2, 3):
            total = jnp.full(3, 10, jnp.int32)
            np.testing.assert_array_equal(np.asarray(f(x, k, total)), 10 + np.array([1, 2, 3]) ** k)
            assert total.is_deleted()
    after = program_cache.stats()
    assert {k: after[k] - before[k] for k in ("misses", "hits", "errors")} == {"misses": 2, "hits": 2, "errors": 0}
    assert len(list(cache_dir.glob("*.jaxexport"))) == 2


# ------------------------------------------------------------------ a program is never reused for other content
USER_MODULE = '''
import jax
import jax.numpy as jnp
import numpy as np

PATH = {path!r}


def pick(key):
    """One of the images of PATH, read when traced, drawn by the key."""
    images = np.load(PATH)
    return {expression}
'''
PICK = "jnp.asarray(images)[jax.random.randint(key, (), 0, len(images))]"


def _import_user_module(directory: Path, monkeypatch, images_path: Path, expression: str = PICK):
    """(Re)write and import ``user_worlds`` from ``directory``, as a new process would import it."""
    import importlib

    monkeypatch.syspath_prepend(str(directory))
    monkeypatch.setattr(sys, "dont_write_bytecode", True)  # no stale .pyc after an edit within the same second
    (directory / "user_worlds.py").write_text(USER_MODULE.format(path=str(images_path), expression=expression))
    importlib.invalidate_caches()
    monkeypatch.delitem(sys.modules, "user_worlds", raising=False)
    return importlib.import_module("user_worlds")


def _environments(make_one, n=3):
    """The pipeline's environment stage, fresh (as in a new process): (n, H, W) and the stats' changes."""
    from sensorimotor_jax.environment import make_environments

    before = program_cache.stats()
    envs = program_cache.stage(make_environments, static_argnames=("make_one", "n"))(
        jax.random.key(3), make_one=make_one, n=n)
    after = program_cache.stats()
    return np.asarray(envs), {k: after[k] - before[k] for k in ("hits", "misses", "bypassed")}


def _all_among(envs, images) -> bool:
    return all(any(np.array_equal(e, i) for i in images) for e in envs)


def _images(rng, n=2, side=40):
    return rng.integers(0, 256, (n, side, side), dtype=np.uint8)


def test_a_user_generator_reading_a_file_follows_the_file(cache_dir, tmp_path, rng, monkeypatch):
    path = tmp_path / "images.npy"
    old, new = _images(rng), _images(rng)
    np.save(path, old)
    envs, counts = _environments(_import_user_module(tmp_path, monkeypatch, path).pick)
    assert _all_among(envs, old)
    np.save(path, new)  # the folder's files swapped; the same code, a new process
    envs, counts = _environments(_import_user_module(tmp_path, monkeypatch, path).pick)
    assert _all_among(envs, new) and not _all_among(envs, old)
    assert counts == {"hits": 0, "misses": 0, "bypassed": 1}  # a user's code is not cached


def test_a_user_generator_edited_follows_the_edit(cache_dir, tmp_path, rng, monkeypatch):
    path = tmp_path / "images.npy"
    images = _images(rng)
    np.save(path, images)
    envs, _ = _environments(_import_user_module(tmp_path, monkeypatch, path).pick)
    assert _all_among(envs, images)
    edited = _import_user_module(tmp_path, monkeypatch, path, expression=f"255 - {PICK}")
    envs, counts = _environments(edited.pick)
    assert _all_among(envs, 255 - images)
    assert counts["hits"] == 0


@dataclasses.dataclass(frozen=True, eq=False)
class _Held:
    """A user's generator holding its images (hashed by identity, as jax.jit needs)."""

    images: np.ndarray

    def __call__(self, key):
        return jnp.asarray(self.images)[jax.random.randint(key, (), 0, len(self.images))]


def _pick_from(key, images):
    return jnp.asarray(images)[jax.random.randint(key, (), 0, len(images))]


@pytest.mark.parametrize("hold", [_Held, lambda images: functools.partial(_pick_from, images=images)],
                         ids=["dataclass", "partial"])
def test_one_pixel_changed_finds_no_program_again(cache_dir, rng, hold):
    images = _images(rng)  # 3200 pixels: their repr leaves the middle out
    envs, _ = _environments(hold(images))
    assert _all_among(envs, images)
    changed = images.copy()
    changed[:, 20, 20] ^= 0xFF  # every image: whichever the keys draw
    envs, counts = _environments(hold(changed))
    assert _all_among(envs, changed) and not _all_among(envs, images)
    assert counts["hits"] == 0


def _apply(rows, cols, *, fn):
    return fn(rows, cols)


def test_package_functions_holding_arrays_are_keyed_by_their_bytes(cache_dir):
    from sensorimotor_jax.environment import field_pixels

    seed = np.array([7, 11], np.uint32)
    rows, cols = jnp.arange(6)[:, None], jnp.arange(5)[None, :]

    def call(s):
        before = program_cache.stats()
        out = program_cache.stage(_apply, static_argnames="fn")(rows, cols, fn=functools.partial(field_pixels, s))
        after = program_cache.stats()
        return np.asarray(out), (after["hits"] - before["hits"], after["misses"] - before["misses"])

    expected = np.asarray(jax.jit(field_pixels)(jnp.asarray(seed), rows, cols))
    assert program_cache.describe(functools.partial(field_pixels, seed)) is not None
    out, counts = call(seed)
    assert counts == (0, 1)
    np.testing.assert_array_equal(out, expected)
    assert call(seed.copy())[1] == (1, 0)  # the same bytes: found again
    other = seed.copy()
    other[1] += 1
    out, counts = call(other)
    assert counts == (0, 1)
    np.testing.assert_array_equal(out, np.asarray(jax.jit(field_pixels)(jnp.asarray(other), rows, cols)))


@pytest.mark.parametrize("env", ["squares", "textured", "noise", "noise_field"])
def test_the_package_environments_are_still_found_again(cache_dir, compose_cfg, env):
    from sensorimotor_jax.app import experiment_config
    from sensorimotor_jax.environment import make_environments

    make_one = experiment_config(compose_cfg(["+experiment=tiny", f"env={env}", "env.generator.size=64"])).environment
    first, counts = _environments(make_one, n=2)
    assert counts == {"hits": 0, "misses": 1, "bypassed": 0}
    again, counts = _environments(make_one, n=2)
    assert counts == {"hits": 1, "misses": 0, "bypassed": 0}
    expected = jax.jit(make_environments, static_argnames=("make_one", "n"))(jax.random.key(3), make_one, 2)
    np.testing.assert_array_equal(first, np.asarray(expected))
    np.testing.assert_array_equal(again, np.asarray(expected))
