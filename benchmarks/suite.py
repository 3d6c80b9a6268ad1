"""The benchmark suite: each stage of the library against a baseline, in one process.

Stages (``--stages``, comma separated; default all):

* ``environments``: :func:`make_environments` (as the pipeline calls it, and jitted) vs
  NumPy slicing;
* ``kmeans``: :func:`fit_prototypes` for all 49 RFs (jitted) vs scikit-learn ``KMeans``
  (Lloyd, ``n_init=1``, same ``max_iter`` and ``tol``) one RF at a time, on the same samples;
  plus the sampling of the K-means views;
* ``exploration``: :func:`explore_chunk` (rendering, encoding, quantising) vs the lean
  NumPy chunk that gathers only the sampled pixels, both with our prototypes; plus the
  gather+encode and the nearest-prototype steps alone;
* ``counts``: :func:`transition_counts` and the pipeline's ``counts_update`` path vs the
  blocked NumPy bincount, on realistic states (from the exploration) and on random ones,
  and the other backends at a smaller size;
* ``information``: jitted :func:`normalized_mutual_information` vs vectorised float64 NumPy;
* ``search``: :func:`search_policy` + :func:`run_search` vs NumPy;
* ``end_to_end``: ``python -m sensorimotor_jax`` (the Hydra app) vs
  ``python -m benchmarks.lean_numpy_pipeline``, each in its own process, wall time and
  peak memory; at full scale also a run with 10x fewer saccades, to show that memory does
  not grow with the number of saccades.

Every row reports the steady-state time of ours and of the baseline, their ratio
(baseline / ours: above 1 means ours is faster) and our compile time (first call minus
steady state). Results go to ``benchmarks/results/<tag>.json`` and ``<tag>.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import inspect
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import lean_numpy_pipeline as lean
from benchmarks.timing import from_loop, maxrss_mib, measure, measure_pair, run_subprocess, scaled, timed
from sensorimotor_jax.counts import counts_init, counts_total, counts_update, transition_counts, validate_transitions
from sensorimotor_jax.environment import make_environments, squares_environment
from sensorimotor_jax.exploration import (
    explore,
    explore_chunk,
    position_range,
    quantise,
    sample_sensory_vectors,
    state_map,
    uniform_view_map,
)
from sensorimotor_jax.information import normalized_mutual_information
from sensorimotor_jax.kmeans import fit_prototypes
from sensorimotor_jax.pipeline import saccade_shifts_px
from sensorimotor_jax.retina import RetinaLayout, saccade_set
from sensorimotor_jax.search import run_search, search_policy
from sensorimotor_jax.sensor import init_sensor, readout_tables, sense

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
STAGES = ("environments", "kmeans", "exploration", "counts", "information", "search", "end_to_end")

# Targets from issue 5 (2-core CPU, paper layout, 1e6 transitions).
TARGETS = {
    "kmeans": {"ratio_min": 3.0},
    "counts": {"ratio_min": 3.0, "steady_max_s": 2.0},
    "information": {"steady_max_s": 0.2},
    "end_to_end": {"ratio_min": 3.0, "steady_max_s": 30.0},
}


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Problem sizes of one suite run."""

    n_environments: int = 10
    kmeans_samples: int = 25_000
    kmeans_max_iter: int = 100
    kmeans_tol: float = 1e-4
    explore_saccades: int = 1_000_000  # also the T of the counts benchmark
    chunk_size: int = 20_000
    scatter_t: int = 100_000
    onehot_t: int = 5_000
    search_trials: int = 1000
    repeats: int = 3  # warm calls of the cheap stages
    heavy_repeats: int = 1  # warm calls of K-means and the 1e6 counts
    e2e_quick: bool = False
    e2e_pairs: int = 2  # extra (warm ours, lean) pairs, alternated, for a median ratio
    memory_check: bool = True
    eager_rows: bool = True  # also time the eager (un-jitted) one-off calls; their compile is slow


FULL = Sizes()
QUICK = Sizes(kmeans_samples=5_000, kmeans_max_iter=30, explore_saccades=60_000, scatter_t=10_000, onehot_t=1_000,
              repeats=2, e2e_quick=True, e2e_pairs=0, memory_check=False, eager_rows=False)
# The lean pipeline's quick sizes, passed to the app as Hydra overrides.
APP_QUICK_OVERRIDES = [
    f"exploration.n_environments={lean.QUICK['n_environments']}",
    f"exploration.n_saccades={lean.QUICK['n_saccades']}",
    f"kmeans.n_samples={lean.QUICK['kmeans_samples']}",
    f"kmeans.max_iter={lean.QUICK['kmeans_max_iter']}",
    f"search.n_trials={lean.QUICK['search_trials']}",
]


# ----------------------------------------------------------------------------- rows
def _clean(m: dict | None) -> dict | None:
    if m is None:
        return None
    return {k: v for k, v in m.items() if k != "out"}


def make_row(stage: str, name: str, ours: dict, base: dict | None, *, baseline: str = "", unit: str = "s",
             checks: dict | None = None, note: str = "", target: dict | None = None) -> dict:
    ours, base = _clean(ours), _clean(base)
    ratio = base["steady_s"] / ours["steady_s"] if base and ours["steady_s"] > 0 else None
    row = {"stage": stage, "name": name, "unit": unit, "ours": ours, "baseline_name": baseline, "baseline": base,
           "ratio": ratio, "checks": checks or {}, "note": note, "target": target or {}}
    met = []
    if target:
        if "ratio_min" in target and ratio is not None:
            met.append(ratio >= target["ratio_min"])
        if "steady_max_s" in target:
            met.append(ours["steady_s"] <= target["steady_max_s"])
    row["meets_target"] = all(met) if met else None
    return row


def _fmt(x: float | None, digits: int = 3) -> str:
    if x is None:
        return "-"
    if x >= 100:
        return f"{x:.0f}"
    if x >= 10:
        return f"{x:.1f}"
    return f"{x:.{digits}f}"


def _target_str(t: dict) -> str:
    parts = []
    if "ratio_min" in t:
        parts.append(f">={t['ratio_min']:g}x")
    if "steady_max_s" in t:
        parts.append(f"<={t['steady_max_s']:g}s")
    return " ".join(parts)


def print_rows(rows: list[dict], title: str) -> None:
    print(f"\n== {title}")
    head = f"{'row':<58} {'ours s':>8} {'compile':>8} {'base s':>8} {'ratio':>7}  {'target':<12} ok"
    print(head)
    print("-" * len(head))
    for r in rows:
        o, b = r["ours"], r["baseline"]
        ok = {True: "yes", False: "NO", None: ""}[r["meets_target"]]
        print(f"{r['name'][:58]:<58} {_fmt(o['steady_s']):>8} {_fmt(o['compile_s']):>8} "
              f"{_fmt(b['steady_s'] if b else None):>8} {_fmt(r['ratio'], 2):>7}  {_target_str(r['target']):<12} {ok}")
        if r["checks"]:
            print("      checks: " + ", ".join(f"{k}={_short(v)}" for k, v in r["checks"].items()))
        if r["note"]:
            print(f"      note: {r['note']}")
    sys.stdout.flush()


def _short(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    return v


# ----------------------------------------------------------------------------- shared data
class Context:
    """Inputs shared by the stages, computed once (lazily) and reused by later stages."""

    def __init__(self, sizes: Sizes, seed: int = 0):
        self.sizes = sizes
        self.key = jax.random.key(seed)
        self.layout = RetinaLayout()
        self.lean_layout = lean.LeanLayout(self.layout.grid, self.layout.rf_size, self.layout.decimation,
                                           self.layout.n_states)
        self.saccades = saccade_set(self.layout, "layer1")
        self.shifts = saccade_shifts_px(self.layout, self.saccades)
        self.margin = int(np.abs(self.shifts).max())
        k = jax.random.split(self.key, 8)
        self.k_sensor, self.k_envs, self.k_samples, self.k_kmeans, self.k_explore, self.k_search_env, self.k_search = (
            k[:7])
        self.sensor = init_sensor(self.k_sensor, self.layout)
        self.readout = readout_tables(self.sensor, self.layout)
        self._envs = self._samples = self._centroids = self._states = self._counts = self._mi = None

    @property
    def n_states(self):
        return self.layout.rf_n_states

    def envs(self):
        if self._envs is None:
            self._envs = make_environments(self.k_envs, squares_environment, self.sizes.n_environments)
            self._envs.block_until_ready()
        return self._envs

    @functools.cached_property
    def env_size(self) -> int:
        return int(self.envs().shape[1])

    @functools.cached_property
    def range(self) -> tuple[int, int]:
        return position_range(self.env_size, self.layout, self.margin)

    @functools.cached_property
    def lean_readout(self) -> lean.LeanReadout:
        r = self.readout
        return lean.readout_from_tables([np.asarray(x) for x in r.rows], [np.asarray(x) for x in r.cols],
                                        [np.asarray(x) for x in r.alpha], [np.asarray(x) for x in r.beta],
                                        self.env_size)

    @functools.cached_property
    def envs_flat(self) -> np.ndarray:
        return np.asarray(self.envs()).reshape(-1)

    def samples(self):
        if self._samples is None:
            lo, hi = self.range
            self._samples = jax.block_until_ready(sample_sensory_vectors(
                self.k_samples, self.envs(), self.readout, n_samples=self.sizes.kmeans_samples, lo=lo, hi=hi))
        return self._samples

    def centroids(self):
        if self._centroids is None:
            fit = jax.jit(fit_prototypes, static_argnames=("layout", "max_iter"))
            states = fit(self.k_kmeans, self.samples(), self.layout, max_iter=self.sizes.kmeans_max_iter,
                         tol=self.sizes.kmeans_tol)
            self._centroids = tuple(jax.block_until_ready(s.centroids) for s in states)
        return self._centroids

    def states(self):
        """Realistic (pre, post, motor) int32 NumPy transitions from our exploration."""
        if self._states is None:
            pre, post, motor = [], [], []
            for i in range(self.n_chunks):
                t = self.explore(i)
                pre.append(np.asarray(t.pre, np.uint8))
                post.append(np.asarray(t.post, np.uint8))
                motor.append(np.asarray(t.motor, np.uint8))
            self._states = (np.concatenate(pre).astype(np.int32), np.concatenate(post).astype(np.int32),
                            np.concatenate(motor).astype(np.int32))
        return self._states

    def counts(self):
        if self._counts is None:
            pre, post, motor = self.states()
            self._counts = lean.blocked_bincount_counts(pre, post, motor, n_states=self.n_states,
                                                        n_motors=len(self.saccades))
        return self._counts

    def mi(self):
        if self._mi is None:
            self._mi = lean.mutual_information(self.counts(), self.n_states)
        return self._mi

    @property
    def n_chunks(self) -> int:
        return -(-self.sizes.explore_saccades // self.sizes.chunk_size)

    @functools.cached_property
    def uniform_maps(self):
        return [jax.block_until_ready(uniform_view_map(self.envs()[e], self.layout.size_px))
                for e in range(self.sizes.n_environments)]

    def explore(self, i: int, states=None):
        """Chunk i of the exploration (environment i mod E), as :func:`explore` calls it.

        ``states``: that environment's :func:`state_map` (None: sense every view).
        """
        lo, hi = self.range
        e = i % self.sizes.n_environments
        return call_explore_chunk(jax.random.fold_in(self.k_explore, e), self.envs(), e, self.uniform_maps[e],
                                  self.readout, self.centroids(), self.shifts, (i // self.sizes.n_environments)
                                  * self.sizes.chunk_size, self.sizes.chunk_size, layout=self.layout,
                                  chunk_size=self.sizes.chunk_size, lo=lo, hi=hi, states=states)


def call_explore_chunk(key, envs, env_index, uniform_map, readout, centroids, shifts, start, n_valid, *, layout,
                       chunk_size, lo, hi, states=None):
    """:func:`explore_chunk` by keyword, passing ``start`` and ``states`` only where its signature has them."""
    kwargs = dict(key=key, envs=envs, env_index=jnp.int32(env_index), uniform_map=uniform_map, readout=readout,
                  centroids=centroids, shifts_px=jnp.asarray(shifts, jnp.int32), n_valid=jnp.int32(n_valid))
    if "start" in _explore_params():
        kwargs["start"] = jnp.int32(start)
    if states is not None:
        kwargs["states"] = states
    return explore_chunk(**kwargs, layout=layout, chunk_size=chunk_size, lo=lo, hi=hi)


@functools.cache
def _explore_params() -> tuple[str, ...]:
    return tuple(inspect.signature(explore_chunk).parameters)


# ----------------------------------------------------------------------------- stages
def bench_environments(ctx: Context) -> list[dict]:
    s = ctx.sizes
    jitted = jax.jit(make_environments, static_argnums=(1, 2))
    ours, base = measure_pair(lambda: jitted(ctx.k_envs, squares_environment, s.n_environments),
                              lambda: lean.make_environments(np.random.default_rng(0), s.n_environments),
                              repeats=s.repeats)
    ctx._envs = ours["out"]
    frac_white = float(np.mean(np.asarray(ours["out"]) == 255))
    frac_white_np = float(np.mean(base["out"] == 255))
    name = f"{s.n_environments} squares environments, 256x256"
    rows = [make_row("environments", name + " (jax.jit)", ours, base, baseline="NumPy slicing",
                     checks={"white_fraction": frac_white, "white_fraction_numpy": frac_white_np})]
    if s.eager_rows:
        eager = measure(lambda: make_environments(ctx.k_envs, squares_environment, s.n_environments),
                        repeats=s.repeats)
        rows.append(make_row("environments", name + " (eager: every op compiled on its own)", eager, base,
                             baseline="NumPy slicing"))
    return rows


def bench_kmeans(ctx: Context) -> list[dict]:
    s = ctx.sizes
    lo, hi = ctx.range
    rows = []
    # The K-means views: jitted and (full mode) eager, vs NumPy.
    jit_sample = jax.jit(sample_sensory_vectors, static_argnames=("n_samples", "lo", "hi"))

    def lean_samples():
        rng = np.random.default_rng(1)
        env_index = rng.integers(0, s.n_environments, s.kmeans_samples)
        pos = rng.integers(lo, hi + 1, (s.kmeans_samples, 2))
        return lean.sense(ctx.lean_readout, ctx.envs_flat, ctx.env_size, env_index, pos)

    ours_sj, base_s = measure_pair(lambda: jit_sample(ctx.k_samples, ctx.envs(), ctx.readout,
                                                      n_samples=s.kmeans_samples, lo=lo, hi=hi),
                                   lean_samples, repeats=s.repeats)
    ctx._samples = ours_sj["out"]
    name = f"sample {s.kmeans_samples} K-means views"
    rows.append(make_row("kmeans", name + " (jax.jit)", ours_sj, base_s, baseline="NumPy gather"))
    if s.eager_rows:
        ours_s = measure(lambda: sample_sensory_vectors(ctx.k_samples, ctx.envs(), ctx.readout,
                                                        n_samples=s.kmeans_samples, lo=lo, hi=hi), repeats=s.repeats)
        rows.append(make_row("kmeans", name + " (eager: every op compiled on its own)", ours_s, base_s,
                             baseline="NumPy gather"))

    samples = ctx.samples()
    fit = jax.jit(fit_prototypes, static_argnames=("layout", "max_iter"))
    np_samples = [np.asarray(x) for x in samples]
    ours, base = measure_pair(
        lambda: fit(ctx.k_kmeans, samples, ctx.layout, max_iter=s.kmeans_max_iter, tol=s.kmeans_tol),
        lambda: lean.fit_kmeans_sklearn(np_samples, ctx.lean_layout, max_iter=s.kmeans_max_iter, tol=s.kmeans_tol,
                                        seed=0),
        repeats=s.heavy_repeats)
    states = ours["out"]
    ctx._centroids = tuple(st.centroids for st in states)
    _, sk_inertia, sk_iter = base["out"]
    our_inertia = np.concatenate([np.asarray(st.inertia, np.float64) for st in states])
    rel = our_inertia / np.maximum(sk_inertia, 1e-12)
    checks = {
        "inertia_ratio_total": float(our_inertia.sum() / sk_inertia.sum()),
        "inertia_ratio_max_rf": float(rel.max()),
        "inertia_ratio_min_rf": float(rel.min()),
        "sklearn_mean_iterations": float(sk_iter.mean()),
        "sklearn_max_iterations": int(sk_iter.max()),
    }
    rows.append(make_row("kmeans", f"K-means, all 49 RFs, {s.kmeans_samples} samples, max_iter {s.kmeans_max_iter}",
                         ours, base, baseline="sklearn KMeans(n_init=1, lloyd) per RF", checks=checks,
                         target=TARGETS["kmeans"]))
    return rows


def bench_exploration(ctx: Context) -> list[dict]:
    s = ctx.sizes
    lo, hi = ctx.range
    ctx.centroids()
    ctx.uniform_maps  # noqa: B018  (built once per environment by explore(); not timed here)
    centroids_np = [np.asarray(c) for c in ctx.centroids()]
    rng = np.random.default_rng(2)
    pre, post, motor = [], [], []
    times, btimes = [], []
    for i in range(ctx.n_chunks):  # ours and the lean chunk alternate, so both see the same load
        t, dt = timed(lambda i=i: ctx.explore(i))
        times.append(dt)
        pre.append(np.asarray(t.pre, np.uint8))
        post.append(np.asarray(t.post, np.uint8))
        motor.append(np.asarray(t.motor, np.uint8))
        _, dt = timed(lambda i=i: lean.explore_chunk(rng, ctx.lean_readout, centroids_np, ctx.lean_layout,
                                                     ctx.envs_flat, ctx.env_size, i % s.n_environments, ctx.shifts,
                                                     s.chunk_size, lo, hi))
        btimes.append(dt)
    ctx._states = (np.concatenate(pre).astype(np.int32), np.concatenate(post).astype(np.int32),
                   np.concatenate(motor).astype(np.int32))
    n_total = ctx.n_chunks * s.chunk_size
    ours = scaled(from_loop(times[0], times[1:]), 1e6 / s.chunk_size)
    base = scaled(from_loop(btimes[0], btimes[1:]), 1e6 / s.chunk_size)

    # The two halves alone, on one chunk's views (pre and post: 2 x chunk_size), and agreement.
    k = jax.random.fold_in(ctx.k_explore, 10_000)
    n_views = 2 * s.chunk_size
    pos = np.asarray(jax.random.randint(k, (n_views, 2), lo, hi + 1), np.int32)
    env_index = np.asarray(jnp.arange(n_views) % s.n_environments, np.int32)
    sense_jit = jax.jit(sense)
    quant_jit = jax.jit(quantise, static_argnames="layout")
    pos_j, env_j = jnp.asarray(pos), jnp.asarray(env_index)

    def lean_sense():
        out = []
        for st in range(0, n_views, lean.SENSE_BLOCK):
            sl = slice(st, st + lean.SENSE_BLOCK)
            out.append(lean.sense(ctx.lean_readout, ctx.envs_flat, ctx.env_size, env_index[sl], pos[sl]))
        return out

    ours_sense, base_sense = measure_pair(lambda: sense_jit(ctx.readout, ctx.envs(), env_j, pos_j), lean_sense,
                                          repeats=s.repeats)
    sensed, blocks = ours_sense["out"], base_sense["out"]
    ours_quant, base_quant = measure_pair(
        lambda: quant_jit(sensed, ctx.centroids(), layout=ctx.layout),
        lambda: np.concatenate([lean.quantise(b, centroids_np, ctx.lean_layout) for b in blocks]),
        repeats=s.repeats)
    agree = float(np.mean(np.asarray(ours_quant["out"]) == base_quant["out"]))
    sense_diff = max(float(np.abs(np.concatenate([b[layer] for b in blocks], axis=1) - np.asarray(x)).max())
                     for layer, x in enumerate(sensed))
    # As the pipeline explores at this scale: one state map per environment, then lookups.
    # Two passes over the same chunks: the first compiles, the second is the steady state.
    passes, identical = [], True
    for _ in range(2):
        t0 = time.perf_counter()
        maps = {}
        for i in range(ctx.n_chunks):
            e = i % s.n_environments
            if e not in maps:
                maps[e] = state_map(ctx.envs(), jnp.int32(e), ctx.readout, ctx.centroids(), layout=ctx.layout,
                                    block=s.chunk_size)
            t = jax.block_until_ready(ctx.explore(i, states=maps[e]))
            sl = slice(i * s.chunk_size, (i + 1) * s.chunk_size)
            identical &= bool(np.array_equal(np.asarray(t.pre), ctx._states[0][sl])
                              and np.array_equal(np.asarray(t.post), ctx._states[1][sl]))
        passes.append(time.perf_counter() - t0)
    with_maps = scaled({"first_s": passes[0], "steady_s": passes[1], "compile_s": max(passes[0] - passes[1], 0.0),
                        "times": [passes[1]]}, 1e6 / n_total)

    # explore() itself, as pipeline.run calls it: per environment a map, chunks that only
    # tally (saccade, position) pairs, and the distinct pairs counted with their weights.
    n_per_env = n_total // s.n_environments
    passes, counted = [], None
    for _ in range(2):
        t0 = time.perf_counter()
        progress = explore(ctx.k_explore, ctx.envs(), ctx.readout, ctx.centroids(), ctx.shifts, ctx.layout,
                           counts_init(ctx.layout.rf_n_states, len(ctx.saccades)), n_saccades=n_per_env,
                           chunk_size=s.chunk_size, margin=ctx.margin, states=True,
                           progress_bar=False)
        counted = counts_total(progress.counts)
        passes.append(time.perf_counter() - t0)
    pipeline_path = scaled({"first_s": passes[0], "steady_s": passes[1], "compile_s": max(passes[0] - passes[1], 0.0),
                            "times": [passes[1]]}, 1e6 / n_total)
    # The same saccades as the chunks above when every environment got the same whole chunks.
    same_counts = bool(np.array_equal(counted, ctx.counts())) if ctx.n_chunks % s.n_environments == 0 else None

    f = 1e6 / s.chunk_size
    rows = [
        make_row("exploration", f"explore() as the pipeline runs it: state maps, tallied (saccade, position) pairs "
                 f"and their weighted counts, per 1e6 saccades ({s.n_environments} x {n_per_env}), counting "
                 f"included", pipeline_path, base,
                 baseline="lean NumPy exploration alone (its counting, the counts rows' baseline, excluded)",
                 checks={} if same_counts is None else {"counts_identical_to_bincount_of_every_saccade": same_counts}),
        make_row("exploration", f"exploration with state maps (the pipeline's path here), per 1e6 saccades "
                 f"({len(maps)} maps, {ctx.n_chunks} chunks of lookups)", with_maps, base,
                 baseline="lean NumPy, only sampled pixels, blocks of 4096 views",
                 checks={"states_identical_to_per_view": identical},
                 note="a map holds every RF's state at every retina position: (H-R+1)^2 views per environment"),
        make_row("exploration", f"explore_chunk (render+encode+quantise), per 1e6 saccades ({ctx.n_chunks} chunks of "
                 f"{s.chunk_size}, {n_total} saccades)", ours, base,
                 baseline="lean NumPy, only sampled pixels, blocks of 4096 views",
                 note="compile = first chunk minus the median chunk"),
        make_row("exploration", "  sense only (gather + affine), per 1e6 saccades", scaled(ours_sense, f),
                 scaled(base_sense, f), baseline="NumPy gather of the 784 sampled pixels",
                 checks={"max_abs_diff_vs_numpy": sense_diff}),
        make_row("exploration", "  nearest prototype only (quantise), per 1e6 saccades", scaled(ours_quant, f),
                 scaled(base_quant, f), baseline="NumPy batched matmul per layer",
                 checks={"state_agreement_vs_numpy": agree}),
    ]
    return rows


def _count_variants(ctx: Context, pre, post, motor, *, realistic: bool) -> list[dict]:
    s = ctx.sizes
    n_states, q = ctx.n_states, len(ctx.saccades)
    t = pre.shape[0]
    f = 1e6 / t
    tag = "[realistic]" if realistic else "[random]"
    rows = []
    ours, base = measure_pair(
        lambda: transition_counts(pre, post, motor, n_states=n_states, n_motors=q),
        lambda: lean.blocked_bincount_counts(pre, post, motor, n_states=n_states, n_motors=q),
        repeats=s.heavy_repeats)
    ref = base["out"]
    if realistic:
        ctx._counts = ref
    bname = f"blocked np.bincount, one (a,.) row block per call, {lean.COUNT_BLOCK} saccades per block"
    exact = bool(np.array_equal(np.asarray(ours["out"], np.int64), ref))
    rows.append(make_row("counts", f"{tag} transition_counts(auto), validated, one call, per 1e6",
                         scaled(ours, f), scaled(base, f), baseline=bname, checks={"exact": exact},
                         target=TARGETS["counts"]))

    def pipeline_path():
        state = counts_init(n_states, q)
        for st in range(0, t, s.chunk_size):
            sl = slice(st, st + s.chunk_size)
            state = counts_update(state, pre[sl], post[sl], motor[sl], validate=False)
        return counts_total(state)

    ours_p = measure(pipeline_path, repeats=s.heavy_repeats)
    rows.append(make_row("counts", f"  {tag} counts_update per {s.chunk_size} chunk (pipeline path), per 1e6",
                         scaled(ours_p, f), scaled(base, f), baseline=bname,
                         checks={"exact": bool(np.array_equal(ours_p["out"], ref))}, target=TARGETS["counts"]))
    if realistic:
        v = measure(lambda: validate_transitions(pre, post, motor, n_states=n_states, n_motors=q),
                    repeats=s.heavy_repeats)
        rows.append(make_row("counts", f"  {tag} validate_transitions alone, per 1e6", scaled(v, f), None,
                             note="part of transition_counts"))
    try:
        from sensorimotor_jax._kernels.numba_counts import count_rows

        off = ctx.layout.state_offsets.astype(np.int32)
        rows_i = np.ascontiguousarray(pre + off[None])
        cols_i = np.ascontiguousarray(post + off[None])
        s_tot = ctx.layout.total_states
        ones = np.ones(len(motor), np.int32)

        def kernel():
            out = np.zeros((q, s_tot, s_tot), np.int32)
            return count_rows(rows_i, cols_i, motor, ones, out)

        k = measure(kernel, repeats=s.heavy_repeats)
        rows.append(make_row("counts", f"  {tag} numba count_rows kernel alone, per 1e6",
                             scaled(k, f), scaled(base, f), baseline=bname,
                             checks={"exact": bool(np.array_equal(k["out"], ref)),
                                     "ns_per_increment_per_core": k["steady_s"] / (t * 49 * 49) * 1e9 * os.cpu_count()},
                             note="machine limit estimate ~1.2 s (1 ns/increment/core, 2 cores)"))
    except ImportError as e:  # pragma: no cover - numba missing
        rows.append(make_row("counts", "  numba kernel", {"steady_s": float("nan"), "compile_s": 0, "first_s": 0},
                             None, note=f"unavailable: {e}"))
    return rows


def bench_counts(ctx: Context) -> list[dict]:
    s = ctx.sizes
    n_states, q = ctx.n_states, len(ctx.saccades)
    pre, post, motor = ctx.states()
    rows = _count_variants(ctx, pre, post, motor, realistic=True)
    rng = np.random.default_rng(3)
    t = pre.shape[0]
    limits = np.asarray(n_states)
    rpre = (rng.random((t, len(n_states))) * limits).astype(np.int32)
    rpost = (rng.random((t, len(n_states))) * limits).astype(np.int32)
    rmot = rng.integers(0, q, t).astype(np.int32)
    rows += _count_variants(ctx, rpre, rpost, rmot, realistic=False)
    del rpre, rpost, rmot
    # The other backends on a slice of the realistic states.
    for backend, t_small in (("scatter", s.scatter_t), ("onehot", s.onehot_t)):
        t_small = min(t_small, t)
        sl = slice(0, t_small)
        p, o, m = jnp.asarray(pre[sl]), jnp.asarray(post[sl]), jnp.asarray(motor[sl])
        ours, base = measure_pair(
            lambda p=p, o=o, m=m, backend=backend: transition_counts(p, o, m, n_states=n_states, n_motors=q,
                                                                     backend=backend),
            lambda sl=sl: lean.blocked_bincount_counts(pre[sl], post[sl], motor[sl], n_states=n_states, n_motors=q),
            repeats=1)
        exact = bool(np.array_equal(np.asarray(ours["out"], np.int64), base["out"]))
        f = 1e6 / t_small
        rows.append(make_row("counts", f"  [realistic] transition_counts({backend}) at T={t_small}, scaled to 1e6",
                             scaled(ours, f), scaled(base, f), baseline="blocked np.bincount, same T",
                             checks={"exact": exact}))
    return rows


def bench_information(ctx: Context) -> list[dict]:
    s = ctx.sizes
    counts = ctx.counts()
    mi_fn = jax.jit(functools.partial(normalized_mutual_information, n_states=ctx.n_states))
    ours, base = measure_pair(lambda: np.asarray(mi_fn(counts.astype(np.float32))),
                              lambda: lean.mutual_information(counts, ctx.n_states), repeats=max(s.repeats, 3))
    ctx._mi = base["out"]
    diff = float(np.abs(ours["out"].astype(np.float64) - base["out"]).max())
    q, a, n0 = len(ctx.saccades), ctx.layout.n_rf, ctx.n_states[0]
    return [make_row("information", f"normalised MI, all {q * a * a} blocks, counts of "
                     f"{int(counts[:, :n0, :n0].sum())} saccades", ours, base,
                     baseline="vectorised NumPy float64 (np.add.reduceat)",
                     checks={"max_abs_diff_vs_float64": diff}, target=TARGETS["information"],
                     note="includes the float32 cast of the counts and the copy back, as pipeline.run does")]


def bench_search(ctx: Context) -> list[dict]:
    s = ctx.sizes
    lo, hi = ctx.range
    counts, mi = ctx.counts(), ctx.mi()
    env = squares_environment(ctx.k_search_env)
    shifts = jnp.asarray(ctx.shifts)
    centroids = ctx.centroids()

    def ours_fn():
        policy = search_policy(mi, counts, ctx.layout, ctx.saccades)
        trials = run_search(ctx.k_search, env, ctx.readout, centroids, shifts, policy, layout=ctx.layout,
                            n_trials=s.search_trials, lo=lo, hi=hi)
        return jax.tree.map(np.asarray, trials)

    env_np, centroids_np = np.asarray(env), [np.asarray(c) for c in centroids]

    def lean_fn():
        policy = lean.search_policy(mi, counts, ctx.lean_layout, ctx.saccades)
        return lean.search(np.random.default_rng(4), env_np, ctx.lean_readout, centroids_np, ctx.lean_layout,
                           ctx.saccades, policy, s.search_trials, lo, hi)

    ours, base = measure_pair(ours_fn, lean_fn, repeats=s.repeats)
    succ = float(np.mean(ours["out"].success))
    return [make_row("search", f"visual search, {s.search_trials} trials (policy + trials)", ours, base,
                     baseline="NumPy (senses only layer 1 and the fovea)",
                     checks={"success_rate": succ, "success_rate_numpy": base["out"]["success_rate"]})]


def bench_end_to_end(ctx: Context, workdir: Path) -> tuple[list[dict], dict]:
    """Both whole runs as separate processes: wall time, stage times, peak memory.

    Ours runs first with an empty XLA compilation cache (``cold``: every compile counted),
    then, at full scale, again with the cache that run left (``warm``: what every later
    default run costs), and once with 10x fewer saccades to see whether memory grows.
    """
    s = ctx.sizes
    py = sys.executable
    env = dict(os.environ)
    env.setdefault("MPLBACKEND", "Agg")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    overrides = list(APP_QUICK_OVERRIDES if s.e2e_quick else [])
    overrides.append(f"compilation_cache={workdir / 'xla-cache'}")
    overrides.append(f"program_cache={workdir / 'program-cache'}")  # cold = both caches empty
    info = {"overrides": overrides, "via": "app"}
    runs = {}

    def ours_run(name, extra):
        out = workdir / name
        cmd = [py, "-m", "sensorimotor_jax", f"hydra.run.dir={out}", *extra]
        r = run_subprocess(cmd, log_path=str(workdir / f"{name}.log"), env=env)
        results = out / "results.json"
        if results.exists():
            payload = json.loads(results.read_text())
            r["timings"] = payload.get("timings", {})
            r["metrics"] = {k: v for k, v in payload.get("metrics", {}).items() if isinstance(v, int | float)}
        if r["returncode"] != 0:
            r["log_tail"] = Path(r["log"]).read_text()[-3000:]
        print(f"[bench]   {name}: {r['wall_s']:.1f} s wall, {r['maxrss_mib']:.0f} MiB peak, rc {r['returncode']}",
              flush=True)
        return r

    runs["ours_cold"] = ours_run("ours_cold", overrides)
    lean_cmd = [py, "-m", "benchmarks.lean_numpy_pipeline", "--out", str(workdir / "lean"),
                "--json", str(workdir / "lean.json"), *(["--quick"] if s.e2e_quick else [])]
    runs["lean"] = run_subprocess(lean_cmd, log_path=str(workdir / "lean.log"), env=env)
    print(f"[bench]   lean: {runs['lean']['wall_s']:.1f} s wall, {runs['lean']['maxrss_mib']:.0f} MiB peak", flush=True)
    if (workdir / "lean.json").exists():
        payload = json.loads((workdir / "lean.json").read_text())
        runs["lean"]["timings"] = payload["timings"]
        runs["lean"]["metrics"] = payload["metrics"]
    if not s.e2e_quick:
        runs["ours_warm"] = ours_run("ours_warm", overrides)
    if s.memory_check:
        runs["ours_10x_fewer_saccades"] = ours_run("ours_small", [*overrides, "exploration.n_saccades=10000"])
    pair_walls = []  # (ours warm, lean): the machine's speed drifts, so alternate and take medians
    if not s.e2e_quick:
        pair_walls.append((runs["ours_warm"]["wall_s"], runs["lean"]["wall_s"]))
        for i in range(s.e2e_pairs):
            w_i = ours_run(f"ours_warm_{i + 2}", overrides)
            b_i = run_subprocess(lean_cmd, log_path=str(workdir / f"lean_{i + 2}.log"), env=env)
            print(f"[bench]   lean: {b_i['wall_s']:.1f} s wall", flush=True)
            runs[f"ours_warm_{i + 2}"], runs[f"lean_{i + 2}"] = w_i, b_i
            pair_walls.append((w_i["wall_s"], b_i["wall_s"]))
    info["runs"] = runs
    o, b, w = runs["ours_cold"], runs["lean"], runs.get("ours_warm")
    rows = []
    mem = {"ours_maxrss_mib": o["maxrss_mib"], "lean_maxrss_mib": b["maxrss_mib"]}
    if "ours_10x_fewer_saccades" in runs:
        mem["ours_10x_fewer_saccades_maxrss_mib"] = runs["ours_10x_fewer_saccades"]["maxrss_mib"]
    scale = "quick sizes" if s.e2e_quick else "paper scale"
    target = TARGETS["end_to_end"] if not s.e2e_quick else {}
    lean_m = {"steady_s": b["wall_s"], "first_s": b["wall_s"], "compile_s": 0.0}
    compile_total = max(o["wall_s"] - w["wall_s"], 0.0) if w else 0.0
    rows.append(make_row("end_to_end", f"whole run, process wall, empty compile cache ({scale}; {info['via']})",
                         {"steady_s": o["wall_s"], "first_s": o["wall_s"], "compile_s": compile_total}, lean_m,
                         baseline="python -m benchmarks.lean_numpy_pipeline",
                         checks={**mem, "both_ok": o["returncode"] == 0 and b["returncode"] == 0,
                                 "structure_recovery": o.get("metrics", {}).get("structure_recovery"),
                                 "structure_recovery_lean": b.get("metrics", {}).get("structure_recovery"),
                                 "search_success": o.get("metrics", {}).get("search_success_rate"),
                                 "search_success_lean": b.get("metrics", {}).get("search_success_rate")},
                         target=target, note="imports, compile, figures and saving included on both sides; "
                         "compile column = cold wall - warm wall"))
    if w:
        rows.append(make_row("end_to_end", f"whole run, process wall, warm compile cache ({scale})",
                             {"steady_s": w["wall_s"], "first_s": w["wall_s"], "compile_s": 0.0}, lean_m,
                             baseline="python -m benchmarks.lean_numpy_pipeline",
                             checks={"ours_maxrss_mib": w["maxrss_mib"]}, target=target))
    if len(pair_walls) > 1:
        ours_w, lean_w = (sorted(x)[len(x) // 2] for x in zip(*pair_walls))
        ratios = [bw / ow for ow, bw in pair_walls]
        ours_m = {"steady_s": ours_w, "first_s": ours_w, "compile_s": 0.0, "times": [p[0] for p in pair_walls]}
        lean_pm = {"steady_s": lean_w, "first_s": lean_w, "compile_s": 0.0, "times": [p[1] for p in pair_walls]}
        rows.append(make_row("end_to_end", f"whole run, warm caches, median of {len(pair_walls)} alternated pairs",
                             ours_m, lean_pm,
                             baseline="python -m benchmarks.lean_numpy_pipeline",
                             checks={"pair_ratios": [round(r, 3) for r in ratios],
                                     "median_pair_ratio": sorted(ratios)[len(ratios) // 2]},
                             target=target, note="ours warm, lean, ours warm, lean, ...; medians of each side"))
    ot, bt, wt = o.get("timings", {}), b.get("timings", {}), (w or {}).get("timings", {})
    pairs = [("environments", "environments"), ("kmeans", "kmeans"), ("exploration", ("exploration", "counts")),
             ("information", "information"), ("search", "search"), ("figures", "saving")]
    for ours_key, base_key in pairs:
        if ours_key not in ot:
            continue
        bval = sum(bt.get(k, 0.0) for k in base_key) if isinstance(base_key, tuple) else bt.get(base_key)
        name = f"  stage {ours_key}" + (" (+counts)" if ours_key == "exploration" else "")
        if ours_key == "figures":
            name = "  figures + saving (ours: 2 figures; lean: npz + 1 figure)"
        cold_t = ot[ours_key]
        comp = max(cold_t - wt[ours_key], 0.0) if ours_key in wt else 0.0
        rows.append(make_row("end_to_end", name, {"steady_s": cold_t, "first_s": cold_t, "compile_s": comp},
                             {"steady_s": bval, "first_s": bval, "compile_s": 0.0} if bval is not None else None,
                             baseline="lean stage",
                             note="ours = stage time of the cold run; compile = cold - warm stage time"))
    return rows, info


# ----------------------------------------------------------------------------- main
def machine_info() -> dict:
    import sklearn

    try:
        import numba

        numba_version = numba.__version__
    except ImportError:
        numba_version = None
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jax_backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "numpy": np.__version__,
        "sklearn": sklearn.__version__,
        "numba": numba_version,
        "loadavg_at_start": load,
        "openblas_env_unset": os.environ.get("SENSORIMOTOR_BENCH_UNSET", ""),
        "git_commit": _git("rev-parse", "--short", "HEAD"),
        "git_dirty_files": _git("status", "--porcelain", "--", "sensorimotor_jax").count("\n") + 1
        if _git("status", "--porcelain", "--", "sensorimotor_jax") else 0,
    }


def _git(*args) -> str:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.run", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes (about 2 minutes)")
    parser.add_argument("--stages", default=",".join(STAGES), help=f"comma-separated subset of {','.join(STAGES)}")
    parser.add_argument("--tag", default=None, help="result file name (default: quick / full, +backend off CPU)")
    parser.add_argument("--out-dir", default=str(HERE / "results"))
    parser.add_argument("--no-plot", action="store_true")
    args = parser.parse_args(argv)
    stages = [x.strip() for x in args.stages.split(",") if x.strip()]
    unknown = set(stages) - set(STAGES)
    if unknown:
        parser.error(f"unknown stages {sorted(unknown)}; choose from {STAGES}")
    sizes = QUICK if args.quick else FULL
    if jax.default_backend() != "cpu":  # accelerators: the one-hot counts at full size
        sizes = dataclasses.replace(sizes, onehot_t=sizes.explore_saccades)
    mode = "quick" if args.quick else "full"
    tag = args.tag or (mode if jax.default_backend() == "cpu" else f"{mode}-{jax.default_backend()}")
    meta = machine_info()
    meta.update(mode=mode, sizes=dataclasses.asdict(sizes), stages=stages,
                command="python -m benchmarks.run " + " ".join(argv if argv is not None else sys.argv[1:]))
    print(f"[bench] {mode} mode on {meta['jax_backend']} ({meta['cpu_count']} CPUs), stages: {', '.join(stages)}")
    print(f"[bench] load average at start: {meta['loadavg_at_start']}")
    ctx = Context(sizes)
    rows, extra = [], {}
    t_suite = time.perf_counter()
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{tag}.json"

    def save(partial: bool) -> dict:
        meta["suite_wall_s"] = time.perf_counter() - t_suite
        meta["suite_maxrss_mib"] = maxrss_mib()
        meta["loadavg_at_end"] = os.getloadavg() if hasattr(os, "getloadavg") else None
        meta["partial"] = partial
        result = {"meta": meta, "rows": rows, **extra}
        path.write_text(json.dumps(result, indent=1, default=_json_default))
        return result

    with tempfile.TemporaryDirectory(prefix="smj-bench-") as tmp:
        for stage in stages:
            t0 = time.perf_counter()
            if stage == "end_to_end":
                stage_rows, extra["end_to_end"] = bench_end_to_end(ctx, Path(tmp))
            else:
                stage_rows = globals()[f"bench_{stage}"](ctx)
            rows += stage_rows
            print_rows(stage_rows, f"{stage}  ({time.perf_counter() - t0:.0f} s)")
            save(partial=True)  # a run cut short still leaves its finished stages
        if "end_to_end" in extra:
            keep = Path(args.out_dir) / f"{tag}-logs"
            shutil.rmtree(keep, ignore_errors=True)
            keep.mkdir(parents=True, exist_ok=True)
            for log in Path(tmp).glob("*.log"):
                shutil.copy(log, keep / log.name)
    result = save(partial=False)
    print(f"\n[bench] wrote {path}")
    if not args.no_plot:
        from benchmarks.plot import plot_results

        png = plot_results(result, out_dir / f"{tag}.png")
        print(f"[bench] wrote {png}")
    print(f"[bench] suite took {meta['suite_wall_s']:.0f} s")
    return result


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")
