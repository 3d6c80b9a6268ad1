"""A streamed run's model file and counts store: tied to each other, every chunk checked, hostile stores refused.

One small streamed run (8 saccades in slabs of 3) is made once for the module; each test
mutates a copy of its run dir (``model.npz`` and ``counts.zarr``). The only allowed
outcomes of ``load_model`` are the exact model, or a one-line ``ModelFileError`` naming
the model file (and the store, for a bad store), within a time bound (a load runs on a
thread with a deadline, so a hang fails instead of blocking) and a memory bound.
"""

from __future__ import annotations

import json
import os
import random
import resource
import shutil
import stat
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np
import pytest
from test_pipeline import tiny_config

from sensorimotor_jax.counts_store import create_counts_store
from sensorimotor_jax.model_file import Model, ModelFileError, load_model, save_model
from sensorimotor_jax.pipeline import RunOptions
from sensorimotor_jax.streaming import StreamedCounts, slab_memory

DEADLINE = 20.0  # seconds per load; a load takes well under one
MAX_RSS_GROWTH = 200 << 20
BOMB = 1 << 30  # bytes a hostile chunk decompresses to


class _Stop(Exception):
    pass


def _config():  # test_streaming's, whose programs a run of both modules compiles once
    return tiny_config(n_saccades=3000, chunk_size=1000, search_trials=100, n_fixations=500)


def _options(work_dir: Path) -> RunOptions:
    s = _config().layout.total_states
    return RunOptions(state_map=False, counts_memory_gb=slab_memory(3, s) / 2**30, work_dir=str(work_dir))


@pytest.fixture(scope="module")
def streamed(tmp_path_factory):
    """The run dir of a small streamed run (model.npz, counts.zarr) and its model, counts read whole."""
    from sensorimotor_jax import run

    d = tmp_path_factory.mktemp("streamed")
    config = _config()
    result = run(config, jax.random.key(0), options=_options(d), progress_bar=False)
    assert isinstance(result.counts, StreamedCounts)
    model = Model(config.layout, result.saccades, result.sensor, result.prototypes, result.counts,
                  result.mutual_information)
    save_model(d / "model.npz", model)
    return SimpleNamespace(dir=d, model=model, counts=np.asarray(result.counts), result=result)


def _copy(streamed, where: Path) -> Path:
    """A copy of the run dir's model.npz and counts.zarr in ``where``; returns the model file's path."""
    where.mkdir(parents=True, exist_ok=True)
    shutil.copy(streamed.dir / "model.npz", where / "model.npz")
    shutil.copytree(streamed.dir / "counts.zarr", where / "counts.zarr", symlinks=True)
    return where / "model.npz"


def _chunk(model_path: Path, q: int) -> Path:
    return model_path.parent / "counts.zarr" / "c" / str(q) / "0" / "0"


def _assert_exact(loaded: Model, streamed) -> None:
    ref = streamed.model
    assert isinstance(loaded.counts, StreamedCounts)
    np.testing.assert_array_equal(np.asarray(loaded.counts), streamed.counts)
    np.testing.assert_array_equal(loaded.mutual_information, np.asarray(ref.mutual_information, np.float32))
    np.testing.assert_array_equal(loaded.saccades, ref.saccades)
    for got, want in zip(loaded.prototypes, ref.prototypes, strict=True):
        np.testing.assert_array_equal(got, np.asarray(want, np.float32))
    np.testing.assert_array_equal(np.asarray(loaded.sensor.alpha), np.asarray(ref.sensor.alpha))


def _unblock_fifos(root: Path) -> None:
    """Open every FIFO under ``root`` for writing and close it: a reader blocked on one returns."""
    for p in root.rglob("*"):
        try:
            if stat.S_ISFIFO(os.lstat(p).st_mode):
                os.close(os.open(p, os.O_WRONLY | os.O_NONBLOCK))
        except OSError:
            pass


def _load_within_deadline(path: Path):
    """``load_model(path)`` on a thread: ``("ok", model)`` or ``("error", exception)``; fails past DEADLINE."""
    out = {}

    def target():
        try:
            out["ok"] = load_model(path)
        except BaseException as e:  # noqa: BLE001 - reported to the caller
            out["error"] = e

    t = threading.Thread(target=target, daemon=True)
    t0 = time.perf_counter()
    t.start()
    t.join(DEADLINE)
    if t.is_alive():
        _unblock_fifos(path.parent)
        t.join(5)
        pytest.fail(f"load_model({path}) did not return within {DEADLINE} s")
    assert time.perf_counter() - t0 < DEADLINE
    return next(iter(out.items()))


def _refused(path: Path, match: str | None = None, store: bool = True) -> str:
    """``load_model(path)`` raises a one-line ModelFileError naming the model file (and its store)."""
    kind, value = _load_within_deadline(path)
    assert kind == "error", "the mutated run dir loaded"
    if not isinstance(value, ModelFileError):
        raise AssertionError(f"{type(value).__name__}: {value}") from value
    text = str(value)
    assert "\n" not in text and str(path) in text, text
    if store:
        assert "counts.zarr" in text, text
    if match is not None:
        assert match in text, text
    return text


def _edit_meta(model_path: Path, edit) -> None:
    meta_path = model_path.parent / "counts.zarr" / "zarr.json"
    meta = json.loads(meta_path.read_text())
    edit(meta)
    meta_path.write_text(json.dumps(meta))


def _edit_model(model_path: Path, **members) -> None:
    with np.load(model_path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(members)
    with open(model_path, "wb") as f:
        np.savez(f, **arrays)


def _bomb(n_bytes: int, declared: bool) -> bytes:
    """A zstd frame of RLE blocks that decompresses to ``n_bytes`` zeros in about n_bytes / 32768 bytes,
    with or without its content size in the header."""
    out = bytearray(struct.pack("<I", 0xFD2FB528))
    out += bytes([0xE0]) + struct.pack("<Q", n_bytes) if declared else bytes([0x00, 0x58])  # 2 MiB window
    left = n_bytes
    while left:
        size = min(1 << 17, left)
        left -= size
        out += struct.pack("<I", int(not left) | (1 << 1) | (size << 3))[:3] + b"\0"
    return bytes(out)


# ------------------------------------------------------------------ the run dir and its record
def test_the_run_dir_loads_the_exact_model_tied_to_its_store(streamed, tmp_path):
    path = _copy(streamed, tmp_path)
    kind, loaded = _load_within_deadline(path)
    assert kind == "ok", loaded
    _assert_exact(loaded, streamed)
    n0 = streamed.model.layout.rf_n_states[0]
    with np.load(path) as z:
        assert int(z["format_version"]) == 3
        totals = z["counts_totals"]
        assert z["counts_digest"].shape == (len(streamed.counts), 32)
    np.testing.assert_array_equal(totals, streamed.counts[:, :n0, :n0].sum(axis=(1, 2)))
    a = streamed.model.layout.n_rf
    assert int(totals.sum()) * a * a == streamed.result.metrics["n_transitions"]
    # A loaded model saves again to a file that loads the same.
    save_model(tmp_path / "again.npz", loaded)
    _assert_exact(load_model(tmp_path / "again.npz"), streamed)
    assert not list(streamed.dir.glob("counts.zarr.*")), "a temporary store was left beside counts.zarr"


def test_a_version_2_model_file_still_loads(streamed, tmp_path):
    """Written before model files recorded their store: loaded as then, its store's values checked."""
    path = _copy(streamed, tmp_path)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if not k.startswith("counts_") or k == "counts_store"}
    arrays["format_version"] = np.int64(2)
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    kind, loaded = _load_within_deadline(path)
    assert kind == "ok", loaded
    _assert_exact(loaded, streamed)
    _chunk(path, 2).write_bytes(b"garbage!" * 40)
    _refused(path, "corrupt")


def test_a_model_refuses_the_store_of_another_run(streamed, tmp_path):
    """Same counts, same shape, another store (its own run id): refused, naming both files."""
    path = _copy(streamed, tmp_path / "a")
    shutil.rmtree(tmp_path / "a" / "counts.zarr")
    other = create_counts_store(tmp_path / "a" / "counts.zarr", streamed.model.layout.rf_n_states,
                                len(streamed.counts), np.int32)
    other[:] = streamed.counts.astype(np.int32)
    _refused(path, "another run")
    # A model file pointing at another run's store.
    _copy(streamed, tmp_path / "b")
    _edit_model(path, counts_store=np.asarray("../b/counts.zarr"))
    _edit_meta(tmp_path / "b" / "model.npz", lambda m: m["attributes"]["sensorimotor_jax"].update(run_id="0" * 32))
    _refused(path, "another run")


def test_a_rerun_failing_after_its_counting_leaves_a_model_that_refuses_the_new_store(streamed, tmp_path,
                                                                                      monkeypatch):
    from sensorimotor_jax import pipeline, run

    path = _copy(streamed, tmp_path)

    def fail(*args, **kwargs):
        raise _Stop

    monkeypatch.setattr(pipeline, "feature_matches", fail)  # grounding, after the store is complete
    with pytest.raises(_Stop):
        run(_config(), jax.random.key(1), options=_options(tmp_path), prototypes=streamed.model.prototypes,
            progress_bar=False)
    _refused(path, "another run")


def test_a_rerun_failing_while_counting_leaves_the_old_store(streamed, tmp_path, monkeypatch):
    from sensorimotor_jax import run, streaming

    path = _copy(streamed, tmp_path)
    count_slabs = streaming.count_slabs

    def fail_after_one(*args, **kwargs):
        for i, slab in enumerate(count_slabs(*args, **kwargs)):
            if i == 1:
                raise _Stop
            yield slab

    monkeypatch.setattr(streaming, "count_slabs", fail_after_one)  # reduce_slabs counts with it
    with pytest.raises(_Stop):
        run(_config(), jax.random.key(1), options=_options(tmp_path), prototypes=streamed.model.prototypes,
            progress_bar=False)
    kind, loaded = _load_within_deadline(path)
    assert kind == "ok", loaded
    _assert_exact(loaded, streamed)
    assert not list(tmp_path.glob("counts.zarr.*")), "a temporary store was left beside counts.zarr"


@pytest.mark.parametrize("what", ["symlink", "file"])
def test_a_store_destination_that_is_no_directory_fails_before_the_exploration(streamed, tmp_path, monkeypatch,
                                                                               what):
    from sensorimotor_jax import pipeline, run

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    work = tmp_path / "work"
    work.mkdir()
    if what == "symlink":
        (work / "counts.zarr").symlink_to(elsewhere)
    else:
        (work / "counts.zarr").write_text("x")

    def explore(*args, **kwargs):
        raise AssertionError("the run explored before refusing its store's path")

    monkeypatch.setattr(pipeline, "_explore", explore)
    with pytest.raises(ValueError, match="symbolic link" if what == "symlink" else "not a directory") as e:
        run(_config(), jax.random.key(0), options=_options(work), prototypes=streamed.model.prototypes,
            progress_bar=False)
    assert str(work / "counts.zarr") in str(e.value)


# ------------------------------------------------------------------ damaged and hostile stores
def _swap(path, q1, q2):
    a, b = _chunk(path, q1), _chunk(path, q2)
    tmp = a.with_name("swap")
    os.rename(a, tmp)
    os.rename(b, a)
    os.rename(tmp, b)


STORE_DAMAGE = {
    "chunk deleted": (lambda p: _chunk(p, 3).unlink(), "no chunk"),
    "chunk a directory": (lambda p: (_chunk(p, 3).unlink(), _chunk(p, 3).mkdir()), "not a regular file"),
    "chunk a FIFO": (lambda p: (_chunk(p, 3).unlink(), os.mkfifo(_chunk(p, 3))), "not a regular file"),
    "chunks swapped": (lambda p: _swap(p, 1, 2), "digest"),
    "chunk duplicated": (lambda p: shutil.copy(_chunk(p, 1), _chunk(p, 2)), "digest"),
    "chunk truncated": (lambda p: _chunk(p, 2).write_bytes(_chunk(p, 2).read_bytes()[:-7]), "corrupt"),
    "chunk garbage": (lambda p: _chunk(p, 2).write_bytes(b"garbage!" * 40), "corrupt"),
    "chunk bomb, declared size": (lambda p: _chunk(p, 2).write_bytes(_bomb(BOMB, True)), "declares"),
    "chunk bomb, no declared size": (lambda p: _chunk(p, 2).write_bytes(_bomb(BOMB, False)), "corrupt"),
    "chunk too large": (lambda p: _chunk(p, 2).write_bytes(os.urandom(1 << 20)), "more than"),
    "chunk_key_encoding v2": (lambda p: _edit_meta(p, lambda m: m.update(
        chunk_key_encoding={"name": "v2", "configuration": {"separator": "."}})), "chunk_key_encoding"),
    "data_type int16": (lambda p: _edit_meta(p, lambda m: m.update(data_type="int16")), None),
    "data_type int64": (lambda p: _edit_meta(p, lambda m: m.update(data_type="int64")), None),
    "run id changed": (lambda p: _edit_meta(p, lambda m: m["attributes"]["sensorimotor_jax"].update(
        run_id="f" * 32)), "another run"),
    "zarr.json a FIFO": (lambda p: ((p.parent / "counts.zarr" / "zarr.json").unlink(),
                                    os.mkfifo(p.parent / "counts.zarr" / "zarr.json")), "zarr.json"),
}


@pytest.mark.parametrize("damage", list(STORE_DAMAGE))
def test_a_damaged_store_is_refused_naming_both_files(streamed, tmp_path, damage):
    path = _copy(streamed, tmp_path)
    edit, match = STORE_DAMAGE[damage]
    edit(path)
    _refused(path, match)


@pytest.mark.parametrize("member, value, match", [
    ("counts_store", np.asarray("x" * 10**6), "characters"),
    ("counts_store", np.asarray("y" * 300), "counts_store"),  # one name past NAME_MAX
    ("counts_digest", None, "digest"),
    ("counts_totals", None, "transitions"),
])
def test_a_bad_record_in_the_model_file_is_refused(streamed, tmp_path, member, value, match):
    path = _copy(streamed, tmp_path)
    with np.load(path) as z:
        if member == "counts_digest":
            value = z["counts_digest"].copy()
            value[4, 0] ^= 1
        elif member == "counts_totals":
            value = z["counts_totals"].copy()
            value[4] += 1
    _edit_model(path, **{member: value})
    _refused(path, match, store=member != "counts_store")


def test_a_zstd_bomb_is_refused_in_bounded_memory(streamed, tmp_path):
    """In a fresh process (whose peak RSS the test can see): a good load, then two bombs of 1 GiB."""
    good = _copy(streamed, tmp_path / "good")
    bombs = []
    for declared in (True, False):
        path = _copy(streamed, tmp_path / f"bomb{int(declared)}")
        _chunk(path, 5).write_bytes(_bomb(BOMB, declared))
        bombs.append(str(path))
    script = f"""
import resource, sys
from sensorimotor_jax.model_file import ModelFileError, load_model
load_model({str(good)!r})
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
for path in {bombs!r}:
    try:
        load_model(path)
        sys.exit("loaded " + path)
    except ModelFileError as e:
        print("refused:", e)
print("growth", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - before)
"""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent), "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr[-2000:] + out.stdout
    lines = out.stdout.splitlines()
    assert sum(line.startswith("refused:") for line in lines) == 2, out.stdout
    growth = int(lines[-1].split()[1])
    assert growth < MAX_RSS_GROWTH, f"peak RSS grew by {growth / 2**20:.0f} MiB"


# ------------------------------------------------------------------ the documented StreamedCounts
@pytest.mark.parametrize("name", ["block_statistics", "normalized_mutual_information", "predictive_model"])
def test_streamed_counts_are_refused_with_how_to_read_them(streamed, name):
    import sensorimotor_jax as smj

    counts = StreamedCounts(streamed.model.counts.array, streamed.model.layout.rf_n_states)
    with pytest.raises(ValueError, match=r"np\.asarray\(counts\[q0:q1\]\)"):
        getattr(smj, name)(counts, n_states=streamed.model.layout.rf_n_states)
    # What the message says reads those saccades as the array the function takes.
    np.testing.assert_array_equal(np.asarray(counts[0:2]), streamed.counts[0:2])


# ------------------------------------------------------------------ the class: any mutation
def _flip_a_bit(file: Path, r: random.Random, bits: int) -> None:
    """Flip one of the ``bits`` low bits of a random byte of ``file``."""
    data = bytearray(file.read_bytes())
    data[r.randrange(len(data))] ^= 1 << r.randrange(bits)
    file.write_bytes(bytes(data))


def _truncate(file: Path, r: random.Random) -> None:
    """Cut ``file`` to a random shorter length."""
    data = file.read_bytes()
    file.write_bytes(data[: r.randrange(len(data))])


def _mutations(r: random.Random, path: Path, streamed) -> str:
    """Apply one random mutation to the run dir of ``path``; returns its name."""
    q = len(streamed.counts)
    store = path.parent / "counts.zarr"
    qa, qb = r.sample(range(q), 2)
    kind = r.choice(["none", "delete", "swap", "truncate", "duplicate", "directory", "fifo", "inflate", "bitflip",
                     "append", "recompress", "symlink", "meta_key", "meta_bitflip", "meta_truncate", "meta_delete",
                     "model_bitflip", "model_truncate", "model_member"])
    chunk = _chunk(path, qa)
    if kind == "delete":
        chunk.unlink()
    elif kind == "swap":
        _swap(path, qa, qb)
    elif kind == "truncate":
        _truncate(chunk, r)
    elif kind == "duplicate":
        shutil.copy(_chunk(path, qb), chunk)
    elif kind == "directory":
        chunk.unlink()
        chunk.mkdir()
    elif kind == "fifo":
        chunk.unlink()
        os.mkfifo(chunk)
    elif kind == "inflate":
        chunk.write_bytes(_bomb(r.choice([BOMB, 57600 + 4, 57600 - 4]), r.random() < 0.5))
    elif kind == "bitflip":
        _flip_a_bit(chunk, r, 8)
    elif kind == "append":
        chunk.write_bytes(chunk.read_bytes() + r.randbytes(r.randrange(1, 64)))
    elif kind == "recompress":  # the same values at another zstd level: still the exact model
        from numcodecs import zstd

        chunk.write_bytes(zstd.compress(np.ascontiguousarray(streamed.counts[qa], "<i4").tobytes(), 9))
    elif kind == "symlink":
        chunk.unlink()
        chunk.symlink_to(_chunk(path, qb))
    elif kind.startswith("meta"):
        meta = store / "zarr.json"
        if kind == "meta_key":
            keys = [("data_type",), ("shape",), ("fill_value",), ("chunk_key_encoding",), ("codecs",),
                    ("chunk_grid", "configuration", "chunk_shape"), ("attributes", "sensorimotor_jax", "run_id"),
                    ("attributes", "sensorimotor_jax", "n_states"), ("zarr_format",), ("storage_transformers",)]
            values = [None, 0, -1, 1, 2**70, "int16", "uint32", "int64", "v2", [], {}, [8, 120, 120],
                      [{"name": "bytes", "configuration": {"endian": "big"}}, {"name": "zstd"}],
                      {"name": "v2", "configuration": {"separator": "/"}}]
            _edit_meta(path, lambda m: _set(m, r.choice(keys), r.choice(values)))
        elif kind == "meta_bitflip":
            _flip_a_bit(meta, r, 7)
        elif kind == "meta_truncate":
            _truncate(meta, r)
        else:
            meta.unlink()
    elif kind == "model_bitflip":
        _flip_a_bit(path, r, 8)
    elif kind == "model_truncate":
        _truncate(path, r)
    elif kind == "model_member":
        with np.load(path) as z:
            name = r.choice(["counts_store", "counts_run_id", "counts_digest", "counts_totals"])
            x = z[name].copy()
        if name == "counts_store":
            x = np.asarray(r.choice(["", "/", "../counts.zarr", "counts.zarr/c", "/nonexistent/x.zarr", "c" * 5000]))
        elif name == "counts_run_id":
            x = np.asarray(r.choice(["", "0" * 32, "\0", "r" * 10**5]))
        elif name == "counts_digest":
            x[r.randrange(q), r.randrange(32)] ^= 1 << r.randrange(8)
        else:
            x = x.copy()
            x[r.randrange(q)] += r.choice([-1, 1, 2**40])
        _edit_model(path, **{name: x})
    return kind


def _set(meta: dict, keys: tuple, value) -> None:
    for k in keys[:-1]:
        meta = meta.setdefault(k, {}) if isinstance(meta, dict) else {}
    if isinstance(meta, dict):
        meta[keys[-1]] = value


N_CASES = 60


@pytest.mark.parametrize("seed", [0, 1])
def test_any_mutation_of_a_streamed_run_loads_the_exact_model_or_raises_model_file_error(streamed, tmp_path,
                                                                                        seed):
    r = random.Random(seed)
    outcomes: dict[str, int] = {}
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    for case in range(N_CASES):
        path = _copy(streamed, tmp_path / str(case))
        kind = _mutations(r, path, streamed)
        result, value = _load_within_deadline(path)
        if result == "ok":
            try:
                _assert_exact(value, streamed)
            except AssertionError as e:
                raise AssertionError(f"case {case} ({kind}) loaded another model") from e
            outcome = "exact"
        elif isinstance(value, ModelFileError):
            text = str(value)
            assert "\n" not in text and str(path) in text, f"case {case} ({kind}): message {text!r}"
            outcome = "ModelFileError"
        else:
            raise AssertionError(f"case {case} ({kind}) raised {type(value).__name__}: {value}") from value
        outcomes[f"{kind}: {outcome}"] = outcomes.get(f"{kind}: {outcome}", 0) + 1
        shutil.rmtree(tmp_path / str(case))
    growth = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - rss0
    assert growth < MAX_RSS_GROWTH, f"peak RSS grew by {growth / 2**20:.0f} MiB"
    assert sum(v for k, v in outcomes.items() if k.endswith("ModelFileError")) > N_CASES // 2, outcomes
    assert sum(v for k, v in outcomes.items() if k.endswith("exact")) >= 2, outcomes  # valid variants load
