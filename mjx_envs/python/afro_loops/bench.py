"""`afro bench envs`: env-steps/s of batched MJX rollouts with point clouds, and the baseline measured in the same
process: metaworld's own CPU env stepping one environment and producing a depth image per step (mujoco's OpenGL
renderer when a GL context can be made, else mujoco's C ray caster mj_multiRay over the same 128x128 rays).
`afro bench eval`: where a closed-loop evaluation's time goes (physics, renders, the policy's calls)."""

from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from afro_envs import experts
from afro_envs.metaworld_compat import patch_metaworld
from afro_envs.pointcloud import CameraSpec, pixel_rays, place_camera

from .rollout import ExpertCollector


def mjx_rollout(task: str, batch: int, steps: int, points: int) -> dict:
    t0 = time.perf_counter()
    c = ExpertCollector(task, batch, points=points, steps=steps)
    build = time.perf_counter() - t0
    t0 = time.perf_counter()
    c.collect(seed=0, first=0)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    c.collect(seed=1, first=0)
    run = time.perf_counter() - t0
    return {"batch": batch, "steps": steps, "build_s": build, "compile_s": max(first - run, 0.0), "run_s": run,
            "env_steps_per_s": batch * steps / run}


class _RayDepth:
    """Depth by casting the camera's pixel rays in C (mj_multiRay), for hosts without OpenGL."""

    def __init__(self, m: mujoco.MjModel, cam: CameraSpec):
        self.m, self.cid = m, place_camera(m, cam)
        self.local = pixel_rays(cam, float(m.cam_fovy[self.cid]))
        self.n = self.local.shape[0]
        self.geomid = np.zeros(self.n, np.int32)
        self.dist = np.zeros(self.n)

    def __call__(self, d: mujoco.MjData) -> np.ndarray:
        rot = d.cam_xmat[self.cid].reshape(3, 3)
        vec = (self.local @ rot.T).ravel()
        mujoco.mj_multiRay(self.m, d, d.cam_xpos[self.cid], vec, None, 1, -1, self.geomid, self.dist, None,
                           self.n, 10.0)
        return self.dist


def metaworld_cpu(task: str, steps: int, cam: CameraSpec = CameraSpec()) -> dict:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE  # pylint: disable=import-outside-toplevel

    patch_metaworld()
    env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-v3-goal-observable"](seed=0)
    env._freeze_rand_vec = False  # pylint: disable=protected-access
    obs, _ = env.reset()
    try:
        renderer = mujoco.Renderer(env.model, cam.height, cam.width)
        renderer.enable_depth_rendering()
        cid = place_camera(env.model, cam)

        def depth():
            renderer.update_scene(env.data, camera=cid)
            return renderer.render()

        source = "mujoco.Renderer (OpenGL)"
    except Exception:  # no GL context on this host
        ray = _RayDepth(env.model, cam)

        def depth():
            return ray(env.data)

        source = "mj_multiRay (no OpenGL here)"
    policy = experts.EXPERTS[task]
    t0 = time.perf_counter()
    for _ in range(steps):
        depth()
        obs, *_ = env.step(np.asarray(policy(obs)))
    run = time.perf_counter() - t0
    return {"batch": 1, "steps": steps, "run_s": run, "env_steps_per_s": steps / run, "depth": source}


def expert_success_mjx(task: str, episodes: int, batch: int, seed: int = 0) -> dict:
    """Success of the JAX expert on the MJX env over `episodes` seeded episodes (success at any step of 200)."""
    c = ExpertCollector(task, batch, points=0)
    wins, done, t0 = 0, 0, time.perf_counter()
    while done < episodes:
        out = c.collect(seed=seed, first=done)
        n = min(batch, episodes - done)
        wins += int((out["success"][:n] > 0.5).any(axis=1).sum())
        done += n
    return {"episodes": episodes, "success": wins, "seconds": time.perf_counter() - t0}


def expert_success_metaworld(task: str, episodes: int, seed: int = 0, steps: int = 200) -> dict:
    """Success of metaworld's own scripted policy on its own CPU env (random resets), the reference."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE  # pylint: disable=import-outside-toplevel
    from metaworld.policies import ENV_POLICY_MAP  # pylint: disable=import-outside-toplevel

    patch_metaworld()
    wins, t0 = 0, time.perf_counter()
    policy = ENV_POLICY_MAP[f"{task}-v3"]()
    for ep in range(episodes):
        env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-v3-goal-observable"](seed=seed * 100_003 + ep)
        obs, _ = env.reset()
        for _ in range(steps):
            obs, _, _, _, info = env.step(np.clip(policy.get_action(obs), -1, 1))
            if info["success"]:
                wins += 1
                break
    return {"episodes": episodes, "success": wins, "seconds": time.perf_counter() - t0}


_RANDOM: dict = {}  # (horizon, action_dim) -> the random-action policy of that shape


def random_actions(horizon: int, action_dim: int):
    """A policy that costs next to nothing but moves the hand as a policy does: actions [B, horizon, A] drawn
    uniformly in [-1, 1] from the call's rng (a resting hand makes fewer contacts, and on the door its physics
    ran 2.4x faster on an H200). It reads the cloud (a zero times its mean) so XLA cannot drop the renders it
    would otherwise never use. Cached per shape: `act_fn` is static to the evaluator's jit, so one function
    object per shape keeps it to one compile."""
    key = (horizon, action_dim)
    if key not in _RANDOM:
        def act(params, inputs, rng):  # pylint: disable=unused-argument
            batch = inputs["agent_pos"].shape[0]
            touch = sum(0.0 * jnp.mean(v) for v in inputs.values())
            return {"action": jax.random.uniform(rng, (batch, horizon, action_dim), jnp.float32, -1.0, 1.0) + touch}
        _RANDOM[key] = act
    return _RANDOM[key]


def _timed(run) -> tuple[float, float]:
    """(compile s, run s): the first call's time less the second's, and the second's."""
    t0 = time.perf_counter()
    run(0)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    run(1)
    again = time.perf_counter() - t0
    return max(first - again, 0.0), again


def evaluation_parts(full, physics, act_fn, params, norm: dict | None = None, seed: int = 0) -> dict:
    """Where one batch of a closed-loop evaluation spends its time. `full` is the evaluator as the pipeline runs
    it and `physics` the same task, batch and steps with no clouds (points=0). Timed, each compiled once and then
    run on the next seed's episodes:

    - physics: the env steps alone (`random_actions`, no renders), the baseline;
    - env_and_render: the same with the clouds the policy would see rendered (random actions);
    - evaluation: the evaluation itself (the policy's actions);
    - policy: the policy's calls alone, as many as an episode makes, on fixed inputs of the evaluation's shapes.

    Returns {part: (compile s, run s)} with the batch, steps, policy calls and renders of an episode. `norm` as
    `PolicyEvaluator.evaluate` takes it (None: identity; the cost does not depend on it). Random actions are not
    the policy's: where the physics' cost depends on how the hand moves (contacts, solver iterations), the
    evaluation can cost more than its parts add up to."""
    cheap = random_actions(full.horizon, full.action_dim)
    out = {"batch": full.batch, "steps": full.max_steps, "calls": full.calls,
           "renders": full.calls * min(full.obs_steps, full.action_steps) + 1}
    def part(name, run):  # each part as it is measured: a long one cut short still says what it got
        out[name] = _timed(run)
        print(f"bench eval: {name}: compile {out[name][0]:.1f} s, run {out[name][1]:.2f} s", file=sys.stderr,
              flush=True)

    part("physics", lambda s: physics.evaluate(cheap, params, norm, seed + s))
    part("env_and_render", lambda s: full.evaluate(cheap, params, norm, seed + s))
    part("evaluation", lambda s: full.evaluate(act_fn, params, norm, seed + s))
    inputs = {"agent_pos": jnp.zeros((full.batch, full.obs_steps, full.agent_pos_dim), jnp.float32)}
    if full.points > 0:
        pc = jax.random.normal(jax.random.key(seed), (full.batch, full.obs_steps, full.points, 3), jnp.float32)
        inputs["point_cloud"] = pc

    @jax.jit
    def calls(p, x, key):
        def body(acc, c):
            return acc + jnp.sum(act_fn(p, x, jax.random.fold_in(key, c))["action"]), None
        return jax.lax.scan(body, jnp.zeros(()), jnp.arange(full.calls))[0]

    part("policy", lambda s: float(calls(params, inputs, jax.random.key(seed + s))))
    return out
