"""Batched expert rollouts with point clouds: one jitted scan over a batch of episodes on the device.

Episode i of a seed starts from `fold_in(key(seed), i)`, so an episode's reset does not depend on the batch it
ran in, nor on the device: with a `mesh` the batch is split over its data axis (`sharding`), each device rolling
out its own environments, and the records equal the single-device ones. Per step t the record holds what the
policy saw before acting (point cloud, agent_pos, obs), the action, and the reward and success after the step.
Tasks of both families (`suite`): MetaWorld with its scripted expert, Adroit with a given one; success is the
task's per-step signal (MetaWorld's success, Adroit's goal_achieved).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.wrappers.training import VmapWrapper

from afro_envs import suite
from afro_envs.pointcloud import PointCloudRenderer

from . import sharding


def episode_keys(seed: int, first: int, count: int) -> jax.Array:
    return episode_keys_at(seed, np.arange(first, first + count))


def episode_keys_at(seed: int, indices) -> jax.Array:
    """The reset keys of episodes `indices` of `seed` (the demos record each kept episode's index)."""
    base = jax.random.key(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(indices, jnp.int32))


class ExpertCollector:
    """Rolls out the task's expert on `batch` environments for the task's episode cap (split over the data axis
    of `mesh` when given). `expert`: None for MetaWorld (its scripted expert); for Adroit a jittable callable
    obs [obs_size] -> action [nu] in [-1, 1], or a path for `afro_envs.trained_expert.load_expert` (see
    `suite.expert_policy`). `scene`: `suite.build`'s keyword options (frame, retaining_wall, render_sites,
    table_in_cloud, object_in_state), passed on as they are. `clip_actions=False` records the scripted expert's
    actions before the env's clip to [-1, 1] (the env steps the same either way)."""

    def __init__(self, task: str, batch: int, points: int = 512, impl: str = "warp", steps: int | None = None,
                 mesh=None, expert=None, clip_actions: bool = True, **scene):
        # Before the (slow) env build: a missing expert fails fast.
        policy = suite.expert_policy(task, expert, clip_actions)
        local = sharding.local_batch(batch, mesh)
        sharding.check_render(mesh, points)
        # Each device steps its own `local` worlds (MJX-Warp sizes the contact pool for them).
        self.suite = suite.build(task, local, points, impl, **scene)
        self.env, self.camera = self.suite.env, self.suite.camera
        self.batch, self.mesh = batch, mesh
        self.steps = steps or self.suite.max_steps
        self.dt = self.suite.dt
        self.renderer = renderer = (
            PointCloudRenderer(self.env.mj_model, self.env.mjx_model, local, self.camera,
                               sharding.render_devices(mesh)) if points > 0 else None)
        venv = VmapWrapper(self.env)
        expert_fn = jax.vmap(policy)
        ts = self.suite

        def body(state, _):
            d = state.pipeline_state
            rec = {}
            if renderer is not None:
                depth, d = renderer.depth(d)
                rec["point_cloud"] = renderer.points(depth, d)
            rec["agent_pos"] = ts.agent_pos(d)
            rec["obs"] = state.obs
            action = expert_fn(state.obs)
            nxt = venv.step(state.replace(pipeline_state=d), action)
            rec.update(action=action, reward=nxt.reward, success=ts.step_success(nxt))
            return nxt, rec

        def run(keys):
            state = venv.reset(keys)
            _, traj = jax.lax.scan(body, state, None, length=self.steps)
            return traj

        if mesh is not None:
            # Records are [steps, batch, ...]: the environment axis is the second.
            run = sharding.per_device(run, mesh, in_specs=sharding.spec(0), out_specs=sharding.spec(1))
        self._run = jax.jit(run)

    def camera_info(self) -> dict:
        return {} if self.camera is None else self.camera.to_dict()

    def collect(self, seed: int, first: int) -> dict[str, np.ndarray]:
        """Episodes first .. first + batch - 1 of `seed`: arrays [batch, steps, ...] (float32)."""
        traj = self._run(sharding.shard_keys(episode_keys(seed, first, self.batch), self.mesh))
        return {k: np.ascontiguousarray(np.swapaxes(np.asarray(v, np.float32), 0, 1)) for k, v in traj.items()}
