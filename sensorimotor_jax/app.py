"""The Hydra app: ``python -m sensorimotor_jax [overrides]``.

A thin layer over :func:`sensorimotor_jax.pipeline.run`: it builds the config, resumes
from a checkpoint in the run dir if there is one, runs, and writes ``results.json``,
``model.npz``, ``fig3.png`` and ``fig4.png`` (the log is written by Hydra).
"""

from __future__ import annotations

import concurrent.futures
import importlib
import json
import logging
import platform
import sys
import threading
import time
from pathlib import Path

import hydra
import jax
from hydra.core.hydra_config import HydraConfig
from hydra.errors import InstantiationException
from hydra.types import RunMode
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from sensorimotor_jax import program_cache
from sensorimotor_jax.checkpoint import CHECKPOINT_NAME, CheckpointMismatch, CheckpointWriter, load_checkpoint
from sensorimotor_jax.model_file import Model, ModelFileError, save_model
from sensorimotor_jax.pipeline import ExperimentConfig, RunResult, check_config, run

log = logging.getLogger(__name__)

CONFIG_DIR = str(Path(__file__).resolve().parent.parent / "conf")


def _area_scaled(n: int, size: int, reference: int = 256) -> int:
    """``n`` items per ``reference``^2 pixels, scaled to a ``size``^2 image (for configs)."""
    return max(1, round(int(n) * (int(size) / int(reference)) ** 2))


OmegaConf.register_new_resolver("area_scaled", _area_scaled, replace=True)
# Keys that steer how a run is executed, not what it computes; a checkpoint written
# under other values of these still resumes.
RUN_CONTROL_KEYS = ("exploration.checkpoint_every", "output", "exploration.progress_bar", "compilation_cache",
                    "distributed", "exploration.state_map", "program_cache")


def _instantiate(node):
    """``hydra.utils.instantiate``, re-raising a target's ValueError as itself (one clear line)."""
    try:
        return instantiate(node)
    except InstantiationException as e:
        cause = e.__cause__
        if isinstance(cause, ValueError):
            raise ValueError(str(cause)) from None
        raise


def _auto_bool(value, name: str) -> bool | None:
    """``auto`` -> None, booleans as they are; anything else is a ValueError naming ``name``."""
    if value == "auto" or value is None:
        return None
    if isinstance(value, bool):
        return value
    raise ValueError(f"{name} must be auto, true or false; got {value!r}.")


def experiment_config(cfg: DictConfig) -> ExperimentConfig:
    """Build the library's :class:`ExperimentConfig` from the Hydra config."""
    return ExperimentConfig(
        layout=_instantiate(cfg.retina),
        environment=_instantiate(cfg.env.generator),
        saccades=str(cfg.saccades),
        n_environments=int(cfg.exploration.n_environments),
        n_saccades=int(cfg.exploration.n_saccades),
        chunk_size=int(cfg.exploration.chunk_size),
        state_map=_auto_bool(cfg.exploration.state_map, "exploration.state_map"),
        kmeans_samples=int(cfg.kmeans.n_samples),
        kmeans_max_iter=int(cfg.kmeans.max_iter),
        kmeans_tol=float(cfg.kmeans.tol),
        search_trials=int(cfg.search.n_trials),
        counts_backend=str(cfg.counts.backend),
        devices=int(cfg.devices),
    )


def computed_config(cfg: DictConfig) -> dict:
    """The part of the config that determines the results (for checkpoint fingerprints)."""
    c = OmegaConf.to_container(cfg, resolve=True)
    for dotted in RUN_CONTROL_KEYS:
        *parents, leaf = dotted.split(".")
        node = c
        for p in parents:
            node = node.get(p, {})
        node.pop(leaf, None)
    return c


def save_results(
    result: RunResult, cfg: DictConfig, out_dir: Path, *, figures: bool = True, t_start: float | None = None
) -> dict:
    """Write model.npz, the figures and results.json into ``out_dir``; return the JSON dict.

    ``t_start`` (a ``time.perf_counter()`` value) adds ``timings["total"]``, up to the JSON.
    """
    model = Model(result.config.layout, result.saccades, result.sensor, result.prototypes, result.counts,
                  result.mutual_information)
    # The model file is written (and fsynced) on a thread while the figures are drawn.
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        saved = pool.submit(save_model, out_dir / "model.npz", model)
        timings = dict(result.timings)
        if figures:
            from sensorimotor_jax import plots

            t0 = time.perf_counter()
            plots.plot_fig3(result, out_dir / "fig3.png", title=f"{cfg.env.name} environment")
            plots.plot_fig4(result, out_dir / "fig4.png")
            timings["figures"] = time.perf_counter() - t0
        saved.result()
    payload = {
        "metrics": result.metrics,
        "timings": timings,
        "env": str(cfg.env.name),
        "seed": int(cfg.seed),
        "config": OmegaConf.to_container(cfg, resolve=True),
        "system": {
            "jax": jax.__version__,
            "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()],
            "python": platform.python_version(),
            "counts_backend": result.config.counts_backend,
        },
    }
    if t_start is not None:
        timings["total"] = time.perf_counter() - t_start
    (out_dir / "results.json").write_text(json.dumps(payload, indent=2))
    return payload


def run_from_config(cfg: DictConfig, out_dir: Path) -> dict:
    """Run one experiment described by ``cfg`` and write its outputs into ``out_dir``.

    Resumes from ``out_dir/checkpoint.npz`` when it exists and was written by the same
    configuration. Returns the results.json payload.
    """
    t_start = time.perf_counter()
    if cfg.output.figures:  # import matplotlib while the run computes, not after it
        threading.Thread(target=importlib.import_module, args=("sensorimotor_jax.plots",), daemon=True).start()
    config = experiment_config(cfg)
    check_config(config)
    out_dir.mkdir(parents=True, exist_ok=True)
    fingerprint_cfg = computed_config(cfg)
    every = int(cfg.exploration.checkpoint_every)
    restored = load_checkpoint(out_dir, fingerprint_cfg, backend=config.counts_backend)
    resume, prototypes = restored if restored is not None else (None, None)
    writer = CheckpointWriter(out_dir, fingerprint_cfg)
    with writer:
        result = run(config, jax.random.key(int(cfg.seed)), resume=resume, prototypes=prototypes,
                     on_progress=(lambda p, _done, protos: writer.save(p, protos)) if every >= 0 else None,
                     progress_every=every if every > 0 else None,
                     progress_bar=cfg.exploration.progress_bar)
    payload = save_results(result, cfg, out_dir, figures=bool(cfg.output.figures), t_start=t_start)
    (out_dir / CHECKPOINT_NAME).unlink(missing_ok=True)  # the model file now holds the counts
    log.info("wrote %s", out_dir)
    return payload


def enable_compilation_cache(path: str | None) -> None:
    """Keep compiled XLA programs on disk so later runs skip compilation (None: off)."""
    if path:
        jax.config.update("jax_compilation_cache_dir", str(Path(path).expanduser()))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def enable_caches(cfg: DictConfig) -> None:
    """Turn on the XLA compilation cache and the traced-program cache the config names."""
    enable_compilation_cache(cfg.compilation_cache)
    program_cache.enable(cfg.get("program_cache"))


_single_run_done = False


def finished_single_run() -> bool:
    """Whether :func:`main` ran here, as a single (not multirun) job, and returned."""
    return _single_run_done


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="config")
def main(cfg: DictConfig) -> float:
    """Hydra entry point; returns ``structure_recovery`` (for sweepers)."""
    global _single_run_done
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    single = HydraConfig.get().mode == RunMode.RUN
    enable_caches(cfg)
    if cfg.distributed:  # one process per host; SLURM/MPI environments are detected by JAX
        jax.distributed.initialize()
    try:
        payload = run_from_config(cfg, out_dir)
    except (ValueError, CheckpointMismatch, ModelFileError) as e:
        log.error("%s", e)
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    m = payload["metrics"]
    log.info("structure_recovery=%.4f search_success_rate=%.4f uncoupled_mi_mean=%.4f",
             m["structure_recovery"], m["search_success_rate"], m["uncoupled_mi_mean"])
    _single_run_done = single
    return float(m["structure_recovery"])
