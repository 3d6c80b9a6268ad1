"""Counting past one dense table: transitions spooled by slab of saccades, then each slab
counted, reduced and stored.

A run never needs the whole (Q, S, S) table at once: the MI, the statistics and the
blocks that the search and the figures read are per saccade. So the exploration writes
its transitions to a :class:`Spool` on disk, one bucket per slab of ``slab_size``
saccades, and :func:`count_slabs` then counts one slab at a time into a
(slab_size, S, S) table, for the caller to reduce and store
(:mod:`sensorimotor_jax.counts_store`) before the next.

Peak memory of the counting, in bytes (:func:`slab_memory`)::

    slab_size * S^2 * BYTES_PER_CELL   (the slab's table, its int64 totals, its reductions)
  + the bucket's rows                  (rows_per_slab * (2 A + 8) bytes at most)

on top of the environments and one exploration chunk; nothing in it grows with Q.
"""

from __future__ import annotations

import errno
import os
import tempfile
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple, Protocol, runtime_checkable

import jax
import numpy as np

from sensorimotor_jax.count_checks import (
    as_n_motors,
    as_sizes,
    check_count_values,
    check_structure,
    state_offsets,
    validate_transitions,
)
from sensorimotor_jax.counts import CountsState, counter
from sensorimotor_jax.retina import RetinaLayout, coupled_targets

__all__ = [
    "BYTES_PER_CELL",
    "BlockRequest",
    "CountTable",
    "DenseCounts",
    "KeptBlocks",
    "blocks_fit_in_memory",
    "SpoolState",
    "Spool",
    "StreamedCounts",
    "choose_slab_size",
    "count_slabs",
    "count_table",
    "reduce_slabs",
    "is_spooled",
    "kept_blocks_bound",
    "narrow_counts",
    "slab_memory",
]

# Per cell of a slab: the counter's int32 low and high words (8), the int32 copy that
# count_slabs yields, which the reductions read and the store writes (4; int64 totals, 8,
# only once a count carried), and the float32 temporaries of the MI and statistics
# programs (12, from XLA's memory analysis; benchmarks/NOTES.md v11): 32 with room to spare.
BYTES_PER_CELL = 32


def slab_memory(slab_size: int, total_states: int) -> int:
    """Bytes the counting of one slab of ``slab_size`` saccades takes (see the module docstring)."""
    return int(slab_size) * int(total_states) ** 2 * BYTES_PER_CELL


def choose_slab_size(n_motors: int, total_states: int, memory_bytes: int) -> int:
    """The most saccades per slab whose counting fits ``memory_bytes`` (at least 1, at most Q)."""
    per_saccade = slab_memory(1, total_states)
    return int(max(1, min(int(n_motors), int(memory_bytes) // per_saccade)))


# Blocks a streamed run keeps by name (BlockRequest.blocks): Fig. 3's three.
N_NAMED_BLOCKS = 3


def kept_blocks_bound(n_states: Sequence[int], n_motors: int) -> int:
    """Bytes that a streamed run's kept int32 blocks take at most: per (q, a) three blocks of
    N_a rows ((a, a), (a, its target), (a, its argmax-MI RF)) of at most max N columns, per a
    one (a, fovea) block, and :data:`N_NAMED_BLOCKS` more:
    ``4 (Q sum_a N_a (N_a + 2 max N) + sum_a N_a max N + 3 max N^2)``."""
    n = np.asarray(as_sizes(n_states), np.int64)
    return int(4 * (int(n_motors) * np.sum(n * (n + 2 * n.max())) + np.sum(n) * n.max()
                    + N_NAMED_BLOCKS * n.max() ** 2))


def blocks_fit_in_memory(n_states: Sequence[int], n_motors: int, slab_size: int, memory_bytes: int) -> bool:
    """Whether a streamed run holds its kept blocks in memory: when their bound
    (:func:`kept_blocks_bound`) fits in ``memory_bytes`` beside the slab (:func:`slab_memory`);
    else they go to a file (:class:`KeptBlocks`), and its memory does not grow with Q by them."""
    n_states = as_sizes(n_states)
    return kept_blocks_bound(n_states, n_motors) + slab_memory(slab_size, sum(n_states)) <= int(memory_bytes)


class KeptBlocks:
    """``{(q, a, b): (N_a, N_b) block}``: the counts blocks a streamed run keeps for the search,
    the feature matches and the figures, in memory or, with ``directory``, in an unnamed
    temporary file there (deleted when this object is, or when the process ends).

    Read like a dict (``key in blocks``, ``blocks[key]``, ``len``, ``keys()``); a block from the
    file is read back at each access (read-only). Writing is for the run that fills it, from one thread;
    reading is thread-safe.
    """

    def __init__(self, directory: str | os.PathLike | None = None):
        self._blocks: dict = {}
        self._file = None if directory is None else tempfile.TemporaryFile(dir=directory, prefix=".kept_blocks_")
        self._end = 0  # the file's size: only writes move its position (reads use pread)
        self._unflushed = False
        self._lock = threading.Lock()

    @property
    def on_disk(self) -> bool:
        return self._file is not None

    def __setitem__(self, key, block) -> None:
        if self._file is None:
            self._blocks[key] = np.array(block, order="C")  # a copy: the slab it comes from goes
            return
        block = np.ascontiguousarray(block)
        with self._lock:
            self._file.write(block.tobytes())  # buffered: a seek here would flush every block
            self._blocks[key] = (self._end, block.shape, block.dtype.str)
            self._end += block.nbytes
            self._unflushed = True

    def setdefault(self, key, block) -> None:
        if key not in self._blocks:
            self[key] = block

    def __contains__(self, key) -> bool:
        return key in self._blocks

    def __len__(self) -> int:
        return len(self._blocks)

    def keys(self):
        """The (q, a, b) of the blocks held, in the order they were kept."""
        return self._blocks.keys()

    @property
    def nbytes(self) -> int:
        """The bytes of the blocks held (in memory or in the file)."""
        return self._end if self._file is not None else sum(b.nbytes for b in self._blocks.values())

    def __getitem__(self, key) -> np.ndarray:
        value = self._blocks[key]
        if self._file is None:
            return value
        offset, shape, dtype = value
        dtype = np.dtype(dtype)
        n = int(np.prod(shape)) * dtype.itemsize
        if self._unflushed:
            with self._lock:
                self._file.flush()
                self._unflushed = False
        data = os.pread(self._file.fileno(), n, offset)
        if len(data) != n:
            raise OSError(errno.EIO, f"the kept-blocks file ended early at block {key} (its disk was changed?)")
        return np.frombuffer(data, dtype).reshape(shape)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()


class SpoolState(NamedTuple):
    """What a :class:`Spool` holds: arrays only.

    rows: (n_slabs,) int64 rows written to each bucket.
    weight: (n_slabs,) int64 their total weight (the saccades they stand for).
    """

    rows: np.ndarray
    weight: np.ndarray


def is_spooled(counts) -> bool:
    """Whether an exploration's ``progress.counts`` is a :class:`SpoolState` (a streamed run,
    its transitions in the spool's files) rather than the (Q, S, S) totals of a table."""
    return isinstance(counts, SpoolState)


def _state_dtype(n_states: Sequence[int]) -> np.dtype:
    top = max(n_states)
    return np.dtype(np.uint8 if top <= 256 else np.uint16 if top <= 65536 else np.int32)


class Spool:
    """A sink with the interface of :class:`~sensorimotor_jax.counts.Counter` that writes
    each batch's transitions to disk, bucketed by slab of saccades, instead of counting them.

    One file per slab, ``slab_<k>.rows``, of fixed-size records (saccade, weight, the A
    pre- and A post-saccadic states). Rows that count nothing (padding: motor = Q, or
    weight 0) are not written.

    Args:
      directory: where the bucket files go (created; existing buckets are truncated by
        :meth:`init`).
      n_states: A positive ints; n_motors: Q.
      slab_size: saccades per slab (see :func:`choose_slab_size`).
    """

    name = "spool"
    mesh = None

    def __init__(self, directory: str | os.PathLike, n_states: Sequence[int], n_motors: int, slab_size: int):
        self.n_states = as_sizes(n_states)
        self.n_motors = as_n_motors(n_motors)
        if not 1 <= int(slab_size) <= self.n_motors:
            raise ValueError(f"slab_size must be in [1, Q = {self.n_motors}]; got {slab_size}.")
        self.slab_size = int(slab_size)
        self.n_slabs = -(-self.n_motors // self.slab_size)
        self.directory = Path(directory)
        a = len(self.n_states)
        dt = _state_dtype(self.n_states)
        self.record = np.dtype([("motor", "<i4"), ("weight", "<i4"), ("pre", dt, (a,)), ("post", dt, (a,))])

    def path(self, k: int) -> Path:
        return self.directory / f"slab_{k}.rows"

    def slab(self, k: int) -> tuple[int, int]:
        """Saccades [q0, q1) of slab ``k``."""
        return k * self.slab_size, min(self.n_motors, (k + 1) * self.slab_size)

    def init(self) -> SpoolState:
        """Empty buckets (files created or truncated)."""
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            for k in range(self.n_slabs):
                with open(self.path(k), "wb"):
                    pass
        except OSError as e:
            raise _naming(e, self.directory) from None
        zeros = np.zeros(self.n_slabs, np.int64)
        return SpoolState(zeros, zeros.copy())

    def update(self, state: SpoolState, pre, post, motor, *, weight=None, n_valid: int | None = None,
               validate: bool = True) -> SpoolState:
        """Append a batch's transitions to their buckets; same arguments and checks as
        :meth:`Counter.update <sensorimotor_jax.counts.Counter.update>` (host arrays or
        concrete JAX arrays; not under ``jit``)."""
        if validate:
            validate_transitions(pre, post, motor, n_states=self.n_states, n_motors=self.n_motors, allow_empty=True,
                                 weight=weight)
        else:
            check_structure(pre, post, motor, self.n_states, self.n_motors, True, weight)
        if any(isinstance(x, jax.core.Tracer) for x in (pre, post, motor, weight)):
            raise ValueError("a Spool writes host files and cannot run under jit; use a Counter there.")
        t = int(pre.shape[0]) if n_valid is None else min(int(pre.shape[0]), int(n_valid))
        motor = np.asarray(motor)[:t].astype(np.int64)
        w = np.ones(t, np.int64) if weight is None else np.asarray(weight)[:t].astype(np.int64)
        keep = (motor >= 0) & (motor < self.n_motors) & (w > 0)
        idx = np.flatnonzero(keep)
        if not len(idx):
            return state
        bucket = motor[idx] // self.slab_size
        order = idx[np.argsort(bucket, kind="stable")]
        n_per = np.bincount(bucket, minlength=self.n_slabs)
        rec = np.empty(len(order), self.record)
        rec["motor"], rec["weight"] = motor[order], w[order]
        rec["pre"], rec["post"] = np.asarray(pre)[order], np.asarray(post)[order]
        rows, total = state.rows.copy(), state.weight.copy()
        start = 0
        for k in np.flatnonzero(n_per):
            part = rec[start : start + n_per[k]]
            try:
                with open(self.path(k), "ab") as f:
                    f.write(part.tobytes())  # not tofile(): its error has no errno ("118 requested and 0 written")
            except OSError as e:
                raise _naming(e, self.path(k)) from None
            rows[k] += n_per[k]
            total[k] += int(part["weight"].sum(dtype=np.int64))
            start += n_per[k]
        return SpoolState(rows, total)

    def total(self, state: SpoolState, *, narrow: bool = False) -> SpoolState:
        """What a checkpoint records (the counterpart of ``Counter.total``; ``narrow`` changes
        nothing): the state itself, as host arrays; the transitions are in the files."""
        return SpoolState(np.array(state.rows, np.int64), np.array(state.weight, np.int64))

    def restore(self, saved: SpoolState) -> SpoolState:
        """Resume from a checkpoint's state: each bucket is cut back to the rows it records
        (a killed run may have written more), and their weights are checked.

        Raises:
          ValueError: for a state of another slab plan, or buckets shorter than it records
            or whose weights differ (the files are not the ones the checkpoint saw).
        """
        rows, weight = (np.asarray(x, np.int64) for x in saved)
        if rows.shape != (self.n_slabs,) or weight.shape != (self.n_slabs,):
            raise ValueError(f"the checkpoint's spool has {rows.shape[0]} slabs; this run's has {self.n_slabs} "
                             f"(slab_size = {self.slab_size}): resume with the same RunOptions.counts_memory_gb.")
        size = self.record.itemsize
        for k in range(self.n_slabs):
            path = self.path(k)
            have = path.stat().st_size // size if path.exists() else 0
            if have < rows[k]:
                raise ValueError(f"{path} holds {have} transitions, fewer than the {rows[k]} the checkpoint "
                                 f"records: delete the checkpoint to start over.")
            with open(path, "r+b") as f:
                f.truncate(int(rows[k]) * size)
            got = int(np.fromfile(path, self.record, count=int(rows[k]))["weight"].sum(dtype=np.int64))
            if got != weight[k]:
                raise ValueError(f"{path} holds transitions of weight {got}, not the {weight[k]} the checkpoint "
                                 f"records: delete the checkpoint to start over.")
        return SpoolState(rows.copy(), weight.copy())

    def n_seen(self, state: SpoolState) -> int:
        """Saccades spooled (their total weight)."""
        return int(state.weight.sum())

    def read(self, state: SpoolState, k: int) -> np.ndarray:
        """The records of bucket ``k`` (the first ``state.rows[k]``)."""
        return np.fromfile(self.path(k), self.record, count=int(state.rows[k]))

    def remove(self) -> None:
        """Delete the bucket files (and the directory, when that leaves it empty)."""
        for k in range(self.n_slabs):
            self.path(k).unlink(missing_ok=True)
        try:
            self.directory.rmdir()
        except OSError:
            pass


def _naming(e: OSError, path: Path) -> OSError:
    """``e`` as an OSError of the same errno that names ``path`` (and the full disk, for ENOSPC)."""
    why = e.strerror or str(e) or type(e).__name__
    if e.errno == errno.ENOSPC:
        why = f"{os.strerror(errno.ENOSPC)} (spooling the transitions into {path.parent})"
    return OSError(errno.EIO if e.errno is None else e.errno, why, str(path))  # e.g. FileNotFoundError again


def count_slabs(spool: Spool, state: SpoolState, *, backend: str = "auto", block: int = 1 << 16
                ) -> Iterator[tuple[int, int, np.ndarray]]:
    """Count the spooled transitions one slab at a time.

    Args:
      spool, state: the :class:`Spool` and what it holds.
      backend: the counting kernel (see :func:`~sensorimotor_jax.counts.counter`).
      block: rows counted per update.

    Yields:
      ``(q0, q1, table)`` per slab: its saccades [q0, q1) and their exact counts, a
      (slab_size, S, S) array whose saccades from ``q1 - q0`` on are zero padding (every
      slab has the same shape, so nothing downstream recompiles): int32 while no count has
      carried past the kernel's low word, else int64 (a third of the bytes in the usual case).
    """
    counts = counter(spool.n_states, spool.slab_size, backend=backend)
    c = None
    for k in range(spool.n_slabs):
        q0, q1 = spool.slab(k)
        rec = spool.read(state, k)
        c = _zeroed(counts, c)
        for b in range(0, len(rec), block):
            part = rec[b : b + block]
            c = counts.update(c, part["pre"], part["post"], (part["motor"] - q0).astype(np.int32),
                              weight=part["weight"], validate=False)
        del rec
        yield q0, q1, _slab_total(counts, c)


def _slab_total(counts, c: CountsState) -> np.ndarray:
    """The exact totals of ``c``: its low words (copied: :func:`_zeroed` reuses them) when nothing
    carried into the high words, else the int64 :meth:`~sensorimotor_jax.counts.Counter.total`."""
    high = np.asarray(c.high)
    if high.any():
        return counts.total(c)
    low = np.asarray(c.low)
    return low.copy() if low is c.low else low


def _zeroed(counts, c: CountsState | None) -> CountsState:
    """Zero totals: the host tables of the previous slab's state ``c`` zeroed in place (their
    pages stay mapped: fresh ones cost more to fault in than the kernel spends on a slab,
    benchmarks/NOTES.md v15), else ``counts.init()``."""
    if c is None or not isinstance(c.low, np.ndarray):
        return counts.init()
    c.low.fill(0)
    if c.high.any():
        c.high.fill(0)
    return CountsState(c.low, c.high, np.zeros((), np.int32))


@runtime_checkable
class CountTable(Protocol):
    """(Q, S, S) transition counts as their consumers read them, in memory or in a store.

    :func:`count_table` gives one for an array (a :class:`DenseCounts`); a streamed run's
    :class:`StreamedCounts` is one. ``table[key]`` and ``np.asarray(table)`` read like the
    array (the store: only what the key names).
    """

    shape: tuple[int, ...]
    dtype: np.dtype
    ndim: int
    n_states: tuple[int, ...] | None
    in_memory: bool  # False: read from a store on demand (np.asarray reads it all)

    def __getitem__(self, key): ...

    def __array__(self, dtype=None, copy=None): ...

    def check(self) -> None:
        """Check the counts held in memory (:func:`~sensorimotor_jax.count_checks.check_count_values`):
        a dense table's values, a store's dtype (its blocks are checked by :meth:`block`)."""

    def block(self, q: int, a: int, b: int) -> np.ndarray:
        """The (N_a, N_b) block of saccade ``q`` and RFs ``a``, ``b``, its values checked (a dense
        table's by :meth:`check`)."""


class DenseCounts:
    """A (Q, S, S) array of counts (NumPy or JAX) as a :class:`CountTable`; ``array`` is it, untouched.

    Args:
      array: the counts.
      n_states: A ints, for :meth:`block` (None: no blocks).
    """

    in_memory = True

    def __init__(self, array, n_states: Sequence[int] | None = None):
        self.array = array
        self.n_states = None if n_states is None else tuple(int(n) for n in n_states)

    def __repr__(self) -> str:
        return f"DenseCounts(shape={self.shape}, dtype={self.dtype})"

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.array.shape)

    @property
    def dtype(self) -> np.dtype:
        return self.array.dtype

    @property
    def ndim(self) -> int:
        return self.array.ndim

    def __getitem__(self, key):
        return self.array[key]

    def __array__(self, dtype=None, copy=None):
        out = np.asarray(self.array)
        return out if dtype is None else out.astype(dtype)

    def check(self) -> None:
        check_count_values(self.array)

    def block(self, q: int, a: int, b: int):
        off = _block_offsets(self.n_states)
        return self.array[q, off[a] : off[a + 1], off[b] : off[b + 1]]


def _block_offsets(n_states) -> np.ndarray:
    if n_states is None:
        raise ValueError("these counts were given without n_states, which their blocks need: "
                         "count_table(counts, n_states).")
    return np.concatenate([state_offsets(n_states), [sum(n_states)]])


def count_table(counts: Any, n_states: Sequence[int] | None = None, *, host: bool = False) -> CountTable:
    """``counts`` as a :class:`CountTable`: a table (e.g. :class:`StreamedCounts`) as it is, an
    array as a :class:`DenseCounts` (of ``np.asarray(counts)`` with ``host``, else of ``counts``).

    Args:
      counts: (Q, S, S) counts: an array or a table.
      n_states: A ints, for :meth:`CountTable.block` of an array.
      host: read an array onto the host first (a table reads host arrays already).
    """
    if isinstance(counts, CountTable):
        return counts
    return DenseCounts(np.asarray(counts) if host else counts, n_states)


class StreamedCounts:
    """The (Q, S, S) counts of a streamed run, read like the array for RF-aligned blocks.

    ``counts[q, off[a]:off[a+1], off[b]:off[b+1]]`` (and the same with ``q`` a slice) is
    served from the blocks kept in memory during the run when it has them, and read from
    the store otherwise (one saccade's chunk per ``q``). ``np.asarray(counts)`` reads it all.

    Args:
      array: the store's array (``zarr.Array``, or any (Q, S, S) array-like).
      n_states: A ints.
      blocks: ``{(q, a, b): (N_a, N_b) array}`` kept in memory.
      record: the store's :class:`~sensorimotor_jax.counts_store.StoreRecord` (run id,
        per-saccade digests and totals), which a model file saves to tie itself to the
        store; None: read from the store when saved.
    """

    ndim = 3
    in_memory = False

    def __init__(self, array, n_states: Sequence[int], blocks: dict | None = None, record=None):
        self.array = array
        self.record = record
        self.n_states = tuple(int(n) for n in n_states)
        self.shape = tuple(int(n) for n in array.shape)
        self.dtype = np.dtype(array.dtype)
        self.blocks = {} if blocks is None else blocks
        self._rf_of_start = {int(o): a for a, o in enumerate(np.concatenate([[0], np.cumsum(self.n_states)[:-1]]))}

    def __repr__(self) -> str:
        return f"StreamedCounts(shape={self.shape}, dtype={self.dtype}, kept_blocks={len(self.blocks)})"

    def _rf(self, sl) -> int | None:
        """The RF whose states ``sl`` spans exactly, or None."""
        if not isinstance(sl, slice) or sl.step not in (None, 1):
            return None
        start = 0 if sl.start is None else int(sl.start)
        a = self._rf_of_start.get(start)
        if a is None or sl.stop is None or int(sl.stop) != start + self.n_states[a]:
            return None
        return a

    def __getitem__(self, key):
        if isinstance(key, tuple) and len(key) == 3:
            q, rows, cols = key
            a, b = self._rf(rows), self._rf(cols)
            if a is not None and b is not None:
                if isinstance(q, int | np.integer) and (int(q), a, b) in self.blocks:
                    return self.blocks[int(q), a, b]
                if isinstance(q, slice):
                    qs = range(*q.indices(self.shape[0]))
                    if all((i, a, b) in self.blocks for i in qs):
                        return np.stack([self.blocks[i, a, b] for i in qs])
        return np.asarray(self.array[key])

    def __array__(self, dtype=None, copy=None):
        out = np.asarray(self.array[:])
        return out if dtype is None else out.astype(dtype)

    def check(self) -> None:
        check_count_values(np.zeros(0, self.dtype))  # the dtype only: each block is checked as it is read

    def block(self, q: int, a: int, b: int) -> np.ndarray:
        off = _block_offsets(self.n_states)
        block = self[q, off[a] : off[a + 1], off[b] : off[b + 1]]
        check_count_values(block[None], (q, int(off[a]), int(off[b])))
        return block


class BlockRequest(NamedTuple):
    """The blocks of a streamed table that a reader reads, kept as each slab is reduced
    (:func:`reduce_slabs`), so that reading them does not decompress a store chunk.

    pairs: per (q, a), which b: any of ``"diagonal"`` (b = a), ``"target"`` (b the RF that
      receives a's content, :func:`~sensorimotor_jax.retina.coupled_targets`) and
      ``"argmax"`` (b = argmax of the MI row of (q, a)).
    best_into: RFs r; per a, the block (q*, a, r) of the saccade q* of the largest MI from a
      to r (the first on ties, as ``np.argmax`` over every saccade).
    blocks: (q, a, b) blocks named one by one.
    """

    pairs: frozenset = frozenset()
    best_into: tuple[int, ...] = ()
    blocks: frozenset = frozenset()

    def __or__(self, other: BlockRequest) -> BlockRequest:
        return BlockRequest(frozenset(self.pairs) | frozenset(other.pairs),
                            tuple(sorted(set(self.best_into) | set(other.best_into))),
                            frozenset(self.blocks) | frozenset(other.blocks))


def narrow_counts(table: np.ndarray) -> np.ndarray:
    """The counts as int32 while no cell has passed 2^30, else float32: what the information
    programs read, the same on any kernel or mesh."""
    dtype = np.int32 if table.max(initial=0) < 2**30 else np.float32
    return table if table.dtype == dtype else table.astype(dtype)


def reduce_slabs(layout: RetinaLayout, saccades, spool: Spool, spooled, *, backend: str, store_path: Path,
                 n_saccades_total: int, memory_bytes: int, mutual_information, block_statistics,
                 statistics_store, keep: BlockRequest, progress_bar: bool | None = None, log=None):
    """Count the spooled transitions one slab of saccades at a time and reduce each slab.

    Each slab's table gives its (slab, A, A) MI (into one (Q, A, A) float32 array) and its
    block statistics (into ``statistics_store``); the blocks ``keep``
    asks for are kept, and the table goes to the zarr store at ``store_path`` on a background
    thread. The kept blocks are held in memory when their bound (:func:`kept_blocks_bound`)
    fits in ``memory_bytes`` beside the slab, else in a temporary file beside the store.

    Args:
      layout, saccades: the retina and its (Q, 2) saccades.
      spool, spooled: the :class:`Spool` and its state at the exploration's end.
      backend: the counting kernel (:func:`count_slabs`).
      store_path: where the counts store goes (written beside it, then moved there).
      n_saccades_total: saccades over every environment (no cell holds more).
      memory_bytes: what the counts may take.
      mutual_information, block_statistics: ``table -> (slab, A, A) NMI`` and ``table ->
        BlockStatistics`` of an int32 or float32 (slab, S, S) table.
      statistics_store: ``counts_run_id -> store`` with ``write(q0, statistics)``,
        ``close(run_id) -> (Q, A, A) fields`` and ``discard()``, e.g. a partial of
        :class:`~sensorimotor_jax.statistics_store.StatisticsStore`.
      keep: the union of the readers' :class:`BlockRequest`.
      progress_bar: show the bar (None: only on a terminal).
      log: a logger for a line every tenth of the slabs.

    Returns:
      ((Q, A, A) float32 NMI, the statistics store's (Q, A, A) zarr fields,
      :class:`StreamedCounts`, number of transitions).
    """
    from tqdm.auto import tqdm

    from sensorimotor_jax.counts_store import StoreWriter, create_counts_store, store_run_id, temporary_store_path

    n_states, n_rf = layout.rf_n_states, layout.n_rf
    off = np.concatenate([[0], np.cumsum(n_states)])
    target = coupled_targets(layout, saccades)
    dtype = np.int32 if n_saccades_total < 2**31 else np.int64  # no cell holds more than the saccades
    store = create_counts_store(temporary_store_path(store_path), n_states, len(saccades), dtype)
    run_id = store_run_id(store)
    statistics = statistics_store(run_id)
    mis = np.zeros((len(saccades), n_rf, n_rf), np.float32)
    fits = blocks_fit_in_memory(n_states, len(saccades), spool.slab_size, memory_bytes)
    blocks = KeptBlocks(None if fits else store_path.parent)
    best_mi = {r: np.full(n_rf, -np.inf) for r in keep.best_into}
    named: dict = {}
    for q, a, b in keep.blocks:
        named.setdefault((int(q), int(a)), set()).add(int(b))
    best_block: dict = {}
    bar = tqdm(total=spool.n_slabs, unit="slab", desc="counting",
               disable=None if progress_bar is None else not progress_bar)
    try:
        with StoreWriter(store, replace=store_path) as writer, bar:
            for k, (q0, q1, table) in enumerate(count_slabs(spool, spooled, backend=backend)):
                n = q1 - q0
                narrow = narrow_counts(table)
                mi = mis[q0:q1] = np.asarray(mutual_information(narrow))[:n]
                statistics.write(q0, jax.tree.map(lambda x, n=n: np.asarray(x)[:n], block_statistics(narrow)))
                del narrow
                table = np.asarray(table[:n], dtype)  # a view when the slab is int32 already
                for i, q in enumerate(range(q0, q1)):
                    for a in range(n_rf):
                        wanted = {a} if "diagonal" in keep.pairs else set()
                        if "target" in keep.pairs and target[q, a] >= 0:
                            wanted.add(int(target[q, a]))
                        if "argmax" in keep.pairs:
                            wanted.add(int(np.argmax(mi[i, a])))
                        wanted |= named.get((q, a), set())
                        for b in wanted:
                            blocks[q, a, b] = table[i, off[a] : off[a + 1], off[b] : off[b + 1]]  # copied
                for r in keep.best_into:  # the best saccade so far into r, per a
                    best = np.argmax(mi[:, :, r], axis=0)
                    for a in np.flatnonzero(mi[best, np.arange(n_rf), r] > best_mi[r]):
                        best_mi[r][a] = mi[best[a], a, r]
                        block = table[best[a], off[a] : off[a + 1], off[r] : off[r + 1]]
                        best_block[a, r] = (q0 + int(best[a]), block.copy())
                writer.write(q0, table)
                del table
                bar.update(1)
                if log is not None and ((k + 1) % max(1, spool.n_slabs // 10) == 0 or k + 1 == spool.n_slabs):
                    log.info("counted saccades %d..%d of %d (slab %d/%d)", q0, q1 - 1, len(saccades), k + 1,
                             spool.n_slabs)
        stats = statistics.close(run_id)
    except BaseException:
        statistics.discard()
        raise
    for (a, r), (q, block) in best_block.items():
        blocks.setdefault((q, a, r), block)
    counts = StreamedCounts(writer.array, n_states, blocks, record=writer.record)
    # Every saccade adds one count to each of the A^2 blocks.
    return mis, stats, counts, int(writer.record.totals.sum()) * n_rf**2
