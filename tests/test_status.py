"""`frx status`: done / stale / partial / missing per artifact, read from manifests."""

import json
import subprocess
import sys

from frx import checkpoints, manifest
from frx.stages import status


def test_status_marks_downstream_of_a_changed_input_stale(tmp_path):
    run = tmp_path
    (run / "demos").mkdir()
    demos = run / "demos" / "demos.npz"
    demos.write_bytes(b"v1")
    manifest.write(run / "demos", "collect-demos", {}, [], {"full": 0.9}, 10.0)
    (run / "base").mkdir()
    manifest.write(run / "base", "train-base", {}, [demos], {}, 20.0)
    ckpt = run / "residual" / "constant" / "phase_1" / "ckpt"
    ckpt.mkdir(parents=True)
    (ckpt / checkpoints.SIDECAR).write_text(json.dumps({"fingerprint": "x", "rows": [[0], [1], [2]],
                                                        "wall_s": 5.0}))
    by_path = {r["path"]: r for r in status.rows(run)}
    assert by_path["demos"]["state"] == "done" and by_path["demos"]["metric"] == "full 0.900"
    assert by_path["base"]["state"] == "done"
    assert by_path["residual/constant/phase_1"]["state"] == "partial"
    assert by_path["residual/constant/phase_1"]["metric"] == "3 iterations checkpointed"
    assert by_path["eval"]["state"] == "missing"
    demos.write_bytes(b"v2")  # the demos were re-made: train-base's outputs are now stale
    by_path = {r["path"]: r for r in status.rows(run)}
    assert by_path["base"]["state"] == "stale" and by_path["demos"]["state"] == "done"
    r = subprocess.run([sys.executable, "-m", "frx.cli", "status", str(run), "--json"], capture_output=True,
                       text=True)
    assert r.returncode == 0 and json.loads(r.stdout)[1]["state"] == "stale"
    r = subprocess.run([sys.executable, "-m", "frx.cli", "status", str(run / "nope")], capture_output=True,
                       text=True)
    assert r.returncode == 2 and r.stderr.strip().startswith("frx: error: run directory")


def test_an_edited_scene_file_makes_what_was_made_from_it_stale(tmp_path, monkeypatch):
    """The scene file (geometry and cameras) is recorded like a config key: editing it makes the
    demos and the bases stale (and, through their inputs, everything after them), and a manifest
    written before the scene was recorded is stale too."""
    from frx import config, pipeline
    from frx.sim import wrench_task

    scene = tmp_path / "scene.xml"
    scene.write_bytes(wrench_task.ASSET.read_bytes())
    monkeypatch.setattr(wrench_task, "ASSET", scene)
    cfg = config.load("wrench", ["scale=smoke", f"run_dir={tmp_path / 'run'}"])
    conf = lambda keys, k=None: config.select(config.at_phase(cfg, k), keys)  # noqa: E731
    run = tmp_path / "run"
    (run / "demos").mkdir(parents=True)
    (run / "demos" / "demos.npz").write_bytes(b"v1")
    demos = run / "demos" / "demos.npz"
    for stage, rel, inputs in (("collect-demos", "demos", []), ("train-base", "base", [demos])):
        (run / rel).mkdir(exist_ok=True)
        manifest.write(run / rel, stage, conf(list(pipeline.STAGES[stage].keys)), inputs, {}, 1.0)
    state = lambda: {r["path"]: (r["state"], r.get("why")) for r in status.rows(run, conf)}  # noqa: E731
    assert state()["demos"][0] == state()["base"][0] == "done"
    scene.write_text(scene.read_text().replace('fovy="46"', 'fovy="50"'))
    now = state()
    assert now["demos"][0] == now["base"][0] == "stale"
    assert any(w.startswith("config scene: ") for w in now["base"][1])
    base_keys = list(pipeline.STAGES["train-base"].keys)
    # what `frx train-base` checks before skipping: it would train again
    assert not manifest.is_fresh(run / "base", "train-base", conf(base_keys), [demos])
    made = conf([k for k in base_keys if k != "scene"])  # a manifest from before the scene was recorded
    manifest.write(run / "base", "train-base", made, [demos], {}, 1.0)
    assert state()["base"] == ("stale", ["config scene: not recorded", "input demos is stale"])


def test_a_left_out_demo_dataset_keeps_the_bases_up_to_date_by_its_fingerprint(tmp_path):
    """A run dir brought home without demos.npz (tools/gpu_session.sh's seed) but with its
    recorded fingerprint beside it: the bases made from it stay done, a re-made dataset still
    makes them stale, and a stage that must read the file refuses with the command to re-make it."""
    import pytest

    from frx import config, errors, pipeline

    run = tmp_path / "run"
    cfg = config.load("wrench", ["scale=smoke", f"run_dir={run}"])
    conf = lambda keys, k=None: config.select(config.at_phase(cfg, k), keys)  # noqa: E731
    (run / "demos").mkdir(parents=True)
    demos = run / "demos" / "demos.npz"
    demos.write_bytes(b"v1")
    for stage, rel, inputs in (("collect-demos", "demos", []), ("train-base", "base", [demos])):
        (run / rel).mkdir(exist_ok=True)
        manifest.write(run / rel, stage, conf(list(pipeline.STAGES[stage].keys)), inputs, {}, 1.0)
    state = lambda: {r["path"]: (r["state"], r.get("why")) for r in status.rows(run, conf)}  # noqa: E731
    manifest.record_stand_in(demos)
    demos.unlink()
    assert state()["base"][0] == "done"
    assert manifest.fingerprint(demos) == manifest.stand_in(demos).read_text().strip()
    manifest.stand_in(demos).unlink()  # without it, a missing dataset is a changed input
    assert state()["base"][0] == "stale"
    demos.write_bytes(b"v1")
    manifest.record_stand_in(demos)
    demos.unlink()
    with pytest.raises(errors.Refused, match=r"left out of this run directory.*collect-demos --force"):
        pipeline.execute(pipeline.STAGES["train-base"], [cfg], force=True)


def test_terminal_noise_is_recorded_per_boundary_so_one_boundarys_change_leaves_the_other_done(tmp_path):
    """foresight.terminal_noise_phases: each boundary's collect-terminals records the noise it
    ran with (none off the listed boundaries), and `frx status` judges each by its own."""
    from frx import config, pipeline

    run = tmp_path / "run"
    given = ["foresight.terminal_noise=0.3", "foresight.terminal_noise_phases=[1]"]
    keys = list(pipeline.STAGES["collect-terminals"].keys)
    for k in (1, 2):
        cfg = config.load("wrench", ["scale=smoke", f"run_dir={run}", *given, f"phase={k}"])
        out = run / f"terminals/phase_{k}"
        out.mkdir(parents=True)
        manifest.write(out, "collect-terminals", config.select(cfg, keys), [], {}, 1.0)
    made = {k: json.loads((run / f"terminals/phase_{k}/manifest.json").read_text())["config"] for k in (1, 2)}
    assert made[1]["foresight.terminal_noise"] == 0.3 and "foresight.terminal_noise" not in made[2]

    def states(*overrides):
        r = subprocess.run([sys.executable, "-m", "frx.cli", "status", str(run), "--json", "scale=smoke",
                            *overrides], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        rows = {x["path"]: x["state"] for x in json.loads(r.stdout)}
        return rows["terminals/phase_1"], rows["terminals/phase_2"]

    assert states(*given) == ("done", "done")
    assert states("foresight.terminal_noise=0.4", given[1]) == ("stale", "done")
    assert states(given[0], "foresight.terminal_noise_phases=[1,2]") == ("done", "stale")
