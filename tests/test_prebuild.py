"""frx.prebuild: the next main-lane training's programs built in the main lane's process while
the stage before it runs (the scheduling; tests/test_pipeline.py measures the first iteration)."""

import threading
import time

from frx import config, pipeline, prebuild
from frx.prebuild import Prebuilder


def _wait(pred, timeout=5.0):
    t = time.time()
    while not pred():
        assert time.time() - t < timeout
        time.sleep(0.01)


def test_paper_plan_prebuilds_the_trainings_labellings_and_evaluation_on_algorithm1s_critical_path():
    plan = pipeline.reproduce_plan(overlap=True)
    side = pipeline.side_steps(plan)
    targets = pipeline.prebuild_targets(plan, side)
    assert sorted(" ".join(plan[j]) for j in targets) == [
        "evaluate", "label-rollouts --phase 1", "label-rollouts --phase 2",
        "train-residual --phase 1 reward=foresight", "train-residual --phase 2 reward=foresight",
        "train-residual --phase 3 reward=constant"]
    for j, c in targets.items():
        assert plan[c] == [*plan[j], "--compile-only"] and c in side and j not in side
    assert [j for j, a in enumerate(plan) if a == ["evaluate"]][-1] in targets  # the last one alone
    assert not pipeline.prebuild_targets(pipeline.reproduce_plan(), set())  # no compiles: none


def test_a_build_waits_for_its_compile_and_the_main_lane_waits_for_the_build(monkeypatch):
    monkeypatch.setattr(prebuild.program_time, "quiet_for", lambda but=None: 1e9)
    ready, started, seen = threading.Event(), threading.Event(), []

    def build(j):
        seen.append((j, prebuild.building()))
        started.set()
        time.sleep(0.3)

    pre = Prebuilder(build, lambda j: ready.is_set(), poll_s=0.01)
    try:
        pre.offer(3)
        time.sleep(0.1)
        assert not started.is_set()  # its compile-only not done: not started
        ready.set()
        assert started.wait(2)
        t = time.time()
        pre.claim(3)  # the main lane reaches step 3: waits for the build in flight
        assert time.time() - t > 0.15 and pre.built and pre.built[0][0] == 3
        assert seen == [(3, True)] and not prebuild.building()  # the flag is the worker's alone
        pre.offer(3)  # built once: not again
        time.sleep(0.1)
        assert seen == [(3, True)]
    finally:
        pre.close()


def test_a_claimed_step_not_started_is_dropped_and_a_failed_build_is_survived(monkeypatch):
    monkeypatch.setattr(prebuild.program_time, "quiet_for", lambda but=None: 1e9)
    said, calls = [], []

    def build(j):
        calls.append(j)
        raise RuntimeError("boom")

    pre = Prebuilder(build, lambda j: j != 5, say=said.append, poll_s=0.01)
    try:
        pre.offer(5)  # never ready
        pre.claim(5)  # the main lane got there first: the stage builds its own
        pre.offer(6)
        _wait(lambda: said)
        assert calls == [6] and "prebuild of step 7 failed" in said[0] and "boom" in said[0]
        pre.claim(6)
        assert not pre.built
    finally:
        pre.close()


def test_no_build_starts_while_another_thread_makes_programs(monkeypatch):
    quiet = {"s": 0.0}
    monkeypatch.setattr(prebuild.program_time, "quiet_for", lambda but=None: quiet["s"])
    started = threading.Event()
    pre = Prebuilder(lambda j: started.set(), lambda j: True, quiet_s=3.0, poll_s=0.01)
    try:
        pre.offer(1)
        time.sleep(0.15)
        assert not started.is_set()  # the main thread traced a moment ago
        quiet["s"] = 5.0
        assert started.wait(2)
    finally:
        pre.close()


def test_quiet_for_sees_another_threads_tracing():
    import jax
    import jax.numpy as jp

    from frx import program_time

    program_time.track()
    me = threading.get_ident()

    def other():
        f = jax.jit(lambda x: jp.sin(x) * 3.0 + jp.cos(x * 1.7))
        f(jp.ones(17)).block_until_ready()

    t = threading.Thread(target=other)
    t.start()
    t.join()
    q = program_time.quiet_for(but=me)
    assert 0.0 <= q < 2.0  # it traced and compiled just now
    assert program_time.quiet_for(but=t.ident) >= 0.0


def test_config_loads_from_two_threads_at_once(tmp_path):
    errors, out = [], []

    def load(i):
        try:
            out.append(config.load("wrench", ["scale=smoke", f"run_dir={tmp_path}/r{i}", f"seed={i}"]).seed)
        except Exception as e:  # Hydra's global state raced
            errors.append(e)

    threads = [threading.Thread(target=load, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and sorted(out) == list(range(6))
