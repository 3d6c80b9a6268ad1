"""Aggregate a Hydra multirun into a CSV table and a plot.

    python experiments/aggregate.py SWEEP_DIR --x KEY [--series M1,M2] [--group KEY]

Writes SWEEP_DIR/summary.csv and SWEEP_DIR/summary.png. Jobs that failed, whose
results.json cannot be read, or whose results.json is left from an earlier sweep into
the same dir are left out, each named on stderr with the reason.
"""

from __future__ import annotations

import argparse
import sys

from sensorimotor_jax.aggregate import collect_runs, table_columns, write_table
from sensorimotor_jax.plots import plot_sweep

DEFAULT_SERIES = "structure_recovery,search_success_rate,search_success_rate_nontrivial,uncoupled_mi_mean"


def check_keys(columns: list[str], x: str, series: list[str], group: str | None) -> None:
    """Refuse an ``--x``, ``--series`` or ``--group`` that is no column of the table (a ValueError naming them)."""
    known = set(columns)
    for flag, keys in (("--x", [x]), ("--series", series), ("--group", [] if group is None else [group])):
        unknown = [k for k in keys if k not in known]
        if unknown:
            raise ValueError(f"{flag} {', '.join(repr(k) for k in unknown)}: not a column of the table; its columns "
                             f"are: {', '.join(columns)}.")
        if flag == "--series" and not keys:
            raise ValueError(f"--series names no column of the table; its columns are: {', '.join(columns)}.")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweep_dir")
    p.add_argument("--x", required=True, help="swept key for the horizontal axis, e.g. env.generator.n_squares")
    p.add_argument("--series", default=None,
                   help=f"comma-separated metrics to plot (default: those of {DEFAULT_SERIES} that the table has)")
    p.add_argument("--group", default=None, help="key with one subplot per value, e.g. env.generator.max_side")
    args = p.parse_args(argv)
    skipped: list = []
    try:
        rows = collect_runs(args.sweep_dir, skipped)
        for job, reason in skipped:
            print(f"warning: job {job} left out: {reason}", file=sys.stderr)
        columns = table_columns(rows)
        series = [s for s in (args.series or DEFAULT_SERIES).split(",") if s]
        if args.series is None:  # an older sweep may lack some of them
            series = [s for s in series if s in columns]
        check_keys(columns, args.x, series, args.group)  # before anything is written
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    table = write_table(rows, f"{args.sweep_dir}/summary.csv")
    plot = plot_sweep(rows, f"{args.sweep_dir}/summary.png", x=args.x, series=series, group=args.group)
    left_out = f" ({len(skipped)} job(s) left out, listed above)" if skipped else ""
    print(f"{len(rows)} runs -> {table}, {plot}{left_out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
