"""Does a frozen encoder see the object? Linear probes of an exported PointNet encoder (`afro export encoder`:
DP3's PyTorch names) for the first object's position (MetaWorld's obs[4:7]) and the hand's (obs[0:3]), on fresh
scripted-expert episodes of the task, against random inits of the same network.

The report's own probes (`afro probe`) read what the demos store: agent_pos, its change, the action chunk, all of
them the robot's. A policy on a frozen encoder also needs where the object is, which the demos do not store; the
environment's observation has it, so this script rolls the expert out itself (MJX on this machine's backend).

    python scripts/probe_object.py --task peg-unplug-side \
        --encoder afro=docs/results/peg-unplug-side/pretrain-afro/seed0/encoder.safetensors --out DIR

Clouds are normalised per channel to [-1, 1] over the episodes (the 'limits' normaliser of the pipeline, here
computed from these episodes: the export does not carry the run's). Every `--every`-th frame is probed; every
`--test-every`-th episode is held out; ridge on standardised features, R² averaged over the target's dimensions.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "mjx_envs" / "python"))


def layer_norm(x, g, b, eps=1e-5):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * g + b


def pointnet(w: dict, prefix: str, clouds: np.ndarray, chunk: int = 64) -> np.ndarray:
    """DP3's PointNetEncoderXYZ (torch names, Linear W [out, in]) on clouds [N, P, 3] -> features [N, 64]."""
    out = []
    for i in range(0, len(clouds), chunk):
        h = clouds[i:i + chunk].astype(np.float64)
        for lin, norm in ((0, 1), (3, 4), (6, 7)):
            h = h @ w[f"{prefix}mlp.{lin}.weight"].T + w[f"{prefix}mlp.{lin}.bias"]
            h = np.maximum(layer_norm(h, w[f"{prefix}mlp.{norm}.weight"], w[f"{prefix}mlp.{norm}.bias"]), 0.0)
        h = h.max(axis=1) @ w[f"{prefix}final_projection.0.weight"].T + w[f"{prefix}final_projection.0.bias"]
        out.append(layer_norm(h, w[f"{prefix}final_projection.1.weight"], w[f"{prefix}final_projection.1.bias"]))
    return np.concatenate(out)


def random_pointnet(seed: int) -> dict:
    """torch.nn.Linear's default init (U(+-1/sqrt(fan_in)) for weight and bias), LayerNorm at (1, 0)."""
    rng = np.random.default_rng(seed)
    w = {}
    for name, (i, o) in {"mlp.0": (3, 64), "mlp.3": (64, 128), "mlp.6": (128, 256),
                         "final_projection.0": (256, 64)}.items():
        k = 1 / np.sqrt(i)
        w[f"{name}.weight"] = rng.uniform(-k, k, (o, i))
        w[f"{name}.bias"] = rng.uniform(-k, k, o)
    for name, d in {"mlp.1": 64, "mlp.4": 128, "mlp.7": 256, "final_projection.1": 64}.items():
        w[f"{name}.weight"], w[f"{name}.bias"] = np.ones(d), np.zeros(d)
    return w


def load_encoder(path: str) -> tuple[dict, str]:
    from safetensors.numpy import load_file

    w = load_file(path)
    for prefix in ("extractor.", "obs_encoder.extractor.", ""):
        if f"{prefix}mlp.0.weight" in w:
            return w, prefix
    raise SystemExit(f"{path}: no PointNet encoder in it (keys: {', '.join(sorted(w)[:6])}, ...)")


def normalised(clouds: np.ndarray) -> np.ndarray:
    """Clouds [..., P, 3] per channel to [-1, 1] over all of them (the pipeline's 'limits' normaliser)."""
    lo, hi = clouds.reshape(-1, 3).min(0), clouds.reshape(-1, 3).max(0)
    return 2 * (clouds - lo) / np.maximum(hi - lo, 1e-6) - 1


def ridge_r2(x: np.ndarray, y: np.ndarray, train: np.ndarray, alpha: float = 1.0) -> float:
    """Mean test R² over y's dimensions of a ridge fit on the standardised features of the train rows."""
    mu, sd = x[train].mean(0), x[train].std(0) + 1e-8
    xs = (x - mu) / sd
    xt, yt = xs[train], y[train]
    ym = yt.mean(0)
    a = xt.T @ xt + alpha * np.eye(xs.shape[1])
    beta = np.linalg.solve(a, xt.T @ (yt - ym))
    test = ~train
    pred = xs[test] @ beta + ym
    ss_res = ((y[test] - pred) ** 2).sum(0)
    ss_tot = ((y[test] - y[test].mean(0)) ** 2).sum(0)
    keep = ss_tot > 1e-12
    return float(np.mean(1 - ss_res[keep] / ss_tot[keep]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", required=True)
    ap.add_argument("--encoder", action="append", default=[], metavar="LABEL=PATH")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--points", type=int, default=512)
    ap.add_argument("--seed", type=int, default=7, help="episode seed (not the demos' 0: fresh initial states)")
    ap.add_argument("--every", type=int, default=4)
    ap.add_argument("--test-every", type=int, default=4)
    ap.add_argument("--random", type=int, default=3, help="random inits to compare with")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()

    from afro_loops.rollout import ExpertCollector

    rec = ExpertCollector(a.task, batch=a.episodes, points=a.points).collect(a.seed, 0)
    clouds = rec["point_cloud"][:, ::a.every]  # [E, T', P, 3]
    obs = rec["obs"][:, ::a.every]
    e, t = clouds.shape[:2]
    flat = normalised(clouds.reshape(e * t, a.points, 3))
    episode = np.repeat(np.arange(e), t)
    train = episode % a.test_every != 0
    obj = obs[..., 4:7].reshape(e * t, 3)
    targets = {"object_pos": obj, "hand_pos": obs[..., 0:3].reshape(e * t, 3)}
    moved = float(np.linalg.norm(obs[:, -1, 4:7] - obs[:, 0, 4:7], axis=-1).mean())
    # Before contact (the object within 1 cm of where it started) its position is not the hand's: what a policy
    # has to find in the cloud.
    still = np.linalg.norm(obs[..., 4:7] - obs[:, :1, 4:7], axis=-1).reshape(e * t) < 0.01

    def scores(feats):
        r = {k: ridge_r2(feats, y, train) for k, y in targets.items()}
        r["object_pos_still"] = ridge_r2(feats[still], obj[still], train[still])
        return r | {"spread": float(feats.std(0).mean())}

    rows = {}
    for spec in a.encoder:
        label, _, path = spec.partition("=")
        w, prefix = load_encoder(path)
        rows[label] = scores(pointnet(w, prefix, flat))
    rand = [scores(pointnet(random_pointnet(1000 + i), "", flat)) for i in range(a.random)]
    keys = ["spread", "object_pos", "object_pos_still", "hand_pos"]
    rows["random init"] = {k: float(np.mean([r[k] for r in rand])) for k in keys}
    rows["random init"] |= {f"{k}_std": float(np.std([r[k] for r in rand])) for k in keys}

    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"task": a.task, "episodes": e, "frames_per_episode": t, "points": a.points, "seed": a.seed,
            "held_out_episodes": int((np.arange(e) % a.test_every == 0).sum()), "frames_before_contact": int(still.sum()),
            "object_moved_m": moved, "encoders": a.encoder}
    (out / f"object-probe-{a.task}.json").write_text(json.dumps({"meta": meta, "scores": rows}, indent=1))
    lines = [f"# Object probe: {a.task}", "",
             f"{e} fresh expert episodes (seed {a.seed}), every {a.every}th frame ({e * t} frames), "
             f"{meta['held_out_episodes']} episodes held out; the object moves {moved:.3f} m on average; "
             f"{int(still.sum())} frames before it moves (within 1 cm of its start).", "",
             "| encoder | spread | object position R² | object position before it moves R² | hand position R² |",
             "|---|---|---|---|---|"]
    for label, r in rows.items():
        if label == "random init":
            lines.append(f"| random init ({a.random}) | " + " | ".join(
                f"{r[k]:.3f} ± {r[k + '_std']:.3f}" for k in keys) + " |")
        else:
            lines.append(f"| {label} | " + " | ".join(f"{r[k]:.3f}" for k in keys) + " |")
    text = "\n".join(lines) + "\n"
    (out / f"object-probe-{a.task}.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
