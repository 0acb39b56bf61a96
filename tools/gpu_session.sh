#!/usr/bin/env bash
# Device-side driver: run the named steps in order inside one device call, timing each, and pack
# what they measured into $OUT/results.tar.gz (refreshed after every step, so a call cut short at
# its limit still brings back what finished). Steps already done in this machine's run dir (a
# warm machine keeps the ignored .device/ folder between calls) are skipped.
#   FRX_COMMIT=$(git rev-parse HEAD) bash tools/gpu_session.sh bench demos base res1 res2 res3 eval
# Steps: bench (4096 envs + bounds), xla-ab (XLA_FLAGS variants on the residual env's loop), concurrency (two processes on one GPU), profile (device time by named scope: PROFILE=c123,eval), bench-train (train-base step: conv vs matmul form), bench-phases (full vs per-phase contact models), phase-parity
# (expert per-phase success, full vs phase models, MJX), bench-sizes, bench-dense, demos (paper-scale
# expert demos = the expert success measurement), base, time-base (demos + base in a scratch run dir: train-base's
# wall time), ablate-scratch (the recipe ablation there), ablate (base-recipe variants), base-rows (the
# base rows from held-out oracle starts; BASE_ROWS narrows them), res1..res3 (train-residual, reward=constant), res123
# (the three at once, grouped), res-envs (res123 at more envs, fewer iterations), bench-ls / expert-ls / solver-time (line-search settings: speed and expert success), backward, predictor2/fores2/predictor1/fores1 (Algorithm 1 in pieces)
# (Algorithm 1), ablate-res (INSERT at ABLATE_RES px), eval, eval-all, coupling, determinism (the smoke collection twice, md5s
# compared). DEMO_ARGS / BASE_ARGS / RES_ARGS / EVAL_ARGS add overrides
# to those stages (EVAL_ARGS to base-rows too); ALG_ARGS to every Algorithm 1 step and evaluate,
# ALG_ARGS_1 / ALG_ARGS_2 to one boundary's predictorK / foresK only. SCALE (default paper) and DEADLINE (seconds for the whole call,
# default 570) are read from the environment.
set -uo pipefail
OUT=${OUT:-/tmp/out}
DEV=$PWD/.device
RUN=$DEV/run
SCALE=${SCALE:-paper}
DEADLINE=${DEADLINE:-570}
START=$(date +%s)
mkdir -p "$OUT" "$DEV" "$RUN" "$DEV/res"
# A machine taken back mid-session loses the run dir: every pack also sends home state.tar.gz (the
# run dir less the demo dataset, finished stages' checkpoints, kept eval terminals and the bases'
# raw (non-EMA) weights, with the .done marks; an unfinished PPO run's checkpoint goes too where
# it fits, so it resumes on the next machine) as
# state.tar.gz.part-a, -b, ... Those parts carried back in .device/seed/ seed a fresh machine's
# run dir, so the finished stages (demos' start banks, bases, residual params) need not run again;
# the XLA cache entries that fit CACHE_BUDGET come with them (see pack).
if [ ! -f "$DEV/site/.ok" ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$DEV/site" \
    wheelhouse/*.whl wheelhouse/*.tar.gz > "$DEV/res/pip.log" 2>&1 || { cat "$DEV/res/pip.log"; exit 1; }
  touch "$DEV/site/.ok"
fi
# The parts may come in several calls: a carry is 64 MiB, and the wheelhouse (first call on a
# fresh machine) plus a paper-scale run dir (~80 MB) exceed it. `python tools/device_state.py
# seed` deals home's run dir into .device/seed (beside the wheelhouse), .device/seed2, ...
# (state.parts in each), one per call (an ignored path a call does not carry stays on a warm
# machine), and writes .device/home.list, home's inventory (see pack). A seed with parts missing
# leaves the run dir alone: only the steps that never read it (benches, phase-parity,
# determinism, time-base) run, the state is not packed (it would replace the good seed at home with a
# half one), and the call exits 3 after them; the next call brings the rest. `seed --upload-first`
# puts the wheelhouse with the last part instead: the calls before it are uploads (`true`).
seed_parts() {  # the listed parts in order, from any seed*/ folder, or nothing if one is missing
  local list=$1 name size f out=()
  while read -r name size; do
    f=$(ls "$DEV"/seed*/"$name" 2>/dev/null | head -1)
    if [ -z "$f" ] || [ "$(stat -c %s "$f")" != "$size" ]; then echo "missing $name"; return 1; fi
    out+=("$f")
  done < "$list"
  printf '%s\n' "${out[@]}"
}
# Unpacked once per machine ($DEV/.seeded): on a warm machine the run dir is newer than any seed,
# and a home run dir made outside this driver has no .done-demos mark to tell.
if [ ! -f "$DEV/.seeded" ] && [ ! -f "$RUN/.done-demos" ]; then
  list=$(ls "$DEV"/seed*/state.parts 2>/dev/null | head -1)
  if [ -n "$list" ]; then
    if parts=$(seed_parts "$list"); then
      cat $parts | tar -xzf - -C "$DEV" && touch "$DEV/.seeded" \
        && echo "== seeded run dir from $(echo $parts | wc -w) parts ($(ls "$DEV"/jaxcache 2>/dev/null | wc -l) XLA cache entries)"
    else
      SEED_INCOMPLETE=1
      echo "== seed incomplete ($parts of $(wc -l < "$list") listed in state.parts): only run-dir-free steps run; carry the next .device/seedN"
    fi
  elif ls "$DEV"/seed/state.tar.gz.part-* > /dev/null 2>&1; then  # a seed packed before state.parts
    cat "$DEV"/seed/state.tar.gz.part-* | tar -xzf - -C "$DEV" && echo "== seeded run dir from .device/seed ($(ls "$DEV"/jaxcache 2>/dev/null | wc -l) XLA cache entries)"
  fi
fi
# The seed leaves demos.npz out (hundreds of MB at paper scale), so a fresh machine seeded after
# `demos` but before `base` or `ablate` finished would refuse them: collect the demos again there
# (the same keys give the same episodes and banks; ~3 min at paper scale).
# `reproduce` leaves no .done marks: there the bases' manifest says whether train-base still needs them.
for s in "$@"; do
  case $s in base|ablate)
    if [ -f "$RUN/.done-demos" ] && [ ! -f "$RUN/demos/demos.npz" ] && [ ! -f "$RUN/.done-$s" ]; then
      rm -f "$RUN/.done-demos" "$RUN/demos/manifest.json"
      echo "== demos/demos.npz is not in the seed and $s still needs it: demos run again"
    fi ;;
  reproduce)
    if [ -f "$RUN/demos/manifest.json" ] && [ ! -f "$RUN/demos/demos.npz" ] && [ ! -f "$RUN/base/manifest.json" ]; then
      rm -f "$RUN/.done-demos" "$RUN/demos/manifest.json"
      echo "== demos/demos.npz is not in the seed and reproduce's train-base still needs it: demos run again"
    fi ;;
  esac
done
# Home's inventory, as of this call's start, for every pack of the call (each sends what home
# lacks; only the last comes back): the home.list this call carried (it differs from the one an
# earlier call on this machine saw), else the inventory of this machine's last pack where all of
# it could come back (home has that once it merged it; `device_state.py merge` says where it
# has not), else a home.list seen before, else none (all of run/). Session 44: calls 2 and 3 of
# a warm machine carried nothing and packed all of run/ (69 and 107 MB), so parts stayed behind.
rm -f "$DEV/base.list"
if [ -f "$DEV/home.list" ] && ! cmp -s "$DEV/home.list" "$DEV/home.list.seen"; then
  cp "$DEV/home.list" "$DEV/home.list.seen"; cp "$DEV/home.list" "$DEV/base.list"
  echo "== home's inventory: the carried home.list"
elif [ -f "$DEV/sent.list" ]; then
  cp "$DEV/sent.list" "$DEV/base.list"; echo "== home's inventory: what this machine's last pack sent"
elif [ -f "$DEV/home.list" ]; then
  cp "$DEV/home.list" "$DEV/base.list"; echo "== home's inventory: the home.list an earlier call carried"
fi
export PYTHONPATH=$DEV/site:$PWD PYTHONUNBUFFERED=1
export FRX_JAX_CACHE=$DEV/jaxcache JAX_COMPILATION_CACHE_DIR=$DEV/jaxcache
# The encoders' convolution form a bench-train step chose for this run dir (unless set already).
if [ -z "${FRX_CONV_IMPL:-}" ] && [ -f "$RUN/conv_impl.txt" ]; then export FRX_CONV_IMPL=$(cat "$RUN/conv_impl.txt"); fi
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$DEV/res/gpu.txt"
# MPS=1: NVIDIA's Multi-Process Service, so the kernels of `frx reproduce --overlap`'s two lanes
# (two processes) can run on the GPU at once instead of time-sliced: one PPO run at 512 envs
# leaves most of the card idle (session 37: 14-17k env-steps/s alone vs 20.4k grouped). Opt-in
# and unmeasured: the daemon is started only where its binary exists, a JAX probe must then run
# under it within 90 s, and otherwise it is stopped again and the call goes on without it.
if [ "${MPS:-0}" = 1 ] && [ -z "${CUDA_MPS_PIPE_DIRECTORY:-}" ]; then
  if command -v nvidia-cuda-mps-control > /dev/null; then
    export CUDA_MPS_PIPE_DIRECTORY=/tmp/frx-mps-pipe CUDA_MPS_LOG_DIRECTORY=/tmp/frx-mps-log
    mkdir -p "$CUDA_MPS_PIPE_DIRECTORY" "$CUDA_MPS_LOG_DIRECTORY"
    # A warm machine keeps the daemon of its last call: started once.
    if { pgrep -f nvidia-cuda-mps-control > /dev/null || nvidia-cuda-mps-control -d; } \
        && PYTHONPATH=$DEV/site timeout 90 python3 -c \
        "import jax, jax.numpy as jp; print(jax.devices()[0], float(jp.ones(4).sum()))" > "$DEV/res/mps.txt" 2>&1; then
      echo "== MPS on: $(tail -1 "$DEV/res/mps.txt")"
    else
      echo "== MPS probe failed (res/mps.txt): going on without it"
      echo quit | nvidia-cuda-mps-control > /dev/null 2>&1
      unset CUDA_MPS_PIPE_DIRECTORY CUDA_MPS_LOG_DIRECTORY
    fi
  else
    echo "== MPS=1 but no nvidia-cuda-mps-control on this machine: going on without it"
  fi
fi
echo "${FRX_COMMIT:-unknown}" > "$DEV/res/commit.txt"
# The card's and the host's load every 5 s for the whole call (res/gpu_samples.tsv): whether a
# stage slowed beside another found the GPU full or its own host thread short of CPU.
python3 tools/gpu_sampler.py "$DEV/res/gpu_samples.tsv" --every 5 > /dev/null 2>&1 &
SAMPLER=$!
trap 'kill $SAMPLER 2> /dev/null' EXIT
frx() { python3 -m frx.cli "$@" 2>&1 | grep -v -i warp; }
# Everything small a stage writes (metrics, curves, tables, plots), not checkpoints or banks.
pack() { (cd "$DEV" && du -ab run | sort -n | tail -40 > res/sizes.txt)
  (cd "$DEV" && find res run \( -name '*.json' -o -name '*.csv' -o -name '*.md' -o -name '*.png' \
  -o -name '*.log' -o -name '*.tsv' -o -name '*.txt' \) -size -2M -print0 | tar -czf "$OUT/results.tar.gz" --null -T -)
  # $OUT files come back only up to 16 MiB each (8 files): the state goes in 15 MB parts.
  rm -f "$OUT"/state.tar.gz.part-* "$OUT/state.parts"
  [ -n "${SEED_INCOMPLETE:-}" ] && return 0  # the run dir here is not the run: send no state
  # Left out: the demo dataset (hundreds of MB), the bases' raw weights, the variant meshes and
  # every checkpoint folder but those of unfinished stages that fit the state's budget (delta
  # --budget: one PPO run's, ~32 MB, so a fresh machine resumes it where this one stopped);
  # tools/device_state.py EXCLUDE agrees. Terminal and label banks ship (~1 MB each): a stage
  # re-made from them on another machine would differ (XLA:GPU is not bit-identical run to run,
  # NOTES session 32) and make every later stage stale.
  local ex=(--exclude=demos.npz --exclude=params_raw --exclude=variants)
  # With home's inventory (base.list: see above) only the artifact units home lacks go back (a
  # paper-scale run dir is more than a call brings back); without it, all of run/ without its
  # checkpoints.
  local members=(run)
  (cd "$DEV" && find run -type d -name ckpt) > "$DEV/res/left_out.txt"
  if [ -f "$DEV/base.list" ]; then
    python3 tools/device_state.py delta --root "$DEV" --home-list "$DEV/base.list" \
      --left-out "$DEV/res/left_out.txt" > "$DEV/res/delta.txt" \
      || { echo "== delta failed: packing all of run/ without checkpoints"; echo run > "$DEV/res/delta.txt"
           (cd "$DEV" && find run -type d -name ckpt) > "$DEV/res/left_out.txt"; }
    # run/.device_delta (what this pack sends) always ships: the state is never empty; and
    # run/.device_base, the inventory it counted home as having (merge checks home against it).
    cp "$DEV/res/delta.txt" "$RUN/.device_delta"
    cp "$DEV/base.list" "$RUN/.device_base"
    mapfile -t members < "$DEV/res/delta.txt"
    members+=(run/.device_delta run/.device_base)
  fi
  while read -r c; do [ -n "$c" ] && ex+=(--exclude="$c"); done < "$DEV/res/left_out.txt"
  # demos.npz stays behind, its fingerprint comes home beside it (frx.manifest.stand_in): the
  # bases made from it stay up to date in a seeded run dir (frx status, backward, reproduce).
  local npz="$RUN/demos/demos.npz"
  if [ -f "$npz" ] && [ ! "$npz.fingerprint" -nt "$npz" ]; then
    python3 -c "import sys; from frx.manifest import record_stand_in; record_stand_in(sys.argv[1])" "$npz"
  fi
  # The XLA cache rides along, newest entries first (the programs of the stage a cut call left
  # unfinished), as far as CACHE_BUDGET allows: the seed is carried back beside the ~14 MB
  # wheelhouse (`make wheelhouse` slims MuJoCo's wheels), and a carry is 64 MiB in all. A fresh
  # machine then skips those compiles. The state itself always ships: at paper scale it is
  # ~49 MB (four base policies), which leaves the cache no room.
  local state_b; state_b=$(cd "$DEV" && tar -czf - "${ex[@]}" "${members[@]}" | wc -c)
  [ "$state_b" -gt 60000000 ] && echo "== state $state_b bytes: more than a call brings back (~64 MiB): parts stay behind (merge --salvage takes the whole units the others hold)"
  (cd "$DEV" && ls -t jaxcache 2>/dev/null | grep -- '-cache$' | while read -r f; do
     printf '%s\t%s\n' "$(stat -c %s "jaxcache/$f")" "$f"; done) > "$DEV/res/jaxcache_entries.tsv"
  awk -F'\t' -v left=$(( ${CACHE_BUDGET:-50000000} - state_b )) '{ if ($1 <= left) { left -= $1; print "jaxcache/" $2 } }' \
    "$DEV/res/jaxcache_entries.tsv" > "$DEV/res/jaxcache_shipped.txt"
  awk -F'\t' '{ n++; b += $1 } END { printf "jaxcache: %d entries, %d bytes; state %s bytes; shipped ", n, b, '"$state_b"' }' \
    "$DEV/res/jaxcache_entries.tsv" > "$DEV/res/jaxcache.txt"
  wc -l < "$DEV/res/jaxcache_shipped.txt" >> "$DEV/res/jaxcache.txt"
  (cd "$DEV" && tar -czf - "${ex[@]}" "${members[@]}" -T res/jaxcache_shipped.txt \
    | split -b 15000000 -a 1 - "$OUT/state.tar.gz.part-")
  (cd "$OUT" && for f in state.tar.gz.part-*; do printf '%s %s\n' "$f" "$(stat -c %s "$f")"; done) > "$OUT/state.parts"
  # What home has once it merges this pack, for the next call's packs (above): only where every
  # file of it can come back (8 files, 64 MiB), else none (the next call sends from its base).
  if [ "$(ls "$OUT" | wc -l)" -le 8 ] && [ "$(du -sb "$OUT" | cut -f1)" -le $(( 64 << 20 )) ]; then
    python3 tools/device_state.py inventory --root "$DEV" --left-out "$DEV/res/left_out.txt" --out "$DEV/sent.list" \
      || rm -f "$DEV/sent.list"
  else
    rm -f "$DEV/sent.list"
  fi; }
step() {
  local name=$1; shift
  if [ -n "${SEED_INCOMPLETE:-}" ]; then case $name in bench*|xla-ab-*|cc-*|profile|phase-parity|determinism*|time-base|ablate-scratch|expert-ls*|solver-time) ;;
    *) echo "== $name: not run (seed incomplete)"; return 0 ;; esac; fi
  if [ -f "$RUN/.done-$name" ]; then echo "== $name: done earlier, skipped"; return 0; fi
  local left=$(( DEADLINE - ($(date +%s) - START) ))
  if [ "$left" -lt 30 ]; then echo "== $name: not started, $left s left"; return 1; fi
  echo "== $name (limit ${left}s)"
  local t0=$(date +%s)
  # SIGTERM 45 s before the deadline: train-base / train-residual finish the iteration in flight
  # and save their checkpoints (frx.stopping). At paper scale that is ~5 s of PPO iteration and
  # ~9 s for a process's first orbax save, ~2.5 s for each further one: 10 s was too little for
  # res123's three (session 39: SIGKILL mid-save lost phase 3's checkpoint, and the three runs
  # resumed apart). Whatever still runs 5 s before the deadline (a compile defers the signal) is
  # killed then, so the pack after it starts before the deadline.
  local soft=$(( left - 45 )); [ "$soft" -lt 15 ] && soft=15
  local grace=$(( left - soft - 5 )); [ "$grace" -lt 5 ] && grace=5
  timeout -k "$grace" "$soft" "$@" 2>&1 | grep -v -i warp | tee "$DEV/res/$name.log" | tail -25
  local rc=${PIPESTATUS[0]}
  local dt=$(( $(date +%s) - t0 ))
  printf '%s\t%s\t%s\n' "$name" "$dt" "$rc" >> "$DEV/res/times.tsv"
  [ "$rc" -eq 0 ] && touch "$RUN/.done-$name"
  pack
  return "$rc"
}
cli=(python3 -m frx.cli)
# ALG_ARGS_1 / ALG_ARGS_2: further overrides for boundary 1's / 2's steps alone (predictorK,
# foresK), e.g. terminal noise where the residual's terminal states leave the base's (GRASP)
# but not where they stay inside them (INSERT, NOTES.md session 34). Word-split and re-joined,
# so ALG_ARGS alone gives the tag it always gave.
args_for() { local v="ALG_ARGS_$1"; local a=(${ALG_ARGS:-} ${!v:-}); printf '%s' "${a[*]}"; }
tag_of() { if [ -n "$1" ]; then printf -- '-%s' "$(printf '%s' "$1" | md5sum | cut -c1-8)"; fi; }
ALG_TAG=$(tag_of "${ALG_ARGS:-}")  # backward's: ALG_ARGS alone
EVAL_TAG=$(a=(${ALG_ARGS:-} ${ALG_ARGS_1:-} ${ALG_ARGS_2:-}); tag_of "${a[*]}")  # either boundary's change redoes eval
for s in "$@"; do
  case $s in
    # Each bench program compiles for ~50 s on an H100: keep the list short.
    bench) step bench "${cli[@]}" bench scale=$SCALE "bench.batch_sizes=[4096]" bench.bounds_batch=4096 \
             --json "$DEV/res/bench.json" ;;
    # bench-train: one train-base step of the four-policy group on synthetic frames, cuDNN's
    # convolution vs the im2col matmul form, grouped (G = 4) and alone (tools/bench_train_base.py;
    # ~2 min). At 3a6b21a train-base ran 7.6 s per 250-step chunk on an H200 (NOTES session 31).
    # The faster form (at the largest G timed: 4, the group train-base runs) is then used by every later step of
    # this run dir (run/conv_impl.txt rides home in the seed; both forms compute the same sum).
    bench-train) step bench-train python3 tools/bench_train_base.py --impls conv,matmul --groups 4,1 \
             --out "$DEV/res/bench_train_base.jsonl" ${TRAIN_BENCH_ARGS:-}; rc=$?
          if [ "$rc" -eq 0 ] && [ -f "$DEV/res/bench_train_base.jsonl" ]; then
            python3 -c "import json; r=[json.loads(l) for l in open('$DEV/res/bench_train_base.jsonl')]; \
g=max(x['groups'] for x in r); print(min((x for x in r if x['groups'] == g), key=lambda x: x['ms_per_step'])['impl'])" > "$RUN/conv_impl.txt" \
              && export FRX_CONV_IMPL=$(cat "$RUN/conv_impl.txt") && echo "== conv form: $FRX_CONV_IMPL" && pack
          fi
          [ "$rc" -eq 0 ] ;;
    bench-sizes) step bench-sizes "${cli[@]}" bench scale=$SCALE "bench.batch_sizes=[1024,16384]" \
             --json "$DEV/res/bench_sizes.json" ;;
    # bench-phases: the full task's env and each phase's training env (GRASP; INSERT+ROTATE share
    # one model), physics only and with both cameras, at 4,096 envs: 6 programs (~50 s compile each).
    # PHASE_ARGS=bench.phase_baselines=true adds the full model from the INSERT starts (2 more).
    bench-phases) step bench-phases "${cli[@]}" bench scale=$SCALE "bench.batch_sizes=[${PHASE_BATCH:-4096}]" \
             bench.bounds_batch=0 bench.phases=true ${PHASE_ARGS:-} --json "$DEV/res/bench_phases.json" ;;
    # profile: where train-residual's grouped program (c123, as res123 and reproduce run it) and
    # evaluate's rollout (eval; also collect-terminals' and label-rollouts') spend device time,
    # by named scope (frx.profiling): PROFILE lists the programs (default c123,eval; ~2 compiles).
    # CUDA graphs off (XLA's command buffers), so the trace has each kernel as its own op.
    profile) XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=" step profile "${cli[@]}" bench \
             scale=$SCALE "bench.batch_sizes=[]" bench.bounds_batch=0 \
             "bench.profile=[${PROFILE:-c123,eval}]" --json "$DEV/res/profile.json" ;;
    # phase-parity: the expert's per-phase success in MJX from the same starts, full vs phase model
    # (PARITY_ENVS envs, default 2048; 4 programs).
    phase-parity) step phase-parity python3 tools/phase_contacts_mjx.py "${PARITY_ENVS:-2048}" 0 \
             "$DEV/res/phase_parity.json" ;;
    # bench-ls: the full task's env at 4,096 envs, physics only and with both cameras, for each
    # line-search setting in LS_LIST (default "8 4"; task.ls_iterations, 8 = as built; 2 programs
    # each). expert-ls: the paper-scale expert demos under each setting in LS_LIST but 8, in a
    # scratch run dir of their own (the expert's full-task success there is issue 17's ">= 95 %").
    bench-ls) for ls in ${LS_LIST:-8 4}; do
             step "bench-ls$ls" "${cli[@]}" bench scale=$SCALE "bench.batch_sizes=[4096]" bench.bounds_batch=0 \
               task.ls_iterations=$ls --json "$DEV/res/bench_ls$ls.json" || break; done ;;
    expert-ls) for ls in ${LS_LIST:-8 4}; do [ "$ls" = 8 ] && continue
             step "expert-ls$ls" "${cli[@]}" collect-demos scale=$SCALE run_dir="$DEV/scratch_ls$ls" \
               task.ls_iterations=$ls || break; done ;;
    # solver-time: the expert's first 300 control steps from SOLVER_ENVS (default 4,096) resets,
    # contacts active (GRASP into ROTATE), per LS_LIST setting (tools/solver_iters.py time).
    solver-time) step solver-time python3 tools/solver_iters.py time "${SOLVER_ENVS:-4096}" 300 ${LS_LIST:-8 4} ;;
    bench-dense) step bench-dense "${cli[@]}" bench scale=$SCALE camera.cast=dense "bench.batch_sizes=[4096]" \
             bench.render_only=true --json "$DEV/res/bench_dense.json" ;;
    # bench-policy: POLICY_BATCHES (default 2048) lists the env counts, POLICY_GROUPS (default 1)
    # the group counts (phase runs stepped as one batch; group g is phase g % 3), POLICY_CONTACTS
    # (default phase) the contact models (phase: each group on its phase model; full),
    # POLICY_SHARES (default 0.25) the compact_share values (1: per-env work for the whole batch),
    # one program each.
    bench-policy) for pb in ${POLICY_BATCHES:-2048}; do for pg in ${POLICY_GROUPS:-1}; do
             for pc in ${POLICY_CONTACTS:-phase}; do for ps in ${POLICY_SHARES:-0.25}; do
             step "bench-policy-$pb-g$pg-$pc-s$ps" "${cli[@]}" bench scale=$SCALE "bench.batch_sizes=[]" bench.bounds_batch=0 \
               bench.render_only=true bench.policy_batch="$pb" bench.policy_groups="$pg" contacts="$pc" \
               compact_share="$ps" --json "$DEV/res/bench_policy_${pb}_g${pg}_${pc}_s$ps.json" || break 4
             done; done; done; done ;;
    # concurrency: does a second process slow the first on one GPU (frx reproduce --overlap's
    # side lane training beside the main lane)? The residual env's loop (bench-policy, phase
    # models, 100-step runs back to back for CC_SECONDS s) of one run (G = 1, as phase 3's constant residual trains in the
    # main lane) alone, of two grouped (G = 2, the side lane's phases 1-2) alone, then both at
    # once, their timed runs from one moment CC_LEAD (default 60) s after the start (after the
    # cached compiles and warm-ups: bench.policy_start_at); each JSON has the wall-clock span of
    # its timed runs (timed_from / timed_to) to check that they overlapped. Run with MPS=1 for the picture under NVIDIA's MPS.
    # CC_SIDE_PERCENT (with MPS): both at once again, the G = 2 process capped at that share of
    # the SMs (what FRX_SIDE_GPU_PERCENT does to reproduce's side lane).
    # pair STEP TAG [ENV=VALUE]: G = 1 and G = 2 at once, timed from one moment; ENV for the second.
    concurrency) pair() { step "$1" env XLA_PYTHON_CLIENT_PREALLOCATE=false SCALE=$SCALE DEV=$DEV \
               CC_AT=$(( $(date +%s) + ${CC_LEAD:-60} )) bash -c \
               "$(declare -f cc); cc 1 $2_g1 bench.policy_start_at=\$CC_AT > \$DEV/res/cc_$2_g1.log 2>&1 &
                ${3:-} cc 2 $2_g2 bench.policy_start_at=\$CC_AT; wait
                cat \$DEV/res/cc_$2_g1.log"; }
          cc() { python3 -m frx.cli bench scale=$SCALE "bench.batch_sizes=[]" bench.render_only=true bench.bounds_batch=0 \
               bench.policy_batch="${CC_BATCH:-512}" bench.policy_groups="$1" contacts=phase bench.steps="${CC_STEPS:-100}" \
               bench.policy_seconds="${CC_SECONDS:-45}" ${3:-} \
               --json "$DEV/res/cc_$2.json"; }
          step cc-alone-g1 env XLA_PYTHON_CLIENT_PREALLOCATE=false SCALE=$SCALE DEV=$DEV bash -c "$(declare -f cc); cc 1 alone_g1" \
            && step cc-alone-g2 env XLA_PYTHON_CLIENT_PREALLOCATE=false SCALE=$SCALE DEV=$DEV bash -c "$(declare -f cc); cc 2 alone_g2" \
            && pair cc-both both \
            && { [ -z "${CC_SIDE_PERCENT:-}" ] || pair cc-both-share share "CUDA_MPS_ACTIVE_THREAD_PERCENTAGE=$CC_SIDE_PERCENT"; }
          python3 -c "import json, glob; [print(f, {k: json.load(open(f)).get('policy_loop', {}).get(k) for k in ('groups', 'steps_per_s', 'timed_from', 'timed_to')}) for f in sorted(glob.glob('$DEV/res/cc_*.json'))]" ;;
    # xla-ab: train-residual's iteration (AB_ROLLOUTS, default c1: phase 1's constant residual,
    # 512 envs on its phase model, rollout and learning timed; bench.rollouts) and, with AB_BATCH
    # > 0, the residual env's loop alone (bench-policy at AB_BATCH envs x AB_GROUPS groups;
    # session 42: a rollout takes ~2x that loop's time, so the loop is not the program to judge
    # flags on) under each of XLA_AB's variants,
    # NAME=FLAGS[;OVERRIDES] separated by "|": FLAGS are XLA_FLAGS, OVERRIDES frx config
    # overrides (space-separated). Default, in order: as it comes; XLA's command buffers with
    # WHILE and CONDITIONAL added (a CUDA graph then keeps the loops on the device); that with
    # MJX's solver loop of known trip count (task.solver_chunk=8, frx/sim/solver_loop.py). The
    # solver loop alone lost (session 42, H200: 0.65x; the early exit saves more than its round
    # trips cost): XLA_AB='default=|chunk8=;task.solver_chunk=8' measures it again.
    # One compile each (~1-2 min; the first variant ~3 min: the bench's small programs too).
    xla-ab) W=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL
          IFS='|' read -r -a variants <<< "${XLA_AB:-default=|while=$W|chunk8+while=$W;task.solver_chunk=8}"
          for v in "${variants[@]}"; do name=${v%%=*}; spec=${v#*=}; flags=${spec%%;*}
             [ "$spec" = "$flags" ] && over="" || over=${spec#*;}
             # XLA reads a value not starting with "--" (a lone space) as a file of flags: none, unset.
             xf=$(echo "${XLA_FLAGS:-} $flags" | xargs); if [ -n "$xf" ]; then xe=(env XLA_FLAGS="$xf"); else xe=(env -u XLA_FLAGS); fi
             # shellcheck disable=SC2086  # $over: one override per word
             step "xla-ab-$name" "${xe[@]}" python3 -m frx.cli bench scale=$SCALE bench.bounds_batch=0 \
               "bench.batch_sizes=[]" bench.render_only=true bench.policy_batch="${AB_BATCH:-0}" \
               "bench.rollouts=[${AB_ROLLOUTS-c1}]" \
               bench.policy_groups="${AB_GROUPS:-1}" contacts=phase bench.steps="${CC_STEPS:-100}" \
               bench.policy_seconds="${CC_SECONDS:-45}" $over \
               --json "$DEV/res/xla_ab_$name.json" \
               || { [ $(( DEADLINE - ($(date +%s) - START) )) -lt 30 ] && break
                    echo "== xla-ab-$name failed (its log: res/xla-ab-$name.log); the next variant"; }
          done
          python3 tools/ab_table.py "$DEV/res" ;;
    # determinism: the smoke-scale collection twice on this device, every .npz it writes compared
    # byte for byte with the first run's md5s (identical on the CPU, NOTES session 25; XLA:GPU may
    # sum scatters with atomics). A mismatch is reported, not fatal: later steps still run.
    # determinism-strict: the same with XLA:GPU's deterministic ops (XLA_FLAGS), which session
    # 32's `determinism` said the default lacks; the two logs' collect-demos times give its cost.
    determinism|determinism-strict) [ "$s" = determinism-strict ] && x="--xla_gpu_deterministic_ops=true" || x=""
          step "$s" env XLA_FLAGS="${XLA_FLAGS:-} $x" bash -c 'set -e; for i in 1 2; do rm -rf "$0/det$i"
             python3 -m frx.cli collect-demos scale=smoke run_dir="$0/det$i" > "$0/res/$1_$i.log" 2>&1; done
             (cd "$0/det1" && find . -name "*.npz" | sort | xargs md5sum) > "$0/res/$1.md5"
             cd "$0/det2" && { md5sum -c "$0/res/$1.md5" && echo "$1: bit-identical"; } \
               || echo "$1: NOT bit-identical on this device"' "$DEV" "$s" ;;
    # time-base: issue 16's wall-time measurement, demos -> train-base in a scratch run dir of
    # its own (the run's bases stay as they are: re-collected demos differ on a GPU, which would
    # make them stale), so it runs on a machine still waiting for its seed. train-base's
    # metrics come home as res/time_base_*.json.
    time-base) step time-base bash -c 'set -e; R="$0/scratch"
             python3 -m frx.cli collect-demos scale="$1" run_dir="$R"
             python3 -m frx.cli train-base scale="$1" run_dir="$R"
             cp "$R/base/metrics.json" "$0/res/time_base_metrics.json"
             cp "$R/base/manifest.json" "$0/res/time_base_manifest.json"' "$DEV" "$SCALE" ;;
    # ablate-scratch: the recipe ablation (ablate.variants beside the base) in time-base's scratch
    # run dir (ablate-base reads demos.npz, which the seed leaves out, and demos collected again
    # here would differ and make the run's bases stale); its tables come home in res/ablate_scratch.
    # On a machine where time-base did not run (its .done mark came home with the run dir) the
    # scratch's demos and base are made first (~4 min at paper scale); each stage skips what is
    # done, and ablate-base keeps its trained variants, so a cut call resumes on the same machine.
    ablate-scratch) step ablate-scratch bash -c 'set -e; R="$0/scratch"
             python3 -m frx.cli collect-demos scale="$1" run_dir="$R"
             python3 -m frx.cli train-base scale="$1" run_dir="$R"
             python3 -m frx.cli ablate-base scale="$1" run_dir="$R" ${ABLATE_ARGS:-}
             rm -rf "$0/res/ablate_scratch"; mkdir -p "$0/res/ablate_scratch"
             find "$R/ablate_base" -maxdepth 1 -type f -exec cp {} "$0/res/ablate_scratch/" \;' "$DEV" "$SCALE" ;;
    demos) step demos "${cli[@]}" collect-demos scale=$SCALE run_dir="$RUN" ${DEMO_ARGS:-} ;;
    base) step base "${cli[@]}" train-base scale=$SCALE run_dir="$RUN" ${BASE_ARGS:-} ;;
    # ablate: base-recipe variants (ablate.variants) side by side, rolled out from the selection starts.
    ablate) step ablate "${cli[@]}" ablate-base scale=$SCALE run_dir="$RUN" ${BASE_ARGS:-} ${ABLATE_ARGS:-} ;;
    # ablate-res: INSERT's policy at ABLATE_RES x ABLATE_RES (default 128) from the same demos and
    # selection starts, the configured recipe: pairs with ablate's `recipe` INSERT row at 64 x 64.
    # At GRASP's end (where INSERT's turn is planned) the nut's yaw moves 3 pixels of the 64 x 64
    # third view and 14 at 128 (tools/nut_yaw_pixels.py; NOTES session 30). Its own run dir
    # inside the run dir (demos linked), so ablate's table is kept and the result is packed.
    ablate-res) r=${ABLATE_RES:-128}; mkdir -p "$RUN/res$r"; ln -sfn ../demos "$RUN/res$r/demos"
          step ablate-res "${cli[@]}" ablate-base scale=$SCALE run_dir="$RUN/res$r" camera.height="$r" \
             camera.width="$r" "ablate.phases=[2]" ablate.include_base=false "ablate.variants=[{name:res$r}]" \
             ${BASE_ARGS:-} ;;
    # base-rows: issue 16's measurement, the base rows alone from held-out oracle starts.
    base-rows) step base-rows "${cli[@]}" evaluate scale=$SCALE run_dir="$RUN" \
             "eval.granularities=${BASE_ROWS:-[grasp,insert,rotate,full]}" ${EVAL_ARGS:-} ;;
    # resw: train the residual of the base's weakest phase (lowest oracle-start success in the
    # last eval's base_chained row), the phase issue 3's ">= 20 points" target is about.
    resw) k=$(python3 -c "import json; s=json.load(open('$RUN/eval/metrics.json'))['success']['base_chained']; \
print(1 + min(range(3), key=lambda i: s[('grasp','insert','rotate')[i]][0]))") || break
          echo "$k" > "$DEV/res/weakest.txt"
          step resw "${cli[@]}" train-residual --phase "$k" reward=constant scale=$SCALE run_dir="$RUN" ${RES_ARGS:-} ;;
    # res123: the three constant residuals as one grouped program (what `frx reproduce` runs).
    res123) step res123 "${cli[@]}" train-residual --phase 1,2,3 reward=constant scale=$SCALE \
             run_dir="$RUN" ${RES_ARGS:-} ;;
    # res-envs: issue 17's PPO budget split toward more envs. The three constant residuals in a
    # scratch run dir of their own (the run's demos and bases linked: its residuals stay as
    # they are) for each PPO_ENVS_LIST env count (default 2048), the paper scale's samples kept
    # (75 joint + 10 warm-up iterations x 512 envs x 64 steps) and the samples per gradient step
    # too (minibatches x N / 512), so only how stale each iteration's data is changes. Compare
    # the curves with the run's res123 (512 envs); metrics and curves come home in res/res_envsN.
    # RES_ARGS (e.g. residual.init_log_std=-2.5) tags the scratch dir, the step and its results.
    res-envs) t=$(tag_of "${RES_ARGS:-}")
             for n in ${PPO_ENVS_LIST:-2048}; do R="$DEV/scratch_envs$n$t"; mkdir -p "$R"
             ln -sfn "$RUN/demos" "$R/demos"; ln -sfn "$RUN/base" "$R/base"
             step "res-envs$n$t" bash -c 'set -e; n=$1; R=$2
               python3 -m frx.cli train-residual --phase 1,2,3 reward=constant scale="$3" run_dir="$R" \
                 ppo.num_envs="$n" residual.iters=$(( (75 * 512 + n - 1) / n )) \
                 residual.warmup_iters=$(( (10 * 512 + n - 1) / n )) ppo.minibatches=$(( 4 * n / 512 )) $4
               for k in 1 2 3; do mkdir -p "$0/res/res_envs$n$5/phase_$k"
                 cp "$R/residual/constant/phase_$k/metrics.json" "$R/residual/constant/phase_$k/curve.csv" \
                   "$0/res/res_envs$n$5/phase_$k/"; done' "$DEV" "$n" "$R" "$SCALE" "${RES_ARGS:-}" "$t" || break; done ;;
    res1|res2|res3) step "$s" "${cli[@]}" train-residual --phase "${s#res}" reward=constant scale=$SCALE \
             run_dir="$RUN" ${RES_ARGS:-} ;;
    # reproduce: the whole `make reproduce` in one process; a call cut at DEADLINE leaves finished
    # stages (and residual checkpoints) behind, so the same step in the next call goes on.
    reproduce) rm -f "$RUN/.done-reproduce"; step reproduce "${cli[@]}" reproduce scale=$SCALE run_dir="$RUN" ${RES_ARGS:-} ;;
    backward) step "backward$ALG_TAG" "${cli[@]}" backward scale=$SCALE run_dir="$RUN" ${ALG_ARGS:-} ;;
    # Algorithm 1 a piece at a time, for calls planned around the budget: predictorK = boundary
    # K's terminal states, labels and predictor (no PPO); foresK = phase K's foresight residual.
    # A residual cut when the machine goes back restarts from 0 on the next one (its checkpoint
    # is not sent home), so a session's last call can stop at a predictor. Order: predictor2
    # fores2 predictor1 fores1 (what `backward` does after the constant residuals).
    # ALG_ARGS: overrides for every Algorithm 1 stage and evaluate (e.g.
    # foresight.terminal_noise=0.223); with it set, these steps' .done marks carry its hash, so a
    # run dir finished with other settings is not skipped as done (the stages themselves redo
    # what the overrides make stale).
    predictor1|predictor2) k=${s#predictor}; A=$(args_for "$k")
          step "$s$(tag_of "$A")" bash -c 'set -e; for st in collect-terminals label-rollouts fit-predictor; do
             python3 -m frx.cli "$st" --phase "$1" scale="$2" run_dir="$0" $3; done' "$RUN" "$k" "$SCALE" "$A" ;;
    # FORES_MIN (s, default 0): start a foresight residual only with at least that much of the
    # call left (a session's last call: one it cannot finish would be lost with the machine).
    fores1|fores2) left=$(( DEADLINE - ($(date +%s) - START) )); A=$(args_for "${s#fores}")
          if [ ! -f "$RUN/.done-$s$(tag_of "$A")" ] && [ "$left" -lt "${FORES_MIN:-0}" ]; then
            echo "== $s: not started, $left s left < FORES_MIN=${FORES_MIN}"; break; fi
          step "$s$(tag_of "$A")" "${cli[@]}" train-residual --phase "${s#fores}" reward=foresight scale=$SCALE \
             run_dir="$RUN" ${RES_ARGS:-} $A ;;
    # eval: EVAL_ARGS may narrow eval.granularities; eval-all then measures the rest (each
    # (method, granularity) result is kept as it lands, so the two share the finished ones).
    eval) step "eval$EVAL_TAG" "${cli[@]}" evaluate scale=$SCALE run_dir="$RUN" ${EVAL_ARGS:-} ${ALG_ARGS:-} ;;
    eval2) step "eval2$EVAL_TAG" "${cli[@]}" evaluate scale=$SCALE run_dir="$RUN" ${EVAL_ARGS:-} ${ALG_ARGS:-} ;;
    eval-all) step "eval-all$EVAL_TAG" "${cli[@]}" evaluate scale=$SCALE run_dir="$RUN" ${ALG_ARGS:-} ;;
    coupling) step coupling "${cli[@]}" coupling scale=$SCALE run_dir="$RUN" ;;
    *) echo "unknown step $s"; exit 2 ;;
  esac || break
done
cat "$DEV/res/times.tsv" 2>/dev/null
pack
[ -z "${SEED_INCOMPLETE:-}" ] || exit 3
