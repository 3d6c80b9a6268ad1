"""The Hydra app: every config group composes and instantiates; the CLI works end to end."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra.utils import instantiate

from sensorimotor_jax.app import CONFIG_DIR, experiment_config
from sensorimotor_jax.pipeline import check_config
from sensorimotor_jax.retina import RetinaLayout

ROOT = Path(__file__).resolve().parent.parent
GROUPS = {g: sorted(p.stem for p in (Path(CONFIG_DIR) / g).glob("*.yaml")) for g in ("retina", "env")}
IMAGE_WORLDS = ("folder", "natural", "textures")  # worlds of images, not generators: tests/test_image_worlds_app.py
TINY = ["+experiment=tiny", "env=squares_small"]




def test_default_config_is_the_paper(compose_cfg):
    cfg = compose_cfg()
    config = experiment_config(cfg)
    assert config.layout == RetinaLayout(7, 12, (1, 2, 3, 6), (60, 30, 20, 10))
    assert config.layout.total_states == 860
    assert (config.n_environments, config.n_saccades) == (10, 100_000)
    assert (config.kmeans_samples, config.search_trials) == (25_000, 1000)
    assert config.saccades == "layer1"
    check_config(config)


@pytest.mark.parametrize("name", GROUPS["retina"])
def test_every_retina_instantiates(compose_cfg, name):
    layout = instantiate(compose_cfg([f"retina={name}"]).retina)
    assert isinstance(layout, RetinaLayout)


@pytest.mark.parametrize("name", [g for g in GROUPS["env"] if g not in IMAGE_WORLDS])
def test_every_env_instantiates(compose_cfg, name, key):
    cfg = compose_cfg([f"env={name}"])
    env = np.asarray(instantiate(cfg.env.generator)(key))
    assert env.dtype == np.uint8 and env.ndim == 2 and env.shape[0] == env.shape[1]
    assert cfg.env.name in ("squares", "noise", "noise_field")


def test_every_experiment_composes(compose_cfg):
    for path in (Path(CONFIG_DIR) / "experiment").glob("*.yaml"):
        cfg = compose_cfg([f"+experiment={path.stem}"])
        check_config(experiment_config(cfg))


def test_overrides_reach_the_library(compose_cfg):
    cfg = compose_cfg([
        "seed=3", "env=noise", "retina.grid=9", "retina.decimation=[1,2,3,4,6]", "retina.n_states=[50,30,20,10,8]",
        "exploration.n_environments=3", "exploration.n_saccades=123", "kmeans.n_samples=999", "search.n_trials=7",
        "saccades=all",
    ])
    config = experiment_config(cfg)
    assert config.layout.grid == 9 and config.layout.n_states == (50, 30, 20, 10, 8)
    assert (config.n_environments, config.n_saccades, config.kmeans_samples, config.search_trials) == (3, 123, 999, 7)
    assert config.saccades == "all" and cfg.seed == 3 and cfg.env.name == "noise"


def _cli(*args, cwd, timeout=600):
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "sensorimotor_jax", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_cli_run_writes_outputs(tmp_path):
    out = tmp_path / "run"
    proc = _cli(*TINY, f"hydra.run.dir={out}", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("results.json", "model.npz", "fig3.png", "fig4.png", "run.log"):
        assert (out / name).is_file(), name
    res = json.loads((out / "results.json").read_text())
    for k in ("structure_recovery", "search_success_rate", "search_success_rate_nontrivial",
              "uniform_target_fraction", "coupled_mi_mean", "uncoupled_mi_mean", "uniform_view_fraction"):
        assert k in res["metrics"]
    for k in ("environments", "kmeans", "exploration", "information", "search"):
        assert res["timings"][k] >= 0
    assert res["timings"]["total"] >= sum(res["timings"][k] for k in ("kmeans", "exploration", "figures"))
    # The peak memory so far at each stage's end: in stage order, never falling, below the
    # whole process's peak (what the OS says of the child).
    peaks = res["peak_rss_mib"]
    assert list(peaks) == ["environments", "kmeans", "exploration", "information", "search", "grounding", "figures"]
    assert all(50 < a <= b for a, b in zip(list(peaks.values()), list(peaks.values())[1:]))
    import resource

    # The kernel's RSS counters are batched per CPU: a reading inside the run (VmHWM, getrusage)
    # can lead the maximum it records at exit by some pages per CPU (0.18 MiB seen, from an empty HOME).
    assert peaks["figures"] <= resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024 + 4  # Linux: KiB
    assert res["metrics"]["structure_recovery"] == 1.0
    assert not (out / "checkpoint.npz").exists()
    # At INFO the log and the console hold the project's own lines, not other libraries' (JAX's backend probing).
    log_text = (out / "run.log").read_text()
    assert "sensorimotor_jax.app][INFO]" in log_text
    names = set(re.findall(r"\]\[([\w.]+)\]\[INFO\]", log_text + proc.stdout + proc.stderr))
    assert names and all(n.startswith("sensorimotor_jax") for n in names), names
    assert "Unable to initialize backend" not in log_text + proc.stdout + proc.stderr


@pytest.mark.parametrize(
    "override, message",
    [
        ("retina.grid=8", "odd"),
        ("retina.n_states=[60,30,20]", "one value per layer"),
        ("retina.decimation=[1,2,3,24]", "decimation"),
        ("exploration.n_saccades=0", "n_saccades"),
        ("kmeans.n_samples=10", "n_samples"),
        ("env.generator.size=90", "too small"),
        ("run.state_map=maybe", "run.state_map"),
    ],
)
def test_cli_bad_config_is_one_clear_line(tmp_path, override, message):
    proc = _cli(override, f"hydra.run.dir={tmp_path / 'bad'}", cwd=tmp_path, timeout=120)
    assert proc.returncode != 0
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert lines[-1].startswith("error: ") and message in lines[-1], proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.integration
def test_multirun_smoke(tmp_path):
    proc = _cli("-m", *TINY, "seed=0,1", "run.figures=false", f"hydra.sweep.dir={tmp_path / 'sweep'}",
                cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = sorted((tmp_path / "sweep").glob("*/results.json"))
    assert len(results) == 2
    seeds = {json.loads(p.read_text())["seed"] for p in results}
    assert seeds == {0, 1}


@pytest.mark.parametrize("name", GROUPS["retina"])
def test_the_retina_comments_say_what_the_lists_hold(compose_cfg, name):
    """A retina file's 'keep NxN pixels (d = D)' is its outer layer's decimation D, with rf_size / D = N."""
    text = (Path(CONFIG_DIR) / "retina" / f"{name}.yaml").read_text()
    comment = " ".join(line.lstrip("# ") for line in text.splitlines() if line.startswith("#"))
    layout = instantiate(compose_cfg([f"retina={name}"]).retina)
    claims = re.findall(r"keep (\d+)x(\d+) pixels \(d = (\d+)\)", comment)
    assert claims or "(d =" not in comment, comment
    for n, n2, d in claims:
        assert (int(d), layout.rf_size // int(d), int(n2)) == (layout.decimation[-1], int(n), int(n)), comment
