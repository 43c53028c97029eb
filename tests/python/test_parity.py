"""MJX (impl 'warp') against native MuJoCo on the same MetaWorld scene, from the same state, with the same actions.

The native side applies the environment's action semantics written out again here (mocap += clip(a) * 0.01
inside the mocap box, ctrl = (a3, -a3), 5 mj_steps, mj_forward), so a difference is the physics backend's.
The drift of the hand and of the object is bounded over 80 steps of the scripted expert.
"""
from __future__ import annotations

import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "mjx_envs" / "python"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402

from afro_envs import experts, tasks  # noqa: E402
from afro_envs.metaworld_env import MetaWorldEnv  # noqa: E402

STEPS = 80  # reach, then push the puck (contact from about step 30)


def test_push_mjx_warp_tracks_native_mujoco():
    env = MetaWorldEnv(tasks.get("push"))
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    state = reset(jax.random.key(5))
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(state.pipeline_state.qpos)
    d.qvel[:] = np.asarray(state.pipeline_state.qvel)
    d.mocap_pos[:] = np.asarray(state.pipeline_state.mocap_pos)
    d.mocap_quat[:] = np.asarray(state.pipeline_state.mocap_quat)
    d.ctrl[:] = np.asarray(state.pipeline_state.ctrl)
    mujoco.mj_forward(m, d)
    hand, obj = env.scene.body("hand"), env.scene.body("obj")
    mocap = env.scene.mocap("mocap")
    low, high = np.asarray(env.task.hand_low), np.asarray(env.task.hand_high)
    expert = jax.jit(experts.EXPERTS["push"])
    hand_err, obj_err = [], []
    start, obj_start = d.xpos[hand].copy(), d.xpos[obj].copy()
    for _ in range(STEPS):
        a = np.asarray(expert(state.obs), np.float64)
        state = step(state, jnp.asarray(a, jnp.float32))
        c = np.clip(a, -1, 1)
        d.mocap_pos[mocap] = np.clip(d.mocap_pos[mocap] + c[:3] * 0.01, low, high)
        d.mocap_quat[mocap] = [1, 0, 1, 0]
        d.ctrl[:] = [a[3], -a[3]]
        mujoco.mj_step(m, d, nstep=5)
        mujoco.mj_forward(m, d)
        xpos = np.asarray(state.pipeline_state.xpos)
        hand_err.append(np.linalg.norm(xpos[hand] - d.xpos[hand]))
        obj_err.append(np.linalg.norm(xpos[obj] - d.xpos[obj]))
    hand_err, obj_err = np.array(hand_err), np.array(obj_err)
    print(f"max drift over {STEPS} steps: hand {hand_err.max():.2e} m, object {obj_err.max():.2e} m")
    # The hand moved (the expert reaches for the puck), and both backends agree to a millimetre.
    assert np.linalg.norm(d.xpos[hand] - start) > 0.02, "the expert moved the hand"
    assert np.linalg.norm(d.xpos[obj] - obj_start) > 0.01, "the window includes pushing the puck (contact)"
    assert hand_err.max() < 1e-3, hand_err
    assert obj_err.max() < 1e-3, obj_err
