"""The dry-run backend: plans and logs, moves nothing.

The formation is built once in a `SimWorld` (nominal parameters) and left to settle; nothing in
it ever moves again. Captures render that world from the camera at the (virtual) TCP pose.
Every motion is checked by the safety envelope exactly as the other backends check it, then
succeeds at its first poll with an estimated duration, and is written to the log (`log`, and
the `soma_bt.dryrun` logger). The estimate follows the moves the simulated and the real cell
make: the same transit route (`paths.transit_route`), a trapezoidal profile per leg in which
the tool's rotation can set the pace (`paths.linear_profile`), joint moves to the scan pose
timed on the UR5's joints. Strikes, pushes, picks and places follow the legs every backend
makes (`paths.strike_legs`, `push_legs`, `pick_legs`, `place_legs`); a finger move that
changes the opening takes GRIPPER_TIME_S, during the transit where the route lets the fingers
move while the arm does.

So that a dry run ends instead of planning the same motions until --max-ticks: a placed piece
leaves the rendered table (as if carried to the bin), and a push that repeats the previous
one with no pick in between — what the planner asks for when nothing moved — is refused
with a CellFault that says so (the tree fails, the summary and recording are written).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from soma_bt.cell.base import CellFault, MotionStatus, check_idle
from soma_bt.cell.config import CellConfig, rpy_matrix
from soma_bt.cell.frame import Frame
from soma_bt.cell.paths import (
    PUSH_HEIGHT_M,
    Leg,
    Trapezoid,
    follow_ik,
    into_the_table,
    linear_profile,
    pick_route,
    place_route,
    push_route,
    scan_joints,
    scan_route,
    strike_kinematics_problem,
    strike_route,
)
from soma_bt.cell.safety import SafetyEnvelope
from soma_bt.cell.sim import camera as sim_camera
from soma_bt.cell.sim.world import SimWorld
from soma_bt.physics.params import PhysicalParams, nominal_params
from soma_bt.soma.formation import Formation
from soma_bt.transforms import pose_of

LOGGER = logging.getLogger("soma_bt.dryrun")

GRIPPER_TIME_S = 0.4      # opening or closing the fingers (a real 2F-85 takes about this)


@dataclass
class MoveTime:
    """A motion's estimated duration, built leg by leg from the TCP pose (4x4, world) and the
    finger opening (m) where it starts; `pose` and `opening_m` are where the legs so far end."""

    pose: np.ndarray
    opening_m: float = 0.0
    duration_s: float = 0.0
    legs: list[np.ndarray] = field(default_factory=list)   # where each linear leg ends
    fingers_busy_s: float = 0.0        # how long the fingers still move

    def follow(self, legs: list[Leg]) -> MoveTime:
        """A shared route (`paths.Leg`): each arm leg a straight rest-to-rest move; a finger
        move that changes the opening GRIPPER_TIME_S, waited for at once or at the route's
        next wait for the fingers, and running meanwhile while the arm moves."""
        for leg in legs:
            if leg.pose is not None:
                profile = linear_profile(self.pose, leg.pose, leg.speed_mps, leg.accel_mps2,
                                         leg.angular_speed_rad_s, leg.angular_accel_rad_s2)
                self.wait(0.0 if profile is None else profile.duration)
                self.pose = np.array(leg.pose, float)
                self.legs.append(self.pose)
            elif leg.fingers:
                if leg.opening_m != self.opening_m:
                    self.fingers_busy_s += GRIPPER_TIME_S
                    self.opening_m = float(leg.opening_m)
                if leg.wait:
                    self.wait(self.fingers_busy_s)
            else:
                self.wait(self.fingers_busy_s)
        return self

    def wait(self, time_s: float) -> MoveTime:
        """Time passes (the arm moves or holds still); the fingers move meanwhile."""
        self.duration_s += time_s
        self.fingers_busy_s = max(0.0, self.fingers_busy_s - time_s)
        return self


@dataclass
class DryRunMotion:
    """A motion that is already done: SUCCEEDED at the first poll (unless cancelled first)."""

    cell: DryRunCell
    kind: str
    description: str
    duration_s: float
    end_pose: np.ndarray               # 4x4 world TCP pose the motion ends at
    piece: str | None = None
    end_q: np.ndarray | None = None    # the arm's joints where it ends
    end_opening_m: float | None = None  # the fingers' opening where it ends
    legs: list[np.ndarray] = field(default_factory=list)  # 4x4 poses its linear legs end at
    error: str | None = None
    result: dict = field(default_factory=dict)
    status: MotionStatus = MotionStatus.RUNNING
    step: str | None = None            # done at its first poll: no step is ever running
    refused: bool = False              # its first poll refused it (`error` set at creation)

    def poll(self) -> MotionStatus:
        """Finish: the robot time advances by the estimated duration; a refused motion (its
        `error` set: the arm could not make it) FAILS and nothing happens."""
        if self.status is MotionStatus.RUNNING and self.error is not None:
            self.status, self.refused = MotionStatus.FAILED, True
            self.cell._not_done(self, f"refused: {self.error}")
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
            self.cell._not_done(self, f"cancelled: {self.description}")


class DryRunCell:
    """The dry-run `Cell` (see the module docstring)."""

    backend = "dry-run"

    def __init__(self, config: CellConfig, formation: Formation | None = None,
                 params: PhysicalParams | None = None, settle_time_s: float = 1.0) -> None:
        self.config = config
        self.envelope = SafetyEnvelope.from_config(config)
        self.world = SimWorld(config, params or nominal_params(config))
        if formation is not None:
            self.world.place_formation(formation)
        self.world.settle(settle_time_s)
        self.log: list[str] = []
        # Hears every logged motion, refusal and stop: (text, TCP positions passed).
        self.notify: Callable[[str, list[np.ndarray]], None] | None = None
        self._robot_time_s = 0.0
        self._base_inv = np.linalg.inv(config.robot_base_pose())
        self._geometry = config.gripper_geometry()
        self._tcp_offset = self._geometry.tcp_transform()
        scan = config.scan_tcp_pose()
        q_scan = scan_joints(config)
        if q_scan is None:
            raise CellFault(f"{config.source}: scan pose {config.scan.tcp_position_m} is out "
                            "of reach")
        self._scan_q = self._q = q_scan
        self._pose = scan
        self._held: str | None = None
        self._running: DryRunMotion | None = None  # the last motion handed out
        self._opening_m = 0.0          # the fingers start closed, as the simulated arm's
        self._last_push: tuple[np.ndarray, np.ndarray] | None = None
        self._tcp_to_camera = config.tcp_to_camera()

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
        tcp = pose_of(self._pose[:3, 3], rpy_matrix(self.config.scan.tcp_rpy_deg))
        frame, _ = sim_camera.render(self.world.client, tcp @ self._tcp_to_camera,
                                     self.config.camera, self._robot_time_s)
        self._note("capture", tell=False)
        return frame

    def tcp_position(self) -> np.ndarray:
        """Where the TCP would be."""
        return self._pose[:3, 3].copy()

    def move_to_scan(self) -> DryRunMotion:
        """Would move to the scan pose (a joint move)."""
        return self._joint_move_to_scan("scan", "move to the scan pose")

    def move_home(self) -> DryRunMotion:
        """Would move home (the scan pose, a joint move)."""
        return self._joint_move_to_scan("home", "move home")

    def strike(self, contact_point_m: np.ndarray, direction: np.ndarray,
               speed_mps: float) -> DryRunMotion:
        """Would strike through the contact point (checked against the strike caps)."""
        check_idle(self._running, "strike")
        path, rot, legs = strike_route(self.envelope, self._pose, contact_point_m, direction,
                                       speed_mps, self._geometry.stroke_m)
        contact, d = path.contact_m, path.direction
        low = into_the_table("strike", float(contact[2]), self._geometry) or \
            strike_kinematics_problem(path, rot, self._base_inv, self._tcp_offset, self._q)
        t = self._moves().follow(legs)
        return self._motion("strike", f"strike {np.round(contact, 3).tolist()} towards "
                                      f"{np.round(d[:2], 2).tolist()} at {speed_mps:.2f} m/s", t,
                            refused=low)

    def push(self, start_m: np.ndarray, end_m: np.ndarray, speed_mps: float,
             tip_height_m: float = PUSH_HEIGHT_M) -> DryRunMotion:
        """Would push along start -> end (a push repeating the previous one, with no pick in
        between, raises CellFault: nothing moved, so the plan cannot progress)."""
        check_idle(self._running, "push")
        start, end, legs = push_route(self.envelope, self._pose, start_m, end_m, speed_mps,
                                      self._geometry, tip_height_m)
        last = self._last_push
        if last is not None and (np.linalg.norm(start - last[0]) < 1e-3
                                 and np.linalg.norm(end - last[1]) < 1e-3):
            self._note("dry run ends: the next push repeats the last one", tell=False)
            raise CellFault("dry run: the planned push repeats the previous one (nothing moves "
                            "in a dry run, so the plan cannot progress); every distinct motion "
                            "has been planned and logged")
        self._last_push = (start.copy(), end.copy())
        t = self._moves().follow(legs)
        return self._motion("push", f"push {np.round(start, 3).tolist()} -> "
                                    f"{np.round(end, 3).tolist()} at {speed_mps:.2f} m/s", t)

    def pick(self, piece: str, grasp_m: np.ndarray, yaw_rad: float,
             opening_m: float) -> DryRunMotion:
        """Would grasp the piece (it stays where it is: nothing moves)."""
        check_idle(self._running, "pick")
        if self._held is not None:
            raise CellFault(f"pick {piece}: already holding {self._held}")
        grasp, legs = pick_route(self.envelope, self._pose, piece, grasp_m, yaw_rad, opening_m,
                                 self._geometry)
        low = into_the_table("pick", float(grasp[2]), self._geometry)
        t = self._moves().follow(legs)
        self._held = piece
        return self._motion("pick", f"pick {piece} at {np.round(grasp, 3).tolist()}, yaw "
                                    f"{math.degrees(yaw_rad):.0f} deg, opening "
                                    f"{opening_m * 1000:.0f} mm", t, piece, refused=low)

    def place(self) -> DryRunMotion:
        """Would carry the held piece to the bin and release it."""
        check_idle(self._running, "place")
        if self._held is None:
            raise CellFault("place: the gripper holds nothing")
        _, legs = place_route(self.envelope, self._pose, self._held, self.config,
                              self._geometry)
        t = self._moves().follow(legs)
        piece, self._held = self._held, None
        self._last_push = None
        if piece in self.world.pieces:        # off the rendered table, as if in the bin
            self.world.remove_piece(piece)
        return self._motion("place", f"place {piece} in the bin", t, piece)

    def stop(self) -> None:
        """Nothing moves; noted in the log."""
        self._note("stop")

    def close(self) -> None:
        """Release the world."""
        self.world.close()

    # --- internals --------------------------------------------------------------------------
    def _moves(self) -> MoveTime:
        """A motion's legs, from where the arm and the fingers are."""
        return MoveTime(self._pose, self._opening_m)

    def _joint_move_to_scan(self, kind: str, what: str) -> DryRunMotion:
        check_idle(self._running, kind)
        scan = self.config.scan_tcp_pose()
        self.envelope.check_points([scan[:3, 3]], kind)
        legs = scan_route(self.envelope, self._q, self._scan_q, self.config.robot_base_pose(),
                          self._tcp_offset, kind)
        t = MoveTime(scan, self._opening_m)
        q = self._q
        for leg in legs:
            t.wait(Trapezoid(float(np.max(np.abs(leg.q - q))), leg.speed_rad_s,
                             leg.accel_rad_s2).duration)
            q = leg.q
        return self._motion(kind, what, t, end_q=self._scan_q)

    def _motion(self, kind: str, description: str, t: MoveTime, piece: str | None = None,
                end_q: np.ndarray | None = None, refused: str | None = None) -> DryRunMotion:
        """The motion of these legs; refused (FAILED at its first poll, as the simulated and
        the real cell refuse it) when `refused` says why or a leg ends where the arm cannot
        reach, following the joints leg by leg from where they are."""
        q, out_of_reach = (self._q, None) if refused is not None else follow_ik(
            t.legs, self._base_inv, self._tcp_offset, self._q)
        if out_of_reach is not None:
            pose = t.legs[out_of_reach]
            refused = f"{kind}: pose {np.round(pose[:3, 3], 4).tolist()} is unreachable"
        self._running = DryRunMotion(self, kind, description, float(t.duration_s), t.pose,
                                     piece, end_q if end_q is not None else q, t.opening_m,
                                     t.legs, error=refused)
        return self._running

    def _finished(self, motion: DryRunMotion) -> None:
        self._robot_time_s += motion.duration_s
        self._pose = motion.end_pose.copy()
        if motion.end_q is not None:
            self._q = motion.end_q.copy()
        if motion.end_opening_m is not None:
            self._opening_m = motion.end_opening_m
        self._note(f"would {motion.description} ({motion.duration_s:.2f} s)",
                   [leg[:3, 3] for leg in motion.legs] or [self._pose[:3, 3]])

    def _not_done(self, motion: DryRunMotion, text: str) -> None:
        """A motion refused or cancelled before it ran: nothing happened (a pick holds
        nothing)."""
        if motion.kind == "pick" and self._held == motion.piece:
            self._held = None
        self._note(text)

    def _note(self, text: str, route_m: list[np.ndarray] | None = None,
              tell: bool = True) -> None:
        """Log a line (with the robot time so far); `notify` hears it too unless `tell` is
        False, with the TCP positions the motion went through when it is a motion."""
        line = f"[{self._robot_time_s:8.2f} s] {text}"
        self.log.append(line)
        LOGGER.info(line)
        if tell and self.notify is not None:
            self.notify(text, list(route_m or []))
