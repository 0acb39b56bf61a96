import os

import jax
import pytest

# Persist XLA compilations between test runs: the MJX step costs ~40 s to compile on a CPU.
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("FRX_JAX_CACHE", os.path.expanduser("~/.cache/frx-jax")))
_MIN_COMPILE_S = 1.0
jax.config.update("jax_persistent_cache_min_compile_time_secs", _MIN_COMPILE_S)


@pytest.fixture
def no_persistent_cache():
    """Write nothing to the persistent cache while the test runs. With jaxlib 0.10.2 on CPU, writing
    the grouped residual env's lone `step` executable aborted the whole pytest process (SIGABRT in
    `executable.serialize()`), in CI and in local full-suite runs, each time only after the earlier
    tests had run in the same process; subset runs wrote it fine. (`jax_enable_compilation_cache`
    can't do this: JAX decides once per process whether the cache is used.)"""
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1e9)
    yield
    jax.config.update("jax_persistent_cache_min_compile_time_secs", _MIN_COMPILE_S)


@pytest.fixture(scope="session")
def task():
    from frx.sim.wrench_task import WrenchTask

    return WrenchTask()
