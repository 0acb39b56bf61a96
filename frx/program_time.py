"""How much of a block of host time went to making programs: JAX's tracing, lowering to
StableHLO, and XLA's compile or its read-back from the persistent compilation cache, as JAX's own
`jax.monitoring` events report them (issue 17: every PPO process's first iteration costs 25-50 s
more than the rest on a GPU even with its programs compiled beside it beforehand; this says which
part).

Spans of one kind nest (a jit traced inside another's tracing; an eager op compiled while a
function traces), so each kind is the union of its spans, and `making` the union of all three:
the kinds can add up to a little more than `making`. Hand-written: JAX reports the events but
keeps no per-block totals.
"""

from __future__ import annotations

import threading
import time
import weakref
from collections.abc import Iterable

import jax.monitoring as monitoring

# The event names jax._src.dispatch and jax._src.compiler record (stable since JAX 0.4.3x).
KINDS = {"/jax/core/compile/jaxpr_trace_duration": "trace",
         "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
         "/jax/core/compile/backend_compile_duration": "compile"}
_HITS, _MISSES = "/jax/compilation_cache/cache_hits", "/jax/compilation_cache/cache_misses"
_LOAD = "/jax/compilation_cache/cache_retrieval_time_sec"


def union_seconds(spans: Iterable[tuple[float, float]]) -> float:
    """Seconds covered by at least one of the (start, end) spans."""
    total, reach = 0.0, float("-inf")
    for s, e in sorted(spans):
        if e > reach:
            total += e - max(s, reach)
            reach = e
    return total


_open: weakref.WeakSet = weakref.WeakSet()  # the ledgers recording now
_registered = False
# Per thread: (spans open now, when its last one ended), for `quiet_for` (frx.prebuild).
_activity: dict[int, list] = {}
_activity_lock = threading.Lock()


def _began(event: str, value: float, **kw) -> None:  # JAX records a span's start as a scalar
    if event in KINDS:
        with _activity_lock:
            a = _activity.setdefault(threading.get_ident(), [0, 0.0])
            a[0] += 1


def _ended(event: str, start: float, end: float, **kw) -> None:
    if event in KINDS:
        with _activity_lock:
            a = _activity.setdefault(threading.get_ident(), [1, 0.0])
            a[0], a[1] = max(0, a[0] - 1), time.time()


def quiet_for(but: int | None = None) -> float:
    """Seconds since a thread other than `but` last traced, lowered or compiled (0.0 while one
    is doing so now; large when none ever has since `track` started)."""
    now = time.time()
    with _activity_lock:
        others = [a for t, a in _activity.items() if t != but]
    if any(a[0] > 0 for a in others):
        return 0.0
    return now - max((a[1] for a in others), default=0.0)


def track() -> None:
    """Start keeping the per-thread activity `quiet_for` reads (idempotent)."""
    _register()


def _register() -> None:
    """One set of listeners for the process, fanning out to the open ledgers: a ledger that an
    exception leaves open stops receiving once it is garbage (a weak set), not never."""
    global _registered
    if _registered:
        return
    monitoring.register_scalar_listener(_began)
    monitoring.register_event_time_span_listener(_ended)
    monitoring.register_event_time_span_listener(
        lambda *a, **kw: [p._span(*a, **kw) for p in list(_open)])
    monitoring.register_event_listener(lambda *a, **kw: [p._event(*a, **kw) for p in list(_open)])
    monitoring.register_event_duration_secs_listener(
        lambda *a, **kw: [p._duration(*a, **kw) for p in list(_open)])
    _registered = True


class ProgramTime:
    """Context manager: the making-programs spans recorded while it is open (any thread).

        with ProgramTime() as pt:
            update(ts, opt, flags)
        pt.summary()  # {"wall_s", "making_s", "trace_s", "lower_s", "compile_s", ...}
    """

    def __init__(self) -> None:
        self._spans: dict[str, list[tuple[float, float]]] = {k: [] for k in KINDS.values()}
        self._compiles: dict[str, float] = {}
        self._hits = self._misses = 0
        self._load_s = 0.0
        self._lock = threading.Lock()
        self._t0 = self._t1 = None

    def _span(self, event: str, start: float, end: float, **kw) -> None:
        kind = KINDS.get(event)
        if kind is None:
            return
        with self._lock:
            self._spans[kind].append((start, end))
            if kind == "compile":
                name = str(kw.get("fun_name", "?"))
                self._compiles[name] = self._compiles.get(name, 0.0) + end - start

    def _event(self, event: str, **kw) -> None:
        with self._lock:
            self._hits += event == _HITS
            self._misses += event == _MISSES

    def _duration(self, event: str, seconds: float, **kw) -> None:
        if event == _LOAD:
            with self._lock:
                self._load_s += seconds

    def __enter__(self) -> ProgramTime:
        _register()
        self._t0 = time.time()
        _open.add(self)
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self) -> None:
        """Stop recording (idempotent): a block without a `with` ends here."""
        if self._t1 is None:
            self._t1 = time.time()
            _open.discard(self)

    def summary(self, top: int = 3) -> dict:
        """Seconds of wall, of making programs (and per kind), the cache's hits, misses and
        read-back seconds, and the `top` programs by compile (or load) seconds."""
        with self._lock:
            spans = {k: list(v) for k, v in self._spans.items()}
            compiles = sorted(self._compiles.items(), key=lambda kv: -kv[1])[:top]
            out = {"wall_s": (self._t1 or time.time()) - (self._t0 or time.time()),
                   "making_s": union_seconds(s for v in spans.values() for s in v),
                   **{f"{k}_s": union_seconds(v) for k, v in spans.items()},
                   "cache_hits": self._hits, "cache_misses": self._misses,
                   "cache_load_s": self._load_s,
                   "slowest_compiles": {name: round(s, 2) for name, s in compiles}}
        return out


def describe(s: dict) -> str:
    """One line of `ProgramTime.summary()`: "12.3 s of 34.9 making programs (trace 8.1, ...)"."""
    rest = s["wall_s"] - s["making_s"]
    return (f"{s['making_s']:.1f} s of {s['wall_s']:.1f} making programs (trace {s['trace_s']:.1f}, "
            f"lower {s['lower_s']:.1f}, compile or cache load {s['compile_s']:.1f}: "
            f"{s['cache_hits']} read from the cache in {s['cache_load_s']:.1f} s, "
            f"{s['cache_misses']} compiled), {rest:.1f} s else (running, host work)")
