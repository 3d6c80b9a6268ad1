"""The model file round-trips exactly and refuses bad files with a clear error."""

import numpy as np
import pytest

from sensorimotor_jax import RetinaLayout, init_sensor, saccade_set
from sensorimotor_jax.model_file import FORMAT_VERSION, Model, ModelFileError, load_model, save_model


@pytest.fixture
def model(key, rng):
    lay = RetinaLayout(grid=5, rf_size=6, decimation=(1, 2, 3), n_states=(8, 6, 4))
    sac = saccade_set(lay, "layer1")
    s = lay.total_states
    protos = tuple(
        rng.normal(size=(len(lay.rfs_of_layer[l]), lay.n_states[l], lay.layer_dim(l))).astype(np.float32)
        for l in range(lay.n_layers)
    )
    counts = rng.integers(0, 2**40, size=(len(sac), s, s), dtype=np.int64)
    mi = rng.random((len(sac), lay.n_rf, lay.n_rf)).astype(np.float32)
    return Model(lay, sac, init_sensor(key, lay), protos, counts, mi)


def test_round_trip_is_exact(model, tmp_path):
    path = save_model(tmp_path / "model.npz", model)
    back = load_model(path)
    assert back.layout == model.layout
    np.testing.assert_array_equal(back.counts, model.counts)
    assert back.counts.dtype == np.int64
    np.testing.assert_array_equal(back.mutual_information, model.mutual_information)
    np.testing.assert_array_equal(back.saccades, model.saccades)
    for a, b in zip(back.prototypes, model.prototypes):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.asarray(back.sensor.alpha), np.asarray(model.sensor.alpha))
    for a, b in zip(back.sensor.perm, model.sensor.perm):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with np.load(path, allow_pickle=False) as z:  # loads without pickle
        assert int(z["format_version"]) == FORMAT_VERSION


def test_truncated_file(model, tmp_path):
    path = save_model(tmp_path / "model.npz", model)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match="truncated or corrupt"):
        load_model(path)


def test_garbage_file(tmp_path):
    path = tmp_path / "model.npz"
    path.write_bytes(b"not a zip file at all")
    with pytest.raises(ModelFileError, match="truncated or corrupt"):
        load_model(path)


def test_missing_file(tmp_path):
    with pytest.raises(ModelFileError, match="no such file"):
        load_model(tmp_path / "nope.npz")


def test_other_format_version(model, tmp_path):
    path = save_model(tmp_path / "model.npz", model)
    with np.load(path) as z:
        arrays = dict(z)
    arrays["format_version"] = np.int64(FORMAT_VERSION + 1)
    np.savez(path, **arrays)
    with pytest.raises(ModelFileError, match="format version"):
        load_model(path)


def test_shapes_are_validated(model, tmp_path):
    path = save_model(tmp_path / "model.npz", model)
    with np.load(path) as z:
        arrays = dict(z)
    arrays["counts"] = arrays["counts"][:, :-1]
    np.savez(path, **arrays)
    with pytest.raises(ModelFileError, match="counts has shape"):
        load_model(path)
    arrays = dict(arrays, n_states=np.asarray([8, 6]))
    np.savez(path, **arrays)
    with pytest.raises(ModelFileError, match="invalid layout"):
        load_model(path)
