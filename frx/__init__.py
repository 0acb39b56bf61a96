"""frx: Foresight Residual RL on batched MuJoCo-MJX."""

import contextlib
import importlib.abc
import importlib.machinery
import io
import sys

# mujoco-mjx imports its optional Warp backend (mujoco.mjx.warp) as it loads and, where Warp is
# not installed (we do not use it: our renderer is JAX), print()s two "Failed to import ..."
# lines to stdout -- no logger or warning to filter. This finder loads that one module with its
# stdout captured, drops exactly those two notices and passes anything else through. Lazy:
# nothing is imported until something imports mujoco.mjx.
_WARP = "mujoco.mjx.warp"
_NOTICES = ("Failed to import warp:", "Failed to import mujoco_warp:")


class _QuietLoader(importlib.abc.Loader):
    def __init__(self, inner):
        self.inner = inner

    def create_module(self, spec):
        return self.inner.create_module(spec)

    def exec_module(self, module) -> None:
        with contextlib.redirect_stdout(io.StringIO()) as out:
            self.inner.exec_module(module)
        rest = [line for line in out.getvalue().splitlines() if not line.startswith(_NOTICES)]
        if rest:
            print("\n".join(rest))


class _QuietWarpFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != _WARP:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is not None and spec.loader is not None:
            spec.loader = _QuietLoader(spec.loader)
        return spec


if _WARP not in sys.modules and not any(isinstance(f, _QuietWarpFinder) for f in sys.meta_path):
    sys.meta_path.insert(0, _QuietWarpFinder())
