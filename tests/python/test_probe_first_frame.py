"""scripts/probe_first_frame.py: farthest point sampling and the table-free cloud."""
from __future__ import annotations

import numpy as np

from conftest import load_script

probe_first_frame = load_script("probe_first_frame")


def test_sampling_keeps_only_points_above_the_floor_farthest_first():
    # Two clouds: table points at z = 0 and 0.004 and a vertical line above the floor at z = 0.02, 0.1, ..., 0.5.
    line = [[0.1, 0.6, z] for z in (0.02, 0.1, 0.2, 0.3, 0.4, 0.5)]
    cloud = np.array([[[0.0, 0.6, 0.0], [0.3, 0.9, 0.004]] + line] * 2)
    kept = probe_first_frame.sample(cloud, 3, floor=0.01)
    # from the first point above the floor (z 0.02), the farthest (0.5), then the one farthest from both: 0.3
    # (0.2 from 0.5; 0.2 is 0.18 from 0.02)
    np.testing.assert_allclose(kept[..., 2], [[0.02, 0.5, 0.3]] * 2, atol=1e-6)
    # without a floor the table points count: from the first point (z 0), the far corner of the line comes next
    whole = probe_first_frame.sample(cloud, 2)
    np.testing.assert_allclose(whole[0], [[0.0, 0.6, 0.0], [0.1, 0.6, 0.5]])
