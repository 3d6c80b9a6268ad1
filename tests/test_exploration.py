"""Exploration: the state map is the per-view encoding, looked up."""

import jax.numpy as jnp
import numpy as np
import pytest

from sensorimotor_jax import RetinaLayout
from sensorimotor_jax.exploration import quantise, state_map, use_state_map
from sensorimotor_jax.sensor import init_sensor, readout_tables, sense

LAYOUT = RetinaLayout(grid=5, rf_size=6, decimation=(1, 2, 3), n_states=(8, 6, 4))


@pytest.fixture
def setup(key, rng):
    layout = LAYOUT
    readout = readout_tables(init_sensor(key, layout), layout)
    envs = jnp.asarray(rng.integers(0, 256, (2, 45, 53)), jnp.uint8)
    centroids = tuple(
        jnp.asarray(rng.uniform(0, 255, (len(layout.rfs_of_layer[l]), layout.n_states[l], layout.layer_dim(l))),
                    jnp.float32)
        for l in range(layout.n_layers)
    )
    return layout, readout, envs, centroids


@pytest.mark.parametrize("block", [1000, 97, 7])
def test_state_map_equals_nearest_prototype_of_each_view(setup, block):
    layout, readout, envs, centroids = setup
    smap = np.asarray(state_map(envs, jnp.int32(1), readout, centroids, layout=layout, block=block))
    assert smap.shape == (45 - 30 + 1, 53 - 30 + 1, layout.n_rf)
    # Independent reference: NumPy nearest prototype (float64) of every view, every RF.
    r, c = np.meshgrid(np.arange(smap.shape[0]), np.arange(smap.shape[1]), indexing="ij")
    pos = np.stack([r.ravel(), c.ravel()], 1)
    sensed = sense(readout, envs, jnp.ones(len(pos), jnp.int32), jnp.asarray(pos, jnp.int32))
    expected = np.empty((len(pos), layout.n_rf), np.int64)
    for layer, (x, cen) in enumerate(zip(sensed, centroids)):
        x, cen = np.asarray(x, np.float64), np.asarray(cen, np.float64)
        d2 = ((x[:, :, None, :] - cen[:, None, :, :]) ** 2).sum(-1)  # (A_l, T, k)
        expected[:, layout.rfs_of_layer[layer]] = d2.argmin(-1).T
    agree = smap.reshape(-1, layout.n_rf) == expected
    assert agree.mean() > 0.999  # float32 vs float64 may differ on near-ties only
    # And exactly what the per-view path (same float32 program) gives.
    np.testing.assert_array_equal(smap.reshape(-1, layout.n_rf), np.asarray(quantise(sensed, centroids, layout)))


def test_use_state_map_when_it_needs_fewer_views():
    positions = (128 - LAYOUT.size_px + 1) ** 2
    assert use_state_map(-(-positions // 2), 128, LAYOUT)
    assert not use_state_map(positions // 2 - 1, 128, LAYOUT)
