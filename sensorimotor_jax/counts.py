"""Exact sensorimotor transition counts, with one public entry point and several kernels.

``counts[q, off[a] + i, off[b] + j]`` is the number of saccades ``t`` with
``motor[t] == q``, ``pre[t, a] == i`` and ``post[t, b] == j``, where ``off`` is the
exclusive cumulative sum of the per-RF numbers of states. Block ``(q, a, b)`` of this
``(Q, S, S)`` array is the paper's block of the predictive model. With ``weight``, saccade
``t`` counts ``weight[t]`` times (e.g. one row per distinct saccade and its multiplicity).

Kernels (``backend=``, one :class:`Counter` subclass each, registered in :data:`BACKENDS`):

* ``"numba"``: a compiled CPU loop, one thread per pre-saccadic RF ``a``, each filling
  its own rows (a ``(Q, N^a, S)`` table that stays in cache). The default on CPU.
* ``"onehot"``: multi-hot bf16 matrices multiplied with float32 accumulation on the
  matrix units, exact while a chunk has fewer than 2^24 saccades. The default on GPU/TPU.
* ``"scatter"``: plain JAX ``.at[].add``; portable reference, jittable.

A new kernel is a :class:`Counter` subclass with its class attributes (``jittable``,
``host_only``, ``shardable``, ``default_on``) and its ``add``, passed to
:func:`register_backend`; nothing else reads a backend's name. The checks of the input
are :mod:`sensorimotor_jax.count_checks`'s; :func:`device_mesh` is
:func:`sensorimotor_jax.distributed.device_mesh`, re-exported here.

Totals over many batches: :func:`counter` gives the kernel's :class:`Counter`, whose
``init`` / ``update`` / ``total`` are pure functions over a :class:`CountsState` of
arrays only (as optax transformations are over their states): two int32 words per cell
(``low`` and ``high``, value = high * 2^30 + low), so a cell stays exact far past 2^31
without 64-bit JAX. The scatter and onehot counters work inside ``jit`` and ``lax.scan``.

Bad input. Concrete arrays are checked (shapes, dtypes, ranges, weights) and refused with
a ``ValueError``. Under ``jit`` only shapes and dtypes are known: there every kernel drops
an entry ``(t, a, b)`` whose motor, ``pre[t, a]`` or ``post[t, b]`` is out of range (or
whose weight is negative) instead of counting it anywhere else, and
``transition_counts(..., checked=True)`` inside :func:`jax.experimental.checkify.checkify`
reports such input as an error. The numba kernel never writes outside its table either,
and every kernel ignores padded rows (motor = Q, weight 0).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Int

from sensorimotor_jax._checks import check_memory
from sensorimotor_jax.count_checks import (
    INT32_MAX,
    MAX_TOTAL,
    as_n_motors,
    as_sizes,
    check_structure,
    is_int_dtype,
    state_offsets,
    total_weight,
    validate_transitions,
)
from sensorimotor_jax.distributed import device_mesh, host_array
from sensorimotor_jax.program_cache import stage

__all__ = [
    "BACKENDS",
    "Counter",
    "CountsState",
    "counter",
    "mapped_updates",
    "backend_names",
    "default_backend",
    "device_mesh",
    "register_backend",
    "transition_counts",
    "validate_transitions",
]

_CARRY_BITS = 30
_CARRY_LIMIT = 1 << _CARRY_BITS
# A cell holds high * 2^30 + low with int32 words: below 2^61. restore takes at most 2^60, which
# leaves 2^60 (about 1.2e18) transitions of room; a concrete update that would carry past it raises.
_MAX_RESTORE = 1 << 60
_ONEHOT_MAX_T = 1 << 24  # float32 accumulation is exact below this many rows
_SCATTER_BLOCK = 2048  # saccades per scatter step (bounds the index buffer)
_NUMBA_BLOCK = 1 << 16  # saccades per numba call (its index buffers stay small and warm)


# --------------------------------------------------------------------- traced checks
def _saturating_sum(w):
    """Sum of non-negative int32 values, saturated at 2^31 - 1 (exact below it; jittable)."""
    def add(a, b):
        return jnp.where(a > INT32_MAX - b, INT32_MAX, a + b)

    return jax.lax.reduce(w, np.int32(0), add, (0,))


def _check_traced(pre, post, motor, weight, n_states, n_motors) -> None:
    """checkify checks of the values (for ``checked=True`` under a trace)."""
    from jax.experimental import checkify

    limit = jnp.asarray(n_states, jnp.int32)
    m = _to_int32(motor)
    bad = (m < 0) | (m >= n_motors)
    t = jnp.argmax(bad)
    checkify.check(~jnp.any(bad), "motor[{t}] = {v} is out of range [0, {q}).", t=t, v=m[t], q=jnp.int32(n_motors))
    for name, x in (("pre", pre), ("post", post)):
        x = _to_int32(x)
        bad = (x < 0) | (x >= limit[None, :])
        flat = jnp.argmax(bad.reshape(-1))
        t, a = flat // len(n_states), flat % len(n_states)
        checkify.check(~jnp.any(bad), name + "[{t}, {a}] = {v} is out of range [0, n_states[{a}]) = [0, {n}).",
                       t=t, a=a, v=x[t, a], n=limit[a])
    if weight is not None:
        w = _to_int32(weight)
        t = jnp.argmin(w)
        checkify.check(w[t] >= 0, "weight[{t}] = {v} is negative (or past int32).", t=t, v=w[t])
        checkify.check(_saturating_sum(jnp.maximum(w, 0)) < INT32_MAX,
                       "the weights sum to 2^31 - 1 or more, past int32 counts; split the data.")


# --------------------------------------------------------------------- kernels
@functools.cache
def _numba_kernel():
    from sensorimotor_jax._kernels.numba_counts import _warmup, count_rows

    # Loads the compiled kernel (numba's on-disk cache, or compiles it once) now, not on
    # the first real batch (NOTES.md, figures moved from code comments).
    _warmup()
    return count_rows


def _numba_available() -> bool:
    try:
        _numba_kernel()
    except ImportError:
        return False
    return True


def backend_names() -> tuple[str, ...]:
    """What ``backend=`` takes: ``"auto"`` and every registered backend, in :data:`BACKENDS` order."""
    return ("auto", *BACKENDS)


def _auto(sharded: bool) -> type[Counter]:
    """The first registered counter that prefers this platform, is available, and shards when it must."""
    platform = "cpu" if jax.default_backend() == "cpu" else "accelerator"
    for cls in BACKENDS.values():
        if platform in cls.default_on and (cls.shardable or not sharded) and cls.available():
            return cls
    raise ValueError(f"no registered counting backend runs on {jax.default_backend()}"
                     f"{' over a mesh' if sharded else ''}; pass backend= one of {tuple(BACKENDS)}.")


def default_backend() -> str:
    """The kernel ``"auto"`` picks: on CPU numba when it is installed, else scatter; onehot elsewhere."""
    return _auto(False).name


def _resolve(backend: str, mesh=None) -> type[Counter]:
    """The counter class of ``backend`` (``"auto"`` resolved for ``mesh``); ValueError for an unknown name
    or a backend that cannot be sharded over ``mesh``."""
    if backend not in backend_names():
        raise ValueError(f"backend must be one of {backend_names()}; got {backend!r}.")
    sharded = mesh is not None and mesh.size > 1
    if backend == "auto":
        return _auto(sharded)
    cls = BACKENDS[backend]
    if sharded and not cls.shardable:
        shardable = " or ".join(n for n, c in BACKENDS.items() if c.shardable)
        raise ValueError(f"the {cls.name} backend {'counts on the host and ' if cls.host_only else ''}cannot be "
                         f"sharded; use {shardable}.")
    return cls


def _to_int32(x):
    """int32 copy of an integer array; values past int32 become -1 or 2^31 - 1 (out of every range).

    NumPy arrays are converted on the host: without 64-bit JAX, ``jnp.asarray`` would wrap them.
    """
    xp = np if isinstance(x, np.ndarray) else jnp
    x = x if xp is np else jnp.asarray(x)
    if x.dtype == np.int32:
        return x
    info = np.iinfo(x.dtype)
    if info.min >= -(2**31) and info.max <= INT32_MAX:
        return x.astype(np.int32)
    if info.min == 0:
        return xp.minimum(x, xp.asarray(INT32_MAX, x.dtype)).astype(np.int32)
    return xp.clip(x, -1, INT32_MAX).astype(np.int32)


def _valid_states(x, n_states):
    """(T, A) bool: 0 <= x[t, a] < n_states[a], for int32 ``x``."""
    return (x >= 0) & (x < jnp.asarray(n_states, jnp.int32)[None, :])


@functools.partial(stage, static_argnames=("n_states", "n_motors"), donate_argnames="low")
def _scatter_add(low, pre, post, motor, weight, *, n_states, n_motors):
    """low + (weighted) counts of the batch, by plain scatter-add in blocks of saccades.

    An entry (t, a, b) with motor, ``pre[t, a]`` or ``post[t, b]`` out of range, or a
    negative weight, is dropped: its row part or column part of the flat index is set to
    the table size, so the sum lands past the table (below 2^31: the table has fewer
    than 2^30 cells, see ScatterCounter.check_table).
    """
    s = sum(n_states)
    size = n_motors * s * s
    off = jnp.asarray(state_offsets(n_states))[None]
    t, a = pre.shape
    pad = (-t) % _SCATTER_BLOCK
    pre, post, motor, weight = (_to_int32(v) for v in (pre, post, motor, weight))
    # Row and column parts of the flat index, over the whole batch (cheaper here than in the
    # (B, A, A) loop of a step). Padding: an invalid row (motor = n_motors).
    row_ok = ((motor >= 0) & (motor < n_motors) & (weight >= 0))[:, None] & _valid_states(pre, n_states)
    base = jnp.pad(jnp.where(row_ok, (motor[:, None] * s + pre + off) * s, size), ((0, pad), (0, 0)),
                   constant_values=size)
    col = jnp.pad(jnp.where(_valid_states(post, n_states), post + off, size), ((0, pad), (0, 0)))
    w = jnp.pad(weight, (0, pad))
    shape = (-1, _SCATTER_BLOCK)

    def step(flat, block):
        r, c, wb = block
        idx = r[:, :, None] + c[:, None, :]  # < 2 * size: valid entries < size, others >= size
        vals = jnp.broadcast_to(wb[:, None, None], idx.shape)
        return flat.at[idx.reshape(-1)].add(vals.reshape(-1), mode="drop"), None

    blocks = (base.reshape(shape + (a,)), col.reshape(shape + (a,)), w.reshape(shape))
    flat, _ = jax.lax.scan(step, low.reshape(-1), blocks)
    return flat.reshape(low.shape)


def _multi_hot(states, n_states):
    """(T, S) bf16 multi-hot rows of int32 states; an out-of-range state sets nothing."""
    t, s = states.shape[0], sum(n_states)
    col = jnp.where(_valid_states(states, n_states), states + jnp.asarray(state_offsets(n_states))[None], s)
    return jnp.zeros((t, s), jnp.bfloat16).at[jnp.arange(t)[:, None], col].set(1, mode="drop")


def _onehot_chunk(pre, post, motor, weight, n_states, n_motors, n_digits):
    """(Q, S, S) int32 counts of at most _onehot_step rows (so that every f32 sum is exact)."""
    s = sum(n_states)
    x = _multi_hot(pre, n_states)
    y = _multi_hot(post, n_states)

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
            total = total + (part.astype(jnp.int32) << (8 * d))  # int32 wraps; the true cell fits
        return total

    return jax.lax.map(one_motor, jnp.arange(n_motors))


def _onehot_step(weighted: bool) -> int:
    """Rows per product: a cell of one digit's product stays below 2^24 (exact in f32)."""
    return _ONEHOT_MAX_T >> 8 if weighted else _ONEHOT_MAX_T


@functools.partial(stage, static_argnames=("n_states", "n_motors", "n_digits"), donate_argnames="low")
def _onehot_add(low, pre, post, motor, weight=None, *, n_states, n_motors, n_digits=1):
    """low + counts of the batch, as Q multi-hot matrix products (bf16 in, f32 out).

    Weights are split into ``n_digits`` base-256 digits, each exact in bf16. The rows are
    counted in chunks of :func:`_onehot_step` rows (a scan), so every product is exact for
    any T, on one device or on each device of a mesh. Entries with an out-of-range motor or
    state, or rows with a negative weight, count nothing.
    """
    pre, post, motor = (_to_int32(v) for v in (pre, post, motor))
    if weight is not None:
        weight = _to_int32(weight)
        weight = jnp.where(weight >= 0, weight, 0)
    step = _onehot_step(weight is not None)
    t = pre.shape[0]

    def chunk(args):
        return _onehot_chunk(*args, n_states, n_motors, n_digits)

    if t <= step:
        return low + chunk((pre, post, motor, weight))
    n_full = t // step
    head = jax.tree.map(lambda v: v[: n_full * step].reshape(n_full, step, *v.shape[1:]), (pre, post, motor, weight))
    low, _ = jax.lax.scan(lambda acc, c: (acc + chunk(c), None), low, head)
    if t > n_full * step:
        low = low + chunk(jax.tree.map(lambda v: v[n_full * step :], (pre, post, motor, weight)))
    return low


@functools.partial(stage, static_argnames=("n_states", "n_motors", "local", "mesh", "n_digits"), donate_argnames="low")
def _sharded_add(low, pre, post, motor, weight, *, n_states, n_motors, local, mesh, n_digits):
    """low + counts, each device counting its slice of saccades with ``local`` (a counter's
    ``_local_add``), then a psum."""
    from jax.sharding import PartitionSpec as P

    s = sum(n_states)
    axis = mesh.axis_names[0]

    def one_device(p, q, m, w):
        zeros = jnp.zeros((n_motors, s, s), jnp.int32)
        return jax.lax.psum(local(zeros, p, q, m, w, n_states=n_states, n_motors=n_motors, n_digits=n_digits), axis)

    counts = jax.shard_map(one_device, mesh=mesh, in_specs=(P(axis),) * 4, out_specs=P(), check_vma=False)(
        pre, post, motor, weight)
    return low + counts


def _n_digits(weight) -> int:
    """Base-256 digits of the largest weight (for the onehot kernel); all 4 under a trace."""
    if isinstance(weight, jax.core.Tracer):
        return 4
    top = int(np.max(np.asarray(weight))) if weight.shape[0] else 0
    return min(4, max(1, -(-top.bit_length() // 8)))


def _numba_add(low, pre, post, motor, weight, *, n_states):
    """low + counts of one batch with the numba loop on the host (each saccade counted
    ``weight[t]`` times, default 1); fills the NumPy ``low`` in place (a copy of any other array)."""
    t = pre.shape[0]
    # Global indices block by block into two reused buffers: one (T, A) copy of a large
    # batch would cost more in fresh pages than the kernel spends counting it.
    off = state_offsets(n_states)
    pre, post = np.asarray(pre), np.asarray(post)
    motor = np.ascontiguousarray(_to_int32(np.asarray(motor)))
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


def _device_batch(pre, post, motor, weight):
    """A batch as the JAX kernels take it: int32 ``(pre, post, motor, w, n_digits)``, ``w`` ones
    without ``weight``, ``n_digits`` the base-256 digits of its largest weight (1 without)."""
    t = pre.shape[0]
    pre, post, motor = (_to_int32(v) for v in (pre, post, motor))
    w = jnp.ones(t, jnp.int32) if weight is None else _to_int32(weight)
    return pre, post, motor, w, 1 if weight is None else _n_digits(w)


def _sharded(local, low, pre, post, motor, w, *, n_states, n_motors, mesh, n_digits):
    """low + counts of a batch from :func:`_device_batch` split over the devices of ``mesh``."""
    t = pre.shape[0]
    pad = (-t) % mesh.size
    if pad:  # padded saccades get motor = n_motors and weight 0, which every kernel ignores
        pre = jnp.pad(jnp.asarray(pre), ((0, pad), (0, 0)))
        post = jnp.pad(jnp.asarray(post), ((0, pad), (0, 0)))
        motor = jnp.pad(jnp.asarray(motor), (0, pad), constant_values=n_motors)
        w = jnp.pad(jnp.asarray(w), (0, pad))
    return _sharded_add(jnp.asarray(low), pre, post, motor, w, n_states=n_states, n_motors=n_motors, local=local,
                        mesh=mesh, n_digits=n_digits)


def _check_table_memory(shape, host: bool, n_tables: int = 1) -> None:
    """ValueError giving the size when ``n_tables`` int32 tables of ``shape`` exceed the memory
    that holds them (the host's when ``host``, else the default device's)."""
    check_memory(4 * n_tables * int(np.prod(shape, dtype=object)),
                 f"{'the int32 low and high words of ' if n_tables == 2 else ''}counts of shape (Q, S, S) = {shape}",
                 "count fewer states (n_states) or saccades (n_motors) at a time", host=host)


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
    checked: bool = False,
) -> Int[Array, "q s s"]:
    """Count transitions (s^a_i, m_q -> s^b_j) for every pair of RFs.

    Args:
      pre: (T, A) integer pre-saccadic state of each RF.
      post: (T, A) integer post-saccadic state of each RF.
      motor: (T,) integer saccade index.
      n_states: A positive ints, the number of states of each RF.
      n_motors: number of saccades Q.
      backend: ``"auto"`` or a name in :data:`BACKENDS` (see :func:`backend_names`).
      mesh: a 1-D device mesh (see :func:`~sensorimotor_jax.distributed.device_mesh`) to split the saccades over its
        devices, each counting its share, summed with a psum (not with ``"numba"``,
        which runs on the host).
      weight: optional (T,) non-negative integers: saccade t counts ``weight[t]`` times.
      checked: under a trace (``jit``), also emit :mod:`jax.experimental.checkify` checks
        of the values (states and motors in range, weights non-negative, their sum below
        2^31 - 1); the caller must then wrap the traced function in
        ``checkify.checkify`` and call ``err.throw()``, which raises a
        ``checkify.JaxRuntimeError`` (a ``ValueError``). No effect on concrete arrays,
        which are always checked.

    Returns:
      (Q, S, S) int32 array, S = sum(n_states), with
      ``out[q, off[a]+i, off[b]+j] = #{t : motor[t]==q, pre[t,a]==i, post[t,b]==j}``
      (the sum of their weights, with ``weight``). Exact: every cell is at most the total
      weight (T without weights), at most 2^31 - 2. Under ``jit`` without ``checked``,
      values cannot be checked: an entry (t, a, b) whose motor, ``pre[t, a]`` or
      ``post[t, b]`` is out of range, or whose weight is negative, is dropped (never
      counted in another cell), and the caller must keep the total weight below 2^31.

    Raises:
      ValueError: for wrong shapes or dtypes, for out-of-range states or motors, for
        weights that are negative or past 2^31 - 1 or that sum to 2^31 - 1 or more, and
        for the numba backend under a trace.
    """
    n_states = as_sizes(n_states)
    n_motors = as_n_motors(n_motors)
    validate_transitions(pre, post, motor, n_states=n_states, n_motors=n_motors, weight=weight)
    traced = any(isinstance(x, jax.core.Tracer) for x in (pre, post, motor, weight))
    if weight is not None and not isinstance(weight, jax.core.Tracer) and total_weight(weight) > MAX_TOTAL:
        raise ValueError("the weights sum to 2^31 - 1 or more, past int32 counts; split the data and use "
                         "Counter.update.")
    kind = _resolve(backend, mesh)
    if traced and not kind.jittable:
        raise ValueError(f"the {kind.name} backend counts concrete host arrays and cannot run under jit or vmap; "
                         "use backend='scatter' or 'onehot'.")
    if traced and checked:
        _check_traced(pre, post, motor, weight, n_states, n_motors)
    s = sum(n_states)
    kind.check_table((n_motors, s, s))
    out = kind.add(kind.zeros((n_motors, s, s)), pre, post, motor, weight, n_states=n_states, n_motors=n_motors,
                   mesh=mesh)
    return jnp.asarray(out)


# --------------------------------------------------------------------- accumulation
class CountsState(NamedTuple):
    """Running totals of transition counts: arrays only (a pytree), value = high * 2^30 + low.

    low: (Q, S, S) int32, the totals modulo 2^30 since the last carry (a NumPy array on
      the numba backend, a JAX array otherwise).
    high: (Q, S, S) int32 multiples of 2^30.
    since_carry: () int32, the weight added to ``low`` since its last carry (below 2^30);
      it bounds every cell of ``low``.

    Made, updated and read by a :class:`Counter` (see :func:`counter`).
    """

    low: Any
    high: Any
    since_carry: Any


class Counter:
    """A counting backend, in the style of an optax transformation: pure functions over a
    :class:`CountsState`, which holds arrays only.

    ``state = c.init()``, then ``state = c.update(state, pre, post, motor)`` per batch, and
    ``c.total(state)`` for the exact (Q, S, S) int64 totals. Made by :func:`counter`; one
    subclass per kernel, each owning its exactness and its padding: a padded row
    (motor = Q, weight 0) counts nothing, on every kernel.

    Attributes:
      name: the kernel, its key in :data:`BACKENDS` (``"numba"``, ``"onehot"``, ``"scatter"``...).
      n_states: the per-RF numbers of states (A ints).
      n_motors: the number of saccades Q.
      mesh: the device mesh every batch's saccades are split over, or None.

    A new backend is a subclass that sets the class attributes below and provides
    :meth:`add` (and :meth:`zeros` for a table that is not a JAX array), registered with
    :func:`register_backend`; :func:`counter`, :func:`transition_counts`, the streaming and
    the pipeline read only these attributes.
    """

    name = ""
    jittable = True  # update works on traced batches and states (inside jit and lax.scan)
    host_only = False  # counts into a NumPy table on the host, in place (its memory is the host's)
    shardable = True  # add splits a batch's saccades over the devices of a mesh
    default_on: tuple[str, ...] = ()  # platforms ("cpu", "accelerator") where "auto" may pick it
    needs_warmup = False  # loading its kernel is slow enough to start ahead (pipeline.warmup)

    def __init__(self, n_states: tuple[int, ...], n_motors: int, mesh=None):
        self.n_states, self.n_motors, self.mesh = n_states, n_motors, mesh
        s = sum(n_states)
        self.shape = (n_motors, s, s)
        _check_table_memory(self.shape, self.host_only, n_tables=2)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_states={self.n_states}, n_motors={self.n_motors}, mesh={self.mesh})"

    # What a kernel provides.
    @classmethod
    def available(cls) -> bool:
        """Whether the kernel can run here (e.g. its package is installed); "auto" skips it otherwise."""
        return True

    @classmethod
    def check_table(cls, shape: tuple[int, int, int]) -> None:
        """ValueError when one int32 table of ``shape`` does not fit this kernel (its memory, its indices)."""
        _check_table_memory(shape, cls.host_only)

    @classmethod
    def zeros(cls, shape: tuple[int, int, int]):
        """A zero (Q, S, S) int32 table of this kernel."""
        return jnp.zeros(shape, jnp.int32)

    @classmethod
    def add(cls, low, pre, post, motor, weight, *, n_states: tuple[int, ...], n_motors: int, mesh=None):
        """``low`` + the batch's counts (``weight`` None: each saccade once); consumes ``low``.

        The batch's shapes, dtypes and weights are checked by the callers; an entry with an
        out-of-range motor or state must never be written outside ``low``, and a padded row
        (motor = Q, weight 0) must count nothing.
        """
        raise NotImplementedError

    def _zeros(self):
        return self.zeros(self.shape)

    def _add(self, low, pre, post, motor, weight):
        """low + the batch's counts (``weight`` may be None); consumes ``low``."""
        return self.add(low, pre, post, motor, weight, n_states=self.n_states, n_motors=self.n_motors,
                        mesh=self.mesh)

    # The interface.
    def init(self) -> CountsState:
        """Zero totals."""
        zeros = self._zeros()
        xp = np if isinstance(zeros, np.ndarray) else jnp
        # zeros, not zeros_like: NumPy's zeros_like writes every page, while the high words stay
        # untouched (and so not resident) until a count carries.
        return CountsState(zeros, xp.zeros(zeros.shape, zeros.dtype), xp.zeros((), xp.int32))

    def update(
        self, state: CountsState, pre: Array, post: Array, motor: Array, *, weight: Array | None = None,
        n_valid: int | None = None, validate: bool = True,
    ) -> CountsState:
        """Add a batch of transitions to the totals.

        The state's buffers are consumed (donated, or updated in place on numba): do not
        reuse ``state`` afterwards.

        Args:
          state: from :meth:`init`, :meth:`restore` or a previous update.
          pre, post: (T, A) integer states; motor: (T,) integer saccades.
          weight: optional (T,) integers in [0, 2^31 - 1]: saccade t counts ``weight[t]`` times.
          n_valid: rows from ``n_valid`` on are padding of a fixed-size batch (motor = Q,
            which every kernel ignores, e.g. a ragged last chunk). Only without ``weight``
            and ``validate`` (padding would not pass validation).
          validate: check the values of the states and motors (skip only for trusted,
            internal data). Shapes, dtypes and weights are always checked. Without it, an
            out-of-range entry is never written outside the table, but with the numba
            kernel an out-of-range state that stays inside the table counts in another
            RF's cell. An empty batch (T = 0) is a no-op. Under ``jit`` only shapes and
            dtypes can be checked, and out-of-range entries are dropped (see
            :func:`transition_counts`).

        Returns:
          The new :class:`CountsState`.

        Raises:
          ValueError: as :func:`validate_transitions`, for a total weight of 2^30 or more,
            for a cell whose total has reached 2^61 (see :meth:`restore`), and for the numba
            kernel under a trace.
        """
        padded = n_valid is not None and n_valid < int(pre.shape[0])
        if padded and (validate or weight is not None or n_valid < 0):
            raise ValueError(f"n_valid = {n_valid} marks padding, which needs validate=False and no weight.")
        if validate:
            validate_transitions(pre, post, motor, n_states=self.n_states, n_motors=self.n_motors, allow_empty=True,
                                 weight=weight)
        else:
            check_structure(pre, post, motor, self.n_states, self.n_motors, True, weight)
        traced = any(isinstance(x, jax.core.Tracer) for x in (pre, post, motor, weight, *state))
        if traced and not self.jittable:
            raise ValueError(f"the {self.name} backend counts concrete host arrays and cannot run under jit or "
                             f"vmap; use counter(..., backend='scatter') or 'onehot'.")
        t = int(pre.shape[0])
        if padded and self.host_only:  # the host kernel just reads fewer rows
            pre, post, motor, t = pre[:n_valid], post[:n_valid], motor[:n_valid], int(n_valid)
        if t == 0:
            return state
        if weight is None:
            total = t if n_valid is None else min(t, int(n_valid))
        elif isinstance(weight, jax.core.Tracer):
            total = _saturating_sum(jnp.maximum(_to_int32(weight), 0))
        else:
            total = total_weight(weight)
        if not isinstance(total, jax.core.Tracer) and total >= _CARRY_LIMIT:
            raise ValueError(f"at most 2^30 - 1 transitions (total weight) per update; got {total}.")
        state = self._carry_before(state, total, traced)
        low = self._add(state.low, pre, post, motor, weight)
        return CountsState(low, state.high, state.since_carry + jnp.minimum(total, _CARRY_LIMIT - 1) if traced
                           else np.asarray(int(state.since_carry) + total, np.int32))

    def _carry_before(self, state: CountsState, total, traced: bool) -> CountsState:
        """The state with its low words carried into the high words when adding ``total``
        could take a cell of ``low`` past 2^31 - 1."""
        def carry(s):
            xp = np if isinstance(s.low, np.ndarray) else jnp
            return CountsState(s.low & (_CARRY_LIMIT - 1), s.high + (s.low >> _CARRY_BITS), xp.zeros((), xp.int32))

        if not traced:
            if int(state.since_carry) + total < _CARRY_LIMIT:
                return state
            xp = np if isinstance(state.low, np.ndarray) else jnp
            if bool(xp.any(state.high > INT32_MAX - (state.low >> _CARRY_BITS))):  # the high word would wrap
                raise ValueError("a total has reached 2^61, past what the int32 high words of CountsState carry; "
                                 "totals must stay below 2^61 (restore takes at most 2^60).")
            return carry(state)
        need = state.since_carry + jnp.minimum(total, _CARRY_LIMIT - 1) >= _CARRY_LIMIT  # no int32 overflow
        return jax.lax.cond(need, carry, lambda s: CountsState(*(jnp.asarray(v) for v in s)), state)

    def update_mapped(
        self, state: CountsState, states: np.ndarray, motor: np.ndarray, y: np.ndarray, x: np.ndarray,
        weight: np.ndarray, shifts: np.ndarray, *, block: int,
    ) -> CountsState:
        """Add weighted saccades whose states are looked up in a state map (trusted input).

        Saccade ``t`` (``weight[t]`` times) goes from position ``(y[t], x[t])`` to that plus
        ``shifts[motor[t]]``, and ``states[p]`` holds every RF's state at position ``p``: the
        same totals as :meth:`update` with ``pre = states[y, x]``, ``post`` the states at the
        shifted positions and ``validate=False``, in batches of ``block`` rows. Consumes ``state``.

        Args:
          state: as :meth:`update`.
          states: (PH, PW, A) integer states (e.g. :func:`~sensorimotor_jax.exploration.state_map`).
          motor, y, x, weight: (T,) integers: saccade, pre-saccadic row and column, multiplicity
            (every post-saccadic position inside the map).
          shifts: (Q, 2) integer displacement of each saccade, in positions.
          block: rows per batch (each batch's total weight below 2^30).

        Returns:
          The new :class:`CountsState`.
        """
        return mapped_updates(self.update, state, states, motor, y, x, weight, shifts, block=block)

    def total(self, state: CountsState, *, narrow: bool = False) -> np.ndarray:
        """The exact totals as a (Q, S, S) NumPy array of its own: int64, or with ``narrow``
        int32 while every high word is zero (the low words then hold the totals: a copy of
        them, half the memory and no int64 temporaries; e.g. for a checkpoint)."""
        high = host_array(state.high)
        carried = bool(high.any())  # zero until the first carry: no int64 temporaries then
        if narrow and not carried:
            return np.array(host_array(state.low), np.int32)
        total = host_array(state.low).astype(np.int64)
        if carried:
            total += high.astype(np.int64) << _CARRY_BITS
        return total

    def n_seen(self, state: CountsState) -> int:
        """The saccades counted (their total weight): every one adds a count to each A x A block."""
        n0 = self.n_states[0]
        low = int(np.sum(host_array(state.low[:, :n0, :n0]), dtype=np.int64))
        return low + (int(np.sum(host_array(state.high[:, :n0, :n0]), dtype=np.int64)) << _CARRY_BITS)

    def restore(self, total: np.ndarray) -> CountsState:
        """A state holding given (Q, S, S) integer totals, in [0, 2^60] (to resume a run).

        A state holds totals below 2^61 (its int32 high words); the bound 2^60 leaves room for
        2^60 more transitions. Past 2^61 the next carry raises a ValueError instead of wrapping
        (under ``jit`` it cannot be checked).
        """
        total = np.asarray(total)
        if total.ndim != 3 or total.shape != self.shape:
            raise ValueError(f"total must have shape (Q, S, S) = {self.shape}; got {total.shape}.")
        if not is_int_dtype(total.dtype):
            raise ValueError(f"total must be an integer array; got dtype {total.dtype}.")
        self.check_table(self.shape)  # before the scan and the int64 copy of a table it cannot hold
        if total.size and (int(total.min()) < 0 or int(total.max()) > _MAX_RESTORE):
            bad = tuple(int(i) for i in np.argwhere((total < 0) | (total > _MAX_RESTORE))[0])
            raise ValueError(f"total{list(bad)} = {int(total[bad])} is not a count in [0, 2^60] (a state holds "
                             f"totals below 2^61; 2^60 leaves room for 2^60 more transitions).")
        total = total.astype(np.int64)
        state = self.init()
        low = (total & (_CARRY_LIMIT - 1)).astype(np.int32)
        high = (total >> _CARRY_BITS).astype(np.int32)
        if not isinstance(state.low, np.ndarray):
            low, high = jnp.asarray(low), jnp.asarray(high)
            if self.mesh is not None:
                place = jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec())
                low, high = jax.device_put(low, place), jax.device_put(high, place)
        # Cells of low are below 2^30: a full carry budget is left.
        return CountsState(low, high, state.since_carry)


BACKENDS: dict[str, type[Counter]] = {}
"""The counting backends by name, in the order ``"auto"`` considers them (see :func:`register_backend`)."""


def register_backend(cls: type[Counter]) -> type[Counter]:
    """Add a :class:`Counter` subclass to :data:`BACKENDS` under its ``name`` (a class decorator).

    Raises:
      ValueError: for a class that is not a Counter, or a name that is empty or ``"auto"``.
    """
    if not (isinstance(cls, type) and issubclass(cls, Counter)):
        raise ValueError(f"a counting backend must be a Counter subclass; got {cls!r}.")
    if not isinstance(cls.name, str) or cls.name in ("", "auto"):
        raise ValueError(f"a counting backend needs a name other than '' and 'auto'; {cls.__name__} has {cls.name!r}.")
    BACKENDS[cls.name] = cls
    return cls


def mapped_updates(update: Callable, state, states: np.ndarray, motor: np.ndarray, y: np.ndarray, x: np.ndarray,
                   weight: np.ndarray, shifts: np.ndarray, *, block: int):
    """:meth:`Counter.update_mapped` through any ``update(state, pre, post, motor, weight=, validate=)``
    (a counter's, or a streamed run's spool's): each batch of ``block`` rows gathered from the map
    ``states`` and added with ``validate=False``. Arguments as :meth:`Counter.update_mapped`'s;
    returns the new state."""
    shifts = np.asarray(shifts)
    for b in range(0, len(motor), block):
        sl = slice(b, b + block)
        m, yb, xb = motor[sl], y[sl], x[sl]
        sh = shifts[m]
        state = update(state, states[yb, xb], states[yb + sh[:, 0], xb + sh[:, 1]], m, weight=weight[sl],
                       validate=False)
    return state


@register_backend
class NumbaCounter(Counter):
    """The compiled CPU loop, one thread per pre-saccadic RF; the table is a NumPy array
    updated in place (so ``update`` consumes the state). Not jittable, not sharded."""

    name = "numba"
    jittable = False
    host_only = True
    shardable = False
    default_on = ("cpu",)
    needs_warmup = True

    @classmethod
    def available(cls) -> bool:
        return _numba_available()

    @classmethod
    def zeros(cls, shape):
        return np.zeros(shape, np.int32)

    @classmethod
    def add(cls, low, pre, post, motor, weight, *, n_states, n_motors, mesh=None):
        return _numba_add(low, pre, post, motor, weight, n_states=n_states)

    def _zeros(self):
        _numba_kernel()  # load it now, e.g. while the device computes something else
        return super()._zeros()

    def update_mapped(self, state, states, motor, y, x, weight, shifts, *, block):
        # The map's global indices once, then each batch's rows taken from it into two reused
        # buffers: no (T, A) pre/post gathers, no offsets added per batch (NOTES.md v17).
        states = np.asarray(states)
        if states.ndim != 3 or states.shape[2] != len(self.n_states):
            raise ValueError(f"states must have shape (PH, PW, A) with A = {len(self.n_states)}; got {states.shape}.")
        ph, pw, n_rf = states.shape
        off = state_offsets(self.n_states)
        # uint16 indices where every one fits: half the bytes the kernel streams (~10% faster).
        narrow = states.size and int(states.min()) >= 0 and int(states.max()) + int(off[-1]) < 2**16
        index = np.add(states, off, dtype=np.uint16 if narrow else np.int32, casting="unsafe").reshape(ph * pw, n_rf)
        motor, weight = np.ascontiguousarray(motor, np.int32), np.ascontiguousarray(weight, np.int32)
        y, x, sh = np.asarray(y, np.int64), np.asarray(x, np.int64), np.asarray(shifts, np.int64)[motor]
        src, dst = y * pw + x, (y + sh[:, 0]) * pw + (x + sh[:, 1])
        step = min(len(motor), block)
        rows, cols = np.empty((step, n_rf), index.dtype), np.empty((step, n_rf), index.dtype)
        kernel = _numba_kernel()
        low = state.low if isinstance(state.low, np.ndarray) else np.array(state.low)
        state = CountsState(low, state.high, state.since_carry)
        for b in range(0, len(motor), step):
            n = min(step, len(motor) - b)
            total = total_weight(weight[b : b + n])
            if total >= _CARRY_LIMIT:
                raise ValueError(f"at most 2^30 - 1 transitions (total weight) per update; got {total}.")
            state = self._carry_before(state, total, False)
            np.take(index, src[b : b + n], axis=0, out=rows[:n])
            np.take(index, dst[b : b + n], axis=0, out=cols[:n])
            kernel(rows[:n], cols[:n], motor[b : b + n], weight[b : b + n], state.low)
            state = CountsState(state.low, state.high, np.asarray(int(state.since_carry) + total, np.int32))
        return state


@register_backend
class OnehotCounter(Counter):
    """Multi-hot bf16 matrix products with float32 accumulation (the matrix units), in
    chunks of rows that keep every sum exact; jittable, and sharded over ``mesh``."""

    name = "onehot"
    default_on = ("accelerator",)

    @staticmethod
    def _local_add(low, pre, post, motor, w, *, n_states, n_motors, n_digits):
        """One device's share (chunked inside: exact whatever a device's number of rows)."""
        return _onehot_add(low, pre, post, motor, w, n_states=n_states, n_motors=n_motors, n_digits=n_digits)

    @classmethod
    def add(cls, low, pre, post, motor, weight, *, n_states, n_motors, mesh=None):
        pre, post, motor, w, n_digits = _device_batch(pre, post, motor, weight)
        if mesh is not None and mesh.size > 1:
            return _sharded(cls._local_add, low, pre, post, motor, w, n_states=n_states, n_motors=n_motors,
                            mesh=mesh, n_digits=n_digits)
        return _onehot_add(low, pre, post, motor, None if weight is None else w, n_states=n_states,
                           n_motors=n_motors, n_digits=n_digits)


@register_backend
class ScatterCounter(Counter):
    """Plain JAX scatter-add: the portable reference; jittable, and sharded over ``mesh``."""

    name = "scatter"
    default_on = ("cpu",)

    @classmethod
    def check_table(cls, shape):
        super().check_table(shape)
        if int(np.prod(shape, dtype=np.int64)) >= 2**30:
            raise ValueError(
                f"counts of shape {shape} have 2^30 cells or more, past the scatter kernel's int32 flat index "
                f"(with room for dropped entries); use backend='numba' (CPU) or 'onehot'."
            )

    @staticmethod
    def _local_add(low, pre, post, motor, w, *, n_states, n_motors, n_digits):
        return _scatter_add(low, pre, post, motor, w, n_states=n_states, n_motors=n_motors)

    @classmethod
    def add(cls, low, pre, post, motor, weight, *, n_states, n_motors, mesh=None):
        pre, post, motor, w, n_digits = _device_batch(pre, post, motor, weight)
        if mesh is not None and mesh.size > 1:
            return _sharded(cls._local_add, low, pre, post, motor, w, n_states=n_states, n_motors=n_motors,
                            mesh=mesh, n_digits=n_digits)
        return _scatter_add(jnp.asarray(low), pre, post, motor, w, n_states=n_states, n_motors=n_motors)

    def _zeros(self):
        self.check_table(self.shape)
        return super()._zeros()


def counter(
    n_states: Sequence[int], n_motors: int, *, backend: str = "auto", mesh: jax.sharding.Mesh | None = None
) -> Counter:
    """The :class:`Counter` of a kernel, for RFs with ``n_states`` states and ``n_motors`` saccades.

    Args:
      n_states: A positive ints.
      n_motors: Q >= 1.
      backend: ``"auto"`` or a name in :data:`BACKENDS` (``"auto"``: :func:`default_backend`, or scatter /
        onehot on a mesh of several devices).
      mesh: a 1-D device mesh (see :func:`~sensorimotor_jax.distributed.device_mesh`) to split every batch's saccades
        over (not with ``"numba"``, which runs on the host).

    Raises:
      ValueError: for bad sizes, an unknown backend, or numba on a mesh.
    """
    n_states = as_sizes(n_states)
    n_motors = as_n_motors(n_motors)
    kind = _resolve(backend, mesh)
    if mesh is not None and mesh.size == 1:
        mesh = None
    return kind(n_states, n_motors, mesh)
