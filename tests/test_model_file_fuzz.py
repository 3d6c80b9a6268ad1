"""Fuzz: mutated model files and checkpoints load validly or raise the documented errors, fast, in bounded memory.

A seeded loop mutates valid files of a small layout: truncations, bit flips, overwritten
byte ranges, members replaced by random arrays, values set to extremes, edited ``.npy``
headers (shape, dtype), extra, removed, renamed and duplicated members, non-``.npy``
members, deflated members with flipped bits, and unknown compression methods. The only
allowed outcomes are a result that passes an independent check, or ``ModelFileError``
(and ``CheckpointMismatch`` for checkpoints), each one line, within a time bound per case
and a bound on the growth of the process's peak RSS.
"""

import ast
import io
import math
import random
import resource
import struct
import time
import warnings
import zipfile

import jax
import numpy as np
import pytest

from sensorimotor_jax import RetinaLayout, init_sensor, saccade_set
from sensorimotor_jax.checkpoint import CHECKPOINT_NAME, CheckpointMismatch, load_checkpoint, save_checkpoint
from sensorimotor_jax.counts import counter
from sensorimotor_jax.exploration import Progress
from sensorimotor_jax.model_file import Model, ModelFileError, load_model, save_model

LAYOUT = RetinaLayout(grid=3, rf_size=4, decimation=(1, 2), n_states=(3, 2))  # S = 3 + 8 * 2, d = 16 and 4
N_CASES = 400
MAX_SECONDS_PER_CASE = 5.0  # generous for a loaded CI machine; a case takes milliseconds
MAX_RSS_GROWTH = 200 << 20

DTYPES = ["<i1", "<i4", "<i8", ">i8", "<u8", "<f2", "<f4", "<f8", ">f4", "|b1", "<U3", "<c8", "|O"]
EXTREMES = [-1, -(2**63), 2**63 - 1, 2**31, 10**6, 0.5, -0.5, np.nan, np.inf, -np.inf, 1e30, 2.0]


# ------------------------------------------------------------------ files to mutate
def _valid_model(rng) -> Model:
    lay = LAYOUT
    sac = saccade_set(lay, "layer1")
    s = lay.total_states
    protos = tuple(rng.normal(size=(len(lay.rfs_of_layer[l]), lay.n_states[l], lay.layer_dim(l))).astype(np.float32)
                   for l in range(lay.n_layers))
    counts = rng.integers(0, 1000, size=(len(sac), s, s), dtype=np.int64)
    mi = rng.random((len(sac), lay.n_rf, lay.n_rf)).astype(np.float32)
    return Model(lay, sac, init_sensor(jax.random.key(0), lay), protos, counts, mi)


def _valid_checkpoint(rng, run_dir, config):
    """A checkpoint of 3 chunks of 20 saccades; returns the schedule keywords that fit it."""
    n_states, q = LAYOUT.rf_n_states, len(saccade_set(LAYOUT, "layer1"))
    off = np.concatenate([[0], np.cumsum(n_states)[:-1]])
    t = 60
    pre, post = (rng.integers(0, n_states, (t, len(n_states))) for _ in range(2))
    motor = rng.integers(0, q, t)
    s = sum(n_states)
    total = np.zeros((q, s, s), np.int64)
    for a in range(len(n_states)):
        for b in range(len(n_states)):
            np.add.at(total, (motor, off[a] + pre[:, a], off[b] + post[:, b]), 1)
    progress = Progress(0, 3, total, 7, 2 * t)
    protos = tuple(rng.normal(size=(len(LAYOUT.rfs_of_layer[l]), LAYOUT.n_states[l], LAYOUT.layer_dim(l)))
                   .astype(np.float32) for l in range(LAYOUT.n_layers))
    save_checkpoint(run_dir, progress, protos, config, n_states)
    return {"layout": LAYOUT, "n_motors": q, "n_environments": 2, "n_saccades": 100, "chunk_size": 20}


# ------------------------------------------------------------------ mutations
def _members(data: bytes) -> list[tuple[str, bytes]]:
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        return [(i.filename, z.read(i)) for i in z.infolist()]


def _zip(members, compression=zipfile.ZIP_STORED) -> bytes:
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # duplicate names are one of the mutations
        with zipfile.ZipFile(buf, "w", compression) as z:
            for name, data in members:
                z.writestr(name, data)
    return buf.getvalue()


def _npy(array) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=True)
    return buf.getvalue()


def _npy_header(descr, fortran_order, shape, data: bytes) -> bytes:
    h = f"{{'descr': {descr!r}, 'fortran_order': {fortran_order!r}, 'shape': {shape!r}, }}".encode("latin1")
    h += b" " * (-(10 + len(h) + 1) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(h)) + h + data


def _split_npy(data: bytes):
    """(header dict, array data) of np.save's v1 bytes."""
    n = struct.unpack("<H", data[8:10])[0]
    return ast.literal_eval(data[10 : 10 + n].decode("latin1")), data[10 + n :]


def _random_shape(r: random.Random):
    return tuple(r.choice([0, 1, 2, 3, 8, 19]) for _ in range(r.randrange(4)))


def _random_array(r: random.Random):
    dtype, shape = np.dtype(r.choice(DTYPES)), _random_shape(r)
    if dtype.kind == "O":
        return np.array([1, "a", None], dtype=object)
    if dtype.kind == "U":
        return np.full(shape, "ab", dtype)
    return _set_extreme(r, np.zeros(shape, dtype))


def _set_extreme(r: random.Random, arr: np.ndarray) -> np.ndarray:
    x = arr.copy()
    if x.size and x.dtype.kind in "iuf":
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore")
            try:
                x.flat[r.randrange(x.size)] = r.choice(EXTREMES)
            except (OverflowError, ValueError):  # e.g. NaN or -1 into an unsigned integer
                x.flat[r.randrange(x.size)] = 2 ** (8 * x.dtype.itemsize) - 1 if x.dtype.kind == "u" else -1
    return x


def _mutate_members(r: random.Random, members):
    members = list(members) or [("counts.npy", _npy(_random_array(r)))]
    i = r.randrange(len(members))
    name, data = members[i]
    op = r.choice(["replace", "extreme", "shape", "dtype", "extra", "huge extra", "remove", "rename", "duplicate",
                   "not npy", "swap"])
    if op in ("extreme", "shape", "dtype"):
        try:
            head, raw = _split_npy(data)
            if math.prod(head["shape"]) * np.dtype(head["descr"]).itemsize != len(raw) or op == "extreme" and (
                    np.dtype(head["descr"]).hasobject):
                raise ValueError("not a member np.load could read back")
        except Exception:  # noqa: BLE001 - an earlier mutation broke this member: replace it instead
            op = "replace"
    if op == "replace":
        members[i] = (name, _npy(_random_array(r)))
    elif op == "extreme":
        members[i] = (name, _npy(_set_extreme(r, np.load(io.BytesIO(data)))))
    elif op in ("shape", "dtype"):
        if op == "shape":
            head["shape"] = r.choice([(10**12,), (2**62, 4), (-1,), (), _random_shape(r), head["shape"][::-1]])
        else:
            head["descr"] = r.choice(["<f8", "<i4", "|O", ">i8", "<U2", "|V8", [("a", "<i4")], "<i8", "|u1"])
        members[i] = (name, _npy_header(head["descr"], r.random() < 0.2, head["shape"], raw))
    elif op == "extra":
        members.insert(r.randrange(len(members) + 1), (r.choice(["junk", "counts2", "perm_9", "a/b"]) + ".npy",
                                                       _npy(_random_array(r))))
    elif op == "huge extra":
        members.append(("junk.npy", _npy_header("<i8", False, (10**12,), b"\0" * 80)))
    elif op == "remove":
        del members[i]
    elif op == "rename":
        members[i] = (r.choice([name[:-4] or "x", name + "x", "x" + name, name.upper(), "prototypes_7.npy"]), data)
    elif op == "duplicate":
        members.append((name, _npy(_random_array(r)) if r.random() < 0.5 else data))
    elif op == "not npy":
        members.append((r.choice(["README", "dir/"]), b"hello"))
    else:
        j = r.randrange(len(members))
        members[i], members[j] = (name, members[j][1]), (members[j][0], data)
    return members, op


def _flip_bits(r: random.Random, data: bytes, n: int) -> bytes:
    b = bytearray(data)
    for _ in range(n):
        b[r.randrange(len(b))] ^= 1 << r.randrange(8)
    return bytes(b)


def _set_method(data: bytes, method: int) -> bytes:
    b = bytearray(data)
    for sig, at in ((b"PK\x03\x04", 8), (b"PK\x01\x02", 10)):
        pos = 0
        while (pos := b.find(sig, pos)) >= 0:
            struct.pack_into("<H", b, pos + at, method)
            pos += 4
    return bytes(b)


def _mutate(r: random.Random, valid: bytes) -> tuple[bytes, str]:
    op = r.choice(["truncate", "bits", "overwrite", "members", "members", "members", "members", "deflate bits",
                   "method", "members+bits"])
    if op == "truncate":
        return valid[: r.randrange(len(valid))], op
    if op == "bits":
        return _flip_bits(r, valid, r.choice([1, 2, 8])), op
    if op == "overwrite":
        start = r.randrange(len(valid))
        n = r.randrange(1, 200)
        return valid[:start] + bytes(r.randrange(256) for _ in range(n)) + valid[start + n :], op
    if op == "deflate bits":
        return _flip_bits(r, _zip(_members(valid), zipfile.ZIP_DEFLATED), r.choice([1, 4])), op
    if op == "method":
        return _set_method(valid, r.choice([1, 9, 12, 14, 99, 0xFFFF])), op
    members, what = _mutate_members(r, _members(valid))
    if r.random() < 0.3:
        members, more = _mutate_members(r, members)
        what += "+" + more
    data = _zip(members, r.choice([zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED]))
    if op == "members+bits":
        data = _flip_bits(r, data, 1)
    return data, f"{op}:{what}"


# ------------------------------------------------------------------ independent checks of what loads
def _check_model(m: Model) -> None:
    lay = m.layout
    a = lay.grid**2
    s = sum(lay.n_states[max(abs(rf // lay.grid - lay.grid // 2), abs(rf % lay.grid - lay.grid // 2))]
            for rf in range(a))
    q = len(m.saccades)
    assert m.counts.shape == (q, s, s) and m.counts.dtype == np.int64 and (m.counts >= 0).all()
    assert m.mutual_information.shape == (q, a, a) and m.mutual_information.dtype == np.float32
    assert np.isfinite(m.mutual_information).all() and (0 <= m.mutual_information).all()
    assert (m.mutual_information <= 1).all()
    sac = np.asarray(m.saccades)
    assert sac.shape == (q, 2) and 1 <= q and (np.abs(sac).max(axis=1) >= 1).all()
    assert (np.abs(sac) <= lay.grid // 2).all() and len({tuple(x) for x in sac.tolist()}) == q
    r = lay.grid * lay.rf_size
    for x in (m.sensor.alpha, m.sensor.beta):
        assert np.asarray(x).shape == (r, r) and np.isfinite(np.asarray(x)).all()
    for layer, (proto, perm) in enumerate(zip(m.prototypes, m.sensor.perm, strict=True)):
        d = (lay.rf_size // lay.decimation[layer]) ** 2
        perm = np.asarray(perm)
        assert (np.sort(perm, axis=1) == np.arange(d)).all()
        assert proto.shape == (perm.shape[0], lay.n_states[layer], d) and np.isfinite(proto).all()


def _check_resume(path, result, n_states_expected=None) -> None:
    """A loaded checkpoint (``path``, as loaded into ``result``) is one a run can resume from."""
    progress, protos = result
    total = progress.counts
    with np.load(path) as z:  # it loaded: its n_states passed the checks
        n_states = tuple(int(n) for n in z["n_states"])
    s = sum(n_states)
    assert isinstance(total, np.ndarray) and total.dtype == np.int64
    assert total.ndim == 3 and total.shape[1:] == (s, s) and (total >= 0).all()
    # The run re-homes the totals on its counter (as pipeline.run does on resume).
    c = counter(n_states, total.shape[0], backend="numba")
    np.testing.assert_array_equal(c.total(c.restore(total)), total)
    off = np.concatenate([[0], np.cumsum(n_states)[:-1]]).astype(int)
    blocks = [total[:, off[i] : off[i] + n_states[i], off[j] : off[j] + n_states[j]].sum(axis=(1, 2))
              for i in range(len(n_states)) for j in range(len(n_states))]
    assert all((b == blocks[0]).all() for b in blocks)
    assert progress.n_views == 2 * int(blocks[0].sum()) and 0 <= progress.n_uniform <= progress.n_views
    assert min(progress.env, progress.chunk) >= 0
    assert all(np.isfinite(p).all() and p.ndim == 3 for p in protos)
    if n_states_expected is not None:
        assert n_states == n_states_expected


def _run_cases(valid: bytes, path, load, check, allowed, seed: int) -> dict:
    r = random.Random(seed)
    outcomes: dict[str, int] = {}
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    for case in range(N_CASES):
        data, op = _mutate(r, valid)
        path.write_bytes(data)
        t0 = time.perf_counter()
        try:
            result = load()
        except allowed as e:
            text = str(e)
            assert "\n" not in text and str(path) in text, f"case {case} ({op}): message {text!r}"
            outcome = type(e).__name__
        except Exception as e:  # noqa: BLE001 - any other error is the failure this test looks for
            raise AssertionError(f"case {case} ({op}) raised {type(e).__name__}: {e}") from e
        else:
            check(result)
            outcome = "loaded"
        elapsed = time.perf_counter() - t0
        assert elapsed < MAX_SECONDS_PER_CASE, f"case {case} ({op}) took {elapsed:.1f} s"
        outcomes[outcome] = outcomes.get(outcome, 0) + 1
    growth = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - rss0
    assert growth < MAX_RSS_GROWTH, f"peak RSS grew by {growth / 2**20:.0f} MiB"
    return outcomes


@pytest.mark.parametrize("seed", [0, 1])
def test_mutated_model_files_load_or_raise_model_file_error(tmp_path, seed):
    good = save_model(tmp_path / "good.npz", _valid_model(np.random.default_rng(seed)))
    _check_model(load_model(good))
    path = tmp_path / "model.npz"
    outcomes = _run_cases(good.read_bytes(), path, lambda: load_model(path), _check_model, ModelFileError, seed)
    assert outcomes.get("ModelFileError", 0) > N_CASES // 2, outcomes  # the mutations do reach the checks


@pytest.mark.parametrize("seed", [0, 1])
def test_mutated_checkpoints_resume_or_raise(tmp_path, seed):
    config = {"seed": seed}
    good_dir = tmp_path / "good"
    good_dir.mkdir()
    keywords = _valid_checkpoint(np.random.default_rng(seed), good_dir, config)
    _check_resume(good_dir / CHECKPOINT_NAME, load_checkpoint(good_dir, config, **keywords), LAYOUT.rf_n_states)
    path = tmp_path / CHECKPOINT_NAME
    use_keywords = random.Random(seed + 100)

    def load():
        kw = keywords if use_keywords.random() < 0.5 else {}
        return load_checkpoint(tmp_path, config, **kw)

    outcomes = _run_cases((good_dir / CHECKPOINT_NAME).read_bytes(), path, load,
                          lambda result: _check_resume(path, result),
                          (ModelFileError, CheckpointMismatch), seed)
    assert outcomes.get("ModelFileError", 0) > N_CASES // 2, outcomes
