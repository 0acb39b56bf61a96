"""The CLI as a user runs it: config errors fail early with one line."""

import subprocess
import sys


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
