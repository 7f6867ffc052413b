"""Faults of the real cell against the fake controller: protective and emergency stop mid-push,
connection lost, silent controller, executive stall (watchdog), connect deadline, refused
connection. Every fault must fail the motion within 1 s, with a clear message, and leave the
cell refusing every further command."""

from __future__ import annotations

import time

import numpy as np
import pytest
from test_ur_helpers import fake_joints, skip_if_ports_busy

from soma_bt.cell.base import CellFault, MotionStatus
from soma_bt.cell.config import CellConfig
from soma_bt.cell.fake_ur.launcher import FakeUr
from soma_bt.cell.ur.backend import UrCell
from soma_bt.cell.ur.camera import SimulatedCamera

# These tests talk to the fake UR controller in real time on the standard UR ports
# (ur_rtde cannot change them): `make test` runs them alone, one at a time.
pytestmark = pytest.mark.realtime

FAULT_LATENCY_S = 1.0
PUSH = (np.array([0.0, 0.45, 0.018]), np.array([0.1, 0.45, 0.018]), 0.04)


def config(**ur: object) -> CellConfig:
    cfg = CellConfig(source="test")
    cfg.ur.robot_host = "127.0.0.1"
    cfg.ur.command_timeout_s = 0.3
    for key, value in ur.items():
        setattr(cfg.ur, key, value)
    return cfg


@pytest.fixture
def rig():
    skip_if_ports_busy()
    with FakeUr(time_scale=2.0) as fake:  # stopped also when the cell cannot be built
        cfg = config()
        cell = UrCell(cfg, camera=SimulatedCamera(cfg))
        yield fake, cell
        cell.close()


def push_until_line(cell: UrCell):
    """Start the push and poll until its push line has run for a moment."""
    m = cell.push(*PUSH)
    while m.poll() is MotionStatus.RUNNING and m.step != "push line":
        pass
    for _ in range(20):
        assert m.poll() is MotionStatus.RUNNING
    return m


def fail_latency(m) -> float:
    t0 = time.monotonic()
    while m.poll() is MotionStatus.RUNNING:
        assert time.monotonic() - t0 < 5.0, "the fault was not detected"
    return time.monotonic() - t0


@pytest.mark.parametrize("kind, words", [
    ("protective_stop", "protective stop"),
    ("estop", "emergency stop"),
])
def test_safety_stop_mid_push_fails_the_motion_and_the_cell(rig, kind, words):
    fake, cell = rig
    m = push_until_line(cell)
    fake.inject_now(kind)
    latency = fail_latency(m)
    assert m.status is MotionStatus.FAILED and words in m.error
    assert latency < FAULT_LATENCY_S
    assert cell.fault == m.error
    q = np.array(fake_joints(fake))
    time.sleep(0.1)
    assert np.allclose(fake_joints(fake), q)                      # the arm stands still
    with pytest.raises(CellFault, match=words):
        cell.move_home()
    with pytest.raises(CellFault, match=words):
        cell.capture()


def test_connection_lost_mid_push(rig):
    fake, cell = rig
    m = push_until_line(cell)
    fake.inject_now("drop")
    latency = fail_latency(m)
    assert m.status is MotionStatus.FAILED and "connection to the controller lost" in m.error
    assert latency < FAULT_LATENCY_S
    assert not cell.link.alive
    with pytest.raises(CellFault, match="connection to the controller lost"):
        cell.pick("V", np.array([0.0, 0.5, 0.02]), 0.0, 0.05)
    cell.stop()                                                    # safe to call after a fault


def test_silent_controller_mid_push(rig):
    fake, cell = rig
    m = push_until_line(cell)
    fake.inject_now("silent")
    latency = fail_latency(m)
    assert m.status is MotionStatus.FAILED and "has sent nothing" in m.error
    assert cell.config.ur.command_timeout_s <= latency < FAULT_LATENCY_S
    with pytest.raises(CellFault, match="has sent nothing"):
        cell.move_to_scan()


def test_executive_stall_stops_the_robot(rig):
    fake, cell = rig
    m = push_until_line(cell)
    limit = cell.config.ur.watchdog_s
    time.sleep(limit + 0.3)                                      # the executive stalls
    q = np.array(fake_joints(fake))
    time.sleep(0.2)
    assert np.allclose(fake_joints(fake), q)                      # stopped during the stall
    assert "last=" in fake.dashboard("fake state") and \
        fake.dashboard("fake state").rstrip().endswith("33")      # by a stopL
    assert m.poll() is MotionStatus.FAILED
    assert "watchdog: the executive did not poll the robot" in m.error
    assert f"watchdog_s {limit:g} s" in m.error


def test_connect_deadline_on_a_controller_that_never_answers():
    skip_if_ports_busy()
    with FakeUr(inject=["silent"]):
        cfg = config(connect_timeout_s=5.0)
        t0 = time.monotonic()
        with pytest.raises(CellFault, match="did not answer within 5 s"):
            UrCell(cfg, camera=SimulatedCamera(cfg))
        elapsed = time.monotonic() - t0
    assert 4.9 < elapsed < 5.5


def test_refused_connection_fails_at_once():
    skip_if_ports_busy()
    cfg = config()
    t0 = time.monotonic()
    with pytest.raises(CellFault, match="connect to 127.0.0.1: .*Could not connect"):
        UrCell(cfg, camera=SimulatedCamera(cfg))
    assert time.monotonic() - t0 < 3.0
