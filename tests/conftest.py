import os

import jax
import pytest

from frx.compiled import release_if_many_maps

# Persist XLA compilations between test runs and between the `frx` subprocesses some tests start:
# the MJX step costs ~40 s to compile on a CPU.
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("FRX_JAX_CACHE", os.path.expanduser("~/.cache/frx-jax")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


@pytest.fixture(autouse=True)
def _release_compiled_programs():
    """One pytest process compiles every test's programs; on the CPU each one holds thousands of
    memory mappings, and at the kernel's limit XLA aborted the whole run (SIGABRT, in CI)."""
    yield
    release_if_many_maps()


@pytest.fixture(scope="session")
def task():
    from frx.sim.wrench_task import WrenchTask

    return WrenchTask()
