"""scripts/cloud_object_points.py: counting a cloud's points near a per-episode centre."""
from __future__ import annotations

import numpy as np

from conftest import load_script

cloud_object_points = load_script("cloud_object_points")


def test_points_are_counted_within_the_radius_of_their_own_episodes_centre():
    # Episode 0: points 0.01, 0.04 and 0.2 m from its centre; episode 1 the same cloud around another centre, so
    # only the point at its centre counts there.
    cloud = np.array([[[0.01, 0, 0], [0, 0.04, 0], [0, 0, 0.2]]] * 2)
    centres = np.array([[0.0, 0, 0], [0.0, 0, 0.2]])
    assert cloud_object_points.near_counts(cloud, centres, 0.05).tolist() == [2, 1]
    assert cloud_object_points.near_counts(cloud, centres, 0.03).tolist() == [1, 1]
    assert cloud_object_points.near_counts(cloud, centres, 0.5).tolist() == [3, 3]
