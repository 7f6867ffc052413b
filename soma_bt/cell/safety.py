"""The one safety envelope: every backend checks every motion here before it moves.

A refused motion raises `SafetyError` naming the limit it broke; nothing has moved by then.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from soma_bt.cell.config import CellConfig


class SafetyError(RuntimeError):
    """A motion was refused by the safety envelope; `limit` names the limit it broke."""

    def __init__(self, limit: str, message: str) -> None:
        self.limit = limit
        super().__init__(f"safety: {limit}: {message}")


@dataclass(frozen=True)
class SafetyEnvelope:
    """Workspace box for the TCP, speed/acceleration caps for moves and for strikes, and the
    TCP speed cap of joint moves (slowed to it, not refused: `paths.checked_joint_move`)."""

    tcp_min_m: np.ndarray
    tcp_max_m: np.ndarray
    max_speed_mps: float
    max_accel_mps2: float
    max_strike_speed_mps: float
    max_strike_accel_mps2: float
    max_joint_tcp_speed_mps: float = 1.5

    @classmethod
    def from_config(cls, cfg: CellConfig) -> SafetyEnvelope:
        """The envelope of a cell file's [safety] section."""
        s = cfg.safety
        return cls(np.asarray(s.tcp_min_m, float), np.asarray(s.tcp_max_m, float),
                   s.max_speed_mps, s.max_accel_mps2, s.max_strike_speed_mps,
                   s.max_strike_accel_mps2, s.max_joint_tcp_speed_mps)

    def check_points(self, points_m: Iterable[np.ndarray], what: str) -> None:
        """Refuse when any TCP waypoint lies outside the box (the box is convex, so the
        straight segments between accepted waypoints stay inside it too)."""
        for p in points_m:
            p = np.asarray(p, float)
            if p.shape != (3,) or not np.all(np.isfinite(p)):
                raise SafetyError("tcp_box", f"{what}: waypoint {p!r} is not a finite 3-D point")
            below, above = p < self.tcp_min_m - 1e-9, p > self.tcp_max_m + 1e-9
            if below.any() or above.any():
                axis = "xyz"[int(np.argmax(below | above))]
                raise SafetyError(
                    "tcp_box", f"{what}: TCP waypoint {np.round(p, 4).tolist()} leaves the "
                    f"box on {axis} (min {self.tcp_min_m.tolist()}, max {self.tcp_max_m.tolist()})")

    def check_move(self, waypoints_m: Iterable[np.ndarray], speed_mps: float,
                   accel_mps2: float, what: str = "move") -> None:
        """Check an ordinary move (or push / pick / place) against box, speed and accel caps."""
        self._check_rate(speed_mps, self.max_speed_mps, "max_speed_mps", what, "speed", "m/s")
        self._check_rate(accel_mps2, self.max_accel_mps2, "max_accel_mps2", what,
                         "acceleration", "m/s^2")
        self.check_points(waypoints_m, what)

    def check_strike(self, waypoints_m: Iterable[np.ndarray], speed_mps: float,
                     accel_mps2: float) -> None:
        """Check a scatter strike against the box and the separate strike caps."""
        self._check_rate(speed_mps, self.max_strike_speed_mps, "max_strike_speed_mps", "strike",
                         "speed", "m/s")
        self._check_rate(accel_mps2, self.max_strike_accel_mps2, "max_strike_accel_mps2",
                         "strike", "acceleration", "m/s^2")
        self.check_points(waypoints_m, "strike")

    @staticmethod
    def _check_rate(value: float, cap: float, limit: str, what: str, name: str,
                    unit: str) -> None:
        if not np.isfinite(value) or value <= 0.0:
            raise SafetyError(limit, f"{what}: {name} {value} {unit} must be finite and positive")
        if value > cap + 1e-12:
            raise SafetyError(limit, f"{what}: {name} {value:.3f} {unit} exceeds the cap "
                                     f"{cap:.3f} {unit}")
