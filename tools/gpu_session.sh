#!/usr/bin/env bash
# One device call: install the carried wheels, measure the expert (512 episodes), the coupling
# study and the benchmark. Usage on the device: bash tools/gpu_session.sh (results under $OUT).
set -uo pipefail
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site wheelhouse/*.whl wheelhouse/*.tar.gz > "$OUT/pip.log" 2>&1 || { cat "$OUT/pip.log"; exit 1; }
export PYTHONPATH=/tmp/site:$PWD
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
echo "${FRX_COMMIT:-unknown (pass FRX_COMMIT=$(git rev-parse HEAD) from the caller; the device copy has no .git)}" | tee "$OUT/commit.txt"
frx() { python3 -m frx.cli "$@" 2>&1 | grep -v -i warp; }
if [ -z "${SKIP_EXPERT:-}" ]; then
  frx collect-demos demos.episodes="${EPISODES:-512}" demos.batch="${EPISODES:-512}" run_dir=/tmp/run \
    | tail -12 | tee "$OUT/expert.txt"
  cp /tmp/run/demos/metrics.json "$OUT/expert_metrics.json" 2>/dev/null || true
fi
if [ -z "${SKIP_COUPLING:-}" ]; then
  frx coupling run_dir=/tmp/run | tee "$OUT/coupling.txt"
  cp /tmp/run/coupling/coupling.* "$OUT/" 2>/dev/null || true
fi
if [ -z "${SKIP_BENCH:-}" ]; then
  frx bench bench.batch_sizes="${BENCH_SIZES:-[128,1024,4096,16384]}" bench.steps=50 \
    --json "$OUT/bench.json" | tee "$OUT/bench.txt"
fi
