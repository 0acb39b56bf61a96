"""A plan of stage commands run in two lanes: the main lane in order, and a side lane that runs
the steps off the critical path (`pipeline.side_steps`) beside it, each as soon as the steps it
needs have finished (`frx reproduce --overlap`).

Why: one GPU runs one process's kernels at a time, but a stage leaves it idle for the tens of
seconds it spends setting up and compiling (session 37, H200: ~35 s of setup and ~69 s of
compile per residual run, ~55 s per evaluation program), and the base's terminal states and the
first evaluation need nothing Algorithm 1 makes after them. Run beside the main lane, their GPU
work fills those gaps instead of adding to the wall time. The lanes share the run directory
through the artifacts alone: a step starts only once every artifact it reads is finished
(`pipeline.plan_needs`), and a side step that fails is run again by the main lane, in order,
where it is first needed, so a failure beside costs time, never the result.

Steps that are host work alone (`host`: the --compile-only steps, which compile programs and run
none) take a second side lane, the host lane, so a compile never waits behind a GPU step beside
(a terminal collection, the earlier phases' training, an evaluation) nor holds one up. The host
lane compiles the programs in the order their stages can start: the latest step other than a
compile each of them needs, in plan order (then as the main lane needs them). So the earlier
phases' constant residual, runnable from train-base on and ~85 iterations long, compiles second,
not last (where the main lane's first use would put it: only the last evaluation reads it).
Session 42 ran this scheduler over the paper reproduce's plan with stage times measured on an
H200 (`tools/lanes_timeline.py`; the lanes' contention for the GPU and the host not modelled):
30.0 min with one side lane, 23.4 with the two.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

PENDING, RUNNING, DONE, FAILED, DROPPED = "pending", "running", "done", "failed", "dropped"


@dataclass
class Lanes:
    """`run_main(i)` / `run_side(i)` run step i (in this process / beside it) and return its
    exit code; `stop_side()` ends the side step in flight (called once the main lane failed).
    `optional`: side steps that only make others faster (`--compile-only`): one the main lane
    reaches before the side lane has started it is dropped, not run. `host`: side steps that
    run in the host lane (a second side lane) instead."""

    plan: list[list[str]]
    needs: list[set[int]]
    side: set[int]
    run_main: Callable[[int], int]
    run_side: Callable[[int], int]
    stop_side: Callable[[], None] = lambda: None
    optional: set[int] = field(default_factory=set)
    on_event: Callable[[str, int, float, int, str], None] = lambda what, i, s, rc, lane: None
    host: set[int] = field(default_factory=set)
    state: dict[int, str] = field(default_factory=dict)
    times: list[tuple[int, float, str]] = field(default_factory=list)  # (step, seconds, lane)

    def __post_init__(self):
        self.state = {i: PENDING for i in range(len(self.plan))}
        self._cond = threading.Condition()
        self._abort = False
        # The side lane takes its steps in the order the main lane will need them: a side step
        # needed only by other side steps (a side training's compile-only) as early as they are.
        # Plans are in dependency order, so one pass from the end sees every user first.
        first_use: dict[int, int] = {}
        for i in sorted(self.side, reverse=True):
            first_use[i] = min([j if j not in self.side else first_use[j]
                                for j, n in enumerate(self.needs) if i in n], default=len(self.plan))
        self._side_order = sorted(self.side, key=lambda i: (first_use[i], i))
        # The host lane: each compile when its stage could start but for it (the latest of the
        # stage's other needs that is no compile), earliest first. A side need's place in the
        # plan says nothing of when it ends (the earlier phases' training beside runs for most
        # of the run): it counts as ending where the main lane first waits for it.
        host = self.host & self.side

        def runnable(u: int) -> int:
            return max((first_use[j] if j in self.side else j for j in self.needs[u] if j not in host),
                       default=-1)
        ready = {i: min((runnable(u) for u, n in enumerate(self.needs) if i in n), default=len(self.plan))
                 for i in host}
        self._host_order = sorted(host, key=lambda i: (ready[i], first_use[i], i))

    def run(self) -> int:
        """Exit code of the first main-lane failure, else 0 (every step done)."""
        host = set(self._host_order)
        lanes = [([i for i in self._side_order if i not in host], "side")]
        if self._host_order:
            lanes.append((self._host_order, "host"))
        workers = [threading.Thread(target=self._side_lane, args=lane, daemon=True) for lane in lanes]
        for worker in workers:
            worker.start()
        rc = 1  # an exception (KeyboardInterrupt) ends the side lane too
        try:
            rc = self._main()
        finally:
            if rc:
                with self._cond:
                    self._abort = True
                    self._cond.notify_all()
                self.stop_side()
            for worker in workers:
                worker.join()
        return rc

    def _main(self) -> int:
        for i in [i for i in range(len(self.plan)) if i not in self.side] + self._side_order:
            rc = self._ensure(i)  # the side steps last: any no main step waited for
            if rc:
                return rc
        return 0

    def _ensure(self, i: int) -> int:
        """Step i done, by the main lane (its needs first) unless the side lane has it in
        flight: a side step not yet started when the main lane needs it is run here (or
        dropped, if optional) rather than waited for."""
        for j in sorted(self.needs[i]):
            rc = self._ensure(j)
            if rc:
                return rc
        with self._cond:
            while self.state[i] == RUNNING:
                self._cond.wait(0.5)
            if self.state[i] in (DONE, DROPPED):
                return 0
            if i in self.optional:  # not started beside (or failed there): the stage compiles alone
                self.state[i] = DROPPED
                self._cond.notify_all()
                self.on_event("dropped", i, 0.0, 0, "main")
                return 0
            self.state[i] = RUNNING  # pending, or failed beside: run it here
        return self._run(i, self.run_main, "main")

    def _run(self, i: int, fn: Callable[[int], int], lane: str) -> int:
        self.on_event("start", i, 0.0, 0, lane)
        t = time.time()
        rc = fn(i)
        s = time.time() - t
        with self._cond:
            self.state[i] = DONE if rc == 0 else FAILED
            self.times.append((i, s, lane))
            self._cond.notify_all()
        self.on_event("end", i, s, rc, lane)
        return rc

    def _side_lane(self, order: list[int], lane: str) -> None:
        try:
            while True:
                with self._cond:
                    while True:
                        if self._abort:
                            return
                        todo = [i for i in order if self.state[i] == PENDING
                                and not any(self.state[j] == FAILED for j in self.needs[i])]
                        if not todo:
                            return
                        ready = [i for i in todo
                                 if all(self.state[j] in (DONE, DROPPED) for j in self.needs[i])]
                        if ready:
                            i = ready[0]
                            self.state[i] = RUNNING
                            break
                        self._cond.wait(0.5)
                self._run(i, self.run_side, lane)
        finally:
            with self._cond:
                self._cond.notify_all()
