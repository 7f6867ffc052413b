"""The safety envelope refuses out-of-envelope motions, naming the limit."""

import numpy as np
import pytest

from soma_bt.cell.config import CellConfig
from soma_bt.cell.paths import checked_joint_move, checked_push, checked_strike
from soma_bt.cell.safety import SafetyEnvelope, SafetyError
from soma_bt.robot import ur5

ENV = SafetyEnvelope.from_config(CellConfig())
INSIDE = [np.array([0.0, 0.4, 0.1]), np.array([0.1, 0.5, 0.05])]


def test_a_move_inside_the_envelope_passes():
    ENV.check_move(INSIDE, 0.2, 1.0)
    ENV.check_strike(INSIDE, 1.2, 8.0)


@pytest.mark.parametrize("call, limit", [
    (lambda: ENV.check_move(INSIDE, 0.8, 1.0), "max_speed_mps"),
    (lambda: ENV.check_move(INSIDE, 0.2, 9.0), "max_accel_mps2"),
    (lambda: ENV.check_move(INSIDE, 0.0, 1.0), "max_speed_mps"),
    (lambda: ENV.check_move(INSIDE, float("nan"), 1.0), "max_speed_mps"),
    (lambda: ENV.check_strike(INSIDE, 2.0, 8.0), "max_strike_speed_mps"),
    (lambda: ENV.check_strike(INSIDE, 1.0, 80.0), "max_strike_accel_mps2"),
    (lambda: ENV.check_move([np.array([0.0, 0.4, -0.01])], 0.1, 1.0), "tcp_box"),
    (lambda: ENV.check_move([np.array([2.0, 0.4, 0.1])], 0.1, 1.0), "tcp_box"),
    (lambda: ENV.check_move([np.array([np.nan, 0.4, 0.1])], 0.1, 1.0), "tcp_box"),
])
def test_out_of_envelope_is_refused(call, limit):
    with pytest.raises(SafetyError) as err:
        call()
    assert err.value.limit == limit
    assert limit in str(err.value)


# The built-in bin's outer wall faces the workspace at x = 0.345 m (y 0.215..0.385 m), 0.03 m
# high; the pads are 8 mm thick, 22 mm wide, their tips 15 mm below the TCP.
BESIDE_BIN = np.array([0.32, 0.30, 0.019])      # a grasp 2.5 cm from the wall, tips 4 mm up


def test_the_fingers_keep_out_of_the_bin():
    """The TCP box holds the bin (pieces are placed there from above), so a pick, push or
    strike beside it would land the fingers on its wall unless the envelope keeps them out."""
    with pytest.raises(SafetyError) as err:     # fingers open along x: the outer pad's on it
        ENV.check_grasp_clear(BESIDE_BIN, np.array([1.0, 0.0]), 0.045, "pick V")
    assert err.value.limit == "keep_out"
    assert "pick V: the fingers would enter the bin (x 0.345..0.515 m" in str(err.value)
    ENV.check_grasp_clear(BESIDE_BIN, np.array([0.0, 1.0]), 0.045, "pick V")   # along y
    ENV.check_grasp_clear(BESIDE_BIN + [0, 0, 0.03], np.array([1.0, 0.0]), 0.045, "pick V")
    # closed fingers along a push: their front pad reaches 8 mm past the TCP
    with pytest.raises(SafetyError, match="keep_out: push: the fingers would enter the bin"):
        checked_push(ENV, np.array([0.30, 0.30, 0.018]), np.array([0.34, 0.30, 0.018]), 0.05)
    checked_push(ENV, np.array([0.30, 0.30, 0.018]), np.array([0.335, 0.30, 0.018]), 0.05)
    checked_push(ENV, np.array([0.30, 0.40, 0.018]), np.array([0.40, 0.40, 0.018]), 0.05)
    # a strike's line runs from its run-up (4.4 cm at 0.5 m/s) past its contact point by its
    # follow-through and braking (3.0 cm)
    with pytest.raises(SafetyError, match="keep_out: strike"):
        checked_strike(ENV, np.array([0.31, 0.30, 0.019]), np.array([1.0, 0.0, 0.0]), 0.5)
    with pytest.raises(SafetyError, match="keep_out: strike"):
        checked_strike(ENV, np.array([0.31, 0.30, 0.019]), np.array([-1.0, 0.0, 0.0]), 0.5)
    checked_strike(ENV, np.array([0.27, 0.30, 0.019]), np.array([1.0, 0.0, 0.0]), 0.5)


def test_a_joint_move_is_checked_along_its_path_not_only_at_its_end():
    """A joint move is no straight TCP line: swinging the base half a turn, the TCP arcs
    round it though both ends lie in a box (convex) that holds the chord between them."""
    cfg = CellConfig()
    base, tool = cfg.robot_base_pose(), cfg.gripper_geometry().tcp_transform()
    q0 = np.array([-1.2, -1.4, 1.2, -1.3, -1.57, 0.0])
    q1 = q0 + np.array([2.4, 0.0, 0.0, 0.0, 0.0, 0.0])
    ends = [(base @ ur5.fk(q, tool_offset=tool))[:3, 3] for q in (q0, q1)]
    lo, hi = np.minimum(*ends) - 0.01, np.maximum(*ends) + 0.01
    tight = SafetyEnvelope(lo, hi, 0.5, 3.0, 1.5, 12.0)
    tight.check_points(ends, "ends")                         # both ends inside
    with pytest.raises(SafetyError, match=r"tcp_box: home \(joint move\)"):
        checked_joint_move(tight, q0, q1, base, tool, "home")
    roomy = SafetyEnvelope(lo - 1.0, hi + 1.0, 0.5, 3.0, 1.5, 12.0)
    checked_joint_move(roomy, q0, q1, base, tool, "home")      # the whole arc inside


def _tcp_speeds(q0, q1, speed, accel, base, tool, dt=0.004):
    """The TCP speeds (m/s) of a synchronised joint trapezoid q0 -> q1, sampled every dt."""
    from soma_bt.cell.paths import Trapezoid

    span = float(np.max(np.abs(q1 - q0)))
    profile = Trapezoid(span, speed, accel)
    ts = np.arange(0.0, profile.duration + dt, dt)
    tcp = np.array([(base @ ur5.fk(q0 + (q1 - q0) * profile.at(t)[0] / span,
                                   tool_offset=tool))[:3, 3] for t in ts])
    return np.linalg.norm(np.diff(tcp, axis=0), axis=1) / dt


def test_a_joint_move_is_slowed_to_the_joint_moves_tcp_speed_cap():
    """Joint moves ran at 1.5 rad/s whatever their TCP did (0.8 m/s from over the bin); they
    now run at the joint speed that keeps the TCP within `max_joint_tcp_speed_mps` all along
    the arc, with the acceleration scaled so the same path is slowed uniformly in time."""
    cfg = CellConfig()
    base, tool = cfg.robot_base_pose(), cfg.gripper_geometry().tcp_transform()
    q0 = np.array([-1.2, -1.4, 1.2, -1.3, -1.57, 0.0])
    q1 = q0 + np.array([1.4, 0.3, -0.2, 0.0, 0.0, 0.5])
    box = ENV.tcp_min_m - 1.0, ENV.tcp_max_m + 1.0
    free = SafetyEnvelope(*box, 0.5, 3.0, 1.5, 12.0, max_joint_tcp_speed_mps=3.0)
    speed, accel = checked_joint_move(free, q0, q1, base, tool, "scan")
    assert (speed, accel) == (1.5, 2.0)                           # under the cap: unchanged
    fast = _tcp_speeds(q0, q1, speed, accel, base, tool).max()
    assert fast > 0.5
    capped = SafetyEnvelope(*box, 0.5, 3.0, 1.5, 12.0, max_joint_tcp_speed_mps=0.25)
    speed, accel = checked_joint_move(capped, q0, q1, base, tool, "scan")
    k = speed / 1.5
    assert 0.0 < k < 1.0 and accel == pytest.approx(2.0 * k * k)
    slow = _tcp_speeds(q0, q1, speed, accel, base, tool).max()
    assert 0.2 < slow <= 0.25 * 1.005               # within the cap, not far below it
    assert checked_joint_move(capped, q0, q0, base, tool, "scan") == (1.5, 2.0)  # no travel
