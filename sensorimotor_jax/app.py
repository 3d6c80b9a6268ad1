"""The Hydra app: ``python -m sensorimotor_jax [overrides]``.

A thin layer over :func:`sensorimotor_jax.pipeline.run`: it builds the config, resumes
from a checkpoint in the run dir if there is one, runs, and writes ``results.json``,
``model.npz`` and the figures ``fig3.png``, ``fig4.png``, ``fig_features.png`` and
``fig_maps.png`` (the log is written by Hydra).

With ``run.distributed.enabled=true`` several processes (one per host or GPU) run the
same experiment together: each joins the others before anything touches a device, the
exploration's mesh spans all their devices, and every process computes the same
metrics. Only process 0 (the writer) locks the run dir and writes into it; the others
write nothing but their log, ``process_<i>.log`` (Hydra's ``.hydra/`` records are
written by every process, with the same content up to their own overrides).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import hashlib
import importlib
import inspect
import json
import logging
import logging.handlers
import math
import os
import platform
import re
import shutil
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path
from typing import NoReturn

import hydra
import jax
import numpy as np
from hydra.core.hydra_config import HydraConfig
from hydra.errors import InstantiationException
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import MissingMandatoryValue

from sensorimotor_jax import distributed, figure_worker, program_cache
from sensorimotor_jax.aggregate import ERROR_NAME, SWEEP_START_NAME  # what a failed job and a sweep leave
from sensorimotor_jax.checkpoint import CHECKPOINT_NAME, IMAGES_KEY, CheckpointWriter, load_checkpoint
from sensorimotor_jax.figure_worker import FigureWorker, draw, figure_data
from sensorimotor_jax.model_file import Model, atomic_write_json, leftover_temporaries, save_model
from sensorimotor_jax.pipeline import (
    ExperimentConfig,
    RunOptions,
    RunResult,
    check_run,
    check_views,
    explored_environments,
    run,
    warmup,
)
from sensorimotor_jax.run_dir import RunDirLock
from sensorimotor_jax.streaming import count_table

log = logging.getLogger(__name__)

CONFIG_DIR = str(Path(__file__).resolve().parent.parent / "conf")


# The library names its own parameters; a message of the library's says, for a user of the app,
# the config key that sets each. Longest first, so that no name is taken for the start of another.
HYDRA_KEYS = {
    "ExperimentConfig.layout": "retina",
    "ExperimentConfig.environment": "env.generator",
    "ExperimentConfig.saccades": "saccades",
    "ExperimentConfig.n_environments": "exploration.n_environments",
    "ExperimentConfig.n_saccades": "exploration.n_saccades",
    "ExperimentConfig.chunk_size": "exploration.chunk_size",
    "ExperimentConfig.n_fixations": "exploration.n_fixations",
    "ExperimentConfig.kmeans_samples": "kmeans.n_samples",
    "ExperimentConfig.kmeans_max_iter": "kmeans.max_iter",
    "ExperimentConfig.kmeans_tol": "kmeans.tol",
    "ExperimentConfig.search_trials": "search.n_trials",
    "ExperimentConfig.search_max_saccades": "search.max_saccades",
    "RetinaLayout.": "retina.",
    "RunOptions.state_map=None or False": "run.state_map=auto or false",
    "RunOptions.state_map must be None, True or False": "run.state_map must be auto, true or false",
    "RunOptions.stage_peaks must be True or False": "run.stage_peaks must be true or false",
    "RunOptions.work_dir": "the run dir",
    "RunOptions.": "run.",
    "the environment's ": "env.generator.",
    "initialize.enabled is true": "run.distributed.enabled=true",
    "initialize.process_id = 0": "run.distributed.process_id=0",
    "must be an integer or None": "must be an integer or null",
    "initialize.": "run.distributed.",
    "None takes them all": "null takes them all",
    "another run dir": "another hydra.run.dir",
}
_HYDRA_KEY = re.compile("|".join(re.escape(k) for k in sorted(HYDRA_KEYS, key=len, reverse=True)))


def hydra_message(message: str) -> str:
    """``message`` (from the library) with each of its parameter names as the config key
    that sets it (:data:`HYDRA_KEYS`), e.g. ``ExperimentConfig.n_saccades`` as ``exploration.n_saccades``."""
    return _HYDRA_KEY.sub(lambda m: HYDRA_KEYS[m.group(0)], message)


def _area_scaled(n: int, size: int, reference: int = 256) -> int:
    """``n`` items per ``reference``^2 pixels, scaled to a ``size``^2 image (for configs)."""
    return max(1, round(n * (size / reference) ** 2))  # not int(): a bad size is refused by the generator


OmegaConf.register_new_resolver("area_scaled", _area_scaled, replace=True)


def _instantiate(node):
    """``hydra.utils.instantiate``, re-raising a target's ValueError, or its ImportError (a missing
    optional dependency, e.g. scikit-image for env=natural), as a ValueError (one clear line)."""
    try:
        return instantiate(node)
    except MissingMandatoryValue as e:
        raise ValueError(f"{e.full_key} must be set (it is ???).") from None
    except InstantiationException as e:
        cause = e.__cause__
        if isinstance(cause, ValueError | ImportError):
            raise ValueError(hydra_message(str(cause))) from None
        raise


def _check_generator(cfg: DictConfig) -> None:
    """Refuse an ``env.generator`` key that its ``_target_`` takes no argument for (a ValueError naming both).

    The pipeline calls a ``_partial_`` generator as ``generator(key)``, so ``key`` is no key either.
    """
    try:
        node = OmegaConf.select(cfg, "science.environment")
    except Exception:  # instantiate names the interpolation that fails
        return
    if not isinstance(node, DictConfig) or not isinstance(node.get("_target_"), str) or "_args_" in node:
        return
    try:
        target = hydra.utils.get_object(node._target_)
        parameters = list(inspect.signature(target).parameters.values())
    except Exception:  # instantiate says what is wrong with the target
        return
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
        return
    keyword = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    named = [p for p in parameters if p.kind in keyword]
    if node.get("_partial_") is True and parameters and parameters[0].kind is not inspect.Parameter.KEYWORD_ONLY:
        named = [p for p in named if p is not parameters[0]]  # the PRNG key the pipeline passes
    names = [p.name for p in named]
    unknown = [str(k) for k in node if not (str(k).startswith("_") and str(k).endswith("_")) and k not in names]
    if unknown:
        env = OmegaConf.select(cfg, "env.name", default=None)
        which = f"the generator of the {env} environment" if env is not None else "the generator"
        raise ValueError(f"env.generator.{unknown[0]}: {which} ({node._target_}) takes no {unknown[0]!r}; its "
                         f"keys are {', '.join(names) or 'none'}.")


def _auto_bool(value, name: str) -> bool | None:
    """``auto`` -> None, booleans as they are; anything else is a ValueError naming ``name``."""
    if value == "auto" or value is None:
        return None
    if isinstance(value, bool):
        return value
    raise ValueError(f"{name} must be auto, true or false; got {value!r}.")


def _value(cfg: DictConfig, key: str):
    try:
        return OmegaConf.select(cfg, key, throw_on_missing=True)
    except Exception as e:  # an interpolation or a missing value
        raise ValueError(f"{key}: {e}") from None


def _int(cfg: DictConfig, key: str, lo: int | None = None, hi: int | None = None) -> int:
    """The integer at ``key``; 1e5 (an integral float) is accepted, 2.5, "abc" and true are not."""
    value = _value(cfg, key)
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if not isinstance(value, int) or isinstance(value, bool):
        raise ValueError(f"{key} must be an integer; got {value!r}.")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        bound = f"between {lo} and {hi}" if lo is not None and hi is not None else \
            f">= {lo}" if lo is not None else f"<= {hi}"
        raise ValueError(f"{key} must be {bound}; got {value}.")
    return value


def run_seed(cfg: DictConfig) -> int:
    """The ``seed`` key, checked: an integer that ``jax.random.key`` takes (int64)."""
    return _int(cfg, "seed", -(2**63), 2**63 - 1)


def _check_env_keys_set(cfg: DictConfig) -> None:
    """Refuse an ``env`` key left ``???`` (e.g. env=folder's ``path``): a ValueError saying how to set it."""
    env = OmegaConf.select(cfg, "env", default=None)
    if not isinstance(env, DictConfig):
        return
    for k in env:
        if OmegaConf.is_missing(env, k):
            name = OmegaConf.select(cfg, "env.name", default=None)
            value = "DIR" if str(k).endswith("path") else "VALUE"
            raise ValueError(f"env={name} needs env.{k}={value}, e.g. python -m sensorimotor_jax env={name} "
                             f"env.{k}={value}.")


def experiment_config(cfg: DictConfig) -> ExperimentConfig:
    """The library's :class:`ExperimentConfig`, instantiated from the config's ``science`` node
    (checked by :func:`~sensorimotor_jax.pipeline.check_run`, in :func:`run_from_config`).

    Raises:
      ValueError: naming the key, for an ``env`` key that must be given (env=folder's
        ``env.path``), a generator key its function does not take, or a value its target refuses.
    """
    _check_env_keys_set(cfg)
    _check_generator(cfg)
    return _instantiate(cfg.science)


def run_options(cfg: DictConfig) -> RunOptions:
    """The library's :class:`RunOptions`, instantiated from the config's ``options`` node.

    With several processes, ``run.devices`` must be 0 (every device of every process), 1
    (each process computes alone) or the number of devices of all of them: a mesh of the
    first few devices would leave some processes out.
    """
    options = _instantiate(cfg.options)
    if distributed.process_count() > 1 and options.devices not in (0, 1, jax.device_count()):
        raise ValueError(
            f"run.devices = {options.devices}, but with {distributed.process_count()} processes the mesh must span "
            f"all {jax.device_count()} devices: use run.devices=0 (or 1, every process computing alone)."
        )
    return options


DISTRIBUTED_KEYS = ("enabled", "coordinator_address", "num_processes", "process_id", "initialization_timeout")


def distributed_settings(cfg: DictConfig) -> tuple[bool, str | None, int | None, int | None, int]:
    """``(enabled, coordinator_address, num_processes, process_id, initialization_timeout)``
    from ``run.distributed``, checked (also when not enabled: a bad value is a mistake either way).

    Raises:
      ValueError: naming the key: the old boolean form, an unknown key, a non-boolean
        ``enabled``, a timeout out of range, or settings that cannot form a cluster
        (:func:`sensorimotor_jax.distributed.check_settings`).
    """
    node = _value(cfg, "run.distributed")
    if not isinstance(node, DictConfig):
        raise ValueError(f"run.distributed must be a node; got {node!r}. Use run.distributed.enabled=true (with "
                         f"run.distributed.coordinator_address, num_processes and process_id, or none of them "
                         f"to detect the cluster).")
    unknown = sorted(set(node) - set(DISTRIBUTED_KEYS))
    if unknown:
        raise ValueError(f"run.distributed.{unknown[0]} is not a setting; the settings are {DISTRIBUTED_KEYS}.")
    enabled = _bool(cfg, "run.distributed.enabled")
    address = _value(cfg, "run.distributed.coordinator_address")
    n, pid = (None if _value(cfg, f"run.distributed.{k}") is None else _int(cfg, f"run.distributed.{k}")
              for k in ("num_processes", "process_id"))
    timeout = _int(cfg, "run.distributed.initialization_timeout", 1, distributed.MAX_INITIALIZATION_TIMEOUT)
    try:
        distributed.check_settings(address, n, pid)
    except ValueError as e:
        raise ValueError(hydra_message(str(e))) from None
    return enabled, address, n, pid, timeout


def science_fingerprint(cfg: DictConfig) -> dict:
    """What determines a run's results (the checkpoint fingerprint): the ``science`` node and the seed."""
    return {"science": OmegaConf.to_container(cfg.science, resolve=True), "seed": run_seed(cfg)}


def world_record(result: RunResult, cfg: DictConfig) -> dict:
    """results.json's ``world``: its name, the folders its generator reads, ``env.generator.path``
    and ``env.generator.search_path`` (absolute; None where it reads none: an ``env.path`` that a
    squares sweep job carries is not its world's), ``n_images`` (the world's images; None for a generator) and
    ``images`` (the names of the environments explored, e.g. file names)."""
    def path(key):
        return _config_path(cfg, key)

    n = getattr(result.config.environment, "n", None)
    return {"name": str(cfg.env.name), "path": path("env.generator.path"),
            "search_path": path("env.generator.search_path"),
            "n_images": None if n is None else int(n), "images": [str(name) for name in result.envs.names]}


def _config_path(cfg: DictConfig, key: str) -> str | None:
    value = OmegaConf.select(cfg, key, default=None)
    return None if value is None else os.path.abspath(os.path.expanduser(str(value)))


def figure_title(cfg: DictConfig) -> str:
    """fig3.png's title: the environment, and the folder its generator reads if any."""
    where = _config_path(cfg, "env.generator.path")
    return f"{cfg.env.name} environment" + (f" ({where})" if where is not None else "")


FIGURES = ("fig3", "fig4", "fig_features", "fig_maps")  # the app's figures, each <name>.png
MAX_FIGURE_PROCESSES = 8  # run.figure_processes: the figures are 4


def figure_processes(cfg: DictConfig) -> int | None:
    """``run.figure_processes``: None for ``auto``, else an integer in [0, MAX_FIGURE_PROCESSES]."""
    value = _value(cfg, "run.figure_processes")
    if value == "auto":
        return None
    if isinstance(value, str):
        raise ValueError(f"run.figure_processes must be auto or an integer between 0 and {MAX_FIGURE_PROCESSES}; "
                         f"got {value!r}.")
    return _int(cfg, "run.figure_processes", 0, MAX_FIGURE_PROCESSES)


# Flags after which Hydra runs no single job here (a sweep, a config print, help).
NOT_A_SINGLE_RUN = frozenset({"-m", "--multirun", "-c", "--cfg", "-h", "--help", "--hydra-help", "-i", "--info",
                              "-sc", "--shell-completion", "hydra.mode=MULTIRUN"})


def is_single_run(argv: list[str]) -> bool:
    """Whether ``python -m sensorimotor_jax`` with the command line ``argv`` (without the program)
    runs one job in this process."""
    return not NOT_A_SINGLE_RUN.intersection(a.split("=", 1)[0] if a.startswith("-") else a for a in argv)


def forks_figure_process(argv: list[str]) -> bool:
    """Whether ``python -m sensorimotor_jax`` with the command line ``argv`` forks its figure
    process first thing: a single run in this process, with figures."""
    return is_single_run(argv) and "run.figures=false" not in argv


def import_ahead() -> threading.Thread:
    """Start importing, on a thread, what a run would otherwise import on its main thread at its
    first JAX program read from the program cache: ``scipy.linalg`` (about 0.2 s), which JAX's
    CPU LAPACK set-up imports. Returns the thread (not a daemon: see :func:`_fail`)."""
    thread = threading.Thread(target=importlib.import_module, args=("scipy.linalg",), name="import-ahead")
    thread.start()
    return thread


def figure_jobs(result: RunResult, cfg: DictConfig, out_dir: Path, *, portable: bool) -> list[tuple[str, tuple, bool]]:
    """The app's figures of ``result`` as ``(name, job, portable)``, Fig. 3 (the largest) first;
    ``job`` is a :func:`~sensorimotor_jax.figure_worker.draw` job. With ``portable``, a job that
    another process can draw reads NumPy copies (:func:`figure_data`) instead of ``result``; a
    streamed run's Figs. 3 and 4, which read its counts store, are never portable."""
    def job(module, function, name, data, **kwargs):
        return module, function, (data, out_dir / f"{name}.png"), kwargs

    tables = portable and count_table(result.counts).in_memory
    if tables:  # int32 while the counts fit: half the bytes to pickle and send
        counts = np.asarray(result.counts)
        counts = counts.astype(np.int32) if counts.max(initial=0) <= np.iinfo(np.int32).max else counts
    data = figure_data(result.config, saccades=result.saccades, sensor=result.sensor, prototypes=result.prototypes,
                       counts=counts, mutual_information=result.mutual_information) if tables else result
    jobs = [("fig3", job("sensorimotor_jax.plots", "plot_fig3", "fig3", data, title=figure_title(cfg)), tables),
            ("fig4", job("sensorimotor_jax.plots", "plot_fig4", "fig4", data), tables)]
    if result.grounding is not None:
        maps = figure_data(result.config, grounding={k: result.grounding[k] for k in ("structure_map",
                                                                                        "continuity_map")})
        jobs += [("fig_features", job("sensorimotor_jax.feature_plots", "plot_feature_matches", "fig_features",
                                      result.grounding["feature_matches"]), portable),
                 ("fig_maps", job("sensorimotor_jax.plots", "plot_visual_field_maps", "fig_maps",
                                  maps if portable else result), portable)]
    return jobs


def save_results(
    result: RunResult, cfg: DictConfig, out_dir: Path, *, figures: bool = True, t_start: float | None = None,
    write: bool = True, worker: FigureWorker | None = None,
) -> dict:
    """Write model.npz, the figures and results.json into ``out_dir``; return the JSON dict.

    ``t_start`` (a ``time.perf_counter()`` value) adds ``timings["total"]``, up to the JSON.
    ``write=False`` (a process other than the writer) only builds the dict. ``worker``: a
    :class:`FigureWorker` whose processes draw the figures beside this one, which draws those
    they have not taken (:meth:`FigureWorker.wait`); ``timings["figures"]`` is the figures'
    wall time, ``timings["figures_worker"]`` the seconds the worker drew.
    """
    world = world_record(result, cfg)
    model = Model(result.config.layout, result.saccades, result.sensor, result.prototypes, result.counts,
                  result.mutual_information)
    # The model file is written (and fsynced) on a thread while the figures are drawn.
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        saved = pool.submit(save_model, out_dir / "model.npz", model) if write else None
        timings = dict(result.timings)
        if figures and write:
            from sensorimotor_jax.pipeline import reset_peak_rss

            exact = result.stage_peak_rss_mib is not None and reset_peak_rss()  # the figures' own peak
            t0 = time.perf_counter()
            jobs = figure_jobs(result, cfg, out_dir, portable=worker is not None)
            for _name, job, portable in jobs:
                if portable:
                    worker.submit([job])
            for _name, job, portable in jobs:
                if not portable:
                    draw([job])
            if worker is not None:
                worker.wait()  # drawing here what the worker has not taken
                timings["figures_worker"] = sum(worker.times.values())
            timings["figures"] = time.perf_counter() - t0
        if saved is not None:
            saved.result()
    peaks = dict(result.peak_rss_mib or {})
    stage_peaks = None if result.stage_peak_rss_mib is None else dict(result.stage_peak_rss_mib)
    if figures and write:
        from sensorimotor_jax.pipeline import peak_rss_mib, peak_rss_since_reset_mib

        own = 0.0 if worker is None else worker.peak_rss_mib  # the worker process's peak
        if stage_peaks is not None:
            stage_peaks["figures"] = max(peak_rss_since_reset_mib() if exact else peak_rss_mib(), own)
        peaks["figures"] = max(peak_rss_mib(), own)  # read after: never below the figures' own
    payload = {
        "metrics": result.metrics,
        "coupling_graph": result.coupling_graph,
        "feature_match_per_layer_pair": None if result.grounding is None
        else result.grounding["feature_matches"].summary["per_layer_pair"],
        "timings": timings,
        "peak_rss_mib": peaks,
        **({} if stage_peaks is None else {"stage_peak_rss_mib": stage_peaks}),
        "env": str(cfg.env.name),
        "world": world,
        "seed": int(cfg.seed),
        "config": OmegaConf.to_container(cfg, resolve=True),
        "system": {
            "jax": jax.__version__,
            "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()],
            "processes": jax.process_count(),
            "python": platform.python_version(),
            "counts_backend": result.options.counts_backend,
        },
    }
    if t_start is not None:
        timings["total"] = time.perf_counter() - t_start
    if write:
        atomic_write_json(out_dir / "results.json", payload)  # streamed: the whole text was 0.85 GB at 21x21
    return payload


def run_from_config(cfg: DictConfig, out_dir: Path) -> dict:
    """Run one experiment described by ``cfg`` and write its outputs into ``out_dir``.

    Resumes from ``out_dir/checkpoint.npz`` when it exists and was written by a run with
    the same science (any ``run`` options). Returns the results.json payload.

    Under ``jax.distributed`` every process calls this with the same config: they all
    compute (and return) the same payload, but only process 0 writes files; every process
    reads the checkpoint, and they check that they resume from the same one.

    Raises:
      ValueError: for a run that cannot run, its message naming the config keys (:func:`hydra_message`).
    """
    try:
        return _run_from_config(cfg, out_dir)
    except ValueError as e:  # the library's, in the config's keys
        if len(e.args) == 1 and isinstance(e.args[0], str):
            e.args = (hydra_message(e.args[0]),)
        raise


def _run_from_config(cfg: DictConfig, out_dir: Path) -> dict:
    t_start = time.perf_counter()
    config, options, seed = experiment_config(cfg), run_options(cfg), run_seed(cfg)
    # A streamed run's spool and counts store: the run dir's, or a private one off process 0
    # (deleted however the run ends: nothing resumes from it).
    if distributed.is_writer():
        return _run_in(cfg, out_dir, t_start, config, dataclasses.replace(options, work_dir=str(out_dir)), seed)
    private = Path(tempfile.mkdtemp(prefix="sensorimotor_jax-"))
    try:
        return _run_in(cfg, out_dir, t_start, config, dataclasses.replace(options, work_dir=str(private)), seed)
    finally:
        shutil.rmtree(private, ignore_errors=True)


def _run_in(cfg: DictConfig, out_dir: Path, t_start: float, config: ExperimentConfig, options: RunOptions,
            seed: int) -> dict:
    """:func:`run_from_config` with its work dir chosen."""
    checked = check_run(config, options)  # once: run() is given the proof
    every = _int(cfg, "run.checkpoint_every", lo=-1)
    figures = _bool(cfg, "run.figures")
    drawers = figure_processes(cfg)
    progress_bar = _auto_bool(_value(cfg, "run.progress_bar"), "run.progress_bar")
    write = distributed.is_writer()
    out_dir.mkdir(parents=True, exist_ok=True)
    # The images too: the same science may explore other images (a generator's files or code changed).
    images = explored_environments(config, jax.random.key(seed))
    check_views(config, images)  # before the warm-up: a refused run does not wait for its compiles
    fingerprint = {**science_fingerprint(cfg), IMAGES_KEY: images.digest()}
    if write:
        _remove_temporary_files(out_dir)
    restored = load_checkpoint(out_dir, fingerprint, layout=config.layout,
                               n_motors=config.n_motors,
                               n_environments=config.n_environments, n_saccades=config.n_saccades,
                               chunk_size=config.chunk_size)
    resume, prototypes = restored if restored is not None else (None, None)
    distributed.same_on_every_process(
        _resume_digest(resume, prototypes), f"the processes found different checkpoints in {out_dir}: every process "
        f"must see the same run dir (a shared filesystem)")
    # auto: the process forked by the entry point (python -m sensorimotor_jax) if there is one, else
    # none; the spawned ones start now, to import matplotlib while the run computes. This process
    # imports it on a thread meanwhile (not a daemon: see _fail): it draws what no worker has taken.
    early = figure_worker.take_early()
    if early is not None and not (figures and write and drawers is None):
        early.close(kill=True)
        early = None
    if figures and write:
        threading.Thread(target=importlib.import_module, args=("sensorimotor_jax.plots",), name="import-plots").start()
    if early is not None:
        drawing = early
    elif figures and write and drawers:
        drawing = FigureWorker(drawers)
    else:
        drawing = contextlib.nullcontext()
    with drawing as worker:
        warm = warmup(config, options, fit_prototypes=prototypes is None)
        writer = CheckpointWriter(out_dir, fingerprint, config.layout.rf_n_states)
        # Every process flushes its counts at the same chunks (progress_every): the collectives must match.
        saving = every >= 0 and write
        with writer:
            result = run(config, jax.random.key(seed), options=options, resume=resume, prototypes=prototypes,
                         on_progress=(lambda p, _done, protos: writer.save(p, protos)) if saving else None,
                         progress_every=every if every > 0 else None, progress_bar=progress_bar if write else False,
                         warm=warm, checked=checked)
        del images  # alive until here: the run explored these (Generated.environments paints them once)
        payload = save_results(result, cfg, out_dir, figures=figures, t_start=t_start, write=write, worker=worker)
    del result  # its counts' lock on the work dir goes with it
    if write:
        (out_dir / CHECKPOINT_NAME).unlink(missing_ok=True)  # the model file now holds the counts
        log.info("wrote %s", out_dir)
    return payload


def _resume_digest(resume, prototypes) -> np.ndarray:
    """(4,) int32 digest of what a run resumes from (zeros for a fresh start), to compare across processes."""
    if resume is None:
        return np.zeros(4, np.int32)
    h = hashlib.sha256(repr((resume.env, resume.chunk, resume.n_uniform, resume.n_views)).encode())
    h.update(np.ascontiguousarray(resume.counts, np.int64).tobytes())  # the checkpoint's totals
    for p in prototypes:
        h.update(np.ascontiguousarray(p, np.float32).tobytes())
    return np.frombuffer(h.digest()[:16], np.int32).copy()


def _remove_temporary_files(out_dir: Path) -> None:
    """Delete what a killed writer left; the run dir is locked, so no writer is alive."""
    for tmp in leftover_temporaries(out_dir):
        log.info("removing %s, left by a killed run", tmp.name)
        tmp.unlink(missing_ok=True)


def _bool(cfg: DictConfig, key: str) -> bool:
    value = _value(cfg, key)
    if not isinstance(value, bool):
        raise ValueError(f"{key} must be true or false; got {value!r}.")
    return value


def enable_compilation_cache(path: str | None) -> None:
    """Keep compiled XLA programs on disk so later runs skip compilation (None: off)."""
    if path:
        jax.config.update("jax_compilation_cache_dir", str(Path(path).expanduser()))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def enable_caches(cfg: DictConfig) -> None:
    """Turn on the XLA compilation cache and the traced-program cache the config names."""
    enable_compilation_cache(_value(cfg, "run.compilation_cache"))
    program_cache.enable(_value(cfg, "run.program_cache"))


_single_run_done = False
_LOCKS: dict[str, RunDirLock] = {}


def finished_single_run() -> bool:
    """Whether :func:`main` ran here, as a single (not multirun) job, and returned."""
    return _single_run_done


def _lock(out_dir: str | os.PathLike) -> RunDirLock:
    """This process's lock on ``out_dir`` (taken on first use)."""
    path = os.path.abspath(out_dir)
    if path not in _LOCKS:
        _LOCKS[path] = RunDirLock(path)
    return _LOCKS[path].acquire()


def error_message(e: BaseException, run_dir: str | os.PathLike | None = None) -> str | None:
    """The one-line ``error:`` message for a failure a user can fix, or None for a bug.

    An ``OSError`` names its file; one outside ``run_dir`` (a temporary directory) says
    where the space is missing instead of suggesting another run dir.
    """
    if isinstance(e, ValueError):
        return hydra_message(str(e))
    if isinstance(e, OSError):
        where = f" ({e.filename})" if e.filename else ""
        outside = e.filename and run_dir is not None and not _inside(e.filename, run_dir)
        if outside and _inside(e.filename, tempfile.gettempdir()):
            return f"could not write or read {e.filename}, in the temporary directory {tempfile.gettempdir()}: " \
                   f"{e.strerror or e}. Free some space there, or set TMPDIR to a directory with room."
        if outside:
            return f"could not write or read {e.filename}: {e.strerror or e}. Free some space in " \
                   f"{Path(e.filename).parent} or fix its permissions."
        return f"could not write or read the run's files{where}: {e.strerror or e}. Free some space or fix the " \
               f"permissions, or use another hydra.run.dir; a checkpoint already written is resumed."
    if isinstance(e, MemoryError) or "RESOURCE_EXHAUSTED" in str(e):
        return f"out of memory ({str(e).splitlines()[0][:200] if str(e) else 'MemoryError'}): lower " \
               f"exploration.chunk_size, kmeans.n_samples or search.n_trials."
    return None


def _inside(path, directory) -> bool:
    try:
        return Path(os.path.abspath(path)).is_relative_to(os.path.abspath(directory))
    except (TypeError, ValueError):
        return False


def _fail(message: str) -> NoReturn:
    """Print one ``error:`` line and exit with status 2.

    Background threads are not daemons, so the interpreter waits for them before it
    finalises: exiting while a daemon thread is inside C code (an import, an XLA
    compile) could abort the process.
    """
    log.error("%s", message)
    print(f"error: {message}", file=sys.stderr, flush=True)
    sys.exit(2)


def _log_traceback_to_files_only(msg: str, *args) -> None:
    """``log.error(msg, *args)``, with the exception being handled on the root logger's file
    handlers (the job's log) and without it on the others (the console)."""
    if not log.isEnabledFor(logging.ERROR):
        return
    full = log.makeRecord(log.name, logging.ERROR, __file__, 0, msg, args, sys.exc_info())
    short = log.makeRecord(log.name, logging.ERROR, __file__, 0, msg, args, None)
    for handler in logging.getLogger().handlers:
        if full.levelno >= handler.level:
            handler.handle(full if isinstance(handler, logging.FileHandler) else short)


def _record_failure(out_dir: Path, message: str, detail: str) -> None:
    """Write ``error.json`` into a failed multirun job's dir (best effort)."""
    try:
        overrides = list(HydraConfig.get().overrides.task)
    except Exception:
        overrides = []
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / ERROR_NAME).write_text(json.dumps({"error": message, "overrides": overrides, "detail": detail},
                                                     indent=2))
    except OSError as e:
        log.error("could not record the failure in %s: %s", out_dir, e)


class RunGuard(Callback):
    """Hydra callback: locks a single run's dir before Hydra writes into it, and ends a
    multirun with an ``error:`` line and status 2 when some of its jobs failed."""

    def on_run_start(self, config: DictConfig, **kwargs) -> None:
        try:
            HydraConfig.instance().set_config(config)
            out_dir = str(OmegaConf.select(config, "hydra.run.dir"))
            several = OmegaConf.select(config, "run.distributed.enabled") is True
        except Exception:  # an unusual run dir: main() takes the lock instead
            return
        if several:  # which process writes is known once they have joined: main() locks on process 0
            return
        try:
            _lock(out_dir)
        except (ValueError, OSError) as e:
            _fail(error_message(e))

    def on_multirun_end(self, config: DictConfig, **kwargs) -> None:
        try:
            sweep = Path(str(OmegaConf.select(config, "hydra.sweep.dir")))
        except Exception:
            return
        start = sweep / SWEEP_START_NAME
        since = start.stat().st_mtime if start.is_file() else -math.inf
        failed = sorted(p for p in sweep.glob(f"**/{ERROR_NAME}") if p.stat().st_mtime >= since)  # not older sweeps'
        if not failed:
            return
        for path in failed:
            try:
                record = json.loads(path.read_text())
                line = f"{' '.join(record.get('overrides', []))}: {record.get('error')}"
            except (OSError, ValueError):
                line = "(unreadable record)"
            print(f"  job {path.parent.relative_to(sweep)} failed: {line}", file=sys.stderr)
        _fail(f"{len(failed)} job(s) of the sweep in {sweep} failed (listed above; each job's {ERROR_NAME} and log "
              f"have the details); the other jobs finished.")


def _lock_on_writer(out_dir: Path) -> RunDirLock | None:
    """The run dir's lock, taken by the writer (process 0) alone; None on the other processes.

    With several processes, all of them learn whether process 0 got it (a collective), so
    that none goes on alone: the others then stop with an error as well.
    """
    lock, error = None, None
    if distributed.is_writer():
        try:
            lock = _lock(out_dir)
        except (ValueError, OSError) as e:
            error = e
    if not distributed.agree_with_writer(error is None):
        if error is not None:
            raise error
        raise ValueError(f"process 0 could not take the run dir {out_dir} (its log says why), so this process "
                         f"stops too.")
    return lock


def _join_processes(cfg: DictConfig, out_dir: Path) -> None:
    """Join the other processes when ``run.distributed.enabled`` (before anything touches a
    device; see :func:`sensorimotor_jax.distributed.initialize`). A non-writer's log then
    moves from Hydra's file in the run dir to ``process_<i>.log`` there; until this
    process knows its index, what it logs for that file is held back."""
    settings = distributed_settings(cfg)
    if not settings[0]:
        return
    root = logging.getLogger()
    files = [h for h in root.handlers
             if isinstance(h, logging.FileHandler) and Path(h.baseFilename).parent == out_dir.resolve()]
    held = logging.handlers.MemoryHandler(capacity=1 << 20, flushLevel=logging.CRITICAL + 1)  # flushed below
    for handler in files:
        root.removeHandler(handler)
    root.addHandler(held)
    try:
        distributed.initialize(*settings)
    finally:
        root.removeHandler(held)
        targets = files
        if not distributed.is_writer():
            targets = []
            for handler in files:
                own = logging.FileHandler(out_dir / f"process_{jax.process_index()}.log")
                own.setFormatter(handler.formatter)
                own.setLevel(handler.level)
                handler.close()
                targets.append(own)
        for handler in targets:
            root.addHandler(handler)
            for record in held.buffer:
                if record.levelno >= handler.level:
                    handler.handle(record)
        held.close()


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="config")
def main(cfg: DictConfig) -> float:
    """Hydra entry point; returns ``structure_recovery`` (for sweepers; NaN for a failed job of a multirun)."""
    global _single_run_done
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    single = HydraConfig.get().mode == RunMode.RUN
    try:
        _join_processes(cfg, out_dir)  # before anything touches a device; a no-op unless run.distributed.enabled
        if distributed.process_count() > 1:
            log.info("%s", distributed.describe())
        lock = _lock_on_writer(out_dir)
        if lock is not None and lock.describe_stale():
            log.warning("%s", lock.describe_stale())
        try:
            enable_caches(cfg)
            payload = run_from_config(cfg, out_dir)
        finally:
            if lock is not None:
                lock.release()
    except Exception as e:
        message = error_message(e, out_dir)
        if single:
            if message is None:
                raise  # a bug: Hydra prints it with its traceback
            _fail(message)
        # A multirun goes on with its other jobs; RunGuard reports the failures at the end.
        if message is None:
            log.exception("job failed")
        else:  # one line, as a single run's error; the traceback goes to the job's log file (and error.json)
            _log_traceback_to_files_only("job failed: %s", message)
        if distributed.is_writer():
            _record_failure(out_dir, message or f"{type(e).__name__}: {e}", traceback.format_exc())
        return float("nan")
    if distributed.is_writer():
        (out_dir / ERROR_NAME).unlink(missing_ok=True)
    m = payload["metrics"]
    log.info("structure_recovery=%.4f search_success_rate=%.4f uncoupled_mi_mean=%.4f",
             m["structure_recovery"], m["search_success_rate"], m["uncoupled_mi_mean"])
    if distributed.process_count() > 1:  # every process computed them; the same, exactly
        log.info("metrics of process %d of %d: %s", jax.process_index(), distributed.process_count(),
                 json.dumps(m, sort_keys=True))
    _single_run_done = single
    return float(m["structure_recovery"])
