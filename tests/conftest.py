import os
import time

from frx.compiled import release_if_many_maps, use_cpu_compile_flags

# The CPU compile flags `frx` runs with (frx.compiled): nearly all of the suite's time is XLA
# compiling MJX programs. Set before JAX starts its backend; `frx` subprocesses inherit them.
use_cpu_compile_flags()

import jax  # noqa: E402
import pytest  # noqa: E402

# Persist XLA compilations between test runs and between the `frx` subprocesses some tests start:
# the MJX step costs ~40 s to compile on a CPU.
# FRX_JAX_CACHE=off turns it off (as for the `frx` command).
_CACHE = os.environ.get("FRX_JAX_CACHE", os.path.expanduser("~/.cache/frx-jax"))
if _CACHE != "off":
    jax.config.update("jax_compilation_cache_dir", _CACHE)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # as frx.cli: every one

# FRX_TEST_COMPILE_LOG=FILE: one line per traced / compiled program (time, test, event, program,
# seconds, pytest-xdist worker; a compile's seconds include a persistent-cache read). Almost all
# of the suite's time is XLA compiling MJX programs, so this is the map of which tests compile
# which programs (and which share them): read it before adding a shape.
_COMPILE_LOG = os.environ.get("FRX_TEST_COMPILE_LOG")
_current = {"test": "(collection)"}


def _log_event(event, secs, **kw):
    if event.endswith(("backend_compile_duration", "jaxpr_trace_duration")):
        with open(_COMPILE_LOG, "a") as f:
            f.write(f"{time.time():.1f}\t{_current['test']}\t{event.rsplit('/', 1)[-1]}\t"
                    f"{kw.get('fun_name', '?')}\t{secs:.2f}\t{os.environ.get('PYTEST_XDIST_WORKER', '-')}\n")


if _COMPILE_LOG:
    jax.monitoring.register_event_duration_secs_listener(_log_event)


def pytest_terminal_summary(terminalreporter):
    """The machine, after the results (`-q` drops pytest's header): physics bounds through
    contact are one CPU's float32 rounding, so a failure report must say which CPU."""
    from machine import describe

    terminalreporter.write_line(f"machine: {describe()}")


def pytest_runtest_setup(item):
    _current["test"] = item.nodeid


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


@pytest.fixture(scope="session")
def smoke_upstream(tmp_path_factory):
    """The smoke run's demos and bases, made once for the whole test run: under pytest-xdist
    every worker's basetemp sits in one shared directory, where the first worker to ask builds
    them under a file lock (tests/smoke_run.py) and the other reads them when they are done."""
    from smoke_run import build_upstream

    base = tmp_path_factory.getbasetemp()
    return build_upstream(base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base)


# Under `pytest -n 2 --dist loadfile --no-loadscope-reorder` (the Makefile's test command) whole
# files go to the workers in this order, each worker taking the next file when it has at most 2
# tests left. The smoke chain goes first, to one worker (the suite's longest: its tests share one
# run directory and run in order in one process; its first test builds the shared demos and
# bases, its train-residual test compiles the residual programs every residual run of the suite
# uses: all of them are in that file). The other worker meanwhile runs files that need no demos
# (PPO, predictor), then test_dynamics (on the demos), then the upstream file, then the rest.
_ORDER = ("test_pipeline.py", "test_ppo.py", "test_foresight.py", "test_dynamics.py",
          "test_pipeline_upstream.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(_ORDER)}
    items.sort(key=lambda item: rank.get(item.path.name, len(_ORDER)))  # stable: the rest keep their order
