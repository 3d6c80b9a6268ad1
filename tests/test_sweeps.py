"""Multiruns through the optional launchers, and their aggregation into a table and a plot."""

import csv
import json
import os
import subprocess
import sys
import time
import warnings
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
@pytest.mark.integration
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


@pytest.mark.integration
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


# ------------------------------------------------------------------ stale, failed and unreadable jobs
def _load_aggregate_script():
    import importlib.util

    spec = importlib.util.spec_from_file_location("aggregate_script", ROOT / "experiments" / "aggregate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _job(sweep, name, overrides, n_samples, recovery, *, mtime=None):
    """A job dir as the app leaves it: .hydra/overrides.yaml and results.json (its config records n_samples)."""
    job = sweep / name
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    config = {"seed": int(name), "kmeans": {"n_samples": n_samples}, "search": {"n_trials": 50},
              "env": {"name": "squares", "generator": {"size": 128}}}
    (job / "results.json").write_text(json.dumps({"metrics": {"structure_recovery": recovery}, "config": config,
                                                  "env": "squares", "seed": int(name), "timings": {"total": 1.0}}))
    if mtime is not None:
        os.utime(job / "results.json", (mtime, mtime))
    return job


def _mixed_sweep(sweep):
    """Sweep dir with one good job (0) and four to leave out: unreadable (1), older than the sweep (2), failed (3),
    recorded under other overrides (4). Returns the reasons each bad job must be named with."""
    sweep.mkdir()
    (sweep / "multirun.yaml").write_text("hydra: {}\n")
    start = (sweep / "multirun.yaml").stat().st_mtime
    _job(sweep, "0", ["env=squares_small", "seed=0", "kmeans.n_samples=7", "kmeans.n_samples=${search.n_trials}"], 50,
         0.75)  # the last of a repeated key is the one Hydra applied
    (_job(sweep, "1", ["env=squares_small", "seed=1"], 1000, 0.5) / "results.json").write_text('{"metrics": {"stru')
    _job(sweep, "2", ["env=squares_small", "seed=2"], 1000, 0.25, mtime=start - 60)
    bad = _job(sweep, "3", ["env=squares_small", "seed=3", "kmeans.n_samples=5"], 1000, 0.125)
    (bad / "error.json").write_text(json.dumps({"error": "kmeans.n_samples = 5 is fewer than the 8 states"}))
    _job(sweep, "4", ["env=squares_small", "seed=4", "kmeans.n_samples=5"], 1000, 0.0625)
    return {"1": "cannot be read", "2": "older than the start of the sweep", "3": "failed: kmeans.n_samples = 5",
            "4": "kmeans.n_samples=1000"}


def test_aggregation_leaves_out_stale_failed_and_unreadable_jobs_naming_each(tmp_path):
    from sensorimotor_jax.aggregate import collect_runs

    sweep = tmp_path / "sweep"
    reasons = _mixed_sweep(sweep)
    skipped = []
    rows = collect_runs(sweep, skipped)
    assert [(r["job"], r["seed"], r["env"], r["kmeans.n_samples"], r["structure_recovery"]) for r in rows] == \
        [("0", 0, "squares_small", 50, 0.75)]  # n_samples as recorded (the override was an interpolation)
    assert sorted(job.name for job, _ in skipped) == sorted(reasons)
    for job, reason in skipped:
        assert reasons[job.name] in reason, (job, reason)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert collect_runs(sweep) == rows
    assert sorted(str(w.message).split(" left out of the table: ")[0] for w in caught) == \
        [f"job {sweep / name}" for name in sorted(reasons)]


def test_aggregate_script_names_the_bad_jobs_and_tabulates_the_rest(tmp_path, capsys):
    sweep = tmp_path / "sweep"
    reasons = _mixed_sweep(sweep)
    assert _load_aggregate_script().main([str(sweep), "--x", "seed", "--series", "structure_recovery"]) == 0
    err = capsys.readouterr().err
    for name, reason in reasons.items():
        assert any(f"job {sweep / name} left out: " in line and reason in line for line in err.splitlines()), err
    with open(sweep / "summary.csv") as f:
        assert [(r["job"], r["structure_recovery"]) for r in csv.DictReader(f)] == [("0", "0.75")]


@pytest.mark.parametrize("args, named", [
    (["--x", "n_squares"], "--x 'n_squares': not a column"),
    (["--x", "seed", "--series", "structure_recovery,recall"], "--series 'recall': not a column"),
    (["--x", "seed", "--series", ","], "--series names no column"),
    (["--x", "seed", "--group", "retina"], "--group 'retina': not a column"),
])
def test_aggregate_script_checks_its_keys_before_it_writes(tmp_path, capsys, args, named):
    sweep = tmp_path / "sweep"
    _mixed_sweep(sweep)
    assert _load_aggregate_script().main([str(sweep), *args]) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and named in lines[0], lines
    assert "its columns are: job, env_name, seed, env, kmeans.n_samples, structure_recovery, time_total." in lines[0]
    assert not (sweep / "summary.csv").exists() and not (sweep / "summary.png").exists()


def test_jobs_an_app_sweep_failed_or_left_behind_are_not_tabulated(tmp_path):
    """The app reruns a dir of three finished jobs (built here, older than the rerun) with seed=0,1 and
    kmeans.n_samples=5: jobs 0 and 1 fail and keep their old results.json, job 2 is left from before."""
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    old = time.time() - 3600
    for seed in range(3):
        _job(sweep, str(seed), ["+experiment=tiny", "env=squares_small", f"seed={seed}"], 1000, 0.9, mtime=old)
    proc = _run(["-m", "sensorimotor_jax", "-m", *TINY, "env=squares_small", "seed=0,1", "kmeans.n_samples=5",
                 f"hydra.sweep.dir={sweep}"], cwd=tmp_path)
    assert proc.returncode == 2 and (sweep / "0" / "error.json").exists(), proc.stderr[-3000:]
    assert (sweep / "0" / "results.json").stat().st_mtime == old  # the app leaves it: aggregation must see it
    proc = _run([str(ROOT / "experiments" / "aggregate.py"), str(sweep), "--x", "seed"], cwd=ROOT)
    assert proc.returncode == 2, proc.stderr[-3000:]
    lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and lines[0].startswith(f"error: no finished job under {sweep}: job 0 failed: "), lines
    assert "job 1 failed: kmeans.n_samples = 5" in lines[0] and "job 2 stale: its results.json is older" in lines[0]
    assert not (sweep / "summary.csv").exists()


@pytest.mark.slow
def test_a_sweep_rerun_into_its_dir_where_every_job_fails_tabulates_nothing_stale(tmp_path):
    """The issue's repro through the app: seed=0,1, then the same dir with kmeans.n_samples=5 (both jobs fail)."""
    sweep = tmp_path / "sweep"
    args = ["-m", "sensorimotor_jax", "-m", *TINY, "env=squares_small", "exploration.n_saccades=500", "seed=0,1",
            f"hydra.sweep.dir={sweep}"]
    proc = _run(args, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert len(_aggregate(sweep)) == 2
    (sweep / "summary.csv").unlink()
    proc = _run([*args, "kmeans.n_samples=5"], cwd=tmp_path)
    assert proc.returncode == 2 and (sweep / "0" / "results.json").exists(), proc.stderr[-3000:]
    proc = _run([str(ROOT / "experiments" / "aggregate.py"), str(sweep), "--x", "seed"], cwd=ROOT)
    assert proc.returncode == 2, proc.stderr[-3000:]
    lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and lines[0].startswith(f"error: no finished job under {sweep}: job 0 failed: "), lines
    assert "job 1 failed: kmeans.n_samples = 5" in lines[0], lines
    assert not (sweep / "summary.csv").exists()


def test_a_sweep_reports_only_its_own_failed_jobs(tmp_path, capsys):
    """An error.json left by an earlier sweep into the same dir is not this sweep's failure."""
    from omegaconf import OmegaConf

    from sensorimotor_jax.app import ERROR_NAME, RunGuard

    old = tmp_path / "5"
    old.mkdir()
    (old / ERROR_NAME).write_text(json.dumps({"error": "from an earlier sweep", "overrides": ["seed=5"]}))
    os.utime(old / ERROR_NAME, (1_000_000, 1_000_000))
    (tmp_path / "multirun.yaml").write_text("{}")
    cfg = OmegaConf.create({"hydra": {"sweep": {"dir": str(tmp_path)}}})
    RunGuard().on_multirun_end(cfg)  # nothing of this sweep failed: no exit
    assert "earlier sweep" not in capsys.readouterr().err
    new = tmp_path / "0"
    new.mkdir()
    (new / ERROR_NAME).write_text(json.dumps({"error": "this sweep's", "overrides": ["seed=0"]}))
    with pytest.raises(SystemExit) as e:
        RunGuard().on_multirun_end(cfg)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "this sweep's" in err and "earlier sweep" not in err and "1 job(s)" in err
