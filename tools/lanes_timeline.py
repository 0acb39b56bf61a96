"""The timeline `frx reproduce --overlap` would take under frx.lanes' scheduler, given each
stage's duration: the real plan, dependencies and lanes, with steps that sleep their duration
scaled down (1 s of stage -> SCALE s here). Contention between lanes is not modelled: durations
are those measured beside other work where the note says so.

    PYTHONPATH=. python tools/lanes_timeline.py            # the lanes as built
    PYTHONPATH=. python tools/lanes_timeline.py --one-side # every side step in one lane (before session 42)
    PYTHONPATH=. python tools/lanes_timeline.py --no-prebuild  # before session 43's frx.prebuild
    PYTHONPATH=. python tools/lanes_timeline.py --s44          # session 44's measured H200 times

A dropped compile-only step adds its compile to the stage that needed it; an evaluation adds the
rows of earlier evaluations that were dropped (it measures every row not yet kept).
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time

from frx import config, pipeline
from frx.lanes import DROPPED, Lanes

# Seconds per stage at paper scale: H200 measurements (NOTES.md sessions 37, 41, 42) where there
# are any, H100 ones scaled by the ~1.5-1.8x the two cards' PPO iterations differ by otherwise.
DURATIONS = {
    "collect-demos": 110,  # s37 H200: 117 / 98
    "train-base": 134,  # s37 H200
    "train-residual --phase 3 reward=constant --compile-only": 150,  # s41 H100: 224
    "train-residual --phase 1,2 reward=constant --compile-only": 170,  # s42 H200: 141 (cut) / 197
    "label-rollouts --phase 2 --compile-only": 100,  # s41 H100: 117
    "train-residual --phase 2 reward=foresight --compile-only": 100,  # s42 H200: 176 beside its stage
    "label-rollouts --phase 1 --compile-only": 80,  # s42 H200: 87
    "train-residual --phase 1 reward=foresight --compile-only": 97,  # s42 H200
    "fit-predictor --phase 2 --compile-only": 20,  # not measured: a guess at a CNN epoch's compile
    "fit-predictor --phase 1 --compile-only": 5,  # the same programs: read back
    "evaluate --compile-only": 75,  # not measured: the label stream's (s42 H200: 87) is alike
    "train-residual --phase 3 reward=constant": 240,  # 85 its x ~2.4 s + ~35 s first iteration
    "train-residual --phase 1,2 reward=constant": 500,  # s42 H200: ~5.3 s an iteration beside
    "collect-terminals --phase 2": 100,  # s37 H200: 89
    "collect-terminals --phase 1": 50,  # s37 H200: 33
    "label-rollouts --phase 2": 75,  # s41 H100 streamed: 89
    "fit-predictor --phase 2": 30,  # s37 H200: 27
    "train-residual --phase 2 reward=foresight": 270,  # s42 H200: 288 with compiles beside
    "label-rollouts --phase 1": 104,  # s42 H200
    "fit-predictor --phase 1": 39,  # s42 H200
    "train-residual --phase 1 reward=foresight": 300,  # s42 H200: 2.75 + 0.44 s an iteration beside
    "report": 2,
}
# Session 44's H200 run (c4cbfe1, MPS on, runs/paper4), each stage as long as it took there,
# beside whatever ran beside it then (the contention is in these numbers, and the prebuild's
# savings: use with prebuild=False); a stage cut by a call's end is extrapolated from its rate.
S44 = {
    "collect-demos": 118, "train-base": 168,
    "train-residual --phase 3 reward=constant --compile-only": 169,
    "train-residual --phase 1,2 reward=constant --compile-only": 196,
    "label-rollouts --phase 2 --compile-only": 67, "fit-predictor --phase 2 --compile-only": 27,
    "train-residual --phase 2 reward=foresight --compile-only": 43,
    "label-rollouts --phase 1 --compile-only": 35, "fit-predictor --phase 1 --compile-only": 6,
    "train-residual --phase 1 reward=foresight --compile-only": 85,
    "evaluate --compile-only": 75,  # not measured
    "train-residual --phase 3 reward=constant": 321,  # 59 its in 227 s, then ~3.6 s an iteration
    "train-residual --phase 1,2 reward=constant": 600,  # first iteration 48 s, then 6.2-6.6 s
    "collect-terminals --phase 2": 195, "collect-terminals --phase 1": 57,
    "label-rollouts --phase 2": 82, "fit-predictor --phase 2": 4,
    "train-residual --phase 2 reward=foresight": 326,  # 74 its in 285 s, then 3.7 s an iteration
    "label-rollouts --phase 1": 122, "fit-predictor --phase 1": 4,
    "train-residual --phase 1 reward=foresight": 200,  # 1.8-2.2 s an iteration (5 measured)
    "report": 2,
}
# The k-th evaluation's own rows: the bases' and constant residuals', phase 2's foresight rows
# from INSERT and ROTATE starts, the GRASP-first foresight rows (s37 H200: 281 s for the first
# two methods unstreamed, 113 s for the last).
EVALUATIONS = (250, 100, 100)
# What the first evaluation's own compile cost (s37 H200: ~55 s per evaluation program), off it
# where the host lane compiled its programs first (evaluate --compile-only).
EVAL_COMPILE_S = 55
SCALE = 0.004
# What frx.prebuild takes off a main-lane training whose programs it built beforehand: the first
# iteration's extra seconds (sessions 41-42 on the GPUs: 25-50 s; on this CPU at smoke 26 s of
# 28.6 were making programs). Modelled, not yet measured on a GPU.
PREBUILT_S = 30
# ... and off a labelling (this CPU at smoke: 18.2 of 24.2 s making programs, 12.6 s tracing).
PREBUILT_LABELS_S = 15
# ... and off the last evaluation (this CPU at smoke: 24.0 of 34.6 s making programs, 17.8 tracing).
PREBUILT_EVAL_S = 15


def timeline(lanes_kind=Lanes, one_side: bool = False, durations=None, evaluations=EVALUATIONS,
             scale: float = SCALE, prebuild: bool = True,
             ) -> tuple[float, list[tuple[str, str, float, float]]]:
    """(end, [(stage, lane, start, end)]) in seconds of the modelled run. `prebuild`: the main
    lane's trainings (pipeline.prebuild_targets) start PREBUILT_S sooner where their compile
    finished before they started."""
    durations = durations or DURATIONS
    plan = pipeline.reproduce_plan(overlap=True)
    cfg = config.load("wrench", ["scale=paper", f"run_dir={tempfile.mkdtemp()}/run"])
    needs, side = pipeline.plan_needs(plan, cfg), pipeline.side_steps(plan)
    evals = [i for i, a in enumerate(plan) if a == ["evaluate"]]
    name = lambda i: " ".join(plan[i])  # noqa: E731
    host = set() if one_side else pipeline.host_steps(plan, side)
    targets = pipeline.prebuild_targets(plan, side)
    log, lock, t0, lanes = [], threading.Lock(), time.monotonic(), {}

    def seconds(i: int) -> float:
        st = lanes["it"].state
        if i in evals:
            k = evals.index(i)
            s = evaluations[k] + sum(evaluations[j] for j in range(k) if st[evals[j]] == DROPPED)
            ahead = [j for j, a in enumerate(plan) if a == ["evaluate", "--compile-only"]]
            if ahead and st[ahead[0]] == "done":
                s -= EVAL_COMPILE_S if k == 0 else 0
                s -= PREBUILT_EVAL_S if prebuild and i in targets else 0
            return s
        compiled = [j for j, a in enumerate(plan) if name(j) == name(i) + " --compile-only"]
        saved = 0
        if prebuild and i in targets and st[targets[i]] == "done":
            saved = PREBUILT_LABELS_S if plan[i][0] == "label-rollouts" else PREBUILT_S
        return durations[name(i)] + sum(durations[name(j)] for j in compiled if st[j] == DROPPED) - saved

    def step(lane):
        def run(i):
            s = time.monotonic()
            time.sleep(seconds(i) * scale)
            with lock:
                log.append((name(i), "host" if i in host else lane, (s - t0) / scale,
                            (time.monotonic() - t0) / scale))
            return 0
        return run

    lanes["it"] = lanes_kind(plan, needs, side, step("main"), step("side"),
                             optional=pipeline.optional_steps(plan, side), host=host)
    assert lanes["it"].run() == 0
    log.sort(key=lambda r: r[2])
    return max(e for *_, e in log), log


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--one-side", action="store_true", help="every side step in one lane")
    ap.add_argument("--no-prebuild", action="store_true", help="without frx.prebuild")
    ap.add_argument("--s44", action="store_true",
                    help="session 44's measured stage times (contention and prebuild in them)")
    args = ap.parse_args()
    end, log = timeline(one_side=args.one_side, prebuild=not (args.no_prebuild or args.s44),
                        durations=S44 if args.s44 else None)
    for stage, lane, s, e in log:
        print(f"{lane:5s} {s:7.0f} {e:7.0f}  {stage}")
    print(f"end {end:.0f} s = {end / 60:.1f} min")


if __name__ == "__main__":
    main()
