#!/usr/bin/env bash
# Wall time of train-residual (phase 1) and label-rollouts (phase 1) on 1, 2, 4, ... GPUs of this
# host, each on a copy of a finished run directory (so every run does the same work from the
# same inputs). Usage: tools/scaling.sh RUN_DIR [SCALE]
set -euo pipefail
RUN=$1; SCALE=${2:-paper}
N=$(python3 -c "import jax; print(jax.device_count())")
FRX=${FRX:-.venv/bin/frx}
n=1
while [ "$n" -le "$N" ]; do
  devs=$(seq -s, 0 $((n - 1)))
  work=$(mktemp -d)/run
  cp -r "$RUN" "$work"
  rm -rf "$work/residual/constant/phase_1" "$work/labels/phase_1"
  for stage in "train-residual --phase 1 reward=constant" "label-rollouts --phase 1"; do
    t0=$(date +%s.%N)
    # shellcheck disable=SC2086
    CUDA_VISIBLE_DEVICES=$devs $FRX $stage scale=$SCALE run_dir="$work" > /dev/null
    printf '%s GPU(s)\t%s\t%.1f s\n' "$n" "$stage" "$(echo "$(date +%s.%N) - $t0" | bc)"
  done
  rm -rf "$(dirname "$work")"
  n=$((n * 2))
done
