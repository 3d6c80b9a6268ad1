"""Each stage's own peak memory, and estimate_stage_memory's prediction of it."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from sensorimotor_jax import memory, pipeline

MIB = 2**20


def test_stage_peak_is_the_stages_own_and_peak_so_far_never_falls():
    """A stage that allocates little reports its own small peak after one that allocated much;
    the peak so far keeps the large one."""
    if not pipeline.reset_peak_rss():
        pytest.skip("no /proc/self/clear_refs here: a stage's peak is the peak so far (documented)")
    timed = memory.StageTimer(stage_peaks=True)
    with timed("big"):
        big = np.ones(300 * MIB // 8)  # written: resident
        del big
    with timed("small"):
        small = np.ones(MIB // 8)
        del small
    assert timed.stage_peak_rss_mib["big"] - timed.stage_peak_rss_mib["small"] > 250
    assert timed.peak_rss_mib["small"] >= timed.peak_rss_mib["big"] >= timed.stage_peak_rss_mib["big"]
    assert pipeline.peak_rss_mib() >= timed.peak_rss_mib["big"]
    assert memory.StageTimer().stage_peak_rss_mib is None  # off by default: the kernel's mark is left alone


def test_a_stage_beside_another_takes_its_peaks_and_its_place():
    timed = memory.StageTimer(stage_peaks=True)
    for name in ("a", "b", "c"):
        with timed(name):
            pass
    timed.beside("s", 0.25, within="b")
    assert list(timed.timings) == list(timed.peak_rss_mib) == list(timed.stage_peak_rss_mib) == ["a", "s", "b", "c"]
    assert timed.timings["s"] == 0.25
    assert timed.peak_rss_mib["s"] == timed.peak_rss_mib["b"]
    assert timed.stage_peak_rss_mib["s"] == timed.stage_peak_rss_mib["b"]


# The measured run, in a child process: once to compile its programs, then again, measured from
# its start. MALLOC_MMAP_THRESHOLD_ fixes glibc's mmap threshold, so that a freed large array goes
# back to the OS at once: otherwise the heap keeps what the first run freed and the second reuses
# it, hiding tens of MiB of a stage's need (measured: the same stage 46 then 29 MiB above its start).
CHILD = textwrap.dedent("""
    import functools, json, sys
    import jax
    from sensorimotor_jax import pipeline
    from sensorimotor_jax.environment import squares_environment
    from sensorimotor_jax.retina import layout_from_lists

    spec = json.loads(sys.argv[1])
    config = pipeline.ExperimentConfig(
        layout=layout_from_lists(*spec["layout"]),
        environment=functools.partial(squares_environment, **spec["env"]), **spec["config"])
    out = []
    for kw in spec["options"]:
        options = pipeline.RunOptions(**kw)
        for _ in range(2):
            pipeline.release_free_memory()
            pipeline.reset_peak_rss()
            base = pipeline.peak_rss_since_reset_mib()
            result = pipeline.run(config, jax.random.key(0), options=options, progress_bar=False)
            peaks = {k: v - base for k, v in result.stage_peak_rss_mib.items()}
            del result
        out.append({"peaks": peaks, "n_slabs": -(-48 // pipeline.table_rows(config, options))})
    print(json.dumps(out))
""")

# The paper's 7x7 retina with every saccade (Q = 48, S = 860); each knob sized so that its stage
# holds 50 to 150 MiB (the table 1.1 GiB). Not the two streamed configs that estimate_stage_memory's factors were
# fitted on (its one-table terms were read off this config's table run).
SPEC = {
    "layout": [7, 12, [1, 2, 3, 6], [60, 30, 20, 10]],
    "env": {"size": 256, "n_squares": 40, "min_side": 2, "max_side": 30},
    "config": {"saccades": "all", "n_environments": 2, "n_saccades": 20_000, "chunk_size": 15_000,
               "kmeans_samples": 20_000, "search_trials": 3000, "n_fixations": 10_000},
    # Streamed over 16 slabs of 3 saccades; then in one (Q, S, S) table (1.1 GiB at 32 bytes a cell).
    "options": [{"counts_memory_gb": 0.075, "stage_peaks": True}, {"counts_memory_gb": 2.0, "stage_peaks": True}],
}
# Below this a stage's increment is allocator and runtime noise (the environments' ~1 MiB; the
# search's policy and trial record): the error is checked in MiB instead.
FLOOR_MIB = 16


def _config(options: dict):
    import functools

    from sensorimotor_jax.environment import squares_environment
    from sensorimotor_jax.retina import layout_from_lists

    config = pipeline.ExperimentConfig(layout=layout_from_lists(*SPEC["layout"]),
                                       environment=functools.partial(squares_environment, **SPEC["env"]),
                                       **SPEC["config"])
    return config, pipeline.RunOptions(**options)


@pytest.mark.slow  # about 90 s: the child compiles every program once before the measured run
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="a stage's own peak needs /proc/self/clear_refs")
def test_estimate_stage_memory_predicts_each_stages_measured_peak():
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536", "PYTHONPATH": os.pathsep.join(
        [os.path.dirname(os.path.dirname(pipeline.__file__)), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-c", CHILD, json.dumps(SPEC)], env=env, capture_output=True, text=True,
                         timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    runs = json.loads(out.stdout.strip().splitlines()[-1])
    assert [r["n_slabs"] for r in runs] == [16, 1]  # streamed, then one table
    for options, child in zip(SPEC["options"], runs, strict=True):
        config, opts = _config(options)
        predicted = {k: v / MIB for k, v in pipeline.estimate_stage_memory(config, options=opts).items()}
        measured = child["peaks"]
        assert list(measured) == list(predicted)
        assert max(measured.values()) > 100  # well above the noise
        report = {k: (round(predicted[k], 1), round(measured[k], 1)) for k in predicted}
        print(f"counts_memory_gb={options['counts_memory_gb']}: stage: (predicted, measured) MiB", report)  # -s
        for stage, p in predicted.items():
            m = measured[stage]
            bound = 0.25 * m if p >= FLOOR_MIB else FLOOR_MIB
            assert abs(p - m) <= bound, f"{stage}: predicted {p:.1f} MiB, measured {m:.1f} MiB ({options}); {report}"


def test_app_records_stage_peaks_when_asked(tmp_path):
    """run.stage_peaks=true: results.json has each stage's own peak (the figures' too), none above
    the peak so far; the peaks so far still never fall (the reset itself: the test above)."""
    out = tmp_path / "run"
    env = dict(os.environ, MPLBACKEND="Agg")
    proc = subprocess.run([sys.executable, "-m", "sensorimotor_jax", "+experiment=tiny", "env=squares_small",
                           "exploration.n_saccades=2000", "run.stage_peaks=true", f"hydra.run.dir={out}"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())
    so_far, own = res["peak_rss_mib"], res["stage_peak_rss_mib"]
    assert list(own) == list(so_far) == ["environments", "kmeans", "exploration", "information", "search",
                                         "grounding", "figures"]
    assert all(50 < own[k] <= so_far[k] + 1e-6 for k in own)
    assert all(a <= b for a, b in zip(list(so_far.values()), list(so_far.values())[1:]))
