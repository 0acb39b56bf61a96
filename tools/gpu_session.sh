#!/usr/bin/env bash
# One device call: install the carried wheels, benchmark, and measure the expert at 512 episodes.
# Usage on the device (see NOTES.md): bash tools/gpu_session.sh  (writes results under $OUT)
set -uo pipefail
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site wheelhouse/*.whl wheelhouse/*.tar.gz > "$OUT/pip.log" 2>&1 || { cat "$OUT/pip.log"; exit 1; }
export PYTHONPATH=/tmp/site:$PWD
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
echo "${FRX_COMMIT:-unknown (pass FRX_COMMIT=$(git rev-parse HEAD) from the caller; the device copy has no .git)}" | tee "$OUT/commit.txt"
python3 -m frx.cli bench bench.batch_sizes="${BENCH_SIZES:-[128,1024,4096,16384]}" bench.steps=50 \
  --json "$OUT/bench.json" 2>&1 | grep -v -i warp | tee "$OUT/bench.txt"
python3 -m frx.cli collect-demos demos.episodes="${EPISODES:-512}" demos.batch="${EPISODES:-512}" \
  run_dir=/tmp/run 2>&1 | grep -v -i warp | tail -4 | tee "$OUT/expert.txt"
cp /tmp/run/demos/metrics.json "$OUT/expert_metrics.json" 2>/dev/null || true
