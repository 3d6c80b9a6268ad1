"""features: feature matches across RFs (Fig. 4 as numbers) and their grouping, on hand-built worlds.

Each world gives every RF a few states that stand for known visual features (encoded
through a scrambled sensor, independently of decode_vector), and a counts table whose
coupled blocks map each state to a chosen state of the receiving RF.
"""

import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.csgraph
from hypothesis import given, settings
from hypothesis import strategies as st

from sensorimotor_jax.features import (
    DIRECTIONS,
    coarse_distances,
    connected_components,
    decoded_patches,
    feature_groups,
    feature_labels,
    feature_matches,
    permutation_chance,
    reduce_patches,
)
from sensorimotor_jax.metrics import _permutation_chances
from sensorimotor_jax.retina import RetinaLayout, saccade_set
from sensorimotor_jax.sensor import Sensor

SMALL = RetinaLayout(grid=3, rf_size=4, decimation=(1, 2), n_states=(6, 6))


# --------------------------------------------------------------------------- world builders
def _sensor(layout: RetinaLayout, rng) -> Sensor:
    """The sensor's distributions (see init_sensor), drawn with NumPy, |alpha| kept >= 0.2 so the
    inversion is exact."""
    r = layout.size_px
    beta = rng.uniform(0.0, 255.0, (r, r))
    alpha = -beta / 255.0 + rng.uniform(0.0, 1.0, (r, r))
    alpha = np.where(np.abs(alpha) < 0.2, np.copysign(0.2, alpha), alpha)
    perm = tuple(np.stack([rng.permutation(layout.layer_dim(l)) for _ in layout.rfs_of_layer[l]]).astype(np.int32)
                 for l in range(layout.n_layers))
    return Sensor(alpha, beta, perm)


def _encode(sensor: Sensor, layout: RetinaLayout, rf: int, patch: np.ndarray) -> np.ndarray:
    """(d,) vector RF ``rf`` senses when it sees ``patch`` (rf_size x rf_size): entry j is raster pixel perm[j]."""
    layer = int(layout.layer_of_rf[rf])
    pos = int(np.searchsorted(layout.rfs_of_layer[layer], rf))
    px = layout.sample_pixels(layer)[pos]
    origin = layout.rf_rowcol[rf] * layout.rf_size
    raw = patch[px[:, 0] - origin[0], px[:, 1] - origin[1]]
    perm = sensor.perm[layer][pos]
    return sensor.alpha[px[perm, 0], px[perm, 1]] * raw[perm] + sensor.beta[px[perm, 0], px[perm, 1]]


def _prototypes(sensor, layout, patch_of):
    """Per layer (A_l, N_l, d_l) prototypes; ``patch_of(rf)`` gives the (N^rf, P, P) features of an RF."""
    return tuple(np.stack([np.stack([_encode(sensor, layout, rf, p) for p in patch_of(rf)])
                           for rf in layout.rfs_of_layer[l]]) for l in range(layout.n_layers))


def _coupled(layout, saccades):
    """(q, a, b) for each RF a whose content lands on RF b under q (by grid geometry, independently)."""
    out = []
    for q, (dr, dc) in enumerate(saccades):
        for a in range(layout.n_rf):
            r, c = divmod(a, layout.grid)
            if 0 <= r + dr < layout.grid and 0 <= c + dc < layout.grid:
                out.append((q, a, (r + dr) * layout.grid + c + dc))
    return out


def _noisy_counts(layout, saccades, rng):
    """Counts with small noise in every block (the non-coupled blocks must not matter)."""
    s = layout.total_states
    return rng.integers(0, 3, (len(saccades), s, s)).astype(np.int64)


def _levels(rng, n, side, values=(0.0, 85.0, 170.0, 255.0)):
    """n distinct side x side patterns of grey levels."""
    seen, out = set(), []
    while len(out) < n:
        p = rng.choice(values, (side, side))
        if p.tobytes() not in seen:
            seen.add(p.tobytes())
            out.append(p)
    return np.stack(out)


class _BijectiveWorld:
    """Every RF has F states, one per feature, in its own random order; features are distinct at
    the coarsest resolution. ``mapping(m, f)`` says which feature block m sends feature f to."""

    def __init__(self, layout, rng, mapping=None, n_features=6):
        self.layout, self.saccades = layout, saccade_set(layout)
        k = max(layout.decimation)
        coarse = _levels(rng, n_features, layout.rf_size // k)
        self.features = np.stack([np.kron(c, np.ones((k, k))) for c in coarse])
        self.order = [rng.permutation(n_features) for _ in range(layout.n_rf)]  # state -> feature
        self.sensor = _sensor(layout, rng)
        self.prototypes = _prototypes(self.sensor, layout, lambda rf: self.features[self.order[rf]])
        self.counts = _noisy_counts(layout, self.saccades, rng)
        off = layout.state_offsets
        self.blocks = _coupled(layout, self.saccades)
        self.correct = []
        for m, (q, a, b) in enumerate(self.blocks):
            state_of_b = np.argsort(self.order[b])  # feature -> state of b
            for i, f in enumerate(self.order[a]):
                g = f if mapping is None else mapping(m, f)
                self.counts[q, off[a] + i, off[b] + state_of_b[g]] += 20
                self.correct.append(g == f)


# --------------------------------------------------------------------------- decoding
def test_decoded_patches_invert_the_encoding(rng):
    world = _BijectiveWorld(SMALL, rng)
    patches = decoded_patches(world.prototypes, world.sensor, SMALL)
    assert len(patches) == SMALL.n_rf
    for rf in range(SMALL.n_rf):
        k = SMALL.decimation[SMALL.layer_of_rf[rf]]
        want = world.features[world.order[rf]]
        want = np.kron(want[:, ::k, ::k], np.ones((1, k, k)))  # what an RF of decimation k keeps, upsampled
        np.testing.assert_allclose(patches[rf], want, atol=1e-6)


def test_decoded_patches_are_decode_vector_of_each_prototype(rng):
    """The per-RF decoding is sensor.decode_vector's, bit for bit, on prototypes far outside the
    sensor's range (clipped) and alphas near 0 (the min_abs_alpha guard)."""
    from sensorimotor_jax.sensor import decode_vector

    layout = RetinaLayout(grid=5, rf_size=4, decimation=(1, 2, 4), n_states=(5, 4, 3))
    sensor = _sensor(layout, rng)
    sensor = sensor._replace(alpha=np.where(rng.random(np.shape(sensor.alpha)) < 0.2, 0.01, sensor.alpha))
    protos = tuple(rng.normal(0, 300, (len(rfs), layout.n_states[layer], layout.layer_dim(layer)))
                   for layer, rfs in enumerate(layout.rfs_of_layer))
    patches = decoded_patches(protos, sensor, layout)
    for rf in range(layout.n_rf):
        layer = int(layout.layer_of_rf[rf])
        pos = int(np.searchsorted(layout.rfs_of_layer[layer], rf))
        want = np.stack([decode_vector(sensor, layout, rf, v) for v in protos[layer][pos]])
        np.testing.assert_array_equal(patches[rf], want)


def test_reduce_patches_sample_and_mean_by_hand():
    x = np.arange(16.0).reshape(4, 4)
    np.testing.assert_array_equal(reduce_patches(x, 2, "sample"), [[0, 2], [8, 10]])
    np.testing.assert_array_equal(reduce_patches(x, 2, "mean"), [[2.5, 4.5], [10.5, 12.5]])
    np.testing.assert_array_equal(reduce_patches(x[None], 1), x[None])
    with pytest.raises(ValueError, match="multiple of k"):
        reduce_patches(x, 3)
    with pytest.raises(ValueError, match="how must be one of"):
        reduce_patches(x, 2, "median")


# --------------------------------------------------------------------------- matches
@pytest.mark.parametrize("how", ["sample", "mean"])
def test_known_mapping_scores_one(rng, how):
    world = _BijectiveWorld(SMALL, rng)
    m = feature_matches(world.counts, world.prototypes, world.sensor, SMALL, world.saccades, how=how)
    s = m.summary
    assert s["feature_match_accuracy"] == 1.0
    for d in DIRECTIONS:
        assert s[f"feature_match_accuracy_{d}"] == 1.0
        assert s[f"feature_match_chance_{d}"] == pytest.approx(1 / 6)  # bijections: sum_j 1 * 1 / n^2 * n
    assert s["feature_match_n_blocks"] == len(world.blocks)
    assert s["feature_match_n_states"] == 6 * len(world.blocks)
    assert s["feature_match_n_unscored"] == 0
    np.testing.assert_array_equal(m.blocks, world.blocks)
    # Per layer pair: blocks counted by geometry; the fovea swaps with each of the 8 layer-1 RFs.
    table = {(r["layer_a"], r["layer_b"]): r for r in s["per_layer_pair"]}
    assert set(table) == {(0, 1), (1, 0), (1, 1)}
    assert [table[p]["direction"] for p in [(0, 1), (1, 0), (1, 1)]] == list(DIRECTIONS)
    assert table[(0, 1)]["n_blocks"] == table[(1, 0)]["n_blocks"] == 8
    assert table[(1, 1)]["n_blocks"] == len(world.blocks) - 16
    # The saccade that undoes q maps b back onto a.
    for (q, a, b), inv in zip(m.blocks, m.block_inverse, strict=True):
        q2, a2, b2 = m.blocks[inv]
        assert (a2, b2) == (b, a) and (world.saccades[q2] == -world.saccades[q]).all()


def test_permuted_mapping_scores_chance(rng):
    layout = RetinaLayout(grid=5, rf_size=4, decimation=(1, 2, 2), n_states=(6, 6, 6))
    perms = {}

    def mapping(m, f):
        if m not in perms:
            perms[m] = rng.permutation(6)
        return perms[m][f]

    world = _BijectiveWorld(layout, rng, mapping)
    s = feature_matches(world.counts, world.prototypes, world.sensor, layout, world.saccades).summary
    assert s["feature_match_accuracy"] == pytest.approx(np.mean(world.correct))
    assert s["feature_match_chance"] == pytest.approx(1 / 6)
    # Fixed points of a random permutation of 6: mean 1, variance 1, per block of 6 rows.
    n_blocks = len(world.blocks)
    assert abs(s["feature_match_accuracy"] - 1 / 6) < 4 / (6 * np.sqrt(n_blocks))


class _AmbiguousWorld:
    """C coarse features; the fovea has two variants of each, equal at the coarse pixels but for a
    small offset (so j* of a coarse state is variant 0). Fine -> coarse maps each variant to its
    feature (p = 0.9); coarse -> fine picks variant 1 for even features (p = 0.6, wrong) and
    variant 0 for odd ones (p = 0.6, right)."""

    C = 4
    layout = RetinaLayout(grid=3, rf_size=4, decimation=(1, 2), n_states=(2 * C, C))

    def __init__(self, rng, wrong_link=False):
        layout, c = self.layout, self.C
        self.saccades = saccade_set(layout)
        coarse = _levels(rng, c, 2, values=(40.0, 215.0))
        base = np.stack([np.kron(p, np.ones((2, 2))) for p in coarse])
        odd = (np.arange(4)[:, None] % 2) | (np.arange(4)[None, :] % 2)  # pixels no coarse RF senses
        bump = np.where(odd, np.where(np.indices((4, 4)).sum(0) % 2, 50.0, -50.0), 8.0)
        fine = np.concatenate([base, base + bump])  # state v * C + f: variant v of feature f
        self.fine_feature = np.tile(np.arange(c), 2)
        self.order = {rf: rng.permutation(c) for rf in layout.rfs_of_layer[1]}  # coarse state -> feature
        self.sensor = _sensor(layout, rng)
        fovea = layout.fovea
        self.prototypes = _prototypes(self.sensor, layout,
                                      lambda rf: fine if rf == fovea else base[self.order[rf]])
        counts = np.zeros((len(self.saccades), layout.total_states, layout.total_states), np.int64)
        off = layout.state_offsets
        for q, a, b in _coupled(layout, self.saccades):
            if a == fovea:
                state_of_b = np.argsort(self.order[b])
                for i, f in enumerate(self.fine_feature):
                    g = 1 if (wrong_link and q == 0 and i == 0) else f
                    counts[q, off[a] + i, off[b] + state_of_b[g]] += 9
                    counts[q, off[a] + i, off[b] + state_of_b[(g + 1) % c]] += 1
            elif b == fovea:
                for i, f in enumerate(self.order[a]):
                    counts[q, off[a] + i, off[b] + f] += 6 if f % 2 else 4  # variant 0
                    counts[q, off[a] + i, off[b] + c + f] += 4 if f % 2 else 6  # variant 1
            else:
                state_of_b = np.argsort(self.order[b])
                for i, f in enumerate(self.order[a]):
                    counts[q, off[a] + i, off[b] + state_of_b[f]] += 10
        self.counts = counts

    def matches(self, **kw):
        return feature_matches(self.counts, self.prototypes, self.sensor, self.layout, self.saccades, **kw)


@pytest.mark.parametrize("how", ["sample", "mean"])
def test_fine_to_coarse_is_unambiguous_coarse_to_fine_is_not(rng, how):
    world = _AmbiguousWorld(rng)
    m = world.matches(how=how)
    s = m.summary
    assert s["feature_match_accuracy_fine_to_coarse"] == 1.0
    assert s["feature_match_accuracy_coarse_to_fine"] == 0.5
    assert s["feature_match_accuracy_same_resolution"] == 1.0
    direction = m.block_direction[m.block]
    np.testing.assert_allclose(m.probability[direction == 0], 0.9)
    np.testing.assert_allclose(m.probability[direction == 1], 0.6)
    # Every coarse state's true match is variant 0 of its feature (the fovea's states 0..C-1).
    assert (m.true[direction == 1] < world.C).all()


def test_rows_below_min_count_are_not_scored(rng):
    world = _BijectiveWorld(SMALL, rng)
    off = SMALL.state_offsets
    q, a, b = world.blocks[3]
    world.counts[q, off[a] + 2, off[b] : off[b] + 6] = 0  # never seen
    world.counts[q, off[a] + 4, off[b] : off[b] + 6] = 0
    world.counts[q, off[a] + 4, off[b] + 5] = 2  # seen twice, wrongly at most one time in six
    args = (world.counts, world.prototypes, world.sensor, SMALL, world.saccades)
    s1 = feature_matches(*args).summary
    s3 = feature_matches(*args, min_count=3).summary
    n = 6 * len(world.blocks)
    assert (s1["feature_match_n_states"], s1["feature_match_n_unscored"]) == (n - 1, 1)
    assert (s3["feature_match_n_states"], s3["feature_match_n_unscored"]) == (n - 2, 2)
    assert s3["feature_match_accuracy"] == 1.0


def _reference_table(counts, patches, layout, saccades, min_count, how):
    """Per (layer_a, layer_b): accuracy, chances and sizes by plain loops (float64, no bincount)."""
    off, ns = layout.state_offsets, layout.rf_n_states
    rows = {}
    for q, a, b in _coupled(layout, saccades):
        la, lb = int(layout.layer_of_rf[a]), int(layout.layer_of_rf[b])
        k = max(layout.decimation[la], layout.decimation[lb])
        block = counts[q, off[a] : off[a] + ns[a], off[b] : off[b] + ns[b]]
        seen = block.sum(axis=1)
        scored = [i for i in range(ns[a]) if seen[i] >= min_count]
        pred = {i: int(np.argmax(block[i])) for i in scored}
        true = {}
        for i in scored:
            ra = reduce_patches(patches[a][i], k, how)
            d = [np.sqrt(np.mean((ra - reduce_patches(patches[b][j], k, how)) ** 2)) for j in range(ns[b])]
            true[i] = int(np.argmin(d))
        r = rows.setdefault((la, lb), {"ok": [], "w": [], "chance": [], "uniform": [], "unscored": 0, "blocks": 0})
        r["blocks"] += 1
        r["unscored"] += ns[a] - len(scored)
        for i in scored:
            r["ok"].append(pred[i] == true[i])
            r["w"].append(seen[i])
            r["chance"].append(np.mean([pred[kk] == true[i] for kk in scored]))
            r["uniform"].append(1 / ns[b])
    return rows


@pytest.mark.parametrize("seed,min_count,how", [(0, 1, "sample"), (1, 4, "mean")])
def test_random_tables_against_a_loop_reference(seed, min_count, how):
    rng = np.random.default_rng(seed)
    layout = RetinaLayout(grid=3, rf_size=6, decimation=(2, 3), n_states=(5, 4))
    saccades = saccade_set(layout)
    s = layout.total_states
    counts = rng.integers(0, 4, (len(saccades), s, s)) * (rng.random((len(saccades), s, 1)) < 0.8)
    sensor = _sensor(layout, rng)
    prototypes = tuple(rng.uniform(0, 255, (len(layout.rfs_of_layer[l]), layout.n_states[l], layout.layer_dim(l)))
                       for l in range(layout.n_layers))
    m = feature_matches(counts, prototypes, sensor, layout, saccades, min_count=min_count, how=how)
    ref = _reference_table(counts, m.patches, layout, saccades, min_count, how)
    table = {(r["layer_a"], r["layer_b"]): r for r in m.summary["per_layer_pair"]}
    assert set(table) == set(ref)
    for key, r in ref.items():
        got = table[key]
        assert (got["n_blocks"], got["n_states"], got["n_unscored"]) == (r["blocks"], len(r["ok"]), r["unscored"])
        assert got["accuracy"] == pytest.approx(np.mean(r["ok"]))
        assert got["accuracy_visit_weighted"] == pytest.approx(np.dot(r["ok"], r["w"]) / np.sum(r["w"]))
        assert got["chance_permutation"] == pytest.approx(np.mean(r["chance"]))
        assert got["chance_uniform"] == pytest.approx(np.mean(r["uniform"]))
    everything = [x for r in ref.values() for x in r["ok"]]
    assert m.summary["feature_match_accuracy"] == pytest.approx(np.mean(everything))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(0, 4), min_size=1, max_size=12), st.randoms(use_true_random=False))
def test_permutation_chance_is_the_mean_over_all_shuffles(pred, random):
    pred = np.asarray(pred)
    true = np.asarray([random.randint(0, 4) for _ in pred])
    # Under a uniform shuffle each row gets each other row's prediction equally often.
    want = np.mean([[p == t for p in pred] for t in true])
    assert permutation_chance(pred, true) == pytest.approx(want)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 30), st.integers(0, 300), st.integers(1, 12), st.randoms(use_true_random=False))
def test_permutation_chances_of_every_block_are_each_blocks_own(n_blocks, n_rows, k, random):
    # The one-pass form (O(rows + blocks), for 1e5 blocks at 21 x 21) equals the per-block
    # function bit for bit, blocks in any order and blocks without rows included.
    rng = np.random.default_rng(random.randint(0, 2**32))
    block, pred, true = rng.integers(0, n_blocks, n_rows), rng.integers(0, k, n_rows), rng.integers(0, k, n_rows)
    want = [permutation_chance(pred[block == b], true[block == b]) for b in range(n_blocks)]
    np.testing.assert_array_equal(_permutation_chances(block, pred, true, n_blocks), want)


def test_bad_arguments_are_refused(rng):
    world = _BijectiveWorld(SMALL, rng)
    args = (world.counts, world.prototypes, world.sensor, SMALL, world.saccades)
    for bad in (0, True, 1.5):
        with pytest.raises(ValueError, match="min_count must be an integer >= 1"):
            feature_matches(*args, min_count=bad)
    with pytest.raises(ValueError, match="how must be one of"):
        feature_matches(*args, how="median")
    with pytest.raises(ValueError, match=r"counts must have shape \(Q, S, S\)"):
        feature_matches(world.counts[:, :-1], *args[1:])
    with pytest.raises(ValueError, match=r"prototypes\[1\] must have shape"):
        feature_matches(world.counts, (world.prototypes[0], world.prototypes[1][:, :3]), *args[2:])
    m = feature_matches(*args)
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="threshold must be in"):
            feature_groups(m, SMALL, threshold=bad)
    with pytest.raises(ValueError, match="the layout"):
        feature_groups(m, RetinaLayout(grid=5, rf_size=4, decimation=(1, 2, 2), n_states=(6, 6, 6)))


# --------------------------------------------------------------------------- groups
def test_connected_components_by_hand():
    edges = [(0, 1), (1, 2), (4, 5), (5, 5), (2, 0), (6, 4)]
    np.testing.assert_array_equal(connected_components(8, edges), [0, 0, 0, 1, 2, 2, 2, 3])
    np.testing.assert_array_equal(connected_components(3, np.zeros((0, 2))), [0, 1, 2])
    with pytest.raises(ValueError, match=r"node indices in \[0, 3\)"):
        connected_components(3, [(0, 3)])


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 30).flatmap(
    lambda n: st.tuples(st.just(n), st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=40))))
def test_connected_components_match_scipy(graph):
    n, edges = graph
    e = np.asarray(edges, np.int64).reshape(-1, 2)
    adj = scipy.sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, ref = scipy.sparse.csgraph.connected_components(adj, directed=False)
    _, first = np.unique(ref, return_index=True)  # renumber by each component's smallest node
    rank = np.argsort(np.argsort(first))
    np.testing.assert_array_equal(connected_components(n, e), rank[ref])


def test_feature_labels_read_the_coarse_bits():
    layout = RetinaLayout(grid=3, rf_size=4, decimation=(1, 2), n_states=(1, 1))
    bright_top_left = np.zeros((4, 4))
    bright_top_left[:2, :2] = 255.0
    patches = [bright_top_left[None]] + [np.full((1, 4, 4), 255.0 * (rf % 2)) for rf in range(1, 9)]
    np.testing.assert_array_equal(feature_labels(patches, layout), [1] + [15 * (rf % 2) for rf in range(1, 9)])


def test_groups_of_a_consistent_world_are_pure(rng):
    world = _AmbiguousWorld(rng)
    m = world.matches()
    c, n_rf1 = world.C, len(world.layout.rfs_of_layer[1])
    # One-way links: each feature's 2 fine variants and its state in each of the 8 layer-1 RFs.
    g = feature_groups(m, world.layout, mutual=False).summary
    assert (g["feature_groups_n"], g["feature_groups_n_singletons"]) == (c, 0)
    assert g["feature_groups_largest"] == 2 + n_rf1
    assert g["feature_group_purity"] == 1.0
    assert g["feature_group_purity_chance"] < 0.5
    # Mutual links: only the fine variant each coarse state predicts joins its feature.
    g = feature_groups(m, world.layout).summary
    assert (g["feature_groups_n"], g["feature_groups_n_singletons"]) == (c, c)
    assert g["feature_groups_largest"] == 1 + n_rf1
    assert g["feature_group_purity"] == 1.0
    # Above p = 0.6 the coarse-to-fine matches stop linking; the fine-to-coarse ones still join each feature.
    g = feature_groups(m, world.layout, threshold=0.7, mutual=False).summary
    assert (g["feature_groups_n"], g["feature_groups_n_singletons"]) == (c, 0)


def test_one_wrong_link_merges_two_features(rng):
    world = _AmbiguousWorld(rng, wrong_link=True)
    m = world.matches()
    g = feature_groups(m, world.layout, mutual=False).summary
    c, size = world.C, 2 + len(world.layout.rfs_of_layer[1])
    assert g["feature_groups_n"] == c - 1
    assert g["feature_groups_largest"] == 2 * size
    # Merged group: half of it carries each label; the others are pure.
    assert g["feature_group_purity"] == pytest.approx((2 * size * 0.5 + (c - 2) * size) / (c * size))
    # Linking matches: 8 blocks x 2C fine rows (one wrong), 8 x C coarse rows (half right), 24 x C same.
    n_f2c, n_c2f, n_same = 8 * 2 * c, 8 * c, 24 * c
    want = (n_f2c - 1 + n_c2f / 2 + n_same) / (n_f2c + n_c2f + n_same)
    assert g["feature_groups_link_accuracy"] == pytest.approx(want)


# --------------------------------------------------------------------------- figure
def test_plot_feature_matches_writes_a_png(rng, tmp_path):
    from sensorimotor_jax.feature_plots import plot_feature_matches

    m = _AmbiguousWorld(rng).matches()
    for arg, name in ((m, "a.png"), (m.summary, "sub/b.png")):
        path = plot_feature_matches(arg, tmp_path / name)
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="per-layer-pair|coupled blocks"):
        plot_feature_matches({"per_layer_pair": []}, tmp_path / "c.png")


def test_probabilities_are_the_predictive_models(rng):
    """The probability of each predicted match is the predictive model's (information.predictive_block)."""
    from sensorimotor_jax.information import predictive_block

    layout = RetinaLayout(grid=3, rf_size=6, decimation=(2, 3), n_states=(5, 4))
    saccades = saccade_set(layout)
    s = layout.total_states
    counts = rng.integers(0, 5, (len(saccades), s, s)) * (rng.random((len(saccades), s, 1)) < 0.7)
    prototypes = tuple(rng.uniform(0, 255, (len(layout.rfs_of_layer[l]), layout.n_states[l], layout.layer_dim(l)))
                       for l in range(layout.n_layers))
    m = feature_matches(counts, prototypes, _sensor(layout, rng), layout, saccades)
    for row in range(len(m.state)):
        q, a, b = m.blocks[m.block[row]]
        p = np.asarray(predictive_block(counts, int(q), int(a), int(b), n_states=layout.rf_n_states))
        i = m.state[row]
        assert m.predicted[row] == np.argmax(p[i])
        assert m.probability[row] == pytest.approx(p[i].max(), rel=1e-6)


def test_coarse_distances_are_rms_by_hand():
    """RMS over the pixels, not the root of their sum: a 2x2 patch of zeros against one of threes
    is 3.0 apart (sqrt(4 * 9) = 6 would be the root of the sum); against a float64 loop at k = 2."""
    np.testing.assert_array_equal(coarse_distances(np.zeros((1, 2, 2)), np.full((1, 2, 2), 3.0), 1), [[3.0]])
    rng = np.random.default_rng(4)
    pa, pb = rng.uniform(0, 255, (3, 4, 4)), rng.uniform(0, 255, (2, 4, 4))
    for how, reduce in (("sample", lambda p: p[::2, ::2]), ("mean", lambda p: p.reshape(2, 2, 2, 2).mean(axis=(1, 3)))):
        want = [[np.sqrt(np.mean((reduce(x) - reduce(y)) ** 2)) for y in pb] for x in pa]
        np.testing.assert_allclose(coarse_distances(pa, pb, 2, how), want, rtol=1e-12)


def test_a_null_saccade_makes_no_self_block(rng):
    """Custom saccades with a (0, 0) among them: every RF lands on itself, which is no coupling
    (a == b*); every block has a != b*, and the others are the geometric couplings."""
    layout = RetinaLayout(grid=3, rf_size=6, decimation=(2, 3), n_states=(5, 4))
    saccades = np.array([[0, 1], [0, 0], [-1, 0], [1, 1]], np.int32)
    s = layout.total_states
    counts = rng.integers(0, 5, (len(saccades), s, s))
    prototypes = tuple(rng.uniform(0, 255, (len(layout.rfs_of_layer[l]), layout.n_states[l], layout.layer_dim(l)))
                       for l in range(layout.n_layers))
    m = feature_matches(counts, prototypes, _sensor(layout, rng), layout, saccades)
    assert len(m.blocks) and (m.blocks[:, 1] != m.blocks[:, 2]).all()
    want = sorted((q, a, b) for q, a, b in _coupled(layout, saccades) if a != b)
    assert sorted(map(tuple, m.blocks.tolist())) == want
    assert 1 not in m.blocks[:, 0]
