"""The one safety envelope: every backend checks every motion here before it moves.

A refused motion raises `SafetyError` naming the limit it broke; nothing has moved by then.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from soma_bt.cell.config import BIN_WALL_M, CellConfig
from soma_bt.footprints import open_pads_xy, polygons_overlap, rectangle_xy, swept_xy


class SafetyError(RuntimeError):
    """A motion was refused by the safety envelope; `limit` names the limit it broke."""

    def __init__(self, limit: str, message: str) -> None:
        self.limit = limit
        super().__init__(f"safety: {limit}: {message}")


@dataclass(frozen=True)
class KeepOut:
    """A region no finger may enter with its tips lower than `top_m` above the table: its
    footprint, a convex polygon (k, 2) in world x, y (m). The bin is one: the TCP box must
    hold it (pieces are placed there, from above), but a pick, push or strike that reached
    into it low would land the fingers on its wall."""

    name: str
    footprint_xy: np.ndarray
    top_m: float


def bin_keep_out(cfg: CellConfig) -> KeepOut:
    """The bin's outer footprint (walls included) up to its walls' height."""
    b = cfg.bin
    half = np.asarray(b.size_m, float) / 2 + BIN_WALL_M
    return KeepOut("bin", rectangle_xy(np.asarray(b.centre_m, float), np.array([1.0, 0.0]),
                                       half[0], half[1]), b.wall_height_m)


@dataclass(frozen=True)
class SafetyEnvelope:
    """Workspace box for the TCP, speed/acceleration caps for moves and for strikes, the TCP
    speed cap of joint moves (slowed to it, not refused: `paths.checked_joint_move`), and the
    regions the fingers keep out of (`keep_out`, measured with the fingers' pads: `pad_m`,
    thickness and width, and the TCP's height above the fingertips)."""

    tcp_min_m: np.ndarray
    tcp_max_m: np.ndarray
    max_speed_mps: float
    max_accel_mps2: float
    max_strike_speed_mps: float
    max_strike_accel_mps2: float
    max_joint_tcp_speed_mps: float = 1.5
    keep_out: tuple[KeepOut, ...] = ()
    pad_m: tuple[float, float] = (0.008, 0.022)
    tcp_above_tip_m: float = 0.015

    @classmethod
    def from_config(cls, cfg: CellConfig) -> SafetyEnvelope:
        """The envelope of a cell file's [safety] section, keeping the fingers out of its bin."""
        s = cfg.safety
        g = cfg.gripper_geometry()
        return cls(np.asarray(s.tcp_min_m, float), np.asarray(s.tcp_max_m, float),
                   s.max_speed_mps, s.max_accel_mps2, s.max_strike_speed_mps,
                   s.max_strike_accel_mps2, s.max_joint_tcp_speed_mps,
                   keep_out=(bin_keep_out(cfg),), pad_m=(g.pad_size_m[0], g.pad_size_m[1]),
                   tcp_above_tip_m=g.tcp_above_tip_m)

    def check_line_clear(self, start_m: np.ndarray, end_m: np.ndarray, what: str) -> None:
        """Refuse closed fingers pointing along a low straight line (a push or a strike, TCP
        positions) whose pads' sweep would enter a keep-out region (`SafetyError`
        "keep_out")."""
        a, b = np.asarray(start_m, float), np.asarray(end_m, float)
        u = b[:2] - a[:2]
        if float(np.linalg.norm(u)) < 1e-9:
            u = np.array([1.0, 0.0])
            half = math.hypot(self.pad_m[0], self.pad_m[1] / 2)   # any yaw: the pads' disc
            pads = rectangle_xy(a[:2], u, half, half)
        else:
            pads = rectangle_xy(a[:2], u, self.pad_m[0], self.pad_m[1] / 2)
        self._check_clear([swept_xy(pads, b[:2] - a[:2])],
                          min(a[2], b[2]) - self.tcp_above_tip_m, what)

    def check_grasp_clear(self, grasp_m: np.ndarray, axis_xy: np.ndarray, opening_m: float,
                          what: str) -> None:
        """Refuse a grasp (TCP position, the fingers' axis, their opening) whose open pads
        would come down into a keep-out region (`SafetyError` "keep_out")."""
        g = np.asarray(grasp_m, float)
        a = np.asarray(axis_xy, float)[:2]
        a = a / max(float(np.linalg.norm(a)), 1e-12)
        pads = open_pads_xy(g[:2], a, opening_m, *self.pad_m)
        self._check_clear(pads, g[2] - self.tcp_above_tip_m, what)

    def _check_clear(self, footprints_xy: list[np.ndarray], tip_z_m: float, what: str) -> None:
        for k in self.keep_out:
            if tip_z_m >= k.top_m:
                continue
            if any(polygons_overlap(f, k.footprint_xy) for f in footprints_xy):
                lo, hi = k.footprint_xy.min(axis=0), k.footprint_xy.max(axis=0)
                raise SafetyError(
                    "keep_out", f"{what}: the fingers would enter the {k.name} (x "
                    f"{lo[0]:.3f}..{hi[0]:.3f} m, y {lo[1]:.3f}..{hi[1]:.3f} m, up to "
                    f"{k.top_m:.3f} m) with their tips {tip_z_m:.3f} m above the table")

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
