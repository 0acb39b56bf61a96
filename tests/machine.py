"""One line naming the machine a test ran on: float32 trajectories through contact are chaotic,
so a physics bound that fails on one CPU and not another needs the CPU in the failure report."""

import functools
import os
import platform


@functools.cache
def describe() -> str:
    cpu = platform.processor() or "?"
    try:
        with open("/proc/cpuinfo") as f:
            info = f.read()
        names = [ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("model name")]
        cpu = names[0] if names else cpu
        flags = next((ln for ln in info.splitlines() if ln.startswith(("flags", "Features"))), "")
        isa = next((name for key, name in ((" avx512f", "avx512f"), (" avx2", "avx2"), (" asimd", "neon"))
                    if key in flags), "?")
    except OSError:
        isa = "?"
    import jax
    import mujoco

    xla = os.environ.get("XLA_FLAGS", "")
    return (f"{platform.machine()} {cpu} ({isa}, {os.cpu_count()} cores), jax {jax.__version__}, "
            f"mujoco {mujoco.__version__}" + (f", XLA_FLAGS={xla}" if xla else ""))
