"""Adroit point clouds (the reference's cameras and crops), expert rollouts and the policy evaluator on Adroit,
on impl 'warp' on the CPU.

- Cameras: door's added 'top' camera sits where the reference's scene puts it (pos (0, 0, 1.5), orientation
  Rz(3.14) from its euler), pen's vil_camera is moved to (0, -0.8, 0.8); C MuJoCo's camera pose is the check.
- Depth against C MuJoCo: rays cast with mj_ray from the camera through pixel centres, on the native model and
  data at the same state, hit at the depth MJX rendered; and MuJoCo's OpenGL renderer (the reference's, headless
  through EGL) gives the same depth image, translucent geoms (the pen, its goal) included.
- The crop: p_ref recomputed from the world points with the reference's formula (p_ref = T R0 p_cam + offset,
  written out here) is inside the box; every point is above the table; 512 points; the cloud has points on the
  hand and on the door handle / the pen; the ground the camera also sees is cut away.
- The collector: records of the documented shapes, agent_pos = qpos[4:-2] (door) / qpos[:-6] (pen), and (door,
  replayed through the env with the recorded actions) the recorded success is goal_achieved after each step.
- The evaluator: sizes from the task, the final-step success rule, against a replay of the executed actions.

One collector per task (batch 2, 3 steps) and one evaluator (pen, no rendering) are compiled for the file.
"""
from __future__ import annotations

import math
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "mjx_envs" / "python"))

pytest.importorskip("gymnasium_robotics")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
from brax.envs.wrappers.training import VmapWrapper  # noqa: E402

from afro_envs import adroit_env, pointcloud, suite  # noqa: E402
from afro_loops.evaluate import PolicyEvaluator  # noqa: E402
from afro_loops.rollout import ExpertCollector, episode_keys  # noqa: E402
from conftest import run_opengl_script  # noqa: E402

BATCH, STEPS, SEED = 2, 3, 0
NU = {"adroit-door": 28, "adroit-pen": 24}
OBS = {"adroit-door": 39, "adroit-pen": 45}


def _rx(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rz(rad):
    c, s = math.cos(rad), math.sin(rad)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# The reference's crop, written out from its description: camera-frame points rotated by camera 0's orientation
# (Rx(45 deg)), then T and an offset per task; kept where lo < p_ref < hi.
C45 = math.cos(math.radians(45))
REF = {
    "adroit-door": dict(T=np.array([[1, 0, 0], [0, C45, C45], [0, -C45, C45]]), offset=np.array([0, 0, 1.0]),
                        lo=np.array([-10, -10, -0.499]), hi=np.array([10, 10, 10.0]), table=0.001),
    "adroit-pen": dict(T=np.eye(3), offset=np.zeros(3), lo=np.array([-10, -10, -0.79]), hi=np.array([10, 10, 10.0]),
                       table=0.01),
}


def linear_expert(nu):
    """A fixed jittable map obs -> action in [-1, 1] (the hand moves, deterministically)."""
    def act(obs):
        w = 0.3 * jnp.sin(jnp.arange(nu)[:, None] * 0.7 + jnp.arange(obs.shape[0])[None, :] * 1.3)
        return jnp.tanh(w @ obs + 0.5 * jnp.cos(jnp.arange(nu) * 0.9))
    return act


def _native(m, p, b):
    """C MuJoCo data of world b of the batched MJX state p (positions only)."""
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = np.asarray(p.qpos[b]), np.asarray(p.qvel[b])
    d.mocap_pos[:], d.mocap_quat[:] = np.asarray(p.mocap_pos[b]), np.asarray(p.mocap_quat[b])
    mujoco.mj_forward(m, d)
    return d


# -- cameras (no MJX compile) --------------------------------------------------------------------------------------

def test_cameras_sit_where_the_reference_scenes_put_them():
    door = adroit_env.get("adroit-door")
    plain = adroit_env.load_model(door)
    assert mujoco.mj_name2id(plain, mujoco.mjtObj.mjOBJ_CAMERA, "top") < 0, "gymnasium-robotics' door has no top"
    m = adroit_env.load_model(door, adroit_env.camera_for("adroit-door"))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    top = m.camera("top").id
    np.testing.assert_allclose(d.cam_xpos[top], [0, 0, 1.5], atol=1e-12)
    np.testing.assert_allclose(d.cam_xmat[top].reshape(3, 3), _rz(3.14), atol=1e-6)  # euler (0, 0, 3.14)
    assert m.cam_fovy[top] == 45.0
    assert (m.nq, m.nbody, m.ngeom) == (plain.nq, plain.nbody, plain.ngeom), "a camera changes nothing else"

    pen = adroit_env.get("adroit-pen")
    plain = adroit_env.load_model(pen)
    vil = plain.camera("vil_camera").id
    np.testing.assert_allclose(plain.cam_pos[vil], [0, -1.2, 1.2])
    m = adroit_env.load_model(pen, adroit_env.camera_for("adroit-pen"))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.cam_xpos[vil], [0, -0.8, 0.8], atol=1e-12)
    np.testing.assert_allclose(d.cam_xmat[vil].reshape(3, 3), _rx(45), atol=1e-5)
    assert m.ncam == plain.ncam


def test_camera_spec_errors_name_the_cause():
    door = adroit_env.get("adroit-door")
    with pytest.raises(ValueError, match="already in the scene"):
        adroit_env.load_model(door, pointcloud.CameraSpec(name="fixed", pos=(0, 0, 1), quat=(1, 0, 0, 0), add=True))
    with pytest.raises(ValueError, match="needs both pos and quat"):
        adroit_env.load_model(door, pointcloud.CameraSpec(name="new", pos=(0, 0, 1), add=True))
    with pytest.raises(KeyError, match="no camera `top`"):
        pointcloud.place_camera(adroit_env.load_model(door), adroit_env.camera_for("adroit-door"))
    with pytest.raises(KeyError, match="unknown Adroit task"):
        adroit_env.camera_for("adroit-hammer")


def test_expert_is_required_for_adroit_and_refused_for_metaworld():
    with pytest.raises(ValueError, match="no scripted expert: pass expert="):
        ExpertCollector("adroit-door", 1, steps=1)
    with pytest.raises(ValueError, match="scripted MetaWorld expert"):
        ExpertCollector("push", 1, steps=1, expert=lambda o: o)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ExpertCollector("adroit-pen", 1, steps=1, expert="/nonexistent/expert.safetensors")
    with pytest.raises(KeyError, match="unknown task `adroit-hammer`"):
        ExpertCollector("adroit-hammer", 1, steps=1)


def test_episode_success_rules():
    flags = jnp.array([[False, False, True], [True, False, False], [False, False, True]])  # [T=3, B=3]
    np.testing.assert_array_equal(np.asarray(suite.episode_success(flags, suite.ANY)), [True, False, True])
    np.testing.assert_array_equal(np.asarray(suite.episode_success(flags, suite.FINAL)), [False, False, True])
    with pytest.raises(ValueError, match="unknown success rule"):
        suite.episode_success(flags, "most")


# -- collector, rendering ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module", params=["adroit-door", "adroit-pen"])
def collected(request):
    task = request.param
    c = ExpertCollector(task, BATCH, points=512, steps=STEPS, expert=linear_expert(NU[task]))
    out = c.collect(seed=SEED, first=0)
    # The same reset the collector's episodes start from, rendered on its renderer.
    state = jax.jit(VmapWrapper(c.env).reset)(episode_keys(SEED, 0, BATCH))
    depth, d = jax.jit(c.renderer.depth)(state.pipeline_state)
    pts = jax.jit(c.renderer.points)(depth, d)
    return task, c, out, state, np.asarray(depth), np.asarray(pts)


def test_collector_records(collected):
    task, c, out, state, _, _ = collected
    nu = NU[task]
    assert out["point_cloud"].shape == (BATCH, STEPS, 512, 3)
    assert out["agent_pos"].shape == (BATCH, STEPS, 24)
    assert out["action"].shape == (BATCH, STEPS, nu) and out["obs"].shape == (BATCH, STEPS, OBS[task])
    assert out["reward"].shape == out["success"].shape == (BATCH, STEPS)
    assert c.dt == pytest.approx(0.02)  # 2 upstream steps of 5 x 0.002 s
    # agent_pos is upstream's slice of qpos; the observation starts with qpos[1:-2] (door) / qpos[:-6] (pen).
    q0 = np.asarray(state.pipeline_state.qpos)
    want0 = q0[:, 4:-2] if task == "adroit-door" else q0[:, :-6]
    np.testing.assert_array_equal(out["agent_pos"][:, 0], want0)
    obs_slice = out["obs"][..., 3:27] if task == "adroit-door" else out["obs"][..., :24]
    np.testing.assert_array_equal(out["agent_pos"], obs_slice)
    assert np.abs(out["agent_pos"][:, -1] - out["agent_pos"][:, 0]).max() > 1e-3, "the expert moves the hand"
    np.testing.assert_allclose(out["action"][:, 0], np.asarray(jax.vmap(linear_expert(nu))(state.obs)), atol=1e-6)
    # Step 0's cloud is the reset state's.
    np.testing.assert_allclose(out["point_cloud"][:, 0], collected[5], atol=1e-6)


def test_door_success_is_goal_achieved_of_the_replayed_steps(collected):
    task, c, out, state, _, _ = collected
    if task != "adroit-door":
        pytest.skip("replayed on the door only (one more compile)")
    step = jax.jit(VmapWrapper(c.env).step)
    for t in range(STEPS):
        np.testing.assert_allclose(out["agent_pos"][:, t], np.asarray(state.pipeline_state.qpos)[:, 4:-2], atol=1e-6)
        state = step(state, jnp.asarray(out["action"][:, t]))
        np.testing.assert_array_equal(out["success"][:, t], np.asarray(state.metrics["goal_achieved"]))
        np.testing.assert_allclose(out["reward"][:, t], np.asarray(state.reward), rtol=1e-5, atol=1e-5)


def _pixel_ray(m, d, cam, i, j):
    """C MuJoCo's (mj_ray distance, geom id) along the ray through pixel centre (i, j) of `cam`, in the
    direction ((2 (j + 0.5) / W - 1) t a, (1 - 2 (i + 0.5) / H) t, -1) of the camera frame (t = tan(fovy / 2)):
    with that unnormalised direction the distance is the planar depth. Geom groups 0-2, as MuJoCo renders."""
    cid = m.camera(cam.name).id
    t = math.tan(math.radians(m.cam_fovy[cid]) / 2)
    local = np.array([(2 * (j + 0.5) / cam.width - 1) * t * cam.width / cam.height,
                      (1 - 2 * (i + 0.5) / cam.height) * t, -1.0])
    geom = np.zeros(1, np.int32)
    x = mujoco.mj_ray(m, d, d.cam_xpos[cid], d.cam_xmat[cid].reshape(3, 3) @ local,
                      np.array([1, 1, 1, 0, 0, 0], np.uint8), 1, -1, geom)
    return x, int(geom[0])


def test_depth_matches_c_mujoco_rays(collected):
    """Planar depth at pixel centres (i, j) along ((2 (j + 0.5) / W - 1) t a, (1 - 2 (i + 0.5) / H) t, -1) in the
    camera frame, t = tan(fovy / 2), equals C MuJoCo's mj_ray distance along that (unnormalised) direction."""
    task, c, _, state, depth, _ = collected
    m, cam = c.env.mj_model, c.camera
    cid = m.camera(cam.name).id
    rows = cols = np.linspace(2, cam.height - 3, 9).astype(int)
    errs, hits, misses = [], 0, 0
    for b in range(BATCH):
        d = _native(m, state.pipeline_state, b)
        np.testing.assert_allclose(np.asarray(state.pipeline_state.cam_xpos[b, cid]), d.cam_xpos[cid], atol=1e-5)
        img = depth[b].reshape(cam.height, cam.width)
        for i in rows:
            for j in cols:
                x, _ = _pixel_ray(m, d, cam, i, j)
                if x < 0:
                    misses += 1
                    assert img[i, j] == 0, f"pixel ({i}, {j}): MJX hit at {img[i, j]}, C MuJoCo's ray misses"
                else:
                    hits += 1
                    errs.append(abs(img[i, j] - x))
    errs = np.array(errs)
    print(f"{task}: {hits} hits, {misses} misses; |depth - mj_ray| max {errs.max():.2e} m, "
          f"median {np.median(errs):.2e}")
    assert hits > 100
    # Measured: door max 3.5e-6 m over 162 hits, pen 9.5e-7 m over 122 (float32 against float64).
    assert np.median(errs) < 1e-5 and errs.max() < 1e-3, errs


_GL_DEPTH = """
import numpy as np
sys.path.insert(0, sys.argv[1])
from afro_envs import adroit_env
task, state = sys.argv[2], np.load(sys.argv[3])
cam = adroit_env.camera_for(task, 512)
m = adroit_env.load_model(adroit_env.get(task), cam)
d = mujoco.MjData(m)
d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = state["qpos"], state["mocap_pos"], state["mocap_quat"]
mujoco.mj_forward(m, d)
r = opengl_renderer(m, cam.height, cam.width)
r.enable_depth_rendering()
r.update_scene(d, camera=cam.name)
np.save(sys.argv[4], r.render())
"""


def test_depth_matches_mujocos_opengl_renderer(collected, tmp_path):
    """The reference renders depth with MuJoCo's OpenGL renderer; ours comes from MJX-Warp's ray tracer. On the
    same state (world 0) the two agree at nearly every pixel, and both see the translucent geoms: the pen (alpha
    0.6) and its goal (alpha 0.3), which an OpenGL pass with depth writes off for transparency would have left
    out. MuJoCo's renderer runs headless through EGL, or else OSMesa (Mesa's software drivers on a CPU machine), in
    a subprocess, since the GL backend is chosen when mujoco is imported; without either the test is skipped
    (failed under AFRO_REQUIRE_GL, which CI sets once OSMesa is installed; conftest.run_opengl_script)."""
    task, c, _, state, depth, _ = collected
    p = state.pipeline_state
    np.savez(tmp_path / "state.npz", qpos=np.asarray(p.qpos[0]), mocap_pos=np.asarray(p.mocap_pos[0]),
             mocap_quat=np.asarray(p.mocap_quat[0]))
    out = tmp_path / "gl.npy"
    run_opengl_script(_GL_DEPTH, [str(pathlib.Path(adroit_env.__file__).parents[1]), task,
                                  str(tmp_path / "state.npz"), str(out)], tmp_path)
    cam = c.camera
    gl = np.load(out).astype(np.float64).reshape(-1)
    ours = depth[0].astype(np.float64)
    hit = ours > 0
    # Where the ray tracer sees nothing, OpenGL has its far plane (vis.map.zfar x extent).
    far = c.env.mj_model.vis.map.zfar * c.env.mj_model.stat.extent
    if (~hit).any():
        assert np.mean(np.abs(gl[~hit] - far) < 1e-3 * far) > 0.99
    err = np.abs(gl[hit] - ours[hit])
    print(f"{task}: {hit.sum()} of {ours.size} pixels hit; |OpenGL - Warp| median {np.median(err):.2e} m, "
          f"{np.mean(err > 5e-3):.2%} off by > 5 mm")
    # Measured at the collector's reset: pen median 2.4e-7 m, 0.02 % of pixels off; door median 0, 0.06 % off.
    assert np.median(err) < 1e-4 and np.mean(err > 5e-3) < 0.01
    # The translucent geoms, found by C MuJoCo's rays through the pixel centres, are in the OpenGL depth too.
    m, d = c.env.mj_model, _native(c.env.mj_model, p, 0)
    seen = {}
    for k in range(ours.size):
        x, geom = _pixel_ray(m, d, cam, *divmod(k, cam.width))
        if x >= 0 and m.geom_rgba[geom, 3] < 1:
            seen.setdefault(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, geom), []).append(abs(gl[k] - x))
    if task == "adroit-pen":
        assert {"pen", "target"} <= set(seen), seen.keys()
    for name, errs in seen.items():
        assert np.median(errs) < 1e-3, (name, np.median(errs))


def test_crop_keeps_what_is_above_the_table(collected):
    task, c, out, state, depth, pts = collected
    ref = REF[task]
    m, cam = c.env.mj_model, c.camera
    cid = m.camera(cam.name).id
    r0 = _rx(45)
    for b in range(BATCH):
        d = _native(m, state.pipeline_state, b)
        p = pts[b]
        assert p.shape == (512, 3)
        assert np.all(p[:, 2] > ref["table"] - 1e-4), "nothing at or below the table top"
        rot = d.cam_xmat[cid].reshape(3, 3)
        p_cam = (p - d.cam_xpos[cid]) @ rot  # world -> camera frame: R^T (p - x)
        p_ref = p_cam @ (ref["T"] @ r0).T + ref["offset"]
        assert np.all((p_ref > ref["lo"] - 1e-4) & (p_ref < ref["hi"] + 1e-4)), "outside the reference crop"
        # The camera also sees the ground plane (z = -1), which the crop removes.
        local = pointcloud.pixel_rays(cam, float(m.cam_fovy[cid])) * depth[b][:, None]
        world = d.cam_xpos[cid] + local @ rot.T
        assert (world[depth[b] > 0, 2] < -0.9).sum() > 50, "the ground is in view"
        assert len(np.unique(p.round(6), axis=0)) > 400, "mostly distinct points"
        near = lambda x, r: int((np.linalg.norm(p - x, axis=1) < r).sum())  # noqa: E731
        for body in ("palm", "mfdistal", "thdistal"):  # the hand: its palm, a finger tip and the thumb tip
            assert near(d.xpos[m.body(body).id], 0.03) >= 2, f"points on the hand ({body})"
        if task == "adroit-door":
            assert near(d.site_xpos[m.site("S_handle").id], 0.04) >= 3, "points on the door handle"
        else:
            assert near(d.xpos[m.body("Object").id], 0.03) >= 3, "points on the pen"
    assert np.all(out["point_cloud"][..., 2] > ref["table"] - 1e-4)


# -- evaluator -----------------------------------------------------------------------------------------------------

def zero_policy(params, obs, rng):
    b = obs["agent_pos"].shape[0]
    return {"action": jnp.zeros((b, 16, 24)) + params}


def test_evaluator_refuses_a_policy_of_other_sizes():
    with pytest.raises(ValueError, match="action size is 4, but adroit task `adroit-pen` has 24"):
        PolicyEvaluator("adroit-pen", 1, points=0, max_steps=8, action_dim=4)


def test_evaluator_on_adroit_uses_the_final_step_rule():
    ev = PolicyEvaluator("adroit-pen", BATCH, points=0, obs_steps=2, horizon=16, action_steps=8, max_steps=12,
                         record=True, agent_pos_dim=24, action_dim=24)
    assert (ev.agent_pos_dim, ev.action_dim, ev.suite.rule) == (24, 24, suite.FINAL)
    out = ev.evaluate(zero_policy, jnp.float32(0.2), None, SEED)
    assert out["executed_actions"].shape == (BATCH, 12, 24) and out["agent_pos"].shape == (BATCH, 12, 24)
    np.testing.assert_allclose(out["executed_actions"], 0.2)
    # Replay the executed actions through the env from the same resets.
    state = jax.jit(ev.venv.reset)(episode_keys(SEED, 0, BATCH))
    step = jax.jit(ev.venv.step)
    goals = []
    for t in range(12):
        np.testing.assert_allclose(out["agent_pos"][:, t], np.asarray(state.pipeline_state.qpos)[:, :-6], atol=1e-6)
        state = step(state, jnp.asarray(out["executed_actions"][:, t]))
        goals.append(np.asarray(state.metrics["goal_achieved"]) > 0.5)
    goals = np.stack(goals, 1)
    np.testing.assert_array_equal(out["step_success"], goals)
    np.testing.assert_array_equal(out["success"], goals[:, -1])
    first = np.where(goals.any(1), goals.argmax(1), -1)
    np.testing.assert_array_equal(out["first_success"], first)
