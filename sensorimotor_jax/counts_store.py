"""The (Q, S, S) counts on disk as a chunked, compressed, open store: zarr, one chunk per saccade.

A run whose table is too large for memory (see :mod:`sensorimotor_jax.streaming`) writes
its counts here, slab by slab; the model file then names the store instead of holding
the counts. Reading block ``(q, a, b)``, or all of saccade ``q``, decompresses that one
saccade's chunk only.

The store is a zarr v3 array (JSON metadata, zstd-compressed little-endian integers; no
pickled objects) with ``attributes["sensorimotor_jax"] = {"format_version": 1,
"n_states": [...], "run_id": "<random hex>"}``, every chunk written (none left to the
fill value). :func:`open_counts_store` checks all of it, and can check every value chunk
by chunk in bounded memory, each chunk read only from a regular file and never
decompressed past its size; given a :class:`StoreRecord` (what a model file records of
its store) it also checks the run id and each chunk's digest and total.

A run writes its store beside the destination (:func:`temporary_store_path`) and moves it
there only once complete (:class:`StoreWriter` with ``replace=``), so a failed run leaves
the previous store as it was.
"""

from __future__ import annotations

import hashlib
import os
import queue
import secrets
import shutil
import stat
import struct
import threading
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = [
    "STORE_FORMAT_VERSION", "CountsStoreError", "StoreRecord", "create_counts_store", "open_counts_store",
    "StoreWriter", "check_store_destination", "temporary_store_path", "replace_store", "move_store", "store_record",
    "store_run_id",
]

STORE_FORMAT_VERSION = 1
_ATTR = "sensorimotor_jax"
_CODECS = ("bytes", "zstd")  # what this library writes, and all that it reads
_CHUNK_KEYS = {"name": "default", "configuration": {"separator": "/"}}  # saccade q's chunk is c/q/0/0
_MAX_METADATA = 1 << 20  # bytes of zarr.json read at most
_ZSTD_MAGIC = 0xFD2FB528
DIGEST_SIZE = 32  # SHA-256


class StoreRecord(NamedTuple):
    """What ties a model file to its counts store.

    run_id: the store's random id (``attributes["sensorimotor_jax"]["run_id"]``).
    digests: (Q, 32) uint8, the SHA-256 of each saccade's (S, S) cells as little-endian
      bytes of the store's dtype, in C order.
    totals: (Q,) int64, each saccade's transitions (the sum of its block (0, 0)).
    """

    run_id: str
    digests: np.ndarray
    totals: np.ndarray


def _digest(table: np.ndarray) -> bytes:
    """SHA-256 of one saccade's (S, S) cells, little-endian, C order."""
    return hashlib.sha256(memoryview(np.ascontiguousarray(table, table.dtype.newbyteorder("<")))).digest()


def _saccade_record(table: np.ndarray, n0: int) -> tuple[np.ndarray, int]:
    """What a :class:`StoreRecord` holds of one saccade's (S, S) cells: (32,) uint8 digest, and
    its transitions (the sum of block (0, 0), RF 0 having ``n0`` states)."""
    return np.frombuffer(_digest(table), np.uint8), int(table[:n0, :n0].sum(dtype=np.int64))


class CountsStoreError(ValueError):
    """A counts store that is missing, of another format, or whose metadata or values do not fit."""


def create_counts_store(path: str | os.PathLike, n_states, n_motors: int, dtype=np.int64):
    """A new, zero (Q, S, S) counts store at ``path`` (replacing one there), one chunk per saccade.

    Args:
      path: a directory (conventionally ``counts.zarr``).
      n_states: A ints, the states of each RF.
      n_motors: Q.
      dtype: the integer dtype of the cells (int32 when every count fits).

    Returns:
      The writable ``zarr.Array``.
    """
    import zarr

    n_states = [int(n) for n in n_states]
    s = sum(n_states)
    # write_empty_chunks: every saccade has its chunk, so a missing one is a damaged store.
    arr = zarr.create_array(store=str(path), shape=(int(n_motors), s, s), chunks=(1, s, s), dtype=np.dtype(dtype),
                            fill_value=0, overwrite=True, compressors=zarr.codecs.ZstdCodec(level=1),
                            config={"write_empty_chunks": True})
    arr.attrs[_ATTR] = {"format_version": STORE_FORMAT_VERSION, "n_states": n_states, "run_id": secrets.token_hex(16)}
    return arr


def store_run_id(array) -> str:
    """The run id that :func:`create_counts_store` gave the store ``array`` (a ``zarr.Array``)."""
    return array.attrs[_ATTR]["run_id"]


def check_store_destination(path: str | os.PathLike) -> Path:
    """Refuse a destination a store cannot replace: a symbolic link, or anything there that is not a
    directory (a run checks this before its exploration). Returns ``path``.

    Raises:
      CountsStoreError: naming the path.
    """
    path = Path(path)
    try:
        link, there, is_dir = path.is_symlink(), path.exists(), path.is_dir()
    except OSError as e:
        raise CountsStoreError(f"{path}: cannot be used for the counts store ({e.strerror or e}).") from None
    if link or (there and not is_dir):
        what = "a symbolic link" if link else "not a directory"
        raise CountsStoreError(f"{path} is {what}: a streamed run writes its counts store there as a directory of "
                               f"its own. Remove it, or give the run a work_dir without it (to keep the store on "
                               f"another disk, put work_dir there).")
    return path


def temporary_store_path(path: str | os.PathLike) -> Path:
    """A new name beside ``path`` for a store that replaces it once complete (:func:`replace_store`)."""
    path = Path(path)
    return path.with_name(f"{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")


def replace_store(new: str | os.PathLike, path: str | os.PathLike):
    """Move the complete store ``new`` to ``path``; the store there (if any) is removed only after.

    Returns:
      The store at ``path``, opened read-only.
    """
    import zarr

    move_store(new, path)
    return zarr.open_array(store=str(path), mode="r", zarr_format=3)


def move_store(new: str | os.PathLike, path: str | os.PathLike) -> None:
    """Move the directory ``new`` to ``path``; what was there (if anything) is removed only after."""
    new, path = Path(new), check_store_destination(path)
    old = None
    if path.exists():
        old = path.with_name(f"{path.name}.{os.getpid()}-{secrets.token_hex(4)}.old")
        os.rename(path, old)
    os.rename(new, path)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def store_record(array) -> StoreRecord:
    """The :class:`StoreRecord` of a store's array, read chunk by chunk (for counts that do not carry one).

    Raises:
      CountsStoreError: for a store without a run id (not written by :func:`create_counts_store`).
    """
    meta = array.attrs.get(_ATTR)
    run_id = meta.get("run_id") if isinstance(meta, dict) else None
    if not isinstance(run_id, str):
        raise CountsStoreError(f"{array.store.root}: the store has no run id; it was not written by "
                               f"create_counts_store of this version.")
    n0 = int(meta["n_states"][0])
    digests = np.zeros((array.shape[0], DIGEST_SIZE), np.uint8)
    totals = np.zeros(array.shape[0], np.int64)
    for q in range(array.shape[0]):
        digests[q], totals[q] = _saccade_record(np.asarray(array[q]), n0)
    return StoreRecord(run_id, digests, totals)


def open_counts_store(path: str | os.PathLike, *, n_states=None, n_motors: int | None = None,
                      check_values: bool = False, record: StoreRecord | None = None):
    """Open a counts store read-only, after checking its metadata (and, optionally, its values).

    Args:
      path: the store's directory.
      n_states, n_motors: when given, the store must have them.
      check_values: also read every chunk (one saccade at a time) and check that the
        counts are non-negative and that every A x A block of a saccade has the same sum
        (each saccade adds one count to each). A chunk is read only from a regular file,
        and never decompressed past the (S, S) cells it holds.
      record: what a model file records of its store (implies ``check_values``): the
        store must have its run id, and every chunk must exist and have its digest and
        total. Without it, a missing chunk reads as zeros (as stores of earlier versions
        left them).

    Returns:
      ``(array, n_states)``: the read-only ``zarr.Array`` and the store's per-RF states.

    Raises:
      CountsStoreError: naming the store and what is wrong with it.
    """
    import zarr

    path = Path(path)
    try:
        st = os.stat(path / "zarr.json")
    except FileNotFoundError:
        raise CountsStoreError(f"{path}: no counts store there (no zarr.json).") from None
    except OSError as e:  # e.g. a name too long, or a file where a directory should be
        raise CountsStoreError(f"{path}: no counts store there ({e.strerror or e}).") from None
    if not stat.S_ISREG(st.st_mode) or st.st_size > _MAX_METADATA:
        raise CountsStoreError(f"{path}: zarr.json is not a regular file of at most {_MAX_METADATA} bytes.")
    try:
        arr = zarr.open_array(store=str(path), mode="r", zarr_format=3)
    except Exception as e:  # zarr raises several kinds for bad metadata
        raise CountsStoreError(f"{path}: unreadable counts store ({type(e).__name__}: {e}).") from None
    meta = arr.attrs.get(_ATTR)
    if not isinstance(meta, dict) or meta.get("format_version") != STORE_FORMAT_VERSION:
        raise CountsStoreError(f"{path}: not a counts store of format version {STORE_FORMAT_VERSION} "
                               f"(attributes {meta!r}).")
    stored = meta.get("n_states")
    if not (isinstance(stored, list) and stored and all(isinstance(n, int) and n >= 1 for n in stored)):
        raise CountsStoreError(f"{path}: n_states must be a list of positive ints; got {stored!r}.")
    s = sum(stored)
    if arr.ndim != 3 or arr.shape[1:] != (s, s) or arr.shape[0] < 1:
        raise CountsStoreError(f"{path}: shape {arr.shape}, expected (Q, S, S) with S = {s}.")
    if arr.chunks != (1, s, s):
        raise CountsStoreError(f"{path}: chunks {arr.chunks}, expected one chunk per saccade (1, {s}, {s}).")
    if np.dtype(arr.dtype).kind not in "iu":
        raise CountsStoreError(f"{path}: dtype {arr.dtype}; counts are integers.")
    spec = arr.metadata.to_dict()
    codecs = [c.get("name") for c in spec.get("codecs", [])]
    if tuple(codecs) != _CODECS:
        raise CountsStoreError(f"{path}: codecs {codecs}; this library reads {list(_CODECS)}.")
    endian = (spec["codecs"][0].get("configuration") or {}).get("endian")
    if endian != "little":
        raise CountsStoreError(f"{path}: bytes codec of endian {endian!r}; this library reads 'little'.")
    keys = spec.get("chunk_key_encoding")
    if keys != _CHUNK_KEYS:
        raise CountsStoreError(f"{path}: chunk_key_encoding {keys!r}; this library reads {_CHUNK_KEYS!r}.")
    if tuple(spec.get("storage_transformers") or ()) or spec.get("fill_value") != 0:
        raise CountsStoreError(f"{path}: storage transformers {spec.get('storage_transformers')!r} and fill_value "
                               f"{spec.get('fill_value')!r}; this library writes none and 0.")
    if n_states is not None and [int(n) for n in n_states] != stored:
        raise CountsStoreError(f"{path}: n_states {stored} do not match this layout's {list(n_states)}.")
    if n_motors is not None and arr.shape[0] != int(n_motors):
        raise CountsStoreError(f"{path}: counts of {arr.shape[0]} saccades; expected {n_motors}.")
    if record is not None:
        if meta.get("run_id") != record.run_id:
            raise CountsStoreError(f"{path}: the store of another run (run id {meta.get('run_id')!r}, the model "
                                   f"records {record.run_id!r}): it was replaced, e.g. by a later run in the same "
                                   f"directory; rerun, or load the model file saved with this store.")
        if np.shape(record.digests) != (arr.shape[0], DIGEST_SIZE) or np.shape(record.totals) != (arr.shape[0],):
            raise CountsStoreError(f"{path}: the record's digests {np.shape(record.digests)} and totals "
                                   f"{np.shape(record.totals)} do not fit the store's {arr.shape[0]} saccades.")
    if check_values or record is not None:
        _check_values(path, np.dtype(arr.dtype).newbyteorder("<"), stored, arr.shape[0], record)
    return arr, tuple(stored)


def _frame_content_size(data: bytes) -> int | None:
    """The content size a zstd frame's header declares (None: not declared). Raises ValueError for a non-zstd frame."""
    if len(data) < 6 or struct.unpack_from("<I", data)[0] != _ZSTD_MAGIC:
        raise ValueError("not a zstd frame")
    fhd = data[4]
    single, size_flag, dict_flag = (fhd >> 5) & 1, fhd >> 6, fhd & 3
    at = 5 + (0 if single else 1) + (0, 1, 2, 4)[dict_flag]
    n = (1 if single else 0, 2, 4, 8)[size_flag]
    if not n:
        return None
    if len(data) < at + n:
        raise ValueError("truncated zstd frame header")
    value = int.from_bytes(data[at : at + n], "little")
    return value + 256 if n == 2 else value


def _read_chunk(path: Path, q: int, dtype: np.dtype, s: int, required: bool) -> np.ndarray:
    """Saccade ``q``'s (S, S) cells, read from a regular file and decompressed into exactly their bytes."""
    from numcodecs import zstd

    name = path / "c" / str(q) / "0" / "0"
    nbytes = s * s * dtype.itemsize
    try:
        # O_NONBLOCK: opening a FIFO must not wait for a writer; fstat checks what was opened.
        fd = os.open(name, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0))
    except FileNotFoundError:
        if required:
            raise CountsStoreError(f"{path}: saccade {q} has no chunk ({name} is missing); every saccade has one in "
                                   f"a complete store.") from None
        return np.zeros((s, s), dtype)
    except OSError as e:
        raise CountsStoreError(f"{path}: the chunk of saccade {q} ({name}) cannot be opened: "
                               f"{e.strerror or e}.") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise CountsStoreError(f"{path}: the chunk of saccade {q} ({name}) is not a regular file.")
        # zstd never stores n bytes in more than about n + n/128 + a header.
        if st.st_size > nbytes + nbytes // 128 + 1024:
            raise CountsStoreError(f"{path}: the chunk of saccade {q} ({name}) holds {st.st_size} bytes, more than "
                                   f"its {nbytes} bytes of counts can compress to.")
        with open(fd, "rb", closefd=False) as f:
            data = f.read(st.st_size + 1)
    except OSError as e:
        raise CountsStoreError(f"{path}: the chunk of saccade {q} ({name}) cannot be read: "
                               f"{e.strerror or e}.") from None
    finally:
        os.close(fd)
    out = np.empty(nbytes, np.uint8)
    try:
        declared = _frame_content_size(data)
        if declared is not None and declared != nbytes:
            raise ValueError(f"it declares {declared} bytes of content, not the {nbytes} of (S, S) = ({s}, {s}) "
                             f"{dtype} cells")
        zstd.decompress(data, out)  # never writes past out (an error instead)
    except (ValueError, RuntimeError, MemoryError) as e:
        raise CountsStoreError(f"{path}: the chunk of saccade {q} ({name}) is corrupt ({e}).") from None
    return out.view(dtype).reshape(s, s)


def _check_values(path: Path, dtype: np.dtype, n_states, n_motors: int, record: StoreRecord | None) -> None:
    off = np.concatenate([[0], np.cumsum(n_states)[:-1]])
    s = int(sum(n_states))
    for q in range(n_motors):
        table = _read_chunk(path, q, dtype, s, required=record is not None)
        if record is not None and _digest(table) != np.asarray(record.digests[q], np.uint8).tobytes():
            raise CountsStoreError(f"{path}: the chunk of saccade {q} is not the one the model recorded (its digest "
                                   f"differs): the chunk was changed, swapped or written by another run.")
        if table.size and int(table.min()) < 0:
            raise CountsStoreError(f"{path}: saccade {q} holds a negative count.")
        blocks = np.add.reduceat(np.add.reduceat(table.astype(np.int64), off, axis=1), off, axis=0)
        if (blocks != blocks[0, 0]).any():
            a, b = (int(v) for v in np.argwhere(blocks != blocks[0, 0])[0])
            raise CountsStoreError(f"{path}: saccade {q}: block (a={a}, b={b}) sums to {int(blocks[a, b])}, block "
                                   f"(0, 0) to {int(blocks[0, 0])}; every saccade adds one count to each block.")
        if record is not None and int(blocks[0, 0]) != int(record.totals[q]):
            raise CountsStoreError(f"{path}: saccade {q} holds {int(blocks[0, 0])} transitions; the model records "
                                   f"{int(record.totals[q])}.")


class StoreWriter:
    """Writes slabs of saccades into a store on one background thread (zstd releases the
    GIL), at most ``depth`` slabs queued; :meth:`close` waits and raises a failed write.

    With ``replace=path`` (``array`` a new store at :func:`temporary_store_path` of it), a
    successful :meth:`close` moves the store to ``path`` (:func:`replace_store`) and sets
    :attr:`array` to it, read-only; leaving the ``with`` block on an error removes it.

    Attributes:
      record: after :meth:`close`, the :class:`StoreRecord` of what was written (every
        saccade written once), else None.
    """

    def __init__(self, array, depth: int = 1, *, replace: str | os.PathLike | None = None):
        self.array = array
        self.record: StoreRecord | None = None
        self._replace = replace
        self._run_id = (array.attrs.get(_ATTR) or {}).get("run_id")
        self._n0 = int((array.attrs.get(_ATTR) or {"n_states": [array.shape[1]]})["n_states"][0])
        self._digests = np.zeros((array.shape[0], DIGEST_SIZE), np.uint8)
        self._totals = np.zeros(array.shape[0], np.int64)
        self._written = np.zeros(array.shape[0], np.int64)
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._work, name="counts-store")
        self._thread.start()

    def _work(self) -> None:
        while (item := self._queue.get()) is not None:
            q0, table = item
            if self._error is None:
                try:
                    self.array[q0 : q0 + table.shape[0]] = table
                    for i in range(table.shape[0]):
                        self._digests[q0 + i], self._totals[q0 + i] = _saccade_record(table[i], self._n0)
                        self._written[q0 + i] += 1
                except BaseException as e:  # raised by close()
                    self._error = e

    def write(self, q0: int, table: np.ndarray) -> None:
        """Queue ``table`` (n, S, S) as saccades ``q0 .. q0 + n - 1`` (it must not be changed afterwards)."""
        if self._error is not None:
            self.close()
        self._queue.put((q0, table))

    def close(self) -> None:
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        if self._error is not None:
            error, self._error = self._error, None
            raise error
        if self.record is None and isinstance(self._run_id, str) and (self._written == 1).all():
            self.record = StoreRecord(self._run_id, self._digests, self._totals)
        if self._replace is not None:
            if self.record is None:
                raise CountsStoreError(f"{self.array.store.root}: not every saccade was written once; the store "
                                       f"does not replace {self._replace}.")
            target, self._replace = self._replace, None
            self.array = replace_store(self.array.store.root, target)

    def __enter__(self) -> StoreWriter:
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            try:
                self.close()
            except BaseException:
                self._discard()
                raise
        else:
            if self._thread.is_alive():
                self._queue.put(None)
                self._thread.join()
            self._discard()

    def _discard(self) -> None:
        """Remove a store that was to replace another and never did."""
        if self._replace is not None:
            shutil.rmtree(self.array.store.root, ignore_errors=True)
