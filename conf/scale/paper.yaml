# @package _global_
# Paper scale (DESIGN.md section 5): the paper's data counts.
scale_name: paper
demos:
  episodes: 2560
  batch: 2560
bench:
  batch_sizes: [128, 512, 1024, 2048, 4096, 8192, 16384]
  steps: 50
coupling:
  per_point: 128
