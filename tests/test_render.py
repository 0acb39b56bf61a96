"""The JAX ray caster against MuJoCo's C ray caster (mujoco.mj_ray) on the same model and state."""

import jax
import jax.numpy as jp
import mujoco
import numpy as np
import pytest


@pytest.fixture(scope="module")
def scene(task):
    state = jax.jit(task.reset)(jax.random.PRNGKey(3))
    m, d = task.to_mujoco(state)
    return state, m, d


def _c_ray(m, d, origin, direction):
    gid = np.zeros(1, np.int32)
    dist = mujoco.mj_ray(m, d, origin, direction, None, 1, -1, gid)
    return dist, int(gid[0])


@pytest.mark.parametrize("cam", ["third", "wrist"])
def test_depth_and_colour_match_mj_ray(task, scene, cam):
    state, m, d = scene
    r = task.renderer
    cam_id = getattr(task.idx, f"{cam}_cam")
    size = jp.asarray(task.variant_geom_size)[state.variant]
    rgb, depth = jax.jit(r.render, static_argnums=2)(state.data, size, cam_id)
    rgb, depth = np.asarray(rgb).reshape(-1, 3), np.asarray(depth).reshape(-1)
    dirs = r._camera_rays(cam_id) @ d.cam_xmat[cam_id].reshape(3, 3).T
    origin = d.cam_xpos[cam_id]
    checked, hits, colours = 0, 0, 0
    for p in range(0, dirs.shape[0], 5):
        dist, gid = _c_ray(m, d, origin, dirs[p].astype(np.float64))
        # Rays grazing a silhouette may legitimately differ between float32 and float64:
        # skip a pixel only if a 1e-4 rad nudge changes which geom the C caster hits.
        nudged = {_c_ray(m, d, origin, dirs[p] + e)[1] for e in 1e-4 * np.eye(3)}
        if nudged != {gid}:
            continue
        checked += 1
        expect = dist if dist >= 0 else r.config.max_depth
        assert abs(depth[p] - expect) < 1e-3, (p, depth[p], expect)
        if gid >= 0:
            hits += 1
            # The geom's colour appears where the C caster says that geom is hit.
            base = m.geom_rgba[gid, :3] * 255
            shade = rgb[p] / np.maximum(base, 1)
            ok = np.allclose(shade, shade[0], atol=0.03) and r.config.ambient - 0.02 <= shade[0] <= 1.02
            colours += ok
    assert checked > 0.9 * len(range(0, dirs.shape[0], 5))
    assert hits > 0.5 * checked
    assert colours == hits


def test_cast_strategies_agree(task, scene):
    """The dense and the geom-by-geom ray cast are two schedules of the same arithmetic."""
    import dataclasses

    from frx.sim.render import Renderer

    state, _, _ = scene
    size = jp.asarray(task.variant_geom_size)[state.variant]
    out = {}
    for impl in ("dense", "loop"):
        r = Renderer(task.mj_model, dataclasses.replace(task.camera_config, cast=impl))
        out[impl] = jax.jit(r.render, static_argnums=2)(state.data, size, task.idx.third_cam)
    rgb_d, depth_d = map(np.asarray, out["dense"])
    rgb_l, depth_l = map(np.asarray, out["loop"])
    assert np.abs(depth_d - depth_l).max() < 1e-6
    assert (np.abs(rgb_d.astype(int) - rgb_l.astype(int)) <= 1).mean() == 1.0
    assert len(np.unique(rgb_l.reshape(-1, 3), axis=0)) > 5  # a real scene, not a blank frame
