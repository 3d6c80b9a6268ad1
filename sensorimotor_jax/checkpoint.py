"""Exploration checkpoints: counts, progress and prototypes, written atomically.

A checkpoint is ``checkpoint.npz`` in the run dir, holding the exploration
:class:`~sensorimotor_jax.exploration.Progress` (next environment and chunk, the exact
count totals as the accumulator's int32 low and high words, the uniform-view tally), the
K-means prototypes, and a fingerprint of the configuration. Resuming with another
configuration is refused.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
from pathlib import Path

import numpy as np

from sensorimotor_jax.counts import _join_words, counts_from_total
from sensorimotor_jax.exploration import Progress
from sensorimotor_jax.model_file import ModelFileError, _read_npz, atomic_savez

log = logging.getLogger(__name__)

__all__ = [
    "CHECKPOINT_NAME",
    "CheckpointMismatch",
    "CheckpointWriter",
    "fingerprint",
    "save_checkpoint",
    "load_checkpoint",
]

CHECKPOINT_NAME = "checkpoint.npz"
CHECKPOINT_VERSION = 2  # 2: counts as the accumulator's int32 words; 1: int64 totals (still read)


class CheckpointMismatch(ValueError):
    """The checkpoint in the run dir was written by a run with another configuration."""


def fingerprint(config: dict) -> str:
    """A stable hash of a JSON-serialisable configuration."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()


def save_checkpoint(run_dir: str | os.PathLike, progress: Progress, prototypes, config: dict) -> Path:
    """Write the exploration state atomically (temporary file, fsync, rename)."""
    return atomic_savez(Path(run_dir) / CHECKPOINT_NAME, _checkpoint_arrays(progress, prototypes, config))


class CheckpointWriter:
    """Writes checkpoints on a background thread, so exploration goes on meanwhile.

    :meth:`save` snapshots the state at once (the arrays written are copies), waits
    for the previous write, then starts this one; a failed write is raised by the next
    :meth:`save` or by :meth:`close`. Every checkpoint is still atomic, and each one
    is on disk before a later one starts. Use as a context manager, or call
    :meth:`close` before reading or deleting the checkpoint.
    """

    def __init__(self, run_dir: str | os.PathLike, config: dict):
        self.path = Path(run_dir) / CHECKPOINT_NAME
        self.config = config
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def save(self, progress: Progress, prototypes) -> None:
        arrays = _checkpoint_arrays(progress, prototypes, self.config)
        self.wait()
        self._thread = threading.Thread(target=self._write, args=(arrays,), name="checkpoint", daemon=True)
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


def _checkpoint_arrays(progress: Progress, prototypes, config: dict) -> dict:
    arrays = {
        "checkpoint_version": np.int64(CHECKPOINT_VERSION),
        "config_json": np.asarray(json.dumps(config, sort_keys=True, default=str)),
        "fingerprint": np.asarray(fingerprint(config)),
        "env": np.int64(progress.env),
        "chunk": np.int64(progress.chunk),
        "n_uniform": np.int64(progress.n_uniform),
        "n_views": np.int64(progress.n_views),
        "n_states": np.asarray(progress.counts.n_states, np.int64),
        # The accumulator's own int32 words (half the bytes of int64 totals): copied here,
        # so the caller may go on updating its buffers while the file is written.
        "counts_low": np.array(progress.counts.low, np.int32),
    }
    if progress.counts.high is not None:
        arrays["counts_high"] = np.array(progress.counts.high, np.int32)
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


def load_checkpoint(run_dir: str | os.PathLike, config: dict, *, backend: str = "auto"):
    """Read the checkpoint of ``run_dir`` if there is one.

    Args:
      run_dir: the run directory.
      config: the current run's configuration (must match the checkpoint's).
      backend: counts kernel for the restored :class:`~sensorimotor_jax.counts.CountsState`.

    Returns:
      ``(progress, prototypes)``, or None when there is no checkpoint.

    Raises:
      CheckpointMismatch: the checkpoint was written with another configuration.
      ModelFileError: the file is unreadable.
    """
    path = Path(run_dir) / CHECKPOINT_NAME
    if not path.exists():
        return None
    z = _read_npz(path)
    if int(z.get("checkpoint_version", -1)) not in (1, CHECKPOINT_VERSION):
        raise ModelFileError(f"{path}: unknown checkpoint version; delete it to start over.")
    if str(z["fingerprint"]) != fingerprint(config):
        changes = _diff(json.loads(str(z["config_json"])), json.loads(json.dumps(config, default=str)))
        raise CheckpointMismatch(
            f"{path} was written by a run with another configuration ({'; '.join(changes) or 'unknown change'}). "
            f"Use another hydra.run.dir, or delete the checkpoint to start over."
        )
    n_layers = sum(1 for k in z if k.startswith("prototypes_"))
    prototypes = tuple(z[f"prototypes_{l}"] for l in range(n_layers))
    if "counts" in z:  # version 1
        total = z["counts"]
    else:
        total = _join_words(z["counts_low"], z.get("counts_high"))
    counts = counts_from_total(total, tuple(int(n) for n in z["n_states"]), backend=backend)
    progress = Progress(int(z["env"]), int(z["chunk"]), counts, int(z["n_uniform"]), int(z["n_views"]))
    log.info("resuming from %s at environment %d, chunk %d", path, progress.env, progress.chunk)
    return progress, prototypes
