"""Slab counting of a streamed run against its floor, in one process (issue 21 section 2).

For the 11x11, 15x15 and 21x21 layouts (``conf/retina/r*.yaml``, ``saccades="all"``) and
random transitions (states uniform per RF, motors uniform over Q):

* **ours**: :class:`~sensorimotor_jax.streaming.Spool` writes in chunks of the
  exploration's ``chunk_size`` (``Spool.update``, ``validate=False`` as the exploration
  calls it), then :func:`~sensorimotor_jax.streaming.count_slabs` (numba) over every slab at
  the slab size the app picks (``choose_slab_size``, ``run.counts_memory_gb`` = 1.0): timed as
  spool write, spool read-back (``Spool.read``) and counting (the rest of ``count_slabs``);
* **floor**: one ``@njit`` loop per slab doing the same increments
  (``table[q - q0, off[a] + pre[t, a], off[b] + post[t, b]] += 1``) on the same transitions
  held in memory, grouped by slab, into one reused int32 table (zeroed per slab): no checks,
  no I/O, no int64 totals. Threads: ``prange`` over the pre-saccadic RF ``a``, as ours.

The two alternate slab by slab (ours, floor, ours, ...), and each slab's tables must be
equal (exit 1 otherwise). Increments = transitions x A^2. Compile (numba's) is kept out:
both kernels are called once on a tiny input first, and that time is reported on its own.

    python -m benchmarks.counting_floor [--quick] [--saccades 11=1e6,15=4e5,21=2e5] [--grids 11,15]

Writes ``benchmarks/results/<tag>.json`` and ``.csv`` (tag ``counting-floor``, or
``counting-floor-quick``).
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DEFAULT_SACCADES = {11: 1_000_000, 15: 400_000, 21: 200_000}
QUICK_SACCADES = {11: 40_000, 15: 20_000, 21: 4_000}
QUICK_MAX_SLABS = 3
COUNTS_MEMORY_GB = 1.0  # run.counts_memory_gb's default
CHUNK_SIZE = 20_000  # exploration.chunk_size's default


def layout_of(grid: int):
    """The :class:`RetinaLayout` the app builds from ``conf/retina/r<grid>.yaml``."""
    import hydra
    from omegaconf import OmegaConf

    return hydra.utils.instantiate(OmegaConf.load(ROOT / "conf" / "retina" / f"r{grid}.yaml"))


@functools.cache
def floor_kernel():
    """The floor: the increments and nothing else (compiled on first call)."""
    import numba

    @numba.njit(parallel=True, nogil=True)
    def floor_count(pre, post, motor, off, table):
        n, n_rf = pre.shape
        for a in numba.prange(n_rf):
            oa = off[a]
            for t in range(n):
                row = table[motor[t], oa + pre[t, a]]
                for b in range(n_rf):
                    row[off[b] + post[t, b]] += 1

    return floor_count


def random_transitions(rng, t: int, n_states, n_motors: int, motor_hi: int, chunk: int = CHUNK_SIZE):
    """(T, A) uint8 pre and post states, uniform per RF, and (T,) int32 motors uniform over [0, motor_hi)."""
    limits = np.asarray(n_states)
    pre, post = np.empty((t, len(limits)), np.uint8), np.empty((t, len(limits)), np.uint8)
    for b in range(0, t, chunk):
        n = min(chunk, t - b)
        pre[b : b + n] = rng.random((n, len(limits))) * limits
        post[b : b + n] = rng.random((n, len(limits))) * limits
    motor = rng.integers(0, min(motor_hi, n_motors), t).astype(np.int32)
    return pre, post, motor


def _warm(n_states, n_motors, workdir: Path) -> dict:
    """Compile / load both kernels on tiny input; their first-call times."""
    from sensorimotor_jax.counts import counter
    from sensorimotor_jax.streaming import Spool, count_slabs

    t0 = time.perf_counter()
    counter((2,), 1, backend="numba").init()  # loads the kernel: numba's on-disk cache, or a compile
    ours = time.perf_counter() - t0
    spool = Spool(workdir / "warm", n_states[:2], 2, 1)
    st = spool.init()
    one = np.zeros((1, 2), np.int32)
    st = spool.update(st, one, one, np.zeros(1, np.int32), validate=False)
    for _ in count_slabs(spool, st, backend="numba"):
        pass
    spool.remove()
    t0 = time.perf_counter()
    table = np.zeros((1, 2, 2), np.int32)
    floor_kernel()(np.zeros((1, 1), np.uint8), np.zeros((1, 1), np.uint8), np.zeros(1, np.int32),
                   np.zeros(1, np.int32), table)
    floor = time.perf_counter() - t0
    if table.sum() != 1:
        raise AssertionError("the floor kernel's warm-up counted wrong")
    return {"ours_first_call_s": ours, "floor_compile_s": floor}


def bench_layout(grid: int, n_saccades: int, *, workdir: Path, max_slabs: int | None, seed: int = 0,
                 chunk_size: int = CHUNK_SIZE) -> dict:
    """One layout: ours (spool write, read-back, counting) and the floor, slab by slab; tables checked equal."""
    from sensorimotor_jax.retina import saccade_set
    from sensorimotor_jax.streaming import Spool, choose_slab_size, count_slabs

    layout = layout_of(grid)
    n_states = tuple(int(n) for n in layout.rf_n_states)
    a, s = len(n_states), int(layout.total_states)
    q = len(saccade_set(layout, "all"))
    slab = choose_slab_size(q, s, int(COUNTS_MEMORY_GB * 2**30))
    n_slabs = -(-q // slab)
    used = n_slabs if max_slabs is None else min(n_slabs, max_slabs)
    motor_hi = min(q, used * slab)  # --max-slabs: motors uniform over the saccades of the first slabs
    rng = np.random.default_rng(seed + grid)
    pre, post, motor = random_transitions(rng, n_saccades, n_states, q, motor_hi)
    off = np.concatenate([[0], np.cumsum(n_states)[:-1]]).astype(np.int32)

    # The floor's input: the same transitions in memory, grouped by slab (untimed).
    bucket = motor // slab
    order = np.argsort(bucket, kind="stable")
    f_pre, f_post = pre[order], post[order]
    f_motor = (motor[order] - bucket[order] * slab).astype(np.int32)
    bounds = np.searchsorted(bucket[order], np.arange(n_slabs + 1))

    # Ours: the spool write, in the exploration's chunks (int32, as explore_chunk gives them).
    spool = Spool(workdir / f"spool_r{grid}", n_states, q, slab)
    state = spool.init()
    write_s = 0.0
    for b in range(0, n_saccades, chunk_size):
        p, o, m = (x[b : b + chunk_size] for x in (pre, post, motor))
        p, o = p.astype(np.int32), o.astype(np.int32)
        t0 = time.perf_counter()
        state = spool.update(state, p, o, m, validate=False)
        write_s += time.perf_counter() - t0
    del pre, post, motor
    spool_bytes = int(state.rows.sum()) * spool.record.itemsize

    read_s = [0.0]
    plain_read = spool.read

    def timed_read(st, k):
        t0 = time.perf_counter()
        out = plain_read(st, k)
        read_s[0] += time.perf_counter() - t0
        return out

    spool.read = timed_read
    floor = floor_kernel()
    table_f = np.zeros((slab, s, s), np.int32)
    table_f.fill(0)  # its pages faulted in now, once: the floor reuses one table
    slabs_ours, slabs_floor, zero_s, mismatched = [], [], 0.0, []
    gen = count_slabs(spool, state, backend="numba")
    try:
        for k in range(used):
            t0 = time.perf_counter()
            q0, q1, table = next(gen)
            slabs_ours.append(time.perf_counter() - t0)
            lo, hi = bounds[k], bounds[k + 1]
            t0 = time.perf_counter()
            table_f.fill(0)
            t1 = time.perf_counter()
            floor(f_pre[lo:hi], f_post[lo:hi], f_motor[lo:hi], off, table_f)
            t2 = time.perf_counter()
            slabs_floor.append(t2 - t0)
            zero_s += t1 - t0
            if (q0, q1) != spool.slab(k) or not np.array_equal(table, table_f):
                mismatched.append(k)
            del table
    finally:
        gen.close()
        spool.remove()
    n_counted = int(bounds[used])
    increments = n_counted * a * a
    ours_count_s = sum(slabs_ours)  # count_slabs: read-back + counting
    ours_total_s = write_s + ours_count_s
    floor_s = sum(slabs_floor)
    return {
        "grid": grid, "A": a, "S": s, "Q": q, "slab_size": slab, "n_slabs": n_slabs, "slabs_counted": used,
        "n_saccades": n_saccades, "n_counted": n_counted, "increments": increments, "chunk_size": chunk_size,
        "spool_bytes": spool_bytes, "exact": not mismatched, "mismatched_slabs": mismatched,
        "ours": {"write_s": write_s, "read_s": read_s[0], "count_s": ours_count_s - read_s[0],
                 "count_slabs_s": ours_count_s, "total_s": ours_total_s,
                 "increments_per_s": increments / ours_total_s,
                 "count_slabs_increments_per_s": increments / ours_count_s},
        "floor": {"total_s": floor_s, "zero_s": zero_s, "loop_s": floor_s - zero_s,
                  "increments_per_s": increments / floor_s},
        "ratio": floor_s / ours_total_s,  # ours / floor in increments per second
        "ratio_count_slabs": floor_s / ours_count_s,  # without the spool write
        "spool_io_share": (write_s + read_s[0]) / ours_total_s,
    }


def _parse_saccades(text: str) -> dict[int, int]:
    out = {}
    for part in text.split(","):
        grid, _, n = part.partition("=")
        out[int(grid)] = int(float(n))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help=f"small sizes, the first {QUICK_MAX_SLABS} slabs of each layout (< 1 min)")
    parser.add_argument("--grids", default="11,15,21", help="layouts (conf/retina/r<grid>.yaml)")
    parser.add_argument("--saccades", default=None,
                        help="saccades per layout, e.g. 11=1e6,15=4e5,21=2e5 (default those; --quick: "
                             + ",".join(f"{g}={n:g}" for g, n in QUICK_SACCADES.items()) + ")")
    parser.add_argument("--max-slabs", type=int, default=None,
                        help="count only the first N slabs (motors uniform over their saccades)")
    parser.add_argument("--chunk-size", type=int, default=CHUNK_SIZE, help="rows per Spool.update")
    parser.add_argument("--tag", default=None)
    parser.add_argument("--out-dir", default=str(HERE / "results"))
    args = parser.parse_args(argv)
    from benchmarks.suite import machine_info

    sizes = dict(QUICK_SACCADES if args.quick else DEFAULT_SACCADES)
    if args.saccades:
        sizes.update(_parse_saccades(args.saccades))
    max_slabs = args.max_slabs if args.max_slabs is not None else (QUICK_MAX_SLABS if args.quick else None)
    grids = [int(g) for g in args.grids.split(",")]
    tag = args.tag or ("counting-floor-quick" if args.quick else "counting-floor")
    meta = machine_info()
    meta.update(command="python -m benchmarks.counting_floor " + " ".join(argv if argv is not None else sys.argv[1:]),
                counts_memory_gb=COUNTS_MEMORY_GB, numba_threads=_numba_threads())
    rows = []
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="smj-floor-", dir=os.environ.get("SMJ_FLOOR_TMP")) as tmp:
        layout = layout_of(grids[0])
        meta["compile"] = _warm(tuple(layout.rf_n_states), 2, Path(tmp))
        print(f"[floor] load average {meta['loadavg_at_start']}; compile: {meta['compile']}", flush=True)
        for grid in grids:
            r = bench_layout(grid, sizes[grid], workdir=Path(tmp), max_slabs=max_slabs, chunk_size=args.chunk_size)
            rows.append(r)
            o, f = r["ours"], r["floor"]
            print(f"[floor] {grid}x{grid}: A={r['A']} S={r['S']} Q={r['Q']}, {r['slabs_counted']}/{r['n_slabs']} "
                  f"slabs of {r['slab_size']}, {r['n_counted']:.3g} saccades, {r['increments']:.3g} increments; "
                  f"ours {o['increments_per_s']:.3g}/s (write {o['write_s']:.2f} s, read {o['read_s']:.2f} s, "
                  f"count {o['count_s']:.2f} s), floor {f['increments_per_s']:.3g}/s (zero {f['zero_s']:.2f} s, "
                  f"loop {f['loop_s']:.2f} s); ratio ours/floor {r['ratio']:.3f} (count_slabs alone "
                  f"{r['ratio_count_slabs']:.3f}), spool I/O {100 * r['spool_io_share']:.1f}%; "
                  f"exact {r['exact']}", flush=True)
    meta["wall_s"] = time.perf_counter() - t_all
    meta["loadavg_at_end"] = os.getloadavg()
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{tag}.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    fields = ["grid", "A", "S", "Q", "slab_size", "slabs_counted", "n_counted", "increments", "ours_write_s",
              "ours_read_s", "ours_count_s", "ours_increments_per_s", "floor_zero_s", "floor_loop_s",
              "floor_increments_per_s", "ratio", "ratio_count_slabs", "spool_io_share", "exact"]
    with open(out_dir / f"{tag}.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(fields)
        for r in rows:
            flat = {**r, **{f"ours_{k}": v for k, v in r["ours"].items()},
                    **{f"floor_{k}": v for k, v in r["floor"].items()}}
            w.writerow([flat[k] for k in fields])
    print(f"[floor] {meta['wall_s']:.0f} s; wrote {out_dir / tag}.json and .csv")
    bad = [r["grid"] for r in rows if not r["exact"]]
    if bad:
        print(f"[floor] FAILED: our tables differ from the floor's at {bad}", file=sys.stderr)
        return 1
    return 0


def _numba_threads() -> int | None:
    try:
        import numba

        return int(numba.config.NUMBA_NUM_THREADS)
    except ImportError:
        return None


if __name__ == "__main__":
    raise SystemExit(main())
