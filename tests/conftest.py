import os

import jax
import pytest

# The persistent XLA cache: the `frx` subprocesses the tests start (the SIGKILL/resume test, the
# CLI tests) write to it and read from it, so a killed run's successor need not compile again.
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("FRX_JAX_CACHE", os.path.expanduser("~/.cache/frx-jax")))
# This long-lived pytest process only reads it. With jaxlib 0.10.2 on CPU, writing an entry from
# it aborted the whole process (SIGABRT inside `executable.serialize()`) once the earlier tests
# had compiled their programs: in CI at the grouped residual env's `step`, and locally, with that
# one write skipped, at the next write (collect-terminals' rollout in test_backward). Short
# processes (subset runs, `frx` itself) wrote the same entries fine. Programs compiled here are
# still shared between the in-process stages through JAX's in-memory cache.
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1e9)


@pytest.fixture(scope="session")
def task():
    from frx.sim.wrench_task import WrenchTask

    return WrenchTask()
