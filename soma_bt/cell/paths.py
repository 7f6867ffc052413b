"""Motion geometry every backend shares: the waypoints of a strike, a push, a pick and a place,
each checked against the safety envelope before a backend executes it.

One place for these numbers keeps the simulated cell, the real cell, dry-run and the planners'
virtual world moving the TCP along the same lines.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from soma_bt.cell.config import CellConfig
from soma_bt.cell.safety import SafetyEnvelope

# Transits (and the lifts of pushes, picks and places) on every backend run at, and are
# envelope-checked at, these; the real cell's moveL / moveJ and the simulated arm alike.
TRANSIT_SPEED_MPS = 0.5
TRANSIT_ACCEL_MPS2 = 2.0
TRANSIT_Z_M = 0.15               # TCP height above the table the gripper travels at
JOINT_SPEED_RAD_S = 1.5          # joint-space moves (home, scan pose)
JOINT_ACCEL_RAD_S2 = 2.0
PUSH_ACCEL_MPS2 = 1.0
PUSH_HEIGHT_M = 0.003            # fingertips above the table while pushing
MAX_PUSH_LENGTH_M = 0.15         # the farthest a push drives a piece
PUSH_LIFT_M = 0.08               # the TCP comes down to a push start and leaves from its end
APPROACH_M = 0.10                # height above a grasp / release point the TCP comes from
STRIKE_FOLLOW_THROUGH_M = 0.02   # full speed kept this far past the contact point
STRIKE_RETRACT_M = 0.06          # lift after a strike has stopped
PLACE_HEIGHT_M = 0.06            # release height above the bin floor


@dataclass(frozen=True)
class StrikePath:
    """A strike's straight line: accelerate over `approach_m` to `speed_mps`, cross the contact
    point at full speed, keep it for STRIKE_FOLLOW_THROUGH_M, stop within `stop_m` of the
    contact point, retract upwards by `retract_m`."""

    contact_m: np.ndarray
    direction: np.ndarray          # (3,) horizontal unit vector
    speed_mps: float
    accel_mps2: float
    approach_m: float
    stop_m: float

    @property
    def retract_m(self) -> float:
        """How far the TCP lifts once the strike has stopped."""
        return STRIKE_RETRACT_M

    @property
    def waypoints(self) -> list[np.ndarray]:
        """[start, contact, stop, retracted] TCP positions."""
        c, d = self.contact_m, self.direction
        end = c + d * self.stop_m
        return [c - d * self.approach_m, c, end, end + np.array([0.0, 0.0, self.retract_m])]


def strike_path(contact_m: np.ndarray, direction: np.ndarray, speed_mps: float,
                accel_mps2: float) -> StrikePath:
    """The strike line through the contact point along the horizontal part of `direction`."""
    d = np.asarray(direction, float)
    d = np.array([d[0], d[1], 0.0]) / max(float(np.linalg.norm(d[:2])), 1e-12)
    d_acc = speed_mps**2 / (2.0 * accel_mps2)
    return StrikePath(np.asarray(contact_m, float), d, float(speed_mps), float(accel_mps2),
                      approach_m=1.3 * d_acc + 0.03, stop_m=STRIKE_FOLLOW_THROUGH_M + d_acc)


def checked_strike(envelope: SafetyEnvelope, contact_m: np.ndarray, direction: np.ndarray,
                   speed_mps: float) -> StrikePath:
    """The strike at the envelope's strike acceleration cap; raises SafetyError when any of it
    is out of the envelope."""
    path = strike_path(contact_m, direction, speed_mps, envelope.max_strike_accel_mps2)
    envelope.check_strike(path.waypoints, speed_mps, path.accel_mps2)
    return path


def checked_push(envelope: SafetyEnvelope, start_m: np.ndarray, end_m: np.ndarray,
                 speed_mps: float) -> list[np.ndarray]:
    """[above start, start, end, above end] of a push; raises SafetyError when refused."""
    start, end = np.asarray(start_m, float), np.asarray(end_m, float)
    lift = np.array([0.0, 0.0, PUSH_LIFT_M])
    points = [start + lift, start, end, end + lift]
    envelope.check_move(points, speed_mps, PUSH_ACCEL_MPS2, "push")
    return points


def checked_pick(envelope: SafetyEnvelope, grasp_m: np.ndarray) -> list[np.ndarray]:
    """[above, grasp] of a pick; raises SafetyError when refused."""
    grasp = np.asarray(grasp_m, float)
    points = [grasp + np.array([0.0, 0.0, APPROACH_M]), grasp]
    envelope.check_move(points, TRANSIT_SPEED_MPS, TRANSIT_ACCEL_MPS2, "pick")
    return points


def place_target(cfg: CellConfig) -> np.ndarray:
    """Where a held piece is released: over the bin's centre, PLACE_HEIGHT_M above the table."""
    b = cfg.bin
    return np.array([b.centre_m[0], b.centre_m[1], PLACE_HEIGHT_M])


def checked_place(envelope: SafetyEnvelope, cfg: CellConfig) -> list[np.ndarray]:
    """[above, release point] of a place; raises SafetyError when refused."""
    target = place_target(cfg)
    points = [target + np.array([0.0, 0.0, APPROACH_M]), target]
    envelope.check_move(points, TRANSIT_SPEED_MPS, TRANSIT_ACCEL_MPS2, "place")
    return points
