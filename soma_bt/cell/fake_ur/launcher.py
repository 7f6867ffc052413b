"""Start and drive the fake UR controller as a subprocess (tests, demos).

    with FakeUr(inject=["protective_stop@3"]) as fake:
        ...                                   # ur_rtde clients talk to 127.0.0.1
        fake.inject("silent")                 # or trigger a fault now
"""

from __future__ import annotations

import os
import selectors
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from soma_bt.cell.fake_ur.__main__ import READY_LINE
from soma_bt.cell.fake_ur.server import (
    DASHBOARD_PORT,
    GRIPPER_PORT,
    LOOPBACK,
    RTDE_PORT,
    SCRIPT_PORT,
)

STANDARD_PORTS = {"RTDE": RTDE_PORT, "dashboard": DASHBOARD_PORT, "script": SCRIPT_PORT}


class FakeUrError(RuntimeError):
    """The fake controller did not start or does not answer."""


def free_ports(count: int) -> list[int]:
    """Ports the OS reports free on 127.0.0.1 now (for fakes off the standard ports)."""
    sockets, ports = [], []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind((LOOPBACK, 0))
            sockets.append(s)
            ports.append(s.getsockname()[1])
    finally:
        for s in sockets:
            s.close()
    return ports


def busy_ports(ports: dict[str, int] | None = None) -> list[str]:
    """Which of the ports cannot be bound on 127.0.0.1 now ("RTDE 30004", ...)."""
    busy = []
    for name, port in (ports or STANDARD_PORTS).items():
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((LOOPBACK, port))
            except OSError:
                busy.append(f"{name} {port}")
    return busy


@dataclass
class FakeUr:
    """A fake controller subprocess on 127.0.0.1; exits with its parent or its lifetime.

    Its stderr goes to a temporary log file (`log()`), removed by `stop()` unless
    `keep_log` is set: a test suite starts hundreds of fakes.
    """

    inject: list[str] = field(default_factory=list)
    rtde_port: int = RTDE_PORT
    dashboard_port: int = DASHBOARD_PORT
    script_port: int = SCRIPT_PORT
    gripper_port: int = GRIPPER_PORT
    initial_q: list[float] | None = None
    max_lifetime_s: float = 300.0
    time_scale: float = 1.0
    verbose: bool = False
    keep_log: bool = False
    process: subprocess.Popen | None = None
    log_path: Path | None = None

    def start(self, timeout_s: float = 10.0) -> FakeUr:
        """Launch it and wait until it listens; raises FakeUrError."""
        fd, name = tempfile.mkstemp(prefix="fake-ur-", suffix=".log")
        os.close(fd)
        self.log_path = Path(name)
        cmd = [sys.executable, "-m", "soma_bt.cell.fake_ur", "--parent-pid", str(os.getpid()),
               "--max-lifetime-s", str(self.max_lifetime_s),
               "--rtde-port", str(self.rtde_port), "--dashboard-port", str(self.dashboard_port),
               "--script-port", str(self.script_port), "--gripper-port", str(self.gripper_port),
               "--time-scale", str(self.time_scale)]
        for item in self.inject:
            cmd += ["--inject", item]
        if self.initial_q is not None:
            cmd += ["--initial-q", *(str(v) for v in self.initial_q)]
        if self.verbose:
            cmd.append("--verbose")
        with open(self.log_path, "w", encoding="utf-8") as log:
            self.process = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log,
                                            stdin=subprocess.DEVNULL, text=True)
        assert self.process.stdout is not None
        selector = selectors.DefaultSelector()
        selector.register(self.process.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + timeout_s
        try:
            while time.monotonic() < deadline:
                if selector.select(timeout=0.05):
                    line = self.process.stdout.readline()
                    if line.startswith(READY_LINE):
                        return self
                    if not line:
                        break
                if self.process.poll() is not None:
                    break
        finally:
            selector.close()
        self.stop(keep_log=True)
        text = self.log()
        self._remove_log()
        raise FakeUrError(f"fake UR controller did not start: {text}")

    def log(self) -> str:
        """What the fake wrote on stderr so far."""
        if self.log_path is None or not self.log_path.exists():
            return ""
        return self.log_path.read_text(encoding="utf-8", errors="replace")

    @classmethod
    def off_standard_ports(cls, **kwargs: object) -> FakeUr:
        """A fake on four free ports (raw-protocol and gripper tests; ur_rtde cannot use it)."""
        rtde, dashboard, script, gripper = free_ports(4)
        return cls(rtde_port=rtde, dashboard_port=dashboard, script_port=script,
                   gripper_port=gripper, **kwargs)  # type: ignore[arg-type]

    def dashboard(self, command: str, timeout_s: float = 2.0) -> str:
        """Send one dashboard command and return the answer line."""
        with socket.create_connection((LOOPBACK, self.dashboard_port), timeout=timeout_s) as s:
            f = s.makefile("rw", encoding="utf-8", newline="\n")
            f.readline()
            f.write(command + "\n")
            f.flush()
            return f.readline().strip()

    def inject_now(self, kind: str) -> str:
        """Trigger a fault now (protective_stop, estop, drop, silent)."""
        return self.dashboard(f"fake inject {kind}")

    @property
    def running(self) -> bool:
        """The subprocess is alive."""
        return self.process is not None and self.process.poll() is None

    def stop(self, keep_log: bool | None = None) -> None:
        """Terminate it (kill after 2 s); remove its log unless kept."""
        if self.process is None:
            return
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=2.0)
        if self.process.stdout is not None:
            self.process.stdout.close()
        if not (self.keep_log if keep_log is None else keep_log):
            self._remove_log()

    def _remove_log(self) -> None:
        if self.log_path is not None:
            self.log_path.unlink(missing_ok=True)

    def __enter__(self) -> FakeUr:
        return self.start() if self.process is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()
