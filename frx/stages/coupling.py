"""Physical coupling study (issue 2): do the phases depend on how the previous one ended?

1. Grasp offset -> insertion. The expert grasps the handle `d` m off its centre; an insertion
   controller that *assumes* the nominal (centred) grasp then tries to insert. For contrast, the
   privileged controller (which reads the actual grasp) runs on the same offsets.
2. Engagement depth -> rotation. From the expert's own INSERT-complete states, the rotation
   controller holds the jaws at a given fraction of their height on the nut while it turns.
   Success is physical: the nut turned >= 60 deg within the ROTATE horizon.

Each sweep is one compiled program: the perturbation is a per-env array, not a static config.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np

from frx.sim import state_io
from frx.sim.expert import Expert, ExpertConfig, Perturbation
from frx.sim.wrench_task import GRASP, INSERT, ROTATE, WrenchTask


def _rollout(task: WrenchTask, expert: Expert, steps: int):
    def body(carry, _):
        state, perturb = carry
        action = jax.vmap(expert.act)(state, perturb)
        return (task.batched.step_batch(state, action), perturb), None

    @jax.jit
    def run(state, perturb):
        (final, _), _ = jax.lax.scan(body, (state, perturb), None, length=steps)
        return final

    return run


def grasp_offset_curve(task: WrenchTask, offsets: list[float], per_point: int, seed: int) -> dict:
    """Insertion success (of grasped episodes) vs grasp offset, nominal vs privileged controller."""
    n = len(offsets) * per_point
    offs = jp.repeat(jp.asarray(offsets, jp.float32), per_point)
    perturb = Perturbation(offs, jp.ones(n))
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    steps = task.config.horizons[GRASP] + task.config.horizons[INSERT]
    out = {"offset_m": list(offsets)}
    for name, nominal in (("nominal", True), ("privileged", False)):
        start = task.batched.reset(keys).replace(final_phase=jp.full(n, INSERT, jp.int32))
        final = _rollout(task, Expert(task, ExpertConfig(nominal_grasp=nominal)), steps)(start, perturb)
        grasped = np.asarray((final.phase >= INSERT) | final.success).reshape(len(offsets), -1)
        inserted = np.asarray(final.success).reshape(len(offsets), -1)
        out[f"{name}_grasp"] = grasped.mean(1).tolist()
        out[f"{name}_insert"] = (inserted.sum(1) / np.maximum(grasped.sum(1), 1)).tolist()
        out[f"{name}_n_grasped"] = grasped.sum(1).tolist()
    return out


def depth_curve(task: WrenchTask, bank: dict[str, np.ndarray], depths: list[float],
                per_point: int) -> dict:
    """Nut turned >= 60 deg (and the `nut_rotated` predicate) vs engagement depth."""
    m = bank["variant"].shape[0]
    idx = np.arange(len(depths) * per_point) % m
    start = state_io.restore(task, {k: v[idx] for k, v in bank.items()})
    rot = jp.full(idx.size, ROTATE, jp.int32)
    start = start.replace(phase=rot, final_phase=rot, phase_step=jp.zeros_like(start.phase_step))
    dep = jp.repeat(jp.asarray(depths, jp.float32), per_point)
    perturb = Perturbation(jp.zeros(idx.size), dep)
    final = _rollout(task, Expert(task), task.config.horizons[ROTATE])(start, perturb)
    turned = np.asarray(final.data.qpos[:, task.idx.nut_qpos] - final.nut_angle0)
    ok = (turned >= task.config.rotate_goal).reshape(len(depths), -1)
    return {"depth": list(depths), "turned_60": ok.mean(1).tolist(),
            "rotated_predicate": np.asarray(final.success).reshape(len(depths), -1).mean(1).tolist(),
            "n": per_point}


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g, d = result["grasp_offset"], result["depth"]
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
    mm = np.asarray(g["offset_m"]) * 1000
    ax[0].plot(mm, g["nominal_insert"], "o-", label="nominal-grasp controller")
    ax[0].plot(mm, g["privileged_insert"], "s--", label="privileged controller")
    ax[0].set(xlabel="grasp offset along the handle (mm)", ylabel="INSERT success | grasped",
              ylim=(-0.03, 1.03), title="grasp -> insert")
    ax[0].legend(fontsize=8)
    ax[1].plot(d["depth"], d["turned_60"], "o-", label="nut turned >= 60 deg")
    ax[1].plot(d["depth"], d["rotated_predicate"], "s--", label="nut_rotated predicate")
    ax[1].set(xlabel="engagement depth (fraction of jaw height)", ylabel="ROTATE success",
              ylim=(-0.03, 1.03), title="insert -> rotate")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(task: WrenchTask, bank_path: Path, out_dir: Path, offsets: list[float], depths: list[float],
        per_point: int, seed: int) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    result = {"grasp_offset": grasp_offset_curve(task, offsets, per_point, seed),
              "depth": depth_curve(task, state_io.load(bank_path), depths, per_point)}
    (out_dir / "coupling.json").write_text(json.dumps(result, indent=2))
    try:
        plot(result, out_dir / "coupling.png")
    except ImportError as e:  # a bare GPU image may lack matplotlib; the JSON is the result
        print(f"coupling: no plot ({e}); re-plot later with frx.stages.coupling.plot")
    return result


def stage(job) -> dict:
    """`frx coupling` (frx.pipeline): the curves from the expert's ROTATE start states."""
    from frx.pipeline import K, bank

    c = job.cfg.coupling
    res = run(job.task, job.path(bank(K)), job.out, [float(x) / 1000 for x in c.offsets_mm],
              [float(x) for x in c.depths], int(c.per_point), int(job.cfg.seed))
    print(f"coupling -> {job.out}")
    g, d = res["grasp_offset"], res["depth"]
    print("  offset mm   nominal  privileged")
    for o, a, b in zip(c.offsets_mm, g["nominal_insert"], g["privileged_insert"], strict=True):
        print(f"  {float(o):9.1f}   {a:7.3f}  {b:10.3f}")
    print("  depth   turned>=60  predicate")
    for x, a, b in zip(d["depth"], d["turned_60"], d["rotated_predicate"], strict=True):
        print(f"  {x:5.2f}   {a:10.3f}  {b:9.3f}")
    return {}
