"""The paper's MetaWorld tasks as `TaskDef`s: reset ranges, objects in the observation and success, written from
the behaviour of metaworld 3.1.1's v3 environments (its numbers are facts; the code is this project's).
Reward shaping is not reproduced: the environment's reward is the success indicator.

Observations follow metaworld's exactly, quirks included: where a v3 env reads an object's orientation from
`data.body(..).xquat` the observation carries MuJoCo's (w, x, y, z); where it converts a rotation matrix with
scipy it carries (x, y, z, w) (`rotmat_to_quat_xyzw`)."""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from .metaworld_env import Reset, Scene, TaskDef, first_valid, object_to_goal, rotmat_to_quat_xyzw, uniform
from .registry import DIFFICULTY

# metaworld's hand limits shared by most v3 envs.
_HAND_LOW = (-0.5, 0.40, 0.05)
_HAND_HIGH = (0.5, 1.0, 0.5)
_HAND_INIT = (0.0, 0.6, 0.2)


@dataclasses.dataclass(frozen=True)
class SampledReset:
    """A `TaskDef.reset` in metaworld's two steps, kept apart so tests can replay metaworld's own draws:
    `sample` draws the reset vector uniformly from [low, high] (metaworld's _random_reset_space), redrawing while
    `valid` fails; `place` turns one vector into the episode's start."""

    low: tuple[float, ...]
    high: tuple[float, ...]
    # (scene, vector, template qpos, template mocap_pos) -> Reset
    place: Callable[[Scene, jax.Array, jax.Array, jax.Array], Reset]
    valid: Callable[[jax.Array], jax.Array] | None = None

    def sample(self, key: jax.Array) -> jax.Array:
        def draw(k):
            return uniform(k, self.low, self.high)

        return draw(key) if self.valid is None else first_valid(key, draw, self.valid)

    def __call__(self, s: Scene, key: jax.Array, qpos0: jax.Array, mocap0: jax.Array) -> Reset:
        return self.place(s, self.sample(key), qpos0, mocap0)


def _apart(min_dist: float):
    """metaworld's redraw condition: the first and second xy of the vector at least `min_dist` apart."""

    def valid(v):
        return jnp.linalg.norm(v[:2] - v[3:5]) >= min_dist

    return valid


# -- scene helpers ------------------------------------------------------------------------------------------


def _joint_adr(s: Scene, body: str) -> int:
    """qpos address of a body's (first) joint: metaworld's object joints are mostly unnamed."""
    return int(s.m.jnt_qposadr[s.m.body_jntadr[s.body(body)]])


def _dof_adr(s: Scene, body: str) -> int:
    """qvel address of a body's (first) joint."""
    return int(s.m.jnt_dofadr[s.m.body_jntadr[s.body(body)]])


def _sensor_adr(s: Scene, name: str) -> int:
    i = mujoco.mj_name2id(s.m, mujoco.mjtObj.mjOBJ_SENSOR, name)
    if i < 0:
        raise KeyError(f"no sensor named `{name}` in the scene")
    return int(s.m.sensor_adr[i])


def _set_xyz(s: Scene, qpos: jax.Array, body: str, pos) -> jax.Array:
    """metaworld's _set_obj_xyz: the free body's position only (its orientation stays as the hand reset left it)."""
    adr = _joint_adr(s, body)
    return qpos.at[adr:adr + 3].set(pos)


def _move(s: Scene, mocap: jax.Array, body: str, pos) -> jax.Array:
    """Place a movable (mocap-made) static body, as metaworld's `model.body(..).pos = pos`."""
    return mocap.at[s.mocap(body)].set(pos)


def _site_offset(s: Scene, site: str, body: str) -> np.ndarray:
    """A site's world position minus `body`'s origin, for a site fixed to `body` (no joints in between) and
    `body` at its scene orientation (movable bodies keep theirs)."""
    sid = s.site(site)
    pos, b = np.array(s.m.site_pos[sid], np.float64), int(s.m.site_bodyid[sid])
    while True:
        rotated = np.zeros(3)
        mujoco.mju_rotVecQuat(rotated, pos, s.m.body_quat[b])
        if b == s.body(body):
            return rotated
        if s.m.body_jntnum[b] or b == 0:
            raise ValueError(f"site `{site}` is not rigidly attached to body `{body}`")
        pos, b = rotated + s.m.body_pos[b], int(s.m.body_parentid[b])


def _static_site_z(s: Scene, site: str) -> float:
    """Height of a site at the scene's initial configuration (for sites that only move in the plane)."""
    d = mujoco.MjData(s.m)
    mujoco.mj_kinematics(s.m, d)
    return float(d.site_xpos[s.site(site)][2])


def _quat_rotate(q: jax.Array, v: jax.Array) -> jax.Array:
    """Rotate v by the unit quaternion q = (w, x, y, z)."""
    w, u = q[0], q[1:]
    return v + 2.0 * jnp.cross(u, jnp.cross(u, v) + w * v)


def _rest_geom_z(s: Scene, qpos0: jax.Array, body: str, geom: str) -> jax.Array:
    """World height of a geom of a free body at the template state (metaworld reads it after the hand reset)."""
    g = s.geom(geom)
    if int(s.m.geom_bodyid[g]) != s.body(body):
        raise ValueError(f"geom `{geom}` is not on body `{body}`")
    adr = _joint_adr(s, body)
    return qpos0[adr + 2] + _quat_rotate(qpos0[adr + 3:adr + 7], jnp.asarray(s.m.geom_pos[g]))[2]


# -- observed objects ---------------------------------------------------------------------------------------


def _body_pos_geom_quat(body: str, geom: str):
    """Objects = one body's position and one geom's orientation (the common metaworld case)."""

    def objects(s: Scene, d):
        return d.xpos[s.body(body)], rotmat_to_quat_xyzw(d.geom_xmat[s.geom(geom)].reshape(3, 3))

    return objects


def _geom_pos_quat(geom: str):
    def objects(s: Scene, d):
        g = s.geom(geom)
        return d.geom_xpos[g], rotmat_to_quat_xyzw(d.geom_xmat[g].reshape(3, 3))

    return objects


def _body_pos_xquat(body: str):
    """A body's position and its MuJoCo quaternion (w, x, y, z), as metaworld reads `xquat` unconverted."""

    def objects(s: Scene, d):
        b = s.body(body)
        return d.xpos[b], d.xquat[b]

    return objects


def _body_pos_quat(body: str):
    """A body's position and its orientation from xmat (x, y, z, w)."""

    def objects(s: Scene, d):
        b = s.body(body)
        return d.xpos[b], rotmat_to_quat_xyzw(d.xmat[b].reshape(3, 3))

    return objects


def _near_goal(radius: float):
    """Success = the observed object within `radius` of the goal."""

    def success(s: Scene, obs, d, info):
        return object_to_goal(s, obs, d, info) <= radius

    return success


def _set_free_body(s: Scene, qpos: jax.Array, joint: str, pos: jax.Array) -> jax.Array:
    adr = s.qpos_adr(joint)
    return qpos.at[adr:adr + 3].set(pos)


# -- push ---------------------------------------------------------------------------------------------------

_PUSH_OBJ = ((-0.1, 0.6, 0.02), (0.1, 0.7, 0.02))
_PUSH_GOAL = ((-0.1, 0.8, 0.01), (0.1, 0.9, 0.02))


def _push_reset(s: Scene, key, qpos0, mocap0) -> Reset:
    lo = jnp.concatenate([jnp.asarray(_PUSH_OBJ[0]), jnp.asarray(_PUSH_GOAL[0])])
    hi = jnp.concatenate([jnp.asarray(_PUSH_OBJ[1]), jnp.asarray(_PUSH_GOAL[1])])
    # Object and goal at least 0.15 apart in the plane (metaworld redraws until they are).
    v = first_valid(key, lambda k: uniform(k, lo, hi), lambda v: jnp.linalg.norm(v[:2] - v[3:5]) >= 0.15)
    z = qpos0[s.qpos_adr("objjoint") + 2]  # the object's resting height (its body frame sits on the table)
    obj = jnp.stack([v[0], v[1], z])
    goal = jnp.stack([v[3], v[4], z])
    return Reset(qpos=_set_free_body(s, qpos0, "objjoint", obj), goal=goal, extra={"obj_init_pos": obj})


PUSH = TaskDef(
    name="push",
    xml="sawyer_xyz/sawyer_push_v3.xml",
    hand_init_pos=(0.0, 0.6, 0.2),
    hand_low=(-0.5, 0.40, 0.05),
    hand_high=(0.5, 1.0, 0.5),
    goal_low=_PUSH_GOAL[0],
    goal_high=_PUSH_GOAL[1],
    reset=_push_reset,
    objects=_body_pos_geom_quat("obj", "objGeom"),
    success=_near_goal(0.05),
    difficulty=DIFFICULTY["push"],
)


# -- dial-turn ----------------------------------------------------------------------------------------------
# The dial (a static body carrying the knob's hinge) is moved; the observed point is on the dial's rim at the
# knob's angle; the goal is 3 cm further along y and 3 cm up from the dial's base.

_DIAL_RADIUS = 0.05


def _dial_place(s: Scene, v, qpos0, mocap0) -> Reset:
    return Reset(qpos=qpos0, goal=v + jnp.array([0.0, 0.03, 0.03]), mocap_pos=_move(s, mocap0, "dial", v),
                 extra={"obj_init_pos": v})


def _dial_objects(s: Scene, d):
    angle = d.qpos[s.qpos_adr("knob_Joint_1")]
    rim = jnp.stack([jnp.sin(angle), -jnp.cos(angle), jnp.zeros_like(angle)]) * _DIAL_RADIUS
    b = s.body("dial")
    return d.xpos[b] + rim, d.xquat[b]


DIAL_TURN = TaskDef(
    name="dial-turn",
    xml="sawyer_xyz/sawyer_dial.xml",
    hand_init_pos=_HAND_INIT,
    hand_low=_HAND_LOW,
    hand_high=_HAND_HIGH,
    goal_low=(-0.1, 0.73, 0.0299),
    goal_high=(0.1, 0.83, 0.0301),
    reset=SampledReset(low=(-0.1, 0.7, 0.0), high=(0.1, 0.8, 0.0), place=_dial_place),
    objects=_dial_objects,
    success=_near_goal(0.07),
    movable_bodies=("dial",),
    difficulty=DIFFICULTY["dial-turn"],
)


# -- handle-press -------------------------------------------------------------------------------------------
# The handle's box is moved and the handle set 1 mm down its slide; the goal is the box's `goalPress` site.


def _handle_press_place(s: Scene, v, qpos0, mocap0) -> Reset:
    qpos = qpos0.at[_joint_adr(s, "handle_link")].set(-0.001)
    goal = v + jnp.asarray(_site_offset(s, "goalPress", "box"))
    return Reset(qpos=qpos, goal=goal, mocap_pos=_move(s, mocap0, "box", v), extra={"obj_init_pos": v})


def _handle_objects(s: Scene, d):
    return d.site_xpos[s.site("handleStart")], jnp.zeros(4)  # metaworld observes no orientation here


def _handle_to_goal(s: Scene, obs, d, info):
    return jnp.abs(obs[6] - info["goal"][2])  # the handle's height against the goal's


def _handle_press_success(s: Scene, obs, d, info):
    return _handle_to_goal(s, obs, d, info) <= 0.02  # pressed: within 2 cm of the goal's height


HANDLE_PRESS = TaskDef(
    name="handle-press",
    xml="sawyer_xyz/sawyer_handle_press.xml",
    hand_init_pos=_HAND_INIT,
    hand_low=_HAND_LOW,
    hand_high=_HAND_HIGH,
    goal_low=(-0.1, 0.55, 0.04),
    goal_high=(0.1, 0.70, 0.08),
    reset=SampledReset(low=(-0.1, 0.8, -0.001), high=(0.1, 0.9, 0.001), place=_handle_press_place),
    objects=_handle_objects,
    success=_handle_press_success,
    goal_distance=_handle_to_goal,
    movable_bodies=("box",),
    difficulty=DIFFICULTY["handle-press"],
    target_site=None,  # metaworld moves no site to its target here
)


# -- peg-unplug-side ----------------------------------------------------------------------------------------
# The socket box is moved and the plug put in it, upright; the goal is 15 cm out along +x.

_PLUG_IN_BOX = (0.044, 0.0, 0.131)
_UNPLUG_BOX = ((-0.25, 0.6, -0.001), (-0.15, 0.8, 0.001))


def _peg_unplug_place(s: Scene, v, qpos0, mocap0) -> Reset:
    plug = v + jnp.asarray(_PLUG_IN_BOX)
    adr = _joint_adr(s, "plug1")
    qpos = qpos0.at[adr:adr + 7].set(jnp.concatenate([plug, jnp.array([1.0, 0.0, 0.0, 0.0])]))
    return Reset(qpos=qpos, goal=plug + jnp.array([0.15, 0.0, 0.0]), mocap_pos=_move(s, mocap0, "box", v),
                 extra={"obj_init_pos": plug + jnp.asarray(_site_offset(s, "pegEnd", "plug1"))})


def _peg_unplug_objects(s: Scene, d):
    return d.site_xpos[s.site("pegEnd")], d.xquat[s.body("plug1")]


PEG_UNPLUG_SIDE = TaskDef(
    name="peg-unplug-side",
    xml="sawyer_xyz/sawyer_peg_unplug_side.xml",
    hand_init_pos=_HAND_INIT,
    hand_low=_HAND_LOW,
    hand_high=_HAND_HIGH,
    goal_low=tuple(np.add(_UNPLUG_BOX[0], (0.194, 0.0, 0.131))),
    goal_high=tuple(np.add(_UNPLUG_BOX[1], (0.194, 0.0, 0.131))),
    reset=SampledReset(low=_UNPLUG_BOX[0], high=_UNPLUG_BOX[1], place=_peg_unplug_place),
    objects=_peg_unplug_objects,
    success=_near_goal(0.07),
    movable_bodies=("box",),
    difficulty=DIFFICULTY["peg-unplug-side"],
)


# -- bin-picking --------------------------------------------------------------------------------------------
# metaworld draws (cube, goal) but uses only the cube's xy (at its resting height); the goal is the fixed
# target bin's position.

_BIN_GOAL = ((0.1199, 0.699, -0.001), (0.1201, 0.701, 0.001))


def _bin_picking_place(s: Scene, v, qpos0, mocap0) -> Reset:
    z = qpos0[_joint_adr(s, "obj") + 2]
    obj = jnp.stack([v[0], v[1], z])
    goal = jnp.asarray(s.m.body_pos[s.body("bin_goal")], jnp.float32)  # a child of the world body
    return Reset(qpos=_set_xyz(s, qpos0, "obj", obj), goal=goal, extra={"obj_init_pos": obj})


BIN_PICKING = TaskDef(
    name="bin-picking",
    xml="sawyer_xyz/sawyer_bin_picking.xml",
    hand_init_pos=_HAND_INIT,
    hand_low=(-0.5, 0.40, 0.07),
    hand_high=_HAND_HIGH,
    goal_low=_BIN_GOAL[0],
    goal_high=_BIN_GOAL[1],
    reset=SampledReset(low=(-0.21, 0.65, 0.02) + _BIN_GOAL[0], high=(-0.03, 0.75, 0.02) + _BIN_GOAL[1],
                       place=_bin_picking_place),
    objects=_body_pos_xquat("obj"),
    success=_near_goal(0.05),
    difficulty=DIFFICULTY["bin-picking"],
    target_site=None,  # metaworld moves no site to its target here
)


# -- coffee-pull --------------------------------------------------------------------------------------------
# The mug goes to the drawn point (its free joint comes first in this scene's qpos) with the machine 22 cm behind
# it; the goal is drawn at least 15 cm from the mug in the plane. metaworld's placement zeroes qvel[9:15]
# literally; with the mug's free joint at dofs 0-5 those are the arm's last joints and the fingers, not the
# mug's, so the same dofs are zeroed here (the rest keep the hand reset's velocities).

_COFFEE_GOAL = ((-0.1, 0.55, -0.001), (0.1, 0.65, 0.001))


def _coffee_pull_place(s: Scene, v, qpos0, mocap0) -> Reset:
    mug = v[:3]
    mocap = _move(s, mocap0, "coffee_machine", mug + jnp.array([0.0, 0.22, 0.0]))
    return Reset(
        qpos=_set_xyz(s, qpos0, "obj", mug),
        goal=v[3:],
        mocap_pos=mocap,
        extra={"obj_init_pos": mug},
        zero_qvel=tuple(range(9, 15)),
    )


COFFEE_PULL = TaskDef(
    name="coffee-pull",
    xml="sawyer_xyz/sawyer_coffee.xml",
    hand_init_pos=(0.0, 0.4, 0.2),
    hand_low=_HAND_LOW,
    hand_high=_HAND_HIGH,
    goal_low=_COFFEE_GOAL[0],
    goal_high=_COFFEE_GOAL[1],
    reset=SampledReset(low=(-0.05, 0.7, -0.001) + _COFFEE_GOAL[0], high=(0.05, 0.75, 0.001) + _COFFEE_GOAL[1],
                       place=_coffee_pull_place, valid=_apart(0.15)),
    objects=_body_pos_geom_quat("obj", "mug"),
    success=_near_goal(0.07),
    movable_bodies=("coffee_machine",),
    difficulty=DIFFICULTY["coffee-pull"],
    target_site="mug_goal",
)


# -- peg-insert-side ----------------------------------------------------------------------------------------
# Peg and hole box drawn at least 10 cm apart; the goal is the hole, offset from the box's origin. Success
# measures the peg's head, with y and z errors counted double.

_HOLE_IN_BOX = (0.03, 0.0, 0.13)
_PEG_BOX = ((-0.35, 0.4, -0.001), (-0.25, 0.7, 0.001))


def _peg_insert_place(s: Scene, v, qpos0, mocap0) -> Reset:
    peg, box = v[:3], v[3:]
    return Reset(qpos=_set_xyz(s, qpos0, "peg", peg), goal=box + jnp.asarray(_HOLE_IN_BOX),
                 mocap_pos=_move(s, mocap0, "box", box), extra={"obj_init_pos": peg})


def _peg_insert_objects(s: Scene, d):
    g = s.site("pegGrasp")
    return d.site_xpos[g], rotmat_to_quat_xyzw(d.site_xmat[g].reshape(3, 3))


def _peg_head_to_goal(s: Scene, obs, d, info):
    head = d.site_xpos[s.site("pegHead")]
    return jnp.linalg.norm((head - info["goal"]) * jnp.array([1.0, 2.0, 2.0]))  # y and z weigh twice


def _peg_insert_success(s: Scene, obs, d, info):
    return _peg_head_to_goal(s, obs, d, info) <= 0.07


PEG_INSERT_SIDE = TaskDef(
    name="peg-insert-side",
    xml="sawyer_xyz/sawyer_peg_insertion_side.xml",
    hand_init_pos=_HAND_INIT,
    hand_low=_HAND_LOW,
    hand_high=_HAND_HIGH,
    goal_low=tuple(np.add(_PEG_BOX[0], _HOLE_IN_BOX)),
    goal_high=tuple(np.add(_PEG_BOX[1], _HOLE_IN_BOX)),
    reset=SampledReset(low=(0.0, 0.5, 0.02) + _PEG_BOX[0], high=(0.2, 0.7, 0.02) + _PEG_BOX[1],
                       place=_peg_insert_place, valid=_apart(0.1)),
    objects=_peg_insert_objects,
    success=_peg_insert_success,
    goal_distance=_peg_head_to_goal,
    movable_bodies=("box",),
    difficulty=DIFFICULTY["peg-insert-side"],
)


# -- push-wall / pick-place-wall ----------------------------------------------------------------------------
# Puck and goal drawn at least 15 cm apart, on either side of a fixed wall. Observed: the puck geom.

_WALL_OBJ = ((-0.05, 0.6, 0.015), (0.05, 0.65, 0.015))
_PUSH_WALL_GOAL = ((-0.05, 0.85, 0.01), (0.05, 0.9, 0.02))
_PICK_PLACE_WALL_GOAL = ((-0.05, 0.85, 0.05), (0.05, 0.9, 0.3))


def _push_wall_place(s: Scene, v, qpos0, mocap0) -> Reset:
    # metaworld puts both the puck's body origin and the goal at the puck geom's height after the hand reset.
    z = _rest_geom_z(s, qpos0, "obj", "objGeom")
    obj = jnp.stack([v[0], v[1], z])
    return Reset(qpos=_set_xyz(s, qpos0, "obj", obj), goal=jnp.stack([v[3], v[4], z]), extra={"obj_init_pos": obj})


def _pick_place_wall_place(s: Scene, v, qpos0, mocap0) -> Reset:
    return Reset(qpos=_set_xyz(s, qpos0, "obj", v[:3]), goal=v[3:], extra={"obj_init_pos": v[:3]})


PUSH_WALL = TaskDef(
    name="push-wall",
    xml="sawyer_xyz/sawyer_push_wall_v3.xml",
    hand_init_pos=_HAND_INIT,
    hand_low=_HAND_LOW,
    hand_high=_HAND_HIGH,
    goal_low=_PUSH_WALL_GOAL[0],
    goal_high=_PUSH_WALL_GOAL[1],
    reset=SampledReset(low=_WALL_OBJ[0] + _PUSH_WALL_GOAL[0], high=_WALL_OBJ[1] + _PUSH_WALL_GOAL[1],
                       place=_push_wall_place, valid=_apart(0.15)),
    objects=_geom_pos_quat("objGeom"),
    success=_near_goal(0.07),
    difficulty=DIFFICULTY["push-wall"],
)

PICK_PLACE_WALL = TaskDef(
    name="pick-place-wall",
    xml="sawyer_xyz/sawyer_pick_place_wall_v3.xml",
    hand_init_pos=_HAND_INIT,
    hand_low=_HAND_LOW,
    hand_high=_HAND_HIGH,
    goal_low=_PICK_PLACE_WALL_GOAL[0],
    goal_high=_PICK_PLACE_WALL_GOAL[1],
    reset=SampledReset(low=_WALL_OBJ[0] + _PICK_PLACE_WALL_GOAL[0], high=_WALL_OBJ[1] + _PICK_PLACE_WALL_GOAL[1],
                       place=_pick_place_wall_place, valid=_apart(0.15)),
    objects=_geom_pos_quat("objGeom"),
    success=_near_goal(0.07),
    difficulty=DIFFICULTY["pick-place-wall"],
)


# -- soccer -------------------------------------------------------------------------------------------------
# Ball and goal at least 15 cm apart; the goal frame (a static body) is moved onto the goal.

_SOCCER_GOAL = ((-0.1, 0.8, 0.0), (0.1, 0.9, 0.0))


def _soccer_place(s: Scene, v, qpos0, mocap0) -> Reset:
    ball = jnp.stack([v[0], v[1], 0.03])  # metaworld's fixed starting height
    return Reset(qpos=_set_xyz(s, qpos0, "soccer_ball", ball), goal=v[3:],
                 mocap_pos=_move(s, mocap0, "goal_whole", v[3:]), extra={"obj_init_pos": ball})


SOCCER = TaskDef(
    name="soccer",
    xml="sawyer_xyz/sawyer_soccer.xml",
    hand_init_pos=_HAND_INIT,
    hand_low=_HAND_LOW,
    hand_high=_HAND_HIGH,
    goal_low=_SOCCER_GOAL[0],
    goal_high=_SOCCER_GOAL[1],
    reset=SampledReset(low=(-0.1, 0.6, 0.03) + _SOCCER_GOAL[0], high=(0.1, 0.7, 0.03) + _SOCCER_GOAL[1],
                       place=_soccer_place, valid=_apart(0.15)),
    objects=_body_pos_quat("soccer_ball"),
    success=_near_goal(0.07),
    movable_bodies=("goal_whole",),
    difficulty=DIFFICULTY["soccer"],
)


# -- sweep --------------------------------------------------------------------------------------------------
# The cube is drawn on the table; the goal is off the table's edge at x = 0.5, level with the cube in y.


def _sweep_place(s: Scene, v, qpos0, mocap0) -> Reset:
    cube = jnp.stack([v[0], v[1], 0.02])  # metaworld's fixed starting height
    return Reset(qpos=_set_xyz(s, qpos0, "obj", cube), goal=jnp.stack([0.5, v[1], 0.01]),
                 extra={"obj_init_pos": cube})


SWEEP = TaskDef(
    name="sweep",
    xml="sawyer_xyz/sawyer_sweep_v3.xml",
    hand_init_pos=_HAND_INIT,
    hand_low=_HAND_LOW,
    hand_high=_HAND_HIGH,
    goal_low=(0.49, 0.6, 0.0),
    goal_high=(0.51, 0.7, 0.02),
    reset=SampledReset(low=(-0.1, 0.6, 0.02), high=(0.1, 0.7, 0.02), place=_sweep_place),
    objects=_body_pos_xquat("obj"),
    success=_near_goal(0.05),
    difficulty=DIFFICULTY["sweep"],
)


# -- pick-out-of-hole ---------------------------------------------------------------------------------------
# The puck always starts in the hole; the goal is drawn in the air above the table (the hand may go below the
# table's surface here: hand_low z = -0.05).

_HOLE_GOAL = ((-0.1, 0.5, 0.15), (0.1, 0.6, 0.3))


def _pick_out_of_hole_place(s: Scene, v, qpos0, mocap0) -> Reset:
    return Reset(qpos=_set_xyz(s, qpos0, "obj", v[:3]), goal=v[3:], extra={"obj_init_pos": v[:3]})


PICK_OUT_OF_HOLE = TaskDef(
    name="pick-out-of-hole",
    xml="sawyer_xyz/sawyer_pick_out_of_hole.xml",
    hand_init_pos=_HAND_INIT,
    hand_low=(-0.5, 0.40, -0.05),
    hand_high=_HAND_HIGH,
    goal_low=_HOLE_GOAL[0],
    goal_high=_HOLE_GOAL[1],
    reset=SampledReset(low=(0.0, 0.75, 0.02) + _HOLE_GOAL[0], high=(0.0, 0.75, 0.02) + _HOLE_GOAL[1],
                       place=_pick_out_of_hole_place, valid=_apart(0.15)),
    objects=_body_pos_xquat("obj"),
    success=_near_goal(0.07),
    difficulty=DIFFICULTY["pick-out-of-hole"],
    target_at="obj_init_pos",  # metaworld puts its goal site where the puck starts, in the hole
)


# -- stick-pull / stick-push --------------------------------------------------------------------------------
# Stick and goal drawn at least 10 cm apart; the thermos (a body on two slides) starts on its slides' (0, 0.09)
# for pull and (0, 0) for push. Observed: the stick's body and the thermos's `insertion` site (push shifts it
# 9 cm in y, onto the thermos's own origin); the second quaternion is zeros.
# Velocities: the hand reset knocks the thermos (its slides end near (0.06, 0.11), moving at about (0.58, -0.25)
# m/s). metaworld then zeroes qvel[9:15] (the stick's free joint) and qvel[16:18], meant for the slides; with the
# stick's 7 qpos / 6 dofs ahead of them that is obj_slidey's velocity only (index 17 is past the end), so the
# thermos starts sliding in x but not in y. Keeping obj_slidey's -0.25 m/s instead sends the thermos to its -y
# slide limit (handle at y ~0.31, past the hand's y >= 0.35), where the stick-pull expert cannot reach it.

_STICK_Z = 0.02  # metaworld's fixed starting height of the stick
_STICK_PULL_GOAL = ((0.35, 0.45, 0.0199), (0.45, 0.55, 0.0201))
_STICK_PUSH_GOAL = ((0.399, 0.55, 0.1319), (0.401, 0.6, 0.1321))
_THERMOS_SHIFT = (0.0, 0.09, 0.0)


def _stick_place(s: Scene, v, qpos0, thermos_slides, goal_z) -> Reset:
    stick = jnp.stack([v[0], v[1], _STICK_Z])
    qpos = _set_xyz(s, qpos0, "stick", stick)
    qpos = qpos.at[s.qpos_adr("obj_slidex")].set(thermos_slides[0]).at[s.qpos_adr("obj_slidey")].set(thermos_slides[1])
    goal = jnp.stack([v[3], v[4], jnp.asarray(goal_z, jnp.float32)])
    stick_dof = _dof_adr(s, "stick")
    zero = tuple(range(stick_dof, stick_dof + 6)) + (s.qvel_adr("obj_slidey"),)
    return Reset(qpos=qpos, goal=goal, extra={"stick_init_pos": stick}, zero_qvel=zero)


def _stick_pull_place(s: Scene, v, qpos0, mocap0) -> Reset:
    return _stick_place(s, v, qpos0, (0.0, 0.09), _STICK_Z)


def _stick_push_place(s: Scene, v, qpos0, mocap0) -> Reset:
    # The goal sits at the insertion site's height (the thermos's slides are horizontal, so it is fixed).
    return _stick_place(s, v, qpos0, (0.0, 0.0), _static_site_z(s, "insertion"))


def _stick_objects(thermos_shift):
    def objects(s: Scene, d):
        b = s.body("stick")
        pos = jnp.concatenate([d.xpos[b], d.site_xpos[s.site("insertion")] + jnp.asarray(thermos_shift)])
        quat = jnp.concatenate([rotmat_to_quat_xyzw(d.xmat[b].reshape(3, 3)), jnp.zeros(4)])
        return pos, quat

    return objects


def _thermos_to_goal(s: Scene, obs, d, info):
    return jnp.linalg.norm(obs[11:14] - info["goal"])  # the thermos (the second observed object)


def _stick_pull_success(s: Scene, obs, d, info):
    handle, end = obs[11:14], d.site_xpos[s.site("stick_end")]
    # The stick's end is in the thermos's handle: past it in x, within 4 cm in y and 6 cm in z.
    inserted = (end[0] >= handle[0]) & (jnp.abs(end[1] - handle[1]) <= 0.04) & (jnp.abs(end[2] - handle[2]) <= 0.06)
    return (_thermos_to_goal(s, obs, d, info) <= 0.12) & inserted


def _stick_push_success(s: Scene, obs, d, info):
    # metaworld requires a grasp: both finger pads pressing the stick, the gripper open reading > 0 and the stick
    # lifted 1 cm above its start; and the thermos within 12 cm of the goal.
    left = d.sensordata[_sensor_adr(s, "leftpad_stick")] > 0
    right = d.sensordata[_sensor_adr(s, "rightpad_stick")] > 0
    grasped = left & right & (obs[3] > 0) & (obs[6] - 0.01 > info["stick_init_pos"][2])
    return grasped & (_thermos_to_goal(s, obs, d, info) <= 0.12)


STICK_PULL = TaskDef(
    name="stick-pull",
    xml="sawyer_xyz/sawyer_stick_obj.xml",
    hand_init_pos=_HAND_INIT,
    hand_low=(-0.5, 0.35, 0.05),
    hand_high=_HAND_HIGH,
    goal_low=_STICK_PULL_GOAL[0],
    goal_high=_STICK_PULL_GOAL[1],
    reset=SampledReset(low=(-0.1, 0.55, 0.0) + _STICK_PULL_GOAL[0], high=(0.0, 0.65, 0.001) + _STICK_PULL_GOAL[1],
                       place=_stick_pull_place, valid=_apart(0.1)),
    objects=_stick_objects((0.0, 0.0, 0.0)),
    success=_stick_pull_success,
    goal_distance=_thermos_to_goal,
    difficulty=DIFFICULTY["stick-pull"],
)

STICK_PUSH = TaskDef(
    name="stick-push",
    xml="sawyer_xyz/sawyer_stick_obj.xml",
    hand_init_pos=_HAND_INIT,
    hand_low=_HAND_LOW,
    hand_high=_HAND_HIGH,
    goal_low=_STICK_PUSH_GOAL[0],
    goal_high=_STICK_PUSH_GOAL[1],
    reset=SampledReset(low=(-0.08, 0.58, 0.0) + _STICK_PUSH_GOAL[0], high=(-0.03, 0.62, 0.001) + _STICK_PUSH_GOAL[1],
                       place=_stick_push_place, valid=_apart(0.1)),
    objects=_stick_objects(_THERMOS_SHIFT),
    success=_stick_push_success,
    goal_distance=_thermos_to_goal,
    contact_sensors=(("leftpad_stick", "leftpad_geom", "objGeom"), ("rightpad_stick", "rightpad_geom", "objGeom")),
    difficulty=DIFFICULTY["stick-push"],
)


TASKS: dict[str, TaskDef] = {t.name: t for t in [
    DIAL_TURN, HANDLE_PRESS, PEG_UNPLUG_SIDE,
    BIN_PICKING, COFFEE_PULL, PEG_INSERT_SIDE, PUSH_WALL, SOCCER, SWEEP,
    PICK_OUT_OF_HOLE, PUSH,
    STICK_PULL, STICK_PUSH, PICK_PLACE_WALL,
]}


def get(name: str) -> TaskDef:
    if name not in TASKS:
        known = ", ".join(sorted(TASKS))
        planned = ", ".join(sorted(set(DIFFICULTY) - set(TASKS)))
        raise KeyError(f"no MJX task `{name}` (built: {known}; not built yet: {planned})")
    return TASKS[name]
