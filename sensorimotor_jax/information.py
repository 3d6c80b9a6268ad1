"""Predictive model P(s^b | s^a, m_q) and normalised mutual information, from counts.

All functions take the (Q, S, S) counts of :func:`sensorimotor_jax.transition_counts`
and the per-RF numbers of states, and are jittable with ``n_states`` static.

Counts must be non-negative integers below 2^63 (an integer array, or a float array
holding whole numbers, as the pipeline's float32 totals). A concrete array that is not
is refused with a ``ValueError``; under ``jit`` the values are unknown and only the
shape and dtype are checked, so the caller vouches for them there. Every block of one
saccade must have the same marginals (true of any table from ``transition_counts``):
the marginals are read from the blocks of RF 0.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from sensorimotor_jax.count_checks import as_int, as_sizes, check_count_values
from sensorimotor_jax.program_cache import stage

__all__ = [
    "normalized_mutual_information",
    "predictive_model",
    "predictive_block",
    "membership",
]


def membership(n_states: Sequence[int]) -> np.ndarray:
    """(S, A) float32 0/1 matrix: which RF each global state belongs to."""
    n_states = as_sizes(n_states)
    rf = np.repeat(np.arange(len(n_states)), n_states)
    return (rf[:, None] == np.arange(len(n_states))[None, :]).astype(np.float32)


def _check_counts(counts, n_states) -> tuple[int, ...]:
    """Checked ``n_states``; raise ValueError for a bad shape, and as :func:`check_count_values`
    (and for lazy :class:`~sensorimotor_jax.streaming.StreamedCounts`, which are read per saccade)."""
    from sensorimotor_jax.streaming import count_table

    if not count_table(counts).in_memory:
        raise ValueError(f"counts is a StreamedCounts {counts.shape} (a streamed run's counts store, read lazily), "
                         f"which this function does not read whole: pass the saccades you need as an array, "
                         f"np.asarray(counts[q0:q1]), slab by slab (np.asarray(counts) reads the whole table).")
    n_states = _check_shape(counts, n_states)
    check_count_values(counts)
    return n_states


def _check_shape(counts, n_states) -> tuple[int, ...]:
    """Checked ``n_states``; raise ValueError unless ``counts`` is (Q, S, S) with S = sum(n_states)."""
    n_states = as_sizes(n_states)
    s = int(sum(n_states))
    if getattr(counts, "ndim", None) != 3 or counts.shape[1:] != (s, s):
        raise ValueError(
            f"counts must have shape (Q, S, S) with S = sum(n_states) = {s}; "
            f"got {getattr(counts, 'shape', type(counts).__name__)}."
        )
    return n_states


def normalized_mutual_information(
    counts: Int[Array, "q s s"], *, n_states: Sequence[int]
) -> Float[Array, "q rf rf"]:
    """Normalised mutual information of every block (q, a, b).

    ``mi[q, a, b] = (H(S^b | m_q) - H(S^b | S^a, m_q)) / H(S^b | m_q)``, with every
    probability estimated from the counts of saccade q (plug-in estimates, natural log;
    the ratio does not depend on the base). It is 0 where H(S^b | m_q) = 0 (RF b never
    changes under q) and for saccades never performed. Never NaN.

    Computed as sum_ij p_ij log(p_ij / (p_i p_j)) term by term, with the ratio formed
    before the log, which keeps float32 accurate to about 1e-7.

    Args:
      counts: (Q, S, S) non-negative integer counts.
      n_states: A ints (static under jit).

    Returns:
      (Q, A, A) float32.
    """
    n_states = _check_counts(counts, n_states)
    # float32 on the host for NumPy input: without 64-bit JAX an int64 array would wrap.
    return _nmi(counts.astype(jnp.float32), n_states=n_states)


@functools.partial(stage, static_argnames="n_states")
def _nmi(n, *, n_states):
    """normalized_mutual_information of checked float32 counts (one program per shape)."""
    member = jnp.asarray(membership(n_states))  # (S, A)
    first = n_states[0]
    # Marginals: every RF has exactly one state per saccade, so any block gives them.
    row = jnp.sum(n[:, :, :first], axis=2)  # (Q, S): n_i
    col = jnp.sum(n[:, :first, :], axis=1)  # (Q, S): n_j
    total = jnp.sum(row[:, :first], axis=1)  # (Q,)
    safe_total = jnp.maximum(total, 1.0)
    ratio = (n / jnp.maximum(row, 1.0)[:, :, None]) * (safe_total[:, None, None] / jnp.maximum(col, 1.0)[:, None, :])
    terms = jnp.where(n > 0, n * jnp.log(jnp.where(n > 0, ratio, 1.0)), 0.0)
    mi = jnp.einsum("sa,qst,tb->qab", member, terms, member) / safe_total[:, None, None]
    p_col = col / safe_total[:, None]
    h_col = -jnp.where(col > 0, p_col * jnp.log(jnp.where(col > 0, p_col, 1.0)), 0.0)
    h_b = h_col @ member  # (Q, A)
    # H(S^b | m_q) is exactly 0 when only one state of b occurs; test that on the counts,
    # because float32 rounding of large counts leaves a spurious ~1e-7 entropy there.
    n_seen = (col > 0).astype(jnp.float32) @ member  # (Q, A): states of b seen after q
    h_b = jnp.where((n_seen > 1) & (h_b > 1e-12), h_b, 0.0)
    out = jnp.where(h_b[:, None, :] > 0, mi / jnp.where(h_b > 0, h_b, 1.0)[:, None, :], 0.0)
    return jnp.clip(out, 0.0, 1.0)


def predictive_model(counts: Int[Array, "q s s"], *, n_states: Sequence[int]) -> Float[Array, "q s s"]:
    """P(s^b_j | s^a_i, m_q) for every block, rows normalised within each block.

    A row never observed (state i of RF a never seen before saccade q) has no estimate;
    it holds the uniform distribution 1 / N^b over RF b's states (maximum entropy), so
    every row of every block sums to 1 and nothing is NaN.

    Args:
      counts: (Q, S, S) non-negative integer counts.
      n_states: A ints (static under jit).

    Returns:
      (Q, S, S) float32 conditional probabilities.
    """
    n_states = _check_counts(counts, n_states)
    return _predictive(counts.astype(jnp.float32), n_states=n_states)


@functools.partial(stage, static_argnames="n_states")
def _predictive(n, *, n_states):
    """predictive_model of checked float32 counts."""
    row = jnp.sum(n[:, :, : n_states[0]], axis=2, keepdims=True)  # (Q, S, 1)
    uniform = jnp.asarray(np.repeat(1.0 / np.asarray(n_states, np.float32), n_states))  # (S,)
    return jnp.where(row > 0, n / jnp.maximum(row, 1.0), uniform[None, None, :])


def predictive_block(
    counts: Int[Array, "q s s"], q: int, a: int, b: int, *, n_states: Sequence[int]
) -> Float[Array, "na nb"]:
    """Block (q, a, b) of :func:`predictive_model`: an (N^a, N^b) row-stochastic matrix.

    Args:
      counts: (Q, S, S) non-negative integer counts.
      q, a, b: saccade in [0, Q) and RFs in [0, A).
      n_states: A ints.

    Returns:
      (N^a, N^b) float32; rows never observed hold 1 / N^b. For host counts (a NumPy array, or a
      streamed table's blocks) a NumPy array with the same values, computed on the host: each
      block shape would otherwise be its own few device programs.
    """
    n_states = _check_shape(counts, n_states)
    traced_q = isinstance(q, jax.core.Tracer)
    for name, v, n in (("q", q, counts.shape[0]), ("a", a, len(n_states)), ("b", b, len(n_states))):
        if not (name == "q" and traced_q) and not 0 <= as_int(v, name) < n:
            raise ValueError(f"{name} = {v} is out of range [0, {n}).")
    q = q if traced_q else as_int(q, "q")  # 1.0 indexes as 1
    a, b = as_int(a, "a"), as_int(b, "b")
    off = np.concatenate([[0], np.cumsum(n_states)])
    block = counts[q, off[a] : off[a + 1], off[b] : off[b + 1]]
    check_count_values(block[None], (0 if traced_q else int(q), int(off[a]), int(off[b])))
    if isinstance(block, np.ndarray) and block.size and block.sum(axis=1, dtype=np.float64).max() < 2**24:
        # Whole numbers whose row sums stay below 2^24: every float32 partial sum is exact in any order.
        # XLA divides by a broadcast row as it multiplies by the row's reciprocal (a row that needs no
        # broadcast, N^b = 1, it divides by); so does this, bit for bit.
        block = block.astype(np.float32)
        total = block.sum(axis=1, keepdims=True)
        row = np.maximum(total, np.float32(1.0))
        p = block / row if block.shape[1] == 1 else block * (np.float32(1.0) / row)
        return np.where(total > 0, p, np.float32(1.0 / n_states[b]))
    block = block.astype(jnp.float32)
    row = jnp.sum(block, axis=1, keepdims=True)
    return jnp.where(row > 0, block / jnp.maximum(row, 1.0), 1.0 / n_states[b])
