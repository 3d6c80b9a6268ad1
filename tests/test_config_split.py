"""The config's two parts: ``science`` (what is computed: the ExperimentConfig and the
checkpoint fingerprint) and ``run`` (how: backend, devices, caches, checkpoints, figures),
which a resume may change freely."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from omegaconf import OmegaConf

from sensorimotor_jax.app import experiment_config, hydra_message, run_options, science_fingerprint
from sensorimotor_jax.model_file import load_model
from sensorimotor_jax.pipeline import ExperimentConfig, RunOptions, check_run

TINY = ["+experiment=tiny", "env=squares_small", "run.figures=false", "search.n_trials=20"]




def test_science_builds_the_experiment_config_through_its_target(compose_cfg):
    cfg = compose_cfg(["exploration.n_saccades=1234", "kmeans.tol=0.5", "search.n_trials=7"])
    assert cfg.science._target_ == "sensorimotor_jax.pipeline.ExperimentConfig"
    config = experiment_config(cfg)
    assert isinstance(config, ExperimentConfig)
    assert (config.n_saccades, config.kmeans_tol, config.search_trials) == (1234, 0.5, 7)
    # Every field of ExperimentConfig is set by the science node, none left at its default by accident.
    assert set(cfg.science) - {"_target_"} == set(ExperimentConfig.__dataclass_fields__)


def test_run_options(compose_cfg):
    cfg = compose_cfg(["run.counts_backend=scatter", "run.state_map=false"])
    assert run_options(cfg) == RunOptions("scatter", 1, False)
    # Every option is a key, but work_dir: the app sets it to the run dir.
    assert set(OmegaConf.to_container(cfg.run)) >= set(RunOptions.__dataclass_fields__) - {"work_dir"}
    bad = compose_cfg(["run.devices=1.5"])
    with pytest.raises(ValueError, match=r"RunOptions\.devices") as e:  # checked once, by check_run
        check_run(experiment_config(bad), run_options(bad))
    assert hydra_message(str(e.value)).startswith("run.devices must be an integer")


@pytest.mark.parametrize("override", ["run.counts_backend=scatter", "run.devices=0", "run.state_map=true",
                                      "run.checkpoint_every=3", "run.figures=false", "run.program_cache=null",
                                      "run.compilation_cache=null", "run.progress_bar=true",
                                      "run.counts_memory_gb=0.5"])
def test_the_fingerprint_is_the_science_alone(compose_cfg, override):
    assert science_fingerprint(compose_cfg([override])) == science_fingerprint(compose_cfg())


@pytest.mark.parametrize("override", ["seed=1", "exploration.n_saccades=5", "retina=r9", "env=noise",
                                      "kmeans.max_iter=3", "saccades=all", "env.generator.n_squares=5"])
def test_every_science_key_changes_the_fingerprint(compose_cfg, override):
    assert science_fingerprint(compose_cfg([override])) != science_fingerprint(compose_cfg())


def _env():
    return dict(os.environ, MPLBACKEND="Agg", PYTHONUNBUFFERED="1")


@pytest.mark.integration
def test_a_killed_run_resumes_under_other_run_options(tmp_path):
    """Killed after its first checkpoints, a numba run resumes with the scatter kernel and a
    state-map change, and gives the counts of an uninterrupted run."""
    args = [*TINY, "exploration.n_saccades=30000", "exploration.chunk_size=500", "run.checkpoint_every=1"]
    run_dir = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "sensorimotor_jax", *args, "run.counts_backend=numba",
                             f"hydra.run.dir={run_dir}"], cwd=tmp_path, env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while not (run_dir / "checkpoint.npz").exists():
        assert proc.poll() is None and time.time() < deadline, proc.communicate()[1][-3000:]
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (run_dir / "results.json").exists()
    resumed = subprocess.run([sys.executable, "-m", "sensorimotor_jax", *args, "run.counts_backend=scatter",
                              "run.state_map=false", f"hydra.run.dir={run_dir}"], cwd=tmp_path, env=_env(),
                             capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    log = (run_dir / "run.log").read_text()
    assert "resuming from" in log and "ended without finishing" in log
    whole = subprocess.run([sys.executable, "-m", "sensorimotor_jax", *args, f"hydra.run.dir={tmp_path / 'whole'}"],
                           cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=600)
    assert whole.returncode == 0, whole.stderr[-3000:]
    a, b = load_model(run_dir / "model.npz"), load_model(tmp_path / "whole" / "model.npz")
    np.testing.assert_array_equal(a.counts, b.counts)
    np.testing.assert_array_equal(a.mutual_information, b.mutual_information)
