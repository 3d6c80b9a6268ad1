"""Worlds of image files and of scikit-image's bundled images: the factories that the app's
``folder``, ``natural`` and ``textures`` environments name.
"""

from __future__ import annotations

import collections.abc
import operator
import os

import numpy as np

from sensorimotor_jax import images
from sensorimotor_jax.worlds import ImageStack

__all__ = ["image_folder", "skimage_world", "NamedImages"]


def image_folder(path, search_path=None, name: str = "folder") -> ImageStack:
    """The world of the images in the folder ``path`` (:func:`~sensorimotor_jax.images.load_images`),
    each one environment, read as the run needs them.

    Args:
      path: the folder of images explored (``~`` expanded).
      search_path: a folder of images for the visual search (None: the explored images).
      name: the world's name, for titles and outputs.

    Raises:
      ValueError: for a ``path`` or ``search_path`` that is missing, not a folder, or holds
        no image file (the message of :class:`~sensorimotor_jax.images.ImageFolder`).
    """
    if path is None:
        raise ValueError("the folder world needs the path of a folder of images (path=DIR).")
    expand = os.path.expanduser  # ~ in a Hydra override is not expanded by every shell
    try:
        search = None if search_path is None else images.load_images(expand(search_path))
    except ValueError as e:
        raise ValueError(f"the search images (search_path): {e}") from None
    return ImageStack(images.load_images(expand(path)), search_images=search, name=name)


class NamedImages(collections.abc.Sequence):
    """(H, W) uint8 images held in memory, each with a name (for messages and outputs); the
    lazy-sequence form :class:`~sensorimotor_jax.worlds.ImageStack` keeps the names of."""

    def __init__(self, arrays, names):
        self._arrays = [np.asarray(a) for a in arrays]
        self._names = tuple(str(n) for n in names)
        if len(self._arrays) != len(self._names):
            raise ValueError(f"NamedImages needs one name per image; got {len(self._arrays)} images and "
                             f"{len(self._names)} names.")
        self.shapes = np.array([a.shape for a in self._arrays], np.int64).reshape(len(self._arrays), 2)

    def __len__(self) -> int:
        return len(self._arrays)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return self.select(range(len(self))[i])
        return self._arrays[operator.index(i)]

    def name(self, i) -> str:
        return self._names[operator.index(i)]

    def select(self, indices) -> NamedImages:
        idx = [operator.index(i) for i in indices]
        return NamedImages([self._arrays[i] for i in idx], [self._names[i] for i in idx])

    def __repr__(self) -> str:
        return f"NamedImages({len(self)} images: {', '.join(self._names)})"


def skimage_world(names, name: str) -> ImageStack:
    """The world of scikit-image's bundled images ``names`` (``skimage.data.<name>()``, offline),
    converted to gray by :func:`~sensorimotor_jax.images.skimage_images`, each named by its name.

    Raises:
      ValueError: for an unknown name. ImportError: without scikit-image (``pip install -e ".[images]"``).
    """
    names = [names] if isinstance(names, str) else [str(n) for n in names]
    return ImageStack(NamedImages(images.skimage_images(names), names), name=name)
