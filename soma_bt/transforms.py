"""Rotations and rigid transforms in numpy: the turn about the vertical, quaternion <-> matrix,
and the 4x4 pose of a position and a rotation. Quaternions are [x, y, z, w]."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def rot_z(angle_rad: float) -> np.ndarray:
    """Rotation (3x3) by `angle_rad` about the vertical (z)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quaternion_from_matrix(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion [x, y, z, w] of a 3x3 rotation matrix (either sign may come out)."""
    m = np.asarray(rot, float)
    tr = np.trace(m)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k]) * 2
        q = [0.0, 0.0, 0.0, (m[k, j] - m[j, k]) / s]
        q[i] = s / 4
        q[j] = (m[j, i] + m[i, j]) / s
        q[k] = (m[k, i] + m[i, k]) / s
    q = np.asarray(q, float)
    return q / np.linalg.norm(q)


def matrix_from_quaternion(quat_xyzw: Sequence[float] | np.ndarray) -> np.ndarray:
    """Rotation matrix (3x3) of a quaternion [x, y, z, w] (normalised first)."""
    x, y, z, w = np.asarray(quat_xyzw, float) / np.linalg.norm(quat_xyzw)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def pose_of(position: Sequence[float] | np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """4x4 transform of a position (3,) and a rotation (3, 3)."""
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = position
    return t
