"""MetaWorld v3 tasks as MJX environments (Brax conventions: reset(rng) -> State, step(State, action) -> State).

Physics and scenes are metaworld 3.1.1's own (the installed package's XML), stepped by MJX (impl 'warp' by
default). What this module reproduces of metaworld's SawyerXYZEnv, written from its documented behaviour:
- action in [-1, 1]^4: mocap += clip(a[:3]) * 0.01, clipped to the task's mocap box, mocap quat (1, 0, 1, 0);
  ctrl = (a[3], -a[3]) on the two finger actuators; 5 physics steps per env step, then a forward pass so
  positions are current (metaworld calls mj_forward after simulating);
- observation, 39-d: hand position, gripper opening clip(|rightclaw - leftclaw| / 0.1, 0, 1), object positions
  and quaternions (x, y, z, w) padded to 14; the same for the previous step; the goal; clipped to metaworld's
  observation box;
- reset: the hand is driven to its start by 50 control steps of 5 substeps with the gripper open. That is
  deterministic, so it runs once per task in C MuJoCo and every reset starts from its result; then the task
  samples object and goal positions from its reset ranges.
Tasks plug in as `TaskDef`s (`tasks.py`).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from .metaworld_compat import set_mocap_welds

ACTION_SCALE = 0.01
FRAME_SKIP = 5
HAND_RESET_STEPS = 50
MOCAP_QUAT = (1.0, 0.0, 1.0, 0.0)
# metaworld's bounds on the hand position in the observation.
HAND_SPACE_LOW = (-0.525, 0.348, -0.0525)
HAND_SPACE_HIGH = (0.525, 1.025, 0.7)
OBS_OBJ_MAX = 14


def metaworld_asset(rel: str) -> str:
    """Path of a file under the installed metaworld package's assets."""
    import metaworld  # pylint: disable=import-outside-toplevel

    path = os.path.join(os.path.dirname(metaworld.__file__), "assets", rel)
    if not os.path.exists(path):
        raise FileNotFoundError(f"metaworld asset {rel} not found at {path} (is metaworld 3.1.1 installed?)")
    return path


class Scene:
    """Name lookups on one MjModel, resolved once (ids and qpos addresses are Python ints, static under jit)."""

    def __init__(self, m: mujoco.MjModel):
        self.m = m

    def body(self, name: str) -> int:
        return _id(self.m, mujoco.mjtObj.mjOBJ_BODY, name)

    def geom(self, name: str) -> int:
        return _id(self.m, mujoco.mjtObj.mjOBJ_GEOM, name)

    def site(self, name: str) -> int:
        return _id(self.m, mujoco.mjtObj.mjOBJ_SITE, name)

    def qpos_adr(self, joint: str) -> int:
        return int(self.m.jnt_qposadr[_id(self.m, mujoco.mjtObj.mjOBJ_JOINT, joint)])

    def qvel_adr(self, joint: str) -> int:
        return int(self.m.jnt_dofadr[_id(self.m, mujoco.mjtObj.mjOBJ_JOINT, joint)])

    def mocap(self, body: str) -> int:
        i = int(self.m.body_mocapid[self.body(body)])
        if i < 0:
            raise ValueError(f"body `{body}` is not a mocap body")
        return i


def _id(m: mujoco.MjModel, kind, name: str) -> int:
    i = mujoco.mj_name2id(m, kind, name)
    if i < 0:
        raise KeyError(f"no {kind.name[6:].lower()} named `{name}` in the scene")
    return int(i)


@dataclasses.dataclass(frozen=True)
class Reset:
    """What a task's reset sampler returns for one episode."""

    qpos: jax.Array  # the full qpos (start from `template_qpos`)
    goal: jax.Array  # [3], the observed goal (metaworld's _target_pos)
    mocap_pos: jax.Array | None = None  # all mocap bodies' positions, when the task moves a mocap-made body
    extra: dict[str, jax.Array] = dataclasses.field(default_factory=dict)  # kept in State.info (e.g. obj_init_pos)
    # dof addresses whose velocity the reset sets to zero (metaworld's set_state after placing an object); all
    # other velocities stay as the hand reset left them
    zero_qvel: tuple[int, ...] = ()


def object_to_goal(s: Scene, obs: jax.Array, d, info: dict) -> jax.Array:
    """The observed (first) object's distance to the goal: what most tasks' success thresholds."""
    return jnp.linalg.norm(obs[4:7] - info["goal"])


@dataclasses.dataclass(frozen=True)
class TaskDef:
    """One MetaWorld task: its scene, reset distribution, objects in the observation and success test."""

    name: str
    xml: str  # relative to metaworld/assets
    hand_init_pos: tuple[float, float, float]
    hand_low: tuple[float, float, float]
    hand_high: tuple[float, float, float]
    # (scene, key, template qpos, template mocap_pos) -> Reset
    reset: Callable[[Scene, jax.Array, jax.Array, jax.Array], Reset]
    # (scene, data) -> (positions [3k], quaternions [4k]) as metaworld observes them: (x, y, z, w) where it converts
    # a rotation matrix with scipy, MuJoCo's (w, x, y, z) where it reads xquat, zeros where it observes none
    objects: Callable[[Scene, Any], tuple[jax.Array, jax.Array]]
    # (scene, obs [39], data, info) -> bool
    success: Callable[[Scene, jax.Array, Any, dict], jax.Array]
    # (scene, obs [39], data, info) -> the distance the task's success thresholds (metaworld's
    # info["obj_to_target"]), reported as metrics["goal_distance"] so evaluations can say how close a failed
    # episode came. Default: the observed object to the goal.
    goal_distance: Callable[[Scene, jax.Array, Any, dict], jax.Array] = object_to_goal
    mocap_low: tuple[float, float, float] | None = None
    mocap_high: tuple[float, float, float] | None = None
    goal_low: tuple[float, float, float] = (-np.inf, -np.inf, -np.inf)
    goal_high: tuple[float, float, float] = (np.inf, np.inf, np.inf)
    # Static bodies a reset moves: turned into mocap bodies so each environment of a batch has its own pose.
    movable_bodies: tuple[str, ...] = ()
    # (sensor name, geom1, geom2): a contact sensor reporting the largest contact force between the two geoms, in
    # the contact frame (normal first), for successes that need touching (metaworld's touching_object).
    contact_sensors: tuple[tuple[str, str, str], ...] = ()
    difficulty: str = ""
    max_steps: int = 200
    # The site metaworld puts at the task's target after every step (its _target_site_config; None: it moves
    # none), and where: "goal" (the target, State.info["goal"]) or a Reset.extra key. Seen only with
    # render_sites (the reference's renderer draws sites).
    target_site: str | None = "goal"
    target_at: str = "goal"


# The table top's 12 cm wall on its four edges in metaworld 3.1.1's scene (scene/basic_scene.xml). The MetaWorld
# the reference code bundles has it commented out, so its clouds (and physics) have no such wall.
RETAINING_WALL = "RetainingWall"


# The mocap body that carries the target site's copy (render_sites), placed where metaworld puts that site.
TARGET_MARKER = "afro_target_marker"


def _visible_sites(m: mujoco.MjModel) -> list[int]:
    """Sites MuJoCo's OpenGL renderer draws by default: groups 0-2, not fully transparent, of some size."""
    return [i for i in range(m.nsite)
            if m.site_group[i] <= 2 and m.site_rgba[i][3] > 0 and m.site_size[i].max() > 0]


def _add_site_geoms(spec: mujoco.MjSpec, m: mujoco.MjModel, task: TaskDef) -> None:
    """A massless, collision-free geom in place of each visible site, so the depth render (which draws geoms)
    sees what the reference's OpenGL depth render sees: the sites too. The target site's copy sits on a mocap
    body of its own, moved to the target by the environment as metaworld moves the site."""
    target = None
    if task.target_site is not None:
        target = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, task.target_site)
        if target < 0:
            raise KeyError(f"task {task.name}: no site `{task.target_site}` to follow its target")
    for i in _visible_sites(m):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, i)
        if i == target:
            # Its XML place at first: metaworld repositions it only after a step.
            parent = spec.worldbody.add_body(name=TARGET_MARKER, pos=_site_world_pos(m, i), mocap=True)
            pos, quat = (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)
        else:
            # The site's own body (some are unnamed); the compiled model's sites keep the spec's order.
            parent = (spec.site(name) if name else spec.sites[i]).parent
            pos, quat = m.site_pos[i], m.site_quat[i]
        parent.add_geom(name=f"afro_site_{name or i}", type=mujoco.mjtGeom(int(m.site_type[i])), size=m.site_size[i],
                        pos=pos, quat=quat, rgba=m.site_rgba[i], group=int(m.site_group[i]), contype=0,
                        conaffinity=0, density=0.0, mass=0.0)


def _site_world_pos(m: mujoco.MjModel, i: int) -> np.ndarray:
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    return d.site_xpos[i].copy()


def load_model(task: TaskDef, retaining_wall: bool = True, render_sites: bool = False) -> mujoco.MjModel:
    """The task's scene as metaworld builds it, with `movable_bodies` made mocap, the task's contact sensors
    added and the mocap weld set; `retaining_wall=False` leaves out the table's retaining wall (the reference's
    scene); `render_sites` adds a visual copy of every visible site (see `_add_site_geoms`)."""
    spec = mujoco.MjSpec.from_file(metaworld_asset(task.xml))
    if not retaining_wall:
        wall = spec.body(RETAINING_WALL)
        if wall is None:
            raise KeyError(f"task {task.name}: its scene has no `{RETAINING_WALL}` body to leave out")
        spec.delete(wall)
    if render_sites:
        _add_site_geoms(spec, spec.compile(), task)
    for name in task.movable_bodies:
        body = spec.body(name)
        if body is None:
            raise KeyError(f"task {task.name}: no body `{name}` to make movable")
        # MuJoCo allows mocap only on children of the world body (all bodies metaworld moves are).
        if body.parent.name != spec.worldbody.name:
            raise ValueError(f"task {task.name}: body `{name}` is not a child of the world body; cannot be mocap")
        body.mocap = True
    reduce_maxforce = 2  # a contact sensor's reduce="maxforce"
    for name, geom1, geom2 in task.contact_sensors:
        # intprm = (data fields as bits, reduction, number of contacts reported): the force of the one contact with
        # the largest force. With metaworld's elliptic cones a contact's force is zero iff its normal force is,
        # so "normal > 0" is metaworld's "efc_force summed over the pair's contacts > 0".
        spec.add_sensor(name=name, type=mujoco.mjtSensor.mjSENS_CONTACT,
                        objtype=mujoco.mjtObj.mjOBJ_GEOM, objname=geom1,
                        reftype=mujoco.mjtObj.mjOBJ_GEOM, refname=geom2,
                        intprm=[1 << int(mujoco.mjtConDataField.mjCONDATA_FORCE), reduce_maxforce, 1])
    m = spec.compile()
    set_mocap_welds(m)  # metaworld's weld data (see metaworld_compat)
    return m


def hand_reset_template(m: mujoco.MjModel, task: TaskDef) -> mujoco.MjData:
    """The state after metaworld's hand reset from the initial configuration (deterministic, so run once)."""
    d = mujoco.MjData(m)
    mujoco.mj_resetData(m, d)
    hand = Scene(m).mocap("mocap")
    for _ in range(HAND_RESET_STEPS):
        d.mocap_pos[hand] = task.hand_init_pos
        d.mocap_quat[hand] = MOCAP_QUAT
        d.ctrl[:] = [-1.0, 1.0]
        mujoco.mj_step(m, d, nstep=FRAME_SKIP)
    mujoco.mj_forward(m, d)
    return d


def rotmat_to_quat_xyzw(r: jax.Array) -> jax.Array:
    """Rotation matrix [3, 3] -> unit quaternion (x, y, z, w), choosing the numerically largest pivot among
    (trace, r00, r11, r22) as scipy's Rotation.from_matrix does, so signs agree with metaworld's observation."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    cands = jnp.stack([
        jnp.stack([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1], 1.0 + tr]),
        jnp.stack([1.0 + 2 * r[0, 0] - tr, r[1, 0] + r[0, 1], r[2, 0] + r[0, 2], r[2, 1] - r[1, 2]]),
        jnp.stack([r[1, 0] + r[0, 1], 1.0 + 2 * r[1, 1] - tr, r[2, 1] + r[1, 2], r[0, 2] - r[2, 0]]),
        jnp.stack([r[2, 0] + r[0, 2], r[2, 1] + r[1, 2], 1.0 + 2 * r[2, 2] - tr, r[1, 0] - r[0, 1]]),
    ])
    pivot = jnp.argmax(jnp.stack([tr, r[0, 0], r[1, 1], r[2, 2]]))
    q = cands[pivot]
    return q / jnp.linalg.norm(q)


class MetaWorldEnv(Env):
    """One MetaWorld task on MJX. Wrap with brax's VmapWrapper / EpisodeWrapper / AutoResetWrapper to batch."""

    def __init__(self, task: TaskDef, impl: str = "warp", batch: int = 1, contacts_per_world: int = 64,
                 njmax: int = 256, camera=None, retaining_wall: bool = True, render_sites: bool = False):
        """`batch`: how many environments are stepped together (MJX-Warp sizes its contact buffer across all
        worlds; C MuJoCo sees up to ~32 contacts per world on these scenes, so 64 leaves room). `camera`: a
        pointcloud.CameraSpec to place before the model goes to the device (for rendering). `retaining_wall`:
        keep the table's retaining wall (metaworld's scene) or leave it out (the reference's). `render_sites`:
        the clouds see metaworld's visible sites, its target marker among them, as the reference's renderer
        draws them (`load_model`); physics is unchanged."""
        self.task = task
        self.impl = impl
        self.mj_model = load_model(task, retaining_wall, render_sites)
        if camera is not None:
            from .pointcloud import place_camera  # pylint: disable=import-outside-toplevel

            place_camera(self.mj_model, camera)
        self.scene = Scene(self.mj_model)
        tmpl = hand_reset_template(self.mj_model, task)
        self._qpos0 = jnp.asarray(tmpl.qpos, jnp.float32)
        self._qvel0 = jnp.asarray(tmpl.qvel, jnp.float32)
        self._mocap_pos0 = jnp.asarray(tmpl.mocap_pos, jnp.float32)
        self._mocap_quat0 = jnp.asarray(tmpl.mocap_quat, jnp.float32)
        self._ctrl0 = jnp.asarray(tmpl.ctrl, jnp.float32)
        self._hand_mocap = self.scene.mocap("mocap")
        # metaworld moves its target site to the target after every step (not at reset).
        self._marker_mocap = (self.scene.mocap(TARGET_MARKER)
                              if render_sites and task.target_site is not None else None)
        self._ids = dict(hand=self.scene.body("hand"), right=self.scene.body("rightclaw"),
                         left=self.scene.body("leftclaw"))
        self._pads = (self.scene.site("rightEndEffector"), self.scene.site("leftEndEffector"))
        self.mjx_model = mjx.put_model(self.mj_model, impl=impl)
        self.batch = batch
        self._data0 = mjx.make_data(self.mj_model, impl=impl, naconmax=contacts_per_world * batch, njmax=njmax)
        low = task.mocap_low if task.mocap_low is not None else task.hand_low
        high = task.mocap_high if task.mocap_high is not None else task.hand_high
        self._mocap_low, self._mocap_high = jnp.asarray(low), jnp.asarray(high)
        self._obs_low = jnp.concatenate([jnp.asarray(HAND_SPACE_LOW), jnp.array([-1.0]), jnp.full(OBS_OBJ_MAX, -jnp.inf)])
        self._obs_high = jnp.concatenate([jnp.asarray(HAND_SPACE_HIGH), jnp.array([1.0]), jnp.full(OBS_OBJ_MAX, jnp.inf)])
        self._goal_low, self._goal_high = jnp.asarray(task.goal_low), jnp.asarray(task.goal_high)

    # -- Brax Env interface -------------------------------------------------------------------------------------

    @property
    def observation_size(self) -> int:
        return 39

    @property
    def action_size(self) -> int:
        return 4

    @property
    def backend(self) -> str:
        return f"mjx-{self.impl}"

    def reset(self, rng: jax.Array) -> State:
        r = self.task.reset(self.scene, rng, self._qpos0, self._mocap_pos0)
        mocap_pos = self._mocap_pos0 if r.mocap_pos is None else r.mocap_pos
        d = self._data0.replace(
            qpos=r.qpos.astype(jnp.float32),
            # the hand reset's velocities, as metaworld keeps them, but for those the task's reset zeroes
            qvel=self._qvel0.at[jnp.asarray(r.zero_qvel, jnp.int32)].set(0.0) if r.zero_qvel else self._qvel0,
            mocap_pos=mocap_pos,
            mocap_quat=self._mocap_quat0,
            ctrl=self._ctrl0,
        )
        d = mjx.forward(self.mjx_model, d)
        info = {"goal": r.goal.astype(jnp.float32), **r.extra}
        current = self._current_obs(d)
        obs = self._obs(current, current, info["goal"])
        info["prev_obs"] = current
        success = self.task.success(self.scene, obs, d, info).astype(jnp.float32)
        zero = jnp.zeros(())
        return State(d, obs, success, zero, self._metrics(success, obs, d, info), info)

    def step(self, state: State, action: jax.Array) -> State:
        a = jnp.clip(action, -1.0, 1.0)
        d = state.pipeline_state
        pos = d.mocap_pos.at[self._hand_mocap].add(a[:3] * ACTION_SCALE)
        pos = pos.at[self._hand_mocap].set(jnp.clip(pos[self._hand_mocap], self._mocap_low, self._mocap_high))
        quat = d.mocap_quat.at[self._hand_mocap].set(jnp.asarray(MOCAP_QUAT))
        d = d.replace(mocap_pos=pos, mocap_quat=quat, ctrl=jnp.stack([action[3], -action[3]]))
        for _ in range(FRAME_SKIP):
            d = mjx.step(self.mjx_model, d)
        if self._marker_mocap is not None:
            d = d.replace(mocap_pos=d.mocap_pos.at[self._marker_mocap].set(state.info[self.task.target_at]))
        d = mjx.forward(self.mjx_model, d)
        current = self._current_obs(d)
        obs = self._obs(current, state.info["prev_obs"], state.info["goal"])
        info = {**state.info, "prev_obs": current}
        success = self.task.success(self.scene, obs, d, info).astype(jnp.float32)
        # The reward is the success indicator: metaworld's shaped rewards are not reproduced (see the README).
        return state.replace(pipeline_state=d, obs=obs, reward=success, metrics=self._metrics(success, obs, d, info),
                             info=info)

    def _metrics(self, success, obs, d, info) -> dict:
        dist = self.task.goal_distance(self.scene, obs, d, info).astype(jnp.float32)
        # The gripper (metaworld's tcp_center, between the finger pads) to the first observed object: whether a
        # failed episode ever reached what it had to move.
        tcp = (d.site_xpos[self._pads[0]] + d.site_xpos[self._pads[1]]) / 2
        reach = jnp.linalg.norm(tcp - obs[4:7]).astype(jnp.float32)
        return {"success": success, "goal_distance": dist, "hand_to_object": reach}

    # -- observation ----------------------------------------------------------------------------------------

    def _current_obs(self, d) -> jax.Array:
        hand = d.xpos[self._ids["hand"]]
        gap = jnp.linalg.norm(d.xpos[self._ids["right"]] - d.xpos[self._ids["left"]])
        gripper = jnp.clip(gap / 0.1, 0.0, 1.0)
        pos, quat = self.task.objects(self.scene, d)
        k = pos.shape[0] // 3
        parts = [jnp.concatenate([pos[3 * i:3 * i + 3], quat[4 * i:4 * i + 4]]) for i in range(k)]
        objs = jnp.concatenate(parts) if parts else jnp.zeros(0)
        objs = jnp.pad(objs, (0, OBS_OBJ_MAX - objs.shape[0]))
        return jnp.clip(jnp.concatenate([hand, gripper[None], objs]), self._obs_low, self._obs_high)

    def _obs(self, current: jax.Array, prev: jax.Array, goal: jax.Array) -> jax.Array:
        return jnp.concatenate([current, prev, jnp.clip(goal, self._goal_low, self._goal_high)])


def uniform(key: jax.Array, low, high) -> jax.Array:
    low, high = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
    return jax.random.uniform(key, low.shape, jnp.float32, low, high)


def first_valid(key: jax.Array, sample: Callable[[jax.Array], jax.Array], valid: Callable[[jax.Array], jax.Array],
                tries: int = 32) -> jax.Array:
    """Rejection sampling without a data-dependent loop: draw `tries` candidates and keep the first valid one
    (metaworld redraws until valid; with `tries` candidates the chance that none is valid is negligible for its
    constraints, and the last candidate is used then)."""
    cands = jax.vmap(sample)(jax.random.split(key, tries))
    ok = jax.vmap(valid)(cands)
    idx = jnp.where(ok.any(), jnp.argmax(ok), tries - 1)
    return cands[idx]
