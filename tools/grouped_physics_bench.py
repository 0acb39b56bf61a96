"""Grouped residual-env physics: all G groups on the full model in one batch, or each group on
its phase model (groups sharing a model batched together), as train-residual does with
contacts=full / contacts=phase. Physics only, held wrench, the expert's phase starts.
Ratios only on a CPU.

  python tools/grouped_physics_bench.py 16 10     # envs per group, control steps
"""

import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("FRX_JAX_CACHE", os.path.expanduser("~/.cache/frx-jax")))
from frx.bench import HOLD, REST, phase_starts  # noqa: E402
from frx.rl.residual_env import grouped_physics  # noqa: E402
from frx.sim.wrench_task import WrenchTask  # noqa: E402


def main(b: int, steps: int) -> None:
    task = WrenchTask()
    later = phase_starts(task, b, 2)
    reset = task.batched.reset(jax.random.split(jax.random.PRNGKey(0), b))
    es = jax.tree.map(lambda *x: jp.stack(x), reset, later[1][0], later[2][0])  # [3, b]
    action = jp.stack([jp.broadcast_to(REST, (b, 7)), jp.broadcast_to(HOLD, (b, 7)),
                       jp.broadcast_to(HOLD, (b, 7))])
    times = {}
    for name, pt in (("full", None), ("phase", tuple(task.for_phase(k) for k in range(3)))):
        step = grouped_physics(task, 3, b, pt)
        run = jax.jit(lambda s, step=step: jax.lax.scan(lambda c, _: (step(c, action), None), s, None,
                                                        length=steps)[0].data.qpos.sum())
        t0 = time.perf_counter()
        compiled = run.lower(es).compile()
        ct = time.perf_counter() - t0
        jax.block_until_ready(compiled(es))
        best = []
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(es))
            best.append(time.perf_counter() - t0)
        times[name] = min(best)
        print(f"{name}: {3 * b * steps / min(best):.1f} steps/s (best of 3; compile {ct:.0f} s)", flush=True)
    print(f"phase / full time per step: {times['phase'] / times['full']:.3f}")


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]))
