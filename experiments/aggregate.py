"""Aggregate a Hydra multirun into a CSV table and a plot.

    python experiments/aggregate.py SWEEP_DIR --x KEY [--series M1,M2] [--group KEY]

Writes SWEEP_DIR/summary.csv and SWEEP_DIR/summary.png.
"""

from __future__ import annotations

import argparse
import sys

from sensorimotor_jax.aggregate import collect_runs, write_table
from sensorimotor_jax.plots import plot_sweep

DEFAULT_SERIES = "structure_recovery,search_success_rate,search_success_rate_nontrivial,uncoupled_mi_mean"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweep_dir")
    p.add_argument("--x", required=True, help="swept key for the horizontal axis, e.g. env.generator.n_squares")
    p.add_argument("--series", default=DEFAULT_SERIES, help="comma-separated metrics to plot")
    p.add_argument("--group", default=None, help="key with one subplot per value, e.g. env.generator.max_side")
    args = p.parse_args(argv)
    try:
        rows = collect_runs(args.sweep_dir)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    table = write_table(rows, f"{args.sweep_dir}/summary.csv")
    plot = plot_sweep(rows, f"{args.sweep_dir}/summary.png", x=args.x, series=args.series.split(","),
                      group=args.group)
    print(f"{len(rows)} runs -> {table}, {plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
