"""MJX environments and accelerator point clouds (mjx_envs/python/afro_envs), on impl 'warp' on the CPU.

- A known scene (a box on a plane, seen by a camera straight above and one at an angle): every back-projected
  point lies on the plane or on the box's surface, and the box's top face is where its geometry puts it.
- The push task: batched reset and steps give finite observations, the hand follows the commanded direction,
  and a jitted rollout of the expert returns arrays of the documented shapes.
- The reference crop: on push, it keeps the table top and the object and drops everything below the table.
- The retaining wall round the table (metaworld's scene) can be left out, as the reference's bundled MetaWorld
  does: its points are gone from the cloud.
- render_sites: the target marker is drawn where metaworld moves its goal site, and the physics is unchanged.
- The depth equals MuJoCo's OpenGL renderer's (the reference's) pixel by pixel, the object's pixels included.

The first warp compile of a scene takes minutes on CPU; kernels are cached in ~/.cache/warp.
"""
from __future__ import annotations

import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "mjx_envs" / "python"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
from mujoco import mjx  # noqa: E402

from afro_envs import pointcloud, suite, tasks  # noqa: E402
from conftest import run_opengl_script  # noqa: E402
from afro_envs.metaworld_env import MetaWorldEnv, rotmat_to_quat_xyzw  # noqa: E402

BOX_HALF = (0.10, 0.05, 0.04)
BOX_CENTRE = (0.05, -0.02, 0.04)  # resting on the plane z = 0

SCENE = f"""
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1"/>
    <body name="box" pos="{' '.join(map(str, BOX_CENTRE))}">
      <freejoint/>
      <geom name="box" type="box" size="{' '.join(map(str, BOX_HALF))}"/>
    </body>
    <camera name="top" pos="0 0 1" xyaxes="1 0 0 0 1 0" fovy="50"/>
    <camera name="oblique" pos="0.6 -0.5 0.7" xyaxes="0.64 0.77 0 -0.45 0.37 0.81" fovy="55"/>
  </worldbody>
</mujoco>
"""


def _on_box_surface(p, tol):
    c, h = np.asarray(BOX_CENTRE), np.asarray(BOX_HALF)
    d = np.abs(p - c) - h  # <= 0 inside the box along each axis
    inside = np.all(d <= tol, axis=-1)
    on_face = np.any(np.abs(d) <= tol, axis=-1)
    return inside & on_face


@pytest.fixture(scope="module")
def box_scene():
    m = mujoco.MjModel.from_xml_string(SCENE)
    mx = mjx.put_model(m, impl="warp")
    d = mjx.make_data(m, impl="warp", naconmax=8, njmax=16)
    d = jax.jit(mjx.forward)(mx, d)  # positions only: the box rests where the scene puts it
    return m, mx, d


@pytest.mark.parametrize("cam_name", ["top", "oblique"])
def test_box_on_plane_points_lie_on_the_geometry(box_scene, cam_name):
    m, mx, d = box_scene
    # No crop (identity frame, unbounded box), no extent clipping beyond the scene.
    cam = pointcloud.CameraSpec(name=cam_name, pos=None, fovy=None, width=64, height=64, near=0.0, far=10.0,
                                crop_rotation=((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)),
                                crop_min=(-1e9, -1e9, -1e9), crop_max=(1e9, 1e9, 1e9), points=256)
    r = pointcloud.PointCloudRenderer(m, mx, 1, cam)
    batched = jax.jit(jax.vmap(lambda _: d))(jnp.arange(1))  # a batch of one world, as an env's reset makes
    depth, _ = jax.jit(r.depth)(batched)
    depth = np.asarray(depth[0])
    assert (depth > 0).mean() > 0.8, "the camera sees the scene"
    cid = r.cam_id
    pts = np.asarray(pointcloud.back_project(jnp.asarray(depth), r.rays, d.cam_xpos[cid], d.cam_xmat[cid]))
    pts = pts[depth > 0]
    tol = 2e-3
    on_plane = np.abs(pts[:, 2]) <= tol
    on_box = _on_box_surface(pts, tol)
    assert np.all(on_plane | on_box), f"{np.sum(~(on_plane | on_box))} points off the geometry"
    # The box's top face (z = 0.08) is seen, and over the box's footprint nothing is below it from above.
    top = np.abs(pts[:, 2] - 2 * BOX_HALF[2]) <= tol
    assert top.sum() > 20
    xy = np.abs(pts[top, :2] - np.asarray(BOX_CENTRE[:2]))
    assert np.all(xy <= np.asarray(BOX_HALF[:2]) + tol)
    # Farthest point sampling returns the requested number of points, all on the geometry.
    sampled = np.asarray(jax.jit(r.points)(jnp.asarray(depth)[None], batched)[0])
    assert sampled.shape == (256, 3)
    assert np.all((np.abs(sampled[:, 2]) <= tol) | _on_box_surface(sampled, tol))


def test_rotmat_to_quat_matches_scipy_sign_convention():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    for q in rng.normal(size=(200, 4)):
        q /= np.linalg.norm(q)
        r = Rotation.from_quat(q).as_matrix()
        want = Rotation.from_matrix(r).as_quat()
        got = np.asarray(rotmat_to_quat_xyzw(jnp.asarray(r, jnp.float32)))
        np.testing.assert_allclose(got, want, atol=1e-5)


@pytest.fixture(scope="module")
def push_env():
    return MetaWorldEnv(tasks.get("push"), batch=2, camera=pointcloud.CameraSpec())


def test_push_reset_and_steps(push_env):
    from brax.envs.wrappers.training import VmapWrapper

    env = VmapWrapper(push_env)
    s = jax.jit(env.reset)(jax.random.split(jax.random.key(3), 2))
    obs0 = np.asarray(s.obs)
    assert obs0.shape == (2, 39) and np.all(np.isfinite(obs0))
    np.testing.assert_allclose(obs0[:, :18], obs0[:, 18:36])  # the first previous frame is the current one
    lo, hi = np.array([-0.1, 0.6]), np.array([0.1, 0.7])
    assert np.all((obs0[:, 4:6] >= lo - 1e-6) & (obs0[:, 4:6] <= hi + 1e-6)), obs0[:, 4:6]
    assert np.all(np.linalg.norm(obs0[:, 4:6] - obs0[:, 36:38], axis=1) >= 0.15 - 1e-6)
    step = jax.jit(env.step)
    action = jnp.array([[1.0, 0.0, 0.0, -1.0], [0.0, 0.0, 1.0, -1.0]])
    for _ in range(3):
        s = step(s, action)
    obs = np.asarray(s.obs)
    assert np.all(np.isfinite(obs))
    moved = obs[:, :3] - obs0[:, :3]
    # The mocap moves 1 cm per step; the hand follows through the weld with a lag.
    assert moved[0, 0] > 0.005 and abs(moved[0, 0]) > 3 * np.abs(moved[0, 1:]).max(), moved  # +x commanded
    assert moved[1, 2] > 0.005 and abs(moved[1, 2]) > 3 * np.abs(moved[1, :2]).max(), moved  # +z commanded
    assert np.asarray(s.metrics["success"]).shape == (2,)


def test_reference_crop_keeps_the_table_top_and_the_object(push_env):
    env = push_env
    s = jax.jit(env.reset)(jax.random.key(0))
    batched = jax.jit(jax.vmap(lambda _: s.pipeline_state))(jnp.arange(1))
    r = pointcloud.PointCloudRenderer(env.mj_model, env.mjx_model, 1, pointcloud.CameraSpec(points=512))
    depth, _ = jax.jit(r.depth)(batched)
    pts = np.asarray(jax.jit(r.points)(depth, batched)[0])
    assert pts.shape == (512, 3)
    assert pts[:, 2].min() > -0.01, "nothing below the table top"
    obj = np.asarray(s.obs[4:7])
    assert (np.linalg.norm(pts - obj, axis=1) < 0.05).sum() >= 3, "the puck is in the cloud"


def _reset_cloud(env):
    s = jax.jit(env.reset)(jax.random.key(0))
    batched = jax.jit(jax.vmap(lambda _: s.pipeline_state))(jnp.arange(1))
    r = pointcloud.PointCloudRenderer(env.mj_model, env.mjx_model, 1, pointcloud.CameraSpec(points=512))
    depth, _ = jax.jit(r.depth)(batched)
    return np.asarray(jax.jit(r.points)(depth, batched)[0])


def _on_retaining_wall(pts):
    """Points on metaworld's retaining wall: above the table top and below the wall's 12 cm, at the table's edges
    (scene/basic_scene.xml: walls at x = +-0.69 and y = 0.6 -+ 0.39, 1 cm thick)."""
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    edge = (np.abs(x) > 0.675) | (y < 0.225) | (y > 0.975)
    return edge & (z > 0.005) & (z < 0.125)


def test_the_retaining_wall_can_be_left_out_as_the_reference_scene_does(push_env):
    no_wall = MetaWorldEnv(tasks.get("push"), batch=2, camera=pointcloud.CameraSpec(), retaining_wall=False)
    assert push_env.mj_model.ngeom - no_wall.mj_model.ngeom == 4  # the wall's four boxes
    assert mujoco.mj_name2id(no_wall.mj_model, mujoco.mjtObj.mjOBJ_BODY, "RetainingWall") == -1
    with_wall, without = _reset_cloud(push_env), _reset_cloud(no_wall)
    assert _on_retaining_wall(with_wall).mean() > 0.1, "metaworld's scene: the wall takes a share of the cloud"
    assert not _on_retaining_wall(without).any(), "no point where the wall was"
    # The points go elsewhere (table, robot, puck), so the cloud keeps its size.
    assert without.shape == with_wall.shape == (512, 3)
    with pytest.raises(ValueError, match="retaining_wall is a MetaWorld scene option"):
        suite.build("adroit-door", 1, points=0, retaining_wall=False)


def test_clouds_without_the_table_keep_the_object_and_drop_the_table_top():
    """The reference's crop floor lies at the table's lowest point, so about half of a 512-point cloud is table
    top (world z = 0); `table_in_cloud=False` raises it just above, and those points go to what stands on it."""

    def first_cloud(task, keep):
        s = suite.build(task, 1, points=512, table_in_cloud=keep)
        st = jax.jit(s.env.reset)(jax.random.key(0))
        batched = jax.jit(jax.vmap(lambda _: st.pipeline_state))(jnp.arange(1))
        r = pointcloud.PointCloudRenderer(s.env.mj_model, s.env.mjx_model, 1, s.camera)
        depth, _ = jax.jit(r.depth)(batched)
        return np.asarray(jax.jit(r.points)(depth, batched)[0]), np.asarray(st.obs[4:7]), s.camera

    with_table, obj, cam = first_cloud("sweep", True)
    without, obj_again, raised = first_cloud("sweep", False)
    np.testing.assert_array_equal(obj, obj_again)  # the same start: only the crop differs
    assert cam.crop_min[2] == -0.795 and raised.crop_min == (*cam.crop_min[:2], pointcloud.ABOVE_TABLE_CROP_Z)
    assert (with_table[:, 2] < 0.005).mean() > 0.4, "the reference's crop keeps the table top"
    assert without.shape == (512, 3) and without[:, 2].min() > 0.005, "no point on the table top"
    near = [(np.linalg.norm(c - obj, axis=1) < 0.05).sum() for c in (with_table, without)]
    assert near[1] > near[0] >= 3, f"the puck's points within 5 cm: {near}"
    with pytest.raises(ValueError, match="table_in_cloud is a MetaWorld crop option"):
        suite.build("adroit-door", 1, points=0, table_in_cloud=False)
    with pytest.raises(ValueError, match="already above the table top"):
        pointcloud.above_table(raised)


_GL_DEPTH = """
import numpy as np
m = mujoco.MjModel.from_binary_path(sys.argv[1])
states = np.load(sys.argv[2])
d = mujoco.MjData(m)
r = opengl_renderer(m, int(sys.argv[4]), int(sys.argv[5]))
r.enable_depth_rendering()
out = []
for i in range(states["qpos"].shape[0]):
    d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = states["qpos"][i], states["mocap_pos"][i], states["mocap_quat"][i]
    mujoco.mj_forward(m, d)
    r.update_scene(d, camera=int(sys.argv[6]))
    out.append(r.render())
np.save(sys.argv[3], np.stack(out))
"""


def _opengl_depth(m, data, cam, cam_id, tmp_path):
    """MuJoCo's OpenGL depth of each world of `data` (conftest.run_opengl_script: EGL or else OSMesa; the test
    is skipped without either unless AFRO_REQUIRE_GL is set)."""
    mujoco.mj_saveModel(m, str(tmp_path / "scene.mjb"), None)
    np.savez(tmp_path / "states.npz", qpos=np.asarray(data.qpos), mocap_pos=np.asarray(data.mocap_pos),
             mocap_quat=np.asarray(data.mocap_quat))
    out = tmp_path / "gl.npy"
    run_opengl_script(_GL_DEPTH, [str(tmp_path / "scene.mjb"), str(tmp_path / "states.npz"), str(out),
                                  str(cam.height), str(cam.width), str(cam_id)], tmp_path)
    return np.load(out).reshape(len(data.qpos), -1).astype(np.float64)


def test_depth_matches_mujocos_opengl_renderer_object_pixels_included(push_env, tmp_path):
    """The reference renders its clouds' depth with MuJoCo's OpenGL renderer (corner2 at 128 x 128); ours comes
    from MJX-Warp's ray tracer. On two push starts whose pucks lie apart, the two agree at nearly every pixel, and
    the pixels where the two starts differ (the two pucks, about 70 of 16,384) are the same in both renderers:
    our renderer shows the object as the reference's does. Skipped without an OpenGL context (EGL or OSMesa)."""
    from brax.envs.wrappers.training import VmapWrapper

    env = push_env
    state = jax.jit(VmapWrapper(env).reset)(jax.random.split(jax.random.key(11), 2))
    objects = np.asarray(state.obs[:, 4:7])
    assert np.linalg.norm(objects[0] - objects[1]) > 0.03, objects
    r = pointcloud.PointCloudRenderer(env.mj_model, env.mjx_model, 2, pointcloud.CameraSpec())
    ours = np.asarray(jax.jit(r.depth)(state.pipeline_state)[0], np.float64)
    gl = _opengl_depth(env.mj_model, state.pipeline_state, r.cam, r.cam_id, tmp_path)
    hit = ours > 0
    err = np.abs(gl - ours)[hit]
    # Measured (sweep and push, Mesa's OSMesa): median 0, 0.03 % of the hit pixels off by more than 1 cm.
    assert np.median(err) < 1e-4 and np.mean(err > 5e-3) < 0.01, (np.median(err), np.mean(err > 5e-3))
    moved_ours, moved_gl = (np.abs(x[0] - x[1]) > 5e-3 for x in (ours, gl))
    assert moved_ours.sum() >= 20, "the puck covers pixels in both starts"
    assert np.mean(moved_ours == moved_gl) > 0.999 and (moved_ours & moved_gl).sum() >= 0.9 * moved_ours.sum()
    # Each start's puck where that start's OpenGL depth has it (not the other start's).
    on_puck = np.abs(gl - ours)[:, moved_ours]
    assert np.median(on_puck) < 1e-4 and np.mean(on_puck > 5e-3) < 0.05, np.median(on_puck)


@pytest.mark.parametrize("task", ["sweep", "stick-push"])
def test_object_in_state_appends_the_observed_objects_position(task):
    """`object_in_state=True` (a diagnostic beyond the paper) ends agent_pos with the first observed object's
    position: metaworld's obs[4:7] at every step of an expert rollout, object moving or not, after the reference's
    nine values unchanged. stick-push's object is a body, sweep's a freely sliding puck the expert pushes."""
    from afro_loops.rollout import ExpertCollector  # pylint: disable=import-outside-toplevel

    plain = ExpertCollector(task, 2, points=0, steps=90).collect(seed=3, first=0)
    oracle_collector = ExpertCollector(task, 2, points=0, steps=90, object_in_state=True)
    oracle = oracle_collector.collect(seed=3, first=0)
    assert (oracle_collector.suite.agent_pos_dim, plain["agent_pos"].shape[-1]) == (12, 9)
    assert oracle["agent_pos"].shape == (2, 90, 12)
    np.testing.assert_array_equal(oracle["agent_pos"][..., :9], plain["agent_pos"])
    np.testing.assert_allclose(oracle["agent_pos"][..., 9:], oracle["obs"][..., 4:7], atol=1e-6)
    moved = np.linalg.norm(oracle["agent_pos"][:, -1, 9:] - oracle["agent_pos"][:, 0, 9:], axis=-1)
    assert moved.max() > 0.01, f"the expert moves the object in 90 steps: {moved}"
    with pytest.raises(ValueError, match="object_in_state is a MetaWorld state option"):
        suite.build("adroit-door", 1, points=0, object_in_state=True)


def test_render_sites_draws_the_target_marker_where_metaworld_moves_it_and_leaves_the_physics_alone():
    """metaworld moves its `goal` site to the task's target after every step (not at reset); the reference's
    OpenGL depth render draws sites, ours draws geoms, so render_sites adds a massless, collision-free copy."""
    from brax.envs.wrappers.training import VmapWrapper
    from afro_envs.metaworld_env import TARGET_MARKER

    cam = pointcloud.CameraSpec(points=2048)
    plain = MetaWorldEnv(tasks.get("push"), batch=1, camera=cam)
    marked = MetaWorldEnv(tasks.get("push"), batch=1, camera=cam, render_sites=True)
    assert np.array_equal(plain.mj_model.body_mass, marked.mj_model.body_mass[:plain.mj_model.nbody])
    marker = mujoco.mj_name2id(marked.mj_model, mujoco.mjtObj.mjOBJ_BODY, TARGET_MARKER)
    site = mujoco.mj_name2id(plain.mj_model, mujoco.mjtObj.mjOBJ_SITE, "goal")
    runs = []
    for env in (plain, marked):
        venv = VmapWrapper(env)
        s = jax.jit(venv.reset)(jax.random.split(jax.random.key(3), 1))
        at_reset = np.asarray(s.pipeline_state.xpos[0, marker]) if env is marked else None
        step = jax.jit(venv.step)
        xs = []
        for t in range(6):
            s = step(s, jnp.array([[0.5, 0.3, -0.2, 1.0 if t > 2 else -1.0]]))
            xs.append(np.asarray(s.pipeline_state.qpos[0]))
        runs.append((np.stack(xs), s, at_reset))
    (q_plain, _, _), (q_marked, s, at_reset) = runs
    np.testing.assert_array_equal(q_plain, q_marked)  # the copy never touches the physics
    # At reset the marker is where the scene puts the site; after a step, at the episode's goal.
    np.testing.assert_allclose(at_reset, plain.mj_model.site_pos[site], atol=1e-6)
    goal = np.asarray(s.info["goal"][0])
    assert np.abs(goal - plain.mj_model.site_pos[site]).max() > 0.01, "the goal moved away from the site's XML place"
    np.testing.assert_allclose(np.asarray(s.pipeline_state.xpos[0, marker]), goal, atol=1e-6)
    # And the depth render sees it: dense clouds with it have points on its 2 cm sphere, those without none.
    counts = []
    for env in (plain, marked):
        r = pointcloud.PointCloudRenderer(env.mj_model, env.mjx_model, 1, cam)
        ps = s.pipeline_state if env is marked else runs[0][1].pipeline_state
        depth, _ = jax.jit(r.depth)(ps)
        pts = np.asarray(jax.jit(r.points)(depth, ps)[0])
        # On the sphere's upper half, above the table top (z = 0) the goal sits 1-2 cm over.
        on_sphere = np.abs(np.linalg.norm(pts - goal, axis=1) - 0.02) < 0.004
        counts.append(int((on_sphere & (pts[:, 2] > goal[2] + 0.005)).sum()))
    assert counts[0] == 0 and counts[1] >= 2, counts


def test_expert_rollout_shapes():
    from afro_loops.rollout import ExpertCollector

    c = ExpertCollector("push", batch=2, points=64, steps=4)
    out = c.collect(seed=0, first=0)
    assert out["point_cloud"].shape == (2, 4, 64, 3)
    assert out["agent_pos"].shape == (2, 4, 9) and out["action"].shape == (2, 4, 4)
    assert out["reward"].shape == (2, 4) and out["success"].shape == (2, 4)
    # agent_pos starts with the hand position, which is the observation's first three entries.
    np.testing.assert_allclose(out["agent_pos"][..., :3], out["obs"][..., :3], atol=1e-6)
    # Episode i of a seed does not depend on the batch it ran in.
    again = ExpertCollector("push", batch=1, points=0, steps=2).collect(seed=0, first=1)
    np.testing.assert_allclose(again["obs"][0, 0], out["obs"][1, 0], atol=1e-5)


def test_unclipped_expert_actions_are_metaworlds_get_action_and_step_the_env_alike():
    """clip_actions=False records what metaworld's scripted policy returns (the reference records that), which
    the env clips to [-1, 1] before acting, so the episode is the clipped one step for step."""
    import warnings

    from afro_loops.rollout import ExpertCollector
    from metaworld.policies import ENV_POLICY_MAP

    # handle-press's gain of 25 takes its actions far outside [-1, 1] while the hand travels.
    clipped = ExpertCollector("handle-press", batch=1, points=0, steps=6).collect(seed=0, first=0)
    raw = ExpertCollector("handle-press", batch=1, points=0, steps=6, clip_actions=False).collect(seed=0, first=0)
    assert np.abs(raw["action"]).max() > 2.0
    np.testing.assert_allclose(raw["obs"], clipped["obs"], atol=1e-6)
    np.testing.assert_allclose(np.clip(raw["action"], -1, 1), clipped["action"], atol=1e-6)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # metaworld's `move` warns about actions outside [-1, 1]
        policy = ENV_POLICY_MAP["handle-press-v3"]()
        want = np.stack([policy.get_action(o.astype(np.float64)) for o in raw["obs"][0]])
    np.testing.assert_allclose(raw["action"][0], want, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="MetaWorld's scripted experts"):
        suite.expert_policy("adroit-door", lambda o: o, clip_actions=False)


def test_crop_frame_clouds_are_the_world_clouds_turned_into_the_crop_frame():
    """frame="crop" returns the same farthest-point-sampled points in the reference's crop frame: the world points
    taken back into corner2's camera frame (p_cam = R^T (p_world - t), the camera's pose from C MuJoCo) and turned
    by the crop rotation."""
    from afro_loops.rollout import ExpertCollector

    world = ExpertCollector("push", batch=1, points=64, steps=2).collect(seed=0, first=0)["point_cloud"]
    c = ExpertCollector("push", batch=1, points=64, steps=2, frame="crop")
    crop = c.collect(seed=0, first=0)["point_cloud"]
    m = c.env.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, c.camera.name)
    rot_cam, pos_cam = d.cam_xmat[cam].reshape(3, 3), d.cam_xpos[cam]
    expected = ((world - pos_cam) @ rot_cam) @ np.asarray(c.camera.crop_rotation).T
    np.testing.assert_allclose(crop, expected, atol=2e-4)
    assert c.camera_info()["frame"] == "crop"
    with pytest.raises(ValueError, match="unknown point frame `camera`"):
        pointcloud.CameraSpec(frame="camera")


def test_warp_module_loads_do_not_reach_the_terminal(capfd):
    """Importing afro_envs turns Warp's per-module load lines and banner off (Warp 1.18 prints them at its INFO
    log level): a kernel compiled and launched afterwards prints neither."""
    import afro_envs  # noqa: F401
    import warp as wp

    @wp.kernel
    def _double_for_quiet_check(x: wp.array(dtype=float)):
        i = wp.tid()
        x[i] = 2.0 * x[i]

    a = wp.array([1.0, 2.0], dtype=float, device="cpu")
    wp.launch(_double_for_quiet_check, dim=2, inputs=[a], device="cpu")
    assert a.numpy().tolist() == [2.0, 4.0]
    out, err = capfd.readouterr()
    # (Warp's warning that no CUDA driver is there stays: it says why the GPU is not used.)
    assert "load on device" not in out + err and "initialized" not in out + err, out + err
