import os

import jax
import pytest

# Persist XLA compilations between test runs: the MJX step costs ~40 s to compile on a CPU.
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("FRX_JAX_CACHE", os.path.expanduser("~/.cache/frx-jax")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


@pytest.fixture
def no_persistent_cache():
    """Compile without the persistent cache (no read, no write). With jaxlib 0.10.2 on CPU, writing
    the grouped residual env's lone `step` executable to the cache aborted the whole pytest process
    (SIGABRT inside `executable.serialize()`), in CI and in a local full-suite run, both times
    only after the earlier tests had run in the same process; a subset run wrote it fine."""
    jax.config.update("jax_enable_compilation_cache", False)
    yield
    jax.config.update("jax_enable_compilation_cache", True)


@pytest.fixture(scope="session")
def task():
    from frx.sim.wrench_task import WrenchTask

    return WrenchTask()
