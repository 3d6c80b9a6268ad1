"""Motor babbling: random saccades over environments, encoded and quantised to states.

The work is split into fixed-size chunks (a :class:`Schedule`); each chunk is one jitted
call that draws positions and saccades, reads only the sampled pixels, encodes them and
finds each RF's nearest prototype. A driver (:func:`explore_sensed`,
:func:`explore_mapped`) adds the transitions to a counter and yields a
:class:`Progress` at each report point; the caller owns checkpoints and progress bars.
Only one chunk of views exists at a time. Saccade ``t`` of environment ``e`` is drawn
from the key ``fold_in(fold_in(key, e), t)``, so the counts do not depend on the chunk
size or the number of devices, and a run can resume at any chunk boundary.

With a :func:`state_map` of the environment, a saccade's transition depends only on its
(saccade, pre-saccadic position) pair, so the chunks only tally those pairs
(:func:`saccade_histogram`) and each distinct pair is counted once with its multiplicity:
the counting then costs at most Q (H - R + 1)^2 rows per environment, however many
saccades it has.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Iterator
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, PRNGKeyArray, UInt8

from sensorimotor_jax._checks import check_array, check_key, is_integer
from sensorimotor_jax.counts import mapped_updates
from sensorimotor_jax.distributed import place
from sensorimotor_jax.kmeans import nearest_prototype
from sensorimotor_jax.program_cache import stage
from sensorimotor_jax.retina import RetinaLayout, position_bounds
from sensorimotor_jax.sensor import Readout, encode, sense
from sensorimotor_jax.worlds import Environments, ImageStack, image_pixels

log = logging.getLogger(__name__)

__all__ = [
    "Transitions",
    "quantise",
    "sample_positions",
    "uniform_view_map",
    "sample_sensory_vectors",
    "state_map",
    "use_state_map",
    "explore_chunk",
    "expected_repeat_fraction",
    "saccade_histogram",
    "histogram_transitions",
    "Progress",
    "Schedule",
    "schedule",
    "explore_sensed",
    "explore_mapped",
    "explore",
    "run_to_end",
]


class Transitions(NamedTuple):
    """One chunk of saccades.

    pre, post: (T, A) int32 states of every RF before and after each saccade.
    motor: (T,) int32 saccade index.
    n_uniform: () int32 views (pre and post) in which every pixel is equal.
    """

    pre: Int[Array, "t rf"]
    post: Int[Array, "t rf"]
    motor: Int[Array, " t"]
    n_uniform: Int[Array, ""]


def quantise(
    sensed: tuple[Float[Array, "rf t d"], ...],
    centroids: tuple[Float[Array, "rf k d"], ...],
    layout: RetinaLayout,
) -> Int[Array, "t a"]:
    """Nearest-prototype state of every RF, in retina order.

    Args:
      sensed: per layer, (A_l, T, d_l) sensory vectors.
      centroids: per layer, (A_l, N_l, d_l) prototypes.
      layout: the retina.

    Returns:
      (T, A) int32 states.

    Raises:
      ValueError: unless both are per-layer tuples of finite float arrays of the shapes above
        (one T for every layer; values checked on concrete input only).
    """
    _check_quantise(sensed, centroids, layout)
    labels = jnp.concatenate([nearest_prototype(x, c) for x, c in zip(sensed, centroids)], axis=0)
    inverse = np.argsort(np.concatenate(layout.rfs_of_layer))
    return labels[inverse].T


def _check_quantise(sensed, centroids, layout: RetinaLayout) -> None:
    for name, x in (("sensed", sensed), ("centroids", centroids)):
        if not isinstance(x, tuple | list) or len(x) != layout.n_layers:
            raise ValueError(f"{name} must be a tuple of {layout.n_layers} per-layer arrays; got "
                             f"{len(x) if isinstance(x, tuple | list) else type(x).__name__}.")
    t = None
    for layer, (x, c) in enumerate(zip(sensed, centroids)):
        a_l, d_l = len(layout.rfs_of_layer[layer]), layout.layer_dim(layer)
        t = check_array(f"sensed[{layer}]", x, (a_l, t, d_l)).shape[1]
        check_array(f"centroids[{layer}]", c, (a_l, layout.n_states[layer], d_l))


def sample_positions(key: PRNGKeyArray, n: int, lo: int, hi) -> Int[Array, "n 2"]:
    """(n, 2) int32 positions drawn uniformly and independently from [lo, hi]^2 (``hi`` an int),
    or from [lo, hi[0]] x [lo, hi[1]] (``hi`` a pair, or an (n, 2) array: one range per draw)."""
    high = hi + 1 if is_integer(hi) else jnp.broadcast_to(jnp.asarray(hi, jnp.int32) + 1, (n, 2))
    return jax.random.randint(key, (n, 2), lo, high).astype(jnp.int32)


@functools.partial(stage, static_argnames="size")
def uniform_view_map(env: UInt8[Array, "h w"], size: int) -> Array:
    """(H - size + 1, W - size + 1) bool: whether the size x size view at each corner is uniform."""
    x = env.astype(jnp.int32)

    def window(init, op):  # separable: the rows' extreme, then the columns' (2 size, not size^2, per pixel)
        rows = jax.lax.reduce_window(x, init, op, (size, 1), (1, 1), "VALID")
        return jax.lax.reduce_window(rows, init, op, (1, size), (1, 1), "VALID")

    return window(jnp.iinfo(jnp.int32).min, jax.lax.max) == window(jnp.iinfo(jnp.int32).max, jax.lax.min)


def sample_sensory_vectors(
    key: PRNGKeyArray,
    envs: UInt8[Array, "e h w"],
    readout: Readout,
    *,
    n_samples: int,
    lo: int,
    hi: int,
) -> tuple[Float[Array, "rf n d"], ...]:
    """Sensory vectors at random positions in random environments, for K-means.

    Args:
      key: PRNG key.
      envs: (E, H, W) environments.
      readout: sensor tables.
      n_samples: number of views.
      lo, hi: inclusive position range.

    Returns:
      Per layer, (A_l, n_samples, d_l) float32.
    """
    return sense(readout, envs, *_view_draws(key, envs.shape[0], hi, n=n_samples, lo=lo))


def _view_draws(key: PRNGKeyArray, n_env: int, hi, *, n: int, lo: int):
    """(n,) environment indices uniform over ``n_env`` and (n, 2) positions in
    [lo, hi]^2 (``hi`` an int) or in each drawn environment's [lo, hi[e, 0]] x [lo, hi[e, 1]]
    (``hi`` an (E, 2) array)."""
    k_env, k_pos = jax.random.split(key)
    env_index = jax.random.randint(k_env, (n,), 0, n_env)
    return env_index, sample_positions(k_pos, n, lo, hi if is_integer(hi) else hi[env_index])


_staged_view_draws = stage(_view_draws, static_argnames=("n_env", "n", "lo"))


_encode = stage(encode)
_STACKED_BYTES = 256 << 20  # images of one shape up to this size are sampled on the device, stacked


@functools.partial(stage, static_argnames=("n", "lo"))
def _stacked_views(key: PRNGKeyArray, images: UInt8[Array, "e h w"], readout: Readout, hi: Int[Array, "e 2"], *,
                   n: int, lo: int) -> tuple[Float[Array, "rf n d"], ...]:
    """:func:`sample_views` of (E, H, W) images: the same draws, gathered on the device."""
    return sense(readout, images, *_view_draws(key, images.shape[0], hi, n=n, lo=lo))


def sample_views(
    key: PRNGKeyArray, environments: Environments, readout: Readout, *, n_samples: int, lo: int, hi: np.ndarray,
) -> tuple[Float[Array, "rf n d"], ...]:
    """:func:`sample_sensory_vectors` over any :class:`~sensorimotor_jax.worlds.Environments`:
    the same draws and vectors for the same images, the pixels gathered on the host one
    image at a time (the images need not fit in memory together, nor share a size).

    Args:
      key: PRNG key.
      environments: the environments (their ``image(e)`` are sampled).
      readout: sensor tables.
      n_samples: number of views.
      lo: the positions' lower bound; hi: (E, 2) their upper bounds per image (:func:`position_bounds`).

    Returns:
      Per layer, (A_l, n_samples, d_l) float32.
    """
    shapes = np.asarray(environments.shapes)
    if getattr(environments, "in_memory", True) and (shapes == shapes[0]).all() and \
            environments.n * int(np.prod(shapes[0])) <= _STACKED_BYTES:  # one program on the stacked images
        images = np.stack([np.asarray(environments.image(e)) for e in range(environments.n)])
        return _stacked_views(key, jnp.asarray(images), readout, np.asarray(hi, np.int32), n=n_samples, lo=lo)
    env_index, pos = (np.asarray(x) for x in _staged_view_draws(key, environments.n, np.asarray(hi, np.int32),
                                                                 n=n_samples, lo=lo))
    rows = [np.asarray(r, np.int64) for r in readout.rows]
    cols = [np.asarray(c, np.int64) for c in readout.cols]
    pixels = [np.empty((r.shape[0], n_samples, r.shape[1]), np.uint8) for r in rows]
    order = np.argsort(env_index, kind="stable")  # the samples of each image together, in their order
    starts = np.searchsorted(env_index[order], np.arange(environments.n + 1))
    for e in range(environments.n):
        sel = order[starts[e]:starts[e + 1]]
        if not len(sel):
            continue
        image = np.ascontiguousarray(environments.image(e))
        w = image.shape[1]
        base = pos[sel, 0].astype(np.int64) * w + pos[sel, 1]  # one flat gather per layer (no 2-D fancy index)
        for out, r, c in zip(pixels, rows, cols):
            out[:, sel, :] = np.take(image.reshape(-1), base[None, :, None] + (r * w + c)[:, None, :])
    return _encode(readout, tuple(pixels))


@functools.partial(stage, static_argnames=("layout", "n", "lo"))
def fixation_states(
    key: PRNGKeyArray,
    image: UInt8[Array, "h w"],
    readout: Readout,
    centroids: tuple[Float[Array, "rf k d"], ...],
    hi: Int[Array, "2"],
    *,
    layout: RetinaLayout,
    n: int,
    lo: int,
) -> Int[Array, "n rf"]:
    """The states of every RF at ``n`` random fixations of one environment (no saccade).

    Counted pre against pre, these give the joint states of every pair of RFs at the same
    instant: the "stay" block that a map of the visual field from continuity needs.

    Args:
      key: PRNG key.
      image: (H, W) the environment looked at.
      readout, centroids, layout: the sensor tables, prototypes and retina (static).
      hi: (2,) int, the positions' inclusive upper bounds (row, col).
      n: fixations (static).
      lo: the positions' lower bound (static).

    Returns:
      (n, A) int32 states.
    """
    pos = sample_positions(key, n, lo, hi)
    return quantise(_sense_image(readout, image, pos), centroids, layout)


def _sense_image(readout: Readout, image, position) -> tuple[Float[Array, "rf t d"], ...]:
    return encode(readout, tuple(image_pixels(image, position, r, c) for r, c in zip(readout.rows, readout.cols)))


def _map_shape(envs: Array, layout: RetinaLayout) -> tuple[int, int]:
    return envs.shape[1] - layout.size_px + 1, envs.shape[2] - layout.size_px + 1


def use_state_map(n_saccades: int, env_size, layout: RetinaLayout) -> bool:
    """Whether a :func:`state_map` costs fewer views than sensing every saccade's two views.

    ``env_size``: the environments' side, or their (E, 2) (H, W) sizes (the map spans the largest).
    """
    if is_integer(env_size):
        return 2 * n_saccades >= (env_size - layout.size_px + 1) ** 2
    h, w = np.asarray(env_size, np.int64).reshape(-1, 2).max(axis=0)
    return 2 * n_saccades >= (h - layout.size_px + 1) * (w - layout.size_px + 1)


@functools.partial(stage, static_argnames=("layout", "block"))
def state_map(
    envs: UInt8[Array, "e h w"],
    env_index: Int[Array, ""],
    readout: Readout,
    centroids: tuple[Float[Array, "rf k d"], ...],
    *,
    layout: RetinaLayout,
    block: int = 20_000,
) -> Int[Array, "ph pw a"]:
    """The state of every RF at every retina position in one environment.

    Positions are integers and the sensor is deterministic, so a saccade's states are a
    lookup in this map: exploring with it gives the same transitions as sensing every
    view, at the cost of (H - R + 1) (W - R + 1) views per environment instead of two
    per saccade.

    Args:
      envs: (E, H, W) environments.
      env_index: () int, the environment mapped.
      readout: sensor tables.
      centroids: per layer, (A_l, N_l, d_l) prototypes.
      layout: the retina (static).
      block: views sensed at a time (static; bounds the memory like ``chunk_size``).

    Returns:
      (H - R + 1, W - R + 1, A) states (int16, or int32 past 32767 states), indexed by
      the retina's top-left pixel.
    """
    ph, pw = _map_shape(envs, layout)
    n = ph * pw
    n_blocks = -(-n // block)
    block = -(-n // n_blocks)  # equal blocks, at most n_blocks - 1 padded views
    dtype = jnp.int16 if max(layout.n_states) <= jnp.iinfo(jnp.int16).max else jnp.int32

    def one(b):
        flat = jnp.minimum(b * block + jnp.arange(block), n - 1)
        pos = jnp.stack([flat // pw, flat % pw], axis=1).astype(jnp.int32)
        env = jnp.full((block,), env_index, jnp.int32)
        return quantise(sense(readout, envs, env, pos), centroids, layout).astype(dtype)

    states = jax.lax.map(one, jnp.arange(n_blocks))
    return states.reshape(n_blocks * block, -1)[:n].reshape(ph, pw, -1)


@functools.partial(stage, static_argnames=("pixels", "layout", "chunk_size", "lo", "mesh"))
def explore_chunk(
    key: PRNGKeyArray,
    world: Any,
    uniform_map: Array | None,
    readout: Readout,
    centroids: tuple[Float[Array, "rf k d"], ...],
    shifts_px: Int[Array, "q 2"],
    start: Int[Array, ""],
    n_valid: Int[Array, ""],
    hi: Int[Array, "2"],
    *,
    layout: RetinaLayout,
    chunk_size: int,
    lo: int,
    pixels: Callable = image_pixels,
    mesh: jax.sharding.Mesh | None = None,
) -> Transitions:
    """One chunk of random saccades in one environment.

    Pre-saccadic positions are independent uniform draws over [lo, hi[0]] x [lo, hi[1]]
    (not a random walk), saccades are uniform over the Q saccades, and the post-saccadic
    position is the pre-saccadic one plus ``shifts_px[q]``.

    Args:
      key: PRNG key of the environment's exploration.
      world: what ``pixels`` reads: the (H, W) image (or a field's key; see
        :class:`~sensorimotor_jax.worlds.Environments`).
      uniform_map: (H - R + 1, W - R + 1) bool, from :func:`uniform_view_map` of the image;
        None: uniform views are not counted (``n_uniform`` 0).
      readout: sensor tables.
      centroids: per layer, (A_l, N_l, d_l) prototypes.
      shifts_px: (Q, 2) int32 sensor displacement of each saccade in pixels.
      start: () int, index of the chunk's first saccade within the environment.
      n_valid: () int, saccades of the chunk that count; the others get motor = Q
        (which the counting kernels ignore) and are left out of ``n_uniform``.
      hi: (2,) int, the positions' inclusive upper bounds (row, col).
      layout, chunk_size, lo: static.
      pixels: static, ``(world, position, rows, cols) -> (A, T, d)`` pixels
        (:func:`~sensorimotor_jax.worlds.image_pixels` for an image).
      mesh: optional 1-D device mesh; the chunk's saccades are split over its devices
        (chunk_size must be a multiple of the number of devices).

    Returns:
      :class:`Transitions` with T = chunk_size.
    """
    check_key(key)  # shapes and dtypes only: the values are traced
    check_array("shifts_px", shifts_px, (None, 2), kinds="iu")
    if pixels is image_pixels:
        check_array("world", world, (None, None), kinds="iuf")
    n_motors = shifts_px.shape[0]
    pos, motor = _draws(key, start, chunk_size, lo, hi, n_motors, mesh)
    post_pos = pos + shifts_px[motor]

    def states(p):
        return quantise(encode(readout, tuple(pixels(world, p, r, c) for r, c in zip(readout.rows, readout.cols))),
                        centroids, layout)

    pre, post = (_tiled(states, p, mesh is None) for p in (pos, post_pos))
    if uniform_map is None:
        uniform = jnp.zeros_like(motor)
    else:
        uniform = uniform_map[pos[:, 0], pos[:, 1]].astype(jnp.int32) + uniform_map[post_pos[:, 0], post_pos[:, 1]]
    return _transitions(pre, post, motor, uniform, n_valid, n_motors)


_TILE = 2048  # views sensed and quantised at a time in a chunk: their vectors stay in cache (NOTES.md v12)


def _tiled(fn: Callable, position: Int[Array, "t 2"], tiled: bool = True):
    """``fn(position)`` (outputs with a leading T axis), computed ``_TILE`` views at a time
    (in equal tiles, the last padded with copies of the last position); at once when not
    ``tiled`` (a mesh splits T across devices instead)."""
    t = position.shape[0]
    n_tiles = -(-t // _TILE)
    if not tiled or n_tiles == 1:
        return fn(position)
    tile = -(-t // n_tiles)
    padded = jnp.pad(position, ((0, n_tiles * tile - t), (0, 0)), mode="edge").reshape(n_tiles, tile, 2)
    out = jax.lax.map(fn, padded)
    return jax.tree.map(lambda x: x.reshape(n_tiles * tile, *x.shape[2:])[:t], out)


def _transitions(pre, post, motor, uniform, n_valid, n_motors: int) -> Transitions:
    """The chunk's :class:`Transitions`: saccades past ``n_valid`` get motor = Q and no uniform views."""
    valid = jnp.arange(motor.shape[0]) < n_valid
    return Transitions(pre, post, jnp.where(valid, motor, n_motors), jnp.sum(jnp.where(valid, uniform, 0)))


def _draws(key, start, chunk_size: int, lo: int, hi, n_motors: int, mesh=None):
    """Saccades start .. start + chunk_size - 1: (T, 2) int32 positions in [lo, hi[0]] x [lo, hi[1]]
    and (T,) int32 motors, split over ``mesh``'s devices when one is given."""
    keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key, start + jnp.arange(chunk_size))
    hi = jnp.broadcast_to(jnp.asarray(hi, jnp.int32), (2,))
    low, high = jnp.array([lo, lo, 0]), jnp.concatenate([hi + 1, jnp.array([n_motors], jnp.int32)])
    draws = jax.vmap(lambda k: jax.random.randint(k, (3,), low, high))(keys).astype(jnp.int32)
    pos, motor = draws[:, :2], draws[:, 2]
    if mesh is not None:
        split = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(mesh.axis_names[0]))
        pos, motor = (jax.lax.with_sharding_constraint(x, split) for x in (pos, motor))
    return pos, motor


@functools.partial(stage, static_argnames=("chunk_size", "lo"), donate_argnames="hist")
def saccade_histogram(
    key: PRNGKeyArray,
    hist: Int[Array, "q ph pw"],
    start: Int[Array, ""],
    n_valid: Int[Array, ""],
    hi: Int[Array, "2"],
    *,
    chunk_size: int,
    lo: int,
) -> Int[Array, "q ph pw"]:
    """Add one chunk's saccades to a tally of (saccade, pre-saccadic position) pairs.

    Draws the same saccades as :func:`explore_chunk` with the same arguments.

    Args:
      key: PRNG key of the environment's exploration.
      hist: (Q, H - R + 1, W - R + 1) int32 tally so far (consumed).
      start: () int, index of the chunk's first saccade within the environment.
      n_valid: () int, saccades of the chunk that count.
      hi: (2,) int, as in :func:`explore_chunk`.
      chunk_size, lo: static, as in :func:`explore_chunk`.

    Returns:
      The tally plus this chunk's pairs.
    """
    pos, motor = _draws(key, start, chunk_size, lo, hi, hist.shape[0])
    valid = (jnp.arange(chunk_size) < n_valid).astype(hist.dtype)
    return hist.at[motor, pos[:, 0], pos[:, 1]].add(valid)


def histogram_transitions(
    hist: np.ndarray, states: np.ndarray, shifts_px: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The distinct saccades of a tally, as weighted transitions (host NumPy).

    Args:
      hist: (Q, ph, pw) int tally from :func:`saccade_histogram`.
      states: (ph, pw, A) :func:`state_map` of the same environment.
      shifts_px: (Q, 2) int sensor displacement of each saccade.

    Returns:
      ``(pre, post, motor, weight, positions)``: (T, A) states before and after each
      distinct (saccade, position) pair, (T,) int32 saccades (in increasing order),
      (T,) int32 multiplicities and (T, 2) pre-saccadic positions, T = the number of
      nonzero cells of ``hist``.
    """
    motor, pos, weight = _histogram_pairs(hist)
    shifts = np.asarray(shifts_px)
    y, x = pos[:, 0], pos[:, 1]
    return states[y, x], states[y + shifts[motor, 0], x + shifts[motor, 1]], motor, weight, pos


def _replicate_on(mesh) -> Callable:
    """``tree -> tree`` placing every array on all of ``mesh``'s devices (identity without one).

    Inputs committed to one device (e.g. outputs of exported programs) cannot otherwise
    meet the mesh-sharded saccades of :func:`explore_chunk` in one program.
    """
    if mesh is None:
        return lambda tree: tree
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    return lambda tree: place(tree, replicated)  # also onto other processes' devices (jax.distributed)


class Progress(NamedTuple):
    """Where an exploration stands: the next environment and chunk, and what was counted.

    env, chunk: the next (environment, chunk) to explore; every earlier one is counted.
    counts: the sink's state (a :class:`~sensorimotor_jax.counts.CountsState` for a
      :class:`~sensorimotor_jax.counts.Counter`).
    n_uniform, n_views: views in which every pixel is equal, and views in all.
    """

    env: int
    chunk: int
    counts: Any
    n_uniform: int
    n_views: int


class Schedule(NamedTuple):
    """The exploration's chunks: ``n_saccades`` per environment in chunks of ``chunk_size``
    (the last one masked), pre-saccadic positions of environment ``e`` in
    [lo, hi[e, 0]] x [lo, hi[e, 1]] (``hi`` an (E, 2) int array)."""

    n_environments: int
    n_saccades: int
    chunk_size: int
    lo: int
    hi: np.ndarray

    @property
    def n_chunks(self) -> int:
        return -(-self.n_saccades // self.chunk_size)

    def n_valid(self, chunk: int) -> int:
        """Saccades of ``chunk`` that count (fewer in the last chunk)."""
        return min(self.chunk_size, self.n_saccades - chunk * self.chunk_size)

    def chunks(self, start: tuple[int, int] = (0, 0)) -> Iterator[tuple[int, int]]:
        """The chunk iterator: every (environment, chunk) from ``start`` on, in order."""
        for flat in range(start[0] * self.n_chunks + start[1], self.n_environments * self.n_chunks):
            yield divmod(flat, self.n_chunks)


def schedule(n_saccades: int, chunk_size: int, extents, layout: RetinaLayout, margin: int, multiple: int = 1,
             names=None) -> Schedule:
    """The checked :class:`Schedule` of an exploration of environments whose positions range
    over ``extents`` ((E, 2) (H, W), e.g. ``Environments.extents``).

    A ``chunk_size`` past ``n_saccades`` becomes ``n_saccades``, rounded up to a
    ``multiple`` (the mesh's devices): one chunk either way, so the same saccades and
    counts, but programs of the size the memory estimate assumes.

    Raises:
      ValueError: for sizes below 1, or an environment too small for the retina (named by
        ``names``).
    """
    if n_saccades < 1:
        raise ValueError(f"n_saccades must be >= 1; got {n_saccades}.")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1; got {chunk_size}.")
    hi = position_bounds(extents, layout, margin, names)
    chunk_size = min(int(chunk_size), -(-int(n_saccades) // int(multiple)) * int(multiple))
    return Schedule(len(hi), int(n_saccades), chunk_size, int(margin), hi)


class _EnvironmentData:
    """Per environment, its exploration key, world, uniform-view map (None where uniform views
    are not counted) and (optionally) state map, dispatched (not waited for) the first time
    it is asked for; two are kept at a time."""

    def __init__(self, key, envs: Environments, readout, centroids, layout, block: int, with_state_map: bool, place):
        self._args = key, envs, readout, centroids, layout, block, with_state_map, place
        self._cache: dict[int, tuple] = {}

    def __call__(self, e: int) -> tuple:
        key, envs, readout, centroids, layout, block, with_map, place = self._args
        if e not in self._cache:
            if len(self._cache) > 1:
                self._cache.pop(min(self._cache))
            world = place(envs.world(e))
            smap = state_map(world[None], jnp.int32(0), readout, centroids, layout=layout, block=block) \
                if with_map else None
            uniform = uniform_view_map(world, size=layout.size_px) if envs.uniform_views else None
            self._cache[e] = (place(_environment_key(key, np.int32(e))), world, place(uniform), smap)
        return self._cache[e]


@stage
def _environment_key(key: PRNGKeyArray, e: Int[Array, ""]) -> PRNGKeyArray:
    """Environment ``e``'s exploration key, ``fold_in(key, e)`` (one program, not op by op)."""
    return jax.random.fold_in(key, e)


def _report_points(plan: Schedule, every: int | None):
    """``(e, c) -> bool``: whether every chunk up to and including (e, c) is reported
    after it: the last chunk of each environment, and every ``every`` chunks within one
    (counted from where the driver started)."""
    every = every if every is not None and every > 0 else None
    since = 0

    def report(c: int) -> bool:
        nonlocal since
        since += 1
        if c == plan.n_chunks - 1 or (every is not None and since >= every):
            since = 0
            return True
        return False

    return report


def explore_sensed(
    key: PRNGKeyArray, envs: Environments, readout: Readout, centroids, shifts_px: np.ndarray, layout: RetinaLayout,
    sink, progress: Progress, plan: Schedule, *, progress_every: int | None = None,
) -> Iterator[Progress]:
    """The driver that senses every view: each chunk is one :func:`explore_chunk`, counted
    into ``sink`` while the next one computes.

    Args:
      key: PRNG key of the exploration; envs, readout, centroids, layout: as :func:`explore`.
      shifts_px: (Q, 2) int sensor displacement of each saccade in pixels.
      sink: a :class:`~sensorimotor_jax.counts.Counter` (or anything with its ``update``);
        on a mesh, ``sink.mesh`` splits each chunk's saccades over its devices.
      progress: where to start (its ``counts`` is the sink's state, consumed).
      plan: the :class:`Schedule`.
      progress_every: chunks between reports within an environment (None: only at its end).

    Yields:
      A :class:`Progress` at each report point: the end of every environment, and every
      ``progress_every`` chunks within one.
    """
    mesh = getattr(sink, "mesh", None)
    place = _replicate_on(mesh)
    readout, centroids, shifts = place((readout, centroids, jnp.asarray(shifts_px, jnp.int32)))
    data = _EnvironmentData(key, envs, readout, centroids, layout, plan.chunk_size, False, place)
    report = _report_points(plan, progress_every)
    his = place(jnp.asarray(plan.hi, jnp.int32))

    def launch(e, c):
        env_key, world, uniform, _ = data(e)
        return explore_chunk(
            env_key, world, uniform, readout, centroids, shifts, jnp.int32(c * plan.chunk_size),
            jnp.int32(plan.n_valid(c)), his[e], pixels=envs.pixels, layout=layout, chunk_size=plan.chunk_size,
            lo=plan.lo, mesh=mesh)

    tasks = plan.chunks((progress.env, progress.chunk))
    task = next(tasks, None)
    pending = None if task is None else launch(*task)
    state, n_uniform, n_views = progress.counts, progress.n_uniform, progress.n_views
    while task is not None:
        (e, c), current = task, pending
        task = next(tasks, None)
        pending = None if task is None else launch(*task)  # computes while this one is counted
        valid = plan.n_valid(c)
        state = sink.update(state, current.pre, current.post, current.motor, validate=False, n_valid=valid)
        n_uniform, n_views = n_uniform + int(current.n_uniform), n_views + 2 * valid
        if report(c):
            yield Progress(*_next_chunk(plan, e, c), state, n_uniform, n_views)


def explore_mapped(
    key: PRNGKeyArray, envs, readout: Readout, centroids, shifts_px: np.ndarray, layout: RetinaLayout, sink,
    progress: Progress, plan: Schedule, *, progress_every: int | None = None,
) -> Iterator[Progress]:
    """The driver that looks the states up in a :func:`state_map` of each environment.

    The chunks only tally their (saccade, position) pairs (:func:`saccade_histogram`);
    at each report point the distinct pairs are counted with their multiplicities
    (:func:`histogram_transitions`), in pieces of ``chunk_size`` rows: by the sink's
    ``update_mapped`` when it has one (:meth:`~sensorimotor_jax.counts.Counter.update_mapped`,
    the rows looked up in the map), else by its ``update``. Same arguments and reports as
    :func:`explore_sensed`, and the same counts.
    """
    place = _replicate_on(getattr(sink, "mesh", None))
    readout, centroids = place((readout, centroids))
    data = _EnvironmentData(key, envs, readout, centroids, layout, plan.chunk_size, True, place)
    report = _report_points(plan, progress_every)
    shifts_px = np.asarray(shifts_px)
    # Host scalars and rows, not device ones: no op-by-op program per chunk (nor its compile in a new process).
    his = np.asarray(plan.hi, np.int32)
    state, n_uniform, n_views = progress.counts, progress.n_uniform, progress.n_views
    hist = None
    for e, c in plan.chunks((progress.env, progress.chunk)):
        env_key, _, uniform, smap = data(e)
        if hist is None:
            hist = np.zeros((len(shifts_px), *uniform.shape), np.int32)
        hist = saccade_histogram(env_key, hist, np.int32(c * plan.chunk_size), np.int32(plan.n_valid(c)), his[e],
                                 chunk_size=plan.chunk_size, lo=plan.lo)
        n_views += 2 * plan.n_valid(c)
        if not report(c):
            continue
        if c == plan.n_chunks - 1 and e + 1 < plan.n_environments:
            data(e + 1)  # the next map computes while this one is counted
        motor, pos, weight = _histogram_pairs(hist)
        hist = None
        u, sh = np.asarray(uniform), shifts_px[motor]
        n_uniform += int(np.sum(weight * (u[pos[:, 0], pos[:, 1]].astype(np.int64)
                                          + u[pos[:, 0] + sh[:, 0], pos[:, 1] + sh[:, 1]])))
        # A counter looks the rows up itself (update_mapped); other sinks (a spool) get them batch by batch.
        update = getattr(sink, "update_mapped", None) or functools.partial(mapped_updates, sink.update)
        state = update(state, np.asarray(smap), motor, pos[:, 0], pos[:, 1], weight, shifts_px, block=plan.chunk_size)
        yield Progress(*_next_chunk(plan, e, c), state, n_uniform, n_views)


def _histogram_pairs(hist) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The nonzero cells of a (Q, ph, pw) tally: (T,) int32 saccades (increasing), (T, 2)
    positions and (T,) int32 multiplicities, in :func:`histogram_transitions`' order."""
    hist = np.asarray(hist)
    motor, y, x = np.nonzero(hist)
    return motor.astype(np.int32), np.stack([y, x], axis=1), hist[motor, y, x].astype(np.int32)


def _next_chunk(plan: Schedule, e: int, c: int) -> tuple[int, int]:
    return (e + 1, 0) if c == plan.n_chunks - 1 else (e, c + 1)


def explore(
    key: PRNGKeyArray,
    envs: Environments | UInt8[Array, "e h w"],
    readout: Readout,
    centroids: tuple[Float[Array, "rf k d"], ...],
    shifts_px: np.ndarray,
    layout: RetinaLayout,
    sink,
    progress: Progress | None = None,
    *,
    n_saccades: int,
    chunk_size: int,
    margin: int,
    progress_every: int | None = None,
    states: bool | None = None,
) -> Iterator[Progress]:
    """Explore every environment for ``n_saccades`` saccades and count the transitions.

    Picks the driver (:func:`explore_sensed` or :func:`explore_mapped`) and runs it; the
    counts are those of every saccade, one by one, either way. The caller owns the
    checkpoints and the progress bar: iterate, and the last :class:`Progress` is the result.

    Args:
      key: PRNG key of the exploration.
      envs: the :class:`~sensorimotor_jax.worlds.Environments`, explored one after the other
        (or an (E, H, W) image array: an :class:`~sensorimotor_jax.worlds.ImageStack` of it).
      readout, centroids, layout: the sensor tables, prototypes and retina.
      shifts_px: (Q, 2) int sensor displacement of each saccade in pixels.
      sink: the :class:`~sensorimotor_jax.counts.Counter` to count with.
      progress: where to resume (its ``counts`` is the sink's state, consumed); None: from
        the start, with ``sink.init()``.
      n_saccades: saccades per environment.
      chunk_size: saccades per jitted chunk (static shape; the last chunk is masked; at most
        n_saccades, rounded up to the mesh's devices: see :func:`schedule`).
      margin: pixels kept free around the retina for the saccades.
      progress_every: chunks between reports within an environment (None or < 1: only
        at the end of each environment).
      states: look the states up in a :func:`state_map` of each environment instead of
        sensing every view; None: when that is cheaper (:func:`use_state_map`) and the
        environments allow it (``envs.state_maps``).

    Returns:
      The driver, an iterator that yields a :class:`Progress` whenever every chunk up to
      it is counted (e.g. to write a checkpoint): after the last chunk of each
      environment, and every ``progress_every`` chunks within one.

    Raises:
      ValueError: for sizes below 1 or an environment too small for the retina, a bad key,
        environments that are not an (E, H, W) real array or an ``Environments``, saccades that
        are not a (Q, 2) integer array of displacements within ``margin``, or a state map
        asked of environments without one (at once, not on the first ``next``).
    """
    check_key(key)
    if not isinstance(envs, Environments):
        envs = ImageStack(check_array("envs", envs, (None, None, None), kinds="iubf"))
    for name, v in (("n_saccades", n_saccades), ("chunk_size", chunk_size), ("margin", margin)):
        if not is_integer(v):
            raise ValueError(f"{name} must be an integer; got {v!r}.")
    shifts = np.asarray(check_array("shifts_px", shifts_px, (None, 2), kinds="iu"))
    if shifts.shape[0] < 1 or margin < 0 or (shifts.size and np.abs(shifts.astype(np.float64)).max() > margin):
        raise ValueError(f"shifts_px must hold Q >= 1 saccades of at most margin = {margin} px each way (a larger "
                         f"one would leave the environment); got {shifts.shape[0]} with largest "
                         f"{np.abs(shifts.astype(np.float64)).max(initial=0):.0f} px.")
    mesh = getattr(sink, "mesh", None)
    multiple = 1 if mesh is None else mesh.devices.size
    plan = schedule(n_saccades, chunk_size, envs.extents, layout, margin, multiple, envs.names)
    if states and not envs.state_maps:
        n_pos = float(np.prod(envs.extents[0] - layout.size_px + 1))
        raise ValueError(f"these environments ({type(envs).__name__}) have {n_pos:.3g} retina positions each: they "
                         f"cannot have a state map; use RunOptions.state_map=None or False.")
    if progress is None:
        progress = Progress(0, 0, sink.init(), 0, 0)
    if states is None:
        states = envs.state_maps and use_state_map(n_saccades, envs.extents, layout)
    if states:
        return explore_mapped(key, envs, readout, centroids, shifts_px, layout, sink, progress, plan,
                              progress_every=progress_every)
    return explore_sensed(key, envs, readout, centroids, shifts_px, layout, sink, progress, plan,
                          progress_every=progress_every)


def expected_repeat_fraction(n_saccades: int, n_positions: int) -> float:
    """The expected fraction of saccades whose pre-saccadic position an earlier saccade of the
    same environment already had, for ``n_saccades`` uniform draws from ``n_positions``:
    ``1 - P (1 - (1 - 1/P)^n) / n`` (about n / 2P while n << P).

    Args:
      n_saccades: saccades per environment (>= 1).
      n_positions: retina positions they are drawn from, ``(hi - lo + 1)^2`` (>= 1).
    """
    n, p = float(n_saccades), float(n_positions)
    return float(1.0 - p * -np.expm1(n * np.log1p(-1.0 / p)) / n) if p > 1 else float(1.0 - 1.0 / n)


def run_to_end(drive: Iterator[Progress], progress: Progress | None = None) -> Progress:
    """The last :class:`Progress` a driver yields (``progress`` when it yields none)."""
    for progress in drive:  # noqa: B007
        pass
    return progress
