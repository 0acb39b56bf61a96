"""Can the scripted ROTATE expert rotate from the insertions the policies actually make?
(NOTES.md, sessions 37-38: INSERT -> ROTATE bounds the full task; the policies insert with
~5 deg of tilt where the expert's ROTATE starts have 0.4.)

  python tools/rotate_from_insertions.py RUN_DIR [N=256] [METHOD=foresight]

Runs the expert's ROTATE phase alone (the full contact model, ROTATE's horizon) from N of
METHOD's successful INSERT terminal states (eval/terminals, held-out oracle starts) and from N
of the expert's own held-out ROTATE starts (demos/eval_rotate.npz), and prints the success of
each, the policy insertions' by tilt quintile. If the expert rotates from tilted insertions,
ROTATE demos and a start bank made from such insertions can teach the ROTATE policies to;
if it does not, the tilt is physical and INSERT must leave the nut straighter.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from frx import build  # noqa: E402
from frx.compiled import persist_compilations, use_cpu_compile_flags  # noqa: E402
from frx.config import load  # noqa: E402
from frx.sim import state_io  # noqa: E402
from frx.sim.expert import Expert  # noqa: E402
from frx.sim.wrench_task import ROTATE  # noqa: E402
from frx.stages.label_rollouts import _starts  # noqa: E402


def expert_rotate(task, rows: dict, seed: int = 0) -> np.ndarray:
    """Success of the expert's ROTATE phase from each row (state_io arrays)."""
    rows = {k: jp.asarray(v) for k, v in rows.items()}
    st = _starts(task)(rows, jp.asarray(ROTATE), jax.random.PRNGKey(seed))  # ends with ROTATE
    expert = Expert(task)

    def body(s, _):
        return task.batched.step_batch(s, jax.vmap(expert.act)(s)), None

    final = jax.jit(lambda s: jax.lax.scan(body, s, None, length=task.config.horizons[ROTATE])[0])(st)
    return np.asarray(final.success, bool)


def main(run: Path, n: int, method: str) -> None:
    cfg = load("wrench", ["scale=paper", f"run_dir={run}"])
    task = build.make_task(cfg)
    geom = jax.jit(jax.vmap(task.insertion_geometry))
    files = sorted((run / "eval" / "terminals").glob(f"{method}_insert_*.npz"))
    if not files:
        sys.exit(f"rotate_from_insertions: no {method}_insert_*.npz in {run / 'eval' / 'terminals'}")
    a = state_io.load(max(files, key=lambda f: f.stat().st_mtime))  # the newest measurement
    ok = np.nonzero(np.asarray(a["success"], bool))[0][:n]
    policy_rows = {k: np.asarray(v)[ok] for k, v in a.items() if k != "success"}
    ref = state_io.load(run / "demos" / "eval_rotate.npz")
    ref_rows = {k: np.asarray(v)[:n] for k, v in ref.items()}
    for name, rows in ((f"{method}'s INSERT successes", policy_rows), ("expert's ROTATE starts", ref_rows)):
        t = time.time()
        won = expert_rotate(task, rows)
        tilt = np.degrees(np.asarray(geom(state_io.restore(task, rows))["tilt"]))
        print(f"{name}: expert ROTATE success {won.mean():.3f} of {len(won)} "
              f"(tilt median {np.median(tilt):.2f} deg; {time.time() - t:.0f}s)", flush=True)
        if name.startswith(method):
            edges = np.percentile(tilt, [20, 40, 60, 80])
            q = np.digitize(tilt, edges)
            print("  by tilt quintile: " + ", ".join(
                f"{lo:.1f}-{hi:.1f} deg {won[q == i].mean():.2f}"
                for i, (lo, hi) in enumerate(zip([tilt.min(), *edges], [*edges, tilt.max()], strict=True))))


if __name__ == "__main__":
    use_cpu_compile_flags()
    persist_compilations()
    args = sys.argv[1:]
    main(Path(args[0]), int(args[1]) if len(args) > 1 else 256, args[2] if len(args) > 2 else "foresight")
