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
