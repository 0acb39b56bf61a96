# @package _global_
# Tiny counts for the CPU test suite: same code paths, small batches.
scale_name: smoke
demos:
  episodes: 2
  batch: 2
bench:
  batch_sizes: [2, 4]
  steps: 3
coupling:
  per_point: 2
