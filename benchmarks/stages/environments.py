"""Stage ``environments``: :func:`make_environments` (jitted, and eager as a one-off call) vs NumPy slicing,
and the run's own path (:class:`~sensorimotor_jax.worlds.Generated`, its programs read from the caches)
in a fresh process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from benchmarks import lean_numpy_pipeline as lean
from benchmarks.context import ROOT, Context
from benchmarks.timing import StageTimer
from sensorimotor_jax.environment import make_environments, squares_environment

# A fresh process paints the run's images: the seconds of Generated.environments alone (imports excluded).
_FRESH = """
import functools, json, sys, time
import jax, numpy as np
from sensorimotor_jax import app
from sensorimotor_jax.environment import squares_environment
from sensorimotor_jax.pipeline import stage_keys
from sensorimotor_jax.worlds import Generated
app.enable_compilation_cache(sys.argv[1]); app.program_cache.enable(sys.argv[2])
t0 = time.perf_counter()
envs = Generated(functools.partial(squares_environment, size=256)).environments(stage_keys(jax.random.key(0)).envs,
                                                                                int(sys.argv[3]))
stack = np.stack([envs.image(e) for e in range(envs.n)])
print(json.dumps({"s": time.perf_counter() - t0, "white": float(np.mean(stack == 255))}))
"""


def fresh_process(n: int, workdir: Path) -> dict:
    """Seconds to paint ``n`` squares images in a fresh process: the first (caches empty) and a second one
    (caches warm), as a measurement (``first_s``, ``steady_s``)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-c", _FRESH, str(workdir / "xla-cache"), str(workdir / "program-cache"), str(n)]
    runs = [json.loads(subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout.splitlines()[-1])
            for _ in range(3)]
    first, warm = runs[0]["s"], [r["s"] for r in runs[1:]]
    return {"first_s": first, "steady_s": min(warm), "compile_s": max(first - min(warm), 0.0), "times": warm,
            "white": runs[-1]["white"]}


def bench(ctx: Context, timer: StageTimer) -> None:
    s = ctx.sizes
    jitted = jax.jit(make_environments, static_argnums=(1, 2))
    ours, base = timer.pair(lambda: jitted(ctx.k_envs, squares_environment, s.n_environments),
                            lambda: lean.make_environments(np.random.default_rng(0), s.n_environments))
    ctx.keep(envs=ours["out"])
    name = f"{s.n_environments} squares environments, 256x256"
    timer.row(name + " (jax.jit)", ours, base, baseline="NumPy slicing",
              checks={"white_fraction": float(np.mean(np.asarray(ours["out"]) == 255)),
                      "white_fraction_numpy": float(np.mean(base["out"] == 255))})
    if s.eager_rows:
        eager = timer.one(lambda: make_environments(ctx.k_envs, squares_environment, s.n_environments))
        timer.row(name + " (eager: every op compiled on its own)", eager, base, baseline="NumPy slicing")
    with tempfile.TemporaryDirectory(prefix="bench-envs-") as tmp:
        fresh = fresh_process(s.n_environments, Path(ctx.workdir or tmp))
    t0 = time.perf_counter()
    lean.make_environments(np.random.default_rng(0), s.n_environments)
    lean_s = time.perf_counter() - t0  # a fresh NumPy process pays nothing more
    timer.row(name + " (the run's path, a fresh process, caches warm; first_s: caches empty)", fresh,
              {"first_s": lean_s, "steady_s": lean_s, "compile_s": 0.0, "times": [lean_s]}, baseline="NumPy slicing",
              checks={"white_fraction": fresh.pop("white")}, target={"steady_max_s": 0.1})
