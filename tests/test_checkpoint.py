"""Checkpoints: a run killed with SIGKILL resumes and gives the counts of an uninterrupted run."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from sensorimotor_jax.model_file import load_model

ARGS = ["+experiment=tiny", "env=squares_small", "output.figures=false", "exploration.n_saccades=30000",
        "exploration.chunk_size=250", "exploration.checkpoint_every=1"]


def _cmd(run_dir, *extra):
    return [sys.executable, "-m", "sensorimotor_jax", *ARGS, *extra, f"hydra.run.dir={run_dir}"]


def _env():
    return dict(os.environ, MPLBACKEND="Agg")


def test_kill_and_resume_gives_identical_counts(tmp_path):
    full = tmp_path / "full"
    subprocess.run(_cmd(full), check=True, env=_env(), capture_output=True, timeout=600)

    killed = tmp_path / "killed"
    proc = subprocess.Popen(_cmd(killed), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = killed / "checkpoint.npz"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if ckpt.exists():
            with np.load(ckpt) as z:
                if int(z["env"]) >= 1 or int(z["chunk"]) >= 20:
                    break
        time.sleep(0.005)
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (killed / "results.json").exists()
    with np.load(ckpt) as z:
        progress = (int(z["env"]), int(z["chunk"]))
    assert progress < (2, 0)  # really interrupted mid-exploration

    resumed = subprocess.run(_cmd(killed), env=_env(), capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resuming from" in (killed / "run.log").read_text()
    a, b = load_model(full / "model.npz"), load_model(killed / "model.npz")
    np.testing.assert_array_equal(a.counts, b.counts)
    np.testing.assert_array_equal(a.mutual_information, b.mutual_information)


def test_checkpoint_of_another_config_is_refused(tmp_path):
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(_cmd(run_dir), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = run_dir / "checkpoint.npz"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and not ckpt.exists():
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    if not ckpt.exists():
        pytest.fail("no checkpoint was written before the run ended")
    other = subprocess.run(_cmd(run_dir, "seed=5"), env=_env(), capture_output=True, text=True, timeout=300)
    assert other.returncode != 0
    last = other.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and "another configuration" in last and "seed" in last


def _progress(env, chunk, total):
    from sensorimotor_jax.counts import counts_from_total
    from sensorimotor_jax.exploration import Progress

    return Progress(env, chunk, counts_from_total(total, (2, 3), backend="numba"), 0, 0)


def test_background_writer_leaves_the_last_checkpoint(tmp_path, rng):
    from sensorimotor_jax.checkpoint import CheckpointWriter, load_checkpoint

    config = {"seed": 1}
    protos = (rng.standard_normal((1, 2, 4)).astype(np.float32),)
    totals = [rng.integers(0, 1000, (2, 5, 5)) for _ in range(3)]
    with CheckpointWriter(tmp_path, config) as writer:
        for i, total in enumerate(totals):
            progress = _progress(0, i, total)
            writer.save(progress, protos)
            progress.counts.low[:] = -1  # the caller may reuse its buffers at once: save() copied them
    progress, restored = load_checkpoint(tmp_path, config)
    assert (progress.env, progress.chunk) == (0, 2)
    from sensorimotor_jax.counts import counts_total

    np.testing.assert_array_equal(counts_total(progress.counts), totals[-1])
    np.testing.assert_array_equal(restored[0], protos[0])
    assert not list(tmp_path.glob("*.tmp"))


def test_background_writer_raises_a_failed_write(tmp_path, rng):
    from sensorimotor_jax.checkpoint import CheckpointWriter

    writer = CheckpointWriter(tmp_path / "missing" / "dir", {"seed": 1})
    writer.save(_progress(0, 0, rng.integers(0, 9, (2, 5, 5))), ())
    with pytest.raises(FileNotFoundError):
        writer.wait()
    writer.wait()  # the error is raised once


def test_totals_past_the_carry_and_version_1_files_restore_exactly(tmp_path, rng):
    from sensorimotor_jax.checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint
    from sensorimotor_jax.counts import counts_total
    from sensorimotor_jax.model_file import atomic_savez

    config = {"seed": 2}
    total = rng.integers(0, 1000, (2, 5, 5)).astype(np.int64)
    total[1, 2, 3] = 3 * 2**31 + 7  # needs the high word
    save_checkpoint(tmp_path, _progress(1, 4, total), (), config)
    with np.load(tmp_path / CHECKPOINT_NAME) as z:
        assert z["counts_low"].dtype == np.int32 and "counts_high" in z
        v2 = {k: z[k] for k in z.files}
    progress, _ = load_checkpoint(tmp_path, config)
    np.testing.assert_array_equal(counts_total(progress.counts), total)
    # A version-1 checkpoint (int64 totals) is still read.
    v1 = {k: v for k, v in v2.items() if not k.startswith("counts_")}
    v1.update(checkpoint_version=np.int64(1), counts=total)
    atomic_savez(tmp_path / CHECKPOINT_NAME, v1)
    progress, _ = load_checkpoint(tmp_path, config)
    np.testing.assert_array_equal(counts_total(progress.counts), total)
