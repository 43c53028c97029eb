"""Sharded rollouts (mjx_envs/python/afro_loops/sharding.py) on 4 CPU devices, in a subprocess started with
XLA_FLAGS=--xla_force_host_platform_device_count=4 (this process's JAX has already chosen its devices):
- expert rollouts split over the mesh give the single-device records bit for bit;
- a policy evaluation split over the mesh gives the single-device successes, first-success steps, executed
  actions and agent positions exactly, with a policy whose actions depend on each environment's observations
  and on the call's rng (so per-device noise or a wrong row would show);
- parameters replicated over a 4-device training mesh evaluate unsharded (on one device) to the same results;
- what cannot be sharded is refused with the cause: a batch that does not split over the devices, and point
  clouds on the CPU (all JAX CPU devices share Warp's one render context).
Physics only (points=0): the CPU cannot render sharded (see sharding.py).
"""
from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest

pytest.importorskip("mujoco")
pytest.importorskip("mujoco.mjx")
pytest.importorskip("brax")
pytest.importorskip("metaworld")

ENVS = pathlib.Path(__file__).resolve().parents[2] / "mjx_envs" / "python"

SCRIPT = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh
from afro_loops.evaluate import PolicyEvaluator
from afro_loops.rollout import ExpertCollector

mesh = Mesh(np.asarray(jax.devices()), ("data",))
out = {"devices": len(jax.devices())}

one = ExpertCollector("dial-turn", batch=4, points=0, steps=6).collect(seed=3, first=2)
four = ExpertCollector("dial-turn", batch=4, points=0, steps=6, mesh=mesh).collect(seed=3, first=2)
out["rollout"] = {k: [list(one[k].shape), bool(np.array_equal(one[k], four[k]))] for k in one}
out["rollout_distinct"] = bool(not np.array_equal(one["obs"][0], one["obs"][1]))

def act(params, obs, rng):
    ap = obs["agent_pos"]                                   # [B, 2, 9]
    b = ap.shape[0]
    toward = jnp.tanh(params["gain"] * (ap[:, -1, :4] - ap[:, 0, :4] + ap[:, -1, 3:7]))[:, None, :]
    return {"action": toward + params["noise"] * jax.random.normal(rng, (b, 16, 4))}

params = {"gain": jnp.float32(3.0), "noise": jnp.float32(0.5)}
kw = dict(points=0, obs_steps=2, horizon=16, action_steps=8, max_steps=20, record=True)
e1 = PolicyEvaluator("dial-turn", 4, **kw).evaluate(act, params, None, seed=11, first=4)
e4 = PolicyEvaluator("dial-turn", 4, mesh=mesh, **kw).evaluate(act, params, None, seed=11, first=4)
out["evaluate"] = {k: [list(e1[k].shape), bool(np.array_equal(e1[k], e4[k]))] for k in e1}
# Parameters replicated over a training mesh, evaluated without one: the rollout runs on one device.
from jax.sharding import NamedSharding, PartitionSpec as P
replicated = jax.device_put(params, NamedSharding(mesh, P()))
ev1 = PolicyEvaluator("dial-turn", 4, **kw)
again = ev1.evaluate(act, replicated, None, seed=11, first=4)
out["replicated_params"] = all(bool(np.array_equal(e1[k], again[k])) for k in e1)
out["actions_distinct"] = bool(not np.allclose(e1["executed_actions"][0], e1["executed_actions"][1]))

errors = {}
for name, make in [
    ("split", lambda: ExpertCollector("dial-turn", batch=6, points=0, steps=2, mesh=mesh)),
    ("render", lambda: PolicyEvaluator("dial-turn", 4, points=64, mesh=mesh)),
]:
    try:
        make()
        errors[name] = None
    except ValueError as e:
        errors[name] = str(e)
out["errors"] = errors
print("RESULT " + json.dumps(out))
"""


@pytest.fixture(scope="module")
def result():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-c", SCRIPT, str(ENVS)], env=env, capture_output=True, text=True,
                       timeout=1800)
    lines = [line for line in p.stdout.splitlines() if line.startswith("RESULT ")]
    assert p.returncode == 0 and lines, f"subprocess failed ({p.returncode}):\n{p.stderr[-4000:]}"
    return json.loads(lines[-1][len("RESULT "):])


def test_runs_on_four_devices(result):
    assert result["devices"] == 4


def test_sharded_expert_rollout_equals_the_single_device_one(result):
    assert set(result["rollout"]) == {"agent_pos", "obs", "action", "reward", "success"}
    for k, (shape, equal) in result["rollout"].items():
        assert shape[:2] == [4, 6], (k, shape)
        assert equal, f"`{k}` differs between the sharded and the single-device rollout"
    assert result["rollout_distinct"], "episodes should differ (else a misplaced row would go unnoticed)"


def test_sharded_evaluation_equals_the_single_device_one(result):
    assert set(result["evaluate"]) == {
        "success", "first_success", "executed_actions", "agent_pos", "step_success",
        "goal_distance_start", "goal_distance_closest", "goal_distance_final", "hand_to_object_closest",
        "hand_at_closest", "object_start",
    }
    assert result["evaluate"]["goal_distance_closest"][0] == [4]
    assert result["evaluate"]["hand_at_closest"][0] == result["evaluate"]["object_start"][0] == [4, 3]
    assert result["evaluate"]["executed_actions"][0] == [4, 20, 4]
    for k, (_, equal) in result["evaluate"].items():
        assert equal, f"`{k}` differs between the sharded and the single-device evaluation"
    assert result["actions_distinct"], "the test policy should act differently per environment"


def test_parameters_of_a_training_mesh_evaluate_without_one(result):
    assert result["replicated_params"]


def test_unshardable_setups_are_refused_with_the_cause(result):
    assert "a batch of 6 environments does not split over the 4 devices" in result["errors"]["split"]
    render = result["errors"]["render"]
    assert render is not None and "Warp's single 'cpu' device" in render and "BVH" in render, render
