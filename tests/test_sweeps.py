"""Multiruns through the optional launchers, and their aggregation into a table and a plot."""

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TINY = ["+experiment=tiny", "exploration.n_saccades=2000", "run.figures=false", "search.n_trials=50"]


def _run(args, cwd, timeout=900):
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


def _aggregate(sweep):
    proc = _run([str(ROOT / "experiments" / "aggregate.py"), str(sweep), "--x", "seed", "--group", "env"], cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(sweep / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert (sweep / "summary.png").stat().st_size > 10_000
    return rows


@pytest.mark.parametrize("launcher", ["joblib", "submitit_local"])
def test_multirun_envs_x_seeds_through_launcher(tmp_path, launcher):
    pytest.importorskip(f"hydra_plugins.hydra_{launcher.split('_')[0]}_launcher")
    sweep = tmp_path / "sweep"
    extra = ["hydra.launcher.n_jobs=2"] if launcher == "joblib" else ["hydra.launcher.timeout_min=10"]
    proc = _run(["-m", "sensorimotor_jax", "-m", *TINY, "env=squares_small,noise", "seed=0,1",
                 f"hydra/launcher={launcher}", *extra, f"hydra.sweep.dir={sweep}"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = _aggregate(sweep)
    assert len(rows) == 4
    assert {(r["env"], r["seed"]) for r in rows} == {("squares_small", "0"), ("squares_small", "1"),
                                                       ("noise", "0"), ("noise", "1")}
    assert {r["env_name"] for r in rows} == {"squares", "noise"}
    for r in rows:
        assert 0.0 <= float(r["structure_recovery"]) <= 1.0


def test_aggregate_refuses_an_empty_dir(tmp_path):
    proc = _run([str(ROOT / "experiments" / "aggregate.py"), str(tmp_path), "--x", "seed"], cwd=ROOT)
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("error: no results.json")


def test_sample_size_curve_aggregates_a_sweep_and_extra_runs(tmp_path):
    """experiments/sample_size_curve.py: a 2-point tiny sweep plus one extra run, into the table and the figure."""
    sweep, extra = tmp_path / "sweep", tmp_path / "extra"
    proc = _run(["-m", "sensorimotor_jax", "-m", *TINY, "env=squares_small", "exploration.n_saccades=500,1000",
                 f"hydra.sweep.dir={sweep}"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    proc = _run(["-m", "sensorimotor_jax", *TINY, "env=noise_field", "env.generator.size=64",
                 "exploration.n_saccades=800", f"hydra.run.dir={extra}"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = tmp_path / "out"
    proc = _run([str(ROOT / "experiments" / "sample_size_curve.py"), "--aggregate", str(sweep), str(out),
                 "--extra", str(extra)], cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = (out / "summary.md").read_text().splitlines()
    assert len(table) == 2 + 3 and table[2].startswith("| noise_field | 1.6e3 |"), table  # sorted: env, then total
    assert [line.split(" | ")[1] for line in table[3:]] == ["1e3", "2e3"]
    assert (out / "sample_size.png").stat().st_size > 10_000
