"""numba CPU kernel for transition counts (imported lazily; numba is optional at import)."""

import numba
import numpy as np

TILE = 32768  # saccades per tile: a tile of ``cols`` stays in cache while every RF reads it


@numba.njit(parallel=True, cache=True, nogil=True)
def count_rows(rows, cols, motor, weight, out):
    """out[motor[t], rows[t, a], cols[t, b]] += weight[t] for all t, a, b, in place.

    One thread per pre-saccadic RF a: thread a only touches rows ``rows[:, a]``, a
    (Q, N^a, S) slab of ``out`` that stays in cache, so no two threads write the same
    cell. Saccades are walked in tiles so that each tile of ``cols`` is read from cache
    by all the RFs' threads rather than from memory once per RF.

    Bounds-safe whatever it is given: an index outside ``out`` (motor not in [0, Q), a
    row or column not in [0, S), negative included) skips that write, so padded rows
    (motor = Q) count nothing and nothing is ever written outside ``out``. Each index is
    compared once as an unsigned number, which also spares numba's negative-index
    wraparound.

    Args:
      rows, cols: (T, A) int32 (or uint16) global state indices (state + offset of its RF).
      motor: (T,) int32 saccade indices.
      weight: (T,) int32 times each transition is counted (ones for plain counts).
      out: (Q, S, S) int32 accumulator, updated in place.
    """
    t_len, n_rf = rows.shape
    n_q, n_row, n_col = out.shape
    for start in range(0, t_len, TILE):
        stop = min(start + TILE, t_len)
        for a in numba.prange(n_rf):
            for t in range(start, stop):
                m = np.uint32(motor[t])
                r = np.uint32(rows[t, a])
                if m >= n_q or r >= n_row:
                    continue
                w = weight[t]
                slab = out[m, r]
                for b in range(n_rf):
                    c = np.uint32(cols[t, b])
                    if c < n_col:
                        slab[c] += w
    return out


def _warmup():
    """One call on a single saccade per index dtype (int32; uint16, the state maps'), which
    loads (or compiles) the kernel."""
    out = np.zeros((1, 2, 2), np.int32)
    for dtype in (np.int32, np.uint16):
        one = np.zeros((1, 1), dtype)
        count_rows(one, one, np.zeros(1, np.int32), np.ones(1, np.int32), out)
