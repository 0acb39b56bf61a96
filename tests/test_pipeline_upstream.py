"""Stages and crash safety on the session's shared smoke demos and bases (conftest
smoke_upstream): ablate-base and a real SIGKILL of train-base. Independent of the chain in
test_pipeline.py (which also holds the train-residual stop and NaN tests: they run in the
residual program the chain compiled), so the two files run on two pytest-xdist workers at once."""

import json
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from smoke_run import frx as _frx
from smoke_run import leaves as _leaves
from smoke_run import upstream_copy as _upstream_copy

from frx import checkpoints
from frx.stages import ablate_base


@pytest.fixture(scope="module")
def run_dir(smoke_upstream, tmp_path_factory):
    return _upstream_copy(smoke_upstream, tmp_path_factory.mktemp("smoke_side") / "run")


# The smoke preset's train-base (12 steps in chunks of 2: the smoke run's compiled program), a
# checkpoint after every chunk.
BASE_ARGS = ["train-base", "base.checkpoint_every=1"]


def _chunks_done(ckpt):
    try:
        return int((checkpoints.load_meta(ckpt) or {}).get("chunks_done", 0))
    except OSError:  # caught between the checkpoint's two renames
        return 0


def test_ablate_rows_a_set_of_phases_measures():
    assert ablate_base.granularities((0,)) == ["grasp"]
    assert ablate_base.granularities((0,), chained_rows=True) == ["grasp"]
    assert ablate_base.granularities((0, 1), chained_rows=True) == ["grasp", "insert", "grasp_insert"]
    assert ablate_base.granularities((0, 2), chained_rows=True) == ["grasp", "rotate"]  # no span
    spans = ablate_base.granularities((0, 1, 2), chained_rows=True)[3:]
    assert spans == ["grasp_insert", "insert_rotate", "full"]
    # A row without a policy for a phase its granularities run is refused before any rollout.
    with pytest.raises(ValueError, match=r"no policy for phase\(s\) \[1\]"):
        ablate_base.rollout_rows(None, None, None, None, {"v": {0: {}}}, ["grasp_insert"], 2)


def test_an_ablation_cut_in_its_rollouts_measures_only_the_rows_left(tmp_path):
    """ablate-base writes each row's rates as it is measured: a run cut after its second row
    measures only the third next time; a row whose policies changed, or other starts or
    episodes, are measured again; a half-written file is ignored."""
    path, ident = tmp_path / "ckpt" / "rows.json", {"episodes": 8, "granularities": ["grasp"]}
    calls = []

    def measure(v, stop_at=None):
        if v == stop_at:
            raise KeyboardInterrupt  # the call's limit, mid-row
        calls.append(v)
        return {"grasp": {"a": 0.5, "b": 0.25, "c": 0.75}[v]}

    ids = {"a": 1, "b": 2, "c": 3}
    with pytest.raises(KeyboardInterrupt):
        ablate_base.measured_rows(ids, lambda v: measure(v, stop_at="c"), path, ident)
    assert calls == ["a", "b"]
    out = ablate_base.measured_rows(ids, measure, path, ident)
    assert calls == ["a", "b", "c"]
    assert out == {"a": {"grasp": 0.5}, "b": {"grasp": 0.25}, "c": {"grasp": 0.75}}
    ablate_base.measured_rows({**ids, "b": 99}, measure, path, ident)  # b retrained
    assert calls[3:] == ["b"]
    ablate_base.measured_rows(ids, measure, path, {**ident, "episodes": 16})
    assert calls[4:] == ["a", "b", "c"]
    path.write_text('{"ident": ')
    ablate_base.measured_rows(ids, measure, path, ident)
    assert calls[7:] == ["a", "b", "c"]
    # The checksum follows the policies' values.
    p = {0: {"w": np.ones(3, np.float32)}}
    q = {0: {"w": np.array([1, 1, 1.5], np.float32)}}
    assert ablate_base.params_crc(p) == ablate_base.params_crc({0: {"w": np.ones(3, np.float32)}})
    assert ablate_base.params_crc(p) != ablate_base.params_crc(q)


def test_ablate_base_rows_come_from_the_selection_starts(run_dir):
    # The trained base's rows (the recipe and its raw weights) and one variant trained here,
    # with the consecutive rows (same program: a rollout only runs on through later phases).
    _frx("ablate-base", f"run_dir={run_dir}", "ablate.variants=[{name:plain,ema:0.0,shift:0}]",
         "ablate.chained=true")
    out = run_dir / "ablate_base"
    a = json.loads((out / "ablation.json").read_text())
    assert set(a["success"]) == {"recipe", "no_ema", "plain"} and a["phases"] == ["grasp", "insert", "rotate"]
    assert a["granularities"] == ["grasp", "insert", "rotate", "grasp_insert", "insert_rotate", "full"]
    assert a["split"].startswith("selection starts (select_*.npz)")
    assert "selection starts (`select_*.npz`)" in (out / "ablation.md").read_text()
    for row in a["success"].values():
        assert all(0.0 <= row[g] <= 1.0 for g in a["granularities"]) and len(row["final_loss"]) == 3
        # The chained rows come from the same episodes as the phase they start in: never above it.
        assert row["full"] <= row["grasp_insert"] <= row["grasp"], row
        assert row["insert_rotate"] <= row["insert"], row
    # tools/chained_rows.py on the trained base's per-phase policies rolls out what the recipe
    # row rolled out: the same starts, keys and rates.
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import chained_rows

    policies = [f"--policy={p}={run_dir}/base/phase_{k}" for k, p in enumerate(a["phases"], 1)]
    rates = chained_rows.main([str(run_dir), *policies, f"--episodes={a['episodes']}",
                               "--granularities=" + ",".join(a["granularities"]), "scale=smoke"])
    assert rates == {g: a["success"]["recipe"][g] for g in a["granularities"]}
    # Each trained row has its sampled-chunk error per phase (the recipe's from train-base).
    for v in ("recipe", "plain"):
        assert all(len(a["success"][v]["chunk_error"][g]["bias"]) == 7 for g in a["phases"]), a["success"][v]
    table = (out / "ablation.md").read_text()
    assert "| no_ema | ema=0.0 |" in table and "| plain | ema=0.0, shift=0 |" in table
    # The variant's policies are kept, loadable like train-base's, and are not the base's.
    for k in (1, 2, 3):
        mine, base = _leaves(out / "variants" / "plain" / f"phase_{k}" / "params"), _leaves(
            run_dir / "base" / f"phase_{k}" / "params")
        assert [n for n, _ in mine] == [n for n, _ in base]
        assert any(not np.array_equal(x, y) for (_, x), (_, y) in zip(mine, base, strict=True))


def test_a_killed_ablation_resumes_its_training(run_dir, tmp_path):
    """ablate-base checkpoints each variant group as train-base does: killed after a checkpoint,
    the next run goes on from it (a paper-scale ablation outlasts a 10-minute device call);
    killed again once the group is trained (in its rollouts), the third run loads the trained
    policies instead of training them again; the checkpoints are removed once the table is
    written."""
    run = _upstream_copy(run_dir, tmp_path / "abl", ("demos",))
    args = ["ablate-base", "--config", "wrench", f"run_dir={run}", "scale=smoke", "ablate.phases=[1]",
            "ablate.include_base=false", "ablate.variants=[{name:plain,ema:0.0}]", "base.checkpoint_every=1"]
    ckpt = run / "ablate_base" / "ckpt" / "group_0"
    trained = run / "ablate_base" / "ckpt" / "group_0_trained" / checkpoints.SIDECAR
    p = subprocess.Popen([sys.executable, "-m", "frx.cli", *args], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    while p.poll() is None and _chunks_done(ckpt) < 2:
        time.sleep(0.02)
    p.send_signal(signal.SIGKILL)
    p.wait()
    done = _chunks_done(ckpt)
    assert p.returncode == -signal.SIGKILL and 2 <= done < 6, (p.returncode, done)
    log = tmp_path / "second.log"
    with open(log, "w") as f:
        p = subprocess.Popen([sys.executable, "-m", "frx.cli", *args], stdout=f, stderr=subprocess.STDOUT)
        while p.poll() is None and not trained.exists():
            time.sleep(0.02)
        p.send_signal(signal.SIGKILL)
        p.wait()
    assert p.returncode == -signal.SIGKILL, log.read_text()[-2000:]
    assert f"resumed from {ckpt} at step {2 * done} of 12" in log.read_text()
    # (the training checkpoint goes right after the trained group is saved: a kill between the
    # two leaves both, and the next run still loads the trained group)
    assert not (run / "ablate_base" / "ablation.json").exists()
    r = subprocess.run([sys.executable, "-m", "frx.cli", *args], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    out = r.stdout + r.stderr
    assert f"plain/phase_1 trained earlier, loaded from {trained.parent}" in out and "resumed from" not in out
    assert not (run / "ablate_base" / "ckpt").exists()
    a = json.loads((run / "ablate_base" / "ablation.json").read_text())
    assert set(a["success"]) == {"plain"} and np.isfinite(a["success"]["plain"]["final_loss"][0])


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
