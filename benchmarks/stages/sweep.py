"""Stage ``sweep``: a Hydra multirun of 8 paper runs (seeds 0-7) on the joblib launcher, two
jobs at a time, against the bound ``8 x one warm single run / 2 cores``.

Each single run pays the interpreter, the imports, Hydra and loading its programs; the
launcher's worker processes are reused across jobs, so a sweep pays them once per worker.
The caches are warmed by one single run first; the warm single run is the median of two.
The row's figure is sweep wall / bound (the issue's target: <= 1.3).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from benchmarks.context import ROOT, TARGETS, Context, app_overrides
from benchmarks.timing import StageTimer, run_subprocess

N_JOBS = 8
N_WORKERS = 2


def bench(ctx: Context, timer: StageTimer) -> dict:
    from benchmarks import lean_numpy_pipeline as lean
    from benchmarks.stages.end_to_end import _app_key, _median, _wall

    s = ctx.sizes
    workdir = Path(ctx.workdir) / "sweep"
    workdir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env.setdefault("MPLBACKEND", "Agg")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    overrides = app_overrides(lean.TINY if s.e2e_tiny else lean.QUICK) if s.e2e_quick else []
    overrides += [f"{_app_key('compilation_cache')}={workdir / 'xla-cache'}",
                  f"{_app_key('program_cache')}={workdir / 'program-cache'}", "run.progress_bar=false"]
    app = [sys.executable, "-m", "sensorimotor_jax"]

    def single(name):
        r = run_subprocess([*app, f"hydra.run.dir={workdir / name}", *overrides], log_path=str(workdir / f"{name}.log"),
                           env=env)
        print(f"[bench]   {name}: {r['wall_s']:.1f} s wall, rc {r['returncode']}", flush=True)
        return r

    runs = {"fill_caches": single("fill_caches")}
    runs["warm_1"] = single("warm_1")
    seeds = ",".join(str(i) for i in range(N_JOBS))
    cmd = [*app, "-m", "hydra/launcher=joblib", f"hydra.launcher.n_jobs={N_WORKERS}", f"seed={seeds}",
           f"hydra.sweep.dir={workdir / 'multirun'}", *overrides]
    runs["sweep"] = run_subprocess(cmd, log_path=str(workdir / "sweep.log"), env=env)
    print(f"[bench]   sweep of {N_JOBS}: {runs['sweep']['wall_s']:.1f} s wall, rc {runs['sweep']['returncode']}",
          flush=True)
    runs["warm_2"] = single("warm_2")
    warm = _median([runs["warm_1"]["wall_s"], runs["warm_2"]["wall_s"]])
    bound = N_JOBS * warm / N_WORKERS
    done = sum((workdir / "multirun" / str(i) / "results.json").exists() for i in range(N_JOBS))
    sweep = runs["sweep"]["wall_s"]
    timer.row(f"sweep of {N_JOBS} paper runs, joblib n_jobs={N_WORKERS}: wall / ({N_JOBS} x warm run / {N_WORKERS})",
              {"steady_s": sweep / bound, "first_s": sweep / bound, "compile_s": 0.0}, None, unit="x",
              checks={"sweep_wall_s": sweep, "warm_single_run_s": warm, "bound_s": bound, "jobs_done": done,
                      "returncode": runs["sweep"]["returncode"]},
              target=TARGETS["sweep"] if not s.e2e_quick else {},
              note="the figure is a ratio (target <= 1.3), not seconds; caches warm on both sides")
    timer.row(f"  sweep of {N_JOBS}, wall", _wall(sweep), _wall(bound), baseline=f"{N_JOBS} x warm run / {N_WORKERS}")
    return {"runs": runs}
