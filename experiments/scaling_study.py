"""Scaling study: time, peak memory, disk and structure recovery against the retina size.

    python experiments/scaling_study.py [--out docs/scaling] [--sizes 7,9,11,15,21] [--sets layer1,all]
        [--only 21/all] [--n-saccades 100000] [--n-environments 10] [--warm] [--force] [--extra KEY=VALUE ...]

Each point is a run of the Hydra app in a fresh subprocess (so its peak RSS, from
``os.wait4``, is its own), run once (``--warm``: twice, the second reported, its
``compile_s`` the difference of the two walls). Per point it records the wall time of
every stage in results.json's ``timings`` (``time_<stage>``), the process wall, the peak
RSS, the run directory's size on disk and its ``counts.zarr``'s, A, Q, S, whether the
counts streamed and in how many slabs (from the run's log), every ``structure_*``,
``coupling_*`` and ``map_*`` metric, ``search_success_rate`` and ``n_transitions``, and
the git commit of the tree (with a dirty flag).

Series (``--series a,b``; default ``main,memory_q``):

* ``main``: retinas 7x7 (``retina=paper``), 9x9, 11x11, 15x15 and 21x21
  (``+experiment=scale_r<N>``), each with ``saccades=layer1`` and ``saccades=all``, at the
  paper's scale by default (10 environments x 1e5 saccades);
* ``memory_q``: peak memory against Q at fixed A and slab size: layer1 and all with the
  same ``run.counts_memory_gb`` (``--q-memory-gb``), small enough that both stream in
  slabs of the same size (checked before anything runs), at ``--q-sizes`` (default: the
  two largest of ``--sizes``, 15x15 and 21x21), so the peak can be seen flat in Q;
* ``saccades``: 7x7 with 5e3 to 4e4 saccades per environment; ``devices``: 7x7 on 1 and 2
  devices (forced host devices on a CPU); ``counting_kernel``: the counting kernel alone,
  against A and T. These three keep the small base they had (2 environments, K-means on
  5000 samples, 200 search trials; ``--quick`` shrinks them).

The old ``rfs``, ``saccade_set`` and ``streaming`` series are replaced by ``main``
(every size, both saccade sets) and ``memory_q`` (memory against Q past 9x9).

Resumable: each point's row is written to DIR/scaling.json and DIR/scaling.csv as soon
as it finishes, and a point whose overrides were already run on the same tree (commit
and dirty flag; DIR itself is not counted as a change) is skipped unless ``--force``.
Rerunning after a new commit replaces the point's row.

A smoke test in a few minutes (both series, 7x7 and 9x9; memory_q needs a budget that
makes 7x7's layer1 stream)::

    python experiments/scaling_study.py --out /tmp/study --sizes 7,9 --n-saccades 2000 --n-environments 2 \\
        --q-memory-gb 0.01 --extra kmeans.n_samples=2000 search.n_trials=200 exploration.chunk_size=2000

Writes to DIR: scaling.csv, scaling.json, scaling.md (the tables and the fitted
power-law exponents), scaling_time.png and scaling_memory.png (log-log wall time and
peak RSS against A, one line per saccade set, the exponent in the legend),
scaling_stages.png (each stage's time against A), scaling_memory_q.png (peak RSS
against Q), and the other series' scaling_<series>.png.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sensorimotor_jax.aggregate import write_table
from sensorimotor_jax.model_file import atomic_write

ROOT = Path(__file__).resolve().parent.parent
SIZES = (7, 9, 11, 15, 21)
SETS = ("layer1", "all")
# 7x7 is the paper's setting; larger retinas use the scale presets, whose environments
# grow with the retina so that the retina still has enough distinct positions.
RETINAS = {7: ("paper", ["retina=paper"]), 9: ("r9", ["+experiment=scale_r9"]),
           11: ("r11", ["+experiment=scale_r11"]), 15: ("r15", ["+experiment=scale_r15"]),
           21: ("r21", ["+experiment=scale_r21"])}
STUDY_SERIES = ("main", "memory_q")
OTHER_SERIES = ("saccades", "devices", "counting_kernel")
METRIC_PREFIXES = ("structure_", "coupling_", "map_")
METRIC_NAMES = ("search_success_rate", "n_transitions")
STREAM_LINE = re.compile(r"streaming the counts: (\d+) slabs of (\d+) saccades")


# ------------------------------------------------------------------ pure helpers
def fit_power_law(x, y) -> tuple[float, float]:
    """Least squares of log y on log x: (exponent b, prefactor c) of y = c x^b.

    Points with a non-positive or non-finite x or y are left out; with fewer than two
    distinct x left, both are NaN.
    """
    pts = [(math.log(float(a)), math.log(float(b))) for a, b in zip(x, y)
           if _positive(a) and _positive(b)]
    if len({lx for lx, _ in pts}) < 2:
        return float("nan"), float("nan")
    mx = sum(lx for lx, _ in pts) / len(pts)
    my = sum(ly for _, ly in pts) / len(pts)
    sxx = sum((lx - mx) ** 2 for lx, _ in pts)
    sxy = sum((lx - mx) * (ly - my) for lx, ly in pts)
    b = sxy / sxx
    return b, math.exp(my - b * mx)


def _positive(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v > 0


def point_key(overrides, env_vars: dict | None = None, *, warm: bool = False) -> str:
    """What identifies a point: its app overrides (in order), extra environment variables
    and whether it was measured warm. Two points with the same key are the same run."""
    return json.dumps({"overrides": [str(o) for o in overrides], "env": dict(sorted((env_vars or {}).items())),
                       "warm": bool(warm)}, sort_keys=True)


def is_done(rows: list[dict], key: str, tree: dict) -> bool:
    """Whether ``rows`` hold the point ``key`` measured on ``tree`` (its commit and dirty flag)."""
    return any(r.get("point") == key and r.get("commit") == tree["commit"] and r.get("dirty") == tree["dirty"]
               for r in rows)


def merge_row(rows: list[dict], row: dict) -> list[dict]:
    """``rows`` with ``row`` in place of any earlier row of the same point (appended when new)."""
    out = [r for r in rows if r.get("point") != row["point"]]
    out.append(row)
    return out


def tree_state(repo: Path = ROOT, exclude: Path | None = None) -> dict:
    """The git commit of ``repo`` and whether its tracked files differ from it (``exclude``,
    e.g. the study's own output folder, not counted). Outside git: commit ``"unknown"``."""
    try:
        commit = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                                check=True).stdout.strip()
        cmd = ["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no", "--", "."]
        if exclude is not None:
            try:
                cmd.append(f":(exclude){Path(exclude).resolve().relative_to(repo.resolve())}")
            except ValueError:
                pass  # outside the repo: cannot make it dirty
        dirty = bool(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip())
    except (OSError, subprocess.CalledProcessError):
        return {"commit": "unknown", "dirty": True}
    return {"commit": commit, "dirty": dirty}


def _dir_bytes(path: Path) -> int:
    total = 0
    for root, _, files in os.walk(path):
        for name in files:
            try:
                total += os.lstat(os.path.join(root, name)).st_size
            except OSError:
                pass
    return total


# ------------------------------------------------------------------ measuring
def measure(overrides: list[str], *, env_vars: dict | None = None, warm: bool = False,
            figures: bool = True) -> dict:
    """Run the app in a subprocess; return its row (see the module docstring).

    With ``warm``, a first run fills the compilation caches and a second is measured;
    ``compile_s`` is the difference of the two walls (absent when not warm).
    """
    cold = _measure_once(overrides, env_vars=env_vars, figures=figures) if warm else None
    row = _measure_once(overrides, env_vars=env_vars, figures=figures)
    if cold is not None:
        row["compile_s"] = cold["wall_s"] - row["wall_s"]
    return row


def _measure_once(overrides: list[str], *, env_vars: dict | None = None, figures: bool = True) -> dict:
    from hydra.utils import instantiate

    from sensorimotor_jax.retina import saccade_set

    with tempfile.TemporaryDirectory(prefix="scaling_") as tmp:
        run_dir = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "sensorimotor_jax", *overrides, f"run.figures={str(figures).lower()}",
               "run.checkpoint_every=-1", f"hydra.run.dir={run_dir}"]
        log_path = Path(tmp) / "stderr.txt"
        t0 = time.perf_counter()
        with open(log_path, "w") as log:
            proc = subprocess.Popen(cmd, env={**os.environ, **(env_vars or {})}, stdout=subprocess.DEVNULL,
                                    stderr=log)
            _, status, usage = os.wait4(proc.pid, 0)  # this child's own peak RSS
        wall = time.perf_counter() - t0
        if os.waitstatus_to_exitcode(status):
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{log_path.read_text()[-2000:]}")
        res = json.loads((run_dir / "results.json").read_text())
        log_text = log_path.read_text()
        if (run_dir / "run.log").exists():
            log_text += (run_dir / "run.log").read_text()
        disk = _dir_bytes(run_dir)
        store = run_dir / "counts.zarr"
        store_bytes = _dir_bytes(store) if store.exists() else 0
    cfg = res["config"]
    layout = instantiate(cfg["retina"])
    q = len(saccade_set(layout, cfg["saccades"]))
    streamed = STREAM_LINE.search(log_text)
    row = {"A": layout.n_rf, "Q": q, "S": layout.total_states,
           "n_environments": cfg["exploration"]["n_environments"], "n_saccades": cfg["exploration"]["n_saccades"],
           "counts_memory_gb": cfg["run"]["counts_memory_gb"], "counts_backend": res["system"]["counts_backend"],
           "streamed": streamed is not None,
           "n_slabs": int(streamed.group(1)) if streamed else 1,
           "slab_size": int(streamed.group(2)) if streamed else q,
           # ru_maxrss (KiB on Linux) misses the peaks before the child's last reset of its high-water
           # mark (each stage resets it: pipeline.reset_peak_rss); results.json's peaks so far hold them.
           "wall_s": wall, "peak_rss_mib": max([usage.ru_maxrss / 1024.0, *res.get("peak_rss_mib", {}).values()]),
           "disk_mib": disk / 2**20, "counts_zarr_mib": store_bytes / 2**20}
    row.update({f"time_{k}": v for k, v in res["timings"].items()})
    row.update({f"peak_rss_mib_{k}": v for k, v in res.get("peak_rss_mib", {}).items()})  # peak so far, per stage
    row.update({f"stage_peak_rss_mib_{k}": v for k, v in res.get("stage_peak_rss_mib", {}).items()})  # its own
    row.update({k: v for k, v in res["metrics"].items()
                if (k.startswith(METRIC_PREFIXES) or k in METRIC_NAMES) and not isinstance(v, list | dict)})
    return row


def _layout(size: int):
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    return instantiate(OmegaConf.load(ROOT / "conf" / "retina" / f"{RETINAS[size][0]}.yaml"))


def check_memory_q(sizes, gb: float) -> dict[int, int]:
    """The slab size of each memory_q size at ``gb`` GiB; ValueError unless both saccade sets
    stream there in slabs of one size (what makes the peak comparable across Q)."""
    from sensorimotor_jax.retina import saccade_set
    from sensorimotor_jax.streaming import choose_slab_size

    slabs = {}
    for size in sizes:
        lay = _layout(size)
        got = {}
        for kind in SETS:
            q = len(saccade_set(lay, kind))
            got[kind] = (choose_slab_size(q, lay.total_states, int(gb * 2**30)), q)
        if any(slab >= q for slab, q in got.values()) or len({slab for slab, _ in got.values()}) > 1:
            raise ValueError(f"memory_q at {size}x{size}: run.counts_memory_gb={gb} gives slabs (slab, Q) of {got}; "
                             "both saccade sets must stream in slabs of one size: lower --q-memory-gb")
        slabs[size] = got["layer1"][0]
    return slabs


def counting_kernel_series(quick: bool) -> list[dict]:
    """Time the default counting kernel alone on random states: cost against A and T.

    Counting is A^2 increments per saccade, so its time should grow linearly in T and
    quadratically in the number of RFs; ``ns_per_increment`` shows where it does not.
    """
    import numpy as np

    from sensorimotor_jax.counts import counter
    from sensorimotor_jax.retina import RetinaLayout, saccade_set

    layouts = {7: RetinaLayout(), 9: RetinaLayout(9, 12, (1, 2, 3, 4, 6), (60, 30, 20, 15, 10)),
               11: RetinaLayout(11, 12, (1, 2, 3, 4, 6, 6), (60, 30, 20, 15, 10, 10)),
               15: RetinaLayout(15, 12, (1, 2, 3, 4, 6, 6, 6, 6), (60, 30, 20, 15, 10, 10, 8, 8))}
    rng = np.random.default_rng(0)
    points = [(g, 20_000) for g in layouts] + [(7, t) for t in (10_000, 40_000, 80_000, 160_000)]
    rows = []
    for grid, t in points[:3] if quick else points:
        lay = layouts[grid]
        n = np.asarray(lay.rf_n_states)
        pre = rng.integers(0, n[None, :], size=(t, lay.n_rf)).astype(np.int32)
        post = rng.integers(0, n[None, :], size=(t, lay.n_rf)).astype(np.int32)
        q = len(saccade_set(lay, "layer1"))
        motor = rng.integers(0, q, size=t).astype(np.int32)
        c = counter(lay.rf_n_states, q)
        state = c.update(c.init(), pre[:10], post[:10], motor[:10])  # compile
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            state = c.update(state, pre, post, motor, validate=False)
            best = min(best, time.perf_counter() - t0)
        increments = t * lay.n_rf**2
        rows.append({"series": "counting_kernel", "point": f"counting_kernel/{grid}/{t}", "backend": c.name,
                     "grid": grid, "n_rf": lay.n_rf, "n_saccades": t, "increments": increments, "time_counts": best,
                     "ns_per_increment": 1e9 * best / increments})
        print("   ", rows[-1], flush=True)
    return rows


# ------------------------------------------------------------------ planning
def plan_points(args) -> list[dict]:
    """The points to run, in order: dicts of series, size, saccades, overrides, env_vars."""
    wanted = set(args.series)
    only = None if not args.only else {tuple(s.split("/")) for s in args.only}

    def keep(size, kind):
        return only is None or (str(size), kind) in only or (str(size), "*") in only

    base = [f"exploration.n_environments={args.n_environments}", f"exploration.n_saccades={args.n_saccades}",
            *args.extra]
    plan = []
    if "main" in wanted:
        for size in args.sizes:
            for kind in args.sets:
                if keep(size, kind):
                    plan.append({"series": "main", "size": size, "saccades": kind,
                                 "overrides": RETINAS[size][1] + [f"saccades={kind}"] + base, "env_vars": None})
    if "memory_q" in wanted:
        check_memory_q(args.q_sizes, args.q_memory_gb)
        for size in args.q_sizes:
            for kind in SETS:
                if keep(size, kind):
                    plan.append({"series": "memory_q", "size": size, "saccades": kind,
                                 "overrides": RETINAS[size][1] + [f"saccades={kind}"] + base
                                 + [f"run.counts_memory_gb={args.q_memory_gb}"], "env_vars": None})
    n = 2000 if args.quick else 10_000
    small = ["exploration.n_environments=2", f"exploration.n_saccades={n}", "exploration.chunk_size=2000",
             "kmeans.n_samples=5000", "search.n_trials=200"]
    if "saccades" in wanted:
        for s in (1000, 2000, 4000) if args.quick else (5000, 10_000, 20_000, 40_000):
            plan.append({"series": "saccades", "size": 7, "saccades": "layer1", "n_saccades": s,
                         "overrides": small + [f"exploration.n_saccades={s}"], "env_vars": None})
    if "devices" in wanted:
        for d in (1, 2):
            plan.append({"series": "devices", "size": 7, "saccades": "layer1", "devices": d,
                         "overrides": small + [f"run.devices={d}", "run.counts_backend=scatter"],
                         "env_vars": {"XLA_FLAGS": f"--xla_force_host_platform_device_count={d}"}})
    return plan


# ------------------------------------------------------------------ writing
def _atomic_text(path: Path, text: str) -> None:
    atomic_write(path, lambda f: f.write(text.encode()))


def save_rows(rows: list[dict], out: Path) -> None:
    """DIR/scaling.json and DIR/scaling.csv, each replaced whole (never half written)."""
    _atomic_text(out / "scaling.json", json.dumps(rows, indent=2))
    tmp = out / f".scaling.csv.{os.getpid()}.tmp"
    write_table(rows, tmp)
    os.replace(tmp, out / "scaling.csv")


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.0f}"
    return str(v)


def _md_table(rows: list[dict], columns: list[tuple[str, str]]) -> list[str]:
    lines = ["| " + " | ".join(h for h, _ in columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_fmt(r.get(k)) for _, k in columns) + " |" for r in rows]
    return lines


def _stage_columns(rows: list[dict]) -> list[str]:
    cols = []
    for r in rows:
        cols += [k for k in r if k.startswith("time_") and k not in cols and k != "time_total"]
    return cols


def exponents(rows: list[dict], x: str, y: str, by: str) -> dict:
    """{group: (exponent, n points)} of ``y`` against ``x``, one fit per value of ``by``."""
    out = {}
    for g in dict.fromkeys(r[by] for r in rows):
        pts = [(r[x], r.get(y)) for r in rows if r[by] == g]
        out[g] = (fit_power_law([a for a, _ in pts], [b for _, b in pts])[0], len(pts))
    return out


def write_report(rows: list[dict], out: Path, q_memory_gb: float) -> None:
    """scaling.md and the plots of the main and memory_q series (whichever have rows)."""
    main = sorted([r for r in rows if r.get("series") == "main"], key=lambda r: (r["A"], r["Q"]))
    memq = sorted([r for r in rows if r.get("series") == "memory_q"], key=lambda r: (r["A"], r["Q"]))
    lines = ["# Scaling study", "", "Written by `experiments/scaling_study.py`; every point is one run of the app "
             "in a fresh process (`wall_s`: the process's wall; `time_*`: results.json's stage timings; "
             "`peak RSS`: `os.wait4`'s ru_maxrss; `disk`: the run directory; `zarr`: its counts.zarr).", ""]
    stages = _stage_columns(main + memq)
    head = [("size", "size"), ("set", "saccades"), ("A", "A"), ("Q", "Q"), ("S", "S"), ("envs x saccades", "_scale"),
            ("slabs", "n_slabs"), ("wall s", "wall_s")]
    head += [(k[len("time_"):] + " s", k) for k in stages]
    head += [("peak RSS MiB", "peak_rss_mib"), ("disk MiB", "disk_mib"), ("zarr MiB", "counts_zarr_mib"),
             ("structure_recovery", "structure_recovery"), ("search_success_rate", "search_success_rate"),
             ("commit", "_commit")]
    for r in main + memq:
        r["_scale"] = f"{r.get('n_environments')} x {r.get('n_saccades')}"
        r["_commit"] = str(r.get("commit", ""))[:10] + ("+dirty" if r.get("dirty") else "")
    if main:
        lines += ["## Time and memory against the number of RFs A", ""] + _md_table(main, head) + [""]
        lines += ["Fitted power laws (least squares of log y on log x), y ∝ A^b:", "",
                  "| set | wall b | peak RSS b | points |", "|---|---|---|---|"]
        wall = exponents(main, "A", "wall_s", "saccades")
        rss = exponents(main, "A", "peak_rss_mib", "saccades")
        for g in wall:
            lines.append(f"| {g} | {_fmt(wall[g][0])} | {_fmt(rss[g][0])} | {wall[g][1]} |")
        lines += ["", "Per stage, y ∝ A^b:", "", "| stage | " + " | ".join(wall) + " |",
                  "|---|" + "---|" * len(wall)]
        for k in stages:
            e = exponents(main, "A", k, "saccades")
            lines.append(f"| {k[len('time_'):]} | " + " | ".join(_fmt(e[g][0]) for g in wall) + " |")
        lines += ["", "![time against A](scaling_time.png) ![peak RSS against A](scaling_memory.png)", "",
                  "![stages against A](scaling_stages.png)", ""]
    if memq:
        lines += [f"## Peak memory against Q at fixed A and slab size (run.counts_memory_gb={q_memory_gb})", ""]
        lines += _md_table(memq, head) + [""]
        e = exponents(memq, "Q", "peak_rss_mib", "size")
        lines += ["Peak RSS ∝ Q^b at fixed A: " + ", ".join(f"{g}x{g}: b = {_fmt(b)}" for g, (b, _) in e.items()),
                  "", "![peak RSS against Q](scaling_memory_q.png)", ""]
    for r in main + memq:
        del r["_scale"], r["_commit"]
    others = [r for r in rows if r.get("series") in OTHER_SERIES]
    if others:
        lines += ["## Other series", "", "In scaling.csv (" + ", ".join(sorted({r["series"] for r in others}))
                  + ") and their scaling_<series>.png.", ""]
    _atomic_text(out / "scaling.md", "\n".join(lines))
    _plot_study(main, memq, stages, out, q_memory_gb)
    _plot_others(rows, out)


def _loglog(ax, rows, x, y, by, label):
    for g, (b, _) in exponents(rows, x, y, by).items():
        pts = sorted((r[x], r[y]) for r in rows if r[by] == g and _positive(r.get(y)))
        if pts:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=f"{label(g)}, ∝ {x}^{b:.2f}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)


def _plot_study(main, memq, stages, out: Path, q_memory_gb: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def scale(rows):
        r = rows[0]
        return f"{r.get('n_environments')} x {r.get('n_saccades')} saccades"

    if main:
        for y, name, ylabel in (("wall_s", "scaling_time.png", "wall time (s)"),
                                ("peak_rss_mib", "scaling_memory.png", "peak RSS (MiB)")):
            fig, ax = plt.subplots(figsize=(6, 4.5))
            _loglog(ax, main, "A", y, "saccades", lambda g: f"saccades={g}")
            ax.set_xlabel("number of RFs A")
            ax.set_ylabel(ylabel)
            ax.set_title(f"{ylabel} against A ({scale(main)})", fontsize=10)
            fig.tight_layout()
            fig.savefig(out / name, dpi=110)
            plt.close(fig)
        sets = list(dict.fromkeys(r["saccades"] for r in main))
        fig, axes = plt.subplots(1, len(sets), figsize=(6 * len(sets), 4.5), squeeze=False)
        for ax, kind in zip(axes[0], sets):
            part = [dict(r, _all="") for r in main if r["saccades"] == kind]
            for k in stages + ["wall_s"]:
                _loglog(ax, part, "A", k, "_all", lambda g, k=k: k.removeprefix("time_"))
            ax.set_xlabel("number of RFs A")
            ax.set_ylabel("seconds")
            ax.set_title(f"stages, saccades={kind}", fontsize=10)
        fig.tight_layout()
        fig.savefig(out / "scaling_stages.png", dpi=110)
        plt.close(fig)
    if memq:
        fig, ax = plt.subplots(figsize=(6, 4.5))
        for g, (b, _) in exponents(memq, "Q", "peak_rss_mib", "size").items():
            pts = sorted((r["Q"], r["peak_rss_mib"], r["A"], r["slab_size"]) for r in memq if r["size"] == g)
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-",
                    label=f"{g}x{g} (A={pts[0][2]}, slab {pts[0][3]}), ∝ Q^{b:.2f}")
        ax.set_xscale("log")
        ax.set_ylim(bottom=0)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_xlabel("saccades Q (layer1, all)")
        ax.set_ylabel("peak RSS (MiB)")
        ax.set_title(f"peak memory against Q, run.counts_memory_gb={q_memory_gb} ({scale(memq)})", fontsize=10)
        fig.tight_layout()
        fig.savefig(out / "scaling_memory_q.png", dpi=110)
        plt.close(fig)


def _plot_others(rows: list[dict], out: Path) -> None:
    from sensorimotor_jax.plots import plot_sweep

    def of(name):
        return [r for r in rows if r.get("series") == name]

    if of("saccades"):
        plot_sweep(of("saccades"), out / "scaling_saccades.png", x="n_saccades", series=["time_exploration", "wall_s"],
                   title="time vs saccades per environment (7x7)", ylabel="seconds")
    if of("devices"):
        plot_sweep(of("devices"), out / "scaling_devices.png", x="devices", series=["time_exploration", "wall_s"],
                   title="time vs devices (CPU host devices)", ylabel="seconds")
    kernel = of("counting_kernel")
    if kernel:
        plot_sweep([r for r in kernel if r["n_saccades"] == 20_000], out / "scaling_counts_rfs.png", x="n_rf",
                   series=["time_counts"], title="counting 2e4 saccades vs RFs", ylabel="seconds", logx=True)
        plot_sweep([r for r in kernel if r["grid"] == 7], out / "scaling_counts_saccades.png", x="n_saccades",
                   series=["time_counts"], title="counting vs saccades (7x7)", ylabel="seconds", logx=True)


# ------------------------------------------------------------------ main
def _ints(text: str) -> list[int]:
    return [int(s) for s in text.split(",") if s]


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="docs/scaling", help="output folder (default docs/scaling)")
    p.add_argument("--series", default="main,memory_q",
                   help=f"comma-separated series, of {STUDY_SERIES + OTHER_SERIES} (default main,memory_q)")
    p.add_argument("--sizes", default=",".join(map(str, SIZES)), help="retina sizes of the main series (7,9,11,15,21)")
    p.add_argument("--sets", default=",".join(SETS), help="saccade sets of the main series (layer1,all)")
    p.add_argument("--only", nargs="+", default=None, metavar="SIZE/SET",
                   help="run only these points of main and memory_q, e.g. 21/all 15/layer1 (SET may be *)")
    p.add_argument("--n-saccades", type=int, default=100_000, help="saccades per environment (paper: 1e5)")
    p.add_argument("--n-environments", type=int, default=10, help="environments (paper: 10)")
    p.add_argument("--q-sizes", default=None, help="sizes of the memory_q series (default: the two largest --sizes)")
    p.add_argument("--q-memory-gb", type=float, default=0.25, help="the memory_q series' run.counts_memory_gb")
    p.add_argument("--extra", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                   help="raw Hydra overrides added to every main and memory_q point (e.g. kmeans.n_samples=2000)")
    p.add_argument("--warm", action="store_true", help="run each point twice, report the second (and compile_s)")
    p.add_argument("--force", action="store_true", help="rerun points already in DIR for this tree")
    p.add_argument("--no-figures", dest="figures", action="store_false", help="run.figures=false in every point")
    p.add_argument("--quick", action="store_true", help="fewer points in the saccades and counting_kernel series")
    args = p.parse_args(argv)
    args.series = [s for s in args.series.split(",") if s]
    bad = [s for s in args.series if s not in STUDY_SERIES + OTHER_SERIES]
    args.sizes = _ints(args.sizes)
    args.sets = [s for s in args.sets.split(",") if s]
    args.q_sizes = _ints(args.q_sizes) if args.q_sizes is not None else sorted(args.sizes)[-2:]
    if bad:
        p.error(f"unknown series {bad}: choose from {STUDY_SERIES + OTHER_SERIES}")
    if any(s not in RETINAS for s in args.sizes + args.q_sizes):
        p.error(f"sizes must be among {sorted(RETINAS)}")
    if any(s not in SETS for s in args.sets):
        p.error(f"sets must be among {SETS}")
    return args


def load_rows(out: Path) -> list[dict]:
    """The rows already in DIR/scaling.json; rows of the older study (without ``point``) are dropped."""
    path = out / "scaling.json"
    if not path.exists():
        return []
    rows = json.loads(path.read_text())
    kept = [r for r in rows if isinstance(r, dict) and "point" in r]
    if len(kept) < len(rows):
        print(f"dropping {len(rows) - len(kept)} rows of an older scaling study from {path}", flush=True)
    return kept


def main(argv=None) -> int:
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plan = plan_points(args)  # checks memory_q's slabs before anything runs
    rows = load_rows(out)
    tree = tree_state(ROOT, exclude=out)
    if tree["dirty"]:
        print(f"note: the tree at {tree['commit'][:10]} has uncommitted changes (recorded as dirty)", flush=True)
    if "counting_kernel" in args.series:
        print("[counting_kernel] ...", flush=True)
        rows = [r for r in rows if r.get("series") != "counting_kernel"]
        rows += [dict(r, **tree) for r in counting_kernel_series(args.quick)]
        save_rows(rows, out)
    failed = []
    for i, item in enumerate(plan, 1):
        key = point_key(item["overrides"], item["env_vars"], warm=args.warm)
        label = f"[{i}/{len(plan)} {item['series']}] {item['size']}x{item['size']} saccades={item['saccades']}"
        if is_done(rows, key, tree) and not args.force:
            print(f"{label}: done on this tree, skipped (--force reruns it)", flush=True)
            continue
        print(f"{label} ...", flush=True)
        row = {k: v for k, v in item.items() if k not in ("overrides", "env_vars")}
        try:
            row.update(measure(item["overrides"], env_vars=item["env_vars"], warm=args.warm, figures=args.figures))
        except RuntimeError as e:  # a failed point is not recorded (a rerun tries it again); the rest go on
            print(f"{label}: FAILED\n{e}", flush=True)
            failed.append(label)
            continue
        row.update(point=key, overrides=" ".join(item["overrides"]), **tree,
                   finished=datetime.datetime.now().isoformat(timespec="seconds"))
        print("   ", {k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()
                      if k in ("A", "Q", "n_slabs", "wall_s", "peak_rss_mib", "disk_mib", "structure_recovery")},
              flush=True)
        rows = merge_row(rows, row)
        save_rows(rows, out)
        write_report(rows, out, args.q_memory_gb)
    save_rows(rows, out)
    write_report(rows, out, args.q_memory_gb)
    print(f"wrote {out}")
    if failed:
        print(f"{len(failed)} points failed (not recorded; rerun to retry them): {failed}", flush=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
