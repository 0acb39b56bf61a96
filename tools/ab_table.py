"""The xla-ab variants of a driver call side by side (tools/gpu_session.sh xla-ab writes one
`frx bench` JSON per variant: res/xla_ab_NAME.json): env-steps/s of train-residual's rollout
(bench.rollouts: "c1" etc., with the rollout's and the learning's seconds per iteration) and of
the residual env's loop alone (bench.policy_batch), the ratio to the variant named `default`
measured the same way, compile time, and the while loops / conds each control step leaves to
the host (the loop's census). Standard library only: it runs on the device and at home alike.

    python3 tools/ab_table.py DIR   # DIR holds the xla_ab_*.json (on the device: .device/res)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def rows(folder: Path) -> list[dict]:
    """One row per variant and program measured, in run order: {"variant", "program" ("env loop"
    or "rollout c1", ...), "steps_per_s", "compile_s", "device", ...}."""
    out = []
    for f in sorted(folder.glob("xla_ab_*.json"), key=lambda p: p.stat().st_mtime):  # run order
        data, variant = json.loads(f.read_text()), f.stem[len("xla_ab_"):]
        for r in data.get("rollouts") or []:
            out.append({"variant": variant, "program": f"rollout {r['spec']}",
                        "steps_per_s": r["env_steps_per_s"], **r})
        loop = data.get("policy_loop") or {}
        if loop:
            out.append({"variant": variant, "program": "env loop", **loop})
    return out


def table(found: list[dict]) -> str:
    base = {r["program"]: r["steps_per_s"] for r in found if r["variant"] == "default"}
    lines = ["| variant | program | steps/s | x default | rollout / learning s | compile s "
             "| host whiles / conds per step | device |",
             "|---|---|---:|---:|---|---:|---|---|"]
    for r in found:
        b = base.get(r["program"])
        ratio = f"{r['steps_per_s'] / b:.2f}" if b else "-"
        h = r.get("host_loops_per_step") or {}
        loops = f"{h['while']} / {h['cond']}" if h else "-"
        secs = f"{r['rollout_s']:.3f} / {r['learn_s']:.3f}" if "rollout_s" in r else "-"
        lines.append(f"| {r['variant']} | {r['program']} | {r['steps_per_s']:.0f} | {ratio} | {secs} "
                     f"| {r['compile_s']:.1f} | {loops} | {r.get('device', '-')} |")
    return "\n".join(lines)


if __name__ == "__main__":
    found = rows(Path(sys.argv[1]))
    print(table(found) if found else f"no xla_ab_*.json with a rollout or a policy_loop in {sys.argv[1]}")
