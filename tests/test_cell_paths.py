"""The motion geometry every backend shares: transit routes, tool-down rotations, the
symmetric gripper's yaw, and the speed profiles of linear moves."""

from __future__ import annotations

import math

import numpy as np
import pytest

from soma_bt.cell.paths import (
    TRANSIT_Z_M,
    Trapezoid,
    down_rotation,
    linear_profile,
    nearest_symmetric_yaw,
    pose_of,
    transit_route,
)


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
