"""Collect the runs of a Hydra multirun into one table (CSV) and a plot.

Every job dir of a sweep holds ``results.json`` and ``.hydra/overrides.yaml``; a row
of the table is one job: its overrides (as columns named by their keys) followed by
its metrics and timings. The values of the override columns are those of the job's
recorded config (``results.json``'s ``config``), where the key is a value there.

A job is left out of the table, and named with the reason (:func:`collect_runs`), when
it failed (its dir holds ``error.json``), when its ``results.json`` cannot be read, or
when the ``results.json`` is stale: older than the start of its sweep (Hydra's
``multirun.yaml``, written when a sweep starts; a copy of a sweep dir must keep the
files' times, as ``cp -p`` and ``rsync -a`` do) or recorded under other values than
the job's overrides (a later sweep into the same dir that did not finish the job).

:func:`summarize_over_seeds` turns those rows into one row per group of jobs that share
every override but the seed: per numeric metric its mean, sample std and an interval over
the seeds (Student t below 10 seeds, a percentile bootstrap from 10). :func:`seed_table_md`
writes the groups as a markdown table.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

__all__ = ["collect_runs", "table_columns", "write_table", "summarize_over_seeds", "seed_table_md",
           "MAIN_METRICS", "BOOTSTRAP_FROM"]

ERROR_NAME = "error.json"  # what the app writes into a failed multirun job's dir
SWEEP_START_NAME = "multirun.yaml"  # Hydra writes it into the sweep dir when the sweep starts

_MISSING = object()


def _parse_overrides(job_dir: Path) -> dict:
    """Key -> value of the overrides in the job's ``.hydra/overrides.yaml`` (the last of a key repeated, as Hydra
    applies them), ``hydra.*`` and deletions left out.

    Raises:
      ValueError: if the file is not a YAML list.
    """
    path = job_dir / ".hydra" / "overrides.yaml"
    if not path.exists():
        return {}
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from omegaconf import ListConfig, OmegaConf

    try:
        items = OmegaConf.load(path)
    except Exception as e:  # a YAML or OS error
        raise ValueError(f"{path} cannot be read: {e}") from None
    if not isinstance(items, ListConfig):
        raise ValueError(f"{path} is not a list of overrides.")
    items = OmegaConf.to_container(items, resolve=False)  # an override's ${...} is its text
    parser = OverridesParser.create()
    out = {}
    for item in items:
        key, _, text = str(item).partition("=")
        if key.startswith("~"):
            continue
        key = key.lstrip("+")
        if key.startswith("hydra."):
            continue
        try:
            value = parser.parse_override(str(item)).value()
        except Exception:  # not Hydra's syntax (a hand-written file): as JSON, else the text
            try:
                value = json.loads(text)
            except json.JSONDecodeError:
                value = text
        out[key] = value
    return out


def _recorded(config, key: str):
    """The leaf at dotted ``key`` of a recorded config (nested dicts), or ``_MISSING``."""
    node = config
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return _MISSING
        node = node[part]
    return _MISSING if isinstance(node, dict) else node


def _same(override, recorded) -> bool:
    """Whether an override's value is the recorded one (an interpolation is taken as the same)."""
    if isinstance(override, str) and "${" in override:
        return True
    if isinstance(override, bool) or isinstance(recorded, bool):
        return override is recorded
    return override == recorded


def _sweep_start(job: Path, sweep_dir: Path) -> tuple[float, Path] | None:
    """(mtime, path) of the ``multirun.yaml`` of the sweep that ``job`` belongs to (the nearest one
    at or above ``job`` and not above ``sweep_dir``), or None (a single run's dir)."""
    for d in [job, *job.parents]:
        path = d / SWEEP_START_NAME
        if path.is_file():
            return path.stat().st_mtime, path
        if d == sweep_dir:
            return None
    return None


def _job_row(job: Path, sweep_dir: Path) -> tuple[dict, list[str]]:
    """The table row of one job dir, and its override keys (columns of the row).

    Raises:
      ValueError: saying why the job is left out (failed, unreadable, stale).
    """
    error_path = job / ERROR_NAME
    if error_path.exists():
        try:
            error = json.loads(error_path.read_text()).get("error")
        except (OSError, ValueError, AttributeError):
            error = "(its error.json cannot be read)"
        raise ValueError(f"failed: {error}")
    res_path = job / "results.json"
    if not res_path.exists():
        raise ValueError("unfinished: no results.json (still running, or killed)")
    try:
        res = json.loads(res_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{res_path} cannot be read (truncated or not JSON: {e}).") from None
    if not isinstance(res, dict) or not isinstance(res.get("metrics"), dict):
        raise ValueError(f"{res_path} has no metrics (not a results.json of this app).")
    start = _sweep_start(job, sweep_dir)
    if start is not None and res_path.stat().st_mtime < start[0]:
        raise ValueError(f"stale: its results.json is older than the start of the sweep ({start[1]}), left from an "
                         f"earlier sweep into the same dir")
    config = res.get("config")
    row = {"job": str(job.relative_to(sweep_dir)), "env_name": res.get("env"), "seed": res.get("seed")}
    overrides = _parse_overrides(job)
    for key, value in overrides.items():
        recorded = _recorded(config, key) if isinstance(config, dict) else _MISSING
        if recorded is _MISSING:  # a config group's choice (env=noise), or a results.json without its config
            row[key] = value
            continue
        if not _same(value, recorded):
            raise ValueError(f"stale: its results.json was written with {key}={json.dumps(recorded)}, not the "
                             f"{key}={json.dumps(value)} of its .hydra/overrides.yaml (a later sweep into the same "
                             f"dir did not finish this job)")
        row[key] = recorded
    row.update(res["metrics"])
    row.update({f"time_{k}": v for k, v in (res.get("timings") or {}).items()})
    return row, list(overrides)


def collect_runs(sweep_dir: str | os.PathLike, skipped: list | None = None,
                 overrides: list | None = None) -> list[dict]:
    """One dict per finished job under ``sweep_dir``.

    Jobs that failed, whose ``results.json`` cannot be read, or whose ``results.json`` is
    stale (see the module's docstring) are left out. Each of them is appended to
    ``skipped`` as ``(job dir, reason)`` when a list is given, else reported with
    :func:`warnings.warn`. When ``overrides`` is a list, the override keys of the rows
    (the union, in first-seen order; ``seed`` among them when it was swept) are appended
    to it: the keys :func:`summarize_over_seeds` groups by.

    Returns:
      Rows with ``job`` (the job dir, relative to ``sweep_dir``), every override key, every
      metric, and ``time_<stage>`` for every timing.

    Raises:
      ValueError: when no finished job is found (naming the jobs left out).
    """
    sweep_dir = Path(sweep_dir)
    jobs = sorted({p.parent for name in ("results.json", ERROR_NAME) for p in sweep_dir.glob(f"**/{name}")})
    rows, left_out, keys = [], [], {}
    for job in jobs:
        try:
            row, row_keys = _job_row(job, sweep_dir)
        except ValueError as e:
            left_out.append((job, str(e)))
            continue
        rows.append(row)
        keys.update(dict.fromkeys(row_keys))
    if skipped is not None:
        skipped.extend(left_out)
    if overrides is not None:
        overrides.extend(k for k in keys if k not in overrides)
    if not rows:
        listed = "; ".join(f"job {job.relative_to(sweep_dir)} {reason.rstrip('.')}" for job, reason in left_out)
        raise ValueError(f"no finished job under {sweep_dir}: {listed}." if left_out
                         else f"no results.json under {sweep_dir}: is it a finished multirun dir?")
    if skipped is None:
        for job, reason in left_out:
            warnings.warn(f"job {job} left out of the table: {reason}", stacklevel=2)
    return rows


def table_columns(rows: list[dict]) -> list[str]:
    """The union of the rows' keys, in first-seen order (the columns of :func:`write_table`)."""
    columns: list[str] = []
    seen: set[str] = set()
    for row in rows:
        for k in row:
            if k not in seen:
                seen.add(k)
                columns.append(k)
    return columns


def write_table(rows: list[dict], path: str | os.PathLike) -> Path:
    """Write rows as CSV (columns: the union of keys, in first-seen order)."""
    path = Path(path)
    columns = table_columns(rows)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: json.dumps(v) if isinstance(v, list | dict) else v for k, v in row.items()})
    return path


# ------------------------------------------------------------------ over seeds
# The metrics summary.md shows (those a sweep has), in this order.
MAIN_METRICS = ("structure_recovery", "search_success_rate", "feature_match_accuracy", "map_disparity_continuity",
                "uncoupled_mi_mean")
BOOTSTRAP_FROM = 10  # seeds from which the interval is a percentile bootstrap instead of Student t
_STATS = ("n", "mean", "std", "ci_low", "ci_high")


def _number(v) -> float | None:
    """``v`` as a float when it is a finite int or float (not a bool), else None."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _metric_columns(rows: list[dict], exclude: set[str]) -> list[str]:
    """Columns, other than ``exclude``, whose every value that is not None is an int or float (no bool, no text)
    and that have at least one."""
    out = []
    for col in table_columns(rows):
        if col in exclude:
            continue
        values = [r[col] for r in rows if r.get(col) is not None]
        if values and all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
            out.append(col)
    return out


def _natural_key(text: str) -> tuple:
    """Sort key putting job ``10`` after job ``9``."""
    return tuple((0, int(part), "") if part.isdigit() else (1, 0, part) for part in re.split(r"(\d+)", text) if part)


def _interval(x, method: str, confidence: float, n_resamples: int, rng_seed: int) -> tuple[float, float]:
    """(low, high) of the ``confidence`` interval of the mean of the 1-D float64 ``x`` (at least 2 values)."""
    import numpy as np
    from scipy import stats

    mean = float(np.mean(x))
    if np.all(x == x[0]):  # no spread: the interval is the value (scipy's bootstrap would warn)
        return mean, mean
    if method == "t":
        half = stats.t.ppf(0.5 + confidence / 2, len(x) - 1) * np.std(x, ddof=1) / math.sqrt(len(x))
        return mean - half, mean + half
    res = stats.bootstrap((x,), np.mean, n_resamples=n_resamples, confidence_level=confidence, method="percentile",
                          vectorized=True, random_state=np.random.default_rng(rng_seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def summarize_over_seeds(
    rows: Iterable[Mapping],
    override_keys: Sequence[str],
    *,
    seed_key: str = "seed",
    confidence: float = 0.95,
    n_resamples: int = 10_000,
    rng_seed: int = 0,
) -> list[dict]:
    """One row per group of runs that share every override but ``seed_key``: mean, std and interval over the seeds.

    Args:
      rows: one dict per run, e.g. :func:`collect_runs`' rows (in its job order; groups come in the order of their
        first job, job ``10`` after job ``9``).
      override_keys: the columns to group by (``collect_runs(..., overrides=keys)`` gives them); ``seed_key`` among
        them is ignored. A run without one of them groups under None.
      seed_key: the column that tells the seeds apart.
      confidence: level of the intervals, in (0, 1).
      n_resamples: resamples of the bootstrap.
      rng_seed: seed of the bootstrap's resampling (the same seed gives the same intervals).

    Returns:
      Per group, in this order: its overrides (``override_keys`` less ``seed_key``), ``n_seeds`` (runs in the
      group), ``seeds`` (their ``seed_key`` values), ``ci_method`` ("t" below :data:`BOOTSTRAP_FROM` runs,
      "bootstrap" from there, "none" for one run), then for every metric ``<metric>_n`` (the runs that have it),
      ``<metric>_mean``, ``<metric>_std`` (ddof=1), ``<metric>_ci_low``, ``<metric>_ci_high``.
      A metric is a column other than the overrides and ``seed_key`` whose every value that is not None is an int
      or float, bools excluded (``time_*`` timings included); a run where it is None or not finite is left out of
      that metric's numbers only. A std needs 2 values and an interval 2 values, else they are NaN (so is every
      number of a metric no run of the group has). The interval is Student t (mean +- t_{n-1} * std / sqrt(n)) or
      a percentile bootstrap of the mean, by ``ci_method``, for every metric of the group.

    Raises:
      ValueError: if there are no rows, or ``confidence`` is not in (0, 1), or ``n_resamples`` is below 1.
    """
    import numpy as np

    rows = [dict(r) for r in rows]
    if not rows:
        raise ValueError("summarize_over_seeds needs at least one row.")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence = {confidence!r} must be in (0, 1), e.g. 0.95.")
    if int(n_resamples) < 1:
        raise ValueError(f"n_resamples = {n_resamples!r} must be at least 1, e.g. 10000.")
    keys = [k for k in dict.fromkeys(override_keys) if k != seed_key]
    metrics = _metric_columns(rows, {*keys, seed_key})
    groups: dict[str, list[dict]] = {}
    for row in sorted(rows, key=lambda r: _natural_key(str(r.get("job", "")))):
        label = json.dumps([row.get(k) for k in keys], sort_keys=True, default=str)
        groups.setdefault(label, []).append(row)
    out = []
    for members in groups.values():
        n = len(members)
        method = "none" if n == 1 else "t" if n < BOOTSTRAP_FROM else "bootstrap"
        summary = {k: members[0].get(k) for k in keys}
        summary.update(n_seeds=n, seeds=[r.get(seed_key) for r in members], ci_method=method)
        for metric in metrics:
            x = np.array([v for v in (_number(r.get(metric)) for r in members) if v is not None], dtype=np.float64)
            mean = float(np.mean(x)) if len(x) else math.nan
            std = float(np.std(x, ddof=1)) if len(x) > 1 else math.nan
            low, high = _interval(x, method, confidence, int(n_resamples), rng_seed) if len(x) > 1 else (math.nan,
                                                                                                        math.nan)
            summary.update({f"{metric}_{s}": v for s, v in zip(_STATS, (len(x), mean, std, low, high), strict=True)})
        out.append(summary)
    return out


def _fmt(v: float) -> str:
    return f"{v:.2e}" if v != 0 and abs(v) < 0.01 else f"{v:.3f}"


def _cell(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def seed_table_md(
    summary: Sequence[Mapping],
    override_keys: Sequence[str],
    *,
    seed_key: str = "seed",
    metrics: Sequence[str] = MAIN_METRICS,
    confidence: float = 0.95,
    n_resamples: int = 10_000,
    left_out: Sequence[tuple] = (),
) -> str:
    """Markdown of :func:`summarize_over_seeds`' rows: a table of the groups (their overrides, ``n_seeds``, and
    "mean [ci_low, ci_high]" for each of ``metrics`` that the summary has; "(n=k)" where a metric has fewer runs
    than the group, "-" where it has none), a line saying the interval method, and the ``left_out`` jobs
    (``(job, reason)`` pairs, e.g. :func:`collect_runs`' ``skipped``) with their reasons."""
    keys = [k for k in dict.fromkeys(override_keys) if k != seed_key]
    shown = [m for m in metrics if any(f"{m}_mean" in s for s in summary)]
    lines = ["| " + " | ".join([*keys, "n_seeds", *shown]) + " |", "|" + "---|" * (len(keys) + 1 + len(shown))]
    for s in summary:
        cells = [_cell(s.get(k)) for k in keys] + [str(s["n_seeds"])]
        for m in shown:
            n, mean, low, high = (s.get(f"{m}_{stat}", math.nan) for stat in ("n", "mean", "ci_low", "ci_high"))
            if not n or math.isnan(mean):
                cells.append("-")
                continue
            cell = _fmt(mean) if math.isnan(low) else f"{_fmt(mean)} [{_fmt(low)}, {_fmt(high)}]"
            cells.append(cell if n == s["n_seeds"] else f"{cell} (n={n})")
        lines.append("| " + " | ".join(cells) + " |")
    methods = {s["ci_method"] for s in summary}
    pct = f"{100 * confidence:g}%"
    said = []
    if "t" in methods:
        said.append(f"Student t (groups of fewer than {BOOTSTRAP_FROM} seeds)")
    if "bootstrap" in methods:
        said.append(f"percentile bootstrap of the mean, {n_resamples} resamples (groups of {BOOTSTRAP_FROM} seeds "
                    f"or more)")
    if "none" in methods:
        said.append("none for a group of one seed")
    lines += ["", f"Mean over seeds [{pct} interval]; intervals: {'; '.join(said)}."]
    if left_out:
        lines += ["", f"Left out ({len(left_out)} job(s)):", ""]
        lines += [f"- `{job}`: {_cell(reason)}" for job, reason in left_out]
    return "\n".join(lines) + "\n"
