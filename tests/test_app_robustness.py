"""The CLI as a hostile user meets it: bad overrides, two runs in one dir, a failing sweep
job, a full disk, an exit while threads work. Every case ends in exit 2 and one ``error:``
line, or in a finished run, never a traceback, an abort or a lost run."""

import concurrent.futures
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

from sensorimotor_jax import exploration
from sensorimotor_jax.app import experiment_config, hydra_message, run_from_config, run_seed
from sensorimotor_jax.pipeline import ExperimentConfig, check_config, estimate_memory
from sensorimotor_jax.retina import RetinaLayout, saccade_set
from sensorimotor_jax.run_dir import LOCK_NAME, RunDirBusy, RunDirLock
from sensorimotor_jax.sensor import init_sensor, readout_tables

ROOT = Path(__file__).resolve().parent.parent
TINY = ["+experiment=tiny", "env=squares_small", "run.figures=false", "search.n_trials=20"]


def _env():
    return dict(os.environ, MPLBACKEND="Agg", PYTHONUNBUFFERED="1")


def _cli(*args, cwd, timeout=600):
    return subprocess.run([sys.executable, "-m", "sensorimotor_jax", *args], cwd=cwd, env=_env(),
                          capture_output=True, text=True, timeout=timeout)


def _error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("error:")]


# Each override, the key its message must name, and how many times to run it (the exit
# after kmeans.n_samples=1 aborted about 1 run in 25 while a daemon thread imported matplotlib).
BAD_OVERRIDES = [
    (["exploration.n_saccades=1e12"], "exploration.n_saccades", 1),
    (["exploration.n_saccades=1e9", "exploration.chunk_size=1e12"], "exploration.chunk_size", 1),
    (["kmeans.n_samples=1e10"], "kmeans.n_samples", 1),
    (["seed=9223372036854775808"], "seed", 1),
    (["seed=abc"], "seed", 1),
    (["run.distributed=true"], "run.distributed", 1),
    (["run.distributed.enabled=true"], "run.distributed", 1),
    (["run.distributed.enabled=true", "run.distributed.process_id=3", "run.distributed.num_processes=2"],
     "run.distributed.process_id", 1),
    (["retina.grid=5.9"], "retina.grid", 1),
    (["retina.rf_size=6.5"], "retina.rf_size", 1),
    (["exploration.n_saccades=2.5"], "exploration.n_saccades", 1),
    (["retina.n_states=[8,2.7,4]"], "retina.n_states", 1),
    (["env.generator.size=200.5"], "env.generator.size", 1),
    (["search.n_trials=0"], "search.n_trials", 1),
    (["run.checkpoint_every=x"], "run.checkpoint_every", 1),
    (["run.figures=maybe"], "run.figures", 1),
    (["run.figures=true", "run.figure_processes=-1"], "run.figure_processes", 1),
    (["run.figures=true", "run.figure_processes=9"], "run.figure_processes", 1),
    (["run.figures=true", "run.figure_processes=many"], "run.figure_processes", 1),
    (["run.counts_backend=gpu"], "run.counts_backend", 1),
    (["run.figures=true", "kmeans.n_samples=1"], "kmeans.n_samples", 8),
]


@pytest.mark.integration
def test_bad_overrides_give_one_error_line_naming_the_key(tmp_path):
    jobs = [(args, key) for args, key, times in BAD_OVERRIDES for _ in range(times)]

    def one(i_job):
        i, (args, _) = i_job
        return _cli(*TINY, *args, f"hydra.run.dir={tmp_path / str(i)}", cwd=tmp_path, timeout=300)

    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        procs = list(pool.map(one, enumerate(jobs)))
    for (args, key), proc in zip(jobs, procs):
        lines = _error_lines(proc.stderr)
        assert proc.returncode == 2, (args, proc.returncode, proc.stderr[-2000:])
        assert len(lines) == 1 and key in lines[0], (args, proc.stderr[-2000:])
        assert "Traceback" not in proc.stderr, (args, proc.stderr[-2000:])


@pytest.mark.slow
def test_the_exit_after_an_error_never_aborts(tmp_path):
    """60 runs of the case that aborted about 1 in 25 (exit 134) before the threads were joined."""

    def one(i):
        return _cli(*TINY, "run.figures=true", "kmeans.n_samples=1", f"hydra.run.dir={tmp_path / str(i)}",
                    cwd=tmp_path, timeout=300).returncode

    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        codes = list(pool.map(one, range(60)))
    assert codes == [2] * 60, codes




@pytest.mark.parametrize("override, key", [
    ("exploration.n_saccades=2.5", "exploration.n_saccades"),
    ("exploration.n_environments=true", "exploration.n_environments"),
    ("exploration.chunk_size='20000'", "exploration.chunk_size"),
    ("kmeans.n_samples=2000.5", "kmeans.n_samples"),
    ("kmeans.tol=abc", "kmeans.tol"),
    ("retina.grid=5.9", "retina.grid"),
    ("retina.decimation=[1,2.5,3]", "retina.decimation"),
    ("retina.n_states=[8,6,4.0]", "retina.n_states"),
    ("saccades=3", "saccades"),
])
def test_non_integers_are_refused_never_truncated(compose_cfg, override, key):
    cfg = compose_cfg(["+experiment=tiny", "env=squares_small", override])
    with pytest.raises(ValueError) as e:
        check_config(experiment_config(cfg))
    assert key in hydra_message(str(e.value)), e.value  # as the app shows it


def test_integral_floats_are_integers(compose_cfg):
    config = experiment_config(compose_cfg(["+experiment=tiny", "env=squares_small", "exploration.n_saccades=1e4"]))
    assert config.n_saccades == 10_000 and isinstance(config.n_saccades, int)


@pytest.mark.parametrize("seed, ok", [(0, True), (-(2**63), True), (2**63 - 1, True), (2**63, False),
                                      ("abc", False), (1.5, False)])
def test_seed_range(compose_cfg, seed, ok):
    cfg = compose_cfg(["+experiment=tiny", f"seed={seed}"])
    if ok:
        jax.random.key(run_seed(cfg))  # any accepted seed makes a key
    else:
        with pytest.raises(ValueError, match="seed"):
            run_seed(cfg)


def test_the_library_refuses_non_integer_sizes():
    for field, value in (("n_saccades", 2.5), ("chunk_size", True), ("kmeans_samples", "10")):
        with pytest.raises(ValueError, match="must be an integer"):
            check_config(ExperimentConfig(**{field: value}))


@pytest.mark.parametrize("field, value, knob", [
    ("chunk_size", 10**12, "ExperimentConfig.chunk_size"),
    ("kmeans_samples", 10**10, "ExperimentConfig.kmeans_samples"),
    ("search_trials", 10**11, "ExperimentConfig.search_trials"),
    # the squares of 1e7 images generated at once weigh more than the images: either knob lowers it
    ("n_environments", 10**7, "ExperimentConfig.n_environments|the environment's n_squares"),
])
def test_runs_too_large_for_the_memory_are_refused_naming_the_knob(field, value, knob):
    config = ExperimentConfig(n_saccades=10**9, **{field: value})
    with pytest.raises(ValueError, match=knob.replace(".", r"\.")):
        check_config(config)


@pytest.mark.integration
def test_the_memory_estimate_bounds_what_xla_allocates():
    """The estimate for one exploration chunk and one state-map block is at least XLA's own
    figure (temporaries + outputs) for those programs."""
    for layout in (RetinaLayout(5, 6, (1, 2, 3), (8, 6, 4)), RetinaLayout()):
        chunk = 1024
        config = ExperimentConfig(layout=layout, chunk_size=chunk, n_saccades=10 * chunk)
        need = estimate_memory(config, (256, 256))
        estimate = need["ExperimentConfig.chunk_size"]
        readout = readout_tables(init_sensor(jax.random.key(0), layout=layout), layout=layout)
        cents = tuple(jnp.zeros((len(r), layout.n_states[l], layout.layer_dim(l)), jnp.float32)
                      for l, r in enumerate(layout.rfs_of_layer))
        envs = jax.ShapeDtypeStruct((2, 256, 256), jnp.uint8)
        q = len(saccade_set(layout, "layer1"))
        ph = 256 - layout.size_px + 1
        m = exploration.explore_chunk.lower(
            jax.random.key(0), jax.ShapeDtypeStruct((256, 256), jnp.uint8), jnp.zeros((ph, ph), bool), readout,
            cents, jnp.zeros((q, 2), jnp.int32), jnp.int32(0), jnp.int32(chunk),
            jnp.full((2,), ph - layout.size_px, jnp.int32), layout=layout, chunk_size=chunk, lo=layout.size_px,
        ).compile().memory_analysis()
        s = exploration.state_map.lower(envs, jnp.int32(0), readout, cents, layout=layout,
                                        block=chunk).compile().memory_analysis()
        assert estimate >= m.temp_size_in_bytes + m.output_size_in_bytes, (layout, estimate, m)
        assert estimate + need["RunOptions.state_map"] >= s.temp_size_in_bytes + s.output_size_in_bytes, (layout, s)


def test_a_huge_saccade_count_allocates_no_task_list():
    """The chunk plan is lazy: 10^12 saccades per environment is no list of (environment, chunk) pairs."""
    import itertools

    plan = exploration.Schedule(n_environments=10**6, n_saccades=10**12, chunk_size=7, lo=0, hi=1)
    n_chunks = -(-10**12 // 7)
    assert plan.n_chunks == n_chunks and plan.n_valid(n_chunks - 1) == 10**12 - 7 * (n_chunks - 1) == 1
    tasks = plan.chunks((3, n_chunks - 2))
    assert not isinstance(tasks, (list, tuple))
    assert list(itertools.islice(tasks, 3)) == [(3, n_chunks - 2), (3, n_chunks - 1), (4, 0)]
    assert list(plan.chunks((10**6 - 1, n_chunks - 2))) == [(10**6 - 1, n_chunks - 2), (10**6 - 1, n_chunks - 1)]
    assert list(plan.chunks((10**6, 0))) == []


@pytest.mark.parametrize("states", [False, True], ids=["sensed", "mapped"])
def test_the_drivers_build_no_task_list(states):
    """Both drivers yield their first report without a list of every (environment, chunk) pair:
    10^6 one-saccade chunks in each of 2 environments would be 2 * 10^6 tuples (about 200 MB of
    Python objects); the first Progress must come with a few MB of Python allocations."""
    import tracemalloc

    import numpy as np

    from sensorimotor_jax.counts import counter

    layout = RetinaLayout(grid=3, rf_size=4, decimation=(1, 2), n_states=(3, 2))
    readout = readout_tables(init_sensor(jax.random.key(0), layout), layout)
    rng = np.random.default_rng(0)
    envs = jnp.asarray(rng.integers(0, 256, (2, 24, 24)), jnp.uint8)
    centroids = tuple(jnp.asarray(rng.uniform(0, 255, (len(layout.rfs_of_layer[l]), layout.n_states[l],
                                                        layout.layer_dim(l))), jnp.float32)
                      for l in range(layout.n_layers))
    shifts = np.array([[0, 2], [2, 0]], np.int32)
    sink = counter(layout.rf_n_states, 2, backend="scatter")
    kw = dict(n_saccades=10**6, chunk_size=1, margin=2, progress_every=1, states=states)
    first = next(exploration.explore(jax.random.key(1), envs, readout, centroids, shifts, layout, sink, **kw))
    assert (first.env, first.chunk, first.n_views) == (0, 1, 2)  # compiled; now measure a fresh driver
    tracemalloc.start()
    try:
        first = next(exploration.explore(jax.random.key(1), envs, readout, centroids, shifts, layout, sink, **kw))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert (first.env, first.chunk, first.n_views) == (0, 1, 2) and sink.n_seen(first.counts) == 1
    assert peak < 20 * 2**20, f"{peak / 2**20:.0f} MiB of Python allocations before the first report"


# ------------------------------------------------------------------ no daemon thread at exit
@pytest.mark.integration
def test_a_failed_run_leaves_no_daemon_thread(compose_cfg, tmp_path):
    """An exit while a daemon thread is inside C code (an import, an XLA compile) can abort
    the interpreter; every thread the app starts is joined by the interpreter instead."""
    before = set(threading.enumerate())
    cfg = compose_cfg(["+experiment=tiny", "env=squares_small", "kmeans.n_samples=1", "run.figures=true"])
    with pytest.raises(ValueError, match="kmeans.n_samples"):
        run_from_config(cfg, tmp_path)
    cfg = compose_cfg(["+experiment=tiny", "env=squares_small", "exploration.n_saccades=100",
                       "run.figures=true", "search.n_trials=10"])

    started = []
    original = threading.Thread.start

    def spy(self):
        started.append(self)
        return original(self)

    threading.Thread.start = spy
    try:
        run_from_config(cfg, tmp_path / "ok")
    finally:
        threading.Thread.start = original
    assert started, "the run starts background threads; the spy saw none"
    # tqdm's monitor waits on a Python Event, never inside C code: it cannot abort an exit. A daemon
    # thread already ended (the figure workers' queue feeder, joined when the workers stop) cannot either.
    daemons = [t.name for t in started if t.daemon and t.is_alive() and t not in before and t.name != "tqdm_monitor"]
    assert not daemons, daemons


# ------------------------------------------------------------------ one run per run dir
_HOLD = textwrap.dedent("""
    import sys, time
    from sensorimotor_jax.run_dir import RunDirLock
    RunDirLock(sys.argv[1]).acquire()
    print("locked", flush=True)
    time.sleep(120)
""")


def _hold(run_dir):
    proc = subprocess.Popen([sys.executable, "-c", _HOLD, str(run_dir)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_a_second_process_is_refused_and_a_killed_ones_lock_is_stale(tmp_path):
    holder = _hold(tmp_path)
    try:
        with pytest.raises(RunDirBusy, match=f"pid {holder.pid}"):
            RunDirLock(tmp_path).acquire()
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert (tmp_path / LOCK_NAME).exists()  # left behind by the killed run
    lock = RunDirLock(tmp_path).acquire()
    assert lock.stale is not None and lock.stale["pid"] == holder.pid
    lock.release()
    assert not (tmp_path / LOCK_NAME).exists()
    again = RunDirLock(tmp_path).acquire()
    assert again.stale is None
    again.release()


@pytest.mark.integration
def test_two_runs_in_one_dir(tmp_path):
    """The second run is refused before Hydra writes its config, so the dir keeps one run's
    config and outputs."""
    run_dir = tmp_path / "run"
    args = [*TINY, "exploration.n_saccades=40000", f"hydra.run.dir={run_dir}"]
    first = subprocess.Popen([sys.executable, "-m", "sensorimotor_jax", *args, "seed=0"], cwd=tmp_path,
                             env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (run_dir / LOCK_NAME).exists():
        assert first.poll() is None and time.time() < deadline, first.communicate()
        time.sleep(0.05)
    second = _cli(*args, "seed=1", cwd=tmp_path)
    _, err = first.communicate(timeout=600)
    assert first.returncode == 0, err[-3000:]
    assert second.returncode == 2, second.stderr[-3000:]
    lines = _error_lines(second.stderr)
    assert len(lines) == 1 and "in use by another run" in lines[0] and str(first.pid) in lines[0]
    assert "seed: 0" in (run_dir / ".hydra" / "config.yaml").read_text()
    assert json.loads((run_dir / "results.json").read_text())["seed"] == 0
    assert not (run_dir / LOCK_NAME).exists()
    assert not list(run_dir.glob("*.tmp*"))


# ------------------------------------------------------------------ a sweep with a bad job
@pytest.mark.integration
def test_one_bad_job_does_not_stop_the_sweep(tmp_path):
    sweep = tmp_path / "sweep"
    proc = _cli("-m", *TINY, "exploration.n_saccades=2000", "kmeans.n_samples=1,2000", f"hydra.sweep.dir={sweep}",
                cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert (sweep / "1" / "results.json").exists(), proc.stderr[-3000:]
    record = json.loads((sweep / "0" / "error.json").read_text())
    assert "kmeans.n_samples" in record["error"] and record["overrides"][-1] == "kmeans.n_samples=1"
    assert not (sweep / "1" / "error.json").exists()
    lines = _error_lines(proc.stderr)
    assert len(lines) == 1 and "1 job(s)" in lines[0], proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    # The failed job's known error is one line on the console, as in a single run; its
    # traceback goes to the job's log and error.json only.
    assert "Traceback" not in proc.stdout, proc.stdout[-3000:]
    failed = [line for line in proc.stdout.splitlines() if "job failed" in line]
    assert len(failed) == 1 and "kmeans.n_samples" in failed[0], proc.stdout[-3000:]
    assert "Traceback" in (sweep / "0" / "run.log").read_text() and "Traceback" in record["detail"]


# ------------------------------------------------------------------ a full disk
_FULL_DISK = textwrap.dedent("""
    import errno, os, sys
    import numpy as np
    real = np.savez

    def savez(file, *args, **kwargs):
        name = getattr(file, "name", file)
        if isinstance(name, int):  # a file opened from a descriptor
            name = os.readlink(f"/proc/self/fd/{name}")
        if "{target}" in str(name):
            if hasattr(file, "write"):
                file.write(b"partial")
            raise OSError(errno.ENOSPC, "No space left on device", str(name))
        return real(file, *args, **kwargs)

    np.savez = savez
    from sensorimotor_jax.app import main
    sys.argv = ["sensorimotor_jax", *sys.argv[1:]]
    main()
""")


@pytest.mark.parametrize("target", ["checkpoint", "model"])
@pytest.mark.integration
def test_a_full_disk_gives_one_error_line_and_no_leftovers(tmp_path, target):
    run_dir = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-c", _FULL_DISK.replace("{target}", target), *TINY, "run.checkpoint_every=1",
         "exploration.n_saccades=4000", f"hydra.run.dir={run_dir}"],
        cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 2, proc.stderr[-3000:]
    lines = _error_lines(proc.stderr)
    assert len(lines) == 1 and "No space left on device" in lines[0], proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    assert not [p.name for p in run_dir.iterdir() if ".tmp" in p.name]
    assert not (run_dir / LOCK_NAME).exists()
    if target == "model":  # the exploration's checkpoint survives, so a rerun resumes
        assert (run_dir / "checkpoint.npz").exists()
        rerun = _cli(*TINY, "run.checkpoint_every=1", "exploration.n_saccades=4000",
                     f"hydra.run.dir={run_dir}", cwd=tmp_path)
        assert rerun.returncode == 0, rerun.stderr[-3000:]
        assert "resuming from" in (run_dir / "run.log").read_text()


@pytest.mark.integration
def test_results_json_is_never_left_half_written(compose_cfg, tmp_path, monkeypatch):
    """A disk that fills while results.json is written leaves no results.json (nor a
    temporary file), and the error names it."""
    import builtins
    import errno
    import io

    from sensorimotor_jax import model_file
    from sensorimotor_jax.app import error_message

    class HalfWritten:  # writes half of what it is given, then the disk is full
        def __init__(self, f):
            self.f = f

        def write(self, text):
            self.f.write(text[: len(text) // 2])
            self.f.flush()
            raise OSError(errno.ENOSPC, "No space left on device")

        def __getattr__(self, name):
            return getattr(self.f, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

    def filling(real):
        def open_(file, *args, **kwargs):
            f = real(file, *args, **kwargs)
            name = os.readlink(f"/proc/self/fd/{file}") if isinstance(file, int) else str(file)  # atomic_write's fd
            return HalfWritten(f) if "results.json" in name else f
        return open_

    monkeypatch.setattr(io, "open", filling(io.open))  # Path.write_text's
    monkeypatch.setattr(model_file, "open", filling(builtins.open), raising=False)  # atomic_write's
    cfg = compose_cfg(["+experiment=tiny", "env=squares_small", "exploration.n_saccades=1000", "run.figures=false",
                       "search.n_trials=10"])
    with pytest.raises(OSError) as e:
        run_from_config(cfg, tmp_path)
    assert not (tmp_path / "results.json").exists()
    assert not list(tmp_path.glob("*.tmp"))
    message = error_message(e.value, tmp_path)
    assert "results.json" in message and "No space left on device" in message


@pytest.mark.parametrize("writer", [True, False], ids=["writer", "other-process"])
@pytest.mark.integration
def test_a_full_disk_while_spooling_names_the_directory(compose_cfg, tmp_path, monkeypatch, writer):
    """The writer spools into the run dir; another process of a distributed run into a
    private temporary dir, which is removed when the run fails, and its error names the
    temporary directory, not hydra.run.dir."""
    import tempfile

    from test_streaming import _spool_to_a_full_disk

    from sensorimotor_jax import distributed
    from sensorimotor_jax.app import error_message

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    monkeypatch.setattr(distributed, "is_writer", lambda: writer)
    _spool_to_a_full_disk(monkeypatch)
    cfg = compose_cfg(["+experiment=tiny", "env=squares_small", "exploration.n_saccades=2000", "run.figures=false",
                       "run.counts_memory_gb=0.0005", "search.n_trials=10"])
    run_dir = tmp_path / "run"
    with pytest.raises(OSError) as e:
        run_from_config(cfg, run_dir)
    message = error_message(e.value, run_dir)
    assert "No space left on device" in message and "slab_" in message, message
    if writer:
        assert str(run_dir / "spool") in message and "hydra.run.dir" in message
    else:
        assert str(tmp) in message and "TMPDIR" in message and "hydra.run.dir" not in message, message
        assert not list(tmp.iterdir()), "the private work dir outlived the failure"


def test_atexit_handlers_run_after_a_finished_run(tmp_path):
    """The fast exit after a single run still runs atexit handlers (jax.distributed's shutdown is one)."""
    marker = tmp_path / "atexit-ran"
    script = textwrap.dedent(f"""
        import atexit, runpy, sys
        atexit.register(lambda: open({str(marker)!r}, "w").close())
        sys.argv = ["sensorimotor_jax", *sys.argv[1:]]
        runpy.run_module("sensorimotor_jax", run_name="__main__")
    """)
    proc = subprocess.run([sys.executable, "-c", script, *TINY, "exploration.n_saccades=1000",
                           f"hydra.run.dir={tmp_path / 'run'}"], cwd=tmp_path, env=_env(), capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "run" / "results.json").exists() and marker.exists()


def test_temporary_files_of_a_killed_writer_are_removed(tmp_path):
    """A writer killed mid-write leaves a uniquely named temporary file; the next run in the
    dir (which holds the lock, so no writer is alive) deletes it."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    left = run_dir / "checkpoint.npz.12345-678-abcd.tmp"
    left.write_bytes(b"partial")
    proc = _cli(*TINY, "exploration.n_saccades=1000", f"hydra.run.dir={run_dir}", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert not left.exists() and (run_dir / "results.json").exists()


def test_a_bound_of_one_side_is_named_as_such(compose_cfg):
    from sensorimotor_jax.app import run_from_config

    with pytest.raises(ValueError, match=r"run\.checkpoint_every must be >= -1; got -2"):
        run_from_config(compose_cfg(["+experiment=tiny", "env=squares_small", "run.checkpoint_every=-2"]), Path("/"))


# ------------------------------------------------------------------ generator keys its target does not take
@pytest.mark.parametrize("overrides, key, target", [
    (["env=noise", "+env.generator.texture=stripes"], "texture", "noise_environment"),
    (["env=noise", "+env.generator.foo=1"], "foo", "noise_environment"),
    (["env=noise_field", "+env.generator.texture=stripes"], "texture", "NoiseField"),
    (["env=squares_small", "+env.generator.key=1"], "key", "squares_environment"),  # the pipeline passes the key
])
def test_an_unknown_generator_key_is_named_with_the_generator(compose_cfg, overrides, key, target):
    with pytest.raises(ValueError, match=rf"^env\.generator\.{key}: the generator of the .* environment "
                                         rf"\(sensorimotor_jax\.environment\.{target}\) takes no '{key}'; its keys "
                                         rf"are size"):
        experiment_config(compose_cfg(["+experiment=tiny", *overrides]))


def test_the_generator_keys_of_every_env_are_accepted(compose_cfg, tmp_path):
    import numpy as np
    from PIL import Image

    Image.fromarray(np.random.default_rng(0).integers(0, 256, (64, 64), dtype=np.uint8)).save(tmp_path / "a.png")
    needs = {"folder": [f"env.path={tmp_path}", "exploration.n_environments=1"]}  # env=folder needs a folder
    for path in sorted((ROOT / "conf" / "env").glob("*.yaml")):
        overrides = ["+experiment=tiny", f"env={path.stem}", *needs.get(path.stem, [])]
        check_config(experiment_config(compose_cfg(overrides)))


def test_an_unknown_generator_key_is_one_error_line_from_the_cli(tmp_path):
    """The issue's two repros: a TypeError traceback and exit 1 before."""
    cases = [("texture", "stripes"), ("foo", "1")]

    def one(i_case):
        i, (key, value) = i_case
        return _cli("+experiment=tiny", "env=noise", f"+env.generator.{key}={value}", "run.figures=false",
                    f"hydra.run.dir={tmp_path / str(i)}", cwd=tmp_path, timeout=300)

    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        procs = list(pool.map(one, enumerate(cases)))
    for (key, _), proc in zip(cases, procs):
        lines = _error_lines(proc.stderr)
        assert proc.returncode == 2, (key, proc.returncode, proc.stderr[-2000:])
        assert len(lines) == 1 and f"env.generator.{key}:" in lines[0] and "noise_environment" in lines[0], lines
        assert "Traceback" not in proc.stderr, proc.stderr[-2000:]


# ------------------------------------------------------------------ issue 21: what save_results holds
def test_save_results_does_not_hold_results_json_whole(compose_cfg, tmp_path):
    """results.json is json.dumps(payload, indent=2) byte for byte, but never held whole: at 21x21 with every
    saccade its 2.5M coupling rows (112 MB of text, ~10^7 fragments) added 0.85 GB to the run's peak."""
    import math
    import tracemalloc
    from types import SimpleNamespace

    import numpy as np

    from sensorimotor_jax.app import save_results
    from sensorimotor_jax.pipeline import RunOptions, RunResult
    from sensorimotor_jax.sensor import Sensor

    rng = np.random.default_rng(21)
    lay = RetinaLayout(grid=5, rf_size=6, decimation=(1, 2, 3), n_states=(8, 6, 4))
    sac = saccade_set(lay, "layer1")
    s, r = lay.total_states, lay.size_px
    protos = tuple(rng.random((len(lay.rfs_of_layer[i]), lay.n_states[i], lay.layer_dim(i))).astype(np.float32)
                   for i in range(lay.n_layers))
    perm = tuple(np.stack([rng.permutation(lay.layer_dim(i)) for _ in lay.rfs_of_layer[i]]).astype(np.int32)
                 for i in range(lay.n_layers))
    sensor = Sensor(rng.random((r, r)).astype(np.float32), rng.random((r, r)).astype(np.float32), perm)
    graph = rng.integers(0, lay.n_rf, (80_000, 3)).tolist()
    result = RunResult(ExperimentConfig(layout=lay, saccades="layer1"), sac, sensor, protos,
                       rng.integers(0, 100, (len(sac), s, s)), rng.random((len(sac), lay.n_rf, lay.n_rf),
                                                                          np.float32),
                       None, {"structure_recovery": 1.0, "nan": math.nan, "none": None}, {"counting": 1.5},
                       SimpleNamespace(names=["e0", "é1"]), options=RunOptions(), coupling_graph=graph)
    cfg = compose_cfg(["+experiment=tiny", "env=squares_small"])
    tracemalloc.start()
    try:
        payload = save_results(result, cfg, tmp_path, figures=False)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    text = json.dumps(payload, indent=2).encode()
    assert (tmp_path / "results.json").read_bytes() == text
    assert payload["coupling_graph"] is graph and (tmp_path / "model.npz").exists()
    assert peak < len(text) / 2, f"peaked at {peak / 2**20:.1f} MiB for {len(text) / 2**20:.1f} MiB of JSON"
