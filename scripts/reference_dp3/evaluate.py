"""Evaluates reference-DP3 checkpoints (train.py) closed-loop in our MJX MetaWorld task through our evaluator
(afro_loops.evaluate.PolicyEvaluator), the torch policy called through jax.pure_callback. The policy normalises
its observations and actions itself, so the evaluator's normaliser is the identity. Prints one JSON line per
checkpoint (success, the gripper-follows-the-object slopes as report.md computes them, failures never within
5 cm) and keeps the per-episode arrays beside the checkpoint (CKPT-eval.npz).

Run under the project's Python (jax, mujoco, warp) with torch and diffusers reachable after it on the path:
    TORCH_SITE=... $(afro env-path)/bin/python scripts/reference_dp3/evaluate.py CKPT... [--task sweep ...]
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / "mjx_envs" / "python"))
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))  # expert_aim's slopes
if os.environ.get("TORCH_SITE"):
    sys.path.append(os.environ["TORCH_SITE"])  # after ours: our numpy, jax and mujoco win
os.environ.setdefault("USE_FLAX", "0")  # diffusers 0.11.1's Flax schedulers do not import under our jax

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import reference  # noqa: E402
from afro_loops.evaluate import PolicyEvaluator  # noqa: E402
from expert_aim import slopes  # noqa: E402  (the report's "Gripper follows the object")


def scene_option(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep:
        raise SystemExit(f"--scene {text!r}: expected KEY=VALUE")
    return key, {"true": True, "false": False}.get(value.lower(), value)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", type=pathlib.Path)
    ap.add_argument("--task", default="sweep")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--batch", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1_000_000, help="the evaluation seed (configs/laptop.toml's)")
    ap.add_argument("--max-steps", type=int, default=150)
    ap.add_argument("--scene", action="append", default=[], metavar="KEY=VALUE",
                    help="a scene option of the demos the policy was trained on (suite.build's: frame=crop, "
                         "retaining_wall=false, render_sites=true, table_in_cloud=false, object_in_state=true)")
    a = ap.parse_args()
    torch.set_num_threads(2)
    scene = dict(scene_option(kv) for kv in a.scene)
    ev = PolicyEvaluator(a.task, a.batch, points=512, obs_steps=2, horizon=16, action_steps=8,
                         max_steps=a.max_steps, **scene)
    policy = None
    pooled = {k: [] for k in ("success", "object_start", "hand_at_closest", "hand_to_object_closest")}

    def torch_act(pc, agent_pos):
        with torch.no_grad():
            out = policy.predict_action({"point_cloud": torch.from_numpy(np.array(pc)),
                                         "agent_pos": torch.from_numpy(np.array(agent_pos))})
        return out["action_pred"].numpy().astype(np.float32)  # the evaluator executes steps [1, 9)

    def act_fn(params, obs, rng):
        shape = jax.ShapeDtypeStruct((obs["agent_pos"].shape[0], 16, ev.action_dim), jnp.float32)
        return {"action": jax.pure_callback(torch_act, shape, obs["point_cloud"], obs["agent_pos"])}

    def summary(out):
        ok = out["success"]
        failed = ~ok
        slope_x, slope_y = slopes(out["hand_at_closest"], out["object_start"])
        return {"success": float(ok.mean()), "successes": int(ok.sum()), "episodes": int(ok.size),
                "slope_x": slope_x, "slope_y": slope_y,
                "never_reached": float((out["hand_to_object_closest"][failed] > 0.05).mean()) if failed.any() else 0.0}

    for ck in a.checkpoints:
        torch.manual_seed(0)  # each checkpoint's sampling noise is its own, whatever was evaluated before it
        saved = torch.load(ck, map_location="cpu")
        policy = reference.build(reference.dims(saved.get("down_dims", "64,128,256")),
                                 state_dim=ev.agent_pos_dim, action_dim=ev.action_dim).eval()
        policy.load_state_dict(saved["state_dict"])
        out = ev.evaluate_episodes(act_fn, {"unused": jnp.zeros(())}, None, a.seed, a.episodes)
        print(json.dumps({"checkpoint": str(ck), "epoch": saved.get("epoch"), **summary(out)}), flush=True)
        np.savez(ck.with_name(ck.stem + "-eval.npz"),
                 **{k: out[k] for k in pooled})
        for k in pooled:
            pooled[k].append(out[k])
    if len(a.checkpoints) > 1:  # every episode of every checkpoint, as report.md pools a run's evaluations
        print(json.dumps({"checkpoint": "all", **summary({k: np.concatenate(v) for k, v in pooled.items()})}))


if __name__ == "__main__":
    main()
