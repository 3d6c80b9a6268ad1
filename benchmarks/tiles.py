"""Tiles against no tiles, in one process: :func:`explore_chunk` (a 256² noise and a squares
image, and a noise field's seed with ``pixels=field_view_pixels``), with 2048-view tiles and untiled (the path before
NOTES v12), paper retina, chunks of 2e4 saccades, alternated pairs; the states must be
identical. Steady state only (each program is compiled before the pairs).

    python -m benchmarks.tiles [--pairs 8]
"""

from __future__ import annotations

import argparse
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

import sensorimotor_jax.exploration as ex
from sensorimotor_jax.environment import (
    FIELD_SIDE,
    NoiseField,
    field_view_pixels,
    make_environments,
    noise_environment,
    squares_environment,
)
from sensorimotor_jax.retina import RetinaLayout, position_range, saccade_set, saccade_shifts_px
from sensorimotor_jax.sensor import init_sensor, readout_tables
from sensorimotor_jax.worlds import image_pixels

T = 20_000
UNTILED = 10**9


def _programs(layout: RetinaLayout) -> dict:
    """``{(case, tile): jitted start -> Transitions}``, each traced under its tile size."""
    key = jax.random.key(0)
    readout = readout_tables(init_sensor(key, layout), layout)
    cents = tuple(jax.random.uniform(jax.random.fold_in(key, layer), (len(rfs), layout.n_states[layer],
                                                                       layout.layer_dim(layer)), maxval=255.0)
                  for layer, rfs in enumerate(layout.rfs_of_layer))
    shifts = jnp.asarray(saccade_shifts_px(layout, saccade_set(layout, "layer1")), jnp.int32)
    margin = int(np.abs(np.asarray(shifts)).max())
    cases = {}
    for name, make in (("noise", functools.partial(noise_environment, size=256)), ("squares", squares_environment)):
        envs = make_environments(key, make, 2)
        uniform = ex.uniform_view_map(envs[0], size=layout.size_px)
        cases[name] = ((envs[0], uniform), image_pixels, *position_range(256, layout, margin))
    cases["field"] = ((NoiseField().environments(key, 2).world(0), None), field_view_pixels,
                      *position_range(FIELD_SIDE, layout, margin))
    programs, default = {}, ex._TILE
    try:
        for name, ((world, uniform), pixels, lo, hi) in cases.items():
            outs = []
            for tile in (default, UNTILED):
                ex._TILE = tile  # read when the program is traced, on its first call below

                def chunk(start, world=world, uniform=uniform, pixels=pixels, lo=lo, hi=hi):
                    return ex.explore_chunk.__wrapped__(key, world, uniform, readout, cents, shifts, start,
                                                        jnp.int32(T), jnp.full((2,), hi, jnp.int32), layout=layout,
                                                        chunk_size=T, lo=lo, pixels=pixels)

                f = jax.jit(chunk)
                outs.append(jax.block_until_ready(f(jnp.int32(0))))
                programs[(name, tile)] = f
            if not all(bool(jnp.array_equal(a, b)) for a, b in zip(*outs, strict=True)):
                raise AssertionError(f"{name}: tiled and untiled states differ")
    finally:
        ex._TILE = default
    return programs


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=8)
    args = parser.parse_args(argv)
    programs = _programs(RetinaLayout())
    times = {k: [] for k in programs}
    for rep in range(args.pairs):
        for k, f in programs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(jnp.int32(rep * T)))
            times[k].append(time.perf_counter() - t0)
    for name in dict.fromkeys(k[0] for k in programs):
        tiled, untiled = np.array(times[(name, ex._TILE)]), np.array(times[(name, UNTILED)])
        ratio = untiled / tiled
        print(f"{name}: tiled {np.median(tiled) / T * 1e6:.2f} µs per saccade, untiled "
              f"{np.median(untiled) / T * 1e6:.2f}; untiled / tiled {np.median(ratio):.2f} "
              f"({ratio.min():.2f}-{ratio.max():.2f} over {args.pairs} pairs); states identical")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
