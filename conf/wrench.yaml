# The wrench-nut experiment. Every key, its type, its default and its allowed range is declared
# once, in frx/schema.py (`frx_schema` below); this file sets what is particular to the
# experiment, and the scale preset (conf/scale/*.yaml, after this file) sets the counts.
# Override any key from the CLI:
#   frx collect-demos --config wrench scale=smoke run_dir=runs/dev seed=1
defaults:
  - frx_schema
  - _self_
  - scale: paper

task_name: wrench_nut   # a run directory holds one task's artifacts (checked by every stage)
run_dir: runs/wrench

# Algorithm 2's data as the paper-scale result is measured (NOTES.md, sessions 33-34). The base
# is deterministic (its flow sampled from its centre) and so is the simulator: labels from
# pi_{k+1}'s mean would make K_rep rollouts one outcome repeated, so they sample its residual
# from its Gaussian policy. At GRASP -> INSERT the constant residual's grasps lie 4-6 base sds
# from the base's own (the predictor fitted on the base alone never sees them), so the GRASP
# terminal states are collected under a zero-mean residual of std 0.223; INSERT's residual ends
# inside the base's spread, and boundary 2 keeps the base alone.
foresight:
  terminal_noise: 0.223
  terminal_noise_phases: [1]
  stochastic_labels: true
