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
"""

from __future__ import annotations

import csv
import json
import os
import warnings
from pathlib import Path

__all__ = ["collect_runs", "table_columns", "write_table"]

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


def _job_row(job: Path, sweep_dir: Path) -> dict:
    """The table row of one job dir.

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
    for key, value in _parse_overrides(job).items():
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
    return row


def collect_runs(sweep_dir: str | os.PathLike, skipped: list | None = None) -> list[dict]:
    """One dict per finished job under ``sweep_dir``.

    Jobs that failed, whose ``results.json`` cannot be read, or whose ``results.json`` is
    stale (see the module's docstring) are left out. Each of them is appended to
    ``skipped`` as ``(job dir, reason)`` when a list is given, else reported with
    :func:`warnings.warn`.

    Returns:
      Rows with ``job`` (the job dir, relative to ``sweep_dir``), every override key, every
      metric, and ``time_<stage>`` for every timing.

    Raises:
      ValueError: when no finished job is found (naming the jobs left out).
    """
    sweep_dir = Path(sweep_dir)
    jobs = sorted({p.parent for name in ("results.json", ERROR_NAME) for p in sweep_dir.glob(f"**/{name}")})
    rows, left_out = [], []
    for job in jobs:
        try:
            rows.append(_job_row(job, sweep_dir))
        except ValueError as e:
            left_out.append((job, str(e)))
    if skipped is not None:
        skipped.extend(left_out)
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
