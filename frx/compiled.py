"""Keeps a long process under the kernel's memory-map limit. On the CPU, every XLA executable
JIT-links its kernels into thousands of memory mappings (measured: the smoke task's batched reset
adds ~2,800 and its step ~4,600), so a process that compiles a few dozen MJX programs reaches
Linux's default vm.max_map_count (65,530) and XLA aborts the process (SIGABRT) on its next mmap.
Dropping JAX's compiled-program caches unmaps them; with the persistent compilation cache on, a
program needed again is read back from disk instead of compiled."""

import os

_MAPS = "/proc/self/maps"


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
