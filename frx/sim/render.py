"""Batched RGB-D cameras by ray casting in JAX (planes and boxes, the primitives the scene uses).

MJX's own renderer needs MuJoCo Warp (~150 MB); `mjx.ray` loops over geoms one ray at a time.
Here every pixel ray is intersected with every visible geom, either as one dense [pixels, geoms]
test or geom by geom with a running nearest hit (see `CameraConfig.cast`). Depth is the distance
along the ray, the same quantity `mujoco.mj_ray` returns, so the C ray caster is the reference in the tests.
Shading: Lambert from one directional light plus ambient, no shadows.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jp
import mujoco
import numpy as np

_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    height: int = 64
    width: int = 64
    max_depth: float = 2.0  # depth written where a ray hits nothing
    ambient: float = 0.35
    light_dir: tuple[float, float, float] = (-0.3, 0.3, -1.0)  # direction light travels
    background: tuple[float, float, float] = (0.62, 0.72, 0.85)
    # Ray-cast strategy, same pixels either way: "dense" (one [pixels, geoms] test), "loop" (one
    # geom at a time, [pixels]-wide) or "auto" (dense on the CPU backend, loop elsewhere).
    cast: str = "auto"


class Renderer:
    """Static render setup for one MJ model: which geoms, their types and colours."""

    def __init__(self, mj_model: mujoco.MjModel, config: CameraConfig | None = None):
        self.config = config or CameraConfig()
        m = mj_model
        visible = np.nonzero(m.geom_rgba[:, 3] > 0)[0]
        bad = [mujoco.mjtGeom(t).name for t in m.geom_type[visible] if t not in (_PLANE, _BOX)]
        if bad:
            raise ValueError(f"renderer supports plane and box geoms only; model has {sorted(set(bad))}")
        self.geom_ids = visible  # numpy constants: safe to build inside a trace
        self.is_plane = m.geom_type[visible] == _PLANE
        self.rgb = np.asarray(m.geom_rgba[visible, :3], dtype=np.float32)
        self.cam_fovy = np.array(m.cam_fovy)
        ld = np.asarray(self.config.light_dir, dtype=np.float32)
        self.light = ld / np.linalg.norm(ld)

    def _camera_rays(self, cam_id: int) -> jax.Array:
        """Unit ray directions in the camera frame (MuJoCo cameras look along -z, y up)."""
        c = self.config
        t = np.tan(np.deg2rad(self.cam_fovy[cam_id]) / 2.0)
        ys = (1.0 - 2.0 * (np.arange(c.height) + 0.5) / c.height) * t
        xs = (2.0 * (np.arange(c.width) + 0.5) / c.width - 1.0) * t * c.width / c.height
        gx, gy = np.meshgrid(xs, ys)
        d = np.stack([gx, gy, -np.ones_like(gx)], -1).reshape(-1, 3)
        return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)

    def _cast_loop(self, geom_xpos, geom_xmat, geom_size, origin, dirs):
        """`cast` as one pass per geom with a running nearest hit, so every intermediate is [P]-shaped and
        XLA fuses the whole cast into a few kernels. (A dense [P, G, 3] formulation materialises
        gigabytes at thousands of envs and ran ~100x below the arithmetic bound on an H100.)
        """
        pos = geom_xpos[self.geom_ids]  # [G, 3]
        mat = geom_xmat[self.geom_ids].reshape(-1, 3, 3)  # [G, 3, 3]
        size = geom_size[self.geom_ids]
        n_rays = dirs.shape[0]
        best_t = jp.full((n_rays,), jp.inf, dirs.dtype)
        best_g = jp.zeros((n_rays,), jp.int32)
        best_n = jp.zeros((n_rays, 3), dirs.dtype)
        for i, is_plane in enumerate(self.is_plane):
            r = mat[i]
            o_l = r.T @ (origin - pos[i])  # ray origin in the geom's frame
            d_l = dirs @ r  # [P, 3] = R^T d per ray
            inv = 1.0 / jp.where(jp.abs(d_l) < 1e-12, 1e-12, d_l)
            if is_plane:
                # z = 0 in its frame, front face only, bounded by size[:2] when those are > 0.
                t = -o_l[2] * inv[:, 2]
                p_xy = o_l[None, :2] + t[:, None] * d_l[:, :2]
                in_rect = jp.all((size[i, :2] <= 0) | (jp.abs(p_xy) <= size[i, :2]), -1)
                hit = (d_l[:, 2] < -1e-9) & (t >= 0.0) & in_rect
                normal = jp.broadcast_to(r[:, 2], (n_rays, 3))
            else:
                # Slab test; a ray starting inside the box reports its exit face.
                t1 = (-size[i] - o_l) * inv
                t2 = (size[i] - o_l) * inv
                tmin = jp.minimum(t1, t2)
                t_near = jp.max(tmin, -1)
                t_far = jp.min(jp.maximum(t1, t2), -1)
                hit = t_far >= jp.maximum(t_near, 0.0)
                t = jp.where(t_near >= 0.0, t_near, t_far)
                axis = jp.argmax(tmin, -1)
                sign = -jp.sign(jp.take_along_axis(d_l, axis[:, None], -1))
                normal = r.T[axis] * sign  # column `axis` of R, facing the ray
            closer = hit & (t < best_t)
            best_t = jp.where(closer, t, best_t)
            best_g = jp.where(closer, i, best_g)
            best_n = jp.where(closer[:, None], normal, best_n)
        return best_t, best_g, best_n

    def _cast_dense(self, geom_xpos, geom_xmat, geom_size, origin, dirs):
        """`cast` as one dense [P, G] slab test (faster on the CPU backend)."""
        pos = geom_xpos[self.geom_ids]  # [G, 3]
        mat = geom_xmat[self.geom_ids].reshape(-1, 3, 3)  # [G, 3, 3]
        size = geom_size[self.geom_ids]
        # Ray in each geom's frame: o_l = R^T (o - p), d_l = R^T d.
        o_l = jp.einsum("gji,gj->gi", mat, origin[None] - pos)  # [G, 3]
        d_l = jp.einsum("gji,pj->pgi", mat, dirs)  # [P, G, 3]
        safe = jp.where(jp.abs(d_l) < 1e-12, 1e-12, d_l)
        inv = 1.0 / safe
        # Box: slab test.
        t1 = (-size[None] - o_l[None]) * inv
        t2 = (size[None] - o_l[None]) * inv
        tmin = jp.minimum(t1, t2)
        tmax = jp.maximum(t1, t2)
        t_near = jp.max(tmin, -1)
        t_far = jp.min(tmax, -1)
        box_hit = (t_far >= jp.maximum(t_near, 0.0))
        box_t = jp.where(t_near >= 0.0, t_near, t_far)  # origin inside: exit face
        box_axis = jp.argmax(tmin, -1)
        # Plane: z = 0 in its frame, front face only, bounded by size[:2] when those are > 0.
        pz = -o_l[None, :, 2] * inv[..., 2]
        p_xy = o_l[None, :, :2] + pz[..., None] * d_l[..., :2]
        in_rect = jp.all((size[None, :, :2] <= 0) | (jp.abs(p_xy) <= size[None, :, :2]), -1)
        plane_hit = (d_l[..., 2] < -1e-9) & (pz >= 0.0) & in_rect
        hit = jp.where(self.is_plane[None], plane_hit, box_hit)
        t = jp.where(hit, jp.where(self.is_plane[None], pz, box_t), jp.inf)
        g = jp.argmin(t, -1)  # [P]
        dist = jp.take_along_axis(t, g[:, None], -1)[:, 0]
        # Normal in the hit geom's frame, then to world.
        ax = jp.take_along_axis(box_axis, g[:, None], -1)[:, 0]
        dl_hit = jp.take_along_axis(d_l, g[:, None, None], 1)[:, 0]
        sign = -jp.sign(jp.take_along_axis(dl_hit, ax[:, None], -1)[:, 0])
        n_local = jax.nn.one_hot(ax, 3) * sign[:, None]
        n_local = jp.where(jp.asarray(self.is_plane)[g][:, None], jp.array([0.0, 0.0, 1.0]), n_local)
        normal = jp.einsum("pij,pj->pi", mat[g], n_local)
        return dist, g, normal

    def cast(self, geom_xpos, geom_xmat, geom_size, origin, dirs):
        """Distance, geom index (into visible geoms) and world normal for rays [P, 3]."""
        impl = self.config.cast
        if impl == "auto":
            impl = "dense" if jax.default_backend() == "cpu" else "loop"
        fn = self._cast_dense if impl == "dense" else self._cast_loop
        return fn(geom_xpos, geom_xmat, geom_size, origin, dirs)

    def render(self, data, geom_size: jax.Array, cam_id: int) -> tuple[jax.Array, jax.Array]:
        """RGB uint8 [H, W, 3] and depth float32 [H, W] for one env and one camera."""
        with jax.named_scope("render"):  # frx.profiling's name for this work
            return self._render(data, geom_size, cam_id)

    def _render(self, data, geom_size: jax.Array, cam_id: int) -> tuple[jax.Array, jax.Array]:
        c = self.config
        origin = data.cam_xpos[cam_id]
        rot = data.cam_xmat[cam_id].reshape(3, 3)
        dirs = self._camera_rays(cam_id) @ rot.T
        dist, g, normal = self.cast(data.geom_xpos, data.geom_xmat, geom_size, origin, dirs)
        miss = ~jp.isfinite(dist)
        lambert = jp.clip(-(normal @ self.light), 0.0, 1.0)
        shade = c.ambient + (1.0 - c.ambient) * lambert
        rgb = jp.asarray(self.rgb)[g] * shade[:, None]
        rgb = jp.where(miss[:, None], jp.asarray(c.background), rgb)
        depth = jp.where(miss, c.max_depth, dist)
        img = jp.clip(rgb * 255.0 + 0.5, 0, 255).astype(jp.uint8)
        return img.reshape(c.height, c.width, 3), depth.reshape(c.height, c.width).astype(jp.float32)
