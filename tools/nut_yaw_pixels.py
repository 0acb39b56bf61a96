"""How many pixels of each camera does the nut's yaw move? (issue 16: is 64 x 64 the limit?)

A behaviour-cloned policy can copy an expert decision only from what its views show. INSERT's
expert turns the wrench to the nut's flats in its first steps, far from the nut; this measures
how much of that cue the cameras carry. For demo frames at two moments (GRASP's last step, where
INSERT's first chunk is planned, and INSERT step 30, the slot over the nut), it renders both
views with the nut turned in place by d = 5, 10, 15, 30 deg (a hexagon repeats every 60, so 30
is the largest difference) and counts the pixels whose colour changes by more than 8 of 255 in
some channel. Nothing else in the frame moves, so the count is the cue, at each resolution.

  python tools/nut_yaw_pixels.py RUN_DIR [--episodes 12] [--res 64,96,128] [--json out.json]

RUN_DIR holds a `collect-demos` output (`demos/demos.npz`, any scale).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from frx.compiled import persist_compilations, use_cpu_compile_flags  # noqa: E402

use_cpu_compile_flags()
persist_compilations()
import jax.numpy as jp  # noqa: E402

from frx import build  # noqa: E402
from frx import config as frx_config  # noqa: E402
from frx.sim import state_io  # noqa: E402
from frx.stages import train_base as tb  # noqa: E402

TURNS_DEG = (5, 10, 15, 30)
MOMENTS = {"grasp_end": -1, "insert_30": 30}  # steps from INSERT's first step
THRESHOLD = 8  # of 255: well above the renderer's own determinism (it is bit-exact)


def load_episodes(run_dir: Path, episodes: int) -> dict:
    """The first `episodes` demos (time-major arrays are [T, E, ...], the rest [E, ...])."""
    d = state_io.load(run_dir / "demos" / "demos.npz")
    T = d["qpos"].shape[0]
    return {k: (v[:, :episodes] if v.ndim > 1 and v.shape[0] == T else v[:episodes]) for k, v in d.items()}


def changed_pixels(task, arrays: dict, t: np.ndarray) -> dict:
    """{view: [len(TURNS_DEG), E] pixels changed by each turn of the nut, against no turn}."""
    ep = np.arange(len(t), dtype=np.int32)
    qpos = np.asarray(arrays["qpos"])
    views = []
    for turn in (0, *TURNS_DEG):
        q = qpos.copy()
        q[t, ep, task.idx.nut_qpos] += np.radians(turn)
        obs = tb.prerender(task, {**arrays, "qpos": jp.asarray(q)}, t.astype(np.int32), ep)
        views.append({v: np.asarray(obs[v]).astype(np.int16) for v in ("third", "wrist")})
    return {v: np.stack([(np.abs(views[j][v] - views[0][v]).max(-1) > THRESHOLD).sum((1, 2))
                         for j in range(1, len(views))]) for v in ("third", "wrist")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--episodes", type=int, default=12)
    ap.add_argument("--res", default="64,96,128", help="square resolutions, comma-separated")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    demos = load_episodes(a.run_dir, a.episodes)
    arrays = tb.demo_arrays(demos)
    inside = (demos["phase"] == 1) & ~demos["done"]
    if not inside.any(0).all():
        sys.exit("every listed episode must reach INSERT (take the first episodes of a demo run)")
    first = inside.argmax(0)
    out: dict = {"threshold": THRESHOLD, "episodes": a.episodes, "turns_deg": list(TURNS_DEG), "rows": {}}
    print(f"pixels changed by turning the nut d deg (median / max of {a.episodes} episodes)")
    print("res  moment     view  " + "".join(f"{f'd={d}':>10s}" for d in TURNS_DEG) + "  of pixels")
    for res in (int(r) for r in a.res.split(",")):
        task = build.make_task(frx_config.load("wrench", [f"camera.height={res}", f"camera.width={res}"]))
        for moment, k in MOMENTS.items():
            t = np.clip(first + k, 0, demos["phase"].shape[0] - 1)
            for view, n in changed_pixels(task, arrays, t).items():
                out["rows"][f"{res}/{moment}/{view}"] = {
                    "median": np.median(n, 1).tolist(), "max": n.max(1).tolist(), "pixels": res * res}
                cells = "".join(f"{f'{np.median(c):.0f}/{c.max()}':>10s}" for c in n)
                print(f"{res:<4d} {moment:<10s} {view:<6s}{cells}  {res * res}", flush=True)
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
