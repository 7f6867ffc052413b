"""The fake UR controller: the raw RTDE protocol (on free ports) and the unmodified ur_rtde
clients (on the standard ports, which they cannot change; skipped when those are busy)."""

from __future__ import annotations

import math
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
from test_ur_helpers import skip_if_ports_busy

from soma_bt.cell.fake_ur import rtde
from soma_bt.cell.fake_ur.launcher import FakeUr, FakeUrError
from soma_bt.cell.fake_ur.robot import FakeRobot
from soma_bt.robot import ur5

# These tests talk to the fake UR controller in real time on the standard UR ports
# (ur_rtde cannot change them): `make test` runs them alone, one at a time.
pytestmark = pytest.mark.realtime

HOST = "127.0.0.1"


def _standard_fake(**kwargs: object) -> FakeUr:
    skip_if_ports_busy()
    return FakeUr(**kwargs).start()  # type: ignore[arg-type]


@pytest.fixture
def fake():
    f = _standard_fake(time_scale=2.0)
    yield f
    f.stop()


class RawRtde:
    """A minimal RTDE client written from the protocol (no ur_rtde)."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection((HOST, port), timeout=2.0)

    def send(self, kind: int, payload: bytes = b"") -> None:
        self.sock.sendall(rtde.package(kind, payload))

    def receive(self) -> tuple[int, bytes]:
        head = self._exactly(3)
        size, kind = struct.unpack(">HB", head)
        return kind, self._exactly(size - 3)

    def _exactly(self, n: int) -> bytes:
        data = b""
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            assert chunk, "connection closed"
            data += chunk
        return data

    def close(self) -> None:
        self.sock.close()


# --- protocol level (no ur_rtde, free ports) -------------------------------------------------


def test_raw_rtde_handshake_recipes_and_data():
    with FakeUr.off_standard_ports() as f:
        c = RawRtde(f.rtde_port)
        c.send(rtde.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2))
        assert c.receive() == (rtde.REQUEST_PROTOCOL_VERSION, b"\x01")
        c.send(rtde.GET_URCONTROL_VERSION)
        kind, body = c.receive()
        assert kind == rtde.GET_URCONTROL_VERSION and struct.unpack(">4I", body)[:2] == (3, 15)
        c.send(rtde.SETUP_OUTPUTS, struct.pack(">d", 125.0)
               + b"timestamp,actual_q,robot_status_bits,output_int_register_0,bogus,")
        kind, body = c.receive()
        assert kind == rtde.SETUP_OUTPUTS and body[0] == 0          # refused: bogus
        assert body[1:].decode().split(",")[-1] == "NOT_FOUND"
        c.send(rtde.SETUP_OUTPUTS, struct.pack(">d", 125.0) + b"timestamp,actual_q,"
               b"actual_TCP_pose,safety_status_bits,runtime_state,")
        kind, body = c.receive()
        assert body[0] == 1
        assert body[1:].decode() == "DOUBLE,VECTOR6D,VECTOR6D,UINT32,UINT32"
        c.send(rtde.SETUP_INPUTS, b"input_int_register_0,input_double_register_0,")
        kind, body = c.receive()
        assert (kind, body[0], body[1:].decode()) == (rtde.SETUP_INPUTS, 1, "INT32,DOUBLE")
        c.send(rtde.START)
        assert c.receive() == (rtde.START, b"\x01")
        kind, body = c.receive()
        assert kind == rtde.DATA_PACKAGE and body[0] == 1
        values = struct.unpack(">d6d6dII", body[1:])
        assert values[-1] == 1                   # runtime STOPPED: no program uploaded yet
        assert values[-2] == 1                   # safety_status_bits: normal mode
        q = np.array(values[1:7])
        tcp = np.array(values[7:13])
        assert np.allclose(ur5.pose_to_matrix(tcp), ur5.fk(q), atol=1e-9)
        c.send(rtde.PAUSE)
        while True:                              # data packages may still be in flight
            kind, body = c.receive()
            if kind == rtde.PAUSE:
                break
        assert body == b"\x01"
        c.close()


def test_dashboard_and_gripper_sockets():
    with FakeUr.off_standard_ports() as f:
        assert f.dashboard("PolyscopeVersion").startswith("URSoftware 3.15")
        assert f.dashboard("safetymode") == "Safetymode: NORMAL"
        assert f.dashboard("stop") == "Stopped"
        assert f.dashboard("nonsense").startswith("could not understand")
        assert f.inject_now("protective_stop") == "injected protective_stop"
        time.sleep(0.05)
        assert f.dashboard("safetymode") == "Safetymode: PROTECTIVE_STOP"
        assert f.dashboard("unlock protective stop") == "Protective stop releasing"
        with socket.create_connection((HOST, f.gripper_port), timeout=2.0) as g:
            def ask(line: str) -> str:
                g.sendall(line.encode() + b"\n")
                return g.recv(1024).decode().strip()
            assert ask("SET ACT 1") == "ack"
            deadline = time.monotonic() + 2.0
            while ask("GET STA") != "STA 3":
                assert time.monotonic() < deadline
            assert ask("SET POS 255 SPE 255 FOR 100 GTO 1") == "ack"
            deadline = time.monotonic() + 2.0
            while ask("GET OBJ") == "OBJ 0":
                assert time.monotonic() < deadline
            # A 2F-85's fingers end at about POS 230 fully closed, whatever beyond it is asked.
            assert ask("GET POS") == "POS 230" and ask("GET OBJ") == "OBJ 3"   # no object
            assert f.dashboard("fake grip_object 25") == "object 25 mm"
            assert ask("SET POS 0 GTO 1") == "ack"
            while ask("GET OBJ") == "OBJ 0":
                pass
            assert ask("SET POS 255 GTO 1") == "ack"
            while ask("GET OBJ") == "OBJ 0":
                pass
            assert ask("GET OBJ") == "OBJ 2"                                   # on the object


def test_drop_closes_everything_and_exits():
    with FakeUr.off_standard_ports(inject=["drop@0.3"]) as f:
        c = RawRtde(f.rtde_port)
        c.sock.settimeout(3.0)
        assert c.sock.recv(16) == b""            # closed by the fake
        f.process.wait(timeout=3.0)
        assert f.process.returncode == 0
        with pytest.raises(OSError):
            socket.create_connection((HOST, f.rtde_port), timeout=0.5)


def test_silent_accepts_and_never_answers():
    with FakeUr.off_standard_ports(inject=["silent"]) as f:
        c = RawRtde(f.rtde_port)
        c.sock.settimeout(0.5)
        c.send(rtde.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2))
        with pytest.raises(TimeoutError):
            c.sock.recv(16)
        c.close()


def test_fake_exits_when_its_parent_dies_and_on_bad_options():
    parent = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    fake = FakeUr.off_standard_ports()
    cmd = [sys.executable, "-m", "soma_bt.cell.fake_ur", "--parent-pid", str(parent.pid),
           "--rtde-port", str(fake.rtde_port), "--dashboard-port", str(fake.dashboard_port),
           "--script-port", str(fake.script_port), "--gripper-port", str(fake.gripper_port)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().startswith("FAKE_UR READY")
        parent.kill()
        parent.wait()
        assert proc.wait(timeout=3.0) == 0
    finally:
        for p in (proc, parent):
            if p.poll() is None:
                p.kill()
                p.wait()
    bad = subprocess.run([sys.executable, "-m", "soma_bt.cell.fake_ur", "--inject", "nope@1"],
                         capture_output=True, text=True, timeout=20)
    assert bad.returncode == 2 and "unknown fault 'nope'" in bad.stderr


def test_fake_removes_its_log_unless_kept_and_a_failed_start_says_why():
    with FakeUr.off_standard_ports() as f:
        log_path = f.log_path
        assert log_path is not None and log_path.exists()
    assert not log_path.exists()
    with FakeUr.off_standard_ports(keep_log=True) as kept:
        pass
    assert kept.log_path is not None and kept.log_path.exists()
    kept.log_path.unlink()
    bad = FakeUr.off_standard_ports(inject=["nope@1"])
    with pytest.raises(FakeUrError, match="unknown fault 'nope'"):
        bad.start()
    assert bad.log_path is not None and not bad.log_path.exists()


def test_robot_model_moves_stops_and_pauses():
    logs: list[str] = []
    robot = FakeRobot(log=logs.append)
    robot.upload_script("def rtde_control():\n  textmsg(1)\nend\n")
    for _ in range(20):
        robot.step(0.004)
    assert robot.runtime_state == 2 and robot.out_int[0] == 1
    start = robot.tcp.copy()
    goal = start.copy()
    goal[1, 3] += 0.1
    robot.in_double.update(enumerate(ur5.matrix_to_pose(goal) + [0.2, 1.0]))
    robot.write_inputs({"input_int_register_0": 3, "input_int_register_1": 1})   # async moveL
    robot.step(0.004)
    assert robot.out_int[0] == 2 and robot.out_int[2] & 0x8000                # done, running
    robot.write_inputs({"input_int_register_0": 0})
    for _ in range(400):
        robot.step(0.004)
    assert not robot.out_int[2] & 0x8000
    assert np.allclose(robot.tcp[:3, 3], goal[:3, 3], atol=1e-6)
    assert np.allclose(robot.tcp[:3, :3], goal[:3, :3], atol=1e-6)
    robot.protective_stop()
    assert robot.safety_status_bits() == 1 << 2 and robot.runtime_state == 4


# --- the unmodified ur_rtde clients ------------------------------------------------------


def test_ur_rtde_clients_connect_and_move(fake):
    import dashboard_client
    import rtde_control
    import rtde_io
    import rtde_receive

    r = rtde_receive.RTDEReceiveInterface(HOST)
    c = rtde_control.RTDEControlInterface(HOST)
    io = rtde_io.RTDEIOInterface(HOST)
    try:
        assert r.isConnected() and c.isConnected() and c.isProgramRunning()
        assert r.getSafetyMode() == 1 and not r.isProtectiveStopped()
        assert c.setTcp([0.0, 0.0, 0.12, 0.0, 0.0, 0.0])
        time.sleep(0.05)
        pose = r.getActualTCPPose()
        assert np.allclose(ur5.pose_to_matrix(pose), ur5.fk(np.array(r.getActualQ()),
                                                         tool_offset=ur5.pose_to_matrix(
                                                             [0, 0, 0.12, 0, 0, 0])), atol=1e-6)
        target = list(pose)
        target[1] += 0.05
        assert c.moveL(target, 0.25, 1.2)                         # synchronous
        assert np.allclose(r.getActualTCPPose()[:3], target[:3], atol=1e-4)
        q = r.getActualQ()
        q_goal = list(q)
        q_goal[0] += 0.2
        assert c.moveJ(q_goal, 1.0, 2.0, True)                    # asynchronous
        assert c.getAsyncOperationProgress() >= 0
        deadline = time.monotonic() + 5.0
        while c.getAsyncOperationProgress() >= 0:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        time.sleep(0.02)             # the receive connection publishes on its own schedule
        assert np.allclose(r.getActualQ(), q_goal, atol=1e-6)
        q_goal[0] -= 0.6
        assert c.moveJ(q_goal, 0.5, 1.0, True)
        time.sleep(0.3)
        c.stopJ(2.0, False)
        time.sleep(0.3)
        assert abs(r.getActualQ()[0] - q_goal[0]) > 0.05          # stopped on the way
        assert max(abs(v) for v in r.getActualQd()) == 0.0
        assert io.setToolDigitalOut(0, True)
        time.sleep(0.05)
        assert r.getActualDigitalOutputBits() & (1 << 16)
        db = dashboard_client.DashboardClient(HOST)
        db.connect()
        assert "3.15" in db.polyscopeVersion()
        db.disconnect()
        c.stopScript()
        assert not c.isProgramRunning()
    finally:
        c.disconnect()
        r.disconnect()
        io.disconnect()


def test_ur_rtde_sees_an_injected_protective_stop(fake):
    import rtde_control
    import rtde_receive

    r = rtde_receive.RTDEReceiveInterface(HOST, 125.0, ["timestamp", "actual_q",
                                                        "safety_mode", "safety_status_bits",
                                                        "runtime_state"])
    c = rtde_control.RTDEControlInterface(HOST)
    try:
        q = r.getActualQ()
        goal = list(q)
        goal[0] += math.radians(20)
        assert c.moveJ(goal, 0.5, 1.0, True)
        time.sleep(0.2)
        fake.inject_now("protective_stop")
        time.sleep(0.05)
        assert r.isProtectiveStopped() and r.getSafetyMode() == 3
        assert not c.moveJ(q, 0.5, 1.0, True)                    # refused by ur_rtde itself
    finally:
        c.disconnect()
        r.disconnect()
