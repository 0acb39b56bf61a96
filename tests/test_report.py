"""`frx report` builds report.md and summary.json from artifacts alone, in the agreed shape."""

import json

from frx import manifest
from frx.stages import report


def test_report_from_artifacts(tmp_path):
    run = tmp_path / "run"
    (run / "eval").mkdir(parents=True)
    success = {"base_e2e": {"full": [0.5, 0.02, [0.48, 0.52]]},
               "foresight": {g: [0.9, 0.01, [0.89, 0.91]] for g in
                             ("grasp", "insert", "rotate", "grasp_insert", "insert_rotate", "full")}}
    (run / "eval" / "metrics.json").write_text(json.dumps(
        {"episodes_per_seed": 512, "seeds": 4, "success": success,
         "terminal_score": {"base_chained": {"grasp": 0.6, "insert": 0.9}, "foresight": {"grasp": 0.7}}}))
    (run / "predictor" / "phase_1").mkdir(parents=True)
    (run / "predictor" / "phase_1" / "metrics.json").write_text(json.dumps(
        {"test": {"accuracy": 0.8, "majority": 0.7, "brier": 0.1, "ece": 0.05, "n_test": 256}}))
    for d, secs in (("demos", 100.0), ("eval", 50.0)):
        (run / d).mkdir(exist_ok=True)
        manifest.write(run / d, d, {}, [], None, secs)
    s = report.write(run, tmp_path / "out", "paper")
    assert s["wall_time_s"] == {"demos": 100.0, "eval": 50.0, "total": 150.0}
    assert s["success"]["base_e2e"] == {"full": [0.5, 0.02]} and s["episodes_per_seed"] == 512
    assert s["predictor"] == {"grasp_insert": {"accuracy": 0.8, "majority": 0.7, "brier": 0.1, "ece": 0.05,
                                               "n_test": 256}}
    assert s["terminal_score"] == {"base": {"grasp": 0.6, "insert": 0.9}, "foresight": {"grasp": 0.7}}
    assert s["device"] == "cpu" and s["scale"] == "paper"
    assert json.loads((tmp_path / "out" / "summary.json").read_text()) == s
    md = (tmp_path / "out" / "report.md").read_text()
    assert "| foresight | 90.0 ± 1.0 [95.7 ± 3.3] |" in md  # ours beside the paper's
    assert "| insert_rotate | not trained |" in md


def test_stage_times_count_a_grouped_residual_run_once_and_resumed_time_in_full(tmp_path):
    """Without `frx reproduce`'s log the report adds up the artifacts' own times: the three
    constant residuals trained as one program (session 32: 697 s in two calls, each manifest
    holding the last call's 414 s) count once, with the time across the resume; train-base's
    total across resumed calls replaces its last call's time."""
    run = tmp_path / "run"
    for k in (1, 2, 3):
        d = run / "residual" / "constant" / f"phase_{k}"
        d.mkdir(parents=True)
        manifest.write(d, "train-residual", {}, [], None, 414.0)
        (d / "metrics.json").write_text(json.dumps({"wall_time_s": 697.0 + k,
                                                    "trained_with_phases": [1, 2, 3]}))
    d = run / "residual" / "foresight" / "phase_2"
    d.mkdir(parents=True)
    manifest.write(d, "train-residual", {}, [], None, 300.0)
    (d / "metrics.json").write_text(json.dumps({"wall_time_s": 310.0, "trained_with_phases": [2]}))
    (run / "base").mkdir()
    manifest.write(run / "base", "train-base", {}, [], None, 262.0)
    (run / "base" / "metrics.json").write_text(json.dumps({"wall_time_total_s": 660.0}))
    manifests = {str(p.parent.relative_to(run)): manifest.read(p.parent) for p in run.rglob(manifest.NAME)}
    walls = report.stage_times(run, manifests)
    assert walls == {"residual/constant/phase_1+2+3": 700.0, "residual/foresight/phase_2": 310.0,
                     "base": 660.0, "total": 1670.0}
