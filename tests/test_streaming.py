"""Streaming over saccades: the spool, the slab counting, the counts store and a streamed run.

Every count is compared with an independent reference (``np.add.at`` over the rows) on
fresh random inputs; a streamed run is compared with the same run holding one table.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from sensorimotor_jax.counts_store import CountsStoreError, create_counts_store, open_counts_store
from sensorimotor_jax.streaming import (
    BYTES_PER_CELL,
    KeptBlocks,
    Spool,
    StreamedCounts,
    blocks_fit_in_memory,
    choose_slab_size,
    count_slabs,
    kept_blocks_bound,
    slab_memory,
)


def _reference(pre, post, motor, weight, n_states, q):
    """(Q, S, S) int64 counts by np.add.at over every (row, a, b)."""
    off = np.concatenate([[0], np.cumsum(n_states)[:-1]])
    s = sum(n_states)
    out = np.zeros((q, s, s), np.int64)
    rows, cols = pre + off, post + off
    for a in range(len(n_states)):
        for b in range(len(n_states)):
            np.add.at(out, (motor, rows[:, a], cols[:, b]), weight)
    return out


def _random_rows(rng, n_states, q, t):
    pre = np.stack([rng.integers(0, n, t) for n in n_states], axis=1).astype(np.int32)
    post = np.stack([rng.integers(0, n, t) for n in n_states], axis=1).astype(np.int32)
    return pre, post, rng.integers(0, q, t).astype(np.int32)


@pytest.mark.parametrize("slab_size", [1, 3, 7])
@pytest.mark.parametrize("backend", ["numba", "scatter"])
def test_slab_counts_match_a_reference_for_any_slab_size(tmp_path, slab_size, backend):
    rng = np.random.default_rng(slab_size)
    n_states, q = (5, 3, 4, 2), 7
    spool = Spool(tmp_path / f"spool_{backend}", n_states, q, slab_size)
    state = spool.init()
    batches = []
    for i in range(4):  # unweighted, weighted, padded batches
        pre, post, motor = _random_rows(rng, n_states, q, 300 + 17 * i)
        if i == 1:
            weight = rng.integers(0, 1000, len(motor)).astype(np.int32)
            state = spool.update(state, pre, post, motor, weight=weight)
        elif i == 2:  # the last 50 rows are padding: motor = Q, never written
            motor[-50:] = q
            state = spool.update(state, pre, post, motor, validate=False, n_valid=len(motor) - 50)
            pre, post, motor = pre[:-50], post[:-50], motor[:-50]
            weight = np.ones(len(motor), np.int64)
        else:
            state = spool.update(state, pre, post, motor)
            weight = np.ones(len(motor), np.int64)
        batches.append((pre, post, motor, weight))
    pre, post, motor, weight = (np.concatenate(x) for x in zip(*batches))
    expect = _reference(pre, post, motor, weight.astype(np.int64), n_states, q)
    assert spool.n_seen(state) == int(weight.sum())
    got = np.zeros_like(expect)
    seen, tables = [], []
    for q0, q1, table in count_slabs(spool, state, backend=backend):
        assert table.shape == (slab_size, sum(n_states), sum(n_states))
        assert table.dtype == np.int32  # no count near 2^31: the low words, a third of int64's bytes
        assert not table[q1 - q0 :].any(), "padding saccades of the last slab hold counts"
        tables.append(table)  # kept: a later slab must not write into an earlier one's table
        seen.append((q0, q1))
    for (q0, q1), table in zip(seen, tables, strict=True):
        got[q0:q1] = table[: q1 - q0]
    assert seen == [(k, min(q, k + slab_size)) for k in range(0, q, slab_size)]
    np.testing.assert_array_equal(got, expect)


def test_a_slab_after_a_carry_starts_from_zero(tmp_path):
    # count_slabs zeroes one host state between slabs: a slab whose totals carried into the
    # high words (three updates of 2^30 - 1) must leave nothing in the next slab's table.
    n_states, big = (2, 3), 2**30 - 1
    spool = Spool(tmp_path, n_states, 3, 1)
    state = spool.init()
    pre = np.array([[1, 2], [1, 2], [1, 2], [0, 1], [1, 0]], np.int32)
    post = np.array([[0, 1], [0, 1], [0, 1], [1, 2], [0, 0]], np.int32)
    motor, weight = np.array([0, 0, 0, 1, 2], np.int32), np.array([big, big, big, 3, 1], np.int32)
    state = spool.update(state, pre, post, motor, weight=weight)
    expect = _reference(pre, post, motor, weight.astype(np.int64), n_states, 3)
    got = [table for _, _, table in count_slabs(spool, state, backend="numba", block=1)]
    assert got[0].max() == 3 * big  # past int32: carried into the high words
    np.testing.assert_array_equal(np.concatenate(got), expect)


def test_spool_refuses_bad_input_like_a_counter(tmp_path):
    spool = Spool(tmp_path, (3, 2), 4, 2)
    state = spool.init()
    pre = np.zeros((5, 2), np.int32)
    with pytest.raises(ValueError, match=r"pre\[1, 0\] = 3 is out of range"):
        spool.update(state, np.array([[0, 0], [3, 0], [0, 0], [0, 0], [0, 0]]), pre, np.zeros(5, np.int32))
    with pytest.raises(ValueError, match=r"motor\[0\] = 4 is out of range"):
        spool.update(state, pre, pre, np.array([4, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="slab_size"):
        Spool(tmp_path, (3, 2), 4, 5)


def test_slab_size_follows_the_memory_formula():
    s = 1000
    assert slab_memory(3, s) == 3 * s * s * BYTES_PER_CELL
    assert choose_slab_size(100, s, slab_memory(7, s)) == 7
    assert choose_slab_size(100, s, slab_memory(7, s) - 1) == 6
    assert choose_slab_size(100, s, 1) == 1  # at least one saccade
    assert choose_slab_size(5, s, 10**15) == 5  # at most Q


def test_store_round_trip_and_block_reads(tmp_path):
    rng = np.random.default_rng(0)
    n_states, q = (4, 3, 2), 5
    s = sum(n_states)
    table = rng.integers(0, 50, (q, s, s)).astype(np.int32)
    store = create_counts_store(tmp_path / "counts.zarr", n_states, q, np.int32)
    store[:] = table
    array, stored = open_counts_store(tmp_path / "counts.zarr", n_states=n_states, n_motors=q)
    assert stored == n_states
    off = np.concatenate([[0], np.cumsum(n_states)])
    kept = {(1, 0, 2): table[1, off[0] : off[1], off[2] : off[3]].copy()}
    counts = StreamedCounts(array, n_states, kept)
    assert counts.shape == (q, s, s) and counts.ndim == 3
    for qq in range(q):
        for a in range(3):
            for b in range(3):
                np.testing.assert_array_equal(counts[qq, off[a] : off[a + 1], off[b] : off[b + 1]],
                                              table[qq, off[a] : off[a + 1], off[b] : off[b + 1]])
    assert counts[1, off[0] : off[1], off[2] : off[3]] is kept[1, 0, 2]  # served from memory
    np.testing.assert_array_equal(counts[:, 1:3, :], table[:, 1:3, :])  # any other read goes to the store
    np.testing.assert_array_equal(np.asarray(counts), table)


def test_store_reads_one_chunk_per_saccade(tmp_path):
    n_states, q = (3, 3), 4
    create_counts_store(tmp_path / "c.zarr", n_states, q)
    files = sorted(p.relative_to(tmp_path / "c.zarr") for p in (tmp_path / "c.zarr").rglob("*") if p.is_file())
    array, _ = open_counts_store(tmp_path / "c.zarr")
    array_w = create_counts_store(tmp_path / "d.zarr", n_states, q)
    array_w[2] = np.ones((6, 6), np.int64)
    chunks = [p for p in (tmp_path / "d.zarr").rglob("*") if p.is_file() and p.name != "zarr.json"]
    assert len(chunks) == 1, chunks  # writing saccade 2 touched its chunk only
    assert array.chunks == (1, 6, 6) and files == [type(files[0])("zarr.json")]


def _corrupt(path, edit):
    meta = json.loads((path / "zarr.json").read_text())
    edit(meta)
    (path / "zarr.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("edit, message", [
    (lambda m: m["attributes"].pop("sensorimotor_jax"), "not a counts store of format version"),
    (lambda m: m["attributes"]["sensorimotor_jax"].update(format_version=99), "format version"),
    (lambda m: m["attributes"]["sensorimotor_jax"].update(n_states=[3, -1]), "n_states must be"),
    (lambda m: m["chunk_grid"]["configuration"].update(chunk_shape=[2, 6, 6]), "one chunk per saccade"),
    (lambda m: m.update(data_type="float32"), "counts are integers"),
    (lambda m: m["codecs"].append({"name": "crc32c"}), "codecs"),
])
def test_a_bad_store_is_refused_with_a_message(tmp_path, edit, message):
    path = tmp_path / "counts.zarr"
    create_counts_store(path, (3, 3), 4)
    _corrupt(path, edit)
    with pytest.raises(CountsStoreError, match=message):
        open_counts_store(path)


def test_store_values_are_checked_on_request(tmp_path):
    path = tmp_path / "counts.zarr"
    store = create_counts_store(path, (2, 2), 2)
    table = np.zeros((2, 4, 4), np.int64)
    table[:, [0, 0, 2, 2], [0, 2, 0, 2]] = 5  # every block of each saccade sums to 5
    store[:] = table
    open_counts_store(path, check_values=True)
    store[1, 0, 0] = -1
    with pytest.raises(CountsStoreError, match="negative"):
        open_counts_store(path, check_values=True)
    store[1, 0, 0] = 6
    with pytest.raises(CountsStoreError, match="block"):
        open_counts_store(path, check_values=True)
    with pytest.raises(CountsStoreError, match="do not match"):
        open_counts_store(path, n_states=(3, 1))
    with pytest.raises(CountsStoreError, match="no counts store"):
        open_counts_store(tmp_path / "missing.zarr")


# ------------------------------------------------------------------ a streamed run
def _close_metrics(a: dict, b: dict) -> None:
    """Discrete metrics equal; MI-valued ones within float32 rounding (the programs' shapes differ)."""
    assert a.keys() == b.keys()
    for k, v in a.items():
        if isinstance(v, float):
            assert b[k] == pytest.approx(v, rel=1e-5, abs=1e-9), k
        else:
            assert b[k] == v, k


@pytest.mark.parametrize("state_map", [False, True])
@pytest.mark.integration
def test_a_streamed_run_gives_the_counts_and_metrics_of_one_table(tmp_path, state_map):
    import jax
    from test_pipeline import tiny_config

    from sensorimotor_jax import run
    from sensorimotor_jax.model_file import Model, load_model, save_model
    from sensorimotor_jax.pipeline import RunOptions, table_rows

    config = tiny_config(n_saccades=3000, chunk_size=1000, search_trials=100, n_fixations=500)
    s = config.layout.total_states
    whole = run(config, jax.random.key(1), options=RunOptions(state_map=state_map), progress_bar=False)
    options = RunOptions(state_map=state_map, counts_memory_gb=slab_memory(3, s) / 2**30, work_dir=str(tmp_path))
    assert table_rows(config, options) == 3  # 8 saccades in slabs of 3, 3, 2
    streamed = run(config, jax.random.key(1), options=options, prototypes=whole.prototypes, progress_bar=False)
    assert isinstance(streamed.counts, StreamedCounts)
    # The slab takes the whole allowance: the kept blocks went to a file, and their bound holds.
    blocks = streamed.counts.blocks
    assert blocks.on_disk and 0 < blocks.nbytes <= kept_blocks_bound(config.layout.rf_n_states, 8)
    np.testing.assert_array_equal(np.asarray(streamed.counts), whole.counts)
    np.testing.assert_allclose(streamed.mutual_information, whole.mutual_information, rtol=0, atol=1e-6)
    for name in ("g", "dof", "nmi_miller_madow"):
        np.testing.assert_allclose(getattr(streamed.statistics, name), getattr(whole.statistics, name), rtol=1e-5,
                                   atol=1e-6)
    _close_metrics(whole.metrics, streamed.metrics)
    assert not (tmp_path / "spool").exists(), "the spool outlived the counting"
    # The statistics live in the store beside the counts, tied to them by the run id.
    from sensorimotor_jax.statistics_store import open_statistics_store

    stored = open_statistics_store(tmp_path / "statistics.zarr", counts_run_id=streamed.counts.record.run_id)
    for name in stored._fields:
        np.testing.assert_array_equal(np.asarray(getattr(stored, name)), np.asarray(getattr(streamed.statistics, name)))
    # The model file names the store; loading it checks the store and reads blocks lazily.
    model = Model(config.layout, streamed.saccades, streamed.sensor, streamed.prototypes, streamed.counts,
                  streamed.mutual_information)
    save_model(tmp_path / "model.npz", model)
    loaded = load_model(tmp_path / "model.npz")
    assert isinstance(loaded.counts, StreamedCounts)
    np.testing.assert_array_equal(np.asarray(loaded.counts), whole.counts)
    (tmp_path / "counts.zarr" / "zarr.json").unlink()
    from sensorimotor_jax.model_file import ModelFileError

    with pytest.raises(ModelFileError, match="counts_store"):
        load_model(tmp_path / "model.npz")


def test_kept_blocks_read_the_same_from_memory_and_from_their_file(tmp_path):
    import gc
    import threading

    rng = np.random.default_rng(0)
    blocks = {(q, a, b): rng.integers(0, 2**31 - 1, (rng.integers(1, 9), rng.integers(1, 9)), dtype=np.int32)
              for q, a, b in rng.integers(0, 6, (60, 3)).tolist()}
    blocks[(9, 0, 0)] = rng.integers(0, 2**40, (3, 4), dtype=np.int64)
    held, spilled = KeptBlocks(), KeptBlocks(tmp_path)
    assert not held.on_disk and spilled.on_disk
    for key, block in blocks.items():
        for kept in (held, spilled):
            kept[key] = block[:, ::-1][:, ::-1]  # a strided view: stored as a copy
    block[...] = -1  # the source is reused (the next slab): no kept block changes (block: the last one)
    spilled.setdefault((9, 0, 0), np.zeros((1, 1), np.int32))  # present: kept as it was
    for kept in (held, spilled):
        assert len(kept) == len(blocks) and (1, 2, 3) not in kept
        assert kept.nbytes == sum(b.nbytes for b in blocks.values())
    for key in blocks:
        np.testing.assert_array_equal(spilled[key], held[key])
        assert spilled[key].dtype == held[key].dtype
    assert (held[(9, 0, 0)] != -1).any()
    # Reads from several threads at once (the figures and the model file's writer) agree.
    errors = []

    def read(kept):
        try:
            for key in list(blocks) * 20:
                np.testing.assert_array_equal(kept[key], held[key])
        except AssertionError as e:
            errors.append(e)

    threads = [threading.Thread(target=read, args=(spilled,)) for _ in range(4)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    assert not errors
    # The file has no name in the directory, and goes with the object.
    assert list(tmp_path.iterdir()) == []
    import weakref

    file = weakref.ref(spilled._file)
    del spilled, kept
    gc.collect()
    assert file() is None


def test_kept_blocks_go_to_a_file_exactly_when_they_do_not_fit_beside_the_slab():
    n_states, q = (60, 30, 30, 20), 48
    bound, slab = kept_blocks_bound(n_states, q), slab_memory(2, sum(n_states))
    n = np.array(n_states)
    assert bound == 4 * (q * np.sum(n * (n + 2 * 60)) + np.sum(n) * 60 + 3 * 60**2)  # as documented
    assert blocks_fit_in_memory(n_states, q, 2, bound + slab)
    assert not blocks_fit_in_memory(n_states, q, 2, bound + slab - 1)


class _Stop(Exception):
    pass


def test_a_streamed_run_resumes_from_its_checkpoint_after_a_kill(tmp_path):
    """Killed after its second report, with a half-written record left in a bucket, a streamed
    run resumes from the checkpoint's spool state and counts exactly what one run counts."""
    import jax
    from test_pipeline import tiny_config

    from sensorimotor_jax import run
    from sensorimotor_jax.checkpoint import load_checkpoint, save_checkpoint
    from sensorimotor_jax.pipeline import RunOptions
    from sensorimotor_jax.streaming import SpoolState

    config = tiny_config(n_saccades=3000, chunk_size=1000, search_trials=100, n_fixations=500)
    s = config.layout.total_states
    options = RunOptions(state_map=False, counts_memory_gb=slab_memory(3, s) / 2**30, work_dir=str(tmp_path))
    whole = run(config, jax.random.key(2), options=RunOptions(state_map=False), progress_bar=False)
    n_states = config.layout.rf_n_states

    def kill_after_two(progress, _done, protos, seen=[]):  # noqa: B006
        assert isinstance(progress.counts, SpoolState)
        save_checkpoint(tmp_path, progress, protos, {"seed": 2}, n_states)
        seen.append(1)
        if len(seen) == 2:
            raise _Stop

    with pytest.raises(_Stop):
        run(config, jax.random.key(2), options=options, prototypes=whole.prototypes, on_progress=kill_after_two,
            progress_every=1, progress_bar=False)
    with open(tmp_path / "spool" / "slab_0.rows", "ab") as f:
        f.write(b"\x01" * 7)  # a killed write
    resume, protos = load_checkpoint(tmp_path, {"seed": 2}, layout=config.layout, n_motors=8,
                                     n_environments=config.n_environments, n_saccades=config.n_saccades,
                                     chunk_size=config.chunk_size)
    assert (resume.env, resume.chunk) == (0, 2)
    again = run(config, jax.random.key(2), options=options, resume=resume, prototypes=protos, progress_bar=False)
    np.testing.assert_array_equal(np.asarray(again.counts), whole.counts)
    assert again.metrics["uniform_view_fraction"] == whole.metrics["uniform_view_fraction"]
    # A table checkpoint cannot resume a streamed run, nor the other way round.
    with pytest.raises(ValueError, match="checkpoint holds a table"):
        run(config, jax.random.key(2), options=options, resume=resume._replace(counts=whole.counts),
            prototypes=protos, progress_bar=False)
    with pytest.raises(ValueError, match="checkpoint is of a streamed run"):
        run(config, jax.random.key(2), resume=resume, prototypes=protos, progress_bar=False)


@pytest.mark.parametrize("value", [0, -1.0, float("nan"), float("inf"), "1", True])
def test_a_bad_counts_memory_is_refused_naming_the_key(value):
    from sensorimotor_jax.pipeline import RunOptions, check_options

    with pytest.raises(ValueError, match=r"RunOptions\.counts_memory_gb"):
        check_options(RunOptions(counts_memory_gb=value))


def test_the_memory_estimate_streams_a_table_past_the_allowance():
    """15x15 with every saccade: its table (1.4e9 cells) would need 43 GiB at BYTES_PER_CELL;
    streamed at 1 GiB, the estimate is the slab's and the kept blocks'."""
    from sensorimotor_jax.pipeline import ExperimentConfig, RunOptions, estimate_memory, table_rows
    from sensorimotor_jax.retina import layout_from_lists

    r15 = layout_from_lists(15, 12, [1, 2, 3, 4, 6, 6, 6, 6], [60, 30, 20, 15, 10, 10, 8, 8])
    config = ExperimentConfig(layout=r15, saccades="all")
    key = "ExperimentConfig.layout / saccades (the counts table, or its slab: RunOptions.counts_memory_gb)"
    one = estimate_memory(config, (640, 640), RunOptions(counts_memory_gb=1.0))[key]
    assert table_rows(config, RunOptions(counts_memory_gb=1.0)) == 5
    assert slab_memory(5, 2532) <= one < 2 * 2**30
    whole = estimate_memory(config, (640, 640), RunOptions(counts_memory_gb=100.0))[key]
    assert whole == slab_memory(224, 2532)  # one table: no blocks kept apart


# ------------------------------------------------------------------ the work dir
def _streamed(tmp_path=None):
    from test_pipeline import tiny_config

    from sensorimotor_jax.pipeline import RunOptions

    config = tiny_config(n_saccades=3000, chunk_size=1000, search_trials=100, n_fixations=500)  # as above
    gb = slab_memory(3, config.layout.total_states) / 2**30
    return config, RunOptions(state_map=False, counts_memory_gb=gb, work_dir=None if tmp_path is None else
                              str(tmp_path))


def test_runs_that_share_a_work_dir_never_read_each_others_counts(tmp_path):
    """A second run in a work dir is refused while the first runs (another thread here), and
    while the first's result, which reads its counts from the store there, is alive; the
    first keeps its own counts (against the same run holding one table)."""
    import gc
    import threading

    import jax

    from sensorimotor_jax import run
    from sensorimotor_jax.pipeline import RunOptions
    from sensorimotor_jax.run_dir import RunDirBusy

    config, options = _streamed(tmp_path)
    whole = run(config, jax.random.key(0), options=RunOptions(state_map=False), progress_bar=False)
    started, go, out = threading.Event(), threading.Event(), {}

    def wait_once(*_):
        if not started.is_set():
            started.set()
            assert go.wait(120)

    def first():
        try:
            out["r0"] = run(config, jax.random.key(0), options=options, prototypes=whole.prototypes,
                            on_progress=wait_once, progress_every=1, progress_bar=False)
        except BaseException as e:  # noqa: BLE001 (reported below)
            out["error"] = e
            started.set()

    thread = threading.Thread(target=first)
    thread.start()
    try:
        assert started.wait(120)
        with pytest.raises(RunDirBusy, match=r"RunOptions\.work_dir .* is in use by another run"):
            run(config, jax.random.key(1), options=options, prototypes=whole.prototypes, progress_bar=False)
    finally:
        go.set()
        thread.join()
    assert "error" not in out, out.get("error")
    r0 = out.pop("r0")
    np.testing.assert_array_equal(np.asarray(r0.counts), whole.counts)
    # One after the other: refused while r0 may read its store.
    with pytest.raises(RunDirBusy, match="RunResult reads its counts from the store there"):
        run(config, jax.random.key(1), options=options, prototypes=whole.prototypes, progress_bar=False)
    np.testing.assert_array_equal(np.asarray(r0.counts), whole.counts)
    del r0
    gc.collect()
    assert not (tmp_path / "work.lock").exists()
    r1 = run(config, jax.random.key(1), options=options, prototypes=whole.prototypes, progress_bar=False)
    assert int(np.asarray(r1.counts).sum()) == r1.metrics["n_transitions"] > 0


def _spool_to_a_full_disk(monkeypatch):
    """Every bucket append of a Spool goes to /dev/full (ENOSPC, as a full disk)."""
    import builtins

    from sensorimotor_jax import streaming

    def full_open(path, mode="r", *args, **kwargs):
        return builtins.open("/dev/full" if "a" in mode else path, mode, *args, **kwargs)

    monkeypatch.setattr(streaming, "open", full_open, raising=False)


def test_a_full_disk_while_spooling_names_the_path_and_leaves_no_temporary_dir(tmp_path, monkeypatch):
    import tempfile

    import jax

    from sensorimotor_jax import run

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where run()'s own work dir goes
    _spool_to_a_full_disk(monkeypatch)
    config, options = _streamed()
    with pytest.raises(OSError, match=r"No space left on device.*slab_\d+\.rows") as e:
        run(config, jax.random.key(0), options=options, progress_bar=False)
    assert e.value.filename.startswith(str(tmp_path / "sensorimotor_jax-"))
    assert not list(tmp_path.iterdir()), "the run's temporary work dir outlived its failure"


def test_a_streamed_run_with_a_chunk_past_its_saccades_counts_as_one_chunk(tmp_path):
    """exploration.chunk_size = 10^9 for 3000 saccades (it deadlocked streamed, and ran out of
    memory in one table): the run finishes with the counts of chunk_size = n_saccades."""
    import jax
    from test_pipeline import tiny_config

    from sensorimotor_jax import run
    from sensorimotor_jax.pipeline import RunOptions

    config = tiny_config(n_saccades=3000, chunk_size=3000, search_trials=100, n_fixations=500)
    whole = run(config, jax.random.key(3), options=RunOptions(state_map=False), progress_bar=False)
    s = config.layout.total_states
    options = RunOptions(state_map=False, counts_memory_gb=slab_memory(3, s) / 2**30, work_dir=str(tmp_path))
    long = dataclasses.replace(config, chunk_size=10**9)
    streamed = run(long, jax.random.key(3), options=options, prototypes=whole.prototypes, progress_bar=False)
    np.testing.assert_array_equal(np.asarray(streamed.counts), whole.counts)
    assert streamed.metrics["uniform_view_fraction"] == whole.metrics["uniform_view_fraction"]


@pytest.mark.integration
def test_a_streamed_run_needs_memory_for_a_slab_not_for_the_whole_table(tmp_path, monkeypatch):
    """The point of streaming: a run whose (Q, S, S) table would not fit runs in slabs. (It was
    refused before counting: the full-size counter was built for its kernel's name.)"""
    import jax
    from test_pipeline import tiny_config

    from sensorimotor_jax import counts as counts_module
    from sensorimotor_jax import run
    from sensorimotor_jax.pipeline import RunOptions, table_rows

    config = tiny_config(n_saccades=2000, chunk_size=1000, search_trials=50, n_fixations=200)
    s = config.layout.total_states
    options = RunOptions(counts_memory_gb=slab_memory(2, s) / 2**30, work_dir=str(tmp_path))
    assert table_rows(config, options) == 2
    slab_tables = 2 * 4 * 2 * s * s  # the int32 low and high words of a slab of 2 saccades

    def tables_fit(n_bytes, what, fix, *, host=True):
        if n_bytes > slab_tables:
            raise ValueError(f"{what} would take {n_bytes} bytes; {fix}.")

    monkeypatch.setattr(counts_module, "check_memory", tables_fit)
    result = run(config, jax.random.key(0), options=options, progress_bar=False)
    assert result.counts.shape == (8, s, s) and result.metrics["structure_recovery"] > 0.9
