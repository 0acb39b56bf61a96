# The wrench-nut experiment. Every stage reads this; override any key from the CLI:
#   frx collect-demos --config wrench scale=smoke run_dir=runs/dev seed=1
# The scale preset comes after this file, so its counts override the values below.
defaults:
  - _self_
  - scale: paper

task_name: wrench_nut   # a run directory holds one task's artifacts (checked by every stage)
run_dir: runs/wrench
phase: 1          # 1..3: GRASP, INSERT, ROTATE
seed: 0
reward: constant  # train-residual: constant (beta) or foresight (beta * p_phi)
# Contact pairs of train-residual's env: phase = each run steps only the pairs its phase can
# touch (WrenchTask.for_phase: GRASP 11 of 26, INSERT/ROTATE 23; cheaper physics, but its own
# compiled programs); full = all 26. Anything that chains phases (collect-demos, evaluate)
# always uses all of them; collect-terminals / label-rollouts: foresight.contacts.
contacts: phase

task:
  substeps: 10
  horizons: [160, 200, 200]
  across_flats: [0.016, 0.018, 0.020, 0.022, 0.024]
  clearance: 0.0012

camera:
  height: 64
  width: 64
  cast: auto      # ray-cast schedule: dense | loop | auto (dense on CPU, loop on GPU); same pixels

bench:           # `frx bench` / `make bench`; batch sizes and steps come from the scale preset
  render_only: false  # skip the physics-only rows
  phases: false       # also each phase's training env (its own contact pairs: GRASP, INSERT+ROTATE)
  phase_baselines: false  # ... and the full model from those phases' starts (like for like)
  bounds_batch: 0     # > 0: also time physics with solver work / contacts removed at this batch
  scaling_per_device: 0  # > 0: weak scaling over 1, 2, 4, ... devices with this many envs each
  policy_batch: 0   # > 0: also time the residual env (cameras + base policy) at this batch
  policy_groups: 1  # ... as this many phase runs of policy_batch envs stepped together

video:
  episodes: 2
  fps: 20

coupling:
  offsets_mm: [-10, -6, -3, -1.5, 0, 1.5, 3, 6, 10]
  depths: [1.0, 0.83, 0.67, 0.5, 0.33, 0.17]

base:             # flow-matching chunk policy (the pi0 stand-in)
  horizon: 20
  hidden: 512
  depth: 3
  flow_steps: 10
  lr: 3.0e-4

residual:
  alpha: 0.1
  checkpoint_every: 10   # iterations between resumable checkpoints (ckpt/)
  lstm: [256, 256]
  mlp: [512, 256, 128]

foresight:       # collect-terminals, label-rollouts, fit-predictor (paper Sec. VI-A, Alg. 2)
  terminals: 2560        # N successful terminal states per boundary
  batch: 2048            # collect-terminals episodes per device batch (= eval E x S: one shared program)
  max_batches: 64        # give up after this many batches (the base may rarely succeed)
  top_up_with_expert: false  # fill a shortfall with expert boundary states (smoke scale only)
  k_rep: 5               # label rollouts per terminal state
  label_batch: 2048      # envs per label-rollouts device batch (= eval E x S: one shared program)
  epochs: 20
  fit_batch: 128
  lr: 3.0e-4
  token: 128
  heads: 4
  init: base             # predictor trunks start from the base encoder (base) or from scratch
  # Contact model of collect-terminals / label-rollouts (phase | full). full: they are short
  # (< 1-2 min each at paper scale) and share evaluate's one compiled rollout program; a phase
  # model would add one compile (~1 min on an H100) per model for little physics saved.
  contacts: full

eval:            # episodes and seeds come from the scale preset
  granularities: all   # or a list of grasp, insert, rotate, grasp_insert, insert_rotate, full

ppo:
  rollout_len: 64
  epochs: 4
  minibatches: 4
  gamma: 0.99
  lam: 0.95
  clip: 0.2
  vf_coef: 0.5
  ent_coef: 0.0
  lr: 3.0e-4
  max_grad_norm: 0.5
