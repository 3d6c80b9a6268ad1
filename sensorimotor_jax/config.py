"""What a run computes (:class:`ExperimentConfig`) and how it executes (:class:`RunOptions`).

Both are frozen dataclasses; :func:`~sensorimotor_jax.run_checks.check_run` checks them,
and :func:`~sensorimotor_jax.pipeline.run` runs them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from sensorimotor_jax.environment import squares_environment
from sensorimotor_jax.retina import RetinaLayout, saccade_geometry
from sensorimotor_jax.worlds import World, as_world

__all__ = ["ExperimentConfig", "RunOptions", "DEFAULT_N_ENVIRONMENTS", "MAX_SACCADES_PER_ENVIRONMENT",
           "MAX_KMEANS_ITER", "MAX_ENVIRONMENT_PIXELS"]


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """Everything a run needs besides its key.

    layout: the retina.
    environment: the world explored (:mod:`sensorimotor_jax.worlds`): a generator
      ``key -> (H, W) uint8`` (e.g. a partial of
      :func:`~sensorimotor_jax.environment.squares_environment`), images (an (E, H, W) array
      or a list of 2-D arrays of any sizes: uint8, uint16, bool or float in [0, 1]; made an
      :class:`~sensorimotor_jax.worlds.ImageStack`), a folder's
      (:func:`~sensorimotor_jax.images.load_images`), or any world object.
    saccades: ``"layer1"`` (the paper's 8) or ``"all"`` (Q = A - 1).
    n_environments: environments explored, one after the other; for images, a seeded
      sample of that many without replacement. None (the default): every image of an
      image world, 10 of a generator.
    n_saccades: saccades per environment.
    chunk_size: saccades per jitted exploration chunk.
    kmeans_samples: sensory vectors collected for K-means (shared by all RFs).
    kmeans_max_iter, kmeans_tol: Lloyd iteration limit and tolerance.
    search_trials: visual-search trials in a fresh environment.
    search_max_saccades: saccades a search trial may make, looking again after each (1:
      the paper's one-saccade search).
    n_fixations: fixations per environment whose RF states are counted against each
      other (the "stay" block, for the map of the visual field from continuity).

    How the run executes (backend, devices, state maps) is a :class:`RunOptions`.
    """

    layout: RetinaLayout = RetinaLayout()
    environment: Callable[[Any], Any] | World | Any = squares_environment
    saccades: str = "layer1"
    n_environments: int | None = None
    n_saccades: int = 100_000
    chunk_size: int = 20_000
    kmeans_samples: int = 25_000
    kmeans_max_iter: int = 100
    kmeans_tol: float = 1e-4
    search_trials: int = 1000
    search_max_saccades: int = 1
    n_fixations: int = 10_000

    @property
    def n_motors(self) -> int:
        """Q, the number of saccades."""
        return len(saccade_geometry(self.layout, self.saccades).saccades)

    def __post_init__(self):
        if not callable(self.environment):  # images (checked here) or a world object
            object.__setattr__(self, "environment", as_world(self.environment))
        if self.n_environments is None:
            object.__setattr__(self, "n_environments", int(getattr(self.environment, "n", DEFAULT_N_ENVIRONMENTS)))
        for name in _INT_FIELDS:  # 1e5 from a config file is an integer; 2.5 is refused by check_config
            value = getattr(self, name)
            if isinstance(value, float) and value.is_integer():
                object.__setattr__(self, name, int(value))


DEFAULT_N_ENVIRONMENTS = 10  # of a generator (an image world's default is all its images)

_INT_FIELDS = ("n_environments", "n_saccades", "chunk_size", "kmeans_samples", "kmeans_max_iter", "search_trials",
               "search_max_saccades", "n_fixations")
# Saccade and view indices are int32 inside the programs, and a state-map tally must stay
# below the counting kernels' per-update bound of 2^30.
MAX_SACCADES_PER_ENVIRONMENT = (1 << 30) - 1
MAX_KMEANS_ITER = 2**31 - 1


# Pixels of all environments together: the sensor's flat gather indexes them in int32.
MAX_ENVIRONMENT_PIXELS = 2**31 - 1


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """How a run executes. None of it changes a result: counts, MI and metrics are the same
    under any of these (the tests check it).

    counts_backend: one of :func:`~sensorimotor_jax.counts.backend_names`.
    devices: local devices to split exploration and counting over (0: all of them;
      1: no sharding). Under ``jax.distributed`` this spans every host's devices.
    state_map: look the exploration's states up in a per-environment map of every
      retina position (True), sense every view (False), or whichever is cheaper (None, or
      ``"auto"``).
    counts_memory_gb: GiB the counts table may take. When the whole (Q, S, S) table
      needs more (:func:`~sensorimotor_jax.streaming.slab_memory`), the run streams:
      the exploration spools its transitions to disk and they are counted one slab of
      saccades at a time (:mod:`~sensorimotor_jax.streaming`), the counts going to a
      zarr store.
    work_dir: where a streamed run puts its spool (deleted once counted) and its counts
      store ``counts.zarr`` (kept: ``RunResult.counts`` reads it). None: a new
      temporary directory (deleted if the run fails). A streamed run locks its work dir
      (``work.lock``, :class:`~sensorimotor_jax.run_dir.RunDirLock`) for its life, and its
      result keeps a shared lock on it for as long as ``RunResult.counts`` is alive: another
      run in that dir, in this process or another, is refused with a ``RunDirBusy``
      (a ValueError) instead of overwriting a store that a live result reads. Give each
      run its own work dir, or drop the earlier result first.
    stage_peaks: measure each stage's own peak memory (``RunResult.stage_peak_rss_mib``) by
      resetting the process's high-water mark at each stage's start (Linux). Off by default:
      after a reset the kernel's mark (``getrusage``, ``VmHWM``, a parent's ``RUSAGE_CHILDREN``,
      ``/usr/bin/time``) holds only the peak since it; :func:`peak_rss_mib` keeps the whole one.
    """

    counts_backend: str = "auto"
    devices: int = 1
    state_map: bool | None = None
    counts_memory_gb: float = 1.0
    work_dir: str | None = None
    stage_peaks: bool = False

    def __post_init__(self):
        if isinstance(self.state_map, str) and self.state_map == "auto":  # as a config file says None
            object.__setattr__(self, "state_map", None)
        if isinstance(self.devices, float) and self.devices.is_integer():  # 1.0 from a config file
            object.__setattr__(self, "devices", int(self.devices))
