"""Backward foresight induction's plan, and the manifests that make stages skip finished work."""

import json

from frx import manifest
from frx.cli import backward_plan


def test_backward_runs_phases_from_last_to_first():
    plan = backward_plan(3)
    residual_phases = [int(a[2]) for a in plan if a[0] == "train-residual"]
    assert residual_phases == [3, 2, 1]
    rewards = [a[3] for a in plan if a[0] == "train-residual"]
    assert rewards == ["reward=constant", "reward=foresight", "reward=foresight"]
    # Each foresight phase k uses the predictor of k -> k+1, built from pi_{k+1}'s rollouts after
    # pi_{k+1} itself was trained.
    for k in (2, 1):
        i = plan.index(["train-residual", "--phase", str(k), "reward=foresight"])
        steps = [tuple(a[:3]) for a in plan[:i]]
        order = [steps.index((s, "--phase", str(k))) for s in ("collect-terminals", "label-rollouts",
                                                               "fit-predictor")]
        assert order == sorted(order)
        assert plan.index(["train-residual", "--phase", str(k + 1),
                           "reward=foresight" if k + 1 < 3 else "reward=constant"]) < order[1]


def test_manifest_freshness(tmp_path):
    inp = tmp_path / "in.npz"
    inp.write_bytes(b"upstream v1")
    out = tmp_path / "stage"
    out.mkdir()
    cfg = {"ppo.lr": 3e-4, "phase": 2}
    assert not manifest.is_fresh(out, "train-residual", cfg, [inp])  # nothing made yet
    manifest.write(out, "train-residual", cfg, [inp], {"final_success": 0.5}, 1.0)
    assert manifest.is_fresh(out, "train-residual", cfg, [inp])
    assert not manifest.is_fresh(out, "train-residual", {**cfg, "ppo.lr": 1e-3}, [inp])  # config
    assert not manifest.is_fresh(out, "evaluate", cfg, [inp])  # another stage's directory
    inp.write_bytes(b"upstream v2")
    assert not manifest.is_fresh(out, "train-residual", cfg, [inp])  # input changed
    inp.write_bytes(b"upstream v1")
    assert manifest.is_fresh(out, "train-residual", cfg, [inp])
    (out / manifest.NAME).write_text("{ half-written")
    assert not manifest.is_fresh(out, "train-residual", cfg, [inp])  # corrupt: never trusted
    inp.unlink()
    manifest.write(out, "train-residual", cfg, [], None, None)
    assert json.loads((out / manifest.NAME).read_text())["inputs"] == {}
