"""Two-finger parallel gripper geometry (defaults close to a Robotiq 2F-85), in the tool0 frame.

Layout along tool z (pointing away from the flange): the body box spans z in [0, body_z]; each
finger pad hangs below it, z in [body_z, body_z + pad_z]; the pads slide along tool x, their
inner faces at x = +-opening / 2. The TCP sits on the tool z axis, midway between the pads,
`tcp_above_tip_m` above the fingertips.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GripperGeometry:
    """Sizes (m), masses (kg), force (N) and speeds (m/s) of the gripper and its fingers.

    The fingers open and close at `finger_speed_mps`, but close on a piece to grasp it at
    `grasp_speed_mps` (a 2F-85 takes 0.02-0.15 m/s): the pad that reaches the piece first
    shoves it, and at the full speed (0.63 mm per physics step) that moved the picked piece by
    0.94 mm (median of 56 picks; 1.48 mm at most) and brought it up to 1.06 mm closer to its
    nearest neighbour, most of vision's isolation margin (`benchmarks/grasp_shift.py`; README,
    Benchmarks). At 0.03 m/s: 0.20 mm and 0.29 mm, for 0.26 s more per pick."""

    stroke_m: float = 0.085
    body_size_m: tuple[float, float, float] = (0.085, 0.050, 0.090)
    mass_kg: float = 0.9
    pad_size_m: tuple[float, float, float] = (0.008, 0.022, 0.045)
    finger_mass_kg: float = 0.05
    max_force_n: float = 60.0
    finger_speed_mps: float = 0.15
    grasp_speed_mps: float = 0.03    # each finger's speed when it closes on a piece (see below)
    tcp_above_tip_m: float = 0.015

    @property
    def finger_travel_m(self) -> float:
        """Travel of one finger from closed to fully open (half the stroke)."""
        return self.stroke_m / 2.0

    @property
    def fingertip_z_m(self) -> float:
        """Distance flange -> fingertips along tool z."""
        return self.body_size_m[2] + self.pad_size_m[2]

    @property
    def tcp_offset_m(self) -> float:
        """Distance flange -> TCP along tool z (0.12 m with the defaults)."""
        return self.fingertip_z_m - self.tcp_above_tip_m

    @property
    def body_mass_kg(self) -> float:
        """Mass of the body without the two fingers."""
        return self.mass_kg - 2.0 * self.finger_mass_kg

    def tcp_transform(self) -> np.ndarray:
        """4x4 transform tool0 -> TCP (a pure translation along tool z)."""
        t = np.eye(4)
        t[2, 3] = self.tcp_offset_m
        return t

    def finger_position_m(self, opening_m: float) -> float:
        """Joint position of each finger for a given opening between the pads (clipped)."""
        return float(np.clip(opening_m / 2.0, 0.0, self.finger_travel_m))
