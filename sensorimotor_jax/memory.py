"""A run's memory: estimates before it starts, and measurements while it runs.

:func:`estimate_memory` bounds the largest allocations (to refuse a run that cannot fit),
:func:`estimate_stage_memory` predicts each stage's peak, and :class:`StageTimer` records
each stage's time and peak resident memory (:func:`peak_rss_mib`).
"""

from __future__ import annotations

import contextlib
import functools
import time

import jax
import numpy as np

from sensorimotor_jax import _checks
from sensorimotor_jax._checks import is_integer
from sensorimotor_jax.config import ExperimentConfig, RunOptions
from sensorimotor_jax.environment import squares_environment
from sensorimotor_jax.exploration import use_state_map
from sensorimotor_jax.retina import coupled_targets, saccade_geometry
from sensorimotor_jax.streaming import blocks_fit_in_memory, choose_slab_size, slab_memory
from sensorimotor_jax.worlds import as_world

__all__ = ["memory_budget", "table_rows", "estimate_memory", "estimate_stage_memory", "StageTimer",
           "release_free_memory", "peak_rss_mib", "peak_rss_since_reset_mib", "reset_peak_rss"]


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


class StageTimer:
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

    def beside(self, name: str, seconds: float, within: str) -> None:
        """Record a stage that ran on a thread beside stage ``within`` and ended inside it:
        its ``seconds``, and ``within``'s peaks (read when both had ended: never below its
        own), placed just before ``within`` so that the records stay in the stages' order."""
        def insert(record: dict, value) -> dict:
            items = list(record.items())
            at = [k for k, _ in items].index(within)
            return dict(items[:at] + [(name, value)] + items[at:])

        self.timings = insert(self.timings, seconds)
        self.peak_rss_mib = insert(self.peak_rss_mib, self.peak_rss_mib[within])
        if self.stage_peak_rss_mib is not None:
            self.stage_peak_rss_mib = insert(self.stage_peak_rss_mib, self.stage_peak_rss_mib[within])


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
