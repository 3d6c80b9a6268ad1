"""The learned model on disk: one ``.npz`` file, no pickle, with a format version.

Keys: ``format_version``, ``grid``, ``rf_size``, ``decimation``, ``n_states`` (per
layer), ``rf_n_states`` (per RF), ``saccades`` (Q, 2), ``counts`` (Q, S, S) int64,
``mutual_information`` (Q, A, A) float32, ``prototypes_<l>`` (A_l, N_l, d_l) per layer,
``alpha``, ``beta`` (R, R) and ``perm_<l>`` (A_l, d_l) for the sensor.

Format version 2: a streamed run's counts are too large for one array, so instead of
``counts`` the file holds ``counts_store``, the path (relative to the file's directory) of
a zarr counts store (:mod:`sensorimotor_jax.counts_store`), and :func:`load_model` opens
it lazily.

Format version 3 (this library writes it; versions 1 and 2 are still read): beside
``counts_store``, what ties the file to that store: ``counts_run_id`` (the store's random
run id), ``counts_digest`` (Q, 32) uint8 (each saccade's chunk digest) and
``counts_totals`` (Q,) int64 (each saccade's transitions). :func:`load_model` refuses a
store of another run, or one whose chunks are missing, changed or swapped. A version 2
file has none of them: its store is checked for valid counts only.
"""

from __future__ import annotations

import json
import os
import secrets
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO, NamedTuple

import jax.numpy as jnp
import numpy as np

from sensorimotor_jax.npz_reader import NpzError, NpzReader
from sensorimotor_jax.retina import RetinaLayout
from sensorimotor_jax.sensor import Sensor

__all__ = [
    "FORMAT_VERSION", "Model", "save_model", "load_model", "ModelFileError", "FileWriteError", "leftover_temporaries",
    "atomic_savez", "atomic_write", "atomic_write_json",
]

FORMAT_VERSION = 3
_READS = (1, 2, 3)
_MAX_LAYERS = 256  # bounds the layout built from a file before its arrays are checked
_MAX_NAME = 4096  # characters of a counts_store path or run id (PATH_MAX)


class ModelFileError(ValueError):
    """A model file that is missing, truncated, corrupt, of another format version, or
    whose arrays do not fit its layout (shapes, dtypes or values)."""


class FileWriteError(OSError):
    """A file could not be written (disk full, read-only directory, ...); ``errno`` is the
    cause's and ``filename`` the path. The file at that path, if any, is unchanged."""

    def __str__(self) -> str:
        return f"cannot write {self.filename}: {self.strerror}; the file there, if any, is unchanged."


class Model(NamedTuple):
    """A learned model, as saved: layout, saccades, sensor, prototypes, counts and MI.

    ``counts`` is a (Q, S, S) integer array, or a
    :class:`~sensorimotor_jax.streaming.StreamedCounts` backed by a counts store.
    """

    layout: RetinaLayout
    saccades: np.ndarray
    sensor: Sensor
    prototypes: tuple[np.ndarray, ...]
    counts: np.ndarray
    mutual_information: np.ndarray


def save_model(path: str | os.PathLike, model: Model) -> Path:
    """Write ``model`` to ``path`` (atomically: a temporary file, fsync, rename).

    Returns:
      The path written.

    Counts in a store (a :class:`~sensorimotor_jax.streaming.StreamedCounts`) are saved as
    the store's path and its record (run id, per-saccade digests and totals): the
    counts' own, or else read from the store, chunk by chunk.

    Raises:
      FileWriteError: the file could not be written (see :func:`atomic_savez`).
      CountsStoreError: counts in a store without a run id (not written by
        :func:`~sensorimotor_jax.counts_store.create_counts_store`).
    """
    path = Path(path)
    lay = model.layout
    arrays = {
        "format_version": np.int64(FORMAT_VERSION),
        "grid": np.int64(lay.grid),
        "rf_size": np.int64(lay.rf_size),
        "decimation": np.asarray(lay.decimation, np.int64),
        "n_states": np.asarray(lay.n_states, np.int64),
        "rf_n_states": np.asarray(lay.rf_n_states, np.int64),
        "saccades": np.asarray(model.saccades, np.int32),
        **_counts_member(path, model.counts),
        "mutual_information": np.asarray(model.mutual_information, np.float32),
        "alpha": np.asarray(model.sensor.alpha, np.float32),
        "beta": np.asarray(model.sensor.beta, np.float32),
    }
    for layer, (proto, perm) in enumerate(zip(model.prototypes, model.sensor.perm)):
        arrays[f"prototypes_{layer}"] = np.asarray(proto, np.float32)
        arrays[f"perm_{layer}"] = np.asarray(perm, np.int32)
    return atomic_savez(path, arrays)


def _counts_member(path: Path, counts) -> dict:
    """``{"counts": int64 array}``, or for counts in a store its relative path and what ties the
    file to it (its :class:`~sensorimotor_jax.counts_store.StoreRecord`)."""
    from sensorimotor_jax.counts_store import store_record
    from sensorimotor_jax.streaming import count_table

    table = count_table(counts)
    if table.in_memory:
        return {"counts": np.asarray(table.array, np.int64)}
    store = Path(str(counts.array.store.root)).resolve()
    try:
        rel = os.path.relpath(store, path.resolve().parent)
    except ValueError:  # another drive
        rel = str(store)
    record = counts.record if counts.record is not None else store_record(counts.array)
    return {"counts_store": np.asarray(rel), "counts_run_id": np.asarray(record.run_id),
            "counts_digest": np.asarray(record.digests, np.uint8), "counts_totals": np.asarray(record.totals, np.int64)}


_TMP_SUFFIX = ".tmp"  # atomic_write writes <name>.<pid>-<thread>-<hex>.tmp beside <name>


def leftover_temporaries(directory: str | os.PathLike) -> list[Path]:
    """The temporary files of :func:`atomic_write` in ``directory``: only those of writers that were
    killed, when no writer is alive there (e.g. the run dir is locked)."""
    return sorted(Path(directory).glob(f"*.*-*-*{_TMP_SUFFIX}"))


def atomic_savez(path: str | os.PathLike, arrays: dict) -> Path:
    """``np.savez`` of ``arrays`` to ``path``, atomically (:func:`atomic_write`).

    Returns:
      The path written.

    Raises:
      FileWriteError: an ``OSError`` (same ``errno``) naming ``path``, e.g. for a full disk
        or a read-only directory.
    """
    return atomic_write(path, lambda f: np.savez(f, **arrays))


_JSON_PIECE = 1 << 16  # characters joined per write (each fragment is a ~50-byte str)


def atomic_write_json(path: str | os.PathLike, obj: Any, *, indent: int | None = 2) -> Path:
    """``json.dumps(obj, indent=indent)`` (UTF-8) to ``path``, atomically (:func:`atomic_write`),
    streamed in pieces of 64 Ki characters: the bytes are the same, but the whole text (and its
    millions of fragments: 0.85 GB for a 110 MB results.json) is never held in memory.

    Returns:
      The path written.

    Raises:
      TypeError, ValueError: ``obj`` is not JSON-serialisable (as ``json.dumps``); ``path`` is unchanged.
      FileWriteError: see :func:`atomic_write`.
    """
    def write(f: BinaryIO) -> None:
        pieces, size = [], 0
        for chunk in json.JSONEncoder(indent=indent).iterencode(obj):
            pieces.append(chunk)
            size += len(chunk)
            if size >= _JSON_PIECE:
                f.write("".join(pieces).encode())
                pieces, size = [], 0
        f.write("".join(pieces).encode())

    return atomic_write(path, write)


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], Any]) -> Path:
    """``write(f)`` into a uniquely named temporary file beside ``path`` (opened binary), fsync
    it, rename it over ``path``.

    Writers of the same path at the same time never share a temporary file. On any failure
    the temporary file is removed and ``path`` is left as it was; a killed writer's file is
    one of :func:`leftover_temporaries`.

    Returns:
      The path written.

    Raises:
      FileWriteError: an ``OSError`` (same ``errno``) naming ``path``, e.g. for a full disk
        or a read-only directory.
    """
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}-{threading.get_ident()}-{secrets.token_hex(4)}{_TMP_SUFFIX}")
    try:
        # O_EXCL: a name no one else uses; mode 0o666 less the umask, as open() would give.
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    except OSError as e:
        raise FileWriteError(e.errno, e.strerror or str(e), str(path)) from e
    try:
        with open(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError):
            raise FileWriteError(e.errno, e.strerror or str(e), str(path)) from e
        raise
    try:
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass
    return path


def load_model(path: str | os.PathLike) -> Model:
    """Read and validate a file written by :func:`save_model`.

    Every member's header (shape, dtype) is checked against the layout the file's scalars
    describe before any large array is read; unknown members are refused unread. Then the
    values are checked: counts non-negative integers, MI finite in [0, 1], sensor maps and
    prototypes finite, each ``perm`` row a permutation of its RF's pixels, and saccades
    distinct displacements that stay inside the retina. Counts in a store (format
    version 2 and 3) are checked one saccade at a time (each chunk a regular file, never
    decompressed past its size), in version 3 also against the file's record (the store's
    run id, every chunk present with its digest and total), and returned as a lazy
    :class:`~sensorimotor_jax.streaming.StreamedCounts`.

    Raises:
      ModelFileError: for a missing, non-regular, truncated or corrupt file, another format
        version, or arrays whose shapes, dtypes or values do not fit the layout.
    """
    path = Path(path)
    try:
        with NpzReader(path, "model file") as npz:
            return _load_model(npz, _Members(npz, path, "model file"))
    except NpzError as e:
        raise ModelFileError(f"{path}: {e}") from None
    except MemoryError:
        raise ModelFileError(f"{path}: out of memory while reading the model file.") from None


def _open_store(m: _Members, where: str, layout: RetinaLayout, q: int, record):
    """The model's counts store, opened read-only and checked (metadata, every value, and
    with a record, its run id and every chunk's digest and total)."""
    from sensorimotor_jax.counts_store import CountsStoreError, open_counts_store
    from sensorimotor_jax.streaming import StreamedCounts

    if not where or len(where) > _MAX_NAME or "\0" in where:
        raise m.error(f"counts_store must name a store in at most {_MAX_NAME} characters; got {len(where)}.")
    try:
        path = m.path.resolve().parent / where
        array, n_states = open_counts_store(path, n_states=layout.rf_n_states, n_motors=q, check_values=True,
                                            record=record)
    except CountsStoreError as e:
        raise m.error(f"its counts_store: {e}") from None
    except OSError as e:
        raise m.error(f"its counts_store {where!r} cannot be read: {e.strerror or e}.") from None
    return StreamedCounts(array, n_states, record=record)


class _Members:
    """Header checks and checked reads of the members of an open npz, as ModelFileErrors."""

    def __init__(self, npz: NpzReader, path: Path, what: str):
        self.npz, self.path, self.what = npz, path, what

    def error(self, msg: str) -> ModelFileError:
        return ModelFileError(f"{self.path}: {msg}")

    def check(self, name: str, shape: tuple | None, kinds: str):
        """The header of ``name``, which must exist, hold dtype kind in ``kinds``
        ("i": integers, "f": floats, "U": strings) and have ``shape`` (None: any)."""
        if name not in self.npz:
            raise self.error(f"missing array {name!r}; not a complete {self.what}.")
        head = self.npz.header(name)
        kind = "i" if head.dtype.kind in "iu" else head.dtype.kind
        if kind not in kinds:
            want = {"i": "integer", "f": "float", "U": "string"}
            raise self.error(f"{name} must be a{'n' if kinds[0] == 'i' else ''} {' or '.join(want[k] for k in kinds)} "
                             f"array; got dtype {head.dtype}.")
        if shape is not None and head.shape != tuple(shape):
            raise self.error(f"{name} has shape {head.shape}, expected {tuple(shape)}.")
        return head

    def only(self, allowed) -> None:
        """Refuse members not in ``allowed`` (they are never read)."""
        extra = [n for n in self.npz.names if n not in allowed]
        if extra:
            raise self.error(f"unexpected array {extra[0]!r}; not a {self.what} written by this library.")

    def ints(self, name: str, shape, dtype, lo: int, hi: int | None = None) -> np.ndarray:
        """Member ``name`` as ``dtype``, after checking every value is in [lo, hi]."""
        self.check(name, shape, "i")
        x = self.npz.read(name)
        hi = np.iinfo(dtype).max if hi is None else hi
        stored = np.iinfo(x.dtype)
        low = stored.min < lo and x.size and int(x.min()) < lo  # no pass where the dtype already bounds it
        high = stored.max > hi and x.size and int(x.max()) > hi
        if low or high:
            i = int(np.flatnonzero(((x < lo) | (x > hi)).reshape(-1))[0])
            raise self.error(f"{name} holds {x.reshape(-1)[i]} at flat index {i}; valid values are {lo}..{hi}.")
        return np.asarray(x, dtype, order="C")

    def scalar(self, name: str, lo: int = 0, hi: int | None = None) -> int:
        return int(self.ints(name, (), np.int64, lo, hi))

    def floats(self, name: str, shape, lo: float = -np.inf, hi: float = np.inf) -> np.ndarray:
        """Member ``name`` as C-ordered float32, after checking it is finite and in [lo, hi]."""
        self.check(name, shape, "f")
        with np.errstate(over="ignore"):  # a float64 past float32's range becomes inf, refused below
            x = np.asarray(self.npz.read(name), np.float32, order="C")
        ok = np.isfinite(x) & (x >= lo) & (x <= hi)
        if not ok.all():
            i = int(np.flatnonzero(~ok.reshape(-1))[0])
            where = "finite" if np.isinf(lo) and np.isinf(hi) else f"finite and in [{lo:g}, {hi:g}]"
            raise self.error(f"{name} holds {x.reshape(-1)[i]} at flat index {i}; every value must be {where}.")
        return x


def _model_layout(m: _Members) -> RetinaLayout:
    """The layout from the file's scalars, its shapes checked before the layout is built."""
    grid, rf_size = m.scalar("grid", 1), m.scalar("rf_size", 1)
    lists = {}
    for name in ("decimation", "n_states"):
        head = m.check(name, None, "i")
        if len(head.shape) != 1 or not 1 <= head.shape[0] <= _MAX_LAYERS:
            raise m.error(f"{name} must be a list of 1..{_MAX_LAYERS} ints (one per layer); got shape {head.shape}.")
        lists[name] = tuple(int(v) for v in m.ints(name, None, np.int64, 1))
    try:
        layout = RetinaLayout(grid, rf_size, lists["decimation"], lists["n_states"])
    except ValueError as e:
        raise m.error(f"invalid layout: {e}") from None
    if tuple(m.ints("rf_n_states", (layout.n_rf,), np.int64, 1)) != layout.rf_n_states:
        raise m.error("rf_n_states does not match the layout's per-layer n_states.")
    return layout


def _load_model(npz: NpzReader, m: _Members) -> Model:
    if "format_version" not in npz:
        raise m.error("no format_version: not a model file written by save_model.")
    version = m.scalar("format_version", -(2**63))
    if version not in _READS:
        raise m.error(f"format version {version}, but this library reads versions {list(_READS)}.")
    layout = _model_layout(m)
    a, s, r = layout.n_rf, layout.total_states, layout.size_px
    head = m.check("saccades", None, "i")
    if len(head.shape) != 2 or head.shape[1] != 2 or not 1 <= head.shape[0] <= a - 1:
        raise m.error(f"saccades has shape {head.shape}, expected (Q, 2) with 1 <= Q <= {a - 1} for this layout.")
    q = head.shape[0]
    in_store = version >= 2 and "counts_store" in npz
    expect = {"counts_store": ((), "U")} if in_store else {"counts": ((q, s, s), "i")}
    if in_store and version >= 3:
        expect |= {"counts_run_id": ((), "U"), "counts_digest": ((q, 32), "i"), "counts_totals": ((q,), "i")}
    expect |= {"mutual_information": ((q, a, a), "f"), "alpha": ((r, r), "f"), "beta": ((r, r), "f")}
    for layer in range(layout.n_layers):
        n_rf, d = len(layout.rfs_of_layer[layer]), layout.layer_dim(layer)
        expect[f"prototypes_{layer}"] = ((n_rf, layout.n_states[layer], d), "f")
        expect[f"perm_{layer}"] = ((n_rf, d), "i")
    m.only({"format_version", "grid", "rf_size", "decimation", "n_states", "rf_n_states", "saccades", *expect})
    for name, (shape, kinds) in expect.items():  # every header, before any large array is read
        head = m.check(name, shape, kinds)
        if kinds == "U" and head.dtype.itemsize > 4 * _MAX_NAME:
            raise m.error(f"{name} is a string of {head.dtype.itemsize // 4} characters; at most {_MAX_NAME}.")

    reach = layout.grid // 2
    saccades = m.ints("saccades", (q, 2), np.int32, -reach, reach)
    if not np.abs(saccades).max(axis=1).all():
        raise m.error("saccades holds (0, 0), which is no saccade.")
    if len(np.unique(saccades, axis=0)) != q:
        raise m.error("saccades holds the same displacement twice.")
    perms = []
    for layer in range(layout.n_layers):
        d = layout.layer_dim(layer)
        perm = m.ints(f"perm_{layer}", None, np.int32, 0, d - 1)
        if not (np.sort(perm, axis=1) == np.arange(d, dtype=np.int32)).all():
            raise m.error(f"perm_{layer}: a row is not a permutation of its RF's {d} pixels 0..{d - 1}.")
        perms.append(jnp.asarray(perm))
    sensor = Sensor(jnp.asarray(m.floats("alpha", None)), jnp.asarray(m.floats("beta", None)), tuple(perms))
    prototypes = tuple(m.floats(f"prototypes_{l}", None) for l in range(layout.n_layers))
    if in_store:
        record = None
        if version >= 3:
            from sensorimotor_jax.counts_store import StoreRecord

            record = StoreRecord(str(npz.read("counts_run_id")[()]), m.ints("counts_digest", None, np.uint8, 0),
                                 m.ints("counts_totals", None, np.int64, 0))
        counts = _open_store(m, str(npz.read("counts_store")[()]), layout, q, record)
    else:
        counts = m.ints("counts", None, np.int64, 0)
    mi = m.floats("mutual_information", None, 0.0, 1.0)
    return Model(layout, saccades, sensor, prototypes, counts, mi)
