"""The seam between the model and its worlds: what every stage asks of its environments.

A *world* is where a run's environments come from. It is anything with

- ``environments(key, n) -> Environments``: the ``n`` environments a run explores (None: the
  world's own number, e.g. every image of a folder);
- ``search_image(key) -> (H, W) uint8``: the image of the visual search;
- ``name``: a short name for titles and outputs.

:func:`as_world` makes one of a generator ``key -> (H, W) uint8`` (:class:`Generated`), of an
array or a list of 2-D arrays (:class:`ImageStack`), and passes anything that has
``environments`` through (:class:`ImageStack`, :class:`~sensorimotor_jax.environment.NoiseField`,
a user's own class). The stages then read an :class:`Environments`, never a type:

- K-means, the fixations, the search and the figures sample its images ``image(e)``;
- the exploration senses ``pixels(world(e), position, rows, cols)``, with positions over its
  ``extents`` (an image's own size, or a noise field's 65536 x 65536);
- ``state_maps`` and ``uniform_views`` say whether a map of every retina position applies and
  whether uniform views are counted.

A new kind of world is one class with these methods (and a yaml file under ``conf/env``).
"""

from __future__ import annotations

import collections.abc
import dataclasses
import functools
import hashlib
import inspect
import weakref
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Int, PRNGKeyArray, UInt8

from sensorimotor_jax._checks import is_integer
from sensorimotor_jax.program_cache import describe, stage

__all__ = ["Environments", "World", "Sizes", "ImageStack", "Generated", "as_world", "image_pixels", "sample_indices"]


@runtime_checkable
class Environments(Protocol):
    """The environments of one run, as the stages read them.

    n: number of environments.
    shapes: (E, 2) int64, the (H, W) of each ``image(e)``.
    extents: (E, 2) int64, the (H, W) the exploration's positions range over.
    names: per environment, a name for messages (a file name, ``"environment 3"``).
    state_maps, uniform_views: whether a state map of every position applies, and whether
      the exploration counts the views in which every pixel is equal.
    pixels: ``(world, position (T, 2), rows (A, d), cols (A, d)) -> (A, T, d) uint8``, the
      pixels at ``position + (rows, cols)``; jittable, and a module-level function (it is a
      static argument of the exploration's program).
    """

    n: int
    shapes: np.ndarray
    extents: np.ndarray
    names: tuple[str, ...]
    state_maps: bool
    uniform_views: bool
    pixels: Callable

    def image(self, e: int) -> np.ndarray:
        """(H_e, W_e) uint8 image of environment ``e``, on the host."""

    def world(self, e: int) -> Any:
        """What ``pixels`` reads for environment ``e``, a device array of one shape for every ``e``."""

    def digest(self) -> str:
        """Hex sha256 of the environments' content (for checkpoints)."""


@runtime_checkable
class World(Protocol):
    """Where a run's environments come from (see the module docstring)."""

    name: str

    def environments(self, key: PRNGKeyArray, n: int | None) -> Environments: ...

    def search_image(self, key: PRNGKeyArray) -> np.ndarray: ...

    def sizes(self, n: int) -> Sizes: ...


class Sizes(NamedTuple):
    """What a world's environments will be, known before they are made (for the run's checks).

    images: (K, 2) int64 (H, W) of the images the array stages sample.
    extents: (K, 2) int64 (H, W) the exploration's positions range over.
    names: K names for messages. K is every image a sample of ``n`` may take, or 1 when all
      ``n`` have the same sizes.
    """

    images: np.ndarray
    extents: np.ndarray
    names: tuple[str, ...]


def image_pixels(image: UInt8[Array, "h w"], position: Int[Array, "t 2"], rows: Int[Array, "a d"],
                 cols: Int[Array, "a d"]) -> UInt8[Array, "a t d"]:
    """(A, T, d) pixels ``image[position + (rows, cols)]``, one flat gather (no bounds check)."""
    w = image.shape[1]
    base = position[:, 0] * w + position[:, 1]  # (T,)
    return image.reshape(-1)[base[None, :, None] + (rows * w + cols)[:, None, :]]


def sample_indices(key: PRNGKeyArray, n_total: int, n: int | None) -> np.ndarray:
    """Sorted indices of ``n`` of ``n_total`` items, drawn without replacement (all for None).

    Raises:
      ValueError: for ``n`` past ``n_total`` or below 1.
    """
    if n is None or n == n_total:
        return np.arange(n_total)
    if not is_integer(n) or not 1 <= n <= n_total:
        raise ValueError(f"n_environments = {n!r}, but the world has {n_total} images: use at most {n_total} "
                         f"(each image is one environment; None takes them all).")
    return np.sort(np.asarray(jax.random.choice(key, n_total, (int(n),), replace=False)))


def _padded(image: np.ndarray, shape) -> np.ndarray:
    if image.shape == tuple(shape):
        return image
    out = np.zeros(tuple(shape), np.uint8)
    out[: image.shape[0], : image.shape[1]] = image
    return out


class ImageStack:
    """A world of given images, each one environment, explored as it is.

    Args:
      images: an (E, H, W) array, a sequence of 2-D arrays of any sizes, or a lazy sequence
        such as :class:`~sensorimotor_jax.images.ImageFolder` (read as the run needs them).
        uint8, uint16, bool or float in [0, 1], by the rules of
        :func:`~sensorimotor_jax.images.to_gray8`.
      search_images: the images of the visual search (None: these images).
      name: the world's name, for titles and outputs.

    ``environments(key, n)`` takes all of them (``n`` None or E) or a seeded sample of ``n``
    without replacement, in their order; ``search_image(key)`` one search image drawn by
    ``key``.

    Raises:
      ValueError: for an empty sequence, or an array that :func:`~sensorimotor_jax.images.to_gray8`
        refuses (at once for in-memory arrays; a lazy sequence's images as they are read).
    """

    state_maps = True
    uniform_views = True
    pixels = staticmethod(image_pixels)

    def __init__(self, images, *, search_images=None, name: str = "images"):
        self._source = images
        self._lazy = _is_lazy(images)
        self._images = None if self._lazy else _in_memory(images, "images")
        n = len(images) if self._lazy else len(self._images)
        if n < 1:
            raise ValueError("the world needs at least one image; got none.")
        self.n = n
        self.name = str(name)
        if search_images is not None and not _is_lazy(search_images):
            search_images = _in_memory(search_images, "search_images")
        self._search = search_images
        if self._lazy:
            self.shapes = np.asarray(images.shapes, np.int64).reshape(n, 2)
            self.names = tuple(images.name(i) for i in range(n))
        else:
            self.shapes = np.array([im.shape for im in self._images], np.int64).reshape(n, 2)
            self.names = tuple(f"image {i}" for i in range(n))
        self.extents = self.shapes
        self.in_memory = bool(getattr(images, "in_memory", True))  # False: an ImageFolder, read as needed
        self._padded_shape = tuple(int(s) for s in self.shapes.max(axis=0))

    def __len__(self) -> int:
        return self.n

    def __repr__(self) -> str:
        return f"ImageStack({self.name!r}, {self.n} images)"

    def image(self, e: int) -> np.ndarray:
        if self._lazy:
            return np.asarray(self._source[e])
        return self._images[e]

    def world(self, e: int) -> jax.Array:
        """Image ``e`` padded with zeros to the largest (H, W), on the device (one program for all)."""
        return jnp.asarray(_padded(self.image(e), self._padded_shape))

    def digest(self) -> str:
        if self._lazy and hasattr(self._source, "digest"):
            return self._source.digest()
        h = hashlib.sha256(b"images")
        for e in range(self.n):
            image = np.ascontiguousarray(self.image(e))
            h.update(f"{image.shape}".encode())
            h.update(image.tobytes())
        return h.hexdigest()

    def select(self, indices) -> ImageStack:
        """The world of the images at ``indices`` (same search images and name)."""
        indices = [int(i) for i in indices]
        if self._lazy:
            images = self._source.select(indices)
        else:
            images = [self._images[i] for i in indices]
        return ImageStack(images, search_images=self._search, name=self.name)

    def sizes(self, n: int | None = None) -> Sizes:
        return Sizes(self.shapes, self.extents, self.names)

    def environments(self, key: PRNGKeyArray, n: int | None = None) -> ImageStack:
        idx = sample_indices(key, self.n, n)
        return self if len(idx) == self.n else self.select(idx)

    def search_image(self, key: PRNGKeyArray) -> np.ndarray:
        pool = self._search if self._search is not None else (self._source if self._lazy else self._images)
        i = int(jax.random.randint(key, (), 0, len(pool)))
        image = pool[i]
        return np.asarray(image) if _is_lazy(pool) else image


def _is_lazy(images) -> bool:
    return hasattr(images, "shapes") and hasattr(images, "name") and hasattr(images, "select")


def _in_memory(images, what: str) -> list[np.ndarray]:
    from sensorimotor_jax.images import to_gray8

    if isinstance(images, np.ndarray | jax.Array):
        array = np.asarray(images)
        if array.ndim == 2:
            raise ValueError(f"{what} must be (E, H, W) images or a list of 2-D images; got one (H, W) image of "
                             f"shape {array.shape}: wrap it in a list.")
        if array.ndim != 3:
            hint = " (colour? convert it with images.rgb_to_gray)" if array.ndim == 4 else ""
            raise ValueError(f"{what} must be (E, H, W) gray images or a list of 2-D images; got shape "
                             f"{array.shape}{hint}.")
        images = list(array)
    elif not isinstance(images, collections.abc.Sequence) or isinstance(images, str | bytes):
        raise ValueError(f"{what} must be (E, H, W) images or a list of 2-D images; got {type(images).__name__}.")
    return [to_gray8(im, name=f"{what}[{i}]") for i, im in enumerate(images)]


def make_environments(key: PRNGKeyArray, make_one, n: int) -> UInt8[Array, "e h w"]:
    """Stack ``n`` environments ``make_one(key_i)`` drawn from the keys ``jax.random.split(key, n)``
    (``make_one(key_i, index=i)`` when the generator takes an ``index``: see :func:`takes_index`).

    Args:
      key: PRNG key.
      make_one: ``key -> (H, W) uint8``, e.g. ``functools.partial(squares_environment, size=256)``.
      n: number of environments.

    Returns:
      (n, H, W) uint8.
    """
    if n < 1:
        raise ValueError(f"need at least one environment; got n={n}.")
    keys = jax.random.split(key, n)
    if takes_index(make_one):
        return jax.vmap(lambda k, i: make_one(k, index=i))(keys, jnp.arange(n, dtype=jnp.int32))
    return jax.vmap(make_one)(keys)


def takes_index(make_one) -> bool:
    """Whether a generator takes an ``index`` keyword: it is then called with the environment's
    index (a traced int32) beside its key, so that it can e.g. pick the index-th of its images."""
    try:
        return "index" in inspect.signature(make_one).parameters
    except (TypeError, ValueError):
        return False


def _one_environment(key, *, make_one, index: int):
    return make_one(key, index=jnp.int32(index)) if takes_index(make_one) else make_one(key)


_make_environments = stage(make_environments, static_argnames=("make_one", "n"))
_painted: tuple[tuple, weakref.ref] | None = None  # (what, the images) of the last Generated.environments
_search_environment = stage(_one_environment, static_argnames=("make_one", "index"))


class _SameArguments(functools.partial):
    """A ``functools.partial`` of a package generator with describable arguments, equal to
    (and hashing as) any other with the same description (:func:`~sensorimotor_jax.program_cache.describe`:
    everything its programs can depend on). jit keys a static argument by equality, and two
    partials are otherwise equal only when they are one object, so every new but equal config
    traced and compiled its generator's programs again (about 5 s each for the tiny config).
    A generator from outside the package is never described (it may read a file when traced),
    so it keeps its identity."""

    def __eq__(self, other):
        return self is other or (isinstance(other, _SameArguments) and self.description == other.description)

    def __hash__(self):
        return hash(self.description)


def _same_arguments(make_one):
    """``make_one`` as a :class:`_SameArguments` when it is a describable partial, else itself."""
    if not isinstance(make_one, functools.partial) or isinstance(make_one, _SameArguments):
        return make_one
    description = describe(make_one)
    if description is None:
        return make_one
    same = _SameArguments(make_one.func, *make_one.args, **make_one.keywords)
    same.description = description
    return same


@dataclasses.dataclass(frozen=True)
class Generated:
    """A world of images made by a generator ``make_one(key) -> (H, W) uint8`` (or
    ``make_one(key, index=i)``: environment ``i``'s index, the search image's being ``n``).

    Environment ``i`` is ``make_one`` of the ``i``-th key of ``jax.random.split(key, n)``.
    """

    make_one: Callable
    name: str = "generated"

    def __post_init__(self):
        object.__setattr__(self, "make_one", _same_arguments(self.make_one))

    def environments(self, key: PRNGKeyArray, n: int | None) -> ImageStack:
        """The ``n`` images of ``key``. For a generator of this package (a pure function of its
        source), while the last images made are alive (e.g. the app's, which fingerprint a
        checkpoint, during its run), the same call gives them again, unpainted."""
        global _painted
        if n is None:
            raise ValueError("a generated world needs its number of environments (n_environments).")
        tag = None
        what = getattr(self.make_one, "description", None) or describe(self.make_one)
        if what is not None:  # only the package's own generators: one from outside may read a file that changed
            try:
                tag = (what, self.name, int(n), str(key.dtype), np.asarray(jax.random.key_data(key)).tobytes())
            except TypeError:  # a traced key: made each time
                tag = None
        if tag is not None and _painted is not None and _painted[0] == tag and _painted[1]() is not None:
            return _painted[1]()
        stack = np.asarray(_make_environments(key, make_one=self.make_one, n=int(n)))
        envs = ImageStack(stack, name=self.name)
        if tag is not None:
            _painted = (tag, weakref.ref(envs))
        return envs

    def search_image(self, key: PRNGKeyArray, index: int = 0) -> np.ndarray:
        return np.asarray(_search_environment(key, make_one=self.make_one, index=int(index)))

    def sizes(self, n: int) -> Sizes:
        """The generator's image shape, traced (no image is made): one row for all ``n``.

        Raises:
          ValueError: when the generator does not give an (H, W) image.
        """
        key = jax.eval_shape(jax.random.key, 0)  # abstract: traced, nothing compiled
        shape = tuple(jax.eval_shape(lambda k: _one_environment(k, make_one=self.make_one, index=0), key).shape)
        if len(shape) != 2:
            raise ValueError(f"the environment generator must give an (H, W) image; it gives shape {shape}.")
        shapes = np.asarray([shape], np.int64)  # one row: every environment's
        return Sizes(shapes, shapes, ("the environment",))


def as_world(environment) -> World:
    """The world of an ``ExperimentConfig.environment``: itself when it has ``environments``
    (e.g. an :class:`ImageStack` or a :class:`~sensorimotor_jax.environment.NoiseField`), a
    :class:`Generated` for a generator, an :class:`ImageStack` for images.

    Raises:
      ValueError: for anything else, saying what an environment may be.
    """
    if hasattr(environment, "environments") and hasattr(environment, "search_image"):
        return environment
    if isinstance(environment, np.ndarray | jax.Array | list | tuple) or _is_lazy(environment):
        return ImageStack(environment)
    if callable(environment):
        return Generated(environment, name=getattr(environment, "__name__", None) or
                         getattr(getattr(environment, "func", None), "__name__", "generated"))
    raise ValueError(f"environment must be a generator key -> (H, W) uint8, (E, H, W) images, a list of 2-D images, "
                     f"or a world (an object with environments and search_image); got {type(environment).__name__}.")

