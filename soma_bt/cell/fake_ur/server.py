"""The fake UR controller's servers on 127.0.0.1: RTDE (30004), dashboard (29999), script
upload (30003) and a Robotiq URCap gripper socket (63352), one asyncio loop stepping the robot.

Faults: `protective_stop`, `estop` (a robot emergency stop), `drop` (every connection closed,
nothing listens any more, the process exits) and `silent` (connections stay open and new ones
are accepted, but nothing is ever answered or sent again). They are scheduled with
`--inject KIND@T` (seconds after start; `silent` alone = from the start) or triggered at once by
the dashboard extension command `fake inject KIND` (not a UR command). `fake grip_object MM`
makes the gripper stop on an object MM wide when it closes (`fake grip_object none` clears
it); `fake grip_stuck` leaves the gripper half-activated (it needs a reset); `fake
speed_slider F` sets the teach pendant's speed slider to F (0 < F <= 1: every move runs at F
of its speed, reported as `target_speed_fraction`); `fake safety_mode reduced|normal` switches
the reported safety mode (the reduced limits themselves are not modelled).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from soma_bt.cell.fake_ur import rtde
from soma_bt.cell.fake_ur.robot import (
    GRIPPER_CLOSED_POSITION,
    GRIPPER_OPEN_POSITION,
    GRIPPER_STROKE_MM,
    RUNTIME_PLAYING,
    SAFETY_NORMAL,
    SAFETY_REDUCED,
    FakeRobot,
)

LOOPBACK = "127.0.0.1"
# A UR controller's ports (the fake's defaults) and the Robotiq URCap's gripper socket.
RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT, GRIPPER_PORT = 30004, 29999, 30003, 63352
CONTROLLER_VERSION = (3, 15, 7, 106331)       # a CB3 UR5 on PolyScope 3.15
POLYSCOPE_LINE = "URSoftware 3.15.7.106331 (Dec 01 2022)"
FAULT_KINDS = ("protective_stop", "estop", "drop", "silent")


@dataclass
class Injection:
    """A fault scheduled at `at_s` seconds after start."""

    kind: str
    at_s: float
    done: bool = False


def parse_injection(text: str) -> Injection:
    """`KIND@T` or `KIND` (at start); raises ValueError naming the problem."""
    kind, _, at = text.partition("@")
    if kind not in FAULT_KINDS:
        raise ValueError(f"--inject {text}: unknown fault {kind!r} (one of "
                         f"{', '.join(FAULT_KINDS)})")
    try:
        at_s = float(at) if at else 0.0
    except ValueError as exc:
        raise ValueError(f"--inject {text}: time {at!r} is not a number of seconds") from exc
    if not math.isfinite(at_s) or at_s < 0:
        raise ValueError(f"--inject {text}: time must be >= 0 s")
    return Injection(kind, at_s)


@dataclass
class FakeOptions:
    """How the fake runs (ports, step rate, lifetime, faults)."""

    rtde_port: int = RTDE_PORT
    dashboard_port: int = DASHBOARD_PORT
    script_port: int = SCRIPT_PORT
    gripper_port: int = GRIPPER_PORT
    step_hz: float = 250.0
    time_scale: float = 1.0
    max_lifetime_s: float = 600.0
    parent_pid: int | None = None
    injections: list[Injection] = field(default_factory=list)
    verbose: bool = False
    dump_script: str | None = None


class _RtdeConnection:
    """One RTDE client: its recipes and whether it has started."""

    def __init__(self, writer: asyncio.StreamWriter) -> None:
        self.writer = writer
        self.outputs: dict[int, rtde.Recipe] = {}
        self.inputs: dict[int, rtde.Recipe] = {}
        self.output: rtde.Recipe | None = None
        self.started = False
        self.next_send_s = 0.0


class FakeController:
    """The servers and the control loop (see the module docstring)."""

    def __init__(self, options: FakeOptions, robot: FakeRobot | None = None) -> None:
        self.options = options
        self.robot = robot or FakeRobot(log=self.log)
        self.robot.log = self.log
        self.silent = False
        self.dropped = False
        self.started_at = time.monotonic()
        self.rtde_clients: list[_RtdeConnection] = []
        self.writers: list[asyncio.StreamWriter] = []
        self.servers: list[asyncio.AbstractServer] = []
        self._stop = asyncio.Event()

    def log(self, message: str) -> None:
        """A line on stderr (only with --verbose, except faults)."""
        if self.options.verbose or message.isupper() or "error" in message:
            elapsed = time.monotonic() - self.started_at
            print(f"[fake-ur {elapsed:8.3f}] {message}", file=sys.stderr, flush=True)

    # --- faults ---------------------------------------------------------------------------
    def inject(self, kind: str) -> None:
        """Trigger a fault now."""
        self.log(f"INJECT {kind}")
        if kind == "protective_stop":
            self.robot.protective_stop()
        elif kind == "estop":
            self.robot.emergency_stop()
        elif kind == "silent":
            self.silent = True
        elif kind == "drop":
            self.dropped = True
            for server in self.servers:
                server.close()
            for writer in list(self.writers):
                writer.close()
            self.writers.clear()
            self.rtde_clients.clear()
            asyncio.get_running_loop().call_later(0.5, self._stop.set)

    # --- serving ------------------------------------------------------------------------------
    async def run(self, ready: Callable[[], None] | None = None) -> None:
        """Bind every port, call `ready`, run until a stop condition."""
        o = self.options
        handlers = ((o.rtde_port, self._rtde), (o.dashboard_port, self._dashboard),
                    (o.script_port, self._script), (o.gripper_port, self._gripper))
        for port, handler in handlers:
            self.servers.append(await asyncio.start_server(handler, LOOPBACK, port,
                                                           reuse_address=True))
        for inj in o.injections:                 # at start: before anyone can connect
            if inj.at_s == 0.0 and not inj.done:
                inj.done = True
                self.inject(inj.kind)
        if ready is not None:
            ready()
        loop_task = asyncio.create_task(self._control_loop())
        await self._stop.wait()
        loop_task.cancel()
        for server in self.servers:
            server.close()
        for writer in self.writers:
            writer.close()

    def _track(self, writer: asyncio.StreamWriter) -> bool:
        if self.dropped:
            writer.close()
            return False
        self.writers.append(writer)
        return True

    def _forget(self, writer: asyncio.StreamWriter) -> None:
        if writer in self.writers:
            self.writers.remove(writer)
        writer.close()

    def _send(self, writer: asyncio.StreamWriter, data: bytes) -> None:
        if not self.silent and not self.dropped and not writer.is_closing():
            writer.write(data)

    async def _rtde(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if not self._track(writer):
            return
        conn = _RtdeConnection(writer)
        self.rtde_clients.append(conn)
        try:
            with contextlib.suppress(asyncio.IncompleteReadError, ConnectionError, struct.error):
                while True:
                    size, kind = rtde.HEADER.unpack(await reader.readexactly(rtde.HEADER.size))
                    payload = await reader.readexactly(max(size - rtde.HEADER.size, 0))
                    if self.silent:
                        continue
                    self._rtde_package(conn, kind, payload)
        finally:
            if conn in self.rtde_clients:
                self.rtde_clients.remove(conn)
            self._forget(writer)

    def _rtde_package(self, conn: _RtdeConnection, kind: int, payload: bytes) -> None:
        w = conn.writer
        if kind == rtde.REQUEST_PROTOCOL_VERSION:
            version = struct.unpack(">H", payload[:2])[0] if len(payload) >= 2 else 1
            self._send(w, rtde.package(kind, bytes([1 if version in (1, 2) else 0])))
        elif kind == rtde.GET_URCONTROL_VERSION:
            self._send(w, rtde.package(kind, struct.pack(">4I", *CONTROLLER_VERSION)))
        elif kind == rtde.SETUP_OUTPUTS:
            freq = struct.unpack(">d", payload[:8])[0] if len(payload) >= 8 else 125.0
            names = rtde.split_names(payload[8:])
            types = [rtde.output_type(n) for n in names]
            recipe = rtde.Recipe(len(conn.outputs) + 1, names, types, freq)
            if recipe.valid:
                conn.outputs[recipe.recipe_id] = recipe
                conn.output = recipe
            self.log(f"output recipe {recipe.recipe_id} at {freq:g} Hz: {', '.join(names)}")
            self._send(w, rtde.package(kind, bytes([recipe.recipe_id if recipe.valid else 0])
                                       + ",".join(types).encode()))
        elif kind == rtde.SETUP_INPUTS:
            names = rtde.split_names(payload)
            types = [rtde.input_type(n) for n in names]
            recipe = rtde.Recipe(len(conn.inputs) + 1, names, types)
            if recipe.valid:
                conn.inputs[recipe.recipe_id] = recipe
            self.log(f"input recipe {recipe.recipe_id}: {', '.join(names)}")
            self._send(w, rtde.package(kind, bytes([recipe.recipe_id if recipe.valid else 0])
                                       + ",".join(types).encode()))
        elif kind == rtde.START:
            conn.started = conn.output is not None or bool(conn.inputs)
            self._send(w, rtde.package(kind, bytes([1 if conn.started else 0])))
        elif kind == rtde.PAUSE:
            conn.started = False
            self._send(w, rtde.package(kind, bytes([1])))
        elif kind == rtde.DATA_PACKAGE and payload:
            recipe = conn.inputs.get(payload[0])
            if recipe is not None:
                values = recipe.unpack(payload[1:])
                if self.options.verbose and values.get("input_int_register_0"):
                    self.log(f"data recipe {recipe.recipe_id}: {values}")
                self.robot.write_inputs(values)

    def _publish(self, now_s: float) -> None:
        for conn in list(self.rtde_clients):
            recipe = conn.output
            if not conn.started or recipe is None or now_s < conn.next_send_s:
                continue
            period = 1.0 / max(recipe.frequency_hz, 1.0)
            conn.next_send_s = max(conn.next_send_s + period, now_s)
            values = [self._value(n, t) for n, t in zip(recipe.names, recipe.types, strict=True)]
            transport = conn.writer.transport
            if transport is not None and transport.get_write_buffer_size() > 1 << 20:
                continue                    # the client does not read: do not pile up
            self._send(conn.writer, rtde.package(rtde.DATA_PACKAGE, recipe.pack(values)))

    def _value(self, name: str, kind: str) -> object:
        value = self.robot.output(name)
        if value is not None:
            return value
        fmt = rtde.TYPE_FORMATS[kind]
        count = int(fmt[:-1]) if len(fmt) > 1 else 1
        zero: object = 0.0 if fmt[-1] == "d" else (False if fmt == "?" else 0)
        return [zero] * count if count > 1 else zero

    async def _answer_lines(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                            answer: Callable[[str], str], encoding: str) -> None:
        """Send `answer(line)` for every line the client sends (nothing while silent) until it
        hangs up; then forget the connection."""
        try:
            with contextlib.suppress(ConnectionError):
                while True:
                    line = await reader.readline()
                    if not line:
                        break
                    if self.silent:
                        continue
                    self._send(writer, answer(line.decode(encoding, "replace").strip()).encode())
        finally:
            self._forget(writer)

    async def _dashboard(self, reader: asyncio.StreamReader,
                         writer: asyncio.StreamWriter) -> None:
        if not self._track(writer):
            return
        self._send(writer, b"Connected: Universal Robots Dashboard Server\n")
        await self._answer_lines(reader, writer, lambda c: self._dashboard_answer(c) + "\n",
                                 "utf-8")

    def _dashboard_answer(self, command: str) -> str:
        r = self.robot
        low = command.lower()
        if low.startswith("fake "):
            return self._fake_command(command[5:].strip())
        answers: dict[str, Callable[[], str]] = {
            "polyscopeversion": lambda: POLYSCOPE_LINE,
            "robotmode": lambda: "Robotmode: " + ("RUNNING" if r.robot_mode == 7 else "POWER_OFF"),
            "safetymode": lambda: "Safetymode: " + _safety_name(r.safety_mode),
            "safetystatus": lambda: "Safetystatus: " + _safety_name(r.safety_mode),
            "programstate": lambda: ("PLAYING" if r.runtime_state == RUNTIME_PLAYING
                                     else "STOPPED") + " rtde_control",
            "running": lambda: f"Program running: {str(r.runtime_state == 2).lower()}",
            "is in remote control": lambda: "true",
            "get serial number": lambda: "20185500001",
            "get robot model": lambda: "UR5",
            "get loaded program": lambda: "Loaded program: <unnamed>",
            "isprogramsaved": lambda: "true <unnamed>",
            "close popup": lambda: "closing popup",
            "close safety popup": lambda: "closing safety popup",
            "power on": lambda: "Powering on",
            "power off": lambda: "Powering off",
            "brake release": lambda: "Brake releasing",
            "quit": lambda: "Disconnected",
        }
        if low in answers:
            return answers[low]()
        if low == "stop":
            r.dashboard_stop()
            return "Stopped"
        if low == "pause":
            return "Pausing program"
        if low == "play":
            if r.safety_mode != 1:
                return "Failed to execute: play"
            r.runtime_state = RUNTIME_PLAYING
            return "Starting program"
        if low == "unlock protective stop":
            return ("Protective stop releasing" if r.unlock_protective_stop()
                    else "Cannot unlock protective stop until 5s after occurrence. "
                         "Always inspect cause of protective stop before unlocking")
        if low.startswith("popup"):
            return "showing popup"
        if low.startswith("addtolog"):
            return "Added log message"
        if low.startswith("load "):
            return f"Loading program: {command[5:]}"
        return f"could not understand: '{command}'"

    def _fake_command(self, command: str) -> str:
        words = command.split()
        if len(words) == 2 and words[0] == "inject" and words[1] in FAULT_KINDS:
            # After the answer has been written: a silent fake would never send it.
            asyncio.get_running_loop().call_soon(self.inject, words[1])
            return f"injected {words[1]}"
        if len(words) == 2 and words[0] == "grip_object":
            g = self.robot.gripper
            if words[1] == "none":
                g.object_position = None
                return "no object"
            try:
                width_mm = float(words[1])
            except ValueError:
                return f"could not understand: '{command}'"
            travel = GRIPPER_CLOSED_POSITION - GRIPPER_OPEN_POSITION
            g.object_position = int(round(GRIPPER_CLOSED_POSITION
                                          - travel * width_mm / GRIPPER_STROKE_MM))
            return f"object {width_mm:g} mm"
        if len(words) == 2 and words[0] == "safety_mode" and words[1] in ("normal", "reduced"):
            if self.robot.safety_mode not in (SAFETY_NORMAL, SAFETY_REDUCED):
                return f"safety mode {_safety_name(self.robot.safety_mode)}: unlock it first"
            self.robot.safety_mode = SAFETY_REDUCED if words[1] == "reduced" else SAFETY_NORMAL
            return f"safety mode {words[1]}"
        if len(words) == 2 and words[0] == "speed_slider":
            try:
                fraction = float(words[1])
            except ValueError:
                return f"could not understand: '{command}'"
            if not 0.0 < fraction <= 1.0:
                return f"speed slider {fraction:g}: must be in (0, 1]"
            self.robot.speed_slider = fraction
            return f"speed slider {fraction:g}"
        if words == ["grip_stuck"]:
            # A gripper left half-activated (rACT 1, STA 1): only a reset (ACT 0, wait for
            # STA 0) and a new rising rACT edge activate it.
            g = self.robot.gripper
            g.act, g.sta, g.activate_at_s, g.gto = 1, 1, None, 0
            return "gripper stuck activating"
        if words == ["state"]:
            tcp = ",".join(f"{v:.5f}" for v in self.robot.tcp_pose())
            q = ",".join(f"{v:.5f}" for v in self.robot.q)
            return (f"q={q} tcp={tcp} safety={self.robot.safety_mode} "
                    f"runtime={self.robot.runtime_state} do={self.robot.digital_out} "
                    f"commands={len(self.robot.commands)} stop_accel={self.robot.last_stop_accel} "
                    f"last={','.join(str(c) for c in self.robot.commands[-5:])}")
        return f"could not understand: 'fake {command}'"

    async def _script(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if not self._track(writer):
            return
        buffer = ""
        try:
            with contextlib.suppress(ConnectionError):
                while True:
                    chunk = await reader.read(65536)
                    if not chunk:
                        break
                    if self.silent:
                        continue
                    buffer += chunk.decode("utf-8", "replace")
                    buffer = self._take_programs(buffer)
        finally:
            self._forget(writer)

    def _take_programs(self, buffer: str) -> str:
        """Start every complete top-level program (`def`/`sec` ... `end`) in the buffer."""
        while True:
            lines = buffer.split("\n")
            start = next((i for i, ln in enumerate(lines)
                          if ln.startswith(("def ", "sec "))), None)
            if start is None:
                return buffer if len(buffer) < 1 << 20 else ""
            end = next((i for i in range(start + 1, len(lines))
                        if lines[i].rstrip("\r") == "end" and i < len(lines) - 1), None)
            if end is None:
                return "\n".join(lines[start:])
            program = "\n".join(lines[start:end + 1]) + "\n"
            if self.options.dump_script:
                with open(self.options.dump_script, "w", encoding="utf-8") as f:
                    f.write(program)
            self.robot.upload_script(program)
            buffer = "\n".join(lines[end + 1:])

    async def _gripper(self, reader: asyncio.StreamReader,
                       writer: asyncio.StreamWriter) -> None:
        if not self._track(writer):
            return
        await self._answer_lines(reader, writer, self._gripper_answer, "ascii")

    def _gripper_answer(self, command: str) -> str:
        g = self.robot.gripper
        words = command.split()
        if len(words) == 2 and words[0] == "GET":
            values = {"ACT": g.act, "GTO": g.gto, "STA": g.sta, "PRE": g.pos_request,
                      "POS": int(round(g.position)), "OBJ": g.obj, "FLT": 0,
                      "SPE": g.speed, "FOR": g.force}
            return f"{words[1]} {values.get(words[1], 0)}\n"
        if len(words) >= 3 and words[0] == "SET" and len(words) % 2 == 1:
            for name, value in zip(words[1::2], words[2::2], strict=True):
                try:
                    v = int(value)
                except ValueError:
                    return "?"
                if name == "ACT":
                    g.set_act(v, self.robot.time_s)
                elif name == "GTO":
                    g.gto = v
                elif name == "POS":
                    g.pos_request = max(0, min(255, v))
                    g.obj = 0 if g.sta == 3 else g.obj
                elif name == "SPE":
                    g.speed = max(0, min(255, v))
                elif name == "FOR":
                    g.force = max(0, min(255, v))
            return "ack"
        return "?"

    # --- the control loop -------------------------------------------------------------------
    async def _control_loop(self) -> None:
        dt = 1.0 / self.options.step_hz
        next_t = time.monotonic()
        ppid = os.getppid()
        last_parent_check = 0.0
        while True:
            next_t += dt
            delay = next_t - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            elif delay < -0.1:
                next_t = time.monotonic()        # fell behind: do not try to catch up
            elapsed = time.monotonic() - self.started_at
            for inj in self.options.injections:
                if not inj.done and elapsed >= inj.at_s:
                    inj.done = True
                    self.inject(inj.kind)
            if not self.silent:
                self.robot.step(dt * self.options.time_scale)
                self._publish(time.monotonic() - self.started_at)
            if elapsed - last_parent_check > 0.25:
                last_parent_check = elapsed
                if self._orphaned(ppid) or elapsed > self.options.max_lifetime_s:
                    self.log("parent gone or lifetime over: exiting")
                    self._stop.set()
                    return

    def _orphaned(self, ppid: int) -> bool:
        if os.getppid() != ppid:
            return True
        pid = self.options.parent_pid
        if pid is None:
            return False
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        except PermissionError:
            return False
        return False


def _safety_name(mode: int) -> str:
    names = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY",
             5: "SAFEGUARD_STOP", 6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP",
             8: "VIOLATION", 9: "FAULT"}
    return names.get(mode, str(mode))
