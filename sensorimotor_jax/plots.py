"""Figures: the paper's Figs. 3 and 4, squares-vs-noise MI, and sweep curves.

Every function takes plain arrays or a :class:`~sensorimotor_jax.pipeline.RunResult`,
writes one PNG at ``path`` (parent folders are created) and returns that path as a
:class:`pathlib.Path`. Figures are built on :class:`matplotlib.figure.Figure` directly,
never through ``pyplot``, so nothing here touches pyplot's global state or needs a
display; any backend (Agg included) works.

RF numbers in every label are the paper's (1-based, fovea of a 7x7 retina = 25; see
:meth:`RetinaLayout.paper_number`), and so are saccade numbers (``m_1`` is ``q = 0``)
and state numbers (``s^a_i`` shows ``i + 1``). Arguments stay 0-based, like the rest
of the library.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from matplotlib.ticker import MaxNLocator

from sensorimotor_jax._checks import is_integer
from sensorimotor_jax.information import predictive_block
from sensorimotor_jax.retina import RetinaLayout, coupled_targets
from sensorimotor_jax.sensor import Sensor, decode_vector
from sensorimotor_jax.streaming import BlockRequest, count_table

__all__ = [
    "plot_fig3", "plot_fig4", "plot_mi_comparison", "plot_sweep", "plot_seed_summary", "plot_visual_field_maps",
    "default_fig3_blocks", "default_key_states",
]

DPI = 120
_MI_CMAP = "gray"  # white = high, as in the paper's Fig. 3
_BLOCK_CMAP = "viridis"


# --------------------------------------------------------------------------- helpers

def kept_blocks(layout: RetinaLayout, saccades: np.ndarray) -> BlockRequest:
    """What the figures read of a streamed table: per (q, a) the blocks (a, a) (the states'
    frequencies), (a, its content's RF) and (a, its argmax-MI RF); per RF, its block into the
    fovea of the saccade of the largest MI into the fovea (the ambiguous state); and Fig. 3's
    default blocks (:func:`default_fig3_blocks`, ``streaming.N_NAMED_BLOCKS`` of them)."""
    return BlockRequest(pairs=frozenset({"diagonal", "target", "argmax"}), best_into=(layout.fovea,),
                        blocks=frozenset((q, a, b) for a, b, q in default_fig3_blocks(layout, saccades)))

def _save(fig: Figure, path: str | os.PathLike) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, format="png")
    return path


def _pn(rf: int) -> int:
    return RetinaLayout.paper_number(rf)


_SUP = str.maketrans("0123456789", "⁰¹²³⁴⁵⁶⁷⁸⁹")
_SUB = str.maketrans("0123456789", "₀₁₂₃₄₅₆₇₈₉")


def _state_label(rf: int, state: int) -> str:
    # Unicode super/subscripts, not mathtext, which parses each distinct label slowly.
    return "s" + str(_pn(rf)).translate(_SUP) + str(int(state) + 1).translate(_SUB)


def _motor_label(q: int) -> str:
    return "m" + str(int(q) + 1).translate(_SUB)


class _Float64View:
    """``x[key]`` in float64, converting only what is read (a float64 copy of the whole (Q, A, A)
    MI was 685 MB at 21 x 21 with every saccade, twice over for Fig. 3 and Fig. 4)."""

    def __init__(self, x: np.ndarray):
        self.x, self.shape = x, x.shape

    def __getitem__(self, key):
        return np.asarray(self.x[key], np.float64)


def _result_parts(result):
    """(layout, saccades (Q,2), counts (Q,S,S), mi (Q,A,A)), checked against each other."""
    layout = result.config.layout
    saccades = np.asarray(result.saccades)
    counts = count_table(result.counts, layout.rf_n_states, host=True)
    mi = _Float64View(np.asarray(result.mutual_information))
    a, s = layout.n_rf, layout.total_states
    if saccades.ndim != 2 or saccades.shape[1] != 2 or len(saccades) < 1:
        raise ValueError(f"result.saccades must have shape (Q, 2) with Q >= 1; got {saccades.shape}.")
    q = len(saccades)
    if counts.shape != (q, s, s):
        raise ValueError(
            f"result.counts must have shape (Q, S, S) = {(q, s, s)} for this layout and {q} saccades; "
            f"got {counts.shape}."
        )
    if mi.shape != (q, a, a):
        raise ValueError(f"result.mutual_information must have shape (Q, A, A) = {(q, a, a)}; got {mi.shape}.")
    return layout, saccades, counts, mi


def _numpy_sensor(sensor: Sensor) -> Sensor:
    # decode_vector indexes the sensor with Python ints; on device arrays every new RF index
    # compiles a fresh slice; NumPy arrays do not.
    return Sensor(np.asarray(sensor.alpha), np.asarray(sensor.beta), tuple(np.asarray(p) for p in sensor.perm))


def _prototype(result, layout: RetinaLayout, rf: int, state: int) -> np.ndarray:
    layer = int(layout.layer_of_rf[rf])
    pos = int(np.searchsorted(layout.rfs_of_layer[layer], rf))
    return np.asarray(result.prototypes[layer][pos, state], np.float64)


class _Decoder:
    """Memoised (raw, decoded) images of RF states."""

    def __init__(self, result, layout: RetinaLayout):
        self.result, self.layout = result, layout
        self.sensor = _numpy_sensor(result.sensor)
        self.cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def __call__(self, rf: int, state: int) -> tuple[np.ndarray, np.ndarray]:
        key = (int(rf), int(state))
        if key not in self.cache:
            vec = _prototype(self.result, self.layout, rf, state)
            side = math.isqrt(vec.size)
            raw = np.clip(vec, 0.0, 255.0).reshape(side, side)
            self.cache[key] = (raw, decode_vector(self.sensor, self.layout, int(rf), vec))
        return self.cache[key]


def _state_frequency(counts: np.ndarray, layout: RetinaLayout, rf: int) -> np.ndarray:
    """(N^rf,) how often each state of ``rf`` was the pre-saccadic state, over all saccades."""
    off, n = int(layout.state_offsets[rf]), layout.rf_n_states[rf]
    return counts[:, off : off + n, off : off + n].sum(axis=(0, 2))


def _grid_shape(n: int, min_cols: int = 1) -> tuple[int, int]:
    """(rows, cols) for n panels, about twice as wide as tall: 8 -> (2, 4), 24 -> (4, 7), 48 -> (5, 10)."""
    cols = max(min_cols, min(n, math.ceil(math.sqrt(2 * n))))
    return math.ceil(n / cols), cols


def _infer_grid(n_rf: int) -> int | None:
    g = math.isqrt(n_rf)
    return g if g * g == n_rf and g % 2 == 1 else None


def _mi_ticks(ax, n_rf: int, every: int, *, left: bool, bottom: bool, fontsize: float) -> None:
    pos = np.arange(0, n_rf, max(1, int(every)))
    labels = [str(_pn(p)) for p in pos]
    ax.set_xticks(pos, labels if bottom else [], fontsize=fontsize)
    ax.set_yticks(pos, labels if left else [], fontsize=fontsize)
    ax.tick_params(length=2, pad=1)


def _check_rf(layout: RetinaLayout, rf: int, what: str) -> int:
    rf = int(rf)
    if not 0 <= rf < layout.n_rf:
        raise ValueError(
            f"{what} = {rf} is not an RF of this {layout.grid}x{layout.grid} retina (0..{layout.n_rf - 1})."
        )
    return rf


# --------------------------------------------------------------------------- Fig. 3
def default_fig3_blocks(layout: RetinaLayout, saccades: np.ndarray) -> list[tuple[int, int, int]]:
    """The (a, b, q) blocks (0-based) that :func:`plot_fig3` shows by default.

    For the paper's 7x7 retina and its 8 saccades these are (24, 23, 0), (24, 48, 4) and
    (12, 24, 0), i.e. the paper's (25, 24, 1) (coupled), (25, 49, 5) (not coupled) and
    (13, 25, 1). In general: the fovea and its coupled target under q = 0; the fovea and
    the last RF under q = min(4, Q - 1); and the upper-right corner of layer 2 (of the
    outermost layer for a 3x3 retina; RF 12 for 7x7) and the fovea under q = 0.
    """
    q_count = len(saccades)
    fovea = layout.fovea
    target = coupled_targets(layout, saccades)
    b0 = int(target[0, fovea])
    blocks = [(fovea, b0 if b0 >= 0 else fovea, 0), (fovea, layout.n_rf - 1, min(4, q_count - 1))]
    layer, c = min(2, layout.n_layers - 1), layout.grid // 2
    blocks.append(((c - layer) * layout.grid + c + layer, fovea, 0))  # upper-right corner of that layer
    return blocks


def plot_fig3(
    result,
    path: str | os.PathLike,
    *,
    blocks: Sequence[tuple[int, int, int]] | None = None,
    title: str | None = None,
    tick_every: int | None = None,
    sort_rows: bool = False,
    max_panels: int = 48,
) -> Path:
    """The paper's Fig. 3: predictive-model blocks (left) and the MI matrix of every saccade (right).

    Args:
      result: a :class:`~sensorimotor_jax.pipeline.RunResult`; uses ``config.layout``,
        ``saccades`` (Q, 2), ``counts`` (Q, S, S) and ``mutual_information`` (Q, A, A).
      path: PNG file to write.
      blocks: (a, b, q) triples, 0-based, each drawn as the N^a x N^b matrix
        P(S^b | s^a_i, m_q) (row i = one conditional distribution; rows never observed
        hold the uniform distribution). Default: :func:`default_fig3_blocks`.
      title: figure title (default: none).
      tick_every: RF tick spacing on the MI matrices (default: the grid side, so ticks
        mark the first RF of each retina row: 1, 8, 15, ... for 7x7).
      sort_rows: order each block's rows by their most probable column (a coupled block
        then reads as a staircase); state numbers on the row axis are then positions only.
      max_panels: at most this many MI matrices; past it, that many saccades evenly spaced
        over the set, the first and the last included (440 panels of 441 x 441 at 21 x 21
        took minutes and gigabytes to draw, and no one can read them).

    Returns:
      ``path`` as a :class:`~pathlib.Path`.

    Raises:
      ValueError: on inconsistent shapes or a block outside the layout / saccade set.
    """
    layout, saccades, counts, mi = _result_parts(result)
    n_q, n_rf = mi.shape[0], mi.shape[1]
    if blocks is None:
        blocks = default_fig3_blocks(layout, saccades)
    blocks = [tuple(int(v) for v in blk) for blk in blocks]
    for blk in blocks:
        if len(blk) != 3:
            raise ValueError(f"each block must be an (a, b, q) triple; got {blk}.")
        _check_rf(layout, blk[0], "block a")
        _check_rf(layout, blk[1], "block b")
        if not 0 <= blk[2] < n_q:
            raise ValueError(f"block q = {blk[2]} is not a saccade index (0..{n_q - 1}).")
    target = coupled_targets(layout, saccades)
    every = tick_every or layout.grid
    if not is_integer(max_panels) or max_panels < 1:
        raise ValueError(f"max_panels must be an integer >= 1; got {max_panels!r}.")
    shown = np.arange(n_q) if n_q <= max_panels else \
        np.unique(np.round(np.linspace(0, n_q - 1, int(max_panels))).astype(np.int64))
    n_all, n_q = n_q, len(shown)

    n_rows, n_cols = _grid_shape(n_q)
    panel = 1.9 if n_q <= 8 else 1.45
    n_blk = max(len(blocks), 1)
    left_w = 2.5
    fig_w = left_w + n_cols * panel + 0.7
    fig_h = max(n_rows * (panel + 0.3) + 0.7, 1.45 * n_blk + 0.9) + (0.3 if title else 0.0)
    fig = Figure(figsize=(fig_w, fig_h), dpi=DPI, layout="constrained")
    left, right = fig.subfigures(1, 2, width_ratios=[left_w, fig_w - left_w], wspace=0.02)

    # Left: blocks (equal boxes, so blocks of different shapes stay readable).
    if blocks:
        axes = left.subplots(len(blocks), 1, squeeze=False)[:, 0]
        im = None
        for ax, (a, b, q) in zip(axes, blocks, strict=True):
            block = np.asarray(predictive_block(counts, q, a, b, n_states=layout.rf_n_states))
            if sort_rows:
                block = block[np.lexsort((-block.max(axis=1), block.argmax(axis=1)))]
            im = ax.imshow(block, cmap=_BLOCK_CMAP, vmin=0.0, vmax=1.0, interpolation="nearest", aspect="auto")
            coupled = "coupled" if target[q, a] == b else "not coupled"
            ax.set_title(f"(a={_pn(a)}, b={_pn(b)}, q={q + 1})  I={mi[q, a, b]:.2f}, {coupled}", fontsize=7.5, pad=3)
            ax.set_xlabel(f"j: state of RF {_pn(b)}", fontsize=6.5, labelpad=1)
            ax.set_ylabel(f"i: state of RF {_pn(a)}" + (" (sorted)" if sort_rows else ""), fontsize=6.5, labelpad=1)
            ax.tick_params(labelsize=6, length=2, pad=1)
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        cb = left.colorbar(im, ax=list(axes), orientation="horizontal", location="bottom", shrink=0.85, aspect=25,
                           pad=0.02)
        cb.set_label(r"$P(s^b_j\,|\,s^a_i, m_q)$ (row $i$ sums to 1)", fontsize=7)
        cb.ax.tick_params(labelsize=6)
        left.suptitle("predictive model blocks", fontsize=9)

    # Right: MI matrices.
    axes = right.subplots(n_rows, n_cols, squeeze=False)
    fs = 6 if n_q <= 8 else 5
    mim = None
    for k, ax in enumerate(axes.ravel()):
        if k >= n_q:
            ax.set_axis_off()
            continue
        r, c = divmod(k, n_cols)
        mim = ax.imshow(mi[shown[k]], cmap=_MI_CMAP, vmin=0.0, vmax=1.0, interpolation="nearest")
        ax.set_title(_motor_label(shown[k]), fontsize=8 if n_q <= 8 else 7, pad=2)
        last_in_col = k + n_cols >= n_q
        _mi_ticks(ax, n_rf, every, left=c == 0, bottom=last_in_col, fontsize=fs)
    cb = right.colorbar(mim, ax=list(axes.ravel()[:n_q]), shrink=0.8, aspect=40, pad=0.01)
    cb.set_label(r"$I(S^a; S^b\,|\,m_q)$  (rows $a$, columns $b$)", fontsize=7)
    cb.ax.tick_params(labelsize=6)
    right.suptitle("normalised mutual information per saccade" +
                   (f" ({n_q} of {n_all}, evenly spaced)" if n_q < n_all else ""), fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


# --------------------------------------------------------------------------- Fig. 4
def _non_uniform(img: np.ndarray) -> bool:
    bright = float(np.mean(img > 127.5))
    return 0.08 <= bright <= 0.92 and float(np.ptp(img)) > 100.0


def _ranked_states(layout, counts, decoder, rf: int) -> list[int]:
    """States of ``rf``: the non-uniform-looking ones by decreasing frequency, then the rest."""
    freq = _state_frequency(counts, layout, rf)
    order = [int(i) for i in np.argsort(-freq, kind="stable") if freq[i] > 0]
    good = [i for i in order if _non_uniform(decoder(rf, i)[1])]
    return good + [i for i in order if i not in good] + [i for i in range(len(freq)) if freq[i] == 0]


def _ambiguous_state(result, layout, counts, mi, decoder, rf: int) -> list[int]:
    """States of ``rf`` ranked for a two-way ambiguous prediction into the fovea (the paper's s^17_30).

    Among the frequent (at least the median frequency) non-uniform-looking states, the ones
    whose second most probable foveal state is the most probable come first.
    """
    ranked = _ranked_states(layout, counts, decoder, rf)
    freq = _state_frequency(counts, layout, rf)
    good = [i for i in ranked if _non_uniform(decoder(rf, i)[1])]
    if not good or rf == layout.fovea:
        return ranked
    q = int(np.argmax(mi[:, rf, layout.fovea]))
    floor = np.median(freq[good])
    pool = [i for i in good if freq[i] >= floor]
    second = np.sort(np.asarray(predictive_block(counts, q, rf, layout.fovea, n_states=layout.rf_n_states)),
                     axis=1)[:, -2]
    pool.sort(key=lambda i: (-second[i], -freq[i]))
    return pool + [i for i in ranked if i not in pool]


def default_key_states(result, n: int = 4) -> list[tuple[int, int]]:
    """The (a, i) pre-saccadic states (0-based) that :func:`plot_fig4` shows by default.

    RFs, in order: the fovea; its upper-left neighbour (RF 16 for 7x7, the paper's 17),
    whose state is the frequent non-uniform one whose prediction into the fovea is the most
    evenly split between two foveal states (like the paper's s^17_30: p ~ 0.52 vs 0.48);
    the fovea's left neighbour; the upper-left corner of layer 2. For the others, the most
    frequent state whose decoded feature is neither all dark nor all bright. Beyond these,
    the next-ranked states of the same RFs, in turn. Deterministic: it depends on the counts and prototypes only.
    """
    layout, _, counts, mi = _result_parts(result)
    g, f = layout.grid, layout.fovea
    rfs = [f]
    if layout.n_layers > 1:
        rfs += [f - g - 1, f - 1]
    if layout.n_layers > 2:
        rfs.append(f - 2 * g - 2)
    decoder = _Decoder(result, layout)
    ranks = {}
    for k, rf in enumerate(rfs):
        ranks[rf] = (_ambiguous_state(result, layout, counts, mi, decoder, rf) if k == 1
                     else _ranked_states(layout, counts, decoder, rf))
    out: list[tuple[int, int]] = []
    for k in range(max(int(n), 0)):
        rf = rfs[k % len(rfs)]
        rank = k // len(rfs)
        if rank < len(ranks[rf]):
            out.append((rf, ranks[rf][rank]))
    return out


def _draw_state(ax, raw, feat, x0, y0, tile, gap, *, frame=None):
    """Raw vector image at (x0, y0), decoded feature to its right; y grows downwards."""
    ax.imshow(raw, cmap="gray", vmin=0, vmax=255, interpolation="nearest",
              extent=(x0, x0 + tile, y0 + tile, y0))
    x1 = x0 + tile + gap
    ax.imshow(feat, cmap="gray", vmin=0, vmax=255, interpolation="nearest",
              extent=(x1, x1 + tile, y0 + tile, y0))
    for x in (x0, x1):
        ax.add_patch(Rectangle((x, y0), tile, tile, fill=False, lw=0.4, ec="0.55"))
    if frame:
        ax.add_patch(Rectangle((x0 - gap / 2, y0 - gap / 2), 2 * tile + 2 * gap, tile + gap,
                               fill=False, lw=1.4, ec=frame))


def plot_fig4(
    result,
    path: str | os.PathLike,
    *,
    n_states_shown: int = 4,
    key_states: Sequence[tuple[int, int]] | None = None,
) -> Path:
    """The paper's Fig. 4: pre-saccadic states and the states each saccade turns them into.

    One panel per pre-saccadic state s^a_i. Its centre shows the state; the cell at offset
    ``saccades[q]`` = (dr, dc) from the centre (the direction the content moves) shows, for
    saccade q, the most probable post-saccadic state j of the most informative RF
    b = argmax_b I(S^a; S^b | m_q), with p = P(s^b_j | s^a_i, m_q) on top. Each state is
    drawn twice: left, its prototype vector as the agent gets it (scrambled, sqrt(d) x
    sqrt(d)); right, the visual feature it encodes (:func:`~sensorimotor_jax.sensor.decode_vector`).
    For Q = 8 the cells form a 3x3 arrangement; for larger sets (2r+1)x(2r+1), r = max |d|.

    Args:
      result: a :class:`~sensorimotor_jax.pipeline.RunResult`.
      path: PNG file to write.
      n_states_shown: number of default panels (ignored when ``key_states`` is given).
      key_states: (a, i) pre-saccadic states, 0-based (default: :func:`default_key_states`).

    Returns:
      ``path`` as a :class:`~pathlib.Path`.

    Raises:
      ValueError: on inconsistent shapes or a state outside the layout.
    """
    layout, saccades, counts, mi = _result_parts(result)
    if key_states is None:
        key_states = default_key_states(result, n_states_shown)
    key_states = [(int(a), int(i)) for a, i in key_states]
    if not key_states:
        raise ValueError("plot_fig4 needs at least one (a, i) state to show.")
    for a, i in key_states:
        _check_rf(layout, a, "key state RF a")
        if not 0 <= i < layout.rf_n_states[a]:
            raise ValueError(
                f"state i = {i} does not exist: RF {a} (paper {_pn(a)}) has {layout.rf_n_states[a]} states."
            )
    decoder = _Decoder(result, layout)

    reach = int(np.abs(saccades).max())
    side = 2 * reach + 1
    tile = float(layout.rf_size)  # drawing unit: everything below scales with it
    gap = tile / 6
    cell_w, cell_h = 2 * tile + gap, tile
    pitch_x, pitch_y = cell_w + tile * 0.45, cell_h + tile * 1.25
    width, height = side * pitch_x, side * pitch_y + tile * 0.1
    n_panels = len(key_states)
    cols = min(n_panels, 4 if reach == 1 else 2)
    rows = math.ceil(n_panels / cols)
    panel_w = 3.4 if reach == 1 else min(7.5, 1.35 * side)
    inch = panel_w / width  # inches per data unit
    tile_pt = tile * inch * 72
    fs = float(np.clip(0.3 * tile_pt, 4.0, 8.0))
    fig_h = rows * (0.95 * height * inch + 0.3) + 0.25
    fig = Figure(figsize=(cols * panel_w + 0.2, fig_h), dpi=DPI, layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax in axes.ravel()[n_panels:]:
        ax.set_axis_off()

    for ax, (a, i) in zip(axes.ravel()[:n_panels], key_states, strict=True):
        ax.set_axis_off()
        ax.set_xlim(-tile * 0.3, width)
        ax.set_ylim(height, -tile * 0.1)
        ax.set_aspect("equal")
        cx, cy = reach * pitch_x, reach * pitch_y + tile * 0.5

        raw, feat = decoder(a, i)
        _draw_state(ax, raw, feat, cx, cy, tile, gap, frame="tab:red")
        ax.text(cx + cell_w / 2, cy + tile + gap * 0.6, _state_label(a, i), ha="center", va="top", fontsize=fs + 1,
                color="tab:red")
        for q, (dr, dc) in enumerate(saccades):
            b = int(np.argmax(mi[q, a]))
            row = np.asarray(predictive_block(counts, q, a, b, n_states=layout.rf_n_states))[i]
            j = int(np.argmax(row))
            x0, y0 = cx + dc * pitch_x, cy + dr * pitch_y
            raw, feat = decoder(b, j)
            _draw_state(ax, raw, feat, x0, y0, tile, gap)
            ax.text(x0 + cell_w / 2, y0 - gap * 0.6, f"p={row[j]:.2f}", ha="center", va="bottom", fontsize=fs)
            ax.text(x0 + cell_w / 2, y0 + tile + gap * 0.4, _state_label(b, j), ha="center", va="top", fontsize=fs)
        n_seen = int(_state_frequency(counts, layout, a)[i])
        ax.set_title(f"{_state_label(a, i)}  (RF {_pn(a)}, layer {int(layout.layer_of_rf[a])}, seen {n_seen}x)",
                     fontsize=fs + 2)
    fig.suptitle(
        "each cell: left = prototype as sensed (scrambled), right = decoded visual feature; cell offset = "
        r"content displacement of $m_q$; $p = P(s^b_j\,|\,s^a_i, m_q)$, $b = \arg\max_b I(S^a; S^b | m_q)$",
        fontsize=7.5,
    )
    return _save(fig, path)


# --------------------------------------------------------------------------- MI comparison
def _as_mi(x, name: str) -> tuple[np.ndarray, RetinaLayout | None]:
    if hasattr(x, "mutual_information"):
        return np.asarray(x.mutual_information, np.float64), x.config.layout
    arr = np.asarray(x, np.float64)
    if arr.ndim != 3 or arr.shape[1] != arr.shape[2]:
        raise ValueError(f"{name} must have shape (Q, A, A); got {arr.shape}.")
    return arr, None


def plot_mi_comparison(
    mi_squares,
    mi_noise,
    path: str | os.PathLike,
    *,
    layout: RetinaLayout | None = None,
    q: int | Sequence[int] | None = None,
    labels: tuple[str, str] = ("squares", "noise"),
    max_columns: int = 8,
) -> Path:
    """Squares-environment MI next to noise-environment MI (the right of the paper's Fig. 3).

    One row per environment, one column per saccade, all on the same gray scale
    (0 black, 1 white) with one colorbar. More than ``max_columns`` saccades wrap onto
    further pairs of rows.

    Args:
      mi_squares, mi_noise: (Q, A, A) normalised MI (rows a, columns b), or RunResults.
      path: PNG file to write.
      layout: the retina, for tick spacing and a shape check (default: taken from a
        RunResult argument, else ticks every 8th RF).
      q: saccade index or indices to show, 0-based (default: all if Q <= 8, else the
        first 8, which for ``saccade_set(..., "all")`` are the ring-1 saccades).
      labels: row labels of the two environments.
      max_columns: saccades per row pair.

    Returns:
      ``path`` as a :class:`~pathlib.Path`.

    Raises:
      ValueError: if the two MI arrays differ in shape, are not (Q, A, A), do not match
        ``layout``, or ``q`` is out of range.
    """
    sq, lay_a = _as_mi(mi_squares, "mi_squares")
    no, lay_b = _as_mi(mi_noise, "mi_noise")
    if sq.shape != no.shape:
        raise ValueError(
            f"mi_squares and mi_noise must have the same shape (Q, A, A); got {sq.shape} and {no.shape}."
        )
    layout = layout or lay_a or lay_b
    n_q, n_rf = sq.shape[0], sq.shape[1]
    if layout is not None and layout.n_rf != n_rf:
        raise ValueError(f"the MI matrices are {n_rf}x{n_rf} but the layout has {layout.n_rf} RFs.")
    if q is None:
        qs = list(range(min(n_q, 8)))
    else:
        qs = [int(v) for v in np.atleast_1d(np.asarray(q))]
    if not qs:
        raise ValueError("q selects no saccade.")
    bad = [v for v in qs if not 0 <= v < n_q]
    if bad:
        raise ValueError(f"saccade indices {bad} are out of range 0..{n_q - 1}.")
    grid = layout.grid if layout is not None else _infer_grid(n_rf)
    every = grid if grid else 8

    n_cols = min(len(qs), max(1, int(max_columns)))
    n_pairs = math.ceil(len(qs) / n_cols)
    panel = 1.75
    fig = Figure(figsize=(n_cols * panel + 1.2, n_pairs * 2 * (panel + 0.2) + 0.4), dpi=DPI, layout="constrained")
    axes = fig.subplots(2 * n_pairs, n_cols, squeeze=False)
    im = None
    for k in range(n_pairs * n_cols):
        pair, c = divmod(k, n_cols)
        for e, data in enumerate((sq, no)):
            ax = axes[2 * pair + e, c]
            if k >= len(qs):
                ax.set_axis_off()
                continue
            qq = qs[k]
            im = ax.imshow(data[qq], cmap=_MI_CMAP, vmin=0.0, vmax=1.0, interpolation="nearest")
            ax.set_title(f"{labels[e]}, {_motor_label(qq)}", fontsize=7, pad=2)
            _mi_ticks(ax, n_rf, every, left=c == 0, bottom=e == 1, fontsize=5.5)
            if c == 0:
                ax.set_ylabel(labels[e], fontsize=8)
    cb = fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.7, aspect=40, pad=0.01)
    cb.set_label(r"$I(S^a; S^b\,|\,m_q)$", fontsize=8)
    cb.ax.tick_params(labelsize=7)
    fig.suptitle(f"normalised MI: {labels[0]} vs {labels[1]} (rows a, columns b, RF numbers 1-based)", fontsize=9)
    return _save(fig, path)


# --------------------------------------------------------------------------- sweeps
def _numeric(v) -> float | None:
    if isinstance(v, bool | np.bool_):
        return float(v)
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def plot_sweep(
    table_rows: Iterable[Mapping],
    path: str | os.PathLike,
    *,
    x: str,
    series: str | Sequence[str],
    group: str | None = None,
    title: str | None = None,
    ylabel: str | None = None,
    logx: bool | None = None,
    n_cols: int | None = None,
) -> Path:
    """Metrics of a sweep against one swept key: one line per metric, one subplot per group.

    Rows whose ``x`` or metric is missing or not a finite number are skipped for that
    metric. Rows that share an ``x`` (repeated seeds, or keys that vary but are not
    ``group``) are all drawn as faint points and joined at their mean. Numeric ``x`` is
    sorted and joined by lines; any other ``x`` is categorical, in order of first
    appearance, drawn as markers only.

    Args:
      table_rows: dicts, e.g. one per run, with ``x``, the ``series`` keys and ``group``.
      path: PNG file to write.
      x: key on the horizontal axis.
      series: key or keys to plot against ``x``.
      group: optional key; one subplot per distinct value (rows without it go to "None").
      title: figure title.
      ylabel: vertical-axis label (default: the series name when there is one).
      logx: log-scale x (default: numeric positive ``x`` spanning at least a factor 50).
      n_cols: subplots per row (default: one row up to 3 groups, else a near-square grid).

    Returns:
      ``path`` as a :class:`~pathlib.Path`.

    Raises:
      ValueError: if there are no rows, or no row has ``x`` and one of ``series``.
    """
    rows = [dict(r) for r in table_rows]
    names = [series] if isinstance(series, str) else list(series)
    if not rows:
        raise ValueError("plot_sweep needs at least one row.")
    if not names:
        raise ValueError("plot_sweep needs at least one series key.")
    if not any(x in r for r in rows):
        raise ValueError(f"no row has the x key {x!r}; keys seen: {sorted({k for r in rows for k in r})}.")

    xs_all = [r[x] for r in rows if x in r and r[x] is not None]
    numeric_x = all(_numeric(v) is not None for v in xs_all)
    if numeric_x:
        def xpos(v):
            return _numeric(v)
        categories = None
    else:
        categories = list(dict.fromkeys(str(v) for v in xs_all))

        def xpos(v):
            return float(categories.index(str(v)))

    groups = list(dict.fromkeys(str(r.get(group)) for r in rows)) if group else [None]
    data: dict = {}
    for r in rows:
        if x not in r or r[x] is None:
            continue
        gk = str(r.get(group)) if group else None
        for name in names:
            y = _numeric(r.get(name))
            if y is not None:
                data.setdefault((gk, name), []).append((xpos(r[x]), y))
    if not data:
        raise ValueError(f"no row has both {x!r} and a numeric value for any of {names}.")
    if logx is None:
        pos = [p for pts in data.values() for p, _ in pts]
        logx = bool(numeric_x and min(pos) > 0 and max(pos) / min(pos) >= 50)

    n = len(groups)
    if n_cols is not None:
        n_cols = max(1, min(int(n_cols), n))
        n_rows = -(-n // n_cols)
    else:
        n_rows, n_cols = (1, n) if n <= 3 else _grid_shape(n)
    fig = Figure(figsize=(4.2 * n_cols, 3.2 * n_rows + (0.3 if title else 0)), dpi=DPI, layout="constrained")
    axes = fig.subplots(n_rows, n_cols, squeeze=False, sharey=True)
    colors = [f"C{k % 10}" for k in range(len(names))]
    for k, ax in enumerate(axes.ravel()):
        if k >= n:
            ax.set_axis_off()
            continue
        gk = groups[k]
        drawn = False
        for name, color in zip(names, colors, strict=True):
            pts = data.get((gk, name))
            if not pts:
                continue
            px, py = np.array(pts).T
            ux = np.unique(px)
            mean = np.array([py[px == u].mean() for u in ux])
            style = "-o" if categories is None else "o"  # no lines between unordered categories
            ax.plot(ux, mean, style, color=color, ms=4 if categories is None else 6, lw=1.5, label=name)
            if len(ux) < len(px):
                ax.scatter(px, py, s=10, color=color, alpha=0.35, lw=0)
            drawn = True
        if logx:
            ax.set_xscale("log")
        if categories is not None:
            ax.set_xticks(range(len(categories)), categories, rotation=30 if len(categories) > 4 else 0)
        ax.set_xlabel(x)
        if k % n_cols == 0:
            ax.set_ylabel(ylabel or (names[0] if len(names) == 1 else "value"))
        if group:
            ax.set_title(f"{group} = {gk}", fontsize=9)
        ax.grid(True, alpha=0.3)
        if drawn and (len(names) > 1 or k == 0):
            ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_seed_summary(
    summary: Sequence[Mapping],
    path: str | os.PathLike,
    *,
    group_keys: Sequence[str],
    metrics: str | Sequence[str],
    title: str | None = None,
    n_cols: int | None = None,
) -> Path:
    """Mean and interval over seeds per group, one panel per metric (rows of
    :func:`~sensorimotor_jax.aggregate.summarize_over_seeds`).

    The groups are on the horizontal axis, labelled by their ``group_keys`` values
    (``key=value``, one per line, and ``n=`` the group's ``n_seeds``); each is a point at
    ``<metric>_mean`` with an error bar from ``<metric>_ci_low`` to ``<metric>_ci_high``
    (a point only where the interval is NaN, nothing where the mean is).

    Args:
      summary: one dict per group.
      path: PNG file to write.
      group_keys: the keys that label a group (may be empty: the groups are then numbered).
      metrics: metric or metrics, one panel each.
      title: figure title.
      n_cols: panels per row (default: one row up to 3 metrics, else a near-square grid).

    Returns:
      ``path`` as a :class:`~pathlib.Path`.

    Raises:
      ValueError: if there is no group, no metric, or no group has a finite mean of any of ``metrics``.
    """
    groups = [dict(s) for s in summary]
    names = [metrics] if isinstance(metrics, str) else list(metrics)
    if not groups:
        raise ValueError("plot_seed_summary needs at least one group.")
    if not names:
        raise ValueError("plot_seed_summary needs at least one metric.")
    if not any(_numeric(g.get(f"{m}_mean")) is not None for g in groups for m in names):
        raise ValueError(f"no group has a finite mean of any of {names}; columns seen: "
                         f"{sorted({k for g in groups for k in g})}.")
    labels = ["\n".join([*(f"{k}={g.get(k)}" for k in group_keys), f"n={g.get('n_seeds')}"]) if group_keys
              else f"{i}\nn={g.get('n_seeds')}" for i, g in enumerate(groups)]
    n = len(names)
    if n_cols is not None:
        n_cols = max(1, min(int(n_cols), n))
        n_rows = -(-n // n_cols)
    else:
        n_rows, n_cols = (1, n) if n <= 3 else _grid_shape(n)
    width = max(4.2, 0.55 * len(groups) + 1.5)
    fig = Figure(figsize=(width * n_cols, 3.4 * n_rows + 0.25 * len(group_keys) + (0.3 if title else 0)), dpi=DPI,
                 layout="constrained")
    axes = fig.subplots(n_rows, n_cols, squeeze=False)
    xs = np.arange(len(groups), dtype=float)
    for k, ax in enumerate(axes.ravel()):
        if k >= n:
            ax.set_axis_off()
            continue
        name = names[k]
        mean, low, high = (np.array([_numeric(g.get(f"{name}_{stat}")) for g in groups], dtype=float)
                           for stat in ("mean", "ci_low", "ci_high"))
        has_ci = np.isfinite(low) & np.isfinite(high) & np.isfinite(mean)
        yerr = np.clip(np.where(has_ci, [mean - low, high - mean], 0.0), 0.0, None)  # a bootstrap may miss the mean
        ax.errorbar(xs[has_ci], mean[has_ci], yerr=yerr[:, has_ci], fmt="o", color="C0", capsize=4, ms=5, lw=1.2)
        alone = np.isfinite(mean) & ~has_ci
        if alone.any():
            ax.plot(xs[alone], mean[alone], "o", color="C0", mfc="none", ms=5)
        ax.set_xticks(xs, labels, fontsize=7, rotation=30 if len(groups) > 4 else 0)
        ax.set_xlim(-0.5, len(groups) - 0.5)
        ax.set_title(name, fontsize=9)
        ax.grid(True, axis="y", alpha=0.3)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_visual_field_maps(result, path: str | os.PathLike) -> Path:
    """Both maps of the visual field drawn over the true layout, after the best similarity transform.

    Args:
      result: a :class:`~sensorimotor_jax.pipeline.RunResult` whose ``grounding`` holds
        ``structure_map`` and ``continuity_map``.
      path: PNG file to write.

    Returns:
      ``path`` as a :class:`~pathlib.Path`.
    """
    from sensorimotor_jax.map_scores import procrustes_align, procrustes_disparity

    layout = result.config.layout
    true = np.asarray(layout.rf_rowcol, np.float64)[:, ::-1] * [1.0, -1.0]  # (x, y) on screen, row 0 on top
    maps = (("structure", "from the sensor's structure"), ("continuity", "from the environment's continuity"))
    fig = Figure(figsize=(9.0, 4.4), dpi=120, layout="constrained")
    axes = fig.subplots(1, len(maps))
    for ax, (name, title) in zip(axes, maps):
        positions = np.asarray(result.grounding[f"{name}_map"].positions, np.float64)
        ref, fitted = procrustes_align(true, positions)
        ax.scatter(ref[:, 0], ref[:, 1], s=60, facecolors="none", edgecolors="0.6", label="true RF centres")
        for r, f in zip(ref, fitted):
            ax.plot([r[0], f[0]], [r[1], f[1]], color="tab:red", lw=0.8)
        ax.scatter(fitted[:, 0], fitted[:, 1], s=12, color="tab:blue", label="map")
        fovea = layout.fovea
        ax.scatter(*fitted[fovea], s=40, marker="*", color="tab:orange", label="fovea", zorder=3)
        ax.set_title(f"{title}\nProcrustes disparity {procrustes_disparity(true, positions):.2g}", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0].legend(loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=3, fontsize=7, frameon=False)
    return _save(fig, path)
