"""The sensor: per-pixel affine excitation and per-RF scrambling of the retina's pixels.

Each retina pixel has a fixed affine map g(x) = alpha * x + beta with
beta ~ U[0, 255] and alpha ~ U[-beta/255, 1 - beta/255], so g([0, 255]) stays inside
[0, 255]. Inside each RF the kept (decimated) pixels are put in a fixed random order
before they form the RF's sensory vector. Everything is grouped by layer, because the
RFs of one layer share their dimension d.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, PRNGKeyArray

from sensorimotor_jax._checks import check_array, check_key, is_integer, is_real
from sensorimotor_jax.retina import RetinaLayout

__all__ = [
    "Sensor",
    "Readout",
    "init_sensor",
    "readout_tables",
    "sense",
    "encode",
    "sense_views",
    "decode_vector",
]


class Sensor(NamedTuple):
    """Fixed sensor parameters.

    alpha, beta: (R, R) float32 per-pixel affine maps, R = retina side in pixels.
    perm: per layer, (A_l, d_l) int32; RF vector entry j is the RF's raster pixel perm[j].
    """

    alpha: Float[Array, "r r"]
    beta: Float[Array, "r r"]
    perm: tuple[Int[Array, "rf d"], ...]


class Readout(NamedTuple):
    """Per-layer tables that turn an image into sensory vectors; build once per run.

    rows, cols: per layer, (A_l, d_l) int32 retina coordinates, in vector order.
    alpha, beta: per layer, (A_l, d_l) float32 affine maps of those pixels.
    """

    rows: tuple[Int[Array, "rf d"], ...]
    cols: tuple[Int[Array, "rf d"], ...]
    alpha: tuple[Float[Array, "rf d"], ...]
    beta: tuple[Float[Array, "rf d"], ...]


def init_sensor(key: PRNGKeyArray, layout: RetinaLayout) -> Sensor:
    """Draw the affine maps and the per-RF pixel orders.

    Args:
      key: PRNG key.
      layout: the retina.

    Returns:
      A :class:`Sensor`.

    Raises:
      ValueError: for a ``key`` that is not one PRNG key.
    """
    check_key(key)
    k_beta, k_alpha, k_perm = jax.random.split(key, 3)
    r = layout.size_px
    beta = jax.random.uniform(k_beta, (r, r), minval=0.0, maxval=255.0)
    u = jax.random.uniform(k_alpha, (r, r))
    alpha = -beta / 255.0 + u  # U[-beta/255, 1 - beta/255]
    perms = []
    for layer, k in zip(range(layout.n_layers), jax.random.split(k_perm, layout.n_layers)):
        n_rf, d = len(layout.rfs_of_layer[layer]), layout.layer_dim(layer)
        keys = jax.random.split(k, n_rf)
        perms.append(jax.vmap(lambda kk, d=d: jax.random.permutation(kk, d))(keys).astype(jnp.int32))
    return Sensor(alpha, beta, tuple(perms))


def readout_tables(sensor: Sensor, layout: RetinaLayout) -> Readout:
    """Fold the sensor's scrambling and affine maps into per-layer gather tables.

    Args:
      sensor: the sensor.
      layout: the retina.

    Returns:
      A :class:`Readout`; ``rows[l][a, j]``, ``cols[l][a, j]`` is the retina pixel that
      feeds entry j of the vector of the a-th RF of layer l.

    Raises:
      ValueError: for maps that are not finite (R, R) float arrays, or orders that are not,
        per layer, an (A_l, d_l) integer array whose rows are permutations of 0..d_l - 1
        (values checked on concrete input only; a bad order would read other pixels).
    """
    r = layout.size_px
    for name in ("alpha", "beta"):
        check_array(f"sensor.{name}", getattr(sensor, name), (r, r))
    perms = sensor.perm
    if not isinstance(perms, tuple | list) or len(perms) != layout.n_layers:
        raise ValueError(f"sensor.perm must be a tuple of {layout.n_layers} per-layer pixel orders; got "
                         f"{len(perms) if isinstance(perms, tuple | list) else type(perms).__name__}.")
    for layer, perm in enumerate(sensor.perm):
        d = layout.layer_dim(layer)
        perm = check_array(f"sensor.perm[{layer}]", perm, (len(layout.rfs_of_layer[layer]), d), kinds="iu")
        if not isinstance(perm, jax.core.Tracer) and not (np.sort(np.asarray(perm), axis=1) == np.arange(d)).all():
            raise ValueError(f"sensor.perm[{layer}] must hold one permutation of 0..{d - 1} per RF of layer {layer}.")
    rows, cols, alpha, beta = [], [], [], []
    for layer in range(layout.n_layers):
        px = jnp.asarray(layout.sample_pixels(layer), jnp.int32)  # (A_l, d_l, 2)
        px = jnp.take_along_axis(px, sensor.perm[layer][..., None], axis=1)
        r, c = px[..., 0], px[..., 1]
        rows.append(r)
        cols.append(c)
        alpha.append(sensor.alpha[r, c])
        beta.append(sensor.beta[r, c])
    return Readout(tuple(rows), tuple(cols), tuple(alpha), tuple(beta))


def sense(
    readout: Readout,
    envs: Array,
    env_index: Int[Array, " t"],
    position: Int[Array, "t 2"],
) -> tuple[Float[Array, "rf t d"], ...]:
    """Sensory vectors of all RFs for retinas placed in environments, RF axis first.

    Only the pixels the retina samples are read from the environments.

    Args:
      readout: from :func:`readout_tables`.
      envs: (E, H, W) environments.
      env_index: (T,) int, which environment each view is in.
      position: (T, 2) int, the retina's top-left pixel (row, col) in that environment.

    Returns:
      Per layer, (A_l, T, d_l) float32 sensory vectors.

    Raises:
      ValueError: for wrong shapes or dtypes and, on concrete inputs, an environment
        index or a retina position outside the environments (the flat gather would
        otherwise read a neighbouring row or environment silently).
    """
    _check_views(readout, envs, env_index, position)
    _, h, w = envs.shape
    flat = envs.reshape(-1)
    base = env_index * (h * w) + position[:, 0] * w + position[:, 1]  # (T,)
    return encode(readout, tuple(flat[base[None, :, None] + (rows * w + cols)[:, None, :]] for rows, cols in
                                 zip(readout.rows, readout.cols)))


def encode(readout: Readout, pixels: tuple[Array, ...]) -> tuple[Float[Array, "rf t d"], ...]:
    """Sensory vectors from sampled pixels: each pixel's affine map.

    Args:
      readout: from :func:`readout_tables`.
      pixels: per layer, (A_l, T, d_l) pixel values in vector order (any real dtype).

    Returns:
      Per layer, (A_l, T, d_l) float32.
    """
    return tuple(a[:, None, :] * x.astype(jnp.float32) + b[:, None, :]
                 for x, a, b in zip(pixels, readout.alpha, readout.beta))


def _check_views(readout: Readout, envs, env_index, position) -> None:
    if getattr(envs, "ndim", None) != 3:
        raise ValueError(f"envs must have shape (E, H, W); got {getattr(envs, 'shape', type(envs).__name__)}.")
    if not isinstance(envs, jax.ShapeDtypeStruct):
        check_array("envs", envs, (None, None, None), kinds="iuf")
    for name, x, ndim in (("env_index", env_index, 1), ("position", position, 2)):
        if getattr(x, "ndim", None) != ndim or not jnp.issubdtype(x.dtype, jnp.integer):
            raise ValueError(f"{name} must be an integer array of shape {'(T,)' if ndim == 1 else '(T, 2)'}; "
                             f"got {getattr(x, 'dtype', type(x).__name__)} {getattr(x, 'shape', '')}.")
    if position.shape[1] != 2 or position.shape[0] != env_index.shape[0]:
        raise ValueError(f"position must have shape (T, 2) with T = len(env_index) = {env_index.shape[0]}; "
                         f"got {tuple(position.shape)}.")
    if any(isinstance(x, jax.core.Tracer) for x in (env_index, position, *readout.rows, *readout.cols)):
        return  # values unknown under tracing
    if position.shape[0] == 0:
        return
    n_env, h, w = envs.shape
    e = np.asarray(env_index)
    if e.min() < 0 or e.max() >= n_env:
        t = int(np.flatnonzero((e < 0) | (e >= n_env))[0])
        raise ValueError(f"env_index[{t}] = {int(e[t])} is out of range: there are {n_env} environments.")
    size_r = 1 + max(int(np.max(np.asarray(r))) for r in readout.rows)
    size_c = 1 + max(int(np.max(np.asarray(c))) for c in readout.cols)
    p = np.asarray(position)
    bad = (p[:, 0] < 0) | (p[:, 0] > h - size_r) | (p[:, 1] < 0) | (p[:, 1] > w - size_c)
    if bad.any():
        t = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"position[{t}] = ({int(p[t, 0])}, {int(p[t, 1])}) reads pixels outside the {h}x{w} environment: the "
            f"retina's sampled pixels span {size_r}x{size_c} px from its top-left pixel, which must lie in rows "
            f"0..{h - size_r} and columns 0..{w - size_c}."
        )


def sense_views(readout: Readout, views: Float[Array, "t r r"]) -> tuple[Float[Array, "rf t d"], ...]:
    """Sensory vectors of all RFs from whole retina images, RF axis first.

    Args:
      readout: from :func:`readout_tables`.
      views: (T, R, R) ground-truth retina images, values in [0, 255].

    Returns:
      Per layer, (A_l, T, d_l) float32 sensory vectors.

    Raises:
      ValueError: for views that are not a finite real (T, H, W) array covering the pixels
        the retina samples (values checked on concrete input only).
    """
    views = check_array("views", views, (None, None, None), kinds="iuf")
    if not any(isinstance(x, jax.core.Tracer) for x in (*readout.rows, *readout.cols)):
        size = (1 + max(int(np.max(np.asarray(r))) for r in readout.rows),
                1 + max(int(np.max(np.asarray(c))) for c in readout.cols))
        if views.shape[1] < size[0] or views.shape[2] < size[1]:
            raise ValueError(f"views must be (T, R, R) retina images; got {tuple(views.shape)}, smaller than the "
                             f"{size[0]}x{size[1]} px the retina samples.")
    views = jnp.asarray(views, jnp.float32)
    return encode(readout, tuple(jnp.moveaxis(views[:, rows, cols], 0, 1) for rows, cols in
                                 zip(readout.rows, readout.cols)))  # (A_l, T, d_l) each


def decode_vector(
    sensor: Sensor, layout: RetinaLayout, rf: int, vector: np.ndarray, *, min_abs_alpha: float = 0.05
) -> np.ndarray:
    """Invert an RF's encoding: the 2-D visual feature a sensory vector stands for.

    Undoes the pixel order and the affine maps, clips to [0, 255] (where |alpha| is
    below ``min_abs_alpha`` the inversion is ill-posed; alpha is then replaced by
    ``sign(alpha) * min_abs_alpha`` before clipping) and upsamples to rf_size x rf_size.

    Args:
      sensor: the sensor.
      layout: the retina.
      rf: 0-based RF index.
      vector: (d,) sensory vector of that RF (a K-means prototype, say).

    Returns:
      (rf_size, rf_size) float64 image in [0, 255].

    Raises:
      ValueError: for an ``rf`` outside [0, A), a ``vector`` that is not a finite real (d,)
        array, or a ``min_abs_alpha`` that is not a finite number > 0.
    """
    if not is_integer(rf) or not 0 <= rf < layout.n_rf:
        raise ValueError(f"rf must be an integer in [0, {layout.n_rf}); got {rf!r}.")
    if not is_real(min_abs_alpha) or min_abs_alpha <= 0:
        raise ValueError(f"min_abs_alpha must be a finite number > 0; got {min_abs_alpha!r}.")
    vec = np.asarray(vector)
    d = layout.layer_dim(int(layout.layer_of_rf[rf]))
    if vec.shape != (d,) or vec.dtype.kind not in "iuf" or not np.isfinite(vec).all():
        raise ValueError(f"vector must be a finite real ({d},) array, the sensory vector of RF {rf}; got shape "
                         f"{vec.shape}, dtype {vec.dtype}{'' if vec.dtype.kind not in 'iuf' else ' (or NaN / inf)'}.")
    layer = int(layout.layer_of_rf[rf])
    pos = int(np.searchsorted(layout.rfs_of_layer[layer], rf))
    # Host-side on purpose: indexing device arrays with Python ints compiles per RF.
    perm = np.asarray(sensor.perm[layer])[pos]
    px = layout.sample_pixels(layer)[pos][perm]  # (d, 2) retina pixels in vector order
    alpha = np.asarray(sensor.alpha, np.float64)[px[:, 0], px[:, 1]]
    beta = np.asarray(sensor.beta, np.float64)[px[:, 0], px[:, 1]]
    safe = np.where(np.abs(alpha) < min_abs_alpha, np.copysign(min_abs_alpha, alpha), alpha)
    raw = np.empty_like(alpha)
    raw[perm] = np.clip((vec.astype(np.float64) - beta) / safe, 0.0, 255.0)
    k = layout.decimation[layer]
    side = layout.rf_size // k
    return np.kron(raw.reshape(side, side), np.ones((k, k)))
