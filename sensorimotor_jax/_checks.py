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
