"""Closed-loop check of the scripted expert against MuJoCo's C engine (fast model iteration).

The expert and the phase logic run in JAX, the physics in `mujoco.mj_step` on the same model, one
episode at a time: ~1 s per episode on a laptop CPU, versus minutes of MJX compile for a batch.
Not part of the package; the MJX numbers (`frx collect-demos`, `frx coupling`) are the ones that count.

  python tools/c_engine_check.py expert 0 64        # full task from reset, seeds 0..63
  python tools/c_engine_check.py depth 1.0,0.5,0.33 16   # ROTATE at a given seat depth
"""

import os
import sys
from collections import Counter
from pathlib import Path

import jax
import jax.numpy as jp
import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
jax.config.update("jax_compilation_cache_dir", os.path.expanduser("~/.cache/frx-jax"))
from frx.sim import robot  # noqa: E402  (after sys.path)
from frx.sim.expert import Expert, Perturbation  # noqa: E402
from frx.sim.wrench_task import WrenchTask  # noqa: E402

task = WrenchTask()
expert = Expert(task)


@jax.jit
def pre(state, qpos, qvel, xpos, xquat, depth):
    state = state.replace(data=state.data.replace(qpos=qpos, qvel=qvel, xpos=xpos, xquat=xquat))
    a = expert.act(state, Perturbation(jp.asarray(0.0), jp.where(state.phase == 2, depth, 1.0)))
    h = task.idx.hand_qpos
    tp, tq, g = robot.apply_action(state.target_pos, state.target_quat, qpos[h:h + 3], a)
    ctrl = robot.joint_targets(tp, tq, qpos[h + 3:h + 6], g)
    return state.replace(target_pos=tp, target_quat=tq, gripper=g), ctrl


@jax.jit
def post(state, qpos, qvel, xpos, xquat, run_out):
    data = state.data.replace(qpos=qpos, qvel=qvel, xpos=xpos, xquat=xquat)
    state = state.replace(data=data, phase_step=state.phase_step + 1)
    # run_out: ROTATE runs to its horizon so the turned angle, not the predicate, is measured.
    return task._advance_phase(state.replace(final_phase=jp.where(run_out, 3, state.final_phase)))


reset = jax.jit(task.reset)


def episode(seed: int, depth: float, run_out: bool) -> tuple[str, int]:
    s = reset(jax.random.PRNGKey(seed))
    m, d = task.to_mujoco(s)
    if os.environ.get("FRX_SOLVER"):  # e.g. FRX_SOLVER=4,4: solver / line-search iterations
        m.opt.iterations, m.opt.ls_iterations = map(int, os.environ["FRX_SOLVER"].split(","))
    for _ in range(sum(task.config.horizons)):
        s, ctrl = pre(s, d.qpos, d.qvel, d.xpos, d.xquat, depth)
        d.ctrl[:] = np.asarray(ctrl)
        for _ in range(task.config.substeps):
            mujoco.mj_step(m, d)
        if not np.isfinite(d.qvel).all() or np.abs(d.qvel).max() > task.config.max_qvel:
            return "D", int(s.variant)  # diverged
        s = post(s, d.qpos, d.qvel, d.xpos, d.xquat, run_out)
        if bool(s.done):
            break
    if run_out:
        if int(s.phase) < 2:
            return "X", int(s.variant)  # never reached ROTATE
        turned = float(d.qpos[task.idx.nut_qpos] - s.nut_angle0)
        return ("S" if turned >= task.config.rotate_goal else "F"), int(s.variant)
    return ("S" if bool(s.success) else "GIR"[int(s.phase)]), int(s.variant)


if __name__ == "__main__":
    mode = sys.argv[1]
    if mode == "expert":
        lo, n = int(sys.argv[2]), int(sys.argv[3])
        res = [episode(sd, 1.0, False) for sd in range(lo, lo + n)]
        codes = "".join(r for r, _ in res)
        print("expert seeds", lo, "..", lo + n - 1, ":", codes.count("S"), "/", n, "full success;",
              "failed in phase:", dict(Counter(c for c in codes if c != "S")), codes)
        for v in range(task.n_variants):
            rv = [r for r, var in res if var == v]
            print(f"  variant {v}: {rv.count('S')}/{len(rv)}")
    else:
        for depth in map(float, sys.argv[2].split(",")):
            codes = "".join(episode(sd, depth, True)[0] for sd in range(int(sys.argv[3])))
            n = sum(c in "SF" for c in codes)
            print("depth", depth, "turned >= 60 deg:", codes.count("S"), "/", n, "reached ROTATE;", codes,
                  flush=True)
