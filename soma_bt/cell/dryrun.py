"""The dry-run backend: plans and logs, moves nothing.

The formation is built once in a `SimWorld` (nominal parameters) and left to settle; nothing in
it ever moves again. Captures render that world from the camera at the (virtual) TCP pose.
Every motion is checked by the safety envelope exactly as the other backends check it, then
succeeds at its first poll with an estimated duration (trapezoidal speed profile along its
waypoints), and is written to the log (`log`, and the `soma_bt.dryrun` logger).

So that a dry run ends instead of planning the same motions until --max-ticks: a placed piece
leaves the rendered table (as if carried to the bin), and a push that repeats the previous
one with no pick in between — what the planner asks for when nothing moved — is refused
with a CellFault that says so (the tree fails, the summary and recording are written).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from soma_bt.cell.base import CellFault, MotionStatus
from soma_bt.cell.config import CellConfig, pose_matrix
from soma_bt.cell.frame import Frame
from soma_bt.cell.paths import (
    PUSH_ACCEL_MPS2,
    TRANSIT_ACCEL_MPS2,
    TRANSIT_SPEED_MPS,
    checked_pick,
    checked_place,
    checked_push,
    checked_strike,
)
from soma_bt.cell.safety import SafetyEnvelope
from soma_bt.cell.sim import camera as sim_camera
from soma_bt.cell.sim.world import SimWorld
from soma_bt.physics.params import PhysicalParams, nominal_params
from soma_bt.soma.formation import Formation, piece_poses_world

LOGGER = logging.getLogger("soma_bt.dryrun")

GRIPPER_TIME_S = 0.4      # closing or opening the fingers


def profile_time_s(distance_m: float, speed_mps: float, accel_mps2: float) -> float:
    """Duration of a rest-to-rest trapezoidal (or triangular) move."""
    if distance_m <= 0.0:
        return 0.0
    if distance_m >= speed_mps**2 / accel_mps2:
        return distance_m / speed_mps + speed_mps / accel_mps2
    return 2.0 * math.sqrt(distance_m / accel_mps2)


def path_time_s(points: list[np.ndarray], speed_mps: float, accel_mps2: float) -> float:
    """Duration of a move through the points, stopping at each."""
    return sum(profile_time_s(float(np.linalg.norm(b - a)), speed_mps, accel_mps2)
               for a, b in zip(points[:-1], points[1:], strict=True))


@dataclass
class DryRunMotion:
    """A motion that is already done: SUCCEEDED at the first poll (unless cancelled first)."""

    cell: DryRunCell
    kind: str
    description: str
    duration_s: float
    end_tcp_m: np.ndarray
    piece: str | None = None
    error: str | None = None
    result: dict = field(default_factory=dict)
    status: MotionStatus = MotionStatus.RUNNING

    def poll(self) -> MotionStatus:
        """Finish: the robot time advances by the estimated duration."""
        if self.status is MotionStatus.RUNNING:
            self.status = MotionStatus.SUCCEEDED
            self.result = {"duration_s": self.duration_s}
            self.cell._finished(self)
        return self.status

    def cancel(self) -> None:
        """Cancel before it ran: FAILED, nothing happened."""
        if self.status is MotionStatus.RUNNING:
            self.status = MotionStatus.FAILED
            self.error = "cancelled"
            self.cell._note(f"cancelled: {self.description}")


class DryRunCell:
    """The dry-run `Cell` (see the module docstring)."""

    backend = "dry-run"

    def __init__(self, config: CellConfig, formation: Formation | None = None,
                 params: PhysicalParams | None = None, settle_time_s: float = 1.0) -> None:
        self.config = config
        self.envelope = SafetyEnvelope.from_config(config)
        self.world = SimWorld(config, params or nominal_params(config))
        if formation is not None:
            self._place(formation)
        self.world.settle(settle_time_s)
        self.log: list[str] = []
        self._robot_time_s = 0.0
        self._tcp = np.asarray(config.scan.tcp_position_m, float)
        self._held: str | None = None
        self._last_push: tuple[np.ndarray, np.ndarray] | None = None
        g = config.gripper_geometry()
        flange_to_tcp = np.eye(4)
        flange_to_tcp[2, 3] = g.tcp_offset_m
        self._tcp_to_camera = np.linalg.inv(flange_to_tcp) @ config.camera_in_flange()

    def _place(self, f: Formation) -> None:
        cfg = self.config
        size = f.cube_size_m or cfg.task.cube_size_m
        centre = f.centre_xy_m or tuple(cfg.workspace_centre_m())
        for letter, (pos, quat) in piece_poses_world(f, size, centre,
                                                     math.radians(f.yaw_deg)).items():
            self.world.add_piece(letter, pos, quat, pitch_m=size + f.gap_m)

    # --- Cell interface ---------------------------------------------------------------------
    @property
    def robot_time_s(self) -> float:
        """Estimated seconds the robot would have spent moving."""
        return self._robot_time_s

    @property
    def sim_time_s(self) -> float:
        """The dry run's clock: the estimated robot time."""
        return self._robot_time_s

    def capture(self) -> Frame:
        """Render the (never moving) world from the camera at the current virtual TCP pose."""
        tcp = pose_matrix(self._tcp, self.config.scan.tcp_rpy_deg)
        frame, _ = sim_camera.render(self.world.client, tcp @ self._tcp_to_camera,
                                     self.config.camera, self._robot_time_s)
        self._note("capture")
        return frame

    def tcp_position(self) -> np.ndarray:
        """Where the TCP would be."""
        return self._tcp.copy()

    def move_to_scan(self) -> DryRunMotion:
        """Would move to the scan pose."""
        return self._transit(np.asarray(self.config.scan.tcp_position_m, float), "scan",
                             "move to the scan pose")

    def move_home(self) -> DryRunMotion:
        """Would move home (the scan pose)."""
        return self._transit(np.asarray(self.config.scan.tcp_position_m, float), "home",
                             "move home")

    def strike(self, contact_point_m: np.ndarray, direction: np.ndarray,
               speed_mps: float) -> DryRunMotion:
        """Would strike through the contact point (checked against the strike caps)."""
        path = checked_strike(self.envelope, contact_point_m, direction, speed_mps)
        contact, d, points = path.contact_m, path.direction, path.waypoints
        duration = (path_time_s([self._tcp, points[0]], TRANSIT_SPEED_MPS, TRANSIT_ACCEL_MPS2)
                    + path_time_s(points[:3], speed_mps, path.accel_mps2)
                    + path_time_s(points[2:], TRANSIT_SPEED_MPS, TRANSIT_ACCEL_MPS2))
        return self._motion("strike", f"strike {np.round(contact, 3).tolist()} towards "
                                      f"{np.round(d[:2], 2).tolist()} at {speed_mps:.2f} m/s",
                            duration, points[-1])

    def push(self, start_m: np.ndarray, end_m: np.ndarray, speed_mps: float) -> DryRunMotion:
        """Would push along start -> end (a push repeating the previous one, with no pick in
        between, raises CellFault: nothing moved, so the plan cannot progress)."""
        points = checked_push(self.envelope, start_m, end_m, speed_mps)
        start, end = points[1], points[2]
        last = self._last_push
        if last is not None and (np.linalg.norm(start - last[0]) < 1e-3
                                 and np.linalg.norm(end - last[1]) < 1e-3):
            self._note("dry run ends: the next push repeats the last one")
            raise CellFault("dry run: the planned push repeats the previous one (nothing moves "
                            "in a dry run, so the plan cannot progress); every distinct motion "
                            "has been planned and logged")
        self._last_push = (start.copy(), end.copy())
        duration = (path_time_s([self._tcp, *points[:2]], TRANSIT_SPEED_MPS, TRANSIT_ACCEL_MPS2)
                    + path_time_s(points[1:3], speed_mps, PUSH_ACCEL_MPS2)
                    + path_time_s(points[2:], TRANSIT_SPEED_MPS, TRANSIT_ACCEL_MPS2))
        return self._motion("push", f"push {np.round(start, 3).tolist()} -> "
                                    f"{np.round(end, 3).tolist()} at {speed_mps:.2f} m/s",
                            duration, points[-1])

    def pick(self, piece: str, grasp_m: np.ndarray, yaw_rad: float,
             opening_m: float) -> DryRunMotion:
        """Would grasp the piece (it stays where it is: nothing moves)."""
        if self._held is not None:
            raise CellFault(f"pick {piece}: already holding {self._held}")
        above, grasp = checked_pick(self.envelope, grasp_m)
        duration = path_time_s([self._tcp, above, grasp, above], TRANSIT_SPEED_MPS,
                               TRANSIT_ACCEL_MPS2) + GRIPPER_TIME_S
        self._held = piece
        return self._motion("pick", f"pick {piece} at {np.round(grasp, 3).tolist()}, yaw "
                                    f"{math.degrees(yaw_rad):.0f} deg, opening "
                                    f"{opening_m * 1000:.0f} mm", duration, above, piece)

    def place(self) -> DryRunMotion:
        """Would carry the held piece to the bin and release it."""
        if self._held is None:
            raise CellFault("place: the gripper holds nothing")
        above, target = checked_place(self.envelope, self.config)
        duration = path_time_s([self._tcp, above, target, above], TRANSIT_SPEED_MPS,
                               TRANSIT_ACCEL_MPS2) + GRIPPER_TIME_S
        piece, self._held = self._held, None
        self._last_push = None
        if piece in self.world.pieces:        # off the rendered table, as if in the bin
            self.world.remove_piece(piece)
        return self._motion("place", f"place {piece} in the bin", duration, above, piece)

    def stop(self) -> None:
        """Nothing moves; noted in the log."""
        self._note("stop")

    def close(self) -> None:
        """Release the world."""
        self.world.close()

    # --- internals --------------------------------------------------------------------------
    def _transit(self, target: np.ndarray, kind: str, what: str) -> DryRunMotion:
        self.envelope.check_points([target], kind)
        duration = path_time_s([self._tcp, target], TRANSIT_SPEED_MPS, TRANSIT_ACCEL_MPS2)
        return self._motion(kind, what, duration, target)

    def _motion(self, kind: str, description: str, duration_s: float, end_tcp: np.ndarray,
                piece: str | None = None) -> DryRunMotion:
        return DryRunMotion(self, kind, description, float(duration_s),
                            np.asarray(end_tcp, float), piece)

    def _finished(self, motion: DryRunMotion) -> None:
        self._robot_time_s += motion.duration_s
        self._tcp = motion.end_tcp_m.copy()
        self._note(f"would {motion.description} ({motion.duration_s:.2f} s)")

    def _note(self, text: str) -> None:
        line = f"[{self._robot_time_s:8.2f} s] {text}"
        self.log.append(line)
        LOGGER.info(line)
