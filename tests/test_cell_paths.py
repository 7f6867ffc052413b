"""The motion geometry every backend shares: transit routes, the legs of strikes, pushes,
picks and places, tool-down rotations, the symmetric gripper's yaw, and the speed profiles
of linear moves."""

from __future__ import annotations

import math

import numpy as np
import pytest

from soma_bt.cell.base import MotionStatus
from soma_bt.cell.config import CellConfig
from soma_bt.cell.paths import (
    DESCENT_SPEED_MPS,
    MAX_PUSH_TIP_HEIGHT_M,
    PICK_APPROACH_M,
    PUSH_ACCEL_MPS2,
    PUSH_HEIGHT_M,
    TRANSIT_SPEED_MPS,
    TRANSIT_Z_M,
    Trapezoid,
    checked_joint_move,
    checked_strike,
    down_rotation,
    linear_profile,
    nearest_symmetric_yaw,
    pick_legs,
    place_legs,
    push_legs,
    push_route,
    rotation_along,
    scan_joints,
    scan_route,
    strike_joint_speed_ratio,
    strike_kinematics_problem,
    strike_legs,
    transit_route,
)
from soma_bt.cell.safety import SafetyEnvelope, SafetyError
from soma_bt.cell.sim.cell import SimCell
from soma_bt.robot import ur5
from soma_bt.transforms import pose_of


def _at(x: float, y: float, z: float, yaw: float = 0.0) -> np.ndarray:
    return pose_of(np.array([x, y, z]), down_rotation(yaw))


def test_a_transit_from_low_goes_up_across_and_down() -> None:
    route = transit_route(_at(0.0, 0.4, 0.02), _at(0.1, 0.5, 0.03, 0.5))
    assert [np.round(p[:3, 3], 3).tolist() for p in route] == [
        [0.0, 0.4, TRANSIT_Z_M], [0.1, 0.5, TRANSIT_Z_M], [0.1, 0.5, 0.03]]
    # the rotation changes on the way across, and the last pose is the target's
    assert np.allclose(route[0][:3, :3], down_rotation(0.0))
    assert np.allclose(route[1][:3, :3], down_rotation(0.5))


def test_a_transit_from_high_stays_high_until_above_the_target() -> None:
    route = transit_route(_at(0.0, 0.5, 0.41), _at(0.1, 0.4, 0.02))
    assert [np.round(p[:3, 3], 3).tolist() for p in route] == [[0.1, 0.4, 0.41],
                                                                [0.1, 0.4, 0.02]]
    # a target above the transit height is reached straight across, then (no) down
    up = transit_route(_at(0.0, 0.5, 0.02), _at(0.1, 0.4, 0.3))
    assert [round(float(p[2, 3]), 3) for p in up] == [0.3, 0.3, 0.3]


def _labels(legs: list) -> list[str]:
    return [leg.label for leg in legs]


def test_a_push_closes_the_fingers_comes_down_pushes_and_lifts() -> None:
    here = _at(0.0, 0.45, 0.41, 3.0)           # the scan pose is above the transit height
    a, b = np.array([0.0, 0.40, 0.05]), np.array([0.06, 0.40, 0.05])     # along +x
    legs = push_legs(here, a, b, 0.08)
    assert _labels(legs) == ["close the fingers", "push: across", "push: down",
                             "push: fingers closed", "push line", "push: lift"]
    # the fingers close while the arm travels, and the push line waits for them
    assert legs[0].fingers and legs[0].opening_m == 0.0 and not legs[0].wait
    assert legs[3].fingers_ready and not legs[3].fingers
    line = legs[4]
    assert np.allclose(legs[2].pose[:3, 3], a) and np.allclose(line.pose[:3, 3], b)
    assert (line.speed_mps, line.accel_mps2) == (0.08, PUSH_ACCEL_MPS2)
    # the fingers point along the push: yaw pi, the half turn nearer the tool's yaw of 3 rad
    assert np.allclose(line.pose[:3, :3], down_rotation(math.pi))
    assert legs[5].pose[2, 3] == pytest.approx(TRANSIT_Z_M)
    assert legs[5].speed_mps == TRANSIT_SPEED_MPS


def test_a_pick_opens_descends_closes_on_the_piece_and_lifts() -> None:
    here = _at(0.1, 0.5, TRANSIT_Z_M)
    grasp = np.array([0.0, 0.45, 0.03])
    legs = pick_legs(here, "T", grasp, 0.3, 0.04)
    assert _labels(legs) == ["open the fingers", "pick T: across", "pick T: down",
                             "pick T: fingers open", "pick T: descend", "close on T",
                             "pick T: lift"]
    assert legs[0].opening_m == 0.04 and not legs[0].grasp and not legs[0].wait
    assert legs[3].fingers_ready
    assert legs[2].pose[2, 3] == pytest.approx(0.03 + PICK_APPROACH_M)
    assert np.allclose(legs[4].pose[:3, 3], grasp) and legs[4].speed_mps == DESCENT_SPEED_MPS
    # the grasp waits where it is: the lift starts once the fingers hold the piece
    assert legs[5].grasp and legs[5].opening_m == 0.0 and legs[5].wait
    assert legs[6].pose[2, 3] == pytest.approx(TRANSIT_Z_M)
    assert all(np.allclose(leg.pose[:3, :3], down_rotation(0.3)) for leg in (legs[2], legs[4]))


def test_a_place_keeps_the_tool_rotation_releases_and_lifts() -> None:
    here = _at(0.0, 0.45, TRANSIT_Z_M, 1.0)
    target = np.array([0.3, 0.2, 0.06])
    legs = place_legs(here, "L", target, 0.085)
    assert _labels(legs) == ["place L: across", "place L: down", "release L", "place: lift"]
    assert np.allclose(legs[1].pose[:3, 3], target)
    assert all(np.allclose(leg.pose[:3, :3], down_rotation(1.0)) for leg in legs if leg.pose
               is not None)
    assert legs[2].opening_m == 0.085 and legs[2].wait
    assert legs[3].pose[2, 3] == pytest.approx(TRANSIT_Z_M)


def test_a_strike_line_crosses_the_contact_at_the_strike_speed_and_retracts() -> None:
    envelope = SafetyEnvelope.from_config(CellConfig())
    path = checked_strike(envelope, np.array([0.0, 0.40, 0.03]), np.array([0.0, 1.0, 0.0]),
                          0.9)
    here = _at(0.0, 0.45, 0.41)
    legs = strike_legs(here, path, rotation_along(path.direction, here))
    assert _labels(legs) == ["close the fingers", "strike: across", "strike: down",
                             "strike: fingers closed", "strike line", "strike: retract"]
    w = path.waypoints
    assert np.allclose(legs[2].pose[:3, 3], w[0]) and np.allclose(legs[4].pose[:3, 3], w[2])
    assert (legs[4].speed_mps, legs[4].accel_mps2) == (0.9, path.accel_mps2)
    assert np.allclose(legs[5].pose[:3, 3], w[3])


def test_a_push_runs_with_its_fingertips_at_the_height_asked_within_limits() -> None:
    """A push passing over a piece (off one the camera does not see) runs higher; below the
    usual push height or above MAX_PUSH_TIP_HEIGHT_M it is refused."""
    cfg = CellConfig()
    envelope, g = SafetyEnvelope.from_config(cfg), cfg.gripper_geometry()
    here = pose_of(np.array([0.0, 0.3, 0.3]), down_rotation(0.0))
    start, end = np.array([0.0, 0.45, 0.018]), np.array([0.05, 0.45, 0.018])
    for tip_m in (PUSH_HEIGHT_M, 0.028):
        _, _, legs = push_route(envelope, here, start, end, 0.05, g, tip_m)
        line = next(leg for leg in legs if leg.label == "push line")
        assert line.pose[2, 3] == pytest.approx(tip_m + g.tcp_above_tip_m)
    for tip_m in (0.0, MAX_PUSH_TIP_HEIGHT_M + 0.001):
        with pytest.raises(SafetyError, match="push_height"):
            push_route(envelope, here, start, end, 0.05, g, tip_m)


def test_the_simulated_arm_follows_the_shared_push_route() -> None:
    """The simulated cell's TCP passes through every pose of `push_legs` (the real cell sends
    them as moveL targets, the dry run times them): one route on every backend."""
    cfg = CellConfig()
    cell = SimCell(cfg, seed=0)
    try:
        here = cell.robot.fk_tcp_world(cell.robot.commanded_q)
        start, end = np.array([-0.18, 0.31, 0.01]), np.array([-0.18, 0.40, 0.01])
        tcp_z = PUSH_HEIGHT_M + cfg.gripper_geometry().tcp_above_tip_m
        legs = push_legs(here, np.array([*start[:2], tcp_z]), np.array([*end[:2], tcp_z]), 0.08)
        assert cell.push(start, end, 0.08).run() is MotionStatus.SUCCEEDED
        path = np.array(cell.tcp_path)
        assert sum(leg.pose is not None for leg in legs) >= 3       # down, along, up at least
        for leg in legs:
            if leg.pose is not None:
                gap_m = float(np.min(np.linalg.norm(path - leg.pose[:3, 3], axis=1)))
                assert gap_m < 0.002, leg.label
    finally:
        cell.close()


def test_the_symmetric_gripper_turns_at_most_a_quarter_turn() -> None:
    tool = _at(0.0, 0.4, 0.2, yaw=0.2)
    assert nearest_symmetric_yaw(0.4, tool) == pytest.approx(0.4)
    assert nearest_symmetric_yaw(0.4 + math.pi, tool) == pytest.approx(0.4)
    assert nearest_symmetric_yaw(-2.9, tool) == pytest.approx(-2.9 + math.pi)


def test_a_linear_move_is_paced_by_the_slower_of_travel_and_rotation() -> None:
    here = _at(0.0, 0.4, 0.2)
    straight = linear_profile(here, _at(0.1, 0.4, 0.2), 0.5, 2.0)
    assert straight.duration == pytest.approx(Trapezoid(0.1, 0.5, 2.0).duration)
    # the same 10 cm with a half-turn of the wrist takes the rotation's time (pi at 1.5 rad/s)
    turning = linear_profile(here, _at(0.1, 0.4, 0.2, yaw=math.pi / 2), 0.5, 2.0)
    assert turning.duration == pytest.approx(Trapezoid(math.pi / 2, 1.5, 4.0).duration)
    assert turning.duration > 2 * straight.duration
    assert linear_profile(here, here, 0.5, 2.0) is None


def test_trapezoid_durations_and_positions() -> None:
    long = Trapezoid(1.0, 0.5, 3.0)        # cruises at 0.5 m/s
    assert long.duration == pytest.approx(2.0 + 0.5 / 3.0)
    assert long.at(long.duration) == pytest.approx((1.0, 0.0))
    short = Trapezoid(0.01, 0.5, 1.0)      # never reaches 0.5 m/s: triangular
    assert short.duration == pytest.approx(2 * math.sqrt(0.01 / 1.0))
    assert short.at(short.duration / 2)[0] == pytest.approx(0.005)


def test_the_strike_joint_speed_check_agrees_with_the_simulated_arm() -> None:
    """The kinematic check the real cell and dry-run use, against the simulated arm's own
    roll-out of the same strike lines (its `peak_joint_speed_ratio`, or its refusal)."""
    cfg = CellConfig()
    sim = SimCell(cfg, None, seed=0)
    base_inv = np.linalg.inv(cfg.robot_base_pose())
    tool = cfg.gripper_geometry().tcp_transform()
    strikes = [((-0.15, 0.33, 0.03), (0.3, 1.0, 0.0), 0.6),
               ((0.15, 0.50, 0.03), (-1.0, 0.2, 0.0), 1.4),
               ((0.0, 0.30, 0.03), (1.0, 0.0, 0.0), 1.4)]       # too fast for the base joint
    try:
        for contact, direction, speed in strikes:
            path = checked_strike(sim.envelope, np.array(contact), np.array(direction), speed)
            q = sim.robot.joint_positions()
            rot = down_rotation(nearest_symmetric_yaw(
                math.atan2(path.direction[1], path.direction[0]), sim.robot.fk_tcp_world(q)))
            ratio = strike_joint_speed_ratio(path, rot, base_inv, tool, q)
            problem = strike_kinematics_problem(path, rot, base_inv, tool, q)
            motion = sim.strike(np.array(contact), np.array(direction), speed)
            if motion.run() is MotionStatus.SUCCEEDED:
                assert ratio == pytest.approx(motion.result["peak_joint_speed_ratio"], rel=0.01)
                assert problem is None
            else:
                assert ratio > 0.98 and problem == motion.error
            assert sim.move_to_scan().run() is MotionStatus.SUCCEEDED
    finally:
        sim.close()


# The arm after a push at the far edge of the workspace, elbow down (hybrid seven-e, reality
# seed 2, gap 0.2): its TCP at (-0.250, 0.653, 0.150) m.
ELBOW_DOWN_Q = np.array([-1.361855365715582, 0.20212424700149598, -1.2958899938807584,
                         -0.47703057992102865, -1.5707963267946057, 1.5616323325768222])


def test_the_way_to_the_scan_pose_lifts_first_where_a_joint_move_would_leave_the_box() -> None:
    cfg = CellConfig()
    env = SafetyEnvelope.from_config(cfg)
    base, tool = cfg.robot_base_pose(), cfg.gripper_geometry().tcp_transform()
    q_scan = scan_joints(cfg)
    with pytest.raises(SafetyError, match="tcp_box: scan .joint move.: TCP waypoint"):
        checked_joint_move(env, ELBOW_DOWN_Q, q_scan, base, tool, "scan")
    lift, over = scan_route(env, ELBOW_DOWN_Q, q_scan, base, tool, "scan")
    assert (lift.label, over.label) == ("scan: lift", "scan: joint move")
    here = (base @ ur5.fk(ELBOW_DOWN_Q, tool_offset=tool))[:3, 3]
    up = (base @ ur5.fk(lift.q, tool_offset=tool))[:3, 3]
    assert np.allclose(up[:2], here[:2], atol=1e-6)
    assert up[2] == pytest.approx(cfg.scan.tcp_position_m[2], abs=1e-6)
    assert np.array_equal(over.q, q_scan)
    # where the direct joint move keeps in the box, it is the one move
    (direct,) = scan_route(env, q_scan + 0.1, q_scan, base, tool, "home")
    assert direct.label == "home: joint move"


def test_the_simulated_arm_goes_to_the_scan_pose_from_elbow_down() -> None:
    cell = SimCell(CellConfig())
    try:
        cell.robot.reset_joints(ELBOW_DOWN_Q)
        m = cell.move_to_scan()
        assert m.run() is MotionStatus.SUCCEEDED, m.error
        assert np.allclose(cell.tcp_position(), cell.config.scan.tcp_position_m, atol=0.005)
        assert max(p[1] for p in cell.tcp_path) <= cell.config.safety.tcp_max_m[1]
    finally:
        cell.close()
