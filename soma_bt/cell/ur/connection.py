"""The link to the robot controller: ur_rtde's interfaces live in a child process.

Why a child process: ur_rtde's calls can block while holding the GIL. The constructors block
for ever on a controller that accepts and never answers; a command blocks up to 300 s while it
waits for the control script's `done`; a lost connection makes the control interface retry in
the background. A thread cannot bound any of that (it never gets the GIL back), a process can:
the parent talks to the child over a pipe with a deadline on every call and kills it when the
deadline passes. So the executive never hangs on the robot, whatever the controller does.

The child owns `RTDEReceiveInterface`, `RTDEControlInterface` (which uploads ur_rtde's control
script over port 30003) and, for a tool-output gripper, `RTDEIOInterface`. Between requests it:
- kicks the controller-side RTDE watchdog (`setWatchdog` / `kickWatchdog`): when the child
  itself hangs or dies, the controller stops the program within `watchdog_s`;
- runs the executive watchdog: while the arm moves, a parent silent for more than
  `watchdog_s` (the executive stalled) gets the robot stopped (`stopL`) and the fact reported;
- stops the robot and exits when the parent goes away.
It ignores SIGINT and SIGTERM (a Ctrl-C reaches the whole process group): the parent stops the
arm through it first.
Every command is preceded by an `isConnected()` check. A request answers with a
`RobotSnapshot`-shaped dict or a value, or an error string; the parent decides what is a fault.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

from soma_bt.cell.base import CellFault
from soma_bt.cell.ur.watchdog import ExecutiveWatchdog, KickTimer

RECEIVE_VARIABLES = ["timestamp", "actual_q", "actual_qd", "actual_TCP_pose", "actual_TCP_speed",
                     "robot_mode", "safety_mode", "safety_status_bits", "runtime_state",
                     "robot_status_bits", "actual_digital_output_bits", "target_speed_fraction"]
SAFETY_MODES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY",
                5: "SAFEGUARD_STOP", 6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP",
                8: "VIOLATION", 9: "FAULT", 10: "VALIDATE_JOINT_ID", 11: "UNDEFINED_SAFETY_MODE",
                12: "AUTOMATIC_MODE_SAFEGUARD_STOP", 13: "SYSTEM_THREE_POSITION_ENABLING_STOP"}
RUNTIME_PLAYING = 2
STOP_ACCEL_MPS2 = 10.0   # stopL deceleration, ur_rtde's default (the cell raises it to its
                         # strike acceleration cap: UrCell.stop_accel_mps2)


@dataclass
class LinkOptions:
    """What the child needs to connect and to guard the robot."""

    host: str
    frequency_hz: float = 125.0
    connect_timeout_s: float = 5.0
    command_timeout_s: float = 1.0
    watchdog_s: float = 0.5
    tcp_offset_pose: list[float] | None = None
    tool_io: bool = False
    stop_accel_mps2: float = STOP_ACCEL_MPS2
    """stopL deceleration of the watchdog and of the shutdown (the cell's stop deceleration)."""


@dataclass
class RobotSnapshot:
    """The robot's state as the receive interface last reported it (SI units, base frame).

    `stale_s`: wall time since the controller's timestamp last advanced. `watchdog`: set when
    the child stopped the robot because the executive stalled. `async_progress`: ur_rtde's
    getAsyncOperationProgress (>= 0 while an asynchronous move runs, < 0 when none runs).
    `speed_slider`: the teach pendant's speed slider (getTargetSpeedFraction, 0-1): every move
    runs at that fraction of its commanded speed.
    """

    connected: bool
    controller_time_s: float = 0.0
    stale_s: float = 0.0
    q: list[float] = field(default_factory=lambda: [0.0] * 6)
    qd: list[float] = field(default_factory=lambda: [0.0] * 6)
    tcp_pose: list[float] = field(default_factory=lambda: [0.0] * 6)
    tcp_speed: list[float] = field(default_factory=lambda: [0.0] * 6)
    robot_mode: int = -1
    safety_mode: int = 1
    protective_stopped: bool = False
    emergency_stopped: bool = False
    runtime_state: int = 0
    digital_out_bits: int = 0
    async_progress: int = -1
    watchdog: str | None = None
    speed_slider: float = 1.0

    @property
    def safety_name(self) -> str:
        """Name of the safety mode."""
        return SAFETY_MODES.get(self.safety_mode, f"safety mode {self.safety_mode}")

    @property
    def moving(self) -> bool:
        """An asynchronous move is running or a joint still turns."""
        return self.async_progress >= 0 or max(abs(v) for v in self.qd) > 1e-3


class _Child:
    """The child process side (runs in the child only)."""

    def __init__(self, conn: Connection, opts: LinkOptions) -> None:
        import rtde_control
        import rtde_receive

        self.conn = conn
        self.opts = opts
        self.recv = rtde_receive.RTDEReceiveInterface(opts.host, opts.frequency_hz,
                                                      RECEIVE_VARIABLES)
        self.ctrl = rtde_control.RTDEControlInterface(opts.host, opts.frequency_hz)
        self.io = None
        if opts.tool_io:
            import rtde_io

            self.io = rtde_io.RTDEIOInterface(opts.host)
        if opts.tcp_offset_pose is not None:
            self.ctrl.setTcp(list(opts.tcp_offset_pose))
        self.ctrl.setWatchdog(1.0 / opts.watchdog_s)
        self.last_ts = -1.0
        self.last_change = time.monotonic()
        self.executive = ExecutiveWatchdog(opts.watchdog_s, time.monotonic())
        self.kicks = KickTimer(min(0.1, opts.watchdog_s / 4))

    # --- guards ---------------------------------------------------------------------------
    def connected(self) -> bool:
        return bool(self.recv.isConnected() and self.ctrl.isConnected())

    def refresh(self) -> bool:
        """Note whether the controller's timestamp advanced; False when disconnected."""
        if not self.connected():
            return False
        ts = float(self.recv.getTimestamp())
        if ts != self.last_ts:
            self.last_ts, self.last_change = ts, time.monotonic()
        return True

    def snapshot(self) -> RobotSnapshot:
        if not self.refresh():
            return RobotSnapshot(False, stale_s=time.monotonic() - self.last_change,
                                 watchdog=self.executive.tripped)
        return RobotSnapshot(
            True, self.last_ts, time.monotonic() - self.last_change,
            list(self.recv.getActualQ()), list(self.recv.getActualQd()),
            list(self.recv.getActualTCPPose()), list(self.recv.getActualTCPSpeed()),
            int(self.recv.getRobotMode()), int(self.recv.getSafetyMode()),
            bool(self.recv.isProtectiveStopped()), bool(self.recv.isEmergencyStopped()),
            int(self.recv.getRuntimeState()), int(self.recv.getActualDigitalOutputBits()),
            int(self.ctrl.getAsyncOperationProgress()), self.executive.tripped,
            float(self.recv.getTargetSpeedFraction()))

    def healthy(self) -> bool:
        """Connected, fresh and the control script playing: commands may be sent."""
        return (self.refresh() and time.monotonic() - self.last_change
                < self.opts.command_timeout_s
                and int(self.recv.getRuntimeState()) == RUNTIME_PLAYING)

    def housekeeping(self) -> None:
        now = time.monotonic()
        if not self.healthy():
            return
        if self.kicks.due(now):
            self.ctrl.kickWatchdog()
        if now - self.executive.last_heard_s > self.executive.limit_s and \
                self.executive.check(now, self.snapshot().moving):
            self.ctrl.stopL(self.opts.stop_accel_mps2, True)

    # --- requests ---------------------------------------------------------------------------
    def command(self, name: str, args: tuple) -> Any:
        if name == "state":
            return self.snapshot()
        if not self.connected():
            raise RuntimeError(f"{name}: not connected to the controller (isConnected() false)")
        if name in ("moveL", "moveJ"):
            self.executive.reset()
            return bool(getattr(self.ctrl, name)(*args))
        if name in ("stopL", "stopJ"):
            if int(self.recv.getRuntimeState()) != RUNTIME_PLAYING:
                return False                  # nothing runs that could move the arm
            getattr(self.ctrl, name)(*args)
            return True
        if name == "stopScript":
            if int(self.recv.getRuntimeState()) == RUNTIME_PLAYING:
                self.ctrl.stopScript()
            return True
        if name == "setToolDigitalOut":
            if self.io is None:
                raise RuntimeError("setToolDigitalOut: no IO interface (gripper is not tool_io)")
            return bool(self.io.setToolDigitalOut(*args))
        raise RuntimeError(f"unknown request {name!r}")

    def serve(self) -> None:
        period = max(0.002, min(0.01, self.opts.watchdog_s / 10))
        ppid = os.getppid()
        while True:
            try:
                ready = self.conn.poll(period)
                message = self.conn.recv() if ready else None
            except (EOFError, OSError):
                message = ("close", 0, ())
            if message is None:
                if os.getppid() != ppid:
                    message = ("close", 0, ())
                else:
                    self.housekeeping()
                    continue
            name, seq, args = message
            self.executive.heard(time.monotonic())
            if name == "close":
                self.shutdown()
                return
            try:
                reply: tuple = (seq, True, self.command(name, args))
            except Exception as exc:  # noqa: BLE001 - every failure goes back to the parent
                reply = (seq, False, f"{type(exc).__name__}: {exc}")
            try:
                self.conn.send(reply)
            except (BrokenPipeError, OSError):
                self.shutdown()
                return
            self.housekeeping()

    def shutdown(self) -> None:
        """Stop the arm and the control script; leave without the slow destructors."""
        try:
            if self.connected() and int(self.recv.getRuntimeState()) == RUNTIME_PLAYING:
                self.ctrl.stopL(self.opts.stop_accel_mps2, True)
                self.ctrl.stopScript()
        finally:
            os._exit(0)


def _child_main(conn: Connection) -> None:
    """Entry point of the child: read the options, connect, report, serve.

    The child ignores SIGINT and SIGTERM: a terminal's Ctrl-C reaches the whole foreground
    process group, and a supervisor may signal every process of the run, but the child must
    live until the parent has stopped the arm through it (the parent decides what a signal
    means). It still leaves, stopping the arm, when the parent closes it or goes away."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        opts = conn.recv()
        child = _Child(conn, opts)
    except Exception as exc:  # noqa: BLE001 - report why the connection failed
        conn.send(("failed", f"{type(exc).__name__}: {exc}"))
        os._exit(0)
    conn.send(("ready", None))
    child.serve()


class UrLink:
    """The parent side: connect with a deadline, call with deadlines, kill when stuck."""

    def __init__(self, opts: LinkOptions) -> None:
        self.opts = opts
        self._proc: Any = None
        self._conn: Connection | None = None
        self._seq = 0
        self.dead: str | None = None

    def open(self) -> None:
        """Connect within `connect_timeout_s` or raise CellFault (the child is killed).

        The child is `python -m soma_bt.cell.ur.connection FD` on one end of a socket pair
        (not multiprocessing's spawn, which would re-import the caller's __main__)."""
        mine, theirs = socket.socketpair()
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "soma_bt.cell.ur.connection", str(theirs.fileno())],
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL)
        finally:
            theirs.close()
        parent = Connection(mine.detach())
        self._conn = parent
        parent.send(self.opts)
        host, limit = self.opts.host, self.opts.connect_timeout_s
        try:
            got = parent.poll(limit)
            message = parent.recv() if got else None
        except (EOFError, OSError):
            message = ("failed", "the connection process died")
        if message is None:
            self.kill(f"connect: the controller at {host} did not answer within {limit:g} s "
                      "(connect_timeout_s)")
            raise CellFault(f"robot: {self.dead}")
        if message[0] != "ready":
            self.kill(f"connect to {host}: {message[1]}")
            raise CellFault(f"robot: {self.dead}")

    def call(self, name: str, *args: Any, timeout_s: float | None = None) -> Any:
        """One request; raises CellFault when the child errs, dies or misses the deadline."""
        if self.dead is not None or self._conn is None:
            raise CellFault(f"robot: {self.dead or 'not connected'}")
        limit = self.opts.command_timeout_s if timeout_s is None else timeout_s
        self._seq += 1
        seq = self._seq
        try:
            self._conn.send((name, seq, args))
            deadline = time.monotonic() + limit
            while True:
                left = deadline - time.monotonic()
                if left <= 0 or not self._conn.poll(left):
                    self.kill(f"the controller link did not answer {name} within {limit:g} s "
                              "(command_timeout_s): controller silent or link stuck")
                    raise CellFault(f"robot: {self.dead}")
                got_seq, ok, value = self._conn.recv()
                if got_seq == seq:
                    break
        except (EOFError, OSError, BrokenPipeError) as exc:
            self.kill(f"the controller link process died ({type(exc).__name__})")
            raise CellFault(f"robot: {self.dead}") from exc
        if not ok:
            raise CellFault(f"robot: {name}: {value}")
        return value

    def state(self) -> RobotSnapshot:
        """The current snapshot (deadline: command_timeout_s)."""
        snapshot = self.call("state")
        assert isinstance(snapshot, RobotSnapshot)
        return snapshot

    def kill(self, reason: str) -> None:
        """Give up the link: kill the child now."""
        self.dead = self.dead or reason
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait(timeout=2.0)
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def close(self, timeout_s: float = 3.0) -> None:
        """Ask the child to stop the robot and leave; kill it if it does not."""
        if self._conn is not None and self.dead is None:
            with contextlib.suppress(OSError):               # the child is gone already
                self._conn.send(("close", 0, ()))
        if self._proc is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):   # then kill() below
                self._proc.wait(timeout=timeout_s)
        self.kill(self.dead or "closed")

    @property
    def alive(self) -> bool:
        """The child runs and no deadline was missed."""
        return self.dead is None and self._proc is not None and self._proc.poll() is None


def expected_move_time_s(distance: float, speed: float, accel: float) -> float:
    """Duration of a rest-to-rest trapezoidal move (any unit)."""
    if distance <= 0.0 or speed <= 0.0 or accel <= 0.0:
        return 0.0
    if distance >= speed**2 / accel:
        return distance / speed + speed / accel
    return 2.0 * math.sqrt(distance / accel)


if __name__ == "__main__":
    # Run the module under its own name, so that what it sends unpickles in the parent.
    from soma_bt.cell.ur import connection

    connection._child_main(Connection(int(sys.argv[1])))
