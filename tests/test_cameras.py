"""What the two cameras see at 64 x 64, on the session's smoke demonstrations (the expert's own
states), ray by ray with MuJoCo's C ray caster (tests/test_render.py checks the JAX renderer
against it pixel by pixel). A policy can only place what its cameras resolve: these pin the
framing the base and residual policies rely on."""

import mujoco
import numpy as np
import pytest

from frx.sim.wrench_task import WrenchTask

SIDE = 64


@pytest.fixture(scope="module")
def scene(smoke_upstream):
    with np.load(smoke_upstream / "demos" / "demos.npz") as z:
        rec = {k: z[k] for k in ("qpos", "phase", "done", "variant", "bolt_pos", "mocap_pos", "mocap_quat")}
    return WrenchTask(), rec


def _hits(task: WrenchTask, rec: dict, t: int, ep: int, cam: str) -> np.ndarray:
    """[SIDE, SIDE] geom id each pixel's ray hits first (-1: none) in demo frame (t, ep)."""
    m = task.mj_model
    v = int(rec["variant"][ep])
    m.geom_size[:], m.geom_pos[:] = task.variant_geom_size[v], task.variant_geom_pos[v]
    m.body_pos[task.idx.bolt_body] = rec["bolt_pos"][ep]
    d = mujoco.MjData(m)
    d.qpos[:] = rec["qpos"][t, ep]
    d.mocap_pos[:], d.mocap_quat[:] = rec["mocap_pos"][ep], rec["mocap_quat"][ep]
    mujoco.mj_forward(m, d)
    c = getattr(task.idx, f"{cam}_cam")
    assert task.camera_config.height == task.camera_config.width == SIDE
    dirs = task.renderer._camera_rays(c) @ d.cam_xmat[c].reshape(3, 3).T
    gid, out = np.zeros(1, np.int32), np.empty(len(dirs), int)
    for i, ray in enumerate(dirs.astype(np.float64)):
        mujoco.mj_ray(m, d, d.cam_xpos[c], ray, None, 1, -1, gid)
        out[i] = gid[0]
    return out.reshape(SIDE, SIDE)


def _ids(task: WrenchTask, *names: str) -> list[int]:
    return [mujoco.mj_name2id(task.mj_model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names]


def test_wrist_camera_sees_the_slot_on_the_nut(scene):
    """At every expert INSERT's terminal state (slot seated on the nut) the wrist camera sees the
    jaws and the nut between them. A camera behind the fingers saw the nut through the 12 mm gap
    between them: 0-2 pixels of it (median 2 over 16 paper-scale demos), where this framing gives
    18-40 (and 104-130 of the jaws, against 8-12)."""
    task, rec = scene
    nut = _ids(task, *[f"nut_{i}" for i in range(3)], *[f"nut_t{i}" for i in range(3)])
    jaws = _ids(task, "jaw_l", "jaw_r", "jaw_back")
    seated = [(int(np.argmax(rec["phase"][:, e] == 2)), e) for e in range(rec["phase"].shape[1])
              if (rec["phase"][:, e] == 2).any()]
    assert len(seated) >= 2, "the smoke expert should finish INSERT"
    for t, e in seated:
        h = _hits(task, rec, t, e, "wrist")
        assert np.isin(h, nut).sum() >= 12, (e, np.isin(h, nut).sum())
        assert np.isin(h, jaws).sum() >= 60, (e, np.isin(h, jaws).sum())


def test_third_camera_frames_the_workspace(scene):
    """Over the expert's episodes (every 10th frame), the hand, the handle, the holder and the
    bolt's flange are always in the third-person view and never cut by its border."""
    task, rec = scene
    groups = {"palm": _ids(task, "palm"), "handle": _ids(task, "handle"),
              "holder": _ids(task, "cradle_a", "cradle_b"), "flange": _ids(task, "flange")}
    border = np.ones((SIDE, SIDE), bool)
    border[1:-1, 1:-1] = False
    frames = 0
    for e in range(rec["phase"].shape[1]):
        for t in range(0, int((~rec["done"][:, e]).sum()), 10):
            h = _hits(task, rec, t, e, "third")
            frames += 1
            for name, ids in groups.items():
                px = np.isin(h, ids)
                assert px.any(), (name, t, e)
                assert not (px & border).any(), (name, "at the border", t, e)
    assert frames >= 20
