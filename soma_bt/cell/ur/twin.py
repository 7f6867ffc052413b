"""A digital twin of the real cell for tests against the fake controller: a pybullet world
(nominal physics) with the formation and a simulated UR5 whose joints follow the joint angles
the controller reports, so that strikes, pushes and grasps move the pieces by contact.

`UrCell(cfg, camera=twin, gripper=twin.gripper, state_listeners=[twin.observe])`: every
state the cell reads advances the twin's physics to the controller's clock (the motors track
the reported joints, interpolated, with their torque limits), the camera renders the twin,
the gripper is the twin's (it closes until both pads touch one piece, then holds it by a
fixed constraint, as the simulated cell does; a piece released over the bin leaves the cell).

The twin sees the arm only at the cell's polls, and its physics runs inside them, so it is
faithful only while it keeps up: 240 steps per controller second at `time_scale` s is 240 s
steps per wall second, against pybullet's 1,300-4,300 on this machine. Faster than that, the
polls grow apart, a strike is interpolated from two or three samples and lands elsewhere.
`max_motion_span_s` is the longest controller-time gap between two polls while the arm moved.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p

from soma_bt.cell.config import CellConfig
from soma_bt.cell.frame import Frame
from soma_bt.cell.sim import camera as sim_camera
from soma_bt.cell.sim.robot import SimRobot
from soma_bt.cell.sim.world import SimWorld
from soma_bt.cell.ur.connection import RobotSnapshot
from soma_bt.cell.ur.gripper import GripperReading
from soma_bt.physics.params import nominal_params
from soma_bt.robot.ur5 import UR5Params
from soma_bt.soma.formation import Formation

MAX_CATCH_UP_S = 0.5       # physics run per observation at most (the arm is still otherwise)
MIN_GRIP_TIME_S = 0.1      # a gripper move lasts at least this long


def hermite(q0: np.ndarray, qd0: np.ndarray, q1: np.ndarray, qd1: np.ndarray, u: float,
            span_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Cubic Hermite interpolation (position, velocity) at u in [0, 1] over span_s seconds."""
    u2, u3 = u * u, u * u * u
    pos = ((2 * u3 - 3 * u2 + 1) * q0 + (u3 - 2 * u2 + u) * span_s * qd0
           + (-2 * u3 + 3 * u2) * q1 + (u3 - u2) * span_s * qd1)
    vel = ((6 * u2 - 6 * u) * q0 + (3 * u2 - 4 * u + 1) * span_s * qd0
           + (-6 * u2 + 6 * u) * q1 + (3 * u2 - 2 * u) * span_s * qd1) / span_s
    return pos, vel


class TwinGripper:
    """The twin's two-finger gripper behind the `Gripper` interface."""

    name = "twin"

    def __init__(self, twin: DigitalTwin) -> None:
        self.twin = twin
        self.commanded_at = -math.inf
        self.closing = False

    def activate(self, timeout_s: float) -> None:
        """Nothing to activate."""
        self.commanded_at = self.twin.world.sim_time_s - MIN_GRIP_TIME_S

    def command(self, opening_m: float, speed_mps: float | None = None) -> None:
        """Open (releasing a held piece) or close on whatever lies between the pads, each
        finger at `speed_mps` (default: the finger speed)."""
        robot = self.twin.robot
        self.closing = opening_m < robot.gripper_opening() - 1e-4
        if not self.closing and robot.held_piece is not None:
            self.twin.release()
        robot.command_gripper(opening_m, self.twin.config.gripper.grip_force_n, speed_mps)
        self.commanded_at = self.twin.world.sim_time_s

    def step(self) -> None:
        """After a physics step: hold a piece both pads touch while closing."""
        robot = self.twin.robot
        if not self.closing or robot.held_piece is not None:
            return
        left, right = (self.twin.touching(link) for link in robot.finger_link_ids)
        common = left & right
        if common:
            letter = sorted(common)[0]
            robot.hold_fingers(self.twin.config.gripper.grip_force_n)
            robot.attach(self.twin.world.piece_ids[letter], letter)
            self.closing = False

    def reading(self) -> GripperReading:
        """Moving while the fingers move (and for MIN_GRIP_TIME_S after a command)."""
        robot = self.twin.robot
        recent = self.twin.world.sim_time_s - self.commanded_at < MIN_GRIP_TIME_S
        moving = recent or float(np.max(np.abs(robot.finger_velocities()))) > 2e-3
        return GripperReading(moving, robot.gripper_opening(), robot.held_piece is not None)

    def close(self) -> None:
        """Nothing to release (the twin owns the world)."""
        self.closing = False


class DigitalTwin:
    """See the module docstring. Also the cell's camera (`capture`)."""

    def __init__(self, config: CellConfig, formation: Formation | None = None) -> None:
        self.config = config
        self.world = SimWorld(config, nominal_params(config))
        self.robot = SimRobot(self.world.client, np.asarray(config.robot.base_position_m),
                              math.radians(config.robot.base_yaw_deg), UR5Params(),
                              config.gripper_geometry(), config.camera_in_flange())
        self.world.apply_gripper_contact(self.robot.body_id, self.robot.link_ids)
        if formation is not None:
            self.world.place_formation(formation)
        self.world.settle(1.0)
        self.gripper = TwinGripper(self)
        self.placed: list[str] = []
        self._clock: float | None = None       # controller time of the last observation
        self._q: np.ndarray | None = None
        self._qd = np.zeros(6)
        self._last_snap_s: float | None = None
        self.max_motion_span_s = 0.0

    # --- following the controller ---------------------------------------------------------
    def observe(self, snap: RobotSnapshot) -> None:
        """Advance physics to the controller's time, the arm tracking the reported joints."""
        q, qd = np.asarray(snap.q, float), np.asarray(snap.qd, float)
        if self._last_snap_s is not None and self._q is not None \
                and float(np.max(np.abs(q - self._q))) > 1e-6:
            self.max_motion_span_s = max(self.max_motion_span_s,
                                         snap.controller_time_s - self._last_snap_s)
        self._last_snap_s = snap.controller_time_s
        if self._clock is None or self._q is None:
            self.robot.reset_joints(q, opening_m=self.robot.gripper_opening())
            self._clock, self._q, self._qd = snap.controller_time_s, q, qd
            return
        elapsed = min(snap.controller_time_s - self._clock, MAX_CATCH_UP_S)
        dt = self.world.dt_s
        steps = int(elapsed / dt)
        if steps <= 0:
            return
        span = steps * dt
        q0, qd0 = self._q, self._qd
        for k in range(1, steps + 1):
            ref, ref_d = hermite(q0, qd0, q, qd, k / steps, span)
            self.robot.command_joints(ref, ref_d)
            self.world.step(1)
            self.gripper.step()
        self._clock += span
        self._q, self._qd = q, qd

    def touching(self, link: int) -> set[str]:
        """Pieces in contact with one robot link."""
        pieces = {b: k for k, b in self.world.piece_ids.items()}
        return {pieces[c[2]] for c in p.getContactPoints(bodyA=self.robot.body_id,
                                                          linkIndexA=link,
                                                          physicsClientId=self.world.client)
                if c[2] in pieces}

    def release(self) -> None:
        """Let the held piece go; over the bin it leaves the cell (as in the simulated cell)."""
        letter = self.robot.release()
        if letter is None or letter not in self.world.pieces:
            return
        b = self.config.bin
        pos = np.asarray(self.world.piece_pose(letter)[0])
        half = np.asarray(b.size_m) / 2
        if np.all(np.abs(pos[:2] - np.asarray(b.centre_m)) <= half):
            self.world.remove_piece(letter)
            self.placed.append(letter)

    # --- camera -------------------------------------------------------------------------------
    def capture(self, camera_to_world: np.ndarray, time_s: float) -> Frame:
        """Render the twin from the camera pose."""
        frame, _ = sim_camera.render(self.world.client, camera_to_world, self.config.camera,
                                     time_s)
        return frame

    def true_blocks(self) -> list[dict]:
        """The twin's BLOCKs (for tests and the run summary of a twin run)."""
        return self.world.blocks()

    def lost(self) -> list[str]:
        """Pieces that left the table or the workspace other than by being placed."""
        held = self.robot.held_piece
        return sorted(k for k in self.world.lost_pieces() if k != held)

    def close(self) -> None:
        """Disconnect the world."""
        self.world.close()
