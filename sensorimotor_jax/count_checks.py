"""Checks of counting input, shared by the counting modules and their consumers.

Sizes (``n_states``, ``n_motors``), batches of transitions (shapes, dtypes, ranges,
weights) and count tables (whole numbers in [0, 2^63)). Every check raises a ``ValueError``
that names the argument and what is wrong with it; under ``jit`` (tracers) only shapes
and dtypes are checked.
"""

from __future__ import annotations

import operator
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

__all__ = [
    "INT32_MAX",
    "MAX_COUNT",
    "MAX_TOTAL",
    "as_int",
    "as_n_motors",
    "as_sizes",
    "check_count_values",
    "check_structure",
    "check_weight",
    "is_int_dtype",
    "state_offsets",
    "total_weight",
    "validate_transitions",
]

MAX_COUNT = 2.0**63  # the int64 totals of counts_total; also keeps every float32 sum finite

INT32_MAX = 2**31 - 1
MAX_TOTAL = 2**31 - 2  # per call: transitions, or their total weight (so every cell fits in int32)


def state_offsets(n_states: Sequence[int]) -> np.ndarray:
    """(A,) int32 first global state of each RF: the exclusive cumulative sum of ``n_states``."""
    return np.concatenate([[0], np.cumsum(n_states)[:-1]]).astype(np.int32)


def as_int(value: Any, name: str) -> int:
    """``value`` as an int: ints and integral floats (3.0) pass, 2.7, bools and the rest raise ValueError."""
    if not isinstance(value, (bool, np.bool_)):
        try:
            return operator.index(value)
        except TypeError:
            if isinstance(value, (float, np.floating)) and np.isfinite(value) and float(value).is_integer():
                return int(value)
    raise ValueError(f"{name} must be an integer; got {value!r}.")


def as_sizes(n_states: Any) -> tuple[int, ...]:
    """The per-RF numbers of states as a tuple of positive ints; raise ValueError otherwise."""
    try:
        values = list(n_states)
    except TypeError:
        values = None
    sizes = None if values is None else tuple(as_int(n, "every entry of n_states") for n in values)
    if not sizes or min(sizes) < 1:
        raise ValueError(f"n_states must be a non-empty list of positive ints; got {n_states!r}.")
    if sum(sizes) > INT32_MAX - 1:
        raise ValueError(f"sum(n_states) = {sum(sizes)} is past the int32 state indices (at most 2^31 - 2).")
    return sizes


def as_n_motors(n_motors: Any) -> int:
    q = as_int(n_motors, "n_motors")
    if q < 1:
        raise ValueError(f"n_motors must be >= 1; got {n_motors}.")
    return q


def is_int_dtype(dtype) -> bool:
    """Signed or unsigned integers (not bool, timedelta or 4-bit types)."""
    try:
        return np.dtype(dtype).kind in "iu"
    except TypeError:
        return False


def check_weight(weight: Any, t: int) -> None:
    """Shape, dtype and (for a concrete array) values of (T,) weights; raise ValueError.

    Each weight must lie in [0, 2^31 - 1], so that their sum in int64 cannot overflow.
    """
    if not hasattr(weight, "shape") or tuple(weight.shape) != (t,):
        shape = getattr(weight, "shape", type(weight).__name__)
        raise ValueError(f"weight must have shape (T,) = ({t},); got {shape}.")
    if not is_int_dtype(weight.dtype):
        raise ValueError(f"weight must be an integer array; got dtype {weight.dtype}.")
    if isinstance(weight, jax.core.Tracer) or t == 0:
        return
    w = np.asarray(weight)
    if int(w.min()) < 0:
        bad = int(np.flatnonzero(w < 0)[0])
        raise ValueError(f"weight[{bad}] = {int(w[bad])} is negative; weights count saccades.")
    if int(w.max()) > INT32_MAX:
        bad = int(np.flatnonzero(w > INT32_MAX)[0])
        raise ValueError(f"weight[{bad}] = {int(w[bad])} is past 2^31 - 1, the most an int32 count holds; "
                         f"split that row.")


def total_weight(weight) -> int:
    """Sum of checked weights (each in [0, 2^31), T < 2^31: exact in int64)."""
    return int(np.sum(np.asarray(weight), dtype=np.int64))


def validate_transitions(
    pre: Any, post: Any, motor: Any, *, n_states: Sequence[int], n_motors: int, allow_empty: bool = False,
    weight: Any = None,
) -> None:
    """Check shapes, dtypes and ranges of a batch of transitions; raise ``ValueError``.

    Under ``jit`` (tracers) only shapes and dtypes are checked.

    Args:
      pre, post: (T, A) integer states before and after each saccade.
      motor: (T,) integer saccade indices.
      n_states: A positive ints, the states of each RF.
      n_motors: number of saccades Q (a positive int).
      allow_empty: accept T = 0 (a no-op batch of a stream) instead of raising.
      weight: optional (T,) integer multiplicities, each in [0, 2^31 - 1].

    Raises:
      ValueError: naming the argument and what is wrong with it.
    """
    n_states, n_motors = check_structure(pre, post, motor, n_states, n_motors, allow_empty, weight)
    if isinstance(pre, jax.core.Tracer) or isinstance(post, jax.core.Tracer) or isinstance(motor, jax.core.Tracer):
        return  # values are unknown under tracing: the kernels drop out-of-range entries (see checked=True)
    if pre.shape[0] == 0:
        return
    m = np.asarray(motor)
    if int(m.min()) < 0 or int(m.max()) >= n_motors:
        bad = int(np.flatnonzero((m < 0) | (m >= n_motors))[0])
        raise ValueError(f"motor[{bad}] = {int(m[bad])} is out of range [0, {n_motors}) (n_motors = {n_motors}).")
    limit = np.asarray(n_states)
    for name, x in (("pre", pre), ("post", post)):
        x = np.asarray(x)
        bad = (x < 0) | (x >= limit[None, :])
        if bad.any():
            t, a = (int(v) for v in np.argwhere(bad)[0])
            raise ValueError(
                f"{name}[{t}, {a}] = {int(x[t, a])} is out of range: RF {a} has n_states[{a}] = "
                f"{limit[a]} states (valid 0..{limit[a] - 1})."
            )


def check_structure(pre, post, motor, n_states, n_motors, allow_empty, weight) -> tuple[tuple[int, ...], int]:
    """Everything but the values of the states: sizes, shapes, dtypes, and the weights (O(T)).

    Returns the checked ``(n_states, n_motors)``.
    """
    n_states = as_sizes(n_states)
    n_motors = as_n_motors(n_motors)
    n_rf = len(n_states)
    for name, x in (("pre", pre), ("post", post)):
        if not hasattr(x, "shape") or len(x.shape) != 2 or x.shape[1] != n_rf:
            shape = getattr(x, "shape", type(x).__name__)
            raise ValueError(f"{name} must have shape (T, A) with A = len(n_states) = {n_rf}; got {shape}.")
    if not hasattr(motor, "shape") or len(motor.shape) != 1:
        raise ValueError(f"motor must have shape (T,); got {getattr(motor, 'shape', type(motor).__name__)}.")
    if not (pre.shape[0] == post.shape[0] == motor.shape[0]):
        raise ValueError(
            f"pre, post and motor must have the same length T; got {pre.shape[0]}, {post.shape[0]}, {motor.shape[0]}."
        )
    if pre.shape[0] == 0 and not allow_empty:
        raise ValueError("pre, post and motor are empty (T = 0): there are no transitions to count.")
    if pre.shape[0] > MAX_TOTAL:
        raise ValueError("at most 2^31 - 2 transitions per call; split the data and use Counter.update.")
    for name, x in (("pre", pre), ("post", post), ("motor", motor)):
        if not is_int_dtype(x.dtype):
            raise ValueError(f"{name} must be an integer array; got dtype {x.dtype}.")
    if weight is not None:
        check_weight(weight, motor.shape[0])
    return n_states, n_motors



def check_count_values(counts, where: tuple[int, ...] = (0, 0, 0)) -> None:
    """Raise ValueError for a dtype other than int or float, and for a concrete array holding
    a negative, non-finite, fractional or too large (>= 2^63) count (``where``: the offset
    of ``counts`` in the full table, for the message)."""
    try:
        kind = np.dtype(counts.dtype).kind
    except TypeError:
        kind = "?"
    if kind not in "iuf":
        raise ValueError(f"counts must be an integer or float array of counts; got dtype {counts.dtype}.")
    if isinstance(counts, jax.core.Tracer) or counts.size == 0:
        return
    x = np.asarray(counts)
    if kind == "f":
        with np.errstate(over="ignore"):  # 2^63 is inf in float16, past which nothing finite lies
            bad = ~np.isfinite(x) | (x != np.floor(x)) | (x < 0) | (x >= MAX_COUNT)
    elif kind == "i":  # int64 holds nothing past 2^63 - 1
        bad = x < 0 if x.min() < 0 else None
    else:
        bad = x > np.uint64(2**63 - 1) if x.dtype.itemsize == 8 and x.max() > 2**63 - 1 else None
    if bad is not None and bad.any():
        idx = tuple(int(v) for v in np.argwhere(bad)[0])
        pos = ", ".join(str(i + o) for i, o in zip(idx, where, strict=True))
        raise ValueError(f"counts[{pos}] = {x[idx]} is not a count (a whole number in [0, 2^63)); "
                         f"pass the totals of transition_counts or counts_total.")
