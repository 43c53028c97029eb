"""How large is the part of a random PointNet's output that says where the object starts, against the part that
moves with the arm? The policy's condition takes the encoder's 64 outputs as they come, beside a state spread over
[-1, 1] by the normaliser, so a signal that moves an output by 0.005 needs weights of tens to be read.

On the first frames of fresh scripted-expert starts (the robot starts the same in every one, so only the objects
vary) and on every third frame of whole expert episodes, with and without the table top in the cloud, per random
init of DP3's PointNet (the torch default init, scripts/probe_object.random_pointnet):
- the per-dimension standard deviation of the output over the first frames and over the episode frames;
- a least-squares read-out of the object's start y (scaled to [-1, 1]) from the raw outputs: its held-out R²,
  the norm of its weights, and the output's spread along those weights over either set of frames;
- the same read-out's weights' norm once each output is standardised over the episode frames (what
  `policy.feature_init = "standardize"` does over the demos): the weight a policy must learn to read the object
  from standardised features, small where the object moves the outputs as much as the arm does;
- the same once the outputs are whitened over the episode frames (their covariance's inverse square root, with
  `--whiten-eps` times its mean eigenvalue added), and that read-out's held-out R²: whether a full-covariance
  rescaling would give the object's direction the arm's scale where a per-dimension one does not.
Trained encoders (`--encoder LABEL=PATH`, a PyTorch-named PointNet such as a run's `encoder.safetensors`) are
measured beside the random inits.

    python scripts/feature_scale.py sweep [--starts 200] [--episodes 10] [--inits 2] [--encoder afro=PATH]
"""

from __future__ import annotations

import argparse
import importlib.util
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "mjx_envs" / "python"))


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def read_out(z: np.ndarray, y: np.ndarray, train: np.ndarray, alpha: float) -> tuple[float, np.ndarray]:
    """Ridge (penalty `alpha`, intercept free) of y on the raw outputs z over the train rows -> (held-out R², weights)."""
    x = np.c_[z, np.ones(len(z))]
    a = x[train].T @ x[train] + alpha * np.diag(np.r_[np.ones(z.shape[1]), 0.0])
    beta = np.linalg.solve(a, x[train].T @ y[train])
    test = ~train
    pred = x[test] @ beta
    r2 = 1 - ((y[test] - pred) ** 2).sum() / ((y[test] - y[test].mean()) ** 2).sum()
    return float(r2), beta[:-1]


def whitening(z: np.ndarray, eps: float) -> np.ndarray:
    """The symmetric inverse square root of z's covariance, eps times its mean eigenvalue added (ZCA)."""
    values, vectors = np.linalg.eigh(np.cov(z, rowvar=False))
    values = np.maximum(values, 0.0) + eps * max(values.mean(), 1e-30)
    return (vectors / np.sqrt(values)) @ vectors.T


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("task")
    ap.add_argument("--starts", type=int, default=200, help="fresh first frames (seed 7)")
    ap.add_argument("--episodes", type=int, default=10, help="whole expert episodes (seed 8)")
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--inits", type=int, default=2, help="random inits (seeds 1000, 1001, ...)")
    ap.add_argument("--alpha", type=float, default=1e-3)
    ap.add_argument("--above", type=float, default=0.01, help="world height of the table-free cloud's floor (m)")
    ap.add_argument("--whiten-eps", type=float, default=1e-3, help="added to the covariance, times its mean eigenvalue")
    ap.add_argument("--encoder", action="append", default=[], metavar="LABEL=PATH", help="a trained PointNet")
    a = ap.parse_args()
    probe_object, first_frame = _script("probe_object"), _script("probe_first_frame")
    from afro_loops.rollout import ExpertCollector  # pylint: disable=import-outside-toplevel

    dense = 4096
    first = ExpertCollector(a.task, batch=a.starts, points=dense, steps=1).collect(7, 0)
    whole = ExpertCollector(a.task, batch=a.episodes, points=dense, steps=a.steps).collect(8, 0)
    first_clouds, start = first["point_cloud"][:, 0], first["obs"][:, 0, 4:7]
    episode_clouds = whole["point_cloud"].reshape(-1, dense, 3)[::3]
    y = start[:, 1]
    y = 2 * (y - y.min()) / (y.max() - y.min()) - 1
    train = np.arange(a.starts) % 4 != 0
    print(f"| {a.task}, 512 points | init | output std per dimension: first frames / episode frames | "
          "read-out of the start's y from raw outputs: held-out R² | weights' norm | "
          "spread along the weights: first frames / episode frames | weights' norm, outputs standardised | "
          "outputs whitened: weights' norm / held-out R² |")
    print("|---|---|---|---|---|---|---|---|")
    encoders = [(str(1000 + i), probe_object.random_pointnet(1000 + i), "") for i in range(a.inits)]
    for spec in a.encoder:
        label, path = spec.split("=", 1)
        encoders.append((label, *probe_object.load_encoder(path)))
    for floor, name in ((None, "with the table"), (a.above, "above the table")):
        fc = first_frame.sample(first_clouds, 512, floor)
        ec = first_frame.sample(episode_clouds, 512, floor)
        # One normaliser over both sets, as the pipeline's 'limits' normaliser spans the demo set.
        both = np.concatenate([fc, ec]).reshape(-1, 3)
        lo, hi = both.min(0), both.max(0)

        def normalised(c):
            return 2 * (c - lo) / np.maximum(hi - lo, 1e-6) - 1

        for label, w, prefix in encoders:
            zf, ze = probe_object.pointnet(w, prefix, normalised(fc)), probe_object.pointnet(w, prefix, normalised(ec))
            r2, beta = read_out(zf, y, train, a.alpha)
            u = beta / np.linalg.norm(beta)
            m, sd = ze.mean(0), np.maximum(ze.std(0), 1e-8)
            _, beta_std = read_out((zf - m) / sd, y, train, a.alpha)
            r2_white, beta_white = read_out((zf - m) @ whitening(ze, a.whiten_eps), y, train, a.alpha)
            print(f"| {name} | {label} | {zf.std(0).mean():.4f} / {ze.std(0).mean():.4f} | {r2:.3f} | "
                  f"{np.linalg.norm(beta):.1f} | {(zf @ u).std():.4f} / {(ze @ u).std():.4f} | "
                  f"{np.linalg.norm(beta_std):.2f} | {np.linalg.norm(beta_white):.2f} / {r2_white:.3f} |", flush=True)


if __name__ == "__main__":
    main()
