"""Batched closed-loop policy evaluation (the DP3/AFRO protocol) in one jitted function on the device.

A batch of `batch` episodes runs together: episode i of a seed starts from `rollout.episode_keys(seed, i, 1)`,
as the expert rollouts do, so an episode's reset does not depend on the batch it ran in. The policy is called
every `action_steps` env steps on the last `obs_steps` observations (at the start the first observation is
repeated); each observation is the point cloud of the task's reference camera (world frame, reference crop,
farthest point sampling: the same as `rollout.ExpertCollector` records) and the task's agent_pos (`suite`:
MetaWorld 9-d, hand position, right and left finger sites; Adroit 24-d, door qpos[4:-2], pen qpos[:-6]). The
policy predicts `horizon` actions; predictions [obs_steps - 1, obs_steps - 1 + action_steps) are executed,
clipped to [-1, 1] as both families' environments do. The episode runs for `max_steps` env steps (the task's
cap by default; the last chunk is cut there). Success follows the task's rule (`suite`): MetaWorld, success
after any step; Adroit, goal_achieved after the final step. `first_success` is the first step with the task's
success signal (0-based: after executing action t), -1 if none. Where the task has a goal distance (MetaWorld:
the distance its success thresholds, `suite`), each episode also reports it at the start, its smallest value over
the counted steps and its value after the last one, and the hand's closest approach to the object it must move,
so a failure can be told apart: the hand never reached the object, it reached it and the object did not move,
or the object came close and missed.

Policy interface (inputs and outputs normalised; A = the task's action size, S = its agent_pos size):

    act_fn(params, {"point_cloud": [B, obs_steps, points, 3], "agent_pos": [B, obs_steps, S]}, rng)
        -> {"action": [B, horizon, A]}

`norm` = {"point_cloud": (scale[3], offset[3]) or None, "agent_pos": (scale[S], offset[S]) or None,
"action": (scale[A], offset[A]) or None} with normalised = x * scale + offset (None: identity); predicted actions
are de-normalised as x = (y - offset) / scale. `rng` of policy call c (0, 1, ...) of the batch starting at episode
`first` is `policy_key(seed, first, c)`.

With a `mesh` the batch's environments are split over its data axis (`sharding`): each device steps and
renders its own, while every policy call sees the whole batch (observations gathered from all devices, the
same call rng), so each device computes the single-device actions and executes its rows of them. The results
equal the single-device evaluation; the policy's compute is repeated on every device (splitting it would
need per-episode policy noise to stay identical), the environments' is divided.

Point clouds are rendered only where the policy will see them (the last `obs_steps` states before each call),
not at every env step. `act_fn` is static (one compile per evaluator and act_fn: pass the same function object
each time, not a fresh lambda); `params` and `norm` are traced, so new parameter values do not recompile.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.wrappers.training import VmapWrapper

from afro_envs import suite
from afro_envs.pointcloud import PointCloudRenderer

from . import sharding
from .rollout import episode_keys_at

# MetaWorld's sizes (`prepare_norm`'s defaults); an evaluator uses its task's (`suite`).
AGENT_POS_DIM = 9
ACTION_DIM = 4
# The policy keys of a seed hang off this fold of the seed's key: an episode index never used by a reset.
_POLICY_TAG = 0xFFFFFFFF

ActFn = Callable[[Any, dict, jax.Array], dict]


# Per-episode points [batch, 3] (MetaWorld): the gripper at its closest approach to the object, the object's start.
POSITION_KEYS = ("hand_at_closest", "object_start")


def policy_key(seed: int, first: int, call: int | jax.Array) -> jax.Array:
    """The rng passed to policy call `call` (0-based chunk index) of the batch whose first episode is `first`."""
    return jax.random.fold_in(_policy_base(seed, first), call)


def _policy_base(seed: int, first: int) -> jax.Array:
    tagged = jax.random.fold_in(jax.random.key(seed), jnp.uint32(_POLICY_TAG))
    return jax.random.fold_in(tagged, first)


def _norm_pair(v, dim: int, what: str):
    """(scale, offset) as float32 arrays of shape [dim] (scalars broadcast), or None."""
    if v is None:
        return None
    if isinstance(v, dict):
        v = (v["scale"], v["offset"])
    scale, offset = v
    scale = jnp.broadcast_to(jnp.asarray(scale, jnp.float32), (dim,))
    offset = jnp.broadcast_to(jnp.asarray(offset, jnp.float32), (dim,))
    if not bool(jnp.all(scale != 0)):
        raise ValueError(f"norm[{what!r}]: a scale is zero")
    return scale, offset


def prepare_norm(norm: dict | None, agent_pos_dim: int = AGENT_POS_DIM, action_dim: int = ACTION_DIM) -> dict:
    """`norm` with every entry as float32 (scale, offset) arrays or None (missing keys: identity)."""
    norm = dict(norm or {})
    unknown = set(norm) - {"point_cloud", "agent_pos", "action"}
    if unknown:
        raise KeyError(f"norm: unknown keys {sorted(unknown)}")
    return {
        "point_cloud": _norm_pair(norm.get("point_cloud"), 3, "point_cloud"),
        "agent_pos": _norm_pair(norm.get("agent_pos"), agent_pos_dim, "agent_pos"),
        "action": _norm_pair(norm.get("action"), action_dim, "action"),
    }


def normalise(x: jax.Array, pair) -> jax.Array:
    return x if pair is None else x * pair[0] + pair[1]


def denormalise(y: jax.Array, pair) -> jax.Array:
    return y if pair is None else (y - pair[1]) / pair[0]


SUCCESS_ANY = "any"
SUCCESS_CHUNK_TAIL = "chunk_tail"


def counted_success(flags: jax.Array, rule: str, success_steps: str, action_steps: int, obs_steps: int) -> jax.Array:
    """The per-step flags [T, B] that count: all of them, or under "chunk_tail" with the any-step rule only the
    last `obs_steps` steps of each `action_steps` chunk (the final-step rule keeps every flag: its one step is
    the episode's end, not a chunk's)."""
    if success_steps == SUCCESS_ANY or rule != suite.ANY:
        return flags
    step = jnp.arange(flags.shape[0])
    tail = (step % action_steps) >= action_steps - min(obs_steps, action_steps)
    return flags & tail[:, None]


class PolicyEvaluator:
    """Closed-loop evaluation of a policy on `batch` environments of one task (see the module docstring)."""

    def __init__(self, task: str, batch: int, points: int = 512, obs_steps: int = 2, horizon: int = 16,
                 action_steps: int = 8, impl: str = "warp", max_steps: int | None = None, record: bool = False,
                 mesh=None, agent_pos_dim: int | None = None, action_dim: int | None = None,
                 success_steps: str = SUCCESS_ANY, **scene):
        """`agent_pos_dim` / `action_dim`: the policy's sizes, checked against the task's (None: not checked).
        `success_steps`: which steps' success signal counts under the any-step rule (MetaWorld): every step
        ("any"), or the last `obs_steps` of each executed chunk ("chunk_tail", the steps the reference's
        multi-step wrapper reports, so a success that comes and goes inside a chunk is missed). `scene`:
        `suite.build`'s keyword options, passed on as they are, set as the policy's demos were made: the clouds'
        `frame` ("world" or "crop"), `retaining_wall`, `render_sites`, `table_in_cloud` and `object_in_state`."""
        if batch < 1 or obs_steps < 1 or action_steps < 1:
            raise ValueError("batch, obs_steps and action_steps must be positive")
        if success_steps not in (SUCCESS_ANY, SUCCESS_CHUNK_TAIL):
            raise ValueError(f"unknown success_steps `{success_steps}` (known: {SUCCESS_ANY}, {SUCCESS_CHUNK_TAIL})")
        if obs_steps - 1 + action_steps > horizon:
            raise ValueError(f"horizon {horizon} is shorter than obs_steps - 1 + action_steps = "
                             f"{obs_steps - 1 + action_steps}")
        self.local = sharding.local_batch(batch, mesh)  # environments per device
        sharding.check_render(mesh, points)
        self.mesh = mesh
        fam = suite.family(task)  # an unknown task fails here, before the env build
        self.suite = suite.build(task, self.local, points, impl, **scene)
        self.env, self.camera = self.suite.env, self.suite.camera
        self.agent_pos_dim, self.action_dim = self.suite.agent_pos_dim, self.suite.action_dim
        for what, want, have in (("agent_pos", agent_pos_dim, self.agent_pos_dim),
                                 ("action", action_dim, self.action_dim)):
            if want is not None and want != have:
                raise ValueError(f"the policy's {what} size is {want}, but {fam} task `{task}` has {have}")
        self.task = task
        self.batch, self.points = batch, points
        self.obs_steps, self.horizon, self.action_steps = obs_steps, horizon, action_steps
        self.max_steps = int(max_steps or self.suite.max_steps)
        if self.max_steps < 1:
            raise ValueError("max_steps must be positive")
        self.record = record
        self.success_steps = success_steps
        self.dt = self.suite.dt
        self.renderer = (PointCloudRenderer(self.env.mj_model, self.env.mjx_model, self.local, self.camera,
                                            sharding.render_devices(mesh)) if points > 0 else None)
        self.venv = VmapWrapper(self.env)
        # Chunks of `action_steps` steps, each rendering the states the next call sees. All chunks are one scan, so
        # the policy (for DP3: ten unrolled U-Net passes) is traced and compiled once; steps past max_steps in the
        # last chunk run but count for nothing.
        self.calls = math.ceil(self.max_steps / action_steps)
        self._run = jax.jit(self._episodes if mesh is None else self._sharded, static_argnums=0)

    # -- pieces of the jitted function ------------------------------------------------------------------------

    def agent_pos(self, d) -> jax.Array:
        """[B, S]: the task's agent_pos (rollout.py's)."""
        return self.suite.agent_pos(d)

    def observe(self, state):
        """(state with the render's updated data, {"point_cloud": [B, points, 3], "agent_pos": [B, S]})."""
        d = state.pipeline_state
        ob = {}
        if self.renderer is not None:
            depth, d = self.renderer.depth(d)
            ob["point_cloud"] = self.renderer.points(depth, d)
        ob["agent_pos"] = self.agent_pos(d)
        return state.replace(pipeline_state=d), ob

    def _step(self, render: bool, carry, action):
        state, hist = carry
        rec = {"action": action, "agent_pos": self.agent_pos(state.pipeline_state)} if self.record else {}
        state = self.venv.step(state, action)
        rec["success"] = self.suite.step_success(state) > 0.5  # per step; the episode rule is applied at the end
        if (dist := self.suite.goal_distance(state)) is not None:
            rec["goal_distance"] = dist
        if (reach := self.suite.hand_to_object(state)) is not None:
            rec["hand_to_object"] = reach
            if self.suite.positions is not None:
                rec["hand_position"] = self.suite.positions(state)[0]
        if render:
            state, ob = self.observe(state)
            hist = jax.tree.map(lambda h, o: jnp.concatenate([h[:, 1:], o[:, None]], 1), hist, ob)
        return (state, hist), rec

    def _chunk(self, act_fn: ActFn, params, norm, pkey, carry, call, length: int, render_tail: bool):
        """Calls the policy on the history in `carry` and executes the first `length` of its action chunk."""
        hist = carry[1]
        inputs = {"agent_pos": normalise(hist["agent_pos"], norm["agent_pos"])}
        if "point_cloud" in hist:
            inputs["point_cloud"] = normalise(hist["point_cloud"], norm["point_cloud"])
        if self.mesh is not None:
            inputs = jax.tree.map(lambda x: jax.lax.all_gather(x, sharding.AXIS, tiled=True), inputs)
        out = act_fn(params, inputs, jax.random.fold_in(pkey, call))
        pred = jnp.asarray(out["action"], jnp.float32)
        want = (self.batch, self.horizon, self.action_dim)
        if pred.shape != want:
            raise ValueError(f"act_fn returned actions of shape {pred.shape}, expected {want}")
        if self.mesh is not None:
            pred = jax.lax.dynamic_slice_in_dim(pred, jax.lax.axis_index(sharding.AXIS) * self.local, self.local, 0)
        start = self.obs_steps - 1
        actions = jnp.clip(denormalise(pred, norm["action"])[:, start:start + length], -1.0, 1.0)
        actions = jnp.swapaxes(actions, 0, 1)  # [length, B, A]
        rendered = min(self.obs_steps, length) if render_tail else 0
        recs = []
        if length - rendered > 0:
            carry, r = jax.lax.scan(lambda c, a: self._step(False, c, a), carry, actions[:length - rendered])
            recs.append(r)
        if rendered > 0:
            carry, r = jax.lax.scan(lambda c, a: self._step(True, c, a), carry, actions[length - rendered:])
            recs.append(r)
        return carry, jax.tree.map(lambda *xs: jnp.concatenate(xs, 0), *recs)

    def _episodes(self, act_fn: ActFn, params, norm, keys, pkey):
        state = self.venv.reset(keys)
        object_start = None if self.suite.positions is None else self.suite.positions(state)[1]
        state, ob = self.observe(state)
        hist = jax.tree.map(lambda o: jnp.repeat(o[:, None], self.obs_steps, 1), ob)

        def body(c, call):
            return self._chunk(act_fn, params, norm, pkey, c, call, self.action_steps, True)

        _, r = jax.lax.scan(body, (state, hist), jnp.arange(self.calls))
        # [chunks, action_steps, B, ...] -> [steps, B, ...], cut at max_steps
        rec = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:])[: self.max_steps], r)
        flags = counted_success(rec["success"], self.suite.rule, self.success_steps, self.action_steps,
                                self.obs_steps)  # [max_steps, B]
        first = jnp.where(flags.any(0), jnp.argmax(flags, 0), -1).astype(jnp.int32)
        out = {"success": self.suite.episode_success(flags), "first_success": first}
        if "goal_distance" in rec:
            dist = rec["goal_distance"]  # [max_steps, B]
            out.update(goal_distance_start=self.suite.goal_distance(state), goal_distance_closest=dist.min(0),
                       goal_distance_final=dist[-1])
        if "hand_to_object" in rec:
            out["hand_to_object_closest"] = rec["hand_to_object"].min(0)
        if "hand_position" in rec:  # where the gripper was at its closest approach, beside where the object began
            nearest = jnp.argmin(rec["hand_to_object"], 0)  # [B]
            out["hand_at_closest"] = jnp.take_along_axis(rec["hand_position"], nearest[None, :, None], 0)[0]
            out["object_start"] = object_start
        if self.record:
            out.update(executed_actions=jnp.swapaxes(rec["action"], 0, 1),
                       agent_pos=jnp.swapaxes(rec["agent_pos"], 0, 1), step_success=jnp.swapaxes(flags, 0, 1))
        return out

    def _sharded(self, act_fn: ActFn, params, norm, keys, pkey):
        """`_episodes` on each device's environments; parameters, normaliser and policy key replicated."""
        rep = sharding.P()
        run = sharding.per_device(functools.partial(self._episodes, act_fn), self.mesh,
                                  in_specs=(rep, rep, sharding.spec(0), rep), out_specs=sharding.spec(0))
        return run(params, norm, keys, pkey)

    # -- public -------------------------------------------------------------------------------------------------

    def evaluate(self, act_fn: ActFn, params, norm: dict | None, seed: int, first: int = 0,
                 indices=None) -> dict[str, np.ndarray]:
        """Episodes first .. first + batch - 1 of `seed` under the policy, or the `batch` episodes `indices` of it
        (any order, repeats allowed: a demo set's starts; the policy's noise hangs off the first index as off
        `first`, so consecutive indices from `first` give exactly the episodes of `first`). Returns numpy arrays: `success` [batch]
        bool (the task's rule), `first_success` [batch] int64 (-1: never), where the task has a goal distance
        `goal_distance_start`, `goal_distance_closest`, `goal_distance_final` and `hand_to_object_closest`
        [batch] float32 with `hand_at_closest` (the gripper's position at that approach) and `object_start` (the
        object's after the reset) [batch, 3] float32, and with record=True
        `executed_actions` [batch, max_steps, A] (after clipping) and `agent_pos` [batch, max_steps, S] (before
        each action), float32, and `step_success` [batch, max_steps] bool (the signal after each action)."""
        if indices is None:
            indices = np.arange(first, first + self.batch)
        indices = np.asarray(indices)
        if indices.shape != (self.batch,) or indices.min() < 0:
            raise ValueError(f"indices: {self.batch} episode indices >= 0 (one per environment), got {indices.tolist()}")
        keys = sharding.shard_keys(episode_keys_at(seed, indices), self.mesh)
        params = sharding.for_rollout(params, self.mesh)
        out = self._run(act_fn, params, prepare_norm(norm, self.agent_pos_dim, self.action_dim), keys,
                        _policy_base(seed, int(indices[0])))
        res = {"success": np.asarray(out["success"], bool), "first_success": np.asarray(out["first_success"], np.int64)}
        res.update({k: np.asarray(v, np.float32) for k, v in out.items()
                    if k.startswith(("goal_distance_", "hand_to_object_")) or k in POSITION_KEYS})
        if self.record:
            res["executed_actions"] = np.asarray(out["executed_actions"], np.float32)
            res["agent_pos"] = np.asarray(out["agent_pos"], np.float32)
            res["step_success"] = np.asarray(out["step_success"], bool)
        return res

    def evaluate_episodes(self, act_fn: ActFn, params, norm: dict | None, seed: int, episodes: int) -> dict:
        """Episodes 0 .. episodes - 1 of `seed` in batches (the last batch runs full and is cut)."""
        parts = []
        for first in range(0, episodes, self.batch):
            out = self.evaluate(act_fn, params, norm, seed, first)
            parts.append({k: v[:min(self.batch, episodes - first)] for k, v in out.items()})
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}
