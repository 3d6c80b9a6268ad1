"""Stage ``exploration``: :func:`explore_chunk` (rendering, encoding, quantising) vs the lean
NumPy chunk that gathers only the sampled pixels, both with our prototypes; the gather+encode
and the nearest-prototype steps alone; one environment's :func:`state_map`; :func:`explore`
itself as the pipeline calls it (state maps, tallied saccades, weighted counts); and in
noise fields, :func:`explore_chunk` on a field's seed (``pixels=field_view_pixels``) vs the
lean NumPy field chunk and :func:`explore` on :class:`NoiseFields` with its counting."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import lean_numpy_pipeline as lean
from benchmarks.context import Context
from benchmarks.timing import StageTimer, from_loop, scaled, timed
from sensorimotor_jax.counts import counter
from sensorimotor_jax.environment import FIELD_SIDE, NoiseField, field_view_pixels
from sensorimotor_jax.exploration import _draws, explore, explore_chunk, quantise, run_to_end, state_map
from sensorimotor_jax.retina import position_range
from sensorimotor_jax.sensor import sense


def bench(ctx: Context, timer: StageTimer) -> None:
    s = ctx.sizes
    lo, hi = ctx.range
    ctx.centroids()
    ctx.uniform_maps  # noqa: B018  (built once per environment by explore(); not timed here)
    centroids_np = [np.asarray(c) for c in ctx.centroids()]
    per_chunk = 1e6 / s.chunk_size

    # Chunk by chunk, ours and the lean chunk alternated, so both see the same load.
    rng = np.random.default_rng(2)
    parts, times, btimes = ([], [], []), [], []
    for i in range(ctx.n_chunks):
        t, dt = timed(lambda i=i: ctx.explore(i))
        times.append(dt)
        for part, x in zip(parts, (t.pre, t.post, t.motor), strict=True):
            part.append(np.asarray(x, np.uint8))
        _, dt = timed(lambda i=i: lean.explore_chunk(rng, ctx.lean_readout, centroids_np, ctx.lean_layout,
                                                     ctx.envs_flat, ctx.env_size, i % s.n_environments, ctx.shifts,
                                                     s.chunk_size, lo, hi))
        btimes.append(dt)
    ctx.keep(states=tuple(np.concatenate(part).astype(np.int32) for part in parts))
    n_total = ctx.n_chunks * s.chunk_size
    ours = scaled(from_loop(times[0], times[1:]), per_chunk)  # per 1e6 saccades
    base = scaled(from_loop(btimes[0], btimes[1:]), per_chunk)

    # The two halves alone, on one chunk's views (pre and post: 2 x chunk_size), and agreement.
    k = jax.random.fold_in(ctx.k_explore, 10_000)
    n_views = 2 * s.chunk_size
    pos = np.asarray(jax.random.randint(k, (n_views, 2), lo, hi + 1), np.int32)
    env_index = np.asarray(jnp.arange(n_views) % s.n_environments, np.int32)
    sense_jit = jax.jit(sense)
    quant_jit = jax.jit(quantise, static_argnames="layout")
    pos_j, env_j = jnp.asarray(pos), jnp.asarray(env_index)

    def lean_sense():
        return [lean.sense(ctx.lean_readout, ctx.envs_flat, ctx.env_size, env_index[b: b + lean.SENSE_BLOCK],
                           pos[b: b + lean.SENSE_BLOCK]) for b in range(0, n_views, lean.SENSE_BLOCK)]

    ours_sense, base_sense = timer.pair(lambda: sense_jit(ctx.readout, ctx.envs(), env_j, pos_j), lean_sense)
    sensed, blocks = ours_sense["out"], base_sense["out"]
    ours_quant, base_quant = timer.pair(
        lambda: quant_jit(sensed, ctx.centroids(), layout=ctx.layout),
        lambda: np.concatenate([lean.quantise(b, centroids_np, ctx.lean_layout) for b in blocks]))
    agree = float(np.mean(np.asarray(ours_quant["out"]) == base_quant["out"]))
    sense_diff = max(float(np.abs(np.concatenate([b[layer] for b in blocks], axis=1) - np.asarray(x)).max())
                     for layer, x in enumerate(sensed))

    # One environment's state map (every retina position), as explore() builds it, vs the lean
    # NumPy sensing and quantising the same views.
    side = ctx.env_size - ctx.layout.size_px + 1
    map_pos = np.stack(np.divmod(np.arange(side * side), side), axis=1)

    def lean_map():
        return np.concatenate([lean.quantise(lean.sense(ctx.lean_readout, ctx.envs_flat, ctx.env_size, 0,
                                                        map_pos[b: b + lean.SENSE_BLOCK]), centroids_np,
                                             ctx.lean_layout) for b in range(0, len(map_pos), lean.SENSE_BLOCK)])

    ours_map, base_map = timer.pair(lambda: state_map(ctx.envs(), jnp.int32(0), ctx.readout, ctx.centroids(),
                                                      layout=ctx.layout, block=s.chunk_size), lean_map)
    map_agree = float(np.mean(np.asarray(ours_map["out"]).reshape(len(map_pos), -1) == base_map["out"]))

    # explore() itself, as pipeline.run calls it: per environment a map, chunks that only
    # tally (saccade, position) pairs, and the distinct pairs counted with their weights.
    # Two passes: the first compiles, the second is the steady state.
    n_per_env = n_total // s.n_environments
    passes, counted = [], None
    for _ in range(2):
        t0 = time.perf_counter()
        sink = counter(ctx.layout.rf_n_states, len(ctx.saccades))
        progress = run_to_end(explore(ctx.k_explore, ctx.envs(), ctx.readout, ctx.centroids(), ctx.shifts,
                                      ctx.layout, sink, n_saccades=n_per_env, chunk_size=s.chunk_size,
                                      margin=ctx.margin, states=True))
        counted = sink.total(progress.counts)
        passes.append(time.perf_counter() - t0)
    pipeline_path = scaled({"first_s": passes[0], "steady_s": passes[1], "compile_s": max(passes[0] - passes[1], 0.0),
                            "times": [passes[1]]}, 1e6 / n_total)
    # The same saccades as the chunks above when every environment got the same whole chunks.
    same_counts = bool(np.array_equal(counted, ctx.counts())) if ctx.n_chunks % s.n_environments == 0 else None

    lean_views = "lean NumPy, only sampled pixels, blocks of 4096 views"
    timer.row(f"explore() as the pipeline runs it: state maps, tallied (saccade, position) pairs and their weighted "
              f"counts, per 1e6 saccades ({s.n_environments} x {n_per_env}), counting included", pipeline_path,
              base, baseline="lean NumPy exploration alone (its counting, the counts rows' baseline, excluded)",
              checks={} if same_counts is None else {"counts_identical_to_bincount_of_every_saccade": same_counts})
    timer.row(f"state_map of one environment: all {side}x{side} retina positions", ours_map, base_map,
              baseline=lean_views + ", the same positions", checks={"state_agreement_vs_numpy": map_agree},
              note="explore() builds one per environment when that needs fewer views than the saccades")
    timer.row(f"explore_chunk (render+encode+quantise), per 1e6 saccades ({ctx.n_chunks} chunks of "
              f"{s.chunk_size}, {n_total} saccades)", ours, base, baseline=lean_views,
              note="compile = first chunk minus the median chunk")
    timer.row("  sense only (gather + affine), per 1e6 saccades", ours_sense, base_sense, per=per_chunk,
              baseline="NumPy gather of the 784 sampled pixels", checks={"max_abs_diff_vs_numpy": sense_diff})
    timer.row("  nearest prototype only (quantise), per 1e6 saccades", ours_quant, base_quant, per=per_chunk,
              baseline="NumPy batched matmul per layer", checks={"state_agreement_vs_numpy": agree})

    _bench_field(ctx, timer)


def _bench_field(ctx: Context, timer: StageTimer) -> None:
    """Noise fields (env=noise_field): chunks alternated with the lean NumPy field chunk, then
    :func:`explore` on two fields as the pipeline runs it, its counting included."""
    s = ctx.sizes
    fields = NoiseField().environments(jax.random.fold_in(ctx.k_explore, 20_000), 2)
    seeds = [fields.world(e) for e in range(fields.n)]
    seeds_np = np.stack([np.asarray(seed) for seed in seeds])
    lo, hi = position_range(FIELD_SIDE, ctx.layout, ctx.margin)
    his = jnp.full((2,), hi, jnp.int32)
    tables = [tuple(np.asarray(x) for x in layer) for layer in zip(*ctx.readout, strict=True)]
    centroids_np = [np.asarray(c) for c in ctx.centroids()]
    shifts = jnp.asarray(ctx.shifts, jnp.int32)

    def ours(i):
        return explore_chunk(ctx.k_explore, seeds[i % 2], None, ctx.readout, ctx.centroids(), shifts,
                             jnp.int32(i * s.chunk_size), jnp.int32(s.chunk_size), his, layout=ctx.layout,
                             chunk_size=s.chunk_size, lo=lo, pixels=field_view_pixels)

    def lean_states(seed, pos):
        return np.concatenate([lean.quantise(lean.sense_field(tables, seed, pos[b: b + lean.SENSE_BLOCK]),
                                             centroids_np, ctx.lean_layout)
                               for b in range(0, len(pos), lean.SENSE_BLOCK)])

    def base(i):
        pos, motor = (np.asarray(x) for x in _draws(ctx.k_explore, jnp.int32(i * s.chunk_size), s.chunk_size, lo, hi,
                                                    len(ctx.shifts)))
        return lean_states(seeds_np[i % 2], pos), lean_states(seeds_np[i % 2], pos + ctx.shifts[motor])

    times, btimes, agree = [], [], []
    for i in range(ctx.n_chunks):
        t, dt = timed(lambda i=i: ours(i))
        times.append(dt)
        (pre, post), bdt = timed(lambda i=i: base(i))
        btimes.append(bdt)
        agree.append(np.mean(np.asarray(t.pre) == pre) / 2 + np.mean(np.asarray(t.post) == post) / 2)
    per = 1e6 / s.chunk_size
    timer.row(f"explore_chunk in a noise field (pixels hashed, encode, quantise), per 1e6 saccades "
              f"({ctx.n_chunks} chunks of {s.chunk_size})", scaled(from_loop(times[0], times[1:]), per),
              scaled(from_loop(btimes[0], btimes[1:]), per),
              baseline="lean NumPy: the same hash of the sampled pixels, blocks of 4096 views",
              checks={"state_agreement_vs_numpy": float(np.mean(agree))},
              note="positions over the 65536^2 field: views rarely repeat; compile = first chunk minus the median")

    n_per_env = ctx.n_chunks * s.chunk_size // 2
    passes = []
    for _ in range(2):
        t0 = time.perf_counter()
        sink = counter(ctx.layout.rf_n_states, len(ctx.saccades))
        progress = run_to_end(explore(ctx.k_explore, fields, ctx.readout, ctx.centroids(), ctx.shifts, ctx.layout,
                                      sink, n_saccades=n_per_env, chunk_size=s.chunk_size, margin=ctx.margin))
        sink.total(progress.counts)
        passes.append(time.perf_counter() - t0)
    timer.row(f"explore() on 2 noise fields x {n_per_env} saccades, counting included, per 1e6 saccades",
              scaled({"first_s": passes[0], "steady_s": passes[1], "compile_s": max(passes[0] - passes[1], 0.0),
                      "times": [passes[1]]}, 1e6 / (2 * n_per_env)),
              scaled(from_loop(btimes[0], btimes[1:]), per),
              baseline="lean NumPy field chunks above (their counting excluded)")
