"""A whole experiment as one function: ``run(config, key) -> RunResult``.

Stages: sensor and environments, K-means prototypes, exploration and counts, mutual
information, visual search in a fresh environment, metrics. A run touches the disk only
when it streams its counts (its spool and ``counts.zarr`` go to ``RunOptions.work_dir``);
the Hydra app (:mod:`sensorimotor_jax.app`) saves and plots the result.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import shutil
import tempfile
import threading
import time
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sensorimotor_jax import _checks, visual_field
from sensorimotor_jax._checks import is_integer
from sensorimotor_jax.counts import BACKENDS, Counter, backend_names, counter
from sensorimotor_jax.counts_store import check_store_destination
from sensorimotor_jax.distributed import device_mesh
from sensorimotor_jax.environment import squares_environment
from sensorimotor_jax.exploration import (
    Progress,
    explore,
    fixation_states,
    sample_views,
    use_state_map,
)
from sensorimotor_jax.features import KEPT_BLOCKS as FEATURE_BLOCKS
from sensorimotor_jax.features import feature_groups, feature_matches
from sensorimotor_jax.information import normalized_mutual_information
from sensorimotor_jax.kmeans import fit_prototypes
from sensorimotor_jax.metrics import coupling_metrics, exploration_metrics, run_metrics
from sensorimotor_jax.program_cache import stage
from sensorimotor_jax.retina import SACCADE_SETS, RetinaLayout, coupled_targets, position_bounds, saccade_geometry
from sensorimotor_jax.run_dir import RunDirLock
from sensorimotor_jax.search import SearchTrials, run_search, search_policy
from sensorimotor_jax.search import kept_blocks as search_blocks
from sensorimotor_jax.sensor import Sensor, init_sensor, readout_tables
from sensorimotor_jax.statistics import BlockStatistics, block_statistics
from sensorimotor_jax.streaming import (
    Spool,
    blocks_fit_in_memory,
    choose_slab_size,
    is_spooled,
    narrow_counts,
    reduce_slabs,
    slab_memory,
)
from sensorimotor_jax.worlds import Environments, ImageStack, Sizes, World, as_world

log = logging.getLogger(__name__)

__all__ = [
    "Checked", "ExperimentConfig", "Information", "Keys", "RunOptions", "RunResult", "Setup", "Warmup", "run", "warmup",
    "check_run", "check_config", "check_options", "set_up", "stage_keys", "host_seed",
    "check_distinct_samples", "check_views", "estimate_memory", "estimate_stage_memory", "memory_budget",
    "explored_images", "explored_environments", "peak_rss_mib", "peak_rss_since_reset_mib",
    "reset_peak_rss", "release_free_memory",
]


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


class RunResult(NamedTuple):
    """What a run learned and measured.

    config: the :class:`ExperimentConfig`.
    saccades: (Q, 2) content displacements.
    sensor: the :class:`~sensorimotor_jax.sensor.Sensor`.
    prototypes: per layer, (A_l, N_l, d_l) K-means centres.
    counts: (Q, S, S) int64 transition counts; for a streamed run a lazy
      :class:`~sensorimotor_jax.streaming.StreamedCounts` of its store (``np.asarray`` reads it whole).
    mutual_information: (Q, A, A) float32.
    search: the :class:`~sensorimotor_jax.search.SearchTrials`.
    metrics: scalar metrics (see README).
    timings: seconds per stage (they do not overlap), and ``warmup_<job>`` for the
      programs a :func:`warmup` prepared meanwhile.
    envs: the :class:`~sensorimotor_jax.worlds.Environments` explored (``envs.image(e)``: an
      environment's image; for noise fields, its top-left corner).
    options: the :class:`RunOptions` it ran under.
    statistics: :func:`~sensorimotor_jax.block_statistics` of the counts ((Q, A, A) fields); for
      a streamed run, the zarr arrays of ``statistics.zarr`` beside its counts store
      (:mod:`~sensorimotor_jax.statistics_store`; ``field[q0:q1]`` reads those saccades).
    coupling_graph: the (q, a, b) found coupled (Benjamini-Yekutieli at 0.01), as [q, a, b] lists.
    grounding: what the model knows beyond the MI: ``feature_matches``
      (:class:`~sensorimotor_jax.features.FeatureMatches`), ``feature_groups``, and
      ``stay_counts``, the (S, S) joint counts of every pair of RFs' states at the same
      instant over ``n_fixations`` fixations of each environment, and the two maps of the
      visual field, ``structure_map`` and ``continuity_map`` (see
      :mod:`~sensorimotor_jax.visual_field`).
    peak_rss_mib: per stage, the process's peak resident memory (MiB) up to the stage's end:
      the stage where it grows is where the run's peak was.
    stage_peak_rss_mib: with ``RunOptions.stage_peaks``, per stage, the process's peak resident
      memory (MiB) during that stage alone (its high-water mark reset at the stage's start,
      :func:`reset_peak_rss`; off Linux, the peak so far), what :func:`estimate_stage_memory`
      predicts above the run's start; else None.
    """

    config: ExperimentConfig
    saccades: np.ndarray
    sensor: Sensor
    prototypes: tuple[np.ndarray, ...]
    counts: np.ndarray
    mutual_information: np.ndarray
    search: SearchTrials
    metrics: dict
    timings: dict
    envs: np.ndarray
    options: RunOptions = None
    statistics: BlockStatistics = None
    coupling_graph: list = None
    grounding: dict = None
    peak_rss_mib: dict = None
    stage_peak_rss_mib: dict = None


DEFAULT_N_ENVIRONMENTS = 10  # of a generator (an image world's default is all its images)

_INT_FIELDS = ("n_environments", "n_saccades", "chunk_size", "kmeans_samples", "kmeans_max_iter", "search_trials",
               "search_max_saccades", "n_fixations")
# Saccade and view indices are int32 inside the programs, and a state-map tally must stay
# below the counting kernels' per-update bound of 2^30.
MAX_SACCADES_PER_ENVIRONMENT = (1 << 30) - 1
MAX_KMEANS_ITER = 2**31 - 1


def memory_budget() -> int:
    """Bytes a run may use: the device's memory limit off the CPU, else the host's RAM (or
    the cgroup limit, when lower)."""
    return _checks.memory_budget()


def table_rows(config: ExperimentConfig, options: RunOptions | None = None) -> int:
    """Saccades per counts table: all Q, or a slab of them when the table would take more
    than ``options.counts_memory_gb`` (the run then streams; :mod:`~sensorimotor_jax.streaming`)."""
    options = RunOptions() if options is None else options
    q = len(saccade_geometry(config.layout, config.saccades).saccades)
    return choose_slab_size(q, config.layout.total_states, int(options.counts_memory_gb * 2**30))


def estimate_memory(config: ExperimentConfig, env_shape: tuple[int, int] | None = None,
                    options: RunOptions | None = None) -> dict[str, int]:
    """An upper estimate of a run's largest allocations, in bytes, by the parameter that sets each.

    Calibrated on XLA's memory analysis of the programs (per sensed view at most
    4 (d + K) bytes, with d the sensory dimension and K the prototypes of all RFs).

    Args:
      config: the run.
      env_shape: (H, W) of one environment (default: traced from ``config.environment``).
      options: how it runs (the counts' memory allowance; default :class:`RunOptions`).

    Returns:
      ``{parameter: bytes}`` for the environments (and the squares generator's arrays),
      the counts table, one exploration chunk, the state maps (two live at a time), the
      K-means samples, the search trials and their per-saccade record.
    """
    lay = config.layout
    world = as_world(config.environment)
    if env_shape is None:
        env_shape = tuple(int(v) for v in world.sizes(config.n_environments).images.max(axis=0))
    h, w = (int(n) for n in env_shape[:2])
    in_memory = getattr(world, "in_memory", True)  # a lazy folder holds one image at a time
    q = len(saccade_geometry(lay, config.saccades).saccades)
    s = lay.total_states
    dims = sum(len(rfs) * lay.layer_dim(l) for l, rfs in enumerate(lay.rfs_of_layer))
    view = 4 * (dims + s)
    n_dev = 1 if options is None or not is_integer(options.devices) or options.devices < 0 else \
        options.devices or jax.device_count()
    chunk = min(int(config.chunk_size), -(-int(config.n_saccades) // n_dev) * n_dev)  # as exploration.schedule
    rows = table_rows(config, options)  # below Q: the blocks the analyses read are kept too
    trials, k = int(config.search_trials), int(config.search_max_saccades)
    return {
        "ExperimentConfig.n_environments": (2 * int(config.n_environments) if in_memory else 4) * h * w,
        "the environment's n_squares": _generator_memory(config.environment, int(config.n_environments), h, w),
        "ExperimentConfig.layout / saccades (the counts table, or its slab: RunOptions.counts_memory_gb)":
            slab_memory(rows, s) + (8 * q * s * max(lay.rf_n_states) * 3 if rows < q else 0),
        "ExperimentConfig.chunk_size": 2 * chunk * view,
        "RunOptions.state_map": 0 if not getattr(world, "state_maps", True) else
            8 * max(h - lay.size_px + 1, 0) * max(w - lay.size_px + 1, 0) * lay.n_rf,
        "ExperimentConfig.kmeans_samples": 3 * int(config.kmeans_samples) * view,
        "ExperimentConfig.n_fixations": 2 * int(config.n_fixations) * view,
        "ExperimentConfig.search_trials": 4 * trials * view,
        # (n_trials, K) int32 saccade record: the loop's, the output, its host copy, and the
        # metrics' (K, n_trials) bool masks; two K-long lists of floats in the results.
        "ExperimentConfig.search_max_saccades": 16 * trials * k + 128 * k,
    }


# Calibrated: the bytes per byte of sensed view (4 (d + S), as in estimate_memory) that a stage's
# sensing program holds at its peak, and the counting's bytes per cell of a slab: the slopes of
# the stages' measured peaks (stage_peak_rss_mib, MALLOC_MMAP_THRESHOLD_=65536) between two streamed
# 7x7 runs with every saccade (10k and 30k K-means samples, chunks of 10k and 20k, 500 and 5000
# trials, 5k and 15k fixations, slabs of 2 and 4 saccades).
# The sensing driver's ("sensed") is the rest above its arrays, fitted to one run (7x7, chunks of 15k).
_VIEW_FACTOR = {"state_map": 0.56, "sensed": 0.017, "search": 0.82, "fixations": 0.82}
# Per slab cell: the counter's int32 low words (its high words stay unwritten), the int32 copy that
# count_slabs yields, the store writer's copy of the last slab in flight, the MI and statistics
# programs' temporaries: 28 measured (streaming.BYTES_PER_CELL, 32, bounds it).
_SLAB_BYTES_PER_CELL = 28


def estimate_stage_memory(config: ExperimentConfig, env_shape: tuple[int, int] | None = None,
                          options: RunOptions | None = None) -> dict[str, int]:
    """A prediction of each stage's peak resident memory, in bytes ABOVE the process's resident
    memory when the run starts (its programs already compiled: compiling is not counted), by
    stage name as in ``RunResult.timings`` and ``RunResult.stage_peak_rss_mib``.

    Every term comes from the shapes: A RFs, Q saccades, S states, the sensory dimension d
    (a sensed view costs ``4 (d + S)`` bytes, as in :func:`estimate_memory`), the slab's rows
    (:func:`table_rows`), the chunk, the K-means samples, the trials, the fixations and the
    environments' size. What a stage keeps for the later ones (the (Q, A, A) float32 NMI and,
    streamed, the kept int32 blocks; for one table, the int64 counts and the nine (Q, A, A)
    statistics fields) is counted in every stage from the one that makes it. The sensing
    programs' bytes per view and the counting's bytes per slab cell are calibrated
    (``_VIEW_FACTOR``, ``_SLAB_BYTES_PER_CELL``); the rest is counted array by array. Unlike
    :func:`estimate_memory` (an upper bound of the largest allocations, to refuse a run that
    cannot fit), this is a prediction: tests/test_stage_memory.py checks it within 25% of the
    measured peaks of a streamed run and of one table (with state maps; the sensing driver's
    views are fitted to one run).

    Args:
      config, env_shape, options: as :func:`estimate_memory` (one device).

    Returns:
      ``{stage: bytes}`` for ``environments``, ``kmeans``, ``exploration``, ``information``,
      ``search`` and ``grounding``.
    """
    lay = config.layout
    options = RunOptions() if options is None else options
    world = as_world(config.environment)
    if env_shape is None:
        env_shape = tuple(int(v) for v in world.sizes(config.n_environments).images.max(axis=0))
    h, w = (int(n) for n in env_shape[:2])
    n_env, n_rf = int(config.n_environments), lay.n_rf
    saccades = saccade_geometry(lay, config.saccades).saccades
    q, s = len(saccades), lay.total_states
    n_states = np.asarray(lay.rf_n_states, np.int64)
    layers = range(lay.n_layers)
    a_l = [len(lay.rfs_of_layer[layer]) for layer in layers]
    d_l = [lay.layer_dim(layer) for layer in layers]
    dims = sum(a * d for a, d in zip(a_l, d_l))
    view = 4 * (dims + s)
    chunk = min(int(config.chunk_size), int(config.n_saccades))
    rows = table_rows(config, options)

    environments = (n_env if getattr(world, "in_memory", True) else 2) * h * w + \
        _generator_memory(config.environment, n_env, h, w)
    # K-means: the float32 samples; beside them, while K-means computes (one RF at a time: its
    # samples' and distances' float32 temporaries), the samples check's float64 copy of a layer
    # with its (A_l, n) float64 projection and sorted copy (check_distinct_samples).
    n = int(config.kmeans_samples)
    kmeans = n * (4 * dims + max(8 * a * d + 16 * a for a, d in zip(a_l, d_l))
                  + 4 * max(d + k for d, k in zip(d_l, lay.n_states)))
    # Exploration with state maps: a block of sensed views (the map's positions in equal blocks
    # of at most chunk_size), the (ph, pw, A) int32 map and its int16 copy, the previous
    # environment's map, the (Q, ph, pw) int32 histogram, and its distinct (saccade, position)
    # pairs' int16 states and spool records. Sensing: two chunks in flight (one counted, one
    # computing), each its (T, A) int32 pre and post states; the spool's reordered int32 copies,
    # records and int64 indices; and the programs' views.
    ph, pw = max(h - lay.size_px + 1, 0), max(w - lay.size_px + 1, 0)
    mapped = options.state_map if options.state_map is not None else \
        getattr(world, "state_maps", True) and use_state_map(int(config.n_saccades), (h, w), lay)
    if mapped:
        n_pos = ph * pw
        block = -(-n_pos // -(-n_pos // chunk)) if n_pos else 0
        pairs = min(int(config.n_saccades), q * n_pos)
        exploration = _VIEW_FACTOR["state_map"] * block * view + (4 + 2 + 2) * n_pos * n_rf + 4 * q * n_pos + \
            pairs * (2 * 2 * n_rf + 4 * 8 + 2 * n_rf + 8)
    else:
        exploration = _VIEW_FACTOR["sensed"] * 2 * 2 * chunk * view + chunk * (16 * n_rf + 8 * n_rf) + \
            chunk * (2 * n_rf + 8 + 6 * 8)
    # What the information stage keeps: the (Q, A, A) float32 NMI and, streamed, per (q, a) the
    # int32 (a, a), (a, target) and (a, argmax-MI) blocks (unless they go to a file): the argmax
    # taken as the target where the content stays on the retina, else as an RF of the mean
    # number of states.
    mi = 4 * q * n_rf**2
    if rows < q:
        target = coupled_targets(lay, saccades)
        on = (target >= 0) & (target != np.arange(n_rf))
        partner = np.where(on, n_states[np.maximum(target, 0)], n_states.mean())
        in_memory = blocks_fit_in_memory(n_states, q, rows, int(options.counts_memory_gb * 2**30))
        kept = mi + 4 * (q * np.sum(n_states**2) + np.sum(n_states * partner)) * in_memory
        information = kept + _SLAB_BYTES_PER_CELL * rows * s**2
        search_table = 0
    else:
        # One table: the counter's int32 low words from the exploration on (its high words stay
        # unwritten); kept, the int64 total and the nine (Q, A, A) statistics fields; at the
        # information's peak the table's 32 bytes a cell (streaming.BYTES_PER_CELL: 32.4 measured)
        # of which the int64 total is kept; in the search, an int32 copy of the table (measured).
        exploration += 4 * q * s**2
        kept = mi + 9 * 4 * q * n_rf**2 + 8 * q * s**2
        information = kept + slab_memory(q, s) - 8 * q * s**2
        search_table = 4 * q * s**2
    search = kept + search_table + _VIEW_FACTOR["search"] * int(config.search_trials) * view
    # Grounding: the fixations' sensed views, the stay counter's int32 low words and int64 total.
    grounding = kept + _VIEW_FACTOR["fixations"] * int(config.n_fixations) * view + 12 * s**2
    stages = {"environments": environments, "kmeans": kmeans, "exploration": exploration,
              "information": information, "search": search, "grounding": grounding}
    return {k: int(v) for k, v in stages.items()}


def _generator_memory(environment, n_environments: int, h: int, w: int) -> int:
    """Bytes the squares generator's arrays take for ``n_environments`` images at once (0
    for other worlds): (n_squares, H) masks and, with a texture, (n_squares, H, W)
    coverage (XLA's memory analysis: about 9 and 1 bytes per cell)."""
    keywords = {}
    while isinstance(environment, functools.partial):  # partials of partials too
        keywords = {**environment.keywords, **keywords}
        environment = environment.func
    if environment is not squares_environment:
        return 0
    n = keywords.get("n_squares", 24)
    if not is_integer(n) or n < 0:
        return 0  # refused by the generator
    textured = keywords.get("texture", "none") != "none"
    return n_environments * int(n) * (16 * (h + w) + (2 * h * w if textured else 0))


def check_config(config: ExperimentConfig, options: RunOptions | None = None) -> None:
    """Fail fast, before any heavy work, on a configuration that cannot run.

    Refuses non-integer sizes, values out of range, and runs whose estimated memory
    (:func:`estimate_memory`) exceeds :func:`memory_budget`.

    Raises:
      ValueError: with one line saying what to change.
    """
    if config.saccades not in SACCADE_SETS:
        raise ValueError(f"ExperimentConfig.saccades must be one of {SACCADE_SETS}; got {config.saccades!r}.")
    for name in _INT_FIELDS:
        key, value = f"ExperimentConfig.{name}", getattr(config, name)
        if not is_integer(value):
            raise ValueError(f"{key} must be an integer; got {value!r}.")
        if value < 1:
            raise ValueError(f"{key} must be >= 1; got {value}.")
    if config.kmeans_max_iter > MAX_KMEANS_ITER:
        raise ValueError(f"ExperimentConfig.kmeans_max_iter = {config.kmeans_max_iter} is past {MAX_KMEANS_ITER}, what "
                         f"the int32 iteration counter of K-means holds; K-means stops at ExperimentConfig.kmeans_tol "
                         f"long before.")
    if config.n_saccades > MAX_SACCADES_PER_ENVIRONMENT:
        raise ValueError(
            f"ExperimentConfig.n_saccades = {config.n_saccades} is past the {MAX_SACCADES_PER_ENVIRONMENT} "
            f"saccades one environment can hold; spread them over more environments (ExperimentConfig.n_environments)."
        )
    if not (isinstance(config.kmeans_tol, int | float) and np.isfinite(config.kmeans_tol) and config.kmeans_tol >= 0):
        raise ValueError(f"ExperimentConfig.kmeans_tol must be a finite number >= 0; got {config.kmeans_tol!r}.")
    if config.kmeans_samples < max(config.layout.n_states):
        raise ValueError(
            f"ExperimentConfig.kmeans_samples = {config.kmeans_samples} is fewer than the "
            f"{max(config.layout.n_states)} states "
            f"of the largest RF: K-means needs at least as many samples as states."
        )
    world = as_world(config.environment)
    n_total = getattr(world, "n", None)
    if n_total is not None and config.n_environments > n_total:
        raise ValueError(f"ExperimentConfig.n_environments = {config.n_environments}, but the world has "
                         f"{n_total} images: "
                         f"use at most {n_total} (each image is one environment; None takes them all).")
    sizes = world.sizes(config.n_environments)
    margin = saccade_geometry(config.layout, config.saccades).margin
    position_bounds(sizes.extents, config.layout, margin, sizes.names)
    _check_sizes(config, sizes, position_bounds(sizes.images, config.layout, margin, sizes.names) - margin + 1)
    if not getattr(world, "state_maps", True) and options is not None and options.state_map:
        n_pos = float(np.prod(sizes.extents[0] - config.layout.size_px + 1))
        raise ValueError(f"the {getattr(world, 'name', 'world')} environments have {n_pos:.3g} retina positions each, "
                         f"too many for a state map: use RunOptions.state_map=None or False.")
    need = estimate_memory(config, tuple(int(v) for v in sizes.images.max(axis=0)), options)
    budget = memory_budget()
    if sum(need.values()) > budget:
        key, top = max(need.items(), key=lambda kv: kv[1])
        raise ValueError(
            f"this run needs about {sum(need.values()) / 2**30:.3g} GiB, more than the {budget / 2**30:.3g} GiB "
            f"here; most of it ({top / 2**30:.3g} GiB) is set by {key}: lower it."
        )


# Pixels of all environments together: the sensor's flat gather indexes them in int32.
MAX_ENVIRONMENT_PIXELS = 2**31 - 1


def _check_sizes(config: ExperimentConfig, sizes: Sizes, positions: np.ndarray) -> None:
    """The bounds that do not depend on the memory: an image's pixels, the search's saccades,
    and the states an RF can take in the views K-means samples from (``positions``: (K, 2)
    the rows and columns of retina positions in each image)."""
    lay, n_env = config.layout, int(config.n_environments)
    h, w = (int(v) for v in sizes.images.max(axis=0))
    if h * w > MAX_ENVIRONMENT_PIXELS:
        raise ValueError(
            f"an image of {h}x{w} px holds {h * w:.3g} pixels, past the {MAX_ENVIRONMENT_PIXELS} that int32 "
            f"indices address: use smaller images."
        )
    n_search = int(np.prod(sizes.images - lay.size_px + 1, axis=1).min())
    if config.search_max_saccades > n_search:
        side = "x".join(str(int(v)) for v in sizes.images[np.argmin(np.prod(sizes.images, axis=1))])
        raise ValueError(
            f"ExperimentConfig.search_max_saccades = {config.search_max_saccades} is past the {n_search} "
            f"retina positions of a "
            f"{side} px environment: a trial's path is deterministic, so by then it has visited every "
            f"position it ever will, and more saccades change nothing; use at most {n_search}."
        )
    per_image = np.prod(positions, axis=1)
    # the fewest views a sample of n_env images can have (one row: n_env of that size)
    n_views = int(np.sort(per_image)[:n_env].sum()) + max(n_env - len(per_image), 0) * int(per_image.min())
    n_positions = int(per_image.min())
    for layer, k in enumerate(lay.n_states):
        d = lay.layer_dim(layer)
        distinct = min(n_views, 256 ** min(d, 8))  # (environment, position) pairs; 8-bit patterns
        if k > distinct:
            why = (f"the {n_env} environments allow only {n_env} x {n_positions} retina positions"
                   if distinct == n_views else f"{d} pixels of 8 bits show at most {distinct} patterns")
            raise ValueError(
                f"RetinaLayout.n_states[{layer}] = {k}, but an RF of layer {layer} can see at most {distinct} distinct "
                f"sensory vectors ({why}): lower RetinaLayout.n_states[{layer}], or use more or larger environments "
                f"(ExperimentConfig.n_environments, or the environment's size)."
            )


def check_distinct_samples(samples, layout: RetinaLayout, n_positions: int | None = None) -> None:
    """Refuse K-means when an RF saw fewer distinct sensory vectors than it has states.

    Args:
      samples: per layer, (A_l, n, d_l) sensory vectors.
      layout: the retina.
      n_positions: distinct retina positions the environment allows (for the message).

    Raises:
      ValueError: naming the first such RF (paper numbering) and what to change.
    """
    rng = np.random.default_rng(0)
    for layer, x in enumerate(samples):
        k = layout.n_states[layer]
        x = np.asarray(x, np.float64)
        # Distinct rows via a random projection (collisions have probability ~0), confirmed exactly if low.
        h = np.sort(x @ rng.standard_normal(x.shape[-1]), axis=1)
        n_hashed = 1 + np.count_nonzero(np.diff(h, axis=1), axis=1)
        for pos in np.flatnonzero(n_hashed < k):
            n_distinct = len(np.unique(x[pos], axis=0))
            if n_distinct < k:
                rf = layout.rfs_of_layer[layer][pos]
                where = f" (the environment allows only {n_positions} retina positions)" if n_positions else ""
                raise ValueError(
                    f"RF {layout.paper_number(rf)} (layer {layer}) saw only {n_distinct} distinct sensory vectors in "
                    f"{x.shape[1]} samples{where}, fewer than its {k} states: lower "
                    f"RetinaLayout.n_states[{layer}], raise "
                    f"ExperimentConfig.kmeans_samples, or use a larger or richer environment."
                )


def _check_distinct_views(layout: RetinaLayout, envs: Environments, readout, lo: int, his: np.ndarray) -> None:
    """Refuse, before K-means samples, an RF that sees fewer distinct pixel patterns at
    every retina position of every environment (``[lo, his[e, 0]] x [lo, his[e, 1]]``) than it
    has states (so would any sample of them; the sensor maps distinct patterns to distinct
    vectors).

    Costs (E, P, d) bytes per RF: for runs whose positions are few (see :func:`run`).

    Raises:
      ValueError: naming the first such RF (paper numbering) and what to change.
    """
    grids = [np.stack(np.meshgrid(np.arange(lo, hr + 1), np.arange(lo, hc + 1), indexing="ij"), -1).reshape(-1, 2)
             for hr, hc in his]
    for layer, (rows, cols) in enumerate(zip(readout.rows, readout.cols)):
        k = layout.n_states[layer]
        rows, cols = np.asarray(rows), np.asarray(cols)
        for i in range(rows.shape[0]):
            pix = np.concatenate([np.asarray(envs.image(e))[pos[:, :1] + rows[i], pos[:, 1:] + cols[i]]
                                  for e, pos in enumerate(grids)]).reshape(-1, rows.shape[1])
            pix = np.ascontiguousarray(pix)
            n = len(np.unique(pix.view(np.dtype((np.void, pix.shape[1])))))
            if n < k:
                rf = layout.rfs_of_layer[layer][i]
                raise ValueError(
                    f"RF {layout.paper_number(rf)} (layer {layer}) sees only {n} distinct sensory vectors at the "
                    f"{len(grids[0])} retina positions of each of the {envs.n} environments, fewer than its {k} "
                    f"states: lower RetinaLayout.n_states[{layer}], or use a larger or richer environment."
                )


def check_views(config: ExperimentConfig, envs: Environments | np.ndarray) -> None:
    """Refuse a run whose RFs cannot see as many distinct views as they have states, when
    that can be known before K-means: when the environments' retina positions are no more
    than ``config.kmeans_samples`` (otherwise the samples are checked, by
    :func:`check_distinct_samples`). :func:`run` calls it; the app calls it before it
    starts the warm-up, so that the error does not wait for a compile.

    Args:
      config: the run.
      envs: the :class:`~sensorimotor_jax.worlds.Environments` it explores
        (:func:`explored_environments`), or their (E, H, W) images.

    Raises:
      ValueError: naming the first such RF (paper numbering) and what to change.
    """
    layout = config.layout
    if not hasattr(envs, "image"):  # an (E, H, W) array
        envs = ImageStack(np.asarray(envs))
    margin = saccade_geometry(layout, config.saccades).margin
    his = position_bounds(envs.shapes, layout, margin, envs.names)
    if int(np.prod(his - margin + 1, axis=1).sum()) > config.kmeans_samples:
        return
    # Which pixels each RF reads; their order (the sensor's permutation) does not change the count.
    readout = _readout_tables(_init_sensor(jax.random.key(0), layout=layout), layout=layout)
    _check_distinct_views(layout, envs, readout, margin, his)


# The driver decides where jit goes: one program per stage instead of op-by-op dispatch.
_init_sensor = stage(init_sensor, static_argnames=("layout",))
_readout_tables = stage(readout_tables, static_argnames=("layout",))
_fit = stage(fit_prototypes, static_argnames=("layout", "max_iter"))
_mutual_information = stage(normalized_mutual_information, static_argnames=("n_states",))
_block_statistics = stage(block_statistics, static_argnames=("n_states",))
_run_search = run_search  # staged where it is defined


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


class Checked(NamedTuple):
    """Proof that :func:`check_run` accepted ``config`` under ``options``, on ``n_devices`` devices."""

    config: ExperimentConfig
    options: RunOptions
    n_devices: int


def check_run(config: ExperimentConfig, options: RunOptions | None = None) -> Checked:
    """:func:`check_options` and :func:`check_config`, once: pass the result to :func:`run`.

    Raises:
      ValueError: with one line saying what to change.
    """
    options = RunOptions() if options is None else options
    n_devices = check_options(options)
    check_config(config, options)
    return Checked(config, options, n_devices)


def check_options(options: RunOptions) -> int:
    """Refuse options that cannot run here; return the number of devices they use.

    Raises:
      ValueError: with one line saying what to change.
    """
    if options.counts_backend not in backend_names():
        raise ValueError(f"RunOptions.counts_backend must be one of {backend_names()}; got {options.counts_backend!r}.")
    if not is_integer(options.devices) or options.devices < 0:
        raise ValueError(f"RunOptions.devices must be an integer >= 0; got {options.devices!r}.")
    if options.state_map not in (None, True, False):
        raise ValueError(f"RunOptions.state_map must be None, True or False; got {options.state_map!r}.")
    if not isinstance(options.stage_peaks, bool | np.bool_):
        raise ValueError(f"RunOptions.stage_peaks must be True or False; got {options.stage_peaks!r}.")
    gb = options.counts_memory_gb
    if isinstance(gb, bool) or not isinstance(gb, int | float) or not np.isfinite(gb) or gb <= 0:
        raise ValueError(f"RunOptions.counts_memory_gb must be a number of GiB > 0; got {gb!r}.")
    n_dev = len(jax.devices()) if options.devices == 0 else options.devices
    if not 1 <= n_dev <= len(jax.devices()):
        raise ValueError(f"RunOptions.devices = {options.devices}, but {len(jax.devices())} devices are available.")
    kind = None if options.counts_backend == "auto" else BACKENDS[options.counts_backend]
    if n_dev > 1 and kind is not None and not kind.shardable:
        where = "counts on the host and " if kind.host_only else ""
        raise ValueError(f"RunOptions.counts_backend={kind.name!r} {where}cannot be sharded over devices; use "
                         f"'auto'.")
    return n_dev


class Warmup:
    """Programs being compiled (or loaded) ahead of their stages, on one background thread.

    XLA releases the GIL while it compiles or deserialises an executable, so the stages
    before them go on meanwhile; a stage whose program is still being prepared waits for
    it instead of compiling it twice. The thread is not a daemon: an exit while XLA
    compiles on a daemon thread can abort the interpreter.
    """

    def __init__(self, jobs: list[tuple[str, Callable[[], Any]]]):
        self.seconds: dict[str, float] = {}
        self._thread = threading.Thread(target=self._work, args=(jobs,), name="warmup")
        self._thread.start()

    def _work(self, jobs) -> None:
        for name, job in jobs:
            t0 = time.perf_counter()
            try:
                job()
            except Exception as e:  # left to the real call, which raises it properly
                log.debug("warming up %s failed (%s); its stage compiles it", name, e)
            self.seconds[name] = time.perf_counter() - t0

    def join(self) -> dict[str, float]:
        """Wait for the thread; seconds each job took (they overlapped the stages)."""
        self._thread.join()
        return dict(self.seconds)


def warmup(config: ExperimentConfig, options: RunOptions = RunOptions(), *, fit_prototypes: bool = True) -> Warmup:
    """Start preparing a run's slow programs in the background; pass the result to :func:`run`.

    Prepares K-means (the largest program; not when ``fit_prototypes`` is False, e.g.
    when prototypes come from a checkpoint), loads the numba counting kernel when the run
    may count with it, and prepares the information stage's programs.

    Returns:
      A :class:`Warmup`; :func:`run` joins it at its end and reports its times.
    """
    layout = config.layout
    jobs = []
    if fit_prototypes:
        k_kmeans = stage_keys(jax.random.key(0)).kmeans  # only its shape and dtype matter here
        samples = tuple(jax.ShapeDtypeStruct((len(rfs), config.kmeans_samples, layout.layer_dim(layer)), jnp.float32)
                        for layer, rfs in enumerate(layout.rfs_of_layer))
        jobs.append(("kmeans", lambda: _fit.prepare(k_kmeans, samples, layout=layout, max_iter=config.kmeans_max_iter,
                                                    tol=config.kmeans_tol)))
    if options.devices == 1 and (options.counts_backend == "auto"
                                 or getattr(BACKENDS.get(str(options.counts_backend)), "needs_warmup", False)):
        # Resolving the backend loads numba's kernel when it is the one used (see counts_init).
        jobs.append(("counts", lambda: counter(layout.rf_n_states, 1, backend=options.counts_backend).init()))
    # The information stage reads the int32 totals (see _information) while no cell has passed 2^30.
    s = layout.total_states
    table = jax.ShapeDtypeStruct((table_rows(config, options), s, s), jnp.int32)
    jobs.append(("information", lambda: (_mutual_information.prepare(table, n_states=layout.rf_n_states),
                                         _block_statistics.prepare(table, n_states=layout.rf_n_states))))
    return Warmup(jobs)


class Keys(NamedTuple):
    """The run's PRNG keys, one per stage: ``stage_keys(key)``, the run's key split once.

    ``extra`` is never used by :func:`run`: draws beyond the run's (e.g. more search
    environments) come from it, independent of every stage's.
    """

    sensor: jax.Array
    envs: jax.Array
    samples: jax.Array
    kmeans: jax.Array
    explore: jax.Array
    search_env: jax.Array
    search: jax.Array
    fixations: jax.Array
    shuffles: jax.Array
    extra: jax.Array


def host_seed(key: jax.Array) -> int:
    """A NumPy seed (an int in [0, 2^32)) drawn from ``key``, for the stages that draw on the host."""
    return int(jax.random.bits(key, dtype=jnp.uint32))


def stage_keys(key: jax.Array) -> Keys:
    """The run's key split once into one key per stage (:class:`Keys`).

    Under JAX's default (partitionable) threefry, a split's keys do not depend on how many
    are split off, so the first seven are those the run has always drawn with.
    """
    return Keys(*jax.random.split(key, len(Keys._fields)))


class Setup(NamedTuple):
    """What every stage reads: the sensor, its readout, the environments and the saccades' geometry."""

    sensor: Sensor
    readout: Any
    envs: Environments
    saccades: np.ndarray
    shifts: np.ndarray
    margin: int  # also the positions' lower bound
    his: np.ndarray  # (E, 2) the positions' upper bounds in each image (the array stages)
    n_positions: np.ndarray  # (E,) pre-saccadic positions the exploration draws from


def explored_environments(config: ExperimentConfig, key: jax.Array) -> Environments:
    """The :class:`~sensorimotor_jax.worlds.Environments` that ``run(config, key)`` explores,
    e.g. to fingerprint a checkpoint by their ``digest()``."""
    return as_world(config.environment).environments(stage_keys(key).envs, config.n_environments)


def explored_images(config: ExperimentConfig, key: jax.Array) -> np.ndarray:
    """(E, H, W) uint8: the images of the environments that ``run(config, key)`` explores
    (for noise fields, their top-left corners), when they share one size."""
    envs = explored_environments(config, key)
    return np.stack([envs.image(e) for e in range(envs.n)])


def set_up(config: ExperimentConfig, keys: Keys) -> Setup:
    """The sensor, its readout tables, the environments and the saccades."""
    layout = config.layout
    saccades, shifts, margin = saccade_geometry(layout, config.saccades)
    sensor = _init_sensor(keys.sensor, layout=layout)
    readout = _readout_tables(sensor, layout=layout)
    world = as_world(config.environment)
    envs = world.environments(keys.envs, config.n_environments)
    his = position_bounds(envs.shapes, layout, margin, envs.names)
    fewest = int(np.prod(his - margin + 1, axis=1).min())
    if fewest < 2_000:
        log.warning("the environment allows only %d retina positions: views repeat and every RF pair gains MI; "
                    "consider larger environments", fewest)
    n_positions = np.prod(position_bounds(envs.extents, layout, margin, envs.names) - margin + 1, axis=1)
    sizes = sorted({tuple(int(v) for v in x) for x in envs.extents})
    log.info("retina %s; %d saccades; %d environments (%s) of %s", layout.describe(), len(saccades), envs.n,
             getattr(world, "name", type(world).__name__), sizes[0] if len(sizes) == 1 else f"{len(sizes)} sizes")
    return Setup(sensor, readout, envs, saccades, shifts, margin, his, n_positions)


def _fit_prototypes(config: ExperimentConfig, keys: Keys, setup: Setup) -> tuple[jax.Array, ...]:
    """K-means prototypes per layer, (A_l, N_l, d_l), computed (not just dispatched)."""
    layout = config.layout
    check_views(config, setup.envs)  # when the positions are few
    samples = sample_views(keys.samples, setup.envs, setup.readout, n_samples=config.kmeans_samples, lo=setup.margin,
                           hi=setup.his)
    states = _fit(keys.kmeans, samples, layout=layout, max_iter=config.kmeans_max_iter, tol=config.kmeans_tol)
    n_positions = int(np.prod(setup.his - setup.margin + 1, axis=1).min())
    check_distinct_samples(samples, layout, n_positions)  # on the host while K-means computes
    jax.block_until_ready(states)
    log.info("k-means done (inertia per layer: %s)", [f"{float(jnp.sum(s.inertia)):.4g}" for s in states])
    return tuple(s.centroids for s in states)


def _explore(config, options, keys, setup, centroids, host_centroids, counts: Counter, resume, on_progress,
             progress_every, progress_bar) -> Progress:
    """Drive the exploration to its end; the bar and the ``on_progress`` calls are here."""
    from tqdm.auto import tqdm

    if resume is None:
        resume = Progress(0, 0, counts.init(), 0, 0)
    else:  # re-home the restored totals on this run's kernel and devices
        resume = resume._replace(counts=counts.restore(resume.counts))
    drive = explore(keys.explore, setup.envs, setup.readout, centroids, setup.shifts, config.layout, counts, resume,
                    n_saccades=config.n_saccades, chunk_size=config.chunk_size, margin=setup.margin,
                    progress_every=progress_every, states=options.state_map)
    n_chunks = -(-config.n_saccades // config.chunk_size)
    done = resume.env * n_chunks + resume.chunk
    progress = resume
    with tqdm(total=config.n_environments * n_chunks, initial=done, unit="chunk", desc="exploration",
              disable=(not progress_bar) if progress_bar is not None else None) as bar:
        for progress in drive:
            bar.update(progress.env * n_chunks + progress.chunk - done)
            done = progress.env * n_chunks + progress.chunk
            env_done = progress.chunk == 0
            if env_done:
                log.info("environment %d/%d explored (%d saccades)", progress.env, config.n_environments,
                         config.n_saccades)
            if on_progress is not None:
                on_progress(progress._replace(counts=counts.total(progress.counts)), env_done, host_centroids())
    return progress


class Information(NamedTuple):
    """The information stage's outputs.

    mutual_information: (Q, A, A) float32 plug-in NMI.
    statistics: the :class:`~sensorimotor_jax.statistics.BlockStatistics`, (Q, A, A) fields
      (for a streamed run, its statistics store's zarr arrays).
    counts: (Q, S, S) int64 counts, or a streamed run's
      :class:`~sensorimotor_jax.streaming.StreamedCounts`.
    n_transitions: transitions counted (each saccade's A^2 blocks count one each).
    """

    mutual_information: np.ndarray
    statistics: BlockStatistics
    counts: Any
    n_transitions: int


def _counters(config: ExperimentConfig, slab: int, work_dir: Path | None, options: RunOptions, mesh):
    """(the counter, where the exploration's transitions go): the counter itself, or for a
    streamed run a :class:`~sensorimotor_jax.streaming.Spool` of them (one slab's counter)."""
    n_states = config.layout.rf_n_states
    counts = counter(n_states, config.n_motors if work_dir is None else slab, backend=options.counts_backend,
                     mesh=mesh)
    if work_dir is None:
        return counts, counts
    spool = Spool(work_dir / "spool", n_states, config.n_motors, slab)
    log.info("streaming the counts: %d slabs of %d saccades (%.3g GiB each) under %s", spool.n_slabs, slab,
             slab_memory(slab, config.layout.total_states) / 2**30, work_dir)
    return counts, spool


def _information(config: ExperimentConfig, setup: Setup, counts: Counter, sink, totals, work_dir: Path | None,
                 options: RunOptions, progress_bar: bool | None) -> Information:
    """The NMI and block statistics of the exploration's counts: of the one table, or slab by
    slab of the spool (keeping the blocks that the search, the feature matches and the figures
    read: their :class:`~sensorimotor_jax.streaming.BlockRequest`)."""
    n_states = config.layout.rf_n_states
    if work_dir is None:
        table = counts.total(totals)
        del totals
        narrow = narrow_counts(table)
        mi = np.asarray(_mutual_information(narrow, n_states=n_states))
        stats = jax.tree.map(np.asarray, _block_statistics(narrow, n_states=n_states))
        return Information(mi, stats, table, int(table.sum()))
    from sensorimotor_jax import plots

    keep = FEATURE_BLOCKS | search_blocks(config.layout) | plots.kept_blocks(config.layout)
    out = reduce_slabs(config.layout, setup.saccades, sink, totals, backend=counts.name,
                       store_path=work_dir / "counts.zarr", n_saccades_total=config.n_saccades * config.n_environments,
                       memory_bytes=int(options.counts_memory_gb * 2**30),
                       mutual_information=functools.partial(_mutual_information, n_states=n_states),
                       block_statistics=functools.partial(_block_statistics, n_states=n_states), keep=keep,
                       progress_bar=progress_bar, log=log)
    sink.remove()
    return Information(*out)



def _stay_counts(config: ExperimentConfig, key: jax.Array, setup: Setup, centroids) -> np.ndarray:
    """(S, S) int64 joint counts of every pair of RFs' states at the same instant, over
    ``config.n_fixations`` random fixations of each environment."""
    layout = config.layout
    stay = counter(layout.rf_n_states, 1)
    state = stay.init()
    motor = np.zeros(config.n_fixations, np.int32)
    shape = tuple(int(v) for v in setup.envs.shapes.max(axis=0))  # one program for every image
    for e in range(config.n_environments):
        image = np.zeros(shape, np.uint8)
        image[: setup.envs.shapes[e, 0], : setup.envs.shapes[e, 1]] = setup.envs.image(e)
        states = np.asarray(fixation_states(jax.random.fold_in(key, e), jnp.asarray(image), setup.readout,
                                            centroids, jnp.asarray(setup.his[e], jnp.int32), layout=layout,
                                            n=config.n_fixations, lo=setup.margin))
        state = stay.update(state, states, states, motor, validate=False)
    return stay.total(state)[0]


def _maps(layout: RetinaLayout, stats: BlockStatistics, stay: np.ndarray, graph, slab: int | None = None):
    """(structure map, continuity map) of the visual field.

    The structure map is fitted to the argmax-z coupling of every (q, a) that the coupling
    graph (``graph``, [q, a, b] rows significant under Benjamini-Yekutieli) holds: a (q, a)
    whose content leaves the retina has no partner, and its argmax is noise that the map
    would otherwise have to trim. Without enough of them for a layout, every argmax
    coupling is used. ``stats.z`` is read ``slab`` saccades at a time.
    """
    couplings, weights = visual_field.argmax_couplings(stats.z, slab=slab)
    shape = tuple(stats.z.shape)
    keep = np.isin(np.ravel_multi_index(tuple(couplings.T), shape),
                   np.ravel_multi_index(tuple(np.asarray(graph, np.int64).reshape(-1, 3).T), shape))
    try:
        structure = visual_field.structure_map(couplings[keep], layout.n_rf, shape[0], weights[keep])
    except ValueError:  # too few significant couplings for a 2-D layout
        structure = visual_field.structure_map(couplings, layout.n_rf, shape[0], weights)
    return structure, visual_field.continuity_map(stay, layout.rf_n_states)


def _search(config: ExperimentConfig, keys: Keys, setup: Setup, centroids, mi, counts) -> SearchTrials:
    layout = config.layout
    search_env = np.asarray(as_world(config.environment).search_image(keys.search_env))
    hi = position_bounds(search_env.shape, layout, setup.margin, ["the search image"])[0]
    policy = search_policy(mi, counts, layout, setup.saccades)
    trials = _run_search(keys.search, jnp.asarray(search_env), setup.readout, centroids, jnp.asarray(setup.shifts),
                         policy, layout=layout, n_trials=config.search_trials, lo=setup.margin,
                         hi=int(hi[0]) if hi[0] == hi[1] else (int(hi[0]), int(hi[1])),
                         max_saccades=config.search_max_saccades)
    return jax.tree.map(np.asarray, trials)


class _Timer:
    """``with timer("stage"):`` records the stage's wall time and the process's peak memory so far
    (``peak_rss_mib``); with ``stage_peaks``, also the stage's own peak (``stage_peak_rss_mib``:
    the high-water mark is reset at the stage's start, see :func:`reset_peak_rss`). Stages never
    overlap."""

    def __init__(self, stage_peaks: bool = False):
        self.timings: dict[str, float] = {}
        self.peak_rss_mib: dict[str, float] = {}
        self.stage_peak_rss_mib: dict[str, float] | None = {} if stage_peaks else None

    @contextlib.contextmanager
    def __call__(self, name: str):
        exact = self.stage_peak_rss_mib is not None and reset_peak_rss()
        t0 = time.perf_counter()
        yield
        self.timings[name] = time.perf_counter() - t0
        if self.stage_peak_rss_mib is not None:
            # Without a reset (off Linux) only the peak so far is known: an upper bound of the stage's.
            self.stage_peak_rss_mib[name] = peak_rss_since_reset_mib() if exact else peak_rss_mib()
        self.peak_rss_mib[name] = peak_rss_mib()  # read after: never below the stage's own
        release_free_memory()


def release_free_memory() -> None:
    """Hand the heap's free pages back to the OS (glibc's ``malloc_trim``; nothing elsewhere).

    Memory a stage freed, on the main thread or a warm-up thread's arena, otherwise stays
    in this process's resident set, under the next stages' peaks."""
    global _malloc_trim
    if _malloc_trim is None:
        import ctypes
        import ctypes.util

        try:
            _malloc_trim = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
        except (OSError, AttributeError):  # not glibc
            _malloc_trim = False
    if _malloc_trim:
        _malloc_trim(0)


_malloc_trim = None
# The highest peak_rss_mib so far: it keeps the peaks before a reset_peak_rss, and the kernel's mark
# can also fall a little without one (RSS handed back by madvise is not always recorded in it first).
_highest_mib = 0.0


def peak_rss_since_reset_mib() -> float:
    """The high-water mark of this process's resident set since it was last reset (MiB):
    ``VmHWM`` on Linux (``getrusage`` also keeps the peaks of threads that have exited),
    else ``getrusage``."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 2**10  # kB
    except (OSError, ValueError, IndexError):
        pass
    return _rusage_peak_mib()


def _rusage_peak_mib() -> float:
    import resource
    import sys

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10


def peak_rss_mib() -> float:
    """This process's peak resident memory so far, in MiB (``getrusage``: KiB on Linux, bytes
    on macOS; and ``VmHWM``), including the peaks before any :func:`reset_peak_rss`; it never falls."""
    global _highest_mib
    _highest_mib = max(_rusage_peak_mib(), peak_rss_since_reset_mib(), _highest_mib)
    return _highest_mib


def reset_peak_rss() -> bool:
    """Reset the kernel's high-water mark of this process's resident set to its current size
    (Linux: "5" into ``/proc/self/clear_refs``), remembering the peak so far for
    :func:`peak_rss_mib`; whether it could (False elsewhere: nothing changes).

    The kernel's mark (``VmHWM``, ``getrusage``'s ``ru_maxrss``, also what a parent reads of
    this process with ``RUSAGE_CHILDREN``) then holds only the peak since the reset."""
    peak_rss_mib()  # remembered in _highest_mib
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        return False
    return True


def run(
    config: ExperimentConfig,
    key: jax.Array,
    *,
    options: RunOptions = RunOptions(),
    resume: Progress | None = None,
    prototypes: tuple | None = None,
    on_progress: Callable[[Progress, bool, tuple], None] | None = None,
    progress_every: int | None = None,
    progress_bar: bool | None = None,
    warm: Warmup | None = None,
    checked: Checked | None = None,
) -> RunResult:
    """Run the whole experiment: the paper's stages, one after the other.

    Args:
      config: the :class:`ExperimentConfig` (what is computed).
      key: PRNG key; split once here into one key per stage.
      options: :class:`RunOptions` (how it is computed; the results do not depend on them).
      resume: exploration progress to continue from, its ``counts`` the (Q, S, S) totals, or
        the spool state of a streamed run with the same ``work_dir`` (see
        :mod:`sensorimotor_jax.checkpoint`).
      prototypes: per layer (A_l, N_l, d_l) K-means centres to use instead of fitting
        them (e.g. from a checkpoint).
      on_progress: called as ``on_progress(progress, env_done, prototypes)`` whenever the
        exploration's counts are complete up to ``progress`` (at the end of each
        environment and every ``progress_every`` chunks), e.g. to write checkpoints;
        ``progress.counts`` is then the (Q, S, S) int64 totals, or for a streamed run the
        :class:`~sensorimotor_jax.streaming.SpoolState` of its spool in ``options.work_dir``.
      progress_every: chunks between those calls within an environment (None: only at
        the end of each environment).
      progress_bar: show the exploration bar (None: only on a terminal).
      warm: a :func:`warmup` started for this run; its times are reported as
        ``timings["warmup_<job>"]`` (they overlap the stages).
      checked: :func:`check_run` of this ``config`` and ``options`` (the same objects), e.g.
        by a caller that checked them before starting a warm-up: they are not checked again.

    Returns:
      A :class:`RunResult`.
    """
    if checked is None or checked.config is not config or checked.options is not options:
        checked = check_run(config, options)
    n_dev = checked.n_devices
    slab = _check_streaming(config, options, n_dev, resume)
    keys = stage_keys(key)
    mesh = device_mesh(options.devices) if n_dev > 1 else None
    if slab >= config.n_motors:
        return _run(config, keys, mesh, slab, None, options, resume, prototypes, on_progress, progress_every,
                    progress_bar, warm)
    own = options.work_dir is None
    work_dir = Path(tempfile.mkdtemp(prefix="sensorimotor_jax-") if own else options.work_dir)
    lock = None
    try:
        lock = RunDirLock(work_dir, name=WORK_LOCK, what="RunOptions.work_dir", hint=WORK_DIR_HINT).acquire()
        check_store_destination(work_dir / "counts.zarr")  # before the exploration, not after it
        result = _run(config, keys, mesh, slab, work_dir, options, resume, prototypes, on_progress,
                      progress_every, progress_bar, warm)
    except BaseException:
        if lock is not None:
            lock.release()
        if own:
            shutil.rmtree(work_dir, ignore_errors=True)
        raise
    lock.share()  # until the result's counts, which read the store, are gone
    weakref.finalize(result.counts, lock.release)
    return result


def _check_streaming(config: ExperimentConfig, options: RunOptions, n_dev: int, resume) -> int:
    """The saccades per counts table (:func:`table_rows`), refusing what a streamed run or one
    table cannot do: several devices streaming, or a checkpoint of the other kind."""
    slab, n_motors = table_rows(config, options), config.n_motors
    if slab < n_motors:
        need = slab_memory(n_motors, config.layout.total_states) / 2**30
        why = f"the (Q, S, S) counts need {need:.3g} GiB, past RunOptions.counts_memory_gb = {options.counts_memory_gb}"
        if n_dev > 1:
            raise ValueError(f"{why}, so the run streams them, on one device: raise RunOptions.counts_memory_gb or "
                             f"use RunOptions.devices=1.")
        if resume is not None and not is_spooled(resume.counts):
            raise ValueError(f"{why}, so the run streams them, but the checkpoint holds a table: resume with the "
                             f"RunOptions.counts_memory_gb it was written with, or start again in a new run dir.")
    elif resume is not None and is_spooled(resume.counts):
        raise ValueError("the checkpoint is of a streamed run, but this one holds its counts in one table: resume "
                         "with the RunOptions.counts_memory_gb it was written with, or start again in a new run dir.")
    if config.chunk_size % n_dev:
        raise ValueError(f"ExperimentConfig.chunk_size = {config.chunk_size} must be a multiple of the {n_dev} "
                         f"devices.")
    return slab


WORK_LOCK = "work.lock"
WORK_DIR_HINT = ("Wait for it to finish, or give each run its own RunOptions.work_dir: a finished streamed run's "
                 "RunResult reads its counts from the store there for as long as it is alive (del it first).")


def _run(config, keys, mesh, slab, work_dir, options, resume, prototypes, on_progress, progress_every,
         progress_bar, warm) -> RunResult:
    """:func:`run` after its checks, the paper's stages in order; a streamed run's ``work_dir``
    is locked by the caller (None: one table)."""
    layout, timed = config.layout, _Timer(options.stage_peaks)
    with timed("environments"):
        setup = set_up(config, keys)
    with timed("kmeans"):
        centroids = _fit_prototypes(config, keys, setup) if prototypes is None else \
            tuple(jnp.asarray(p, jnp.float32) for p in prototypes)
    host_centroids = functools.cache(lambda: tuple(np.asarray(c) for c in centroids))
    with timed("exploration"):
        counts, sink = _counters(config, slab, work_dir, options, mesh)
        explored = _explore(config, options, keys, setup, centroids, host_centroids, sink, resume, on_progress,
                            progress_every, progress_bar)
    with timed("information"):
        info = _information(config, setup, counts, sink, explored.counts, work_dir, options, progress_bar)
    log.info("exploration done in %.1fs: %d transitions counted", timed.timings["exploration"], info.n_transitions)
    with timed("search"):
        trials = _search(config, keys, setup, centroids, info.mutual_information, info.counts)
    with timed("grounding"):
        matches = feature_matches(info.counts, host_centroids(), setup.sensor, layout, setup.saccades)
        groups = feature_groups(matches, layout, seed=host_seed(keys.shuffles))
        stay = _stay_counts(config, keys.fixations, setup, centroids)
        coupling = coupling_metrics(info.statistics, layout, setup.saccades, slab=slab)
        structure, continuity = _maps(layout, info.statistics, stay, coupling["coupling_graph"], slab)

    metrics = run_metrics(
        layout, setup.saccades, mutual_information=info.mutual_information, coupling=coupling, search=trials,
        feature_matches=matches, feature_groups=groups, structure_map=structure, continuity_map=continuity,
        exploration=exploration_metrics(n_uniform=explored.n_uniform, n_views=explored.n_views,
                                        uniform_views=setup.envs.uniform_views, n_saccades=config.n_saccades,
                                        n_environments=config.n_environments, n_positions=setup.n_positions,
                                        n_transitions=info.n_transitions))
    log.info("metrics: %s", {k: round(v, 4) if isinstance(v, float) else v for k, v in metrics.items()})
    timings = timed.timings
    if warm is not None:
        timings.update({f"warmup_{name}": t for name, t in warm.join().items()})
    grounding = {"feature_matches": matches, "feature_groups": groups, "stay_counts": stay,
                 "structure_map": structure, "continuity_map": continuity}
    return RunResult(config, setup.saccades, setup.sensor, host_centroids(), info.counts, info.mutual_information,
                     trials, metrics, timings, setup.envs, options, info.statistics, coupling["coupling_graph"],
                     grounding, timed.peak_rss_mib, timed.stage_peak_rss_mib)
