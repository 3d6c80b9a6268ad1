"""Sweep the squares environment's complexity and the search's saccade budget, then aggregate.

    python experiments/complexity_sweep.py [--out DIR] [HYDRA_OVERRIDES ...]

Runs ``python -m sensorimotor_jax -m +experiment=complexity_sweep`` (plain or striped
squares x square count x largest side x ``search.max_saccades`` K in {1, 3}, 24 runs) and
writes to ``DIR`` (default: the sweep dir, ``multirun/complexity``):

- ``summary.csv``: one row per run (its overrides, metrics and timings);
- ``summary.md``: the Markdown table, one row per environment and K;
- ``summary.png``: search success (K = 1 and 3) and ``uncoupled_mi_mean`` against the
  number of squares, one panel per texture and largest side.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

SWEEP_DIR = "multirun/complexity"
KEYS = ("env", "env.generator.n_squares", "env.generator.max_side", "search.max_saccades")


def _texture(row: dict) -> str:
    return "stripes" if row.get("env") == "textured" else "none"


def table_rows(rows: list[dict]) -> list[dict]:
    """Sort runs by texture, largest side, square count and K (one dict per run; docs/reproduction.md's columns)."""
    out = [{"texture": _texture(r), "squares": r["env.generator.n_squares"], "max side": r["env.generator.max_side"],
            "K": r.get("search.max_saccades", 1), "search": r["search_success_rate"],
            "search, non-trivial": r["search_success_rate_nontrivial"],
            "uniform targets": r["uniform_target_fraction"], "uncoupled_mi_mean": r["uncoupled_mi_mean"],
            "structure_recovery": r["structure_recovery"]} for r in rows]
    return sorted(out, key=lambda t: (t["texture"] != "none", t["max side"], t["squares"], t["K"]))


def markdown(table: list[dict]) -> str:
    """The table as Markdown (rates to 3 decimals, the uniform fraction to 2)."""
    cols = list(table[0])
    fmt = {"search": ".3f", "search, non-trivial": ".3f", "uniform targets": ".2f", "uncoupled_mi_mean": ".3f",
           "structure_recovery": ".2f"}
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for t in table:
        lines.append("| " + " | ".join(format(t[c], fmt.get(c, "")) for c in cols) + " |")
    return "\n".join(lines) + "\n"


def plot_rows(rows: list[dict]) -> list[dict]:
    """One row per environment: K = 1 and K = 3 search rates as separate series."""
    merged: dict = {}
    for r in rows:
        n, side, k = r["env.generator.n_squares"], r["env.generator.max_side"], r.get("search.max_saccades", 1)
        m = merged.setdefault((_texture(r), side, n), {"squares": n, "panel": f"{_texture(r)}, max side {side}"})
        m[f"search K={k}"] = r["search_success_rate"]
        m[f"non-trivial K={k}"] = r["search_success_rate_nontrivial"]
        m["uncoupled_mi_mean"] = r["uncoupled_mi_mean"]
    return [merged[k] for k in sorted(merged)]


def main(argv=None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    out = None
    if "--out" in args:
        i = args.index("--out")
        out, args = args[i + 1], args[:i] + args[i + 2:]
    cmd = [sys.executable, "-m", "sensorimotor_jax", "-m", "+experiment=complexity_sweep", "run.figures=false", *args]
    if subprocess.run(cmd).returncode:
        return 1
    sweep_dir = next((o.split("=", 1)[1] for o in args if o.startswith("hydra.sweep.dir=")), SWEEP_DIR)
    return aggregate(sweep_dir, out or sweep_dir)


def aggregate(sweep_dir: str, out: str) -> int:
    """Write summary.{csv,md,png} of the finished sweep under ``sweep_dir`` into ``out``."""
    from sensorimotor_jax.aggregate import collect_runs, write_table
    from sensorimotor_jax.plots import plot_sweep

    rows = collect_runs(sweep_dir)
    Path(out).mkdir(parents=True, exist_ok=True)
    write_table(rows, Path(out) / "summary.csv")
    (Path(out) / "summary.md").write_text(markdown(table_rows(rows)))
    series = ["search K=1", "search K=3", "non-trivial K=1", "non-trivial K=3", "uncoupled_mi_mean"]
    plot_sweep(plot_rows(rows), Path(out) / "summary.png", x="squares", series=series, group="panel",
               title="Complexity sweep: 10 environments x 2e4 saccades", ylabel="rate / MI")
    print(f"{len(rows)} runs -> {out}/summary.{{csv,md,png}}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--aggregate":  # re-aggregate a finished sweep: --aggregate DIR [OUT]
        sys.exit(aggregate(sys.argv[2], sys.argv[3] if len(sys.argv) > 3 else sys.argv[2]))
    sys.exit(main())
