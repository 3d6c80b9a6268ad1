"""Several processes, one run (``run.distributed``): two real processes on this machine,
joined by ``jax.distributed`` over gloo, against one process with the same seed.

The reference is a plain single-process run (numba kernel, one device, no mesh), so the
two-process runs (scatter kernel, a mesh of 2 devices on 2 processes, a psum across
them) are checked against an independent computation of the same counts.
"""

import json
import os
import random
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from sensorimotor_jax import distributed
from sensorimotor_jax.app import distributed_settings
from sensorimotor_jax.run_dir import RunDirLock

# A few seconds per process: a tiny retina, 2 environments x 2000 saccades.
TINY = ["+experiment=tiny", "env=squares_small", "run.figures=false", "search.n_trials=20",
        "exploration.n_saccades=2000", "exploration.chunk_size=1000", "run.progress_bar=false"]
TIMEOUT = 240
METRICS_LINE = "metrics of process "
# What only the writer leaves in a run dir (Hydra's .hydra/ and log are written by every process).
WRITER_FILES = {"results.json", "model.npz", "run.log"}


def _env():
    return dict(os.environ, MPLBACKEND="Agg", PYTHONUNBUFFERED="1", JAX_PLATFORMS="cpu")


_GIVEN_PORTS: set[int] = set()
_PORTS = range(20_000, 32_000)  # below Linux's ephemeral ports (32768-60999), which bind(0) and connect() use


def _free_port() -> int:
    """A port free now, never given before in this process, from this pytest-xdist worker's own
    slice of ``_PORTS`` (so two workers never pick the same one)."""
    n = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw") or 0) % n
    width = len(_PORTS) // n
    mine = range(_PORTS.start + worker * width, _PORTS.start + (worker + 1) * width)
    rng = random.Random()
    for _ in range(1000):
        port = rng.choice(mine)
        if port in _GIVEN_PORTS:
            continue
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:  # in use
                continue
        _GIVEN_PORTS.add(port)
        return port
    raise RuntimeError(f"no free port in {mine}")


def _start(args, cwd) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sensorimotor_jax", *args], cwd=cwd, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(procs: list[subprocess.Popen]) -> list[tuple[int, str, str]]:
    """(returncode, stdout, stderr) of each; all are killed if one runs past the timeout."""
    out = []
    try:
        for p in procs:
            stdout, stderr = p.communicate(timeout=TIMEOUT)
            out.append((p.returncode, stdout, stderr))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    return out


def _launch_two(run_dirs: tuple[Path, Path], extra, cwd) -> list[tuple[int, str, str]]:
    """Processes 0 and 1 of one run (run dirs may be the same), on this machine."""
    common = [*TINY, *_CACHES, "run.devices=0", "run.distributed.enabled=true",
              f"run.distributed.coordinator_address=127.0.0.1:{_free_port()}", "run.distributed.num_processes=2",
              *extra]
    return _finish([_start([*common, f"run.distributed.process_id={i}", f"hydra.run.dir={d}"], cwd)
                    for i, d in enumerate(run_dirs)])


def _logged_metrics(stdout: str, process: int) -> dict:
    lines = [ln for ln in stdout.splitlines() if f"{METRICS_LINE}{process} of 2: " in ln]
    assert len(lines) == 1, stdout[-3000:]
    return json.loads(lines[0].split(f"{METRICS_LINE}{process} of 2: ", 1)[1])


def check_same_results(reference: Path, run_dir: Path) -> None:
    """The counts, MI and metrics of ``run_dir`` are those of ``reference``, exactly."""
    ref, got = (json.loads((d / "results.json").read_text()) for d in (reference, run_dir))
    assert got["metrics"] == ref["metrics"]
    assert got["coupling_graph"] == ref["coupling_graph"]
    with np.load(reference / "model.npz") as a, np.load(run_dir / "model.npz") as b:
        assert a["counts"].dtype == b["counts"].dtype == np.int64
        np.testing.assert_array_equal(b["counts"], a["counts"])
        np.testing.assert_array_equal(b["mutual_information"], a["mutual_information"])


def check_non_writer_dir(run_dir: Path) -> None:
    """A dir only process 1 ran in holds Hydra's records, process 1's log, and an empty run.log."""
    names = {p.name for p in run_dir.iterdir()}
    assert names <= {".hydra", "process_1.log", "run.log"}, names
    assert not (run_dir / "run.log").exists() or (run_dir / "run.log").stat().st_size == 0


_CACHES: list[str] = []  # this module's compilation and program caches (set by the reference)


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """One plain process: numba, one device, no jax.distributed. It fills this module's
    caches (the programs the runs share compile once; the processes read them)."""
    out = tmp_path_factory.mktemp("reference")
    _CACHES[:] = [f"run.compilation_cache={out / 'xla'}", f"run.program_cache={out / 'programs'}"]
    (rc, stdout, stderr), = _finish([_start([*TINY, *_CACHES, f"hydra.run.dir={out / 'run'}"], out)])
    assert rc == 0, stderr[-3000:]
    assert json.loads((out / "run" / "results.json").read_text())["system"]["processes"] == 1
    return out / "run"


def _check_ran(results) -> None:
    for i, (rc, _, stderr) in enumerate(results):
        assert rc == 0, (i, stderr[-3000:])
        assert "error:" not in stderr and "Traceback" not in stderr, (i, stderr[-3000:])


@pytest.mark.integration
def test_two_processes_equal_one_process_and_only_process_0_writes(reference, tmp_path):
    """Each process with its own run dir, so that whatever process 1 wrote would be in its
    dir. Sensing every view (the chunks' saccades sharded over the 2 processes' devices),
    a checkpoint after every chunk (process 0's, removed once model.npz is written)."""
    dirs = (tmp_path / "p0", tmp_path / "p1")
    results = _launch_two(dirs, ["run.state_map=false", "run.checkpoint_every=1"], tmp_path)
    _check_ran(results)
    check_same_results(reference, dirs[0])
    res = json.loads((dirs[0] / "results.json").read_text())
    assert res["system"]["processes"] == 2 and len(res["system"]["devices"]) == 2
    want = json.loads((reference / "results.json").read_text())["metrics"]
    for i, (_, stdout, _) in enumerate(results):  # every process computed the same metrics
        assert _logged_metrics(stdout, i) == want, i
    names = {p.name for p in dirs[0].iterdir()}
    assert names == WRITER_FILES | {".hydra"}, names  # no lock, checkpoint or error left
    assert "wrote" in (dirs[0] / "run.log").read_text()
    assert "process 1 of 2" not in (dirs[0] / "run.log").read_text()
    check_non_writer_dir(dirs[1])
    own = (dirs[1] / "process_1.log").read_text()
    assert "process 1 of 2" in own and "joining the run's processes" in own and "wrote" not in own


@pytest.mark.slow
def test_two_processes_in_one_run_dir(reference, tmp_path):
    """The cluster's layout: one run dir for all processes, which process 0 owns. With state
    maps (each environment's tally of saccades counted on the mesh)."""
    run_dir = tmp_path / "run"
    results = _launch_two((run_dir, run_dir), ["run.state_map=true", "run.checkpoint_every=1"], tmp_path)
    _check_ran(results)
    check_same_results(reference, run_dir)
    want = json.loads((reference / "results.json").read_text())["metrics"]
    assert _logged_metrics(results[1][1], 1) == want
    names = {p.name for p in run_dir.iterdir()}
    assert names == WRITER_FILES | {".hydra", "process_1.log"}, names
    assert "process 1 of 2" not in (run_dir / "run.log").read_text()  # process 1 logs only to its own file
    assert "process 1 of 2" in (run_dir / "process_1.log").read_text()


def test_the_checks_catch_a_writing_process_and_a_changed_count(reference, tmp_path):
    """The two checks above fail on a doctored run: a count off by one, a file of process 1."""
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "results.json").write_text((reference / "results.json").read_text())
    with np.load(reference / "model.npz") as m:
        members = {k: m[k] for k in m.files}
    members["counts"] = members["counts"].copy()
    members["counts"][0, 0, 0] += 1
    np.savez(bad / "model.npz", **members)
    with pytest.raises(AssertionError):
        check_same_results(reference, bad)
    p1 = tmp_path / "p1"
    p1.mkdir()
    (p1 / "process_1.log").write_text("")
    check_non_writer_dir(p1)
    (p1 / "checkpoint.npz").write_bytes(b"x")
    with pytest.raises(AssertionError):
        check_non_writer_dir(p1)


def test_a_busy_run_dir_stops_every_process(tmp_path):
    """Process 0 cannot lock the run dir: both processes exit with one error line, none computes."""
    run_dir = tmp_path / "run"
    with RunDirLock(run_dir):
        results = _launch_two((run_dir, run_dir), [], tmp_path)
    for i, (rc, _, stderr) in enumerate(results):
        lines = [ln for ln in stderr.splitlines() if ln.startswith("error:")]
        assert rc == 2 and len(lines) == 1 and "Traceback" not in stderr, (i, stderr[-3000:])
    assert "in use by another run" in results[0][2]
    assert "process 0 could not take the run dir" in results[1][2]
    assert not (run_dir / "results.json").exists()


_HELPERS = textwrap.dedent("""
    import sys
    import jax, numpy as np
    from jax.sharding import NamedSharding, PartitionSpec as P
    from sensorimotor_jax import distributed
    pid, port = int(sys.argv[1]), sys.argv[2]
    distributed.initialize(True, f"127.0.0.1:{port}", 2, pid)
    assert distributed.process_count() == 2 and distributed.is_writer() == (pid == 0)
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()), ("d",))
    x = np.arange(12, dtype=np.int32).reshape(6, 2)
    sharded = distributed.place(x, NamedSharding(mesh, P("d")))
    assert not sharded.is_fully_addressable and not sharded.is_fully_replicated
    np.testing.assert_array_equal(distributed.host_array(sharded), x)   # np.asarray would raise here
    np.testing.assert_array_equal(distributed.host_array(jax.jit(lambda v: v * 2)(sharded)), 2 * x)
    key = distributed.place(jax.random.key(3), NamedSharding(mesh, P()))
    np.testing.assert_array_equal(jax.random.key_data(key), jax.random.key_data(jax.random.key(3)))
    assert distributed.agree_with_writer(pid == 0) is True and distributed.agree_with_writer(pid == 1) is False
    distributed.same_on_every_process(np.arange(3, dtype=np.int32), "same")
    try:
        distributed.same_on_every_process(np.full(3, pid, np.int32), "differs")
    except ValueError as e:
        assert "differs" in str(e)
    else:
        raise AssertionError("same_on_every_process accepted different values")
    print("helpers ok", pid)
""")


def test_the_helpers_across_two_processes(tmp_path):
    port = str(_free_port())
    procs = [subprocess.Popen([sys.executable, "-c", _HELPERS, str(i), port], cwd=tmp_path, env=_env(),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    for i, (rc, stdout, stderr) in enumerate(_finish(procs)):
        assert rc == 0 and f"helpers ok {i}" in stdout, (i, stderr[-3000:])


def test_one_process_sees_its_own_arrays():
    """Without jax.distributed: process 0 of 1, and the helpers are plain NumPy/device_put."""
    assert distributed.process_count() == 1 and distributed.is_writer()
    assert distributed.agree_with_writer(True) and not distributed.agree_with_writer(False)
    distributed.same_on_every_process(np.arange(3), "one process")
    np.testing.assert_array_equal(distributed.host_array(np.arange(3)), np.arange(3))


# ------------------------------------------------------------------ the config node
GOOD = ["run.distributed.enabled=true", "run.distributed.coordinator_address=127.0.0.1:1234",
        "run.distributed.num_processes=2", "run.distributed.process_id=1"]


def test_the_settings_reach_initialize(compose_cfg):
    assert distributed_settings(compose_cfg(GOOD)) == (True, "127.0.0.1:1234", 2, 1, 300)
    assert distributed_settings(compose_cfg()) == (False, None, None, None, 300)
    detect = distributed_settings(compose_cfg(["run.distributed.enabled=true"]))
    assert detect == (True, None, None, None, 300)  # jax.distributed.initialize() detects the cluster
    port_only = ["run.distributed.enabled=true", "run.distributed.coordinator_address=node1:4321",
                 "run.distributed.initialization_timeout=20"]
    assert distributed_settings(compose_cfg(port_only)) == (True, "node1:4321", None, None, 20)  # the rest detected


@pytest.mark.parametrize("overrides, match", [
    (["run.distributed=true"], r"run\.distributed must be a node.*run\.distributed\.enabled=true"),
    (["run.distributed.enabled=yes"], r"run\.distributed\.enabled must be true or false"),
    ([*GOOD, "run.distributed.process_id=2"], r"run\.distributed\.process_id must be in \[0, 2\)"),
    ([*GOOD, "run.distributed.process_id=-1"], r"run\.distributed\.process_id must be >= 0"),
    (["run.distributed.enabled=true", "run.distributed.process_id=-1"], r"run\.distributed\.process_id must be >= 0"),
    ([*GOOD, "run.distributed.num_processes=0", "run.distributed.process_id=0"],
     r"run\.distributed\.num_processes must be >= 1"),
    ([*GOOD, "run.distributed.num_processes=1.5"], r"run\.distributed\.num_processes must be an integer"),
    ([*GOOD, "run.distributed.process_id=true"], r"run\.distributed\.process_id must be an integer"),
    ([*GOOD, "run.distributed.coordinator_address=127.0.0.1"], r"coordinator_address must be host:port"),
    ([*GOOD, "run.distributed.coordinator_address=127.0.0.1:0"], r"coordinator_address must be host:port"),
    ([*GOOD, "run.distributed.coordinator_address=127.0.0.1:70000"], r"coordinator_address must be host:port"),
    ([*GOOD, "run.distributed.coordinator_address=:1234"], r"coordinator_address must be host:port"),
    ([*GOOD, "run.distributed.coordinator_address='a b:1234'"], r"coordinator_address must be host:port"),
    ([*GOOD, "run.distributed.coordinator_address=1234"], r"coordinator_address must be host:port"),
    ([*GOOD, "run.distributed.initialization_timeout=0"], r"initialization_timeout must be between 1 and 86400"),
    ([*GOOD, "run.distributed.initialization_timeout=86401"], r"initialization_timeout must be between 1 and"),
    ([*GOOD, "run.distributed.initialization_timeout=2.5"], r"initialization_timeout must be an integer"),
    # Checked also when not enabled: a bad value is a mistake either way.
    (["run.distributed.num_processes=-5"], r"run\.distributed\.num_processes must be >= 1"),
    (["run.distributed.num_processes=2", "run.distributed.process_id=2"], r"process_id must be in \[0, 2\)"),
    (["run.distributed.coordinator_address=nonsense"], r"coordinator_address must be host:port"),
    (["run.distributed.initialization_timeout=-1"], r"initialization_timeout must be between 1 and"),
])
def test_bad_settings_name_the_key(compose_cfg, overrides, match):
    with pytest.raises(ValueError, match=match):
        distributed_settings(compose_cfg(overrides))


def test_addresses_that_pass():
    for address in ("127.0.0.1:1", "node-01.cluster:65535", "[::1]:8476", "10.0.0.1:12345"):
        distributed.check_settings(address, 2, 0)
    with pytest.raises(ValueError, match="host:port"):
        distributed.check_settings("[not-v6]:1234", 2, 0)


def test_a_process_without_a_coordinator_stops_at_the_timeout_naming_the_address(tmp_path):
    """Process 1 of 2 with no process 0: one error line naming the address it waited for,
    after run.distributed.initialization_timeout (JAX's own timeout aborts the process)."""
    import time

    address = f"127.0.0.1:{_free_port()}"  # nothing listens there
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "sensorimotor_jax", *TINY, f"hydra.run.dir={tmp_path / 'run'}",
         "run.distributed.enabled=true", f"run.distributed.coordinator_address={address}",
         "run.distributed.num_processes=2", "run.distributed.process_id=1", "run.distributed.initialization_timeout=2"],
        cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=60)
    elapsed = time.monotonic() - t0
    assert proc.returncode == 2, proc.stderr[-3000:]
    lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and address in lines[0] and "initialization_timeout = 2 s" in lines[0], proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr and "Check failure" not in proc.stderr
    assert elapsed < 40, elapsed  # the 2 s, not JAX's default 300 s


def test_disabled_initialize_touches_nothing():
    distributed.initialize(False, "garbage", -5, 99)  # not enabled: nothing is read or joined


@pytest.mark.slow
def test_two_processes_resume_a_killed_run(tmp_path):
    """A single-process run killed mid-exploration resumes under two processes (another
    kernel, a mesh across them) with the counts of an uninterrupted run. A process that
    does not see the checkpoint (its own run dir) stops both, with one error line each."""
    import signal
    import time

    args = [*TINY, "exploration.n_saccades=8000", "exploration.chunk_size=250", "run.checkpoint_every=1",
            "run.state_map=false"]
    full, killed = tmp_path / "full", tmp_path / "killed"
    (rc, _, stderr), = _finish([_start([*args, f"hydra.run.dir={full}"], tmp_path)])
    assert rc == 0, stderr[-3000:]
    proc = subprocess.Popen([sys.executable, "-m", "sensorimotor_jax", *args, f"hydra.run.dir={killed}"],
                            cwd=tmp_path, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = killed / "checkpoint.npz"
    deadline = time.time() + TIMEOUT
    while time.time() < deadline and proc.poll() is None:
        if ckpt.exists():
            with np.load(ckpt) as z:
                if int(z["chunk"]) >= 4:
                    break
        time.sleep(0.005)
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (killed / "results.json").exists()

    elsewhere = tmp_path / "elsewhere"  # process 1 in a dir without the checkpoint
    extra = ["exploration.n_saccades=8000", "exploration.chunk_size=250", "run.checkpoint_every=1"]
    for i, (rc, _, stderr) in enumerate(_launch_two((killed, elsewhere), extra, tmp_path)):
        lines = [ln for ln in stderr.splitlines() if ln.startswith("error:")]
        assert rc == 2 and len(lines) == 1 and "different checkpoints" in lines[0], (i, stderr[-3000:])
    assert ckpt.exists()

    _check_ran(_launch_two((killed, killed), extra, tmp_path))
    assert "resuming from" in (killed / "run.log").read_text()
    check_same_results(full, killed)
    assert not ckpt.exists()
