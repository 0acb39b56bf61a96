"""`frx reproduce`'s wall-time log: a killed invocation still leaves what it spent, resumed
invocations add up."""

import json
import time

from frx.manifest import WallClock, wall_times


def test_wall_clock_logs_in_flight_stage_and_sums_invocations(tmp_path):
    log = tmp_path / "run" / "reproduce_times.json"
    a = WallClock(log, every=0.05)
    a.begin("collect-demos")
    time.sleep(0.3)
    # Mid-stage, as a SIGKILL would leave it: the heartbeat has already written the time spent.
    seen = json.loads(log.read_text())["runs"][0]
    assert seen["stages"]["collect-demos"] >= 0.2
    assert seen["wall_s"] >= 0.2
    a._halt.set()  # the "killed" invocation writes nothing more
    b = WallClock(log, every=0.05)
    b.begin("collect-demos")
    time.sleep(0.1)
    b.end()
    b.begin("train-base")
    time.sleep(0.1)
    b.stop()
    w = wall_times(log)
    assert len(json.loads(log.read_text())["runs"]) == 2
    assert 0.3 <= w["collect-demos"] < 0.6
    assert 0.1 <= w["train-base"] < 0.3
    assert w["total"] >= w["collect-demos"] + w["train-base"] - 0.1
    assert wall_times(tmp_path / "missing.json") is None
