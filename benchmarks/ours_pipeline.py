"""Fallback end-to-end driver: ``pipeline.run(ExperimentConfig(), key)`` in one process.

Used by the suite only while the Hydra app (``python -m sensorimotor_jax``) is missing or
hydra-core is not installed. Accepts the app's overrides that the suite uses, e.g.
``exploration.n_saccades=10000``, and writes ``result.json`` (timings, metrics) to ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

KEYS = {
    "exploration.n_environments": "n_environments",
    "exploration.n_saccades": "n_saccades",
    "exploration.chunk_size": "chunk_size",
    "kmeans.n_samples": "kmeans_samples",
    "kmeans.max_iter": "kmeans_max_iter",
    "search.n_trials": "search_trials",
    "counts.backend": "counts_backend",
}


def main(argv=None) -> None:
    t_start = time.perf_counter()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("overrides", nargs="*", help="key=value, app-style (see KEYS)")
    args = parser.parse_args(argv)
    import jax

    from sensorimotor_jax.pipeline import ExperimentConfig, run

    fields = {}
    for item in args.overrides:
        k, v = item.split("=", 1)
        fields[KEYS[k]] = v if KEYS[k] == "counts_backend" else int(v)
    config = ExperimentConfig(**fields)
    result = run(config, jax.random.key(args.seed), progress_bar=False)
    timings = dict(result.timings)
    timings["total"] = time.perf_counter() - t_start
    metrics = {k: v for k, v in result.metrics.items() if isinstance(v, int | float)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = {k: v for k, v in dataclasses.asdict(config).items() if isinstance(v, int | float | str)}
    (out / "result.json").write_text(json.dumps({"timings": timings, "metrics": metrics, "config": cfg}, indent=1))
    print(json.dumps({"timings": timings, "metrics": metrics}, indent=1))


if __name__ == "__main__":
    main()
