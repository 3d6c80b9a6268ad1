"""The benchmark suite: each stage of the library against a baseline, in one process.

Stages (``--stages``, comma separated; default all), one module each in
:mod:`benchmarks.stages`:

* ``environments``: :func:`make_environments` (jitted, and eager) vs NumPy slicing;
* ``kmeans``: the K-means views, and :func:`fit_prototypes` for all 49 RFs vs scikit-learn
  ``KMeans`` one RF at a time, on the same samples;
* ``exploration``: :func:`explore_chunk` vs the lean NumPy chunk, its two halves alone, one
  environment's :func:`state_map`, and :func:`explore` as the pipeline calls it;
* ``counts``: :func:`transition_counts` and the pipeline's ``Counter.update`` path vs the
  blocked NumPy bincount, on realistic and on random states, and the other backends;
* ``information``: jitted :func:`normalized_mutual_information` vs vectorised float64 NumPy;
* ``search``: :func:`search_policy` + :func:`run_search` vs NumPy;
* ``grounding``: the feature matches and groups, the stay counts and both maps, as
  :func:`pipeline.run` computes them, vs NumPy + scipy + scikit-learn's ``MDS``;
* ``end_to_end``: the Hydra app vs ``python -m benchmarks.lean_numpy_pipeline``, each in its
  own process, wall time and peak memory, and the warm run without its figures;
* ``sweep``: 8 paper runs on the joblib launcher vs 8 warm single runs on 2 cores.

Every row reports the steady-state time of ours and of the baseline, their ratio
(baseline / ours: above 1 means ours is faster) and our compile time (first call minus
steady state), measured in a :class:`benchmarks.timing.StageTimer`. Results go to
``benchmarks/results/<tag>.json`` and ``<tag>.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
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
import numpy as np

from benchmarks.context import FULL, HERE, QUICK, ROOT, TINY, Context
from benchmarks.stages import STAGES, entry
from benchmarks.timing import StageTimer, maxrss_mib


# ----------------------------------------------------------------------------- printing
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
    parser.add_argument("--tiny", action="store_true", help="smoke-test sizes: every stage runs, no figure means "
                        "anything")
    parser.add_argument("--stages", default=",".join(STAGES), help=f"comma-separated subset of {','.join(STAGES)}")
    parser.add_argument("--tag", default=None, help="result file name (default: quick / full, +backend off CPU)")
    parser.add_argument("--out-dir", default=str(HERE / "results"))
    parser.add_argument("--no-plot", action="store_true")
    args = parser.parse_args(argv)
    stages = [x.strip() for x in args.stages.split(",") if x.strip()]
    unknown = set(stages) - set(STAGES)
    if unknown:
        parser.error(f"unknown stages {sorted(unknown)}; choose from {STAGES}")
    if args.quick and args.tiny:
        parser.error("choose one of --quick and --tiny")
    sizes = TINY if args.tiny else QUICK if args.quick else FULL
    if jax.default_backend() != "cpu":  # accelerators: the one-hot counts at full size
        sizes = dataclasses.replace(sizes, onehot_t=sizes.explore_saccades)
    mode = "tiny" if args.tiny else "quick" if args.quick else "full"
    tag = args.tag or (mode if jax.default_backend() == "cpu" else f"{mode}-{jax.default_backend()}")
    meta = machine_info()
    meta.update(mode=mode, sizes=dataclasses.asdict(sizes), stages=stages,
                command="python -m benchmarks.run " + " ".join(argv if argv is not None else sys.argv[1:]))
    print(f"[bench] {mode} mode on {meta['jax_backend']} ({meta['cpu_count']} CPUs), stages: {', '.join(stages)}")
    print(f"[bench] load average at start: {meta['loadavg_at_start']}")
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
        ctx = Context(sizes, workdir=Path(tmp))
        for stage in stages:
            t0 = time.perf_counter()
            timer = StageTimer(stage, repeats=sizes.repeats)
            info = entry(stage)(ctx, timer)
            if info is not None:
                extra[stage] = info
            rows += timer.rows
            print_rows(timer.rows, f"{stage}  ({time.perf_counter() - t0:.0f} s)")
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
