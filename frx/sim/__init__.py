"""The simulator: the wrench-nut task on MuJoCo-MJX, its expert, cameras and state files."""

from frx.sim import cpu_linalg as _cpu_linalg

_cpu_linalg.install()  # before any program is lowered: big CPU batches must not deadlock
