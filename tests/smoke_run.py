"""The smoke run the pipeline tests share: `frx` commands in this process, and the demos +
bases made once per test session (under pytest-xdist, once for all workers: the first to ask
builds them under a file lock, the other waits) so that the two pipeline files can run on two
workers at once. Compiled programs are shared between the stages of one process, which keeps
the suite inside its time budget."""

import contextlib
import fcntl
import io
import shutil
from pathlib import Path
from typing import NamedTuple

import jax
import orbax.checkpoint as ocp

from frx.cli import run_cli


class Result(NamedTuple):
    stdout: str
    stderr: str


def frx(*args) -> Result:
    """One `frx` command in this process at smoke scale (as `frx backward` runs its stages)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = run_cli([*args, "scale=smoke"])
    assert rc == 0, f"frx {' '.join(args)} failed ({rc}):\n{err.getvalue()[-3000:]}"
    return Result(out.getvalue(), err.getvalue())


UPSTREAM = ("demos", "base")


def _once(root: Path, name: str, make) -> Path:
    """root/name made by `make(path)` once per test session, whoever holds root/name.lock first;
    the other worker waits for it (a DONE mark says it is whole)."""
    root.mkdir(parents=True, exist_ok=True)
    out = root / name
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (out / "DONE").exists():
            shutil.rmtree(out, ignore_errors=True)
            make(out)
            (out / "DONE").write_text("made\n")
    return out


def build_upstream(root: Path) -> Path:
    """root/upstream: collect-demos then train-base, made once (whoever holds the lock first)."""
    def make(run):
        frx("collect-demos", f"run_dir={run}")
        frx("train-base", f"run_dir={run}")

    return _once(root, "upstream", make)


def upstream_copy(run_dir: Path, dest: Path, names=UPSTREAM) -> Path:
    """A run directory holding only the demos and bases (or `names`) of a smoke run."""
    dest.mkdir()
    for name in names:
        shutil.copytree(run_dir / name, dest / name)
    shutil.copy(run_dir / "frx_run.json", dest / "frx_run.json")
    return dest


def leaves(path):
    """Every array of an orbax checkpoint, read without a target structure."""
    ckpt = ocp.StandardCheckpointer()
    try:
        tree = ckpt.restore(path)
    finally:
        ckpt.close()
    return jax.tree_util.tree_flatten_with_path(tree)[0]
