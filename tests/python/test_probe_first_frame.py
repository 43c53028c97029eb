"""scripts/probe_first_frame.py: farthest point sampling and the table-free cloud."""
from __future__ import annotations

import importlib.util
import pathlib

import numpy as np
import pytest

_ROOT = pathlib.Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("probe_first_frame", _ROOT / "scripts" / "probe_first_frame.py")
probe_first_frame = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(probe_first_frame)


def test_farthest_points_take_the_far_end_then_the_middle():
    # On a line at 0, 0.1, ..., 1.0 from the first point: the far end (1.0), then the middle (0.5), then a quarter.
    line = np.stack([np.linspace(0, 1, 11), np.zeros(11), np.zeros(11)], -1)
    picked = probe_first_frame.farthest_points(line, 4)[:, 0]
    np.testing.assert_allclose(picked[:3], [0.0, 1.0, 0.5])
    # then one of the four points 0.2 from every pick so far (0.25 and 0.75 are not on the grid)
    assert np.isclose(picked[3], [0.2, 0.3, 0.7, 0.8]).any(), picked
    assert probe_first_frame.farthest_points(line[:2], 3).shape == (3, 3)  # fewer points: repeats
    with pytest.raises(ValueError, match="no points"):
        probe_first_frame.farthest_points(line[:0], 3)


def test_the_table_free_cloud_keeps_only_points_above_the_floor():
    cloud = np.array([[0, 0.6, 0.0], [0.1, 0.6, 0.004], [0, 0.65, 0.03], [0.2, 0.5, 0.3]])
    np.testing.assert_array_equal(probe_first_frame.above(cloud, 0.01), cloud[2:])
    n = probe_first_frame.normalised(cloud[None])
    assert n.min() == -1 and n.max() == 1
