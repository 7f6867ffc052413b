"""The cell interface every backend implements (sim, ur, dry-run). The behaviour tree talks
only to this: it never knows whether it drives the simulator or the robot.

Motions are non-blocking: a backend returns a `Motion` at once; the caller polls it on every
tick until it is no longer RUNNING, and may cancel it (a safe stop) on preemption.
"""

from __future__ import annotations

from enum import Enum
from typing import Protocol, runtime_checkable

import numpy as np

from soma_bt.cell.config import CellConfig
from soma_bt.cell.frame import Frame
from soma_bt.cell.paths import PUSH_HEIGHT_M
from soma_bt.cell.safety import SafetyEnvelope, SafetyError


class MotionStatus(Enum):
    """Where a motion stands."""

    RUNNING = "RUNNING"
    SUCCEEDED = "SUCCEEDED"
    FAILED = "FAILED"


class CellFault(RuntimeError):
    """A fault of the cell itself (camera, robot, physics): the run must stop safely."""


class CameraFault(CellFault):
    """The camera delivered no usable frame (dropped, late, unusable, the sensor failed): a
    look may be tried again, unlike a fault of the robot or of the physics."""


@runtime_checkable
class Motion(Protocol):
    """A motion in progress. `poll()` advances it by one tick's worth and returns its status.
    `step` names the leg of its route running now (`paths.Leg.label`, e.g. "pick T:
    descend"), None when there is none (not started, finished, a motion of one step).
    `refused` is True once the motion has ended FAILED without anything sent to the robot:
    the backend refused it at its first poll (a pose out of reach, fingertips into the table,
    the pendant's speed slider below 100 % for a strike...)."""

    error: str | None
    result: dict
    step: str | None
    refused: bool

    def poll(self) -> MotionStatus:
        """Advance (sim) or check (real robot); SUCCEEDED / FAILED when finished."""
        ...

    def cancel(self) -> None:
        """Stop the motion safely (decelerate and hold); the motion then reports FAILED."""
        ...


class _Tracked(Protocol):
    status: MotionStatus


def check_idle(running: _Tracked | None, kind: str) -> None:
    """Refuse to start a `kind` motion while the backend's last motion is still RUNNING (not
    yet polled to its end, nor cancelled): the arm takes one motion at a time, and a second
    one would be planned from where the arm is no longer. Every backend calls this before it
    hands out a motion; raises SafetyError "one_motion"."""
    if running is not None and running.status is MotionStatus.RUNNING:
        raise SafetyError("one_motion", f"{kind}: refused while the previous motion is still "
                                        "running (poll it to its end or cancel it first)")


@runtime_checkable
class Cell(Protocol):
    """A robot cell: camera, arm with gripper, the table, the bin, the safety envelope."""

    backend: str
    config: CellConfig
    envelope: SafetyEnvelope

    @property
    def robot_time_s(self) -> float:
        """Seconds the robot has spent moving so far (simulated or real)."""
        ...

    def capture(self) -> Frame:
        """Take one RGB-D frame at the current pose (raises CellFault when none comes)."""
        ...

    def tcp_position(self) -> np.ndarray:
        """Current TCP position (3,) in the world frame."""
        ...

    def move_to_scan(self) -> Motion:
        """Move to the scan pose (camera over the workspace)."""
        ...

    def move_home(self) -> Motion:
        """Move to the home pose."""
        ...

    def strike(self, contact_point_m: np.ndarray, direction: np.ndarray,
               speed_mps: float) -> Motion:
        """Scatter strike: TCP along the horizontal `direction` through the contact point at
        `speed_mps`, then stop and retract. Checked against the strike caps first."""
        ...

    def push(self, start_m: np.ndarray, end_m: np.ndarray, speed_mps: float,
             tip_height_m: float = PUSH_HEIGHT_M) -> Motion:
        """Push with the closed gripper along the segment start -> end (their x, y), the
        fingertips `tip_height_m` above the table."""
        ...

    def pick(self, piece: str, grasp_m: np.ndarray, yaw_rad: float, opening_m: float) -> Motion:
        """Grasp the piece at grasp_m (TCP position) with the fingers' closing axis at yaw_rad."""
        ...

    def place(self) -> Motion:
        """Carry the held piece to the bin and release it."""
        ...

    def stop(self) -> None:
        """Stop all motion now (protective stop); safe to call at any time."""
        ...

    def close(self) -> None:
        """Release the hardware or the simulator."""
        ...
