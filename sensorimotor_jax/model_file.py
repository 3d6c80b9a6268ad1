"""The learned model on disk: one ``.npz`` file, no pickle, with a format version.

Keys: ``format_version``, ``grid``, ``rf_size``, ``decimation``, ``n_states`` (per
layer), ``rf_n_states`` (per RF), ``saccades`` (Q, 2), ``counts`` (Q, S, S) int64,
``mutual_information`` (Q, A, A) float32, ``prototypes_<l>`` (A_l, N_l, d_l) per layer,
``alpha``, ``beta`` (R, R) and ``perm_<l>`` (A_l, d_l) for the sensor.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from sensorimotor_jax.retina import RetinaLayout
from sensorimotor_jax.sensor import Sensor

__all__ = ["FORMAT_VERSION", "Model", "save_model", "load_model", "ModelFileError"]

FORMAT_VERSION = 1


class ModelFileError(ValueError):
    """A model file that is missing, truncated, corrupt or of another format version."""


class Model(NamedTuple):
    """A learned model, as saved: layout, saccades, sensor, prototypes, counts and MI."""

    layout: RetinaLayout
    saccades: np.ndarray
    sensor: Sensor
    prototypes: tuple[np.ndarray, ...]
    counts: np.ndarray
    mutual_information: np.ndarray


def save_model(path: str | os.PathLike, model: Model) -> Path:
    """Write ``model`` to ``path`` (atomically: a temporary file, fsync, rename).

    Returns:
      The path written.
    """
    path = Path(path)
    lay = model.layout
    arrays = {
        "format_version": np.int64(FORMAT_VERSION),
        "grid": np.int64(lay.grid),
        "rf_size": np.int64(lay.rf_size),
        "decimation": np.asarray(lay.decimation, np.int64),
        "n_states": np.asarray(lay.n_states, np.int64),
        "rf_n_states": np.asarray(lay.rf_n_states, np.int64),
        "saccades": np.asarray(model.saccades, np.int32),
        "counts": np.asarray(model.counts, np.int64),
        "mutual_information": np.asarray(model.mutual_information, np.float32),
        "alpha": np.asarray(model.sensor.alpha, np.float32),
        "beta": np.asarray(model.sensor.beta, np.float32),
    }
    for layer, (proto, perm) in enumerate(zip(model.prototypes, model.sensor.perm)):
        arrays[f"prototypes_{layer}"] = np.asarray(proto, np.float32)
        arrays[f"perm_{layer}"] = np.asarray(perm, np.int32)
    return atomic_savez(path, arrays)


def atomic_savez(path: Path, arrays: dict) -> Path:
    """``np.savez`` to a temporary file beside ``path``, fsync it, then rename over ``path``."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    try:
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass
    return path


def _read_npz(path: Path) -> dict:
    if not path.exists():
        raise ModelFileError(f"{path}: no such file.")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        raise ModelFileError(f"{path}: not a readable model file (truncated or corrupt?): {e}") from None


def load_model(path: str | os.PathLike) -> Model:
    """Read and validate a file written by :func:`save_model`.

    Raises:
      ModelFileError: for a missing, truncated or corrupt file, another format version,
        or arrays whose shapes do not match the layout.
    """
    path = Path(path)
    z = _read_npz(path)
    version = int(z.get("format_version", -1))
    if version != FORMAT_VERSION:
        raise ModelFileError(f"{path}: format version {version}, but this library reads version {FORMAT_VERSION}.")
    try:
        layout = RetinaLayout(int(z["grid"]), int(z["rf_size"]), tuple(z["decimation"]), tuple(z["n_states"]))
        if tuple(int(n) for n in z["rf_n_states"]) != layout.rf_n_states:
            raise ModelFileError(f"{path}: rf_n_states does not match the layout's per-layer n_states.")
        q = z["saccades"].shape[0]
        s, a = layout.total_states, layout.n_rf
        expect = {
            "saccades": (q, 2),
            "counts": (q, s, s),
            "mutual_information": (q, a, a),
            "alpha": (layout.size_px,) * 2,
            "beta": (layout.size_px,) * 2,
        }
        for layer in range(layout.n_layers):
            n_rf = len(layout.rfs_of_layer[layer])
            expect[f"prototypes_{layer}"] = (n_rf, layout.n_states[layer], layout.layer_dim(layer))
            expect[f"perm_{layer}"] = (n_rf, layout.layer_dim(layer))
        for name, shape in expect.items():
            if name not in z:
                raise ModelFileError(f"{path}: missing array {name!r}.")
            if z[name].shape != shape:
                raise ModelFileError(f"{path}: {name} has shape {z[name].shape}, expected {shape} for this layout.")
    except KeyError as e:
        raise ModelFileError(f"{path}: missing array {e}.") from None
    except ValueError as e:
        if isinstance(e, ModelFileError):
            raise
        raise ModelFileError(f"{path}: invalid layout: {e}") from None
    perms = tuple(jnp.asarray(z[f"perm_{l}"]) for l in range(layout.n_layers))
    sensor = Sensor(jnp.asarray(z["alpha"]), jnp.asarray(z["beta"]), perms)
    prototypes = tuple(z[f"prototypes_{l}"] for l in range(layout.n_layers))
    return Model(layout, z["saccades"], sensor, prototypes, z["counts"], z["mutual_information"])
