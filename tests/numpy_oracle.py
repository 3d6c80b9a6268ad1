"""An independent NumPy reference of the whole run, for the tests (the test oracle).

It implements the model of ``docs/model.md`` in plain NumPy (float64 by default), on random
numbers given by the caller (:class:`Draws`), so that a test can draw them from the
library's keys and compare both implementations on the same saccades. It imports nothing from
``sensorimotor_jax`` and nothing from ``benchmarks`` (whose tuned baseline it shares no code
with):

* environments: white squares on black, painted with slices;
* sensor: per-pixel affine maps and per-RF pixel orders, folded into per-layer gather
  tables, so that only the pixels the retina samples are read; noise fields from their hash;
* nearest prototypes: one batched matrix product per layer (RF axis first);
* counts: a blocked ``np.bincount``, one (a, .) row block of the (Q, S, S) table at a time;
* MI: vectorised float64 NumPy (``np.add.reduceat`` over the blocks);
* visual search: sensing only the RFs the policy needs.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

# Views sensed and quantised at once (memory only: any size gives the same states).
BLOCK = 4096


@dataclasses.dataclass(frozen=True)
class Config:
    """The sizes of a run: retina layout, environment side, saccades, K-means and search settings."""

    grid: int = 7
    rf_size: int = 12
    decimation: tuple[int, ...] = (1, 2, 3, 6)
    n_states: tuple[int, ...] = (60, 30, 20, 10)
    env_size: int = 256
    n_environments: int = 10
    n_saccades: int = 100_000
    chunk_size: int = 20_000
    kmeans_samples: int = 25_000
    kmeans_max_iter: int = 100
    kmeans_tol: float = 1e-4
    search_trials: int = 1000


# The paper's saccades as content displacements (dr, dc) in RFs: content moves by one RF,
# starting with "content moves left" (m_1), then counter-clockwise on screen (rows grow
# downwards): left, down-left, down, down-right, right, up-right, up, up-left.
PAPER_SACCADES = ((0, -1), (1, -1), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1))


class Layout:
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


def paint_squares(sides: np.ndarray, corners: np.ndarray, size: int) -> np.ndarray:
    """(size, size) uint8: white (255) squares of sides (n,) and top-left corners (n, 2) on black.

    Corners may be negative or past the border; the squares are cut there.
    """
    env = np.zeros((size, size), np.uint8)
    for s, (r, c) in zip(np.asarray(sides), np.asarray(corners), strict=True):
        env[max(r, 0): max(r + s, 0), max(c, 0): max(c + s, 0)] = 255
    return env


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


class Readout(NamedTuple):
    """Per layer: (A_l, d_l) flat pixel offsets inside a view, affine alpha and beta (float32)."""

    offsets: tuple[np.ndarray, ...]
    alpha: tuple[np.ndarray, ...]
    beta: tuple[np.ndarray, ...]
    width: int


def readout_from_draws(layout: Layout, beta: np.ndarray, u: np.ndarray, perms, width: int) -> Readout:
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


def readout_from_tables(rows, cols, alpha, beta, width: int) -> Readout:
    """Gather tables from per-layer (A_l, d_l) retina rows, columns and affine maps."""
    return Readout(
        tuple(np.asarray(r, np.int64) * width + np.asarray(c, np.int64) for r, c in zip(rows, cols, strict=True)),
        tuple(np.asarray(a, np.float32) for a in alpha),
        tuple(np.asarray(b, np.float32) for b in beta),
        int(width),
    )


def sense(readout: Readout, envs_flat: np.ndarray, env_size: int, env_index, pos: np.ndarray,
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


def quantise(sensed: list[np.ndarray], centroids: list[np.ndarray], layout: Layout,
             layers=None) -> np.ndarray:
    """(T, A) int32 nearest-prototype state of every RF (retina order) of the given layers.

    One batched matrix product per layer (in the sensed vectors' precision), RF axis first:
    argmin_k |c_k|^2 - 2 x.c_k. RFs of layers not given are left at 0.
    """
    layers = range(layout.n_layers) if layers is None else layers
    t = sensed[0].shape[1]
    out = np.zeros((t, layout.n_rf), np.int32)
    for x, layer in zip(sensed, layers, strict=True):
        c = np.asarray(centroids[layer], x.dtype)  # (A_l, k, d)
        score = np.matmul(x, c.transpose(0, 2, 1))  # (A_l, T, k)
        score *= -2.0
        score += np.einsum("akd,akd->ak", c, c)[:, None, :]
        out[:, layout.rfs[layer]] = score.argmin(axis=2).T
    return out


def saccade_states(readout: Readout, centroids, layout: Layout, envs_flat: np.ndarray, env_size: int,
                   env_index: int, shifts_px: np.ndarray, pos: np.ndarray, motor: np.ndarray,
                   dtype=np.float32) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Given saccades: pre-saccadic positions (n, 2) and saccades (n,) -> (pre, post, motor) int32."""
    n = len(motor)
    motor = np.asarray(motor, np.int32)
    post_pos = pos + shifts_px[motor]
    pre = np.empty((n, layout.n_rf), np.int32)
    post = np.empty((n, layout.n_rf), np.int32)
    for start in range(0, n, BLOCK):
        sl = slice(start, start + BLOCK)
        pre[sl] = quantise(sense(readout, envs_flat, env_size, env_index, pos[sl], dtype=dtype), centroids, layout)
        post[sl] = quantise(sense(readout, envs_flat, env_size, env_index, post_pos[sl], dtype=dtype), centroids,
                            layout)
    return pre, post, motor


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


def coupled(layout: Layout, saccades: np.ndarray) -> np.ndarray:
    """(Q, A) RF receiving RF a's content under saccade q (content moves by +saccade), or -1."""
    rc = layout.rowcol[None] + np.asarray(saccades)[:, None, :]
    inside = ((rc >= 0) & (rc < layout.grid)).all(axis=-1)
    return np.where(inside, rc[..., 0] * layout.grid + rc[..., 1], -1)


def search_policy(mi: np.ndarray, counts: np.ndarray, layout: Layout, saccades: np.ndarray):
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


def search_trials(env: np.ndarray, readout: Readout, centroids, layout: Layout, saccades: np.ndarray,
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


class Draws(NamedTuple):
    """Every random number of one run, drawn by the caller (the tests draw them from the
    library's keys, so that both implementations explore the same saccades).

    env_sides (E, n), env_corners (E, n, 2): the squares of the explored environments.
    search_sides (n,), search_corners (n, 2): the squares of the search environment.
    beta, u (R, R), perms (per layer (A_l, d_l)): the sensor, see :func:`readout_from_draws`.
    kmeans_env (M,), kmeans_pos (M, 2): environment and retina position of each K-means view.
    explore_pos (E, T, 2), explore_motor (E, T): pre-saccadic positions and saccade indices
      (into :data:`PAPER_SACCADES`) of every environment's saccades.
    search_pos (n_trials, 2), search_which (n_trials,): trial positions and target candidates.
    """

    env_sides: np.ndarray
    env_corners: np.ndarray
    search_sides: np.ndarray
    search_corners: np.ndarray
    beta: np.ndarray
    u: np.ndarray
    perms: tuple[np.ndarray, ...]
    kmeans_env: np.ndarray
    kmeans_pos: np.ndarray
    explore_pos: np.ndarray
    explore_motor: np.ndarray
    search_pos: np.ndarray
    search_which: np.ndarray


def uniform_views(env: np.ndarray, size: int) -> np.ndarray:
    """(H - size + 1, W - size + 1) bool: whether the size x size view at each top-left pixel is uniform.

    Exact integer test: a window is uniform iff n * sum(x^2) == sum(x)^2 (zero variance).
    """
    x = np.asarray(env, np.int64)

    def window_sums(v):
        c = np.zeros((v.shape[0] + 1, v.shape[1] + 1), np.int64)
        c[1:, 1:] = v.cumsum(0).cumsum(1)
        return c[size:, size:] - c[:-size, size:] - c[size:, :-size] + c[:-size, :-size]

    return window_sums(x * x) * (size * size) == window_sums(x) ** 2


def run_with_draws(config: Config, draws: Draws, *, prototypes, dtype=np.float64) -> dict:
    """The whole experiment on given random draws, sensing and quantising in ``dtype``.

    Args:
      config: layout, environment size and K-means settings (the sizes come from ``draws``).
      draws: every random number of the run.
      prototypes: per layer (A_l, N_l, d_l) K-means centres to explore with (K-means from a
        random seeding is not reproducible bit for bit, so the caller gives them).

    Returns:
      dict with ``envs`` (E, H, W) uint8, ``search_env`` (H, W) uint8, ``samples`` (per layer
      (A_l, M, d_l) K-means views), ``prototypes``, ``counts`` (Q, S, S) int64, ``mi``
      (Q, A, A) float64, ``search`` (per-trial arrays, see :func:`search_trials`) and ``metrics``.
    """
    layout = Layout(config.grid, config.rf_size, config.decimation, config.n_states)
    size = config.env_size
    envs = np.stack([paint_squares(s, c, size) for s, c in zip(draws.env_sides, draws.env_corners, strict=True)])
    search_env = paint_squares(draws.search_sides, draws.search_corners, size)
    envs_flat = envs.reshape(-1)
    readout = readout_from_draws(layout, draws.beta, draws.u, draws.perms, size)
    shifts_px = -layout.saccades * layout.rf_size
    margin = int(np.abs(shifts_px).max())
    lo, hi = margin, size - layout.size_px - margin

    samples = sense(readout, envs_flat, size, draws.kmeans_env, draws.kmeans_pos, dtype=dtype)
    centroids = [np.asarray(c, dtype) for c in prototypes]

    q_n, s = len(shifts_px), layout.total_states
    counts = np.zeros((q_n, s, s), np.int64)
    n_uniform = n_views = 0
    for e, (pos, motor) in enumerate(zip(draws.explore_pos, draws.explore_motor, strict=True)):
        if pos.size and (pos.min() < lo or pos.max() > hi):
            raise ValueError(f"explore_pos of environment {e} leaves the position range [{lo}, {hi}].")
        pre, post, motor = saccade_states(readout, centroids, layout, envs_flat, size, e, shifts_px, pos, motor, dtype)
        blocked_bincount_update(counts, pre, post, motor, layout.rf_states, layout.offsets)
        uni = uniform_views(envs[e], layout.size_px)
        post_pos = pos + shifts_px[motor]
        n_uniform += int(uni[pos[:, 0], pos[:, 1]].sum() + uni[post_pos[:, 0], post_pos[:, 1]].sum())
        n_views += 2 * len(motor)

    mi = mutual_information(counts, layout.rf_states)
    policy = search_policy(mi, counts, layout, layout.saccades)
    trials = search_trials(search_env, readout, centroids, layout, layout.saccades, policy, draws.search_pos,
                           draws.search_which, dtype)
    metrics = {**structure_metrics(mi, layout), "search_success_rate": trials["success_rate"],
               "search_success_rate_nontrivial": trials["success_rate_nontrivial"],
               "uniform_target_fraction": float(trials["uniform"].mean()),
               "uniform_view_fraction": n_uniform / max(n_views, 1), "n_transitions": int(counts.sum())}
    return {"envs": envs, "search_env": search_env, "samples": samples, "prototypes": prototypes, "counts": counts,
            "mi": mi, "search": trials, "metrics": metrics}


def structure_metrics(mi: np.ndarray, layout: Layout) -> dict:
    """Structure recovery (share of coupled (q, a) whose MI row peaks at the RF b* receiving a's
    content), mean MI of the coupled and of every other (q, a, b), and the number coupled."""
    target = coupled(layout, layout.saccades)
    q, a = np.nonzero(target >= 0)
    is_coupled = np.zeros(mi.shape, bool)
    is_coupled[q, a, target[q, a]] = True
    return {"structure_recovery": float(np.mean(np.argmax(mi[q, a], axis=1) == target[q, a])),
            "coupled_mi_mean": float(mi[is_coupled].mean()), "uncoupled_mi_mean": float(mi[~is_coupled].mean()),
            "n_coupled": int(len(q))}
