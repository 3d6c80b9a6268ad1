"""The sample-size curve: which detector recovers the structure from how many saccades.

    python experiments/sample_size_curve.py [--out DIR] [--extra RUN_DIR ...] [HYDRA_OVERRIDES ...]
    python experiments/sample_size_curve.py --aggregate SWEEP_DIR [OUT] [--extra RUN_DIR ...]

Runs ``python -m sensorimotor_jax -m +experiment=sample_size`` (squares and noise fields x
10 environments x 1e3 ... 1e7 saccades each) and writes to ``DIR`` (default
``docs/sample_size``):

- ``summary.csv``: one row per run (its overrides, metrics and timings);
- ``summary.md``: structure recovery by the plug-in NMI, Miller-Madow and significance (z)
  rules and by the joint rule (with its consistency), over all coupled pairs and over the
  cross-resolution ones, with the coupling graph's precision and recall, one row per
  environment and total;
- ``sample_size.png``: the four rules against the total saccades, one panel per
  environment and set of pairs (all, same resolution, cross-resolution).

``--extra RUN_DIR`` adds finished runs (e.g. ``+experiment=noise_full``, the 1e8 noise
point) instead of running them again; pass
``exploration.n_saccades=1000,10000,100000,1000000`` to leave them out of the sweep. A run
made before the joint rule (no ``structure_recovery_joint`` in its results.json) is
rescored from its ``model.npz`` (:func:`rescore`: the block statistics of its counts, the
structure map of their strongest significant couplings, and the joint rule), after checking
that the per-block rules it recomputes are the run's own.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

SWEEP_DIR = "multirun/sample_size"
OUT_DIR = "docs/sample_size"
DETECTORS = {"plug-in NMI": "structure_recovery", "Miller-Madow": "structure_recovery_miller_madow",
             "significance (z)": "structure_recovery_significance", "joint": "structure_recovery_joint"}
SUBSETS = {"all pairs": "", "same resolution": "_same_resolution", "cross-resolution": "_cross_resolution"}


def _env(row: dict) -> str:
    return str(row.get("env") or row.get("env_name"))


def plot_rows(rows: list[dict]) -> list[dict]:
    """One row per run and set of pairs: ``total saccades``, ``env, pairs`` and one key per detector."""
    out = []
    for r in rows:
        for subset, suffix in SUBSETS.items():
            out.append({"total saccades": r["n_saccades_total"], "env, pairs": f"{_env(r)}, {subset}",
                        **{name: r[key + suffix] for name, key in DETECTORS.items()}})
    return out


def table_rows(rows: list[dict]) -> list[dict]:
    """One row per run, sorted by environment and total (the columns of docs/estimation.md's table)."""
    out = [{"env": _env(r), "saccades": r["n_saccades_total"],
            **{f"{name}": r[key] for name, key in DETECTORS.items()},
            **{f"{name}, cross-res.": r[key + "_cross_resolution"] for name, key in DETECTORS.items()},
            "consistency": r["joint_consistency"],
            "precision": r["coupling_precision"], "recall": r["coupling_recall"],
            "repeat": r["view_repeat_fraction_expected"], "minutes": r.get("time_total", float("nan")) / 60}
           for r in rows]
    return sorted(out, key=lambda t: (t["env"], t["saccades"]))


def _power(n: int) -> str:
    """1e4, 1.6e3, 2e7: two significant digits and a power of ten."""
    mantissa, _, exp = f"{n:.2g}".partition("e+")
    return f"{mantissa}e{int(exp)}" if exp else mantissa


def markdown(table: list[dict]) -> str:
    """The table as Markdown (rates to 3 decimals, totals as powers of ten)."""
    cols = list(table[0])
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for t in table:
        cells = []
        for c in cols:
            v = t[c]
            cells.append(_power(v) if c == "saccades" else f"{v:.2g}" if c == "repeat" else
                         f"{v:.1f}" if c == "minutes" else format(v, ".3f") if isinstance(v, float) else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


_RECOMPUTED = ("structure_recovery_miller_madow", "structure_recovery_significance", "coupling_precision",
               "coupling_recall", "map_disparity_structure")


def rescore(run_dir: str | Path) -> dict:
    """The joint rule's metrics (:func:`~sensorimotor_jax.metrics.joint_metrics`) of a finished run, from
    its model.npz, with the per-block metrics and the structure map's disparity recomputed beside them."""
    from sensorimotor_jax.map_scores import procrustes_disparity
    from sensorimotor_jax.map_structure import structure_map
    from sensorimotor_jax.metrics import coupling_metrics, joint_metrics
    from sensorimotor_jax.model_file import load_model
    from sensorimotor_jax.statistics import block_statistics

    model = load_model(Path(run_dir) / "model.npz")
    layout, saccades = model.layout, np.asarray(model.saccades)
    stats = block_statistics(np.asarray(model.counts), layout.rf_n_states)
    stats = type(stats)(*(np.asarray(x) for x in stats))
    coupling = coupling_metrics(stats, layout, saccades)
    # As pipeline._maps: the map of the argmax-z couplings the coupling graph holds.
    structure = structure_map(coupling["coupling_strongest"], layout.n_rf, len(saccades),
                              np.maximum(coupling["coupling_strongest_z"], 0.0))
    return {**{k: coupling[k] for k in _RECOMPUTED if k in coupling},
            "map_disparity_structure": procrustes_disparity(np.asarray(layout.rf_rowcol, np.float64),
                                                            structure.positions),
            **joint_metrics(layout, saccades, structure, coupling)}


def _with_joint(row: dict, run_dir: Path) -> dict:
    """``row`` with the joint rule's metrics, rescored from the run's model.npz if its results.json lacks them."""
    if "structure_recovery_joint" in row:
        return row
    new = rescore(run_dir)
    for k in _RECOMPUTED:
        if k in row and not np.isclose(row[k], new[k], rtol=1e-9, atol=1e-12):
            raise ValueError(f"{run_dir}: rescored {k} = {new[k]}, but its results.json has {row[k]}: "
                             "not the same counts or not the same code.")
    print(f"{run_dir}: rescored from model.npz: structure_recovery_joint = {new['structure_recovery_joint']:.3f}, "
          f"joint_consistency = {new['joint_consistency']:.3f}")
    return {**row, **new}


def aggregate(sweep_dir: str | None, out: str, extra: list[str] = ()) -> int:
    """Write summary.{csv,md} and sample_size.png of the finished runs into ``out``."""
    from sensorimotor_jax.aggregate import collect_runs, write_table
    from sensorimotor_jax.plots import plot_sweep

    rows = [_with_joint(r, Path(d) / r["job"]) for d in ([sweep_dir] if sweep_dir else []) + list(extra)
            for r in collect_runs(d)]
    Path(out).mkdir(parents=True, exist_ok=True)
    write_table(rows, Path(out) / "summary.csv")
    (Path(out) / "summary.md").write_text(markdown(table_rows(rows)))
    plot_sweep(plot_rows(rows), Path(out) / "sample_size.png", x="total saccades", series=list(DETECTORS),
               group="env, pairs", title="Structure recovery against total saccades (paper retina, seed 0)",
               ylabel="structure recovery", logx=True, n_cols=len(SUBSETS))
    print(f"{len(rows)} runs -> {out}/summary.{{csv,md}}, sample_size.png")
    return 0


def _pop(args: list[str], flag: str, n: int | None = 1) -> list[str]:
    """Remove ``flag`` and its values from ``args`` (n values, or all up to the next override)."""
    if flag not in args:
        return []
    i = args.index(flag)
    j = i + 1
    while j < len(args) and (n is None or j - i <= n) and "=" not in args[j] and not args[j].startswith("--"):
        j += 1
    values = args[i + 1:j]
    del args[i:j]
    return values


def main(argv=None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    extra = _pop(args, "--extra", None)
    if args[:1] == ["--aggregate"]:
        sweep = args[1]
        return aggregate(sweep, args[2] if len(args) > 2 else sweep, extra)
    out = (_pop(args, "--out") or [OUT_DIR])[0]
    cmd = [sys.executable, "-m", "sensorimotor_jax", "-m", "+experiment=sample_size", *args]
    if subprocess.run(cmd).returncode:
        return 1
    sweep_dir = next((o.split("=", 1)[1] for o in args if o.startswith("hydra.sweep.dir=")), SWEEP_DIR)
    return aggregate(sweep_dir, out, extra)


if __name__ == "__main__":
    sys.exit(main())
