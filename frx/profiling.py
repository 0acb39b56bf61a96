"""Where a compiled program's device time goes, by named scope (issue 17: measure, then cut).

`jax.named_scope` names survive compilation as each HLO instruction's `op_name` metadata
("jit(collect)/while/body/physics/vmap(render)/mul"). `profile` runs a compiled program under
the JAX profiler, reads the trace back with `jax.profiler.ProfileData` (no TensorBoard), and
charges each executed op's device time to the chain of known scopes in its op_name, e.g.
("base_policy", "render") for the third-person view the base re-plans from. A fused kernel
carries its root instruction's name, so a fusion that spans two scopes is charged to one:
the shares are a map of the cost, not an exact ledger.

Hand-written: the profiler gives op-level events and XLA gives op names, but nothing joins the
two by user scope outside TensorBoard's profile plugin, which is not a dependency here.
"""

from __future__ import annotations

import glob
import re
import tempfile
import time
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import jax

# The scopes the hot loops are annotated with (frx.sim, frx.policies, frx.rl), outermost first.
SCOPES = ("env_step", "physics", "render", "base_policy", "wrist_features", "restart", "reward",
          "residual_policy", "gae", "learn",
          # MuJoCo MJX's own (mjx._src.forward): collision and constraints are in fwd_position
          "fwd_position", "fwd_velocity", "fwd_actuation", "fwd_acceleration", "solve", "euler",
          "implicit")

_OPCODE = re.compile(r"\b([a-z][a-z0-9\-]*)\((?:%|\))")  # "fusion(%p" / "rng()": types never read so
# Control flow: a CPU trace times a while loop around its body's ops (counted on their own).
_CONTAINERS = {"while", "conditional", "call"}
_WRAPPED = re.compile(r"^[\w\-]+\((.*)\)$")


def _parse(hlo_text: str) -> tuple[dict[str, str], set[str]]:
    """({instruction: op_name}, control-flow instructions) of a compiled module's text. An
    instruction without metadata (XLA's own dots and copies) takes that of the instruction
    whose computation it is in (the while loop, fusion or call that runs it)."""
    own, comp_of, caller_of, flow = {}, {}, {}, set()
    comp = ""
    for line in hlo_text.splitlines():
        head = re.match(r"^\s*(?:ENTRY\s+)?%?([^\s(]+)\s.*\{\s*$", line)
        m = re.match(r"^\s*(?:ROOT\s+)?%?([^\s=]+)\s*=(.*)$", line)
        if m is None:
            if head:
                comp = head.group(1)
            continue
        name, rest = m.group(1), m.group(2)
        comp_of[name] = comp
        meta = re.search(r'op_name="([^"]*)"', rest)
        if meta:
            own[name] = meta.group(1)
        op = _OPCODE.search(rest)
        if op is not None and op.group(1) in _CONTAINERS:
            flow.add(name)
        called = r"(?:calls|body|condition|to_apply|[a-z_]*computations?)=\{?%([^\s,}]+)"
        for callee in re.findall(called, rest):
            caller_of[callee] = name
        for callees in re.findall(r"branch_computations=\{([^}]*)\}", rest):
            for callee in re.findall(r"%([^\s,]+)", callees):
                caller_of[callee] = name

    def resolve(name: str, depth: int = 0) -> str | None:
        if name in own or depth > 64:
            return own.get(name)
        caller = caller_of.get(comp_of.get(name, ""))
        return resolve(caller, depth + 1) if caller else None

    names = {n: r for n in comp_of if n not in flow and (r := resolve(n)) is not None}
    return names, flow


def op_names(hlo_text: str) -> dict[str, str]:
    """{instruction name: op_name} of a compiled module's text (`compiled.as_text()`), less
    the control-flow instructions (their time is their bodies')."""
    return _parse(hlo_text)[0]


def containers(hlo_text: str) -> set[str]:
    """The control-flow instructions' names (while, conditional, call)."""
    return _parse(hlo_text)[1]


def scope_path(op_name: str, scopes: Sequence[str] = SCOPES) -> tuple[str, ...]:
    """The known scopes an op_name passes through, outermost first: components are scopes
    ("physics"), transforms of them ("vmap(render)", "transpose(jvp(learn))") or structure."""
    path = []
    for comp in op_name.split(";")[0].split("/"):
        while True:
            if comp in scopes and (not path or path[-1] != comp):
                path.append(comp)
            m = _WRAPPED.match(comp)
            if not m:
                break
            comp = m.group(1)
    return tuple(path)


def _module_name(hlo_text: str) -> str:
    m = re.match(r"\s*HloModule\s+([^\s,]+)", hlo_text)
    return m.group(1) if m else ""


def _stat(event, name: str):
    for k, v in event.stats:
        if k == name:
            return v
    return None


def _op_name(name: str) -> str:
    """An event's op as the module text names it ("%fusion.3 = f32[...] ..." -> "fusion.3")."""
    return re.split(r"[\s=]", str(name).lstrip("%"), maxsplit=1)[0]


def device_op_times(xplane_path: str, module: str, lines_seen: list | None = None) -> dict[str, float]:
    """{hlo op name: seconds} of `module`'s ops in a trace: a GPU's kernels (its "XLA Ops" line
    where there is one), or the CPU backend's thunks (summed over threads: CPU time).
    `lines_seen` gets (plane, line, events) of every line read, to tell an empty result apart."""
    data = jax.profiler.ProfileData.from_file(xplane_path)
    device = [p for p in data.planes if p.name.startswith("/device:")]
    planes = device or [p for p in data.planes if p.name.startswith("/host:CPU")]
    out: dict[str, float] = defaultdict(float)
    for plane in planes:
        lines = list(plane.lines)
        ops_lines = [ln for ln in lines if ln.name == "XLA Ops"]
        for line in ops_lines or lines:
            events = list(line.events)
            if lines_seen is not None:
                lines_seen.append((plane.name, line.name, len(events)))
            for ev in events:
                op = _stat(ev, "hlo_op")
                if op is None and ops_lines:
                    op = ev.name
                if op is None:
                    continue
                mod = _stat(ev, "hlo_module")
                if mod is not None and module and str(mod).split("(")[0] != module:
                    continue
                out[_op_name(op)] += ev.duration_ns * 1e-9
    return dict(out)


def profile(compiled: Any, args: Sequence, reps: int = 2,
            scopes: Sequence[str] = SCOPES) -> dict:
    """Run `compiled(*args)` `reps` times under the profiler (after one untraced run) and return
    {"wall_s": per run, "device_s": summed op time per run, "by_scope": {"a>b": seconds per
    run}, "top_ops": the 15 costliest ops [(name, op_name, seconds per run)], "trace_lines":
    the trace's lines read [(plane, line, events)]}. Ops whose name the
    module text does not give (runtime copies) count as "(unnamed)"; ops outside every known
    scope as "(other)"."""
    text = compiled.as_text()
    (names, skip), module = _parse(text), _module_name(text)
    jax.block_until_ready(compiled(*args))
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp)
        t0 = time.perf_counter()
        for _ in range(reps):
            jax.block_until_ready(compiled(*args))
        wall = (time.perf_counter() - t0) / reps
        jax.profiler.stop_trace()
        paths = glob.glob(f"{tmp}/**/*.xplane.pb", recursive=True)
        if not paths:
            raise RuntimeError("the profiler wrote no trace")
        seen: list = []
        ops = {op: s for op, s in device_op_times(paths[-1], module, seen).items() if op not in skip}
    by_scope: dict[str, float] = defaultdict(float)
    for op, s in ops.items():
        name = names.get(op) or names.get(op.replace("_", "."))
        key = "(unnamed)" if name is None else (">".join(scope_path(name, scopes)) or "(other)")
        by_scope[key] += s / reps
    top = sorted(ops.items(), key=lambda kv: -kv[1])[:15]
    return {"wall_s": wall, "device_s": sum(ops.values()) / reps,
            "by_scope": dict(sorted(by_scope.items(), key=lambda kv: -kv[1])),
            "top_ops": [(op, names.get(op, ""), s / reps) for op, s in top],
            "trace_lines": seen[:40]}


def table(result: dict, title: str, per: float = 1.0, unit: str = "") -> str:
    """The profile as text rows: scope chain, seconds per run, share of device time[, us per
    `unit` (seconds / per * 1e6)]."""
    total = max(result["device_s"], 1e-12)
    head = f"{title}: wall {result['wall_s']:.3f} s per run, device ops {result['device_s']:.3f} s"
    rows = [head, f"  {'scope':<44} {'s':>9} {'share':>7}" + (f" {'us/' + unit:>10}" if unit else "")]
    for k, s in result["by_scope"].items():
        rows.append(f"  {k:<44} {s:>9.4f} {100 * s / total:>6.1f}%"
                    + (f" {1e6 * s / per:>10.3f}" if unit else ""))
    if not result["by_scope"]:
        rows.append(f"  no op of the module in the trace; lines read: {result.get('trace_lines')}")
    return "\n".join(rows)

