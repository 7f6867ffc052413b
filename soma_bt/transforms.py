"""Rotations and rigid transforms in numpy: the turn about the vertical."""

from __future__ import annotations

import math

import numpy as np


def rot_z(angle_rad: float) -> np.ndarray:
    """Rotation (3x3) by `angle_rad` about the vertical (z)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
