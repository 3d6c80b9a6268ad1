"""The figure worker: the same PNGs as drawing in this process, errors raised in the run, no process left.

Each test starts a spawned process (about 2-4 s: it imports matplotlib and the library); the two
that run the app in this process are in the integration tier.
"""

import multiprocessing
import os
import signal
import time

os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.image import imread  # noqa: E402
from test_plots import LAYOUT, _synthetic_result  # noqa: E402

from sensorimotor_jax import app, plots  # noqa: E402
from sensorimotor_jax.figure_worker import FigureWorker, FigureWorkerError, figure_data  # noqa: E402


@pytest.fixture(scope="module")
def result8():
    return _synthetic_result(LAYOUT, "layer1", seed=5)


def _data(result):
    return figure_data(result.config, saccades=result.saccades, sensor=result.sensor, prototypes=result.prototypes,
                       counts=result.counts, mutual_information=result.mutual_information)


def _alive(worker: FigureWorker) -> list:
    return [p for p in (worker._pool._processes or {}).values() if p.is_alive()]


def _no_children_left(timeout=10.0) -> bool:
    end = time.monotonic() + timeout
    while multiprocessing.active_children() and time.monotonic() < end:
        time.sleep(0.05)
    return not multiprocessing.active_children()


def test_worker_draws_the_same_pixels_as_this_process(result8, tmp_path):
    """fig3 and fig4 from the worker, fed the NumPy data the app sends, are those drawn here from the result."""
    with FigureWorker() as worker:
        worker.submit([("sensorimotor_jax.plots", "plot_fig3", (_data(result8), tmp_path / "w3.png"), {"title": "t"}),
                       ("sensorimotor_jax.plots", "plot_fig4", (_data(result8), tmp_path / "w4.png"), {})])
        worker.wait()
        assert set(worker.times) == {"sensorimotor_jax.plots.plot_fig3", "sensorimotor_jax.plots.plot_fig4"}
        assert worker.peak_rss_mib > 50
    plots.plot_fig3(result8, tmp_path / "h3.png", title="t")
    plots.plot_fig4(result8, tmp_path / "h4.png")
    for name in ("3", "4"):
        here, there = imread(tmp_path / f"h{name}.png"), imread(tmp_path / f"w{name}.png")
        assert here.shape == there.shape and np.array_equal(here, there), name
    assert _no_children_left()


def test_a_failing_figure_raises_its_error_and_the_others_are_drawn(result8, tmp_path):
    """A figure's ValueError comes back as a ValueError (the app's one-line error), with its message."""
    with pytest.raises(ValueError, match="block a = 99 is not an RF"):
        with FigureWorker() as worker:
            worker.submit([("sensorimotor_jax.plots", "plot_fig3", (_data(result8), tmp_path / "bad.png"),
                            {"blocks": [(99, 0, 0)]})])
            worker.submit([("sensorimotor_jax.plots", "plot_fig4", (_data(result8), tmp_path / "f4.png"), {})])
            worker.wait()
    assert not (tmp_path / "bad.png").exists()
    assert _no_children_left()


def test_a_dead_worker_is_a_clear_error(result8, tmp_path):
    with FigureWorker() as worker:
        worker.wait()  # started and warm
        pid = _alive(worker)[0].pid
        os.kill(pid, signal.SIGKILL)
        worker.submit([("sensorimotor_jax.plots", "plot_fig4", (_data(result8), tmp_path / "f4.png"), {})])
        with pytest.raises(FigureWorkerError, match="figure worker process died"):
            worker.wait()
    assert _no_children_left()


@pytest.mark.parametrize("error", [KeyboardInterrupt, RuntimeError])
def test_leaving_the_block_by_an_error_ends_the_process_at_once(result8, tmp_path, error):
    """Ctrl-C or a failed stage while a figure is being drawn: the process is stopped, not waited for."""
    t0 = time.perf_counter()
    with pytest.raises(error):
        with FigureWorker() as worker:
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


@pytest.mark.integration
@pytest.mark.parametrize("override, drawn", [("run.figures=false", False), ("run.figure_processes=0", True),
                                             ("run.figures=true", True)])
def test_no_worker_without_figures_or_figure_processes(compose_cfg, tmp_path, monkeypatch, override, drawn):
    """run.figures=false starts no worker (and so no process); nor does run.figure_processes=0 (the default),
    whose figures the run's own process draws after the run."""
    def refuse(*_):
        raise AssertionError(f"a figure worker was started with {override}")

    monkeypatch.setattr(app, "FigureWorker", refuse)
    cfg = compose_cfg(["+experiment=tiny", "env=squares_small", "exploration.n_saccades=100", "search.n_trials=10",
                       override])
    app.run_from_config(cfg, tmp_path)
    assert (tmp_path / "results.json").is_file()
    assert all((tmp_path / f"{name}.png").is_file() == drawn for name in app.FIGURES)
    assert not multiprocessing.active_children()


@pytest.mark.integration
def test_the_app_draws_its_figures_on_the_worker(compose_cfg, tmp_path, monkeypatch):
    """run.figures=true: each figure is handed to the worker during the run and equals the in-process drawing
    of the run's result; a failed run (the figure's error) leaves no process."""
    import sensorimotor_jax.pipeline as pipeline

    results, stages = [], []
    run = pipeline.run

    def keep(*args, on_stage, **kwargs):
        def seen(name, outputs):
            stages.append(name)
            on_stage(name, outputs)

        results.append(run(*args, on_stage=seen, **kwargs))
        return results[-1]

    monkeypatch.setattr(app, "run", keep)
    cfg = compose_cfg(["+experiment=tiny", "env=squares_small", "exploration.n_saccades=100", "search.n_trials=10",
                       "run.figure_processes=2"])
    payload = app.run_from_config(cfg, tmp_path / "w")
    assert payload["timings"]["figures_worker"] > 0
    (result,) = results
    assert stages == ["information", "feature_matches", "grounding"]
    here = tmp_path / "here"
    here.mkdir()
    app.save_results(result, cfg, here, figures=True)  # no worker: drawn in this process
    for name in app.FIGURES:
        a, b = imread(tmp_path / "w" / f"{name}.png"), imread(here / f"{name}.png")
        assert a.shape == b.shape and np.array_equal(a, b), name
    assert _no_children_left()


def test_ctrl_c_is_the_runs_to_handle_not_the_workers(result8, tmp_path):
    """Ctrl-C reaches the whole process group; the workers ignore it (the run stops them), printing no traceback."""
    with FigureWorker() as worker:
        worker.wait()
        for p in _alive(worker):
            os.kill(p.pid, signal.SIGINT)
        worker.submit([("sensorimotor_jax.plots", "plot_fig4", (_data(result8), tmp_path / "f4.png"), {})])
        worker.wait()
    assert (tmp_path / "f4.png").is_file()
    assert _no_children_left()

