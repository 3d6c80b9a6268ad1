"""Exact sensorimotor transition counts, with one public entry point and several kernels.

``counts[q, off[a] + i, off[b] + j]`` is the number of saccades ``t`` with
``motor[t] == q``, ``pre[t, a] == i`` and ``post[t, b] == j``, where ``off`` is the
exclusive cumulative sum of the per-RF numbers of states. Block ``(q, a, b)`` of this
``(Q, S, S)`` array is the paper's block of the predictive model. With ``weight``, saccade
``t`` counts ``weight[t]`` times (e.g. one row per distinct saccade and its multiplicity).

Kernels (``backend=``):

* ``"numba"``: a compiled CPU loop, one thread per pre-saccadic RF ``a``, each filling
  its own rows (a ``(Q, N^a, S)`` table that stays in cache). The default on CPU.
* ``"onehot"``: multi-hot bf16 matrices multiplied with float32 accumulation on the
  matrix units, exact while a chunk has fewer than 2^24 saccades. The default on GPU/TPU.
* ``"scatter"``: plain JAX ``.at[].add``; portable reference, jittable.

Totals over many chunks are held in a :class:`CountsState` as two int32 arrays
(``low`` and ``high``, value = high * 2^30 + low), so a cell stays exact far past 2^31
without 64-bit JAX.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Int

__all__ = [
    "BACKENDS",
    "CountsState",
    "counts_init",
    "counts_update",
    "counts_total",
    "default_backend",
    "device_mesh",
    "transition_counts",
    "validate_transitions",
]

BACKENDS = ("auto", "numba", "onehot", "scatter")
_CARRY_BITS = 30
_CARRY_LIMIT = 1 << _CARRY_BITS
_ONEHOT_MAX_T = 1 << 24  # float32 accumulation is exact below this many rows
_SCATTER_BLOCK = 2048  # saccades per scatter step (bounds the index buffer)
_NUMBA_BLOCK = 1 << 16  # saccades per numba call (its index buffers stay small and warm)


# --------------------------------------------------------------------- validation
def _offsets(n_states: Sequence[int]) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(n_states)[:-1]]).astype(np.int32)


def validate_transitions(
    pre: Any, post: Any, motor: Any, *, n_states: Sequence[int], n_motors: int, allow_empty: bool = False,
    weight: Any = None,
) -> None:
    """Check shapes, dtypes and ranges of a batch of transitions; raise ``ValueError``.

    Args:
      pre, post: (T, A) integer states before and after each saccade.
      motor: (T,) integer saccade indices.
      n_states: A ints, the states of each RF.
      n_motors: number of saccades Q.
      allow_empty: accept T = 0 (a no-op batch of a stream) instead of raising.
      weight: optional (T,) non-negative integer multiplicities.

    Raises:
      ValueError: naming the argument and what is wrong with it.
    """
    n_states = tuple(int(n) for n in n_states)
    if len(n_states) == 0 or min(n_states) < 1:
        raise ValueError(f"n_states must be a non-empty list of positive ints; got {list(n_states)}.")
    if int(n_motors) < 1:
        raise ValueError(f"n_motors must be >= 1; got {n_motors}.")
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
    if weight is not None:
        if not hasattr(weight, "shape") or tuple(weight.shape) != (motor.shape[0],):
            raise ValueError(f"weight must have shape (T,) = ({motor.shape[0]},); got "
                             f"{getattr(weight, 'shape', type(weight).__name__)}.")
        if not jnp.issubdtype(weight.dtype, jnp.integer):
            raise ValueError(f"weight must be an integer array; got dtype {weight.dtype}.")
        if not isinstance(weight, jax.core.Tracer) and weight.shape[0] and int(np.min(np.asarray(weight))) < 0:
            bad = int(np.flatnonzero(np.asarray(weight) < 0)[0])
            raise ValueError(f"weight[{bad}] = {int(np.asarray(weight)[bad])} is negative; weights count saccades.")
    if pre.shape[0] == 0 and not allow_empty:
        raise ValueError("pre, post and motor are empty (T = 0): there are no transitions to count.")
    if pre.shape[0] >= 2**31 - 1:
        raise ValueError("at most 2^31 - 2 transitions per call; split the data and use counts_update.")
    for name, x in (("pre", pre), ("post", post), ("motor", motor)):
        if not jnp.issubdtype(x.dtype, jnp.integer):
            raise ValueError(f"{name} must be an integer array; got dtype {x.dtype}.")
    if isinstance(pre, jax.core.Tracer) or isinstance(post, jax.core.Tracer) or isinstance(motor, jax.core.Tracer):
        return  # values are unknown under tracing; the caller vouches for the ranges
    if pre.shape[0] == 0:
        return
    m = np.asarray(motor)
    if m.min() < 0 or m.max() >= n_motors:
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


# --------------------------------------------------------------------- kernels
@functools.cache
def _numba_kernel():
    from sensorimotor_jax._kernels.numba_counts import _warmup, count_rows

    # Loads the compiled kernel (numba's on-disk cache, or compiles it once): ~0.5 s that
    # would otherwise land on the first real batch.
    _warmup()
    return count_rows


def _numba_available() -> bool:
    try:
        _numba_kernel()
    except ImportError:
        return False
    return True


def default_backend() -> str:
    """The kernel ``"auto"`` picks: numba on CPU when it is installed, else onehot."""
    if jax.default_backend() == "cpu":
        return "numba" if _numba_available() else "scatter"
    return "onehot"


def _resolve(backend: str, mesh=None) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}; got {backend!r}.")
    if mesh is not None and mesh.size > 1:
        if backend == "numba":
            raise ValueError("the numba backend counts on the host and cannot be sharded; use onehot or scatter.")
        if backend == "auto":
            return "onehot" if jax.default_backend() != "cpu" else "scatter"
    return default_backend() if backend == "auto" else backend


@functools.partial(jax.jit, static_argnames=("n_states", "n_motors"), donate_argnums=0)
def _scatter_add(low, pre, post, motor, weight, *, n_states, n_motors):
    """low + (weighted) counts of the batch, by plain scatter-add in blocks of saccades."""
    s = sum(n_states)
    off = jnp.asarray(_offsets(n_states))
    t, a = pre.shape
    pad = (-t) % _SCATTER_BLOCK
    valid = jnp.arange(t + pad) < t
    rows = jnp.pad(pre.astype(jnp.int32) + off[None], ((0, pad), (0, 0)))
    cols = jnp.pad(post.astype(jnp.int32) + off[None], ((0, pad), (0, 0)))
    mot = jnp.where(valid, jnp.pad(motor.astype(jnp.int32), (0, pad)), n_motors)  # n_motors: dropped
    w = jnp.pad(weight.astype(jnp.int32), (0, pad))
    shape = (-1, _SCATTER_BLOCK)

    def step(flat, block):
        r, c, m, wb = block
        idx = (m[:, None, None] * s + r[:, :, None]) * s + c[:, None, :]
        vals = jnp.broadcast_to(wb[:, None, None], idx.shape)
        return flat.at[idx.reshape(-1)].add(vals.reshape(-1), mode="drop"), None

    blocks = (rows.reshape(shape + (a,)), cols.reshape(shape + (a,)), mot.reshape(shape), w.reshape(shape))
    flat, _ = jax.lax.scan(step, low.reshape(-1), blocks)
    return flat.reshape(low.shape)


def _multi_hot(states, off, s):
    t = states.shape[0]
    return jnp.zeros((t, s), jnp.bfloat16).at[jnp.arange(t)[:, None], states + off[None]].set(1)


@functools.partial(jax.jit, static_argnames=("n_states", "n_motors", "n_digits"), donate_argnums=0)
def _onehot_add(low, pre, post, motor, weight=None, *, n_states, n_motors, n_digits=1):
    """low + counts of the batch, as Q multi-hot matrix products (bf16 in, f32 out).

    Weights are split into ``n_digits`` base-256 digits, each exact in bf16; a digit's
    product is exact while its rows number fewer than 2^24 / 256.
    """
    s = sum(n_states)
    off = jnp.asarray(_offsets(n_states))
    x = _multi_hot(pre.astype(jnp.int32), off, s)
    y = _multi_hot(post.astype(jnp.int32), off, s)

    def one_motor(q):
        xq = jnp.where((motor == q)[:, None], x, jnp.zeros_like(x))
        if weight is None:
            return jax.lax.dot_general(xq, y, (((0,), (0,)), ((), ())),
                                       preferred_element_type=jnp.float32).astype(jnp.int32)
        total = jnp.zeros((s, s), jnp.int32)
        for d in range(n_digits):
            digit = ((weight >> (8 * d)) & 255).astype(jnp.bfloat16)
            part = jax.lax.dot_general(xq * digit[:, None], y, (((0,), (0,)), ((), ())),
                                       preferred_element_type=jnp.float32)
            total = total + (part.astype(jnp.int32) << (8 * d))
        return total

    return low + jax.lax.map(one_motor, jnp.arange(n_motors))


@functools.partial(jax.jit, static_argnames=("n_states", "n_motors", "backend", "mesh", "n_digits"),
                   donate_argnums=0)
def _sharded_add(low, pre, post, motor, weight, *, n_states, n_motors, backend, mesh, n_digits):
    """low + counts, each device counting its slice of saccades, then a psum."""
    from jax.sharding import PartitionSpec as P

    s = sum(n_states)
    axis = mesh.axis_names[0]

    def local(p, q, m, w):
        zeros = jnp.zeros((n_motors, s, s), jnp.int32)
        if backend == "onehot":
            part = _onehot_add(zeros, p, q, m, w, n_states=n_states, n_motors=n_motors, n_digits=n_digits)
        else:
            part = _scatter_add(zeros, p, q, m, w, n_states=n_states, n_motors=n_motors)
        return jax.lax.psum(part, axis)

    counts = jax.shard_map(local, mesh=mesh, in_specs=(P(axis),) * 4, out_specs=P(), check_vma=False)(
        pre, post, motor, weight)
    return low + counts


def device_mesh(n_devices: int | None = None):
    """A 1-D mesh named ``"devices"`` over the first ``n_devices`` devices (None: all).

    With ``jax.distributed.initialize()`` this spans every host's devices.
    """
    devices = jax.devices()
    n = len(devices) if n_devices in (None, 0) else int(n_devices)
    if not 1 <= n <= len(devices):
        raise ValueError(f"asked for {n_devices} devices, but {len(devices)} are available: {devices}.")
    return jax.sharding.Mesh(np.asarray(devices[:n]), ("devices",))


def _n_digits(weight) -> int:
    """Base-256 digits of the largest weight (for the onehot kernel); all 4 under a trace."""
    if isinstance(weight, jax.core.Tracer):
        return 4
    top = int(np.max(np.asarray(weight))) if weight.shape[0] else 0
    return max(1, -(-top.bit_length() // 8))


def _add_batch(low, pre, post, motor, n_states, n_motors, backend, mesh=None, weight=None):
    """low + counts of one batch (each saccade counted ``weight[t]`` times, default 1) with the
    chosen kernel; consumes ``low``."""
    t = pre.shape[0]
    if backend == "numba":
        # Global indices block by block into two reused buffers: one (T, A) copy of a large
        # batch would cost more in fresh pages than the kernel spends counting it.
        off = _offsets(n_states)
        pre, post = np.asarray(pre), np.asarray(post)
        motor = np.ascontiguousarray(np.asarray(motor, np.int32))
        w = np.ones(t, np.int32) if weight is None else np.ascontiguousarray(np.asarray(weight, np.int32))
        low = np.asarray(low) if isinstance(low, np.ndarray) else np.array(low)
        step = min(t, _NUMBA_BLOCK)
        rows, cols = np.empty((step, len(off)), np.int32), np.empty((step, len(off)), np.int32)
        for b in range(0, t, step):
            n = min(step, t - b)
            np.add(pre[b : b + n], off, out=rows[:n], casting="unsafe")
            np.add(post[b : b + n], off, out=cols[:n], casting="unsafe")
            _numba_kernel()(rows[:n], cols[:n], motor[b : b + n], w[b : b + n], low)
        return low
    n_digits = 1 if weight is None else _n_digits(weight)
    if mesh is not None and mesh.size > 1:
        pad = (-t) % mesh.size
        w = jnp.ones(t, jnp.int32) if weight is None else jnp.asarray(weight, jnp.int32)
        if pad:  # padded saccades get motor = n_motors and weight 0, which every kernel ignores
            pre = jnp.pad(jnp.asarray(pre), ((0, pad), (0, 0)))
            post = jnp.pad(jnp.asarray(post), ((0, pad), (0, 0)))
            motor = jnp.pad(jnp.asarray(motor), (0, pad), constant_values=n_motors)
            w = jnp.pad(w, (0, pad))
        return _sharded_add(jnp.asarray(low), pre, post, motor, w, n_states=n_states, n_motors=n_motors,
                            backend=backend, mesh=mesh, n_digits=n_digits)
    if backend == "onehot":
        step = _ONEHOT_MAX_T if weight is None else _ONEHOT_MAX_T >> 8
        for start in range(0, max(t, 1), step):
            sl = slice(start, start + step)
            w = None if weight is None else jnp.asarray(weight[sl], jnp.int32)
            low = _onehot_add(low, pre[sl], post[sl], motor[sl], w, n_states=n_states, n_motors=n_motors,
                              n_digits=n_digits)
        return low
    w = jnp.ones(t, jnp.int32) if weight is None else jnp.asarray(weight, jnp.int32)
    return _scatter_add(jnp.asarray(low), pre, post, motor, w, n_states=n_states, n_motors=n_motors)


def _zeros(shape, backend):
    if backend == "scatter" and int(np.prod(shape, dtype=np.int64)) >= 2**31:
        raise ValueError(
            f"counts of shape {shape} have 2^31 cells or more, past the scatter kernel's int32 flat index; "
            f"use backend='numba' (CPU) or 'onehot'."
        )
    return np.zeros(shape, np.int32) if backend == "numba" else jnp.zeros(shape, jnp.int32)


def transition_counts(
    pre: Int[Array, "t rf"],
    post: Int[Array, "t rf"],
    motor: Int[Array, " t"],
    *,
    n_states: Sequence[int],
    n_motors: int,
    backend: str = "auto",
    mesh: jax.sharding.Mesh | None = None,
    weight: Int[Array, " t"] | None = None,
) -> Int[Array, "q s s"]:
    """Count transitions (s^a_i, m_q -> s^b_j) for every pair of RFs.

    Args:
      pre: (T, A) integer pre-saccadic state of each RF.
      post: (T, A) integer post-saccadic state of each RF.
      motor: (T,) integer saccade index.
      n_states: A ints, the number of states of each RF.
      n_motors: number of saccades Q.
      backend: one of :data:`BACKENDS`.
      mesh: a 1-D device mesh (see :func:`device_mesh`) to split the saccades over its
        devices, each counting its share, summed with a psum (not with ``"numba"``,
        which runs on the host).
      weight: optional (T,) non-negative integers: saccade t counts ``weight[t]`` times.

    Returns:
      (Q, S, S) int32 array, S = sum(n_states), with
      ``out[q, off[a]+i, off[b]+j] = #{t : motor[t]==q, pre[t,a]==i, post[t,b]==j}``
      (the sum of their weights, with ``weight``). Exact: every cell is at most the total
      weight (T without weights), which must stay below 2^31.

    Raises:
      ValueError: for wrong shapes or dtypes, for out-of-range states or motors, and for
        negative weights or a total weight of 2^31 or more.
    """
    n_states = tuple(int(n) for n in n_states)
    validate_transitions(pre, post, motor, n_states=n_states, n_motors=n_motors, weight=weight)
    if weight is not None and not isinstance(weight, jax.core.Tracer) and _total_weight(weight) >= 2**31:
        raise ValueError("the weights sum to 2^31 or more, past int32 counts; split the data and use counts_update.")
    backend = _resolve(backend, mesh)
    s = sum(n_states)
    out = _add_batch(_zeros((n_motors, s, s), backend), pre, post, motor, n_states, int(n_motors), backend, mesh,
                     weight)
    return jnp.asarray(out)


def _total_weight(weight) -> int:
    return int(np.sum(np.asarray(weight), dtype=np.int64))


# --------------------------------------------------------------------- accumulation
class CountsState(NamedTuple):
    """Running totals of transition counts over many batches.

    low: (Q, S, S) int32, the totals modulo 2^30 since the last carry (a NumPy array on
      the numba backend, a JAX array otherwise).
    high: (Q, S, S) int32 multiples of 2^30, or None until the first carry.
    since_carry: saccades added to ``low`` since its last carry; it bounds every cell.
    n_seen: saccades counted in all.
    backend: the resolved kernel name.
    n_states: the per-RF numbers of states (A ints).
    mesh: the device mesh the counting is split over, or None.
    """

    low: Any
    high: Any
    since_carry: int
    n_seen: int
    backend: str
    n_states: tuple[int, ...]
    mesh: Any = None


def counts_init(
    n_states: Sequence[int], n_motors: int, *, backend: str = "auto", mesh: jax.sharding.Mesh | None = None
) -> CountsState:
    """Zero totals for RFs with ``n_states`` states and ``n_motors`` saccades.

    ``mesh`` (see :func:`device_mesh`) splits every batch's saccades over its devices.
    """
    n_states = tuple(int(n) for n in n_states)
    backend = _resolve(backend, mesh)
    if backend == "numba":
        _numba_kernel()  # load it now, e.g. while the device computes something else
    s = sum(n_states)
    return CountsState(_zeros((int(n_motors), s, s), backend), None, 0, 0, backend, n_states, mesh)


def counts_update(
    state: CountsState, pre: Array, post: Array, motor: Array, *, validate: bool = True,
    weight: Array | None = None,
) -> CountsState:
    """Add a batch of transitions to the totals.

    The state's buffers are consumed (donated): do not reuse ``state`` afterwards.

    Args:
      state: from :func:`counts_init` or a previous update.
      pre, post: (T, A) integer states; motor: (T,) integer saccades.
      validate: check shapes and ranges first (skip only for trusted, internal data).
        An empty batch (T = 0) is a no-op here, unlike in :func:`transition_counts`.
      weight: optional (T,) non-negative integers: saccade t counts ``weight[t]`` times
        (``n_seen`` grows by their sum).

    Returns:
      The new :class:`CountsState`.
    """
    n_motors = state.low.shape[0]
    if validate:
        validate_transitions(pre, post, motor, n_states=state.n_states, n_motors=n_motors, allow_empty=True,
                             weight=weight)
    t = int(pre.shape[0])
    if t == 0:
        return state
    total = t if weight is None else _total_weight(weight)
    if total >= _CARRY_LIMIT:
        raise ValueError(f"at most 2^30 - 1 transitions (total weight) per update; got {total}.")
    if state.since_carry + total >= _CARRY_LIMIT:
        state = _carry(state)
    low = _add_batch(state.low, pre, post, motor, state.n_states, n_motors, state.backend, state.mesh, weight)
    return state._replace(low=low, since_carry=state.since_carry + total, n_seen=state.n_seen + total)


def _carry(state: CountsState) -> CountsState:
    xp = np if isinstance(state.low, np.ndarray) else jnp
    high = xp.zeros_like(state.low) if state.high is None else state.high
    high = high + (state.low >> _CARRY_BITS)
    return state._replace(low=state.low & (_CARRY_LIMIT - 1), high=high, since_carry=0)


def counts_total(state: CountsState) -> np.ndarray:
    """The exact totals as a (Q, S, S) int64 NumPy array."""
    return _join_words(state.low, state.high)


def _join_words(low, high) -> np.ndarray:
    """int64 totals from the accumulator's int32 words (``high`` may be None)."""
    total = np.asarray(low).astype(np.int64)
    if high is not None:
        total += np.asarray(high).astype(np.int64) << _CARRY_BITS
    return total


def counts_from_total(
    total: np.ndarray, n_states: Sequence[int], *, backend: str = "auto", mesh: jax.sharding.Mesh | None = None
) -> CountsState:
    """A :class:`CountsState` holding given (Q, S, S) int64 totals (to resume a run).

    ``n_seen`` is inferred: every saccade adds one count to each of the A x A blocks.
    """
    total = np.asarray(total, np.int64)
    backend = _resolve(backend, mesh)
    low = (total & (_CARRY_LIMIT - 1)).astype(np.int32)
    high = (total >> _CARRY_BITS).astype(np.int32)
    if backend != "numba":
        low, high = jnp.asarray(low), jnp.asarray(high)
    n_rf = len(n_states)
    n_seen = int(total.sum()) // (n_rf * n_rf)
    return CountsState(low, high if high.any() else None, 0, n_seen, backend, tuple(int(n) for n in n_states), mesh)
