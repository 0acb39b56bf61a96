"""The stages end to end at smoke scale, as `make reproduce SCALE=smoke` runs them (same code
paths, tiny counts): collect-demos -> train-base -> train-residual (phases 1..3, reward=constant)
-> backward (Algorithm 1 with foresight) -> evaluate (all four methods) -> report."""

import contextlib
import io
import json
from typing import NamedTuple

import numpy as np
import pytest

from frx.cli import run_cli


class _Result(NamedTuple):
    stdout: str
    stderr: str


def _frx(*args):
    """One `frx` command in this process (as `frx backward` runs its stages): programs traced by
    one stage are reused by the next, which keeps the suite inside its time budget."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = run_cli([*args, "scale=smoke"])
    assert rc == 0, f"frx {' '.join(args)} failed ({rc}):\n{err.getvalue()[-3000:]}"
    return _Result(out.getvalue(), err.getvalue())


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("smoke")


def test_collect_demos(run_dir):
    _frx("collect-demos", f"run_dir={run_dir}")
    out = run_dir / "demos"
    m = json.loads((out / "metrics.json").read_text())
    # The expert solves episodes of every phase (3 of these 4 all the way: 4/4 grasp, 3/4 insert,
    # 3/3 rotate measured at smoke horizons; ~94% full over 64 episodes at full horizons).
    assert m["episodes"] == 4 and m["grasp"] >= 0.75 and m["full"] >= 0.5, m
    with np.load(out / "demos.npz") as z:
        assert z["action"].shape == (200, 4, 7) and np.isfinite(z["action"]).all()
        assert z["done"].shape == (200, 4)
    for bank in ("start_grasp.npz", "start_insert.npz", "start_rotate.npz"):
        with np.load(out / bank) as z:
            assert z["variant"].shape[0] >= 1  # the expert got through at least once
    assert "scale_name: smoke" in (out / "config.yaml").read_text()


def test_train_base(run_dir):
    _frx("train-base", f"run_dir={run_dir}")
    for name in ("phase_1", "phase_2", "phase_3", "e2e"):
        m = json.loads((run_dir / "base" / name / "metrics.json").read_text())
        assert m["samples"] > 0 and np.isfinite(m["final_loss"])
        assert (run_dir / "base" / name / "params").is_dir()


@pytest.mark.parametrize("phase", [1, 2, 3])
def test_train_residual(run_dir, phase):
    _frx("train-residual", "--phase", str(phase), "reward=constant", f"run_dir={run_dir}")
    out = run_dir / "residual" / "constant" / f"phase_{phase}"
    rows = (out / "curve.csv").read_text().splitlines()
    assert rows[0].startswith("iteration,stage") and len(rows) == 1 + 2  # warm-up + joint
    assert (out / "params").is_dir()


def test_backward(run_dir):
    r = _frx("backward", f"run_dir={run_dir}")
    for k in (1, 2):
        q = json.loads((run_dir / "predictor" / f"phase_{k}" / "metrics.json").read_text())["test"]
        assert 0.0 <= q["accuracy"] <= 1.0 and 0.0 <= q["brier"] <= 1.0 and q["n_test"] >= 1
        assert (run_dir / "predictor" / f"phase_{k}" / "reliability.png").stat().st_size > 0
        labels = json.loads((run_dir / "labels" / f"phase_{k}" / "metrics.json").read_text())
        assert labels["k_rep"] == 2
        rows = (run_dir / "residual" / "foresight" / f"phase_{k}" / "curve.csv").read_text().splitlines()
        assert len(rows) == 1 + 2 and (run_dir / "residual" / "foresight" / f"phase_{k}" / "params").is_dir()
    # The upstream stages were done by the tests above: backward found them up to date.
    assert r.stdout.count("skipped") >= 3, r.stdout
    # Re-running after completion does no work: every one of its 11 stages skips itself.
    stamps = {p: p.stat().st_mtime_ns for p in run_dir.rglob("manifest.json")}
    again = _frx("backward", f"run_dir={run_dir}")
    assert again.stdout.count("up to date") == 11, again.stdout
    assert {p: p.stat().st_mtime_ns for p in run_dir.rglob("manifest.json")} == stamps


def test_evaluate(run_dir):
    r = _frx("evaluate", f"run_dir={run_dir}")
    m = json.loads((run_dir / "eval" / "metrics.json").read_text())
    assert set(m["success"]) == {"base_e2e", "base_chained", "residual", "foresight"}
    assert set(m["success"]["base_chained"]) == {"grasp", "insert", "rotate", "grasp_insert",
                                                  "insert_rotate", "full"}
    for method in m["success"].values():
        for mean, std, per_seed in method.values():
            assert 0.0 <= mean <= 1.0 and std >= 0.0 and len(per_seed) == 1
    # Table III: the predictors scored the terminal states of every chained method.
    assert set(m["terminal_score"]) == {"base_chained", "residual", "foresight"}
    assert "| foresight |" in r.stdout and "Table III" in r.stdout
    # Each (method, granularity) result was kept as it landed; a re-run measures nothing again.
    kept = json.loads((run_dir / "eval" / "partial.json").read_text())
    assert sum(len(v["results"]) for v in kept.values()) == 1 + 3 * 6
    _frx("evaluate", f"run_dir={run_dir}")
    assert json.loads((run_dir / "eval" / "metrics.json").read_text())["success"] == m["success"]


def test_report(run_dir):
    _frx("report", f"run_dir={run_dir}")
    s = json.loads((run_dir / "report" / "summary.json").read_text())
    assert s["scale"] == "smoke" and s["seeds"] == 1 and s["episodes_per_seed"] == 2
    assert set(s["success"]) == {"base_e2e", "base_chained", "residual", "foresight"}
    assert set(s["predictor"]) == {"grasp_insert", "insert_rotate"}
    assert s["wall_time_s"]["total"] == pytest.approx(
        sum(v for k, v in s["wall_time_s"].items() if k != "total"))
    md = (run_dir / "report" / "report.md").read_text()
    assert "85.6" in md  # the paper's full-task foresight number sits beside ours
