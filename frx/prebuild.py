"""Builds the next main-lane training's or labelling's programs inside `frx reproduce`'s own
process while the stage before it runs, so that stage finds them in memory (issue 17).

Why: `frx reproduce --overlap` compiles every residual run beside the main lane (the host lane,
`--compile-only`), but into the persistent compilation cache only: the main lane, one process,
still traces and lowers each run's programs and reads them back when the run starts. Measured:
a PPO run's first iteration took 25-50 s more than the rest on the GPUs (sessions 41-42), and on
this project's 2-core CPU a smoke `train-residual` spent 27.5 of its 31.1 s making programs (trace
17.7, lower 5.6, cache read 4.2; frx.program_time). Three of them are on Algorithm 1's critical
path, and so are both labellings (a smoke label-rollouts: 18.2 of 24.2 s). Here a worker thread
runs the stage's `--compile-only` in this process while the stage before it does GPU work: a
training's programs run once on stand-ins, which leaves them in JAX's dispatch caches (they stay
callable across the stage start's `fresh_staging_caches`); a labelling's are compiled ahead of
time and kept with their functions (frx.aot).

A build starts only once the training's host-lane compile is done (it then reads the compiled
programs back instead of compiling beside the main lane on its cores) and only while the main
thread has made no program for `quiet_s` (frx.program_time.quiet_for): two threads tracing at
once take turns on the GIL, and the main lane's own tracing would wait for the worker's. A build
empties the tracing caches first, as every stage start does (`fresh_staging_caches`: its modules
are then the host-lane compile's, read back, not compiled again), and a stage start in the main
thread waits for a build in flight before it empties them (`hold`), so no build has its caches
emptied under it.
"""

from __future__ import annotations

import threading
import time
import traceback
from collections.abc import Callable

from frx import program_time

_state = threading.local()  # .building: this thread is a prebuild (frx.pipeline._precompile reads it)
_hold = threading.Lock()  # held by a build in flight


def building() -> bool:
    """Whether this thread is running a prebuild (its --compile-only builds the programs even
where the on-disk stamp says the persistent cache has them: the point is this process's memory)."""
    return bool(getattr(_state, "building", False))


def hold() -> threading.Lock:
    """The lock a build holds: `with hold():` waits for one in flight."""
    return _hold


class Prebuilder:
    """One worker thread. `offer(i)`: build step i next (replacing one offered but not started);
    `claim(i)`: the main lane is about to run step i: wait for its build in flight, or cancel it
    if not started. `build(i)` makes step i's programs in this process; `ready(i)` says whether
    it may start (its compile-only done)."""

    def __init__(self, build: Callable[[int], object], ready: Callable[[int], bool],
                 quiet_s: float = 3.0, say: Callable[[str], None] = print, poll_s: float = 0.2):
        self._build, self._ready, self._quiet_s, self._say, self._poll = build, ready, quiet_s, say, poll_s
        self._cond = threading.Condition()
        self._offered: int | None = None
        self._running: int | None = None
        self._closed = False
        self.built: list[tuple[int, float]] = []  # (step, seconds) of the builds that finished
        program_time.track()
        self._thread = threading.Thread(target=self._work, daemon=True, name="frx-prebuild")
        self._thread.start()

    def offer(self, i: int) -> None:
        with self._cond:
            if self._running != i and all(b != i for b, _ in self.built):
                self._offered = i
            self._cond.notify_all()

    def claim(self, i: int) -> None:
        with self._cond:
            if self._offered == i:
                self._offered = None
            while self._running == i:
                self._cond.wait(self._poll)

    def close(self) -> None:
        with self._cond:
            self._closed, self._offered = True, None
            self._cond.notify_all()

    def _next(self) -> int | None:
        """The offered step once it may start, or None when closed."""
        with self._cond:
            while not self._closed:
                i = self._offered
                if (i is not None and self._ready(i)
                        and program_time.quiet_for(but=threading.get_ident()) >= self._quiet_s):
                    self._offered, self._running = None, i
                    return i
                self._cond.wait(self._poll)
        return None

    def _work(self) -> None:
        while (i := self._next()) is not None:
            t = time.time()
            try:
                with _hold:
                    _state.building = True
                    try:
                        self._build(i)
                    finally:
                        _state.building = False
                self.built.append((i, time.time() - t))
            except BaseException:  # the stage then builds its own: slower, never wrong
                self._say(f"prebuild of step {i + 1} failed (the stage builds its own):\n"
                          + traceback.format_exc(limit=3))
            finally:
                with self._cond:
                    self._running = None
                    self._cond.notify_all()
