"""Keeps a long process under the kernel's memory-map limit. On the CPU, every XLA executable
JIT-links its kernels into thousands of memory mappings (measured: the smoke task's batched reset
adds ~2,800 and its step ~4,600), so a process that compiles a few dozen MJX programs reaches
Linux's default vm.max_map_count (65,530) and XLA aborts the process (SIGABRT) on its next mmap.
Dropping JAX's compiled-program caches unmaps them; with the persistent compilation cache on, a
program needed again is read back from disk instead of compiled."""

import importlib.util
import os

_MAPS = "/proc/self/maps"

# XLA:CPU's newer fusion emitters cost compile time that CPU runs of this project (the smoke
# pipeline, the test suite) are bound by: the batched MJX step compiles in 31 s without them
# against 50 s with them, the smoke PPO update in ~130 s against ~185 s (this 2-core CPU), for
# about the same step time. A CPU-backend flag: GPU programs do not read it.
CPU_XLA_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)


def gpu_present() -> bool:
    """Whether this machine has an NVIDIA GPU JAX can use (the driver's device node, or JAX's
    CUDA plugin installed), judged without starting JAX's backends."""
    return os.path.exists("/dev/nvidiactl") or any(
        importlib.util.find_spec(m) for m in ("jax_cuda12_plugin", "jax_cuda13_plugin"))


def use_cpu_compile_flags() -> None:
    """Add CPU_XLA_FLAGS to XLA_FLAGS (before JAX starts its backends, which read it once) where
    no GPU is present and the flag is not already set either way."""
    if gpu_present():
        return
    flags = os.environ.get("XLA_FLAGS", "")
    add = [f for f in CPU_XLA_FLAGS if f.split("=")[0] not in flags]
    os.environ["XLA_FLAGS"] = " ".join([flags, *add]).strip()


def persist_compilations() -> None:
    """Keep every compilation, however short, in the persistent cache ($JAX_COMPILATION_CACHE_DIR,
    else $FRX_JAX_CACHE, else ~/.cache/frx-jax; `off` turns it off): each stage re-traces the
    same MJX programs, and a fresh process otherwise compiles its few hundred eager ops again (a
    smoke train-base process: 23 s -> 16 s with them read back)."""
    import jax

    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR",
                           os.environ.get("FRX_JAX_CACHE", os.path.expanduser("~/.cache/frx-jax")))
    if cache != "off":
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def memory_maps() -> int:
    """This process's memory mappings, or 0 where /proc is not there."""
    if not os.path.exists(_MAPS):
        return 0
    with open(_MAPS, "rb") as f:
        return sum(1 for _ in f)


def release_if_many_maps(limit: int = 25_000) -> bool:
    """Clear JAX's compiled-program caches once this process holds more than `limit` mappings
    (well under the kernel's limit: one stage can add tens of thousands). True if it cleared."""
    if memory_maps() <= limit:
        return False
    import gc

    import jax

    jax.clear_caches()
    gc.collect()
    return True


def fresh_staging_caches() -> None:
    """Empty JAX's tracing and lowering caches (not the compiled executables, which stay callable,
    nor the eager ops' compiled primitives).

    They are bounded LRUs, so in a long process (`frx backward`, `frx reproduce`, the test suite)
    a program traced after much history can find an entry it would share evicted mid-lowering:
    it then lowers to a different module (measured: 51 against 44 copies of one helper in the PPO
    update), the persistent compilation cache misses and the program compiles again (minutes on
    a CPU). Called at each stage's start, every stage lowers its programs as a fresh process does.
    The eager-op cache is kept: emptied, every `jnp` call outside jit compiled again after each
    stage (measured in the test suite: ~3,000 extra small compiles).
    """
    from jax._src import dispatch, util  # no public API empties these without the executables

    caches = getattr(util, "_caches", None)
    if caches is None:
        util.clear_all_caches()
        return
    keep = getattr(dispatch, "xla_primitive_callable", None)
    for cache in list(caches):
        if cache is not keep:
            cache.cache_clear()
