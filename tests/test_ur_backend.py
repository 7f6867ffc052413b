"""UrCell against the fake UR controller (unmodified ur_rtde clients, simulated camera):
moves, strike, push, pick and place, the tool-output gripper, the envelope refusing before
anything is sent, capture extrinsics."""

from __future__ import annotations

import math
import re
import time

import numpy as np
import pytest
from test_ur_helpers import fake_joints, parse_fake_state, skip_if_ports_busy

from soma_bt.cell.base import CellFault, MotionStatus
from soma_bt.cell.config import CellConfig
from soma_bt.cell.fake_ur.launcher import FakeUr
from soma_bt.cell.safety import SafetyEnvelope, SafetyError
from soma_bt.cell.ur.backend import UrCell, ur_config_problems
from soma_bt.cell.ur.camera import SimulatedCamera
from soma_bt.cell.ur.gripper import GripperReading, speed_register
from soma_bt.soma.formation import load_formation

# These tests talk to the fake UR controller in real time on the standard UR ports
# (ur_rtde cannot change them): `make test` runs them alone, one at a time.
pytestmark = pytest.mark.realtime

TIME_SCALE = 3.0


def ur_config(**ur: object) -> CellConfig:
    cfg = CellConfig(source="test")
    cfg.ur.robot_host = "127.0.0.1"
    for key, value in ur.items():
        setattr(cfg.ur, key, value)
    return cfg


def start_fake(**kwargs: object) -> FakeUr:
    skip_if_ports_busy()
    return FakeUr(time_scale=TIME_SCALE, **kwargs).start()  # type: ignore[arg-type]


def fake_state(fake: FakeUr) -> dict[str, str]:
    return parse_fake_state(fake.dashboard("fake state"))


def _over_the_bin(cfg: CellConfig, wound: bool) -> list[float]:
    """Joints over the bin; `wound`: with the wrist wound a turn, as picks at turned yaws
    leave it."""
    from soma_bt.cell.paths import TRANSIT_Z_M, down_rotation, place_target
    from soma_bt.robot import ur5
    from soma_bt.transforms import pose_of

    base_inv = np.linalg.inv(cfg.robot_base_pose())
    tool = cfg.gripper_geometry().tcp_transform()
    target = place_target(cfg)
    above = base_inv @ pose_of(np.array([target[0], target[1], TRANSIT_Z_M]),
                               down_rotation(math.pi))
    seed = np.array(ur5.elbow_up(above, tool_offset=tool), float)
    if wound:
        seed[5] -= 2 * math.pi
    q = ur5.ik(above, seed, tool_offset=tool)
    assert q is not None and (q[5] < -math.pi) == wound
    return [float(v) for v in q]


def test_the_scan_move_goes_to_the_one_scan_configuration_from_a_wound_wrist() -> None:
    # (First in the module: it needs the standard ports before `rig` holds them.)
    # Over the bin with the wrist wound a turn (as picks at turned yaws leave it), inverse
    # kinematics seeded from the arm's joints found another arm configuration for the scan
    # pose, and the joint move swept the arm round out of the TCP box (a refusal).
    from soma_bt.cell.paths import scan_joints

    cfg = ur_config()
    with start_fake(initial_q=_over_the_bin(cfg, wound=True)) as fake:
        cell = UrCell(cfg, camera=SimulatedCamera(cfg, load_formation("three-a")))
        try:
            m = cell.move_to_scan()
            assert m.run(60) is MotionStatus.SUCCEEDED, m.error
            q = np.array(fake_joints(fake))
            assert np.allclose(q, scan_joints(cfg), atol=2e-3)
            assert np.allclose(cell.tcp_position(), cfg.scan.tcp_position_m, atol=1e-3)
        finally:
            cell.close()


def test_the_scan_move_lifts_first_from_elbow_down_at_the_far_edge() -> None:
    # (Before `rig`: it needs the standard ports.) The direct moveJ from there would swing the
    # TCP out of the box (hybrid seven-e, reality seed 2, gap 0.2, in the simulated cell): the
    # controller is sent the lift and then the joint move, and the arm ends at the scan pose.
    from test_cell_paths import ELBOW_DOWN_Q

    from soma_bt.cell.paths import scan_joints

    cfg = ur_config()
    with start_fake(initial_q=[float(v) for v in ELBOW_DOWN_Q]) as fake:
        cell = UrCell(cfg, camera=SimulatedCamera(cfg, load_formation("three-a")))
        try:
            sent = int(fake_state(fake)["commands"])
            m = cell.move_to_scan()
            assert m.run(60) is MotionStatus.SUCCEEDED, m.error
            assert int(fake_state(fake)["commands"]) - sent == 2          # lift, joint move
            assert np.allclose(fake_joints(fake), scan_joints(cfg), atol=2e-3)
        finally:
            cell.close()


def test_the_scan_move_is_held_to_the_joint_moves_tcp_speed_cap() -> None:
    # (Before `rig`: it needs the standard ports.) The moveJ to the scan pose went at 1.5
    # rad/s whatever its TCP did (0.38 m/s from over the bin here, up to 0.8 m/s in a run)
    # and whatever the cell file said; with `max_joint_tcp_speed_mps` at 0.15 the controller
    # is sent the slower joint speed.
    import time

    def fastest_tcp_mps(cfg: CellConfig) -> float:
        with start_fake(initial_q=_over_the_bin(cfg, wound=False)):
            cell = UrCell(cfg, camera=SimulatedCamera(cfg, load_formation("three-a")))
            try:
                samples = [(time.monotonic(), cell.tcp_position())]
                m = cell.move_to_scan()
                while m.poll() is MotionStatus.RUNNING:
                    time.sleep(0.02)
                    samples.append((time.monotonic(), cell.tcp_position()))
                assert m.status is MotionStatus.SUCCEEDED, m.error
                assert np.allclose(cell.tcp_position(), cfg.scan.tcp_position_m, atol=1e-3)
            finally:
                cell.close()
        # Over windows of 0.3 s of wall time (robot time = wall x TIME_SCALE): over 0.1 s, one
        # late poll read as a burst 10 % above the cap (0.164 m/s at a 0.15 cap), and failed a
        # fresh-clone `make test`.
        speeds = [float(np.linalg.norm(p1 - p0)) / ((t1 - t0) * TIME_SCALE)
                  for (t0, p0), (t1, p1) in zip(samples, samples[15:], strict=False)]
        return max(speeds)

    assert fastest_tcp_mps(ur_config()) > 0.3
    cfg = ur_config()
    cfg.safety.max_joint_tcp_speed_mps = 0.15
    assert 0.1 < fastest_tcp_mps(cfg) < 0.15 * 1.1


def test_a_speed_slider_below_100_percent_refuses_strikes_and_stretches_deadlines() -> None:
    # (Before `rig`: it needs the standard ports.) The teach pendant's speed slider scales
    # every move in time. Nothing read it: a strike ran at a fraction of its planned speed (a
    # scatter that was never planned), and a long move at 10 % outran its deadline (2x the
    # planned time + 2 s) and faulted as "did not finish". Now the set-up notes say it, a
    # strike is refused naming the slider before anything is sent, and other moves run slow.
    # A REDUCED safety mode (whose limits may slow a strike) is in the notes too.
    import time

    cfg = ur_config()
    with start_fake(initial_q=_over_the_bin(cfg, wound=False)) as fake:
        assert fake.dashboard("fake speed_slider 0") == "speed slider 0: must be in (0, 1]"
        assert fake.dashboard("fake speed_slider 0.1") == "speed slider 0.1"
        assert fake.dashboard("fake safety_mode reduced") == "safety mode reduced"
        cell = UrCell(cfg, camera=SimulatedCamera(cfg, load_formation("three-a")))
        try:
            assert [n for n in cell.notes if n.startswith("robot: ")] == [
                "robot: the teach pendant's speed slider is at 10 %: every move runs that much "
                "slower, and strikes are refused until it is at 100 %",
                "robot: safety mode REDUCED: the controller's reduced limits apply and may slow a "
                "strike below its planned speed (the run notes a strike that was)"]
            t0 = time.monotonic()
            m = cell.move_to_scan()                   # 2.2 rad at 1.5 rad/s: ~2.2 s at 100 %
            assert m.run(60) is MotionStatus.SUCCEEDED, m.error
            assert (time.monotonic() - t0) * TIME_SCALE > 10.0
            sent = int(fake_state(fake)["commands"])
            strike = cell.strike(np.array([0.0, 0.42, 0.03]), np.array([0.6, 0.8, 0.0]), 0.8)
            assert strike.poll() is MotionStatus.FAILED
            assert "speed slider is at 10 %: the arm would strike at 0.08 m/s, not the planned " \
                   "0.80 m/s" in strike.error
            assert int(fake_state(fake)["commands"]) == sent          # nothing was sent
            assert cell.fault is None
            fake.dashboard("fake speed_slider 1")
            time.sleep(0.2)                           # a few RTDE periods: the state has it
            again = cell.strike(np.array([0.0, 0.42, 0.03]), np.array([0.6, 0.8, 0.0]), 0.8)
            assert again.run(60) is MotionStatus.SUCCEEDED, again.error
        finally:
            cell.close()


def test_the_cell_keeps_the_real_cameras_colour_lock_for_the_run() -> None:
    # (Before `rig`: it needs the standard ports.) The RealSense (on a stand-in for
    # pyrealsense2) locks its colours when the cell is built; the cell's notes carry it to the
    # run's log.
    from test_realsense_fakes import fake_rs

    from soma_bt.cell.ur.camera import RealSenseCamera

    cfg = ur_config()
    cfg.realsense.warmup_frames = 2
    camera = RealSenseCamera(cfg.realsense, cfg.camera, rs=fake_rs([]))
    with start_fake():
        cell = UrCell(cfg, camera=camera)
        try:
            assert len(cell.notes) == 2 and cell.notes == camera.notes
            assert cell.notes[0].startswith("camera: colour locked: exposure_us = ")
            assert cell.notes[1].startswith("camera: colour lens distortion: none reported")
        finally:
            cell.close()


@pytest.fixture(scope="module")
def rig():
    with start_fake() as fake:            # stopped also when the cell cannot be built
        cfg = ur_config()
        cell = UrCell(cfg, camera=SimulatedCamera(cfg, load_formation("three-a")))
        yield fake, cell
        cell.close()


@pytest.fixture
def cell(rig):
    fake, cell = rig
    assert cell.fault is None
    fake.dashboard("fake grip_object 25")
    return cell


def test_moves_to_scan_and_home(rig, cell):
    fake, _ = rig
    assert cell.move_to_scan().run(30) is MotionStatus.SUCCEEDED
    assert np.allclose(cell.tcp_position(), cell.config.scan.tcp_position_m, atol=1e-3)
    before = cell.robot_time_s
    m = cell.move_home()
    assert m.run(30) is MotionStatus.SUCCEEDED and m.result["robot_time_s"] >= 0.0
    assert cell.robot_time_s >= before
    assert fake_state(fake)["safety"] == "1"


def test_capture_matches_the_simulated_cell_at_the_scan_pose(cell):
    from soma_bt.cell.dryrun import DryRunCell

    assert cell.move_to_scan().run(30) is MotionStatus.SUCCEEDED
    frame = cell.capture()
    reference = DryRunCell(cell.config, load_formation("three-a")).capture()
    assert np.allclose(frame.camera_to_world, reference.camera_to_world, atol=2e-3)
    assert np.allclose(frame.intrinsics, reference.intrinsics)
    valid = (frame.depth_m > 0) & (reference.depth_m > 0)
    assert valid.mean() > 0.9
    assert np.median(np.abs(frame.depth_m[valid] - reference.depth_m[valid])) < 2e-3


def test_strike_is_one_straight_line_at_the_planned_speed(rig, cell):
    fake, _ = rig
    contact = np.array([0.0, 0.42, 0.03])
    direction = np.array([0.6, 0.8, 0.0])
    m = cell.strike(contact, direction, 0.8)
    assert m.run(60) is MotionStatus.SUCCEEDED, m.error
    # Sampled once per RTDE period (robot time runs TIME_SCALE x faster than the wall clock).
    assert m.result["closest_to_contact_m"] < 0.8 * TIME_SCALE / 125.0
    assert m.result["contact_speed_mps"] == pytest.approx(0.8, rel=0.03)
    assert m.result["peak_tcp_speed_mps"] == pytest.approx(0.8, rel=0.03)
    d = direction / np.linalg.norm(direction)
    stop = 0.02 + 0.8**2 / (2 * cell.envelope.max_strike_accel_mps2)
    assert np.allclose(cell.tcp_position(), contact + d * stop + [0, 0, 0.06], atol=2e-3)
    assert fake_state(fake)["last"].split(",")[-1] == "3"          # moveL


def test_push_runs_at_push_height(cell):
    start, end = np.array([0.0, 0.45, 0.018]), np.array([0.06, 0.45, 0.018])
    first = len(cell.tcp_path)
    m = cell.push(start, end, 0.05)
    assert m.run(60) is MotionStatus.SUCCEEDED, m.error
    path = np.array(cell.tcp_path[first:])
    tcp_z = 0.003 + cell.geometry.tcp_above_tip_m
    low = path[path[:, 2] < tcp_z + 1e-3]
    assert len(low) > 5 and np.allclose(low[:, 1], 0.45, atol=1e-3)
    assert low[:, 0].max() == pytest.approx(0.06, abs=2e-3)
    assert np.allclose(cell.tcp_position(), [0.06, 0.45, 0.15], atol=1e-3)


def test_a_push_over_a_piece_runs_with_its_fingertips_that_high(cell):
    first = len(cell.tcp_path)
    m = cell.push(np.array([0.0, 0.45, 0.043]), np.array([0.06, 0.45, 0.043]), 0.05, 0.028)
    assert m.run(60) is MotionStatus.SUCCEEDED, m.error
    path = np.array(cell.tcp_path[first:])
    assert path[:, 2].min() == pytest.approx(0.028 + cell.geometry.tcp_above_tip_m, abs=1e-3)


def test_pick_and_place_with_the_robotiq_gripper(rig, cell):
    fake, _ = rig
    grasp = np.array([0.02, 0.5, 0.02])
    m = cell.pick("T", grasp, math.radians(30), 0.05)
    assert cell.held == "T"
    assert m.run(60) is MotionStatus.SUCCEEDED, m.error
    assert m.result["grip_opening_m"] == pytest.approx(0.025, abs=1e-3)
    # closed on the piece at the grasp speed, not the gripper's full speed
    assert cell.gripper.get("SPE") == speed_register(cell.geometry.grasp_speed_mps) == 20
    assert cell.held == "T"
    with pytest.raises(CellFault, match="already holding T"):
        cell.pick("V", grasp, 0.0, 0.05)
    m = cell.place()
    assert m.run(60) is MotionStatus.SUCCEEDED, m.error
    assert cell.gripper.get("SPE") == 255            # opened at the configured speed
    assert cell.held is None
    b = cell.config.bin
    assert np.allclose(cell.tcp_position(), [b.centre_m[0], b.centre_m[1], 0.15], atol=1e-3)
    with pytest.raises(CellFault, match="holds nothing"):
        cell.place()


def test_the_fingers_open_during_the_transit_and_the_descent_waits_for_them(rig, cell):
    """As the simulated arm: the fingers open while the arm travels to the piece, and the
    descent starts only once they have stopped at the commanded opening."""
    push = cell.push(np.array([0.0, 0.45, 0.018]), np.array([0.04, 0.45, 0.018]), 0.05)
    assert push.run(60) is MotionStatus.SUCCEEDED, push.error
    assert cell.gripper.reading().opening_m < 0.04     # closed (on the fake's 25 mm object)
    m = cell.pick("T", np.array([0.02, 0.5, 0.02]), 0.0, 0.05)
    moving_while_the_arm_moves, at_descent = False, None
    while m.poll() is MotionStatus.RUNNING:
        reading = cell.gripper.reading()
        if m.step in ("pick T: across", "pick T: down"):
            moving_while_the_arm_moves |= reading.moving
        if m.step == "pick T: descend" and at_descent is None:
            at_descent = reading
    assert m.status is MotionStatus.SUCCEEDED, m.error
    assert moving_while_the_arm_moves
    assert at_descent is not None and not at_descent.moving
    assert at_descent.opening_m == pytest.approx(0.05, abs=1e-3)
    assert cell.place().run(60) is MotionStatus.SUCCEEDED


class _StuckFingers:
    """A gripper that takes commands and never reports having stopped."""

    def command(self, opening_m: float, speed_mps: float | None = None) -> None:
        self.commanded = opening_m

    def reading(self) -> GripperReading:
        return GripperReading(moving=True, opening_m=None, object_detected=None)


def test_fingers_that_never_stop_fail_the_push_before_its_line(cell):
    """The push's wait for the fingers is a guard: fingers still moving GRIPPER_TIMEOUT_S into
    it fail the motion (the arm at the push start, the line never sent)."""
    real = cell.gripper
    cell.gripper = _StuckFingers()
    try:
        m = cell.push(np.array([0.0, 0.45, 0.018]), np.array([0.05, 0.45, 0.018]), 0.05)
        assert m.run(60) is MotionStatus.FAILED
        assert "the fingers still move 3 s into 'push: fingers closed'" in m.error
        assert cell.gripper.commanded == 0.0
        assert np.allclose(cell.tcp_position()[:2], [0.0, 0.45], atol=1e-3)
        assert cell.fault is None
    finally:
        cell.gripper = real


def test_a_grasp_on_nothing_fails_after_opening_and_lifting(rig, cell):
    fake, _ = rig
    fake.dashboard("fake grip_object none")
    grasp = np.array([-0.03, 0.5, 0.02])
    m = cell.pick("L", grasp, 0.0, 0.05)
    assert m.run(60) is MotionStatus.FAILED
    assert "closed on nothing" in m.error and cell.held is None
    assert cell.tcp_position()[2] > grasp[2] + 0.07
    assert cell.gripper.reading().opening_m == pytest.approx(cell.geometry.stroke_m, abs=1e-3)
    assert cell.fault is None                                    # not a cell fault


def test_out_of_envelope_motions_are_refused_before_anything_is_sent(rig, cell):
    fake, _ = rig
    sent = fake_state(fake)["commands"]
    cap = cell.envelope.max_strike_speed_mps
    with pytest.raises(SafetyError, match="max_strike_speed_mps"):
        cell.strike(np.array([0.0, 0.42, 0.03]), np.array([1.0, 0.0, 0.0]), cap * 1.2)
    with pytest.raises(SafetyError, match="max_speed_mps"):
        cell.push(np.array([0.0, 0.45, 0.018]), np.array([0.06, 0.45, 0.018]), 5.0)
    with pytest.raises(SafetyError, match="tcp_box"):
        cell.pick("V", np.array([0.0, 2.0, 0.02]), 0.0, 0.05)
    unreachable = cell.strike(np.array([0.0, 0.42, 0.01]), np.array([1.0, 0.0, 0.0]), 0.5)
    assert unreachable.poll() is MotionStatus.FAILED and "into the table" in unreachable.error
    assert unreachable.refused
    # across the front of the base at 1.4 m/s (inside the strike cap) the base joint would
    # need about 150 % of its speed: refused, as the simulated arm refuses it
    too_fast = cell.strike(np.array([0.0, 0.30, 0.03]), np.array([1.0, 0.0, 0.0]), 1.4)
    assert too_fast.poll() is MotionStatus.FAILED
    assert "of its speed limit (max 98%)" in too_fast.error
    # inside the envelope box but beyond the arm's reach: refused naming the leg
    far = cell.push(np.array([0.45, 0.72, 0.018]), np.array([0.52, 0.72, 0.018]), 0.05)
    assert far.poll() is MotionStatus.FAILED
    assert re.search(r"push: pose .* \(push: .*\) is unreachable", far.error), far.error
    assert far.refused
    assert fake_state(fake)["commands"] == sent


def test_motions_that_make_no_sense_are_refused_before_anything_is_sent(rig, cell):
    """A strike with no horizontal direction (its line of no length was sent as moveLs), a
    push whose real line (at push height) is below the box floor though the plan's points
    are above it, a motion started while another is still running: SafetyError naming the
    limit, and the fake controller receives nothing."""
    fake, _ = rig
    assert cell.move_to_scan().run(30) is MotionStatus.SUCCEEDED
    sent = fake_state(fake)["commands"]
    with pytest.raises(SafetyError, match="strike_direction"):
        cell.strike(np.array([0.0, 0.42, 0.03]), np.zeros(3), 0.5)
    saved = cell.envelope
    try:
        cell.envelope = SafetyEnvelope(np.array([-0.45, 0.05, 0.03]), saved.tcp_max_m, 0.5,
                                       3.0, 1.5, 12.0)
        with pytest.raises(SafetyError, match=r"tcp_box: push \(push: down\).* on z"):
            cell.push(np.array([0.0, 0.45, 0.05]), np.array([0.05, 0.45, 0.05]), 0.05)
    finally:
        cell.envelope = saved
    first = cell.move_home()
    with pytest.raises(SafetyError, match="one_motion"):
        cell.push(np.array([0.0, 0.45, 0.018]), np.array([0.06, 0.45, 0.018]), 0.05)
    assert fake_state(fake)["commands"] == sent
    assert first.run(30) is MotionStatus.SUCCEEDED


def test_cancel_stops_the_arm_on_the_way(rig, cell):
    fake, _ = rig
    assert cell.move_to_scan().run(30) is MotionStatus.SUCCEEDED
    m = cell.push(np.array([0.1, 0.4, 0.018]), np.array([0.15, 0.4, 0.018]), 0.05)
    while m.poll() is MotionStatus.RUNNING and m.step != "push: across":
        pass
    for _ in range(10):
        m.poll()
    m.cancel()
    assert m.status is MotionStatus.FAILED and m.error == "cancelled"
    state = fake_state(fake)
    assert state["last"].split(",")[-1] == "33"                        # stopL
    # braking at least as hard as a strike's own planned stop (the strike acceleration cap)
    assert float(state["stop_accel"]) >= cell.envelope.max_strike_accel_mps2
    far = cell.tcp_position()
    assert np.linalg.norm(far[:2] - [0.1, 0.4]) > 0.02


def test_a_cancelled_motion_ends_with_the_arm_at_rest(rig, cell):
    # stopL returns while the arm still brakes; the next motion is planned and checked from
    # where the arm is, so cancel returns once it reports no motion.
    assert cell.move_to_scan().run(30) is MotionStatus.SUCCEEDED
    m = cell.push(np.array([0.1, 0.4, 0.018]), np.array([0.15, 0.4, 0.018]), 0.05)
    steps = []
    for _ in range(15):                      # on its way down from the scan pose, at speed
        m.poll()
        steps.append(m.step)
    assert m.status is MotionStatus.RUNNING, steps
    m.cancel()
    assert m.status is MotionStatus.FAILED and cell.fault is None and not m.refused
    here = cell.tcp_position()
    time.sleep(0.3)
    assert np.linalg.norm(cell.tcp_position() - here) < 1e-4


def test_ur_config_problems():
    cfg = ur_config(robot_host="no such host!", connect_timeout_s=0.2, watchdog_s=0.01,
                    gripper_port=30004)
    keys = [p.key for p in ur_config_problems(cfg)]
    assert keys == ["ur.robot_host", "ur.connect_timeout_s", "ur.watchdog_s", "ur.gripper_port"]
    assert ur_config_problems(ur_config(robot_host="ur5.cell.local")) == []
