"""Environments: grayscale images the retina explores, generated from a PRNG key.

An environment is a ``uint8`` array of shape ``(H, W)`` with values in [0, 255].
Several environments of one size are stacked as ``(E, H, W)``.

A :class:`NoiseField` is white noise over a 65536 x 65536 image that is never stored:
every pixel is computed from its coordinates by :func:`field_pixels`, so an exploration
can range over 4.3e9 retina positions (fresh views) at no memory cost. Called with a key
it returns its image's top-left corner, which the stages that need an array use.
"""

from __future__ import annotations

import dataclasses
import hashlib

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Int, PRNGKeyArray, UInt8, UInt32

from sensorimotor_jax._checks import is_integer
from sensorimotor_jax.program_cache import stage
from sensorimotor_jax.worlds import Generated, Sizes, make_environments, takes_index

__all__ = [
    "squares_environment",
    "noise_environment",
    "make_environments",
    "takes_index",
    "TEXTURES",
    "FIELD_SIDE",
    "NoiseField",
    "NoiseFields",
    "field_pixels",
    "field_view_pixels",
]

TEXTURES = ("none", "stripes", "checker")


# Generator sizes stay well inside int32 (the programs' coordinates and square indices).
MAX_SIDE = 1 << 16
MAX_SIZE = 1 << 30


def _check_int(name: str, value, lo: int, hi: int = MAX_SIZE) -> None:
    if not is_integer(value) or not lo <= value <= hi:
        raise ValueError(f"the environment's {name} must be an integer between {lo} and {hi}; got {value!r}.")


def squares_environment(
    key: PRNGKeyArray,
    *,
    size: int = 256,
    n_squares: int = 24,
    min_side: int = 6,
    max_side: int = 36,
    texture: str = "none",
    period: int = 4,
) -> UInt8[Array, "h w"]:
    """White (255) axis-aligned squares on a black (0) background, optionally textured.

    Square sides are uniform integers in ``[min_side, max_side]`` and their top-left
    corners uniform over the image, so squares may overlap and be cut by the border.
    A texture fills each square with a white/black pattern of ``period``-px bands that
    starts white at the square's top-left corner; where squares overlap, the later one
    is on top. The texture draws from its own key (``fold_in(key, 1)``), so the squares'
    positions and sides are those of ``texture="none"`` for the same key.

    Args:
      key: PRNG key.
      size: image side in pixels.
      n_squares: number of squares.
      min_side, max_side: inclusive range of square sides in pixels.
      texture: ``"none"`` (plain white squares), ``"stripes"`` (horizontal or vertical
        stripes, the orientation drawn per square) or ``"checker"`` (a checkerboard).
      period: width in pixels of one white or black band of the texture.

    Returns:
      (size, size) uint8 image.
    """
    for name, value, lo, hi in (("size", size, 1, MAX_SIDE), ("n_squares", n_squares, 0, MAX_SIZE),
                                ("min_side", min_side, 1, MAX_SIZE), ("max_side", max_side, 1, MAX_SIZE)):
        _check_int(name, value, lo, hi)
    if not 1 <= min_side <= max_side:
        raise ValueError(f"need 1 <= min_side <= max_side; got {min_side}, {max_side}.")
    if n_squares < 0:
        raise ValueError(f"n_squares must be >= 0; got {n_squares}.")
    if not isinstance(texture, str) or texture not in TEXTURES:
        raise ValueError(f"the environment's texture must be one of {', '.join(TEXTURES)}; got {texture!r}.")
    _check_int("period", period, 1)
    k_side, k_pos = jax.random.split(key)
    side = jax.random.randint(k_side, (n_squares,), min_side, max_side + 1)
    corner = jax.random.randint(k_pos, (n_squares, 2), -max_side + 1, size)
    px = jnp.arange(size)
    rows = (px[None, :] >= corner[:, :1]) & (px[None, :] < corner[:, :1] + side[:, None])
    cols = (px[None, :] >= corner[:, 1:]) & (px[None, :] < corner[:, 1:] + side[:, None])
    if texture == "none" or n_squares == 0:
        covered = rows.astype(jnp.float32).T @ cols.astype(jnp.float32)  # (H, W) overlap count
        return jnp.where(covered > 0, 255, 0).astype(jnp.uint8)
    cover = rows[:, :, None] & cols[:, None, :]  # (n, H, W)
    top = n_squares - 1 - jnp.argmax(cover[::-1], axis=0)  # (H, W) index of the last square covering a pixel
    band_r = ((px[:, None] - corner[top, 0]) // period) % 2  # (H, W) band parity from the top square's corner
    band_c = ((px[None, :] - corner[top, 1]) // period) % 2
    if texture == "stripes":
        vertical = jax.random.bernoulli(jax.random.fold_in(key, 1), 0.5, (n_squares,))
        white = jnp.where(vertical[top], band_c, band_r) == 0
    else:  # checker
        white = (band_r + band_c) % 2 == 0
    return jnp.where(cover.any(axis=0) & white, 255, 0).astype(jnp.uint8)


def noise_environment(key: PRNGKeyArray, *, size: int = 256) -> UInt8[Array, "h w"]:
    """White noise: every pixel drawn independently and uniformly from {0, ..., 255}.

    Args:
      key: PRNG key.
      size: image side in pixels.

    Returns:
      (size, size) uint8 image.
    """
    _check_int("size", size, 1, MAX_SIDE)
    return jax.random.randint(key, (size, size), 0, 256).astype(jnp.uint8)


FIELD_SIDE = MAX_SIDE  # a field's side: (row, col) pack into one 32-bit word


def field_pixels(seed: UInt32[Array, "2 ..."], rows: Int[Array, "..."], cols: Int[Array, "..."]) -> UInt8[Array, "..."]:
    """White noise of the field ``seed`` at integer pixel coordinates, computed, not stored.

    The value is the top byte of a keyed bijection of the 32-bit word ``row << 16 | col``
    (Wellons' ``triple32`` integer hash, the second key word added after its first
    round). Over the whole 65536 x 65536 image every value in {0, ..., 255} occurs
    exactly 2^24 times, and distinct pixels are as independent as the hash's outputs
    (``tests/test_environment_field.py`` tests pixel pairs at every offset a retina spans).

    Args:
      seed: (2,) uint32 key of the field (or (2, ...) keys whose
        trailing axes broadcast with ``rows``: one field per element).
      rows, cols: int arrays of one shape (or broadcastable), in [0, FIELD_SIDE).

    Returns:
      uint8 array of the broadcast shape.
    """
    x = (rows.astype(jnp.uint32) << 16 | cols.astype(jnp.uint32)) ^ seed[0]
    x = (x ^ (x >> 17)) * jnp.uint32(0xED5AD4BB) + seed[1]
    x = (x ^ (x >> 11)) * jnp.uint32(0xAC4C1B51)
    x = (x ^ (x >> 15)) * jnp.uint32(0x31848BAB)
    return ((x ^ (x >> 14)) >> 24).astype(jnp.uint8)


def _field_seeds(key: PRNGKeyArray, n: int) -> UInt32[Array, "n 2"]:
    """(n, 2) uint32 keys of ``n`` fields, one per key of ``jax.random.split(key, n)``, as
    :func:`make_environments` splits it: field ``i``'s corner is environment ``i``."""
    return jax.vmap(_field_seed)(jax.random.split(key, n))


def field_view_pixels(seed: UInt32[Array, "2"], position: Int[Array, "t 2"], rows: Int[Array, "a d"],
                      cols: Int[Array, "a d"]) -> UInt8[Array, "a t d"]:
    """(A, T, d) pixels of the field ``seed`` at ``position + (rows, cols)``, computed
    (:func:`field_pixels`): the ``pixels`` of :class:`NoiseFields`."""
    return field_pixels(seed[:, None, None, None], position[None, :, None, 0] + rows[:, None, :],
                        position[None, :, None, 1] + cols[:, None, :])


def _field_seed(key: PRNGKeyArray) -> UInt32[Array, "2"]:
    return jax.random.bits(key, (2,), jnp.uint32)


@dataclasses.dataclass(frozen=True)
class NoiseField:
    """White noise over a 65536 x 65536 image (a field), computed per pixel (:func:`field_pixels`).

    As an environment generator, ``NoiseField(size)(key)`` is the field's top-left
    ``size x size`` corner, a (size, size) uint8 image of white noise like
    :func:`noise_environment`'s: K-means samples, fixations, the search and the figures
    use it. The exploration instead draws its retina positions over the whole field
    (its :meth:`environments` are :class:`NoiseFields`), so that views rarely repeat: with
    n saccades per field, about n / 8.6e9 of them start where an earlier one did
    (:func:`~sensorimotor_jax.exploration.expected_repeat_fraction`).

    size: side in pixels of the corner that the array stages use.
    """

    size: int = 256

    def __post_init__(self):
        _check_int("size", self.size, 1, FIELD_SIDE)  # at most the field's side

    def __call__(self, key: PRNGKeyArray) -> UInt8[Array, "h w"]:
        px = jnp.arange(self.size, dtype=jnp.int32)
        return field_pixels(_field_seed(key), px[:, None], px[None, :])

    name = "noise_field"
    state_maps = False  # what its environments allow (NoiseFields)

    def environments(self, key: PRNGKeyArray, n: int | None) -> NoiseFields:
        """The fields of the keys ``jax.random.split(key, n)`` (see the world protocol,
        :mod:`sensorimotor_jax.worlds`)."""
        if n is None:
            raise ValueError("noise fields need their number of environments (n_environments).")
        seeds = np.asarray(_staged_seeds(key, n=int(n)))
        corners = Generated(self, self.name).environments(key, int(n))  # the generator's own images
        corners = np.stack([corners.image(e) for e in range(corners.n)])
        return NoiseFields(seeds, corners)

    def search_image(self, key: PRNGKeyArray) -> np.ndarray:
        """The top-left corner of the field of ``key``."""
        return Generated(self, self.name).search_image(key)

    def sizes(self, n: int):
        """Each field's corner, and the field's side (:class:`~sensorimotor_jax.worlds.Sizes`)."""
        return Sizes(np.full((1, 2), self.size, np.int64), np.full((1, 2), FIELD_SIDE, np.int64), ("a noise field",))


class NoiseFields:
    """The environments of :class:`NoiseField`: fields explored over their whole 65536 x 65536
    side, their pixels computed (:func:`field_view_pixels`); ``image(e)`` is field ``e``'s
    top-left corner, which K-means, the fixations and the figures sample.

    seeds: (E, 2) uint32 field keys; corners: (E, size, size) uint8 their corners.
    """

    state_maps = False  # 4.3e9 positions per field
    uniform_views = False  # a uniform view of white noise has probability 256^(1 - R^2); NOTES.md v12
    pixels = staticmethod(field_view_pixels)

    def __init__(self, seeds: np.ndarray, corners: np.ndarray):
        self._seeds, self._corners = np.asarray(seeds, np.uint32), np.asarray(corners, np.uint8)
        self.n = len(self._seeds)
        self.shapes = np.tile(np.asarray(self._corners.shape[1:], np.int64), (self.n, 1))
        self.extents = np.full((self.n, 2), FIELD_SIDE, np.int64)
        self.names = tuple(f"noise field {e}" for e in range(self.n))

    def __repr__(self) -> str:
        return f"NoiseFields({self.n} fields)"

    def image(self, e: int) -> np.ndarray:
        return self._corners[e]

    def world(self, e: int) -> jax.Array:
        return jnp.asarray(self._seeds[e])

    def digest(self) -> str:
        h = hashlib.sha256(b"noise fields")
        h.update(self._seeds.tobytes())
        h.update(f"{self._corners.shape}".encode())
        return h.hexdigest()


_staged_seeds = stage(_field_seeds, static_argnames=("n",))
