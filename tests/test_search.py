"""Visual search: the policy on hand-built and random count tables, and trials on tiny environments.

References are independent NumPy code written from docs/model.md (visual search):
candidates are the RFs a saccade brings into the fovea, f(a) = argmax_q I(S^a; S^fovea | m_q),
a* = argmax_a P(s_hat | s^a_current, m_f(a)), success iff the fovea's state after f(a*) is s_hat.
Sequential search (max_saccades = K) is checked against a NumPy K-step simulation of search.py's
documented rules, hand-built worlds worked by hand, and (K = 1) the frozen single-saccade search.

Tie rules (not stated in search.py's docstrings; checked here as the deterministic behaviour):
  * f(a): among saccades with equal MI, the lowest q (so an RF whose MI is all 0 gets q = 0);
  * a*: among candidates with equal score, the first candidate, i.e. the lowest RF index.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sensorimotor_jax.information import normalized_mutual_information
from sensorimotor_jax.retina import RetinaLayout, saccade_set
from sensorimotor_jax.search import SearchPolicy, run_search, search_policy
from sensorimotor_jax.sensor import Sensor, readout_tables

LAYOUT5 = RetinaLayout(grid=5, rf_size=2, decimation=(1, 1, 2), n_states=(4, 3, 2))
LAYOUT3 = RetinaLayout(grid=3, rf_size=2, decimation=(1, 2), n_states=(3, 2))


# --------------------------------------------------------------------------- NumPy references
def _rowcol(layout, a):
    return divmod(int(a), layout.grid)


def _ref_candidates(layout, saccades):
    """RFs whose content some saccade moves into the fovea: RF fovea - (dr, dc), retina order."""
    c = layout.grid // 2
    return sorted({(c - int(dr)) * layout.grid + (c - int(dc)) for dr, dc in saccades})


def _ref_policy(mi, counts, layout, saccades):
    """(candidates, saccade, prob) by loops in float64; unseen rows uniform, padding rows 0."""
    fovea = layout.grid * layout.grid // 2
    n = [layout.n_states[max(abs(r - layout.grid // 2), abs(c - layout.grid // 2))]
         for r, c in (_rowcol(layout, a) for a in range(layout.grid**2))]
    off = np.concatenate([[0], np.cumsum(n)])
    cands = _ref_candidates(layout, saccades)
    sacc, probs = [], []
    for a in cands:
        best_q, best = 0, -np.inf
        for q in range(mi.shape[0]):
            if float(mi[q, a, fovea]) > best:  # strict: the first maximum wins
                best_q, best = q, float(mi[q, a, fovea])
        sacc.append(best_q)
        p = np.zeros((max(n[b] for b in cands), n[fovea]))
        for i in range(n[a]):
            row = counts[best_q, off[a] + i, off[fovea] : off[fovea] + n[fovea]].astype(np.float64)
            p[i] = row / row.sum() if row.sum() > 0 else 1.0 / n[fovea]
        probs.append(p)
    return np.array(cands), np.array(sacc), np.array(probs)


def _policy_arrays(pol: SearchPolicy):
    return np.asarray(pol.candidates), np.asarray(pol.saccade), np.asarray(pol.prob)


# --------------------------------------------------------------------------- search_policy
def test_policy_picks_the_saccade_with_the_highest_mi_and_its_block():
    """Block (q=5, a, fovea) says: RF a's state i arrives in the fovea as state perm[i]; MI says q=5 is best.

    q = 5 is deliberately not the saccade that geometrically brings a into the fovea: the
    policy must follow the learned MI, not the layout.
    """
    layout, saccades = LAYOUT5, saccade_set(LAYOUT5, "all")
    fovea, off, s = layout.fovea, layout.state_offsets, layout.total_states
    a = 6  # layer 1, 3 states; the fovea has 4
    cands = _ref_candidates(layout, saccades)
    geometric = int(np.flatnonzero((saccades == np.array(divmod(fovea, 5)) - np.array(divmod(a, 5))).all(1))[0])
    q = 5
    assert q != geometric
    counts = np.zeros((len(saccades), s, s), np.int64)
    perm = [2, 0, 3]  # state i of a -> foveal state perm[i]
    for i, j in enumerate(perm):
        counts[q, off[a] + i, off[fovea] + j] = 7
    counts[q, off[a] + 1, off[fovea] + 1] = 1  # state 1 is not deterministic: 7/8 to state 0, 1/8 to 1
    mi = np.zeros((len(saccades), layout.n_rf, layout.n_rf), np.float32)
    mi[:, a, fovea] = 0.2
    mi[geometric, a, fovea] = 0.6
    mi[q, a, fovea] = 0.9
    pol = search_policy(mi, counts, layout, saccades)
    c_idx, sacc, prob = _policy_arrays(pol)
    assert list(c_idx) == cands == [r for r in range(25) if r != fovea]
    c = cands.index(a)
    assert sacc[c] == q
    expected = np.array([[0, 0, 1, 0], [7 / 8, 1 / 8, 0, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(prob[c, :3], expected, rtol=1e-6)
    assert prob.shape == (24, 3, 4)  # padded to the largest candidate (3 states)
    # Every other candidate: MI all 0 -> q = 0, its block unseen -> uniform rows; layer-2 RFs pad one row of 0.
    for k, b in enumerate(cands):
        if b == a:
            continue
        assert sacc[k] == 0
        nb = layout.rf_n_states[b]
        np.testing.assert_allclose(prob[k, :nb], 0.25)
        np.testing.assert_array_equal(prob[k, nb:], 0.0)


def test_policy_ties_take_the_lowest_saccade():
    """Equal MI for several saccades: f(a) is the lowest tied q (np.argmax's first maximum)."""
    layout, saccades = LAYOUT3, saccade_set(LAYOUT3, "layer1")
    fovea, off, s = layout.fovea, layout.state_offsets, layout.total_states
    counts = np.zeros((8, s, s), np.int64)
    mi = np.zeros((8, 9, 9), np.float32)
    mi[[2, 6], 0, fovea] = 0.7  # RF 0: tie between q = 2 and 6
    mi[[7, 3, 5], 1, fovea] = 0.4  # RF 1: tie between 3, 5, 7
    counts[2, off[0] + 1, off[fovea] + 2] = 3  # q = 2 is used for RF 0's block
    counts[6, off[0] + 1, off[fovea] + 0] = 3
    _, sacc, prob = _policy_arrays(search_policy(mi, counts, layout, saccades))
    assert sacc[0] == 2 and sacc[1] == 3
    assert (sacc[2:] == 0).all()  # all-zero MI: the lowest q
    np.testing.assert_allclose(prob[0, 1], [0, 0, 1])
    np.testing.assert_allclose(prob[0, 0], 1 / 3)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), layout=st.sampled_from([LAYOUT3, LAYOUT5]),
       kind=st.sampled_from(["layer1", "all"]), levels=st.sampled_from([3, 1000]))
def test_policy_matches_numpy_reference(seed, layout, kind, levels):
    rng = np.random.default_rng(seed)
    saccades = saccade_set(layout, kind)
    q, a, s = len(saccades), layout.n_rf, layout.total_states
    counts = rng.integers(0, 4, (q, s, s)) * (rng.random((q, s, 1)) < 0.7)  # ~30% of rows unseen
    mi = (rng.integers(0, levels, (q, a, a)) / levels).astype(np.float32)  # levels=3: many ties
    cands, sacc, prob = _ref_policy(mi, counts, layout, saccades)
    got = _policy_arrays(search_policy(mi, counts, layout, saccades))
    np.testing.assert_array_equal(got[0], cands)
    np.testing.assert_array_equal(got[1], sacc)
    np.testing.assert_allclose(got[2], prob, rtol=1e-6, atol=1e-7)


# --------------------------------------------------------------------------- run_search, worked by hand
# A 3x3 retina of 1-pixel RFs over an 8x8 black image with one white pixel at (4, 4). The sensor
# is the identity; every RF has 2 prototypes, black (0) and white (255). Saccades: the 8 of layer
# 1, so positions range over [1, 4]^2 (16), and for each RF exactly one position puts the white
# pixel under it (position (4, 4) - (row, col) of that RF).
PIX = RetinaLayout(grid=3, rf_size=1, decimation=(1, 1), n_states=(2, 2))


def _pixel_world():
    layout = PIX
    sensor = Sensor(np.ones((3, 3), np.float32), np.zeros((3, 3), np.float32),
                    (np.zeros((1, 1), np.int32), np.zeros((8, 1), np.int32)))
    readout = readout_tables(sensor, layout)
    centroids = (np.array([[[0.0], [255.0]]], np.float32), np.tile(np.array([[[0.0], [255.0]]], np.float32), (8, 1, 1)))
    env = np.zeros((8, 8), np.uint8)
    env[4, 4] = 255
    return layout, readout, centroids, env


def _coupled_counts_and_mi(layout, saccades, block):
    """Counts whose (q, a, fovea) block is ``block`` for the RF a each saccade q brings into the fovea."""
    fovea, off, s = layout.fovea, layout.state_offsets, layout.total_states
    counts = np.zeros((len(saccades), s, s), np.int64)
    mi = np.zeros((len(saccades), layout.n_rf, layout.n_rf), np.float32)
    for q, (dr, dc) in enumerate(saccades):
        a = fovea - int(dr) * layout.grid - int(dc)
        counts[q, off[a] : off[a] + 2, off[fovea] : off[fovea] + 2] = block
        mi[q, a, fovea] = 1.0
    return counts, mi


def _search(layout, readout, centroids, env, saccades, policy, n, seed=0, max_saccades=None):
    shifts = (-saccades * layout.rf_size).astype(np.int32)
    margin = int(np.abs(shifts).max())
    lo, hi = margin, env.shape[0] - layout.size_px - margin
    extra = {} if max_saccades is None else {"max_saccades": max_saccades}  # None: the default (K = 1)
    out = run_search(jax.random.key(seed), env, readout, centroids, shifts, policy,
                     layout=layout, n_trials=n, lo=lo, hi=hi, **extra)
    return {k: np.asarray(v) for k, v in out._asdict().items()}


@pytest.mark.parametrize("model", ["true", "inverted"])
def test_search_one_white_pixel_by_hand(model):
    """True model (state i -> i): every trial succeeds, and a white target is chosen as itself.

    Inverted model (i -> 1 - i, still MI 1): a black target scores 1 only on a white candidate
    (then the fovea gets white: failure); with no white candidate all scores tie at 0 and the
    first candidate, RF 0 (black), is chosen: success. A white target picks a black RF: failure.
    So success iff the white pixel is under no candidate: 8 of the 16 positions, rate 1/2.
    """
    layout, readout, centroids, env = _pixel_world()
    saccades = saccade_set(layout, "layer1")
    block = np.eye(2, dtype=np.int64) * 5 if model == "true" else (1 - np.eye(2, dtype=np.int64)) * 5
    counts, mi = _coupled_counts_and_mi(layout, saccades, block)
    policy = search_policy(mi, counts, layout, saccades)
    n = 4000
    t = _search(layout, readout, centroids, env, saccades, policy, n)
    assert set(t["target_rf"]) == {0, 1, 2, 3, 5, 6, 7, 8}
    assert t["uniform_target"].all()  # 1-pixel patches
    np.testing.assert_array_equal(t["success"], t["reached"] == t["target"])
    white = t["target"] == 1
    # P(white target) = P(white pixel under the target RF) = 1/16.
    assert abs(white.mean() - 1 / 16) < 5 * np.sqrt(1 / 16 * 15 / 16 / n)
    if model == "true":
        assert t["success"].all()
        np.testing.assert_array_equal(t["chosen_rf"][white], t["target_rf"][white])
        assert set(t["chosen_rf"][~white]) <= {0, 1}  # the first black RF: 0, or 1 if 0 is white
    else:
        assert not t["success"][white].any()
        assert (t["chosen_rf"][t["success"]] == 0).all()  # the all-zero tie goes to the first candidate
        assert abs(t["success"].mean() - 0.5) < 5 * np.sqrt(0.25 / n)


# --------------------------------------------------------------------------- run_search vs a NumPy simulation
class _World:
    """A random sensor, a binary environment and hand-set prototypes, sensed in float64 NumPy."""

    def __init__(self, layout, seed, env_size=16, kind="layer1"):
        rng = np.random.default_rng(seed)
        self.layout, self.saccades = layout, saccade_set(layout, kind)
        r = layout.size_px
        beta = rng.uniform(0, 255, (r, r))
        alpha = -beta / 255 + rng.uniform(0, 1, (r, r))
        self.alpha, self.beta = alpha.astype(np.float32), beta.astype(np.float32)
        self.layer = [max(abs(a // layout.grid - layout.grid // 2), abs(a % layout.grid - layout.grid // 2))
                      for a in range(layout.n_rf)]
        self.perm = [np.stack([rng.permutation((layout.rf_size // layout.decimation[l]) ** 2)
                               for a in range(layout.n_rf) if self.layer[a] == l]).astype(np.int32)
                     for l in range(layout.n_layers)]
        blocks = rng.random((env_size // 2 + 1, env_size // 2 + 1)) < 0.5  # 2x2 blocks, then a shift by one
        env = np.kron(blocks, np.ones((2, 2)))[1 : env_size + 1, 1 : env_size + 1]
        env = np.where(rng.random(env.shape) < 0.15, 1 - env, env)
        self.env = (env * 255).astype(np.uint8)
        self.sensor = Sensor(self.alpha, self.beta, tuple(self.perm))
        self.readout = readout_tables(self.sensor, layout)
        # Prototypes: the encodings of a few binary patterns each RF could see (fovea: 2x2 patterns).
        self.protos = []
        for a in range(layout.n_rf):
            k = layout.decimation[self.layer[a]]
            side = layout.rf_size // k
            pats = [np.zeros((side, side)), np.ones((side, side))]
            if side > 1:
                pats += [np.tile([1.0, 0.0], (side, side // 2)), np.tile([[1.0], [0.0]], (side // 2, side))]
            pats = pats[: layout.rf_n_states[a]]
            pats += [rng.random((side, side)) for _ in range(layout.rf_n_states[a] - len(pats))]
            self.protos.append(np.stack([self._encode(a, 255 * p.ravel()) for p in pats]))
        self.centroids = tuple(
            np.stack([self.protos[a] for a in range(layout.n_rf) if self.layer[a] == l]).astype(np.float32)
            for l in range(layout.n_layers))
        self.min_gap = np.inf  # smallest relative distance gap seen when assigning states
        self._states = {}  # position -> states

    def _pixels(self, a):
        """Retina (row, col) of RF a's kept pixels, in raster order."""
        g, rf = self.layout.grid, self.layout.rf_size
        k = self.layout.decimation[self.layer[a]]
        loc = np.arange(0, rf, k)
        rr, cc = np.meshgrid(loc, loc, indexing="ij")
        return (a // g) * rf + rr.ravel(), (a % g) * rf + cc.ravel()

    def _encode(self, a, raster, pixels_of=None):
        """RF a's sensory vector for raster pixel values; pixel functions of RF ``pixels_of`` (default a)."""
        b = a if pixels_of is None else pixels_of
        rr, cc = self._pixels(b)
        idx = [r for r in range(self.layout.n_rf) if self.layer[r] == self.layer[b]].index(b)
        p = self.perm[self.layer[b]][idx]
        return self.alpha[rr[p], cc[p]].astype(np.float64) * raster[p] + self.beta[rr[p], cc[p]]

    def _nearest(self, a, vec):
        d = ((self.protos[a] - vec[None]) ** 2).sum(axis=1)
        srt = np.sort(d)
        if len(d) > 1:
            self.min_gap = min(self.min_gap, (srt[1] - srt[0]) / max(srt[1], 1.0))
        return int(np.argmin(d))

    def states(self, pos):
        """(A,) state of every RF with the retina's top-left pixel at ``pos``."""
        pos = (int(pos[0]), int(pos[1]))
        if pos not in self._states:
            self._states[pos] = self._states_at(pos)
        return self._states[pos]

    def _states_at(self, pos):
        out = []
        for a in range(self.layout.n_rf):
            rr, cc = self._pixels(a)
            out.append(self._nearest(a, self._encode(a, self.env[pos[0] + rr, pos[1] + cc].astype(np.float64))))
        return np.array(out)

    def shifts(self):
        return -self.saccades * self.layout.rf_size

    def positions(self):
        margin = int(np.abs(self.shifts()).max())
        lo, hi = margin, self.env.shape[0] - self.layout.size_px - margin
        return [(r, c) for r in range(lo, hi + 1) for c in range(lo, hi + 1)]

    def explore_counts(self):
        """(Q, S, S) counts of every position x saccade: pre-states at p, post-states at p + shift."""
        lay = self.layout
        off, s = lay.state_offsets, lay.total_states
        counts = np.zeros((len(self.saccades), s, s), np.int64)
        for p in self.positions():
            pre = self.states(p) + off
            for q, sh in enumerate(self.shifts()):
                post = self.states((p[0] + sh[0], p[1] + sh[1])) + off
                np.add.at(counts[q], (pre[:, None], post[None, :]), 1)
        return counts

    def trial(self, pos, target_rf, cands, sacc, prob):
        """(target, chosen_rf, reached, uniform) of one trial, by the rule of docs/model.md."""
        lay, rf = self.layout, self.layout.rf_size
        g, f = lay.grid, lay.fovea
        cur = self.states(pos)
        r0, c0 = pos[0] + (target_rf // g) * rf, pos[1] + (target_rf % g) * rf
        patch = self.env[r0 : r0 + rf, c0 : c0 + rf].astype(np.float64)
        target = self._nearest(f, self._encode(f, patch.ravel(), pixels_of=f))
        score = np.array([prob[c, cur[a], target] for c, a in enumerate(cands)])
        best = int(np.flatnonzero(score == score.max())[0])
        sh = self.shifts()[sacc[best]]
        reached = int(self.states((pos[0] + sh[0], pos[1] + sh[1]))[f])
        return target, int(cands[best]), reached, bool((patch == patch[0, 0]).all())


@pytest.mark.parametrize("layout, kind, seed", [(LAYOUT3, "layer1", 0), (LAYOUT3, "layer1", 1),
                                               (LAYOUT5, "layer1", 2)])
def test_search_matches_numpy_simulation(layout, kind, seed):
    """Every trial is one the NumPy simulation produces at some position for its target RF, and the
    success rate matches the simulation's exhaustive average over positions and candidates.

    The model is learned from the same environment by exhaustive NumPy exploration; layer-1 RFs
    see fewer pixels than the fovea, so some predictions are uncertain and some trials fail.
    """
    world = _World(layout, seed, env_size=16 if layout.grid == 3 else 24, kind=kind)
    counts = world.explore_counts()
    mi = np.asarray(normalized_mutual_information(counts, n_states=layout.rf_n_states))
    policy = search_policy(mi, counts, layout, world.saccades)
    cands, sacc, prob = _policy_arrays(policy)
    outcomes = {int(a): set() for a in cands}
    n_success = n_all = 0
    for p in world.positions():
        for a in cands:
            o = world.trial(p, int(a), cands, sacc, prob)
            outcomes[int(a)].add(o)
            n_success += o[0] == o[2]
            n_all += 1
    assert world.min_gap > 1e-3  # no near-ties: float32 distances give the same states
    rate = n_success / n_all
    assert 0.2 < rate < 0.98  # a non-trivial model
    n = 3000
    t = _search(layout, world.readout, world.centroids, world.env, world.saccades, policy, n, seed=seed)
    for k in range(n):
        o = (int(t["target"][k]), int(t["chosen_rf"][k]), int(t["reached"][k]), bool(t["uniform_target"][k]))
        assert o in outcomes[int(t["target_rf"][k])], (k, o)
    np.testing.assert_array_equal(t["success"], t["reached"] == t["target"])
    assert abs(t["success"].mean() - rate) < 5 * np.sqrt(rate * (1 - rate) / n)
    # Target RFs uniform over the candidates.
    freq = np.bincount(np.searchsorted(cands, t["target_rf"]), minlength=len(cands)) / n
    assert np.abs(freq - 1 / len(cands)).max() < 5 * np.sqrt(1 / len(cands) / n)


@pytest.mark.parametrize("which", ["mi", "counts"])
def test_policy_refuses_tables_of_another_layout(which):
    layout = RetinaLayout(3, 1, (1, 1), (2, 2))
    saccades = saccade_set(layout, "layer1")
    q, a, s = len(saccades), layout.n_rf, layout.total_states
    mi, counts = np.zeros((q, a, a), np.float32), np.zeros((q, s, s), np.int64)
    if which == "mi":
        mi = np.zeros((q, a + 1, a), np.float32)
    else:
        counts = np.zeros((q - 1, s, s), np.int64)
    with pytest.raises(ValueError, match="mutual_information" if which == "mi" else "counts"):
        search_policy(mi, counts, layout, saccades)


# --------------------------------------------------------------------------- sequential search (max_saccades = K)
def _paper_run_search(key, env, readout, centroids, shifts_px, policy, *, layout, n_trials, lo, hi):
    """run_search as it was before sequential search (one saccade), kept verbatim as the K = 1 reference."""
    from sensorimotor_jax.exploration import quantise, sample_positions
    from sensorimotor_jax.kmeans import nearest_prototype
    from sensorimotor_jax.sensor import Readout, sense

    k_pos, k_rf = jax.random.split(key)
    pos = sample_positions(k_pos, n_trials, lo, hi)
    which = jax.random.randint(k_rf, (n_trials,), 0, policy.candidates.shape[0])
    target_rf = policy.candidates[which]
    envs = env[None]
    zero = jnp.zeros((n_trials,), jnp.int32)
    rc = jnp.asarray(layout.rf_rowcol, jnp.int32)
    fovea_rc = rc[layout.fovea]
    rf = layout.rf_size

    def fovea_state(position):
        fovea_readout = Readout(*(t[:1] for t in readout))
        return nearest_prototype(sense(fovea_readout, envs, zero, position)[0], centroids[0])[0]

    current = quantise(sense(readout, envs, zero, pos), centroids, layout)
    target_pos = pos + (rc[target_rf] - fovea_rc[None]) * rf
    target = fovea_state(target_pos)
    state_of_candidates = current[:, policy.candidates]
    c_idx = jnp.arange(policy.candidates.shape[0])
    score = policy.prob[c_idx[None, :], state_of_candidates, target[:, None]]
    best = jnp.argmax(score, axis=1)
    chosen_rf = policy.candidates[best]
    reached = fovea_state(pos + shifts_px[policy.saccade[best]])
    patch_rows = target_pos[:, 0][:, None] + fovea_rc[0] * rf + jnp.arange(rf)[None]
    patch_cols = target_pos[:, 1][:, None] + fovea_rc[1] * rf + jnp.arange(rf)[None]
    patch = env[patch_rows[:, :, None], patch_cols[:, None, :]]
    uniform = jnp.all(patch == patch[:, :1, :1], axis=(1, 2))
    return dict(target_rf=target_rf, target=target, chosen_rf=chosen_rf, reached=reached, success=reached == target,
                uniform_target=uniform)


_paper_run_search_jit = jax.jit(_paper_run_search, static_argnames=("layout", "n_trials", "lo", "hi"))


@functools.cache
def _search_worlds():
    """(name, layout, readout, centroids, env, saccades, policy) of the hand-built and random worlds."""
    out = []
    layout, readout, centroids, env = _pixel_world()
    saccades = saccade_set(layout, "layer1")
    for model, block in (("true", np.eye(2, dtype=np.int64) * 5), ("inverted", (1 - np.eye(2, dtype=np.int64)) * 5)):
        counts, mi = _coupled_counts_and_mi(layout, saccades, block)
        out.append((f"pixel-{model}", layout, readout, centroids, env, saccades,
                    search_policy(mi, counts, layout, saccades)))
    for layout, kind, seed in [(LAYOUT3, "layer1", 0), (LAYOUT3, "all", 1), (LAYOUT5, "all", 3)]:
        world = _World(layout, seed, env_size=16 if layout.grid == 3 else 24, kind=kind)
        counts = world.explore_counts()
        mi = np.asarray(normalized_mutual_information(counts, n_states=layout.rf_n_states))
        out.append((f"world-{layout.grid}-{kind}", layout, world.readout, world.centroids, world.env, world.saccades,
                    search_policy(mi, counts, layout, world.saccades)))
    return out


@pytest.mark.integration
def test_one_saccade_is_the_paper_search_bit_for_bit():
    """K = 1 (the default, and passed explicitly) gives exactly the single-saccade search's trials, seed by seed."""
    for name, layout, readout, centroids, env, saccades, policy in _search_worlds():
        shifts = (-saccades * layout.rf_size).astype(np.int32)
        margin = int(np.abs(shifts).max())
        lo, hi = margin, env.shape[0] - layout.size_px - margin
        for seed in (0, 3, 17):
            ref = _paper_run_search_jit(jax.random.key(seed), env, readout, centroids, shifts, policy,
                                        layout=layout, n_trials=700, lo=lo, hi=hi)
            for k in (None, 1):
                got = _search(layout, readout, centroids, env, saccades, policy, 700, seed=seed, max_saccades=k)
                for field, value in ref.items():
                    np.testing.assert_array_equal(got[field], np.asarray(value), err_msg=f"{name} {seed} {field}")
                    assert got[field].dtype == np.asarray(value).dtype
                assert (got["steps"] == 1).all() and got["chosen_path"].shape == (700, 1)
                np.testing.assert_array_equal(got["chosen_path"][:, 0], got["chosen_rf"])


def test_every_k_shares_the_start_and_the_first_saccade():
    """K = 3 trials start where K = 1 trials start, and succeed at the first saccade exactly when K = 1 does."""
    _, layout, readout, centroids, env, saccades, policy = _search_worlds()[3]
    one = _search(layout, readout, centroids, env, saccades, policy, 2000, seed=5, max_saccades=1)
    three = _search(layout, readout, centroids, env, saccades, policy, 2000, seed=5, max_saccades=3)
    for field in ("target_rf", "target", "chosen_rf", "uniform_target", "start"):
        np.testing.assert_array_equal(three[field], one[field], err_msg=field)
    np.testing.assert_array_equal(three["success"] & (three["steps"] == 1), one["success"])
    np.testing.assert_array_equal(three["steps"] == 1, one["success"])  # a failed first saccade is followed by more
    assert (three["success"] & ~one["success"]).any()  # later saccades do rescue some trials


# A 5x5 retina of 1-pixel RFs over a 12x12 black image with one white pixel at (6, 6), every
# saccade (Q = 24). The hand-set model is right about where a layer-1 RF's content goes, but for a
# layer-2 RF it has learned the saccade that foveates the layer-1 RF half-way to it (one RF
# closer on each axis where it differs), while still predicting that the RF's own state arrives.
PIX5 = RetinaLayout(grid=5, rf_size=1, decimation=(1, 1, 1), n_states=(2, 2, 2))


def _offset(layout, a):
    c = layout.grid // 2
    return np.array(divmod(int(a), layout.grid)) - c


def _rf_at(layout, offset):
    c = layout.grid // 2
    return int((c + offset[0]) * layout.grid + c + offset[1])


def _half_way_world():
    layout = PIX5
    sensor = Sensor(np.ones((5, 5), np.float32), np.zeros((5, 5), np.float32),
                    (np.zeros((1, 1), np.int32), np.zeros((8, 1), np.int32), np.zeros((16, 1), np.int32)))
    readout = readout_tables(sensor, layout)
    bw = np.array([[[0.0], [255.0]]], np.float32)
    centroids = (bw, np.tile(bw, (8, 1, 1)), np.tile(bw, (16, 1, 1)))
    env = np.zeros((12, 12), np.uint8)
    env[6, 6] = 255
    saccades = saccade_set(layout, "all")
    fovea, off, s = layout.fovea, layout.state_offsets, layout.total_states
    counts = np.zeros((len(saccades), s, s), np.int64)
    mi = np.zeros((len(saccades), layout.n_rf, layout.n_rf), np.float32)
    aim = {}  # candidate -> the RF its learned saccade foveates
    for a in range(layout.n_rf):
        if a == fovea:
            continue
        d = _offset(layout, a)
        m = d if np.abs(d).max() == 1 else d - np.sign(d)
        q = int(np.flatnonzero((saccades == -m).all(axis=1))[0])  # saccade (dr, dc) foveates RF fovea - (dr, dc)
        counts[q, off[a] : off[a] + 2, off[fovea] : off[fovea] + 2] = np.eye(2, dtype=np.int64) * 5
        mi[q, a, fovea] = 1.0
        aim[a] = _rf_at(layout, m)
    return layout, readout, centroids, env, saccades, search_policy(mi, counts, layout, saccades), aim


def _half_way_expected(layout, start, target_rf):
    """(success step or 0, path) by hand. The white pixel is at offset w from the fovea; the first black
    candidate is RF 0 (w never reaches (-2, -2)), which the model foveates through RF 6, offset (-1, -1)."""
    w = np.array([6, 6]) - np.asarray(start) - layout.grid // 2
    if (_offset(layout, target_rf) == w).all():  # white target: go to it, through its half-way RF if layer 2
        if np.abs(w).max() == 1:
            return 1, [target_rf]
        return 2, [target_rf, _rf_at(layout, np.sign(w))]
    if (w == -1).all():  # black target, but RF 6 holds the white pixel: white fovea, then RF 0 again
        return 2, [0, 0]
    return 1, [0]


def test_half_way_model_needs_two_saccades():
    """A white target in layer 2 is reached at the second saccade, never the first; K = 1 fails those trials."""
    layout, readout, centroids, env, saccades, policy, aim = _half_way_world()
    assert aim[0] == 6 and aim[1] == 7
    n = 6000
    for k in (1, 2, 3):
        t = _search(layout, readout, centroids, env, saccades, policy, n, seed=1, max_saccades=k)
        kinds = {"white1": 0, "white2": 0, "rf6": 0}
        for i in range(n):
            step, path = _half_way_expected(layout, t["start"][i], t["target_rf"][i])
            white = t["target"][i] == 1
            kinds["white1"] += white and step == 1
            kinds["white2"] += white and step == 2
            kinds["rf6"] += not white and step == 2
            assert t["success"][i] == (step <= k), (k, i)
            assert t["steps"][i] == min(step, k), (k, i)
            np.testing.assert_array_equal(t["chosen_path"][i], (path + [-1] * k)[:k])
        assert min(kinds.values()) > 20, kinds  # every case occurs
        rates = np.array([np.mean(t["success"] & (t["steps"] <= j)) for j in range(1, k + 1)])
        assert (rates[1:] > rates[:1]).all() and rates[-1] == t["success"].mean()
    assert t["success"].all()


def test_inverted_model_never_finds_a_white_target_and_stays_on_the_environment():
    """The inverted pixel model always moves a black pixel into the fovea when the target is white: those
    trials make all K saccades and fail. The agent walks to a corner, where the border rule keeps it on
    the 8x8 image: replaying each trial's path from its start never leaves positions [0, 5]."""
    layout, readout, centroids, env = _pixel_world()
    saccades = saccade_set(layout, "layer1")
    counts, mi = _coupled_counts_and_mi(layout, saccades, (1 - np.eye(2, dtype=np.int64)) * 5)
    policy = search_policy(mi, counts, layout, saccades)
    k, n = 6, 4000
    t = _search(layout, readout, centroids, env, saccades, policy, n, seed=2, max_saccades=k)
    white = t["target"] == 1
    assert white.sum() > 100
    assert not t["success"][white].any()
    assert (t["steps"][white] == k).all() and (t["chosen_path"][white] >= 0).all()
    # Black targets: a white candidate at the start is chosen (failure), then the all-zero tie picks
    # the first in-bounds candidate, black: success at the second saccade; else at the first.
    assert t["success"][~white].all()
    w = np.array([4, 4]) - t["start"] - 1  # the white pixel's offset from the fovea
    white_candidate = (np.abs(w).max(axis=1) == 1)
    np.testing.assert_array_equal(t["steps"][~white], np.where(white_candidate, 2, 1)[~white])
    # Replay: sensor shift of candidate a is the offset of a (content moves the other way).
    shift = {int(a): _rowcol(layout, a) for a in policy.candidates}
    hit_border = 0
    for i in np.flatnonzero(white):
        p = t["start"][i].copy()
        for a in t["chosen_path"][i]:
            p = p + np.array(shift[int(a)]) - 1
            assert (0 <= p).all() and (p <= 5).all(), (i, p)
            hit_border += (p == 0).any()
    assert hit_border > 0


def _simulate(world, start, target_rf, cands, sacc, prob, k):
    """One K-saccade trial by the module's rules, in NumPy: (target, reached, steps, path)."""
    lay, rf, f = world.layout, world.layout.rf_size, world.layout.fovea
    g = lay.grid
    r0, c0 = start[0] + (target_rf // g) * rf, start[1] + (target_rf % g) * rf
    patch = world.env[r0 : r0 + rf, c0 : c0 + rf].astype(np.float64)
    target = world._nearest(f, world._encode(f, patch.ravel(), pixels_of=f))
    last = np.array(world.env.shape) - lay.size_px
    pos, reached, path, masked = np.array(start), -1, [], 0
    for _ in range(k):
        cur = world.states(pos)
        score = np.array([prob[c, cur[a], target] for c, a in enumerate(cands)], np.float64)
        dest = pos[None] + world.shifts()[sacc]
        inside = ((dest >= 0) & (dest <= last)).all(axis=1)
        if not inside.any():
            break
        masked += not inside[int(np.argmax(score))]  # the unrestricted choice would have left the image
        score[~inside] = -np.inf
        best = int(np.flatnonzero(score == score.max())[0])
        pos = dest[best]
        path.append(int(cands[best]))
        reached = int(world.states(pos)[f])
        if reached == target:
            break
    return target, reached, len(path), path + [-1] * (k - len(path)), masked


@pytest.mark.parametrize("layout, kind, seed, k", [(LAYOUT3, "layer1", 0, 4), (LAYOUT3, "all", 1, 3),
                                                   (LAYOUT5, "layer1", 2, 5)])
def test_sequential_search_matches_numpy_simulation(layout, kind, seed, k):
    """Every trial (from its start position and target RF) is the NumPy simulation's K-saccade trial:
    target, reached state, success, steps and path; the border rule is exercised."""
    world = _World(layout, seed, env_size=16 if layout.grid == 3 else 24, kind=kind)
    counts = world.explore_counts()
    mi = np.asarray(normalized_mutual_information(counts, n_states=layout.rf_n_states))
    policy = search_policy(mi, counts, layout, world.saccades)
    cands, sacc, prob = _policy_arrays(policy)
    n = 1500
    t = _search(layout, world.readout, world.centroids, world.env, world.saccades, policy, n, seed=seed,
                max_saccades=k)
    masked = 0
    for i in range(n):
        target, reached, steps, path, m = _simulate(world, t["start"][i], int(t["target_rf"][i]), cands, sacc,
                                                    prob, k)
        assert (int(t["target"][i]), int(t["reached"][i]), int(t["steps"][i])) == (target, reached, steps), i
        assert list(t["chosen_path"][i]) == path, i
        masked += m
    assert world.min_gap > 1e-3  # no near-ties: float32 distances give the same states
    np.testing.assert_array_equal(t["success"], t["reached"] == t["target"])
    np.testing.assert_array_equal(t["chosen_rf"], t["chosen_path"][:, 0])
    lo = int(np.abs(world.shifts()).max())
    assert (t["start"] >= lo).all() and (t["start"] <= world.env.shape[0] - layout.size_px - lo).all()
    by_step = [np.mean(t["success"] & (t["steps"] <= j)) for j in range(1, k + 1)]
    assert by_step[0] < by_step[-1] < 1  # later saccades rescue trials, and some still fail
    assert masked > 0  # some trials reached the border


def test_search_metrics_by_step():
    """search_success_by_step[j] = fraction of trials that succeeded within j + 1 saccades, from hand-set trials."""
    from sensorimotor_jax.metrics import search_metrics
    from sensorimotor_jax.search import SearchTrials

    success = np.array([1, 1, 0, 1, 0, 1, 1, 0], bool)
    steps = np.array([1, 3, 3, 2, 1, 2, 1, 3], np.int32)  # a failure at step 1: no saccade stayed on the image
    uniform = np.array([1, 0, 0, 0, 1, 1, 0, 0], bool)
    z = np.zeros(8, np.int32)
    trials = SearchTrials(z, z, z, z, success, uniform, np.zeros((8, 2), np.int32), steps, np.zeros((8, 3), np.int32))
    m = search_metrics(trials)
    assert m["search_success_by_step"] == [2 / 8, 4 / 8, 5 / 8]
    assert m["search_success_rate"] == 5 / 8
    assert m["search_success_by_step_nontrivial"] == [1 / 5, 2 / 5, 3 / 5]
    assert m["search_success_rate_nontrivial"] == 3 / 5
    assert m["uniform_target_fraction"] == 3 / 8 and m["search_trials"] == 8
    one = search_metrics(trials._replace(steps=np.minimum(steps, 1), chosen_path=np.zeros((8, 1), np.int32),
                                         success=success & (steps == 1)))
    assert one["search_success_by_step"] == [one["search_success_rate"]] == [2 / 8]
    none = search_metrics(trials._replace(uniform_target=np.ones(8, bool)))
    assert none["search_success_by_step_nontrivial"] == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("bad", [0, -1, 1.0, 2.5, True, "3"])
def test_run_search_refuses_a_bad_max_saccades(bad):
    layout, readout, centroids, env = _pixel_world()
    saccades = saccade_set(layout, "layer1")
    counts, mi = _coupled_counts_and_mi(layout, saccades, np.eye(2, dtype=np.int64))
    with pytest.raises(ValueError, match="max_saccades"):
        _search(layout, readout, centroids, env, saccades, search_policy(mi, counts, layout, saccades), 4,
                max_saccades=bad)


@pytest.mark.parametrize("lo, hi", [(-1, 4), (1, 6), (3, 2)])
def test_run_search_refuses_a_start_range_off_the_environment(lo, hi):
    layout, readout, centroids, env = _pixel_world()  # 8x8 image, 3 px retina: corners in [0, 5]
    saccades = saccade_set(layout, "layer1")
    counts, mi = _coupled_counts_and_mi(layout, saccades, np.eye(2, dtype=np.int64))
    policy = search_policy(mi, counts, layout, saccades)
    shifts = (-saccades * layout.rf_size).astype(np.int32)
    with pytest.raises(ValueError, match=r"start range \[lo, hi\]"):
        run_search(jax.random.key(0), env, readout, centroids, shifts, policy, layout=layout, n_trials=4, lo=lo, hi=hi)
