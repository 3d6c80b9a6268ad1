"""Exactness checks of the kernels against independent NumPy references, on any backend.

* counts: every backend of :func:`transition_counts` (numba, onehot, scatter) and the
  chunked :meth:`Counter.update` path against the blocked NumPy bincount, on random
  states of the paper's layout (the one-hot matrices run on the accelerator when there
  is one);
* MI: jitted float32 :func:`normalized_mutual_information` against float64 NumPy, on the
  counts of a structured random system (RF b copies RF a under some saccades).

``python -m benchmarks.exactness [--t N]``; exits 1 when a check fails.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import lean_numpy_pipeline as lean
from sensorimotor_jax.counts import BACKENDS, counter, transition_counts
from sensorimotor_jax.information import normalized_mutual_information
from sensorimotor_jax.retina import RetinaLayout


def _random_transitions(rng, t, n_states, q, *, coupled=False):
    limits = np.asarray(n_states)
    pre = (rng.random((t, len(n_states))) * limits).astype(np.int32)
    post = (rng.random((t, len(n_states))) * limits).astype(np.int32)
    motor = rng.integers(0, q, t).astype(np.int32)
    if coupled:  # under saccade q, RF b = (a + q + 1) mod A receives a's state (clipped to its range)
        a = np.arange(len(n_states))
        for qq in range(q):
            sel = motor == qq
            b = (a + qq + 1) % len(n_states)
            post[np.ix_(sel, b)] = np.minimum(pre[sel][:, a], limits[b] - 1)
    return pre, post, motor


def check_counts(t: int, seed: int = 0) -> list[dict]:
    layout = RetinaLayout()
    n_states, q = layout.rf_n_states, 8
    rng = np.random.default_rng(seed)
    pre, post, motor = _random_transitions(rng, t, n_states, q)
    ref = lean.blocked_bincount_counts(pre, post, motor, n_states=n_states, n_motors=q)
    out = []
    for backend in [b for b in BACKENDS if b != "auto"] + ["auto"]:
        t0 = time.perf_counter()
        try:
            got = np.asarray(transition_counts(jnp.asarray(pre), jnp.asarray(post), jnp.asarray(motor),
                                               n_states=n_states, n_motors=q, backend=backend), np.int64)
            ok, err = bool(np.array_equal(got, ref)), ""
        except Exception as e:  # noqa: BLE001 - report any failure of a backend
            ok, err = False, f"{type(e).__name__}: {e}"
        out.append({"check": f"transition_counts backend={backend} vs blocked bincount", "T": t, "exact": ok,
                    "seconds": time.perf_counter() - t0, "error": err})
    # The chunked accumulation (Counter.update), uneven chunks, vs one call.
    c = counter(n_states, q)
    state = c.init()
    edges = [0, t // 7, t // 3, t // 2 + 1, t]
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        state = c.update(state, pre[lo:hi], post[lo:hi], motor[lo:hi])
    out.append({"check": f"Counter.update in 4 uneven chunks (backend={c.name}) vs blocked bincount", "T": t,
                "exact": bool(np.array_equal(c.total(state), ref))})
    # Weighted rows (as the pipeline counts distinct saccades), some past one bf16 digit, vs
    # the bincount of the rows repeated.
    tw = max(t // 50, 1)
    weight = rng.integers(0, 40, tw).astype(np.int32)
    weight[: tw // 10] = rng.integers(256, 1000, tw // 10)
    rep = np.repeat(np.arange(tw), weight)
    ref_w = lean.blocked_bincount_counts(pre[rep], post[rep], motor[rep], n_states=n_states, n_motors=q)
    for backend in [b for b in BACKENDS if b != "auto"]:
        try:
            got = np.asarray(transition_counts(pre[:tw], post[:tw], motor[:tw], n_states=n_states, n_motors=q,
                                               backend=backend, weight=weight), np.int64)
            ok, err = bool(np.array_equal(got, ref_w)), ""
        except Exception as e:  # noqa: BLE001 - report any failure of a backend
            ok, err = False, f"{type(e).__name__}: {e}"
        out.append({"check": f"weighted transition_counts backend={backend} vs bincount of repeated rows",
                    "T": tw, "total_weight": int(weight.sum()), "exact": ok, "error": err})
    return out


def check_mi(t: int, seed: int = 1) -> list[dict]:
    layout = RetinaLayout()
    n_states, q = layout.rf_n_states, 8
    rng = np.random.default_rng(seed)
    pre, post, motor = _random_transitions(rng, t, n_states, q, coupled=True)
    counts = lean.blocked_bincount_counts(pre, post, motor, n_states=n_states, n_motors=q)
    ref = lean.mutual_information(counts, n_states)
    fn = jax.jit(functools.partial(normalized_mutual_information, n_states=n_states))
    got = np.asarray(fn(counts.astype(np.float32)), np.float64)
    err = float(np.abs(got - ref).max())
    finite = bool(np.isfinite(got).all())
    # A saccade never performed and an RF that never changes must give 0, not NaN.
    counts0 = counts.copy()
    counts0[1] = 0
    got0 = np.asarray(fn(counts0.astype(np.float32)))
    return [{"check": "normalized_mutual_information float32 vs NumPy float64", "T": t, "max_abs_err": err,
             "coupled_mean": float(ref[ref > 0.3].mean()) if (ref > 0.3).any() else 0.0,
             "exact": err < 1e-4 and finite},
            {"check": "MI of an unperformed saccade is 0 and never NaN", "T": t,
             "exact": bool(np.isfinite(got0).all() and np.all(got0[1] == 0))}]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--t", type=int, default=None, help="transitions (default 2e4 on CPU, 2e5 elsewhere)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    t = args.t or (20_000 if jax.default_backend() == "cpu" else 200_000)
    print(f"[exactness] jax {jax.__version__} on {jax.default_backend()}: {jax.devices()}")
    results = check_counts(t) + check_mi(max(t, 50_000))
    for r in results:
        extra = {k: v for k, v in r.items() if k not in ("check", "exact")}
        print(f"  {'OK  ' if r['exact'] else 'FAIL'} {r['check']}  {json.dumps(extra, default=str)}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    failed = [r for r in results if not r["exact"]]
    print(f"[exactness] {len(results) - len(failed)}/{len(results)} passed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
