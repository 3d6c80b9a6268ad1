"""Collect the runs of a Hydra multirun into one table (CSV) and a plot.

Every job dir of a sweep holds ``results.json`` and ``.hydra/overrides.yaml``; a row
of the table is one job: its overrides (as columns named by their keys) followed by
its metrics and timings.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

__all__ = ["collect_runs", "write_table"]


def _parse_overrides(job_dir: Path) -> dict:
    path = job_dir / ".hydra" / "overrides.yaml"
    if not path.exists():
        return {}
    from omegaconf import OmegaConf

    out = {}
    for item in OmegaConf.load(path):
        key, _, value = str(item).partition("=")
        key = key.lstrip("+~")
        if key.startswith("hydra."):
            continue
        try:
            value = json.loads(value)
        except json.JSONDecodeError:
            pass
        out[key] = value
    return out


def collect_runs(sweep_dir: str | os.PathLike) -> list[dict]:
    """One dict per finished job under ``sweep_dir`` (jobs without results.json are skipped).

    Returns:
      Rows with ``job`` (the job dir name), every override key, every metric, and
      ``time_<stage>`` for every timing.

    Raises:
      ValueError: when no finished job is found.
    """
    sweep_dir = Path(sweep_dir)
    rows = []
    for res_path in sorted(sweep_dir.glob("**/results.json")):
        job = res_path.parent
        res = json.loads(res_path.read_text())
        row = {"job": str(job.relative_to(sweep_dir)), "env_name": res.get("env"), "seed": res.get("seed")}
        row.update(_parse_overrides(job))
        row.update(res["metrics"])
        row.update({f"time_{k}": v for k, v in res.get("timings", {}).items()})
        rows.append(row)
    if not rows:
        raise ValueError(f"no results.json under {sweep_dir}: is it a finished multirun dir?")
    return rows


def write_table(rows: list[dict], path: str | os.PathLike) -> Path:
    """Write rows as CSV (columns: the union of keys, in first-seen order)."""
    path = Path(path)
    columns: list[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: json.dumps(v) if isinstance(v, list | dict) else v for k, v in row.items()})
    return path
