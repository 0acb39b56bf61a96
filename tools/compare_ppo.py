"""Residual PPO runs side by side (issue 17's env split, NOTES.md session 37):

  python tools/compare_ppo.py runs/paper/run/residual/constant /work/gpuNN/callM/res/res/res_envs2048 ...

Each argument holds phase_1..3/{metrics.json,curve.csv} (a run dir's residual/<reward>, or what
`tools/gpu_session.sh res-envs` brings home). Per phase and run: envs, iterations, samples, the
final success (mean of the last 5 joint iterations' success_rate), the joint iteration and the
sample count from which the success rate stays at >= 90 % of that, wall time and rollout / learning
seconds per iteration.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path


def row(d: Path, k: int) -> str | None:
    m_path, c_path = d / f"phase_{k}" / "metrics.json", d / f"phase_{k}" / "curve.csv"
    if not (m_path.exists() and c_path.exists()):
        return None
    m = json.loads(m_path.read_text())
    joint = [r for r in csv.DictReader(c_path.open()) if r["stage"] == "joint"]
    if not joint:
        return None
    rates = [float(r["success_rate"]) for r in joint]
    final = sum(rates[-5:]) / len(rates[-5:])
    envs = int(m["ppo"]["num_envs"])
    steps = envs * int(m["ppo"]["rollout_len"])
    below = [i for i, r in enumerate(rates) if r < 0.9 * final]
    reach = below[-1] + 1 if below else 0  # from here on it stays at >= 90 % of the final rate
    reach = reach if reach < len(rates) else None
    fmt = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
    its = f"{m['warmup_iterations']} + {m['iterations']}"
    return (f"| {k} | {d} | {envs} | {its} | {m['samples'] / 1e6:.2f}M | {final:.3f} |"
            f" {'-' if reach is None else f'{reach + 1} ({(reach + 1) * steps / 1e6:.2f}M)'} | "
            f"{m['wall_time_s']:.0f} | {fmt(m.get('rollout_s_per_iteration'))} / "
            f"{fmt(m.get('learn_s_per_iteration'))} |")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    print("| phase | run | envs | iterations | samples | final success | >= 90 % of it from (samples) "
          "| wall s | rollout / learn s per it. |\n|---|---|---:|---|---:|---:|---|---:|---|")
    for k in (1, 2, 3):
        for d in sys.argv[1:]:
            r = row(Path(d), k)
            if r:
                print(r)
