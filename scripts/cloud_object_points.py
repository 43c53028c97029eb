"""How many points of an episode's first point cloud lie near the object the task moves (MetaWorld's obs[4:7])
and near the hand (obs[0:3]): what a policy has to find the object from. Medians over the episodes, one markdown
row per task, on fresh scripted-expert starts (MJX on this machine's backend).

    python scripts/cloud_object_points.py sweep handle-press --points 512 [--no-retaining-wall]
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "mjx_envs" / "python"))

RADII = (0.03, 0.05, 0.08)  # metres around the object's reference point
HAND_RADIUS = 0.08


def near_counts(cloud: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Points of each cloud [E, P, 3] within `radius` of its episode's centre [E, 3] -> [E]."""
    return (np.linalg.norm(cloud - centre[:, None], axis=-1) < radius).sum(-1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("tasks", nargs="+")
    ap.add_argument("--points", type=int, default=512)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=7, help="episode seed (not the demos' 0: fresh initial states)")
    ap.add_argument("--no-retaining-wall", action="store_true", help="the reference's scene (no table edge boxes)")
    a = ap.parse_args()

    from afro_loops.rollout import ExpertCollector

    radii = " | ".join(f"object {r * 100:.0f} cm" for r in RADII)
    print(f"| task | {radii} | hand {HAND_RADIUS * 100:.0f} cm |")
    print("|---" * (len(RADII) + 2) + "|")
    for task in a.tasks:
        rec = ExpertCollector(task, batch=a.episodes, points=a.points, steps=2,
                              retaining_wall=not a.no_retaining_wall).collect(a.seed, 0)
        cloud, obs = rec["point_cloud"][:, 0], rec["obs"][:, 0]
        cells = [f"{np.median(near_counts(cloud, obs[:, 4:7], r)):.0f}" for r in RADII]
        cells.append(f"{np.median(near_counts(cloud, obs[:, 0:3], HAND_RADIUS)):.0f}")
        print(f"| {task} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
