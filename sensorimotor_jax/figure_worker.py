"""The app's figures, drawn by other processes while the run's later stages compute.

:class:`FigureWorker` holds figure processes that import the plotting modules while the run
starts, then draw each figure :meth:`FigureWorker.submit` hands over (NumPy data, pickled),
one figure per process at a time. :meth:`FigureWorker.wait` draws the figures no process has
taken yet in the calling process, beside the workers (so both cores draw at the end of a
run), and returns once every figure is written; it raises the first figure's error as the
run's (its own type, e.g. a ValueError), and draws the figures of a process that died.
Leaving the ``with`` block always ends the processes, however the block ends (an error,
Ctrl-C), and a process whose parent died ends by itself.

Two ways to start them:

- ``spawn`` (the app's N processes): fresh interpreters, each re-importing the app, JAX
  and Hydra (about 1.5 s of CPU each: on 2 cores more than their overlap saves).
- :func:`fork_early`: one process forked by the app's entry point before JAX's runtime or
  any thread has started (``fork`` is unsafe after). It already holds the library's modules
  and imports only matplotlib, on the core that the run's start-up leaves idle. The app's
  default (``auto``) on Linux with 2 or more cores.

matplotlib holds the GIL while it draws, so a thread would not overlap the stages; a
process does, on the other core.
"""

from __future__ import annotations

import collections
import concurrent.futures
import importlib
import io
import logging
import multiprocessing
import os
import resource
import signal
import sys
import threading
import time
import types
from concurrent.futures.process import BrokenProcessPool

import jax
import numpy as np

__all__ = ["FigureWorker", "figure_data", "draw", "fork_early", "take_early", "close_early",
           "fork_is_safe"]

log = logging.getLogger(__name__)

JOIN_TIMEOUT_S = 5.0  # after which a worker that did not stop is killed


def figure_data(config, **fields) -> types.SimpleNamespace:
    """What the figures read of a :class:`~sensorimotor_jax.pipeline.RunResult`, picklable: a
    namespace with ``config.layout`` and ``fields`` (device arrays read onto the host)."""
    return types.SimpleNamespace(config=types.SimpleNamespace(layout=config.layout),
                                 **{k: _host(v) for k, v in fields.items()})


def _host(v):
    """``v`` with its device arrays (also inside a tuple or a NamedTuple such as a Sensor) as NumPy arrays."""
    if isinstance(v, tuple):
        parts = [_host(x) for x in v]
        return type(v)(*parts) if hasattr(v, "_fields") else tuple(parts)
    if isinstance(v, jax.Array):
        return np.asarray(v)
    return v


def draw(jobs: list[tuple[str, str, tuple, dict]]) -> tuple[dict[str, float], float]:
    """Run ``jobs``, each ``(module, function, args, kwargs)`` of a plotting function, in order.

    Returns:
      (seconds per job, keyed ``module.function``; this process's peak resident memory in MiB).
    """
    times = {}
    for module, name, args, kwargs in jobs:
        t0 = time.perf_counter()
        getattr(importlib.import_module(module), name)(*args, **kwargs)
        times[f"{module}.{name}"] = time.perf_counter() - t0
    return times, _peak_rss_mib()


def _peak_rss_mib() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024  # bytes on macOS, KiB on Linux


PARENT_POLL_S = 1.0  # how often a figure process checks that its parent is alive


def _init_process(parent: int) -> None:
    """A figure process's set-up: Ctrl-C is the run's to handle (it reaches the whole process
    group; the run stops the workers, so they do not each print a KeyboardInterrupt
    traceback), and the process ends if its parent dies (killed, so never closing it)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch():
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _warm() -> None:
    """Import what the figures need, and draw a small figure (fonts, mathtext, an image, the
    PNG writer), before their data arrive."""
    importlib.import_module("sensorimotor_jax.plots")
    importlib.import_module("sensorimotor_jax.feature_plots")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(2, 1), dpi=50, layout="constrained")
    ax = fig.subplots()
    fig.colorbar(ax.imshow(np.eye(3), cmap="viridis"), ax=ax).set_label(r"$P(s^b_j\,|\,s^a_i)$")
    ax.set_title("warm", fontsize=7)
    fig.savefig(io.BytesIO(), format="png")


def fork_is_safe() -> bool:
    """Whether this process may ``fork``: POSIX, no thread besides this one started by
    Python, and JAX's runtime (its thread pools) not started."""
    if not hasattr(os, "fork") or threading.active_count() > 1:
        return False
    bridge = sys.modules.get("jax._src.xla_bridge")
    return bridge is None or not getattr(bridge, "_backends", None)


PROCESSES = 2  # after the run both cores are free: Fig. 3 on one, the three others on the other


class FigureWorker:
    """``processes`` figure processes; use as a context manager (they end when the block does).

    ``start_method``: ``"spawn"``, or ``"fork"`` only where :func:`fork_is_safe` (see
    :func:`fork_early`).

    Raises:
      ValueError: ``"fork"`` where it is not safe, or another start method.
    """

    def __init__(self, processes: int = PROCESSES, *, start_method: str = "spawn"):
        if start_method not in ("spawn", "fork"):
            raise ValueError(f"start_method must be 'spawn' or 'fork'; got {start_method!r}.")
        if start_method == "fork" and not fork_is_safe():
            raise ValueError("a figure process can be forked only before JAX's runtime or any other thread has "
                             "started (fork_early, first thing in a program); use start_method='spawn'.")
        self._pool = concurrent.futures.ProcessPoolExecutor(
            processes, mp_context=multiprocessing.get_context(start_method), initializer=_init_process,
            initargs=(os.getpid(),))
        self._processes = processes
        self._futures = [self._pool.submit(_warm) for _ in range(processes)]  # starts the processes now
        self._waiting: collections.deque = collections.deque()  # jobs no process has taken yet
        self._jobs: dict = {}  # a process's future -> its jobs (drawn here if the process dies)
        self._broken = False
        self.times: dict[str, float] = {}  # seconds per job drawn by a worker
        self.times_here: dict[str, float] = {}  # seconds per job that wait() drew in this process
        self.peak_rss_mib = 0.0

    def __enter__(self) -> FigureWorker:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(kill=exc_type is not None)

    def submit(self, jobs: list[tuple[str, str, tuple, dict]]) -> None:
        """Draw ``jobs`` (see :func:`draw`), in order, on the first process free (or, if none
        has taken them by then, in :meth:`wait`)."""
        self._waiting.append(jobs)
        self._feed()

    def _feed(self) -> None:
        """Hand waiting jobs to the processes that have none."""
        busy = sum(not f.done() for f in self._futures)
        while self._waiting and busy < self._processes and not self._broken:
            jobs = self._waiting.popleft()
            try:
                future = self._pool.submit(draw, jobs)
            except BrokenProcessPool as e:
                self._waiting.appendleft(jobs)
                self._lost(e)
                return
            self._futures.append(future)
            self._jobs[future] = jobs
            busy += 1

    def _lost(self, error: BaseException) -> None:
        if not self._broken:
            log.warning("the figure worker process died (%s); this process draws its figures", error)
        self._broken = True

    def _draw_here(self, jobs) -> None:
        times, _ = draw(jobs)
        self.times_here.update(times)

    def wait(self) -> None:
        """Draw here the jobs no process has taken (the last submitted first) while the
        processes draw theirs; return when every figure submitted is written. The figures of a
        process that died (killed, out of memory) are drawn here, with a warning.

        Raises:
          Exception: a figure's own error, re-raised as it is (e.g. a ValueError).
        """
        futures = None
        try:
            while True:
                self._feed()
                if not self._waiting:
                    break
                self._draw_here(self._waiting.pop())
            futures, self._futures = self._futures, []
            for f in futures:
                try:
                    out = f.result()
                except BrokenProcessPool as e:
                    self._lost(e)
                    out = None
                    if f in self._jobs:
                        self._draw_here(self._jobs[f])
                if out is not None:
                    times, peak = out
                    self.times.update(times)
                    self.peak_rss_mib = max(self.peak_rss_mib, peak)
            self._jobs.clear()
        except BaseException:
            self._waiting.clear()
            for f in futures if futures is not None else self._futures:
                f.cancel()
            raise

    def close(self, *, kill: bool = False) -> None:
        """End the process: let it finish its figures, or with ``kill`` stop it now. Either way
        the pool's threads and the process are joined before this returns."""
        processes = list((getattr(self._pool, "_processes", None) or {}).values())  # to stop them for sure
        if kill:
            self._waiting.clear()
            for f in self._futures:
                f.cancel()
            for p in processes:
                p.terminate()
        self._pool.shutdown(wait=True, cancel_futures=kill)
        for p in processes:
            p.join(JOIN_TIMEOUT_S)
            if p.is_alive():
                p.kill()
                p.join()


_early: FigureWorker | None = None


def fork_early() -> FigureWorker | None:
    """Fork one figure process now, for the next :func:`take_early`; call it first thing in a
    program (the app's entry point does), before JAX's runtime or a thread starts.

    Returns the worker, or None (nothing started) where ``fork`` is not the platform's way
    (not Linux), where fewer than 2 cores are this process's (the figures could not overlap
    the run), or where :func:`fork_is_safe` is false.
    """
    global _early
    if _early is None and sys.platform.startswith("linux") and len(os.sched_getaffinity(0)) >= 2 and fork_is_safe():
        _early = FigureWorker(1, start_method="fork")
    return _early


def take_early() -> FigureWorker | None:
    """The worker :func:`fork_early` started, handed over once (the caller closes it), or None."""
    global _early
    worker, _early = _early, None
    return worker


def close_early() -> None:
    """Stop the worker :func:`fork_early` started if no one took it (e.g. a run without figures)."""
    worker = take_early()
    if worker is not None:
        worker.close(kill=True)
