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


def test_report_names_each_stages_card_and_how_the_predictor_data_was_made(tmp_path):
    """A paper-scale run is made over several lent machines: the report gives the card of every
    stage time (from the manifests, or from `frx reproduce`'s log where one exists), and each
    boundary's Algorithm 2 settings (terminal noise, labels from the residual's mean or samples)
    with the label counts they gave."""
    run = tmp_path / "run"
    for d, secs, dev, code in (("demos", 100.0, "NVIDIA H100 80GB HBM3", "c6991d4"),
                               ("eval", 50.0, "NVIDIA H200", "da4f244"),
                               ("terminals/phase_1", 40.0, "NVIDIA H200", "da4f244")):
        (run / d).mkdir(parents=True)
        manifest.write(run / d, d, {}, [], None, secs)
        m = json.loads((run / d / manifest.NAME).read_text())
        (run / d / manifest.NAME).write_text(json.dumps({**m, "device": dev, "code": code}))
    terminals = {"kept": 2560, "attempts": 3456, "base_success_rate": 0.741, "from_expert": 0,
                 "terminal_noise": 0.223}
    labels = {"k_rep": 5, "mean_label": 0.642, "kappa_histogram": [10, 9, 10, 13, 30, 24],
              "stochastic_labels": True}
    (run / "terminals/phase_1/metrics.json").write_text(json.dumps(terminals))
    (run / "labels/phase_1").mkdir(parents=True)
    (run / "labels/phase_1/metrics.json").write_text(json.dumps(labels))
    (run / "labels/phase_2").mkdir(parents=True)  # made before the switch existed: the mean
    (run / "labels/phase_2/metrics.json").write_text(json.dumps(
        {"k_rep": 5, "mean_label": 0.853, "kappa_histogram": [1, 0, 0, 0, 0, 5]}))
    s = report.write(run, tmp_path / "out", "paper")
    assert s["stage_device"] == {"demos": "NVIDIA H100 80GB HBM3", "eval": "NVIDIA H200",
                                 "terminals/phase_1": "NVIDIA H200"}
    assert s["predictor_data"]["grasp_insert"] == {**terminals, **labels}
    assert s["predictor_data"]["insert_rotate"]["stochastic_labels"] is False
    md = (tmp_path / "out" / "report.md").read_text()
    assert "| demos | 100.0 | NVIDIA H100 80GB HBM3 |" in md and "| eval | 50.0 | NVIDIA H200 |" in md
    assert "NVIDIA H200 (2 stages), NVIDIA H100 80GB HBM3 (1 stages)" in md
    # made over two sessions: both commits named, with what each made
    assert s["commit"] == "da4f244" and s["commits"] == {"da4f244": 2, "c6991d4": 1}
    assert "commits: da4f244 (2 artifacts), c6991d4 (1 artifacts)" in md
    assert "| grasp_insert | 2560 / 3456 | 74.1 % | 0.223 | 0 | 5 | samples | 0.642 |" in md
    assert "| insert_rotate | - / - | - | - | - | 5 | mean | 0.853 |" in md
    # `frx reproduce`'s log, when there is one, names the card of every invocation of a stage
    (run / "reproduce_times.json").write_text(json.dumps({"runs": [
        {"device": "NVIDIA H100 80GB HBM3", "stages": {"collect-demos": 90.0}, "wall_s": 95.0},
        {"device": "NVIDIA H200", "stages": {"collect-demos": 10.0, "evaluate": 50.0}, "wall_s": 61.0}]}))
    s = report.write(run, tmp_path / "out", "paper")
    assert s["wall_time_s"] == {"collect-demos": 100.0, "evaluate": 50.0, "total": 156.0}
    assert s["stage_device"] == {"collect-demos": "NVIDIA H100 80GB HBM3 + NVIDIA H200",
                                 "evaluate": "NVIDIA H200"}
    assert s["stages_beside"] == []
    # --overlap: a stage that ran beside the main lane is marked, and the total stays the wall
    # clock's (40 s of terminal states inside the 61 s invocation), not the stages' sum
    (run / "reproduce_times.json").write_text(json.dumps({"runs": [
        {"device": "NVIDIA H200", "stages": {"train-residual": 50.0, "collect-terminals --phase 2": 40.0},
         "wall_s": 61.0, "beside": ["collect-terminals --phase 2"]}]}))
    s = report.write(run, tmp_path / "out", "paper")
    assert s["wall_time_s"]["total"] == 61.0 and s["stages_beside"] == ["collect-terminals --phase 2"]
    md = (tmp_path / "out" / "report.md").read_text()
    assert "| collect-terminals --phase 2 (beside) | 40.0 | NVIDIA H200 |" in md
    assert "| train-residual | 50.0 | NVIDIA H200 |" in md


def test_the_paper_claims_are_checked_against_the_runs_numbers():
    """Each claim holds, fails or is not measured from the numbers alone: a gap of 16 points
    with stds summing to 2 holds, 12 does not; a gap inside the spread does not either; the
    terminal-score order and the 30-minute bar read their own fields."""
    g = lambda m, s=0.01: [m, s]  # noqa: E731
    succ = {"base_chained": {"grasp": g(0.9), "insert": g(0.25), "rotate": g(0.9)},
            "residual": {"grasp": g(1.0), "insert": g(0.88), "rotate": g(0.96), "full": g(0.40)},
            "foresight": {"grasp": g(1.0), "insert": g(0.92), "rotate": g(0.96), "full": g(0.56)}}
    s = {"success": succ, "predictor": {"grasp_insert": {"accuracy": 0.84, "majority": 0.75}},
         "terminal_score": {"foresight": {"grasp": 0.8}, "base": {"grasp": 0.7}, "residual": {"grasp": 0.75}},
         "wall_time_s": {"total": 2000.0}}
    holds = {c["claim"].split(":")[0].split(" (")[0]: c["holds"] for c in report.claims(s)}
    assert holds == {"full task": True, "sub-tasks from oracle starts": True,
                     "residual RL >= base + 20 points on the base's weakest phase": True,
                     "predictor grasp_insert above its majority baseline": True,
                     "predictor insert_rotate above its majority baseline": None,
                     "mean predictor score on GRASP terminal states": False,  # base 0.7 < residual 0.75
                     "empty run dir to report in <= 30 min on one GPU": False}
    first = lambda s: report.claims(s)[0]  # noqa: E731
    assert "+16.0 points (stds 2.0)" in first(s)["measured"]
    succ["foresight"]["full"] = g(0.52)
    assert first(s)["holds"] is False  # +12: under the bar
    succ["foresight"]["full"], succ["residual"]["full"] = g(0.56, 0.1), g(0.40, 0.1)
    assert first(s)["holds"] is False  # +16 but inside the two stds (20 points)
    del succ["foresight"]["full"]
    assert first(s)["holds"] is None and report.claims(s)[-1]["holds"] is None
    succ["foresight"]["insert"] = g(0.80)
    assert report.claims(s)[1]["holds"] is False  # insert -8 points with foresight
