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
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("FRX_JAX_CACHE", os.path.expanduser("~/.cache/frx-jax")))
from frx.sim import robot  # noqa: E402  (after sys.path)
from frx.sim.expert import Expert, Perturbation  # noqa: E402
from frx.sim.wrench_task import PHASE_NAMES, WrenchTask, build_mj_model  # noqa: E402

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
    substeps = task.config.substeps
    if os.environ.get("FRX_SUBSTEPS"):  # e.g. FRX_SUBSTEPS=5: the same 50 ms control step in 5 physics steps
        substeps = int(os.environ["FRX_SUBSTEPS"])
        m.opt.timestep = m.opt.timestep * task.config.substeps / substeps
    for _ in range(sum(task.config.horizons)):
        s, ctrl = pre(s, d.qpos, d.qvel, d.xpos, d.xquat, depth)
        d.ctrl[:] = np.asarray(ctrl)
        for _ in range(substeps):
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


if __name__ == "__main__" and sys.argv[1] != "census":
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


# ------------------------------------------------------------------ per-phase contact sets
# `census LO N`: the expert's full episodes from reset on the full model; per phase and pair, the
# share of control steps with an active contact and the closest approach. Then every phase again
# from the same start states (reset; where the full run entered INSERT; where it entered ROTATE),
# once on the full model and once on that phase's model (WrenchTask.for_phase): the paired
# per-phase success rates that say whether the phase model changes the task.
#   python tools/c_engine_check.py census 0 120 /tmp/census.json

_STATE = ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "time", "mocap_pos", "mocap_quat")


def _copy_state(src, m):
    d = mujoco.MjData(m)
    for f in _STATE:
        if f == "time":
            d.time = src.time
        else:
            getattr(d, f)[...] = getattr(src, f)
    mujoco.mj_forward(m, d)
    return d


def _full_episode(seed: int, census: dict):
    """Full task from reset on the full model; returns (outcome, {phase: (jax state, C data)})
    and adds each control step's contacts to `census[phase]`."""
    s = reset(jax.random.PRNGKey(seed))
    m, d = task.to_mujoco(s)
    starts = {0: (s, _copy_state(d, m))}
    npair = m.npair
    for _ in range(sum(task.config.horizons)):
        ph = int(s.phase)
        c = census.setdefault(ph, {"steps": 0, "active": np.zeros(npair), "min_dist": np.full(npair, np.inf)})
        s, ctrl = pre(s, d.qpos, d.qvel, d.xpos, d.xquat, 1.0)
        d.ctrl[:] = np.asarray(ctrl)
        touched = np.zeros(npair, bool)
        for _ in range(task.config.substeps):
            mujoco.mj_step(m, d)
            for i in range(d.ncon):
                touched[_pair_of(m, d.contact[i].geom1, d.contact[i].geom2)] = True
        c["steps"] += 1
        c["active"] += touched
        for p in range(npair):
            dist = mujoco.mj_geomDistance(m, d, m.pair_geom1[p], m.pair_geom2[p], 0.2, None)
            c["min_dist"][p] = min(c["min_dist"][p], dist)
        if not np.isfinite(d.qvel).all() or np.abs(d.qvel).max() > task.config.max_qvel:
            return "D", starts
        s = post(s, d.qpos, d.qvel, d.xpos, d.xquat, False)
        if int(s.phase) != ph and int(s.phase) not in starts:
            starts[int(s.phase)] = (s, _copy_state(d, m))
        if bool(s.done):
            break
    return ("S" if bool(s.success) else "GIR"[int(s.phase)]), starts


_PAIR_INDEX = {}


def _pair_of(m, g1, g2) -> int:
    if not _PAIR_INDEX:
        for p in range(m.npair):
            _PAIR_INDEX[frozenset((int(m.pair_geom1[p]), int(m.pair_geom2[p])))] = p
    return _PAIR_INDEX[frozenset((int(g1), int(g2)))]


def _phase_episode(s, d0, m0, phase: int, model_task):
    """One phase alone from (s, d0) on `model_task`'s pairs: 'S' success, 'F' timeout, 'D'
    diverged; plus the final qpos."""
    m = build_mj_model(model_task.pairs)
    m.geom_size[:] = m0.geom_size
    m.geom_pos[:] = m0.geom_pos
    m.body_pos[:] = m0.body_pos
    d = _copy_state(d0, m)
    s = s.replace(final_phase=jp.asarray(phase, jp.int32))
    for _ in range(task.config.horizons[phase]):
        s, ctrl = pre(s, d.qpos, d.qvel, d.xpos, d.xquat, 1.0)
        d.ctrl[:] = np.asarray(ctrl)
        for _ in range(task.config.substeps):
            mujoco.mj_step(m, d)
        if not np.isfinite(d.qvel).all() or np.abs(d.qvel).max() > task.config.max_qvel:
            return "D", d.qpos.copy()
        s = post(s, d.qpos, d.qvel, d.xpos, d.xquat, False)
        if bool(s.done):
            break
    return ("S" if bool(s.success) else "F"), d.qpos.copy()


def census_main(lo: int, n: int, out: str | None) -> dict:
    import json
    import time

    census, full_codes = {}, []
    per_phase = {k: {"full": [], "phase": [], "max_qpos_diff": []} for k in range(3)}
    m_full = build_mj_model()
    t0 = time.time()
    for seed in range(lo, lo + n):
        code, starts = _full_episode(seed, census)
        full_codes.append(code)
        for k, (s, d) in sorted(starts.items()):
            m0, _ = task.to_mujoco(s)
            a, qa = _phase_episode(s, d, m0, k, task)
            b, qb = _phase_episode(s, d, m0, k, task.for_phase(k))
            per_phase[k]["full"].append(a)
            per_phase[k]["phase"].append(b)
            per_phase[k]["max_qpos_diff"].append(float(np.abs(qa - qb).max()))
        print(seed, code, {k: (v["full"][-1], v["phase"][-1]) for k, v in per_phase.items() if v["full"]},
              f"{time.time() - t0:.0f}s", flush=True)
    names = [f"{mujoco.mj_id2name(m_full, mujoco.mjtObj.mjOBJ_GEOM, m_full.pair_geom1[p])}-"
             f"{mujoco.mj_id2name(m_full, mujoco.mjtObj.mjOBJ_GEOM, m_full.pair_geom2[p])}"
             for p in range(m_full.npair)]
    result = {"seeds": [lo, lo + n - 1], "full_task": "".join(full_codes), "census": {}, "phases": {}}
    for k in sorted(census):
        c = census[k]
        result["census"][PHASE_NAMES[k]] = {
            "control_steps": c["steps"],
            "pairs": {names[p]: {"active_frac": float(c["active"][p] / c["steps"]),
                                 "min_dist_mm": float(1000 * c["min_dist"][p])} for p in range(len(names))}}
    for k, v in per_phase.items():
        diff = sum(a != b for a, b in zip(v["full"], v["phase"], strict=True))
        result["phases"][PHASE_NAMES[k]] = {
            "episodes": len(v["full"]), "full_success": v["full"].count("S"),
            "phase_success": v["phase"].count("S"), "outcomes_differ": diff,
            "full_diverged": v["full"].count("D"), "phase_diverged": v["phase"].count("D"),
            "max_final_qpos_diff": max(v["max_qpos_diff"], default=0.0),
            "median_final_qpos_diff": float(np.median(v["max_qpos_diff"])) if v["max_qpos_diff"] else 0.0,
            "phase_pairs": len(task.for_phase(k).pairs)}
    if out:
        Path(out).write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__" and sys.argv[1] == "census":
    r = census_main(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] if len(sys.argv) > 4 else None)
    for ph, c in r["census"].items():
        print(f"{ph}: {c['control_steps']} control steps")
        for name, v in c["pairs"].items():
            print(f"  {name:<20} active {100 * v['active_frac']:6.2f}%  min dist {v['min_dist_mm']:8.2f} mm")
    for ph, v in r["phases"].items():
        print(ph, v)
