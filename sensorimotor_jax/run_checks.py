"""Checks that refuse, before any heavy work, a run that cannot run: :func:`check_run`.

Each raises a ValueError of one line that names the parameter (``ExperimentConfig.n_saccades``,
``RunOptions.devices``, ``RetinaLayout.n_states``) and says what to change.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from sensorimotor_jax._checks import is_integer
from sensorimotor_jax.config import (
    _INT_FIELDS,
    MAX_ENVIRONMENT_PIXELS,
    MAX_KMEANS_ITER,
    MAX_SACCADES_PER_ENVIRONMENT,
    ExperimentConfig,
    RunOptions,
)
from sensorimotor_jax.counts import BACKENDS, backend_names
from sensorimotor_jax.memory import estimate_memory, memory_budget
from sensorimotor_jax.program_cache import stage
from sensorimotor_jax.retina import SACCADE_SETS, RetinaLayout, position_bounds, saccade_geometry
from sensorimotor_jax.sensor import init_sensor, readout_tables
from sensorimotor_jax.worlds import Environments, ImageStack, Sizes, as_world

__all__ = ["Checked", "check_run", "check_config", "check_options", "check_views", "check_distinct_samples"]

# Which pixels each RF reads (check_views): its programs.
_init_sensor = stage(init_sensor, static_argnames=("layout",))
_readout_tables = stage(readout_tables, static_argnames=("layout",))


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


def _projection(d: int) -> np.ndarray:
    """(d,) float64 weights of irrational ratios (no random draw): distinct rows of small
    integers project to distinct values but for a measure-zero set, and an RF that seems
    to have too few is counted exactly, so no result depends on them."""
    return np.sqrt(np.arange(2, d + 2, dtype=np.float64)) % 1.0 + 0.5


_FIRST_SAMPLES = 2048  # check_distinct_samples looks at these first


def check_distinct_samples(samples, layout: RetinaLayout, n_positions: int | None = None) -> None:
    """Refuse K-means when an RF saw fewer distinct sensory vectors than it has states.

    Args:
      samples: per layer, (A_l, n, d_l) sensory vectors.
      layout: the retina.
      n_positions: distinct retina positions the environment allows (for the message).

    Raises:
      ValueError: naming the first such RF (paper numbering) and what to change.
    """
    for layer, x in enumerate(samples):
        k = layout.n_states[layer]
        x = np.asarray(x)
        # Distinct rows via a projection (equal rows project equal, so never more than distinct), exact if low;
        # first of the first samples only (as many distinct there are as many in all), which nearly always pass.
        for m in dict.fromkeys((min(_FIRST_SAMPLES, x.shape[1]), x.shape[1])):
            h = np.sort(np.asarray(x[:, :m], np.float64) @ _projection(x.shape[-1]), axis=1)
            few = np.flatnonzero(1 + np.count_nonzero(np.diff(h, axis=1), axis=1) < k)
            if not len(few):
                break
        for pos in few:
            n_distinct = len(np.unique(np.asarray(x[pos], np.float64), axis=0))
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
