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

from sensorimotor_jax import _checks, map_scores
from sensorimotor_jax._checks import is_integer
from sensorimotor_jax.counts import BACKENDS, Counter, backend_names, counter
from sensorimotor_jax.counts_store import check_store_destination
from sensorimotor_jax.distributed import device_mesh
from sensorimotor_jax.environment import squares_environment
from sensorimotor_jax.exploration import (
    Progress,
    expected_repeat_fraction,
    explore,
    fixation_states,
    position_bounds,
    sample_views,
    use_state_map,
)
from sensorimotor_jax.features import feature_groups, feature_matches
from sensorimotor_jax.information import normalized_mutual_information
from sensorimotor_jax.kmeans import fit_prototypes
from sensorimotor_jax.map_continuity import continuity_map
from sensorimotor_jax.map_structure import argmax_couplings, structure_map
from sensorimotor_jax.metrics import coupling_metrics, search_metrics, structure_metrics
from sensorimotor_jax.program_cache import stage
from sensorimotor_jax.retina import SACCADE_SETS, RetinaLayout, coupled_targets, saccade_set
from sensorimotor_jax.run_dir import RunDirLock
from sensorimotor_jax.search import SearchTrials, run_search, search_policy
from sensorimotor_jax.sensor import Sensor, init_sensor, readout_tables
from sensorimotor_jax.statistics import BlockStatistics, block_statistics
from sensorimotor_jax.streaming import (
    KeptBlocks,
    Spool,
    StreamedCounts,
    blocks_fit_in_memory,
    choose_slab_size,
    count_slabs,
    is_spooled,
    slab_memory,
)
from sensorimotor_jax.worlds import Environments, ImageStack, Sizes, World, as_world

log = logging.getLogger(__name__)

__all__ = [
    "ExperimentConfig", "RunOptions", "RunResult", "Warmup", "run", "warmup", "check_config", "check_options",
    "check_distinct_samples", "check_views", "estimate_memory", "estimate_stage_memory", "memory_budget",
    "saccade_shifts_px", "explored_images", "explored_environments", "peak_rss_mib", "peak_rss_since_reset_mib",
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
      :mod:`~sensorimotor_jax.map_structure` and :mod:`~sensorimotor_jax.map_continuity`).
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


def saccade_shifts_px(layout: RetinaLayout, saccades: np.ndarray) -> np.ndarray:
    """(Q, 2) sensor displacement in pixels: content moves by +d RFs, the sensor by -d."""
    return (-np.asarray(saccades) * layout.rf_size).astype(np.int32)


DEFAULT_N_ENVIRONMENTS = 10  # of a generator (an image world's default is all its images)

# The Hydra key of each integer field, for messages.
_INT_FIELDS = {
    "n_environments": "exploration.n_environments", "n_saccades": "exploration.n_saccades",
    "chunk_size": "exploration.chunk_size", "kmeans_samples": "kmeans.n_samples",
    "kmeans_max_iter": "kmeans.max_iter", "search_trials": "search.n_trials",
    "search_max_saccades": "search.max_saccades", "n_fixations": "exploration.n_fixations",
}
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
    q = len(saccade_set(config.layout, config.saccades))
    return choose_slab_size(q, config.layout.total_states, int(options.counts_memory_gb * 2**30))


def estimate_memory(config: ExperimentConfig, env_shape: tuple[int, int] | None = None,
                    options: RunOptions | None = None) -> dict[str, int]:
    """An upper estimate of a run's largest allocations, in bytes, by the config key that sets each.

    Calibrated on XLA's memory analysis of the programs (per sensed view at most
    4 (d + K) bytes, with d the sensory dimension and K the prototypes of all RFs).

    Args:
      config: the run.
      env_shape: (H, W) of one environment (default: traced from ``config.environment``).
      options: how it runs (the counts' memory allowance; default :class:`RunOptions`).

    Returns:
      ``{hydra key: bytes}`` for the environments (and the squares generator's arrays),
      the counts table, one exploration chunk, the state maps (two live at a time), the
      K-means samples, the search trials and their per-saccade record.
    """
    lay = config.layout
    world = as_world(config.environment)
    if env_shape is None:
        env_shape = tuple(int(v) for v in world.sizes(config.n_environments).images.max(axis=0))
    h, w = (int(n) for n in env_shape[:2])
    in_memory = getattr(world, "in_memory", True)  # a lazy folder holds one image at a time
    q = len(saccade_set(lay, config.saccades))
    s = lay.total_states
    dims = sum(len(rfs) * lay.layer_dim(l) for l, rfs in enumerate(lay.rfs_of_layer))
    view = 4 * (dims + s)
    n_dev = 1 if options is None or not is_integer(options.devices) or options.devices < 0 else \
        options.devices or jax.device_count()
    chunk = min(int(config.chunk_size), -(-int(config.n_saccades) // n_dev) * n_dev)  # as exploration.schedule
    rows = table_rows(config, options)  # below Q: the blocks the analyses read are kept too
    trials, k = int(config.search_trials), int(config.search_max_saccades)
    return {
        "exploration.n_environments": (2 * int(config.n_environments) if in_memory else 4) * h * w,
        "env.generator.n_squares": _generator_memory(config.environment, int(config.n_environments), h, w),
        "retina / saccades (the counts table, or its slab: run.counts_memory_gb)":
            slab_memory(rows, s) + (8 * q * s * max(lay.rf_n_states) * 3 if rows < q else 0),
        "exploration.chunk_size": 2 * chunk * view,
        "exploration.state_map": 0 if not getattr(world, "state_maps", True) else
            8 * max(h - lay.size_px + 1, 0) * max(w - lay.size_px + 1, 0) * lay.n_rf,
        "kmeans.n_samples": 3 * int(config.kmeans_samples) * view,
        "exploration.n_fixations": 2 * int(config.n_fixations) * view,
        "search.n_trials": 4 * trials * view,
        # (n_trials, K) int32 saccade record: the loop's, the output, its host copy, and the
        # metrics' (K, n_trials) bool masks; two K-long lists of floats in the results.
        "search.max_saccades": 16 * trials * k + 128 * k,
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
    saccades = saccade_set(lay, config.saccades)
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
        raise ValueError(f"saccades must be one of {SACCADE_SETS}; got {config.saccades!r}.")
    for name, key in _INT_FIELDS.items():
        value = getattr(config, name)
        if not is_integer(value):
            raise ValueError(f"{key} must be an integer; got {value!r}.")
        if value < 1:
            raise ValueError(f"{key} must be >= 1; got {value}.")
    if config.kmeans_max_iter > MAX_KMEANS_ITER:
        raise ValueError(f"kmeans.max_iter = {config.kmeans_max_iter} is past {MAX_KMEANS_ITER}, what the int32 "
                         f"iteration counter of K-means holds; K-means stops at kmeans.tol long before.")
    if config.n_saccades > MAX_SACCADES_PER_ENVIRONMENT:
        raise ValueError(
            f"exploration.n_saccades = {config.n_saccades} is past the {MAX_SACCADES_PER_ENVIRONMENT} saccades one "
            f"environment can hold; spread them over more environments (exploration.n_environments)."
        )
    if not (isinstance(config.kmeans_tol, int | float) and np.isfinite(config.kmeans_tol) and config.kmeans_tol >= 0):
        raise ValueError(f"kmeans.tol must be a finite number >= 0; got {config.kmeans_tol!r}.")
    if config.kmeans_samples < max(config.layout.n_states):
        raise ValueError(
            f"kmeans.n_samples = {config.kmeans_samples} is fewer than the {max(config.layout.n_states)} states "
            f"of the largest RF: K-means needs at least as many samples as states."
        )
    world = as_world(config.environment)
    n_total = getattr(world, "n", None)
    if n_total is not None and config.n_environments > n_total:
        raise ValueError(f"exploration.n_environments = {config.n_environments}, but the world has {n_total} images: "
                         f"use at most {n_total} (each image is one environment; null takes them all).")
    sizes = world.sizes(config.n_environments)
    saccades = saccade_set(config.layout, config.saccades)
    margin = int(np.abs(saccade_shifts_px(config.layout, saccades)).max())
    position_bounds(sizes.extents, config.layout, margin, sizes.names)
    _check_sizes(config, sizes, position_bounds(sizes.images, config.layout, margin, sizes.names) - margin + 1)
    if not getattr(world, "state_maps", True) and options is not None and options.state_map:
        n_pos = float(np.prod(sizes.extents[0] - config.layout.size_px + 1))
        raise ValueError(f"the {getattr(world, 'name', 'world')} environments have {n_pos:.3g} retina positions each, "
                         f"too many for a state map: use run.state_map=auto or false.")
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
            f"indices address: use smaller images (env.generator.size)."
        )
    n_search = int(np.prod(sizes.images - lay.size_px + 1, axis=1).min())
    if config.search_max_saccades > n_search:
        side = "x".join(str(int(v)) for v in sizes.images[np.argmin(np.prod(sizes.images, axis=1))])
        raise ValueError(
            f"search.max_saccades = {config.search_max_saccades} is past the {n_search} retina positions of a "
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
                f"retina.n_states[{layer}] = {k}, but an RF of layer {layer} can see at most {distinct} distinct "
                f"sensory vectors ({why}): lower retina.n_states[{layer}], or use more or larger environments "
                f"(exploration.n_environments, env.generator.size)."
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
                    f"{x.shape[1]} samples{where}, fewer than its {k} states: lower retina.n_states[{layer}], raise "
                    f"kmeans.n_samples, or use a larger or richer environment (env.generator.size)."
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
                    f"states: lower retina.n_states[{layer}], or use a larger or richer environment "
                    f"(env.generator.size)."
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
    margin = int(np.abs(saccade_shifts_px(layout, saccade_set(layout, config.saccades))).max())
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
      retina position (True), sense every view (False), or whichever is cheaper (None).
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


def check_options(options: RunOptions) -> int:
    """Refuse options that cannot run here; return the number of devices they use.

    Raises:
      ValueError: with one line saying what to change.
    """
    if options.counts_backend not in backend_names():
        raise ValueError(f"run.counts_backend must be one of {backend_names()}; got {options.counts_backend!r}.")
    if not is_integer(options.devices) or options.devices < 0:
        raise ValueError(f"run.devices must be an integer >= 0; got {options.devices!r}.")
    if options.state_map not in (None, True, False):
        raise ValueError(f"run.state_map must be auto, true or false; got {options.state_map!r}.")
    if not isinstance(options.stage_peaks, bool | np.bool_):
        raise ValueError(f"run.stage_peaks must be true or false; got {options.stage_peaks!r}.")
    gb = options.counts_memory_gb
    if isinstance(gb, bool) or not isinstance(gb, int | float) or not np.isfinite(gb) or gb <= 0:
        raise ValueError(f"run.counts_memory_gb must be a number of GiB > 0; got {gb!r}.")
    n_dev = len(jax.devices()) if options.devices == 0 else options.devices
    if not 1 <= n_dev <= len(jax.devices()):
        raise ValueError(f"run.devices = {options.devices}, but {len(jax.devices())} devices are available.")
    kind = None if options.counts_backend == "auto" else BACKENDS[options.counts_backend]
    if n_dev > 1 and kind is not None and not kind.shardable:
        raise ValueError(f"run.counts_backend={kind.name} {'counts on the host and ' if kind.host_only else ''}cannot "
                         f"be sharded over devices; use auto.")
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
        k_kmeans = _stage_keys(jax.random.key(0)).kmeans  # only its shape and dtype matter here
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


_STAY_STREAM = 0x57A7  # fold_in of the run's key for the fixations (the stage keys stay as they were)


class _Keys(NamedTuple):
    sensor: jax.Array
    envs: jax.Array
    samples: jax.Array
    kmeans: jax.Array
    explore: jax.Array
    search_env: jax.Array
    search: jax.Array


def _stage_keys(key: jax.Array) -> _Keys:
    """One key per stage, split once."""
    return _Keys(*jax.random.split(key, 7))


class _Setup(NamedTuple):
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
    return as_world(config.environment).environments(_stage_keys(key).envs, config.n_environments)


def explored_images(config: ExperimentConfig, key: jax.Array) -> np.ndarray:
    """(E, H, W) uint8: the images of the environments that ``run(config, key)`` explores
    (for noise fields, their top-left corners), when they share one size."""
    envs = explored_environments(config, key)
    return np.stack([envs.image(e) for e in range(envs.n)])


def _set_up(config: ExperimentConfig, keys: _Keys) -> _Setup:
    """The sensor, its readout tables, the environments and the saccades."""
    layout = config.layout
    saccades = saccade_set(layout, config.saccades)
    shifts = saccade_shifts_px(layout, saccades)
    margin = int(np.abs(shifts).max())
    sensor = _init_sensor(keys.sensor, layout=layout)
    readout = _readout_tables(sensor, layout=layout)
    world = as_world(config.environment)
    envs = world.environments(keys.envs, config.n_environments)
    his = position_bounds(envs.shapes, layout, margin, envs.names)
    fewest = int(np.prod(his - margin + 1, axis=1).min())
    if fewest < 2_000:
        log.warning("the environment allows only %d retina positions: views repeat and every RF pair gains MI; "
                    "consider larger environments (env.generator.size, or larger images)", fewest)
    n_positions = np.prod(position_bounds(envs.extents, layout, margin, envs.names) - margin + 1, axis=1)
    sizes = sorted({tuple(int(v) for v in x) for x in envs.extents})
    log.info("retina %s; %d saccades; %d environments (%s) of %s", layout.describe(), len(saccades), envs.n,
             getattr(world, "name", type(world).__name__), sizes[0] if len(sizes) == 1 else f"{len(sizes)} sizes")
    return _Setup(sensor, readout, envs, saccades, shifts, margin, his, n_positions)


def _fit_prototypes(config: ExperimentConfig, keys: _Keys, setup: _Setup) -> tuple[jax.Array, ...]:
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


def _information(layout: RetinaLayout, counts: Counter, totals) -> tuple[np.ndarray, BlockStatistics, np.ndarray]:
    """(plug-in NMI, every block's statistics, int64 counts) from the exploration's count totals."""
    table = counts.total(totals)
    del totals
    narrow = _narrow(table)
    mi = np.asarray(_mutual_information(narrow, n_states=layout.rf_n_states))
    stats = jax.tree.map(np.asarray, _block_statistics(narrow, n_states=layout.rf_n_states))
    return mi, stats, table


def _narrow(table: np.ndarray) -> np.ndarray:
    """The int64 counts as int32 while no cell has passed 2^30 (a quarter of the float64
    bytes), else float32: what the information programs read, the same on any kernel or mesh."""
    dtype = np.int32 if table.max(initial=0) < 2**30 else np.float32
    return table if table.dtype == dtype else table.astype(dtype)


def _head(x, n: int) -> np.ndarray:
    return np.asarray(x)[:n]


def _information_streamed(layout: RetinaLayout, saccades, spool: Spool, spooled, backend: str, store_path: Path,
                          n_saccades_total: int, progress_bar: bool | None, memory_bytes: int):
    """(plug-in NMI, statistics, :class:`StreamedCounts`, number of transitions) from the
    spooled transitions, one slab of saccades at a time.

    Each slab's table is reduced (MI into one preallocated (Q, A, A) float32 array, the
    statistics into ``statistics.zarr`` beside ``store_path``), its blocks that the search,
    the feature matches and the figures read are kept (per (q, a): (a, a), (a, its true
    target), (a, its argmax-MI RF); per a: (a, fovea) of its best saccade), and it is
    written to the zarr store at ``store_path`` on a background thread. The kept blocks are
    held in memory when their bound (:func:`~sensorimotor_jax.streaming.kept_blocks_bound`)
    fits in ``memory_bytes`` beside the slab, else in a temporary file beside the store. The
    statistics returned are the store's (Q, A, A) zarr arrays, read slab by slab.
    """
    from sensorimotor_jax.counts_store import StoreWriter, create_counts_store, store_run_id, temporary_store_path
    from sensorimotor_jax.statistics_store import StatisticsStore

    n_states, fovea = layout.rf_n_states, layout.fovea
    off = np.concatenate([[0], np.cumsum(n_states)])
    target = coupled_targets(layout, saccades)
    dtype = np.int32 if n_saccades_total < 2**31 else np.int64  # no cell holds more than the saccades
    # Written beside store_path, and moved there once complete: a failure leaves the old store.
    store = create_counts_store(temporary_store_path(store_path), n_states, len(saccades), dtype)
    run_id = store_run_id(store)
    statistics = StatisticsStore(store_path.with_name("statistics.zarr"), len(saccades), layout.n_rf, run_id)
    mis = np.zeros((len(saccades), layout.n_rf, layout.n_rf), np.float32)
    fits = blocks_fit_in_memory(n_states, len(saccades), spool.slab_size, memory_bytes)
    blocks = KeptBlocks(None if fits else store_path.parent)
    best_mi, into_fovea = np.full(layout.n_rf, -np.inf), {}
    from tqdm.auto import tqdm

    bar = tqdm(total=spool.n_slabs, unit="slab", desc="counting", disable=None if progress_bar is None
               else not progress_bar)
    try:
        with StoreWriter(store, replace=store_path) as writer, bar:
            for k, (q0, q1, table) in enumerate(count_slabs(spool, spooled, backend=backend)):
                n = q1 - q0
                narrow = _narrow(table)
                mi = mis[q0:q1] = np.asarray(_mutual_information(narrow, n_states=n_states))[:n]
                statistics.write(q0, jax.tree.map(functools.partial(_head, n=n),
                                                  _block_statistics(narrow, n_states=n_states)))
                del narrow
                table = np.asarray(table[:n], dtype)  # a view when the slab is int32 already
                for i, q in enumerate(range(q0, q1)):
                    for a in range(layout.n_rf):
                        for b in {a, int(target[q, a]), int(np.argmax(mi[i, a]))} - {-1}:
                            blocks[q, a, b] = table[i, off[a] : off[a + 1], off[b] : off[b + 1]]  # copied
                # Into the fovea, only the block of each RF's best saccade so far (the search's;
                # the first on ties, as np.argmax over every saccade).
                best = np.argmax(mi[:, :, fovea], axis=0)
                for a in np.flatnonzero(mi[best, np.arange(layout.n_rf), fovea] > best_mi):
                    best_mi[a] = mi[best[a], a, fovea]
                    block = table[best[a], off[a] : off[a + 1], off[fovea] : off[fovea + 1]]
                    into_fovea[a] = (q0 + int(best[a]), block.copy())
                writer.write(q0, table)
                del table
                bar.update(1)
                if (k + 1) % max(1, spool.n_slabs // 10) == 0 or k + 1 == spool.n_slabs:
                    log.info("counted saccades %d..%d of %d (slab %d/%d)", q0, q1 - 1, len(saccades), k + 1,
                             spool.n_slabs)
        stats = statistics.close(run_id)
    except BaseException:
        statistics.discard()
        raise
    for a, (q, block) in into_fovea.items():
        blocks.setdefault((q, a, fovea), block)
    counts = StreamedCounts(writer.array, n_states, blocks, record=writer.record)
    # Every saccade adds one count to each of the A^2 blocks.
    return mis, stats, counts, int(writer.record.totals.sum()) * layout.n_rf**2


def _stay_counts(config: ExperimentConfig, key: jax.Array, setup: _Setup, centroids) -> np.ndarray:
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


def _visual_field_maps(layout: RetinaLayout, saccades, stats: BlockStatistics, stay: np.ndarray, graph,
                       slab: int | None = None):
    """Both maps of the visual field, and their scores against the true RF centres.

    The structure map is fitted to the argmax-z coupling of every (q, a) that the coupling
    graph (``graph``, [q, a, b] rows significant under Benjamini-Yekutieli) holds: a (q, a)
    whose content leaves the retina has no partner, and its argmax is noise that the map
    would otherwise have to trim.
    Without enough of them for a layout, every argmax coupling is used. ``stats.z`` is read
    ``slab`` saccades at a time.
    """
    couplings, weights = argmax_couplings(stats.z, slab=slab)
    shape = tuple(stats.z.shape)
    keep = np.isin(np.ravel_multi_index(tuple(couplings.T), shape),
                   np.ravel_multi_index(tuple(np.asarray(graph, np.int64).reshape(-1, 3).T), shape))
    try:
        structure = structure_map(couplings[keep], layout.n_rf, len(saccades), weights[keep])
    except ValueError:  # too few significant couplings for a 2-D layout
        structure = structure_map(couplings, layout.n_rf, len(saccades), weights)
    continuity = continuity_map(stay, layout.rf_n_states)
    true = np.asarray(layout.rf_rowcol, np.float64)
    metrics = {}
    for name, positions in (("structure", structure.positions), ("continuity", continuity.positions),
                            ("continuity_init", continuity.initial_positions)):
        metrics[f"map_disparity_{name}"] = map_scores.procrustes_disparity(true, positions)
        if name != "continuity_init":
            metrics[f"map_D_metric_{name}"] = map_scores.d_metric(true, positions)
            metrics[f"map_D_topo_{name}"] = map_scores.d_topo(true, positions)
    metrics["map_continuity_improved"] = bool(continuity.improved)
    return {"structure_map": structure, "continuity_map": continuity}, metrics


def _search(config: ExperimentConfig, keys: _Keys, setup: _Setup, centroids, mi, counts) -> SearchTrials:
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

    Returns:
      A :class:`RunResult`.
    """
    n_dev = check_options(options)
    check_config(config, options)
    slab = table_rows(config, options)
    if slab < len(saccade_set(config.layout, config.saccades)):
        need = slab_memory(len(saccade_set(config.layout, config.saccades)), config.layout.total_states) / 2**30
        why = f"the (Q, S, S) counts need {need:.3g} GiB, past run.counts_memory_gb = {options.counts_memory_gb}"
        if n_dev > 1:
            raise ValueError(f"{why}, so the run streams them, on one device: raise run.counts_memory_gb or use "
                             f"run.devices=1.")
        if resume is not None and not is_spooled(resume.counts):
            raise ValueError(f"{why}, so the run streams them, but the checkpoint holds a table: resume with the "
                             f"run.counts_memory_gb it was written with, or start again in a new run dir.")
    elif resume is not None and is_spooled(resume.counts):
        raise ValueError("the checkpoint is of a streamed run, but this one holds its counts in one table: resume "
                         "with the run.counts_memory_gb it was written with, or start again in a new run dir.")
    keys = _stage_keys(key)
    mesh = device_mesh(options.devices) if n_dev > 1 else None
    if config.chunk_size % n_dev:
        raise ValueError(f"exploration.chunk_size = {config.chunk_size} must be a multiple of the {n_dev} devices.")
    if slab >= len(saccade_set(config.layout, config.saccades)):
        return _run(config, key, keys, mesh, slab, None, options, resume, prototypes, on_progress, progress_every,
                    progress_bar, warm)
    own = options.work_dir is None
    work_dir = Path(tempfile.mkdtemp(prefix="sensorimotor_jax-") if own else options.work_dir)
    lock = None
    try:
        lock = RunDirLock(work_dir, name=WORK_LOCK, what="RunOptions.work_dir", hint=WORK_DIR_HINT).acquire()
        check_store_destination(work_dir / "counts.zarr")  # before the exploration, not after it
        result = _run(config, key, keys, mesh, slab, work_dir, options, resume, prototypes, on_progress,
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


WORK_LOCK = "work.lock"
WORK_DIR_HINT = ("Wait for it to finish, or give each run its own RunOptions.work_dir: a finished streamed run's "
                 "RunResult reads its counts from the store there for as long as it is alive (del it first).")


def _run(config, key, keys, mesh, slab, work_dir, options, resume, prototypes, on_progress, progress_every,
         progress_bar, warm) -> RunResult:
    """:func:`run` after its checks; a streamed run's ``work_dir`` is locked by the caller (None: one table)."""
    timed = _Timer(options.stage_peaks)

    with timed("environments"):
        setup = _set_up(config, keys)
    with timed("kmeans"):
        if prototypes is None:
            centroids = _fit_prototypes(config, keys, setup)
        else:
            centroids = tuple(jnp.asarray(p, jnp.float32) for p in prototypes)
    host_centroids = functools.cache(lambda: tuple(np.asarray(c) for c in centroids))
    with timed("exploration"):
        n_motors, n_states = len(setup.saccades), config.layout.rf_n_states
        # A streamed run counts one slab of saccades at a time: only that table must fit.
        counts_backend = counter(n_states, n_motors if work_dir is None else slab, backend=options.counts_backend,
                                 mesh=mesh)
        sink = counts_backend
        if work_dir is not None:
            sink = Spool(work_dir / "spool", n_states, n_motors, slab)
            log.info("streaming the counts: %d slabs of %d saccades (%.3g GiB each) under %s", sink.n_slabs, slab,
                     slab_memory(slab, config.layout.total_states) / 2**30, work_dir)
        progress = _explore(config, options, keys, setup, centroids, host_centroids, sink, resume, on_progress,
                            progress_every, progress_bar)
        n_uniform, n_views, totals = progress.n_uniform, progress.n_views, progress.counts
        del progress
    with timed("information"):
        if work_dir is None:
            mi, stats, counts = _information(config.layout, counts_backend, totals)
            n_transitions = int(counts.sum())
        else:
            mi, stats, counts, n_transitions = _information_streamed(
                config.layout, setup.saccades, sink, totals, counts_backend.name, work_dir / "counts.zarr",
                config.n_saccades * config.n_environments, progress_bar, int(options.counts_memory_gb * 2**30))
            sink.remove()
        del totals
    log.info("exploration done in %.1fs: %d transitions counted", timed.timings["exploration"], n_transitions)
    with timed("search"):
        trials = _search(config, keys, setup, centroids, mi, counts)
    with timed("grounding"):
        matches = feature_matches(counts, host_centroids(), setup.sensor, config.layout, setup.saccades)
        groups = feature_groups(matches, config.layout)
        stay = _stay_counts(config, jax.random.fold_in(key, _STAY_STREAM), setup, centroids)
        coupling = coupling_metrics(stats, config.layout, setup.saccades, slab=slab)
        coupling_graph = coupling.pop("coupling_graph")
        maps, map_metrics = _visual_field_maps(config.layout, setup.saccades, stats, stay, coupling_graph, slab)

    metrics = {
        **structure_metrics(mi, config.layout, setup.saccades),
        **coupling,
        **search_metrics(trials),
        **{k: v for k, v in matches.summary.items() if k != "per_layer_pair"},
        **groups.summary,
        **map_metrics,
        "uniform_view_fraction": n_uniform / max(n_views, 1) if setup.envs.uniform_views else None,  # not counted
        "view_repeat_fraction_expected": float(np.mean([expected_repeat_fraction(config.n_saccades, int(p))
                                                        for p in setup.n_positions])),
        "n_transitions": n_transitions,
        "n_saccades_total": int(config.n_saccades * config.n_environments),
    }
    log.info("metrics: %s", {k: round(v, 4) if isinstance(v, float) else v for k, v in metrics.items()})
    timings = timed.timings
    if warm is not None:
        timings.update({f"warmup_{name}": t for name, t in warm.join().items()})
    return RunResult(config, setup.saccades, setup.sensor, host_centroids(), counts, mi, trials, metrics, timings,
                     setup.envs, options, stats, coupling_graph,
                     {"feature_matches": matches, "feature_groups": groups, "stay_counts": stay, **maps},
                     timed.peak_rss_mib, timed.stage_peak_rss_mib)
