"""Features matched across RFs: the paper's Fig. 4 as numbers.

For every coupled block (q, a, b*) (RF b* receives RF a's content under saccade q, see
:func:`~sensorimotor_jax.retina.coupled_targets`) and every pre-saccadic state i of a:

- the *predicted* match is ``j = argmax_j P(s^b_j | s^a_i, m_q)``
  (:func:`~sensorimotor_jax.information.predictive_block`; ties go to the lowest j,
  as in :func:`~sensorimotor_jax.plots.plot_fig4`);
- the *true* match j* is the state of b whose decoded prototype (the sensor inversion
  :func:`~sensorimotor_jax.sensor.decode_vector`, the path Fig. 4 draws) is nearest to
  i's, both reduced to the coarser of the two RFs' resolutions (Euclidean distance in
  pixel space; ties go to the lowest j*).

The reduction to the coarser decimation k keeps, by default, the top-left pixel of each
k x k block (``how="sample"``): that is the pixel an RF of decimation k senses
(``RetinaLayout.sample_pixels``), so it is what b* makes of a's feature. ``how="mean"``
averages each block instead; on the paper-scale run it scores fine-to-coarse matches
lower (0.68 against 0.85), because an edge inside a block is averaged to a grey that the
coarse RF never senses.

Rows seen fewer than ``min_count`` times have no estimate; they are left out of every
accuracy and counted. A block is *fine-to-coarse* when a's decimation is smaller than
b's, *coarse-to-fine* when larger, *same-resolution* when equal.

Chance levels: ``chance_uniform`` is the mean of 1/N^b (a uniform guess);
``chance_permutation`` is the exact expected accuracy when the model's predictions are
shuffled among the scored rows of their block (sum_j n_pred(j) n_true(j) / n^2 per
block), which keeps how often each state is predicted and so is the fairer baseline.

:func:`feature_groups` then links matched states and takes connected components
(union-find) over all RF states; see its docstring for the purity it reports.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sensorimotor_jax._checks import check_memory, is_integer, is_real
from sensorimotor_jax.metrics import feature_group_metrics, feature_match_metrics
from sensorimotor_jax.retina import DIRECTIONS, RetinaLayout, coupled_targets
from sensorimotor_jax.sensor import Sensor
from sensorimotor_jax.streaming import BlockRequest, count_table
from sensorimotor_jax.union_find import components

__all__ = [
    "DIRECTIONS",
    "REDUCTIONS",
    "FeatureMatches",
    "FeatureGroups",
    "decoded_patches",
    "reduce_patches",
    "coarse_distances",
    "permutation_chance",
    "feature_matches",
    "connected_components",
    "feature_labels",
    "feature_groups",
]

REDUCTIONS = ("sample", "mean")
# What feature_matches reads of a streamed table: each (q, a) and the RF receiving its content.
KEPT_BLOCKS = BlockRequest(pairs=frozenset({"target"}))


class FeatureMatches(NamedTuple):
    """Predicted and true matches over every coupled block; one row per (block, state i).

    blocks: (M, 3) int (q, a, b*), coupled blocks with b* inside the retina and a != b*.
    block_layers: (M, 2) int (layer of a, layer of b*).
    block_direction: (M,) int index into :data:`DIRECTIONS`.
    block_inverse: (M,) int block (q', b*, a) of the saccade q' that undoes q, -1 if none.
    block_start: (M,) int first row of each block (its rows are i = 0..N^a - 1, in order).
    block: (n,) int block of each row; state: (n,) int pre-saccadic state i of a.
    predicted: (n,) int j = argmax of the predictive row; probability: (n,) float P(j | i).
    true: (n,) int j*; row_count: (n,) int64 times (a, i) was seen before q.
    predicted_distance, true_distance: (n,) float RMS pixel distance, at the coarser
      resolution, from i's decoded feature to j's and to j*'s.
    scored: (n,) bool, row_count >= min_count (the rows every accuracy uses).
    patches: per RF, (N^a, rf_size, rf_size) float64 decoded prototypes.
    summary: see :func:`feature_matches`.
    """

    blocks: np.ndarray
    block_layers: np.ndarray
    block_direction: np.ndarray
    block_inverse: np.ndarray
    block_start: np.ndarray
    block: np.ndarray
    state: np.ndarray
    predicted: np.ndarray
    probability: np.ndarray
    true: np.ndarray
    row_count: np.ndarray
    predicted_distance: np.ndarray
    true_distance: np.ndarray
    scored: np.ndarray
    patches: tuple[np.ndarray, ...]
    summary: dict


class FeatureGroups(NamedTuple):
    """Connected sets of matched states over all RFs.

    group: (S,) int component of each global state (``layout.state_offsets[a] + i``),
      numbered 0.. in order of each component's smallest state.
    label: (S,) int decoded feature of each state (:func:`feature_labels`).
    edges: (E, 2) int distinct linked pairs of global states, smaller first.
    summary: see :func:`feature_groups`.
    """

    group: np.ndarray
    label: np.ndarray
    edges: np.ndarray
    summary: dict


# --------------------------------------------------------------------------- decoding
def decoded_patches(prototypes, sensor: Sensor, layout: RetinaLayout) -> tuple[np.ndarray, ...]:
    """Every prototype decoded to the visual feature it encodes.

    Args:
      prototypes: per layer, (A_l, N_l, d_l) K-means centres (``RunResult.prototypes``).
      sensor: the run's sensor.
      layout: the retina.

    Returns:
      Per RF a (retina order), (N^a, rf_size, rf_size) float64 images in [0, 255], each
      from :func:`~sensorimotor_jax.sensor.decode_vector`.

    Raises:
      ValueError: when the prototypes do not fit the layout, are not real numbers, or hold NaN
        or infinite values.
    """
    if len(prototypes) != layout.n_layers:
        raise ValueError(f"prototypes needs one (A_l, N_l, d_l) array per layer ({layout.n_layers}); "
                         f"got {len(prototypes)}.")
    protos = [np.asarray(p) for p in prototypes]
    for layer, p in enumerate(protos):
        want = (len(layout.rfs_of_layer[layer]), layout.n_states[layer], layout.layer_dim(layer))
        if p.shape != want:
            raise ValueError(f"prototypes[{layer}] must have shape (A_l, N_l, d_l) = {want}; got {p.shape}.")
        if p.dtype.kind not in "iuf":
            raise ValueError(f"prototypes[{layer}] must be a real (integer or float) array; got dtype {p.dtype}.")
        if not np.isfinite(p).all():
            raise ValueError(f"prototypes[{layer}] holds NaN or infinite values; pass the K-means centres.")
    protos = [p.astype(np.float64) for p in protos]
    alpha, beta = np.asarray(sensor.alpha, np.float64), np.asarray(sensor.beta, np.float64)
    perms = [np.asarray(p) for p in sensor.perm]
    out = []
    for rf in range(layout.n_rf):
        layer = int(layout.layer_of_rf[rf])
        pos = int(np.searchsorted(layout.rfs_of_layer[layer], rf))
        out.append(_decode_rf(alpha, beta, perms[layer][pos], layout, layer, pos, protos[layer][pos]))
    return tuple(out)


def _decode_rf(alpha, beta, perm, layout: RetinaLayout, layer: int, pos: int, vectors: np.ndarray,
               min_abs_alpha: float = 0.05) -> np.ndarray:
    """(N, rf_size, rf_size): :func:`~sensorimotor_jax.sensor.decode_vector` of each of one RF's (N, d)
    float64 ``vectors`` at once, the same elementwise arithmetic (so the same values)."""
    px = layout.sample_pixels(layer)[pos][perm]  # (d, 2) retina pixels in vector order
    a, b = alpha[px[:, 0], px[:, 1]], beta[px[:, 0], px[:, 1]]
    safe = np.where(np.abs(a) < min_abs_alpha, np.copysign(min_abs_alpha, a), a)
    raw = np.empty(vectors.shape, np.float64)
    raw[:, perm] = np.clip((vectors - b) / safe, 0.0, 255.0)
    k = layout.decimation[layer]
    side = layout.rf_size // k
    return raw.reshape(-1, side, side).repeat(k, axis=1).repeat(k, axis=2)  # np.kron with ones((k, k))


def reduce_patches(patches: np.ndarray, k: int, how: str = "sample") -> np.ndarray:
    """(..., P, P) images at one pixel per k x k block: (..., P/k, P/k).

    ``how="sample"`` keeps each block's top-left pixel, the pixel an RF of decimation k
    senses; ``"mean"`` averages the block.
    """
    if how not in REDUCTIONS:
        raise ValueError(f"how must be one of {REDUCTIONS}; got {how!r}.")
    x = np.asarray(patches, np.float64)
    if x.ndim < 2 or x.shape[-2] != x.shape[-1] or k < 1 or x.shape[-1] % k:
        raise ValueError(f"patches must end in a square (P, P) with P a multiple of k = {k}; got {x.shape}.")
    p = x.shape[-1]
    if how == "sample":
        return x[..., ::k, ::k]
    return x.reshape(*x.shape[:-2], p // k, k, p // k, k).mean(axis=(-3, -1))


def coarse_distances(patches_a: np.ndarray, patches_b: np.ndarray, k: int, how: str = "sample") -> np.ndarray:
    """(N^a, N^b) RMS pixel distance between the features of a and of b at one pixel per k x k block.

    Args:
      patches_a, patches_b: (N^a, P, P) and (N^b, P, P) decoded features.
      k: the coarser of the two decimations.
      how: see :func:`reduce_patches`.
    """
    ra = reduce_patches(patches_a, k, how).reshape(len(patches_a), -1)
    rb = reduce_patches(patches_b, k, how).reshape(len(patches_b), -1)
    return np.sqrt(((ra[:, None, :] - rb[None, :, :]) ** 2).mean(axis=-1))


def permutation_chance(predicted: np.ndarray, true: np.ndarray) -> float:
    """Expected accuracy of ``predicted`` shuffled uniformly among the rows: sum_j n_pred(j) n_true(j) / n^2.

    0.0 for no rows.
    """
    predicted, true = np.asarray(predicted, np.int64), np.asarray(true, np.int64)
    n = len(predicted)
    if n == 0:
        return 0.0
    m = int(max(predicted.max(), true.max())) + 1
    return float(np.bincount(predicted, minlength=m) @ np.bincount(true, minlength=m)) / n**2


# --------------------------------------------------------------------------- matches
def _check_inputs(counts, layout: RetinaLayout, saccades) -> tuple[np.ndarray, np.ndarray]:
    """Shapes and dtypes, and the counts' values as the information functions check them (of a
    StreamedCounts only the dtype here: each block is checked as it is read)."""
    counts = count_table(counts, layout.rf_n_states, host=True)
    saccades = np.asarray(saccades)
    if saccades.ndim != 2 or saccades.shape[1] != 2 or (saccades.size and saccades.dtype.kind not in "iu"):
        raise ValueError(f"saccades must be a (Q, 2) integer array; got shape {saccades.shape}, "
                         f"dtype {saccades.dtype}.")
    s = layout.total_states
    if counts.shape != (len(saccades), s, s):
        raise ValueError(f"counts must have shape (Q, S, S) = {(len(saccades), s, s)} for this layout and "
                         f"{len(saccades)} saccades; got {counts.shape}.")
    counts.check()
    return counts, saccades


def _check_min_count(min_count) -> int:
    if isinstance(min_count, bool) or not isinstance(min_count, int | np.integer) or min_count < 1:
        raise ValueError(f"min_count must be an integer >= 1 (never-seen rows have no estimate); got {min_count!r}.")
    return int(min_count)


def feature_matches(
    counts,
    prototypes,
    sensor: Sensor,
    layout: RetinaLayout,
    saccades,
    *,
    min_count: int = 1,
    how: str = "sample",
) -> FeatureMatches:
    """Predicted against true matches over every coupled block, with a summary.

    Args:
      counts: (Q, S, S) transition counts (``RunResult.counts``).
      prototypes: per layer, (A_l, N_l, d_l) K-means centres.
      sensor: the run's sensor.
      layout: the retina.
      saccades: (Q, 2) content displacements.
      min_count: rows seen fewer times are not scored (>= 1: never-seen rows have no estimate).
      how: reduction to the coarser resolution (:func:`reduce_patches`).

    Returns:
      A :class:`FeatureMatches`. Its ``summary`` holds, over every scored state of every
      coupled block, ``feature_match_accuracy``, ``feature_match_accuracy_visit_weighted``
      (rows weighted by how often they were seen), ``feature_match_chance`` (permutation
      baseline), ``feature_match_chance_uniform``, ``feature_match_n_blocks``,
      ``feature_match_n_states`` and ``feature_match_n_unscored`` (rows below
      ``min_count``); the same accuracy, chances and ``n_states`` for each of
      :data:`DIRECTIONS` as ``feature_match_accuracy_<direction>`` and so on; and
      ``per_layer_pair``, one dict per (layer_a, layer_b) with ``layer_a``, ``layer_b``,
      ``direction``, ``n_blocks``, ``n_states``, ``n_unscored``, ``accuracy``,
      ``accuracy_visit_weighted``, ``chance_permutation``, ``chance_uniform``,
      ``rms_predicted`` and ``rms_true`` (mean of ``predicted_distance`` and of
      ``true_distance``). A value over no state is None.

    Raises:
      ValueError: for inputs that do not fit the layout, counts that are not whole numbers in
        [0, 2^63) (as :func:`~sensorimotor_jax.normalized_mutual_information` checks them),
        prototypes that are not finite real numbers, ``min_count < 1`` or an unknown ``how``.
    """
    min_count = _check_min_count(min_count)
    if how not in REDUCTIONS:
        raise ValueError(f"how must be one of {REDUCTIONS}; got {how!r}.")
    counts, saccades = _check_inputs(counts, layout, saccades)
    patches = decoded_patches(prototypes, sensor, layout)
    target = coupled_targets(layout, saccades)
    n_states = layout.rf_n_states
    blocks = [(q, a, int(target[q, a])) for q in range(len(saccades)) for a in range(layout.n_rf)
              if target[q, a] >= 0 and target[q, a] != a]
    names = ("block", "state", "predicted", "probability", "true", "row_count", "predicted_distance",
             "true_distance")
    rows = {k: [] for k in names}
    for m, (q, a, b) in enumerate(blocks):
        block = counts.block(q, a, b)
        seen = block.sum(axis=1)
        # predictive_block's rows, in float64 on the host (no device program per block shape).
        p = np.where(seen[:, None] > 0, block / np.maximum(seen, 1)[:, None], 1.0 / n_states[b])
        k = max(layout.decimation[layout.layer_of_rf[a]], layout.decimation[layout.layer_of_rf[b]])
        dist = coarse_distances(patches[a], patches[b], k, how)
        i = np.arange(n_states[a])
        pred, true = np.argmax(p, axis=1), np.argmin(dist, axis=1)
        for name, v in zip(names, (np.full(n_states[a], m), i, pred, p[i, pred], true, seen.astype(np.int64),
                                   dist[i, pred], dist[i, true]), strict=True):
            rows[name].append(v)
    cat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in rows.items()}
    for k in ("block", "state", "predicted", "true", "row_count"):
        cat[k] = cat[k].astype(np.int64)
    blocks = np.asarray(blocks, np.int64).reshape(-1, 3)
    layers = layout.layer_of_rf[blocks[:, 1:]].reshape(-1, 2).astype(np.int64)
    dec = np.asarray(layout.decimation)[layers]
    direction = np.where(dec[:, 0] < dec[:, 1], 0, np.where(dec[:, 0] > dec[:, 1], 1, 2)).astype(np.int64)
    index = {(int(q), int(a)): m for m, (q, a, _) in enumerate(blocks)}
    undo = [np.flatnonzero((saccades == -s).all(axis=1)) for s in saccades]
    inverse = np.array([index.get((int(undo[q][0]), int(b)), -1) if len(undo[q]) else -1 for q, _, b in blocks],
                       np.int64)
    start = np.concatenate([[0], np.cumsum([n_states[a] for _, a, _ in blocks])[:-1]]).astype(np.int64)
    scored = cat["row_count"] >= min_count
    matches = FeatureMatches(blocks, layers, direction, inverse, start[: len(blocks)], cat["block"], cat["state"],
                             cat["predicted"], cat["probability"], cat["true"], cat["row_count"],
                             cat["predicted_distance"], cat["true_distance"], scored, patches, None)
    return matches._replace(summary=feature_match_metrics(matches, n_states))




# --------------------------------------------------------------------------- groups
def connected_components(n_nodes: int, edges) -> np.ndarray:
    """(n_nodes,) int component of each node of an undirected graph (:func:`~sensorimotor_jax.union_find.components`).

    Components are numbered 0.. in order of their smallest node.

    Args:
      n_nodes: number of nodes.
      edges: (E, 2) int node pairs (self-loops and repeats are allowed).

    Raises:
      ValueError: for ``n_nodes`` not an integer >= 0 or past the memory, and for edges that are
        not integer node indices in [0, n_nodes).
    """
    if not is_integer(n_nodes) or n_nodes < 0:
        raise ValueError(f"n_nodes must be an integer >= 0; got {n_nodes!r}.")
    n_nodes = int(n_nodes)
    check_memory(128 * n_nodes, f"the union-find of n_nodes = {n_nodes} nodes", "pass fewer nodes")
    edges = np.asarray(edges)
    if edges.size and edges.dtype.kind not in "iu":
        raise ValueError(f"edges must be an (E, 2) array of integer node indices; got dtype {edges.dtype}.")
    if edges.size % 2 or (edges.size and edges.shape[-1] != 2):
        raise ValueError(f"edges must have shape (E, 2); got {edges.shape}.")
    edges = edges.astype(np.int64).reshape(-1, 2)
    if edges.size and (edges.min() < 0 or edges.max() >= n_nodes):
        raise ValueError(f"edges must hold node indices in [0, {n_nodes}); got values in "
                         f"[{edges.min()}, {edges.max()}].")
    roots = components(n_nodes, edges[:, 0], edges[:, 1])
    return np.unique(roots, return_inverse=True)[1].reshape(-1).astype(np.int64)


def _check_level(level) -> None:
    if not is_real(level):
        raise ValueError(f"level must be a finite number (the labels' binarisation level, in pixel units); "
                         f"got {level!r}.")


def feature_labels(patches: tuple[np.ndarray, ...], layout: RetinaLayout, *, level: float = 127.5,
                   how: str = "sample") -> np.ndarray:
    """(S,) int decoded feature of every global state: its binary pattern at the coarsest resolution.

    Each decoded prototype is reduced to the layout's coarsest decimation
    (:func:`reduce_patches`) and thresholded at ``level``; the label is that bit pattern
    read as an integer (row-major, first pixel = lowest bit). States of any resolution that
    encode the same visual feature share it (a 2x2 pattern, 16 labels, on the paper's retina).
    """
    _check_level(level)
    k = max(layout.decimation)
    side = layout.rf_size // k
    if side * side > 62:
        raise ValueError(f"the coarsest RF keeps {side}x{side} pixels, too many bits for an integer label "
                         f"(at most 62); raise the coarsest RetinaLayout.decimation.")
    weights = 2 ** np.arange(side * side, dtype=np.int64)
    return np.concatenate([(reduce_patches(p, k, how).reshape(len(p), -1) > level).astype(np.int64) @ weights
                           for p in patches])


def feature_groups(
    matches: FeatureMatches,
    layout: RetinaLayout,
    *,
    threshold: float = 0.5,
    min_count: int = 1,
    mutual: bool = True,
    level: float = 127.5,
    how: str = "sample",
    n_shuffles: int = 20,
    seed: int = 0,
) -> FeatureGroups:
    """Group the states of all RFs into features: connected sets of confident matches.

    A match (a, i) -> (b*, j) in block (q, a, b*) is *confident* when j is i's predicted
    match with P(j | i, m_q) >= ``threshold`` and the row was seen at least ``min_count``
    times (only the argmax is used; above 0.5 no other j could qualify). With ``mutual``
    (the default) a link also needs the reverse match: under the saccade that undoes q,
    (b*, j) -> (a, i) is confident too. Without it, one-way links chain every fine feature
    to the few coarse states it shares and, through the few wrong links, everything into
    one group (859 of 860 states on the paper-scale run). Groups are the connected
    components over all S states; a state never linked is a singleton.

    Purity: each state carries the decoded feature of :func:`feature_labels` (its decoded
    prototype at the layout's coarsest resolution, binarised at ``level``). A group's purity
    is the fraction of its states carrying its commonest label. Singletons are pure by
    construction and are left out: ``feature_group_purity`` is the mean purity of the groups
    of two or more states, weighted by their size. ``feature_group_purity_chance`` is the
    same after shuffling the labels among those states (mean of ``n_shuffles`` seeded shuffles).

    Args:
      matches: from :func:`feature_matches` (its ``patches`` give the labels).
      layout: the retina ``matches`` was measured on.
      threshold: least P(j | i, m_q) of a confident match, in (0, 1].
      min_count: least row count of a confident match (>= 1).
      mutual: link only matches confident both ways.
      level: binarisation level of the labels, in pixel units.
      how: reduction for the labels (:func:`reduce_patches`).
      n_shuffles, seed: the chance baseline (``n_shuffles >= 1``).

    Raises:
      ValueError: for a ``threshold`` outside (0, 1], ``min_count < 1``, ``n_shuffles < 1``, a
        ``level`` that is not a finite number, or a ``layout`` other than the matches'.

    Returns:
      A :class:`FeatureGroups`; its ``summary`` holds ``feature_group_purity``,
      ``feature_group_purity_chance`` (both None without links), ``feature_groups_n`` (groups
      of >= 2 states), ``feature_groups_n_singletons``, ``feature_groups_largest`` (states in
      the largest group), ``feature_groups_n_links`` (distinct linked pairs), ``feature_groups_link_accuracy``
      (fraction of the linking matches whose j is the true match j*; None without links) and
      ``feature_groups_n_labels`` (distinct labels over all states).
    """
    if not 0.0 < float(threshold) <= 1.0:
        raise ValueError(f"threshold must be in (0, 1]; got {threshold!r}.")
    min_count = _check_min_count(min_count)
    if not is_integer(n_shuffles) or n_shuffles < 1:
        raise ValueError(f"n_shuffles must be an integer >= 1 (the shuffles of the chance baseline); "
                         f"got {n_shuffles!r}.")
    _check_level(level)
    if len(matches.patches) != layout.n_rf:
        raise ValueError(f"matches has {len(matches.patches)} RFs but the layout {layout.n_rf}: pass the layout "
                         f"feature_matches measured.")
    confident = (matches.probability >= threshold) & (matches.row_count >= min_count)
    keep = confident.copy()
    if mutual:
        inv = matches.block_inverse[matches.block]
        back = np.where(inv >= 0, matches.block_start[np.maximum(inv, 0)] + matches.predicted, 0)
        keep &= (inv >= 0) & confident[back] & (matches.predicted[back] == matches.state)
    off = layout.state_offsets
    blk = matches.blocks[matches.block[keep]]
    edges = np.stack([off[blk[:, 1]] + matches.state[keep], off[blk[:, 2]] + matches.predicted[keep]], axis=1)
    edges = np.unique(np.sort(edges, axis=1), axis=0).reshape(-1, 2)  # a mutual link comes from both of its blocks
    group = connected_components(layout.total_states, edges)
    label = feature_labels(matches.patches, layout, level=level, how=how)
    summary = feature_group_metrics(group, label, edges, matches.predicted[keep] == matches.true[keep],
                                    n_shuffles=n_shuffles, seed=seed)
    return FeatureGroups(group, label, edges, summary)
