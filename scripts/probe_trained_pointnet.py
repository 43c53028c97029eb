"""Can DP3's PointNet learn where the object starts from as few episodes as a demo set holds, when it is told
directly? A supervised check of the perception half of the policy: the encoder (DP3's PointNetEncoderXYZ, its
torch default init) and a linear head are trained together with Adam to regress the object's start (MetaWorld's
obs[4:6], x and y) from the clouds of `--train-episodes` scripted-expert episodes (every frame before the object
has moved 1 cm, as a policy sees them), then scored on the first frames of `--test-episodes` fresh episodes, for
the pipeline's clouds with and without the table top (`suite.build(table_in_cloud=...)`).

    python scripts/probe_trained_pointnet.py sweep [--train-episodes 15] [--steps 2000] [--points 512]

A policy trained end to end gets this signal only through its diffusion loss; if the encoder learns it here, the
clouds and the architecture carry the object's position and what fails is the policy's learning of it. Clouds
are normalised per channel to [-1, 1] over the training frames (the pipeline's 'limits' normaliser, which fits
over every demo frame; here only the frames before the object moves). Plain Adam at a constant rate, not the
policy's AdamW with warm-up and cosine decay.
"""

from __future__ import annotations

import argparse
import importlib.util
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "mjx_envs" / "python"))
_spec = importlib.util.spec_from_file_location("probe_object", ROOT / "scripts" / "probe_object.py")
probe_object = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(probe_object)


def init_pointnet(seed: int, out: int = 64) -> dict:
    """`probe_object.random_pointnet`'s encoder (torch names and default init) and a linear head from its `out`
    features to the two coordinates, initialised alike (U(+-1/sqrt(fan_in))), as float32 JAX arrays."""
    import jax.numpy as jnp  # pylint: disable=import-outside-toplevel

    w = probe_object.random_pointnet(seed)
    rng = np.random.default_rng(seed + 1)
    k = 1 / np.sqrt(out)
    w["head.weight"], w["head.bias"] = rng.uniform(-k, k, (2, out)), rng.uniform(-k, k, 2)
    return {name: jnp.asarray(v, jnp.float32) for name, v in w.items()}


def forward(w: dict, clouds):
    """Clouds [B, P, 3] -> predicted coordinates [B, 2]: `probe_object.pointnet`'s layers (per point
    Linear-LN-ReLU x3, max-pool, Linear, LN; torch's W [out, in]) in JAX, so they can be trained, then the head."""
    import jax.numpy as jnp  # pylint: disable=import-outside-toplevel

    def ln(x, name):
        mu = x.mean(-1, keepdims=True)
        x = (x - mu) / jnp.sqrt(((x - mu) ** 2).mean(-1, keepdims=True) + 1e-5)
        return x * w[f"{name}.weight"] + w[f"{name}.bias"]

    def linear(x, name):
        return x @ w[f"{name}.weight"].T + w[f"{name}.bias"]

    h = clouds
    for lin, norm in ((0, 1), (3, 4), (6, 7)):
        h = jnp.maximum(ln(linear(h, f"mlp.{lin}"), f"mlp.{norm}"), 0.0)
    feat = ln(linear(h.max(axis=1), "final_projection.0"), "final_projection.1")
    return linear(feat, "head")


def r2(pred: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Per coordinate 1 - SS_res / SS_tot."""
    return 1 - ((y - pred) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0)


def frames_before_moving(rec: dict, tol: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Every frame of every episode before the object has moved `tol` across the table from its start (its
    height is left out: sweep's puck is placed 2 cm up and settles in the first steps): (clouds, starts [.., 2])."""
    obj = rec["obs"][..., 4:6]
    still = np.linalg.norm(obj - obj[:, :1], axis=-1) < tol
    # Only the frames before the first move: once pushed, a puck that stops again is not at its start.
    still &= np.cumprod(still, axis=1).astype(bool)
    return rec["point_cloud"][still], np.broadcast_to(obj[:, :1], obj.shape)[still]


def train_and_score(train_x, train_y, test_x, test_y, steps: int, batch: int, lr: float, seed: int,
                    report_every: int) -> list[tuple[int, float, float, float, float]]:
    """(step, train R² x, y, test R² x, y) every `report_every` steps of Adam on the standardised targets."""
    import jax  # pylint: disable=import-outside-toplevel
    import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
    import optax  # pylint: disable=import-outside-toplevel

    lo, hi = train_x.reshape(-1, 3).min(0), train_x.reshape(-1, 3).max(0)
    norm = lambda c: (2 * (c - lo) / np.maximum(hi - lo, 1e-6) - 1).astype(np.float32)  # noqa: E731
    tx, vx = jnp.asarray(norm(train_x)), jnp.asarray(norm(test_x))
    mu, sd = train_y.mean(0), train_y.std(0) + 1e-8
    ty = jnp.asarray((train_y - mu) / sd, jnp.float32)
    params = init_pointnet(seed)
    opt = optax.adam(lr)
    state = opt.init(params)

    @jax.jit
    def step(params, state, idx):
        loss, g = jax.value_and_grad(lambda p: jnp.mean((forward(p, tx[idx]) - ty[idx]) ** 2))(params)
        updates, state = opt.update(g, state, params)
        return optax.apply_updates(params, updates), state, loss

    predict = jax.jit(forward)

    def predictions(x):
        return np.concatenate([np.asarray(predict(params, x[i:i + 256])) for i in range(0, len(x), 256)]) * sd + mu

    rng = np.random.default_rng(seed)
    rows = []
    for s in range(1, steps + 1):
        params, state, _ = step(params, state, jnp.asarray(rng.integers(0, len(tx), batch)))
        if s % report_every == 0 or s == steps:
            rows.append((s, *r2(predictions(tx), train_y), *r2(predictions(vx), test_y)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("task")
    ap.add_argument("--train-episodes", type=int, default=15, help="the laptop demo set's size (the paper: 25)")
    ap.add_argument("--train-seed", type=int, default=0, help="the demos' seed")
    ap.add_argument("--test-episodes", type=int, default=100)
    ap.add_argument("--test-seed", type=int, default=7, help="fresh initial states")
    ap.add_argument("--points", type=int, default=512)
    ap.add_argument("--frames", type=int, default=60, help="frames rolled out per training episode")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0, help="the encoder's init and the batches")
    ap.add_argument("--report-every", type=int, default=500)
    a = ap.parse_args()
    from afro_loops.rollout import ExpertCollector  # pylint: disable=import-outside-toplevel

    print(f"{a.task}: DP3's PointNet + a linear head trained on the object's start (x, y) from every frame before "
          f"it moves of {a.train_episodes} episodes (seed {a.train_seed}), scored on the first frames of "
          f"{a.test_episodes} fresh ones (seed {a.test_seed}); {a.points} points, Adam {a.lr}, batch {a.batch}\n")
    print("| clouds | training frames | step | train R² x / y | fresh first frames R² x / y |")
    print("|---|---|---|---|---|")
    for table in (True, False):
        train = ExpertCollector(a.task, a.train_episodes, points=a.points, steps=a.frames,
                                table_in_cloud=table).collect(a.train_seed, 0)
        test = ExpertCollector(a.task, a.test_episodes, points=a.points, steps=1,
                               table_in_cloud=table).collect(a.test_seed, 0)
        tx, ty = frames_before_moving(train)
        vx, vy = test["point_cloud"][:, 0], test["obs"][:, 0, 4:6]
        name = "with the table (the reference's crop)" if table else "without the table top"
        for s, trx, tr_y, tex, tey in train_and_score(tx, ty, vx, vy, a.steps, a.batch, a.lr, a.seed,
                                                     a.report_every):
            print(f"| {name} | {len(tx)} | {s} | {trx:.3f} / {tr_y:.3f} | {tex:.3f} / {tey:.3f} |", flush=True)


if __name__ == "__main__":
    main()
