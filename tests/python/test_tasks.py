"""The MJX MetaWorld tasks (mjx_envs/python/afro_envs/tasks.py) against metaworld 3.1.1's own CPU envs.

Most checks run no MJX: the TaskDef functions only read fields (xpos, geom_xmat, site_xpos, sensordata, ...) that
C MuJoCo's MjData has under the same names, so they are evaluated on C MuJoCo data of the task's own model
(`load_model`: movable bodies made mocap, contact sensors added), into which metaworld's state is mirrored.

Per task:
- reset distribution: 256 draws of the sampler lie in metaworld's reset box, meet its redraw condition and
  spread over the box; the goals lie in metaworld's goal box;
- reset parity: metaworld's own draw (`_last_rand_vec`) placed by the TaskDef gives metaworld's goal, moved body
  poses, object placement and first observation;
- observation parity: metaworld's state mirrored into the task's model gives metaworld's observation;
- success parity: along a rollout of metaworld's env driven by the JAX expert, the TaskDef's success equals
  metaworld's `info["success"]` at every step (for stick-push this exercises the contact sensors), and its goal
  distance metaworld's `info["obj_to_target"]` (stick-pull: the distance its success thresholds, the thermos
  handle to the target; its obj_to_target is taken 5 cm further in x), and its hand-to-object distance
  metaworld's tcp_center to the first observed object.
One end-to-end MJX test (impl 'warp' on the CPU; the first compile takes minutes, kernels are cached in
~/.cache/warp) resets and steps a batch of two tasks with movable bodies / contact sensors.

metaworld's `reset_mocap_welds` writes weld `eq_data` rows of 11 entries; mujoco 3.17 has 12, so the module
fixture patches it to write the first 11 (as in test_experts.py).
"""
from __future__ import annotations

import contextlib
import pathlib
import sys
import types
import warnings

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "mjx_envs" / "python"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402

from afro_envs import metaworld_env as mwe  # noqa: E402
from afro_envs.experts import EXPERTS  # noqa: E402
from afro_envs.tasks import TASKS  # noqa: E402

NEW_TASKS = ["dial-turn", "handle-press", "peg-unplug-side", "bin-picking", "coffee-pull", "peg-insert-side",
             "push-wall", "soccer", "sweep", "pick-out-of-hole", "stick-pull", "stick-push", "pick-place-wall"]
# metaworld's redraw conditions: the first two xy of the reset vector at least this far apart.
MIN_APART = {"coffee-pull": 0.15, "peg-insert-side": 0.1, "push-wall": 0.15, "soccer": 0.15,
             "pick-out-of-hole": 0.15, "stick-pull": 0.1, "stick-push": 0.1, "pick-place-wall": 0.15}
ARM_JOINTS = [f"right_j{i}" for i in range(7)] + ["r_close", "l_close"]
# metaworld runs its hand reset with the static bodies already moved to the episode's poses, our template with the
# scene's default ones. That only matters in handle-press, where the handle touches the left finger during the
# hand reset: the redundant arm ends up to ~2e-3 rad from metaworld's (the hand within 5e-5 m).
ARM_QPOS_ATOL = 5e-3
N_RESETS = 256
PARITY_SEEDS = (0, 1, 2)
ROLLOUT_SEEDS = (10, 11)
STEPS = 200
# metaworld's dial-turn reset observation is read before any forward pass after the hand reset, so its hand position
# lags the state by 8.3e-5 m (the same for every seed); ours is current. Every other difference is below 1e-7.
OBS_ATOL = 1e-4


# ----------------------------------------------------------------------------------------------------
# metaworld
# ----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module", autouse=True)
def _patched_metaworld():
    from afro_envs.metaworld_compat import patched_metaworld

    with patched_metaworld():
        yield


def make_env(task: str, seed: int):
    """metaworld's goal-observable env for `task`, its reset draw fixed by `seed`. Callers reset it once more: the
    constructor's own reset draws twice, so its state is not that of a regular reset with the frozen draw."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-v3-goal-observable"](seed=seed)
    assert env._partially_observable is False
    return env


@contextlib.contextmanager
def _quiet():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


# ----------------------------------------------------------------------------------------------------
# The task's model in C MuJoCo, and the observation built by MetaWorldEnv's own code
# ----------------------------------------------------------------------------------------------------


class Ours:
    """One task's model, hand-reset template and observation code, on C MuJoCo data."""

    def __init__(self, name: str):
        self.task = TASKS[name]
        self.m = mwe.load_model(self.task)
        self.d = mujoco.MjData(self.m)
        self.scene = mwe.Scene(self.m)
        tmpl = mwe.hand_reset_template(self.m, self.task)
        self.qpos0, self.mocap_pos0, self.mocap_quat0 = tmpl.qpos.copy(), tmpl.mocap_pos.copy(), tmpl.mocap_quat.copy()
        s = self.scene
        self.arm_qpos = np.array([s.qpos_adr(j) for j in ARM_JOINTS])
        # What MetaWorldEnv._current_obs / _obs read from `self` (built from the module's own constants).
        self.view = types.SimpleNamespace(
            task=self.task, scene=s,
            _ids=dict(hand=s.body("hand"), right=s.body("rightclaw"), left=s.body("leftclaw")),
            _pads=(s.site("rightEndEffector"), s.site("leftEndEffector")),
            _obs_low=np.concatenate([mwe.HAND_SPACE_LOW, [-1.0], np.full(mwe.OBS_OBJ_MAX, -np.inf)]),
            _obs_high=np.concatenate([mwe.HAND_SPACE_HIGH, [1.0], np.full(mwe.OBS_OBJ_MAX, np.inf)]),
            _goal_low=np.asarray(self.task.goal_low), _goal_high=np.asarray(self.task.goal_high))

    def current_obs(self) -> np.ndarray:
        return np.asarray(mwe.MetaWorldEnv._current_obs(self.view, self.d))

    def obs(self, prev: np.ndarray, goal) -> np.ndarray:
        return np.asarray(mwe.MetaWorldEnv._obs(self.view, jnp.asarray(self.current_obs()), jnp.asarray(prev),
                                                jnp.asarray(goal)))

    def success(self, obs, info) -> bool:
        return bool(self.task.success(self.scene, jnp.asarray(obs), self.d, info))

    def metrics(self, obs, info) -> dict[str, float]:
        m = mwe.MetaWorldEnv._metrics(self.view, jnp.float32(0.0), jnp.asarray(obs), self.d, info)
        return {k: float(v) for k, v in m.items()}

    def mirror(self, env) -> None:
        """Put metaworld's state into our data: joints, controls, mocap, the poses of the static bodies metaworld
        moved (our mocap rows) and the solver's warm start (so contact forces are the same), then forward."""
        src, d = env.data, self.d
        d.qpos[:], d.qvel[:], d.ctrl[:] = src.qpos, src.qvel, src.ctrl
        d.qacc_warmstart[:] = src.qacc_warmstart
        hand, src_hand = self.scene.mocap("mocap"), int(env.model.body_mocapid[env.model.body("mocap").id])
        d.mocap_pos[hand], d.mocap_quat[hand] = src.mocap_pos[src_hand], src.mocap_quat[src_hand]
        for body in self.task.movable_bodies:
            i = self.scene.mocap(body)
            d.mocap_pos[i], d.mocap_quat[i] = env.model.body(body).pos, env.model.body(body).quat
        mujoco.mj_forward(self.m, d)

    def start(self, r: mwe.Reset) -> None:
        """Our own episode start: the template with the Reset's qpos and mocap, at rest, forwarded."""
        d = self.d
        mujoco.mj_resetData(self.m, d)
        d.qpos[:] = np.asarray(r.qpos)
        d.mocap_pos[:] = self.mocap_pos0 if r.mocap_pos is None else np.asarray(r.mocap_pos)
        d.mocap_quat[:] = self.mocap_quat0
        mujoco.mj_forward(self.m, d)


_OURS: dict[str, Ours] = {}


def ours(name: str) -> Ours:
    if name not in _OURS:
        _OURS[name] = Ours(name)
    return _OURS[name]


def _info(reset: mwe.Reset) -> dict:
    return {"goal": jnp.asarray(reset.goal), **{k: jnp.asarray(v) for k, v in reset.extra.items()}}


def _mw_info(env, ours_: Ours) -> dict:
    """Our State.info for metaworld's current episode, via replaying its reset draw."""
    r = ours_.task.reset.place(ours_.scene, jnp.asarray(env._last_rand_vec), jnp.asarray(ours_.qpos0),
                               jnp.asarray(ours_.mocap_pos0))
    return _info(r)


def _pair_force(env, geom1: str, geom2: str) -> float:
    """metaworld's touching test for one pad: the constraint force summed over the pair's contacts."""
    m, d = env.model, env.data
    pair = {m.geom(geom1).id, m.geom(geom2).id}
    return float(sum(d.efc_force[c.efc_address] for c in d.contact[:d.ncon] if {c.geom1, c.geom2} == pair))


def _obs_mismatch(got, want) -> str | None:
    err = np.abs(np.asarray(got, np.float64) - np.asarray(want, np.float64))
    if err.max() <= OBS_ATOL:
        return None
    bad = np.flatnonzero(err > OBS_ATOL)
    return (f"obs differ at {bad.tolist()} (max {err.max():.3g}):\n ours      {np.asarray(got)[bad]}\n"
            f" metaworld {np.asarray(want)[bad]}")


# ----------------------------------------------------------------------------------------------------
# Tests
# ----------------------------------------------------------------------------------------------------


def test_registry():
    from afro_envs import adroit_env, registry

    assert sorted(TASKS) == sorted(NEW_TASKS + ["push"])
    # The one task list (tasks.toml, which Rust's registry is built from) names exactly the built tasks, in
    # the paper's order, with their difficulty; every task has its expert and nothing else does.
    assert registry.METAWORLD[:3] == ("dial-turn", "handle-press", "peg-unplug-side")
    assert sorted(registry.METAWORLD) == sorted(TASKS)
    assert list(EXPERTS) == list(registry.METAWORLD)
    assert registry.ADROIT == tuple(adroit_env.TASKS) == ("adroit-door", "adroit-pen")
    counts = {d: list(registry.DIFFICULTY.values()).count(d) for d in ("easy", "medium", "hard", "very_hard")}
    assert counts == {"easy": 3, "medium": 6, "hard": 2, "very_hard": 3}
    for name, t in TASKS.items():
        assert t.name == name and t.difficulty == registry.DIFFICULTY[name]


@pytest.mark.parametrize("task", NEW_TASKS)
def test_reset_distribution(task):
    o = ours(task)
    with _quiet():
        env = make_env(task, 0)
    box_lo, box_hi = env._random_reset_space.low, env._random_reset_space.high
    goal_lo, goal_hi = env.goal_space.low, env.goal_space.high
    keys = jax.random.split(jax.random.PRNGKey(0), N_RESETS)
    v = np.asarray(jax.vmap(o.task.reset.sample)(keys), np.float64)

    def reset(k):
        r = o.task.reset(o.scene, k, jnp.asarray(o.qpos0), jnp.asarray(o.mocap_pos0))
        return r.goal, r.mocap_pos  # Reset is not a pytree

    goal, mocap_pos = jax.vmap(reset)(keys)
    goal = np.asarray(goal, np.float64)

    assert v.shape == (N_RESETS, box_lo.size)
    tol = 1e-6  # float32 draws
    assert np.all(v >= box_lo - tol) and np.all(v <= box_hi + tol), f"{task}: draws outside metaworld's reset box"
    if task in MIN_APART:
        apart = np.linalg.norm(v[:, :2] - v[:, 3:5], axis=1)
        assert apart.min() >= MIN_APART[task] - tol, f"{task}: redraw condition violated ({apart.min():.4f})"
    # Spread: each non-degenerate coordinate covers most of its range and is not concentrated.
    width = box_hi - box_lo
    for i in np.flatnonzero(width > 0):
        span = (v[:, i].max() - v[:, i].min()) / width[i]
        assert span > 0.8 and v[:, i].std() > 0.2 * width[i], f"{task}: reset coordinate {i} degenerate"
    assert np.all(goal >= goal_lo - tol) and np.all(goal <= goal_hi + tol), f"{task}: goals outside the goal box"
    for i in np.flatnonzero(goal_hi - goal_lo >= 0.05):
        assert np.ptp(goal[:, i]) > 0.5 * (goal_hi[i] - goal_lo[i]), f"{task}: goal coordinate {i} degenerate"
    # Only the movable bodies' mocap rows change; the hand's stays at the template's.
    if mocap_pos is not None:
        moved = np.asarray(mocap_pos)
        fixed = [i for i in range(o.m.nmocap) if i not in {o.scene.mocap(b) for b in o.task.movable_bodies}]
        np.testing.assert_allclose(moved[:, fixed], np.broadcast_to(o.mocap_pos0[fixed], moved[:, fixed].shape),
                                   atol=1e-7)
        for b in o.task.movable_bodies:
            assert np.ptp(moved[:, o.scene.mocap(b), :2], axis=0).min() > 0, f"{task}: body {b} never moves"
    else:
        assert not o.task.movable_bodies


@pytest.mark.parametrize("task", NEW_TASKS)
def test_reset_and_observation_parity(task):
    o = ours(task)
    problems = []
    for seed in PARITY_SEEDS:
        with _quiet():
            env = make_env(task, seed)
            want, _ = env.reset()
        # metaworld's own draw, placed by the TaskDef.
        r = o.task.reset.place(o.scene, jnp.asarray(env._last_rand_vec), jnp.asarray(o.qpos0),
                               jnp.asarray(o.mocap_pos0))
        np.testing.assert_allclose(np.asarray(r.goal), env._target_pos, atol=1e-6, err_msg=f"{task} goal")
        for key, value in r.extra.items():  # obj_init_pos / stick_init_pos, as metaworld keeps them
            np.testing.assert_allclose(np.asarray(value), getattr(env, key), atol=1e-6, err_msg=f"{task} {key}")
        for b in o.task.movable_bodies:
            np.testing.assert_allclose(np.asarray(r.mocap_pos)[o.scene.mocap(b)], env.model.body(b).pos, atol=1e-6,
                                       err_msg=f"{task} body {b}")
        # The placed objects' joints exactly; the arm's loosely (see ARM_QPOS_ATOL).
        arm = o.arm_qpos
        objs = np.setdiff1d(np.arange(o.m.nq), arm)
        np.testing.assert_allclose(np.asarray(r.qpos)[objs], env.data.qpos[objs], atol=1e-4,
                                   err_msg=f"{task} object qpos")
        np.testing.assert_allclose(np.asarray(r.qpos)[arm], env.data.qpos[arm], atol=ARM_QPOS_ATOL,
                                   err_msg=f"{task} arm qpos")
        o.start(r)
        got = o.obs(o.current_obs(), r.goal)
        if (msg := _obs_mismatch(got, want)):
            problems.append(f"seed {seed}, our own reset: {msg}")
        # metaworld's state mirrored into our model.
        o.mirror(env)
        got = o.obs(o.current_obs(), env._target_pos)
        if (msg := _obs_mismatch(got, want)):
            problems.append(f"seed {seed}, mirrored reset state: {msg}")
        # Quaternion sign conventions agree (a sign flip would pass no tolerance, but say so plainly).
        assert np.all(np.sign(np.round(got[7:11], 6)) == np.sign(np.round(want[7:11], 6))), f"{task}: quat sign"
        env.close()
    assert not problems, f"{task}:\n" + "\n".join(problems)


@pytest.mark.parametrize("task", NEW_TASKS)
def test_success_parity_along_expert_rollouts(task):
    o = ours(task)
    expert = jax.jit(EXPERTS[task])
    problems, successes = [], 0
    touches = {name: 0 for name, _, _ in o.task.contact_sensors}
    for seed in ROLLOUT_SEEDS:
        with _quiet():
            env = make_env(task, seed)
            obs, _ = env.reset()
        with jax.enable_x64(True):
            info = _mw_info(env, o)
        prev = obs[:18]
        for t in range(STEPS):
            act = np.asarray(expert(obs.astype(np.float32)))
            with _quiet():
                obs, _, _, _, mw_info = env.step(act)
            o.mirror(env)
            with jax.enable_x64(True):
                got = o.obs(prev, info["goal"])
                ok = o.success(got, info)
                m = o.metrics(got, info)
            prev = got[:18]
            want_dist = (np.linalg.norm(obs[11:14] - env._target_pos) if task == "stick-pull"
                         else mw_info["obj_to_target"])
            if abs(m["goal_distance"] - want_dist) > OBS_ATOL:
                problems.append(f"seed {seed} step {t}: goal distance ours {m['goal_distance']:.5f}, "
                                f"metaworld {want_dist:.5f}")
            want_reach = np.linalg.norm(env.tcp_center - obs[4:7])  # metaworld's tcp_to_obj
            if abs(m["hand_to_object"] - want_reach) > OBS_ATOL:
                problems.append(f"seed {seed} step {t}: hand to object ours {m['hand_to_object']:.5f}, "
                                f"metaworld {want_reach:.5f}")
            if (msg := _obs_mismatch(got, obs)):
                problems.append(f"seed {seed} step {t}: {msg}")
            if ok != bool(mw_info["success"]):
                problems.append(f"seed {seed} step {t}: success ours {ok}, metaworld {mw_info['success']}")
            for name, geom1, geom2 in o.task.contact_sensors:
                got_touch = o.d.sensordata[o.m.sensor_adr[o.m.sensor(name).id]] > 0
                want_touch = _pair_force(env, geom1, geom2) > 0
                touches[name] += int(want_touch)
                if got_touch != want_touch:
                    problems.append(f"seed {seed} step {t}: sensor {name} ours {got_touch}, metaworld {want_touch}")
            successes += bool(mw_info["success"])
            if len(problems) > 5:
                break
        env.close()
    assert not problems, f"{task}:\n" + "\n".join(problems)
    assert 0 < successes < STEPS * len(ROLLOUT_SEEDS), f"{task}: success was constant along the rollouts"
    for name, n in touches.items():
        assert 0 < n < STEPS * len(ROLLOUT_SEEDS), f"{task}: sensor {name} never changed along the rollouts"


# ----------------------------------------------------------------------------------------------------
# End to end on MJX (warp, CPU)
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("task", ["dial-turn", "stick-push"])
def test_mjx_reset_and_step(task):
    env = mwe.MetaWorldEnv(TASKS[task], impl="warp", batch=2)
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    state = reset(jax.random.split(jax.random.PRNGKey(3), 2))
    obs0 = np.asarray(state.obs)
    assert obs0.shape == (2, 39) and np.all(np.isfinite(obs0))
    assert not np.allclose(obs0[0, 36:], obs0[1, 36:]), "the two environments got the same goal"
    # Each environment sees its own reset: the observed object relative to its goal is what the reset placed.
    if task == "dial-turn":
        # The rim point at angle 0 is 5 cm in -y of the dial; the goal is 3 cm in +y and 3 cm up from the dial.
        np.testing.assert_allclose(obs0[:, 36:39] - obs0[:, 4:7], np.tile([0.0, 0.08, 0.03], (2, 1)), atol=1e-4)
    action = jnp.tile(jnp.array([1.0, 0.0, 0.0, -1.0]), (2, 1))  # +x, gripper open
    for _ in range(3):
        state = step(state, action)
    obs = np.asarray(state.obs)
    assert np.all(np.isfinite(obs))
    moved = obs[:, 0:3] - obs0[:, 0:3]
    assert np.all(moved[:, 0] > 0.005), f"hand did not follow +x: {moved}"
    assert np.all(np.abs(moved[:, 1:]) < moved[:, :1]), f"hand drifted off the commanded axis: {moved}"
    assert np.all(np.asarray(state.reward) == 0.0)
    if task == "stick-push":
        sd = np.asarray(state.pipeline_state.sensordata)
        assert sd.shape == (2, env.mj_model.nsensordata) and np.all(sd == 0.0), "pads touching the stick at the start"
        _check_warp_contact_sensors(env, task)


def _check_warp_contact_sensors(env, task: str) -> None:
    """The contact sensors on warp: a grasp from metaworld's rollout, forwarded by MJX, reads as touching, and the
    task's success on the MJX data agrees with metaworld's."""
    o = ours(task)
    expert = jax.jit(EXPERTS[task])
    with _quiet():
        mw = make_env(task, ROLLOUT_SEEDS[0])
        obs, _ = mw.reset()
        for _ in range(STEPS):
            obs, _, _, _, mw_info = mw.step(np.asarray(expert(obs.astype(np.float32))))
            if all(_pair_force(mw, g1, g2) > 0 for _, g1, g2 in o.task.contact_sensors) and mw_info["success"]:
                break
        else:
            pytest.fail(f"{task}: the expert never grasped the stick")
    o.mirror(mw)
    d = env._data0.replace(qpos=jnp.asarray(o.d.qpos, jnp.float32), qvel=jnp.asarray(o.d.qvel, jnp.float32),
                           ctrl=jnp.asarray(o.d.ctrl, jnp.float32), mocap_pos=jnp.asarray(o.d.mocap_pos, jnp.float32),
                           mocap_quat=jnp.asarray(o.d.mocap_quat, jnp.float32))
    d = jax.jit(lambda d: mwe.mjx.forward(env.mjx_model, d))(d)
    for name, _, _ in o.task.contact_sensors:
        adr = o.m.sensor_adr[o.m.sensor(name).id]
        assert float(d.sensordata[adr]) > 0, f"{task}: warp's sensor {name} reads {d.sensordata[adr]}"
    info = _mw_info(mw, o)
    current = env._current_obs(d)
    mjx_obs = env._obs(current, jnp.asarray(obs[18:36], jnp.float32), info["goal"])
    np.testing.assert_allclose(np.asarray(mjx_obs), obs, atol=1e-3)
    assert bool(o.task.success(env.scene, mjx_obs, d, info)), f"{task}: success false on warp data"
    mw.close()


@pytest.mark.parametrize("task", ["stick-pull", "stick-push", "coffee-pull"])
def test_reset_velocities_follow_metaworld(task):
    """These resets zero only some velocities after the hand reset (metaworld's literal qvel slices, which for
    stick-* leave the thermos sliding in x and for coffee-pull hit arm joints): the episode starts with the
    template's velocities minus the Reset's zero_qvel, which must be metaworld's qvel after its reset."""
    o = ours(task)
    tmpl = mwe.hand_reset_template(o.m, o.task)
    for seed in PARITY_SEEDS:
        with _quiet():
            env = make_env(task, seed)
            env.reset()
        r = o.task.reset.place(o.scene, jnp.asarray(env._last_rand_vec), jnp.asarray(o.qpos0),
                               jnp.asarray(o.mocap_pos0))
        assert r.zero_qvel, f"{task}: the reset zeroes no velocities"
        qvel = tmpl.qvel.copy()
        qvel[list(r.zero_qvel)] = 0.0
        np.testing.assert_allclose(qvel, env.data.qvel, atol=1e-3, err_msg=f"{task} seed {seed} reset qvel")
        env.close()
