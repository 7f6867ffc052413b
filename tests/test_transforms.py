"""Rotations and rigid transforms: Rz, quaternion <-> matrix, 4x4 poses."""

import math

import numpy as np

from soma_bt.soma.pieces import ROTATIONS
from soma_bt.transforms import matrix_from_quaternion, pose_of, quaternion_from_matrix, rot_z


def test_rot_z_turns_x_towards_y():
    np.testing.assert_allclose(rot_z(math.pi / 2) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    assert np.array_equal(rot_z(0.0), np.eye(3))


def test_matrix_from_quaternion():
    q = [0, 0, np.sin(np.pi / 8), np.cos(np.pi / 8)]
    np.testing.assert_allclose(matrix_from_quaternion(q), rot_z(math.pi / 4), atol=1e-15)
    np.testing.assert_allclose(matrix_from_quaternion([0, 0, 0, 2.0]), np.eye(3))


def test_quaternion_round_trip():
    for rot in ROTATIONS:
        for yaw in (0.0, 0.4, 1.9, 2.5, math.pi):
            full = rot_z(yaw) @ rot
            quat = quaternion_from_matrix(full)
            assert abs(np.linalg.norm(quat) - 1.0) < 1e-15
            np.testing.assert_allclose(matrix_from_quaternion(quat), full, atol=1e-12)


def test_pose_of():
    t = pose_of([0.1, 0.2, 0.3], rot_z(0.5))
    assert np.array_equal(t[:3, :3], rot_z(0.5))
    assert np.array_equal(t[:3, 3], [0.1, 0.2, 0.3])
    assert np.array_equal(t[3], [0.0, 0.0, 0.0, 1.0])
