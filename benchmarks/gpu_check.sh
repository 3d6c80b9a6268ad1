#!/usr/bin/env bash
# Exactness checks + benchmark suite on whatever accelerator this machine has, in < 5 minutes.
#
#   bash benchmarks/gpu_check.sh            # accelerator: full-size stages; CPU: --quick stages
#   bash benchmarks/gpu_check.sh --e2e      # also the end-to-end comparison (adds ~2-3 minutes)
#
# Installs nothing beyond the package itself (pip install -e ., falling back to --no-deps or
# PYTHONPATH when offline) and, only when a GPU is visible but JAX has no CUDA backend,
# jax[cuda12]. Results (JSON, PNG, exactness JSON) go to $OUT when set, else
# benchmarks/results/. Runs on a CPU-only machine too (quick sizes), so it never fails for
# lack of a GPU; it exits non-zero only when an exactness check fails.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ -x .venv/bin/python ] && [ -z "${PYTHON:-}" ]; then PY=.venv/bin/python; fi
unset OPENBLAS_CORETYPE OPENBLAS_L2_SIZE   # they slow NumPy's BLAS
export PYTHONUNBUFFERED=1 MPLBACKEND=Agg
RESULTS=${OUT:-benchmarks/results}
mkdir -p "$RESULTS"
E2E=0
[ "${1:-}" = "--e2e" ] && E2E=1
t_start=$(date +%s)
say() { echo "[gpu_check $(( $(date +%s) - t_start ))s] $*"; }

# 1. The package, importable.
if ! $PY -c "import sensorimotor_jax" 2>/dev/null; then
  say "installing the package (editable)"
  $PY -m pip install -q -e . 2>/dev/null \
    || $PY -m pip install -q --no-deps -e . 2>/dev/null \
    || { say "pip install failed; using PYTHONPATH"; export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"; }
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"   # for `benchmarks` itself

# 2. JAX on the accelerator, if there is one.
if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
  if [ "$($PY -c 'import jax; print(jax.default_backend())' 2>/dev/null)" = "cpu" ]; then
    say "a GPU is visible but JAX runs on CPU: trying pip install jax[cuda12]"
    $PY -m pip install -q "jax[cuda12]" || say "could not install jax[cuda12]; continuing on CPU"
  fi
fi
BACKEND=$($PY -c 'import jax; print(jax.default_backend())' 2>/dev/null || echo none)
$PY -c 'import jax, numpy, sys; print("python", sys.version.split()[0], "jax", jax.__version__, "numpy",
numpy.__version__, jax.devices())'
say "JAX backend: $BACKEND"

# 3. Exactness: counts backends vs NumPy bincount, MI vs float64 NumPy.
status=0
timeout 150 $PY -m benchmarks.exactness --json "$RESULTS/exactness-$BACKEND.json" || status=1
say "exactness done (status $status)"

# 4. The benchmark suite.
STAGES=environments,kmeans,exploration,counts,information,search
[ "$E2E" = 1 ] && STAGES="$STAGES,end_to_end"
if [ "$BACKEND" = "cpu" ]; then
  timeout 240 $PY -m benchmarks.run --quick --stages "$STAGES" --out-dir "$RESULTS" --tag "gpucheck-cpu" \
    || say "suite did not finish (status $?)"
else
  timeout 270 $PY -m benchmarks.run --stages "$STAGES" --out-dir "$RESULTS" --tag "gpucheck-$BACKEND" \
    || say "suite did not finish (status $?)"
fi
say "done; results in $RESULTS"
exit $status
