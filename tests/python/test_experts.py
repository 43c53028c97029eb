"""The JAX scripted experts (mjx_envs/python/afro_envs/experts.py) against metaworld 3.1.1's own policies.

For every task, metaworld's CPU env (goal observable, full 39-d observation) is rolled out with
metaworld's scripted policy for 2 seeds x 200 steps; on every observation collected, and on perturbed
copies of them (which reach the waypoint branches the rollouts do not), the JAX expert must give the
reference policy's action. The expert must also vmap (batch == per-observation calls), trace without
control flow, and drive metaworld's env to `info["success"]` within 200 steps on 3 other seeds.

metaworld 3.1.1's `reset_mocap_welds` writes weld `eq_data` rows of length 11, but mujoco 3.17's rows
have 12 entries; the module fixture below patches that one method to write the first 11 entries.
"""
from __future__ import annotations

import contextlib
import functools
import pathlib
import sys
import warnings
import zlib

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "mjx_envs" / "python"))

import jax  # noqa: E402

from afro_envs.experts import EXPERTS  # noqa: E402

TASKS = ["dial-turn", "handle-press", "peg-unplug-side", "bin-picking", "coffee-pull", "peg-insert-side",
         "push-wall", "soccer", "sweep", "pick-out-of-hole", "push", "stick-pull", "stick-push",
         "pick-place-wall"]
REFERENCE_SEEDS = (0, 1)
SUCCESS_SEEDS = (10, 11, 12)
STEPS = 200
ATOL = 1e-5


# ----------------------------------------------------------------------------------------------------
# metaworld: env construction (with the mujoco 3.17 weld fix) and reference rollouts
# ----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module", autouse=True)
def _patched_metaworld():
    from afro_envs.metaworld_compat import patched_metaworld

    try:
        with patched_metaworld():
            yield
    except ImportError as e:  # pragma: no cover - environment problem
        pytest.fail(f"cannot import metaworld: {e!r}")


def make_env(task: str, seed: int):
    """metaworld's goal-observable v3 env for `task`, its random task configuration fixed by `seed`."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    key = f"{task}-v3-goal-observable"
    if key not in ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE:
        pytest.fail(f"metaworld has no env {key!r}")
    try:
        env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[key](seed=seed)
    except Exception as e:
        pytest.fail(f"metaworld could not build {key} (seed {seed}): {e!r}")
    assert env._partially_observable is False, f"{key}: goal must be observable"
    return env


def reference_policy(task: str):
    from metaworld.policies import ENV_POLICY_MAP

    return ENV_POLICY_MAP[f"{task}-v3"]()


@contextlib.contextmanager
def _quiet():
    """metaworld's `move` warns whenever a gain makes an action leave [-1, 1]; that is expected."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


@functools.lru_cache(maxsize=None)
def reference_rollouts(task: str):
    """(observations [N, 39] f64, metaworld's actions [N, 4] f32, first success step per seed)."""
    policy = reference_policy(task)
    observations, actions, first_success = [], [], []
    with _quiet():
        for seed in REFERENCE_SEEDS:
            env = make_env(task, seed)
            obs, _ = env.reset()
            assert obs.shape == (39,), f"{task}: observation shape {obs.shape}"
            first = None
            for t in range(STEPS):
                act = policy.get_action(obs)
                observations.append(np.array(obs, dtype=np.float64))
                actions.append(np.array(act, dtype=np.float32))
                obs, _, _, _, info = env.step(act)
                if first is None and info["success"]:
                    first = t + 1
            first_success.append(first)
            env.close()
    return np.stack(observations), np.stack(actions), tuple(first_success)


POINTS = (slice(0, 3), slice(4, 7), slice(11, 14), slice(36, 39))  # hand, object, object 2, goal


HAND_BOX = (np.array([-0.525, 0.348, 0.05]), np.array([0.525, 1.025, 0.45]))


def perturbed(obs: np.ndarray, task: str, copies: int = 2) -> np.ndarray:
    """Synthetic observations built from `obs`, so that the rarer waypoint conditions also occur:
    `copies` sets where each named point is jittered in place or moved next to another named point
    (Gaussian offsets of 3 mm to 10 cm), and one set with the hand uniform over the workspace, the
    object(s) carried along with it (as when grasped) in half of the rows."""
    rng = np.random.default_rng(zlib.crc32(task.encode()))
    n = len(obs)
    carried = obs.copy()
    carried[:, 0:3] = rng.uniform(*HAND_BOX, size=(n, 3))
    for pt in (slice(4, 7), slice(11, 14)):
        along = rng.random(n) < 0.5
        carried[along, pt] = carried[along, 0:3] + rng.normal(size=(along.sum(), 3)) * 0.01
    out = [carried]
    for _ in range(copies):
        s = obs.copy()
        for dst in POINTS:
            scale = rng.choice([0.003, 0.01, 0.03, 0.1], n)[:, None]
            noise = rng.normal(size=(n, 3)) * scale
            src_idx = rng.integers(0, len(POINTS), n)
            in_place = rng.random(n) < 0.5
            base = np.where(in_place[:, None], obs[:, dst],
                            np.stack([obs[i, POINTS[j]] for i, j in enumerate(src_idx)]))
            s[:, dst] = base + noise
        out.append(s)
    return np.concatenate(out)


def reference_actions(task: str, obs: np.ndarray) -> np.ndarray:
    policy = reference_policy(task)
    with _quiet():
        return np.stack([np.asarray(policy.get_action(o), dtype=np.float32) for o in obs])


def _mismatch_report(got, want, obs, what):
    err = np.abs(np.asarray(got, np.float64) - np.asarray(want, np.float64)).max(axis=1)
    bad = np.flatnonzero(err > ATOL)
    if not len(bad):
        return None
    i = bad[0]
    return (f"{what}: {len(bad)}/{len(err)} observations differ (max |diff| {err.max():.3g}); first at "
            f"row {i}: expert {np.asarray(got[i])}, metaworld {want[i]}, obs {obs[i].tolist()}")


# ----------------------------------------------------------------------------------------------------
# Tests
# ----------------------------------------------------------------------------------------------------


def test_registry():
    assert sorted(EXPERTS) == sorted(TASKS)
    for task, fn in EXPERTS.items():
        assert callable(fn) and fn.__name__ == task.replace("-", "_") + "_expert"


@pytest.mark.parametrize("task", TASKS)
def test_matches_metaworld_policy(task):
    expert = EXPERTS[task]
    obs, ref, first_success = reference_rollouts(task)
    assert all(s is not None for s in first_success), \
        f"{task}: metaworld's own policy did not succeed on seeds {REFERENCE_SEEDS}: {first_success}"

    # In float64 the expert follows exactly the same branches as metaworld's (float64) policy;
    # unclipped it is metaworld's get_action, clipped it is the action the env applies.
    with jax.enable_x64(True):
        raw = np.asarray(jax.jit(jax.vmap(functools.partial(expert, clip=False)))(obs))
        clipped = np.asarray(jax.jit(jax.vmap(expert))(obs))
        syn = perturbed(obs, task)
        syn_raw = np.asarray(jax.jit(jax.vmap(functools.partial(expert, clip=False)))(syn))
    syn_ref = reference_actions(task, syn)
    # The default float32 path, as used under jit/vmap in training code.
    f32 = np.asarray(jax.jit(jax.vmap(expert))(obs.astype(np.float32)))
    assert f32.dtype == np.float32 and f32.shape == (len(obs), 4)
    assert np.all(np.abs(f32) <= 1.0)

    problems = [
        _mismatch_report(raw, ref, obs, "rollouts, float64, unclipped"),
        _mismatch_report(clipped, np.clip(ref, -1, 1), obs, "rollouts, float64, clipped"),
        _mismatch_report(f32, np.clip(ref, -1, 1), obs, "rollouts, float32, clipped"),
        _mismatch_report(syn_raw, syn_ref, syn, "perturbed observations, float64, unclipped"),
    ]
    problems = [p for p in problems if p]
    assert not problems, f"{task}:\n" + "\n".join(problems)


@pytest.mark.parametrize("task", TASKS)
def test_vmap_matches_single_calls_and_is_branch_free(task):
    expert = EXPERTS[task]
    obs = reference_rollouts(task)[0].astype(np.float32)
    batched = np.asarray(jax.vmap(expert)(obs))
    single = jax.jit(expert)
    one_by_one = np.stack([np.asarray(single(o)) for o in obs])
    np.testing.assert_allclose(batched, one_by_one, rtol=0, atol=1e-6)
    # Eager (un-jitted) calls give the same.
    for i in (0, len(obs) // 2, len(obs) - 1):
        np.testing.assert_allclose(np.asarray(expert(obs[i])), one_by_one[i], rtol=0, atol=1e-6)
    # No data-dependent control flow in the traced program.
    text = str(jax.make_jaxpr(expert)(obs[0]))
    for prim in ("cond[", "while[", "switch"):
        assert prim not in text, f"{task}: traced expert contains {prim!r}"


@pytest.mark.parametrize("task", TASKS)
def test_expert_drives_metaworld_env_to_success(task):
    expert = jax.jit(EXPERTS[task])
    steps_to_success = []
    for seed in SUCCESS_SEEDS:
        env = make_env(task, seed)
        obs, _ = env.reset()
        first = None
        for t in range(STEPS):
            act = np.asarray(expert(obs.astype(np.float32)))
            obs, _, _, _, info = env.step(act)
            if info["success"]:
                first = t + 1
                break
        env.close()
        steps_to_success.append(first)
    assert all(s is not None for s in steps_to_success), \
        f"{task}: steps to success on seeds {SUCCESS_SEEDS}: {steps_to_success} (None = not within {STEPS})"
