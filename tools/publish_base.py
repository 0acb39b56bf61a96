"""Write a run's base record to results/base/ (issue 16): eval/metrics.json with device, commit
and command, each policy's recipe and the train-base time, the ablation table, a README.
    python tools/publish_base.py RUN_DIR [OUT_DIR=results/base] [--command "frx evaluate ..."]
        [--timing .device/res] [--ablation .device/res/ablate_scratch]
        [--ablation-where "card, commit, command"]"""

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from frx import errors  # noqa: E402
from frx.stages import base_report  # noqa: E402

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("out_dir", type=Path, nargs="?", default=Path("results/base"))
    ap.add_argument("--command", help="the command that measured the rows (default: from the manifest)")
    ap.add_argument("--timing", type=Path, help="a folder with time_base_{manifest,metrics}.json "
                    "(gpu_session's time-base step, in its res/): train-base's wall time")
    ap.add_argument("--ablation", type=Path, help="a folder with ablation.{md,json} (default: "
                    "RUN_DIR/ablate_base; gpu_session's ablate-scratch brings one as res/ablate_scratch)")
    ap.add_argument("--ablation-where", help="where the ablation was measured (card, commit, command), "
                    "when it was not in RUN_DIR")
    a = ap.parse_args()
    try:
        s = base_report.write(a.run_dir, a.out_dir, a.command, a.timing, a.ablation, a.ablation_where)
    except errors.Refused as e:
        sys.exit(f"publish_base: error: {e}")
    rows = s["success"].get("base_chained", {})
    cells = ", ".join(f"{g} {100 * v[0]:.1f}%" for g, v in rows.items())
    print(f"{a.out_dir}/metrics.json: base_chained {cells}")
