import os

import jax
import pytest

# Persist XLA compilations between test runs: the MJX step costs ~40 s to compile on a CPU.
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("FRX_JAX_CACHE", os.path.expanduser("~/.cache/frx-jax")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


@pytest.fixture(scope="session")
def task():
    from frx.sim.wrench_task import WrenchTask

    return WrenchTask()
