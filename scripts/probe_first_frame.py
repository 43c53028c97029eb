"""Can a PointNet tell from the first frame where the object starts, and does the table get in the way? On the
first frame of fresh scripted-expert episodes (the robot starts the same in every one, so only the objects vary),
ridge probes of PointNet features for the object's start (MetaWorld's obs[4:7]) along x and y, for two clouds of
the same renders: farthest point sampling over the whole crop (the pipeline's clouds) and over the points above
the table top only (world z above `--above`). Random inits of DP3's PointNet, and any exported encoders.

    python scripts/probe_first_frame.py sweep [--encoder LABEL=PATH ...] [--episodes 200] [--above 0.01]

Clouds are rendered at `--dense` points and then sampled to `--points` with or without the table, both by the
pipeline's farthest point sampling; per channel normalised to [-1, 1] over the episodes, like
scripts/probe_object.py, whose normaliser, encoder, random-init and ridge functions this uses.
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


def sample(clouds: np.ndarray, k: int, floor: float | None = None) -> np.ndarray:
    """k points of each cloud [E, N, 3] by the pipeline's farthest point sampling
    (`afro_envs.pointcloud.farthest_point_sample`), over the points higher than `floor` (world z, metres) when
    given, else over all of them."""
    import jax  # pylint: disable=import-outside-toplevel
    import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
    from afro_envs.pointcloud import farthest_point_sample  # pylint: disable=import-outside-toplevel

    pts = jnp.asarray(clouds)
    valid = jnp.ones(pts.shape[:2], bool) if floor is None else pts[..., 2] > floor
    idx = jax.vmap(lambda p, v: farthest_point_sample(p, v, k))(pts, valid)
    return np.take_along_axis(clouds, np.asarray(idx)[..., None], 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("task")
    ap.add_argument("--encoder", action="append", default=[], metavar="LABEL=PATH")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=7, help="episode seed (not the demos' 0: fresh initial states)")
    ap.add_argument("--points", type=int, default=512)
    ap.add_argument("--dense", type=int, default=4096)
    ap.add_argument("--above", type=float, default=0.01, help="world height of the table-free cloud's floor (m)")
    ap.add_argument("--random", type=int, default=3, help="random inits")
    ap.add_argument("--test-every", type=int, default=4, help="every n-th episode is held out")
    a = ap.parse_args()
    from afro_loops.rollout import ExpertCollector  # pylint: disable=import-outside-toplevel

    rec = ExpertCollector(a.task, batch=a.episodes, points=a.dense, steps=1).collect(a.seed, 0)
    dense, start = rec["point_cloud"][:, 0], rec["obs"][:, 0, 4:7]
    train = np.arange(a.episodes) % a.test_every != 0
    clouds = {
        "the whole crop": sample(dense, a.points),
        f"above the table (z > {a.above} m)": sample(dense, a.points, a.above),
    }
    encoders = [(f"random init {i}", probe_object.random_pointnet(1000 + i), "") for i in range(a.random)]
    encoders += [(label, *probe_object.load_encoder(path))
                 for label, _, path in (spec.partition("=") for spec in a.encoder)]
    print(f"{a.task}: {a.episodes} first frames (seed {a.seed}), {int((~train).sum())} held out; the object's start "
          f"spreads {start[:, 0].std():.3f} / {start[:, 1].std():.3f} m (std x / y)\n")
    print(f"| {a.points} points from | points within 3 cm of the object (median) | "
          + " | ".join(f"{label}: R² x / y" for label, _, _ in encoders) + " |")
    print("|---|---|" + "---|" * len(encoders))
    for name, c in clouds.items():
        near = np.median((np.linalg.norm(c - start[:, None], axis=-1) < 0.03).sum(-1))
        feats = [probe_object.pointnet(w, prefix, probe_object.normalised(c)) for _, w, prefix in encoders]
        r2 = [[probe_object.ridge_r2(f, start[:, k:k + 1], train) for k in range(2)] for f in feats]
        print(f"| {name} | {near:.0f} | " + " | ".join(f"{x:.3f} / {y:.3f}" for x, y in r2) + " |")


if __name__ == "__main__":
    main()
