# @package _global_
# Paper scale (DESIGN.md section 5): the paper's data counts.
scale_name: paper
demos:
  episodes: 2560
  heldout: 512     # evaluation's own oracle starts (eval_*.npz), in the same batch
  selection: 512   # ablate-base's starts (select_*.npz), in the same batch too
  batch: 3584
bench:
  batch_sizes: [128, 512, 1024, 2048, 4096, 8192, 16384]
  steps: 50
  bounds_batch: 4096
coupling:
  per_point: 128
base:
  steps: 20000
  batch: 256
residual:
  bank_size: 4096          # start states per phase (resampled to this size)
  warmup_iters: 10
  iters: 75           # 75 x 512 envs x 64 steps = 2.5M samples >= the paper's 300 x 128 envs
ppo:
  num_envs: 512
eval:
  episodes: 512
  seeds: 4
