"""C-engine check: does a stepped (chamfer-proxy) nut top make shallow engagement fail?

Exploratory, not part of the package: the expert runs in JAX, the physics in MuJoCo's C engine.
Usage: python tools/stepped_nut_check.py {step|flat} 1.0,0.5,0.33 16
`step` swaps in tools/nut_step.xml (three extra top boxes) and splits the nut into a full-width
lower 60% and a top 40% at 0.85 x across-flats. ROTATE runs to its horizon (final_phase=3), so
late divergences there come from the hand hitting its yaw joint limit, not from the contact.
"""

import os
import sys

import jax
import jax.numpy as jp
import mujoco
import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
jax.config.update("jax_compilation_cache_dir", os.path.expanduser("~/.cache/frx-jax"))
import frx.sim.wrench_task as wt  # noqa: E402  (after sys.path)

STEP = sys.argv[1] == "step"
if STEP:
    wt.ASSET = __import__("pathlib").Path(__file__).with_name("nut_step.xml")
    orig = wt.WrenchTask._variant_geometry

    def vg(self):
        sizes, poses = orig(self)
        m = self.mj_model
        H = self.config.nut_height
        low = 0.6 * H
        for i, af in enumerate(self.config.across_flats):
            for g in self.idx.nut_geoms:
                sizes[i, g] = wt._hex_box_sizes(af, low)
                poses[i, g] = [0, 0, low / 2]
            for j in range(3):
                g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"nut_t{j}")
                sizes[i, g] = wt._hex_box_sizes(0.85 * af, H - low)
                poses[i, g] = [0, 0, low + (H - low) / 2]
        return sizes, poses

    wt.WrenchTask._variant_geometry = vg
from frx.sim import robot  # noqa: E402  (after the patch)
from frx.sim.expert import Expert, Perturbation  # noqa: E402

task = wt.WrenchTask()
ex = Expert(task)


@jax.jit
def pre(state, qpos, qvel, xpos, xquat, depth):
    state = state.replace(data=state.data.replace(qpos=qpos, qvel=qvel, xpos=xpos, xquat=xquat))
    p = Perturbation(jp.asarray(0.0), jp.where(state.phase == 2, depth, 1.0))
    a = ex.act(state, p)
    h = task.idx.hand_qpos
    tp, tq, g = robot.apply_action(state.target_pos, state.target_quat, qpos[h : h + 3], a)
    return state.replace(target_pos=tp, target_quat=tq, gripper=g), robot.joint_targets(
        tp, tq, qpos[h + 3 : h + 6], g
    )


@jax.jit
def post(state, qpos, qvel, xpos, xquat):
    state = state.replace(
        data=state.data.replace(qpos=qpos, qvel=qvel, xpos=xpos, xquat=xquat), phase_step=state.phase_step + 1
    )
    return task._advance_phase(
        state.replace(final_phase=jp.asarray(3))
    )  # never "succeed": run ROTATE to its horizon


reset = jax.jit(task.reset)


def episode(seed, depth):
    s = reset(jax.random.PRNGKey(seed))
    m, d = task.to_mujoco(s)
    for _ in range(560):
        s, ctrl = pre(s, d.qpos, d.qvel, d.xpos, d.xquat, depth)
        d.ctrl[:] = np.asarray(ctrl)
        for _ in range(10):
            mujoco.mj_step(m, d)
        if not np.isfinite(d.qvel).all() or np.abs(d.qvel).max() > 200:
            return "D"
        s = post(s, d.qpos, d.qvel, d.xpos, d.xquat)
        if bool(s.done):
            break
    if int(s.phase) < 2:
        return "X"  # never reached ROTATE
    return "S" if float(d.qpos[0] - s.nut_angle0) >= np.deg2rad(60) else "F"


for depth in map(float, sys.argv[2].split(",")):
    r = [episode(sd, depth) for sd in range(int(sys.argv[3]))]
    n = sum(x in "SF" for x in r)
    print(
        sys.argv[1],
        "depth",
        depth,
        "turned>=60:",
        sum(x == "S" for x in r),
        "/",
        n,
        "reached rotate;",
        "".join(r),
        flush=True,
    )
