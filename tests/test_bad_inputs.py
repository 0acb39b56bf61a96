"""Every row of the README's troubleshooting table: the command, run on the setup the row names,
fails before doing any work with exactly the line the table shows, exit code 2, and leaves the
damaged artifacts as they were."""

import contextlib
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest

from frx import checkpoints, manifest
from frx.cli import run_cli

README = Path(__file__).resolve().parents[1] / "README.md"


def _unquote(cell: str) -> str:
    """The text of a markdown code span (`x` or `` x `` when x holds backticks)."""
    cell = cell[3:-3] if cell.startswith("`` ") and cell.endswith(" ``") else cell[1:-1]
    return cell.replace("\\|", "|")


def _rows() -> list[tuple[int, str, str, str]]:
    text = README.read_text().split("## Troubleshooting", 1)[1]
    rows = []
    for line in text.splitlines():
        if not re.match(r"^\| \d+ \|", line):
            continue
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]]
        rows.append((int(cells[0]), cells[1], _unquote(cells[2]), _unquote(cells[3])))
    return rows


def _base_checkpoint(run: Path) -> None:
    """A real (untrained) smoke-scale base checkpoint, as train-base writes it."""
    import jax
    import jax.numpy as jp

    from frx.policies.flow import FlowConfig
    from frx.stages.train_base import make_policy

    policy = make_policy(FlowConfig(horizon=20, hidden=32, depth=1, steps=2))
    img = jp.zeros((1, 16, 16, 3), jp.uint8)
    params = policy.init(jax.random.PRNGKey(0), {"third": img, "wrist": img, "proprio": jp.zeros((1, 8))})
    checkpoints.save(run / "base" / "phase_1" / "params", params)
    manifest.write(run / "base", "train-base", {}, [], None, 1.0)


def _demos(run: Path) -> None:
    (run / "demos").mkdir(parents=True)
    np.savez(run / "demos" / "start_grasp.npz", variant=np.zeros(1, np.int32))
    np.savez(run / "demos" / "demos.npz", action=np.zeros((1, 1, 7)))
    manifest.write(run / "demos", "collect-demos", {}, [], None, 1.0)


def _truncate_largest(d: Path) -> Path:
    f = max((p for p in d.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 5])
    return f


def _setup(setup: str, run: Path) -> list[Path]:
    """Make the run directory a row needs; returns the files that must stay untouched."""
    run.mkdir()
    if setup == "truncated base checkpoint":
        _demos(run)
        _base_checkpoint(run)
        return [_truncate_largest(run / "base" / "phase_1" / "params")]
    if setup == "corrupt demos manifest":
        _demos(run)
        (run / "demos" / manifest.NAME).write_text('{"stage": "collect-de')
        return [run / "demos" / manifest.NAME, run / "demos" / "demos.npz"]
    if setup == "unfinished collect-terminals":
        (run / "terminals" / "phase_1").mkdir(parents=True)
        np.savez(run / "terminals" / "phase_1" / "terminals.npz", variant=np.zeros(1, np.int32))
        return []
    if setup == "2->3 predictor in phase_1":
        _demos(run)
        _base_checkpoint(run)
        p = run / "predictor" / "phase_1"
        (p / "params").mkdir(parents=True)
        (p / "metrics.json").write_text(json.dumps({"boundary": "2->3"}))
        manifest.write(p, "fit-predictor", {}, [], None, 1.0)
        return [p / "metrics.json"]
    if setup == "run of another task":
        (run / manifest.RUN_MARKER).write_text(json.dumps({"task": "peg_insert", "scale": "smoke"}))
        return [run / manifest.RUN_MARKER]
    assert setup in ("", "empty run directory"), f"unknown setup {setup!r} in the README table"
    return []


ROWS = _rows()


def test_the_table_has_at_least_15_rows():
    assert len(ROWS) >= 15 and [r[0] for r in ROWS] == list(range(1, len(ROWS) + 1))


@pytest.mark.parametrize("row", ROWS, ids=[f"row{r[0]}" for r in ROWS])
def test_bad_input_gives_the_documented_line(row, tmp_path):
    n, setup, command, message = row
    run = tmp_path / "run"
    untouched = {f: f.read_bytes() for f in _setup(setup, run)} if setup else {}
    if not setup:
        run.mkdir()
    args = command.replace("RUN", str(run)).split()
    assert args[0] == "frx"
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = run_cli(args[1:] + ["scale=smoke"])
    assert rc == 2, (rc, err.getvalue())
    assert err.getvalue().strip() == message.replace("RUN", str(run)), err.getvalue()
    assert {f: f.read_bytes() for f in untouched} == untouched  # refused without touching them
