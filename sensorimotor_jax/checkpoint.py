"""Exploration checkpoints: counts, progress and prototypes, written atomically.

A checkpoint is ``checkpoint.npz`` in the run dir, holding the exploration
:class:`~sensorimotor_jax.exploration.Progress` (next environment and chunk, the exact
count totals, the uniform-view tally), the K-means prototypes, and a fingerprint of the
configuration and of the explored images (:data:`IMAGES_KEY`). The totals are a (Q, S, S) integer array: a
:class:`~sensorimotor_jax.counts.Counter` gives them (``total``) and takes them back
(``restore``). A streamed run's checkpoint holds instead its
:class:`~sensorimotor_jax.streaming.SpoolState` (the rows and weights spooled per slab);
its transitions are in the spool's files in the run dir. Resuming with another
configuration, or with other images (a generator's data or code changed), is refused.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
from pathlib import Path

import numpy as np

from sensorimotor_jax.exploration import Progress
from sensorimotor_jax.model_file import ModelFileError, _Members, atomic_savez
from sensorimotor_jax.npz_reader import NpzError, NpzReader
from sensorimotor_jax.retina import RetinaLayout
from sensorimotor_jax.streaming import SpoolState, is_spooled

log = logging.getLogger(__name__)

__all__ = [
    "CHECKPOINT_NAME",
    "CheckpointMismatch",
    "CheckpointWriter",
    "IMAGES_KEY",
    "fingerprint",
    "images_digest",
    "save_checkpoint",
    "load_checkpoint",
]

CHECKPOINT_NAME = "checkpoint.npz"
# 3: "counts", the totals in the narrowest of int32 / int64; 2: the accumulator's int32
# words; 1: int64 totals (all still read).
CHECKPOINT_VERSION = 3


# The fingerprint's entry for the explored images: the same configuration can give other images
# (a user's generator reads files, or its code changed), and the counts are of the old ones.
IMAGES_KEY = "explored_images_sha256"


class CheckpointMismatch(ValueError):
    """The checkpoint in the run dir was written by a run with another configuration."""


def fingerprint(config: dict) -> str:
    """A stable hash of a JSON-serialisable configuration."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()


def images_digest(images) -> str:
    """sha256 of an (E, H, W) image stack: its dtype, shape and bytes (hex)."""
    array = np.ascontiguousarray(np.asarray(images))
    h = hashlib.sha256(f"{array.dtype.str} {array.shape}".encode())
    h.update(array.tobytes())
    return h.hexdigest()


def save_checkpoint(
    run_dir: str | os.PathLike, progress: Progress, prototypes, config: dict, n_states: tuple[int, ...]
) -> Path:
    """Write the exploration state atomically (temporary file, fsync, rename).

    ``progress.counts`` is the (Q, S, S) integer totals (``Counter.total`` of the state),
    ``n_states`` the per-RF numbers of states.

    Raises:
      FileWriteError: the checkpoint could not be written; the previous one is intact.
    """
    return atomic_savez(Path(run_dir) / CHECKPOINT_NAME, _checkpoint_arrays(progress, prototypes, config, n_states))


class CheckpointWriter:
    """Writes checkpoints on a background thread, so exploration goes on meanwhile.

    :meth:`save` snapshots the state at once (the arrays written are copies), waits
    for the previous write, then starts this one; a failed write is raised by the next
    :meth:`save` or by :meth:`close`. Every checkpoint is still atomic, and each one
    is on disk before a later one starts. Use as a context manager, or call
    :meth:`close` before reading or deleting the checkpoint.
    """

    def __init__(self, run_dir: str | os.PathLike, config: dict, n_states: tuple[int, ...]):
        self.path = Path(run_dir) / CHECKPOINT_NAME
        self.config, self.n_states = config, tuple(int(n) for n in n_states)
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._buffer: np.ndarray | None = None

    def save(self, progress: Progress, prototypes) -> None:
        self.wait()  # the previous write is done with the buffer
        arrays = _checkpoint_arrays(progress, prototypes, self.config, self.n_states, buffer=self._buffer)
        self._buffer = arrays.get("counts")  # the next snapshot is copied into it (no new pages to fault in)
        # Not a daemon: an exit while a daemon thread is inside C code can abort the interpreter.
        self._thread = threading.Thread(target=self._write, args=(arrays,), name="checkpoint")
        self._thread.start()

    def _write(self, arrays: dict) -> None:
        try:
            atomic_savez(self.path, arrays)
        except BaseException as e:  # re-raised in the caller's thread
            self._error = e

    def wait(self) -> None:
        """Block until the last checkpoint is on disk; raise its error if it failed."""
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    close = wait

    def __enter__(self) -> CheckpointWriter:
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            self.wait()
        elif self._thread is not None:  # already failing: finish the write, keep the first error
            self._thread.join()


def _checkpoint_arrays(progress: Progress, prototypes, config: dict, n_states,
                       buffer: np.ndarray | None = None) -> dict:
    """The checkpoint's members; the counts copied (into ``buffer`` when it has their shape and dtype)."""
    if is_spooled(progress.counts):  # a streamed run: its transitions are in the spool's files
        return {**_common_arrays(progress, prototypes, config, n_states),
                "spool_rows": np.array(progress.counts.rows, np.int64),
                "spool_weight": np.array(progress.counts.weight, np.int64)}
    if isinstance(progress.counts, tuple):  # e.g. a CountsState
        raise ValueError(f"progress.counts must be the (Q, S, S) integer totals (Counter.total of the state); got a "
                         f"{type(progress.counts).__name__}.")
    total = np.asarray(progress.counts)
    if total.ndim != 3 or not np.issubdtype(total.dtype, np.integer) or total.shape[1] != sum(n_states):
        raise ValueError(f"progress.counts must be the (Q, S, S) integer totals (Counter.total) with S = "
                         f"sum(n_states) = {sum(n_states)}; got {total.dtype} of shape {total.shape}.")
    # Copied here, so the caller may go on counting while the file is written.
    fits = total.dtype == np.int32 or total.max(initial=0) <= np.iinfo(np.int32).max
    dtype = np.dtype(np.int32 if fits else np.int64)
    if buffer is not None and buffer.shape == total.shape and buffer.dtype == dtype:
        counts = buffer
        np.copyto(counts, total, casting="unsafe")  # exact: the values fit dtype
    else:
        counts = np.array(total, dtype)
    return {**_common_arrays(progress, prototypes, config, n_states), "counts": counts}


def _common_arrays(progress: Progress, prototypes, config: dict, n_states) -> dict:
    arrays = {
        "checkpoint_version": np.int64(CHECKPOINT_VERSION),
        "config_json": np.asarray(json.dumps(config, sort_keys=True, default=str)),
        "fingerprint": np.asarray(fingerprint(config)),
        "env": np.int64(progress.env),
        "chunk": np.int64(progress.chunk),
        "n_uniform": np.int64(progress.n_uniform),
        "n_views": np.int64(progress.n_views),
        "n_states": np.asarray(n_states, np.int64),
    }
    for layer, p in enumerate(prototypes):
        arrays[f"prototypes_{layer}"] = np.array(p)
    return arrays


def _diff(old: dict, new: dict, prefix: str = "") -> list[str]:
    keys = sorted(set(old) | set(new))
    out = []
    for k in keys:
        a, b = old.get(k, "<missing>"), new.get(k, "<missing>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += _diff(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: {a!r} -> {b!r}")
    return out


def load_checkpoint(
    run_dir: str | os.PathLike, config: dict, *, layout: RetinaLayout | None = None,
    n_motors: int | None = None, n_environments: int | None = None, n_saccades: int | None = None,
    chunk_size: int | None = None,
):
    """Read and validate the checkpoint of ``run_dir`` if there is one.

    Every member's header is checked before any large array is read, unknown members are
    refused unread, and the values must be those of a real exploration: non-negative
    counts whose A x A blocks of each saccade all sum to the same number (every saccade
    adds one count to each), ``n_views`` twice the saccades counted, ``n_uniform`` at most
    ``n_views``, finite prototypes whose shapes fit ``n_states``. The keyword arguments,
    when given, are checked too.

    Args:
      run_dir: the run directory.
      config: the current run's configuration (must match the checkpoint's).
      layout: the run's retina: ``n_states`` must be its ``rf_n_states`` and the
        prototypes of layer l must have shape (A_l, N_l, d_l).
      n_motors: the run's number of saccades Q (the counts are (Q, S, S)).
      n_environments, n_saccades, chunk_size: the run's exploration schedule (all three):
        the position must lie in it and the counts hold exactly the saccades before it.

    Returns:
      ``(progress, prototypes)`` with ``progress.counts`` the (Q, S, S) int64 totals (for
      ``Counter.restore``), or None when there is no checkpoint.

    Raises:
      CheckpointMismatch: the checkpoint was written with another configuration.
      ModelFileError: the file is unreadable or invalid; the message names the file and
        says to delete it or to use another run dir.
    """
    path = Path(run_dir) / CHECKPOINT_NAME
    if not path.exists():
        return None
    schedule = (n_environments, n_saccades, chunk_size)
    if any(v is not None for v in schedule) and any(v is None for v in schedule):
        raise ValueError("load_checkpoint: give all of n_environments, n_saccades and chunk_size, or none.")
    hint = "Delete this checkpoint to start over, or use another run dir."
    try:
        with NpzReader(path, "checkpoint") as npz:
            m = _Members(npz, path, "checkpoint")
            progress, prototypes = _read_checkpoint(m, config, layout, n_motors, schedule)
    except NpzError as e:
        raise ModelFileError(f"{path}: {str(e).rstrip('.')}. {hint}") from None
    except ModelFileError as e:
        raise ModelFileError(f"{str(e).rstrip('.')}. {hint}") from None
    except MemoryError:
        raise ModelFileError(f"{path}: out of memory while reading the checkpoint. {hint}") from None
    log.info("resuming from %s at environment %d, chunk %d", path, progress.env, progress.chunk)
    return progress, prototypes


def _check_fingerprint(m: _Members, config: dict) -> None:
    m.check("fingerprint", (), "U")
    if str(m.npz.read("fingerprint")[()]) == fingerprint(config):
        return
    try:
        m.check("config_json", (), "U")
        old = json.loads(str(m.npz.read("config_json")[()]))
    except (ValueError, RecursionError):  # ModelFileError and JSON errors are ValueErrors
        old = None
    new = json.loads(json.dumps(config, default=str))
    changes = _diff(old, new) if isinstance(old, dict) else []
    images = [c for c in changes if c.startswith(f"{IMAGES_KEY}:")]
    if images and len(images) == len(changes):
        raise CheckpointMismatch(
            f"{m.path} was written by a run that explored other images: the configuration is the same, but the "
            f"environments it gives now differ from the checkpoint's ({images[0]}), e.g. the files an environment "
            f"generator reads or its code changed, so the counts are of other images. Use another run dir, "
            f"or delete the checkpoint to start over."
        )
    raise CheckpointMismatch(
        f"{m.path} was written by a run with another configuration ({'; '.join(changes) or 'unknown change'}). "
        f"Use another run dir, or delete the checkpoint to start over."
    )


def _prototype_shapes(m: _Members, n_states: tuple[int, ...], layout: RetinaLayout | None) -> list[tuple]:
    """The prototypes' shapes, checked against the layout (or, without one, against n_states)."""
    n_layers = sum(1 for name in m.npz.names if name.startswith("prototypes_"))
    if layout is not None:
        if n_layers != layout.n_layers:
            raise m.error(f"holds prototypes of {n_layers} layers; this run's retina has {layout.n_layers}.")
        shapes = [(len(layout.rfs_of_layer[l]), layout.n_states[l], layout.layer_dim(l)) for l in range(n_layers)]
        for l, shape in enumerate(shapes):
            m.check(f"prototypes_{l}", shape, "f")
        return shapes
    shapes = []
    for l in range(n_layers):
        head = m.check(f"prototypes_{l}", None, "f")
        if len(head.shape) != 3 or min(head.shape) < 1:
            raise m.error(f"prototypes_{l} has shape {head.shape}; expected (A_l, N_l, d_l), all >= 1.")
        shapes.append(head.shape)
    a, s = len(n_states), sum(n_states)
    if shapes and (sum(p[0] for p in shapes) != a or sum(p[0] * p[1] for p in shapes) != s):
        raise m.error(f"prototypes of shapes {shapes} do not fit n_states (A = {a} RFs, S = {s} states).")
    return shapes


def _read_checkpoint(m: _Members, config: dict, layout, n_motors, schedule):
    npz = m.npz
    if "checkpoint_version" not in npz:
        raise m.error("no checkpoint_version: not a checkpoint written by this library.")
    version = m.scalar("checkpoint_version", -(2**63))
    if version not in (1, 2, CHECKPOINT_VERSION):
        raise m.error(f"unknown checkpoint version {version} (this library reads 1 to {CHECKPOINT_VERSION}).")
    _check_fingerprint(m, config)

    head = m.check("n_states", None, "i")
    if len(head.shape) != 1 or head.shape[0] < 1:
        raise m.error(f"n_states must be a list of A >= 1 ints; got shape {head.shape}.")
    n_states = tuple(int(n) for n in m.ints("n_states", None, np.int64, 1))
    if layout is not None and n_states != layout.rf_n_states:
        raise m.error(f"n_states {list(n_states)} does not match this run's retina {list(layout.rf_n_states)}.")
    if version == CHECKPOINT_VERSION and "spool_rows" in npz:
        return _read_spooled(m, n_states, layout, schedule)
    words = ("counts_low", "counts_high") if version == 2 else ("counts",)
    head = m.check(words[0], None, "i")
    s = sum(n_states)
    if len(head.shape) != 3 or head.shape[0] < 1 or head.shape[1:] != (s, s):
        raise m.error(f"{words[0]} has shape {head.shape}, expected (Q, S, S) with S = sum(n_states) = {s}.")
    q = head.shape[0]
    if n_motors is not None and q != n_motors:
        raise m.error(f"holds counts of {q} saccades; this run has {n_motors}.")
    if len(words) == 2 and words[1] in npz:
        m.check(words[1], (q, s, s), "i")
    shapes = _prototype_shapes(m, n_states, layout)
    m.only({"checkpoint_version", "config_json", "fingerprint", "env", "chunk", "n_uniform", "n_views", "n_states",
            *words, *(f"prototypes_{l}" for l in range(len(shapes)))})

    env, chunk, n_uniform, n_views = _position(m)
    if version != 2:
        total = m.ints("counts", None, np.int64, 0)
    else:
        total = m.ints("counts_low", None, np.int32, 0).astype(np.int64)
        if "counts_high" in npz:
            total += m.ints("counts_high", None, np.int32, 0).astype(np.int64) << 30
    _check_position(m, (env, chunk, n_uniform, n_views), _saccades_counted(m, total, n_states), schedule)
    prototypes = tuple(m.floats(f"prototypes_{l}", None) for l in range(len(shapes)))
    return Progress(env, chunk, total, n_uniform, n_views), prototypes


def _read_spooled(m: _Members, n_states, layout, schedule):
    """A streamed run's checkpoint: the spool's rows and weights per slab (its transitions are in the files)."""
    head = m.check("spool_rows", None, "i")
    if len(head.shape) != 1 or head.shape[0] < 1:
        raise m.error(f"spool_rows must be a list of slabs' row counts; got shape {head.shape}.")
    m.check("spool_weight", head.shape, "i")
    shapes = _prototype_shapes(m, n_states, layout)
    m.only({"checkpoint_version", "config_json", "fingerprint", "env", "chunk", "n_uniform", "n_views", "n_states",
            "spool_rows", "spool_weight", *(f"prototypes_{l}" for l in range(len(shapes)))})
    rows, weight = m.ints("spool_rows", None, np.int64, 0), m.ints("spool_weight", None, np.int64, 0)
    if (weight < rows).any():  # every spooled row has a weight of at least 1
        raise m.error("spool_weight is below spool_rows for a slab: every spooled transition weighs at least 1.")
    position = _position(m)
    _check_position(m, position, int(weight.sum()), schedule)
    prototypes = tuple(m.floats(f"prototypes_{l}", None) for l in range(len(shapes)))
    return Progress(position[0], position[1], SpoolState(rows, weight), *position[2:]), prototypes


def _position(m: _Members) -> tuple[int, int, int, int]:
    return tuple(m.scalar(k) for k in ("env", "chunk", "n_uniform", "n_views"))


def _check_position(m: _Members, position, n_seen: int, schedule) -> None:
    """The position and the uniform-view tally fit ``n_seen`` counted saccades (and the schedule)."""
    env, chunk, n_uniform, n_views = position
    if n_views != 2 * n_seen or n_uniform > n_views:
        raise m.error(f"n_views = {n_views} and n_uniform = {n_uniform} do not fit counts of {n_seen} saccades "
                      f"(n_views must be 2 x {n_seen}, n_uniform at most n_views).")
    if schedule[0] is not None:
        n_env, n_sac, size = (int(v) for v in schedule)
        n_chunks = -(-n_sac // size)
        if not (env < n_env and chunk < n_chunks or env == n_env and chunk == 0):
            raise m.error(f"position (environment {env}, chunk {chunk}) is outside this run's {n_env} environments "
                          f"of {n_chunks} chunks.")
        if n_seen != env * n_sac + chunk * size:
            raise m.error(f"counts of {n_seen} saccades, but {env * n_sac + chunk * size} come before environment "
                          f"{env}, chunk {chunk} in this run.")


def _saccades_counted(m: _Members, total: np.ndarray, n_states: tuple[int, ...]) -> int:
    """The saccades in (Q, S, S) totals: each adds one count to every A x A block of its q."""
    a = len(n_states)
    if total.size and int(total.max()) > (2**62) // max(n_states) ** 2:  # block sums could overflow int64
        raise m.error(f"counts hold {int(total.max())}, more than any exploration counts.")
    off = np.concatenate([[0], np.cumsum(n_states)[:-1]])
    blocks = np.add.reduceat(np.add.reduceat(total, off, axis=2), off, axis=1)  # (Q, A, A); rows first: faster
    bad = blocks != blocks[:, :1, :1]
    if bad.any():
        qq, aa, bb = (int(v) for v in np.argwhere(bad)[0])
        raise m.error(f"counts are inconsistent: block (q={qq}, a={aa}, b={bb}) sums to {int(blocks[qq, aa, bb])} but "
                      f"block (q={qq}, a=0, b=0) to {int(blocks[qq, 0, 0])} (each saccade adds one count to every "
                      f"block of A = {a} RFs).")
    return int(blocks[:, 0, 0].sum())
