"""The `ur` backend: the `Cell` interface over ur_rtde, a gripper and an RGB-D camera.

Process model: ur_rtde's interfaces live in a child process (`connection.UrLink`, see there
why); every call has a deadline, so a controller that accepts and never answers, a lost
connection or a stuck call turns into a CellFault within `connect_timeout_s` (connecting) or
`command_timeout_s` (afterwards), never a hang. The child also runs the watchdogs.

Motions are non-blocking. A `UrMotion` is a short program of steps (linear moves, joint moves,
gripper moves), one per leg of the motion's shared route (`paths.strike_legs`, `push_legs`,
`pick_legs`, `place_legs`): the fingers open or close while the arm makes the transit, and
the step before the arm's work waits for them; a grasp or a release waits where it is. Each
`poll()` reads the robot's state through the link (paced at the RTDE
rate), turns a fault into FAILED, and either sends the next step's command or checks the
current one's completion (asynchronous moveL / moveJ, polled through the receive interface:
the TCP pose / joints at the target and ur_rtde's async progress finished).

Faults, detected on every poll and before every command: connection lost (`isConnected()`
false), controller silent (the RTDE timestamp has not advanced for `command_timeout_s`),
protective / emergency stop (`isProtectiveStopped` / `isEmergencyStopped` / the safety mode),
the control script no longer running, the watchdog having stopped the robot. The first one
becomes the cell's `fault`: the motion fails with it and every later command raises CellFault
with it (the run must stop; a protective stop wants a person to look at the cell).

Every motion is checked by the safety envelope before anything is sent: the same checks as
`SimCell` (same waypoints, same parameters), plus every waypoint the robot will actually pass.
A strike is one straight moveL through the approach start, the contact point and the stop
point at the planned speed and the strike acceleration cap: the speed is reached before the
contact point (the approach is longer than v^2 / 2a) and the stop fits in the follow-through.

Frames: the robot base frame (UR's "base", DH frame 0) stands at [robot] base_position_m with
base_yaw_deg about the world z axis; the controller's TCP is set to the gripper's TCP (tool z
offset) at connection, so actual_TCP_pose is the TCP the planners speak of.
"""

from __future__ import annotations

import contextlib
import ipaddress
import math
import re
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from soma_bt.cell.base import CellFault, MotionStatus, check_idle
from soma_bt.cell.config import CellConfig, CellConfigError, ConfigProblem
from soma_bt.cell.frame import Frame
from soma_bt.cell.paths import (
    PUSH_HEIGHT_M,
    Leg,
    follow_ik,
    into_the_table,
    pick_route,
    place_route,
    push_route,
    scan_joints,
    scan_route,
    strike_kinematics_problem,
    strike_route,
)
from soma_bt.cell.safety import SafetyEnvelope
from soma_bt.cell.ur.camera import Camera, RealSenseCamera
from soma_bt.cell.ur.connection import (
    RUNTIME_PLAYING,
    STOP_ACCEL_MPS2,
    LinkOptions,
    RobotSnapshot,
    UrLink,
    expected_move_time_s,
)
from soma_bt.cell.ur.gripper import Gripper, RobotiqGripper, ToolIoGripper
from soma_bt.robot import ur5

# Motion parameters of the real cell's own moves (the shared geometry is soma_bt.cell.paths).
POSITION_TOL_M = 1e-3
ANGLE_TOL_RAD = 5e-3
JOINT_TOL_RAD = 2e-3
GRIPPER_TIMEOUT_S = 3.0
MOVE_GRACE_S = 0.25              # after a move is sent, before "ended away from target" counts
FULL_SPEED_SLIDER = 0.999        # the teach pendant's speed slider counts as at 100 % above this


def slider_note(fraction: float) -> str:
    """The set-up note of a speed slider below 100 %: every move runs at that fraction of its
    speed (slower, and later than planned), and a strike would not be the planned one."""
    return (f"robot: the teach pendant's speed slider is at {fraction * 100:.0f} %: every move "
            "runs that much slower, and strikes are refused until it is at 100 %")


_HOSTNAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                       r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")
DASHBOARD_PORT = 29999
# The controller's own ports (dashboard, primary, secondary, script, RTDE): no gripper socket.
RESERVED_PORTS = (DASHBOARD_PORT, 30001, 30002, 30003, 30004)


def ur_config_problems(cfg: CellConfig) -> list[ConfigProblem]:
    """What the `ur` backend needs of a cell file beyond the generic validation."""
    u, src = cfg.ur, cfg.source
    out: list[ConfigProblem] = []
    host = u.robot_host.strip()
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if not _HOSTNAME.match(host):
            out.append(ConfigProblem(src, "ur.robot_host", f"{u.robot_host!r} is not an IP "
                                                           "address or a host name"))
    period = 1.0 / u.rtde_frequency_hz
    if u.connect_timeout_s < 1.0:
        out.append(ConfigProblem(src, "ur.connect_timeout_s", "must be >= 1.0 s for the ur "
                                 "backend (starting the link process alone takes ~0.5 s)"))
    if u.command_timeout_s < 4 * period:
        out.append(ConfigProblem(src, "ur.command_timeout_s", f"must be >= 4 RTDE periods "
                                 f"({4 * period:.3f} s at {u.rtde_frequency_hz:g} Hz)"))
    if u.watchdog_s < 4 * period:
        out.append(ConfigProblem(src, "ur.watchdog_s", f"must be >= 4 RTDE periods "
                                 f"({4 * period:.3f} s at {u.rtde_frequency_hz:g} Hz)"))
    if u.gripper == "robotiq" and u.gripper_port in RESERVED_PORTS:
        out.append(ConfigProblem(src, "ur.gripper_port", f"{u.gripper_port} is a UR "
                                 "controller port, not the Robotiq URCap's (63352)"))
    return out


def check_ur_config(cfg: CellConfig) -> None:
    """Raise CellConfigError listing `ur_config_problems`."""
    problems = ur_config_problems(cfg)
    if problems:
        raise CellConfigError(problems)


DASHBOARD_STOP_WAIT_S = 1.6     # `close` waits this long for a dashboard stop in flight (its
                                # connect and two reads at 0.5 s each)


def dashboard_stop(host: str, port: int = DASHBOARD_PORT, timeout_s: float = 0.5) -> str | None:
    """Send `stop` to the dashboard server; its answer, or None when it cannot."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as s:
            s.recv(256)
            s.sendall(b"stop\n")
            return s.recv(256).decode("utf-8", "replace").strip()
    except OSError:
        return None


@dataclass
class _Move:
    """A linear (world TCP pose) or joint (q) move."""

    kind: str
    target: np.ndarray
    speed: float
    accel: float
    label: str
    base_target: np.ndarray | None = None
    sent_at: float | None = None
    limit_s: float = 0.0


@dataclass
class _Grip:
    """A gripper move (`opening_m`), or a wait for one sent earlier (`opening_m` None).
    `expect_object` fails it when the fingers close on nothing; without `wait` it is done
    once sent, and the fingers move during the next steps."""

    opening_m: float | None
    label: str
    expect_object: bool = False
    wait: bool = True
    sent_at: float | None = None
    speed_mps: float | None = None   # per finger (None: the gripper's configured speed)


@dataclass
class _Plan:
    """The steps of a motion and what the cell does when it ends."""

    kind: str
    steps: list[_Move | _Grip]
    piece: str | None = None
    refused: str | None = None
    result: dict = field(default_factory=dict)


class UrMotion:
    """A motion of the real cell (see the module docstring)."""

    def __init__(self, cell: UrCell, plan: _Plan) -> None:
        self._cell = cell
        self.plan = plan
        self.kind = plan.kind
        self.piece = plan.piece
        self.error: str | None = None
        self.result: dict = dict(plan.result)
        self.status = MotionStatus.RUNNING
        self._index = 0
        self._last_poll: float | None = None
        self._pending_error: str | None = None
        self._last_controller_s: float | None = None
        self.started_at: float | None = None

    # --- Motion interface -----------------------------------------------------------------
    def poll(self) -> MotionStatus:
        """Check the robot and advance the steps; FAILED on any fault."""
        if self.status is not MotionStatus.RUNNING:
            return self.status
        cell = self._cell
        now = cell._pace(self._last_poll)
        self._last_poll = now
        if self.plan.refused is not None:
            return self._fail(self.plan.refused)
        try:
            snap = cell._checked_state()
        except CellFault as exc:
            return self._fail(str(exc))
        cell._record(snap, self._last_controller_s)
        self._last_controller_s = snap.controller_time_s
        if self.started_at is None:
            self.started_at = snap.controller_time_s
        try:
            while self._index < len(self.plan.steps):
                step = self.plan.steps[self._index]
                if step.sent_at is None:
                    self._start(step, snap)
                    return self.status
                done = self._check(step, snap, now)
                if not done:
                    return self.status
                self._index += 1
        except CellFault as exc:
            return self._fail(str(exc))
        if self._pending_error is not None:
            return self._fail(self._pending_error)
        if self.status is MotionStatus.RUNNING:
            self.status = MotionStatus.SUCCEEDED
            self.result["robot_time_s"] = round(snap.controller_time_s - self.started_at, 4)
            cell._finished(self)
        return self.status

    @property
    def refused(self) -> bool:
        """Refused before anything was sent (see `Motion`)."""
        return self.plan.refused is not None and self.status is MotionStatus.FAILED

    @property
    def step(self) -> str | None:
        """Label of the step running now (None once finished)."""
        if self.status is not MotionStatus.RUNNING or self._index >= len(self.plan.steps):
            return None
        return self.plan.steps[self._index].label

    def cancel(self) -> None:
        """Stop the arm (stopL), wait until it is at rest, and end FAILED."""
        if self.status is not MotionStatus.RUNNING:
            return
        self._cell._stop_arm()
        self._cell._wait_at_rest()
        self.status = MotionStatus.FAILED
        self.error = self.error or "cancelled"
        self._cell._finished(self)

    def run(self, timeout_s: float = 120.0) -> MotionStatus:
        """Poll to the end (scripts and tests); cancelled and FAILED after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while self.poll() is MotionStatus.RUNNING:
            if time.monotonic() > deadline:
                self.cancel()
                self.error = f"{self.kind} timed out after {timeout_s:g} s"
        return self.status

    # --- steps ------------------------------------------------------------------------------
    def _start(self, step: _Move | _Grip, snap: RobotSnapshot) -> None:
        cell = self._cell
        if isinstance(step, _Grip):
            if step.opening_m is not None:
                cell.gripper.command(step.opening_m, step.speed_mps)
            step.sent_at = time.monotonic()
            return
        if step.kind == "linear":
            assert step.base_target is not None
            here = ur5.pose_to_matrix(snap.tcp_pose)
            dist = float(np.linalg.norm(step.base_target[:3, 3] - here[:3, 3]))
            ok = cell.link.call("moveL", ur5.matrix_to_pose(step.base_target), step.speed,
                                step.accel, True, timeout_s=cell._command_timeout_s())
        else:
            dist = float(np.max(np.abs(step.target - np.asarray(snap.q))))
            ok = cell.link.call("moveJ", [float(v) for v in step.target], step.speed,
                                step.accel, True, timeout_s=cell._command_timeout_s())
        if not ok:
            raise CellFault(f"robot: the controller refused {step.label} "
                            f"({cell._describe(cell.link.state())})")
        step.sent_at = time.monotonic()
        # The speed slider stretches every move in time (1 / f), so its deadline stretches too.
        step.limit_s = 2.0 * expected_move_time_s(dist, step.speed, step.accel) \
            / max(snap.speed_slider, 0.01) + 2.0

    def _check(self, step: _Move | _Grip, snap: RobotSnapshot, now: float) -> bool:
        assert step.sent_at is not None
        if isinstance(step, _Grip):
            if not step.wait:
                return True
            reading = self._cell.gripper.reading()
            if reading.moving and now - step.sent_at < GRIPPER_TIMEOUT_S:
                return False
            if reading.moving:
                raise CellFault(f"gripper: the fingers still move {GRIPPER_TIMEOUT_S:g} s "
                                f"into {step.label!r}")
            if step.expect_object and reading.object_detected is False:
                # Like the simulator: open again, lift, then fail.
                self._pending_error = (f"{self.kind} {self.piece}: the fingers closed on "
                                       f"nothing ({step.label}); opened, lifted, nothing grasped")
                rest = [s for s in self.plan.steps[self._index + 1:] if isinstance(s, _Move)]
                self.plan.steps[self._index + 1:] = [
                    _Grip(self._cell.geometry.stroke_m, "open after the missed grasp"), *rest]
                return True
            if step.expect_object and reading.opening_m is not None:
                self.result["grip_opening_m"] = round(reading.opening_m, 4)
            return True
        if step.kind == "linear":
            assert step.base_target is not None
            here = ur5.pose_to_matrix(snap.tcp_pose)
            pos_err = float(np.linalg.norm(step.base_target[:3, 3] - here[:3, 3]))
            rot_err = float(np.linalg.norm(ur5.rotation_error(step.base_target[:3, :3],
                                                              here[:3, :3])))
            arrived = pos_err < POSITION_TOL_M and rot_err < ANGLE_TOL_RAD
            error = f"{pos_err * 1000:.1f} mm"
        else:
            j_err = float(np.max(np.abs(step.target - np.asarray(snap.q))))
            arrived = j_err < JOINT_TOL_RAD
            error = f"{j_err:.4f} rad"
        if self.kind == "strike" and step.label == "strike line":
            self._cell._strike_sample(self, snap)
        if arrived and snap.async_progress < 0 and not snap.moving:
            return True
        if snap.async_progress < 0 and not snap.moving and now - step.sent_at > MOVE_GRACE_S:
            raise CellFault(f"robot: {step.label} ended {error} away from its target")
        if now - step.sent_at > step.limit_s:
            self._cell._stop_arm()
            raise CellFault(f"robot: {step.label} did not finish within {step.limit_s:.1f} s")
        return False

    def _fail(self, message: str) -> MotionStatus:
        if self.status is MotionStatus.RUNNING:
            self.status = MotionStatus.FAILED
            self.error = message
            self._cell._finished(self)
        return self.status


class UrCell:
    """The real UR5 cell (see the module docstring). `camera` / `gripper` default to the
    RealSense and the [ur] gripper; tests pass a simulated camera. `state_listeners` get every
    state the cell reads (telemetry, a digital twin)."""

    backend = "ur"

    def __init__(self, config: CellConfig, camera: Camera | None = None,
                 gripper: Gripper | None = None,
                 state_listeners: Sequence[Callable[[RobotSnapshot], None]] = ()) -> None:
        check_ur_config(config)
        self.config = config
        self.state_listeners = list(state_listeners)
        self.envelope = SafetyEnvelope.from_config(config)
        u = config.ur
        self.geometry = config.gripper_geometry()
        self.tcp_offset = self.geometry.tcp_transform()
        self.base_pose = config.robot_base_pose()
        self._base_inv = np.linalg.inv(self.base_pose)
        self._tcp_to_camera = config.tcp_to_camera()
        self._scan_q = scan_joints(config)      # the one scan configuration
        self.fault: str | None = None
        self._robot_time_s = 0.0
        self._tcp_path: list[np.ndarray] = []
        self._held: str | None = None
        self._snap: RobotSnapshot | None = None
        self._running: UrMotion | None = None      # the last motion handed out
        self._dashboard_stopped = False
        self._stopper: threading.Thread | None = None
        self.period_s = 1.0 / u.rtde_frequency_hz
        # A stop must not run further than the motion's own planned stop: a strike at the
        # speed cap brakes within its follow-through at the strike acceleration cap, so a
        # cancel / watchdog stop decelerates at least that hard (3 m/s^2 from 1.5 m/s would
        # run 0.375 m past the contact point, out of the envelope).
        self.stop_accel_mps2 = max(STOP_ACCEL_MPS2, self.envelope.max_strike_accel_mps2)
        self.camera: Camera = camera if camera is not None else RealSenseCamera(
            config.realsense, config.camera)
        # What the set-up settled that a run's log must show (the real camera's colour lock).
        self.notes: list[str] = list(getattr(self.camera, "notes", []))
        self.link = UrLink(LinkOptions(
            host=u.robot_host, frequency_hz=u.rtde_frequency_hz,
            connect_timeout_s=u.connect_timeout_s, command_timeout_s=u.command_timeout_s,
            watchdog_s=u.watchdog_s, tcp_offset_pose=ur5.matrix_to_pose(self.tcp_offset),
            tool_io=u.gripper == "tool_io" and gripper is None,
            stop_accel_mps2=self.stop_accel_mps2))
        try:
            self.link.open()
            self._snap = self._checked_state()
            if self._snap.speed_slider < FULL_SPEED_SLIDER:
                self.notes.append(slider_note(self._snap.speed_slider))
            if self._snap.safety_name == "REDUCED":
                self.notes.append("robot: safety mode REDUCED: the controller's reduced limits "
                                  "apply and may slow a strike below its planned speed (the "
                                  "run notes a strike that was)")
            self.gripper: Gripper = gripper if gripper is not None else self._make_gripper()
            self.gripper.activate(u.connect_timeout_s)
        except BaseException:
            self.link.close()
            self.camera.close()
            raise

    def _make_gripper(self) -> Gripper:
        u, g = self.config.ur, self.config.gripper
        if u.gripper == "robotiq":
            return RobotiqGripper(u.robot_host, u.gripper_port, g.stroke_m, g.grip_force_n,
                                  timeout_s=u.command_timeout_s)
        return ToolIoGripper(
            lambda output, level: self.link.call("setToolDigitalOut", output, level),
            lambda: self.link.state().digital_out_bits, u.gripper_output, g.stroke_m)

    # --- state and faults -----------------------------------------------------------------
    def _command_timeout_s(self) -> float:
        return self.config.ur.command_timeout_s + 0.25

    def _pace(self, last: float | None) -> float:
        """Poll at most once per RTDE period: returns the time now."""
        now = time.monotonic()
        if last is not None and now - last < self.period_s:
            time.sleep(self.period_s - (now - last))
            now = time.monotonic()
        return now

    def _describe(self, s: RobotSnapshot) -> str:
        return (f"safety mode {s.safety_name}, runtime state {s.runtime_state}, "
                f"robot mode {s.robot_mode}")

    def _fault_of(self, s: RobotSnapshot) -> str | None:
        u = self.config.ur
        if not s.connected:
            return ("robot: connection to the controller lost (isConnected() is false); "
                    "the controller's RTDE watchdog stops the program within watchdog_s")
        if s.stale_s > u.command_timeout_s:
            return (f"robot: the controller has sent nothing for {s.stale_s:.2f} s "
                    f"(command_timeout_s {u.command_timeout_s:g} s)")
        if s.emergency_stopped or s.safety_mode in (6, 7):
            return (f"robot: emergency stop ({s.safety_name}): release the emergency stop, "
                    "power on and inspect the cell before restarting")
        if s.protective_stopped or s.safety_mode == 3:
            return ("robot: protective stop (PROTECTIVE_STOP): the arm hit something or a "
                    "limit; inspect the cell, unlock the protective stop on the pendant, "
                    "restart the run")
        if s.safety_mode not in (1, 2):
            return f"robot: safety mode {s.safety_name}: the arm cannot move"
        if s.watchdog:
            return f"robot: {s.watchdog}"
        if s.runtime_state != RUNTIME_PLAYING:
            return (f"robot: the ur_rtde control script is not running (runtime state "
                    f"{s.runtime_state}): was the program stopped on the pendant?")
        return None

    def _checked_state(self) -> RobotSnapshot:
        """The state now; raises CellFault (and records the fault) on any fault."""
        if self.fault is not None:
            raise CellFault(self.fault)
        try:
            snap = self.link.state()
        except CellFault as exc:
            self._set_fault(str(exc), link_lost=True)
            raise CellFault(self.fault or str(exc)) from exc
        message = self._fault_of(snap)
        if snap.connected:
            self._snap = snap
            for listener in self.state_listeners:
                listener(snap)
        if message is not None:
            lost = not snap.connected or snap.stale_s > self.config.ur.command_timeout_s
            self._set_fault(message, link_lost=lost)
            raise CellFault(message)
        return snap

    def _set_fault(self, message: str, link_lost: bool = False) -> None:
        if self.fault is None:
            self.fault = message
        if link_lost or not self.link.alive:
            self.link.kill(message)
            self._dashboard_stop()

    def _dashboard_stop(self) -> None:
        """Best effort when the link is gone: `stop` on the dashboard server, in a thread
        (plain sockets, 0.5 s timeouts) so that the failure is reported without waiting."""
        if self._dashboard_stopped:
            return
        self._dashboard_stopped = True
        self._stopper = threading.Thread(target=dashboard_stop,
                                         args=(self.config.ur.robot_host,), daemon=True,
                                         name="soma-bt-dashboard-stop")
        self._stopper.start()

    def _stop_arm(self) -> None:
        """stopL when the link works, else the dashboard stop."""
        if self.link.alive:
            with contextlib.suppress(CellFault):
                self.link.call("stopL", self.stop_accel_mps2, True,
                               timeout_s=self._command_timeout_s())
                return
        self._dashboard_stop()

    def _wait_at_rest(self) -> None:
        """After a stop: wait, at most the command timeout, until the arm reports no motion,
        so that the next motion is planned and checked from where it came to rest (stopL
        returns while the arm still brakes). Still moving then is a fault."""
        if not self.link.alive or self.fault is not None:
            return
        deadline = time.monotonic() + self._command_timeout_s()
        last: float | None = None
        while True:
            last = self._pace(last)
            try:
                snap = self._checked_state()
            except CellFault:
                return                                  # recorded; no motion starts now
            if not snap.moving:
                return
            if last > deadline:
                self._set_fault(f"stop: the arm still moves {self._command_timeout_s():g} s "
                                "after the stop")
                return

    def _record(self, snap: RobotSnapshot, last_controller_s: float | None) -> None:
        """Count the controller time since the last poll as robot time; sample the TCP."""
        if last_controller_s is not None:
            self._robot_time_s += max(snap.controller_time_s - last_controller_s, 0.0)
        self._tcp_path.append(self.base_pose[:3, :3] @ np.asarray(snap.tcp_pose[:3])
                              + self.base_pose[:3, 3])

    def _finished(self, motion: UrMotion) -> None:
        if motion.kind == "pick":
            self._held = motion.piece if motion.status is MotionStatus.SUCCEEDED else None
        elif motion.kind == "place" and motion.status is MotionStatus.SUCCEEDED:
            self._held = None

    def _strike_sample(self, motion: UrMotion, snap: RobotSnapshot) -> None:
        """Remember the TCP speed where the TCP passes closest to the contact point
        (`contact_speed_mps`, as the simulated strike reports its speed at the contact)."""
        contact = motion.result.get("contact_point_m")
        if contact is None:
            return
        here = self.base_pose[:3, :3] @ np.asarray(snap.tcp_pose[:3]) + self.base_pose[:3, 3]
        dist = float(np.linalg.norm(here - np.asarray(contact)))
        if dist < motion.result.get("closest_to_contact_m", math.inf):
            motion.result["closest_to_contact_m"] = round(dist, 5)
            motion.result["contact_speed_mps"] = round(
                float(np.linalg.norm(snap.tcp_speed[:3])), 4)
        motion.result["peak_tcp_speed_mps"] = round(max(
            motion.result.get("peak_tcp_speed_mps", 0.0),
            float(np.linalg.norm(snap.tcp_speed[:3]))), 4)

    # --- planning helpers -------------------------------------------------------------------
    def _world_tcp(self) -> np.ndarray:
        snap = self._snap or self._checked_state()
        return self.base_pose @ ur5.pose_to_matrix(snap.tcp_pose)

    def _linear(self, target_world: np.ndarray, speed: float, accel: float,
                label: str) -> _Move:
        return _Move("linear", target_world, speed, accel, label,
                     base_target=self._base_inv @ target_world)

    def _steps(self, legs: list[Leg]) -> list[_Move | _Grip]:
        """The controller steps of a shared route (`paths.*_legs`), one per leg."""
        return [self._linear(leg.pose, leg.speed_mps, leg.accel_mps2, leg.label)
                if leg.pose is not None
                else _Grip(leg.opening_m, leg.label, expect_object=leg.grasp, wait=leg.wait,
                           speed_mps=self.geometry.grasp_speed_mps if leg.grasp else None)
                for leg in legs]

    def _reachable(self, steps: list[_Move | _Grip], kind: str) -> str | None:
        """Refusal reason when a linear target is unreachable (the envelope checked the route
        already: `paths.check_route`)."""
        snap = self._snap or self._checked_state()
        moves = [s for s in steps if isinstance(s, _Move) and s.kind == "linear"]
        _, out_of_reach = follow_ik([s.target for s in moves], self._base_inv, self.tcp_offset,
                                    np.asarray(snap.q, float))
        if out_of_reach is None:
            return None
        s = moves[out_of_reach]
        return f"{kind}: pose {np.round(s.target[:3, 3], 4).tolist()} ({s.label}) is unreachable"

    def _motion(self, kind: str, steps: list[_Move | _Grip], piece: str | None = None,
                result: dict | None = None) -> UrMotion:
        refused = self._reachable(steps, kind)
        return self._new(_Plan(kind, steps, piece, refused, result or {}))

    # --- Cell interface ---------------------------------------------------------------------
    @property
    def robot_time_s(self) -> float:
        """Seconds the robot spent in motions (the controller's clock)."""
        return self._robot_time_s

    @property
    def tcp_path(self) -> list[np.ndarray]:
        """TCP positions (world) sampled once per poll (for telemetry)."""
        return self._tcp_path

    @property
    def held(self) -> str | None:
        """The piece the gripper holds (after a successful pick)."""
        return self._held

    def capture(self) -> Frame:
        """One frame from the camera at the current pose (robot checked first)."""
        snap = self._checked_state()
        tcp_world = self.base_pose @ ur5.pose_to_matrix(snap.tcp_pose)
        return self.camera.capture(tcp_world @ self._tcp_to_camera, snap.controller_time_s)

    def tcp_position(self) -> np.ndarray:
        """Current TCP position in the world (the last known one after a fault)."""
        if self.fault is None:
            with contextlib.suppress(CellFault):       # a fault leaves the last known pose
                self._checked_state()
        if self._snap is None:
            return np.asarray(self.config.scan.tcp_position_m, float)
        return self.base_pose[:3, :3] @ np.asarray(self._snap.tcp_pose[:3]) + self.base_pose[:3, 3]

    def move_to_scan(self) -> UrMotion:
        """Joint move to the scan pose (also the home pose)."""
        return self._joint_move_to_scan("scan")

    def move_home(self) -> UrMotion:
        """Joint move home (the scan pose)."""
        return self._joint_move_to_scan("home")

    def _joint_move_to_scan(self, kind: str) -> UrMotion:
        check_idle(self._running, kind)
        scan = self.config.scan_tcp_pose()
        self.envelope.check_points([scan[:3, 3]], kind)
        snap = self._checked_state()
        q = self._scan_q
        if q is None:
            return self._new(_Plan(kind, [], refused=f"{kind}: the scan pose "
                                        f"{self.config.scan.tcp_position_m} is out of reach"))
        legs = scan_route(self.envelope, np.asarray(snap.q, float), q, self.base_pose,
                          self.tcp_offset, kind)
        return self._new(_Plan(kind, [_Move("joint", leg.q, leg.speed_rad_s, leg.accel_rad_s2,
                                            leg.label) for leg in legs]))

    def strike(self, contact_point_m: np.ndarray, direction: np.ndarray,
               speed_mps: float) -> UrMotion:
        """Scatter strike: one straight moveL through the contact point at speed_mps."""
        check_idle(self._running, "strike")
        snap = self._checked_state()
        path, rot, legs = strike_route(self.envelope, self._world_tcp(), contact_point_m,
                                       direction, speed_mps, self.geometry.stroke_m)
        low = into_the_table("strike", float(path.contact_m[2]), self.geometry)
        if low is not None:
            return self._refused("strike", low)
        if snap.speed_slider < FULL_SPEED_SLIDER:    # the strike would not be the planned one
            f = snap.speed_slider
            return self._refused("strike", f"the teach pendant's speed slider is at "
                                           f"{f * 100:.0f} %: the arm would strike at "
                                           f"{speed_mps * f:.2f} m/s, not the planned "
                                           f"{speed_mps:.2f} m/s; set it to 100 %")
        # The controller would stop a strike its joints cannot follow (or slow it down, and
        # the strike would not be the planned one): refuse it before anything is sent.
        problem = strike_kinematics_problem(path, rot, self._base_inv, self.tcp_offset,
                                            np.asarray(snap.q, float))
        if problem is not None:
            return self._refused("strike", problem)
        steps = self._steps(legs)
        return self._motion("strike", steps, result={
            "commanded_speed_mps": speed_mps, "contact_point_m": path.contact_m.tolist()})

    def push(self, start_m: np.ndarray, end_m: np.ndarray, speed_mps: float,
             tip_height_m: float = PUSH_HEIGHT_M) -> UrMotion:
        """Closed-gripper push along start -> end, fingertips `tip_height_m` above the table."""
        check_idle(self._running, "push")
        self._checked_state()
        _, _, legs = push_route(self.envelope, self._world_tcp(), start_m, end_m, speed_mps,
                                self.geometry, tip_height_m)
        return self._motion("push", self._steps(legs))

    def pick(self, piece: str, grasp_m: np.ndarray, yaw_rad: float,
             opening_m: float) -> UrMotion:
        """Open, approach above, descend, close on the piece (object detected), lift."""
        check_idle(self._running, "pick")
        if self._held is not None:
            raise CellFault(f"pick {piece}: already holding {self._held}")
        self._checked_state()
        grasp, legs = pick_route(self.envelope, self._world_tcp(), piece, grasp_m, yaw_rad,
                                 opening_m, self.geometry)
        low = into_the_table("pick", float(grasp[2]), self.geometry)
        motion = self._refused("pick", low, piece) if low is not None \
            else self._motion("pick", self._steps(legs), piece)
        self._held = piece               # until the motion ends (cleared unless it succeeds)
        return motion

    def place(self) -> UrMotion:
        """Carry the held piece over the bin, lower, open, lift."""
        check_idle(self._running, "place")
        if self._held is None:
            raise CellFault("place: the gripper holds nothing")
        self._checked_state()
        _, legs = place_route(self.envelope, self._world_tcp(), self._held, self.config,
                              self.geometry)
        return self._motion("place", self._steps(legs), self._held)

    def stop(self) -> None:
        """Stop all motion now (stopL, or the dashboard stop when the link is gone)."""
        self._stop_arm()

    def close(self) -> None:
        """Stop the arm and the control script, release gripper, camera and link (after the
        dashboard stop, when one was sent, has had its time: the process may exit next)."""
        try:
            self.gripper.close()
        finally:
            try:
                self.camera.close()
            finally:
                try:
                    self.link.close()
                finally:
                    if self._stopper is not None:
                        self._stopper.join(timeout=DASHBOARD_STOP_WAIT_S)

    def _new(self, plan: _Plan) -> UrMotion:
        """The motion of `plan`, remembered as the one running (`check_idle`)."""
        self._running = UrMotion(self, plan)
        return self._running

    def _refused(self, kind: str, message: str, piece: str | None = None) -> UrMotion:
        return self._new(_Plan(kind, [], piece, refused=message))
