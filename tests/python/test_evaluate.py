"""The closed-loop policy evaluator (mjx_envs/python/afro_loops/evaluate.py), on impl 'warp' on the CPU.

One evaluator (dial-turn, 2 environments, 18 steps: chunks of 8, 8 and a cut one of 2) and one test policy whose
behaviour is picked by a traced parameter, so the evaluator compiles once for the whole file:
- mode 0: predictions encode horizon index, action dim, environment and the call's rng; the executed actions
  must be predictions [1, 9) of each call, de-normalised, clipped to [-1, 1], cut at 18 steps;
- mode 1: predictions carry the agent_pos history the policy saw; it must be the normalised agent_pos of steps
  t - 1 and t (t = 0: repeated), as an independent replay of the executed actions through the env measures;
- the point clouds the policy saw (captured by a host callback) are finite, in the reference crop box, and the
  renderer's output at those steps of the replay, normalised;
- the goal distances each episode reports (start, closest, final) are those of the replay's states, the observed
  dial to the goal;
- mode 2: a constant normalised action comes back exactly de-normalised; new params and norm values do not
  recompile; episode `first + i` does not depend on the batch it runs in.
"""
from __future__ import annotations

import pathlib
import sys

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("mujoco.mjx")
pytest.importorskip("brax")
pytest.importorskip("metaworld")

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "mjx_envs" / "python"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from afro_loops.evaluate import PolicyEvaluator, policy_key  # noqa: E402
from afro_loops.rollout import episode_keys  # noqa: E402

TASK = "dial-turn"
BATCH = 2
STEPS = 18
OBS, HORIZON, ACT = 2, 16, 8
POINTS = 512
SEED = 7

# Non-trivial normalisations (normalised = x * scale + offset).
PC_NORM = (np.array([1.5, 2.0, 2.5], np.float32), np.array([0.1, -1.2, -0.2], np.float32))
AP_NORM = (np.full(9, 2.0, np.float32), np.tile(np.array([0.0, -1.2, -0.3], np.float32), 3))
ACT_NORM = (np.array([0.8, 1.25, 2.0, 0.5], np.float32), np.array([0.1, -0.1, 0.2, -0.3], np.float32))
IDENTITY = (np.ones(4, np.float32), np.zeros(4, np.float32))

TRACES: list[int] = []
CAPTURED: list[tuple[np.ndarray, np.ndarray]] = []  # (point_cloud, agent_pos) per policy call, in call order


def _capture(pc, ap):
    CAPTURED.append((np.asarray(pc).copy(), np.asarray(ap).copy()))


def structured(h, d, b, u):
    """Mode 0's normalised prediction for horizon index h, action dim d, environment b, call uniform u."""
    return -0.9 + 0.1 * h + 0.02 * d + 0.03 * b + 0.25 * u


def act_fn(params, obs, rng):
    TRACES.append(1)
    jax.debug.callback(_capture, obs["point_cloud"], obs["agent_pos"], ordered=True)
    b_ = obs["agent_pos"].shape[0]
    h = jnp.arange(HORIZON)[None, :, None]
    d = jnp.arange(4)[None, None, :]
    b = jnp.arange(b_)[:, None, None]
    mode0 = structured(h, d, b, jax.random.uniform(rng, ()))
    hist = obs["agent_pos"].reshape(b_, -1)  # [B, OBS * 9], oldest first
    slots = jnp.zeros((b_, ACT * 4)).at[:, :hist.shape[1]].set(hist).reshape(b_, ACT, 4)
    mode1 = jnp.zeros((b_, HORIZON, 4)).at[:, OBS - 1:OBS - 1 + ACT].set(slots)
    mode2 = jnp.broadcast_to(params["target"], (b_, HORIZON, 4))
    m = params["mode"]
    return {"action": jnp.where(m == 0, mode0, jnp.where(m == 1, mode1, mode2))}


def params(mode, target=(0.0, 0.0, 0.0, 0.0)):
    return {"mode": jnp.int32(mode), "target": jnp.asarray(target, jnp.float32)}


def norm(action=ACT_NORM):
    return {"point_cloud": PC_NORM, "agent_pos": AP_NORM, "action": action}


def call_starts():
    return list(range(0, STEPS, ACT))  # the steps at which the policy is called


@pytest.fixture(scope="module")
def ev():
    return PolicyEvaluator(TASK, BATCH, points=POINTS, obs_steps=OBS, horizon=HORIZON, action_steps=ACT,
                           max_steps=STEPS, record=True)


@pytest.fixture(scope="module")
def history_run(ev):
    """Mode 1 with captures, plus an independent replay of its executed actions through the env."""
    CAPTURED.clear()
    out = ev.evaluate(act_fn, params(1), norm(IDENTITY), SEED)
    captured = list(CAPTURED)
    reset, step = jax.jit(ev.venv.reset), jax.jit(ev.venv.step)
    render = jax.jit(lambda d: ev.renderer.points(ev.renderer.depth(d)[0], d))
    hand, right, left = (ev.env.scene.body("hand"), ev.env.scene.site("rightEndEffector"),
                         ev.env.scene.site("leftEndEffector"))
    needed = {max(t + k, 0) for t in call_starts() for k in range(-OBS + 1, 1)}
    state = reset(episode_keys(SEED, 0, BATCH))
    ap, pcs = [], {}

    def dial_to_goal(state):
        return np.linalg.norm(np.asarray(state.obs[:, 4:7]) - np.asarray(state.info["goal"]), axis=-1)

    def hand_to_dial(state):  # the point between the finger pads (agent_pos' last six) to the observed dial
        d = state.pipeline_state
        tcp = (np.asarray(d.site_xpos[:, right]) + np.asarray(d.site_xpos[:, left])) / 2
        return np.linalg.norm(tcp - np.asarray(state.obs[:, 4:7]), axis=-1)

    object_start = np.asarray(state.obs[:, 4:7])
    dists, reach, tcps = [dial_to_goal(state)], [], []
    for t in range(STEPS):
        d = state.pipeline_state
        ap.append(np.concatenate([np.asarray(d.xpos[:, hand]), np.asarray(d.site_xpos[:, right]),
                                  np.asarray(d.site_xpos[:, left])], -1))
        if t in needed:
            pcs[t] = np.asarray(render(d))
        state = step(state, jnp.asarray(out["executed_actions"][:, t]))
        dists.append(dial_to_goal(state))
        reach.append(hand_to_dial(state))
        d = state.pipeline_state
        tcps.append((np.asarray(d.site_xpos[:, right]) + np.asarray(d.site_xpos[:, left])) / 2)
    return (out, captured, np.stack(ap, 1), pcs,
            (np.stack(dists, 1), np.stack(reach, 1), np.stack(tcps, 1), object_start))


def test_rejects_a_horizon_too_short_for_the_executed_chunk():
    with pytest.raises(ValueError, match="horizon"):
        PolicyEvaluator(TASK, 1, obs_steps=2, horizon=8, action_steps=8)


def test_executes_predictions_1_to_9_of_each_call_denormalised_and_cut(ev):
    out = ev.evaluate(act_fn, params(0), norm(), SEED)
    got = out["executed_actions"]
    assert got.shape == (BATCH, STEPS, 4) and out["agent_pos"].shape == (BATCH, STEPS, 9)
    scale, offset = ACT_NORM
    want = np.zeros((BATCH, STEPS, 4))
    for t in range(STEPS):
        call, k = divmod(t, ACT)
        u = float(jax.random.uniform(policy_key(SEED, 0, call), ()))
        for b in range(BATCH):
            y = structured(OBS - 1 + k, np.arange(4), b, u)
            want[b, t] = np.clip((y - offset) / scale, -1.0, 1.0)
    np.testing.assert_allclose(got, want, atol=1e-6)
    # Not vacuous: some values are clipped, most are not, and the three calls' rngs differ.
    raw = np.abs(got) < 1.0 - 1e-6
    assert raw.mean() > 0.5 and (~raw).any()
    us = {float(jax.random.uniform(policy_key(SEED, 0, c), ())) for c in range(3)}
    assert len(us) == 3
    assert out["success"].dtype == bool and out["first_success"].shape == (BATCH,)
    assert np.array_equal(out["success"], out["first_success"] >= 0)


def test_policy_sees_the_normalised_agent_pos_of_steps_t_minus_1_and_t(history_run):
    out, captured, ap_replay, _, _ = history_run
    # The recorded agent_pos is the replay's (the env's state before each action).
    np.testing.assert_allclose(out["agent_pos"], ap_replay, atol=1e-4)
    scale, offset = AP_NORM
    ex = out["executed_actions"]
    assert len(captured) == len(call_starts())
    for call, t in enumerate(call_starts()):
        want = np.stack([ap_replay[:, max(t - 1, 0)], ap_replay[:, t]], 1) * scale + offset  # [B, 2, 9]
        assert np.all(np.abs(want) < 1.0), "the encoding must not be clipped"
        n = min(ACT, STEPS - t)
        seen = ex[:, t:t + n].reshape(BATCH, -1)[:, :OBS * 9]  # what the policy put in its executed slots
        if n * 4 >= OBS * 9:
            np.testing.assert_allclose(seen.reshape(BATCH, OBS, 9), want, atol=1e-4)
        np.testing.assert_allclose(captured[call][1], want, atol=1e-4)
    # At t = 0 the first observation is repeated; later the two differ (the hand moves).
    np.testing.assert_array_equal(captured[0][1][:, 0], captured[0][1][:, 1])
    assert np.abs(captured[1][1][:, 0] - captured[1][1][:, 1]).max() > 1e-4


def test_point_clouds_are_the_renderers_at_the_observed_steps(ev, history_run):
    _, captured, _, pcs, _ = history_run
    scale, offset = PC_NORM
    cam = ev.camera
    rot, lo, hi = np.asarray(cam.crop_rotation), np.asarray(cam.crop_min), np.asarray(cam.crop_max)
    cid = ev.renderer.cam_id
    d0 = jax.jit(ev.venv.reset)(episode_keys(SEED, 0, BATCH)).pipeline_state
    cam_pos, cam_mat = np.asarray(d0.cam_xpos[:, cid]), np.asarray(d0.cam_xmat[:, cid]).reshape(BATCH, 3, 3)
    for call, t in enumerate(call_starts()):
        pc = captured[call][0]
        assert pc.shape == (BATCH, OBS, POINTS, 3) and np.all(np.isfinite(pc))
        world = (pc - offset) / scale
        for j, s in enumerate((max(t - 1, 0), t)):
            np.testing.assert_allclose(world[:, j], pcs[s], atol=1e-4)
        # In the reference crop box (camera frame turned by the crop rotation); the camera is fixed.
        local = np.einsum("bopi,bij->bopj", world - cam_pos[:, None, None], cam_mat)
        ref = local @ rot.T
        assert np.all((ref >= lo - 1e-4) & (ref <= hi + 1e-4))
        assert np.ptp(world[..., 2]) > 0.05, "points spread over the scene"


def test_goal_distances_are_the_replayed_episodes_start_closest_and_final(history_run):
    out, _, _, _, (dists, reach, _, _) = history_run  # [B, 1 + STEPS]: after the reset, then each step; [B, STEPS]
    np.testing.assert_allclose(out["goal_distance_start"], dists[:, 0], atol=1e-5)
    np.testing.assert_allclose(out["goal_distance_closest"], dists[:, 1:].min(1), atol=1e-5)
    np.testing.assert_allclose(out["goal_distance_final"], dists[:, -1], atol=1e-5)
    assert np.all(dists[:, 0] > 0.07), "the dial starts outside its success radius"
    np.testing.assert_allclose(out["hand_to_object_closest"], reach.min(1), atol=1e-5)
    assert np.all(reach.max(1) - reach.min(1) > 1e-3), "the hand moves relative to the dial"


def test_the_gripper_at_its_closest_approach_and_the_objects_start_are_the_replays(history_run):
    out, _, _, _, (_, reach, tcps, object_start) = history_run  # tcps [B, STEPS, 3] after each step
    nearest = reach.argmin(1)
    np.testing.assert_allclose(out["hand_at_closest"], tcps[np.arange(BATCH), nearest], atol=1e-5)
    np.testing.assert_allclose(out["object_start"], object_start, atol=1e-6)
    assert out["hand_at_closest"].shape == out["object_start"].shape == (BATCH, 3)
    # the approach is the reported one: the distance between the two points at that step
    np.testing.assert_allclose(np.linalg.norm(tcps[np.arange(BATCH), nearest] - object_start, axis=-1),
                               reach.min(1), atol=1e-3)  # the dial does not move in these 18 steps


def test_episodes_by_index_are_those_of_their_contiguous_batches(ev):
    """A demo set's starts are episode indices of its seed: evaluated by index, each episode is the one a
    contiguous evaluation gives at that index (a policy acting on its observations alone, so only the reset
    differs), and consecutive indices from `first` are exactly the batch of `first` (sampling noise included)."""
    batches = [ev.evaluate(act_fn, params(1), norm(IDENTITY), SEED, first) for first in (0, 2)]
    picked = ev.evaluate(act_fn, params(1), norm(IDENTITY), SEED, indices=[3, 1])
    for key, v in picked.items():
        np.testing.assert_array_equal(v[0], batches[1][key][1], err_msg=key)
        np.testing.assert_array_equal(v[1], batches[0][key][1], err_msg=key)
    noisy = [ev.evaluate(act_fn, params(0), norm(), SEED, 2), ev.evaluate(act_fn, params(0), norm(), SEED, indices=[2, 3])]
    for key in noisy[0]:
        np.testing.assert_array_equal(noisy[0][key], noisy[1][key], err_msg=key)
    assert not np.array_equal(batches[0]["object_start"], batches[1]["object_start"]), "the resets differ by index"
    with pytest.raises(ValueError, match="2 episode indices"):
        ev.evaluate(act_fn, params(1), norm(IDENTITY), SEED, indices=[0, 1, 2])


def test_constant_action_round_trips_the_norm_without_recompiling(ev):
    ev.evaluate(act_fn, params(2), norm(), SEED)  # compiled by now in any test order
    traces = len(TRACES)
    target = np.array([0.3, -0.6, 0.9, -0.2], np.float32)
    first_clouds = []
    for action_norm in (ACT_NORM, (np.array([3.0, 0.25, -1.5, 2.0], np.float32), np.array([0.5, 0.0, -2.0, 1.0]))):
        scale, offset = (np.asarray(a, np.float32) for a in action_norm)
        CAPTURED.clear()
        out = ev.evaluate(act_fn, params(2, target * scale + offset), norm(action_norm), SEED)
        first_clouds.append(CAPTURED[0][0])
        np.testing.assert_allclose(out["executed_actions"], np.broadcast_to(target, (BATCH, STEPS, 4)), atol=1e-6)
    assert len(TRACES) == traces, "new params and norm values recompiled the evaluator"
    # Episode first + i is the same episode whatever batch it runs in (the hand starts the same in every episode
    # of this task, so compare the scenes: the first point clouds).
    CAPTURED.clear()
    shifted = ev.evaluate(act_fn, params(2, target * ACT_NORM[0] + ACT_NORM[1]), norm(), SEED, first=1)
    np.testing.assert_allclose(CAPTURED[0][0][0], first_clouds[0][1], atol=1e-5)
    np.testing.assert_allclose(shifted["agent_pos"][0], out["agent_pos"][1], atol=1e-5)
    assert np.abs(first_clouds[0][0] - first_clouds[0][1]).max() > 1e-2  # the two episodes' scenes differ


def test_chunk_tail_counts_a_transient_success_only_on_the_last_obs_steps_of_a_chunk():
    """The reference's multi-step wrapper reports the last obs_steps (2) of each 8-step chunk: a success that
    holds on steps 2-4 of a chunk is missed, one on step 6 or 7 (0-based) counts; the final-step rule (Adroit)
    keeps every flag; "any" keeps every flag."""
    from afro_envs import suite
    from afro_loops.evaluate import counted_success

    T = 20  # chunks [0, 8), [8, 16) and a cut one [16, 20)
    def flags_at(*steps):
        f = np.zeros((T, 1), bool)
        f[list(steps), 0] = True
        return jnp.asarray(f)

    def episode(steps, rule=suite.ANY, which="chunk_tail"):
        counted = counted_success(flags_at(*steps), rule, which, ACT, OBS)
        return bool(suite.episode_success(counted, rule)[0])

    assert not episode([2, 3, 4])            # inside the first chunk, off its tail
    assert episode([6])                      # step 6 = 8 - 2: the first counted step of chunk 0
    assert episode([15])                     # the last step of chunk 1
    assert not episode([8, 9, 10, 11, 12, 13])
    assert not episode([17])                 # the cut last chunk's tail (steps 22, 23) never runs
    assert episode([2, 3, 4], which="any")
    # Counted steps written out: 6, 7, 14, 15 (and 22, 23 beyond T).
    counted = np.asarray(counted_success(jnp.ones((T, 1), bool), suite.ANY, "chunk_tail", ACT, OBS))[:, 0]
    assert np.flatnonzero(counted).tolist() == [6, 7, 14, 15]
    # The final-step rule is left alone: its one counted step is the episode's last.
    assert episode([T - 1], rule=suite.FINAL)


def test_unknown_success_steps_is_refused_with_the_known_ones():
    with pytest.raises(ValueError, match="chunk_tail"):
        PolicyEvaluator(TASK, 1, points=0, success_steps="last")


def test_bench_parts_run_each_piece_and_the_cheap_policy_executes_its_draws(ev):
    """`afro bench eval`'s timer: its cheap policy executes, unchanged under the identity norm, predictions
    [1, 9) of uniform draws in [-1, 1] from each call's rng (`policy_key`), and each part runs the evaluator it
    names (the policy acts in the evaluation's two runs and the calls-alone part's two, one call per chunk of the
    18 steps: 8, 8 and a cut 2)."""
    from afro_loops import bench  # noqa: E402 (needs the path set above)

    cheap = bench.random_actions(HORIZON, 4)
    out = ev.evaluate(cheap, params(0), norm(IDENTITY), SEED)
    for t in range(STEPS):
        call, k = divmod(t, ACT)
        draw = jax.random.uniform(policy_key(SEED, 0, call), (BATCH, HORIZON, 4), jnp.float32, -1.0, 1.0)
        np.testing.assert_allclose(out["executed_actions"][:, t], np.asarray(draw)[:, OBS - 1 + k], atol=1e-6)
    assert np.abs(out["executed_actions"]).max() > 0.5  # the hand is driven, not left at rest
    physics = PolicyEvaluator(TASK, BATCH, points=0, obs_steps=OBS, horizon=HORIZON, action_steps=ACT,
                              max_steps=STEPS)
    CAPTURED.clear()
    parts = bench.evaluation_parts(ev, physics, act_fn, params(0), norm(IDENTITY), SEED)
    calls = 3
    assert (parts["batch"], parts["steps"], parts["calls"]) == (BATCH, STEPS, calls)
    assert len(CAPTURED) == 4 * calls
    assert all(pc.shape == (BATCH, OBS, POINTS, 3) for pc, _ in CAPTURED)
    for part in ("physics", "env_and_render", "evaluation", "policy"):
        compile_s, run_s = parts[part]
        assert run_s > 0 and compile_s >= 0, (part, parts[part])
