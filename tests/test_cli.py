"""The CLI as a user runs it: config errors fail early with one line."""

import contextlib
import io
import subprocess
import sys

from frx.cli import run_cli

CASES = [(["phase=4"], "phase=4 is invalid"), (["nosuch=1"], "nosuch"),
         (["demos.episodes=-3"], "demos.episodes=-3 is invalid"), (["camera.height=4"], "camera.height"),
         (["--config", "nope"], "unknown config 'nope'")]


def _check(args, needle, rc, stderr):
    assert rc == 2, (args, stderr)
    err = [line for line in stderr.splitlines() if line.startswith("frx: error")]
    assert len(err) == 1 and needle in err[0], stderr
    assert "Traceback" not in stderr


def test_bad_values_fail_early_with_one_line(tmp_path):
    # The first as a user runs it (the `frx` process: exit code and stderr), the others through
    # the same entry in this process (a fresh interpreter costs seconds per case).
    (args, needle), rest = CASES[0], CASES[1:]
    r = subprocess.run([sys.executable, "-m", "frx.cli", "collect-demos", *args, f"run_dir={tmp_path}"],
                       capture_output=True, text=True)
    _check(args, needle, r.returncode, r.stderr)
    for args, needle in rest:
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            rc = run_cli(["collect-demos", *args, f"run_dir={tmp_path}"])
        _check(args, needle, rc, err.getvalue())
