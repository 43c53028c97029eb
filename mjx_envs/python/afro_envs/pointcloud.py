"""Point clouds on the accelerator: depth from MJX's Warp renderer (BVH ray tracing, meshes included), back-
projection through the camera, the reference crop box and farthest point sampling, batched over environments.

Camera model (mujoco_warp's): a pinhole looking down -z with y up; pixel (i, j) (row, column) has the ray
((2 (j + 0.5) / W - 1) tan(fovy / 2) aspect, (1 - 2 (i + 0.5) / H) tan(fovy / 2), -1) in the camera frame, and
depth is planar (distance along the optical axis; 0 where the ray hits nothing).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx


def _rx(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


WORLD, CROP = "world", "crop"
FRAMES = (WORLD, CROP)


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """Which camera renders, where it is moved to, and how its points are cropped and sampled.

    The crop works in a reference frame: p_ref = crop_rotation @ p_cam + crop_offset, p_cam in MuJoCo's camera
    frame; a point is kept if crop_min <= p_ref <= crop_max. The defaults are MetaWorld's (corner2); Adroit's
    presets are `adroit_env.camera_for(task)`. Points are returned in the world frame (`frame = "world"`) or in
    that crop frame (`frame = "crop"`, where the reference stores them); both are rigid motions of the camera
    frame, so farthest point sampling picks the same points either way.
    """

    name: str = "corner2"
    pos: tuple[float, float, float] | None = (0.6, 0.295, 0.8)  # the reference moves corner2 here
    fovy: float | None = 60.0
    width: int = 128
    height: int = 128
    near: float = 0.1  # clip distances as fractions of the model extent (MuJoCo's convention)
    far: float = 1.5
    # Crop box in the reference frame: camera-frame points (MuJoCo's: x right, y up, looking down -z) rotated by
    # Rx(-61.4 deg) Ry(-7 deg), which levels corner2's view (DP3/AFRO's MetaWorld frame; measured here: this box
    # keeps the table top and everything on it, and drops the floor and walls).
    crop_rotation: tuple[tuple[float, ...], ...] = tuple(tuple(float(v) for v in row) for row in _rx(-61.4) @ _ry(-7.0))
    crop_min: tuple[float, float, float] = (-0.5, -1.5, -0.795)  # z: the table top's lowest point (it stays in)
    crop_max: tuple[float, float, float] = (1.0, -0.4, 100.0)
    points: int = 512
    # Re-aim: orientation (w, x, y, z) relative to the world body, set with `pos` (None: the scene's).
    quat: tuple[float, float, float, float] | None = None
    # The scene lacks this camera: `add_camera` puts it on the world body of the MjSpec (needs pos and quat).
    add: bool = False
    crop_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    frame: str = WORLD  # the frame of the returned points: WORLD or CROP

    def __post_init__(self):
        if self.frame not in FRAMES:
            raise ValueError(f"unknown point frame `{self.frame}` (frames: {', '.join(FRAMES)})")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# The table top spans crop-frame z -0.795 to -0.784 across corner2's view (MetaWorld's first frames, measured
# here), so the reference's bound keeps it; a floor just above it leaves only what stands on the table.
ABOVE_TABLE_CROP_Z = -0.780


def above_table(cam: CameraSpec) -> CameraSpec:
    """`cam` with its crop floor raised above MetaWorld's table top (beyond the reference, which keeps it)."""
    if cam.crop_min[2] >= ABOVE_TABLE_CROP_Z:
        raise ValueError(f"the crop floor z = {cam.crop_min[2]} is already above the table top "
                         f"(z = {ABOVE_TABLE_CROP_Z}): not MetaWorld's corner2 crop")
    return dataclasses.replace(cam, crop_min=(cam.crop_min[0], cam.crop_min[1], ABOVE_TABLE_CROP_Z))


def add_camera(spec: mujoco.MjSpec, cam: CameraSpec) -> None:
    """Adds the spec's camera to the world body of `spec` (before compiling) when `cam.add` is set."""
    if not cam.add:
        return
    if spec.camera(cam.name) is not None:
        raise ValueError(f"camera `{cam.name}` is already in the scene: place it (add=False) instead of adding it")
    if cam.pos is None or cam.quat is None:
        raise ValueError(f"camera `{cam.name}`: adding a camera needs both pos and quat")
    kw = {} if cam.fovy is None else {"fovy": cam.fovy}  # MuJoCo's default fovy (45) otherwise
    spec.worldbody.add_camera(name=cam.name, pos=list(cam.pos), quat=list(cam.quat), **kw)


def place_camera(m: mujoco.MjModel, cam: CameraSpec) -> int:
    """Moves and re-aims the named camera in `m` as the spec says; returns its id."""
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cam.name)
    if cid < 0:
        names = [m.camera(i).name for i in range(m.ncam)]
        hint = " (add=True cameras are added by the environment's load_model)" if cam.add else ""
        raise KeyError(f"no camera `{cam.name}` in the scene (cameras: {', '.join(names)}){hint}")
    if cam.pos is not None:
        m.cam_pos[cid] = cam.pos
    if cam.quat is not None:
        q = np.asarray(cam.quat, np.float64)
        m.cam_quat[cid] = q / np.linalg.norm(q)  # the compiler normalises quaternions; do the same
    if cam.fovy is not None:
        m.cam_fovy[cid] = cam.fovy
    return int(cid)


def pixel_rays(cam: CameraSpec, fovy: float) -> np.ndarray:
    """Camera-frame directions [H * W, 3] scaled so that z = -1 (multiply by planar depth to get points)."""
    t = math.tan(math.radians(fovy) / 2)
    aspect = cam.width / cam.height
    j = (np.arange(cam.width) + 0.5) / cam.width
    i = (np.arange(cam.height) + 0.5) / cam.height
    x = (2 * j - 1) * t * aspect
    y = (1 - 2 * i) * t
    xx, yy = np.meshgrid(x, y)  # row-major: pixel (i, j) at index i * W + j
    return np.stack([xx.ravel(), yy.ravel(), -np.ones(xx.size)], axis=-1)


def camera_points(depth: jax.Array, rays: jax.Array) -> jax.Array:
    """Camera-frame points [P, 3] from planar depth [P] (0 = miss) along camera rays [P, 3]."""
    return rays * depth[:, None]


def to_world(local: jax.Array, cam_xpos: jax.Array, cam_xmat: jax.Array) -> jax.Array:
    return cam_xpos + local @ cam_xmat.reshape(3, 3).T


def back_project(depth: jax.Array, rays: jax.Array, cam_xpos: jax.Array, cam_xmat: jax.Array) -> jax.Array:
    """World points [P, 3] from planar depth [P] (0 = miss) along camera rays [P, 3]."""
    return to_world(camera_points(depth, rays), cam_xpos, cam_xmat)


def farthest_point_sample(points: jax.Array, valid: jax.Array, k: int) -> jax.Array:
    """Indices [k] of farthest point sampling over the valid points (start: the first valid one). With fewer
    than k valid points the rest repeat chosen ones (DP3's reference pads with zero points instead; repeats keep
    every point on the scene, and a fixed k keeps shapes static)."""
    # The coordinates as three separate rows: each pass then streams three contiguous arrays, which XLA's CPU
    # backend runs about 5x faster than [N, 3] rows (same indices; 10 clouds of 16,384 points to 512 on two
    # cores: 111 against 593 ms).
    x, y, z = points[:, 0], points[:, 1], points[:, 2]

    def dist_to(i):
        return (x - x[i]) ** 2 + (y - y[i]) ** 2 + (z - z[i]) ** 2

    first = jnp.argmax(valid).astype(jnp.int32)
    # Invalid points start at -inf and stay there (min with a distance keeps -inf), so they are never chosen.
    dist = jnp.where(valid, jnp.array(jnp.inf, points.dtype), -jnp.inf)

    def body(i, carry):
        idx, dist = carry
        dist = jnp.minimum(dist, dist_to(idx[i - 1]))
        return idx.at[i].set(jnp.argmax(dist).astype(jnp.int32)), dist

    idx = jnp.zeros(k, jnp.int32).at[0].set(first)
    idx, _ = jax.lax.fori_loop(1, k, body, (idx, dist))
    return idx


class PointCloudRenderer:
    """Renders `nworld` environments' point clouds in one call (the Warp render context has a fixed world count)."""

    def __init__(self, mj_model: mujoco.MjModel, mjx_model, nworld: int, cam: CameraSpec = CameraSpec(),
                 devices: list[str] | None = None):
        """`mj_model` / `mjx_model`: the environment's models, with the camera already placed (`place_camera`
        before `mjx.put_model`, as MetaWorldEnv does when given a camera). `devices`: Warp devices to create a
        render context of `nworld` worlds on each (sharded rollouts, `sharding.render_devices`; None: Warp's
        default device)."""
        self.cam = cam
        self.cam_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, cam.name)
        if self.cam_id < 0:
            raise KeyError(f"no camera `{cam.name}` in the model: build the environment with this CameraSpec")
        placed = cam.pos is None or np.allclose(mj_model.cam_pos[self.cam_id], cam.pos)
        if cam.quat is not None:
            q = np.asarray(cam.quat) / np.linalg.norm(cam.quat)
            placed = placed and np.allclose(mj_model.cam_quat[self.cam_id], q)
        if not placed:
            raise ValueError(f"camera `{cam.name}` is not placed: build the environment with this CameraSpec")
        ncam = mj_model.ncam
        self.ctx = mjx.create_render_context(
            mj_model,
            nworld=nworld,
            devices=devices,
            cam_res=(cam.width, cam.height),
            render_rgb=[False] * ncam,
            render_depth=[i == self.cam_id for i in range(ncam)],
            cam_active=[i == self.cam_id for i in range(ncam)],
            use_textures=False,
            use_shadows=False,
        )
        self.mjx_model = mjx_model
        self.rays = jnp.asarray(pixel_rays(cam, float(mj_model.cam_fovy[self.cam_id])), jnp.float32)
        extent = float(mj_model.stat.extent)
        self.near, self.far = cam.near * extent, cam.far * extent
        self.nworld = nworld

    def depth(self, data) -> tuple[jax.Array, object]:
        """Planar depth [nworld, H * W] for batched `data`; returns the updated data (render token)."""
        from mujoco.mjx._src import render_util  # pylint: disable=import-outside-toplevel

        rc = self.ctx.pytree()

        def one(d):
            d = mjx.refit_bvh(self.mjx_model, d, rc)
            _, depth, d = mjx.render(self.mjx_model, d, rc)
            return depth, d

        raw, data = jax.vmap(one)(data)
        # Unscaled depth: get_depth divides by depth_scale and clips to [0, 1], so pass a scale above `far`.
        scale = 10.0 * self.far
        # Only this camera is active, so its buffer is the first (get_depth indexes active cameras).
        d = render_util.get_depth(rc, 0, raw, scale)[..., 0] * scale
        return d.reshape(d.shape[0], -1), data

    def points(self, depth: jax.Array, data) -> jax.Array:
        """[nworld, k, 3] points in `cam.frame` (world or crop), cropped in the crop frame and farthest-point
        sampled."""
        rot = jnp.asarray(self.cam.crop_rotation, jnp.float32)
        offset = jnp.asarray(self.cam.crop_offset, jnp.float32) if any(self.cam.crop_offset) else None
        lo, hi = jnp.asarray(self.cam.crop_min), jnp.asarray(self.cam.crop_max)

        def one(dep, xpos, xmat):
            local = camera_points(dep, self.rays)
            pts = to_world(local, xpos, xmat)
            ref = local @ rot.T  # the crop is in the camera frame turned by the reference rotation
            if offset is not None:  # (left out when zero, so MetaWorld's crop stays exactly what it was)
                ref = ref + offset
            valid = (dep > self.near) & (dep < self.far) & jnp.all((ref >= lo) & (ref <= hi), axis=-1)
            idx = farthest_point_sample(pts, valid, self.cam.points)
            return (ref if self.cam.frame == CROP else pts)[idx]

        return jax.vmap(one)(depth, data.cam_xpos[:, self.cam_id], data.cam_xmat[:, self.cam_id])
