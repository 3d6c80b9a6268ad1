"""Retina layout: a square grid of square receptive fields (RFs) arranged in rings.

RFs are numbered row-major from 0. Layer ``l`` is the ring of RFs at Chebyshev
distance ``l`` from the centre RF (the fovea). Each layer has its own decimation
(one pixel kept in every ``k`` rows and columns of the RF) and its own number of
K-means states. The layout is a frozen, hashable dataclass, so it can be passed to
``jax.jit`` as a static argument.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from functools import cached_property, lru_cache
from typing import NamedTuple

import numpy as np

from sensorimotor_jax._checks import is_integer

__all__ = ["DIRECTIONS", "RetinaLayout", "SACCADE_SETS", "SaccadeGeometry", "coupled_targets", "layout_from_lists",
           "position_bounds", "position_range", "saccade_geometry", "saccade_set", "saccade_shifts_px"]

SACCADE_SETS = ("layer1", "all")
# A block (a, b) between RFs of layers of different decimations: a finer than b, coarser, or the same.
DIRECTIONS = ("fine_to_coarse", "coarse_to_fine", "same_resolution")


def _integer(value, name: str) -> int:
    """``value`` as an int; a ValueError naming ``name`` for anything else (2.7, "3", True)."""
    if not is_integer(value):
        raise ValueError(f"{name} must be an integer; got {value!r}.")
    return int(value)


@dataclasses.dataclass(frozen=True)
class RetinaLayout:
    """A retina of ``grid`` x ``grid`` RFs of ``rf_size`` x ``rf_size`` pixels.

    Args:
      grid: odd number of RFs per side (7 in the paper).
      rf_size: pixels per RF side (12 in the paper).
      decimation: one int per layer, fovea first; each must divide ``rf_size``.
      n_states: K-means states per RF, one int per layer, fovea first.
    """

    grid: int = 7
    rf_size: int = 12
    decimation: tuple[int, ...] = (1, 2, 3, 6)
    n_states: tuple[int, ...] = (60, 30, 20, 10)

    def __post_init__(self):
        for name in ("decimation", "n_states"):
            values = getattr(self, name)
            if isinstance(values, str | bytes) or not isinstance(values, Sequence | np.ndarray):
                raise ValueError(f"RetinaLayout.{name} must be a list of integers, one per layer; got {values!r}.")
            values = tuple(_integer(v, f"RetinaLayout.{name}[{i}]") for i, v in enumerate(values))
            object.__setattr__(self, name, values)
        object.__setattr__(self, "rf_size", _integer(self.rf_size, "RetinaLayout.rf_size"))
        if not is_integer(self.grid) or self.grid < 1 or self.grid % 2 == 0:
            raise ValueError(
                f"RetinaLayout.grid must be a positive odd integer so that the fovea is one central "
                f"RF; got {self.grid!r}. Use e.g. 7, 9 or 11."
            )
        if self.rf_size < 1:
            raise ValueError(f"RetinaLayout.rf_size must be >= 1; got {self.rf_size}.")
        n_layers = (self.grid + 1) // 2
        for name in ("decimation", "n_states"):
            values = getattr(self, name)
            if len(values) != n_layers:
                raise ValueError(
                    f"retina.{name} needs one value per layer: a {self.grid}x{self.grid} grid has "
                    f"{n_layers} layers (fovea first), but {len(values)} were given: {list(values)}."
                )
        for layer, k in enumerate(self.decimation):
            if k < 1 or k > self.rf_size or self.rf_size % k:
                raise ValueError(
                    f"RetinaLayout.decimation[{layer}] = {k} must divide rf_size = {self.rf_size} "
                    f"and be between 1 and rf_size."
                )
        for layer, n in enumerate(self.n_states):
            if n < 1:
                raise ValueError(f"RetinaLayout.n_states[{layer}] = {n}: each RF needs at least 1 state.")

    # ----------------------------------------------------------------- sizes
    @property
    def n_layers(self) -> int:
        return (self.grid + 1) // 2

    @property
    def n_rf(self) -> int:
        return self.grid * self.grid

    @property
    def fovea(self) -> int:
        """0-based index of the central RF (24 for 7x7)."""
        return self.n_rf // 2

    @property
    def size_px(self) -> int:
        """Retina side in pixels (84 in the paper)."""
        return self.grid * self.rf_size

    @cached_property
    def rf_rowcol(self) -> np.ndarray:
        """(A, 2) int: grid row and column of each RF."""
        a = np.arange(self.n_rf)
        return np.stack([a // self.grid, a % self.grid], axis=1)

    @cached_property
    def layer_of_rf(self) -> np.ndarray:
        """(A,) int: ring (Chebyshev distance from the fovea) of each RF."""
        c = self.grid // 2
        return np.abs(self.rf_rowcol - c).max(axis=1)

    @cached_property
    def rfs_of_layer(self) -> tuple[np.ndarray, ...]:
        """Per layer, the (A_l,) RF indices in increasing (retina) order."""
        return tuple(np.flatnonzero(self.layer_of_rf == l) for l in range(self.n_layers))

    @cached_property
    def rf_n_states(self) -> tuple[int, ...]:
        """Number of states of each RF, length A (a static, hashable tuple)."""
        return tuple(self.n_states[l] for l in self.layer_of_rf)

    @cached_property
    def rf_dims(self) -> tuple[int, ...]:
        """Sensory dimension d of each RF, length A."""
        return tuple(self.layer_dim(l) for l in self.layer_of_rf)

    def layer_dim(self, layer: int) -> int:
        """Sensory dimension d = (rf_size / decimation)^2 of an RF of ``layer``."""
        return (self.rf_size // self.decimation[layer]) ** 2

    @property
    def total_states(self) -> int:
        """S = sum of the states of all RFs (860 in the paper)."""
        return int(sum(self.rf_n_states))

    @cached_property
    def state_offsets(self) -> np.ndarray:
        """(A,) int: exclusive cumulative sum of the per-RF numbers of states."""
        return np.concatenate([[0], np.cumsum(self.rf_n_states)[:-1]]).astype(np.int64)

    # ----------------------------------------------------------------- pixels
    def sample_pixels(self, layer: int) -> np.ndarray:
        """(A_l, d_l, 2) int: retina (row, col) of the pixels each RF of ``layer`` keeps.

        Pixels are in the RF's natural raster order (before the sensor's scrambling).
        """
        k = self.decimation[layer]
        local = np.arange(0, self.rf_size, k)
        lr, lc = np.meshgrid(local, local, indexing="ij")
        local_rc = np.stack([lr.ravel(), lc.ravel()], axis=1)  # (d, 2)
        origin = self.rf_rowcol[self.rfs_of_layer[layer]] * self.rf_size  # (A_l, 2)
        return origin[:, None, :] + local_rc[None, :, :]

    # ----------------------------------------------------------------- labels
    @staticmethod
    def paper_number(rf: int) -> int:
        """The paper's 1-based RF number (fovea 24 -> 25)."""
        return int(rf) + 1

    def describe(self) -> str:
        return (
            f"{self.grid}x{self.grid} RFs of {self.rf_size}px, {self.n_layers} layers, "
            f"d={[self.layer_dim(l) for l in range(self.n_layers)]}, "
            f"N={list(self.n_states)}, S={self.total_states}"
        )


def saccade_set(layout: RetinaLayout, kind: str = "layer1") -> np.ndarray:
    """The saccades of a layout, as content displacements in RF units.

    Saccade ``q`` moves the visual content of RF ``(r, c)`` to RF ``(r + dr, c + dc)``
    (the sensor itself moves by ``-(dr, dc) * rf_size`` pixels), so the fovea swaps
    places with RF ``fovea - (dr, dc)``.

    Args:
      layout: the retina.
      kind: ``"layer1"`` (the paper's 8: the fovea swaps with each RF of layer 1) or
        ``"all"`` (the fovea swaps with every RF, Q = A - 1).

    Returns:
      (Q, 2) int array of ``(dr, dc)``, ordered by ring, then counter-clockwise on screen
      starting from "content moves left". For the paper's set this gives q = 0 (the
      paper's m_1) moving the fovea's content to its left neighbour and q = 3 (m_4)
      moving RF 17 (paper numbering) into the fovea, as in the paper's Figs. 3 and 4.
    """
    if kind not in SACCADE_SETS:
        raise ValueError(f"saccades must be one of {SACCADE_SETS}; got {kind!r}.")
    if layout.grid < 3:
        raise ValueError("a 1x1 retina has no saccades: use RetinaLayout.grid >= 3.")
    reach = 1 if kind == "layer1" else layout.grid // 2
    d = np.arange(-reach, reach + 1)
    dr, dc = (x.ravel() for x in np.meshgrid(d, d, indexing="ij"))
    keep = (dr != 0) | (dc != 0)
    dr, dc = dr[keep], dc[keep]
    ring = np.maximum(np.abs(dr), np.abs(dc))
    angle = np.mod(np.arctan2(dr, -dc), 2 * math.pi)
    order = np.lexsort((np.round(angle, 9), ring))
    return np.stack([dr[order], dc[order]], axis=1).astype(np.int32)


def coupled_targets(layout: RetinaLayout, saccades: np.ndarray) -> np.ndarray:
    """(Q, A) int: the RF b* that receives RF a's content under saccade q, or -1 if it leaves.

    Args:
      layout: the retina.
      saccades: (Q, 2) integer content displacements from :func:`saccade_set`.

    Raises:
      ValueError: unless ``saccades`` is a (Q, 2) integer array.
    """
    s = np.asarray(saccades)
    if s.ndim != 2 or s.shape[1] != 2 or (s.size and s.dtype.kind not in "iu"):
        raise ValueError(f"saccades must be a (Q, 2) integer array; got shape {s.shape}, dtype {s.dtype}.")
    g = int(layout.grid)  # a displacement past the grid leaves it: clipping keeps every result, and int64 sums
    s = np.minimum(s, np.uint64(g)).astype(np.int64) if s.dtype.kind == "u" else np.clip(s.astype(np.int64), -g, g)
    rc = layout.rf_rowcol[None, :, :] + s[:, None, :]  # (Q, A, 2)
    inside = ((rc >= 0) & (rc < layout.grid)).all(axis=-1)
    b = rc[..., 0] * layout.grid + rc[..., 1]
    return np.where(inside, b, -1).astype(np.int32)


def layout_from_lists(
    grid: int, rf_size: int, decimation: Sequence[int], n_states: Sequence[int]
) -> RetinaLayout:
    """Build a layout from plain lists (as Hydra passes them); values are checked, never truncated."""
    return RetinaLayout(grid, rf_size, decimation, n_states)


def saccade_shifts_px(layout: RetinaLayout, saccades: np.ndarray) -> np.ndarray:
    """(Q, 2) int32 sensor displacement in pixels: content moves by +d RFs, the sensor by -d."""
    return (-np.asarray(saccades) * layout.rf_size).astype(np.int32)


class SaccadeGeometry(NamedTuple):
    """A retina's saccades in RFs and in pixels.

    saccades: (Q, 2) int32 content displacements (:func:`saccade_set`).
    shifts: (Q, 2) int32 sensor displacements in pixels (:func:`saccade_shifts_px`).
    margin: the longest shift in pixels, the retina positions' lower bound (and how far
      their upper bound stays inside an image: :func:`position_bounds`).
    """

    saccades: np.ndarray
    shifts: np.ndarray
    margin: int


@lru_cache(maxsize=64)
def saccade_geometry(layout: RetinaLayout, kind: str) -> SaccadeGeometry:
    """The :class:`SaccadeGeometry` of ``saccade_set(layout, kind)``, computed once per
    (layout, kind); its arrays are read-only."""
    saccades = saccade_set(layout, kind)
    shifts = saccade_shifts_px(layout, saccades)
    for x in (saccades, shifts):
        x.setflags(write=False)
    return SaccadeGeometry(saccades, shifts, int(np.abs(shifts).max()))


def position_range(env_size: int, layout: RetinaLayout, margin: int) -> tuple[int, int]:
    """Inclusive range of the retina's top-left coordinate that keeps every saccade inside.

    Raises:
      ValueError: when the environment is too small for the retina plus a saccade.
    """
    lo, hi = margin, env_size - layout.size_px - margin
    if hi < lo:
        raise ValueError(
            f"the environment ({env_size}px) is too small for a {layout.size_px}px retina plus saccades of "
            f"up to {margin}px each way: it needs at least {layout.size_px + 2 * margin}px per side."
        )
    return lo, hi


def position_bounds(shapes, layout: RetinaLayout, margin: int, names=None) -> np.ndarray:
    """(E, 2) int64 inclusive upper bounds (row, col) of the retina's top-left coordinate in
    images of ``shapes`` (E, 2), the lower bound being ``margin`` (see :func:`position_range`).

    Raises:
      ValueError: naming the first image (``names[e]``, else its index) too small for the
        retina plus a saccade, and the size it needs.
    """
    shapes = np.asarray(shapes, np.int64).reshape(-1, 2)
    hi = shapes - layout.size_px - margin
    small = np.flatnonzero((hi < margin).any(axis=1))
    if len(small):
        e = int(small[0])
        what = names[e] if names is not None else f"environment {e}"
        need = layout.size_px + 2 * margin
        raise ValueError(
            f"{what} ({shapes[e, 0]}x{shapes[e, 1]} px) is too small for a {layout.size_px}px retina plus saccades "
            f"of up to {margin}px each way: an image needs at least {need}x{need} px"
            f"{f' ({len(small)} of the {len(shapes)} images are smaller)' if len(small) > 1 else ''}.")
    return hi
