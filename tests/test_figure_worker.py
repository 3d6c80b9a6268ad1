"""The figure worker: the same PNGs as drawing in this process, what no process took drawn here,
errors raised in the run, no process left (nor one whose parent died).

Each test of a spawned worker starts a process (about 2-4 s: it imports matplotlib and the
library); the early fork is tested in fresh interpreters, since this one runs JAX's threads.
"""

import json
import logging
import multiprocessing
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.image import imread  # noqa: E402
from test_plots import LAYOUT, _synthetic_result  # noqa: E402

from sensorimotor_jax import app, figure_worker, plots  # noqa: E402
from sensorimotor_jax.figure_worker import FigureWorker, figure_data  # noqa: E402

TESTS = Path(__file__).parent


@pytest.fixture(scope="module")
def result8():
    return _synthetic_result(LAYOUT, "layer1", seed=5)


def _data(result):
    return figure_data(result.config, saccades=result.saccades, sensor=result.sensor, prototypes=result.prototypes,
                       counts=result.counts, mutual_information=result.mutual_information)


def _fig(result, path, name="plot_fig3", **kwargs):
    return [("sensorimotor_jax.plots", name, (_data(result), path), kwargs)]


def _alive(worker: FigureWorker) -> list:
    return [p for p in (worker._pool._processes or {}).values() if p.is_alive()]


def _no_children_left(timeout=10.0) -> bool:
    end = time.monotonic() + timeout
    while multiprocessing.active_children() and time.monotonic() < end:
        time.sleep(0.05)
    return not multiprocessing.active_children()


def _same_png(a, b) -> bool:
    a, b = imread(a), imread(b)
    return a.shape == b.shape and np.array_equal(a, b)


def test_worker_draws_the_same_pixels_as_this_process(result8, tmp_path):
    """fig3 and fig4 from the worker's processes, fed the NumPy data the app sends, are those drawn here."""
    with FigureWorker() as worker:
        worker.wait()  # both processes warm: each takes one figure
        worker.submit(_fig(result8, tmp_path / "w3.png", title="t"))
        worker.submit(_fig(result8, tmp_path / "w4.png", "plot_fig4"))
        worker.wait()
        assert set(worker.times) == {"sensorimotor_jax.plots.plot_fig3", "sensorimotor_jax.plots.plot_fig4"}
        assert worker.times_here == {}
        assert worker.peak_rss_mib > 50
    plots.plot_fig3(result8, tmp_path / "h3.png", title="t")
    plots.plot_fig4(result8, tmp_path / "h4.png")
    assert _same_png(tmp_path / "h3.png", tmp_path / "w3.png")
    assert _same_png(tmp_path / "h4.png", tmp_path / "w4.png")
    assert _no_children_left()


def test_wait_draws_here_what_no_process_has_taken(result8, tmp_path):
    """With its one process busy, the figures submitted after are drawn by wait() in this process, the
    last first, while the process finishes its own."""
    with FigureWorker(1) as worker:
        worker.wait()
        worker.submit([("time", "sleep", (2.0,), {})])
        worker.submit(_fig(result8, tmp_path / "w3.png", title="t"))
        worker.submit(_fig(result8, tmp_path / "w4.png", "plot_fig4"))
        worker.wait()
        assert set(worker.times) == {"time.sleep"}
        assert list(worker.times_here) == ["sensorimotor_jax.plots.plot_fig4", "sensorimotor_jax.plots.plot_fig3"]
    plots.plot_fig3(result8, tmp_path / "h3.png", title="t")
    assert _same_png(tmp_path / "h3.png", tmp_path / "w3.png")
    assert (tmp_path / "w4.png").is_file()
    assert _no_children_left()


def test_a_failing_figure_raises_its_error(result8, tmp_path):
    """A figure's ValueError comes back as a ValueError (the app's one-line error), with its message,
    whichever process drew it."""
    for warm in (True, False):
        with pytest.raises(ValueError, match="block a = 99 is not an RF"):
            with FigureWorker(1) as worker:
                if warm:
                    worker.wait()
                worker.submit(_fig(result8, tmp_path / "bad.png", blocks=[(99, 0, 0)]))
                worker.submit(_fig(result8, tmp_path / "f4.png", "plot_fig4"))
                worker.wait()
        assert not (tmp_path / "bad.png").exists()
    assert _no_children_left()


def test_a_dead_workers_figures_are_drawn_here(result8, tmp_path, caplog):
    with FigureWorker(1) as worker:
        worker.wait()  # started and warm
        pid = _alive(worker)[0].pid
        os.kill(pid, signal.SIGKILL)
        worker.submit(_fig(result8, tmp_path / "f4.png", "plot_fig4"))
        worker.submit(_fig(result8, tmp_path / "f3.png"))
        with caplog.at_level(logging.WARNING, logger="sensorimotor_jax.figure_worker"):
            worker.wait()
    assert (tmp_path / "f4.png").is_file() and (tmp_path / "f3.png").is_file()
    assert set(worker.times_here) == {"sensorimotor_jax.plots.plot_fig4", "sensorimotor_jax.plots.plot_fig3"}
    assert "figure worker process died" in caplog.text
    assert _no_children_left()


@pytest.mark.parametrize("error", [KeyboardInterrupt, RuntimeError])
def test_leaving_the_block_by_an_error_ends_the_process_at_once(result8, tmp_path, error):
    """Ctrl-C or a failed stage while a figure is being drawn: the process is stopped, not waited for."""
    t0 = time.perf_counter()
    with pytest.raises(error):
        with FigureWorker() as worker:
            worker.wait()
            worker.submit([("time", "sleep", (60,), {})])
            time.sleep(0.5)
            assert _alive(worker)
            raise error()
    assert time.perf_counter() - t0 < 30
    assert _no_children_left()


def test_many_workers_one_after_another_leave_no_process(result8, tmp_path):
    """A multirun of many jobs in one process starts one worker per job; none outlives its job."""
    for k in range(2):
        with FigureWorker() as worker:
            worker.submit([("sensorimotor_jax.plots", "plot_visual_field_maps",
                            (figure_data(result8.config, grounding=None), tmp_path / "m.png"), {})])
            with pytest.raises(TypeError):
                worker.wait()
        assert _no_children_left(), k


def test_ctrl_c_is_the_runs_to_handle_not_the_workers(result8, tmp_path):
    """Ctrl-C reaches the whole process group; the workers ignore it (the run stops them), printing no traceback."""
    with FigureWorker(1) as worker:
        worker.wait()
        for p in _alive(worker):
            os.kill(p.pid, signal.SIGINT)
        worker.submit(_fig(result8, tmp_path / "f4.png", "plot_fig4"))
        worker.wait()
        assert set(worker.times) == {"sensorimotor_jax.plots.plot_fig4"}
    assert (tmp_path / "f4.png").is_file()
    assert _no_children_left()


def test_fork_is_refused_once_jax_runs():
    """This process runs JAX's threads: forking it could deadlock the child, so it is refused."""
    jax.devices()
    assert not figure_worker.fork_is_safe()
    with pytest.raises(ValueError, match="forked only before JAX's runtime"):
        FigureWorker(1, start_method="fork")
    assert figure_worker.fork_early() is None and figure_worker.take_early() is None
    with pytest.raises(ValueError, match="start_method"):
        FigureWorker(1, start_method="forkserver")


def _python(code: str, *args, timeout=300, **kwargs):
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=os.pathsep.join([str(TESTS), *sys.path]))
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code), *map(str, args)], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kwargs)


@pytest.mark.skipif(not sys.platform.startswith("linux") or len(os.sched_getaffinity(0)) < 2,
                    reason="fork_early forks only on Linux with 2 or more cores")
def test_the_early_fork_draws_the_same_pixels_in_a_fresh_process(result8, tmp_path):
    """fork_early first thing in a program: its process draws the app's data to the pixels drawn here."""
    proc = _python("""
        import json, sys
        from pathlib import Path
        from sensorimotor_jax import figure_worker as fw
        worker = fw.fork_early()
        assert worker is not None and fw.fork_early() is worker
        assert fw.take_early() is worker and fw.take_early() is None
        from test_figure_worker import _fig, _synthetic_result, LAYOUT
        result = _synthetic_result(LAYOUT, "layer1", seed=5)
        with worker:
            worker.wait()
            worker.submit(_fig(result, Path(sys.argv[1]) / "w3.png", title="t"))
            worker.wait()
        print(json.dumps({"worker": sorted(worker.times), "here": sorted(worker.times_here)}))
        """, tmp_path)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    assert json.loads(out.splitlines()[-1]) == {"worker": ["sensorimotor_jax.plots.plot_fig3"], "here": []}
    plots.plot_fig3(result8, tmp_path / "h3.png", title="t")
    assert _same_png(tmp_path / "h3.png", tmp_path / "w3.png")


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return True
    return state in ("Z", "X")  # a zombie left for whoever adopted it


@pytest.mark.skipif(not sys.platform.startswith("linux") or len(os.sched_getaffinity(0)) < 2,
                    reason="fork_early forks only on Linux with 2 or more cores")
@pytest.mark.parametrize("start", ["fork_early()", "FigureWorker(1)"])
def test_a_figure_process_ends_when_its_parent_is_killed(start):
    """kill -9 of the run (nothing closes the worker): its figure process does not stay behind."""
    proc = _python(f"""
        import time
        from sensorimotor_jax.figure_worker import FigureWorker, fork_early
        worker = {start}
        worker.wait()
        print(*[p.pid for p in worker._pool._processes.values()], flush=True)
        time.sleep(120)
        """)
    pids = [int(p) for p in proc.stdout.readline().split()]
    assert pids and not any(_gone(p) for p in pids), proc.stderr.read()[-2000:] if not pids else pids
    proc.kill()
    proc.wait()
    end = time.monotonic() + 10 * figure_worker.PARENT_POLL_S
    while not all(_gone(p) for p in pids) and time.monotonic() < end:
        time.sleep(0.1)
    assert all(_gone(p) for p in pids)


@pytest.mark.parametrize("argv, single", [
    ([], True), (["seed=3", "hydra.run.dir=x", "-cn", "config"], True), (["--config-dir=conf"], True),
    (["-m", "seed=0,1"], False), (["--multirun"], False), (["--cfg", "job"], False), (["--cfg=job"], False),
    (["--help"], False), (["hydra.mode=MULTIRUN", "seed=0,1"], False), (["--info", "config"], False),
])
def test_the_entry_point_forks_only_for_a_single_run_with_figures(argv, single):
    assert app.is_single_run(argv) is single and app.forks_figure_process(argv) is single
    assert not app.forks_figure_process([*argv, "run.figures=false"])
    assert app.is_single_run([*argv, "run.figures=false"]) is single


def test_import_ahead_imports_what_the_first_program_would_in_a_fresh_process():
    proc = _python("""
        import sys
        from sensorimotor_jax.app import import_ahead
        assert "scipy.linalg" not in sys.modules
        thread = import_ahead()
        assert thread.name == "import-ahead" and not thread.daemon
        thread.join()
        assert "scipy.linalg" in sys.modules
        """)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]


@pytest.mark.integration
@pytest.mark.parametrize("override, drawn", [("run.figures=false", False), ("run.figure_processes=0", True),
                                             ("run.figure_processes=auto", True)])
def test_no_worker_without_figures_or_figure_processes(compose_cfg, tmp_path, monkeypatch, override, drawn):
    """run.figures=false starts no worker (and so no process); nor does run.figure_processes=0, nor auto
    outside the entry point (no early fork): the run's own process draws the figures after the run."""
    def refuse(*_, **__):
        raise AssertionError(f"a figure worker was started with {override}")

    monkeypatch.setattr(app, "FigureWorker", refuse)
    cfg = compose_cfg(["+experiment=tiny", "env=squares_small", "exploration.n_saccades=100", "search.n_trials=10",
                       override])
    payload = app.run_from_config(cfg, tmp_path)
    assert (tmp_path / "results.json").is_file()
    assert all((tmp_path / f"{name}.png").is_file() == drawn for name in app.FIGURES)
    assert "figures_worker" not in payload["timings"]
    assert not multiprocessing.active_children()


@pytest.mark.integration
def test_the_app_draws_its_figures_on_the_worker(compose_cfg, tmp_path, monkeypatch):
    """run.figure_processes=2: the figures drawn by the worker and by this process equal the in-process
    drawing of the run's result; no process is left."""
    import sensorimotor_jax.pipeline as pipeline

    results = []
    run = pipeline.run

    def keep(*args, **kwargs):
        results.append(run(*args, **kwargs))
        return results[-1]

    class Warm(FigureWorker):  # its processes ready when the run ends, however fast the run
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.wait()

    monkeypatch.setattr(app, "run", keep)
    monkeypatch.setattr(app, "FigureWorker", Warm)
    cfg = compose_cfg(["+experiment=tiny", "env=squares_small", "exploration.n_saccades=100", "search.n_trials=10",
                       "run.figure_processes=2"])
    payload = app.run_from_config(cfg, tmp_path / "w")
    assert payload["timings"]["figures_worker"] > 0
    (result,) = results
    here = tmp_path / "here"
    here.mkdir()
    app.save_results(result, cfg, here, figures=True)  # no worker: drawn in this process
    for name in app.FIGURES:
        assert _same_png(tmp_path / "w" / f"{name}.png", here / f"{name}.png"), name
    assert _no_children_left()


@pytest.mark.integration
@pytest.mark.skipif(not sys.platform.startswith("linux") or len(os.sched_getaffinity(0)) < 2,
                    reason="fork_early forks only on Linux with 2 or more cores")
def test_the_command_line_draws_on_its_early_fork(tmp_path):
    """python -m sensorimotor_jax (run.figure_processes=auto): the early fork draws some of the figures,
    and every PNG equals that of run.figure_processes=0."""
    from test_app import TINY, _cli

    for name, extra in (("auto", []), ("here", ["run.figure_processes=0"])):
        proc = _cli(*TINY, *extra, f"hydra.run.dir={tmp_path / name}", cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr[-3000:]
    timings = {name: json.loads((tmp_path / name / "results.json").read_text())["timings"] for name in ("auto", "here")}
    assert "figures_worker" in timings["auto"] and "figures_worker" not in timings["here"]
    for name in app.FIGURES:
        assert _same_png(tmp_path / "auto" / f"{name}.png", tmp_path / "here" / f"{name}.png"), name
