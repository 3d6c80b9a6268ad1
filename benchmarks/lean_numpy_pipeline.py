"""A lean NumPy + scikit-learn implementation of the paper's system: the fair baseline.

This is an independent implementation of the same run as ``sensorimotor_jax``'s default
experiment (docs/model.md), written the way a careful NumPy programmer would write it:

* environments: white squares on black, painted with slices;
* sensor: per-pixel affine maps and per-RF pixel orders, folded once into per-layer gather
  tables, so that only the 784 pixels the retina samples are read (never the 84x84 view);
* K-means: scikit-learn ``KMeans(n_init=1, algorithm="lloyd")``, one RF at a time, with the
  same ``max_iter`` and ``tol``;
* exploration: independent uniform positions and saccades, chunk by chunk, views in
  cache-sized blocks; nearest prototypes as one batched float32 matrix product per layer
  (RF axis first), with BLAS on one thread (the products are tiny);
* counts: a blocked ``np.bincount``, one (a, .) row block of the (Q, S, S) table at a time;
* MI: vectorised float64 NumPy (``np.add.reduceat`` over the blocks);
* visual search: NumPy, sensing only the RFs the policy needs.

It imports nothing from ``sensorimotor_jax``. Its functions take plain arrays, so the
benchmark suite can also feed them the library's own environments, sensor tables and
prototypes, and compare stage by stage on identical inputs.

Run it on its own::

    python -m benchmarks.lean_numpy_pipeline [--quick] [--out DIR] [--json FILE]

It prints one JSON object with the wall time, the time of every stage, the peak resident
memory and the same summary metrics as the library (structure recovery, search success).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import os
import resource
import sys
import time
from typing import NamedTuple

import numpy as np

__all__ = [
    "PAPER_SACCADES",
    "LeanConfig",
    "LeanLayout",
    "LeanReadout",
    "blocked_bincount_counts",
    "blocked_bincount_update",
    "explore_chunk",
    "fit_kmeans_sklearn",
    "make_environments",
    "make_readout",
    "mutual_information",
    "paint_squares",
    "quantise",
    "readout_from_draws",
    "readout_from_tables",
    "run",
    "saccade_states",
    "search",
    "search_policy",
    "search_trials",
    "sense",
    "structure_metrics",
]


# ----------------------------------------------------------------------------- config
# Views sensed and quantised at once: small enough that the (A_l, T, k) score arrays stay in
# cache. Both block sizes were tuned on the benchmark machine (NOTES.md, "Figures moved from
# code comments").
SENSE_BLOCK = 4096
# Saccades per blocked-bincount call.
COUNT_BLOCK = 20_000

@dataclasses.dataclass(frozen=True)
class LeanConfig:
    """The paper's run (docs/model.md) with the library's choices for what the paper leaves open."""

    grid: int = 7
    rf_size: int = 12
    decimation: tuple[int, ...] = (1, 2, 3, 6)
    n_states: tuple[int, ...] = (60, 30, 20, 10)
    env_size: int = 256
    n_squares: int = 24
    min_side: int = 6
    max_side: int = 36
    n_environments: int = 10
    n_saccades: int = 100_000
    chunk_size: int = COUNT_BLOCK
    kmeans_samples: int = 25_000
    kmeans_max_iter: int = 100
    kmeans_tol: float = 1e-4
    search_trials: int = 1000
    seed: int = 0


QUICK = dict(n_environments=2, n_saccades=20_000, kmeans_samples=5_000, kmeans_max_iter=30, search_trials=200)
# Smoke-test sizes (``--tiny``): every stage runs, nothing is meaningful.
TINY = dict(n_environments=2, n_saccades=2_000, chunk_size=1_000, kmeans_samples=1_000, kmeans_max_iter=5,
            search_trials=50)

# The paper's saccades as content displacements (dr, dc) in RFs: content moves by one RF,
# starting with "content moves left" (m_1), then counter-clockwise on screen (rows grow
# downwards): left, down-left, down, down-right, right, up-right, up, up-left.
PAPER_SACCADES = ((0, -1), (1, -1), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1))


# ----------------------------------------------------------------------------- layout
class LeanLayout:
    """Retina geometry in plain NumPy: RF grid, rings, decimation, states, offsets."""

    def __init__(self, grid: int, rf_size: int, decimation, n_states):
        self.grid, self.rf_size = int(grid), int(rf_size)
        self.decimation, self.n_states = tuple(decimation), tuple(n_states)
        a = np.arange(grid * grid)
        self.rowcol = np.stack([a // grid, a % grid], axis=1)
        c = grid // 2
        self.layer = np.abs(self.rowcol - c).max(axis=1)
        self.n_layers = c + 1
        self.rfs = [np.flatnonzero(self.layer == l) for l in range(self.n_layers)]
        self.rf_states = np.asarray([n_states[l] for l in self.layer], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.rf_states)[:-1]]).astype(np.int64)
        self.total_states = int(self.rf_states.sum())
        self.fovea = grid * grid // 2
        self.size_px = grid * rf_size
        self.saccades = np.asarray(PAPER_SACCADES, np.int64)

    @property
    def n_rf(self) -> int:
        return self.grid * self.grid

    def pixels(self, layer: int) -> np.ndarray:
        """(A_l, d_l, 2) retina (row, col) of the pixels each RF of ``layer`` keeps, raster order."""
        local = np.arange(0, self.rf_size, self.decimation[layer])
        lr, lc = np.meshgrid(local, local, indexing="ij")
        origin = self.rowcol[self.rfs[layer]] * self.rf_size
        return origin[:, None, :] + np.stack([lr.ravel(), lc.ravel()], axis=1)[None]


# ----------------------------------------------------------------------------- environments
def make_environments(rng: np.random.Generator, n: int, size: int = 256, n_squares: int = 24,
                      min_side: int = 6, max_side: int = 36) -> np.ndarray:
    """(n, size, size) uint8: white squares of uniform random side and corner on black."""
    envs = np.zeros((n, size, size), np.uint8)
    for e in range(n):
        sides = rng.integers(min_side, max_side + 1, n_squares)
        corners = rng.integers(-max_side + 1, size, (n_squares, 2))
        envs[e] = paint_squares(sides, corners, size)
    return envs


def paint_squares(sides: np.ndarray, corners: np.ndarray, size: int) -> np.ndarray:
    """(size, size) uint8: white (255) squares of sides (n,) and top-left corners (n, 2) on black.

    Corners may be negative or past the border; the squares are cut there.
    """
    env = np.zeros((size, size), np.uint8)
    for s, (r, c) in zip(np.asarray(sides), np.asarray(corners), strict=True):
        env[max(r, 0): max(r + s, 0), max(c, 0): max(c + s, 0)] = 255
    return env


# ----------------------------------------------------------------------------- sensor
def field_pixels(seed, rows, cols) -> np.ndarray:
    """White noise of a noise field at integer (rows, cols): Wellons' ``triple32`` hash of
    ``row << 16 | col``, the key's first word xored in before it and the second added after
    its first round, top byte (uint8). Written from the hash's published constants."""
    with np.errstate(over="ignore"):
        x = ((np.asarray(rows, np.uint32) << np.uint32(16)) | np.asarray(cols, np.uint32)) ^ np.uint32(seed[0])
        x = (x ^ (x >> np.uint32(17))) * np.uint32(0xED5AD4BB) + np.uint32(seed[1])
        x = (x ^ (x >> np.uint32(11))) * np.uint32(0xAC4C1B51)
        x = (x ^ (x >> np.uint32(15))) * np.uint32(0x31848BAB)
        return ((x ^ (x >> np.uint32(14))) >> np.uint32(24)).astype(np.uint8)


def sense_field(tables, seed, pos: np.ndarray) -> list[np.ndarray]:
    """Per layer, (A_l, T, d_l) float32 sensory vectors of views at ``pos`` (T, 2) in a field.

    Args:
      tables: per layer, (rows, cols, alpha, beta), each (A_l, d_l), in vector order.
      seed: the field's two uint32 key words.
    """
    out = []
    for rows, cols, alpha, beta in tables:
        x = field_pixels(seed, pos[None, :, 0, None] + rows[:, None], pos[None, :, 1, None] + cols[:, None])
        out.append(x.astype(np.float32) * alpha[:, None] + beta[:, None])
    return out


class LeanReadout(NamedTuple):
    """Per layer: (A_l, d_l) flat pixel offsets inside a view, affine alpha and beta (float32)."""

    offsets: tuple[np.ndarray, ...]
    alpha: tuple[np.ndarray, ...]
    beta: tuple[np.ndarray, ...]
    width: int


def make_readout(rng: np.random.Generator, layout: LeanLayout, width: int) -> LeanReadout:
    """Draw a sensor (affine maps, pixel orders) and fold it into gather tables."""
    r = layout.size_px
    beta = rng.uniform(0.0, 255.0, (r, r)).astype(np.float32)
    u = rng.uniform(0.0, 1.0, (r, r))
    perms = [np.stack([rng.permutation(px.shape[1]) for _ in range(px.shape[0])])
             for px in (layout.pixels(layer) for layer in range(layout.n_layers))]
    return readout_from_draws(layout, beta, u, perms, width)


def readout_from_draws(layout: LeanLayout, beta: np.ndarray, u: np.ndarray, perms, width: int) -> LeanReadout:
    """Gather tables of the sensor with beta (R, R) ~ U[0, 255], u (R, R) ~ U[0, 1) and per-layer
    (A_l, d_l) pixel orders: alpha = u - beta / 255, and entry j of an RF's vector is its
    raster-order kept pixel ``perm[j]``."""
    beta = np.asarray(beta, np.float32)
    alpha = (-beta / 255.0 + np.asarray(u)).astype(np.float32)  # in u's precision
    rows, cols = [], []
    for layer in range(layout.n_layers):
        px = np.take_along_axis(layout.pixels(layer), np.asarray(perms[layer], np.int64)[..., None], axis=1)
        rows.append(px[..., 0])
        cols.append(px[..., 1])
    return readout_from_tables(rows, cols, [alpha[r_, c_] for r_, c_ in zip(rows, cols, strict=True)],
                               [beta[r_, c_] for r_, c_ in zip(rows, cols, strict=True)], width)


def readout_from_tables(rows, cols, alpha, beta, width: int) -> LeanReadout:
    """Gather tables from per-layer (A_l, d_l) retina rows, columns and affine maps."""
    return LeanReadout(
        tuple(np.asarray(r, np.int64) * width + np.asarray(c, np.int64) for r, c in zip(rows, cols, strict=True)),
        tuple(np.asarray(a, np.float32) for a in alpha),
        tuple(np.asarray(b, np.float32) for b in beta),
        int(width),
    )


def sense(readout: LeanReadout, envs_flat: np.ndarray, env_size: int, env_index, pos: np.ndarray,
          layers=None, dtype=np.float32) -> list[np.ndarray]:
    """Per layer, (A_l, T, d_l) sensory vectors (``dtype``); only the sampled pixels are read.

    Args:
      envs_flat: (E * H * W,) uint8, the environments raveled.
      env_index: int or (T,) environment of each view.
      pos: (T, 2) top-left corner of the retina.
      layers: which layers to sense (default all).
    """
    w = readout.width
    base = np.asarray(env_index, np.int64) * (env_size * w) + pos[:, 0].astype(np.int64) * w + pos[:, 1]
    out = []
    for layer in range(len(readout.offsets)) if layers is None else layers:
        idx = readout.offsets[layer][:, None, :] + base[None, :, None]
        x = envs_flat[idx].astype(dtype)
        x *= readout.alpha[layer][:, None, :]
        x += readout.beta[layer][:, None, :]
        out.append(x)
    return out


@functools.cache
def _blas_controller():
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
        return None
    return ThreadpoolController()


def one_blas_thread():
    """Context: NumPy's BLAS on one thread.

    The nearest-prototype products are tiny (d <= 144, k <= 60, one per RF); OpenBLAS's
    thread hand-off costs more than they do, and on a loaded machine a descheduled BLAS
    thread stalls each call (measured: NOTES.md).
    """
    c = _blas_controller()
    return contextlib.nullcontext() if c is None else c.limit(limits=1, user_api="blas")


def quantise(sensed: list[np.ndarray], centroids: list[np.ndarray], layout: LeanLayout,
             layers=None) -> np.ndarray:
    """(T, A) int32 nearest-prototype state of every RF (retina order) of the given layers.

    One batched matrix product per layer (in the sensed vectors' precision), RF axis first:
    argmin_k |c_k|^2 - 2 x.c_k. RFs of layers not given are left at 0.
    """
    layers = range(layout.n_layers) if layers is None else layers
    t = sensed[0].shape[1]
    out = np.zeros((t, layout.n_rf), np.int32)
    with one_blas_thread():
        for x, layer in zip(sensed, layers, strict=True):
            c = np.asarray(centroids[layer], x.dtype)  # (A_l, k, d)
            score = np.matmul(x, c.transpose(0, 2, 1))  # (A_l, T, k)
            score *= -2.0
            score += np.einsum("akd,akd->ak", c, c)[:, None, :]
            out[:, layout.rfs[layer]] = score.argmin(axis=2).T
    return out


# ----------------------------------------------------------------------------- k-means
def fit_kmeans_sklearn(samples: list[np.ndarray], layout: LeanLayout, *, max_iter: int, tol: float,
                       seed: int = 0) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """scikit-learn KMeans (Lloyd, n_init=1), one RF at a time.

    Args:
      samples: per layer, (A_l, n, d_l) float32.

    Returns:
      (per-layer (A_l, N_l, d_l) float32 centroids, (A,) inertia, (A,) iterations), the last
      two in layer-major RF order.
    """
    from sklearn.cluster import KMeans

    centroids, inertia, n_iter = [], [], []
    for layer, x in enumerate(samples):
        cs = []
        for i in range(x.shape[0]):
            km = KMeans(n_clusters=layout.n_states[layer], n_init=1, max_iter=max_iter, tol=tol,
                        algorithm="lloyd", random_state=seed + 1000 * layer + i)
            km.fit(np.ascontiguousarray(x[i]))
            cs.append(km.cluster_centers_.astype(np.float32))
            inertia.append(km.inertia_)
            n_iter.append(km.n_iter_)
        centroids.append(np.stack(cs))
    return centroids, np.asarray(inertia), np.asarray(n_iter)


# ----------------------------------------------------------------------------- exploration
def explore_chunk(rng: np.random.Generator, readout: LeanReadout, centroids, layout: LeanLayout,
                  envs_flat: np.ndarray, env_size: int, env_index: int, shifts_px: np.ndarray,
                  n: int, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n random saccades in one environment: (pre (n, A), post (n, A), motor (n,)) int32."""
    motor = rng.integers(0, len(shifts_px), n).astype(np.int32)
    pos = rng.integers(lo, hi + 1, (n, 2))
    return saccade_states(readout, centroids, layout, envs_flat, env_size, env_index, shifts_px, pos, motor)


def saccade_states(readout: LeanReadout, centroids, layout: LeanLayout, envs_flat: np.ndarray, env_size: int,
                   env_index: int, shifts_px: np.ndarray, pos: np.ndarray, motor: np.ndarray,
                   dtype=np.float32) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Given saccades: pre-saccadic positions (n, 2) and saccades (n,) -> (pre, post, motor) int32."""
    n = len(motor)
    motor = np.asarray(motor, np.int32)
    post_pos = pos + shifts_px[motor]
    pre = np.empty((n, layout.n_rf), np.int32)
    post = np.empty((n, layout.n_rf), np.int32)
    for start in range(0, n, SENSE_BLOCK):
        sl = slice(start, start + SENSE_BLOCK)
        pre[sl] = quantise(sense(readout, envs_flat, env_size, env_index, pos[sl], dtype=dtype), centroids, layout)
        post[sl] = quantise(sense(readout, envs_flat, env_size, env_index, post_pos[sl], dtype=dtype), centroids,
                            layout)
    return pre, post, motor


# ----------------------------------------------------------------------------- counts
def blocked_bincount_update(counts: np.ndarray, pre: np.ndarray, post: np.ndarray, motor: np.ndarray,
                            rf_states, offsets) -> np.ndarray:
    """counts += transitions, one (a, .) row block of the (Q, S, S) table at a time.

    For RF a, the N^a rows of a's states form a (Q, N^a, S) block; its T * A increments
    are one ``np.bincount`` over the combined index (q * N^a + i) * S + (off[b] + j).
    """
    q_n, s = counts.shape[0], counts.shape[1]
    cols = post.astype(np.int64) + np.asarray(offsets, np.int64)[None, :]  # (T, A)
    motor = motor.astype(np.int64)
    for a, (n_a, off_a) in enumerate(zip(rf_states, offsets, strict=True)):
        key = (motor * n_a + pre[:, a]) * s  # (T,)
        idx = cols + key[:, None]
        block = np.bincount(idx.ravel(), minlength=q_n * n_a * s)
        counts[:, off_a: off_a + n_a, :] += block.reshape(q_n, n_a, s)
    return counts


def blocked_bincount_counts(pre, post, motor, *, n_states, n_motors, block: int = COUNT_BLOCK) -> np.ndarray:
    """(Q, S, S) int64 counts of a whole batch, in blocks of ``block`` saccades."""
    rf_states = np.asarray(n_states, np.int64)
    offsets = np.concatenate([[0], np.cumsum(rf_states)[:-1]])
    s = int(rf_states.sum())
    counts = np.zeros((n_motors, s, s), np.int64)
    for start in range(0, pre.shape[0], block):
        sl = slice(start, start + block)
        blocked_bincount_update(counts, pre[sl], post[sl], motor[sl], rf_states, offsets)
    return counts


# ----------------------------------------------------------------------------- information
def mutual_information(counts: np.ndarray, n_states) -> np.ndarray:
    """(Q, A, A) float64 normalised MI (H(b) - H(b | a)) / H(b), 0 where H(b) = 0.

    Plug-in estimates from the counts of each saccade; the blocks are reduced with
    ``np.add.reduceat``.
    """
    n = np.asarray(counts, np.float64)
    rf_states = np.asarray(n_states, np.int64)
    off = np.concatenate([[0], np.cumsum(rf_states)[:-1]])
    first = int(rf_states[0])
    row = n[:, :, :first].sum(axis=2)  # (Q, S): count of pre state i (any block gives it)
    col = n[:, :first, :].sum(axis=1)  # (Q, S): count of post state j
    total = row[:, :first].sum(axis=1)  # (Q,)
    safe_total = np.maximum(total, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = n * (safe_total[:, None, None] / (np.maximum(row, 1.0)[:, :, None] * np.maximum(col, 1.0)[:, None, :]))
        terms = np.where(n > 0, n * np.log(np.where(n > 0, ratio, 1.0)), 0.0)
    mi = np.add.reduceat(np.add.reduceat(terms, off, axis=1), off, axis=2) / safe_total[:, None, None]
    p = col / safe_total[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -np.where(col > 0, p * np.log(np.where(col > 0, p, 1.0)), 0.0)
    h_b = np.add.reduceat(h, off, axis=1)  # (Q, A)
    h_b = np.where(h_b > 1e-12, h_b, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(h_b[:, None, :] > 0, mi / np.where(h_b > 0, h_b, 1.0)[:, None, :], 0.0)
    return np.clip(out, 0.0, 1.0)


# ----------------------------------------------------------------------------- search
def coupled(layout: LeanLayout, saccades: np.ndarray) -> np.ndarray:
    """(Q, A) RF receiving RF a's content under saccade q (content moves by +saccade), or -1."""
    rc = layout.rowcol[None] + np.asarray(saccades)[:, None, :]
    inside = ((rc >= 0) & (rc < layout.grid)).all(axis=-1)
    return np.where(inside, rc[..., 0] * layout.grid + rc[..., 1], -1)


def search_policy(mi: np.ndarray, counts: np.ndarray, layout: LeanLayout, saccades: np.ndarray):
    """(candidates (C,), f(a) (C,), P(fovea state | s^a, m_f(a)) (C, N_max, N_f))."""
    fovea = layout.fovea
    candidates = np.flatnonzero((coupled(layout, saccades) == fovea).any(axis=0))
    saccade = np.argmax(mi[:, candidates, fovea], axis=0)
    off, ns = layout.offsets, layout.rf_states
    n_f = int(ns[fovea])
    prob = np.zeros((len(candidates), int(ns[candidates].max()), n_f))
    for c, (a, q) in enumerate(zip(candidates, saccade, strict=True)):
        block = counts[q, off[a]: off[a] + ns[a], off[fovea]: off[fovea] + n_f].astype(np.float64)
        rows = block.sum(axis=1, keepdims=True)
        prob[c, : ns[a]] = np.where(rows > 0, block / np.maximum(rows, 1.0), 1.0 / n_f)
    return candidates, saccade, prob


def search(rng: np.random.Generator, env: np.ndarray, readout: LeanReadout, centroids, layout: LeanLayout,
           saccades: np.ndarray, policy, n_trials: int, lo: int, hi: int) -> dict:
    """Visual-search trials in one environment; returns per-trial arrays and the success rate."""
    pos = rng.integers(lo, hi + 1, (n_trials, 2))
    which = rng.integers(0, len(policy[0]), n_trials)
    return search_trials(env, readout, centroids, layout, saccades, policy, pos, which)


def search_trials(env: np.ndarray, readout: LeanReadout, centroids, layout: LeanLayout, saccades: np.ndarray,
                  policy, pos: np.ndarray, which: np.ndarray, dtype=np.float32) -> dict:
    """Given trials: retina positions (n, 2) and target candidates (n,) (indices into the policy's
    candidates) -> per-trial arrays (n,) and the success rates."""
    candidates, saccade, prob = policy
    flat, size = env.reshape(-1), env.shape[0]
    shifts_px = -np.asarray(saccades) * layout.rf_size
    target_rf = candidates[np.asarray(which)]
    cand_layers = sorted({int(layout.layer[a]) for a in candidates})
    current = quantise(sense(readout, flat, size, 0, pos, cand_layers, dtype), centroids, layout, cand_layers)

    def fovea_state(p):
        return quantise(sense(readout, flat, size, 0, p, [0], dtype), centroids, layout, [0])[:, layout.fovea]

    rc, rf = layout.rowcol, layout.rf_size
    target_pos = pos + (rc[target_rf] - rc[layout.fovea][None]) * rf
    target = fovea_state(target_pos)
    score = prob[np.arange(len(candidates))[None, :], current[:, candidates], target[:, None]]
    best = score.argmax(axis=1)
    reached = fovea_state(pos + shifts_px[saccade[best]])
    r0 = target_pos + rc[layout.fovea] * rf
    rows = r0[:, 0, None, None] + np.arange(rf)[None, :, None]
    patch = env[rows, r0[:, 1, None, None] + np.arange(rf)[None, None, :]]
    uniform = (patch == patch[:, :1, :1]).all(axis=(1, 2))
    success = reached == target
    return {"success": success, "uniform": uniform, "target_rf": target_rf, "target": target,
            "chosen_rf": candidates[best], "reached": reached, "success_rate": float(success.mean()),
            "success_rate_nontrivial": float(success[~uniform].mean()) if (~uniform).any() else 0.0}


def structure_metrics(mi: np.ndarray, layout: LeanLayout) -> dict:
    """Structure recovery (share of coupled (q, a) whose MI row peaks at the RF b* receiving a's
    content), mean MI of the coupled and of every other (q, a, b), and the number coupled."""
    target = coupled(layout, layout.saccades)
    q, a = np.nonzero(target >= 0)
    is_coupled = np.zeros(mi.shape, bool)
    is_coupled[q, a, target[q, a]] = True
    return {"structure_recovery": float(np.mean(np.argmax(mi[q, a], axis=1) == target[q, a])),
            "coupled_mi_mean": float(mi[is_coupled].mean()), "uncoupled_mi_mean": float(mi[~is_coupled].mean()),
            "n_coupled": int(len(q))}


# ----------------------------------------------------------------------------- whole run
def _maxrss_mib() -> float:
    """Peak RSS of this process: VmHWM (getrusage would include a parent's peak across exec)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run(config: LeanConfig, *, envs: np.ndarray | None = None, out_dir: str | None = None) -> dict:
    """The whole experiment; returns stage timings (s), metrics and peak memory.

    Args:
      config: the run.
      envs: (E, H, W) uint8 environments to explore instead of drawing new ones.
      out_dir: where to save counts, MI and an MI figure (skipped when None).
    """
    rng = np.random.default_rng(config.seed)
    layout = LeanLayout(config.grid, config.rf_size, config.decimation, config.n_states)
    timings: dict[str, float] = {}

    t0 = time.perf_counter()
    if envs is None:
        envs = make_environments(rng, config.n_environments, config.env_size, config.n_squares,
                                 config.min_side, config.max_side)
    search_env = make_environments(rng, 1, envs.shape[1], config.n_squares, config.min_side, config.max_side)[0]
    size = envs.shape[1]
    envs_flat = envs.reshape(-1)
    readout = make_readout(rng, layout, size)
    shifts_px = -layout.saccades * layout.rf_size
    margin = int(np.abs(shifts_px).max())
    lo, hi = margin, size - layout.size_px - margin
    timings["environments"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    env_index = rng.integers(0, envs.shape[0], config.kmeans_samples)
    pos = rng.integers(lo, hi + 1, (config.kmeans_samples, 2))
    samples = sense(readout, envs_flat, size, env_index, pos)
    centroids, inertia, n_iter = fit_kmeans_sklearn(samples, layout, max_iter=config.kmeans_max_iter,
                                                    tol=config.kmeans_tol, seed=config.seed)
    del samples
    timings["kmeans"] = time.perf_counter() - t0

    q_n, s = len(shifts_px), layout.total_states
    counts = np.zeros((q_n, s, s), np.int64)
    t_explore = t_counts = 0.0
    for e in range(envs.shape[0]):
        for start in range(0, config.n_saccades, config.chunk_size):
            n = min(config.chunk_size, config.n_saccades - start)
            t0 = time.perf_counter()
            pre, post, motor = explore_chunk(rng, readout, centroids, layout, envs_flat, size, e, shifts_px, n, lo, hi)
            t1 = time.perf_counter()
            blocked_bincount_update(counts, pre, post, motor, layout.rf_states, layout.offsets)
            t_counts += time.perf_counter() - t1
            t_explore += t1 - t0
    timings["exploration"] = t_explore
    timings["counts"] = t_counts

    t0 = time.perf_counter()
    mi = mutual_information(counts, layout.rf_states)
    timings["information"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    policy = search_policy(mi, counts, layout, layout.saccades)
    trials = search(rng, search_env, readout, centroids, layout, layout.saccades, policy, config.search_trials, lo, hi)
    timings["search"] = time.perf_counter() - t0

    metrics = {
        "structure_recovery": structure_metrics(mi, layout)["structure_recovery"],
        "search_success_rate": trials["success_rate"],
        "search_success_rate_nontrivial": trials["success_rate_nontrivial"],
        "kmeans_inertia_total": float(inertia.sum()),
        "kmeans_mean_iterations": float(n_iter.mean()),
        "n_transitions": int(counts[:, : layout.rf_states[0], :].sum()),
    }
    if out_dir is not None:
        t0 = time.perf_counter()
        _save(out_dir, counts, mi)
        timings["saving"] = time.perf_counter() - t0
    return {"timings": timings, "metrics": metrics, "maxrss_mib": _maxrss_mib()}


def _save(out_dir: str, counts: np.ndarray, mi: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out_dir, exist_ok=True)
    np.savez(os.path.join(out_dir, "model.npz"), counts=counts, mutual_information=mi)
    fig, axes = plt.subplots(2, 4, figsize=(12, 6))
    for q, ax in enumerate(axes.ravel()):
        ax.imshow(mi[q], cmap="gray", vmin=0, vmax=1)
        ax.set_title(f"q={q}")
        ax.axis("off")
    fig.savefig(os.path.join(out_dir, "mutual_information.png"), dpi=80)
    plt.close(fig)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes (2 envs x 2e4 saccades)")
    parser.add_argument("--tiny", action="store_true", help="smoke-test sizes (2 envs x 2e3 saccades)")
    parser.add_argument("--n-saccades", type=int, default=None, help="saccades per environment")
    parser.add_argument("--out", default=None, help="directory for counts, MI and a figure")
    parser.add_argument("--json", default=None, help="also write the result here")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    t_start = time.perf_counter()
    overrides = dict(TINY) if args.tiny else dict(QUICK) if args.quick else {}
    if args.n_saccades is not None:
        overrides["n_saccades"] = args.n_saccades
    config = LeanConfig(seed=args.seed, **overrides)
    result = run(config, out_dir=args.out)
    result["wall_in_process_s"] = time.perf_counter() - t_start
    result["config"] = dataclasses.asdict(config)
    text = json.dumps(result, indent=1)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text)
    print(text)
    sys.stdout.flush()
    return result


if __name__ == "__main__":
    main()
