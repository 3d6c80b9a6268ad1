"""Scalar summaries of a learned model against the ground truth of the layout: every metric
of a run's ``results.json`` comes from here (:func:`run_metrics` assembles them)."""

from __future__ import annotations

import numpy as np

from sensorimotor_jax._checks import check_array, is_real
from sensorimotor_jax.joint_structure import joint_structure
from sensorimotor_jax.map_scores import d_metric, d_topo, procrustes_disparity
from sensorimotor_jax.retina import DIRECTIONS, RetinaLayout, coupled_targets
from sensorimotor_jax.search import SearchTrials
from sensorimotor_jax.statistics import BlockStatistics, benjamini_yekutieli_cutoff

__all__ = ["structure_metrics", "search_metrics", "coupling_metrics", "feature_match_metrics", "feature_group_metrics",
           "map_metrics", "joint_metrics", "exploration_metrics", "run_metrics"]


def structure_metrics(mutual_information: np.ndarray, layout: RetinaLayout, saccades: np.ndarray) -> dict:
    """How well the MI matrices reveal which RF receives which RF's content.

    Args:
      mutual_information: (Q, A, A) normalised MI.
      layout: the retina.
      saccades: (Q, 2) content displacements.

    Returns:
      dict with ``structure_recovery`` (fraction of coupled (q, a) whose row argmax is
      b*; ``..._same_resolution`` and ``..._cross_resolution``: over the (q, a) whose b*
      is of the same or of another layer's resolution, 0.0 when there are none),
      ``coupled_mi_mean`` (mean of mi[q, a, b*]), ``uncoupled_mi_mean`` (mean over
      every other (q, a, b)), and ``n_coupled``.

    Raises:
      ValueError: for saccades as :func:`~sensorimotor_jax.coupled_targets`, or MI that is
        not a finite real (Q, A, A) array.
    """
    target = coupled_targets(layout, saccades)
    mi = np.asarray(check_array("mutual_information", mutual_information, (*target.shape, layout.n_rf),
                                kinds="iuf"))
    q, a = np.nonzero(target >= 0)
    b = target[q, a]
    return {
        **_recoveries("structure_recovery", np.argmax(mi, axis=2), layout, q, a, b),  # float64 would tie the same
        "coupled_mi_mean": float(mi[q, a, b].astype(np.float64).mean()),  # in C order, as a mask takes them
        "uncoupled_mi_mean": _uncoupled_mean(mi, q, a, b),
        "n_coupled": int(len(q)),
    }


_MEAN_CELLS = 1 << 24  # cells of the MI taken in float64 at once (268 MB); 11 x 11 with every saccade has 1.8e6


def _uncoupled_mean(mi: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """The float64 mean of ``mi`` over every (q, a, b) but the coupled ones, in slabs of
    saccades of at most ``_MEAN_CELLS`` cells (one slab: NumPy's mean of the masked array)."""
    n_q = mi.shape[0]
    step = max(1, _MEAN_CELLS // max(1, mi[0].size))
    total, count = 0.0, 0
    for q0 in range(0, n_q, step):
        part = np.asarray(mi[q0 : q0 + step], np.float64)
        keep = np.ones(part.shape, bool)
        rows = (q >= q0) & (q < q0 + step)
        keep[q[rows] - q0, a[rows], b[rows]] = False
        values = part[keep]
        if step >= n_q:
            return float(values.mean())
        total, count = total + float(values.sum()), count + len(values)
    return total / count


def search_metrics(trials: SearchTrials) -> dict:
    """Success rates of a batch of search trials of up to K saccades (K = ``chosen_path.shape[1]``).

    Returns:
      dict with ``search_success_rate`` (success within K), ``search_success_by_step`` (list of
      K: the fraction of trials that succeeded within 1, 2, ..., K saccades; its last entry is
      ``search_success_rate``), ``search_success_rate_nontrivial`` and
      ``search_success_by_step_nontrivial`` (the same over trials whose target patch is not
      uniform; NaN-free: 0.0 when there are none), ``uniform_target_fraction`` and
      ``search_trials``.

    Raises:
      ValueError: unless ``success`` and ``uniform_target`` are (n,) bool, ``steps`` (n,)
        integer and ``chosen_path`` (n, K) integer arrays with n >= 1 and K >= 1.
    """
    success = np.asarray(check_array("trials.success", trials.success, (None,), kinds="b"))
    n = success.shape[0]
    uniform = np.asarray(check_array("trials.uniform_target", trials.uniform_target, (n,), kinds="b"))
    steps = np.asarray(check_array("trials.steps", trials.steps, (n,), kinds="iu"))
    k = check_array("trials.chosen_path", trials.chosen_path, (n, None), kinds="iu").shape[1]
    if n < 1 or k < 1:
        raise ValueError(f"trials must hold n >= 1 trials of K >= 1 saccades; got n = {n}, K = {k}.")
    nontrivial = ~uniform
    # (K, n): trial succeeded within j + 1 saccades.
    within = success[None] & (steps[None] <= np.arange(1, k + 1)[:, None])
    return {
        "search_success_rate": float(success.mean()),
        "search_success_by_step": [float(x) for x in within.mean(axis=1)],
        "search_success_rate_nontrivial": float(success[nontrivial].mean()) if nontrivial.any() else 0.0,
        "search_success_by_step_nontrivial": ([float(x) for x in within[:, nontrivial].mean(axis=1)]
                                              if nontrivial.any() else [0.0] * k),
        "uniform_target_fraction": float(uniform.mean()),
        "search_trials": int(success.size),
    }


def coupling_metrics(
    stats: BlockStatistics, layout: RetinaLayout, saccades: np.ndarray, *, alpha: float = 0.01,
    slab: int | None = None,
) -> dict:
    """Which RF receives which RF's content, by the bias-corrected and the significance rules.

    The true couplings are the (q, a, b*) of :func:`~sensorimotor_jax.coupled_targets` (RF a's
    content lands on b* under saccade q); every other (q, a, b), ``a == b`` included, is
    uncoupled. The coupling graph is the set of (q, a, b) that the Benjamini-Yekutieli
    procedure rejects at false discovery rate ``alpha``, over the blocks with ``dof > 0`` (the
    others cannot be tested and are not counted as hypotheses). The procedure is exact, in
    float64: it can reject only p-values at most ``alpha``, so those and the number of
    tests decide it (:func:`~sensorimotor_jax.statistics.benjamini_yekutieli_cutoff`).

    The fields are read ``slab`` saccades at a time (``field[q0:q1]``), so statistics on
    disk (a streamed run's :mod:`~sensorimotor_jax.statistics_store`) are summarised in
    bounded memory: O(slab A^2 + Q A + detected couplings).

    Args:
      stats: the :func:`~sensorimotor_jax.block_statistics` of the counts, (Q, A, A) fields
        (arrays, or anything with ``shape``, ``dtype`` and ``[q0:q1]`` slices).
      layout: the retina.
      saccades: (Q, 2) content displacements.
      alpha: false discovery rate of the coupling graph, in (0, 1).
      slab: saccades read at a time (None: all Q).

    Returns:
      dict with ``structure_recovery_miller_madow`` and ``structure_recovery_significance``
      (fraction of coupled (q, a) whose row argmax of ``nmi_miller_madow`` / of ``z`` is b*;
      0.0 when no (q, a) is coupled; each also ``..._same_resolution`` and
      ``..._cross_resolution``, as in :func:`structure_metrics`), ``coupling_precision`` (true couplings among the
      detected; 1.0 when none is detected), ``coupling_recall`` (detected among the true
      couplings; 0.0 when there are none), ``n_couplings_detected``, ``n_couplings_tested``,
      ``coupling_alpha`` and ``coupling_graph`` (the detected (q, a, b) as a sorted list of
      [q, a, b] ints); ``coupling_strongest`` (the argmax-z coupling [q, a, b] of every (q, a)
      whose block the graph holds, sorted) and ``coupling_strongest_z`` (their z, float64): the
      couplings the structure map is fitted to, that the joint rule is checked on
      (:func:`joint_metrics`).
    """
    if not (is_real(alpha) and 0.0 < float(alpha) < 1.0):
        raise ValueError(f"alpha must be in (0, 1); got {alpha!r}.")
    target = coupled_targets(layout, saccades)
    n_q, n_rf = target.shape
    shape = (n_q, n_rf, n_rf)
    slab = n_q if slab is None else max(1, int(slab))
    fields = {name: getattr(stats, name) for name in _COUPLING_FIELDS}
    for name, value in fields.items():
        if not hasattr(value, "shape") or not hasattr(value, "dtype"):
            fields[name] = value = np.asarray(value)
        if tuple(value.shape) != shape:
            raise ValueError(f"stats.{name} has shape {tuple(value.shape)}; expected (Q, A, A) = {shape} "
                             f"for {n_q} saccades and {n_rf} RFs.")
    best = {name: np.zeros((n_q, n_rf), np.int64) for name in ("nmi_miller_madow", "z")}
    best_z = np.zeros((n_q, n_rf), np.float64)
    n_tested, index, p_low = 0, [], []
    for q0 in range(0, n_q, slab):
        q1 = min(q0 + slab, n_q)
        part = {name: check_array(f"stats.{name}[{q0}:{q1}]", np.asarray(value[q0:q1]), (q1 - q0, n_rf, n_rf),
                                  kinds="iu" if name == "dof" else "iuf") for name, value in fields.items()}
        p = part["p_value"]
        bad = ~((p >= 0) & (p <= 1))  # NaN too
        if bad.any():
            i, a, b = (int(v) for v in np.argwhere(bad)[0])
            raise ValueError(f"stats.p_value[{q0 + i}, {a}, {b}] = {p[i, a, b]} is not a probability in [0, 1].")
        for name in best:
            best[name][q0:q1] = np.argmax(part[name], axis=2)
        best_z[q0:q1] = np.take_along_axis(part["z"], best["z"][q0:q1, :, None], axis=2)[..., 0]
        candidate = (part["dof"] > 0).ravel()
        n_tested += int(candidate.sum())
        candidate &= p.ravel() <= alpha
        index.append(np.flatnonzero(candidate) + q0 * n_rf * n_rf)
        p_low.append(p.ravel()[candidate].astype(np.float64))
        del part, p, candidate
    index, p_low = np.concatenate(index), np.concatenate(p_low)
    cutoff = benjamini_yekutieli_cutoff(p_low, n_tested, alpha=float(alpha))
    detected = index[p_low <= cutoff]  # sorted flat (q, a, b) indices
    q, a = np.nonzero(target >= 0)
    b = target[q, a]
    n_detected = len(detected)
    hits = int(np.isin(detected, (q * n_rf + a) * n_rf + b).sum())
    strongest = (np.arange(n_q)[:, None] * n_rf + np.arange(n_rf)[None, :]) * n_rf + best["z"]  # (Q, A) flat
    strong = np.isin(strongest, detected)

    return {
        **_recoveries("structure_recovery_miller_madow", best["nmi_miller_madow"], layout, q, a, b),
        **_recoveries("structure_recovery_significance", best["z"], layout, q, a, b),
        "coupling_precision": hits / n_detected if n_detected else 1.0,
        "coupling_recall": hits / len(q) if len(q) else 0.0,
        "n_couplings_detected": n_detected,
        "n_couplings_tested": n_tested,
        "coupling_alpha": float(alpha),
        "coupling_graph": np.stack(np.unravel_index(detected, shape), axis=1).tolist(),
        "coupling_strongest": np.stack(np.unravel_index(strongest[strong], shape), axis=1).tolist(),
        "coupling_strongest_z": best_z[strong].tolist(),
    }


_COUPLING_FIELDS = ("nmi_miller_madow", "z", "p_value", "dof")
_COUPLING_LISTS = ("coupling_graph", "coupling_strongest", "coupling_strongest_z")  # not results.json's scalars


def _recoveries(name: str, best: np.ndarray, layout: RetinaLayout, q, a, b) -> dict:
    """``{name: fraction of the coupled (q, a) whose row argmax of a score (``best``, (Q, A)) is b,
    name_same_resolution: the same over the b of a's decimation, name_cross_resolution: over the
    others}`` (0.0 for none)."""
    hit = best[q, a] == b
    dec = np.asarray(layout.decimation)[np.asarray(layout.layer_of_rf)]
    same = dec[a] == dec[b]
    out = {}
    for suffix, mask in (("", slice(None)), ("_same_resolution", same), ("_cross_resolution", ~same)):
        out[name + suffix] = float(hit[mask].mean()) if hit[mask].size else 0.0
    return out


# --------------------------------------------------------------------------- features
def _permutation_chances(block: np.ndarray, predicted: np.ndarray, true: np.ndarray, n_blocks: int) -> np.ndarray:
    """:func:`permutation_chance` of every block's rows at once, in O(rows + blocks): (n_blocks,)
    float64, 0.0 for a block without rows. ``block``, ``predicted``, ``true``: (R,) ints."""
    m = int(max(predicted.max(initial=0), true.max(initial=0))) + 1
    n_pred = np.bincount(block * m + predicted, minlength=n_blocks * m).reshape(n_blocks, m)
    n_true = np.bincount(block * m + true, minlength=n_blocks * m).reshape(n_blocks, m)
    agree = np.einsum("bj,bj->b", n_pred, n_true)  # int64, exact
    n = np.bincount(block, minlength=n_blocks)
    return np.where(n > 0, agree / np.maximum(n, 1).astype(np.float64) ** 2, 0.0)


def feature_match_metrics(matches, n_states) -> dict:
    """The summary of :func:`~sensorimotor_jax.features.feature_matches` (see its Returns).

    Args:
      matches: a :class:`~sensorimotor_jax.features.FeatureMatches` (its row and block arrays).
      n_states: (A,) states per RF (``layout.rf_n_states``).
    """
    blocks, layers, direction, scored = matches.blocks, matches.block_layers, matches.block_direction, matches.scored
    n_states = np.asarray(n_states)
    cat = {"block": matches.block, "predicted": matches.predicted, "true": matches.true,
           "row_count": matches.row_count, "predicted_distance": matches.predicted_distance,
           "true_distance": matches.true_distance}
    block_of_row = cat["block"]
    ok = cat["predicted"] == cat["true"]
    chance_block = _permutation_chances(block_of_row[scored], cat["predicted"][scored], cat["true"][scored],
                                        len(blocks))
    inv_n_b = 1.0 / n_states[blocks[:, 2]]

    def stats(block_mask: np.ndarray) -> dict:
        in_blocks = block_mask[block_of_row] if len(blocks) else np.zeros(0, bool)
        r = in_blocks & scored
        n = int(r.sum())
        w = cat["row_count"][r].astype(np.float64)
        mean = (lambda x: float(np.mean(x))) if n else (lambda x: None)
        return {
            "n_blocks": int(block_mask.sum()),
            "n_states": n,
            "n_unscored": int((in_blocks & ~scored).sum()),
            "accuracy": mean(ok[r]),
            "accuracy_visit_weighted": float((ok[r] * w).sum() / w.sum()) if n else None,
            "chance_permutation": mean(chance_block[block_of_row[r]]),
            "chance_uniform": mean(inv_n_b[block_of_row[r]]),
            "rms_predicted": mean(cat["predicted_distance"][r]),
            "rms_true": mean(cat["true_distance"][r]),
        }

    everything = stats(np.ones(len(blocks), bool))
    summary = {
        "feature_match_accuracy": everything["accuracy"],
        "feature_match_accuracy_visit_weighted": everything["accuracy_visit_weighted"],
        "feature_match_chance": everything["chance_permutation"],
        "feature_match_chance_uniform": everything["chance_uniform"],
        "feature_match_n_blocks": everything["n_blocks"],
        "feature_match_n_states": everything["n_states"],
        "feature_match_n_unscored": everything["n_unscored"],
    }
    for d, name in enumerate(DIRECTIONS):
        st = stats(direction == d)
        summary[f"feature_match_accuracy_{name}"] = st["accuracy"]
        summary[f"feature_match_accuracy_visit_weighted_{name}"] = st["accuracy_visit_weighted"]
        summary[f"feature_match_chance_{name}"] = st["chance_permutation"]
        summary[f"feature_match_chance_uniform_{name}"] = st["chance_uniform"]
        summary[f"feature_match_n_states_{name}"] = st["n_states"]
    table = []
    for la, lb in sorted({(int(x), int(y)) for x, y in layers}):
        mask = (layers[:, 0] == la) & (layers[:, 1] == lb)
        table.append({"layer_a": la, "layer_b": lb, "direction": DIRECTIONS[int(direction[mask][0])], **stats(mask)})
    summary["per_layer_pair"] = table
    return summary


def _purity(group: np.ndarray, label: np.ndarray) -> float | None:
    """Size-weighted mean over groups of the fraction of members carrying the group's commonest label."""
    if group.size == 0:
        return None
    _, g = np.unique(group, return_inverse=True)
    _, lab = np.unique(label, return_inverse=True)
    table = np.zeros((g.max() + 1, lab.max() + 1), np.int64)
    np.add.at(table, (g.reshape(-1), lab.reshape(-1)), 1)
    return float(table.max(axis=1).sum() / table.sum())



def feature_group_metrics(group: np.ndarray, label: np.ndarray, edges: np.ndarray, link_correct: np.ndarray, *,
                          n_shuffles: int, seed: int) -> dict:
    """The summary of :func:`~sensorimotor_jax.features.feature_groups` (see its Returns).

    Args:
      group: (S,) component of each state; label: (S,) its decoded feature.
      edges: (E, 2) distinct linked pairs of states.
      link_correct: (M,) bool, whether each linking match's predicted state is the true match.
      n_shuffles, seed: the chance baseline's shuffles of the labels, and their NumPy seed.
    """
    size = np.bincount(group)
    linked = size[group] >= 2
    rng = np.random.default_rng(seed)
    shuffled = [_purity(group[linked], rng.permutation(label[linked])) for _ in range(n_shuffles)] \
        if linked.any() else []
    return {
        "feature_group_purity": _purity(group[linked], label[linked]),
        "feature_group_purity_chance": float(np.mean(shuffled)) if shuffled else None,
        "feature_groups_n": int((size >= 2).sum()),
        "feature_groups_n_singletons": int((size == 1).sum()),
        "feature_groups_largest": int(size.max()),
        "feature_groups_n_links": int(len(edges)),
        "feature_groups_link_accuracy": float(np.mean(link_correct)) if len(link_correct) else None,
        "feature_groups_n_labels": int(len(np.unique(label))),
    }


# --------------------------------------------------------------------------- a run
def map_metrics(layout: RetinaLayout, structure, continuity) -> dict:
    """Both maps of the visual field scored against the true RF centres.

    Args:
      layout: the retina (its ``rf_rowcol`` are the true centres).
      structure: a :class:`~sensorimotor_jax.map_structure.StructureMap`.
      continuity: a :class:`~sensorimotor_jax.map_continuity.ContinuityMap`.

    Returns:
      ``map_disparity_<map>`` (Procrustes) for ``structure``, ``continuity`` and
      ``continuity_init`` (the continuity map before its stress fit), ``map_D_metric_<map>``
      and ``map_D_topo_<map>`` for the first two, and ``map_continuity_improved``.
    """
    true = np.asarray(layout.rf_rowcol, np.float64)
    out = {}
    for name, positions in (("structure", structure.positions), ("continuity", continuity.positions),
                            ("continuity_init", continuity.initial_positions)):
        out[f"map_disparity_{name}"] = procrustes_disparity(true, positions)
        if name != "continuity_init":
            out[f"map_D_metric_{name}"] = d_metric(true, positions)
            out[f"map_D_topo_{name}"] = d_topo(true, positions)
    out["map_continuity_improved"] = bool(continuity.improved)
    return out


def joint_metrics(layout: RetinaLayout, saccades: np.ndarray, structure, coupling: dict) -> dict:
    """The joint rule (:func:`~sensorimotor_jax.joint_structure.joint_structure`) scored against the layout.

    Args:
      layout, saccades: the retina and its (Q, 2) saccades.
      structure: the run's :class:`~sensorimotor_jax.map_structure.StructureMap`.
      coupling: :func:`coupling_metrics`' dict (its ``coupling_strongest`` and ``coupling_strongest_z``:
        the couplings the consistency is measured on, weighted by their z clipped at 0).

    Returns:
      dict with ``structure_recovery_joint`` (the fraction of coupled (q, a) whose predicted RF is
      b*; 0.0 when the fit is rejected; ``..._same_resolution`` and ``..._cross_resolution`` as in
      :func:`structure_metrics`), ``joint_consistency``, ``joint_accepted``, ``joint_n_predicted``
      (the (q, a) given an RF), ``joint_precision`` (b* among them, (q, a) whose content leaves
      the retina counted wrong; 1.0 when none) and ``joint_confidence_mean`` (over the predictions;
      0.0 when none).
    """
    target = coupled_targets(layout, saccades)
    cp = np.asarray(coupling["coupling_strongest"], np.int64).reshape(-1, 3)
    joint = joint_structure(structure, cp, np.maximum(np.asarray(coupling["coupling_strongest_z"], np.float64), 0.0))
    q, a = np.nonzero(target >= 0)
    predicted = joint.target >= 0
    n_predicted = int(predicted.sum())
    return {
        **_recoveries("structure_recovery_joint", joint.target, layout, q, a, target[q, a]),
        "joint_consistency": joint.consistency,
        "joint_accepted": joint.accepted,
        "joint_n_predicted": n_predicted,
        "joint_precision": float((joint.target[predicted] == target[predicted]).mean()) if n_predicted else 1.0,
        "joint_confidence_mean": float(joint.confidence[predicted].mean()) if n_predicted else 0.0,
    }


def exploration_metrics(*, n_uniform: int, n_views: int, uniform_views: bool, n_saccades: int, n_environments: int,
                        n_positions, n_transitions: int) -> dict:
    """What the exploration saw: ``uniform_view_fraction`` (None when uniform views are
    counted), ``view_repeat_fraction_expected`` (over environments of ``n_positions``
    pre-saccadic positions each), ``n_transitions`` and ``n_saccades_total``."""
    from sensorimotor_jax.exploration import expected_repeat_fraction

    return {
        "uniform_view_fraction": n_uniform / max(n_views, 1) if uniform_views else None,
        "view_repeat_fraction_expected": float(np.mean([expected_repeat_fraction(n_saccades, int(p))
                                                        for p in n_positions])),
        "n_transitions": int(n_transitions),
        "n_saccades_total": int(n_saccades * n_environments),
    }


def run_metrics(layout: RetinaLayout, saccades: np.ndarray, *, mutual_information: np.ndarray, coupling: dict,
                search: SearchTrials, feature_matches, feature_groups, structure_map, continuity_map,
                exploration: dict) -> dict:
    """Every metric of a run (its ``results.json``), from its stages' outputs.

    Args:
      layout, saccades: the retina and its (Q, 2) saccades.
      mutual_information: (Q, A, A) plug-in NMI (:func:`structure_metrics`).
      coupling: :func:`coupling_metrics` of the block statistics (its lists of couplings are left out).
      search: the search's :class:`~sensorimotor_jax.search.SearchTrials` (:func:`search_metrics`).
      feature_matches, feature_groups: their summaries (less ``per_layer_pair``, a table).
      structure_map, continuity_map: the maps of the visual field (:func:`map_metrics`, :func:`joint_metrics`).
      exploration: :func:`exploration_metrics`.

    Returns:
      A flat dict of scalars (floats, ints, bools, None).
    """
    return {
        **structure_metrics(mutual_information, layout, saccades),
        **{k: v for k, v in coupling.items() if k not in _COUPLING_LISTS},
        **search_metrics(search),
        **{k: v for k, v in feature_matches.summary.items() if k != "per_layer_pair"},
        **feature_groups.summary,
        **map_metrics(layout, structure_map, continuity_map),
        **joint_metrics(layout, saccades, structure_map, coupling),
        **exploration,
    }
