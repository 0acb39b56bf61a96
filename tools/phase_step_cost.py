"""CPU step-cost ratios of the phase models vs the full model (ratios only on a CPU).

Times the 100-step expert rollouts of tests/test_dynamics.py (2 envs; the same programs, so the
persistent compilation cache serves them once that test file has run): the full model and the
GRASP model from the same resets; the full model and the INSERT+ROTATE model from the same
INSERT starts. Then both 64x64 cameras (render only; it does not depend on the contact model)
per env-step, to compose the with-camera ratio.

  FRX_JAX_CACHE=/tmp/frx-cache python tools/phase_step_cost.py
"""

import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jp

root = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(root), str(root / "tests")]
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("FRX_JAX_CACHE", os.path.expanduser("~/.cache/frx-jax")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
from test_dynamics import ENVS, STEPS, _first, _phase_of, _program  # noqa: E402

from frx.sim.wrench_task import WrenchTask  # noqa: E402


def best(fn, *args, reps: int = 3) -> float:
    jax.block_until_ready(fn(*args))
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        out.append(time.perf_counter() - t0)
    return min(out)


def main() -> None:
    task = WrenchTask()
    s0 = task.batched.reset(jax.random.split(jax.random.PRNGKey(4), ENVS))
    _, (_, _, full) = _program(task)(s0)
    t_ins = _first(_phase_of(full), 1)
    starts = jax.tree.map(lambda x: jp.stack([x[t_ins[e], e] for e in range(ENVS)]), full)
    cases = {
        "full, from resets": (_program(task), s0),
        "grasp model, from resets": (_program(task.for_phase(0)), s0),
        "full, from INSERT starts": (_program(task), starts),
        "insert+rotate model, from INSERT starts": (_program(task.for_phase(1)), starts),
    }
    # Interleaved rounds, best of each: the CPU is shared, so load drifts between cases.
    rounds = int(os.environ.get("ROUNDS", "5"))
    rows = {k: best(fn, a, reps=1) for k, (fn, a) in cases.items()}
    for _ in range(rounds - 1):
        for k, (fn, a) in cases.items():
            rows[k] = min(rows[k], best(fn, a, reps=1))
    per = {k: v / (ENVS * STEPS) for k, v in rows.items()}
    images = jax.jit(jax.vmap(task.images))
    cam = best(images, s0) / ENVS
    for k, v in per.items():
        print(f"{k:<42} {1e3 * v:8.2f} ms per env-step (physics + expert)")
    print(f"{'both 64x64 cameras (render only)':<42} {1e3 * cam:8.2f} ms per env-step")
    g = per["grasp model, from resets"] / per["full, from resets"]
    i = per["insert+rotate model, from INSERT starts"] / per["full, from INSERT starts"]
    print(f"phase / full step cost, physics: GRASP {g:.3f}, INSERT+ROTATE {i:.3f}")
    gc = (per["grasp model, from resets"] + cam) / (per["full, from resets"] + cam)
    ic = (per["insert+rotate model, from INSERT starts"] + cam) / (per["full, from INSERT starts"] + cam)
    print(f"... with both cameras (composed): GRASP {gc:.3f}, INSERT+ROTATE {ic:.3f}")


if __name__ == "__main__":
    main()
