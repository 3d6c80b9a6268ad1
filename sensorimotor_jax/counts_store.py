"""The (Q, S, S) counts on disk as a chunked, compressed, open store: zarr, one chunk per saccade.

A run whose table is too large for memory (see :mod:`sensorimotor_jax.streaming`) writes
its counts here, slab by slab; the model file then names the store instead of holding
the counts. Reading block ``(q, a, b)``, or all of saccade ``q``, decompresses that one
saccade's chunk only.

The store is a zarr v3 array (JSON metadata, zstd-compressed little-endian integers; no
pickled objects) with ``attributes["sensorimotor_jax"] = {"format_version": 1,
"n_states": [...]}``. :func:`open_counts_store` checks all of it, and can check every
value chunk by chunk in bounded memory.
"""

from __future__ import annotations

import os
import queue
import threading
from pathlib import Path

import numpy as np

__all__ = ["STORE_FORMAT_VERSION", "CountsStoreError", "create_counts_store", "open_counts_store", "StoreWriter"]

STORE_FORMAT_VERSION = 1
_ATTR = "sensorimotor_jax"
_CODECS = ("bytes", "zstd")  # what this library writes, and all that it reads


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
    arr = zarr.create_array(store=str(path), shape=(int(n_motors), s, s), chunks=(1, s, s), dtype=np.dtype(dtype),
                            fill_value=0, overwrite=True, compressors=zarr.codecs.ZstdCodec(level=1))
    arr.attrs[_ATTR] = {"format_version": STORE_FORMAT_VERSION, "n_states": n_states}
    return arr


def open_counts_store(path: str | os.PathLike, *, n_states=None, n_motors: int | None = None,
                      check_values: bool = False):
    """Open a counts store read-only, after checking its metadata (and, optionally, its values).

    Args:
      path: the store's directory.
      n_states, n_motors: when given, the store must have them.
      check_values: also read every chunk (one saccade at a time) and check that the
        counts are non-negative and that every A x A block of a saccade has the same sum
        (each saccade adds one count to each).

    Returns:
      ``(array, n_states)``: the read-only ``zarr.Array`` and the store's per-RF states.

    Raises:
      CountsStoreError: naming the store and what is wrong with it.
    """
    import zarr

    path = Path(path)
    if not (path / "zarr.json").is_file():
        raise CountsStoreError(f"{path}: no counts store there (no zarr.json).")
    try:
        arr = zarr.open_array(store=str(path), mode="r")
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
    codecs = [c.get("name") for c in arr.metadata.to_dict().get("codecs", [])]
    if tuple(codecs) != _CODECS:
        raise CountsStoreError(f"{path}: codecs {codecs}; this library reads {list(_CODECS)}.")
    if n_states is not None and [int(n) for n in n_states] != stored:
        raise CountsStoreError(f"{path}: n_states {stored} do not match this layout's {list(n_states)}.")
    if n_motors is not None and arr.shape[0] != int(n_motors):
        raise CountsStoreError(f"{path}: counts of {arr.shape[0]} saccades; expected {n_motors}.")
    if check_values:
        _check_values(arr, stored, path)
    return arr, tuple(stored)


def _check_values(arr, n_states, path) -> None:
    off = np.concatenate([[0], np.cumsum(n_states)[:-1]])
    for q in range(arr.shape[0]):
        table = arr[q]
        if table.size and int(table.min()) < 0:
            raise CountsStoreError(f"{path}: saccade {q} holds a negative count.")
        blocks = np.add.reduceat(np.add.reduceat(table.astype(np.int64), off, axis=1), off, axis=0)
        if (blocks != blocks[0, 0]).any():
            a, b = (int(v) for v in np.argwhere(blocks != blocks[0, 0])[0])
            raise CountsStoreError(f"{path}: saccade {q}: block (a={a}, b={b}) sums to {int(blocks[a, b])}, block "
                                   f"(0, 0) to {int(blocks[0, 0])}; every saccade adds one count to each block.")


class StoreWriter:
    """Writes slabs of saccades into a store on one background thread (zstd releases the
    GIL), at most ``depth`` slabs queued; :meth:`close` waits and raises a failed write."""

    def __init__(self, array, depth: int = 1):
        self.array = array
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

    def __enter__(self) -> StoreWriter:
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            self.close()
        elif self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
