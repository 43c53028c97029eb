"""RL experts for the tasks without a scripted one (Adroit door and pen): Brax PPO on the MJX environments from
state observations, and the expert as a deterministic, jittable obs -> action function.

The paper's Adroit experts came from VRL3, whose checkpoints are not available; these are trained here. Brax's
PPO does the learning (its networks, its running observation normaliser, its GAE and clipped loss); this module
only builds the environments, passes the settings on, and turns parameters into flat named arrays and back, so
that the Rust side stores them (safetensors, `params/<name>`) and nothing is pickled.

Flat names: `normalizer/{mean,std,summed_variance,count}`, `policy/<flax path>`, `value/<flax path>` (flax paths
joined with '/', e.g. `policy/params/hidden_0/kernel`).
"""

from __future__ import annotations

import functools
import json
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from brax.training.acme import running_statistics
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import train as ppo_train
from brax.training.types import UInt64
from brax.envs.wrappers.training import VmapWrapper
from flax import traverse_util

from . import adroit_env, suite
from .rollout import episode_keys

# Brax PPO settings this module passes through as given (the TOML's [ppo] table; Rust validates their types).
PPO_KEYS = (
    "num_timesteps", "num_envs", "episode_length", "learning_rate", "entropy_cost", "discounting", "unroll_length",
    "batch_size", "num_minibatches", "num_updates_per_batch", "reward_scaling", "clipping_epsilon", "gae_lambda",
    "max_grad_norm", "normalize_observations", "num_evals", "num_eval_envs", "deterministic_eval", "seed",
)


def _jax_compat() -> None:
    """brax 0.14.2's ppo.train still calls jax.device_put_replicated, which jax 0.10 removed (it raises on access).
    Its replacement per JAX's pmap migration notes: stack one copy per device along a new leading axis and place
    the copies there (a pmapped function then sees one slice per device)."""
    try:
        jax.device_put_replicated  # noqa: B018  (present in older jax)
    except AttributeError:
        def device_put_replicated(x, devices):
            devices = list(devices)
            stacked = jax.tree.map(lambda v: jnp.stack([jnp.asarray(v)] * len(devices)), x)
            if len(devices) == 1:
                return jax.device_put(stacked, devices[0])
            mesh = jax.sharding.Mesh(np.asarray(devices), ("d",))
            return jax.device_put(stacked, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("d")))

        jax.device_put_replicated = device_put_replicated


def make_networks(obs_size: int, action_size: int, policy_hidden, value_hidden,
                  observation_clip: float | None = None):
    """Brax's PPO networks with its running-statistics normaliser in front (as ppo.train builds them).
    `observation_clip`: normalised observations are clipped to [-clip, clip]. Without it, a feature that was
    constant so far (the door's open flag, its latch and hinge before anything moved) has brax's floor std of
    1e-6, and its first change reaches the networks as ~1e6: that blew the door's policy up (KL ~3e10)."""
    normalize = running_statistics.normalize
    if observation_clip is not None:
        normalize = functools.partial(running_statistics.normalize, max_abs_value=float(observation_clip))
    return ppo_networks.make_ppo_networks(
        obs_size, action_size, preprocess_observations_fn=normalize,
        policy_hidden_layer_sizes=tuple(policy_hidden), value_hidden_layer_sizes=tuple(value_hidden))


def flatten_params(params) -> dict[str, np.ndarray]:
    """(normaliser state, policy params, value params) as in ppo.train's result -> flat named float32 arrays."""
    normalizer, policy, value = params
    out = {f"normalizer/{k}": np.asarray(getattr(normalizer, k), np.float32)
           for k in ("mean", "std", "summed_variance")}
    # The sample count is brax's two-word UInt64; as float32 it keeps ~7 digits, plenty for the Welford weights.
    count = normalizer.count
    count = count.to_numpy() if isinstance(count, UInt64) else np.asarray(count)
    out["normalizer/count"] = np.asarray(count, np.float32)
    for prefix, tree in (("policy", policy), ("value", value)):
        for path, leaf in traverse_util.flatten_dict(tree, sep="/").items():
            out[f"{prefix}/{path}"] = np.asarray(leaf, np.float32)
    return out


def _uint64(value: float) -> UInt64:
    n = int(round(value))
    return UInt64(hi=n >> 32, lo=n & 0xFFFFFFFF)


def unflatten_params(flat: dict[str, np.ndarray]):
    """The inverse of `flatten_params` (the value network may be absent: None then)."""
    missing = [k for k in ("mean", "std", "summed_variance", "count") if f"normalizer/{k}" not in flat]
    if missing:
        raise KeyError(f"expert parameters lack normalizer/{missing[0]}")
    normalizer = running_statistics.RunningStatisticsState(
        mean=jnp.asarray(flat["normalizer/mean"]), std=jnp.asarray(flat["normalizer/std"]),
        summed_variance=jnp.asarray(flat["normalizer/summed_variance"]),
        count=_uint64(float(np.asarray(flat["normalizer/count"]).reshape(-1)[0])))

    def tree(prefix):
        sub = {k[len(prefix) + 1:]: jnp.asarray(v) for k, v in flat.items() if k.startswith(prefix + "/")}
        return traverse_util.unflatten_dict(sub, sep="/") if sub else None

    policy = tree("policy")
    if policy is None:
        raise KeyError("expert parameters hold no policy/ arrays")
    return normalizer, policy, tree("value")


class Expert:
    """A trained policy: `act(obs)` -> action in [-1, 1] (the mode of brax's tanh-normal: tanh of the mean),
    for one observation [obs_size] or a batch [B, obs_size]; jittable and vmappable."""

    def __init__(self, flat: dict[str, np.ndarray], obs_size: int, action_size: int, policy_hidden, value_hidden=(8,),
                 observation_clip: float | None = None):
        normalizer, policy, _ = unflatten_params(flat)
        if normalizer.mean.shape != (obs_size,):
            raise ValueError(f"expert normaliser is for observations of shape {normalizer.mean.shape}, the task's are "
                             f"({obs_size},)")
        nets = make_networks(obs_size, action_size, policy_hidden, value_hidden, observation_clip)
        self.obs_size, self.action_size = obs_size, action_size
        self._policy = ppo_networks.make_inference_fn(nets)((normalizer, policy), deterministic=True)
        probe, _ = self._policy(jnp.zeros((1, obs_size)), jax.random.key(0))
        if probe.shape != (1, action_size):
            raise ValueError(f"expert policy gives actions of shape {probe.shape[1:]}, the task needs ({action_size},)")

    def __call__(self, obs: jax.Array) -> jax.Array:
        if obs.ndim == 1:
            return self._policy(obs[None], jax.random.key(0))[0][0]
        return self._policy(obs, jax.random.key(0))[0]


_DTYPES = {"F32": np.float32, "F64": np.float64, "I32": np.int32, "I64": np.int64, "U8": np.uint8}


def read_safetensors(path: str) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """(tensors, metadata) of a safetensors file, read with NumPy alone (the format: an 8-byte little-endian header
    length, a JSON header of name -> dtype, shape, byte offsets, and `__metadata__`, then the bytes). The Rust side
    writes these files; the accelerator machine has no safetensors package."""
    with open(path, "rb") as f:
        raw = f.read()
    if len(raw) < 8:
        raise ValueError(f"{path}: not a safetensors file (too short)")
    n = int.from_bytes(raw[:8], "little")
    try:
        header = json.loads(raw[8:8 + n])
    except ValueError as e:
        raise ValueError(f"{path}: not a safetensors file ({e})") from e
    meta = header.pop("__metadata__", {}) or {}
    data = memoryview(raw)[8 + n:]
    tensors = {}
    for name, t in header.items():
        if t["dtype"] not in _DTYPES:
            raise ValueError(f"{path}: tensor {name} has dtype {t['dtype']}, expected one of {sorted(_DTYPES)}")
        lo, hi = t["data_offsets"]
        tensors[name] = np.frombuffer(data[lo:hi], _DTYPES[t["dtype"]]).reshape(t["shape"]).copy()
    return tensors, meta


def load_expert(path: str) -> Expert:
    """The expert stored by `afro expert train` (a safetensors file: params/<flat name> and its metadata)."""
    tensors, meta = read_safetensors(path)
    if meta.get("kind") != "expert":
        raise ValueError(f"{path} is not an expert file (kind {meta.get('kind')!r}); `afro expert train` writes them")
    info = json.loads(meta.get("expert", "{}"))
    for k in ("obs_size", "action_size", "policy_hidden"):
        if k not in info:
            raise ValueError(f"{path}: expert metadata lacks `{k}`")
    flat = {k[len("params/"):]: v for k, v in tensors.items() if k.startswith("params/")}
    # Files written before observation clipping existed have no `observation_clip`: their networks saw none.
    return Expert(flat, int(info["obs_size"]), int(info["action_size"]), info["policy_hidden"],
                  observation_clip=info.get("observation_clip"))


class _TimeUp(Exception):
    """Raised from brax's progress callback to end a time-bounded run after a saved evaluation."""


class Trainer:
    """Brax PPO on one task's MJX environment. `settings`: PPO_KEYS plus `policy_hidden` / `value_hidden` and
    `observation_clip` (None: no clipping)."""

    def __init__(self, task: str, settings: dict[str, Any], impl: str = "warp", env_options: dict | None = None):
        """`env_options`: AdroitEnv keyword arguments for training (door_approach_weight: the reward shaping)."""
        unknown = set(settings) - set(PPO_KEYS) - {"policy_hidden", "value_hidden", "observation_clip"}
        if unknown:
            raise KeyError(f"unknown PPO settings {sorted(unknown)}")
        self.task = adroit_env.get(task)
        self.settings = dict(settings)
        n, n_eval = int(settings["num_envs"]), int(settings["num_eval_envs"])
        # MJX-Warp sizes its contact and constraint pools for the worlds stepped together: one env per batch size.
        self.env = suite.build(task, n, points=0, impl=impl, reward_options=env_options).env
        self.eval_env = suite.build(task, n_eval, points=0, impl=impl, reward_options=env_options).env

    def networks(self):
        """The networks brax trains (and `load_expert` rebuilds from the file's metadata)."""
        s = self.settings
        return make_networks(self.env.observation_size, self.env.action_size, s["policy_hidden"], s["value_hidden"],
                             s.get("observation_clip"))

    def train(self, progress: Callable[[int, dict], None], save: Callable[[int, dict], None],
              restore: dict[str, np.ndarray] | None = None, steps_done: int = 0,
              max_seconds: float | None = None) -> bool:
        """Runs PPO for the remaining `num_timesteps - steps_done` env steps. After each evaluation, `save(step,
        flat_params)` then `progress(step, metrics)` are called (step counts from the start of the whole run,
        metrics: eval/episode_reward, eval/episode_goal_achieved (steps with the goal achieved), ... as floats).
        `restore`: flat parameters to continue from (the normaliser, policy and value; optimiser moments restart).
        `max_seconds`: stop at the first evaluation after this much time (its parameters are saved first), so a
        bounded run ends cleanly and can be resumed. Returns True if the whole budget was trained."""
        s = self.settings
        pending: dict[str, Any] = {}
        start = time.time()

        def on_params(step, _make_policy, params):
            pending["flat"] = flatten_params(params)

        def on_progress(step, metrics):
            if steps_done and not step:
                return  # a resumed run's first evaluation repeats the one saved with its parameters
            m = {k: float(np.asarray(v)) for k, v in metrics.items() if np.ndim(v) == 0}
            m["walltime"] = time.time() - start
            if "flat" in pending:
                save(steps_done + int(step), pending.pop("flat"))
            progress(steps_done + int(step), m)
            if max_seconds is not None and step and time.time() - start > max_seconds:
                raise _TimeUp()

        kwargs = {k: s[k] for k in PPO_KEYS if k in s and k not in ("num_timesteps",)}
        remaining = int(s["num_timesteps"]) - int(steps_done)
        if remaining <= 0:
            raise ValueError(f"nothing left to train: {steps_done} of {s['num_timesteps']} steps done")
        restored = unflatten_params(restore) if restore is not None else None
        _jax_compat()
        try:
            ppo_train.train(
                self.env, num_timesteps=remaining, eval_env=self.eval_env, action_repeat=1,
                network_factory=lambda obs, act, preprocess_observations_fn: self.networks(),
                progress_fn=on_progress, policy_params_fn=on_params, restore_params=restored, **kwargs)
        except _TimeUp:
            return False
        return True


def evaluate(task: str, act: Callable[[jax.Array], jax.Array], episodes: int, batch: int, seed: int,
             impl: str = "warp", min_goal_steps: int = 10, steps: int | None = None) -> dict[str, np.ndarray]:
    """Rolls out `act` (obs [B, obs_size] -> actions) for `steps` (default: the task's episode cap) on episodes
    0 .. episodes-1 of `seed` (episode i starts from rollout.episode_keys(seed, i, 1), as demos do). Per episode:
    the number of steps with the task's success signal, the episode success by the task's rule (`suite`; Adroit:
    goal achieved at the last step), the summed reward; `success` is the demo filter (the signal on >=
    min_goal_steps steps)."""
    s = suite.build(task, batch, points=0, impl=impl)
    venv = VmapWrapper(s.env)
    steps = int(steps or s.max_steps)

    @jax.jit
    def run(keys):
        def body(state, _):
            nxt = venv.step(state, act(state.obs))
            return nxt, (s.step_success(nxt) > 0.5, nxt.reward)

        _, (flags, reward) = jax.lax.scan(body, venv.reset(keys), None, length=steps)
        return flags.sum(0), s.episode_success(flags), reward.sum(0)

    parts = []
    for first in range(0, episodes, batch):
        goal_steps, final, ret = run(episode_keys(seed, first, batch))
        keep = min(batch, episodes - first)
        parts.append((np.asarray(goal_steps)[:keep], np.asarray(final)[:keep], np.asarray(ret)[:keep]))
    goal_steps, final, ret = (np.concatenate([p[i] for p in parts]) for i in range(3))
    return {"goal_steps": goal_steps.astype(np.int64), "final_goal": final.astype(bool),
            "return": ret.astype(np.float32), "success": goal_steps >= min_goal_steps}
