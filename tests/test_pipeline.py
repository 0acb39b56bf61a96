"""The stages end to end at smoke scale, as `make reproduce SCALE=smoke` runs them (same code
paths, tiny counts): collect-demos -> train-base (the session's shared upstream, conftest) ->
train-residual (phases 1..3, reward=constant) -> backward (Algorithm 1 with foresight) ->
evaluate (all four methods) -> report -> status; train-residual stopped inside its checkpoint
writes and fed NaNs, in the residual program the chain compiled (the suite's one). The tests that
need only the demos and bases (ablate-base, the train-base SIGKILL) are in
test_pipeline_upstream.py, which runs on the other pytest-xdist worker meanwhile."""

import contextlib
import csv
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np
import pytest
from smoke_run import frx as _frx
from smoke_run import leaves as _leaves
from smoke_run import upstream_copy

from frx import checkpoints
from frx.cli import run_cli


@pytest.fixture(scope="module")
def run_dir(smoke_upstream, tmp_path_factory):
    return upstream_copy(smoke_upstream, tmp_path_factory.mktemp("smoke") / "run")


def test_collect_demos(run_dir):
    # collect-demos ran once for the session (conftest.smoke_upstream); these are its outputs.
    out = run_dir / "demos"
    m = json.loads((out / "metrics.json").read_text())
    # The expert solves episodes of every phase (3 of these 4 all the way: 4/4 grasp, 3/4 insert,
    # 3/3 rotate measured at smoke horizons; ~94% full over 64 episodes at full horizons).
    assert m["episodes"] == 4 and m["grasp"] >= 0.75 and m["full"] >= 0.5, m
    with np.load(out / "demos.npz") as z:
        assert z["action"].shape == (220, 4, 7) and np.isfinite(z["action"]).all()
        assert z["done"].shape == (220, 4)
    for bank in ("start_grasp.npz", "start_insert.npz", "start_rotate.npz"):
        with np.load(out / bank) as z:
            assert z["variant"].shape[0] >= 1  # the expert got through at least once
    assert "scale_name: smoke" in (out / "config.yaml").read_text()
    # Held-out expert episodes (disjoint reset keys) give evaluation its own oracle starts: no
    # evaluation start is a training start, and evaluate reads them.
    assert m["heldout"]["episodes"] == 2, m["heldout"]
    recorded = json.loads((out / "manifest.json").read_text())["metrics"]["heldout"]
    assert recorded["episodes"] == 2 and "2000003" in recorded["key_stream"]
    # Selection episodes from a third key stream give ablate-base starts that are neither.
    assert m["selection"]["episodes"] == 2 and "4000037" in m["selection"]["key_stream"]
    for name in ("grasp", "insert", "rotate"):
        qpos = {}
        for prefix in ("start", "eval", "select"):
            with np.load(out / f"{prefix}_{name}.npz") as z:
                qpos[prefix] = z["data.qpos"]
        if name == "grasp":
            assert len(qpos["eval"]) == 2 and len(qpos["select"]) == 2
        for a, b in (("eval", "start"), ("select", "start"), ("select", "eval")):
            if len(qpos[a]) and len(qpos[b]):
                gap = np.abs(qpos[a][:, None, :] - qpos[b][None, :, :]).max(-1)
                assert gap.min() > 1e-4, (name, a, b, gap.min())
    from frx.stages.evaluate import eval_bank_prefix

    assert eval_bank_prefix(run_dir) == "eval"


def test_train_base(run_dir):
    # train-base ran once for the session (conftest.smoke_upstream), on the demos above.
    for name in ("phase_1", "phase_2", "phase_3", "e2e"):
        m = json.loads((run_dir / "base" / name / "metrics.json").read_text())
        assert m["samples"] > 0 and np.isfinite(m["final_loss"])
        assert (run_dir / "base" / name / "params").is_dir()
        assert (run_dir / "base" / name / "params_raw").is_dir()  # the no-EMA weights
        assert m["recipe"]["ema"] > 0 and m["group_size"] == 4  # the four trained as one group
    top = json.loads((run_dir / "base" / "metrics.json").read_text())
    assert top["frames"] > 0 and set(top["policies"]) == {"phase_1", "phase_2", "phase_3", "e2e"}


def test_train_residual(run_dir, tmp_path):
    # All three phases in one program, as `frx reproduce` trains them: the smoke preset's
    # program_groups=3 program, which every residual run of the suite shares (conftest).
    _frx("train-residual", "--phase", "1,2,3", "reward=constant", f"run_dir={run_dir}")
    for phase in (1, 2, 3):
        out = run_dir / "residual" / "constant" / f"phase_{phase}"
        rows = (out / "curve.csv").read_text().splitlines()
        assert rows[0].startswith("iteration,stage") and len(rows) == 1 + 2  # warm-up + joint
        assert (out / "params").is_dir() and (out / "manifest.json").exists()
        m = json.loads((out / "metrics.json").read_text())
        assert m["trained_with_phases"] == [1, 2, 3]
        # A fresh process traces and lowers its programs before the first iteration ends
        # (frx.program_time), and the stage's manifest keeps the whole stage's share.
        first = m["first_iteration"]
        assert 0 < first["trace_s"] <= first["making_s"] <= first["wall_s"], first
        assert first["lower_s"] > 0 and first["cache_hits"] + first["cache_misses"] > 0, first
        whole = json.loads((out / "manifest.json").read_text())["metrics"]["program_time"]
        assert first["making_s"] <= whole["making_s"] <= whole["wall_s"], whole
        # Under the constant reward an episode's return is its success: the two columns agree.
        for r in csv.DictReader((out / "curve.csv").open()):
            assert float(r["success_rate"]) == pytest.approx(float(r["mean_return"]), abs=1e-6), r
    first = {k: _params(run_dir, k) for k in (1, 2, 3)}
    # --force trains again from iteration 0 (not a resume of the finished ckpts), in the same
    # compiled program, here with the phases in another order (a phase trained alone, as
    # backward trains them, is padded into it).
    before = {k: (run_dir / "residual" / "constant" / f"phase_{k}" / "ckpt").stat().st_mtime_ns
              for k in (1, 2, 3)}
    _frx("train-residual", "--phase", "3,1,2", "reward=constant", f"run_dir={run_dir}", "--force")
    for phase in (1, 2, 3):
        out = run_dir / "residual" / "constant" / f"phase_{phase}"
        m = json.loads((out / "metrics.json").read_text())
        assert m["resumed_at_iteration"] is None and m["trained_with_phases"] == [3, 1, 2]
        assert len((out / "curve.csv").read_text().splitlines()) == 1 + 2
        assert (out / "ckpt").stat().st_mtime_ns != before[phase]
    # Each phase's residual is its own, wherever it sat in the group: the same params from
    # either order and (phase 2) trained alone, and far from the other phases' (every
    # misrouting of contexts or results between the groups moves one phase onto another's).
    lone = upstream_copy(run_dir, tmp_path / "lone")
    _frx("train-residual", "--phase", "2", "reward=constant", f"run_dir={lone}")
    again = {k: _params(run_dir, k) for k in (1, 2, 3)}
    for k in (1, 2, 3):
        assert _gap(first[k], again[k]) < 1e-5, k
        for j in {1, 2, 3} - {k}:
            assert _gap(first[k], first[j]) > 1e-4, (k, j)
    assert _gap(first[2], _params(lone, 2)) < 1e-5


def _params(run_dir: Path, phase: int) -> list[np.ndarray]:
    out = run_dir / "residual" / "constant" / f"phase_{phase}"
    return [np.asarray(x) for _, x in _leaves(out / "params")]


def _gap(a: list[np.ndarray], b: list[np.ndarray]) -> float:
    return max(float(np.abs(x - y).max()) for x, y in zip(a, b, strict=True))


def _prebuilt_then_run(args: list[str]) -> tuple[str, float]:
    """`args`' --compile-only in a frx.prebuild worker of this process, then the stage itself
    in this thread (as reproduce's main lane runs them): (what they printed, the build's s)."""
    from frx.prebuild import Prebuilder

    pre = Prebuilder(lambda j: run_cli([*args, "--compile-only"]), lambda j: True, quiet_s=0.0)
    try:
        pre.offer(0)
        with contextlib.redirect_stdout(io.StringIO()) as said:
            t = time.time()
            while not pre.built:
                assert time.time() - t < 600
                time.sleep(0.1)
            pre.claim(0)
            assert run_cli(args) == 0
    finally:
        pre.close()
    return said.getvalue(), pre.built[0][1]


def test_a_training_prebuilt_in_this_process_makes_no_programs_in_its_first_iteration(run_dir, tmp_path):
    """frx.prebuild: a training's --compile-only run in a worker thread of this process (as
    `frx reproduce --overlap`'s main lane does while the stage before it runs) leaves its
    programs in memory: the stage's first iteration then traces and lowers next to nothing,
    where the build itself (from jax.clear_caches: a fresh process's state; the persistent
    cache still holds every compiled program) made them all (session 43, this CPU: 28.6 s from
    the stage's start to its first iteration's end without the build, 2.7 s after it)."""
    copy = upstream_copy(run_dir, tmp_path / "pre")
    out = copy / "residual" / "constant" / "phase_3"
    args = ["train-residual", "--phase", "3", "reward=constant", "scale=smoke", f"run_dir={copy}"]
    jax.clear_caches()
    said, built_s = _prebuilt_then_run(args)
    assert "built in this process" in said
    first = json.loads((out / "metrics.json").read_text())["first_iteration"]
    assert built_s > 3.0  # the rollout alone traces for seconds
    assert first["trace_s"] < 0.1 * built_s and first["making_s"] < 0.15 * built_s, (first, built_s)
    assert first["wall_s"] < 0.4 * built_s, (first, built_s)


def test_grouped_residual_env_gives_each_phase_its_own_starts_base_and_keys(run_dir):
    """In the grouped env a group's envs follow from its own context (bank, phase, base) and
    key alone, not from where it sits in the group: the same three runs in two orders give the
    same per-run states, observations, losses and parameters through reset and one PPO
    iteration (3 env steps; compared across orders, since MJX's rounding depends on the batch
    size and the untrained smoke bases make contacts chaotic). It runs the programs
    test_train_residual compiled (the stage's own `_programs`, laid out by its `place`): a
    grouped env compiled apart from them is two more MJX programs of minutes each on a CPU.
    The grouped PPO itself is checked exactly in test_ppo."""
    from frx import build
    from frx import config as frx_config
    from frx.rl import ppo
    from frx.sim import state_io
    from frx.stages import fit_predictor
    from frx.stages import train_residual as tr

    cfg = frx_config.load("wrench", ["scale=smoke", f"run_dir={run_dir}"])
    task, flow, pcfg = build.make_task(cfg), build.flow_config(cfg), build.ppo_config(cfg)
    net_p, bank_size = build.predictor(cfg), int(cfg.residual.bank_size)
    like = fit_predictor.params_like(net_p, int(cfg.camera.height), int(cfg.camera.width))
    zeros = jax.tree.map(lambda x: jp.zeros(x.shape, x.dtype), like)
    runs = [tr.PhaseRun(k, run_dir / "base" / f"phase_{k + 1}",
                        state_io.load(run_dir / "demos" / f"start_{name}.npz"), run_dir / "unused", zeros)
            for k, name in enumerate(("grasp", "insert", "rotate"))]
    shaping = fit_predictor.shaping(net_p)
    policy, _ = tr.group_context(task, runs[:1], flow, bank_size, 0, shaping)
    net = tr.residual_net(**build.net_sizes(cfg))
    env, update, tx = tr._programs(task, policy, net, pcfg, float(cfg.residual.alpha), shaping, 3, None,
                                   float(cfg.compact_share))

    def roll(order):
        _, ctx = tr.group_context(task, [runs[i] for i in order], flow, bank_size, 0, shaping)
        keys = jp.stack([jax.random.PRNGKey(11 + i) for i in order])  # one per run, moved with it
        ts = ppo.init(keys, env, net, pcfg, ctx, groups=3)
        ts, opt = tr.place(ts, jax.vmap(tx.init)(ts.params), pcfg.num_envs)
        seen = [(np.asarray(ts.env_state.task.data.qpos), {k: np.asarray(v) for k, v in ts.obs.items()})]
        phase = np.asarray(ts.env_state.task.phase)
        ts, _, m = update(ts, opt, False)
        seen.append((np.asarray(ts.env_state.task.data.qpos), {k: np.asarray(v) for k, v in ts.obs.items()}))
        return phase, seen, jax.tree.map(np.asarray, ts.params), {k: np.asarray(v) for k, v in m.items()}

    phase_a, a, params_a, m_a = roll([0, 1, 2])
    phase_b, b, params_b, m_b = roll([2, 0, 1])
    assert phase_a[:, 0].tolist() == [0, 1, 2] and phase_b[:, 0].tolist() == [2, 0, 1]
    moved = ((0, 1), (1, 2), (2, 0))  # run i sits at position i in a, pos_b in b
    for (qa, oa), (qb, ob) in zip(a, b, strict=True):
        for run, pos_b in moved:
            np.testing.assert_allclose(qa[run], qb[pos_b], atol=1e-6)
            for k in oa:
                np.testing.assert_allclose(oa[k][run], ob[k][pos_b], atol=1e-5, err_msg=k)
    for run, pos_b in moved:
        for k in m_a:
            np.testing.assert_allclose(m_a[k][run], m_b[k][pos_b], rtol=1e-5, atol=1e-6, err_msg=k)
        for x, y in zip(jax.tree.leaves(params_a), jax.tree.leaves(params_b), strict=True):
            np.testing.assert_allclose(x[run], y[pos_b], atol=1e-5)
    # ...and the runs really differ: three phases' starts, not one copied, and each trained.
    assert np.abs(a[0][0][0] - a[0][0][2]).max() > 1e-3
    assert np.abs(a[1][0][0] - a[0][0][0]).max() > 0  # the iteration stepped the envs


# ---- train-residual stopped and poisoned (issue 6), in the program test_train_residual compiled ----

RESIDUAL_ARGS = ["train-residual", "--phase", "2", "reward=constant", "residual.iters=3",
                 "residual.checkpoint_every=1"]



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


def test_train_residual_interrupted_anywhere_then_resumed_is_bit_identical(run_dir, tmp_path, monkeypatch):
    """train-residual stopped three times (in this process, reusing its compiled program), in
    each window of a checkpoint write, then resumed: every run resumes from the last complete
    checkpoint, and the end is bit for bit the uninterrupted run's checkpoint and parameters.
    The real SIGKILL is train-base's (test_pipeline_upstream.py); both stages checkpoint through
    frx.checkpoints."""
    ref = upstream_copy(run_dir, tmp_path / "ref")
    _frx(*RESIDUAL_ARGS, f"run_dir={ref}")
    run = upstream_copy(run_dir, tmp_path / "stopped")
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


def test_sigterm_stops_train_residual_after_the_iteration_with_its_checkpoint_saved(run_dir, tmp_path,
                                                                                  monkeypatch):
    """A SIGTERM (tools/gpu_session.sh's time limit) while iteration 2 of 4 runs, with no
    periodic checkpoint due: the stage finishes that iteration, saves its checkpoint, exits 143
    and writes no params; the same command resumes at iteration 2 and ends bit for bit as the
    uninterrupted run. Before, the signal killed it and lost every iteration since the last
    periodic checkpoint (up to 10 at paper scale, ~50 s of an H200)."""
    from frx.stages import train_residual

    args = [*RESIDUAL_ARGS[:5], "residual.checkpoint_every=100"]
    ref = upstream_copy(run_dir, tmp_path / "ref")
    _frx(*args, f"run_dir={ref}")
    run = upstream_copy(run_dir, tmp_path / "stopped")
    out = run / "residual" / "constant" / "phase_2"
    real = train_residual._programs

    def signalled(*a):
        env, update, tx = real(*a)
        calls = []

        def update_signalled(ts, opt, critic_only):
            calls.append(1)
            if len(calls) == 2:  # delivered now, honoured once this update has returned
                os.kill(os.getpid(), signal.SIGTERM)
            return update(ts, opt, critic_only)

        return env, update_signalled, tx

    before = signal.getsignal(signal.SIGTERM)
    err = io.StringIO()
    with monkeypatch.context() as m, contextlib.redirect_stdout(io.StringIO()), \
            contextlib.redirect_stderr(err):
        m.setattr(train_residual, "_programs", signalled)
        rc = run_cli([*args, f"run_dir={run}", "scale=smoke"])
    assert rc == 143, err.getvalue()
    assert "stopped by SIGTERM after iteration 2 of 4" in err.getvalue(), err.getvalue()
    assert signal.getsignal(signal.SIGTERM) == before
    meta = checkpoints.load_meta(out / "ckpt")
    assert len(meta["rows"]) == 2 and meta["format"] == train_residual.CKPT_FORMAT
    assert not (out / "params").exists() and not (out / "manifest.json").exists()
    _frx(*args, f"run_dir={run}")
    assert json.loads((out / "metrics.json").read_text())["resumed_at_iteration"] == 2
    for name in ("ckpt", "params"):
        a, b = _leaves(ref / "residual" / "constant" / "phase_2" / name), _leaves(out / name)
        assert [k for k, _ in a] == [k for k, _ in b]
        for (k, x), (_, y) in zip(a, b, strict=True):
            assert np.asarray(x).tobytes() == np.asarray(y).tobytes(), (name, k)


def test_runs_resumed_at_different_iterations_train_on_in_one_program(run_dir, tmp_path, monkeypatch):
    """A call cut while the grouped runs saved their checkpoints leaves them at different
    iterations (session 39: phase 3's save killed, phases 1-2 at iteration 10). They resume in
    the one three-group program, each from its own iteration with its own warm-up flag (not one
    program per iteration count: a recompile of minutes each on the GPU), and each ends bit for
    bit as its uninterrupted run."""
    from frx.stages import train_residual

    grouped = ["train-residual", "--phase", "1,2,3", "reward=constant", "residual.checkpoint_every=1"]
    ref = upstream_copy(run_dir, tmp_path / "ref")
    _frx(*grouped, "residual.iters=3", f"run_dir={ref}")
    run = upstream_copy(run_dir, tmp_path / "cut")
    _frx(*grouped, "residual.iters=1", f"run_dir={run}")  # every run at iteration 2 of 4
    out = run / "residual" / "constant"
    shutil.rmtree(out / "phase_3")  # its checkpoint lost: phase 3 starts again at 0
    real = train_residual._programs
    flags = []

    def spied(*a):
        env, update, tx = real(*a)

        def update_spied(ts, opt, critic_only):
            flags.append(np.asarray(critic_only).tolist())
            return update(ts, opt, critic_only)

        return env, update_spied, tx

    with monkeypatch.context() as m, contextlib.redirect_stdout(io.StringIO()) as log:
        m.setattr(train_residual, "_programs", spied)
        assert run_cli([*grouped, "residual.iters=3", f"run_dir={run}", "scale=smoke"]) == 0
    assert "resuming at iteration 2 (phase 1), 2 (phase 2), 0 (phase 3) of 4" in log.getvalue()
    # One program throughout: phase 3 in its warm-up while 1-2 learn, then phase 3 learning
    # alone (1-2 finished, idling critic-only in the program, their results dropped).
    assert flags == [[False, False, True], [False, False, False], [True, True, False],
                     [True, True, False]], flags
    for k in (1, 2, 3):
        m = json.loads((out / f"phase_{k}" / "metrics.json").read_text())
        assert m["resumed_at_iteration"] == (2 if k < 3 else None) and m["iterations"] == 3
        assert len(list(csv.reader((out / f"phase_{k}" / "curve.csv").open()))) == 1 + 4
        for name in ("ckpt", "params"):
            a = _leaves(ref / "residual" / "constant" / f"phase_{k}" / name)
            b = _leaves(out / f"phase_{k}" / name)
            assert [key for key, _ in a] == [key for key, _ in b]
            for (key, x), (_, y) in zip(a, b, strict=True):
                assert np.asarray(x).tobytes() == np.asarray(y).tobytes(), (k, name, key)


def test_nan_physics_during_ppo_is_reset_counted_and_never_reaches_the_parameters(run_dir, tmp_path):
    run = upstream_copy(run_dir, tmp_path / "run")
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
    assert curve[0].endswith("nan_resets,mean_return") and len(curve) == 1 + 3
    assert sum(int(r.split(",")[7]) for r in curve[1:]) == m["nan_resets"]
    for k, x in _leaves(out / "params"):
        assert np.isfinite(np.asarray(x)).all(), k


def test_nan_loss_stops_training_and_keeps_the_last_good_checkpoint(run_dir, tmp_path, monkeypatch):
    from frx.stages import train_residual

    run = upstream_copy(run_dir, tmp_path / "run")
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


def test_backward(run_dir):
    r = _frx("backward", f"run_dir={run_dir}")
    for k in (1, 2):
        q = json.loads((run_dir / "predictor" / f"phase_{k}" / "metrics.json").read_text())["test"]
        assert 0.0 <= q["accuracy"] <= 1.0 and 0.0 <= q["brier"] <= 1.0 and q["n_test"] >= 1
        assert (run_dir / "predictor" / f"phase_{k}" / "reliability.png").stat().st_size > 0
        labels = json.loads((run_dir / "labels" / f"phase_{k}" / "metrics.json").read_text())
        assert labels["k_rep"] == 2
        rows = (run_dir / "residual" / "foresight" / f"phase_{k}" / "curve.csv").read_text().splitlines()
        assert len(rows) == 1 + 2 and (run_dir / "residual" / "foresight" / f"phase_{k}" / "params").is_dir()
        # Under foresight the return is success x p_phi (p < 1): the success rate is counted apart.
        curve = list(csv.DictReader(rows))
        assert all(float(r["success_rate"]) >= float(r["mean_return"]) - 1e-6 for r in curve), curve
        if any(float(r["success_rate"]) > 0 for r in curve):
            assert any(float(r["success_rate"]) > float(r["mean_return"]) + 1e-6 for r in curve), curve
    # The upstream stages were done by the tests above: backward found them up to date.
    assert r.stdout.count("skipped") >= 3, r.stdout
    # Re-running after completion does no work: every one of its 11 stages skips itself.
    stamps = {p: p.stat().st_mtime_ns for p in run_dir.rglob("manifest.json")}
    again = _frx("backward", f"run_dir={run_dir}")
    assert again.stdout.count("up to date") == 11, again.stdout
    assert {p: p.stat().st_mtime_ns for p in run_dir.rglob("manifest.json")} == stamps
    # tools/predictor_quality.py scores both predictors again from the run's own split and
    # params: what fit-predictor recorded, on the same machine.
    tool = Path(__file__).resolve().parents[1] / "tools" / "predictor_quality.py"
    rescore = subprocess.run([sys.executable, str(tool), str(run_dir),
                              "scale=smoke"], capture_output=True, text=True, timeout=600)
    lines = [x for x in rescore.stdout.splitlines() if x.startswith("boundary")]
    assert len(lines) == 2 and all("recorded accuracy/Brier/ECE reproduced" in x for x in lines), \
        rescore.stdout + rescore.stderr


def _unused_dir(tmp_path: Path) -> Path:
    """An empty run dir at a path no earlier test session had: --compile-only's stamp (in the
    persistent compilation cache, which outlives /tmp) is keyed by the run dir's path, and
    pytest's tmp paths start again from pytest-0 once /tmp is cleared."""
    import uuid

    return tmp_path / f"empty-{uuid.uuid4().hex[:12]}"


def test_compile_only_lowers_the_programs_the_stage_then_runs(run_dir, tmp_path, monkeypatch):
    """`train-residual --compile-only` (what `frx reproduce --overlap` runs beside collect-demos
    and train-base, before any bank, base or predictor exists) builds the very programs the
    stage itself trains with: the same lowered modules, so the same persistent-cache entries.
    From an empty run directory, writing nothing there. With each phase on its own contact
    model, as paper scale trains (one program per phase: a stand-in of the wrong phase would
    show; the smoke preset's full model shares one); the modules are compared as lowered,
    before compiling."""
    from frx.rl import ppo

    class Captured(Exception):
        pass

    seen: dict[str, list[str]] = {}
    now = {}

    def spy(self, ts, opt, critic_only):
        collect = self.collect.lower(ts, critic_only)
        rolled = jax.tree.map(lambda o: jax.ShapeDtypeStruct(o.shape, o.dtype), collect.out_info)
        improve = self.improve.lower(ts, opt, rolled, critic_only)
        seen[now["who"]] = [collect.as_text(), improve.as_text()]
        if now["who"] == "stage":  # the op names frx.profiling charges device time to
            seen["scopes"] = [collect.as_text(debug_info=True), improve.as_text(debug_info=True)]
        raise Captured

    monkeypatch.setattr(ppo.SplitUpdate, "__call__", spy)
    empty_dir = _unused_dir(tmp_path)  # not even the start banks
    empty_dir.mkdir()
    before = sorted(p.relative_to(empty_dir) for p in empty_dir.rglob("*"))
    # The stage itself: the trained base and the boundary-2 predictor test_backward made.
    stage_dir = tmp_path / "stage"
    shutil.copytree(run_dir, stage_dir)
    for now["who"], extra, d in (("compile-only", ["--compile-only"], empty_dir),
                                 ("stage", ["--force"], stage_dir)):
        with pytest.raises(Captured), contextlib.redirect_stdout(io.StringIO()):
            run_cli(["train-residual", "--phase", "2", "reward=foresight", *extra, "scale=smoke",
                     "contacts=phase", f"run_dir={d}"])
    assert sorted(p.relative_to(empty_dir) for p in empty_dir.rglob("*")) == before
    assert len(seen) == 3 and len(seen["stage"][0]) > 10_000
    rollout, learning = seen.pop("scopes")
    for scope in ("env_step", "physics", "render", "base_policy", "wrist_features", "restart",
                  "reward", "residual_policy", "gae"):
        assert re.search(rf'[/"(]{scope}[/)"]', rollout), scope  # "env_step/physics/..." in a loop body
    assert re.search(r'[/"(]learn[/)"]', learning)
    assert seen["compile-only"][0] == seen["stage"][0]  # the rollout program
    assert seen["compile-only"][1] == seen["stage"][1]  # the learning program
    # An output already up to date: nothing to compile.
    r = _frx("train-residual", "--phase", "2", "reward=foresight", "--compile-only", f"run_dir={run_dir}")
    assert "every output is up to date; nothing to compile" in r.stdout
    # Once compiled into this compilation cache, a second --compile-only (the next call of a
    # reproduce cut into 10-minute calls) has nothing to do; the stamp is keyed by the run dir.
    monkeypatch.undo()  # the real SplitUpdate again
    plain = ["train-residual", "--phase", "2", "reward=foresight", "--compile-only", f"run_dir={empty_dir}"]
    assert "its programs compiled and run once" in _frx(*plain).stdout
    assert "already compiled into this machine's compilation cache" in _frx(*plain).stdout


def test_bench_times_the_iteration_train_residual_runs(tmp_path, monkeypatch):
    """`frx bench bench.rollouts=[c1]` (and bench.profile) time the very rollout program
    `train-residual --phase 1 reward=constant` trains with (here as its --compile-only lowers it:
    the test above shows that is the stage's), so an XLA flag variant is judged on the critical
    path's program. Lowered only, not compiled."""
    from frx import bench, build, config
    from frx.rl import ppo

    class Captured(Exception):
        pass

    seen: dict[str, list[str]] = {}

    def spy(self, ts, opt, critic_only):
        collect = self.collect.lower(ts, critic_only)
        rolled = jax.tree.map(lambda o: jax.ShapeDtypeStruct(o.shape, o.dtype), collect.out_info)
        seen["stage"] = [collect.as_text(), self.improve.lower(ts, opt, rolled, critic_only).as_text()]
        raise Captured

    monkeypatch.setattr(ppo.SplitUpdate, "__call__", spy)
    empty_dir = _unused_dir(tmp_path)
    empty_dir.mkdir()
    with pytest.raises(Captured), contextlib.redirect_stdout(io.StringIO()):
        run_cli(["train-residual", "--phase", "1", "reward=constant", "--compile-only", "scale=smoke",
                 f"run_dir={empty_dir}"])

    def lowered_only(self, *a, **k):  # the bench's first compile is its rollout program
        seen.setdefault("bench", []).append(self.as_text())
        raise Captured

    monkeypatch.setattr(jax.stages.Lowered, "compile", lowered_only)
    cfg = config.load("wrench", ["scale=smoke", f"run_dir={empty_dir}"])
    with pytest.raises(Captured):
        bench.time_residual(cfg, build.make_task(cfg), "c1")
    assert len(seen["stage"][0]) > 10_000
    assert seen["bench"][0] == seen["stage"][0]


@pytest.mark.parametrize("stream", [True, False])
def test_label_compile_only_lowers_the_program_the_stage_then_runs(run_dir, tmp_path, monkeypatch, stream):
    """`label-rollouts --compile-only` (beside collect-demos in `frx reproduce --overlap`), from an
    empty run directory, lowers the very rollout program the stage then runs on boundary 2's
    terminal states with the trained bases and phase 3's residual: the stream of every state's
    K_rep episodes (foresight.label_stream) or evaluate's batch program."""
    from frx.stages import evaluate as ev

    class Captured(Exception):
        pass

    seen, now = {}, {}
    name = "make_stream" if stream else "make_rollout"
    real = getattr(ev, name)

    class Spy:
        def __init__(self, program):
            self.program = program

        def lower(self, *args):
            seen[now["who"]] = self.program.lower(*args).as_text()
            raise Captured

        __call__ = lower

    monkeypatch.setattr(ev, name, lambda *a, **k: Spy(real(*a, **k)))
    from frx.stages import label_rollouts

    real_starts = label_rollouts._starts

    class StartsSpy:  # the starts program too, recorded and then run (the stage needs its output)
        def __init__(self, program):
            self.program = program

        def lower(self, *args):
            seen["starts " + now["who"]] = (low := self.program.lower(*args)).as_text()
            return low

        def __call__(self, *args):
            seen["starts " + now["who"]] = self.program.lower(*args).as_text()
            return self.program(*args)

    monkeypatch.setattr(label_rollouts, "_starts", lambda task: StartsSpy(real_starts(task)))
    empty_dir = _unused_dir(tmp_path)
    empty_dir.mkdir()
    stage_dir = tmp_path / "stage"
    shutil.copytree(run_dir, stage_dir)
    over = [f"foresight.label_stream={str(stream).lower()}", "scale=smoke"]
    for now["who"], extra, d in (("compile-only", ["--compile-only"], empty_dir),
                                 ("stage", ["--force"], stage_dir)):
        with pytest.raises(Captured), contextlib.redirect_stdout(io.StringIO()):
            run_cli(["label-rollouts", "--phase", "2", *extra, *over, f"run_dir={d}"])
    assert list(empty_dir.rglob("*")) == []
    assert len(seen["stage"]) > 10_000 and seen["compile-only"] == seen["stage"]
    assert seen["starts compile-only"] == seen["starts stage"]


def test_fit_compile_only_lowers_the_programs_the_stage_then_runs(run_dir, tmp_path, monkeypatch):
    """`fit-predictor --compile-only` (beside collect-demos in `frx reproduce --overlap`), from an
    empty run directory, lowers the training epoch, the validation NLL and the scoring programs
    the stage then runs on boundary 2's terminal images and labels: the same modules, so the
    stage reads them back from the persistent cache. The images are an argument of the programs
    (closed over, they were constants of the module: another run's images, another program)."""
    from frx.foresight import predictor

    seen: dict[str, dict[str, str]] = {}
    now = {}

    class Jax:  # jax, but every jitted function's module recorded when it is first called
        def __getattr__(self, name):
            return getattr(jax, name)

        def jit(self, fn):
            compiled = jax.jit(fn)

            def call(*args):
                seen.setdefault(now["who"], {}).setdefault(
                    getattr(fn, "__name__", "?"), compiled.lower(*args).as_text())
                return compiled(*args)
            return call

    monkeypatch.setattr(predictor, "jax", Jax())
    empty_dir = _unused_dir(tmp_path)
    empty_dir.mkdir()
    stage_dir = tmp_path / "stage"
    shutil.copytree(run_dir, stage_dir)
    for now["who"], extra, d in (("compile-only", ["--compile-only"], empty_dir),
                                 ("stage", ["--force"], stage_dir)):
        with contextlib.redirect_stdout(io.StringIO()):
            assert run_cli(["fit-predictor", "--phase", "2", *extra, "scale=smoke", f"run_dir={d}"]) == 0
    assert list(empty_dir.rglob("*")) == []
    assert set(seen["stage"]) == {"epoch", "nll", "<lambda>"}, seen["stage"].keys()
    # Equal although the stand-ins are zeros: no image is a constant of a module.
    assert seen["compile-only"] == seen["stage"]


def test_a_labelling_prebuilt_in_this_process_finds_its_programs_kept(run_dir, tmp_path):
    """frx.prebuild + frx.aot: `label-rollouts --compile-only` compiles its programs ahead of
    time, which fills none of JAX's dispatch caches; run in a worker thread of this process it
    keeps the executables with the rollout functions (frx.aot), so the stage after it traces
    and lowers next to nothing (without the kept executables it would trace its rollout again:
    session 43, this CPU: 12.6 s of tracing against 1.1), and labels as before."""
    from frx.stages import evaluate as ev
    from frx.stages import label_rollouts

    copy = tmp_path / "labels"
    shutil.copytree(run_dir, copy)
    out = copy / "labels" / "phase_2"
    before = np.load(out / "labels.npz")["kappa"]
    args = ["label-rollouts", "--phase", "2", "scale=smoke", f"run_dir={copy}"]
    jax.clear_caches()  # this process as a fresh one finds it (the persistent cache aside)
    for f in (ev.make_stream, ev.make_rollout, label_rollouts._starts):
        f.cache_clear()
    shutil.rmtree(out)
    _, built_s = _prebuilt_then_run(args)
    made = json.loads((out / "manifest.json").read_text())["metrics"]["program_time"]
    assert np.array_equal(np.load(out / "labels.npz")["kappa"], before)  # the same labels
    assert built_s > 3.0
    assert made["trace_s"] < 0.15 * built_s and made["making_s"] < 0.25 * built_s, (made, built_s)


def test_evaluate(run_dir, tmp_path):
    """Run as `frx reproduce --overlap`'s main lane runs its last evaluation: its
    --compile-only first, in a frx.prebuild worker of this process (from jax.clear_caches: a
    fresh process's state), which keeps the rollout stream's executable (frx.aot) and runs the
    starts' and Table III's programs once, so the stage itself makes next to no program."""
    from frx.stages import evaluate as ev

    jax.clear_caches()
    for f in (ev.make_stream, ev.make_rollout, ev.renderer, ev.scorer):
        f.cache_clear()
    said, built_s = _prebuilt_then_run(["evaluate", "scale=smoke", f"run_dir={run_dir}"])
    made = json.loads((run_dir / "eval" / "manifest.json").read_text())["metrics"]["program_time"]
    assert "built in this process" in said and built_s > 3.0
    assert made["trace_s"] < 0.15 * built_s and made["making_s"] < 0.25 * built_s, (made, built_s)
    m = json.loads((run_dir / "eval" / "metrics.json").read_text())
    assert set(m["success"]) == {"base_e2e", "base_chained", "residual", "foresight"}
    assert set(m["success"]["base_chained"]) == {"grasp", "insert", "rotate", "grasp_insert",
                                                  "insert_rotate", "full"}
    for method in m["success"].values():
        for mean, std, per_seed in method.values():
            assert 0.0 <= mean <= 1.0 and std >= 0.0 and len(per_seed) == 1
    # Table III: the predictors scored the terminal states of every chained method.
    assert set(m["terminal_score"]) == {"base_chained", "residual", "foresight"}
    assert "| foresight |" in said and "Table III" in said
    # Each (method, granularity) result was kept as it landed; a re-run measures nothing again.
    kept = json.loads((run_dir / "eval" / "partial.json").read_text())
    spent = kept.pop("_elapsed_s")  # what the invocations so far took: a cut call's time is kept
    assert sum(len(v["results"]) for v in kept.values()) == 1 + 3 * 6
    assert 0 < spent <= m["wall_time_total_s"]
    _frx("evaluate", f"run_dir={run_dir}")
    assert json.loads((run_dir / "eval" / "metrics.json").read_text())["success"] == m["success"]
    # Success rates do not depend on the predictors: with one predictor gone (as before backward
    # made them), evaluate rolls nothing out again and only re-scores the kept terminal states.
    assert len(list((run_dir / "eval" / "terminals").glob("*.npz"))) == 3 * 2
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    shutil.rmtree(copy / "predictor" / "phase_2")
    before = (copy / "eval" / "partial.json").read_bytes()
    _frx("evaluate", f"run_dir={copy}")
    again = json.loads((copy / "eval" / "metrics.json").read_text())
    assert (copy / "eval" / "partial.json").read_bytes() == before
    assert again["success"] == m["success"]
    assert again["wall_time_total_s"] > spent  # the earlier invocations' time, and this one's
    assert all(set(v) == {"grasp"} for v in again["terminal_score"].values())


def test_evaluate_keeps_each_rate_while_the_residuals_of_its_phases_are_unchanged(run_dir, tmp_path,
                                                                                  monkeypatch):
    """A rate is keyed by the bases and the residuals of the phases it spans: with the phase-1
    foresight residual gone, the foresight rows from INSERT and ROTATE starts are the kept ones
    (no rollout at all); with another phase-1 residual in its place, only the GRASP-first
    rollout runs again. (Session 37: a resumed `frx reproduce` measured the INSERT- and
    ROTATE-first foresight rows before phase 1's residual existed and threw them away after.)"""
    from frx.stages import evaluate as ev

    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    m0 = json.loads((copy / "eval" / "metrics.json").read_text())["success"]
    firsts = []
    real = ev.make_rollout

    def counting(*a, **k):
        roll = real(*a, **k)

        def counted(method, start, key):
            firsts.append(int(np.asarray(start.phase)[0]))
            return roll(method, start, key)
        return counted

    monkeypatch.setattr(ev, "make_rollout", counting)
    fore1 = copy / "residual" / "foresight" / "phase_1" / "params"
    shutil.move(fore1, tmp_path / "fore1_params")
    _frx("evaluate", f"run_dir={copy}")
    m1 = json.loads((copy / "eval" / "metrics.json").read_text())["success"]
    assert firsts == [] and set(m1["foresight"]) == {"insert", "rotate", "insert_rotate"}
    assert m1["foresight"] == {g: m0["foresight"][g] for g in m1["foresight"]}
    shutil.copytree(copy / "residual" / "constant" / "phase_1" / "params", fore1)  # another phase-1 residual
    _frx("evaluate", f"run_dir={copy}")
    m2 = json.loads((copy / "eval" / "metrics.json").read_text())["success"]
    assert firsts == [0]  # one rollout, from GRASP starts: full, grasp_insert and grasp again
    assert {g: m2["foresight"][g] for g in ("insert", "rotate", "insert_rotate")} == \
        {g: m0["foresight"][g] for g in ("insert", "rotate", "insert_rotate")}
    assert set(m2["foresight"]) == set(m0["foresight"])


def test_report(run_dir):
    _frx("report", f"run_dir={run_dir}")
    s = json.loads((run_dir / "report" / "summary.json").read_text())
    assert s["scale"] == "smoke" and s["seeds"] == 1 and s["episodes_per_seed"] == 2
    assert set(s["success"]) == {"base_e2e", "base_chained", "residual", "foresight"}
    assert set(s["predictor"]) == {"grasp_insert", "insert_rotate"}
    assert s["wall_time_s"]["total"] == pytest.approx(
        sum(v for k, v in s["wall_time_s"].items() if k != "total"))
    md = (run_dir / "report" / "report.md").read_text()
    assert "85.6" in md  # the paper's full-task foresight number sits beside ours


def test_publish_base_records_the_rows_with_where_they_were_measured(run_dir, tmp_path):
    from frx import errors
    from frx.stages import base_report

    out = tmp_path / "base"
    s = base_report.write(run_dir, out)
    ev = json.loads((run_dir / "eval" / "metrics.json").read_text())
    kept = json.loads((out / "metrics.json").read_text())
    assert kept["success"] == ev["success"] and kept == json.loads(json.dumps(s))
    assert kept["device"] == "cpu" and kept["commit"] not in ("", None)
    assert kept["command"].startswith("frx evaluate --config wrench scale=smoke")
    pols = kept["train_base"]["policies"]
    assert set(pols) == {"phase_1", "phase_2", "phase_3", "e2e"}
    assert all(p["recipe"]["steps"] == p["steps"] and p["final_loss"] > 0 for p in pols.values())
    assert kept["train_base"]["wall_time_s"] > 0
    # Not resumed: the total across calls is this call's own time.
    assert kept["train_base"]["resumed_elapsed_s"] == 0
    assert kept["train_base"]["wall_time_total_s"] > 0
    md = (out / "README.md").read_text()
    grasp = 100 * ev["success"]["base_chained"]["grasp"][0]
    assert f"| base_chained | {grasp:.1f} ± " in md and "[87.1 ± 1.4]" in md  # ours beside pi0's
    assert "ablate-base` did not run" in md and not (out / "ablation.md").exists()
    # The time of a timing re-run (gpu_session's time-base) and an ablation made elsewhere.
    timed, abl = tmp_path / "res", tmp_path / "abl"
    timed.mkdir()
    abl.mkdir()
    (timed / "time_base_manifest.json").write_text(json.dumps({"device": "NVIDIA H200", "code": "abc1234"}))
    (timed / "time_base_metrics.json").write_text(json.dumps(
        {"wall_time_s": 101.0, "wall_time_total_s": 123.4, "render_s": 9.0, "policies": {}}))
    (abl / "ablation.md").write_text("| variant | grasp |\n")
    s2 = base_report.write(run_dir, tmp_path / "base2", timing_dir=timed, ablation_dir=abl,
                           ablation_where="NVIDIA H200, commit abc1234")
    t = s2["train_base_timing"]
    assert t["wall_time_s"] == 123.4 and t["device"] == "NVIDIA H200"
    md2 = (tmp_path / "base2" / "README.md").read_text()
    assert "`frx train-base` 123 s on NVIDIA H200 (commit abc1234)" in md2
    assert (tmp_path / "base2" / "ablation.md").read_text() == "| variant | grasp |\n"
    assert s2["ablation_measured"] == "NVIDIA H200, commit abc1234"
    assert "[ablation.md](ablation.md). Measured on NVIDIA H200, commit abc1234." in \
        (tmp_path / "base2" / "README.md").read_text()
    bare = tmp_path / "bare"
    shutil.copytree(run_dir / "base", bare / "base")
    with pytest.raises(errors.Refused, match="eval/metrics.json is missing"):
        base_report.write(bare, tmp_path / "nothing")


# ---- crash safety and provenance (issue 6), on copies of the smoke run above ----------------

def test_changed_config_marks_exactly_the_downstream_stale(run_dir, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    change = "foresight.epochs=3"  # a fit-predictor setting
    downstream = {"predictor/phase_2", "residual/foresight/phase_2", "labels/phase_1",
                  "predictor/phase_1", "residual/foresight/phase_1", "eval"}
    rows = json.loads(_frx("status", str(run), "--json", change).stdout)
    assert {r["path"] for r in rows if r["state"] == "stale"} == downstream
    assert all(r["state"] == "done" for r in rows if r["path"] not in downstream)
    made = {p.parent: p.stat().st_mtime_ns for p in run.rglob("manifest.json")}
    _frx("backward", f"run_dir={run}", change)
    redone = {str(d.relative_to(run)) for d, t in made.items()
              if (d / "manifest.json").stat().st_mtime_ns != t}
    assert redone == downstream - {"eval"}  # evaluate is not part of backward
    rows = json.loads(_frx("status", str(run), "--json", change).stdout)
    assert {r["path"] for r in rows if r["state"] == "stale"} == {"eval"}
