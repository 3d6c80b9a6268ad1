"""Stage ``grounding``: the feature matches and groups, the stay counts and both maps of the visual
field, as :func:`sensorimotor_jax.pipeline.run` computes them, against NumPy + scikit-learn.

The baseline does the same work the lean way: the matches from each coupled block's argmax and the
decoded prototypes' nearest neighbours (vectorised NumPy), the groups as connected components of
the mutual confident matches (``scipy.sparse.csgraph``), the stay counts from sensing the same
fixations (the lean sensor, one ``np.bincount`` per RF) and the continuity map as non-metric MDS
of the information distance (``sklearn.manifold.MDS``). It fits no structure map (ours does).
"""

from __future__ import annotations

import types

import jax
import numpy as np

from benchmarks import lean_numpy_pipeline as lean
from benchmarks.context import Context
from benchmarks.timing import StageTimer
from sensorimotor_jax import pipeline
from sensorimotor_jax.exploration import sample_positions
from sensorimotor_jax.features import feature_groups, feature_matches
from sensorimotor_jax.metrics import coupling_metrics
from sensorimotor_jax.retina import coupled_targets, position_bounds
from sensorimotor_jax.statistics import block_statistics

N_FIXATIONS = 10_000  # per environment, as ExperimentConfig.n_fixations


def _lean_matches(counts, centroids, sensor, layout, saccades):
    """(predicted, true, probability, blocks) of every coupled block's states, vectorised NumPy."""
    alpha, beta = np.asarray(sensor.alpha, np.float64), np.asarray(sensor.beta, np.float64)
    off, n = layout.state_offsets, layout.rf_n_states
    patches = []
    for rf in range(layout.n_rf):
        layer = int(layout.layer_of_rf[rf])
        pos = int(np.searchsorted(layout.rfs_of_layer[layer], rf))
        perm = np.asarray(sensor.perm[layer])[pos]
        px = layout.sample_pixels(layer)[pos][perm]
        a = alpha[px[:, 0], px[:, 1]]
        a = np.where(np.abs(a) < 0.05, np.copysign(0.05, a), a)
        raw = np.empty((n[rf], len(perm)))
        raw[:, perm] = np.clip((np.asarray(centroids[layer][pos], np.float64) - beta[px[:, 0], px[:, 1]]) / a, 0, 255)
        k = layout.decimation[layer]
        side = layout.rf_size // k
        patches.append(raw.reshape(-1, side, side).repeat(k, 1).repeat(k, 2))
    target = coupled_targets(layout, saccades)
    out = []
    for q in range(len(saccades)):
        for a in range(layout.n_rf):
            b = int(target[q, a])
            if b < 0 or b == a:
                continue
            block = counts[q, off[a]: off[a] + n[a], off[b]: off[b] + n[b]].astype(np.float64)
            seen = block.sum(1, keepdims=True)
            p = np.where(seen > 0, block / np.maximum(seen, 1), 1.0 / n[b])
            k = max(layout.decimation[layout.layer_of_rf[a]], layout.decimation[layout.layer_of_rf[b]])
            ra, rb = patches[a][:, ::k, ::k].reshape(n[a], -1), patches[b][:, ::k, ::k].reshape(n[b], -1)
            true = ((ra[:, None] - rb[None]) ** 2).sum(-1).argmin(1)
            pred = p.argmax(1)
            out.append((q, a, b, pred, true, p[np.arange(n[a]), pred]))
    return out


def _lean_groups(matches, layout, saccades, threshold=0.5):
    """Connected components of the mutual confident matches over all S states."""
    import scipy.sparse
    import scipy.sparse.csgraph

    off = layout.state_offsets
    best = {(q, a): (b, pred, prob) for q, a, b, pred, _, prob in matches}
    undo = {q: int(np.flatnonzero((saccades == -saccades[q]).all(1))[0]) for q in range(len(saccades))
            if ((saccades == -saccades[q]).all(1)).any()}
    rows, cols = [], []
    for (q, a), (b, pred, prob) in best.items():
        if q not in undo or (undo[q], b) not in best:
            continue
        b2, pred2, prob2 = best[(undo[q], b)]
        i = np.flatnonzero((prob >= threshold) & (prob2[pred] >= threshold) & (pred2[pred] == np.arange(len(pred))))
        rows.append(off[a] + i)
        cols.append(off[b] + pred[i])
    s = layout.total_states
    r, c = np.concatenate(rows or [[]]).astype(int), np.concatenate(cols or [[]]).astype(int)
    graph = scipy.sparse.coo_matrix((np.ones(len(r)), (r, c)), shape=(s, s))
    return scipy.sparse.csgraph.connected_components(graph, directed=False)[1]


def _lean_stay(ctx: Context, centroids_np, positions):
    states = np.concatenate([lean.quantise(lean.sense(ctx.lean_readout, ctx.envs_flat, ctx.env_size, e, pos),
                                           centroids_np, ctx.lean_layout) for e, pos in enumerate(positions)])
    return lean.blocked_bincount_counts(states, states, np.zeros(len(states), np.int32), n_states=ctx.n_states,
                                        n_motors=1)[0]


def _lean_continuity(stay, n_states):
    from sklearn.manifold import MDS

    from sensorimotor_jax.map_continuity import information_distance  # host NumPy already

    d = information_distance(stay, n_states)
    return MDS(n_components=2, metric=False, dissimilarity="precomputed", n_init=1, random_state=0,
               normalized_stress="auto").fit_transform(d)


def bench(ctx: Context, timer: StageTimer) -> None:
    s, layout = ctx.sizes, ctx.layout
    counts, centroids = ctx.counts(), ctx.centroids()
    centroids_np = [np.asarray(c) for c in centroids]
    stats = jax.tree.map(np.asarray, block_statistics(counts.astype(np.float32), n_states=ctx.n_states))
    envs = np.asarray(ctx.envs())
    config = pipeline.ExperimentConfig(n_environments=s.n_environments, n_fixations=N_FIXATIONS)
    his = position_bounds(np.array([envs.shape[1:]] * len(envs)), layout, ctx.margin, [f"image {e}" for e in
                                                                                      range(len(envs))])
    setup = types.SimpleNamespace(envs=types.SimpleNamespace(shapes=np.array([envs.shape[1:]] * len(envs)),
                                                             image=lambda e: envs[e]),
                                  readout=ctx.readout, his=his, margin=ctx.margin)
    key = pipeline.stage_keys(ctx.key).fixations
    positions = [np.asarray(sample_positions(jax.random.fold_in(key, e), N_FIXATIONS, ctx.margin, his[e]))
                 for e in range(len(envs))]

    def ours_fn():  # the grounding block of pipeline._run, the stay counts waited for at once
        matches = feature_matches(counts, centroids_np, ctx.sensor, layout, ctx.saccades)
        groups = feature_groups(matches, layout, seed=pipeline.host_seed(pipeline.stage_keys(ctx.key).shuffles))
        stay = pipeline._stay_counts(config, key, setup, centroids)
        coupling = coupling_metrics(stats, layout, ctx.saccades)
        maps = pipeline._maps(layout, stats, stay, coupling["coupling_graph"])
        return matches, groups, stay, maps

    def lean_fn():
        matches = _lean_matches(counts, centroids_np, ctx.sensor, layout, ctx.saccades)
        groups = _lean_groups(matches, layout, ctx.saccades)
        stay = _lean_stay(ctx, centroids_np, positions)
        return matches, groups, stay, _lean_continuity(stay, ctx.n_states)

    ours, base = timer.pair(ours_fn, lean_fn)
    o_matches, o_groups, o_stay, _ = ours["out"]
    b_matches, b_groups, b_stay, _ = base["out"]
    b_pred = np.concatenate([m[3] for m in b_matches])
    b_true = np.concatenate([m[4] for m in b_matches])
    timer.row(f"grounding: feature matches + groups, stay counts of {s.n_environments} x {N_FIXATIONS} fixations, "
              "structure + continuity maps", ours, base,
              baseline="NumPy + scipy + scikit-learn MDS (no structure map)",
              checks={"stay_counts_equal": bool(np.array_equal(o_stay, b_stay)),
                      "predicted_equal": bool(np.array_equal(o_matches.predicted, b_pred)),
                      "true_equal": bool(np.array_equal(o_matches.true, b_true)),
                      "groups_equal": int(o_groups.summary["feature_groups_n"]) ==
                      int(np.sum(np.bincount(b_groups) >= 2))},
              note="ours: feature_matches, feature_groups, pipeline._stay_counts, coupling_metrics, pipeline._maps")
