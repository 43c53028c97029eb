"""The demos and the policy evaluator describe the same episodes: an expert rollout's recorded actions, replayed
open-loop through `PolicyEvaluator` (its resets, its 8-step chunks starting at prediction index obs_steps - 1,
its physics, its renders) from the same episode index of the same seed, reproduce the rollout's agent_pos and
per-step success exactly, and each policy call sees the recorded point clouds and agent_pos of the two steps it
acts on. So a policy that fails from its own demos' starts (`PAIR=starts scripts/compare-samplers.sh`) fails on
its own account, not because evaluation starts, times or steps differently from collection."""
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
from jax.experimental import io_callback  # noqa: E402

from afro_loops.evaluate import PolicyEvaluator, policy_key  # noqa: E402
from afro_loops.rollout import ExpertCollector  # noqa: E402

TASK, BATCH, STEPS, SEED, FIRST, POINTS = "push-wall", 2, 40, 3, 5, 128
OBS, HORIZON, ACT = 2, 16, 8


def test_expert_actions_replayed_through_the_evaluator_reproduce_the_rollout():
    demo = ExpertCollector(TASK, BATCH, points=POINTS, steps=STEPS).collect(SEED, FIRST)
    ev = PolicyEvaluator(TASK, BATCH, points=POINTS, obs_steps=OBS, horizon=HORIZON, action_steps=ACT,
                         max_steps=STEPS, record=True)
    # Prediction index j of call c is executed at step c * ACT + j - (OBS - 1): pad the actions in front by that.
    lead = OBS - 1
    padded = np.zeros((BATCH, lead + ev.calls * ACT + HORIZON, 4), np.float32)
    padded[:, lead:lead + STEPS] = demo["action"]
    # The act function learns which call it is from its rng (the evaluator's documented per-call key).
    keys = jnp.stack([jax.random.key_data(policy_key(SEED, FIRST, c)) for c in range(ev.calls)])

    seen = {}  # call -> the observation history it was given (no normaliser: the raw values)

    def keep(call, cloud, agent_pos):
        seen[int(call)] = (np.asarray(cloud), np.asarray(agent_pos))
        return np.int32(0)

    def act_fn(params, inputs, key):
        call = jnp.argmax(jnp.all(params["keys"] == jax.random.key_data(key), -1))
        done = io_callback(keep, jax.ShapeDtypeStruct((), jnp.int32), call, inputs["point_cloud"],
                           inputs["agent_pos"], ordered=True)
        return {"action": jax.lax.dynamic_slice_in_dim(params["actions"], call * ACT + 0 * done, HORIZON, 1)}

    out = ev.evaluate(act_fn, {"actions": jnp.asarray(padded), "keys": keys}, None, SEED, first=FIRST)
    np.testing.assert_array_equal(out["executed_actions"], np.clip(demo["action"], -1.0, 1.0))
    np.testing.assert_allclose(out["agent_pos"], demo["agent_pos"], atol=1e-6)
    np.testing.assert_array_equal(out["step_success"], demo["success"] > 0.5)
    # Call c acts on steps t - 1 and t, t = c * ACT (the first call on the reset frame twice).
    assert sorted(seen) == list(range(ev.calls))
    for c, (cloud, agent_pos) in seen.items():
        t = c * ACT
        if t >= STEPS:
            continue
        for slot, step in enumerate((max(t - 1, 0), t)):
            np.testing.assert_array_equal(cloud[:, slot], demo["point_cloud"][:, step], err_msg=f"call {c}")
            np.testing.assert_array_equal(agent_pos[:, slot], demo["agent_pos"][:, step], err_msg=f"call {c}")
    # The clouds change between the steps compared, so equal clouds are not one frame seen throughout.
    assert np.abs(demo["point_cloud"][:, 8] - demo["point_cloud"][:, 7]).max() > 1e-3
    # The hand moves during the rollout, so equal trajectories are not a standing start.
    assert np.abs(demo["agent_pos"][:, -1] - demo["agent_pos"][:, 0]).max() > 0.01
