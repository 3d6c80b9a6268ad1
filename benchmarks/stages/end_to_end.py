"""Stage ``end_to_end``: ``python -m sensorimotor_jax`` (the Hydra app) vs
``python -m benchmarks.lean_numpy_pipeline``, each in its own process: wall time, stage times
and peak memory.

Ours runs first with empty caches (``cold``: every trace and compile counted), then, at full
scale, again with the caches that run left (``warm``: what every later default run costs),
alternated with more lean runs for a median ratio, and once with 10x fewer saccades to see
whether memory grows.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from benchmarks import lean_numpy_pipeline as lean
from benchmarks.context import ROOT, TARGETS, Context, app_overrides
from benchmarks.timing import StageTimer, run_subprocess

LEAN_BASELINE = "python -m benchmarks.lean_numpy_pipeline"


def bench(ctx: Context, timer: StageTimer) -> dict:
    s = ctx.sizes
    workdir = Path(ctx.workdir)
    py = sys.executable
    env = dict(os.environ)
    env.setdefault("MPLBACKEND", "Agg")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    size_flag = "--tiny" if s.e2e_tiny else "--quick" if s.e2e_quick else None
    overrides = app_overrides(lean.TINY if s.e2e_tiny else lean.QUICK) if size_flag else []
    overrides.append(f"{_app_key('compilation_cache')}={workdir / 'xla-cache'}")
    overrides.append(f"{_app_key('program_cache')}={workdir / 'program-cache'}")  # cold = both caches empty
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
                "--json", str(workdir / "lean.json"), *([size_flag] if size_flag else [])]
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
    figure_pairs = []  # (ours warm, the same with run.figures=false), run back to back
    if not s.e2e_quick:
        pair_walls.append((runs["ours_warm"]["wall_s"], runs["lean"]["wall_s"]))
        for i in range(s.e2e_pairs):
            w_i = ours_run(f"ours_warm_{i + 2}", overrides)
            n_i = ours_run(f"ours_warm_{i + 2}_no_figures", [*overrides, "run.figures=false"])
            b_i = run_subprocess(lean_cmd, log_path=str(workdir / f"lean_{i + 2}.log"), env=env)
            print(f"[bench]   lean: {b_i['wall_s']:.1f} s wall", flush=True)
            runs[f"ours_warm_{i + 2}"], runs[f"ours_warm_{i + 2}_no_figures"], runs[f"lean_{i + 2}"] = w_i, n_i, b_i
            pair_walls.append((w_i["wall_s"], b_i["wall_s"]))
            figure_pairs.append((w_i["wall_s"], n_i["wall_s"]))
    info["runs"] = runs
    _rows(timer, s, runs, pair_walls, info["via"])
    if figure_pairs:
        _figures_row(timer, figure_pairs)
    return info


def _figures_row(timer: StageTimer, figure_pairs: list) -> None:
    """The figures' floor (issue 23): what they add to a warm run's wall, wall(figures on) - wall(figures off),
    the median over pairs run back to back."""
    costs = sorted(on - off for on, off in figure_pairs)
    timer.row(f"  figures' cost to the run: wall(figures on) - wall(run.figures=false), median of "
              f"{len(costs)} pairs", _wall(costs[len(costs) // 2], times=costs), None,
              checks={"walls_on": [round(on, 2) for on, _ in figure_pairs],
                      "walls_off": [round(off, 2) for _, off in figure_pairs]},
              target=TARGETS["figures"], note="each pair back to back; the four figures are drawn in worker "
              "processes while the run's later stages compute")


def _app_key(name: str) -> str:
    """The app's config key for ``name``: at the top level, or under ``run:`` where the
    execution settings live in newer configs."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(ROOT / "conf" / "config.yaml")
    return f"run.{name}" if name not in cfg and name in cfg.get("run", {}) else name


def _wall(seconds: float, compile_s: float = 0.0, times=None) -> dict:
    m = {"steady_s": seconds, "first_s": seconds, "compile_s": compile_s}
    if times is not None:
        m["times"] = times
    return m


def _rows(timer: StageTimer, s, runs: dict, pair_walls: list, via: str) -> None:
    o, b, w = runs["ours_cold"], runs["lean"], runs.get("ours_warm")
    mem = {"ours_maxrss_mib": o["maxrss_mib"], "lean_maxrss_mib": b["maxrss_mib"]}
    if "ours_10x_fewer_saccades" in runs:
        mem["ours_10x_fewer_saccades_maxrss_mib"] = runs["ours_10x_fewer_saccades"]["maxrss_mib"]
    scale = "quick sizes" if s.e2e_quick else "paper scale"
    target = TARGETS["end_to_end"] if not s.e2e_quick else {}
    lean_m = _wall(b["wall_s"])
    compile_total = max(o["wall_s"] - w["wall_s"], 0.0) if w else 0.0
    om, bm = o.get("metrics", {}), b.get("metrics", {})
    timer.row(f"whole run, process wall, empty compile cache ({scale}; {via})", _wall(o["wall_s"], compile_total),
              lean_m, baseline=LEAN_BASELINE,
              checks={**mem, "both_ok": o["returncode"] == 0 and b["returncode"] == 0,
                      "structure_recovery": om.get("structure_recovery"),
                      "structure_recovery_lean": bm.get("structure_recovery"),
                      "search_success": om.get("search_success_rate"),
                      "search_success_lean": bm.get("search_success_rate")},
              target=target, note="imports, compile, figures and saving included on both sides; "
              "compile column = cold wall - warm wall")
    if w:
        timer.row(f"whole run, process wall, warm compile cache ({scale})", _wall(w["wall_s"]), lean_m,
                  baseline=LEAN_BASELINE, checks={"ours_maxrss_mib": w["maxrss_mib"]}, target=target)
    if len(pair_walls) > 1:
        ours_w, lean_w = (sorted(x)[len(x) // 2] for x in zip(*pair_walls))
        ratios = [bw / ow for ow, bw in pair_walls]
        timer.row(f"whole run, warm caches, median of {len(pair_walls)} alternated pairs",
                  _wall(ours_w, times=[p[0] for p in pair_walls]), _wall(lean_w, times=[p[1] for p in pair_walls]),
                  baseline=LEAN_BASELINE,
                  checks={"pair_ratios": [round(r, 3) for r in ratios],
                          "median_pair_ratio": sorted(ratios)[len(ratios) // 2]},
                  target=target, note="ours warm, lean, ours warm, lean, ...; medians of each side")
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
        timer.row(name, _wall(cold_t, comp), None if bval is None else _wall(bval), baseline="lean stage",
                  note="ours = stage time of the cold run; compile = cold - warm stage time")
