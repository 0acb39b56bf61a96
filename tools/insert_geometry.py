"""Where INSERT -> ROTATE is lost, from a run directory's own states (NOTES.md, session 37).

  python tools/insert_geometry.py RUN_DIR

1. The insertion geometry (depth, axis offset, tilt, flat yaw error; WrenchTask.insertion_geometry)
   of the successful INSERT terminal states each method's evaluation kept (eval/terminals),
   beside the expert's held-out ROTATE starts the ROTATE policies were cloned from and trained on.
2. Boundary 2's labels (kappa / K_rep: ROTATE successes of pi_3 from each of the base's INSERT
   terminal states) by quintile of each geometric error, with its correlation: which errors
   ROTATE does not forgive.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import numpy as np

from frx import build
from frx.config import load
from frx.sim import state_io


def main(run: Path) -> None:
    cfg = load("wrench", ["scale=paper", f"run_dir={run}"])
    task = build.make_task(cfg)
    geom = jax.jit(jax.vmap(task.insertion_geometry))

    def errors(arrays: dict) -> dict[str, np.ndarray]:
        g = {k: np.asarray(v) for k, v in geom(state_io.restore(task, arrays)).items()}
        return {"depth": g["depth"], "offset_mm": 1000 * g["offset"], "tilt_deg": np.degrees(g["tilt"]),
                "yaw_err_deg": np.degrees(g["yaw_error"])}

    print("| states | n | " + " | ".join(["depth", "axis offset mm", "tilt deg", "flat yaw error deg"])
          + " |  (p10 / median / p90)\n|---|---:|---|---|---|---|")

    def row(name: str, e: dict, ok: np.ndarray) -> None:
        q = lambda x: " / ".join(f"{v:.2f}" for v in np.percentile(x[ok], [10, 50, 90]))  # noqa: E731
        print(f"| {name} | {int(ok.sum())} | " + " | ".join(q(e[k]) for k in e) + " |")

    rot = state_io.load(run / "demos" / "eval_rotate.npz")
    e = errors(rot)
    row("expert's ROTATE starts (eval_rotate)", e, np.ones(len(e["depth"]), bool))
    for f in sorted((run / "eval" / "terminals").glob("*_insert_*.npz")):
        a = state_io.load(f)
        name = f.stem.rsplit("_insert_", 1)[0]
        row(f"{name}'s INSERT successes", errors(a), np.asarray(a["success"], bool))
    labels = run / "labels" / "phase_2" / "labels.npz"
    if not labels.exists():
        return
    with np.load(labels) as z:
        y = z["kappa"] / float(z["k_rep"])
    e = errors(state_io.load(run / "terminals" / "phase_2" / "terminals.npz"))
    print(f"\nboundary 2's labels (n {len(y)}, mean {y.mean():.3f}) by quintile of each error:")
    for name, x in e.items():
        edges = np.percentile(x, [0, 20, 40, 60, 80, 100])
        cells = [f"[{lo:.2f}, {hi:.2f}] {y[(x >= lo) & (x <= hi)].mean():.2f}"
                 for lo, hi in zip(edges[:-1], edges[1:], strict=True)]
        print(f"  {name:12s} r = {np.corrcoef(x, y)[0, 1]:+.2f}:  " + "  ".join(cells))


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]))
