"""Rotations and rigid transforms: Rz, quaternion <-> matrix, 4x4 poses."""

import math

import numpy as np

from soma_bt.transforms import rot_z


def test_rot_z_turns_x_towards_y():
    np.testing.assert_allclose(rot_z(math.pi / 2) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    assert np.array_equal(rot_z(0.0), np.eye(3))
