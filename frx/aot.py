"""Programs compiled ahead of time and kept with the jitted function they came from, so that a
later call with arguments of the same kind runs them without tracing or lowering again.

Why: a stage's `--compile-only` lowers and compiles its programs on stand-ins of its inputs
(`jax.jit(f).lower(...).compile()`), which fills JAX's persistent cache but none of JAX's
in-process dispatch caches, and every stage start empties JAX's tracing caches
(`compiled.fresh_staging_caches`). Built in the main lane's own process (frx.prebuild), the
executables would be thrown away and the stage would trace its rollout again (13 s of a smoke
label-rollouts' 24 s on this CPU). Kept here, keyed by the arguments' tree, shapes, dtypes and
weak types, the stage's call runs them. Any mismatch (another shape, a sharding the executable
was not built for) falls back to the jitted function: slower, never wrong.
"""

from __future__ import annotations

from typing import Any

import jax


def signature(args: tuple) -> Any:
    """(tree structure, per leaf (shape, dtype, weak type)) of a call's arguments, or None
    where a leaf has no array type."""
    leaves, tree = jax.tree.flatten(args)
    out = []
    for x in leaves:
        if isinstance(x, jax.core.Tracer):  # traced inside another program: not a call to run
            return None
        if isinstance(x, jax.ShapeDtypeStruct):
            out.append((tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False))))
            continue
        try:
            a = jax.typeof(x)
        except TypeError:
            return None
        out.append((tuple(a.shape), str(a.dtype), bool(getattr(a, "weak_type", False))))
    return tree, tuple(out)


class AheadOfTime:
    """A jitted function plus the executables `compile_ahead` built for it (by signature)."""

    def __init__(self, jitted) -> None:
        self.jitted = jitted
        self._kept: dict = {}

    def lower(self, *args):
        return self.jitted.lower(*args)

    def keep(self, args: tuple, executable) -> None:
        sig = signature(args)
        if sig is not None:
            self._kept[sig] = executable

    def __call__(self, *args):
        exe = self._kept.get(signature(args)) if self._kept else None
        if exe is not None:
            try:
                return exe(*args)
            except (TypeError, ValueError):  # e.g. inputs laid out over devices it was not built for
                pass
        return self.jitted(*args)


def compile_ahead(fn, *args):
    """`fn.lower(*args).compile()`, the executable kept with `fn` where it is an AheadOfTime."""
    executable = fn.lower(*args).compile()
    if isinstance(fn, AheadOfTime):
        fn.keep(args, executable)
    return executable
