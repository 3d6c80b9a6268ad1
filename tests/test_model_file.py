"""The model file round-trips exactly, refuses bad files with a clear error, and is written atomically."""

import errno
import io
import json
import math
import os
import struct
import threading
import tracemalloc
import zipfile

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sensorimotor_jax import RetinaLayout, init_sensor, saccade_set
from sensorimotor_jax import model_file as mf
from sensorimotor_jax.model_file import (
    FORMAT_VERSION,
    FileWriteError,
    Model,
    ModelFileError,
    atomic_savez,
    atomic_write_json,
    load_model,
    save_model,
)


@pytest.fixture
def model(key, rng):
    lay = RetinaLayout(grid=5, rf_size=6, decimation=(1, 2, 3), n_states=(8, 6, 4))
    sac = saccade_set(lay, "layer1")
    s = lay.total_states
    protos = tuple(
        rng.normal(size=(len(lay.rfs_of_layer[l]), lay.n_states[l], lay.layer_dim(l))).astype(np.float32)
        for l in range(lay.n_layers)
    )
    counts = rng.integers(0, 2**40, size=(len(sac), s, s), dtype=np.int64)
    mi = rng.random((len(sac), lay.n_rf, lay.n_rf)).astype(np.float32)
    return Model(lay, sac, init_sensor(key, lay), protos, counts, mi)


def test_round_trip_is_exact(model, tmp_path):
    path = save_model(tmp_path / "model.npz", model)
    back = load_model(path)
    assert back.layout == model.layout
    np.testing.assert_array_equal(back.counts, model.counts)
    assert back.counts.dtype == np.int64
    np.testing.assert_array_equal(back.mutual_information, model.mutual_information)
    np.testing.assert_array_equal(back.saccades, model.saccades)
    for a, b in zip(back.prototypes, model.prototypes):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.asarray(back.sensor.alpha), np.asarray(model.sensor.alpha))
    for a, b in zip(back.sensor.perm, model.sensor.perm):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with np.load(path, allow_pickle=False) as z:  # loads without pickle
        assert int(z["format_version"]) == FORMAT_VERSION


def test_truncated_file(model, tmp_path):
    path = save_model(tmp_path / "model.npz", model)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match="truncated or corrupt"):
        load_model(path)


def test_garbage_file(tmp_path):
    path = tmp_path / "model.npz"
    path.write_bytes(b"not a zip file at all")
    with pytest.raises(ModelFileError, match="truncated or corrupt"):
        load_model(path)


def test_missing_file(tmp_path):
    with pytest.raises(ModelFileError, match="no such file"):
        load_model(tmp_path / "nope.npz")


def test_other_format_version(model, tmp_path):
    path = save_model(tmp_path / "model.npz", model)
    with np.load(path) as z:
        arrays = dict(z)
    arrays["format_version"] = np.int64(FORMAT_VERSION + 1)
    np.savez(path, **arrays)
    with pytest.raises(ModelFileError, match="format version"):
        load_model(path)


def test_shapes_are_validated(model, tmp_path):
    path = save_model(tmp_path / "model.npz", model)
    with np.load(path) as z:
        arrays = dict(z)
    arrays["counts"] = arrays["counts"][:, :-1]
    np.savez(path, **arrays)
    with pytest.raises(ModelFileError, match="counts has shape"):
        load_model(path)
    arrays = dict(arrays, n_states=np.asarray([8, 6]))
    np.savez(path, **arrays)
    with pytest.raises(ModelFileError, match="invalid layout"):
        load_model(path)


# ------------------------------------------------------------------ helpers: npz files built by hand
def _npy(array=None, *, header: str | None = None, data: bytes | None = None) -> bytes:
    """The bytes of a .npy member: ``array`` as np.save writes it, or a hand-written header and data."""
    if header is None:
        buf = io.BytesIO()
        np.save(buf, array, allow_pickle=True)
        return buf.getvalue()
    h = header.encode("latin1")
    h += b" " * (-(10 + len(h) + 1) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(h)) + h + (data or b"")


def _members(path) -> dict:
    """name -> raw .npy bytes of every member of a zip file."""
    with zipfile.ZipFile(path) as z:
        return {info.filename[:-4]: z.read(info) for info in z.infolist()}


def _write_zip(path, members: dict, compression=zipfile.ZIP_STORED):
    """A zip of ``name.npy`` members given as raw bytes (or arrays, saved with np.save)."""
    with zipfile.ZipFile(path, "w", compression) as z:
        for name, data in members.items():
            z.writestr(name + ".npy", data if isinstance(data, bytes) else _npy(data))
    return path


def _arrays(path) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


# ------------------------------------------------------------------ issue 10, defect 8: what load_model refuses
def test_a_plain_npy_file_is_refused(model, tmp_path):
    path = tmp_path / "model.npz"
    np.save(path.with_suffix(".npy"), model.counts)
    path.with_suffix(".npy").rename(path)
    with pytest.raises(ModelFileError, match="truncated or corrupt"):
        load_model(path)


def test_a_corrupt_deflate_member_is_refused(model, tmp_path):
    path = save_model(tmp_path / "model.npz", model)
    _write_zip(path, _members(path), zipfile.ZIP_DEFLATED)
    assert load_model(path).layout == model.layout  # a compressed model file is fine
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("counts.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    data[start] = 0b111  # a final block of the reserved type 3: zlib.error
    path.write_bytes(bytes(data))
    with pytest.raises(ModelFileError, match="truncated or corrupt"):
        load_model(path)


def test_an_unknown_compression_method_is_refused(model, tmp_path):
    path = save_model(tmp_path / "model.npz", model)
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        infos = z.infolist()
    central = data.index(b"PK\x01\x02")
    for info in infos:  # method 99 (AES) in the local and central headers
        struct.pack_into("<H", data, info.header_offset + 8, 99)
    while (central := data.find(b"PK\x01\x02", central)) >= 0:
        struct.pack_into("<H", data, central + 10, 99)
        central += 4
    path.write_bytes(bytes(data))
    with pytest.raises(ModelFileError, match="compression method 99"):
        load_model(path)


@pytest.mark.parametrize("name", ["format_version", "grid"])
@pytest.mark.parametrize("kind", ["string", "array", "float"])
def test_scalars_of_the_wrong_kind_are_refused(model, tmp_path, name, kind):
    path = save_model(tmp_path / "model.npz", model)
    arrays = _arrays(path)
    right = int(arrays[name])  # the right value, stored as the wrong kind
    arrays[name] = {"string": np.asarray(str(right)), "array": np.asarray([right]), "float": np.float64(right)}[kind]
    _write_zip(path, arrays)
    with pytest.raises(ModelFileError, match=f"{name} must be an integer array|{name} has shape"):
        load_model(path)


def test_a_header_claiming_a_huge_shape_is_refused_unread(model, tmp_path):
    path = save_model(tmp_path / "model.npz", model)
    members = _members(path)
    fake = "{'descr': '<i8', 'fortran_order': False, 'shape': (1000000000000,), }"
    members["counts"] = _npy(header=fake, data=b"\0" * 64)
    _write_zip(path, members)
    with pytest.raises(ModelFileError, match="counts"):
        load_model(path)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs on this platform")
def test_a_fifo_is_refused_without_waiting(tmp_path):
    path = tmp_path / "model.npz"
    os.mkfifo(path)
    outcome = []

    def load():
        try:
            load_model(path)
        except ModelFileError as e:
            outcome.append(str(e))

    thread = threading.Thread(target=load, daemon=True)  # the old loader blocked in open() for ever
    thread.start()
    thread.join(10)
    assert not thread.is_alive(), "load_model waited on a FIFO"
    assert outcome and "not a regular file (a FIFO)" in outcome[0]


def test_a_directory_is_refused(tmp_path):
    (tmp_path / "model.npz").mkdir()
    with pytest.raises(ModelFileError, match="not a regular file"):
        load_model(tmp_path / "model.npz")


def test_an_extra_large_member_is_never_read(model, tmp_path):
    path = save_model(tmp_path / "model.npz", model)
    size = 1 << 28  # 256 MiB of zeros, ~1 MB deflated
    with zipfile.ZipFile(path, "a", zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        with z.open("junk.npy", "w", force_zip64=True) as f:
            f.write(_npy(header=f"{{'descr': '|u1', 'fortran_order': False, 'shape': ({size},), }}"))
            block = bytes(1 << 24)
            for _ in range(size // len(block)):
                f.write(block)
    tracemalloc.start()
    try:
        with pytest.raises(ModelFileError, match="unexpected array 'junk'"):
            load_model(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 << 20, f"peak {peak / 2**20:.0f} MiB while refusing the file"


def _edit(path, **changes):
    arrays = _arrays(path)
    arrays.update(changes)
    _write_zip(path, arrays)


def _bad_values(m: Model) -> dict:
    """name -> (member replacements, expected message) of files whose values are invalid."""
    perm0 = np.asarray(m.sensor.perm[0]).copy()
    dup = perm0.copy()
    dup[0, 1] = dup[0, 0]
    big = perm0.copy()
    big[0, 0] = 10**6
    sac = np.asarray(m.saccades).copy()
    out_of_retina = sac.copy()
    out_of_retina[0] = (m.layout.grid, 0)
    counts = m.counts.copy()
    counts[0, 0, 0] = -1
    mi = m.mutual_information.copy()
    mi[0, 1, 2] = np.nan
    alpha = np.asarray(m.sensor.alpha).copy()
    alpha[3, 4] = np.inf
    proto = m.prototypes[1].copy()
    proto[0, 0, 0] = np.nan
    return {
        "float counts": ({"counts": m.counts.astype(np.float64) - 0.5}, "counts must be an integer"),
        "negative counts": ({"counts": counts}, "counts holds -1"),
        "NaN MI": ({"mutual_information": mi}, "mutual_information holds nan"),
        "MI above 1": ({"mutual_information": m.mutual_information + 1.5}, r"in \[0, 1\]"),
        "perm 10^6": ({"perm_0": big}, "perm_0 holds 1000000"),
        "perm not a permutation": ({"perm_0": dup}, "not a permutation"),
        "saccade outside the retina": ({"saccades": out_of_retina}, f"saccades holds {m.layout.grid}"),
        "saccade (0, 0)": ({"saccades": np.concatenate([[[0, 0]], sac[1:]]).astype(np.int32)}, r"\(0, 0\)"),
        "saccade twice": ({"saccades": np.concatenate([sac[:1], sac[:-1]])}, "twice"),
        "infinite alpha": ({"alpha": alpha}, "alpha holds inf"),
        "NaN prototype": ({"prototypes_1": proto}, "prototypes_1 holds nan"),
        "object counts": ({"counts": m.counts.astype(object)}, "dtype object"),
        "zero states": ({"n_states": np.array([8, 0, 4])}, "n_states holds 0"),
        "extra member": ({"notes": np.arange(3)}, "unexpected array 'notes'"),
    }


BAD_VALUES = ["float counts", "negative counts", "NaN MI", "MI above 1", "perm 10^6", "perm not a permutation",
              "saccade outside the retina", "saccade (0, 0)", "saccade twice", "infinite alpha", "NaN prototype",
              "object counts", "zero states", "extra member"]


@pytest.mark.parametrize("case", BAD_VALUES)
def test_invalid_values_are_refused(model, tmp_path, case):
    path = save_model(tmp_path / "model.npz", model)
    changes, message = _bad_values(model)[case]
    _edit(path, **changes)
    with pytest.raises(ModelFileError, match=message):
        load_model(path)


def test_valid_variants_load_the_same_model(model, tmp_path):
    """Other dtypes of the right kind, Fortran order, big-endian data and deflate are all read as written."""
    path = save_model(tmp_path / "model.npz", model)
    arrays = _arrays(path)
    variants = {
        "counts": np.asfortranarray(arrays["counts"]).astype(">i8"),
        "saccades": arrays["saccades"].astype(np.int8),
        "mutual_information": arrays["mutual_information"].astype(np.float64),
        "perm_0": arrays["perm_0"].astype(np.uint16),
        "alpha": np.asfortranarray(arrays["alpha"]),
    }
    _write_zip(path, dict(arrays, **variants), zipfile.ZIP_DEFLATED)
    back = load_model(path)
    np.testing.assert_array_equal(back.counts, model.counts)
    assert back.counts.dtype == np.int64 and back.counts.flags.c_contiguous
    np.testing.assert_array_equal(back.saccades, model.saccades)
    assert back.saccades.dtype == np.int32
    np.testing.assert_array_equal(back.mutual_information, model.mutual_information)
    np.testing.assert_array_equal(np.asarray(back.sensor.perm[0]), np.asarray(model.sensor.perm[0]))
    np.testing.assert_array_equal(np.asarray(back.sensor.alpha), np.asarray(model.sensor.alpha))


# ------------------------------------------------------------------ issue 10, defects 6 and 11: atomic writes
def test_concurrent_writers_of_one_path_do_not_share_a_temporary_file(tmp_path, monkeypatch):
    """A write that starts while another one is under way (two runs of one config) must not break either."""
    path = tmp_path / "checkpoint.npz"
    savez = np.savez
    nested = []

    def savez_with_a_second_writer(f, **arrays):
        if not nested:  # the first writer is half-way when the second one writes the same path
            nested.append(None)
            nested[0] = atomic_savez(path, {"who": np.int64(2)})
        savez(f, **arrays)

    monkeypatch.setattr(np, "savez", savez_with_a_second_writer)
    atomic_savez(path, {"who": np.int64(1)})
    assert nested == [path]
    with np.load(path) as z:
        assert int(z["who"]) == 1  # the first writer's rename came last
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.npz"]


def _enospc(*_args, **_kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


@pytest.mark.parametrize("where", ["savez", "fsync", "replace"])
def test_a_failed_write_leaves_the_previous_file_and_no_temporary_file(tmp_path, monkeypatch, where):
    path = atomic_savez(tmp_path / "checkpoint.npz", {"x": np.arange(5)})
    before = path.read_bytes()
    target = {"savez": (np, "savez"), "fsync": (os, "fsync"), "replace": (os, "replace")}[where]
    monkeypatch.setattr(*target, _enospc)
    with pytest.raises(FileWriteError) as info:
        atomic_savez(path, {"x": np.arange(7)})
    monkeypatch.undo()
    assert info.value.errno == errno.ENOSPC and isinstance(info.value, OSError)
    assert str(info.value).startswith(f"cannot write {path}: No space left on device")
    assert "\n" not in str(info.value)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.npz"]


def test_a_read_only_directory_gives_a_clear_error(tmp_path, monkeypatch):
    """Simulated: as root, a chmod-ed directory is still writable."""
    real_open = os.open

    def read_only(file, flags, *args, **kwargs):
        if flags & os.O_CREAT:
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(file))
        return real_open(file, flags, *args, **kwargs)

    monkeypatch.setattr(os, "open", read_only)
    with pytest.raises(FileWriteError, match="cannot write .*model.npz: Permission denied") as info:
        atomic_savez(tmp_path / "model.npz", {"x": np.arange(3)})
    assert info.value.errno == errno.EACCES
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes into read-only directories")
def test_a_really_read_only_directory_gives_a_clear_error(tmp_path):
    tmp_path.chmod(0o555)
    try:
        with pytest.raises(FileWriteError, match="Permission denied"):
            atomic_savez(tmp_path / "model.npz", {"x": np.arange(3)})
    finally:
        tmp_path.chmod(0o755)
    assert list(tmp_path.iterdir()) == []


def test_an_interrupted_write_removes_its_temporary_file(tmp_path, monkeypatch):
    def interrupted(*_args, **_kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez", interrupted)
    with pytest.raises(KeyboardInterrupt):
        atomic_savez(tmp_path / "model.npz", {"x": np.arange(3)})
    assert list(tmp_path.iterdir()) == []


def test_the_written_file_has_the_usual_permissions(tmp_path):
    """A unique temporary file must not make the result private (mkstemp's 0600)."""
    umask = os.umask(0o022)
    os.umask(umask)
    path = atomic_savez(tmp_path / "model.npz", {"x": np.arange(3)})
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    assert mf.FileWriteError is FileWriteError


def test_leftover_temporaries_are_what_atomic_savez_writes(tmp_path, monkeypatch):
    """A writer killed mid-write leaves a file that leftover_temporaries finds; finished files are not listed."""
    from pathlib import Path

    import numpy as np

    from sensorimotor_jax import model_file

    def killed(*args, **kwargs):
        raise KeyboardInterrupt  # stands for the kill

    kept = []
    monkeypatch.setattr(model_file.np, "savez", killed)
    monkeypatch.setattr(model_file.os, "unlink", lambda p: kept.append(Path(p)))  # a killed writer cleans nothing
    with pytest.raises(KeyboardInterrupt):
        model_file.atomic_savez(tmp_path / "checkpoint.npz", {"x": np.zeros(3)})
    monkeypatch.undo()
    model_file.atomic_savez(tmp_path / "model.npz", {"x": np.zeros(3)})
    assert len(kept) == 1 and kept[0].exists()
    assert model_file.leftover_temporaries(tmp_path) == kept


# ------------------------------------------------------------------ issue 21: results.json streamed
_JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=5) | st.tuples(inner, inner)
    | st.dictionaries(st.text(max_size=4) | st.integers(-5, 5) | st.none() | st.booleans() | st.floats(0, 2),
                      inner, max_size=5),
    max_leaves=40)


@settings(max_examples=150, deadline=None)
@given(obj=_JSON_VALUES, piece=st.sampled_from([1, 3, 64, 1 << 16]), indent=st.sampled_from([2, None, 0]))
def test_atomic_write_json_writes_json_dumps_byte_for_byte(obj, piece, indent, tmp_path_factory):
    """Whatever the piece boundaries: NaN, infinities, None, big ints, non-ASCII text, non-string keys, nesting."""
    path = tmp_path_factory.mktemp("json") / "results.json"
    old = mf._JSON_PIECE
    mf._JSON_PIECE = piece
    try:
        atomic_write_json(path, obj, indent=indent)
    finally:
        mf._JSON_PIECE = old
    assert path.read_bytes() == json.dumps(obj, indent=indent).encode()


def test_atomic_write_json_holds_only_a_piece_of_the_text(tmp_path, rng):
    """A results.json-like payload of 80k [q, a, b] rows (3 MB of text): json.dumps(indent=2) held its
    ~0.5M fragments (~30 MB) and the text; the writer holds a piece."""
    rows = rng.integers(0, 441, (80_000, 3)).tolist()
    payload = {"metrics": {"x": math.nan, "y": None, "n": 3}, "coupling_graph": rows, "env": "squares"}
    expected = json.dumps(payload, indent=2).encode()
    tracemalloc.start()
    try:
        atomic_write_json(tmp_path / "results.json", payload)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert (tmp_path / "results.json").read_bytes() == expected
    assert peak < len(expected) / 2, f"peak {peak / 2**20:.1f} MiB for {len(expected) / 2**20:.1f} MiB of text"


def test_atomic_write_json_of_a_bad_payload_leaves_the_file(tmp_path):
    """json.dumps's TypeError, raised mid-stream, leaves the previous file and no temporary file."""
    path = atomic_write_json(tmp_path / "results.json", {"a": 1})
    with pytest.raises(TypeError, match="not JSON serializable"):
        atomic_write_json(path, {"a": [1.0] * 100_000 + [object()]})
    assert path.read_bytes() == b'{\n  "a": 1\n}'
    assert mf.leftover_temporaries(tmp_path) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]
