"""Whether the scripted expert's gripper goes where the object is, measured as the evaluator measures a policy's
(the report's "Gripper follows the object"): over the episodes of an evaluation seed, the slope of the gripper's
position (metaworld's tcp_center) at its closest approach to the object on the object's start (obs[4:7] after
the reset), along the world's x and y. The expert's slopes are what a policy that learned the demos would reach.

    python scripts/expert_aim.py sweep [--seed 1000000] [--episodes 20]
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "mjx_envs" / "python"))


def closest_approach(tcp: np.ndarray, obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The gripper [E, 3] at its closest approach and that distance [E], from per-step gripper and object positions
    [E, T, 3] (the step after which the distance is smallest; the first such step on ties)."""
    reach = np.linalg.norm(tcp - obj, axis=-1)
    step = reach.argmin(1)
    episodes = np.arange(len(tcp))
    return tcp[episodes, step], reach[episodes, step]


def slopes(aim: np.ndarray, start: np.ndarray) -> list[float]:
    """Least-squares slopes of the aim [E, 3] on the start [E, 3] along x and y."""
    return [float(np.polyfit(start[:, k], aim[:, k], 1)[0]) for k in range(2)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("task")
    ap.add_argument("--seed", type=int, default=1_000_000, help="evaluation seed (the configs' policy.eval_seed)")
    ap.add_argument("--episodes", type=int, default=20)
    args = ap.parse_args()
    from afro_loops.rollout import ExpertCollector  # pylint: disable=import-outside-toplevel

    traj = ExpertCollector(args.task, args.episodes, points=0).collect(args.seed, 0)
    ap_, obs = traj["agent_pos"], traj["obs"]  # before each action; obs[..., 4:7] the first object
    tcp = (ap_[..., 3:6] + ap_[..., 6:9]) / 2  # between the finger pads
    aim, reach = closest_approach(tcp, obs[..., 4:7])
    sx, sy = slopes(aim, obs[:, 0, 4:7])
    print(f"{args.task}: expert success {traj['success'].any(1).mean():.2f}, gripper's closest approach median "
          f"{np.median(reach):.3f} m, follows the object (slope x / y) {sx:.2f} / {sy:.2f}, object start spread "
          f"(std x / y) {obs[:, 0, 4].std():.3f} / {obs[:, 0, 5].std():.3f} m")


if __name__ == "__main__":
    main()
