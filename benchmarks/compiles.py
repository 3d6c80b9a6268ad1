"""Which call sites compile (or load) XLA programs in one app run, and what each costs.

    python -m benchmarks.compiles [HYDRA_OVERRIDES ...]     # e.g. hydra.run.dir=/tmp/x run.figures=false

Runs ``python -m sensorimotor_jax`` in this process with ``jax._src.compiler.compile_or_get_cached``
wrapped, and prints one line per call site (the innermost three frames of the package outside
``program_cache``): how many programs it compiled or loaded from the persistent cache, and their
seconds. A warm run that lists op-by-op call sites (``jnp.asarray`` of a host array, an eager
``jnp`` op) pays each one in every new process; benchmarks/NOTES.md v18-v19 used it.
"""

from __future__ import annotations

import collections
import sys
import time
import traceback


def main(argv: list[str]) -> None:
    from jax._src import compiler

    original = compiler.compile_or_get_cached
    count, seconds = collections.Counter(), collections.Counter()

    def traced(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            frames = [f for f in traceback.extract_stack()
                      if "sensorimotor_jax" in f.filename and "program_cache" not in f.filename]
            site = " <- ".join(f"{f.filename.rsplit('/', 1)[-1]}:{f.lineno}:{f.name}" for f in frames[-1:-4:-1])
            count[site or "(outside the package)"] += 1
            seconds[site or "(outside the package)"] += time.perf_counter() - t0

    compiler.compile_or_get_cached = traced
    sys.argv = ["sensorimotor_jax", *argv]
    from sensorimotor_jax.app import main as app_main

    try:
        app_main()
    finally:
        print(f"\n{sum(count.values())} programs compiled or loaded, {sum(seconds.values()):.2f} s:", file=sys.stderr)
        for site, n in count.most_common():
            print(f"{n:4d} {seconds[site]:7.3f} s  {site}", file=sys.stderr)


if __name__ == "__main__":
    main(sys.argv[1:])
