"""The app's figures, drawn in separate processes while the run's later stages compute.

:class:`FigureWorker` starts its processes (the ``spawn`` context: never a fork of a process
that runs JAX threads) that import the plotting modules while the run starts, then draw
each figure as soon as :meth:`FigureWorker.submit` hands it that figure's data (NumPy
arrays, pickled). :meth:`FigureWorker.wait` returns once every figure is written, raising
the first figure's error as the run's (its own type, e.g. a ValueError), or a
:class:`FigureWorkerError` if the process died. Leaving the ``with`` block always ends the
processes, however the block ends (an error, Ctrl-C).

matplotlib holds the GIL while it draws, so a thread would not overlap the stages; a
process does, on the other core.
"""

from __future__ import annotations

import concurrent.futures
import importlib
import multiprocessing
import resource
import signal
import sys
import time
import types
from concurrent.futures.process import BrokenProcessPool

import jax
import numpy as np

__all__ = ["FigureWorker", "FigureWorkerError", "figure_data", "draw"]

JOIN_TIMEOUT_S = 5.0  # after which a worker that did not stop is killed


class FigureWorkerError(RuntimeError):
    """The figure worker process died (killed, out of memory) before it drew every figure."""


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


def _ignore_interrupts() -> None:
    """Ctrl-C reaches the whole process group: the run stops the workers (``__exit__``), so
    they do not each print a KeyboardInterrupt traceback."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _warm() -> None:
    """Import what the figures need, before their data arrive."""
    importlib.import_module("sensorimotor_jax.plots")
    importlib.import_module("sensorimotor_jax.feature_plots")


PROCESSES = 2  # after the run both cores are free: Fig. 3 on one, the three others on the other


class FigureWorker:
    """``processes`` figure processes; use as a context manager (they end when the block does).
    Each :meth:`submit` goes to the first process free."""

    def __init__(self, processes: int = PROCESSES):
        self._pool = concurrent.futures.ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context("spawn"),
                                                            initializer=_ignore_interrupts)
        self._futures = [self._pool.submit(_warm) for _ in range(processes)]  # starts the processes now
        self.figures: list[str] = []  # names of the figures submitted, for the caller's records
        self.times: dict[str, float] = {}
        self.peak_rss_mib = 0.0

    def __enter__(self) -> FigureWorker:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(kill=exc_type is not None)

    def submit(self, jobs: list[tuple[str, str, tuple, dict]]) -> None:
        """Draw ``jobs`` (see :func:`draw`) when the figures before them are drawn."""
        try:
            self._futures.append(self._pool.submit(draw, jobs))
        except BrokenProcessPool as e:  # told by wait()
            failed = concurrent.futures.Future()
            failed.set_exception(e)
            self._futures.append(failed)

    def wait(self) -> None:
        """Return when every figure submitted is written; raise the first failure.

        Raises:
          FigureWorkerError: if the process died; otherwise a figure's own error, re-raised.
        """
        futures, self._futures = self._futures, []
        try:
            for f in futures:
                try:
                    out = f.result()
                except BrokenProcessPool as e:
                    raise FigureWorkerError(f"the figure worker process died before it drew every figure ({e}); "
                                            f"run again, or draw the figures in the run's own process") from None
                if out is not None:
                    times, peak = out
                    self.times.update(times)
                    self.peak_rss_mib = max(self.peak_rss_mib, peak)
        except BaseException:
            for f in futures:
                f.cancel()
            raise

    def close(self, *, kill: bool = False) -> None:
        """End the process: let it finish its figures, or with ``kill`` stop it now. Either way
        the pool's threads and the process are joined before this returns."""
        processes = list((getattr(self._pool, "_processes", None) or {}).values())  # to stop them for sure
        if kill:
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
