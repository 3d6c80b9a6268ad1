"""Checkpoints: a run killed with SIGKILL resumes and gives the counts of an uninterrupted run."""

import errno
import json
import os
import signal
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from sensorimotor_jax.app import hydra_message
from sensorimotor_jax.checkpoint import (
    CHECKPOINT_NAME,
    CHECKPOINT_VERSION,
    CheckpointMismatch,
    CheckpointWriter,
    load_checkpoint,
    save_checkpoint,
)
from sensorimotor_jax.counts import counter
from sensorimotor_jax.exploration import Progress
from sensorimotor_jax.model_file import FileWriteError, ModelFileError, atomic_savez, load_model
from sensorimotor_jax.retina import RetinaLayout

ARGS = ["+experiment=tiny", "env=squares_small", "run.figures=false", "exploration.n_saccades=30000",
        "exploration.chunk_size=250", "run.checkpoint_every=1"]


def _cmd(run_dir, *extra):
    return [sys.executable, "-m", "sensorimotor_jax", *ARGS, *extra, f"hydra.run.dir={run_dir}"]


def _env():
    return dict(os.environ, MPLBACKEND="Agg")


@pytest.mark.integration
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
        written_by = json.loads(str(z["config_json"]))
    assert progress < (2, 0)  # really interrupted mid-exploration
    # A real checkpoint passes every check, those of the keyword arguments too.
    tiny = OmegaConf.load(Path(__file__).resolve().parent.parent / "conf" / "experiment" / "tiny.yaml")
    layout = RetinaLayout(tiny.retina.grid, tiny.retina.rf_size, tuple(tiny.retina.decimation),
                          tuple(tiny.retina.n_states))
    restored, _ = load_checkpoint(killed, written_by, layout=layout, n_motors=8,
                                  n_environments=tiny.exploration.n_environments, n_saccades=30000, chunk_size=250)
    assert (restored.env, restored.chunk) == progress

    # Resumed on another counting kernel and without state maps (run.* keys are outside the fingerprint):
    # the int64 totals of the checkpoint are restored onto a scatter counter.
    resumed = subprocess.run(_cmd(killed, "run.counts_backend=scatter", "run.state_map=false"), env=_env(),
                             capture_output=True, text=True, timeout=600)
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


N_STATES = (2, 3)


def _totals(rng, n_saccades, q=2, n_states=N_STATES, weight=None):
    """(Q, S, S) int64 counts of random transitions, by a NumPy loop over RF pairs (the reference)."""
    off = np.concatenate([[0], np.cumsum(n_states)[:-1]])
    pre = rng.integers(0, n_states, (n_saccades, len(n_states)))
    post = rng.integers(0, n_states, (n_saccades, len(n_states)))
    motor = rng.integers(0, q, n_saccades)
    w = np.ones(n_saccades, np.int64) if weight is None else np.asarray(weight, np.int64)
    s = sum(n_states)
    total = np.zeros((q, s, s), np.int64)
    for a in range(len(n_states)):
        for b in range(len(n_states)):
            np.add.at(total, (motor, off[a] + pre[:, a], off[b] + post[:, b]), w)
    return total, int(w.sum())


def _progress(env, chunk, total, n_seen):
    """A Progress as pipeline.run hands it to a checkpoint: its counts are the int64 totals."""
    return Progress(env, chunk, np.array(total, np.int64), n_seen // 3, 2 * n_seen)


def _n_seen(total, n_states=N_STATES):
    """The saccades in loaded totals, through a counter (as a resumed run sees them)."""
    c = counter(n_states, total.shape[0], backend="numba")
    return c.n_seen(c.restore(total))


def _as_version(run_dir, version, words=None, high=None):
    """Rewrite a checkpoint as an older version: 1 holds int64 "counts"; 2 the int32 words
    "counts_low" and "counts_high" (value = high * 2^30 + low; ``words`` gives them, else they are
    split from the totals). Version 2 wrote no high words before the first carry: ``high`` says
    whether to write them (None: when any is nonzero)."""
    path = run_dir / CHECKPOINT_NAME
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    total = arrays.pop("counts").astype(np.int64)
    arrays["checkpoint_version"] = np.int64(version)
    if version == 1:
        arrays["counts"] = total
    else:
        low, hi = words if words is not None else (total & (2**30 - 1), total >> 30)
        arrays["counts_low"] = np.asarray(low, np.int32)
        if high or (high is None and np.asarray(hi).any()):
            arrays["counts_high"] = np.asarray(hi, np.int32)
    atomic_savez(path, arrays)


def test_background_writer_leaves_the_last_checkpoint(tmp_path, rng):
    config = {"seed": 1}
    protos = tuple(rng.standard_normal((1, n, 4)).astype(np.float32) for n in N_STATES)  # 2 layers of 1 RF
    totals = [_totals(rng, 50 + 10 * i) for i in range(3)]
    with CheckpointWriter(tmp_path, config, N_STATES) as writer:
        for i, (total, n) in enumerate(totals):
            progress = _progress(0, i, total, n)
            writer.save(progress, protos)
            progress.counts[:] = -1  # the caller may reuse its buffers at once: save() copied them
    progress, restored = load_checkpoint(tmp_path, config)
    assert (progress.env, progress.chunk, progress.n_views) == (0, 2, 2 * totals[-1][1])
    assert isinstance(progress.counts, np.ndarray) and progress.counts.dtype == np.int64
    np.testing.assert_array_equal(progress.counts, totals[-1][0])
    assert _n_seen(progress.counts) == totals[-1][1]
    for a, b in zip(restored, protos, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not list(tmp_path.glob("*.tmp"))


def test_the_writers_reused_buffer_never_changes_a_write_in_flight(tmp_path, rng, monkeypatch):
    """Each save copies the totals into one buffer, kept between saves: the next save waits for the
    write before copying, so every write holds its own totals, whatever their dtype."""
    import sensorimotor_jax.checkpoint as checkpoint

    written, write = [], checkpoint.atomic_savez

    def slow(path, arrays):
        time.sleep(0.3)  # the next save() comes while this one is still being written
        written.append(arrays["counts"].copy())
        write(path, arrays)

    monkeypatch.setattr(checkpoint, "atomic_savez", slow)
    totals = [_totals(rng, 40 + 10 * i) for i in range(4)]
    with CheckpointWriter(tmp_path, {"seed": 1}, N_STATES) as writer:
        for i, (total, n) in enumerate(totals):
            counts = total.astype(np.int32) if i % 2 else total  # int32 (narrow) and int64 totals
            writer.save(Progress(0, i, counts, n // 3, 2 * n), ())
    assert len(written) == len(totals)
    for got, (total, _) in zip(written, totals, strict=True):
        np.testing.assert_array_equal(got, total)
    np.testing.assert_array_equal(load_checkpoint(tmp_path, {"seed": 1})[0].counts, totals[-1][0])


def test_background_writer_raises_a_failed_write(tmp_path, rng):
    writer = CheckpointWriter(tmp_path / "missing" / "dir", {"seed": 1}, N_STATES)
    writer.save(_progress(0, 0, *_totals(rng, 9)), ())
    with pytest.raises(FileWriteError, match="cannot write .*checkpoint.npz") as info:
        writer.wait()
    assert info.value.errno == errno.ENOENT
    writer.wait()  # the error is raised once


def test_a_full_disk_keeps_the_previous_checkpoint(tmp_path, rng, monkeypatch):
    """Issue 10, defect 11: ENOSPC while writing a checkpoint is one clear error; the last good one survives."""
    config = {"seed": 1}
    first, second = _totals(rng, 40), _totals(rng, 80)
    writer = CheckpointWriter(tmp_path, config, N_STATES)
    writer.save(_progress(0, 1, *first), ())
    writer.wait()

    def enospc(_fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", enospc)
    writer.save(_progress(0, 2, *second), ())
    with pytest.raises(FileWriteError) as info:
        writer.save(_progress(0, 3, *second), ())  # the next save raises the failed one
    assert info.value.errno == errno.ENOSPC and "No space left on device" in str(info.value)
    writer.wait()
    monkeypatch.undo()
    progress, _ = load_checkpoint(tmp_path, config)
    assert progress.chunk == 1
    np.testing.assert_array_equal(progress.counts, first[0])
    assert sorted(p.name for p in tmp_path.iterdir()) == [CHECKPOINT_NAME]


def test_version_3_holds_the_totals_in_the_narrowest_integers(tmp_path, rng):
    config = {"seed": 2}
    total, n = _totals(rng, 30)
    save_checkpoint(tmp_path, _progress(1, 4, total, n), (), config, N_STATES)
    with np.load(tmp_path / CHECKPOINT_NAME) as z:
        assert int(z["checkpoint_version"]) == CHECKPOINT_VERSION == 3
        assert z["counts"].dtype == np.int32 and not any(k.startswith("counts_") for k in z.files)
        np.testing.assert_array_equal(z["counts"], total)
    progress, _ = load_checkpoint(tmp_path, config)
    assert progress.counts.dtype == np.int64
    np.testing.assert_array_equal(progress.counts, total)
    # 2^31 - 1 is the largest int32; one more needs int64.
    for top, dtype in ((2**31 - 1, np.int32), (2**31, np.int64)):
        big = total.copy()
        big[0, 0, 0] = top
        save_checkpoint(tmp_path, _progress(1, 4, big, n), (), config, N_STATES)
        with np.load(tmp_path / CHECKPOINT_NAME) as z:
            assert z["counts"].dtype == dtype, top
            np.testing.assert_array_equal(z["counts"], big)


@pytest.mark.parametrize("counts, match", [
    (np.zeros((2, 5, 5), np.float64), "integer totals"),
    (np.zeros((2, 4, 4), np.int64), r"S = sum\(n_states\) = 5"),
    (np.zeros((5, 5), np.int64), r"\(Q, S, S\)"),
    (counter((2, 3), 2, backend="numba").init(), "got a CountsState"),
], ids=["float", "other-S", "2d", "a-state"])
def test_save_refuses_what_is_not_the_totals(tmp_path, counts, match):
    with pytest.raises(ValueError, match=match):
        save_checkpoint(tmp_path, Progress(0, 0, counts, 0, 0), (), {"seed": 1}, N_STATES)
    with pytest.raises(ValueError, match=match):
        CheckpointWriter(tmp_path, {"seed": 1}, N_STATES).save(Progress(0, 0, counts, 0, 0), ())
    assert not (tmp_path / CHECKPOINT_NAME).exists()


def test_totals_past_the_carry_and_version_1_and_2_files_restore_exactly(tmp_path, rng):
    config = {"seed": 2}
    weight = rng.integers(1, 50, 30)
    weight[7] = 3 * 2**31 + 7  # needs the high word
    total, n = _totals(rng, 30, weight=weight)
    save_checkpoint(tmp_path, _progress(1, 4, total, n), (), config, N_STATES)
    with np.load(tmp_path / CHECKPOINT_NAME) as z:
        assert z["counts"].dtype == np.int64
    progress, _ = load_checkpoint(tmp_path, config)
    np.testing.assert_array_equal(progress.counts, total)
    assert _n_seen(progress.counts) == n
    # A version-2 checkpoint (the accumulator's int32 words) is still read.
    _as_version(tmp_path, 2)
    with np.load(tmp_path / CHECKPOINT_NAME) as z:
        assert z["counts_low"].dtype == z["counts_high"].dtype == np.int32 and "counts" not in z
    progress, _ = load_checkpoint(tmp_path, config)
    assert progress.counts.dtype == np.int64
    np.testing.assert_array_equal(progress.counts, total)
    # A version-1 checkpoint (int64 totals) is still read.
    save_checkpoint(tmp_path, _progress(1, 4, total, n), (), config, N_STATES)
    _as_version(tmp_path, 1)
    progress, _ = load_checkpoint(tmp_path, config)
    np.testing.assert_array_equal(progress.counts, total)
    # A version-2 checkpoint written before the first carry has no high words.
    small, n = _totals(rng, 30)
    save_checkpoint(tmp_path, _progress(1, 4, small, n), (), config, N_STATES)
    _as_version(tmp_path, 2)
    with np.load(tmp_path / CHECKPOINT_NAME) as z:
        assert "counts_high" not in z
    progress, _ = load_checkpoint(tmp_path, config)
    np.testing.assert_array_equal(progress.counts, small)


def test_low_words_past_2_30_are_valid(tmp_path):
    """Between carries the low word holds up to 2^31 - 2: a loader that wants it below 2^30 refuses real
    runs. The totals of such a state (version 3), and its words as a version-2 file, load exactly."""
    c = counter(N_STATES, 2, backend="numba")
    one = np.zeros((1, 2), np.int32)
    state = c.update(c.init(), one, one, np.zeros(1, np.int32), weight=np.array([2**30 - 1]))
    state = c.update(state, one, one, np.zeros(1, np.int32), weight=np.array([2**29]))
    assert np.asarray(state.low).max() > 2**30 and not np.asarray(state.high).any()  # no carry yet
    n = 2**30 - 1 + 2**29
    expect = np.zeros((2, 5, 5), np.int64)
    for a, b in [(0, 0), (0, 2), (2, 0), (2, 2)]:
        expect[0, a, b] = n
    save_checkpoint(tmp_path, Progress(0, 1, c.total(state), 0, 2 * n), (), {"seed": 3}, N_STATES)
    progress, _ = load_checkpoint(tmp_path, {"seed": 3})
    np.testing.assert_array_equal(progress.counts, expect)
    _as_version(tmp_path, 2, words=(np.asarray(state.low), np.asarray(state.high)))
    with np.load(tmp_path / CHECKPOINT_NAME) as z:
        assert z["counts_low"].max() > 2**30
    progress, _ = load_checkpoint(tmp_path, {"seed": 3})
    np.testing.assert_array_equal(progress.counts, expect)


# ------------------------------------------------------------------ issue 10, defects 2b and 12: invalid checkpoints
@pytest.fixture
def saved(tmp_path, rng):
    """A valid checkpoint of a 3x3 retina (2 layers: 1 RF of 3 states, 8 RFs of 2), 8 saccades, 2 chunks done."""
    layout = RetinaLayout(grid=3, rf_size=2, decimation=(1, 2), n_states=(3, 2))
    protos = (rng.standard_normal((1, 3, 4)).astype(np.float32), rng.standard_normal((8, 2, 1)).astype(np.float32))
    total, n = _totals(rng, 2 * 50, q=8, n_states=layout.rf_n_states)
    config = {"seed": 4}
    save_checkpoint(tmp_path, _progress(0, 2, total, n), protos, config, layout.rf_n_states)
    schedule = {"n_environments": 2, "n_saccades": 120, "chunk_size": 50}
    return tmp_path, config, layout, schedule


@pytest.fixture
def saved_v2(saved):
    """The same checkpoint as a version-2 file, with its int32 low and (zero) high words, as version 2
    wrote them after a carry that left every cell below 2^30."""
    _as_version(saved[0], 2, high=True)
    with np.load(saved[0] / CHECKPOINT_NAME) as z:
        assert "counts_high" in z and "counts" not in z
    return saved


def _rewrite(run_dir, **changes):
    path = run_dir / CHECKPOINT_NAME
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v(arrays[k]) if callable(v) else v
    atomic_savez(path, arrays)


def _neg(x):
    x = x.copy()
    x.flat[3] = -1
    return x


def _nan(x):
    x = x.astype(np.float32)
    x.flat[0] = np.nan
    return x


BAD_CHECKPOINTS = {  # name -> (member changes, expected message)
    "counts of fewer states": ({"counts": lambda x: x[:, :-1, :-1]}, r"counts has shape \(8, 18, 18\)"),
    "counts of another Q": ({"counts": lambda x: x[:5]}, "counts of 5 saccades; this run has 8"),
    "float counts": ({"counts": lambda x: x - 0.5}, "counts must be an integer"),
    "negative count": ({"counts": _neg}, "counts holds -1"),
    "inconsistent blocks": ({"counts": lambda x: x + np.eye(19, dtype=np.int32)}, "counts are inconsistent"),
    "missing counts": ({"counts": None}, "missing array 'counts'"),
    "version 2 words in version 3": ({"counts_low": np.zeros((8, 19, 19), np.int32)}, "unexpected array 'counts_low'"),
    "n_states shorter": ({"n_states": lambda x: x[:-1]}, "does not match this run's retina"),
    "n_states of another retina": ({"n_states": lambda x: np.sort(x)[::-1].copy()}, "does not match this run's retina"),
    "n_states zero": ({"n_states": lambda x: x * 0}, "n_states holds 0"),
    "env as a string": ({"env": np.asarray("0")}, "env must be an integer"),
    "chunk as an array": ({"chunk": np.array([2])}, r"chunk has shape \(1,\)"),
    "negative env": ({"env": np.int64(-1)}, "env holds -1"),
    "env past the run": ({"env": np.int64(3)}, "outside this run's 2 environments"),
    "chunk past the run": ({"chunk": np.int64(3)}, "outside this run's 2 environments of 3 chunks"),
    "chunk that does not fit the counts": ({"chunk": np.int64(1)}, "counts of 100 saccades, but 50 come before"),
    "n_views of other counts": ({"n_views": lambda x: x + 2}, "n_views = 202"),
    "n_uniform past n_views": ({"n_uniform": np.int64(10**6)}, "n_uniform = 1000000"),
    "NaN prototypes": ({"prototypes_1": _nan}, "prototypes_1 holds nan"),
    "prototypes of another shape": ({"prototypes_1": lambda x: x[:, :1]}, "prototypes_1 has shape"),
    "prototypes of one layer": ({"prototypes_1": None}, "prototypes of 1 layers"),
    "missing env": ({"env": None}, "missing array 'env'"),
    "object member": ({"n_views": np.array([1, "a"], dtype=object)}, "dtype object"),
    "extra member": ({"junk": np.zeros(10**6, np.uint8)}, "unexpected array 'junk'"),
    "unknown version": ({"checkpoint_version": np.int64(7)}, "unknown checkpoint version 7"),
}


BAD_V2_CHECKPOINTS = {  # the same for the int32 words of a version-2 file
    "counts of fewer states": ({"counts_low": lambda x: x[:, :-1, :-1]}, r"counts_low has shape \(8, 18, 18\)"),
    "counts of another Q": ({"counts_low": lambda x: x[:5]}, "counts of 5 saccades; this run has 8"),
    "high words of another shape": ({"counts_high": np.zeros((8, 3, 3), np.int32)}, "counts_high has shape"),
    "float counts": ({"counts_low": lambda x: x - 0.5}, "counts_low must be an integer"),
    "negative low word": ({"counts_low": _neg}, "counts_low holds -1"),
    "negative high word": ({"counts_high": _neg}, "counts_high holds -1"),
    "inconsistent blocks": ({"counts_low": lambda x: x + np.eye(19, dtype=np.int32)}, "counts are inconsistent"),
    "missing low words": ({"counts_low": None}, "missing array 'counts_low'"),
    "version 3 counts in version 2": ({"counts": np.zeros((8, 19, 19), np.int32)}, "unexpected array 'counts'"),
}


def _refused_with_a_fix(run_dir, config, layout, schedule, changes, message):
    _rewrite(run_dir, **changes)
    with pytest.raises(ModelFileError, match=message) as info:
        load_checkpoint(run_dir, config, layout=layout, n_motors=8, **schedule)
    text = str(info.value)
    assert text.startswith(str(run_dir / CHECKPOINT_NAME))
    assert text.endswith("Delete this checkpoint to start over, or use another run dir.")
    assert hydra_message(text).endswith("or use another hydra.run.dir.")  # as the app says it
    assert "model file" not in text and "\n" not in text


@pytest.mark.parametrize("case", list(BAD_CHECKPOINTS))
def test_invalid_checkpoints_are_refused_with_a_fix(saved, case):
    _refused_with_a_fix(*saved, *BAD_CHECKPOINTS[case])


@pytest.mark.parametrize("case", list(BAD_V2_CHECKPOINTS))
def test_invalid_version_2_checkpoints_are_refused_with_a_fix(saved_v2, case):
    _refused_with_a_fix(*saved_v2, *BAD_V2_CHECKPOINTS[case])


def test_a_valid_version_2_checkpoint_loads(saved_v2):
    run_dir, config, layout, schedule = saved_v2
    with np.load(run_dir / CHECKPOINT_NAME) as z:
        expect = z["counts_low"].astype(np.int64) + (z["counts_high"].astype(np.int64) << 30)
    progress, _ = load_checkpoint(run_dir, config, layout=layout, n_motors=8, **schedule)
    assert (progress.env, progress.chunk, progress.n_views) == (0, 2, 200)
    np.testing.assert_array_equal(progress.counts, expect)


@pytest.mark.parametrize("changes, message", [
    ({"counts": lambda x: x[:, :-1, :-1]}, "counts has shape"),
    ({"n_states": lambda x: x[:-1]}, "counts has shape"),
    ({"prototypes_1": lambda x: x[:5]}, "do not fit n_states"),
    ({"counts": lambda x: x + np.eye(19, dtype=np.int32)}, "counts are inconsistent"),
    ({"n_views": lambda x: x - 2}, "n_views = 198"),
], ids=["counts", "n_states", "prototypes", "blocks", "n_views"])
def test_internal_consistency_is_checked_without_the_keywords(saved, changes, message):
    """Without layout, n_motors or the schedule, n_states still fixes the counts' and prototypes' shapes."""
    run_dir, config, _, _ = saved
    _rewrite(run_dir, **changes)
    with pytest.raises(ModelFileError, match=message):
        load_checkpoint(run_dir, config)


@pytest.mark.parametrize("cut", [0.5, 0.95])
def test_a_corrupt_checkpoint_says_checkpoint_and_how_to_fix(saved, cut):
    """Issue 10, defect 12: the message named the model file and did not say to delete the checkpoint."""
    run_dir, config, layout, _ = saved
    path = run_dir / CHECKPOINT_NAME
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * cut)])
    with pytest.raises(ModelFileError) as info:
        load_checkpoint(run_dir, config, layout=layout)
    text = str(info.value)
    assert text.startswith(f"{path}: not a readable checkpoint (truncated or corrupt?)")
    assert text.endswith("Delete this checkpoint to start over, or use another run dir.")
    assert hydra_message(text).endswith("or use another hydra.run.dir.")  # as the app says it
    assert "model file" not in text


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs on this platform")
def test_a_fifo_checkpoint_is_refused(tmp_path):
    os.mkfifo(tmp_path / CHECKPOINT_NAME)
    errors = []

    def load():
        try:
            load_checkpoint(tmp_path, {"seed": 0})
        except ModelFileError as e:
            errors.append(str(e))

    thread = threading.Thread(target=load, daemon=True)  # the old loader blocked in open() for ever
    thread.start()
    thread.join(10)
    assert not thread.is_alive(), "load_checkpoint waited on a FIFO"
    assert errors and "not a regular file (a FIFO)" in errors[0] and "Delete this checkpoint" in errors[0]


def test_another_config_is_still_a_mismatch(saved):
    run_dir, config, layout, schedule = saved
    with pytest.raises(CheckpointMismatch, match="seed: 4 -> 5"):
        load_checkpoint(run_dir, {"seed": 5}, layout=layout, n_motors=8, **schedule)
    _rewrite(run_dir, config_json=np.asarray("{not json"))
    with pytest.raises(CheckpointMismatch, match="unknown change"):
        load_checkpoint(run_dir, {"seed": 5})


def test_the_schedule_keywords_come_together(saved):
    run_dir, config, _, _ = saved
    with pytest.raises(ValueError, match="all of n_environments, n_saccades and chunk_size"):
        load_checkpoint(run_dir, config, n_environments=2)


def test_a_valid_checkpoint_passes_every_check(saved, rng):
    run_dir, config, layout, schedule = saved
    progress, protos = load_checkpoint(run_dir, config, layout=layout, n_motors=8, **schedule)
    assert (progress.env, progress.chunk, progress.n_views) == (0, 2, 200)
    assert [p.shape for p in protos] == [(1, 3, 4), (8, 2, 1)]
    # The end of the last environment is a valid position too.
    total, n = _totals(rng, 2 * 120, q=8, n_states=layout.rf_n_states)
    save_checkpoint(run_dir, _progress(2, 0, total, n), protos, config, layout.rf_n_states)
    progress, _ = load_checkpoint(run_dir, config, layout=layout, n_motors=8, **schedule)
    np.testing.assert_array_equal(progress.counts, total)


def test_a_zip_with_an_unreadable_member_is_a_model_file_error(saved):
    run_dir, config, _, _ = saved
    path = run_dir / CHECKPOINT_NAME
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("counts.npy")
    data[info.header_offset + 30 + len(info.filename) + 200] ^= 0xFF  # a bit flip in the data: bad CRC
    path.write_bytes(bytes(data))
    with pytest.raises(ModelFileError, match="CRC"):
        load_checkpoint(run_dir, config)


WORLD = '''
import jax
import jax.numpy as jnp
import numpy as np


def pick(key, *, path):
    """One of the images of ``path``, read when traced, drawn by the key."""
    images = np.load(path)
    return jnp.asarray(images)[jax.random.randint(key, (), 0, len(images))]
'''


def _killed_after_the_first_checkpoint(app, cfg, run_dir, monkeypatch) -> None:
    """Run the app on ``cfg`` in ``run_dir`` and kill it right after its first checkpoint."""

    class Stop(Exception):
        pass

    save = CheckpointWriter.save

    def save_then_stop(self, *args):
        save(self, *args)
        raise Stop

    monkeypatch.setattr(CheckpointWriter, "save", save_then_stop)
    with pytest.raises(Stop):
        app.run_from_config(cfg, run_dir)
    monkeypatch.setattr(CheckpointWriter, "save", save)


@pytest.mark.integration
def test_a_resume_after_the_images_changed_is_refused(tmp_path, rng, compose_cfg, monkeypatch):
    """The same configuration, a generator whose file now holds other images: the checkpoint's
    counts are of the old images, so the resume is refused and the error says so."""
    from omegaconf import open_dict

    from sensorimotor_jax import app

    (tmp_path / "ckpt_world.py").write_text(WORLD)
    monkeypatch.syspath_prepend(str(tmp_path))
    images = tmp_path / "images.npy"
    np.save(images, rng.integers(0, 256, (3, 128, 128), dtype=np.uint8))
    cfg = compose_cfg(["+experiment=tiny", "env=squares_small", "run.figures=false", "run.checkpoint_every=1",
                       "exploration.n_saccades=4000", "exploration.chunk_size=1000", "kmeans.n_samples=1000",
                       "kmeans.max_iter=5", "exploration.n_fixations=100", "search.n_trials=10"])
    with open_dict(cfg):
        cfg.env.generator = {"_target_": "ckpt_world.pick", "_partial_": True, "path": str(images)}

    run_dir = tmp_path / "run"
    _killed_after_the_first_checkpoint(app, cfg, run_dir, monkeypatch)
    assert (run_dir / CHECKPOINT_NAME).exists()
    written = np.load(images)
    written[:, 64, 64] ^= 0xFF  # one pixel of every image
    np.save(images, written)
    with pytest.raises(CheckpointMismatch, match="explored other images") as e:
        app.run_from_config(cfg, run_dir)
    assert "explored_images_sha256" in str(e.value) and "delete the checkpoint" in str(e.value)
    assert not (run_dir / "results.json").exists()


def test_a_resume_after_a_folder_s_files_changed_is_refused(tmp_path, rng, compose_cfg, monkeypatch):
    """env=folder: one pixel of one file changes between the kill and the resume; the checkpoint's
    counts are of the old images, so the resume is refused and the error says so."""
    from PIL import Image

    from sensorimotor_jax import app

    folder = tmp_path / "images"
    folder.mkdir()
    images = rng.integers(0, 256, (2, 70, 90), dtype=np.uint8)
    for i, image in enumerate(images):
        Image.fromarray(image).save(folder / f"{i}.png")
    cfg = compose_cfg(["+experiment=tiny", "env=folder", f"env.path={folder}", "exploration.n_environments=null",
                       "run.figures=false", "run.checkpoint_every=1", "exploration.n_saccades=2000",
                       "exploration.chunk_size=1000", "kmeans.n_samples=1000", "kmeans.max_iter=5",
                       "exploration.n_fixations=100", "search.n_trials=10"])

    run_dir = tmp_path / "run"
    _killed_after_the_first_checkpoint(app, cfg, run_dir, monkeypatch)
    images[1, 30, 40] ^= 0xFF
    Image.fromarray(images[1]).save(folder / "1.png")
    with pytest.raises(CheckpointMismatch, match="explored other images") as e:
        app.run_from_config(cfg, run_dir)
    assert "explored_images_sha256" in str(e.value)
    assert not (run_dir / "results.json").exists()
