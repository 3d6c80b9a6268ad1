"""A whole experiment as one function: ``run(config, key) -> RunResult``.

The paper's stages, in order (:func:`run`): the sensor and the environments
(:func:`set_up`), K-means prototypes, the exploration and its counts, the mutual
information and block statistics, visual search in a fresh environment, and the
grounding (feature matches and groups, the coupling graph, both maps of the visual
field); then every metric (:func:`~sensorimotor_jax.metrics.run_metrics`). The run's key
is split once (:func:`stage_keys`). What it computes and how are
:mod:`~sensorimotor_jax.config`'s; its checks are :mod:`~sensorimotor_jax.run_checks`'s,
its memory estimates and measurements :mod:`~sensorimotor_jax.memory`'s (all re-exported here).

On disk, a run writes only a streamed run's spool, counts store and kept blocks
(``RunOptions.work_dir``), and the program caches when they are enabled
(:mod:`~sensorimotor_jax.program_cache`); the Hydra app (:mod:`sensorimotor_jax.app`)
saves and plots the result.
"""

from __future__ import annotations

import concurrent.futures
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

from sensorimotor_jax.config import ExperimentConfig, RunOptions
from sensorimotor_jax.counts import BACKENDS, Counter, counter
from sensorimotor_jax.counts_store import check_store_destination
from sensorimotor_jax.distributed import device_mesh
from sensorimotor_jax.exploration import (
    Progress,
    explore,
    fixation_states,
    sample_views,
)
from sensorimotor_jax.features import KEPT_BLOCKS as FEATURE_BLOCKS
from sensorimotor_jax.features import feature_groups, feature_matches
from sensorimotor_jax.information import normalized_mutual_information
from sensorimotor_jax.kmeans import fit_prototypes
from sensorimotor_jax.map_continuity import continuity_map
from sensorimotor_jax.map_structure import argmax_couplings, structure_map
from sensorimotor_jax.memory import (
    StageTimer,
    estimate_memory,
    estimate_stage_memory,
    memory_budget,
    peak_rss_mib,
    peak_rss_since_reset_mib,
    release_free_memory,
    reset_peak_rss,
    table_rows,
)
from sensorimotor_jax.metrics import coupling_metrics, exploration_metrics, run_metrics
from sensorimotor_jax.program_cache import stage
from sensorimotor_jax.retina import RetinaLayout, position_bounds, saccade_geometry
from sensorimotor_jax.run_checks import (
    Checked,
    check_config,
    check_distinct_samples,
    check_options,
    check_run,
    check_views,
)
from sensorimotor_jax.run_dir import RunDirLock
from sensorimotor_jax.search import SearchTrials, run_search, search_policy
from sensorimotor_jax.search import kept_blocks as search_blocks
from sensorimotor_jax.sensor import Sensor, init_sensor, readout_tables
from sensorimotor_jax.statistics import BlockStatistics, block_statistics
from sensorimotor_jax.statistics_store import StatisticsStore
from sensorimotor_jax.streaming import (
    Spool,
    is_spooled,
    narrow_counts,
    reduce_slabs,
    slab_memory,
)
from sensorimotor_jax.worlds import Environments, as_world

log = logging.getLogger(__name__)

__all__ = [
    "Checked", "ExperimentConfig", "Information", "Keys", "RunOptions", "RunResult", "Setup", "Warmup", "run", "warmup",
    "check_run", "check_config", "check_options", "set_up", "stage_keys", "host_seed",
    "check_distinct_samples", "check_views", "estimate_memory", "estimate_stage_memory", "memory_budget",
    "explored_images", "explored_environments", "peak_rss_mib", "peak_rss_since_reset_mib",
    "reset_peak_rss", "release_free_memory",
]


class RunResult(NamedTuple):
    """What a run learned and measured.

    config: the :class:`ExperimentConfig`.
    saccades: (Q, 2) content displacements.
    sensor: the :class:`~sensorimotor_jax.sensor.Sensor`.
    prototypes: per layer, (A_l, N_l, d_l) K-means centres.
    counts: (Q, S, S) int64 transition counts (host NumPy); for a streamed run a lazy
      :class:`~sensorimotor_jax.streaming.StreamedCounts` of its store (``np.asarray`` reads it whole).
    mutual_information: (Q, A, A) float32.
    search: the :class:`~sensorimotor_jax.search.SearchTrials`.
    metrics: scalar metrics (:func:`~sensorimotor_jax.metrics.run_metrics`).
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


# The driver decides where jit goes: one program per stage instead of op-by-op dispatch.
_init_sensor = stage(init_sensor, static_argnames=("layout",))
_readout_tables = stage(readout_tables, static_argnames=("layout",))
_fit = stage(fit_prototypes, static_argnames=("layout", "max_iter"))
_mutual_information = stage(normalized_mutual_information, static_argnames=("n_states",))
_block_statistics = stage(block_statistics, static_argnames=("n_states",))
_run_search = run_search  # staged where it is defined


class Warmup:
    """Programs being compiled (or loaded) ahead of their stages, on background threads (one, and
    one for the ``aside`` jobs).

    XLA releases the GIL while it compiles or deserialises an executable, so the stages
    before them go on meanwhile; a stage whose program is still being prepared waits for
    it instead of compiling it twice. The thread is not a daemon: an exit while XLA
    compiles on a daemon thread can abort the interpreter.
    """

    def __init__(self, jobs: list[tuple[str, Callable[[], Any]]], aside: list[tuple[str, Callable[[], Any]]] = ()):
        self.seconds: dict[str, float] = {}
        # ``aside``: jobs on a second thread, e.g. the first stage's, not to wait behind K-means
        self._threads = [threading.Thread(target=self._work, args=(j,), name=name)
                         for j, name in ((jobs, "warmup"), (aside, "warmup-aside")) if j]
        for thread in self._threads:
            thread.start()

    def _work(self, jobs) -> None:
        for name, job in jobs:
            t0 = time.perf_counter()
            try:
                job()
            except Exception as e:  # left to the real call, which raises it properly
                log.debug("warming up %s failed (%s); its stage compiles it", name, e)
            self.seconds[name] = time.perf_counter() - t0

    def join(self) -> dict[str, float]:
        """Wait for the threads; seconds each job took (they overlapped the stages)."""
        for thread in self._threads:
            thread.join()
        return dict(self.seconds)


def warmup(config: ExperimentConfig, options: RunOptions = RunOptions(), *, fit_prototypes: bool = True) -> Warmup:
    """Start preparing a run's slow programs in the background; pass the result to :func:`run`.

    Prepares the sensor's programs (the first stage's), K-means (the largest program; not
    when ``fit_prototypes`` is False, e.g. when prototypes come from a checkpoint), loads the
    numba counting kernel when the run may count with it, and prepares the information stage's
    programs.

    Returns:
      A :class:`Warmup`; :func:`run` joins it at its end and reports its times.
    """
    layout = config.layout
    k_struct = jax.eval_shape(jax.random.key, 0)  # only the keys' shape and dtype matter here (nothing compiled)

    def sensor():  # the first stage's programs, beside K-means's
        _init_sensor.prepare(k_struct, layout=layout)
        _readout_tables.prepare(jax.eval_shape(functools.partial(init_sensor, layout=layout), k_struct), layout=layout)

    jobs = []
    if fit_prototypes:
        samples = tuple(jax.ShapeDtypeStruct((len(rfs), config.kmeans_samples, layout.layer_dim(layer)), jnp.float32)
                        for layer, rfs in enumerate(layout.rfs_of_layer))
        jobs.append(("kmeans", lambda: _fit.prepare(k_struct, samples, layout=layout, max_iter=config.kmeans_max_iter,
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
    return Warmup(jobs, aside=[("sensor", sensor)])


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
    """A NumPy seed (an int in [0, 2^32)) drawn from ``key``, for the stages that draw on the host.

    ``int(jax.random.bits(key, dtype=jnp.uint32))``; for a threefry key (JAX's default) it is
    hashed on the host (:func:`_threefry2x32`), without the five tiny programs JAX compiles for it.
    """
    data = _threefry_key_data(key)
    if data is None:
        return int(jax.random.bits(key, dtype=jnp.uint32))
    x0, x1 = _threefry2x32(int(data[0]), int(data[1]), 0, 0)
    return x0 ^ x1  # the partitionable bits of shape (): counter 0, both words xor-ed


def _threefry_key_data(key) -> np.ndarray | None:
    """The (2,) uint32 data of a concrete threefry key (typed or raw), or None for anything else."""
    if isinstance(key, jax.core.Tracer) or not jax.config.jax_threefry_partitionable:
        return None
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if key.shape != () or str(jax.random.key_impl(key)) != "threefry2x32":
            return None
        key = jax.random.key_data(key)
    elif jax.config.jax_default_prng_impl != "threefry2x32":
        return None
    data = np.asarray(key)
    return data if data.shape == (2,) and data.dtype == np.uint32 else None


def _threefry2x32(k0: int, k1: int, x0: int, x1: int) -> tuple[int, int]:
    """The Threefry-2x32 hash of the counter words (x0, x1) under the key (k0, k1), as JAX computes it."""
    mask, rotations = 0xFFFFFFFF, ((13, 15, 26, 6), (17, 29, 16, 24))
    ks = (k0, k1, k0 ^ k1 ^ 0x1BD11BDA)
    x0, x1 = (x0 + ks[0]) & mask, (x1 + ks[1]) & mask
    for i in range(5):
        for r in rotations[i % 2]:
            x0 = (x0 + x1) & mask
            x1 = (((x1 << r) | (x1 >> (32 - r))) & mask) ^ x0
        x0, x1 = (x0 + ks[(i + 1) % 3]) & mask, (x1 + ks[(i + 2) % 3] + i + 1) & mask
    return x0, x1


def stage_keys(key: jax.Array) -> Keys:
    """The run's key split once into one key per stage (:class:`Keys`).

    Under JAX's default (partitionable) threefry, a split's keys do not depend on how many
    are split off, so the first seven are those the run has always drawn with.
    """
    return Keys(*_split_keys(key, n=len(Keys._fields)))


@functools.partial(stage, static_argnames="n")
def _split_keys(key: jax.Array, *, n: int) -> tuple[jax.Array, ...]:
    """``jax.random.split(key, n)`` as n keys, one program (op by op, the split and its unstacking compiled 3)."""
    return tuple(jax.random.split(key, n))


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
    log.info("k-means done (inertia per layer: %s)", [f"{np.asarray(s.inertia).sum(dtype=np.float64):.4g}"
                                                       for s in states])  # on the host: no op-by-op compile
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
                on_progress(progress._replace(counts=counts.total(progress.counts, narrow=True)), env_done,
                            host_centroids())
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

    keep = FEATURE_BLOCKS | search_blocks(config.layout) | plots.kept_blocks(config.layout, setup.saccades)
    out = reduce_slabs(config.layout, setup.saccades, sink, totals, backend=counts.name,
                       store_path=work_dir / "counts.zarr", n_saccades_total=config.n_saccades * config.n_environments,
                       memory_bytes=int(options.counts_memory_gb * 2**30),
                       mutual_information=functools.partial(_mutual_information, n_states=n_states),
                       block_statistics=functools.partial(_block_statistics, n_states=n_states),
                       statistics_store=functools.partial(StatisticsStore, work_dir / "statistics.zarr",
                                                          config.n_motors, config.layout.n_rf), keep=keep,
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

    def fixations(e):  # dispatched, not waited for; device_put: jnp.asarray compiles a program per host array
        image = np.zeros(shape, np.uint8)
        image[: setup.envs.shapes[e, 0], : setup.envs.shapes[e, 1]] = setup.envs.image(e)
        image, hi = jax.device_put((image, np.asarray(setup.his[e], np.int32)))
        return fixation_states(jax.random.fold_in(key, e), image, setup.readout, centroids, hi, layout=layout,
                               n=config.n_fixations, lo=setup.margin)

    pending = fixations(0) if config.n_environments else None
    for e in range(config.n_environments):
        states = pending
        pending = fixations(e + 1) if e + 1 < config.n_environments else None  # senses while e is counted
        states = np.asarray(states)
        state = stay.update(state, states, states, motor, validate=False)
    return stay.total(state)[0]


def _in_background(fn: Callable, *args) -> concurrent.futures.Future:
    """``fn(*args)`` computed on a thread while the run goes on (XLA and the numba counting kernel
    release the GIL); the future's ``result()`` waits for it and raises what it raised. The
    executor's thread is joined at exit, as :class:`Warmup`'s."""
    pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=f"background-{fn.__name__}")
    future = pool.submit(fn, *args)
    pool.shutdown(wait=False)  # the job still runs; the thread ends with it
    return future


def _maps(layout: RetinaLayout, stats: BlockStatistics, stay: np.ndarray, graph, slab: int | None = None):
    """(structure map, continuity map) of the visual field.

    The structure map is fitted to the argmax-z coupling of every (q, a) that the coupling
    graph (``graph``, [q, a, b] rows significant under Benjamini-Yekutieli) holds: a (q, a)
    whose content leaves the retina has no partner, and its argmax is noise that the map
    would otherwise have to trim. Without enough of them for a layout, every argmax
    coupling is used. ``stats.z`` is read ``slab`` saccades at a time.
    """
    couplings, weights = argmax_couplings(stats.z, slab=slab)
    shape = tuple(stats.z.shape)
    keep = np.isin(np.ravel_multi_index(tuple(couplings.T), shape),
                   np.ravel_multi_index(tuple(np.asarray(graph, np.int64).reshape(-1, 3).T), shape))
    try:
        structure = structure_map(couplings[keep], layout.n_rf, shape[0], weights[keep])
    except ValueError:  # too few significant couplings for a 2-D layout
        structure = structure_map(couplings, layout.n_rf, shape[0], weights)
    return structure, continuity_map(stay, layout.rf_n_states)


def _timed_search(*args) -> tuple[SearchTrials, float]:
    """(:func:`_search` of ``args``, its seconds)."""
    t0 = time.perf_counter()
    trials = _search(*args)
    return trials, time.perf_counter() - t0


def _search(config: ExperimentConfig, keys: Keys, setup: Setup, centroids, mi, counts) -> SearchTrials:
    layout = config.layout
    search_env = np.asarray(as_world(config.environment).search_image(keys.search_env))
    hi = position_bounds(search_env.shape, layout, setup.margin, ["the search image"])[0]
    policy = search_policy(mi, counts, layout, setup.saccades)
    env, shifts = jax.device_put((search_env, setup.shifts))  # jnp.asarray compiles a program per host array
    trials = _run_search(keys.search, env, setup.readout, centroids, shifts,
                         policy, layout=layout, n_trials=config.search_trials, lo=setup.margin,
                         hi=int(hi[0]) if hi[0] == hi[1] else (int(hi[0]), int(hi[1])),
                         max_saccades=config.search_max_saccades)
    return jax.tree.map(np.asarray, trials)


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
    on_stage: Callable[[str, dict], None] | None = None,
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
        ``progress.counts`` is then the (Q, S, S) integer totals (int32 while they fit, else
        int64; an array of its own), or for a streamed run the
        :class:`~sensorimotor_jax.streaming.SpoolState` of its spool in ``options.work_dir``.
      progress_every: chunks between those calls within an environment (None: only at
        the end of each environment).
      progress_bar: show the exploration bar (None: only on a terminal).
      warm: a :func:`warmup` started for this run; its times are reported as
        ``timings["warmup_<job>"]`` (they overlap the stages).
      checked: :func:`check_run` of this ``config`` and ``options`` (the same objects), e.g.
        by a caller that checked them before starting a warm-up: they are not checked again.
      on_stage: called as ``on_stage(name, outputs)`` as soon as a stage's outputs exist (e.g. to
        draw figures meanwhile): ``"information"`` with ``saccades``, ``sensor``, ``prototypes``,
        ``counts`` and ``mutual_information``; ``"feature_matches"`` with ``feature_matches``;
        ``"grounding"`` with ``structure_map`` and ``continuity_map``. The result is the same.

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
                    progress_bar, warm, on_stage)
    own = options.work_dir is None
    work_dir = Path(tempfile.mkdtemp(prefix="sensorimotor_jax-") if own else options.work_dir)
    lock = None
    try:
        lock = RunDirLock(work_dir, name=WORK_LOCK, what="RunOptions.work_dir", hint=WORK_DIR_HINT).acquire()
        check_store_destination(work_dir / "counts.zarr")  # before the exploration, not after it
        result = _run(config, keys, mesh, slab, work_dir, options, resume, prototypes, on_progress,
                      progress_every, progress_bar, warm, on_stage)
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
         progress_bar, warm, on_stage=None) -> RunResult:
    """:func:`run` after its checks, the paper's stages in order; a streamed run's ``work_dir``
    is locked by the caller (None: one table)."""
    layout, timed = config.layout, StageTimer(options.stage_peaks)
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
    # The stay counts need only the prototypes: they are counted on a thread through the search and the
    # feature matches (host NumPy, mostly), which leaves the grounding the rest of its time.
    stay_counts = _in_background(_stay_counts, config, keys.fixations, setup, centroids)
    stage_done = on_stage or (lambda name, outputs: None)
    stage_done("information", {"saccades": setup.saccades, "sensor": setup.sensor, "prototypes": host_centroids(),
                               "counts": info.counts, "mutual_information": info.mutual_information})
    # The search needs none of the grounding: it runs on a thread beside it (its programs, XLA's,
    # release the GIL), unless each stage's own peak memory is measured (the stages then take turns).
    search = (config, keys, setup, centroids, info.mutual_information, info.counts)
    searched = None
    if options.stage_peaks:
        with timed("search"):
            trials = _search(*search)
    else:
        searched = _in_background(_timed_search, *search)
    with timed("grounding"):
        matches = feature_matches(info.counts, host_centroids(), setup.sensor, layout, setup.saccades)
        stage_done("feature_matches", {"feature_matches": matches})
        groups = feature_groups(matches, layout, seed=host_seed(keys.shuffles))
        stay = stay_counts.result()
        coupling = coupling_metrics(info.statistics, layout, setup.saccades, slab=slab)
        structure, continuity = _maps(layout, info.statistics, stay, coupling["coupling_graph"], slab)
        if searched is not None:
            trials, search_seconds = searched.result()  # done long before, as a rule
    if searched is not None:
        timed.beside("search", search_seconds, within="grounding")
    stage_done("grounding", {"structure_map": structure, "continuity_map": continuity})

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
