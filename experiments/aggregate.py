"""Aggregate a Hydra multirun: the mean and interval over seeds per setting, and a per-job table and plot.

    python experiments/aggregate.py SWEEP_DIR [--x KEY [--series M1,M2] [--group KEY]]
                                              [--seed-key seed] [--confidence 0.95]

The jobs are grouped by every override except the seed; per group and numeric metric the
summary gives <metric>_mean, <metric>_std (ddof=1), <metric>_n and a 95% interval over the
seeds, <metric>_ci_low and <metric>_ci_high: Student t for fewer than 10 seeds, a seeded
percentile bootstrap (10000 resamples) from 10 (the column ci_method says which; "none" for
one seed, whose interval is empty).

Without --x, writes the seed summary only:
  SWEEP_DIR/summary.csv         one row per group (overrides, n_seeds, seeds, ci_method, metrics)
  SWEEP_DIR/summary.md          the main metrics as "mean [ci_low, ci_high]", the method, the jobs left out
  SWEEP_DIR/summary_seeds.png   error bars per group, one panel per main metric
With --x KEY, also the per-job outputs as before, under their old names:
  SWEEP_DIR/summary.csv         one row per job
  SWEEP_DIR/summary.png         the metrics against KEY
and the seed summary goes to summary_seeds.csv, summary_seeds.md and summary_seeds.png.

Jobs that failed, whose results.json cannot be read, or whose results.json is left from an
earlier sweep into the same dir are left out, each named on stderr (and in the .md) with the
reason. A dir with no finished job is an `error:` line and exit status 2.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from sensorimotor_jax.aggregate import (
    MAIN_METRICS,
    collect_runs,
    seed_table_md,
    summarize_over_seeds,
    table_columns,
    write_table,
)
from sensorimotor_jax.plots import plot_seed_summary, plot_sweep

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
    p.add_argument("--x", default=None, help="swept key for the horizontal axis of the per-job plot, e.g. "
                   "env.generator.n_squares (also writes the per-job summary.csv; see above)")
    p.add_argument("--series", default=None,
                   help=f"comma-separated metrics of the per-job plot (default: those of {DEFAULT_SERIES} that the "
                        f"table has)")
    p.add_argument("--group", default=None, help="key with one subplot per value in the per-job plot, e.g. "
                   "env.generator.max_side")
    p.add_argument("--seed-key", default="seed", help="the column the groups are not split by (default: seed)")
    p.add_argument("--confidence", type=float, default=0.95, help="level of the intervals (default: 0.95)")
    args = p.parse_args(argv)
    if args.x is None and (args.series is not None or args.group is not None):
        print("error: --series and --group shape the per-job plot: give --x too.", file=sys.stderr)
        return 2
    skipped: list = []
    overrides: list = []
    try:
        rows = collect_runs(args.sweep_dir, skipped, overrides)
        for job, reason in skipped:
            print(f"warning: job {job} left out: {reason}", file=sys.stderr)
        columns = table_columns(rows)
        if args.x is not None:
            series = [s for s in (args.series or DEFAULT_SERIES).split(",") if s]
            if args.series is None:  # an older sweep may lack some of them
                series = [s for s in series if s in columns]
            check_keys(columns, args.x, series, args.group)  # before anything is written
        if args.seed_key not in columns:
            raise ValueError(f"--seed-key {args.seed_key!r}: not a column of the table; its columns are: "
                             f"{', '.join(columns)}.")
        summary = summarize_over_seeds(rows, overrides, seed_key=args.seed_key, confidence=args.confidence)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    sweep = Path(args.sweep_dir)
    written = []
    if args.x is not None:
        written += [write_table(rows, sweep / "summary.csv"),
                    plot_sweep(rows, sweep / "summary.png", x=args.x, series=series, group=args.group)]
    stem = "summary_seeds" if args.x is not None else "summary"
    group_keys = [k for k in overrides if k != args.seed_key]
    varying = [k for k in group_keys if len({repr(s.get(k)) for s in summary}) > 1]  # the plot's labels
    left_out = [(job.relative_to(sweep) if job.is_relative_to(sweep) else job, reason) for job, reason in skipped]
    md = seed_table_md(summary, overrides, seed_key=args.seed_key, confidence=args.confidence, left_out=left_out)
    written.append(write_table(summary, sweep / f"{stem}.csv"))
    (sweep / f"{stem}.md").write_text(md)
    written.append(sweep / f"{stem}.md")
    main_metrics = [m for m in MAIN_METRICS if any(math.isfinite(s.get(f"{m}_mean", math.nan)) for s in summary)]
    if main_metrics:
        written.append(plot_seed_summary(summary, sweep / "summary_seeds.png", group_keys=varying or group_keys,
                                         metrics=main_metrics, title=f"mean over seeds, {100 * args.confidence:g}% "
                                                                     f"interval"))
    else:
        print(f"warning: no main metric ({', '.join(MAIN_METRICS)}) in the table: no summary_seeds.png",
              file=sys.stderr)
    left = f" ({len(skipped)} job(s) left out, listed above)" if skipped else ""
    print(f"{len(rows)} runs in {len(summary)} group(s) -> {', '.join(str(w) for w in written)}{left}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
