"""`frx reproduce`'s wall-time log: a killed invocation still leaves what it spent, resumed
invocations add up."""

import json
import time

from frx.manifest import WallClock, wall_times


def test_wall_clock_logs_in_flight_stage_and_sums_invocations(tmp_path):
    log = tmp_path / "run" / "reproduce_times.json"
    a = WallClock(log, every=0.05)
    a.begin("collect-demos")
    # Mid-stage, as a SIGKILL would leave it: the heartbeat alone keeps writing the time spent.
    # Polled, not slept for a fixed time: on a loaded 2-core machine the heartbeat thread can
    # run late, and a fixed sleep once read 0.1 s after 0.3 s.
    deadline = time.time() + 20.0
    while time.time() < deadline:
        time.sleep(0.05)
        seen = json.loads(log.read_text())["runs"][0]
        if seen["stages"].get("collect-demos", 0.0) >= 0.3:
            break
    assert seen["stages"]["collect-demos"] >= 0.3
    assert seen["wall_s"] >= 0.3
    a._halt.set()  # the "killed" invocation writes nothing more
    time.sleep(0.2)  # let a heartbeat already past its wait finish its write
    spent_a = json.loads(log.read_text())["runs"][0]["stages"]["collect-demos"]
    b = WallClock(log, every=0.05)
    b.begin("collect-demos")
    time.sleep(0.1)
    b.end()
    b.begin("train-base")
    time.sleep(0.1)
    b.stop()
    w = wall_times(log)
    assert len(json.loads(log.read_text())["runs"]) == 2
    assert spent_a + 0.1 <= w["collect-demos"] < spent_a + 1.0
    assert 0.1 <= w["train-base"] < 1.0
    assert w["total"] >= w["collect-demos"] + w["train-base"] - 0.1
    assert wall_times(tmp_path / "missing.json") is None


def test_stages_in_flight_together_are_each_timed_and_the_wall_is_not_their_sum(tmp_path):
    """`frx reproduce --overlap`: a side-lane stage runs while a main-lane one does."""
    log = tmp_path / "reproduce_times.json"
    c = WallClock(log, every=0.05)
    c.begin("train-residual")
    c.begin("collect-terminals --phase 2")
    c.beside("collect-terminals --phase 2")
    time.sleep(0.5)
    c.end("collect-terminals --phase 2")
    time.sleep(0.3)
    c.stop()  # ends the main-lane stage still in flight
    run = json.loads(log.read_text())["runs"][0]  # seconds to 0.1
    assert 0.5 <= run["stages"]["collect-terminals --phase 2"] <= 0.7
    assert 0.8 <= run["stages"]["train-residual"] <= 1.1
    assert run["wall_s"] < run["stages"]["train-residual"] + run["stages"]["collect-terminals --phase 2"]
    assert run["beside"] == ["collect-terminals --phase 2"]
    assert wall_times(log)["total"] == run["wall_s"]
