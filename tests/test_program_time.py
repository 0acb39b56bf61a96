"""frx.program_time: the seconds a block spends tracing, lowering and compiling, from JAX's events."""

import gc

import jax
import jax.numpy as jp
import pytest

from frx import program_time
from frx.program_time import ProgramTime, describe, union_seconds


def test_union_counts_overlapping_spans_once():
    assert union_seconds([]) == 0.0
    assert union_seconds([(0.0, 2.0), (1.0, 3.0), (5.0, 6.0)]) == pytest.approx(4.0)
    assert union_seconds([(0.0, 10.0), (2.0, 3.0)]) == pytest.approx(10.0)  # nested


def _fresh_program(n: int):
    # A new function object per call: nothing in JAX's in-memory caches yet.
    def f(x):
        for _ in range(n):
            x = jp.sin(x) * 1.5 + jp.cos(x)
        return x
    return jax.jit(f)


def test_a_first_call_makes_its_program_and_a_second_does_not(tmp_path):
    f = _fresh_program(40)
    x = jp.ones(64)
    with ProgramTime() as first:
        f(x).block_until_ready()
    s = first.summary()
    assert s["trace_s"] > 0 and s["lower_s"] > 0 and s["compile_s"] > 0, s
    assert s["making_s"] <= s["wall_s"] + 1e-6, s
    assert s["cache_hits"] + s["cache_misses"] >= 1, s
    assert any("f" in name for name in s["slowest_compiles"]), s
    with ProgramTime() as again:  # the compiled program is reused: nothing is made
        f(x).block_until_ready()
    a = again.summary()
    assert a["making_s"] == 0.0 and a["cache_hits"] + a["cache_misses"] == 0, a
    assert "making programs" in describe(s)


def test_only_open_ledgers_record():
    outside = ProgramTime()  # never entered
    with ProgramTime() as inner:
        pass
    _fresh_program(5)(jp.ones(3)).block_until_ready()  # after both closed
    assert inner.summary()["making_s"] == 0.0
    assert outside.summary()["making_s"] == 0.0
    # One left open (an exception skipped its stop) stops receiving once it is garbage.
    left = ProgramTime().__enter__()
    assert left in program_time._open
    del left
    gc.collect()
    assert len(program_time._open) == 0
