"""What the stage modules share: problem sizes, targets, and the inputs computed once per run.

A :class:`Context` builds the environments, K-means views, prototypes, exploration states,
counts and MI lazily, the first time a stage needs them; a stage that computes one of them
anyway (while timing it) hands it over with :meth:`Context.keep`, so later stages reuse it.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import lean_numpy_pipeline as lean
from sensorimotor_jax.environment import make_environments, squares_environment
from sensorimotor_jax.exploration import explore_chunk, sample_sensory_vectors, uniform_view_map
from sensorimotor_jax.kmeans import fit_prototypes
from sensorimotor_jax.pipeline import stage_keys
from sensorimotor_jax.retina import RetinaLayout, position_range, saccade_geometry
from sensorimotor_jax.sensor import init_sensor, readout_tables
from sensorimotor_jax.worlds import image_pixels

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

# Targets from issue 5 (2-core CPU, paper layout, 1e6 transitions).
TARGETS = {
    "kmeans": {"ratio_min": 3.0},
    "counts": {"ratio_min": 3.0, "steady_max_s": 2.0},
    "information": {"steady_max_s": 0.2},
    "end_to_end": {"ratio_min": 3.0, "steady_max_s": 30.0},
    "figures": {"steady_max_s": 0.5},  # issue 23: a run's wall grows by at most 0.5 s with its figures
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
    e2e_tiny: bool = False  # end to end at the lean pipeline's --tiny sizes (implies e2e_quick)
    e2e_pairs: int = 2  # extra (warm ours, lean) pairs, alternated, for a median ratio
    memory_check: bool = True
    eager_rows: bool = True  # also time the eager (un-jitted) one-off calls; their compile is slow


FULL = Sizes()
QUICK = Sizes(kmeans_samples=5_000, kmeans_max_iter=30, explore_saccades=60_000, scatter_t=10_000, onehot_t=1_000,
              repeats=2, e2e_quick=True, e2e_pairs=0, memory_check=False, eager_rows=False)
# A smoke test of every stage module: nothing it measures means anything.
TINY = Sizes(n_environments=2, kmeans_samples=1_000, kmeans_max_iter=5, explore_saccades=4_000, chunk_size=2_000,
             scatter_t=1_000, onehot_t=200, search_trials=50, repeats=1, heavy_repeats=1, e2e_quick=True,
             e2e_tiny=True, e2e_pairs=0, memory_check=False, eager_rows=False)

_APP_KEYS = {"n_environments": "exploration.n_environments", "n_saccades": "exploration.n_saccades",
             "chunk_size": "exploration.chunk_size", "kmeans_samples": "kmeans.n_samples",
             "kmeans_max_iter": "kmeans.max_iter", "search_trials": "search.n_trials"}


def app_overrides(lean_sizes: dict) -> list[str]:
    """The lean pipeline's size overrides (e.g. :data:`lean.QUICK`) as the Hydra app's overrides."""
    return [f"{_APP_KEYS[k]}={v}" for k, v in lean_sizes.items()]


class Context:
    """Inputs shared by the stages, computed once (lazily) and reused by later stages."""

    def __init__(self, sizes: Sizes, seed: int = 0, workdir: Path | None = None):
        self.sizes = sizes
        self.workdir = workdir  # scratch space of the end-to-end stage
        self.key = jax.random.key(seed)
        self.layout = RetinaLayout()
        self.lean_layout = lean.LeanLayout(self.layout.grid, self.layout.rf_size, self.layout.decimation,
                                           self.layout.n_states)
        self.saccades, self.shifts, self.margin = saccade_geometry(self.layout, "layer1")
        keys = stage_keys(self.key)  # the run's own keys, as pipeline.run splits them
        self.k_sensor, self.k_envs, self.k_samples, self.k_kmeans = keys.sensor, keys.envs, keys.samples, keys.kmeans
        self.k_explore, self.k_search_env, self.k_search = keys.explore, keys.search_env, keys.search
        self.sensor = init_sensor(self.k_sensor, self.layout)
        self.readout = readout_tables(self.sensor, self.layout)
        self._kept: dict = {}

    def keep(self, **values) -> None:
        """Hand over inputs a stage computed anyway: envs, samples, centroids, states, counts, mi."""
        unknown = set(values) - {"envs", "samples", "centroids", "states", "counts", "mi"}
        if unknown:
            raise ValueError(f"Context.keep: unknown inputs {sorted(unknown)}.")
        self._kept.update(values)

    def _get(self, name, make):
        if name not in self._kept:
            self._kept[name] = make()
        return self._kept[name]

    @property
    def n_states(self):
        return self.layout.rf_n_states

    def envs(self):
        return self._get("envs", lambda: jax.block_until_ready(
            make_environments(self.k_envs, squares_environment, self.sizes.n_environments)))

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
        lo, hi = self.range
        return self._get("samples", lambda: jax.block_until_ready(sample_sensory_vectors(
            self.k_samples, self.envs(), self.readout, n_samples=self.sizes.kmeans_samples, lo=lo, hi=hi)))

    def centroids(self):
        def fit():
            jitted = jax.jit(fit_prototypes, static_argnames=("layout", "max_iter"))
            states = jitted(self.k_kmeans, self.samples(), self.layout, max_iter=self.sizes.kmeans_max_iter,
                            tol=self.sizes.kmeans_tol)
            return tuple(jax.block_until_ready(s.centroids) for s in states)

        return self._get("centroids", fit)

    def states(self):
        """Realistic (pre, post, motor) int32 NumPy transitions from our exploration."""
        def explore_all():
            parts = [[], [], []]
            for i in range(self.n_chunks):  # to uint8 chunk by chunk: one chunk of int32 at a time
                t = self.explore(i)
                for part, x in zip(parts, (t.pre, t.post, t.motor), strict=True):
                    part.append(np.asarray(x, np.uint8))
            return tuple(np.concatenate(part).astype(np.int32) for part in parts)

        return self._get("states", explore_all)

    def counts(self):
        def count():
            pre, post, motor = self.states()
            return lean.blocked_bincount_counts(pre, post, motor, n_states=self.n_states, n_motors=len(self.saccades))

        return self._get("counts", count)

    def mi(self):
        return self._get("mi", lambda: lean.mutual_information(self.counts(), self.n_states))

    @property
    def n_chunks(self) -> int:
        return -(-self.sizes.explore_saccades // self.sizes.chunk_size)

    @functools.cached_property
    def images(self):
        """Each environment's (H, W) image on the device (what :func:`explore` passes as its world)."""
        return [jax.block_until_ready(self.envs()[e]) for e in range(self.sizes.n_environments)]

    @functools.cached_property
    def uniform_maps(self):
        return [jax.block_until_ready(uniform_view_map(image, self.layout.size_px)) for image in self.images]

    def explore(self, i: int):
        """Chunk i of the exploration (environment i mod E), as :func:`explore` calls it."""
        lo, hi = self.range
        e = i % self.sizes.n_environments
        return call_explore_chunk(jax.random.fold_in(self.k_explore, e), self.images[e], self.uniform_maps[e],
                                  self.readout, self.centroids(), self.shifts, (i // self.sizes.n_environments)
                                  * self.sizes.chunk_size, self.sizes.chunk_size, layout=self.layout,
                                  chunk_size=self.sizes.chunk_size, lo=lo, hi=hi)


def call_explore_chunk(key, world, uniform_map, readout, centroids, shifts, start, n_valid, *, layout, chunk_size,
                       lo, hi, pixels=image_pixels):
    """:func:`explore_chunk` on plain Python and NumPy arguments (cast as it needs them): ``world``
    one (H, W) image (or a field's (2,) uint32 seed, with ``pixels=field_view_pixels`` and no
    ``uniform_map``), ``hi`` an int (both axes) or a (row, col) pair."""
    return explore_chunk(key=key, world=world, uniform_map=uniform_map, readout=readout, centroids=centroids,
                         shifts_px=jnp.asarray(shifts, jnp.int32), start=jnp.int32(start), n_valid=jnp.int32(n_valid),
                         hi=jnp.broadcast_to(jnp.asarray(hi, jnp.int32), (2,)), layout=layout, chunk_size=chunk_size,
                         lo=lo, pixels=pixels)
