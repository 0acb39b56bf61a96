"""MJX check of the per-phase contact models (WrenchTask.for_phase), on whatever JAX device.

The expert runs the full task from reset on the full model; its states where each phase began
are then run again as that phase alone, once on the full model and once on the phase's model,
from the same states with the same keys. Prints per-phase success of both and the largest final
qpos difference. (The C-engine version with more episodes: tools/c_engine_check.py census.)

  python tools/phase_contacts_mjx.py 16 0 /tmp/phase_mjx.json   # envs, seed, json
"""

import functools
import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("FRX_JAX_CACHE", os.path.expanduser("~/.cache/frx-jax")))
from frx.sim.expert import Expert  # noqa: E402
from frx.sim.wrench_task import PHASE_NAMES, WrenchTask  # noqa: E402
from frx.stages.collect_demos import _expert_chunk  # noqa: E402


@functools.cache  # one program per model: INSERT and ROTATE share theirs
def phase_rollout(task: WrenchTask, steps: int):
    expert = Expert(task)

    def body(s, _):
        return task.batched.step_batch(s, jax.vmap(expert.act)(s)), None

    return jax.jit(lambda s: jax.lax.scan(body, task.adopt(s), None, length=steps)[0])


def main(n: int, seed: int, out: str | None) -> dict:
    full = WrenchTask()
    t0 = time.time()
    s0 = full.batched.reset(jax.random.split(jax.random.PRNGKey(seed), n))
    final, b1, b2, _ = _expert_chunk(full, Expert(full), sum(full.config.horizons))(s0)
    print(f"full task: {int(np.asarray(final.success).sum())}/{n} ({time.time() - t0:.0f}s)", flush=True)
    phase = np.asarray(final.phase)
    ok = np.asarray(final.success)
    reached = {0: np.ones(n, bool), 1: (phase >= 1) | ok, 2: (phase >= 2) | ok}
    starts = {0: s0, 1: b1, 2: b2}
    steps = max(full.config.horizons)
    result = {"envs": n, "seed": seed, "full_task_success": int(ok.sum()), "phases": {}}
    for k in range(3):
        st = starts[k].replace(final_phase=jp.full((n,), k, jp.int32), done=jp.zeros(n, bool))
        outs = {}
        for name, t in (("full", full), ("phase", full.for_phase(k))):
            t1 = time.time()
            outs[name] = phase_rollout(t, steps)(st)
            print(f"  {PHASE_NAMES[k]} on the {name} model: {time.time() - t1:.0f}s", flush=True)
        r = reached[k]
        sa, sb = np.asarray(outs["full"].success)[r], np.asarray(outs["phase"].success)[r]
        dq = np.abs(np.asarray(outs["full"].data.qpos) - np.asarray(outs["phase"].data.qpos))[r].max(axis=1)
        result["phases"][PHASE_NAMES[k]] = {
            "episodes": int(r.sum()), "full_success": int(sa.sum()), "phase_success": int(sb.sum()),
            "outcomes_differ": int((sa != sb).sum()), "phase_contact_slots": full.for_phase(k).contact_slots,
            "max_final_qpos_diff": float(dq.max()), "median_final_qpos_diff": float(np.median(dq)),
            "nan_resets": [int(np.asarray(outs[m].nan_resets)[r].sum()) for m in ("full", "phase")]}
        print(PHASE_NAMES[k], result["phases"][PHASE_NAMES[k]], flush=True)
    if out:
        Path(out).write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3] if len(sys.argv) > 3 else None)
