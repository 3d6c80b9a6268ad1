"""The joint rule (sensorimotor_jax.joint_structure) on hand-made counts tables: a translation world of RFs
at random places in the plane, a world of random one-to-one saccades, and no signal. Each world's
counts are built directly: under saccade q the post-saccadic state of RF T[q, a] is RF a's
pre-saccadic state (or, for an erased coupling, a fresh draw), every other post state is a fresh draw."""

import numpy as np
import pytest

from sensorimotor_jax.joint_structure import JointStructure, joint_structure, predict_targets, strongest_couplings
from sensorimotor_jax.map_structure import StructureMap, argmax_couplings, structure_map
from sensorimotor_jax.metrics import coupling_metrics, joint_metrics
from sensorimotor_jax.retina import RetinaLayout, saccade_set
from sensorimotor_jax.statistics import block_statistics

K, A, Q = 3, 49, 8  # states per RF, RFs, saccades: one shape for every world (one compilation)


def world_counts(target: np.ndarray, rng, *, n: int = 600, erased: np.ndarray | None = None) -> np.ndarray:
    """(Q, A K, A K) counts: n samples per saccade; target (Q, A) RF receiving a's content or -1."""
    n_q, n_rf = target.shape
    counts = np.zeros((n_q, n_rf * K, n_rf * K), np.int64)
    offsets = np.arange(n_rf) * K
    for q in range(n_q):
        pre = rng.integers(0, K, (n, n_rf))
        post = rng.integers(0, K, (n, n_rf))
        a = np.flatnonzero(target[q] >= 0)
        if erased is not None:
            a = a[~erased[q, a]]
        post[:, target[q, a]] = pre[:, a]
        one_pre = np.zeros((n, n_rf * K))
        one_post = np.zeros((n, n_rf * K))
        np.put_along_axis(one_pre, pre + offsets, 1.0, axis=1)
        np.put_along_axis(one_post, post + offsets, 1.0, axis=1)
        counts[q] = (one_pre.T @ one_post).astype(np.int64)
    return counts


def statistics_of(counts, n_rf):
    stats = block_statistics(counts, [K] * n_rf)
    return type(stats)(*(np.asarray(x) for x in stats))


def fit(stats, n_rf, n_q):
    """(map or None, data couplings, weights) as the pipeline: the map of the significant argmax-z
    couplings, else of every argmax coupling; None where no 2-D layout fits them."""
    cp, w = strongest_couplings(stats)
    try:
        return structure_map(cp, n_rf, n_q, w), cp, w
    except ValueError:
        pass
    allc, allw = argmax_couplings(stats.z)
    try:
        return structure_map(allc, n_rf, n_q, allw), cp, w
    except ValueError:
        return None, cp, w


def block_rule(stats, target):
    """The per-block rule (argmax z) over the coupled (q, a)."""
    q, a = np.nonzero(target >= 0)
    return float((np.argmax(stats.z, axis=2)[q, a] == target[q, a]).mean())


def joint_rule(joint: JointStructure, target):
    q, a = np.nonzero(target >= 0)
    return float((joint.target[q, a] == target[q, a]).mean())


def random_geometry(rng, side=8, n_rf=A):
    """RFs at random places of the plane that translations can map onto each other: the points of an
    oblique lattice of random basis vectors (unequal lengths, a random angle), ``n_rf`` random cells
    of a ``side`` x ``side`` patch of it (holes and a ragged outline); Q saccades, random short lattice
    vectors. (A generic random cloud has no repeated displacements, so no saccade would move any
    RF's content onto another.) Returns (positions (A, 2), target (Q, A))."""
    u = rng.uniform(0.6, 1.4) * np.array([1.0, 0.0])
    angle = rng.uniform(0.35, 0.65) * np.pi
    w = rng.uniform(0.6, 1.4) * np.array([np.cos(angle), np.sin(angle)])
    cells = np.array([(i, j) for i in range(side) for j in range(side)])
    cells = cells[np.sort(rng.choice(len(cells), n_rf, replace=False))]
    rot = np.linalg.qr(rng.normal(size=(2, 2)))[0]
    positions = (cells[:, :1] * u + cells[:, 1:] * w) @ rot
    index = {(int(i), int(j)): r for r, (i, j) in enumerate(cells)}
    steps = set()
    while len(steps) < Q:
        step = tuple(int(x) for x in rng.integers(-2, 3, 2))
        if step != (0, 0):
            steps.add(step)
    target = np.array([[index.get((int(i + di), int(j + dj)), -1) for i, j in cells] for di, dj in sorted(steps)])
    return positions, target


def test_random_geometry_recovers_every_coupling_even_erased_blocks():
    rng = np.random.default_rng(1)
    positions, target = random_geometry(rng)
    n_q, n_rf = target.shape
    # An eighth of the couplings erased (their blocks independent), as a sensor gain near 0 does.
    erased = (rng.uniform(size=target.shape) < 0.125) & (target >= 0)
    stats = statistics_of(world_counts(target, rng, erased=erased), n_rf)
    sm, cp, w = fit(stats, n_rf, n_q)
    joint = joint_structure(sm, cp, w)
    assert joint.accepted and joint.consistency > 0.95
    assert block_rule(stats, target) < 0.9  # the erased blocks are lost to a per-block rule
    assert joint_rule(joint, target) == 1.0
    # Nothing is invented: every prediction is a true coupling, and the content that leaves gets none.
    assert np.array_equal(joint.target, target)
    q, a = np.nonzero(erased)
    assert (joint.confidence[q, a] > 0.5).all() and (joint.support[q, a] >= 1).all()
    assert (joint.residual[q, a] < 1e-6).all()


def permuted_world(rng, n_rf=A, n_q=Q):
    return np.stack([rng.permutation(n_rf) for _ in range(n_q)])


def test_permuted_saccades_are_flagged_and_no_structure_is_invented():
    rng = np.random.default_rng(2)  # a draw whose map predicts (in 2 of 8 draws none is fitted at all)
    target = permuted_world(rng)
    n_q, n_rf = target.shape
    stats = statistics_of(world_counts(target, rng), n_rf)
    assert block_rule(stats, target) == 1.0  # real one-to-one structure, found block by block
    sm, cp, w = fit(stats, n_rf, n_q)
    assert sm is not None  # a map is fitted to something: only the consistency can reject it
    joint = joint_structure(sm, cp, w)
    assert joint.consistency < 0.3 and not joint.accepted
    assert (joint.target == -1).all() and (joint.confidence == 0).all() and np.isnan(joint.residual).all()
    # A rule that ignores the consistency score invents structure: its predictions are mostly wrong.
    ungated = joint_structure(sm, cp, w, min_consistency=0.0)
    made = ungated.target >= 0
    assert made.sum() >= 10
    assert (ungated.target[made] == target[made]).mean() < 0.5
    assert joint_rule(ungated, target) < block_rule(stats, target)


def test_no_signal_predicts_nothing():
    rng = np.random.default_rng(4)  # a draw whose fallback map predicts (of 7 draws 2 fit none, 3 collapse)
    n_rf, n_q = A, Q
    stats = statistics_of(world_counts(np.full((n_q, n_rf), -1), rng), n_rf)
    sm, cp, w = fit(stats, n_rf, n_q)
    assert len(cp) <= 2  # the coupling graph holds (almost) nothing
    assert sm is not None  # the fallback fits a map to noise
    joint = joint_structure(sm, cp, w)
    assert joint.consistency < 0.3 and not joint.accepted
    assert (joint.target == -1).all() and (joint.confidence == 0).all()
    # Checked on every argmax coupling instead, the fit explains few of them either.
    allc, allw = argmax_couplings(stats.z)
    on_all = joint_structure(sm, allc, allw)
    assert on_all.consistency < 0.3 and (on_all.target == -1).all() and (on_all.confidence == 0).all()
    # The geometry alone, consistency ignored, predicts couplings that do not exist.
    assert (predict_targets(sm)[0] >= 0).sum() >= 10
    assert (joint_structure(sm, allc, allw, min_consistency=0.0).target >= 0).sum() >= 10


def _numpy_predict(pos, vec, placed, tolerance):
    """A float64 loop: the one placed RF within tolerance median NN spacings of pos[a] + v_q, or -1."""
    sites = [i for i in range(len(pos)) if placed[i]]
    nn = [min(np.hypot(*(pos[i] - pos[j])) for j in sites if j != i) for i in sites]
    spacing = float(np.median(nn))
    out = np.full((len(vec), len(pos)), -1)
    for q in range(len(vec)):
        for a in sites:
            if not np.isfinite(vec[q]).all():
                continue
            d = [np.hypot(*(pos[a] + vec[q] - pos[b])) / spacing for b in sites]
            if sum(x <= tolerance for x in d) == 1:  # exactly one RF there
                out[q, a] = sites[int(np.argmin(d))]
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_predict_targets_matches_a_loop(seed):
    rng = np.random.default_rng(seed)
    pos = rng.normal(size=(12, 2))
    vec = rng.normal(size=(5, 2)) * 0.7
    vec[rng.integers(5)] = np.nan
    placed = rng.uniform(size=12) < 0.8
    sm = StructureMap(np.where(placed[:, None], pos, 0.0), vec, np.zeros(0, bool), placed)
    for tol in (0.3, 0.5, 1.5):
        target, residual = predict_targets(sm, tolerance=tol)
        assert np.array_equal(target, _numpy_predict(pos, vec, placed, tol))
        assert np.isnan(residual[target < 0]).all() and (residual[target >= 0] <= tol).all()


def test_consistency_is_the_weighted_share_reproduced():
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    vec = np.array([[1.0, 0.0], [0.0, 1.0]])
    sm = StructureMap(pos, vec, np.zeros(0, bool), np.ones(4, bool))
    cp = np.array([[0, 0, 1], [0, 2, 3], [1, 0, 2], [1, 1, 0]])  # the last is not a translation
    w = np.array([1.0, 2.0, 3.0, 4.0])
    j = joint_structure(sm, cp, w)
    assert j.consistency == pytest.approx(6.0 / 10.0) and j.accepted
    assert joint_structure(sm, cp).consistency == pytest.approx(0.75)
    assert not joint_structure(sm, cp, w, min_consistency=0.7).accepted
    # support: RF 0 has 2 agreeing couplings, RF 1 one, saccade 0 two
    assert j.support[0, 0] == 1 and j.target[0, 0] == 1
    assert j.confidence[0, 0] == pytest.approx(0.6 * 0.5)
    for none in (np.zeros((0, 3), np.int64), []):
        assert joint_structure(sm, none).consistency == 0.0 and not joint_structure(sm, none).accepted


def test_bad_input_is_refused():
    sm = StructureMap(np.zeros((4, 2)), np.zeros((2, 2)), np.zeros(0, bool), np.ones(4, bool))
    with pytest.raises(ValueError, match="couplings"):
        joint_structure(sm, np.array([[2, 0, 1]]))
    with pytest.raises(ValueError, match="weights"):
        joint_structure(sm, np.array([[0, 0, 1]]), [-1.0])
    with pytest.raises(ValueError, match="min_consistency"):
        joint_structure(sm, np.array([[0, 0, 1]]), min_consistency=2)
    with pytest.raises(ValueError, match="tolerance"):
        predict_targets(sm, tolerance=0)


def test_joint_metrics_on_a_translation_world_with_the_library_layout():
    """On the 7 x 7 retina's counts built directly: coupling_metrics' strongest couplings are
    strongest_couplings', and the joint rule recovers what erased blocks hide from the z rule."""
    layout = RetinaLayout(7, 6, (1, 2, 3, 6), (K,) * 4)
    saccades = saccade_set(layout, "layer1")
    from sensorimotor_jax.retina import coupled_targets

    target = coupled_targets(layout, saccades).astype(np.int64)
    rng = np.random.default_rng(4)
    erased = (rng.uniform(size=target.shape) < 0.1) & (target >= 0)
    stats = statistics_of(world_counts(target, rng, n=800, erased=erased), layout.n_rf)
    cm = coupling_metrics(stats, layout, saccades)
    cp, w = strongest_couplings(stats)
    assert cm["coupling_strongest"] == cp.tolist() and np.allclose(cm["coupling_strongest_z"], w)
    sm = structure_map(cp, layout.n_rf, len(saccades), w)
    m = joint_metrics(layout, saccades, sm, cm)
    assert m["structure_recovery_joint"] == 1.0 > cm["structure_recovery_significance"]
    assert m["joint_accepted"] and m["joint_precision"] == 1.0 and m["joint_n_predicted"] == (target >= 0).sum()
