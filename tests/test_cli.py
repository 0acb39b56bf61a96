"""The CLI as a user runs it: config errors, and collect-demos at smoke scale."""

import json
import subprocess
import sys

import numpy as np


def _frx(*args):
    return subprocess.run([sys.executable, "-m", "frx.cli", *args], capture_output=True, text=True)


def test_bad_values_fail_early_with_one_line(tmp_path):
    for args, needle in [(["phase=4"], "phase=4 is invalid"), (["nosuch=1"], "nosuch"),
                         (["demos.episodes=-3"], "demos.episodes=-3 is invalid"),
                         (["camera.height=4"], "camera.height"),
                         (["--config", "nope"], "unknown config 'nope'")]:
        r = _frx("collect-demos", *args, f"run_dir={tmp_path}")
        assert r.returncode == 2, (args, r.stderr)
        err = [line for line in r.stderr.splitlines() if line.startswith("frx: error")]
        assert len(err) == 1 and needle in err[0], r.stderr
        assert "Traceback" not in r.stderr


def test_collect_demos_smoke(tmp_path):
    r = _frx("collect-demos", "scale=smoke", f"run_dir={tmp_path}")
    assert r.returncode == 0, r.stderr
    out = tmp_path / "demos"
    m = json.loads((out / "metrics.json").read_text())
    assert m["episodes"] == 2 and 0.0 <= m["full"] <= 1.0
    with np.load(out / "demos.npz") as z:
        assert z["action"].shape == (560, 2, 7)
        assert np.isfinite(z["action"]).all()
        assert z["qpos"].shape[:2] == (560, 2)
    for bank in ("start_insert.npz", "start_rotate.npz"):
        assert (out / bank).exists()
    assert "scale_name: smoke" in (out / "config.yaml").read_text()
