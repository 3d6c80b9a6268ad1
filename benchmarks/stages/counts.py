"""Stage ``counts``: :func:`transition_counts` and the pipeline's ``Counter.update`` path vs the
blocked NumPy bincount, on realistic states (from the exploration) and on random ones; the
numba kernel alone; and the other backends at a smaller size."""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np

from benchmarks import lean_numpy_pipeline as lean
from benchmarks.context import TARGETS, Context
from benchmarks.timing import StageTimer
from sensorimotor_jax.counts import counter, transition_counts, validate_transitions


def bench(ctx: Context, timer: StageTimer) -> None:
    s = ctx.sizes
    n_states, q = ctx.n_states, len(ctx.saccades)
    pre, post, motor = ctx.states()
    _variants(ctx, timer, pre, post, motor, realistic=True)
    rng = np.random.default_rng(3)
    t = pre.shape[0]
    limits = np.asarray(n_states)
    rpre = (rng.random((t, len(n_states))) * limits).astype(np.int32)
    rpost = (rng.random((t, len(n_states))) * limits).astype(np.int32)
    rmot = rng.integers(0, q, t).astype(np.int32)
    _variants(ctx, timer, rpre, rpost, rmot, realistic=False)
    del rpre, rpost, rmot
    # The other backends on a slice of the realistic states.
    for backend, t_small in (("scatter", s.scatter_t), ("onehot", s.onehot_t)):
        t_small = min(t_small, t)
        sl = slice(0, t_small)
        p, o, m = jnp.asarray(pre[sl]), jnp.asarray(post[sl]), jnp.asarray(motor[sl])
        ours, base = timer.pair(
            lambda p=p, o=o, m=m, backend=backend: transition_counts(p, o, m, n_states=n_states, n_motors=q,
                                                                     backend=backend),
            lambda sl=sl: lean.blocked_bincount_counts(pre[sl], post[sl], motor[sl], n_states=n_states, n_motors=q),
            repeats=1)
        exact = bool(np.array_equal(np.asarray(ours["out"], np.int64), base["out"]))
        timer.row(f"  [realistic] transition_counts({backend}) at T={t_small}, scaled to 1e6", ours, base,
                  per=1e6 / t_small, baseline="blocked np.bincount, same T", checks={"exact": exact})


def _variants(ctx: Context, timer: StageTimer, pre, post, motor, *, realistic: bool) -> None:
    s = ctx.sizes
    n_states, q = ctx.n_states, len(ctx.saccades)
    t = pre.shape[0]
    per = 1e6 / t
    tag = "[realistic]" if realistic else "[random]"
    ours, base = timer.pair(
        lambda: transition_counts(pre, post, motor, n_states=n_states, n_motors=q),
        lambda: lean.blocked_bincount_counts(pre, post, motor, n_states=n_states, n_motors=q),
        repeats=s.heavy_repeats)
    ref = base["out"]
    if realistic:
        ctx.keep(counts=ref)
    bname = f"blocked np.bincount, one (a,.) row block per call, {lean.COUNT_BLOCK} saccades per block"
    timer.row(f"{tag} transition_counts(auto), validated, one call, per 1e6", ours, base, per=per, baseline=bname,
              checks={"exact": bool(np.array_equal(np.asarray(ours["out"], np.int64), ref))},
              target=TARGETS["counts"])

    def pipeline_path():
        c = counter(n_states, q)
        state = c.init()
        for st in range(0, t, s.chunk_size):
            sl = slice(st, st + s.chunk_size)
            state = c.update(state, pre[sl], post[sl], motor[sl], validate=False)
        return c.total(state)

    ours_p = timer.one(pipeline_path, repeats=s.heavy_repeats)
    timer.row(f"  {tag} Counter.update per {s.chunk_size} chunk (pipeline path), per 1e6", ours_p, base, per=per,
              baseline=bname, checks={"exact": bool(np.array_equal(ours_p["out"], ref))}, target=TARGETS["counts"])
    if realistic:
        v = timer.one(lambda: validate_transitions(pre, post, motor, n_states=n_states, n_motors=q),
                      repeats=s.heavy_repeats)
        timer.row(f"  {tag} validate_transitions alone, per 1e6", v, None, per=per, note="part of transition_counts")
    try:
        from sensorimotor_jax._kernels.numba_counts import count_rows
    except ImportError as e:  # pragma: no cover - numba missing
        timer.row("  numba kernel", {"steady_s": float("nan"), "compile_s": 0, "first_s": 0}, None,
                  note=f"unavailable: {e}")
        return
    off = ctx.layout.state_offsets.astype(np.int32)
    rows_i = np.ascontiguousarray(pre + off[None])
    cols_i = np.ascontiguousarray(post + off[None])
    s_tot = ctx.layout.total_states
    ones = np.ones(len(motor), np.int32)

    def kernel():
        return count_rows(rows_i, cols_i, motor, ones, np.zeros((q, s_tot, s_tot), np.int32))

    k = timer.one(kernel, repeats=s.heavy_repeats)
    timer.row(f"  {tag} numba count_rows kernel alone, per 1e6", k, base, per=per, baseline=bname,
              checks={"exact": bool(np.array_equal(k["out"], ref)),
                      "ns_per_increment_per_core": k["steady_s"] / (t * 49 * 49) * 1e9 * os.cpu_count()})

    # As Counter.update_mapped feeds it (the pipeline's state-map path): rows in increasing motor
    # order (a tally's nonzero cells) and uint16 indices (every one below 2^16 here).
    order = np.argsort(motor, kind="stable")
    rows_u, cols_u, motor_s = rows_i[order].astype(np.uint16), cols_i[order].astype(np.uint16), motor[order]

    def kernel_mapped():
        return count_rows(rows_u, cols_u, motor_s, ones, np.zeros((q, s_tot, s_tot), np.int32))

    k = timer.one(kernel_mapped, repeats=s.heavy_repeats)
    timer.row(f"  {tag} numba count_rows kernel, uint16 indices in motor order (as update_mapped), per 1e6", k, base,
              per=per, baseline=bname, checks={"exact": bool(np.array_equal(k["out"], ref))},
              target={**TARGETS["counts"], "steady_max_s": 1.2}, note="issue 23's counting goal: <= 1.2 s per 1e6")
