"""scripts/expert_aim.py: the closest approach and the slopes of the aim on the object's start."""
from __future__ import annotations

import numpy as np

from conftest import load_script

expert_aim = load_script("expert_aim")


def test_the_closest_approach_is_the_gripper_at_its_nearest_step_to_the_object():
    # Episode 0: the gripper passes 0.3, 0.1, 0.2 m from a still object; episode 1: the object moves away from a
    # still gripper, nearest at the first step.
    tcp = np.array([[[0.3, 0, 0], [0.1, 0, 0], [0.2, 0, 0]], [[0, 0, 0]] * 3], float)
    obj = np.array([[[0, 0, 0]] * 3, [[0, 0.1, 0], [0, 0.2, 0], [0, 0.4, 0]]], float)
    aim, reach = expert_aim.closest_approach(tcp, obj)
    np.testing.assert_allclose(aim, [[0.1, 0, 0], [0, 0, 0]])
    np.testing.assert_allclose(reach, [0.1, 0.1])


def test_slopes_are_one_for_a_gripper_that_follows_and_zero_for_one_that_does_not():
    start = np.array([[0.0, 0.6, 0.02], [0.1, 0.7, 0.02], [0.2, 0.65, 0.02], [-0.1, 0.62, 0.02]])
    follows = start + [0.01, -0.02, 0.03]  # a fixed offset from the object
    np.testing.assert_allclose(expert_aim.slopes(follows, start), [1.0, 1.0], atol=1e-9)
    fixed_y = follows.copy()
    fixed_y[:, 1] = 0.65
    halfway_x = fixed_y.copy()
    halfway_x[:, 0] = 0.5 * start[:, 0]
    np.testing.assert_allclose(expert_aim.slopes(halfway_x, start), [0.5, 0.0], atol=1e-9)
