"""Farthest point sampling of the accelerator point clouds (afro_envs.pointcloud.farthest_point_sample) against a
plain loop written here from the definition: start at the first valid point, then repeatedly take the valid point
whose distance to the chosen set is largest (ties to the lowest index); with fewer valid points than k, the rest
repeat chosen ones."""
from __future__ import annotations

import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "mjx_envs" / "python"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from afro_envs.pointcloud import farthest_point_sample  # noqa: E402


def reference_fps(points: np.ndarray, valid: np.ndarray, k: int) -> list[int]:
    n = len(points)
    chosen = [int(np.argmax(valid))]
    while len(chosen) < k:
        best, best_d = None, -1.0
        for j in range(n):
            if not valid[j]:
                continue
            d = min(float(np.sum((points[j] - points[c]) ** 2)) for c in chosen)
            if d > best_d:
                best, best_d = j, d
        chosen.append(best)
    return chosen


@pytest.mark.parametrize("n,k,valid_share", [(60, 12, 0.6), (40, 1, 0.5), (30, 10, 0.2)])
def test_fps_equals_the_definition(n, k, valid_share):
    rng = np.random.default_rng(n + k)
    # Integer grid coordinates, so squared distances are exact and the two orders of summation cannot differ.
    points = rng.integers(-20, 20, size=(n, 3)).astype(np.float32)
    valid = rng.random(n) < valid_share
    valid[rng.integers(n)] = True
    got = np.asarray(jax.jit(farthest_point_sample, static_argnums=2)(jnp.asarray(points), jnp.asarray(valid), k))
    assert got.tolist() == reference_fps(points, valid, k)
    assert valid[got].all(), "an invalid point was chosen"
    if valid.sum() < k:  # the remainder repeats chosen points
        assert len(set(got.tolist())) == valid.sum()


def test_fps_spreads_over_clusters_and_batches_under_vmap():
    # Four tight clusters far apart: the first four picks take one point of each.
    rng = np.random.default_rng(0)
    centres = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], np.float32)
    points = (centres[:, None, :] + 0.01 * rng.normal(size=(4, 25, 3))).reshape(-1, 3).astype(np.float32)
    valid = np.ones(len(points), bool)
    batch = jnp.stack([jnp.asarray(points), jnp.asarray(points[::-1].copy())])
    got = np.asarray(jax.vmap(lambda p, v: farthest_point_sample(p, v, 4))(batch, jnp.stack([valid, valid])))
    for b in range(2):
        assert sorted(int(i) // 25 if b == 0 else (99 - int(i)) // 25 for i in got[b]) == [0, 1, 2, 3]
