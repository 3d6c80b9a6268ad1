"""Plot a suite result: ours vs baseline per row (log scale), compile time, ratio.

``python -m benchmarks.plot benchmarks/results/full.json`` redraws ``full.png``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def plot_results(result: dict, path: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in result["rows"] if r["ours"].get("steady_s") == r["ours"].get("steady_s")]  # drop NaN
    n = len(rows)
    fig, ax = plt.subplots(figsize=(13, 0.42 * n + 1.6))
    y = list(range(n))[::-1]
    ours = [max(r["ours"]["steady_s"], 1e-5) for r in rows]
    # the part of the first call beyond the steady state (0 for rows that time one cold run)
    comp = [max(r["ours"].get("first_s", 0.0) - r["ours"]["steady_s"], 0.0) for r in rows]
    base = [max(r["baseline"]["steady_s"], 1e-5) if r["baseline"] else None for r in rows]
    h = 0.38
    ax.barh([v + h / 2 for v in y], ours, height=h, color="#1f77b4", label="ours, steady state")
    ax.barh([v + h / 2 for v in y], comp, left=ours, height=h, color="#aec7e8",
            label="ours, compile (first call - steady)")
    ax.barh([v - h / 2 for v, b in zip(y, base, strict=True) if b], [b for b in base if b], height=h, color="#ff7f0e",
            label="baseline, steady state")
    for v, r in zip(y, rows, strict=True):
        if r["ratio"] is not None:
            good = r["meets_target"]
            colour = {True: "green", False: "red", None: "black"}[good]
            ax.text(1.02, v, f"{r['ratio']:.2f}x", transform=ax.get_yaxis_transform(), va="center", color=colour,
                    fontsize=8)
    ax.set_yticks(y)
    ax.set_yticklabels([r["name"][:64] for r in rows], fontsize=7)
    ax.set_xscale("log")
    ax.set_xlim(left=0.5 * min(ours + [b for b in base if b]))
    ax.set_xlabel("seconds (per 1e6 saccades / transitions where the row says so)")
    meta = result.get("meta", {})
    ax.set_title(f"sensorimotor_jax benchmarks ({meta.get('mode', '')}, {meta.get('jax_backend', '')}, "
                 f"{meta.get('cpu_count', '')} CPUs, {meta.get('date', '')}); ratio = baseline / ours "
                 "(green: meets the issue's target, red: misses it)", fontsize=9)
    ax.legend(loc="lower right", fontsize=7)
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


if __name__ == "__main__":
    src = Path(sys.argv[1])
    print(plot_results(json.loads(src.read_text()), src.with_suffix(".png")))
