"""Chained base rows from per-phase policies trained in different runs (a CPU ranking tool).

ablate-base trains every phase of a variant in one run; a CPU ranking trains one phase at a
time (hours each), so its policies lie in several run directories. This rolls such policies out
together, exactly as `frx ablate-base ablate.chained=true` rolls out its rows (the same starts,
keys and rollout: `ablate_base.rollout_rows`), from RUN_DIR's ablate-base oracle starts:

    python tools/chained_rows.py RUN_DIR --policy grasp=DIR --policy insert=DIR --policy rotate=DIR \
        [--episodes 128] [--granularities grasp,grasp_insert,full,insert_rotate] [key=value ...]

Each DIR holds a `params` checkpoint (`base/phase_k`, or `ablate_base/variants/NAME/phase_k`).
The key=value overrides are config overrides (`scale=paper`, as the policies were trained);
run_dir= is RUN_DIR. The rates go to stdout and, with --json, to a file.
"""

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from frx.compiled import persist_compilations, use_cpu_compile_flags  # noqa: E402
from frx.config import GRANULARITIES  # noqa: E402
from frx.pipeline import PHASES  # noqa: E402


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path, help="the run whose ablate-base starts (select_*.npz) are used")
    ap.add_argument("--policy", action="append", default=[], metavar="PHASE=DIR", required=True)
    ap.add_argument("--episodes", type=int, default=128)
    ap.add_argument("--granularities", default="grasp,grasp_insert,full,insert_rotate")
    ap.add_argument("--json", type=Path, help="also write the rates here")
    ap.add_argument("overrides", nargs="*", help="config overrides, key=value")
    a = ap.parse_intermixed_args(argv)

    dirs = {}
    for p in a.policy:
        name, _, d = p.partition("=")
        if name not in PHASES or not (Path(d) / "params").exists():
            sys.exit(f"chained_rows: error: --policy {p}: want PHASE=DIR with PHASE in {PHASES} and "
                     "DIR/params a checkpoint")
        dirs[PHASES.index(name)] = Path(d)
    grans = [g for g in a.granularities.split(",") if g]
    if not grans or set(grans) - set(GRANULARITIES):
        sys.exit(f"chained_rows: error: --granularities {a.granularities}: want a list from "
                 f"{list(GRANULARITIES)}")

    use_cpu_compile_flags()
    persist_compilations()
    from frx import build
    from frx import config as frx_config
    from frx.stages import ablate_base
    from frx.stages import train_base as tb

    cfg = frx_config.load("wrench", [*a.overrides, f"run_dir={a.run_dir}"])
    task, flow = build.make_task(cfg), build.flow_config(cfg)
    policy = tb.make_policy(flow)
    params = {k: tb.load_policy(task, flow, d)[1] for k, d in dirs.items()}
    try:
        rates = ablate_base.rollout_rows(task, policy, cfg, a.run_dir, {"policies": params}, grans,
                                         a.episodes)["policies"]
    except ValueError as e:
        sys.exit(f"chained_rows: error: {e}")
    for g, r in rates.items():
        print(f"{g}: {100 * r:.1f}% of {a.episodes}")
    if a.json:
        used = {PHASES[k]: str(d) for k, d in dirs.items()}
        a.json.write_text(json.dumps({"episodes": a.episodes, "policies": used, "success": rates,
                                      "overrides": a.overrides}, indent=2))
    return rates


if __name__ == "__main__":
    main()
