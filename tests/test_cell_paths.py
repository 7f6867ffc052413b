"""The motion geometry every backend shares: transit routes, tool-down rotations, the
symmetric gripper's yaw, and the speed profiles of linear moves."""

from __future__ import annotations

import math

import numpy as np
import pytest

from soma_bt.cell.base import MotionStatus
from soma_bt.cell.config import CellConfig
from soma_bt.cell.paths import (
    TRANSIT_Z_M,
    Trapezoid,
    checked_strike,
    down_rotation,
    linear_profile,
    nearest_symmetric_yaw,
    pose_of,
    strike_joint_speed_ratio,
    strike_kinematics_problem,
    transit_route,
)
from soma_bt.cell.sim.cell import SimCell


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
