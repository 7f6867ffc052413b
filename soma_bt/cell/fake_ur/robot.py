"""The fake controller's robot: a kinematic UR5 (DH model), the RTDE registers, the behaviour
of ur_rtde's control script (`rtde_control.script`) and the safety state.

The control script protocol (ur_rtde 1.6): the client writes a command number to
`input_int_register_0` and its arguments to `input_double_register_0..` /
`input_int_register_1..`; the script answers in `output_int_register_0`: 1 ready for a
command, 0 busy, 2 done; the client then clears the command (0) and the script is ready again.
Asynchronous moves report in `output_int_register_2` (bit 15 running, bits 16-23 a change
counter, bits 24-30 the operation id, bits 0-14 the progress: the index of the path segment).

Motions are integrated along their path with a trapezoidal speed profile (speed and
acceleration of the TCP for linear moves, of the leading joint for joint moves); a linear move
follows a straight TCP line through the analytic IK of `soma_bt.robot.ur5`. A stop (stopL /
stopJ, a dashboard `stop`, the RTDE watchdog) decelerates along the path; a protective or an
emergency stop halts the arm at once and pauses / stops the program.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from soma_bt.robot import ur5

# Command numbers of ur_rtde 1.6 (RTDE::RobotCommand::Type).
NO_CMD, MOVEJ, MOVEJ_IK, MOVEL, MOVEL_FK = 0, 1, 2, 3, 4
SPEED_STOP, SERVO_STOP, SET_PAYLOAD = 15, 16, 17
SET_TCP, GET_IK_ARGS, PROTECTIVE_STOP = 29, 30, 31
STOPL, STOPJ, SET_WATCHDOG = 33, 34, 35
GET_TCP_OFFSET, GET_FK_DEFAULT, GET_FK_ARGS, MOVE_PATH = 40, 43, 44, 45
GET_IK_DEFAULT, IS_STEADY, GET_FLANGE_POSE, STOP_SCRIPT = 46, 47, 58, 255
REALTIME_COMMANDS = frozenset((6, 9, 10, 11, 24, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71))
"""Commands the script runs every cycle and answers with `ready` (never `done`)."""

# RTDE enumerations.
RUNTIME_STOPPED, RUNTIME_PLAYING, RUNTIME_PAUSED = 1, 2, 4
ROBOT_MODE_POWER_OFF, ROBOT_MODE_RUNNING = 3, 7
SAFETY_NORMAL, SAFETY_PROTECTIVE_STOP, SAFETY_ROBOT_EMERGENCY_STOP = 1, 3, 7
SAFETY_REDUCED = 2    # reported only: the reduced limits themselves are not modelled
STATUS_NORMAL, STATUS_PROTECTIVE, STATUS_ROBOT_ESTOP, STATUS_ESTOP = 0, 2, 6, 7

READY, BUSY, DONE = 1, 0, 2

GRIPPER_OPEN_POSITION, GRIPPER_CLOSED_POSITION = 3, 230   # a 2F-85's travel in POS units
GRIPPER_STROKE_MM = 85.0
GRIPPER_RESET_S = 0.1

HOME_Q = (-math.pi / 2, -1.75, 1.9, -1.72, -math.pi / 2, 0.0)
"""Default start configuration: elbow up, tool pointing down in front of the base."""


@dataclass
class Segment:
    """One segment of a path: a joint move or a linear move to `goal` (joints, or a TCP pose)."""

    kind: str                  # "joint" or "linear"
    goal: np.ndarray           # q (6,) or base-frame TCP pose (4, 4)
    speed: float
    accel: float
    start: np.ndarray | None = None
    length: float = 0.0

    def begin(self, q: np.ndarray, tcp: np.ndarray) -> None:
        """Fix the start at the current state."""
        if self.kind == "joint":
            self.start = q.copy()
            self.length = float(np.max(np.abs(self.goal - q)))
        else:
            self.start = tcp.copy()
            dist = float(np.linalg.norm(self.goal[:3, 3] - tcp[:3, 3]))
            angle = float(np.linalg.norm(ur5.rotation_error(self.goal[:3, :3], tcp[:3, :3])))
            self.length = dist if dist > 1e-7 else angle


@dataclass
class PathMotion:
    """A sequence of segments run with an online trapezoidal profile; `stop(a)` decelerates."""

    segments: list[Segment]
    index: int = 0
    s: float = 0.0
    sd: float = 0.0
    stop_accel: float | None = None
    started: bool = False
    done: bool = False
    error: str | None = None


@dataclass
class GripperModel:
    """A Robotiq 2F-85 behind the URCap socket: requests 0 open ... 255 closed, but the fingers
    travel only between OPEN_POSITION and CLOSED_POSITION (a real 2F-85 reads about 3 fully
    open and 230 fully closed, ~0.4 mm per unit); a request beyond that range ends at the limit
    with OBJ 3. `SET ACT 0` resets (STA 0) only after RESET_S; `SET ACT 1` starts the
    activation only from the reset state (STA 0), as the gripper sees a rising rACT edge."""

    act: int = 0
    gto: int = 0
    sta: int = 0
    pos_request: int = 0
    position: float = 3.0
    speed: int = 255
    force: int = 150
    obj: int = 3
    object_position: int | None = None   # closing stops here (an object) when set
    activate_at_s: float | None = None
    reset_at_s: float | None = None

    def set_act(self, value: int, now_s: float) -> None:
        """`SET ACT value` from the socket."""
        if not value:
            self.act, self.gto = 0, 0
            self.activate_at_s = None
            if self.sta != 0:
                self.reset_at_s = now_s + GRIPPER_RESET_S
            return
        self.act = 1
        if self.sta == 0 and self.reset_at_s is None:
            self.sta = 1
            self.activate_at_s = now_s + 0.2

    def step(self, now_s: float, dt_s: float) -> None:
        """Advance reset, activation and finger motion."""
        if self.reset_at_s is not None and now_s >= self.reset_at_s:
            self.sta, self.reset_at_s = 0, None
        if self.act and self.sta == 1 and self.activate_at_s is not None \
                and now_s >= self.activate_at_s:
            self.sta = 3
        if self.sta != 3 or not self.gto:
            return
        target = float(min(max(self.pos_request, GRIPPER_OPEN_POSITION), GRIPPER_CLOSED_POSITION))
        closing = target > self.position
        stopped_by_object = (closing and self.object_position is not None
                             and target > self.object_position)
        if stopped_by_object:
            target = float(self.object_position)
        rate = 100.0 + 600.0 * self.speed / 255.0           # position units per second
        delta = target - self.position
        step = math.copysign(min(abs(delta), rate * dt_s), delta)
        self.position += step
        if abs(target - self.position) > 1e-6:
            self.obj = 0
        elif stopped_by_object:
            self.obj = 2
        else:
            self.obj = 3


@dataclass
class FakeRobot:
    """The simulated controller state (see the module docstring)."""

    q: np.ndarray = field(default_factory=lambda: np.array(HOME_Q))
    log: Callable[[str], None] = print
    params: ur5.UR5Params = ur5.UR5
    time_scale: float = 1.0         # robot seconds per wall-clock second

    def __post_init__(self) -> None:
        self.q = np.asarray(self.q, float).copy()
        self.qd = np.zeros(6)
        self.time_s = 0.0
        self.tcp_offset = np.eye(4)
        self.payload_kg = 0.0
        self.safety_mode = SAFETY_NORMAL
        self.robot_mode = ROBOT_MODE_RUNNING
        self.runtime_state = RUNTIME_STOPPED
        self.in_int: dict[int, int] = {}
        self.in_double: dict[int, float] = {}
        self.out_int: dict[int, int] = {}
        self.out_double: dict[int, float] = {}
        self.digital_out = 0            # standard 0-7, configurable 8-15, tool 16-17
        self.motion: PathMotion | None = None
        self.async_id = 0
        self.async_changes = 0
        self.async_running = False
        self.async_progress = 0
        self.script_state = BUSY
        self.program_start_at: float | None = None
        self.path_segments: list[Segment] = []
        self.watchdog_min_hz = 0.0
        self.last_command_input_s = 0.0
        self.commands: list[int] = []
        self.last_stop_accel: float | None = None     # the a of the last stopL / stopJ
        self.speed_slider = 1.0         # the teach pendant's speed slider (0, 1]: scales time
        self.gripper = GripperModel()
        self._tcp = self._fk(self.q)
        self.tcp_speed = np.zeros(6)
        self._pending_cmd: int | None = None

    # --- kinematics -----------------------------------------------------------------------
    def _fk(self, q: np.ndarray) -> np.ndarray:
        return ur5.fk(q, self.params, self.tcp_offset)

    @property
    def tcp(self) -> np.ndarray:
        """Base-frame TCP pose (4x4) of the current joints."""
        return self._tcp

    def tcp_pose(self) -> list[float]:
        """The current TCP as a UR pose."""
        return ur5.matrix_to_pose(self._tcp)

    # --- inputs from the clients --------------------------------------------------------------
    def write_inputs(self, values: dict[str, object]) -> None:
        """Apply one input data package (register writes, digital outputs)."""
        for name, value in values.items():
            if name.startswith("input_int_register_"):
                index = int(name.rsplit("_", 1)[1])
                self.in_int[index] = int(value)  # type: ignore[call-overload]
                if index == 0:
                    self.last_command_input_s = self.time_s
            elif name.startswith("input_double_register_"):
                self.in_double[int(name.rsplit("_", 1)[1])] = float(value)  # type: ignore[arg-type]
        for mask_name, value_name, shift in (
                ("standard_digital_output_mask", "standard_digital_output", 0),
                ("configurable_digital_output_mask", "configurable_digital_output", 8),
                ("tool_digital_output_mask", "tool_digital_output", 16)):
            if mask_name in values and value_name in values:
                mask = int(values[mask_name]) << shift  # type: ignore[call-overload]
                bits = int(values[value_name]) << shift  # type: ignore[call-overload]
                self.digital_out = (self.digital_out & ~mask) | (bits & mask)

    def upload_script(self, text: str) -> None:
        """A program arrived on the script port: (re)start it."""
        self.path_segments = self._parse_path(text)
        self._stop_motion(4.0)
        self.runtime_state = RUNTIME_STOPPED
        self.program_start_at = self.time_s + 0.03   # "compile" time
        self.log(f"program received ({len(text)} chars, {len(self.path_segments)} path moves)")

    def _parse_path(self, text: str) -> list[Segment]:
        """The moves ur_rtde injects after '# inject move path' (movel / movej lines)."""
        out: list[Segment] = []
        pattern = re.compile(r"^\s*(movel|movej)\((p?)\[([^\]]*)\],\s*a=([^,]+),\s*v=([^,]+),"
                             r"\s*r=([^)]+)\)", re.M)
        for m in pattern.finditer(text):
            values = np.array([float(x) for x in m.group(3).split(",")])
            a, v = float(m.group(4)), float(m.group(5))
            if m.group(1) == "movej" and not m.group(2):
                out.append(Segment("joint", values, v, a))
            elif m.group(2):
                out.append(Segment("linear", ur5.pose_to_matrix(values), v, a))
        return out

    # --- safety -------------------------------------------------------------------------------
    def protective_stop(self) -> None:
        """Protective stop: the arm halts now, the program pauses."""
        self._halt()
        self.safety_mode = SAFETY_PROTECTIVE_STOP
        if self.runtime_state == RUNTIME_PLAYING:
            self.runtime_state = RUNTIME_PAUSED
        self.log("PROTECTIVE STOP")

    def emergency_stop(self) -> None:
        """Robot emergency stop: the arm halts, the program stops, the arm loses power."""
        self._halt()
        self.safety_mode = SAFETY_ROBOT_EMERGENCY_STOP
        self.runtime_state = RUNTIME_STOPPED
        self.robot_mode = ROBOT_MODE_POWER_OFF
        self.log("EMERGENCY STOP")

    def _halt(self) -> None:
        self.qd[:] = 0.0
        if self.motion is not None:
            self.motion.done = True
            self.motion.error = "halted"
        self._end_async()

    def safety_status_bits(self) -> int:
        """safety_status_bits of the current safety mode."""
        if self.safety_mode == SAFETY_PROTECTIVE_STOP:
            return 1 << STATUS_PROTECTIVE
        if self.safety_mode == SAFETY_ROBOT_EMERGENCY_STOP:
            return (1 << STATUS_ROBOT_ESTOP) | (1 << STATUS_ESTOP)
        return 1 << STATUS_NORMAL

    def robot_status_bits(self) -> int:
        """robot_status_bits: power on, program running."""
        bits = 0 if self.robot_mode == ROBOT_MODE_POWER_OFF else 1
        if self.runtime_state == RUNTIME_PLAYING:
            bits |= 2
        return bits

    def dashboard_stop(self) -> None:
        """Dashboard `stop`: stop the program, decelerate the arm."""
        self._stop_motion(3.0)
        self.runtime_state = RUNTIME_STOPPED

    def unlock_protective_stop(self) -> bool:
        """Dashboard `unlock protective stop`."""
        if self.safety_mode != SAFETY_PROTECTIVE_STOP:
            return False
        self.safety_mode = SAFETY_NORMAL
        return True

    # --- the control loop -------------------------------------------------------------------
    def step(self, dt_s: float) -> None:
        """Advance the controller by dt: program start, script, motion, watchdog, gripper."""
        self.time_s += dt_s
        if self.program_start_at is not None and self.time_s >= self.program_start_at:
            self.program_start_at = None
            if self.safety_mode in (SAFETY_NORMAL, SAFETY_REDUCED):
                self.runtime_state = RUNTIME_PLAYING
                self.script_state = READY
                self.in_int[0] = 0
        if self.runtime_state == RUNTIME_PLAYING:
            self._script_step()
            limit_s = self.time_scale / self.watchdog_min_hz if self.watchdog_min_hz else 0.0
            if limit_s and self.time_s - self.last_command_input_s > limit_s:
                self.log(f"RTDE watchdog: no input for more than {limit_s:.3f} s; "
                         "program stopped")
                self.watchdog_min_hz = 0.0
                self.dashboard_stop()
        self._motion_step(dt_s)
        self.gripper.step(self.time_s, dt_s)
        tcp = self._fk(self.q)
        self.tcp_speed = np.concatenate([
            (tcp[:3, 3] - self._tcp[:3, 3]) / dt_s,
            ur5.rotation_error(tcp[:3, :3], self._tcp[:3, :3]) / dt_s])
        self._tcp = tcp
        self.out_int[0] = self.script_state if self.runtime_state == RUNTIME_PLAYING else 0
        self.out_int[2] = self._async_word()

    def _async_word(self) -> int:
        word = ((self.async_id & 0x7F) << 24) | ((self.async_changes & 0xFF) << 16)
        if self.async_running:
            word |= 0x8000 | (self.async_progress & 0x7FFF)
        return word

    def _script_step(self) -> None:
        cmd = self.in_int.get(0, 0)
        if cmd in REALTIME_COMMANDS:
            if cmd == GET_FLANGE_POSE:
                self._write_out_doubles(ur5.matrix_to_pose(ur5.fk(self.q, self.params)))
            elif cmd not in self.commands:
                self.log(f"realtime command {cmd}: not emulated")
            if cmd not in self.commands:
                self.commands.append(cmd)
            self.script_state = READY
        elif self.script_state == READY and cmd != NO_CMD:
            self.commands.append(cmd)
            done = self._execute(cmd)
            self.script_state = DONE if done else BUSY
            self._pending_cmd = None if done else cmd
        elif self.script_state == BUSY and self._pending_cmd is not None:
            if self.motion is None or self.motion.done:
                self.script_state = DONE
                self._pending_cmd = None
        elif self.script_state == DONE and cmd == NO_CMD:
            self.script_state = READY

    def _d(self, i: int) -> float:
        return float(self.in_double.get(i, 0.0))

    def _dv(self, start: int, n: int) -> np.ndarray:
        return np.array([self._d(start + k) for k in range(n)])

    def _execute(self, cmd: int) -> bool:
        """Run one command; True when it is done at once (asynchronous or instantaneous)."""
        asynchronous = bool(self.in_int.get(1, 0))
        if cmd in (MOVEJ, MOVEJ_IK, MOVEL, MOVEL_FK):
            args = self._dv(0, 6)
            speed, accel = self._d(6), self._d(7)
            if cmd == MOVEJ:
                seg = Segment("joint", args, speed, accel)
            elif cmd == MOVEJ_IK:
                q = ur5.ik(ur5.pose_to_matrix(args), self.q, self.params, self.tcp_offset)
                if q is None:
                    return self._script_error("movej: inverse kinematics failed")
                seg = Segment("joint", q, speed, accel)
            elif cmd == MOVEL:
                seg = Segment("linear", ur5.pose_to_matrix(args), speed, accel)
            else:
                seg = Segment("linear", self._fk(args), speed, accel)
            self._start_motion([seg])
            return asynchronous
        if cmd == MOVE_PATH:
            if not self.path_segments:
                return self._script_error("move path: no path injected in the program")
            self._start_motion([Segment(s.kind, s.goal.copy(), s.speed, s.accel)
                                for s in self.path_segments])
            return asynchronous
        if cmd in (STOPL, STOPJ, SPEED_STOP, SERVO_STOP):
            accel = self._d(0) or 10.0
            if cmd == STOPJ:
                accel = self._joint_to_path_accel(accel)
            self.last_stop_accel = accel
            self._stop_motion(accel)
            return asynchronous or cmd in (SPEED_STOP, SERVO_STOP)
        if cmd == SET_TCP:
            self.tcp_offset = ur5.pose_to_matrix(self._dv(0, 6))
            self._tcp = self._fk(self.q)
        elif cmd == SET_PAYLOAD:
            self.payload_kg = self._d(0)
        elif cmd == SET_WATCHDOG:
            self.watchdog_min_hz = max(self._d(0), 0.0)
            self.last_command_input_s = self.time_s
        elif cmd == PROTECTIVE_STOP:
            self.protective_stop()
        elif cmd == GET_FK_DEFAULT:
            self._write_out_doubles(self.tcp_pose())
        elif cmd == GET_FK_ARGS:
            self._write_out_doubles(ur5.matrix_to_pose(self._fk(self._dv(0, 6))))
        elif cmd in (GET_IK_DEFAULT, GET_IK_ARGS):
            seed = self._dv(6, 6) if cmd == GET_IK_ARGS else self.q
            q = ur5.ik(ur5.pose_to_matrix(self._dv(0, 6)), seed, self.params, self.tcp_offset)
            self._write_out_doubles(list(q) if q is not None else list(self.q))
            self.out_int[1] = int(q is not None)
        elif cmd == GET_TCP_OFFSET:
            self._write_out_doubles(ur5.matrix_to_pose(self.tcp_offset))
        elif cmd == IS_STEADY:
            self.out_int[1] = int(float(np.max(np.abs(self.qd))) < 1e-4)
        elif cmd == STOP_SCRIPT:
            self.dashboard_stop()
        else:
            self.log(f"command {cmd}: not emulated, acknowledged")
        return True

    def _script_error(self, message: str) -> bool:
        self.log(f"script error: {message}; program stopped")
        self.runtime_state = RUNTIME_STOPPED
        return True

    def _write_out_doubles(self, values: list[float]) -> None:
        for i, v in enumerate(values[:6]):
            self.out_double[i] = float(v)

    def _joint_to_path_accel(self, accel: float) -> float:
        m = self.motion
        if m is None or m.done or m.index >= len(m.segments):
            return accel
        seg = m.segments[m.index]
        if seg.kind == "joint":
            return accel
        # Linear segment stopped by stopJ: express the joint deceleration as a TCP one.
        jac = ur5.jacobian(self.q, self.params, self.tcp_offset)
        qd_norm = float(np.max(np.abs(self.qd))) or 1.0
        return accel * float(np.linalg.norm(jac[:3] @ self.qd)) / qd_norm or accel

    # --- motion ---------------------------------------------------------------------------------
    def _start_motion(self, segments: list[Segment]) -> None:
        self.motion = PathMotion(segments)
        self.async_id = (self.async_id + 1) & 0x7F
        self.async_changes += 1
        self.async_running = True
        self.async_progress = 0

    def _stop_motion(self, accel: float) -> None:
        if self.motion is not None and not self.motion.done:
            self.motion.stop_accel = max(accel, 1e-3)

    def _end_async(self) -> None:
        if self.async_running:
            self.async_running = False
            self.async_changes += 1

    def _motion_step(self, dt_s: float) -> None:
        m = self.motion
        if m is None or m.done:
            self.qd[:] = 0.0
            if m is not None:
                self._end_async()
            return
        if m.index >= len(m.segments):
            m.done = True
            return
        seg = m.segments[m.index]
        if seg.start is None:
            seg.begin(self.q, self._tcp)
            m.s, m.started = 0.0, True
        remaining = seg.length - m.s
        if m.stop_accel is not None:
            m.sd = max(m.sd - m.stop_accel * dt_s, 0.0)
        else:  # the slider slows the same path down in time: speed x f, acceleration x f^2
            f = self.speed_slider
            speed, accel = seg.speed * f, seg.accel * f * f
            brake = math.sqrt(max(2.0 * max(accel, 1e-6) * remaining, 0.0))
            m.sd = min(speed, m.sd + accel * dt_s, brake)
            if m.sd <= 0.0 and remaining > 0:
                m.sd = min(speed, accel * dt_s)
        m.s = min(m.s + m.sd * dt_s, seg.length)
        q_prev = self.q.copy()
        if not self._apply(seg, m):
            return
        self.qd = (self.q - q_prev) / dt_s
        finished_segment = seg.length - m.s < 1e-9
        if m.stop_accel is not None and m.sd <= 0.0:
            m.done = True
        elif finished_segment:
            m.index += 1
            m.sd = 0.0 if m.index < len(m.segments) else m.sd
            self.async_progress = m.index
            if m.index >= len(m.segments):
                m.done = True
        if m.done:
            self.qd[:] = 0.0
            self._end_async()

    def _apply(self, seg: Segment, m: PathMotion) -> bool:
        u = 1.0 if seg.length <= 0.0 else m.s / seg.length
        assert seg.start is not None
        if seg.kind == "joint":
            self.q = seg.start + u * (seg.goal - seg.start)
            return True
        goal = np.eye(4)
        phi = ur5.rotation_error(seg.goal[:3, :3], seg.start[:3, :3])
        goal[:3, :3] = ur5.rotation_exp(u * phi) @ seg.start[:3, :3]
        goal[:3, 3] = seg.start[:3, 3] + u * (seg.goal[:3, 3] - seg.start[:3, 3])
        q = ur5.ik(goal, self.q, self.params, self.tcp_offset)
        if q is None or float(np.max(np.abs(q - self.q))) > 0.5:
            self.log("script error: movel: inverse kinematics failed on the line; "
                     "program stopped")
            self.runtime_state = RUNTIME_STOPPED
            m.done, m.error = True, "ik"
            self.qd[:] = 0.0
            self._end_async()
            return False
        self.q = q
        return True

    # --- outputs ------------------------------------------------------------------------------
    def output(self, name: str) -> object:
        """Value of an RTDE output variable (0 / zeros for the ones not modelled)."""
        if name in ("actual_q", "target_q"):
            return list(self.q)
        if name in ("actual_qd", "target_qd"):
            return list(self.qd)
        if name in ("actual_TCP_pose", "target_TCP_pose"):
            return self.tcp_pose()
        if name in ("actual_TCP_speed", "target_TCP_speed"):
            return list(self.tcp_speed)
        if name == "timestamp":
            return self.time_s
        if name == "robot_mode":
            return self.robot_mode
        if name == "safety_mode" or name == "safety_status":
            return self.safety_mode
        if name == "runtime_state":
            return self.runtime_state
        if name == "robot_status_bits":
            return self.robot_status_bits()
        if name == "safety_status_bits":
            return self.safety_status_bits()
        if name == "actual_digital_output_bits":
            return self.digital_out
        if name == "speed_scaling":
            return 1.0
        if name == "target_speed_fraction":
            return self.speed_slider
        if name == "payload":
            return self.payload_kg
        if name == "joint_mode":
            return [253] * 6
        if name.startswith("output_int_register_"):
            return self.out_int.get(int(name.rsplit("_", 1)[1]), 0)
        if name.startswith("output_double_register_"):
            return self.out_double.get(int(name.rsplit("_", 1)[1]), 0.0)
        if name.startswith("input_int_register_"):
            return self.in_int.get(int(name.rsplit("_", 1)[1]), 0)
        if name.startswith("input_double_register_"):
            return self.in_double.get(int(name.rsplit("_", 1)[1]), 0.0)
        return None
