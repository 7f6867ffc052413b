"""The real cell's grippers: Robotiq URCap socket client against the fake's URCap server, and
the tool-output gripper through UrCell and the fake controller."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest
from test_ur_helpers import skip_if_ports_busy

from soma_bt.cell.base import CellFault, MotionStatus
from soma_bt.cell.config import CellConfig
from soma_bt.cell.fake_ur.launcher import FakeUr
from soma_bt.cell.ur.backend import UrCell
from soma_bt.cell.ur.camera import SimulatedCamera
from soma_bt.cell.ur.gripper import RobotiqGripper, ToolIoGripper, speed_register

# These tests talk to the fake UR controller in real time on the standard UR ports
# (ur_rtde cannot change them): `make test` runs them alone, one at a time.
pytestmark = pytest.mark.realtime


def wait_still(gripper: RobotiqGripper, timeout_s: float = 3.0):
    deadline = time.monotonic() + timeout_s
    while True:
        reading = gripper.reading()
        if not reading.moving:
            return reading
        assert time.monotonic() < deadline
        time.sleep(0.01)


def test_robotiq_activates_moves_and_detects_an_object():
    with FakeUr.off_standard_ports() as fake:
        g = RobotiqGripper("127.0.0.1", fake.gripper_port, stroke_m=0.085, force_n=60.0)
        try:
            g.activate(timeout_s=3.0)
            assert g.get("STA") == 3
            g.command(0.085)
            open_ = wait_still(g)
            assert open_.opening_m == pytest.approx(0.085) and not open_.object_detected
            g.command(0.0)
            closed = wait_still(g)
            assert closed.opening_m == pytest.approx(0.0) and not closed.object_detected
            fake.dashboard("fake grip_object 30")
            g.command(0.085)
            wait_still(g)
            g.command(0.0)
            held = wait_still(g)
            assert held.object_detected and held.opening_m == pytest.approx(0.030, abs=1e-3)
        finally:
            g.close()


def test_robotiq_openings_map_onto_the_measured_travel_not_0_to_255():
    # A 2F-85's fingers travel over about POS 3 (open) ... 230 (closed), not 0 ... 255: an
    # opening in metres must land on that travel, or every pre-grasp opening is too narrow.
    with FakeUr.off_standard_ports() as fake:
        g = RobotiqGripper("127.0.0.1", fake.gripper_port, stroke_m=0.085, force_n=60.0)
        try:
            g.activate(timeout_s=3.0)
            assert (g.open_position, g.closed_position) == (3, 230)
            g.command(0.040)
            half = wait_still(g)
            assert half.opening_m == pytest.approx(0.040, abs=0.5e-3)
            assert g.get("POS") == round(230 - 227 * 0.040 / 0.085)
        finally:
            g.close()


def test_robotiq_grip_force_maps_20_to_235_newtons_onto_0_to_255():
    def register(force_n: float) -> int:
        return RobotiqGripper("127.0.0.1", 1, 0.085, force_n).force

    assert register(20.0) == 0 and register(235.0) == 255
    assert register(60.0) == round(255 * 40 / 215)
    assert register(5.0) == 0 and register(250.0) == 255          # clamped to the device


def test_robotiq_finger_speed_maps_20_to_150_mm_per_s_onto_0_to_255():
    assert speed_register(0.02) == 0 and speed_register(0.15) == 255
    assert speed_register(0.03) == round(255 * 10 / 130)
    assert speed_register(0.001) == 0 and speed_register(0.5) == 255   # clamped to the device


def test_robotiq_moves_at_a_given_speed_then_at_its_own_again():
    with FakeUr.off_standard_ports() as fake:
        g = RobotiqGripper("127.0.0.1", fake.gripper_port, stroke_m=0.085, force_n=60.0)
        try:
            g.activate(timeout_s=3.0)
            g.command(0.0, speed_mps=0.03)
            assert g.get("SPE") == speed_register(0.03)
            wait_still(g)
            g.command(0.085)
            assert g.get("SPE") == 255
        finally:
            g.close()


def test_robotiq_half_activated_gripper_is_reset_before_activation():
    # ACT 0 immediately followed by ACT 1 is no reset: wait for STA 0 first.
    with FakeUr.off_standard_ports() as fake:
        assert fake.dashboard("fake grip_stuck") == "gripper stuck activating"
        g = RobotiqGripper("127.0.0.1", fake.gripper_port, stroke_m=0.085, force_n=60.0)
        try:
            g.activate(timeout_s=3.0)
            assert g.get("STA") == 3
        finally:
            g.close()


def test_robotiq_calibration_fails_on_something_between_the_fingers():
    with FakeUr.off_standard_ports() as fake:
        fake.dashboard("fake grip_object 30")
        g = RobotiqGripper("127.0.0.1", fake.gripper_port, stroke_m=0.085, force_n=60.0)
        try:
            with pytest.raises(CellFault, match="stopped on something"):
                g.activate(timeout_s=3.0)
        finally:
            g.close()


def test_robotiq_faults_are_cell_faults():
    with pytest.raises(CellFault, match="cannot reach the Robotiq URCap"):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]                 # nothing listens there any more
        RobotiqGripper("127.0.0.1", port, 0.085, 60.0, timeout_s=0.5).get("STA")
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    accepted: list[socket.socket] = []
    thread = threading.Thread(target=lambda: accepted.append(server.accept()[0]), daemon=True)
    thread.start()
    try:
        g = RobotiqGripper("127.0.0.1", server.getsockname()[1], 0.085, 60.0, timeout_s=0.3)
        t0 = time.monotonic()
        with pytest.raises(CellFault, match="not answered within 0.3 s"):
            g.reading()                               # accepts, never answers
        assert time.monotonic() - t0 < 1.0
    finally:
        for s in accepted:
            s.close()
        server.close()


def test_tool_io_reading_follows_the_output_and_the_actuation_time():
    bits = {"value": 0}
    calls: list[tuple[int, bool]] = []

    def set_output(output: int, level: bool) -> bool:
        calls.append((output, level))
        bits["value"] = (1 << (16 + output)) if level else 0
        return True

    g = ToolIoGripper(set_output, lambda: bits["value"], output=1, stroke_m=0.085,
                      actuation_s=0.05)
    assert not g.reading().moving
    g.command(0.0)
    assert calls == [(1, True)] and g.reading().moving
    time.sleep(0.06)
    reading = g.reading()
    assert not reading.moving and reading.opening_m == 0.0 and reading.object_detected is None
    g.command(0.085)
    assert calls[-1] == (1, False)


def test_tool_io_gripper_through_the_cell_switches_the_tool_output():
    skip_if_ports_busy()
    with FakeUr(time_scale=3.0) as fake:
        cfg = CellConfig(source="test")
        cfg.ur.robot_host, cfg.ur.gripper, cfg.ur.gripper_output = "127.0.0.1", "tool_io", 1
        cell = UrCell(cfg, camera=SimulatedCamera(cfg))
        try:
            m = cell.pick("V", np.array([0.0, 0.5, 0.02]), 0.0, 0.05)
            assert m.run(60) is MotionStatus.SUCCEEDED, m.error
            assert "do=131072" in fake.dashboard("fake state")     # tool output 1 high
            assert cell.place().run(60) is MotionStatus.SUCCEEDED
            assert "do=0 " in fake.dashboard("fake state")
        finally:
            cell.close()
