"""Retina layout, saccade sets and coupled targets, against the paper's numbers and plain loops."""

import numpy as np
import pytest

from sensorimotor_jax.retina import RetinaLayout, coupled_targets, layout_from_lists, saccade_set

PAPER = RetinaLayout()


def chebyshev_ring(grid):
    c = grid // 2
    return [max(abs(a // grid - c), abs(a % grid - c)) for a in range(grid * grid)]


# --------------------------------------------------------------------- the paper's layout
def test_paper_layout_sizes():
    assert PAPER.grid == 7 and PAPER.rf_size == 12
    assert PAPER.n_rf == 49
    assert PAPER.fovea == 24
    assert PAPER.size_px == 84
    assert PAPER.n_layers == 4
    assert [len(r) for r in PAPER.rfs_of_layer] == [1, 8, 16, 24]
    assert [PAPER.layer_dim(l) for l in range(4)] == [144, 36, 16, 4]
    assert PAPER.total_states == 860
    assert sum(PAPER.rf_n_states) == 860
    assert PAPER.rfs_of_layer[0].tolist() == [24]
    assert PAPER.rfs_of_layer[1].tolist() == [16, 17, 18, 23, 25, 30, 31, 32]


def test_layers_are_chebyshev_rings():
    ring = chebyshev_ring(7)
    assert PAPER.layer_of_rf.tolist() == ring
    for layer, rfs in enumerate(PAPER.rfs_of_layer):
        assert rfs.tolist() == [a for a in range(49) if ring[a] == layer]
    assert PAPER.rf_n_states == tuple([60, 30, 20, 10][r] for r in ring)
    assert PAPER.rf_dims == tuple([144, 36, 16, 4][r] for r in ring)
    assert PAPER.rf_rowcol[24].tolist() == [3, 3]
    assert PAPER.rf_rowcol[23].tolist() == [3, 2]
    assert PAPER.rf_rowcol[8].tolist() == [1, 1]


def test_state_offsets():
    expected, acc = [], 0
    for a in range(49):
        expected.append(acc)
        acc += [60, 30, 20, 10][chebyshev_ring(7)[a]]
    assert PAPER.state_offsets.tolist() == expected
    assert PAPER.state_offsets[0] == 0
    assert PAPER.state_offsets[1] == 10  # RF 0 is in layer 3
    assert PAPER.state_offsets[-1] == 860 - 10
    assert PAPER.state_offsets[25] - PAPER.state_offsets[24] == 60


def test_paper_number():
    assert RetinaLayout.paper_number(24) == 25
    assert PAPER.paper_number(0) == 1
    assert PAPER.paper_number(16) == 17
    assert PAPER.paper_number(np.int64(48)) == 49


def test_sample_pixels():
    px = PAPER.sample_pixels(3)  # k = 6 keeps 2x2 pixels per RF
    assert px.shape == (24, 4, 2)
    rf0 = PAPER.rfs_of_layer[3][0]
    assert rf0 == 0
    assert px[0].tolist() == [[0, 0], [0, 6], [6, 0], [6, 6]]
    fovea = PAPER.sample_pixels(0)
    assert fovea.shape == (1, 144, 2)
    assert fovea[0, 0].tolist() == [36, 36] and fovea[0, -1].tolist() == [47, 47]


def test_layout_is_hashable_and_equal_from_lists():
    other = layout_from_lists(7, 12, [1, 2, 3, 6], [60, 30, 20, 10])
    assert other == PAPER
    assert hash(other) == hash(PAPER)
    assert RetinaLayout(decimation=[1, 2, 3, 6]) == PAPER


def test_other_grids():
    small = RetinaLayout(grid=5, rf_size=6, decimation=(1, 2, 3), n_states=(8, 6, 4))
    assert small.n_rf == 25 and small.fovea == 12
    assert [len(r) for r in small.rfs_of_layer] == [1, 8, 16]
    assert small.total_states == 8 + 8 * 6 + 16 * 4
    one = RetinaLayout(grid=1, rf_size=4, decimation=(2,), n_states=(3,))
    assert one.n_rf == 1 and one.fovea == 0 and one.layer_dim(0) == 4


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(grid=6, decimation=(1, 2, 3), n_states=(4, 3, 2)), "odd"),
        (dict(grid=0, decimation=(), n_states=()), "odd"),
        (dict(grid=7.0), "odd"),
        (dict(rf_size=0), "rf_size"),
        (dict(decimation=(1, 2, 3)), "decimation needs one value per layer"),
        (dict(decimation=(1, 2, 3, 6, 12)), "decimation needs one value per layer"),
        (dict(n_states=(60, 30, 20)), "n_states needs one value per layer"),
        (dict(decimation=(1, 5, 3, 6)), r"decimation\[1\] = 5 must divide"),
        (dict(decimation=(1, 2, 3, 24)), r"decimation\[3\] = 24"),
        (dict(decimation=(0, 2, 3, 6)), r"decimation\[0\] = 0"),
        (dict(n_states=(60, 0, 20, 10)), r"n_states\[1\] = 0"),
        (dict(n_states=(60, 30, 20, -1)), r"n_states\[3\] = -1"),
    ],
)
def test_impossible_layouts_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RetinaLayout(**kwargs)


# --------------------------------------------------------------------- saccades
def test_layer1_saccades():
    sac = saccade_set(PAPER, "layer1")
    assert sac.shape == (8, 2)
    assert {tuple(d) for d in sac.tolist()} == {(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)} - {(0, 0)}
    assert saccade_set(PAPER).tolist() == sac.tolist()  # layer1 is the default
    targets = coupled_targets(PAPER, sac)
    assert targets[0, 24] == 23  # m_1 moves the fovea's content to its left neighbour
    assert targets[3, 16] == 24  # m_4 moves RF 17 (paper numbering) into the fovea
    # Each RF of layer 1 is brought into the fovea by exactly one saccade.
    into_fovea = targets == PAPER.fovea
    assert into_fovea.sum(axis=0)[PAPER.rfs_of_layer[1]].tolist() == [1] * 8
    assert into_fovea.sum() == 8
    # And the fovea goes to each RF of layer 1 once.
    assert sorted(targets[:, PAPER.fovea].tolist()) == PAPER.rfs_of_layer[1].tolist()


def test_layer1_saccades_counter_clockwise_on_screen():
    """Starting with "content moves left", each next direction turns counter-clockwise on screen."""
    sac = saccade_set(PAPER, "layer1").astype(float)
    # On screen (x right, y up) a content move (dr, dc) is the vector (dc, -dr).
    angles = np.arctan2(-sac[:, 0], sac[:, 1])
    turn = np.mod(np.diff(angles), 2 * np.pi)
    np.testing.assert_allclose(turn, np.pi / 4)
    assert sac[0].tolist() == [0, -1]


@pytest.mark.parametrize("grid, q", [(3, 8), (5, 24), (7, 48)])
def test_all_saccades(grid, q):
    layout = RetinaLayout(grid=grid, rf_size=2, decimation=(1,) * ((grid + 1) // 2), n_states=(2,) * ((grid + 1) // 2))
    sac = saccade_set(layout, "all")
    assert sac.shape == (q, 2)
    assert len({tuple(d) for d in sac.tolist()}) == q
    assert np.abs(sac).max() == grid // 2
    ring = np.abs(sac).max(axis=1)
    assert np.all(np.diff(ring) >= 0)  # ordered by ring
    assert saccade_set(layout, "all")[:8].tolist() == saccade_set(layout, "layer1").tolist()
    targets = coupled_targets(layout, sac)
    into_fovea = (targets == layout.fovea).sum(axis=0)
    others = np.arange(layout.n_rf) != layout.fovea
    assert into_fovea[others].tolist() == [1] * (layout.n_rf - 1)
    assert into_fovea[layout.fovea] == 0


def test_bad_saccade_set_raises():
    with pytest.raises(ValueError, match="saccades must be one of"):
        saccade_set(PAPER, "layer2")
    with pytest.raises(ValueError, match="grid >= 3"):
        saccade_set(RetinaLayout(grid=1, rf_size=4, decimation=(1,), n_states=(2,)))


@pytest.mark.parametrize("grid, kind", [(7, "layer1"), (7, "all"), (5, "all"), (9, "layer1")])
def test_coupled_targets_against_loop(grid, kind):
    n_layers = (grid + 1) // 2
    layout = RetinaLayout(grid=grid, rf_size=1, decimation=(1,) * n_layers, n_states=(1,) * n_layers)
    sac = saccade_set(layout, kind)
    targets = coupled_targets(layout, sac)
    assert targets.shape == (len(sac), grid * grid)
    for q, (dr, dc) in enumerate(sac.tolist()):
        for a in range(grid * grid):
            r, c = divmod(a, grid)
            r2, c2 = r + dr, c + dc
            expected = r2 * grid + c2 if (0 <= r2 < grid and 0 <= c2 < grid) else -1
            assert targets[q, a] == expected, (q, a)
    # Content that stays inside lands on distinct RFs: a saccade is a partial permutation.
    for row in targets:
        inside = row[row >= 0]
        assert len(set(inside.tolist())) == len(inside)
