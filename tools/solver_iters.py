"""The MJX constraint solver's work in the expert's full task, per line-search setting (issue 17).

MJX's solver is a while_loop (at most opt.iterations = 8, stopping on opt.tolerance); each of its
iterations runs the line search as a scan of fixed length opt.ls_iterations whose body is a
lax.cond, which vmap turns into a select, so every solver iteration pays all of the line
search. Under vmap the outer loop runs until the batch's slowest env stops, so the cost per
step is the batch's max. solver.solve is patched to keep its iteration count in
d._impl.solver_niter (the last substep of each control step is sampled).

  python tools/solver_iters.py stats N[:SEED] TOL[/LS] ...   # success, NaN resets, iterations
  python tools/solver_iters.py time N T LS ...                # CPU/GPU env-steps/s, T control steps
"""

import inspect
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("FRX_JAX_CACHE", os.path.expanduser("~/.cache/frx-jax")))
from mujoco.mjx._src import solver  # noqa: E402

from frx.sim.expert import Expert  # noqa: E402
from frx.sim.wrench_task import TaskConfig, WrenchTask  # noqa: E402


def _count_solver_iterations() -> None:
    src = inspect.getsource(solver.solve).replace(
        "'_impl.efc_force': ctx.efc_force,",
        "'_impl.efc_force': ctx.efc_force, '_impl.solver_niter': ctx.solver_niter,")
    if "_impl.solver_niter" not in src:
        raise SystemExit("mujoco-mjx's solver.solve changed: cannot count its iterations")
    ns = dict(vars(solver))
    exec(src, ns)  # noqa: S102  (a measurement patch of a pinned library's function)
    solver.solve = ns["solve"]


def _expert_scan(task: WrenchTask, steps: int, trace: bool):
    expert = Expert(task)

    def body(s, _):
        s = task.batched.step_batch(s, jax.vmap(expert.act)(s))
        return s, ((s.data._impl.solver_niter, s.phase, s.done) if trace else None)

    return jax.jit(lambda s: jax.lax.scan(body, s, None, length=steps))


def stats(n: int, seed: int, setting: str) -> None:
    tol, _, ls = setting.partition("/")
    task = WrenchTask(TaskConfig(ls_iterations=int(ls or 8)))
    task.mjx_model = task.mjx_model.replace(opt=task.mjx_model.opt.replace(tolerance=float(tol)))
    s0 = task.batched.reset(jax.random.split(jax.random.PRNGKey(seed), n))
    t0 = time.time()
    final, (niter, phase, done) = _expert_scan(task, sum(task.config.horizons), True)(s0)
    niter, phase, live = np.asarray(niter), np.asarray(phase), ~np.asarray(done)
    ok = int(np.asarray(final.success).sum())
    print(f"tol {float(tol):g} ls {int(ls or 8)}: full-task success {ok}/{n}, "
          f"nan resets {int(np.asarray(final.nan_resets).sum())}, {time.time() - t0:.0f}s", flush=True)
    for k, name in enumerate(("GRASP", "INSERT", "ROTATE")):
        sel = live & (phase == k)
        if sel.any():
            bmax = np.where(sel, niter, 0).max(1)[sel.any(1)]
            print(f"  {name}: per-env iterations mean {niter[sel].mean():.2f}, histogram "
                  f"{np.bincount(niter[sel], minlength=9).tolist()}; batch max mean {bmax.mean():.2f}, "
                  f"8 in {np.mean(bmax >= 8):.0%} of steps", flush=True)


def timing(n: int, steps: int, ls: int) -> None:
    task = WrenchTask(TaskConfig(ls_iterations=ls))
    prog = _expert_scan(task, steps, False)
    s0 = task.batched.reset(jax.random.split(jax.random.PRNGKey(0), n))
    jax.block_until_ready(prog(s0))
    best = float("inf")
    for _ in range(2):
        t0 = time.time()
        jax.block_until_ready(prog(s0))
        best = min(best, time.time() - t0)
    print(f"ls {ls}: {n * steps / best:.0f} env-steps/s (best of 2: {best:.1f} s) on {jax.devices()[0]}",
          flush=True)


if __name__ == "__main__":
    mode, args = sys.argv[1], sys.argv[2:]
    if mode == "stats":
        _count_solver_iterations()
        n, _, seed = args[0].partition(":")
        for setting in args[1:]:
            stats(int(n), int(seed or 0), setting)
    elif mode == "time":
        for ls in args[2:]:
            timing(int(args[0]), int(args[1]), int(ls))
    else:
        raise SystemExit(__doc__)
