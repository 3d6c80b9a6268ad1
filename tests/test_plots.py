"""Figures: each function writes a readable PNG of a plausible size, and rejects bad input.

The module-scoped results are built without :func:`run` (whose cold JIT compilation alone
takes longer than these tests may): a real sensor and layout, random prototypes, and
counts from simulated views in which every RF's content lands, for each saccade, on its
coupled RF b* (with a little noise), so the coupled blocks are sharp and the MI shows the
ground-truth stripes. One slow test does go through :func:`run`.
"""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import functools  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.image as mpimg  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from sensorimotor_jax import plots  # noqa: E402
from sensorimotor_jax.information import normalized_mutual_information, predictive_block  # noqa: E402
from sensorimotor_jax.pipeline import ExperimentConfig, RunResult  # noqa: E402
from sensorimotor_jax.retina import RetinaLayout, coupled_targets, saccade_set  # noqa: E402
from sensorimotor_jax.sensor import Sensor  # noqa: E402

LAYOUT = RetinaLayout(grid=5, rf_size=6, decimation=(1, 2, 3), n_states=(8, 6, 4))


@functools.cache
def _mi_jit(n_states):
    return jax.jit(functools.partial(normalized_mutual_information, n_states=n_states))


def _synthetic_result(layout: RetinaLayout, kind: str, *, n_views: int = 400, seed: int = 0) -> RunResult:
    rng = np.random.default_rng(seed)
    saccades = saccade_set(layout, kind)
    n_q, n_rf, s = len(saccades), layout.n_rf, layout.total_states
    n_states = np.asarray(layout.rf_n_states)
    off = layout.state_offsets
    target = coupled_targets(layout, saccades)
    counts = np.zeros((n_q, s, s), np.int64)
    for q in range(n_q):
        # Skewed state frequencies (state 0, "black", is the most common).
        pre = (rng.power(0.4, (n_views, n_rf)) * n_states).astype(np.int64)
        post = (rng.random((n_views, n_rf)) * n_states).astype(np.int64)
        a, b = np.nonzero(target[q][:, None] == np.arange(n_rf)[None, :])
        mapped = pre[:, a] * n_states[b] // n_states[a]
        keep = rng.random(mapped.shape) < 0.9
        post[:, b] = np.where(keep, mapped, post[:, b])
        g_pre, g_post = pre + off, post + off
        pair = g_pre[:, :, None] * s + g_post[:, None, :]
        counts[q] = np.bincount(pair.ravel(), minlength=s * s).reshape(s, s)
    mi = np.asarray(_mi_jit(layout.rf_n_states)(counts))
    prototypes = tuple(
        rng.uniform(0.0, 255.0, (len(layout.rfs_of_layer[l]), layout.n_states[l], layout.layer_dim(l)))
        for l in range(layout.n_layers)
    )
    # The sensor's distributions (see init_sensor), drawn with NumPy: eager JAX compiles slowly on a CPU.
    r = layout.size_px
    beta = rng.uniform(0.0, 255.0, (r, r)).astype(np.float32)
    alpha = (-beta / 255.0 + rng.uniform(0.0, 1.0, (r, r))).astype(np.float32)
    perm = tuple(
        np.stack([rng.permutation(layout.layer_dim(l)) for _ in layout.rfs_of_layer[l]]).astype(np.int32)
        for l in range(layout.n_layers)
    )
    sensor = Sensor(alpha, beta, perm)
    config = ExperimentConfig(layout=layout, saccades=kind)
    return RunResult(config, saccades, sensor, prototypes, counts, mi, None, {}, {}, np.zeros((1, 8, 8), np.uint8))


@pytest.fixture(scope="module")
def result8() -> RunResult:
    return _synthetic_result(LAYOUT, "layer1")


@pytest.fixture(scope="module")
def result_all() -> RunResult:
    return _synthetic_result(LAYOUT, "all", n_views=200, seed=1)


def _read_png(path, min_h: int, min_w: int) -> np.ndarray:
    assert os.path.getsize(path) > 1000
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    h, w = img.shape[:2]
    assert h >= min_h and w >= min_w, (h, w)
    assert h <= 4000 and w <= 4000, (h, w)
    assert float(img[..., :3].std()) > 0.05  # not blank
    return img


def _no_pyplot_figures():
    import sys

    plt = sys.modules.get("matplotlib.pyplot")
    return plt is None or plt.get_fignums() == []


# --------------------------------------------------------------------------- fixture sanity
def test_synthetic_result_has_coupled_structure(result8):
    target = coupled_targets(LAYOUT, result8.saccades)
    q, a = np.nonzero(target >= 0)
    assert np.mean(np.argmax(result8.mutual_information[q, a], axis=1) == target[q, a]) > 0.95


def _spy_blocks(monkeypatch):
    """Record the (q, a, b) of every block that plots reads, checking each against predictive_block."""
    calls = []

    def spy(counts, q, a, b, *, n_states):
        calls.append((int(q), int(a), int(b)))
        out = host_block(counts, q, a, b, n_states=n_states)
        # the device program (a jax.Array's block), what the figures drew before they read NumPy blocks
        ref = np.asarray(predictive_block(jnp.asarray(np.asarray(counts)), q, a, b, n_states=n_states))
        assert isinstance(out, np.ndarray) and out.dtype == ref.dtype and np.array_equal(out, ref)
        return out

    host_block = plots.predictive_block
    monkeypatch.setattr(plots, "predictive_block", spy)
    return calls


def test_figures_take_blocks_from_predictive_block(result8, tmp_path, monkeypatch):
    """Figs. 3 and 4 read P(S^b | s^a_i, m_q), bit for bit information.predictive_block's, of the blocks they show."""
    calls = _spy_blocks(monkeypatch)
    plots.plot_fig3(result8, tmp_path / "f3.png", blocks=[(12, 11, 0), (6, 12, 3)])
    assert calls == [(0, 12, 11), (3, 6, 12)]
    calls.clear()
    plots.plot_fig4(result8, tmp_path / "f4.png", key_states=[(12, 0)])
    mi = result8.mutual_information
    assert calls == [(q, 12, int(np.argmax(mi[q, 12]))) for q in range(len(result8.saccades))]


# --------------------------------------------------------------------------- Fig. 3
def test_fig3_writes_png(result8, result_all, tmp_path):
    out = plots.plot_fig3(result8, tmp_path / "sub" / "fig3.png", title="test")
    assert out == tmp_path / "sub" / "fig3.png"
    small = _read_png(out, 400, 700)
    out = plots.plot_fig3(result_all, str(tmp_path / "fig3_all.png"))  # Q = 24: a 4 x 7 grid of MI panels
    big = _read_png(out, 400, 700)
    assert big.shape[0] > small.shape[0] and big.shape[1] > small.shape[1]
    assert _no_pyplot_figures()


def test_fig3_draws_at_most_max_panels_evenly_spaced(result_all, tmp_path, monkeypatch):
    drawn = []
    label = plots._motor_label
    monkeypatch.setattr(plots, "_motor_label", lambda q: drawn.append(int(q)) or label(q))
    n_q = len(result_all.saccades)
    plots.plot_fig3(result_all, tmp_path / "five.png", max_panels=5)
    assert len(drawn) == 5 and drawn[0] == 0 and drawn[-1] == n_q - 1
    gaps = np.diff(drawn)
    assert gaps.max() - gaps.min() <= 1  # evenly spaced
    drawn.clear()
    plots.plot_fig3(result_all, tmp_path / "all.png", max_panels=n_q)
    assert drawn == list(range(n_q))
    with pytest.raises(ValueError, match="max_panels"):
        plots.plot_fig3(result_all, tmp_path / "bad.png", max_panels=0)


def test_fig3_custom_blocks_and_sorting(result8, tmp_path):
    out = plots.plot_fig3(result8, tmp_path / "f.png", blocks=[(12, 11, 0)], sort_rows=True, tick_every=5)
    _read_png(out, 300, 500)


def test_default_fig3_blocks_paper_layout():
    layout = RetinaLayout()
    assert plots.default_fig3_blocks(layout, saccade_set(layout, "layer1")) == [(24, 23, 0), (24, 48, 4), (12, 24, 0)]
    assert plots.default_fig3_blocks(layout, saccade_set(layout, "all")) == [(24, 23, 0), (24, 48, 4), (12, 24, 0)]


def test_default_fig3_blocks_small_layout(result8):
    blocks = plots.default_fig3_blocks(LAYOUT, result8.saccades)
    target = coupled_targets(LAYOUT, result8.saccades)
    (a0, b0, q0), (a1, b1, q1), (a2, b2, q2) = blocks
    assert a0 == LAYOUT.fovea and target[q0, a0] == b0
    assert b1 == LAYOUT.n_rf - 1 and target[q1, a1] != b1
    assert LAYOUT.layer_of_rf[a2] == 2 and b2 == LAYOUT.fovea


@pytest.mark.parametrize("grid", [3, 5, 7, 9, 11])
def test_default_fig3_third_block_follows_the_grid(grid):
    """The third block is the paper's (13, 25, 1) on any grid: the upper-right corner of layer 2 (of the
    outermost layer for 3x3) against the fovea under q = 0, not coupled. RF 12 is that corner only on 7x7."""
    n_layers = (grid + 1) // 2
    layout = RetinaLayout(grid=grid, rf_size=2, decimation=(1,) * n_layers, n_states=(2,) * n_layers)
    saccades = saccade_set(layout, "layer1")
    a, b, q = plots.default_fig3_blocks(layout, saccades)[2]
    c, ring = grid // 2, min(2, n_layers - 1)
    assert (a, b, q) == ((c - ring) * grid + c + ring, layout.fovea, 0)
    assert coupled_targets(layout, saccades)[q, a] != b


@pytest.mark.parametrize(
    "blocks, match",
    [([(25, 0, 0)], "not an RF"), ([(0, -1, 0)], "not an RF"), ([(0, 1, 8)], "not a saccade"), ([(0, 1)], "triple")],
)
def test_fig3_bad_blocks(result8, tmp_path, blocks, match):
    with pytest.raises(ValueError, match=match):
        plots.plot_fig3(result8, tmp_path / "f.png", blocks=blocks)


def test_fig3_inconsistent_result(result8, tmp_path):
    bad = result8._replace(mutual_information=result8.mutual_information[:, :-1])
    with pytest.raises(ValueError, match="mutual_information"):
        plots.plot_fig3(bad, tmp_path / "f.png")
    bad = result8._replace(counts=result8.counts[:3])
    with pytest.raises(ValueError, match="counts"):
        plots.plot_fig3(bad, tmp_path / "f.png")


# --------------------------------------------------------------------------- Fig. 4
def test_default_key_states(result8):
    states = plots.default_key_states(result8, 4)
    assert states == plots.default_key_states(result8, 4)  # deterministic
    assert len(states) == 4 and len(set(states)) == 4
    rfs = [a for a, _ in states]
    assert rfs[0] == LAYOUT.fovea
    assert [int(LAYOUT.layer_of_rf[a]) for a in rfs] == [0, 1, 1, 2]
    for a, i in states:
        assert 0 <= i < LAYOUT.rf_n_states[a]
    more = plots.default_key_states(result8, 6)
    assert more[:4] == states and len(set(more)) == 6


@pytest.mark.parametrize("which", ["result8", "result_all"])
def test_fig4_writes_png(which, request, tmp_path):
    res = request.getfixturevalue(which)
    out = plots.plot_fig4(res, tmp_path / "fig4.png")
    _read_png(out, 250, 800)
    assert _no_pyplot_figures()


def test_fig4_explicit_states(result8, tmp_path):
    one = _read_png(plots.plot_fig4(result8, tmp_path / "one.png", key_states=[(12, 0)]), 150, 250)
    two = _read_png(plots.plot_fig4(result8, tmp_path / "two.png", key_states=[(12, 0), (6, 1)]), 150, 250)
    assert two.shape[1] > 1.5 * one.shape[1]


@pytest.mark.parametrize("rf_size, decimation", [(1, (1, 1, 1)), (9, (1, 3, 9))])
def test_fig4_other_rf_sizes(result8, rf_size, decimation, tmp_path):
    """Tiles are drawn in units of layout.rf_size: another RF size gives the same figure geometry,
    and each decoded feature is rf_size x rf_size."""
    layout = RetinaLayout(grid=5, rf_size=rf_size, decimation=decimation, n_states=LAYOUT.n_states)
    res = _synthetic_result(layout, "layer1", n_views=100)
    states = [(12, 0), (6, 1)]
    img = _read_png(plots.plot_fig4(res, tmp_path / "f.png", key_states=states), 150, 250)
    ref = _read_png(plots.plot_fig4(result8, tmp_path / "ref.png", key_states=states), 150, 250)
    assert img.shape == ref.shape
    assert plots._Decoder(res, layout)(6, 1)[1].shape == (rf_size, rf_size)


@pytest.mark.parametrize("states, match", [([(25, 0)], "not an RF"), ([(0, 4)], "does not exist"), ([], "at least")])
def test_fig4_bad_states(result8, tmp_path, states, match):
    with pytest.raises(ValueError, match=match):
        plots.plot_fig4(result8, tmp_path / "f.png", key_states=states)


# --------------------------------------------------------------------------- MI comparison
def test_mi_comparison_arrays_and_results(result8, tmp_path):
    mi = result8.mutual_information
    noise = np.clip(mi * 0.3, 0, 1)
    out = plots.plot_mi_comparison(mi, noise, tmp_path / "cmp.png", layout=LAYOUT)
    full = _read_png(out, 300, 1000)
    out = plots.plot_mi_comparison(result8, result8, tmp_path / "cmp_res.png", q=[0, 3])
    part = _read_png(out, 300, 300)
    assert part.shape[1] < full.shape[1]


def test_mi_comparison_wraps_many_saccades(result_all, tmp_path):
    mi = result_all.mutual_information
    out = plots.plot_mi_comparison(mi, mi, tmp_path / "all.png", q=range(12), max_columns=4)
    img = _read_png(out, 1000, 700)
    assert img.shape[0] > img.shape[1]  # 3 pairs of rows of 4, not one strip of 12


def test_mi_comparison_bad_input(result8, result_all, tmp_path):
    mi = result8.mutual_information
    with pytest.raises(ValueError, match="same shape"):
        plots.plot_mi_comparison(mi, result_all.mutual_information, tmp_path / "f.png")
    with pytest.raises(ValueError, match="same shape"):
        plots.plot_mi_comparison(mi, mi[:, :-1, :-1], tmp_path / "f.png")
    with pytest.raises(ValueError, match=r"\(Q, A, A\)"):
        plots.plot_mi_comparison(mi[0], mi[0], tmp_path / "f.png")
    with pytest.raises(ValueError, match="out of range"):
        plots.plot_mi_comparison(mi, mi, tmp_path / "f.png", q=[0, 8])
    with pytest.raises(ValueError, match="layout has 49 RFs"):
        plots.plot_mi_comparison(mi, mi, tmp_path / "f.png", layout=RetinaLayout())
    assert not (tmp_path / "f.png").exists()


# --------------------------------------------------------------------------- sweeps
def test_plot_sweep_groups_and_repeats(tmp_path):
    rows = [
        {"n": n, "seed": s, "env": env, "acc": 0.5 + 0.1 * k + 0.01 * s, "mi": 0.2 * k}
        for k, n in enumerate([10, 100, 1000])
        for s in range(3)
        for env in ("squares", "noise")
    ]
    rows.append({"n": 10, "env": "squares"})  # missing metrics: skipped
    rows.append({"n": 10, "env": "noise", "acc": float("nan")})
    out = plots.plot_sweep(rows, tmp_path / "sweep.png", x="n", series=["acc", "mi"], group="env", title="t")
    two = _read_png(out, 200, 600)
    out = plots.plot_sweep(rows, tmp_path / "one.png", x="n", series="acc")
    one = _read_png(out, 200, 300)
    assert two.shape[1] > 1.5 * one.shape[1]


def test_plot_sweep_categorical_x(tmp_path):
    rows = [{"backend": b, "time": t} for b, t in [("numba", 1.0), ("onehot", 3.0), ("scatter", 2.0)]]
    _read_png(plots.plot_sweep(rows, tmp_path / "cat.png", x="backend", series=["time"]), 200, 300)


def test_plot_sweep_bad_input(tmp_path):
    with pytest.raises(ValueError, match="at least one row"):
        plots.plot_sweep([], tmp_path / "f.png", x="n", series=["a"])
    with pytest.raises(ValueError, match="x key 'n'"):
        plots.plot_sweep([{"m": 1, "a": 2}], tmp_path / "f.png", x="n", series=["a"])
    with pytest.raises(ValueError, match="numeric value"):
        plots.plot_sweep([{"n": 1, "a": "x"}], tmp_path / "f.png", x="n", series=["a", "b"])


# --------------------------------------------------------------------------- end to end
@pytest.mark.slow
def test_figures_from_a_real_run(tmp_path):
    from sensorimotor_jax.environment import squares_environment
    from sensorimotor_jax.pipeline import run

    cfg = ExperimentConfig(
        layout=LAYOUT, n_environments=1, n_saccades=2000, chunk_size=1000, kmeans_samples=500, kmeans_max_iter=20,
        search_trials=16,
        environment=functools.partial(squares_environment, size=96, n_squares=12, min_side=4, max_side=16),
    )
    res = run(cfg, jax.random.key(0), progress_bar=False)
    _read_png(plots.plot_fig3(res, tmp_path / "fig3.png"), 400, 700)
    _read_png(plots.plot_fig4(res, tmp_path / "fig4.png"), 250, 800)


def test_visual_field_maps_figure(tmp_path):
    """The maps figure draws both maps over the layout; a map that is the layout itself lands on it."""
    from types import SimpleNamespace

    import matplotlib.image as mpimg

    from sensorimotor_jax import RetinaLayout
    from sensorimotor_jax.map_scores import procrustes_align
    from sensorimotor_jax.plots import plot_visual_field_maps

    layout = RetinaLayout(grid=5, rf_size=6, decimation=(1, 2, 3), n_states=(8, 6, 4))
    true = np.asarray(layout.rf_rowcol, np.float64)
    rotated = true @ np.array([[0.0, -2.0], [2.0, 0.0]]) + 7.0  # a similarity of the layout
    _, fitted = procrustes_align(true, rotated)
    ref, _ = procrustes_align(true, true)
    np.testing.assert_allclose(fitted, ref, atol=1e-12)
    result = SimpleNamespace(config=SimpleNamespace(layout=layout), grounding={
        "structure_map": SimpleNamespace(positions=rotated),
        "continuity_map": SimpleNamespace(positions=np.random.default_rng(0).normal(size=true.shape))})
    path = plot_visual_field_maps(result, tmp_path / "maps.png")
    img = mpimg.imread(path)
    assert img.shape[0] > 300 and img.shape[1] > 600 and img.std() > 0.05


def test_plot_sweep_n_cols_lays_the_panels_out_in_rows(tmp_path):
    rows = [{"n": n, "g": g, "a": n * (g + 1)} for n in (1, 10, 100) for g in range(6)]
    grid = _read_png(plots.plot_sweep(rows, tmp_path / "grid.png", x="n", series="a", group="g", n_cols=3), 200, 300)
    line = _read_png(plots.plot_sweep(rows, tmp_path / "line.png", x="n", series="a", group="g", n_cols=6), 200, 300)
    assert grid.shape[1] / grid.shape[0] < 2.5 < line.shape[1] / line.shape[0]  # 2 x 3 against 1 x 6
