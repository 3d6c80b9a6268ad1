"""A streamed run's block statistics on disk: one zarr group beside its counts store.

Every field of :class:`~sensorimotor_jax.BlockStatistics` is a (Q, A, A) array of the
group, one zstd-compressed chunk per saccade, so a (q0:q1) slice reads those saccades
only. The group's ``attributes["sensorimotor_jax"]`` hold ``{"format_version": 2,
"kind": "block_statistics", "counts_run_id": ...}``: the run id of the counts store the
statistics were computed from, which :func:`open_statistics_store` checks.

Format 2 (this library writes and reads it) has no ``nmi`` field: the plug-in NMI is the
run's ``mi`` (:func:`~sensorimotor_jax.normalized_mutual_information`), computed once. A
format 1 group (with ``nmi``) is refused with a ``CountsStoreError``: run again to rewrite it.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from sensorimotor_jax.counts_store import CountsStoreError, move_store, temporary_store_path
from sensorimotor_jax.statistics import BlockStatistics

__all__ = ["StatisticsStore", "open_statistics_store"]

FORMAT_VERSION = 2
_ATTR = "sensorimotor_jax"
_KIND = "block_statistics"


def _dtype(name: str) -> np.dtype:
    return np.dtype(np.int32 if name == "dof" else np.float32)


class StatisticsStore:
    """Writes a run's (Q, A, A) statistics slab by slab into a new group beside ``path``,
    and moves it to ``path`` once every saccade is written (:meth:`close`).

    Args:
      path: the destination (conventionally ``statistics.zarr``).
      n_motors, n_rf: Q and A.
      counts_run_id: the run id of the counts store the statistics come from.
    """

    def __init__(self, path: str | os.PathLike, n_motors: int, n_rf: int, counts_run_id: str):
        import zarr

        self.path = Path(path)
        self._tmp = temporary_store_path(self.path)
        group = zarr.open_group(str(self._tmp), mode="w")
        group.attrs[_ATTR] = {"format_version": FORMAT_VERSION, "kind": _KIND, "counts_run_id": counts_run_id}
        self._arrays = {name: group.create_array(name, shape=(n_motors, n_rf, n_rf), chunks=(1, n_rf, n_rf),
                                                 dtype=_dtype(name), fill_value=0,
                                                 compressors=zarr.codecs.ZstdCodec(level=1))
                        for name in BlockStatistics._fields}
        self._written = np.zeros(n_motors, np.int64)

    def write(self, q0: int, stats: BlockStatistics) -> None:
        """Store ``stats`` ((n, A, A) fields) as saccades ``q0 .. q0 + n - 1``."""
        n = 0
        for name, value in zip(BlockStatistics._fields, stats, strict=True):
            value = np.asarray(value, _dtype(name))
            self._arrays[name][q0 : q0 + len(value)] = value
            n = len(value)
        self._written[q0 : q0 + n] += 1

    def close(self, run_id: str) -> BlockStatistics:
        """Move the complete group to ``path``; returns its read-only fields (zarr arrays).

        Raises:
          CountsStoreError: if some saccade was not written exactly once.
        """
        if not (self._written == 1).all():
            raise CountsStoreError(f"{self._tmp}: not every saccade's statistics were written once.")
        move_store(self._tmp, self.path)
        return open_statistics_store(self.path, counts_run_id=run_id)

    def discard(self) -> None:
        shutil.rmtree(self._tmp, ignore_errors=True)


def open_statistics_store(path: str | os.PathLike, *, counts_run_id: str | None = None) -> BlockStatistics:
    """The statistics group at ``path`` as a :class:`~sensorimotor_jax.BlockStatistics` of
    read-only (Q, A, A) zarr arrays (``np.asarray(field[q0:q1])`` reads saccades q0..q1-1).

    Args:
      path: the group (``statistics.zarr`` in a streamed run's work dir).
      counts_run_id: if given, the run id of the counts store it must belong to.

    Raises:
      CountsStoreError: a missing group, another format, fields of other shapes or dtypes, or
        statistics of another counts store.
    """
    import zarr

    path = Path(path)
    try:
        group = zarr.open_group(str(path), mode="r")
        meta = group.attrs.get(_ATTR)
        fields = {name: group[name] for name in BlockStatistics._fields}
    except (FileNotFoundError, KeyError, ValueError, TypeError) as e:
        raise CountsStoreError(f"{path}: not a statistics store of this library ({type(e).__name__}: {e}).") from None
    if isinstance(meta, dict) and meta.get("kind") == _KIND and meta.get("format_version") == 1:
        raise CountsStoreError(f"{path}: a statistics store of format 1, written by an older version of this library "
                               f"(it has an nmi field); this version reads format {FORMAT_VERSION}: run again to "
                               "rewrite it.")
    if not isinstance(meta, dict) or meta.get("format_version") != FORMAT_VERSION or meta.get("kind") != _KIND:
        raise CountsStoreError(f"{path}: not a statistics store of format {FORMAT_VERSION} ({meta!r}).")
    if counts_run_id is not None and meta.get("counts_run_id") != counts_run_id:
        raise CountsStoreError(f"{path}: these statistics were computed from another counts store (run id "
                               f"{meta.get('counts_run_id')!r}, not {counts_run_id!r}).")
    shape = fields["z"].shape
    for name, arr in fields.items():
        if arr.ndim != 3 or arr.shape != shape or arr.shape[1] != arr.shape[2] or arr.dtype != _dtype(name):
            raise CountsStoreError(f"{path}: field {name} is {arr.dtype} {arr.shape}; expected {_dtype(name)} "
                                   f"(Q, A, A) like the others.")
    return BlockStatistics(**fields)
