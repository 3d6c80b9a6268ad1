"""Where the time goes inside the library's slow stages: ``python -m benchmarks.diagnose [--quick]``.

Not a benchmark of ours against a baseline (that is ``benchmarks.run``), but a breakdown
that names the library function responsible, with a measured alternative where one is
obvious. Sections:

* ``cold``: the first (compiling) and second call of the one-off setup functions that
  ``pipeline.run`` calls eagerly (sensor, readout tables, environments, K-means views);
* ``kmeans``: per layer, k-means++ seeding vs one Lloyd step, and the number of Lloyd
  steps each RF needs (a vmapped ``while_loop`` runs until the slowest RF of the layer stops);
* ``exploration``: ``explore_chunk`` against its parts (draws, gather+encode, quantise);
* ``counts``: the numba kernel on 1 and on all threads, and a variant tiled over saccades.

Writes ``benchmarks/results/diagnose-<quick|full>.json``.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

HERE = Path(__file__).resolve().parent


def _t(fn, repeats=2):
    """(first, steady) seconds; steady = fastest of ``repeats`` warm calls."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return first, best, out


def cold_section(key, layout, n_samples):
    """Run first in a fresh process: eager one-off calls compile op by op."""
    from sensorimotor_jax.environment import make_environments, squares_environment
    from sensorimotor_jax.exploration import sample_sensory_vectors
    from sensorimotor_jax.sensor import init_sensor, readout_tables

    rows = {}
    f, s, sensor = _t(lambda: init_sensor(key, layout), 1)
    rows["init_sensor (eager)"] = (f, s)
    f, s, readout = _t(lambda: readout_tables(sensor, layout), 1)
    rows["readout_tables (eager)"] = (f, s)
    f, s, envs = _t(lambda: make_environments(key, squares_environment, 10), 1)
    rows["make_environments (eager)"] = (f, s)
    f, s, _ = _t(lambda: sample_sensory_vectors(key, envs, readout, n_samples=n_samples, lo=12, hi=160), 1)
    rows[f"sample_sensory_vectors n={n_samples} (eager)"] = (f, s)
    jit_init = jax.jit(init_sensor, static_argnums=1)
    f, s, _ = _t(lambda: jit_init(jax.random.fold_in(key, 1), layout), 1)
    rows["init_sensor (jax.jit, other key)"] = (f, s)
    return rows, sensor, readout, envs


# ----------------------------------------------------------------------------- k-means
def _iterations(key, x, k, max_iter, tol):
    from sensorimotor_jax.kmeans import kmeans_init, kmeans_update

    threshold = tol * jnp.mean(jnp.var(x, axis=0))

    def cond(c):
        return (c[0] < max_iter) & (c[1].shift > threshold)

    def body(c):
        return c[0] + 1, kmeans_update(c[1], x)

    return jax.lax.while_loop(cond, body, (0, kmeans_init(key, x, k)))[0]


def kmeans_section(key, layout, samples, max_iter, tol):
    from sensorimotor_jax.kmeans import kmeans_init, kmeans_update

    out = []
    for layer, x in enumerate(samples):
        k = layout.n_states[layer]
        keys = jax.random.split(jax.random.fold_in(key, layer), x.shape[0])
        init = jax.jit(jax.vmap(functools.partial(kmeans_init, k=k)))
        f_i, s_i, st = _t(lambda init=init, keys=keys, x=x: init(keys, x))
        upd = jax.jit(jax.vmap(kmeans_update))
        f_u, s_u, _ = _t(lambda upd=upd, st=st, x=x: upd(st, x))
        its = jax.jit(jax.vmap(functools.partial(_iterations, k=k, max_iter=max_iter, tol=tol)))
        n_it = np.asarray(its(keys, x))
        out.append({
            "layer": layer, "n_rf": int(x.shape[0]), "n": int(x.shape[1]), "d": int(x.shape[2]), "k": k,
            "init_steady_s": s_i, "init_compile_s": max(f_i - s_i, 0), "update_steady_s": s_u,
            "iterations_max": int(n_it.max()), "iterations_mean": float(n_it.mean()),
            "lloyd_estimate_s": s_u * int(n_it.max()),
        })
    return out


# ----------------------------------------------------------------------------- exploration
def exploration_section(key, layout, envs, readout, centroids, chunk, repeats):
    from benchmarks.context import call_explore_chunk
    from sensorimotor_jax.exploration import quantise, sample_positions, uniform_view_map
    from sensorimotor_jax.retina import saccade_set, saccade_shifts_px
    from sensorimotor_jax.sensor import sense

    shifts = jnp.asarray(saccade_shifts_px(layout, saccade_set(layout)), jnp.int32)
    image = envs[0]
    umap = uniform_view_map(image, layout.size_px)
    lo, hi = 12, envs.shape[1] - layout.size_px - 12
    rows = {}
    f, s, _ = _t(lambda: call_explore_chunk(key, image, umap, readout, centroids, shifts, 0, chunk, layout=layout,
                                            chunk_size=chunk, lo=lo, hi=hi), repeats)
    rows["explore_chunk"] = (f, s)

    @jax.jit
    def draws(key):  # as explore_chunk draws them: one key per saccade (fold_in), 3 ints each
        keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key, jnp.arange(chunk))
        low, high = jnp.array([lo, lo, 0]), jnp.array([hi + 1, hi + 1, shifts.shape[0]])
        d = jax.vmap(lambda k: jax.random.randint(k, (3,), low, high))(keys).astype(jnp.int32)
        return d[:, :2], d[:, :2] + shifts[d[:, 2]], d[:, 2]

    @jax.jit
    def draws_one_key(key):  # one key per chunk
        k_pos, k_mot = jax.random.split(key)
        motor = jax.random.randint(k_mot, (chunk,), 0, shifts.shape[0])
        pos = sample_positions(k_pos, chunk, lo, hi)
        return pos, pos + shifts[motor], motor

    f, s, _ = _t(lambda: draws_one_key(key), repeats)
    rows["random draws, one key per chunk"] = (f, s)
    f, s, (pos, post_pos, _) = _t(lambda: draws(key), repeats)
    rows["random draws, one key per saccade (as explore_chunk)"] = (f, s)
    e = jnp.zeros((chunk,), jnp.int32)
    sense_j = jax.jit(sense)
    f, s, sensed = _t(lambda: (sense_j(readout, envs, e, pos), sense_j(readout, envs, e, post_pos)), repeats)
    rows["sense pre + post (2 jitted calls)"] = (f, s)
    quant_j = jax.jit(quantise, static_argnames="layout")
    f, s, _ = _t(lambda: (quant_j(sensed[0], centroids, layout=layout), quant_j(sensed[1], centroids, layout=layout)),
                 repeats)
    rows["quantise pre + post (2 jitted calls)"] = (f, s)
    both = jax.jit(lambda p: quantise(sense(readout, envs, e, p), centroids, layout))
    f, s, _ = _t(lambda: (both(pos), both(post_pos)), repeats)
    rows["sense+quantise fused in one jit, pre + post"] = (f, s)
    # nearest prototype per layer
    from sensorimotor_jax.kmeans import nearest_prototype

    near = jax.jit(nearest_prototype)
    for layer, (x, c) in enumerate(zip(sensed[0], centroids, strict=True)):
        f, s, _ = _t(lambda x=x, c=c: near(x, c), repeats)
        rows[f"nearest_prototype layer {layer} {tuple(x.shape)} k={c.shape[1]}"] = (f, s)
    return rows


# ----------------------------------------------------------------------------- counts
def counts_section(layout, states, repeats):
    import numba

    from sensorimotor_jax._kernels.numba_counts import count_rows

    @numba.njit(parallel=True, nogil=True, cache=False)
    def count_tiled(rows, cols, motor, out, tile):
        t_len, n_rf = rows.shape
        for k in range((t_len + tile - 1) // tile):
            t0, t1 = k * tile, min(t_len, k * tile + tile)
            for a in numba.prange(n_rf):
                for t in range(t0, t1):
                    slab = out[motor[t], rows[t, a]]
                    for b in range(n_rf):
                        slab[cols[t, b]] += 1
        return out

    off = layout.state_offsets.astype(np.int32)
    s_tot, q = layout.total_states, 8
    out = {}
    for label, (pre, post, motor) in states.items():
        rows_i = np.ascontiguousarray(pre + off[None])
        cols_i = np.ascontiguousarray(post + off[None])
        t = pre.shape[0]
        per = 1e6 / t

        def lib(rows_i=rows_i, cols_i=cols_i, motor=motor):
            ones = np.ones(len(motor), np.int32)
            return count_rows(rows_i, cols_i, motor, ones, np.zeros((q, s_tot, s_tot), np.int32))

        _, s_all, ref = _t(lib, repeats)
        n_threads = numba.get_num_threads()
        numba.set_num_threads(1)
        _, s_one, _ = _t(lib, 1)
        numba.set_num_threads(n_threads)
        res = {"library_all_threads_s_per_1e6": s_all * per, "library_1_thread_s_per_1e6": s_one * per,
               "threads": n_threads, "ns_per_increment_1_thread": s_one / (t * 49 * 49) * 1e9}
        for tile in (4096, 16384):
            _, s_t, got = _t(lambda tile=tile, rows_i=rows_i, cols_i=cols_i, motor=motor: count_tiled(
                rows_i, cols_i, motor, np.zeros((q, s_tot, s_tot), np.int32), tile), repeats)
            res[f"tiled_{tile}_s_per_1e6"] = s_t * per
            res[f"tiled_{tile}_exact"] = bool(np.array_equal(got, ref))
        out[label] = res
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out-dir", default=str(HERE / "results"))
    args = parser.parse_args(argv)
    from benchmarks.context import call_explore_chunk
    from sensorimotor_jax.exploration import uniform_view_map
    from sensorimotor_jax.retina import RetinaLayout

    layout = RetinaLayout()
    key = jax.random.key(0)
    n_samples = 5_000 if args.quick else 25_000
    max_iter = 30 if args.quick else 100
    t_counts = 100_000 if args.quick else 1_000_000
    repeats = 2
    result = {"mode": "quick" if args.quick else "full", "cpu_count": os.cpu_count(),
              "loadavg_at_start": os.getloadavg()}
    cold, sensor, readout, envs = cold_section(key, layout, n_samples)
    result["cold"] = {k: {"first_s": f, "second_s": s} for k, (f, s) in cold.items()}
    _print("cold one-off calls (first call = compile + run)", {k: f"first {f:.2f} s, second {s:.4f} s"
                                                                for k, (f, s) in cold.items()})

    from sensorimotor_jax.exploration import sample_sensory_vectors
    from sensorimotor_jax.kmeans import fit_prototypes

    samples = sample_sensory_vectors(jax.random.fold_in(key, 2), envs, readout, n_samples=n_samples, lo=12, hi=160)
    km = kmeans_section(jax.random.fold_in(key, 3), layout, samples, max_iter, 1e-4)
    result["kmeans"] = km
    _print("k-means per layer", {
        f"layer {r['layer']} ({r['n_rf']} RFs, d={r['d']}, k={r['k']})":
        f"k-means++ init {r['init_steady_s']:.3f} s, Lloyd step {r['update_steady_s']:.4f} s x "
        f"{r['iterations_max']} steps (slowest RF; mean {r['iterations_mean']:.1f})" for r in km})
    fit = jax.jit(fit_prototypes, static_argnames=("layout", "max_iter"))
    states = fit(jax.random.fold_in(key, 3), samples, layout, max_iter=max_iter, tol=1e-4)
    centroids = tuple(s.centroids for s in states)
    ex = exploration_section(jax.random.fold_in(key, 4), layout, envs, readout, centroids, 20_000, repeats)
    result["exploration_per_chunk_of_20000"] = {k: {"first_s": f, "steady_s": s} for k, (f, s) in ex.items()}
    _print("exploration, one chunk of 20000 saccades (steady; x50 = per 1e6)",
           {k: f"{s:.4f} s  (compile {max(f - s, 0):.2f} s)" for k, (f, s) in ex.items()})

    # realistic states from the exploration, and random ones
    from sensorimotor_jax.retina import saccade_set, saccade_shifts_px

    shifts = jnp.asarray(saccade_shifts_px(layout, saccade_set(layout)), jnp.int32)
    pre, post, motor = [], [], []
    for i in range(t_counts // 20_000):
        e = i % 10
        tr = call_explore_chunk(jax.random.fold_in(key, 100 + e), envs[e], uniform_view_map(envs[e], 84), readout,
                                centroids, shifts, (i // 10) * 20_000, 20_000, layout=layout, chunk_size=20_000,
                                lo=12, hi=160)
        pre.append(np.asarray(tr.pre))
        post.append(np.asarray(tr.post))
        motor.append(np.asarray(tr.motor))
    real = (np.concatenate(pre), np.concatenate(post), np.concatenate(motor))
    rng = np.random.default_rng(0)
    lim = np.asarray(layout.rf_n_states)
    rand = ((rng.random((t_counts, 49)) * lim).astype(np.int32), (rng.random((t_counts, 49)) * lim).astype(np.int32),
            rng.integers(0, 8, t_counts).astype(np.int32))
    co = counts_section(layout, {"realistic": real, "random": rand}, 1)
    result["counts"] = co
    _print("numba counts kernel (s per 1e6 transitions)",
           {k: ", ".join(f"{kk}={vv:.3g}" if isinstance(vv, float) else f"{kk}={vv}" for kk, vv in v.items())
            for k, v in co.items()})
    result["loadavg_at_end"] = os.getloadavg()
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"diagnose-{result['mode']}.json"
    path.write_text(json.dumps(result, indent=1))
    print(f"wrote {path}")
    return result


def _print(title, d):
    print(f"\n== {title}")
    for k, v in d.items():
        print(f"  {k}: {v}")


if __name__ == "__main__":
    main()
