"""One module per benchmark stage, each with one entry function ``bench(ctx, timer)``.

``bench`` times the stage's library functions against their baseline in the
:class:`~benchmarks.timing.StageTimer` ``timer`` (which collects the rows), reads and hands
over shared inputs through the :class:`~benchmarks.context.Context` ``ctx``, and returns a
dict of extra results to save under the stage's name (or None).
"""

from __future__ import annotations

import importlib

STAGES = ("environments", "kmeans", "exploration", "counts", "information", "search", "grounding", "end_to_end",
          "sweep")


def entry(stage: str):
    """The ``bench`` function of ``stage`` (one of :data:`STAGES`)."""
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; choose from {STAGES}.")
    return importlib.import_module(f"benchmarks.stages.{stage}").bench
