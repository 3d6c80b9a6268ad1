"""Checks of configuration values shared by the modules that take them."""

from __future__ import annotations

import math
import os
from pathlib import Path

import jax
import numpy as np


def is_integer(value) -> bool:
    """Whether ``value`` is an int (Python or NumPy), and not a bool: 2.0, "3" and True are not."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def is_real(value) -> bool:
    """Whether ``value`` is a finite real number (int or float, not a bool): NaN, inf, "1" and True are not."""
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool | np.bool_) \
        and math.isfinite(value)


def memory_budget(*, host: bool = False) -> int:
    """Bytes a run may use: the device's memory limit off the CPU (unless ``host``), else the
    host's RAM (or the cgroup limit, when lower)."""
    device = jax.local_devices()[0]  # this process's (under jax.distributed, jax.devices()[0] may be remote)
    if device.platform != "cpu" and not host:
        try:
            return int(device.memory_stats()["bytes_limit"])
        except Exception:  # no memory_stats on this backend
            pass
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit.isdigit():
            total = min(total, int(limit))
    except OSError:
        pass
    return int(total)


def check_memory(n_bytes: int, what: str, fix: str, *, host: bool = True) -> None:
    """Raise a ValueError giving the size when ``what`` would take more than :func:`memory_budget`.

    Args:
      n_bytes: the allocation's size (an estimate from the sizes alone, before allocating).
      what: what would be allocated, e.g. "counts of shape (Q, S, S) = (1, 300000, 300000)".
      fix: what to change, e.g. "use fewer states (n_states)".
      host: the allocation lives in host memory (else on the default device).
    """
    budget = memory_budget(host=host)
    if n_bytes > budget:
        where = "this host's" if host or jax.local_devices()[0].platform == "cpu" else "the device's"
        raise ValueError(f"{what} would take {n_bytes / 2**30:.4g} GiB, more than {where} {budget / 2**30:.4g} GiB "
                         f"of memory; {fix}.")


def check_array(name: str, x, shape: tuple, *, kinds: str = "f", finite: bool = True):
    """``x`` (as an array) if it has ``len(shape)`` axes of ``shape`` (None: any size), a dtype of
    ``kinds`` (NumPy kind letters) and, when concrete and ``finite``, no NaN or inf; else a
    ValueError that names it. Under tracing only the shape and dtype are checked."""
    if not hasattr(x, "shape") or not hasattr(x, "dtype"):
        x = np.asarray(x)
    want = "(" + ", ".join("*" if n is None else str(n) for n in shape) + ("," if len(shape) == 1 else "") + ")"
    if len(x.shape) != len(shape) or any(n is not None and n != m for n, m in zip(shape, x.shape)):
        raise ValueError(f"{name} must have shape {want}; got {tuple(x.shape)}.")
    kind = "V" if jax.dtypes.issubdtype(x.dtype, jax.dtypes.extended) else np.dtype(x.dtype).kind
    if kind not in kinds:
        what = {"f": "a float", "iu": "an integer", "iuf": "a real", "b": "a bool"}.get(kinds, f"a {kinds!r}")
        raise ValueError(f"{name} must be {what} array; got dtype {x.dtype}.")
    if finite and kind == "f" and not isinstance(x, jax.core.Tracer) and not np.isfinite(np.asarray(x)).all():
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(np.asarray(x)))[0])
        raise ValueError(f"{name}{list(bad)} = {np.asarray(x)[bad]} is not finite; {name} must hold no NaN or inf.")
    return x


def check_key(key, name: str = "key") -> None:
    """Raise a ValueError unless ``key`` is a JAX PRNG key: a typed key array of shape (), or a raw
    uint32 key of shape (2,) (``jax.random.PRNGKey``)."""
    dtype = getattr(key, "dtype", None)
    shape = getattr(key, "shape", None)
    typed = dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)
    if not ((typed and shape == ()) or (not typed and dtype == np.uint32 and shape == (2,))):
        raise ValueError(f"{name} must be one PRNG key (jax.random.key(seed), or jax.random.PRNGKey(seed)); got "
                         f"{dtype if dtype is not None else type(key).__name__}{'' if shape is None else f' {shape}'}.")
