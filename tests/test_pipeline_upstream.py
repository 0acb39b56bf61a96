"""Stages and crash safety on the session's shared smoke demos and bases (conftest
smoke_upstream): ablate-base, a real SIGKILL of train-base, train-residual stopped inside its
checkpoint writes, NaN physics and NaN losses. Independent of the chain in test_pipeline.py, so
the two files run on two pytest-xdist workers at once."""

import contextlib
import io
import json
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from smoke_run import frx as _frx
from smoke_run import leaves as _leaves
from smoke_run import upstream_copy as _upstream_copy

from frx import checkpoints
from frx.cli import run_cli


@pytest.fixture(scope="module")
def run_dir(smoke_upstream, tmp_path_factory):
    return _upstream_copy(smoke_upstream, tmp_path_factory.mktemp("smoke_side") / "run")


RESIDUAL_ARGS = ["train-residual", "--phase", "2", "reward=constant", "residual.iters=3",
                 "residual.checkpoint_every=1"]


# The smoke preset's train-base (12 steps in chunks of 2: the smoke run's compiled program), a
# checkpoint after every chunk.
BASE_ARGS = ["train-base", "base.checkpoint_every=1"]


def _chunks_done(ckpt):
    try:
        return int((checkpoints.load_meta(ckpt) or {}).get("chunks_done", 0))
    except OSError:  # caught between the checkpoint's two renames
        return 0


class _Crash(BaseException):
    """Stands in for a SIGKILL inside this process: no handler in frx catches a BaseException
    that is not KeyboardInterrupt, so the stage stops where it is, mid-way through a checkpoint."""


def _crash_on_rename(monkeypatch, n: int, after: bool):
    """The n-th rename of a checkpoint write (frx.checkpoints) raises _Crash, before or after it
    is done: every window of the write (the new one half made, the old one moved aside, both)."""
    calls = [0]
    base = type(Path())

    class CrashingPath(base):
        def rename(self, target):
            calls[0] += 1
            if calls[0] == n and not after:
                raise _Crash(n)
            out = base.rename(self, target)
            if calls[0] == n and after:
                raise _Crash(n)
            return out

    monkeypatch.setattr(checkpoints, "Path", CrashingPath)


def test_train_residual_interrupted_anywhere_then_resumed_is_bit_identical(run_dir, tmp_path, monkeypatch,
                                                                          residual_program):
    """train-residual stopped three times (in this process, reusing its compiled program), in
    each window of a checkpoint write, then resumed: every run resumes from the last complete
    checkpoint, and the end is bit for bit the uninterrupted run's checkpoint and parameters.
    The real SIGKILL is the train-base test above; both stages checkpoint through frx.checkpoints."""
    ref = _upstream_copy(run_dir, tmp_path / "ref")
    _frx(*RESIDUAL_ARGS, f"run_dir={ref}")
    run = _upstream_copy(run_dir, tmp_path / "stopped")
    out = run / "residual" / "constant" / "phase_2"
    # One checkpoint per iteration: the first is one rename (tmp -> ckpt), each later one two
    # (ckpt -> ckpt.old, tmp -> ckpt, then ckpt.old removed). (n, after) = stop at the n-th
    # rename of the run, after it or before it; `done` = the iterations the complete checkpoint
    # then holds.
    stops = [
        ((2, True), 1),   # the old checkpoint moved aside, the new one not yet in place
        ((1, False), 1),  # the new checkpoint written in full, not yet renamed
        ((3, True), 3),   # the new one in place, the old one not yet removed
    ]
    resumed_from = 0
    for (n, after), done in stops:
        printed = io.StringIO()
        with monkeypatch.context() as m, contextlib.redirect_stdout(printed):
            _crash_on_rename(m, n, after)
            with pytest.raises(_Crash):
                run_cli([*RESIDUAL_ARGS, f"run_dir={run}", "scale=smoke"])
        if resumed_from:
            assert f"resuming at iteration {resumed_from} of 4" in printed.getvalue(), printed.getvalue()
        assert len(checkpoints.load_meta(out / "ckpt")["rows"]) == done, ((n, after), done)
        assert not (out / "manifest.json").exists()
        resumed_from = done
    _frx(*RESIDUAL_ARGS, f"run_dir={run}")
    m = json.loads((out / "metrics.json").read_text())
    assert m["resumed_at_iteration"] == 3, m
    for name in ("ckpt", "params"):
        a, b = _leaves(ref / "residual" / "constant" / "phase_2" / name), _leaves(out / name)
        assert [k for k, _ in a] == [k for k, _ in b]
        for (k, x), (_, y) in zip(a, b, strict=True):
            assert np.asarray(x).tobytes() == np.asarray(y).tobytes(), (name, k)
    assert not (out / "ckpt.old").exists() and not (out / "ckpt.tmp").exists()


def test_nan_physics_during_ppo_is_reset_counted_and_never_reaches_the_parameters(run_dir, tmp_path,
                                                                                  residual_program):
    run = _upstream_copy(run_dir, tmp_path / "run")
    bank = run / "demos" / "start_insert.npz"
    with np.load(bank) as z:
        rows = {k: z[k] for k in z.files}
    rows["data.qvel"] = rows["data.qvel"].copy()
    rows["data.qvel"][::2] = np.nan  # every other start state of INSERT is numerically dead
    np.savez(bank, **rows)
    _frx(*RESIDUAL_ARGS[:4], f"run_dir={run}", "residual.iters=2")
    out = run / "residual" / "constant" / "phase_2"
    m = json.loads((out / "metrics.json").read_text())
    assert m["nan_resets"] > 0 and m["iterations"] == 2, m
    curve = (out / "curve.csv").read_text().splitlines()
    assert curve[0].endswith("nan_resets") and len(curve) == 1 + 3
    assert sum(int(r.split(",")[-1]) for r in curve[1:]) == m["nan_resets"]
    for k, x in _leaves(out / "params"):
        assert np.isfinite(np.asarray(x)).all(), k


def test_nan_loss_stops_training_and_keeps_the_last_good_checkpoint(run_dir, tmp_path, monkeypatch,
                                                                    residual_program):
    from frx.stages import train_residual

    run = _upstream_copy(run_dir, tmp_path / "run")
    real = train_residual._programs

    def poisoned(*args):
        env, update, tx = real(*args)
        calls = []

        def update_with_nan_obs(ts, opt, critic_only):  # the third update sees a NaN observation
            calls.append(1)
            if len(calls) == 3:
                ts = ts._replace(obs=jax.tree.map(
                    lambda x: x * np.nan if np.issubdtype(x.dtype, np.floating) else x, ts.obs))
            return update(ts, opt, critic_only)

        return env, update_with_nan_obs, tx

    monkeypatch.setattr(train_residual, "_programs", poisoned)
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        rc = run_cli([*RESIDUAL_ARGS, f"run_dir={run}", "scale=smoke"])
    line = err.getvalue().strip().splitlines()[-1]
    assert rc == 3 and "iteration 2 gave a non-finite loss or parameters" in line, err.getvalue()
    assert "the last good checkpoint (iteration 2) is intact" in line, line
    out = run / "residual" / "constant" / "phase_2"
    assert not (out / "params").exists() and not (out / "manifest.json").exists()
    assert len(checkpoints.load_meta(out / "ckpt")["rows"]) == 2
    for k, x in _leaves(out / "ckpt"):
        assert np.isfinite(np.asarray(x)).all() or not np.issubdtype(np.asarray(x).dtype, np.floating), k


def test_ablate_base_rows_come_from_training_starts(run_dir):
    # The trained base's rows alone (no variant to train): the recipe and its raw weights.
    _frx("ablate-base", f"run_dir={run_dir}", "ablate.variants=[]")
    a = json.loads((run_dir / "ablate_base" / "ablation.json").read_text())
    assert set(a["success"]) == {"recipe", "no_ema"} and a["phases"] == ["grasp", "insert", "rotate"]
    assert a["split"].startswith("training starts")
    for row in a["success"].values():
        assert all(0.0 <= row[g] <= 1.0 for g in a["phases"]) and len(row["final_loss"]) == 3
    assert "| no_ema | ema=0.0 |" in (run_dir / "ablate_base" / "ablation.md").read_text()


def test_sigkill_three_times_then_resume_is_bit_identical(run_dir, tmp_path):
    """A real SIGKILL, three times, of a stage whose checkpoints come fast (train-base: one every
    2 steps here, 6 chunks), anywhere inside a chunk or a checkpoint write; the resumed run ends
    with the uninterrupted run's four policies, EMA and raw weights, bit for bit."""
    ref = _upstream_copy(run_dir, tmp_path / "ref", ("demos",))
    _frx(*BASE_ARGS, f"run_dir={ref}")
    run = _upstream_copy(run_dir, tmp_path / "killed", ("demos",))
    ckpt = run / "base" / "ckpt"
    rng = random.Random()
    targets = sorted(rng.sample(range(1, 6), 3))  # checkpoints after chunks 1..5 of 6
    killed_at = []
    for target in targets:
        p = subprocess.Popen([sys.executable, "-m", "frx.cli", *BASE_ARGS, f"run_dir={run}",
                              "scale=smoke"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        while p.poll() is None and _chunks_done(ckpt) < target:
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, 0.3))  # anywhere inside the next chunk or checkpoint write
        p.send_signal(signal.SIGKILL)
        p.wait()
        killed_at.append((target, p.returncode, _chunks_done(ckpt)))
    assert any(rc == -signal.SIGKILL for _, rc, _ in killed_at), killed_at
    r = _frx(*BASE_ARGS, f"run_dir={run}")
    assert "resumed from" in r.stdout or any(done == 0 for *_, done in killed_at), (r.stdout, killed_at)
    for name in ("phase_1", "phase_2", "phase_3", "e2e"):
        for which in ("params", "params_raw"):
            a, b = _leaves(ref / "base" / name / which), _leaves(run / "base" / name / which)
            assert [k for k, _ in a] == [k for k, _ in b]
            for (k, x), (_, y) in zip(a, b, strict=True):
                assert np.asarray(x).tobytes() == np.asarray(y).tobytes(), (name, which, k, killed_at)
    assert not ckpt.exists()  # the policies are saved: nothing left to resume
