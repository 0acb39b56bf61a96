# The wrench-nut experiment. Every stage reads this; override any key from the CLI:
#   frx collect-demos --config wrench scale=smoke run_dir=runs/dev seed=1
defaults:
  - scale: paper
  - _self_

run_dir: runs/wrench
phase: 1          # 1..3: GRASP, INSERT, ROTATE
seed: 0

task:
  substeps: 10
  horizons: [160, 200, 200]
  across_flats: [0.016, 0.018, 0.020, 0.022, 0.024]
  clearance: 0.0012

camera:
  height: 64
  width: 64

video:
  episodes: 2
  fps: 20

coupling:
  offsets_mm: [-10, -6, -3, -1.5, 0, 1.5, 3, 6, 10]
  depths: [1.0, 0.83, 0.67, 0.5, 0.33, 0.17]
