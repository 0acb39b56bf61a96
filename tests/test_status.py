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
