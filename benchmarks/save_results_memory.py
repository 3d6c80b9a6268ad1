"""The resident memory that ``app.save_results`` adds, per writer and figure, on a finished run's outputs.

Rebuilds a :class:`~sensorimotor_jax.pipeline.RunResult` from a run dir (model.npz, results.json, the
counts store, ``.hydra/config.yaml``; read only, nothing is written there), then measures, each from a
fresh high-water mark (``/proc/self/clear_refs``), the peak RSS above the RSS before it of: the model
file, each figure, results.json, and the whole ``save_results`` (the model on its thread beside the
figures). The visual-field maps are not saved by a run: noisy true RF positions stand in (the figure
is (A, 2) points). A run's figures read the blocks it kept in memory; the store does not hold them, so
by default any block read is random counts of its shape (``--counts store`` reads the store: one
saccade's whole chunk per block, minutes for Fig. 4 at 21x21).

    PYTHONPATH=$PWD python benchmarks/save_results_memory.py /work/wt/r21/t21b [--only json,model,...]

At 21x21 with every saccade (MI 342 MB, 2.5M coupling rows, results.json 112 MB), 2 shared cores: model
+16 MiB, fig3 +190, fig4 +205 (~10^4 artists), features and maps +15 each; results.json +846 MiB by
``json.dumps(indent=2).encode()`` (step json_dumps), +1 by ``atomic_write_json`` (step json); the whole
``save_results`` +1109 MiB before, +249 after.
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np


def _status(key: str) -> float:
    """/proc/self/status ``key`` (VmRSS, VmHWM) in MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    raise KeyError(key)


def measure(name: str, fn) -> tuple[float, float]:
    """Run ``fn()``; print and return (peak RSS above the RSS before, seconds)."""
    from sensorimotor_jax.pipeline import release_free_memory

    gc.collect()  # an earlier step's garbage (a figure's reference cycles) is not this one's
    release_free_memory()
    Path("/proc/self/clear_refs").write_text("5")  # VmHWM := VmRSS
    base = _status("VmRSS")
    t0 = time.perf_counter()
    fn()
    seconds = time.perf_counter() - t0
    added = _status("VmHWM") - base
    print(f"{name:>16}: +{added:7.0f} MiB peak over {base:6.0f} MiB, {seconds:6.1f} s", flush=True)
    return added, seconds


class _KeptBlocks:
    """A (Q, S, S) int32 array-like whose every read is fresh random counts of the shape read: what
    a run's kept blocks cost the figures (no chunk of the store is read); ``store.root``: the store's path."""

    def __init__(self, shape, root: Path):
        self.shape, self.dtype = tuple(shape), np.dtype(np.int32)
        self.store = SimpleNamespace(root=str(root))
        self._rng = np.random.default_rng(0)

    def __getitem__(self, key):
        key = key if isinstance(key, tuple) else (key,)
        dims = [len(range(*k.indices(n))) for k, n in zip(key, self.shape) if isinstance(k, slice)]
        return self._rng.integers(0, 1000, dims + list(self.shape[len(key):]), dtype=np.int32)


def load_run(run_dir: Path, store: bool = False):
    """(RunResult, cfg, results.json payload) of a finished streamed run in ``run_dir``."""
    import zarr
    from omegaconf import OmegaConf

    from sensorimotor_jax.app import experiment_config, run_options
    from sensorimotor_jax.counts_store import StoreRecord
    from sensorimotor_jax.pipeline import RunResult
    from sensorimotor_jax.sensor import Sensor
    from sensorimotor_jax.streaming import StreamedCounts

    cfg = OmegaConf.load(run_dir / ".hydra" / "config.yaml")
    config = experiment_config(cfg)
    layout = config.layout
    payload = json.loads((run_dir / "results.json").read_text())
    with np.load(run_dir / "model.npz") as z:
        n_layers = len(layout.n_states)
        record = StoreRecord(str(z["counts_run_id"]), z["counts_digest"], z["counts_totals"])
        sensor = Sensor(z["alpha"], z["beta"], tuple(z[f"perm_{i}"] for i in range(n_layers)))
        prototypes = tuple(z[f"prototypes_{i}"] for i in range(n_layers))
        saccades, mi = z["saccades"], z["mutual_information"]
    array = zarr.open_array(str(run_dir / "counts.zarr"), mode="r")
    if not store:
        array = _KeptBlocks(array.shape, run_dir / "counts.zarr")
    counts = StreamedCounts(array, layout.rf_n_states, record=record)
    rng = np.random.default_rng(0)
    true = np.asarray(layout.rf_rowcol, np.float64)
    maps = {f"{name}_map": SimpleNamespace(positions=true + rng.normal(0.0, 0.05, true.shape))
            for name in ("structure", "continuity")}
    summary = {**payload["metrics"], "per_layer_pair": payload["feature_match_per_layer_pair"]}
    grounding = {"feature_matches": SimpleNamespace(summary=summary), **maps}
    result = RunResult(config, saccades, sensor, prototypes, counts, mi, None, payload["metrics"],
                       payload["timings"], SimpleNamespace(names=payload["world"]["images"]),
                       options=run_options(cfg), coupling_graph=payload["coupling_graph"], grounding=grounding,
                       peak_rss_mib=payload["peak_rss_mib"])
    return result, cfg, payload


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--only", default="model,fig3,fig4,features,maps,json,save_results",
                        help="comma-separated steps")
    parser.add_argument("--counts", choices=("kept", "store"), default="kept",
                        help="blocks read by the figures: random (as if kept in memory), or from the store")
    args = parser.parse_args(argv)
    steps = args.only.split(",")

    from sensorimotor_jax import app, plots
    from sensorimotor_jax.feature_plots import plot_feature_matches
    from sensorimotor_jax.model_file import Model, atomic_write, atomic_write_json, save_model

    result, cfg, payload = load_run(args.run_dir, store=args.counts == "store")
    print(f"loaded {args.run_dir}: MI {result.mutual_information.shape}, "
          f"{len(result.coupling_graph)} coupling rows; RSS {_status('VmRSS'):.0f} MiB", flush=True)
    with tempfile.TemporaryDirectory(prefix="save_results_memory-") as tmp:
        out = Path(tmp)
        model = Model(result.config.layout, result.saccades, result.sensor, result.prototypes, result.counts,
                      result.mutual_information)
        todo = {
            "model": lambda: save_model(out / "model.npz", model),
            "fig3": lambda: plots.plot_fig3(result, out / "fig3.png", title="squares"),
            "fig4": lambda: plots.plot_fig4(result, out / "fig4.png"),
            "features": lambda: plot_feature_matches(result.grounding["feature_matches"], out / "f.png"),
            "maps": lambda: plots.plot_visual_field_maps(result, out / "fig_maps.png"),
            "json": lambda: atomic_write_json(out / "results.json", payload),
            "json_dumps": lambda: atomic_write(out / "results.json",  # what save_results did before
                                               lambda f: f.write(json.dumps(payload, indent=2).encode())),
            "save_results": lambda: app.save_results(result, cfg, out),
        }
        for step in steps:
            measure(step, todo[step])
    return 0


if __name__ == "__main__":
    sys.exit(main())
