"""The sensor (affine pixel maps, per-RF scrambling) against an independent NumPy encoder."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sensorimotor_jax.retina import RetinaLayout
from sensorimotor_jax.sensor import Sensor, decode_vector
from sensorimotor_jax.sensor import init_sensor as _init_sensor
from sensorimotor_jax.sensor import readout_tables as _readout_tables
from sensorimotor_jax.sensor import sense as _sense
from sensorimotor_jax.sensor import sense_views as _sense_views

SMALL = RetinaLayout(grid=5, rf_size=6, decimation=(1, 2, 3), n_states=(8, 6, 4))
PAPER = RetinaLayout()
LAYOUTS = [pytest.param(SMALL, id="5x5"), pytest.param(PAPER, id="paper")]

# Eager JAX compiles each primitive per shape (seconds on this CPU); one jit per layout is cheaper.
# (test_sense_matches_views_and_numpy also runs sense and sense_views eagerly.)
init_sensor = jax.jit(_init_sensor, static_argnames="layout")
readout_tables = jax.jit(_readout_tables, static_argnames="layout")
sense_views = jax.jit(_sense_views)


def np_encode(sensor, layout, views):
    """Per layer, (A_l, T, d_l): crop each RF, decimate, scramble, then apply the pixel's affine map."""
    alpha, beta = np.asarray(sensor.alpha, np.float64), np.asarray(sensor.beta, np.float64)
    views = np.asarray(views, np.float64)
    out = []
    for layer, rfs in enumerate(layout.rfs_of_layer):
        k = layout.decimation[layer]
        perm = np.asarray(sensor.perm[layer])
        per_rf = []
        for i, a in enumerate(rfs):
            r0, c0 = (a // layout.grid) * layout.rf_size, (a % layout.grid) * layout.rf_size
            sl = (slice(r0, r0 + layout.rf_size, k), slice(c0, c0 + layout.rf_size, k))
            pixels = views[:, sl[0], sl[1]].reshape(len(views), -1)  # raster order
            g_alpha, g_beta = alpha[sl].ravel(), beta[sl].ravel()
            encoded = g_alpha[None, :] * pixels + g_beta[None, :]
            per_rf.append(encoded[:, perm[i]])  # entry j is raster pixel perm[j]
        out.append(np.stack(per_rf))
    return out


def crop(envs, env_index, position, size):
    return np.stack([envs[e, r : r + size, c : c + size] for e, (r, c) in zip(env_index, position, strict=True)])


def random_scene(rng, layout, n_env=3, side=None, t=20):
    side = side or layout.size_px + 40
    envs = rng.integers(0, 256, size=(n_env, side, side)).astype(np.uint8)
    env_index = rng.integers(0, n_env, size=t).astype(np.int32)
    position = rng.integers(0, side - layout.size_px + 1, size=(t, 2)).astype(np.int32)
    position[0] = 0
    position[1] = side - layout.size_px  # the far corner
    return envs, env_index, position


# --------------------------------------------------------------------- parameters
@pytest.mark.parametrize("layout", LAYOUTS)
def test_affine_maps_stay_in_range(layout, key):
    sensor = init_sensor(key, layout)
    alpha, beta = np.asarray(sensor.alpha, np.float64), np.asarray(sensor.beta, np.float64)
    r = layout.size_px
    assert alpha.shape == beta.shape == (r, r)
    assert np.all((beta >= 0) & (beta <= 255))
    eps = 1e-4
    assert np.all(alpha >= -beta / 255 - eps) and np.all(alpha <= 1 - beta / 255 + eps)
    for x in (0.0, 255.0):
        g = alpha * x + beta
        assert np.all((g >= -1e-3) & (g <= 255 + 1e-3))
    # The distribution is the intended one: u = alpha + beta/255 ~ U[0, 1], and alpha < 0 occurs.
    u = alpha + beta / 255
    assert abs(u.mean() - 0.5) < 0.05 and abs(beta.mean() - 127.5) < 12
    assert (alpha < 0).mean() > 0.2
    assert len(np.unique(alpha)) > 0.99 * alpha.size  # per pixel, not shared


@pytest.mark.parametrize("layout", LAYOUTS)
def test_perms_are_permutations(layout, key):
    sensor = init_sensor(key, layout)
    assert len(sensor.perm) == layout.n_layers
    for layer, perm in enumerate(sensor.perm):
        perm = np.asarray(perm)
        d = layout.layer_dim(layer)
        assert perm.shape == (len(layout.rfs_of_layer[layer]), d)
        assert perm.dtype == np.int32
        for row in perm:
            assert sorted(row.tolist()) == list(range(d))
        if perm.shape[0] > 1 and d > 4:
            assert len({tuple(row) for row in perm.tolist()}) == perm.shape[0]  # each RF its own order


def test_sensor_depends_on_key(key):
    a, b = init_sensor(key, SMALL), init_sensor(jax.random.fold_in(key, 1), SMALL)
    assert not np.allclose(a.alpha, b.alpha)
    assert not all(np.array_equal(p, q) for p, q in zip(a.perm, b.perm, strict=True))
    c = init_sensor(key, SMALL)
    np.testing.assert_array_equal(a.alpha, c.alpha)


# --------------------------------------------------------------------- encoding
@pytest.mark.parametrize("layout", LAYOUTS)
def test_sense_matches_views_and_numpy(layout, key, rng):
    sensor = init_sensor(key, layout)
    readout = readout_tables(sensor, layout)
    envs, env_index, position = random_scene(rng, layout)
    got = _sense(readout, jnp.asarray(envs), jnp.asarray(env_index), jnp.asarray(position))  # eager
    views = crop(envs, env_index, position, layout.size_px)
    from_views = _sense_views(readout, jnp.asarray(views))  # eager
    expected = np_encode(sensor, layout, views)
    assert len(got) == len(from_views) == layout.n_layers
    for layer in range(layout.n_layers):
        shape = (len(layout.rfs_of_layer[layer]), len(env_index), layout.layer_dim(layer))
        assert got[layer].shape == from_views[layer].shape == shape
        assert got[layer].dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(got[layer]), np.asarray(from_views[layer]), rtol=1e-6, atol=1e-4)
        np.testing.assert_allclose(np.asarray(got[layer]), expected[layer], rtol=1e-5, atol=1e-3)


def test_sense_under_jit(key, rng):
    sensor = init_sensor(key, SMALL)
    readout = readout_tables(sensor, SMALL)
    envs, env_index, position = random_scene(rng, SMALL, t=7)
    got = jax.jit(_sense)(readout, jnp.asarray(envs), jnp.asarray(env_index), jnp.asarray(position))
    expected = np_encode(sensor, SMALL, crop(envs, env_index, position, SMALL.size_px))
    for g, e in zip(got, expected, strict=True):
        np.testing.assert_allclose(np.asarray(g), e, rtol=1e-5, atol=1e-3)


def test_readout_tables_point_at_scrambled_pixels(key):
    """Entry j of RF a's vector reads raster pixel perm[a, j] of that RF's decimated patch."""
    sensor = init_sensor(key, SMALL)
    readout = readout_tables(sensor, SMALL)
    for layer, rfs in enumerate(SMALL.rfs_of_layer):
        k = SMALL.decimation[layer]
        side = SMALL.rf_size // k
        for i, a in enumerate(rfs):
            r0, c0 = (a // SMALL.grid) * SMALL.rf_size, (a % SMALL.grid) * SMALL.rf_size
            p = np.asarray(sensor.perm[layer][i])
            np.testing.assert_array_equal(np.asarray(readout.rows[layer][i]), r0 + (p // side) * k)
            np.testing.assert_array_equal(np.asarray(readout.cols[layer][i]), c0 + (p % side) * k)
            rows, cols = r0 + (p // side) * k, c0 + (p % side) * k
            np.testing.assert_array_equal(np.asarray(readout.alpha[layer][i]), np.asarray(sensor.alpha)[rows, cols])
            np.testing.assert_array_equal(np.asarray(readout.beta[layer][i]), np.asarray(sensor.beta)[rows, cols])


def test_uniform_view_gives_affine_offsets(key):
    """A black view encodes to beta; a white one to 255 alpha + beta (all inside [0, 255])."""
    sensor = init_sensor(key, SMALL)
    readout = readout_tables(sensor, SMALL)
    r = SMALL.size_px
    views = jnp.stack([jnp.zeros((r, r)), jnp.full((r, r), 255.0)])
    for layer, v in enumerate(sense_views(readout, views)):
        v = np.asarray(v)
        np.testing.assert_allclose(v[:, 0], np.asarray(readout.beta[layer]), atol=1e-5)
        np.testing.assert_allclose(v[:, 1], 255 * np.asarray(readout.alpha[layer]) + readout.beta[layer], atol=1e-3)
        assert v.min() >= -1e-3 and v.max() <= 255 + 1e-3


# --------------------------------------------------------------------- decoding
def _encode_rf(sensor, layout, rf, patch):
    """NumPy encoding of one RF from its (rf_size, rf_size) ground-truth patch."""
    view = np.zeros((layout.size_px, layout.size_px))
    r0, c0 = (rf // layout.grid) * layout.rf_size, (rf % layout.grid) * layout.rf_size
    view[r0 : r0 + layout.rf_size, c0 : c0 + layout.rf_size] = patch
    layer = int(layout.layer_of_rf[rf])
    i = int(np.flatnonzero(layout.rfs_of_layer[layer] == rf)[0])
    alpha = np.asarray(sensor.alpha, np.float64)[r0 : r0 + layout.rf_size, c0 : c0 + layout.rf_size]
    return np_encode(sensor, layout, view[None])[layer][i, 0], alpha


@pytest.mark.parametrize("layout", LAYOUTS)
def test_decode_vector_inverts_fovea(layout, key, rng):
    sensor = init_sensor(key, layout)
    rf = layout.fovea
    patch = rng.integers(0, 256, size=(layout.rf_size, layout.rf_size)).astype(np.float64)
    vector, alpha = _encode_rf(sensor, layout, rf, patch)
    decoded = decode_vector(sensor, layout, rf, vector.astype(np.float32))
    assert decoded.shape == (layout.rf_size, layout.rf_size)
    assert decoded.min() >= 0 and decoded.max() <= 255
    ok = np.abs(alpha) >= 0.05
    assert ok.mean() > 0.8
    # float32 vectors: error up to ~1e-5 * 255 / 0.05
    np.testing.assert_allclose(decoded[ok], patch[ok], atol=0.05)


@pytest.mark.parametrize("rf", [0, 7, 12, 13, 24])
def test_decode_vector_upsamples_decimated_layers(rf, key, rng):
    layout = SMALL
    sensor = init_sensor(key, layout)
    layer = int(layout.layer_of_rf[rf])
    k = layout.decimation[layer]
    patch = rng.integers(0, 256, size=(layout.rf_size, layout.rf_size)).astype(np.float64)
    vector, alpha = _encode_rf(sensor, layout, rf, patch)
    assert vector.shape == (layout.layer_dim(layer),)
    decoded = decode_vector(sensor, layout, rf, vector)
    assert decoded.shape == (layout.rf_size, layout.rf_size)
    coarse = decoded[::k, ::k]
    # Each kept pixel fills its k x k block.
    np.testing.assert_array_equal(decoded, np.kron(coarse, np.ones((k, k))))
    ok = np.abs(alpha[::k, ::k]) >= 0.05
    np.testing.assert_allclose(coarse[ok], patch[::k, ::k][ok], atol=1e-6)
    assert decoded.min() >= 0 and decoded.max() <= 255


def test_decode_vector_clips_where_alpha_is_small(key):
    """With alpha near 0 the inverse is ill-posed; the result must stay finite and in [0, 255]."""
    layout = SMALL
    sensor = init_sensor(key, layout)
    alpha = np.asarray(sensor.alpha).copy()
    alpha[::2] = 0.0
    alpha[1::4] = 1e-6
    flat = Sensor(jnp.asarray(alpha), sensor.beta, sensor.perm)
    rng = np.random.default_rng(0)
    for rf in (layout.fovea, 0):
        d = layout.rf_dims[rf]
        decoded = decode_vector(flat, layout, rf, rng.uniform(0, 255, size=d))
        assert np.all(np.isfinite(decoded))
        assert decoded.min() >= 0 and decoded.max() <= 255


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda e, p: (e, p.at[3, 1].set(45)), r"position\[3\] = \(\d+, 45\) reads pixels outside the 70x70"),
        (lambda e, p: (e, p.at[2, 0].set(-1)), r"position\[2\] = \(-1, \d+\) reads pixels outside"),
        (lambda e, p: (e.at[4].set(3), p), r"env_index\[4\] = 3 is out of range: there are 3 environments"),
        (lambda e, p: (e, p[:, :1]), r"position must have shape \(T, 2\)"),
        (lambda e, p: (e, p.astype(jnp.float32)), "position must be an integer array"),
    ],
    ids=["col-past-edge", "negative-row", "env-index", "shape", "dtype"],
)
def test_sense_refuses_views_outside_the_environments(edit, match, key, rng):
    readout = readout_tables(init_sensor(key, SMALL), SMALL)
    envs, env_index, position = random_scene(rng, SMALL, t=7)  # 70 px side: the corner 40 is the last valid one
    e, p = edit(jnp.asarray(env_index), jnp.asarray(position))
    with pytest.raises(ValueError, match=match):
        _sense(readout, jnp.asarray(envs), e, p)
