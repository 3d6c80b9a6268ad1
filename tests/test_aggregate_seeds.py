"""Sweeps aggregated over seeds: aggregate.summarize_over_seeds, seed_table_md and experiments/aggregate.py."""

import csv
import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sensorimotor_jax.aggregate import collect_runs, seed_table_md, summarize_over_seeds

ROOT = Path(__file__).resolve().parent.parent
# Student t quantile 0.975 with 2 degrees of freedom, in closed form (F(t) = 1/2 + t / (2 sqrt(2 + t^2)));
# 4.30265272974946385...
T_975_DF2 = math.sqrt(2 * 0.95 ** 2 / (1 - 0.95 ** 2))
METRICS = ("structure_recovery", "search_success_rate", "uncoupled_mi_mean")


def _job(sweep, index, env, seed, metrics, *, failed=None):
    """A job dir as the app leaves it (overrides env, seed and a fixed exploration.n_saccades)."""
    job = sweep / str(index)
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text(f"- env={env}\n- seed={seed}\n- exploration.n_saccades=2000\n")
    config = {"seed": seed, "exploration": {"n_saccades": 2000}, "env": {"name": env}}
    (job / "results.json").write_text(json.dumps({"metrics": metrics, "config": config, "env": env, "seed": seed,
                                                  "timings": {"total": 1.0 + index}}))
    if failed is not None:
        (job / "error.json").write_text(json.dumps({"error": failed}))
    return job


def _sweep(tmp_path, values):
    """Sweep dir: env squares and noise x seeds 0..2 (metrics from ``values[env][seed]``), then a failed job."""
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / "multirun.yaml").write_text("hydra: {}\n")
    index = 0
    for env in ("squares", "noise"):
        for seed in range(3):
            metrics = dict(zip(METRICS, values[env][seed], strict=True))
            metrics.update(map_continuity_improved=bool(seed % 2), note="text")  # not numeric metrics
            _job(sweep, index, env, seed, metrics)
            index += 1
    _job(sweep, index, "squares", 3, dict.fromkeys(METRICS, 1e6), failed="kmeans.n_samples = 5 is fewer than 8")
    return sweep


@pytest.fixture
def values():
    rng = np.random.default_rng(20)
    return {env: rng.uniform(0, 1, (3, len(METRICS))) for env in ("squares", "noise")}


def test_means_stds_and_t_intervals_over_three_seeds_match_numpy(tmp_path, values):
    from scipy import stats

    assert stats.t.ppf(0.975, 2) == pytest.approx(T_975_DF2, rel=1e-12)
    sweep = _sweep(tmp_path, values)
    skipped, keys = [], []
    rows = collect_runs(sweep, skipped, keys)
    assert keys == ["env", "seed", "exploration.n_saccades"]
    assert [job.name for job, _ in skipped] == ["6"]
    summary = summarize_over_seeds(rows, keys)
    assert [(s["env"], s["exploration.n_saccades"], s["n_seeds"], s["seeds"], s["ci_method"]) for s in summary] == \
        [("squares", 2000, 3, [0, 1, 2], "t"), ("noise", 2000, 3, [0, 1, 2], "t")]
    for s in summary:
        x = values[s["env"]]  # (seed, metric); the failed job's 1e6 is in none of them
        for k, metric in enumerate(METRICS):
            mean, std = x[:, k].mean(), math.sqrt(((x[:, k] - x[:, k].mean()) ** 2).sum() / 2)
            half = T_975_DF2 * std / math.sqrt(3)
            assert s[f"{metric}_n"] == 3
            assert s[f"{metric}_mean"] == pytest.approx(mean, rel=1e-12)
            assert s[f"{metric}_std"] == pytest.approx(std, rel=1e-12)
            assert s[f"{metric}_ci_low"] == pytest.approx(mean - half, rel=1e-12)
            assert s[f"{metric}_ci_high"] == pytest.approx(mean + half, rel=1e-12)
        assert s["time_total_mean"] == pytest.approx(2.0 if s["env"] == "squares" else 5.0)
        assert not any(k.startswith(("map_continuity_improved", "note", "job", "env_name", "seed_")) for k in s), s


def test_a_metric_missing_in_one_run_is_averaged_over_the_others(tmp_path, values):
    from scipy import stats

    rows = [{"job": str(i), "env": "squares", "seed": i, "structure_recovery": v, "search_success_rate": 0.5}
            for i, v in enumerate([0.25, None, 0.75])]
    rows[0].pop("search_success_rate")  # absent, not None
    (s,) = summarize_over_seeds(rows, ["env", "seed"])
    assert (s["n_seeds"], s["ci_method"], s["structure_recovery_n"], s["search_success_rate_n"]) == (3, "t", 2, 2)
    assert s["structure_recovery_mean"] == 0.5
    assert s["structure_recovery_std"] == pytest.approx(math.sqrt(0.125), rel=1e-12)
    half = stats.t.ppf(0.975, 1) * math.sqrt(0.125) / math.sqrt(2)
    assert (s["structure_recovery_ci_low"], s["structure_recovery_ci_high"]) == pytest.approx((0.5 - half, 0.5 + half))
    # no spread: the interval is the value
    assert (s["search_success_rate_ci_low"], s["search_success_rate_ci_high"]) == (0.5, 0.5)
    assert "(n=2)" in seed_table_md([s], ["env", "seed"])


def _bootstrap_rows(n, rng):
    x = rng.gamma(2.0, 1.0, n)  # skewed
    return x, [{"job": str(i), "env": "noise", "seed": i, "structure_recovery": float(v)} for i, v in enumerate(x)]


def test_twelve_seeds_take_a_seeded_percentile_bootstrap():
    x, rows = _bootstrap_rows(12, np.random.default_rng(3))
    rows.append({"job": "12", "env": "squares", "seed": 0, "structure_recovery": 0.5})
    one, lone = summarize_over_seeds(rows, ["env", "seed"])
    assert (one["env"], one["n_seeds"], one["seeds"], one["ci_method"]) == ("noise", 12, list(range(12)), "bootstrap")
    low, high = one["structure_recovery_ci_low"], one["structure_recovery_ci_high"]
    assert x.min() <= low < x.mean() < high <= x.max()
    # an independent percentile bootstrap of the mean (NumPy), up to its Monte Carlo error
    means = x[np.random.default_rng(99).integers(0, 12, (20_000, 12))].mean(axis=1)
    ref_low, ref_high = np.percentile(means, [2.5, 97.5])
    tol = 0.12 * x.std() / math.sqrt(12)  # ~4 Monte Carlo standard errors of the two quantiles
    assert abs(low - ref_low) < tol and abs(high - ref_high) < tol, (low, ref_low, high, ref_high, tol)
    assert summarize_over_seeds(rows, ["env", "seed"])[0] == one  # the same rng_seed, the same interval
    assert summarize_over_seeds(rows, ["env", "seed"], rng_seed=1)[0]["structure_recovery_ci_low"] != low
    # one seed: a mean, no std, no interval
    assert (lone["n_seeds"], lone["ci_method"], lone["structure_recovery_mean"]) == (1, "none", 0.5)
    assert all(math.isnan(lone[f"structure_recovery_{s}"]) for s in ("std", "ci_low", "ci_high"))
    md = seed_table_md([one, lone], ["env", "seed"])
    assert "| squares | 1 | 0.500 |" in md and "percentile bootstrap" in md and "none for a group of one" in md


def test_nine_seeds_are_still_student_t():
    x, rows = _bootstrap_rows(9, np.random.default_rng(4))
    (s,) = summarize_over_seeds(rows, ["env", "seed"], confidence=0.9)
    from scipy import stats

    half = stats.t.ppf(0.95, 8) * x.std(ddof=1) / 3
    assert s["ci_method"] == "t"
    assert (s["structure_recovery_ci_low"], s["structure_recovery_ci_high"]) == pytest.approx(
        (x.mean() - half, x.mean() + half), rel=1e-12)


@pytest.mark.parametrize("kwargs, named", [({"confidence": 95}, "confidence = 95 must be in (0, 1)"),
                                           ({"n_resamples": 0}, "n_resamples = 0 must be at least 1")])
def test_bad_arguments_are_refused(kwargs, named):
    with pytest.raises(ValueError, match=named.replace("(", r"\(").replace(")", r"\)")):
        summarize_over_seeds([{"seed": 0, "m": 1.0}], ["seed"], **kwargs)
    with pytest.raises(ValueError, match="at least one row"):
        summarize_over_seeds([], ["seed"])


def _run_script(args):
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, str(ROOT / "experiments" / "aggregate.py"), *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)


def _read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_script_writes_the_seed_summary_and_lists_the_failed_job(tmp_path, values):
    sweep = _sweep(tmp_path, values)
    proc = _run_script([str(sweep)])
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"job {sweep / '6'} left out: failed: kmeans.n_samples = 5" in proc.stderr
    table = _read_csv(sweep / "summary.csv")
    assert [(r["env"], r["n_seeds"], r["ci_method"]) for r in table] == [("squares", "3", "t"), ("noise", "3", "t")]
    assert float(table[0]["structure_recovery_mean"]) == pytest.approx(values["squares"][:, 0].mean(), rel=1e-12)
    md = (sweep / "summary.md").read_text()
    lines = md.splitlines()
    assert lines[0] == "| env | exploration.n_saccades | n_seeds | structure_recovery | search_success_rate " \
                       "| uncoupled_mi_mean |"
    s = summarize_over_seeds(collect_runs(sweep, []), ["env", "exploration.n_saccades"])[1]
    cell = f"{s['search_success_rate_mean']:.3f} [{s['search_success_rate_ci_low']:.3f}, " \
           f"{s['search_success_rate_ci_high']:.3f}]"
    assert lines[3].startswith("| noise | 2000 | 3 | ") and cell in lines[3], lines[3]
    assert "95% interval" in md and "Student t" in md and "bootstrap" not in md
    assert "- `6`: failed: kmeans.n_samples = 5 is fewer than 8" in md
    assert "time_total" not in md
    assert (sweep / "summary_seeds.png").stat().st_size > 10_000
    assert not (sweep / "summary.png").exists() and not (sweep / "summary_seeds.csv").exists()


def test_script_with_x_keeps_the_per_job_table_and_adds_the_seed_files(tmp_path, values, capsys):
    spec = importlib.util.spec_from_file_location("aggregate_script", ROOT / "experiments" / "aggregate.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    sweep = _sweep(tmp_path, values)
    assert script.main([str(sweep), "--x", "seed", "--group", "env"]) == 0
    assert [(r["job"], r["env"]) for r in _read_csv(sweep / "summary.csv")] == \
        [(str(i), env) for i, env in enumerate(["squares"] * 3 + ["noise"] * 3)]  # one row per job, as before
    assert [r["env"] for r in _read_csv(sweep / "summary_seeds.csv")] == ["squares", "noise"]
    assert "- `6`: failed" in (sweep / "summary_seeds.md").read_text()
    assert (sweep / "summary.png").exists() and (sweep / "summary_seeds.png").exists()
    assert not (sweep / "summary.md").exists()


def test_script_refuses_a_dir_with_no_job_or_only_failed_jobs(tmp_path):
    proc = _run_script([str(tmp_path)])
    assert proc.returncode == 2 and proc.stderr.strip().startswith("error: no results.json"), proc.stderr
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    _job(sweep, 0, "squares", 0, {"structure_recovery": 1.0}, failed="out of memory")
    proc = _run_script([str(sweep)])
    lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert proc.returncode == 2 and lines == [f"error: no finished job under {sweep}: job 0 failed: out of memory."]
    assert not (sweep / "summary.csv").exists() and not (sweep / "summary.md").exists()
