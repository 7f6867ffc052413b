"""The real cell's gripper behind one small interface, two implementations.

- `RobotiqGripper`: a Robotiq 2F-85 through the Robotiq URCap's socket server on the robot
  (port 63352): `SET ACT 0` resets (wait for `STA 0`), `SET ACT 1` activates (wait for
  `STA 3`), `SET POS n SPE s FOR f GTO 1` moves (n: 0 open ... 255 closed), `GET OBJ` tells
  moving (0) / stopped on an object (1 opening, 2 closing) / at the requested position (3),
  `GET POS` the position, `GET PRE` the echo of the request. The fingers do not travel over
  the whole 0 ... 255 (a 2F-85 reads about 3 fully open and 230 fully closed), so activation
  measures the travel once (fully open, fully closed on nothing, open again) and openings in
  metres map linearly onto it. The socket is plain Python with timeouts: it cannot hang the
  executive.
- `ToolIoGripper`: a gripper switched by one tool digital output (through ur_rtde's
  RTDEIOInterface in the link process): no feedback but the output bit itself, a fixed
  actuation time, no object detection.

`command()` starts a move and returns at once, at the gripper's speed or, for a grasp, at the
finger speed it is given (`GripperGeometry.grasp_speed_mps`: slower shoves the piece less as
the first pad reaches it); `reading()` says whether it still moves.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from soma_bt.cell.base import CellFault

ROBOTIQ_MIN_FORCE_N, ROBOTIQ_MAX_FORCE_N = 20.0, 235.0   # 2F-85: 20 ... 235 N over FOR 0 ... 255
ROBOTIQ_MIN_SPEED_MPS, ROBOTIQ_MAX_SPEED_MPS = 0.02, 0.15  # 2F-85: 20 ... 150 mm/s, SPE 0 ... 255
ROBOTIQ_MIN_TRAVEL = 100         # calibrated open ... closed span below this: not a 2F-85
TOOL_IO_ACTUATION_S = 0.6        # a pneumatic / electric gripper switched by a tool output
TOOL_OUTPUT_BIT = 16             # actual_digital_output_bits: tool outputs from bit 16


@dataclass
class GripperReading:
    """What the gripper says now: still moving, its opening (None: unknown), whether it stopped
    on an object (None: it cannot tell)."""

    moving: bool
    opening_m: float | None
    object_detected: bool | None


class Gripper(Protocol):
    """The gripper interface of the `ur` backend."""

    name: str

    def activate(self, timeout_s: float) -> None:
        """Make the gripper ready (raises CellFault)."""
        ...

    def command(self, opening_m: float, speed_mps: float | None = None) -> None:
        """Start moving the fingers to an opening (0 = closed), each at `speed_mps` where the
        gripper can be told (default: its configured speed); returns at once."""
        ...

    def reading(self) -> GripperReading:
        """The current state (raises CellFault when the gripper does not answer)."""
        ...

    def close(self) -> None:
        """Release the connection."""
        ...


class RobotiqGripper:
    """Robotiq 2F-85 through the URCap socket (see the module docstring)."""

    name = "robotiq"

    def __init__(self, host: str, port: int, stroke_m: float, force_n: float,
                 timeout_s: float = 1.0, speed: int = 255) -> None:
        self.host, self.port, self.stroke_m = host, port, stroke_m
        self.timeout_s = timeout_s
        self.speed = max(0, min(255, speed))
        self.force = force_register(force_n)
        self.open_position, self.closed_position = 0, 255    # until `activate` measures them
        self._sock: socket.socket | None = None
        self._requested: int | None = None
        self._commanded_at = 0.0

    def _connect(self) -> socket.socket:
        if self._sock is None:
            try:
                self._sock = socket.create_connection((self.host, self.port),
                                                      timeout=self.timeout_s)
            except OSError as exc:
                raise CellFault(f"gripper: cannot reach the Robotiq URCap at {self.host}:"
                                f"{self.port}: {exc}") from exc
            self._sock.settimeout(self.timeout_s)
        return self._sock

    def _request(self, line: str) -> str:
        sock = self._connect()
        try:
            sock.sendall((line + "\n").encode("ascii"))
            data = sock.recv(1024)
        except OSError as exc:
            self.close()
            raise CellFault(f"gripper: {line!r} not answered within {self.timeout_s:g} s "
                            f"({type(exc).__name__})") from exc
        if not data:
            self.close()
            raise CellFault(f"gripper: the URCap closed the connection on {line!r}")
        return data.decode("ascii", "replace").strip()

    def _set(self, **values: int) -> None:
        line = "SET " + " ".join(f"{k} {v}" for k, v in values.items())
        answer = self._request(line)
        if answer != "ack":
            raise CellFault(f"gripper: {line!r} answered {answer!r} instead of 'ack'")

    def get(self, name: str) -> int:
        """One variable (ACT, STA, POS, PRE, OBJ, FLT ...)."""
        answer = self._request(f"GET {name}")
        words = answer.split()
        if len(words) < 2 or words[0] != name:
            raise CellFault(f"gripper: 'GET {name}' answered {answer!r}")
        try:
            return int(words[1])
        except ValueError as exc:
            raise CellFault(f"gripper: 'GET {name}' answered {answer!r}") from exc

    def activate(self, timeout_s: float) -> None:
        """Reset and activate unless already active (STA 3), then measure the travel.

        The reset waits for STA 0 before `SET ACT 1`: the gripper activates on a rising rACT
        edge, and an ACT 0 overwritten by ACT 1 before the URCap wrote it never resets it."""
        if self.get("STA") != 3:
            self._set(ACT=0)
            self._wait_sta(0, timeout_s, "SET ACT 0")
            self._set(ACT=1)
            self._wait_sta(3, timeout_s, "SET ACT 1")
        self.calibrate(timeout_s)

    def _wait_sta(self, wanted: int, timeout_s: float, after: str) -> None:
        deadline = time.monotonic() + timeout_s
        while (sta := self.get("STA")) != wanted:
            if time.monotonic() > deadline:
                raise CellFault(f"gripper: STA {sta}, not {wanted}, {timeout_s:g} s after "
                                f"{after} (FLT {self.get('FLT')})")
            time.sleep(0.02)

    def _move_and_wait(self, position: int, timeout_s: float, what: str) -> tuple[int, int]:
        """Move to a raw position and wait until it stops: (POS, OBJ)."""
        self._set(POS=position, SPE=self.speed, FOR=self.force, GTO=1)
        deadline = time.monotonic() + timeout_s
        while self.get("PRE") != position or (obj := self.get("OBJ")) == 0:
            if time.monotonic() > deadline:
                raise CellFault(f"gripper: still moving {timeout_s:g} s into {what}")
            time.sleep(0.02)
        return self.get("POS"), obj

    def calibrate(self, timeout_s: float) -> None:
        """Measure the fingers' travel: fully open, fully closed on nothing, open again.
        Raises CellFault when something is between the fingers or the span is implausible."""
        _, obj = self._move_and_wait(0, timeout_s, "the calibration (opening)")
        closed, obj_closed = self._move_and_wait(255, timeout_s, "the calibration (closing)")
        opened, obj_open = self._move_and_wait(0, timeout_s, "the calibration (opening)")
        if (obj, obj_closed, obj_open) != (3, 3, 3):
            raise CellFault("gripper: calibration: the fingers stopped on something (OBJ "
                            f"{obj}/{obj_closed}/{obj_open}); clear the gripper and restart")
        if closed - opened < ROBOTIQ_MIN_TRAVEL:
            raise CellFault(f"gripper: calibration: travel {opened} ... {closed} is too short "
                            "for a 2F-85")
        self.open_position, self.closed_position = opened, closed
        self._requested = 0

    def position_of(self, opening_m: float) -> int:
        """Device position (open_position at the stroke ... closed_position at 0) of an
        opening."""
        fraction = min(max(opening_m / self.stroke_m, 0.0), 1.0)
        span = self.closed_position - self.open_position
        return round(self.closed_position - span * fraction)

    def opening_of(self, position: int) -> float:
        """Opening (m) of a device position, within [0, stroke]."""
        span = self.closed_position - self.open_position
        fraction = (self.closed_position - position) / span
        return self.stroke_m * min(max(fraction, 0.0), 1.0)

    def command(self, opening_m: float, speed_mps: float | None = None) -> None:
        """Move to the opening at the configured force, at `speed_mps` per finger (default:
        the configured speed register)."""
        pos = self.position_of(opening_m)
        speed = self.speed if speed_mps is None else speed_register(speed_mps)
        self._set(POS=pos, SPE=speed, FOR=self.force, GTO=1)
        self._requested, self._commanded_at = pos, time.monotonic()

    def reading(self) -> GripperReading:
        """OBJ, PRE and POS now."""
        obj = self.get("OBJ")
        pre = self.get("PRE")
        pos = self.get("POS")
        acknowledged = self._requested is None or pre == self._requested
        return GripperReading(moving=obj == 0 or not acknowledged,
                              opening_m=self.opening_of(pos),
                              object_detected=obj in (1, 2))

    def close(self) -> None:
        """Close the socket."""
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None


def _register(value: float, lo: float, hi: float) -> int:
    """A Robotiq register (0 ... 255) spanning lo ... hi linearly (clamped)."""
    return round(255 * min(max((value - lo) / (hi - lo), 0.0), 1.0))


def force_register(force_n: float) -> int:
    """FOR register (0 ... 255) of a 2F-85 grip force (20 ... 235 N; clamped)."""
    return _register(force_n, ROBOTIQ_MIN_FORCE_N, ROBOTIQ_MAX_FORCE_N)


def speed_register(speed_mps: float) -> int:
    """SPE register (0 ... 255) of a 2F-85 finger speed (0.02 ... 0.15 m/s; clamped)."""
    return _register(speed_mps, ROBOTIQ_MIN_SPEED_MPS, ROBOTIQ_MAX_SPEED_MPS)


class ToolIoGripper:
    """A gripper closed by setting one tool digital output (see the module docstring)."""

    name = "tool_io"

    def __init__(self, set_output: Callable[[int, bool], object],
                 read_output_bits: Callable[[], int], output: int, stroke_m: float,
                 actuation_s: float = TOOL_IO_ACTUATION_S) -> None:
        self._set_output = set_output
        self._read_bits = read_output_bits
        self.output, self.stroke_m, self.actuation_s = output, stroke_m, actuation_s
        self._level: bool | None = None
        self._commanded_at = 0.0

    def activate(self, timeout_s: float) -> None:
        """Nothing to activate; the output must be readable."""
        self._read_bits()

    def command(self, opening_m: float, speed_mps: float | None = None) -> None:
        """Close (output high) for an opening below half the stroke, else open (low); at the
        gripper's own speed (an output cannot set one: `speed_mps` is not used)."""
        level = opening_m < self.stroke_m / 2.0
        if self._set_output(self.output, level) is False:
            raise CellFault(f"gripper: setting tool output {self.output} failed")
        self._level, self._commanded_at = level, time.monotonic()

    def reading(self) -> GripperReading:
        """Moving until the output reads back and the actuation time has passed."""
        if self._level is None:
            return GripperReading(False, None, None)
        bit = bool((self._read_bits() >> (TOOL_OUTPUT_BIT + self.output)) & 1)
        settled = bit == self._level and \
            time.monotonic() - self._commanded_at >= self.actuation_s
        return GripperReading(not settled, 0.0 if self._level else self.stroke_m, None)

    def close(self) -> None:
        """Forget the commanded state (the IO interface itself lives in the link)."""
        self._level = None
