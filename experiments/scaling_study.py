"""Scaling study: time and peak memory against retina size, saccade set, saccades and devices.

    python experiments/scaling_study.py [--out DIR] [--quick]

Each point is a run of the Hydra app in a fresh subprocess (so peak memory is that
run's own), with the stage timings read from its results.json; each is run twice and
the second, warm-cache run is reported (``compile_s`` is the difference). Four series:

* ``rfs``: retina 7x7, 9x9, 11x11, 15x15 (layer-1 saccades);
* ``saccade_set``: layer1 against all, on 7x7 and 9x9;
* ``saccades``: 7x7 with 5e3 to 4e4 saccades per environment;
* ``devices``: 7x7 on 1 and 2 devices (forced host devices on a CPU);
* ``streaming``: peak memory against Q at a fixed ``run.counts_memory_gb`` (9x9, 11x11
  and 15x15, layer1 and all saccades): the counts are streamed in slabs of saccades, so
  the peak should not grow with Q;
* ``counting_kernel``: the counting kernel alone, against A and T.

``--series a,b`` runs only those series.

Writes DIR/scaling.csv, DIR/scaling.json and DIR/scaling_<series>.png.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sensorimotor_jax.aggregate import write_table
from sensorimotor_jax.plots import plot_sweep

# 7x7 is the paper's setting; larger retinas use the scale presets, whose environments
# grow with the retina so that the retina still has enough distinct positions.
RETINAS = {7: ["retina=paper"], 9: ["+experiment=scale_r9"], 11: ["+experiment=scale_r11"],
           15: ["+experiment=scale_r15"]}
STAGES = ("environments", "kmeans", "exploration", "information", "search")


def measure(overrides: list[str], *, env_vars: dict | None = None, warm: bool = True) -> dict:
    """Run the app in a subprocess; return its timings, metrics and peak RSS (MiB).

    With ``warm``, a first run fills the compilation cache and the second is measured,
    so the figures are steady state; ``compile_s`` is the difference of the two walls.
    """
    cold = _measure_once(overrides, env_vars=env_vars) if warm else None
    row = _measure_once(overrides, env_vars=env_vars)
    row["compile_s"] = cold["wall_s"] - row["wall_s"] if cold else float("nan")
    return row


def _measure_once(overrides: list[str], *, env_vars: dict | None = None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "sensorimotor_jax", *overrides, "run.figures=false",
               "run.checkpoint_every=-1", f"hydra.run.dir={tmp}"]
        log_path = Path(tmp) / "stderr.txt"
        t0 = time.perf_counter()
        with open(log_path, "w") as log:
            proc = subprocess.Popen(cmd, env={**os.environ, **(env_vars or {})}, stdout=subprocess.DEVNULL,
                                    stderr=log)
            _, status, usage = os.wait4(proc.pid, 0)  # this child's own peak RSS
        wall = time.perf_counter() - t0
        if os.waitstatus_to_exitcode(status):
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{log_path.read_text()[-2000:]}")
        res = json.loads((Path(tmp) / "results.json").read_text())
        peak = usage.ru_maxrss  # KiB on Linux
    row = {f"time_{k}": res["timings"].get(k) for k in STAGES}
    row.update(wall_s=wall, peak_rss_mib=peak / 1024.0,
               structure_recovery=res["metrics"]["structure_recovery"],
               search_success_rate=res["metrics"]["search_success_rate"],
               n_transitions=res["metrics"]["n_transitions"])
    return row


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
        rows.append({"series": "counting_kernel", "backend": c.name, "grid": grid, "n_rf": lay.n_rf,
                     "n_saccades": t, "increments": increments, "time_counts": best,
                     "ns_per_increment": 1e9 * best / increments})
        print("   ", rows[-1], flush=True)
    return rows


def _plot(rows: list[dict], path: Path, **kw) -> None:
    """plot_sweep, for a series that was run (``--series`` may leave some out)."""
    if rows:
        plot_sweep(rows, path, **kw)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="docs/scaling")
    p.add_argument("--quick", action="store_true", help="fewer saccades and points (minutes, not tens of minutes)")
    p.add_argument("--series", default=None, help="comma-separated series to run (default: all)")
    p.add_argument("--counts-memory-gb", type=float, default=0.25, help="the streaming series' run.counts_memory_gb")
    args = p.parse_args(argv)
    wanted = None if args.series is None else set(args.series.split(","))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n = 2000 if args.quick else 10_000
    base = ["exploration.n_environments=2", f"exploration.n_saccades={n}", "exploration.chunk_size=2000",
            "kmeans.n_samples=5000", "search.n_trials=200"]
    grids = (7, 9) if args.quick else (7, 9, 11, 15)
    plan = []
    for g in grids:
        plan.append(("rfs", {"grid": g, "n_rf": g * g, "saccades": "layer1"}, RETINAS[g], None))
    for g in (7,) if args.quick else (7, 9):
        plan.append(("saccade_set", {"grid": g, "n_rf": g * g, "saccades": "all"},
                     RETINAS[g] + ["saccades=all"], None))
    for s in (1000, 2000, 4000) if args.quick else (5000, 10_000, 20_000, 40_000):
        plan.append(("saccades", {"grid": 7, "n_saccades": s}, [f"exploration.n_saccades={s}"], None))
    for d in (1, 2):
        plan.append(("devices", {"grid": 7, "devices": d}, [f"run.devices={d}", "run.counts_backend=scatter"],
                     {"XLA_FLAGS": f"--xla_force_host_platform_device_count={d}"}))
    for g in (9,) if args.quick else (9, 11, 15):
        for kind in ("layer1", "all"):
            plan.append(("streaming", {"grid": g, "n_rf": g * g, "saccades": kind},
                         RETINAS[g] + [f"saccades={kind}", f"run.counts_memory_gb={args.counts_memory_gb}"], None))
    if wanted is not None:
        plan = [item for item in plan if item[0] in wanted]
    rows = counting_kernel_series(args.quick) if wanted is None or "counting_kernel" in wanted else []
    for series, keys, overrides, env_vars in plan:
        print(f"[{series}] {keys} ...", flush=True)
        row = {"series": series, "n_saccades": n, "saccades": "layer1", **keys}
        if series == "streaming":
            row["n_motors"] = {"layer1": 8}.get(keys["saccades"], keys["n_rf"] - 1)
        row.update(measure(base + overrides, env_vars=env_vars))
        row["exploration_us_per_saccade"] = 1e6 * row["time_exploration"] / (2 * row["n_saccades"])
        print("   ", {k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}, flush=True)
        rows.append(row)
    write_table(rows, out / "scaling.csv")
    (out / "scaling.json").write_text(json.dumps(rows, indent=2))
    def series_of(name):
        return [r for r in rows if r["series"] == name or (name == "saccade_set" and
                                  r["series"] == "rfs" and r["grid"] in (7, 9))]
    stages = [f"time_{k}" for k in STAGES]
    _plot(series_of("rfs"), out / "scaling_rfs.png", x="n_rf", series=stages + ["wall_s"],
               title="time vs number of RFs (layer-1 saccades)", ylabel="seconds")
    _plot(series_of("rfs"), out / "scaling_rfs_memory.png", x="n_rf", series=["peak_rss_mib"],
               title="peak memory vs number of RFs", ylabel="MiB")
    _plot(series_of("saccade_set"), out / "scaling_saccade_set.png", x="n_rf",
               series=["time_exploration", "wall_s", "peak_rss_mib"], group="saccades",
               title="layer1 vs all saccades")
    _plot(series_of("saccades"), out / "scaling_saccades.png", x="n_saccades",
               series=["time_exploration", "wall_s"], title="time vs saccades per environment", ylabel="seconds")
    if series_of("streaming"):
        _plot(series_of("streaming"), out / "scaling_streaming_memory.png", x="n_motors",
                   series=["peak_rss_mib"], group="grid",
                   title=f"peak memory vs Q, counts streamed (run.counts_memory_gb={args.counts_memory_gb})",
                   ylabel="MiB")
    kernel = [r for r in rows if r["series"] == "counting_kernel"]
    _plot([r for r in kernel if r["n_saccades"] == 20_000], out / "scaling_counts_rfs.png", x="n_rf",
               series=["time_counts"], title="counting 2e4 saccades vs RFs",
               ylabel="seconds", logx=True)
    _plot([r for r in kernel if r["grid"] == 7], out / "scaling_counts_saccades.png", x="n_saccades",
               series=["time_counts"], title="counting vs saccades (7x7)", ylabel="seconds", logx=True)
    _plot(series_of("devices"), out / "scaling_devices.png", x="devices",
               series=["time_exploration", "wall_s"], title="time vs devices (CPU host devices)", ylabel="seconds")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
