"""tools/device_state.py and tools/gpu_session.sh's seed / pack: a run directory bigger than a
device call carries or brings back moves in parts, and only what home lacks comes back."""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
import device_state as ds  # noqa: E402


def _run_dir(home: Path, big: int = 40_000) -> Path:
    """A run dir shaped like a real one: artifact units with manifests, an orbax-like params
    folder of content-named files, left-out files, .done marks. Random bytes (incompressible)."""
    run = home / "run"
    files = {
        "demos/manifest.json": b"{}", "demos/start_grasp.npz": os.urandom(big),
        "demos/demos.npz.fingerprint": b"abc\n", "demos/demos.npz": os.urandom(big),
        "base/manifest.json": b"{}", "base/phase_1/params/d/aa11": os.urandom(big),
        "base/phase_1/params/d/bb22": os.urandom(big), "base/ckpt/state": os.urandom(big),
        "residual/constant/phase_1/manifest.json": b"{}",
        "residual/constant/phase_1/params/d/cc33": os.urandom(big),
        "eval/manifest.json": b"{}", "eval/partial.json": b'{"a": 1}', "eval/table.md": b"|x|",
        ".done-demos": b"", ".done-base": b"",
    }
    for rel, data in files.items():
        (run / rel).parent.mkdir(parents=True, exist_ok=True)
        (run / rel).write_bytes(data)
    return run


def _unpack(dirs: list[Path], into: Path) -> None:
    """What gpu_session.sh does with a complete seed: the listed parts, in order, untarred."""
    names = [line.split()[0] for line in (dirs[0] / "state.parts").read_text().splitlines()]
    blob = b"".join(next(d / n for d in dirs if (d / n).exists()).read_bytes() for n in names)
    into.mkdir(parents=True, exist_ok=True)
    (into / "blob.tgz").write_bytes(blob)
    with tarfile.open(into / "blob.tgz") as tar:
        tar.extractall(into, filter="tar")
    (into / "blob.tgz").unlink()


def test_seed_deals_parts_into_carries_that_fit_and_restore_the_run(tmp_path, monkeypatch):
    home, dev = tmp_path / "home", tmp_path / "dev"
    _run_dir(home)
    monkeypatch.setattr(ds, "PART", 30_000)
    (home / "run/demos/demos.npz.fingerprint").unlink()  # a run dir made here, not on a device
    dirs = ds.seed(home, dev, first=70_000, each=100_000)
    assert [d.name for d in dirs][:2] == ["seed", "seed2"] and len(dirs) >= 2
    # The left-out dataset's fingerprint goes instead (the bases made from it stay up to date).
    from frx.manifest import fingerprint
    npz = home / "run/demos/demos.npz"
    assert (home / "run/demos/demos.npz.fingerprint").read_text().strip() == fingerprint(npz)
    for i, d in enumerate(dirs):
        size = sum(p.stat().st_size for p in d.iterdir())
        assert size <= (70_000 if i == 0 else 100_000), (d, size)
        assert (d / "state.parts").read_text() == (dirs[0] / "state.parts").read_text()
    device = tmp_path / "device"
    _unpack(dirs, device)
    # Everything but the left-out files arrived, byte for byte, with home's mtimes (whole s).
    assert ds.inventory(device) == ds.inventory(home)
    assert not (device / "run/demos/demos.npz").exists() and not (device / "run/base/ckpt").exists()
    assert (device / "run/.done-base").exists()
    # Nothing changed on the device: nothing to send back.
    assert ds.delta(device, ds.read_list(dev / "home.list")) == []


def test_seed_can_leave_the_wheelhouse_to_its_last_carry(tmp_path, monkeypatch):
    """--upload-first (session 36): the calls before the last only upload (full carries), the
    last brings the wheelhouse beside the rest, so the call that starts the driver finds the
    seed complete."""
    home, dev = tmp_path / "home", tmp_path / "dev"
    _run_dir(home)
    monkeypatch.setattr(ds, "PART", 30_000)
    dirs = ds.seed(home, dev, first=100_000, each=100_000, last=50_000)
    sizes = [sum(p.stat().st_size for p in d.iterdir()) for d in dirs]
    assert len(dirs) >= 2 and sizes[-1] <= 50_000 and all(s <= 100_000 for s in sizes)
    assert sizes[0] > 50_000  # the uploads are the full ones
    names = [line.split()[0] for line in (dirs[0] / "state.parts").read_text().splitlines()]
    assert sorted(p.name for d in dirs for p in d.glob("state.tar.gz.part-*")) == sorted(names)
    device = tmp_path / "device"
    _unpack(dirs, device)
    assert ds.inventory(device) == ds.inventory(home)


def test_delta_ships_changed_units_whole_and_ignores_left_out_files(tmp_path):
    home, dev = tmp_path / "home", tmp_path / "dev"
    _run_dir(home)
    dirs = ds.seed(home, dev, first=10**9, each=10**9)
    device = tmp_path / "device"
    _unpack(dirs, device)
    inv = ds.read_list(dev / "home.list")
    run = device / "run"
    (run / "base/ckpt").mkdir()
    (run / "base/ckpt/state").write_bytes(b"new checkpoint")  # left out: never a change
    (run / "demos/demos.npz").write_bytes(b"re-collected")
    assert ds.delta(device, inv) == []
    (run / "eval/table.md").unlink()  # gone inside a unit: the unit ships
    (run / "base/phase_1/params/d/aa11").unlink()  # re-saved orbax params: new content names
    (run / "base/phase_1/params/d/dd44").write_bytes(b"weights")
    (run / ".done-eval").write_bytes(b"")  # a lone file
    (run / "predictor/phase_2").mkdir(parents=True)  # a new unit
    (run / "predictor/phase_2/manifest.json").write_bytes(b"{}")
    (run / "residual/foresight/phase_2").mkdir(parents=True)  # a stage without its manifest yet
    (run / "residual/foresight/phase_2/curve.csv").write_bytes(b"1,2\n")
    assert ds.delta(device, inv) == ["run/.done-eval", "run/base", "run/eval", "run/predictor/phase_2",
                                     "run/residual/foresight/phase_2/curve.csv"]


def _pack_units(device: Path, units: list[str], out: Path) -> None:
    """What gpu_session.sh's pack sends for these units (tar.gz, left-out files excluded, parts)."""
    blob = ds._tar_gz(device, units)
    out.mkdir(parents=True, exist_ok=True)
    parts = ds.split_parts(blob, 20_000)
    for name, data in parts:
        (out / name).write_bytes(data)
    (out / "state.parts").write_text("".join(f"{n} {len(d)}\n" for n, d in parts))


def _seeded_device(tmp_path: Path) -> tuple[Path, Path, Path]:
    """(home, dev, device): a home run dir, its seed and home.list in dev, and a device folder
    holding the run dir that seed unpacks to."""
    home, dev, device = tmp_path / "home", tmp_path / "dev", tmp_path / "device"
    _run_dir(home)
    _unpack(ds.seed(home, dev, first=10**9, each=10**9), device)
    return home, dev, device


def test_merge_replaces_units_whole_keeps_home_files_and_refuses_missing_parts(tmp_path):
    home, dev, device = _seeded_device(tmp_path)
    run = device / "run"
    (run / "base/phase_1/params/d/aa11").unlink()
    (run / "base/phase_1/params/d/dd44").write_bytes(b"weights")
    (run / ".done-eval").write_bytes(b"")
    out = tmp_path / "out"
    _pack_units(device, ds.delta(device, ds.read_list(dev / "home.list")), out)
    # A part the device left out: home is not touched.
    last = sorted(out.glob("state.tar.gz.part-*"))[-1]
    moved = last.rename(tmp_path / last.name)
    before = ds.inventory(home)
    with pytest.raises(SystemExit, match="missing or short"):
        ds.merge(home, out, dev)
    assert ds.inventory(home) == before
    moved.rename(last)
    merged = ds.merge(home, out, dev)
    assert "run/base" in merged and "run/.done-eval" in merged
    params = home / "run/base/phase_1/params/d"
    assert sorted(p.name for p in params.iterdir()) == ["bb22", "dd44"]  # the stale hash is gone
    assert (home / "run/base/ckpt/state").exists()  # home's own left-out files stay
    assert (home / "run/demos/demos.npz").exists()
    # home.list now describes the merged home: the device has nothing more to send.
    assert ds.delta(device, ds.read_list(dev / "home.list")) == []


def _contents(run: Path, unit: str) -> dict[str, str] | None:
    """{file: md5} of one unit (None where absent), left-out files aside."""
    d = run / unit
    if not d.exists():
        return None
    return {str(f.relative_to(d)): hashlib.md5(f.read_bytes()).hexdigest() for f in sorted(d.rglob("*"))
            if f.is_file() and not ds._excluded(run.parent, f.relative_to(run.parent))}


def test_salvage_merges_the_whole_units_the_parts_present_hold_and_never_half_a_unit(tmp_path):
    """`merge --salvage`: the device sent all of run/ (no home.list carried) and left its later
    parts out. Whatever prefix of the parts came, each unit at home is after it either home's
    own or the device's, never a mix; more parts merge more units; all of them merge as
    `merge` does."""
    home, dev, device = _seeded_device(tmp_path)
    run = device / "run"
    (run / "base/phase_1/params/d/aa11").unlink()
    (run / "base/phase_1/params/d/ee55").write_bytes(os.urandom(40_000))
    (run / "demos/start_grasp.npz").write_bytes(os.urandom(40_000))
    (run / "eval/partial.json").write_bytes(b'{"a": 2}')
    (run / "residual/constant/phase_2/params/d").mkdir(parents=True)
    (run / "residual/constant/phase_2/params/d/ff66").write_bytes(os.urandom(40_000))
    (run / "residual/constant/phase_2/manifest.json").write_bytes(b"{}")
    out = tmp_path / "out"
    _pack_units(device, ["run"], out)
    parts = sorted(out.glob("state.tar.gz.part-*"))
    assert len(parts) >= 8
    units = ["base", "demos", "eval", "residual/constant/phase_1", "residual/constant/phase_2"]
    theirs = {u: _contents(run, u) for u in units}
    mine = {u: _contents(home / "run", u) for u in units}
    assert all(theirs[u] != mine[u] for u in units if u != "residual/constant/phase_1")
    merged_before = -1
    for k in range(1, len(parts) + 1):
        h = tmp_path / f"home{k}"
        shutil.copytree(home, h)
        got = tmp_path / f"got{k}"
        got.mkdir()
        shutil.copy(out / "state.parts", got)
        for p in parts[:k]:
            shutil.copy(p, got)
        merged, cut = ds.salvage(h, got)
        assert (cut is None) == (k == len(parts))
        now = {u: _contents(h / "run", u) for u in units}
        for u in units:
            assert now[u] in (mine[u], theirs[u]), (k, u, cut)
        n = sum(now[u] == theirs[u] != mine[u] for u in units)
        assert n >= merged_before
        merged_before = n
    assert n == 4  # every changed unit came with every part
    assert (h / "run/demos/demos.npz").exists() and (h / "run/base/ckpt/state").exists()
    # Nothing there at all: refused, home untouched.
    empty = tmp_path / "empty"
    empty.mkdir()
    shutil.copy(out / "state.parts", empty)
    with pytest.raises(SystemExit, match="nothing to salvage"):
        ds.salvage(home, empty)


def test_an_unfinished_stage_checkpoint_ships_within_the_budget_and_resumes_elsewhere(tmp_path):
    """A PPO run cut at a call's end leaves its checkpoint (no manifest beside it yet): it ships,
    newest first, while the state stays within the budget, is replaced whole at home, rides in
    the next seed (a fresh machine resumes it), and is left out again once its stage finished."""
    home, dev = tmp_path / "home", tmp_path / "dev"
    _run_dir(home)
    device = tmp_path / "device"
    _unpack(ds.seed(home, dev, first=10**9, each=10**9), device)
    inv = ds.read_list(dev / "home.list")
    (device / "run/base/ckpt").mkdir()  # the finished bases' own checkpoint, ~0.3 GB on a GPU
    (device / "run/base/ckpt/state").write_bytes(os.urandom(5_000))
    cut = "run/residual/foresight/phase_2"
    (device / cut / "ckpt/d").mkdir(parents=True)
    (device / cut / "ckpt/d/h1").write_bytes(os.urandom(30_000))
    (device / cut / "curve.csv").write_bytes(b"1,2\n")
    older = "run/residual/constant/phase_3"  # cut earlier, also unfinished
    (device / older / "ckpt").mkdir(parents=True)
    (device / older / "ckpt/h0").write_bytes(os.urandom(20_000))
    os.utime(device / older / "ckpt/h0", (1_000, 1_000))
    assert ds.delta(device, inv) == [f"{older}/ckpt", f"{cut}/ckpt", f"{cut}/curve.csv"]
    # Within a budget that holds one: the newest; the finished base's checkpoint never ships.
    units = ds.delta(device, inv, budget=40_000)
    assert units == [f"{cut}/ckpt", f"{cut}/curve.csv"]
    assert ds.left_out(device, units) == ["run/base/ckpt", f"{older}/ckpt"]
    assert ds.delta(device, inv, budget=10_000) == [f"{cut}/curve.csv"]
    out = tmp_path / "out"
    _pack_units(device, units, out)
    (home / cut / "ckpt").mkdir(parents=True)
    (home / cut / "ckpt/stale").write_bytes(b"an older save's file")
    merged = ds.merge(home, out, dev)
    assert f"{cut}/ckpt" in merged
    assert sorted(p.name for p in (home / cut / "ckpt").rglob("*") if p.is_file()) == ["h1"]
    # Home has it now: the next pack has room for the one left behind.
    assert ds.delta(device, ds.read_list(dev / "home.list"), budget=40_000) == [f"{older}/ckpt"]
    # The next seed carries it: a fresh machine has the checkpoint to resume from.
    fresh = tmp_path / "fresh"
    _unpack(ds.seed(home, tmp_path / "dev2", first=10**9, each=10**9), fresh)
    assert (fresh / cut / "ckpt/d/h1").read_bytes() == (device / cut / "ckpt/d/h1").read_bytes()
    assert not (fresh / "run/base/ckpt").exists()
    # The stage finishes there: its checkpoint is left out, its unit ships and replaces home's.
    (fresh / cut / "manifest.json").write_bytes(b"{}")
    inv2 = ds.read_list(tmp_path / "dev2/home.list")
    units = ds.delta(fresh, inv2)
    assert units == [cut] and ds.left_out(fresh, units) == [f"{cut}/ckpt"]
    out2 = tmp_path / "out2"
    _pack_units(fresh, units, out2)
    ds.merge(home, out2, dev)
    assert (home / cut / "manifest.json").is_file() and not (home / cut / "ckpt").exists()


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_stash_keeps_the_run_dir_in_a_ref_no_branch_reaches_and_unstash_restores_it(tmp_path):
    """Session 36 found home fresh and its ignored run dir gone, .git intact: the state lives on
    in refs/frx/state/<home>, outside every branch, the latest only."""
    repo = tmp_path / "repo"
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    home = tmp_path / "paper"
    _run_dir(home)
    first = ds.stash(home, repo)
    sent = ds.inventory(home)  # what seed would send: no demos.npz, no checkpoints
    (home / "run/eval/table.md").write_bytes(b"|y|")
    sent["run/eval/table.md"] = ds.inventory(home)["run/eval/table.md"]
    second = ds.stash(home, repo)
    git = ["git", "-C", str(repo)]
    refs = subprocess.run([*git, "for-each-ref", "--format=%(refname) %(objectname)"],
                          capture_output=True, text=True, check=True).stdout.split("\n")
    assert refs[0] == f"refs/frx/state/paper {second}" and refs[1:] == [""]  # no branch holds it
    parents = subprocess.run([*git, "rev-list", "--count", second], capture_output=True, text=True,
                             check=True).stdout.strip()
    assert first != second and parents == "1"  # each stash replaces the last
    fingerprint = (home / "run/demos/demos.npz.fingerprint").read_bytes()  # stash records it
    shutil.rmtree(home)
    merged = ds.unstash(home, repo, tmp_path / "dev")
    assert "run/base" in merged
    assert ds.inventory(home) == sent  # every sent file, mtimes to the second
    assert (home / "run/eval/table.md").read_bytes() == b"|y|"
    assert not (home / "run/demos/demos.npz").exists() and not (home / "run/base/ckpt").exists()
    assert (home / "run/demos/demos.npz.fingerprint").read_bytes() == fingerprint
    with pytest.raises(SystemExit, match="no stash"):
        ds.unstash(tmp_path / "other", repo)


def _driver_repo(tmp_path: Path) -> tuple[Path, Path]:
    """A checkout holding just the driver and its state tool, the wheels counted as installed,
    and an empty home for `_run_dir`."""
    repo = tmp_path / "repo"
    (repo / "tools").mkdir(parents=True)
    shutil.copy(ROOT / "tools/gpu_session.sh", repo / "tools")
    shutil.copy(ROOT / "tools/device_state.py", repo / "tools")
    shutil.copy(ROOT / "tools/ab_table.py", repo / "tools")
    shutil.copy(ROOT / "tools/gpu_sampler.py", repo / "tools")
    (repo / ".device/site").mkdir(parents=True)
    (repo / ".device/site/.ok").write_text("")
    return repo, tmp_path / "home"


def _logging_python3(tmp_path: Path) -> tuple[Path, Path]:
    """A bin dir whose python3, as the driver calls it, only logs frx's CLI arguments (one line a
    call); anything else it runs for real."""
    fake, log = tmp_path / "bin", tmp_path / "frx_calls.log"
    fake.mkdir()
    (fake / "python3").write_text(f'#!/bin/bash\nif [ "$1 $2" = "-m frx.cli" ]; then shift 2; '
                                  f'echo "$*" >> {log}; exit 0; fi\nexec {sys.executable} "$@"\n')
    (fake / "python3").chmod(0o755)
    return fake, log


@pytest.mark.skipif(shutil.which("bash") is None or shutil.which("tar") is None, reason="needs bash and tar")
def test_gpu_session_runs_only_run_dir_free_steps_until_every_seed_part_came(tmp_path, monkeypatch):
    """The driver itself: with seed2 missing it runs no stage, sends no state and exits 3; with
    it, it seeds the run dir and (home.list carried) sends back only its own delta record."""
    repo, home = _driver_repo(tmp_path)
    _run_dir(home)
    dev = repo / ".device"
    monkeypatch.setattr(ds, "PART", 30_000)
    dirs = ds.seed(home, dev, first=70_000, each=10**9)
    assert len(dirs) == 2
    aside = tmp_path / "seed2"
    dirs[1].rename(aside)
    env = dict(os.environ, OUT=str(tmp_path / "out1"), DEADLINE="100", PATH=os.environ["PATH"])
    r = subprocess.run(["bash", "tools/gpu_session.sh", "base-rows"], cwd=repo, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, r.stdout + r.stderr
    assert "seed incomplete" in r.stdout and "base-rows: not run (seed incomplete)" in r.stdout
    assert not list((tmp_path / "out1").glob("state.*"))
    aside.rename(dirs[1])
    env["OUT"] = str(tmp_path / "out2")
    r = subprocess.run(["bash", "tools/gpu_session.sh"], cwd=repo, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "seeded run dir from" in r.stdout, r.stdout + r.stderr
    # Once per machine: a later call on it keeps its (newer) run dir.
    again = subprocess.run(["bash", "tools/gpu_session.sh"], cwd=repo, env=env,
                           capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and "seeded run dir" not in again.stdout, again.stdout
    # The driver's background sampler (tools/gpu_sampler.py) ends with it: none outlives a call.
    time.sleep(0.5)
    left = subprocess.run(["pgrep", "-f", f"{dev}/res/gpu_samples.tsv"], capture_output=True, text=True)
    assert left.stdout.strip() == "", left.stdout
    here = ds.inventory(dev)
    assert here.pop(ds.DELTA_FILE)[0] == 0  # nothing to send: an empty record of it
    here.pop(ds.BASE_FILE)  # and what it counted home as having
    assert here == ds.inventory(home)
    blob = b"".join(p.read_bytes() for p in sorted((tmp_path / "out2").glob("state.tar.gz.part-*")))
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        assert tar.getnames() == ["run/.device_delta", "run/.device_base"]


@pytest.mark.skipif(shutil.which("bash") is None or shutil.which("tar") is None, reason="needs bash and tar")
def _tar_names(out: Path) -> list[str]:
    blob = b"".join(p.read_bytes() for p in sorted(out.glob("state.tar.gz.part-*")))
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        return [n for n in tar.getnames() if (tar.getmember(n).isfile())]


@pytest.mark.skipif(shutil.which("bash") is None or shutil.which("tar") is None, reason="needs bash and tar")
def test_a_warm_machines_later_call_sends_what_is_new_since_its_last_pack_with_nothing_carried(
        tmp_path, capsys):
    """Calls 2 and 3 of a warm machine carry nothing (session 44: they packed all of run/, 69 and
    107 MB, and parts stayed behind). The driver counts home as having what its last pack sent,
    so each call sends only what changed since; a home that did not merge the call before is
    told so when it merges."""
    repo, home = _driver_repo(tmp_path)
    _run_dir(home)
    dev = repo / ".device"
    ds.seed(home, dev, first=10**9, each=10**9)

    def call(n: int) -> tuple[subprocess.CompletedProcess, Path]:
        out = tmp_path / f"out{n}"
        env = dict(os.environ, OUT=str(out), DEADLINE="100")
        return subprocess.run(["bash", "tools/gpu_session.sh"], cwd=repo, env=env, capture_output=True,
                              text=True, timeout=120), out

    r, out1 = call(1)
    assert r.returncode == 0 and "home's inventory: the carried home.list" in r.stdout, r.stdout + r.stderr
    x = dev / "run/residual/constant/phase_2"  # a stage finishes on the device
    (x / "params/d").mkdir(parents=True)
    (x / "params/d/ee55").write_bytes(os.urandom(5000))
    (x / "manifest.json").write_bytes(b"{}")
    r, out2 = call(2)
    assert "home's inventory: what this machine's last pack sent" in r.stdout, r.stdout
    names = _tar_names(out2)
    assert "run/residual/constant/phase_2/params/d/ee55" in names
    assert not any(n.startswith(("run/base", "run/demos")) for n in names), names
    # and another (its size changes: the inventory compares sizes and whole-second mtimes)
    (dev / "run/eval/partial.json").write_bytes(b'{"a": 345}')
    r, out3 = call(3)
    names = _tar_names(out3)
    assert "run/eval/partial.json" in names and not any(n.startswith("run/residual") for n in names), names
    # Home merges call 3 without call 2: told what it lacks. Call 2 first: nothing to say.
    skipped, both = tmp_path / "home_skipped", tmp_path / "home_both"
    shutil.copytree(home, skipped)
    shutil.copytree(home, both)
    capsys.readouterr()
    ds.merge(skipped, out3)
    assert "run/residual/constant/phase_2" in capsys.readouterr().err
    ds.merge(both, out2)
    ds.merge(both, out3)
    assert "warning" not in capsys.readouterr().err
    assert ds.delta(dev, ds.inventory(both)) == []  # home now has all the device has


def test_gpu_session_gives_each_boundary_its_own_algorithm1_overrides(tmp_path, monkeypatch):
    """ALG_ARGS reaches every Algorithm 1 step and evaluate, ALG_ARGS_1 only boundary 1's
    (predictor1 = its three stages, fores1); each step's .done mark carries the hash of what it
    was given, so boundary 2's mark is the one ALG_ARGS alone always gave."""

    repo, home = _driver_repo(tmp_path)
    _run_dir(home)
    ds.seed(home, repo / ".device", first=10**9, each=10**9)
    fake, log = _logging_python3(tmp_path)
    both, one = "foresight.stochastic_labels=true", "foresight.terminal_noise=0.223"
    env = dict(os.environ, OUT=str(tmp_path / "out"), DEADLINE="200", PATH=f"{fake}:{os.environ['PATH']}",
               ALG_ARGS=both, ALG_ARGS_1=one)
    steps = ["predictor2", "predictor1", "fores1", "eval"]
    r = subprocess.run(["bash", "tools/gpu_session.sh", *steps], cwd=repo, env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    calls = log.read_text().splitlines()
    stages = [c.split()[0] for c in calls]
    predictor = ["collect-terminals", "label-rollouts", "fit-predictor"]
    assert stages == predictor * 2 + ["train-residual", "evaluate"]
    for c in calls[:3]:
        assert "--phase 2" in c and c.endswith(f"run_dir={repo}/.device/run {both}"), c
    for c in calls[3:6]:
        assert "--phase 1" in c and c.endswith(f"{both} {one}"), c
    assert "--phase 1" in calls[6] and "reward=foresight" in calls[6] and calls[6].endswith(f"{both} {one}")
    assert calls[7].endswith(both)
    tag = lambda s: hashlib.md5(s.encode()).hexdigest()[:8]  # noqa: E731
    marks = {p.name for p in (repo / ".device/run").glob(".done-*")}
    assert {f".done-predictor2-{tag(both)}", f".done-predictor1-{tag(both + ' ' + one)}",
            f".done-fores1-{tag(both + ' ' + one)}", f".done-eval-{tag(both + ' ' + one)}"} <= marks, marks


@pytest.mark.skipif(shutil.which("bash") is None or shutil.which("tar") is None, reason="needs bash and tar")
def test_gpu_session_times_each_line_search_setting_before_the_seed_is_complete(tmp_path, monkeypatch):
    """bench-ls / expert-ls read no run dir, so they run on a call whose seed is still in parts:
    bench-ls once per LS_LIST setting, expert-ls for every setting but the as-built 8, each in a
    scratch run dir of its own (the run's demos must not change)."""
    repo, home = _driver_repo(tmp_path)
    _run_dir(home)
    monkeypatch.setattr(ds, "PART", 30_000)
    dirs = ds.seed(home, repo / ".device", first=70_000, each=10**9)
    shutil.rmtree(dirs[1])  # the second part has not come
    fake, log = _logging_python3(tmp_path)
    env = dict(os.environ, OUT=str(tmp_path / "out"), DEADLINE="200", PATH=f"{fake}:{os.environ['PATH']}",
               LS_LIST="8 4 3")
    r = subprocess.run(["bash", "tools/gpu_session.sh", "bench-ls", "expert-ls", "base-rows"], cwd=repo,
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 3 and "base-rows: not run (seed incomplete)" in r.stdout, r.stdout + r.stderr
    calls = log.read_text().splitlines()
    assert [c.split()[0] for c in calls] == ["bench"] * 3 + ["collect-demos"] * 2
    assert all("bench.bounds_batch=0" in c and "bench.batch_sizes=[4096]" in c for c in calls[:3])
    assert [c.split("task.ls_iterations=")[1].split()[0] for c in calls] == ["8", "4", "3", "4", "3"]
    scratch = [c.split("run_dir=")[1].split()[0] for c in calls[3:]]
    assert scratch == [f"{repo}/.device/scratch_ls4", f"{repo}/.device/scratch_ls3"]


@pytest.mark.skipif(shutil.which("bash") is None or shutil.which("tar") is None, reason="needs bash and tar")
def test_gpu_session_xla_ab_runs_each_variant_with_its_flags_and_overrides_before_the_seed_is_complete(
        tmp_path, monkeypatch):
    """xla-ab reads no run dir: it runs on the call that brings the first seed part. Each
    NAME=FLAGS[;OVERRIDES] variant is one bench of the residual env's loop with those XLA_FLAGS
    (none: unset, not empty) and those frx overrides."""
    repo, home = _driver_repo(tmp_path)
    _run_dir(home)
    monkeypatch.setattr(ds, "PART", 30_000)
    dirs = ds.seed(home, repo / ".device", first=70_000, each=10**9)
    shutil.rmtree(dirs[1])
    fake, log = tmp_path / "bin", tmp_path / "calls.log"
    fake.mkdir()
    # A variant whose flags XLA refuses fails its bench (here: any --xla_x): the next still runs.
    (fake / "python3").write_text(f'#!/bin/bash\nif [ "$1 $2" = "-m frx.cli" ]; then shift 2; '
                                  f'echo "XLA_FLAGS=${{XLA_FLAGS-unset}} $*" >> {log}; '
                                  f'case "${{XLA_FLAGS-}}" in *--xla_x*) exit 1;; esac; exit 0; fi\n'
                                  f'exec {sys.executable} "$@"\n')
    (fake / "python3").chmod(0o755)
    env = dict(os.environ, OUT=str(tmp_path / "out"), DEADLINE="200", PATH=f"{fake}:{os.environ['PATH']}",
               XLA_AB="default=|chunk8=;task.solver_chunk=8|while=--xla_x=A,B|chunk3=;task.solver_chunk=3")
    env.pop("XLA_FLAGS", None)
    r = subprocess.run(["bash", "tools/gpu_session.sh", "xla-ab", "base-rows"], cwd=repo, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 3 and "base-rows: not run (seed incomplete)" in r.stdout, r.stdout + r.stderr
    calls = log.read_text().splitlines()
    assert [c.split()[0] for c in calls] == ["XLA_FLAGS=unset", "XLA_FLAGS=unset", "XLA_FLAGS=--xla_x=A,B",
                                             "XLA_FLAGS=unset"]
    assert all(c.split()[1] == "bench" and "bench.policy_batch=0" in c and "bench.rollouts=[c1]" in c
               for c in calls)
    assert [c.split("task.solver_chunk=")[1].split()[0] if "solver_chunk" in c else None
            for c in calls] == [None, "8", None, "3"]
    assert [c.split("--json ")[1].rsplit("/", 1)[1] for c in calls] == [
        "xla_ab_default.json", "xla_ab_chunk8.json", "xla_ab_while.json", "xla_ab_chunk3.json"]
    assert "== xla-ab-while failed" in r.stdout
    # The table's turn (the fake benches write no JSON).
    assert "no xla_ab_*.json with a rollout or a policy_loop" in r.stdout


@pytest.mark.skipif(shutil.which("bash") is None or shutil.which("tar") is None, reason="needs bash and tar")
def test_gpu_session_trains_the_constant_residuals_at_more_envs_on_the_same_samples(tmp_path, monkeypatch):
    """res-envs (issue 17): per PPO_ENVS_LIST count the three constant residuals in a scratch run
    dir linked to the run's demos and bases, iterations cut and minibatches raised so the
    samples and the samples per gradient step stay the paper scale's; the curves come home."""
    repo, home = _driver_repo(tmp_path)
    _run_dir(home)
    ds.seed(home, repo / ".device", first=10**9, each=10**9)
    fake, log = _logging_python3(tmp_path)
    for n in (1024, 2048):  # what train-residual would write (the fake python3 only logs)
        for k in (1, 2, 3):
            out = repo / f".device/scratch_envs{n}/residual/constant/phase_{k}"
            out.mkdir(parents=True)
            (out / "metrics.json").write_text(f'{{"n": {n}}}')
            (out / "curve.csv").write_text("iteration\n")
    env = dict(os.environ, OUT=str(tmp_path / "out"), DEADLINE="200", PATH=f"{fake}:{os.environ['PATH']}",
               PPO_ENVS_LIST="1024 2048")
    r = subprocess.run(["bash", "tools/gpu_session.sh", "res-envs"], cwd=repo, env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    calls = log.read_text().splitlines()
    want = {1024: "ppo.num_envs=1024 residual.iters=38 residual.warmup_iters=5 ppo.minibatches=8",
            2048: "ppo.num_envs=2048 residual.iters=19 residual.warmup_iters=3 ppo.minibatches=16"}
    assert len(calls) == 2
    for c, (n, args) in zip(calls, want.items(), strict=True):
        assert c.startswith("train-residual --phase 1,2,3 reward=constant scale=paper") and args in c, c
        assert f"run_dir={repo}/.device/scratch_envs{n}" in c
        scratch = repo / f".device/scratch_envs{n}"
        assert (scratch / "demos").resolve() == (repo / ".device/run/demos").resolve()
        assert (scratch / "base").resolve() == (repo / ".device/run/base").resolve()
    with tarfile.open(tmp_path / "out/results.tar.gz") as tar:
        names = set(tar.getnames())
    assert {f"res/res_envs{n}/phase_{k}/{f}" for n in (1024, 2048) for k in (1, 2, 3)
            for f in ("metrics.json", "curve.csv")} <= names
    # RES_ARGS (another recipe at the same env count) gets its own scratch dir, step and results:
    # the untagged 2048 run is done, this one is not, and its override reaches train-residual.
    tag = "-" + hashlib.md5(b"residual.init_log_std=-2.5").hexdigest()[:8]
    out = repo / f".device/scratch_envs2048{tag}/residual/constant"
    for k in (1, 2, 3):
        (out / f"phase_{k}").mkdir(parents=True)
        (out / f"phase_{k}/metrics.json").write_text("{}")
        (out / f"phase_{k}/curve.csv").write_text("iteration\n")
    env.update(PPO_ENVS_LIST="2048", RES_ARGS="residual.init_log_std=-2.5")
    r = subprocess.run(["bash", "tools/gpu_session.sh", "res-envs"], cwd=repo, env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    calls = log.read_text().splitlines()
    assert len(calls) == 3 and calls[2].endswith("residual.init_log_std=-2.5"), calls
    assert f"run_dir={repo}/.device/scratch_envs2048{tag}" in calls[2]
    with tarfile.open(tmp_path / "out/results.tar.gz") as tar:
        assert f"res/res_envs2048{tag}/phase_1/curve.csv" in tar.getnames()


def test_ab_table_puts_each_variant_beside_the_default_in_run_order(tmp_path):
    sys.path.insert(0, str(ROOT / "tools"))
    import ab_table

    for i, (name, rate, loops) in enumerate((("default", 20_000.0, 12), ("chunk8", 30_000.0, 2))):
        f = tmp_path / f"xla_ab_{name}.json"
        f.write_text(json.dumps({"policy_loop": {"steps_per_s": rate, "compile_s": 60.0 + i, "device": "gpu",
                                                 "host_loops_per_step": {"while": loops, "cond": 1}}}))
        os.utime(f, (1_000 + i, 1_000 + i))
    (tmp_path / "xla_ab_broken.json").write_text(json.dumps({"throughput": []}))  # a failed variant's
    lines = ab_table.table(ab_table.rows(tmp_path)).splitlines()
    assert lines[2] == "| default | env loop | 20000 | 1.00 | - | 60.0 | 12 / 1 | gpu |"
    assert lines[3] == "| chunk8 | env loop | 30000 | 1.50 | - | 61.0 | 2 / 1 | gpu |" and len(lines) == 4
    # train-residual's iteration (bench.rollouts), each program against the default's same one.
    other = tmp_path / "rollouts"
    other.mkdir()
    for i, (name, rate) in enumerate((("default", 16_000.0), ("while", 24_000.0))):
        f = other / f"xla_ab_{name}.json"
        row = {"spec": "c1", "env_steps_per_s": rate, "rollout_s": 32768 / rate, "learn_s": 0.33,
               "compile_s": 90.0, "device": "gpu"}
        f.write_text(json.dumps({"rollouts": [row]}))
        os.utime(f, (2_000 + i, 2_000 + i))
    lines = ab_table.table(ab_table.rows(other)).splitlines()
    assert lines[2] == "| default | rollout c1 | 16000 | 1.00 | 2.048 / 0.330 | 90.0 | - | gpu |"
    assert lines[3] == "| while | rollout c1 | 24000 | 1.50 | 1.365 / 0.330 | 90.0 | - | gpu |"
