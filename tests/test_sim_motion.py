"""Motion primitives of the simulated arm in the real SimWorld: strike speed at contact, pick
and place, neighbour refusal, cancel, non-blocking polling, and no piece moved but by contact."""

import math

import numpy as np
import pytest

from soma_bt.cell.config import CellConfig
from soma_bt.cell.sim import motion as mo
from soma_bt.cell.sim.robot import SimRobot
from soma_bt.cell.sim.world import SimWorld
from soma_bt.physics.params import nominal_params

CFG = CellConfig()
S = CFG.task.cube_size_m
IDENTITY = np.array([0, 0, 0, 1.0])


@pytest.fixture
def cell():
    world = SimWorld(CFG, nominal_params(CFG))
    robot = SimRobot(world.client, CFG.robot.base_position_m,
                     math.radians(CFG.robot.base_yaw_deg),
                     camera_in_flange=CFG.camera_in_flange())
    world.apply_gripper_contact(robot.body_id, list(robot.link_ids))
    yield world, robot
    world.close()


def _add(world, letter, x, y):
    world.add_piece(letter, np.array([x, y, S / 2]), IDENTITY)


@pytest.mark.parametrize(("speed", "direction"), [
    (0.2, (1.0, 0.0)), (0.6, (1.0, 0.0)), (1.2, (1.0, 0.0)), (0.8, (0.0, 1.0)),
    (1.2, (-0.6, 0.8)),
])
def test_strike_reaches_the_commanded_speed_at_contact(cell, speed, direction):
    world, robot = cell
    _add(world, "T", 0.0, 0.45)
    world.settle(0.3)
    centre = world.cube_centres("T").mean(axis=0)
    u = np.array([*direction, 0.0])
    u /= np.linalg.norm(u)
    contact = centre - 0.03 * u
    contact[2] = 0.022
    m = mo.strike(world, robot, contact, u, speed, accel_mps2=10.0, approach_m=0.15,
                  follow_through_m=0.08, retract_m=0.08)
    assert m.run() is mo.MotionStatus.SUCCEEDED, m.error
    r = m.result
    assert r["contact"] and r["contact_piece"] == "T"
    assert abs(r["contact_speed_mps"] - speed) / speed < 0.10
    moved = world.cube_centres("T").mean(axis=0) - centre
    assert moved @ u > 0.01  # the piece was hit along the strike direction
    assert m.log and m.log[-1][0] == pytest.approx(world.sim_time_s)
    assert robot.tcp_pose()[0][2] > contact[2] + 0.07  # retracted upward


def test_a_strike_reaching_two_pieces_in_one_step_names_the_one_it_reached_first(cell):
    """At 1.2 m/s the fingers cover 5 mm per step: here they reach V and, 0.1 mm further on,
    L within one step (V 0.22 mm deep, L 0.12 mm), and the contact is V's, the deeper, not the
    first by letter."""
    world, robot = cell
    world.add_piece("V", np.array([0.0125, 0.463, S / 2]), IDENTITY)   # -x face at x 0.0
    world.add_piece("L", np.array([0.0126, 0.412, S / 2]), IDENTITY)   # at x 0.0001
    world.settle(0.3)
    m = mo.strike(world, robot, np.array([-0.03, 0.45, 0.022]), np.array([1.0, 0.0, 0.0]),
                  1.2, accel_mps2=10.0, approach_m=0.15, follow_through_m=0.08,
                  retract_m=0.08)
    assert m.run() is mo.MotionStatus.SUCCEEDED, m.error
    assert m.result["contact_piece"] == "V"


def test_strike_too_fast_for_the_joints_is_refused_before_moving(cell):
    world, robot = cell
    q0 = robot.joint_positions()
    m = mo.strike(world, robot, np.array([0.0, 0.40, 0.022]), np.array([0.0, -1.0, 0.0]), 1.2,
                  accel_mps2=10.0, approach_m=0.15, follow_through_m=0.08, retract_m=0.08)
    assert m.poll(100) is mo.MotionStatus.FAILED
    assert "speed limit" in m.error and m.steps == 0
    assert np.allclose(robot.joint_positions(), q0)
    short = mo.strike(world, robot, np.array([0.0, 0.45, 0.022]), np.array([1.0, 0, 0]), 1.0,
                      accel_mps2=5.0, approach_m=0.05, follow_through_m=0.08, retract_m=0.08)
    assert short.run() is mo.MotionStatus.FAILED and "approach" in short.error


def test_isolated_piece_is_picked_and_placed_in_the_bin(cell):
    world, robot = cell
    _add(world, "T", 0.0, 0.45)
    world.settle(0.3)
    cube = world.cube_centres("T")[0]  # end cube (0,0,0): free on both sides along y
    seen = []
    m = mo.pick(world, robot, np.array([cube[0], cube[1], 0.02]), math.pi / 2, 0.05,
                on_grasp=lambda motion: seen.append(world.sim_time_s))
    assert m.run() is mo.MotionStatus.SUCCEEDED, m.error
    assert m.result["piece"] == "T" and robot.held_piece == "T"
    assert seen == [m.result["grasp_time_s"]]
    assert [b["piece"] for b in m.result["table_at_grasp"]] == ["T"]
    assert world.cube_centres("T")[:, 2].min() > 0.08  # lifted by the arm
    bin_xy = np.asarray(CFG.bin.centre_m)
    place = mo.place(world, robot, np.array([*bin_xy, 0.06]))
    assert place.run() is mo.MotionStatus.SUCCEEDED, place.error
    assert place.result["piece"] == "T" and robot.held_piece is None
    world.settle(1.0)
    centres = world.cube_centres("T")
    half = np.asarray(CFG.bin.size_m) / 2
    assert np.all(np.abs(centres[:, :2] - bin_xy) < half)
    assert centres[:, 2].max() < CFG.bin.wall_height_m + S


@pytest.mark.parametrize("piece", ["L", "V", "T"])
def test_the_close_of_a_pick_barely_moves_the_piece(cell, piece):
    """The fingers close on a piece at the grasp speed: the pad that reaches it first shoves it
    by less than 0.4 mm; at the finger speed these moved 0.66-0.74 mm (and 0.94 mm, the median
    over the picks of whole runs), which ate into vision's isolation margin (README,
    Benchmarks, `grasp_shift.py`)."""
    world, robot = cell
    _add(world, piece, 0.0, 0.45)
    world.settle(0.3)
    cubes = world.cube_centres(piece)
    cube = cubes[np.argmax(cubes[:, 0])]   # the +x end cube: free on both sides along y
    before = cubes.mean(axis=0)
    at_grasp = []
    m = mo.pick(world, robot, np.array([cube[0], cube[1], 0.02]), math.pi / 2, 0.045,
                on_grasp=lambda _: at_grasp.append(world.cube_centres(piece).mean(axis=0)))
    assert m.run() is mo.MotionStatus.SUCCEEDED, m.error
    assert np.linalg.norm((at_grasp[0] - before)[:2]) < 0.4e-3


def test_pick_touching_a_neighbour_fails_and_does_not_drag_it(cell):
    world, robot = cell
    _add(world, "T", 0.0, 0.45)
    _add(world, "V", 0.0, 0.39)  # V's (0,1) cube 10 mm from T's end cube, under a pad
    world.settle(0.3)
    before = {k: world.cube_centres(k) for k in ("T", "V")}
    m = mo.pick(world, robot, np.array([0.0, 0.45, 0.02]), math.pi / 2, 0.05)
    assert m.run() is mo.MotionStatus.FAILED
    assert "neighbour V" in m.error and robot.held_piece is None
    world.settle(0.5)
    assert np.max(np.abs(world.cube_centres("V") - before["V"])) < 2e-3
    assert np.max(np.abs(world.cube_centres("T") - before["T"])) < 2e-3
    assert robot.tcp_pose()[0][2] > 0.08  # lifted away


def test_pick_centred_over_a_joint_between_cubes_grasps_the_piece(cell):
    # A Z's centre of mass lies on the joint between its middle cubes (the cells' pitch is
    # edge + joint, as in a formation; 2 mm here, 0.5 mm by default): nothing is straight
    # below the TCP, yet the piece is between the fingers and must be grasped.
    world, robot = cell
    pitch = S + 0.002
    world.add_piece("Z", np.array([0.0, 0.45, S / 2]), IDENTITY, pitch_m=pitch)
    world.settle(0.3)
    com = world.cube_centres("Z").mean(axis=0)
    m = mo.pick(world, robot, np.array([com[0], com[1], 0.02]), 0.0, 0.07)
    assert m.run() is mo.MotionStatus.SUCCEEDED, m.error
    assert m.result["piece"] == "Z" and robot.held_piece == "Z"


def test_pick_with_nothing_under_the_gripper_fails(cell):
    world, robot = cell
    _add(world, "L", 0.1, 0.40)
    world.settle(0.2)
    m = mo.pick(world, robot, np.array([-0.1, 0.45, 0.02]), 0.0, 0.05)
    assert m.run() is mo.MotionStatus.FAILED and "no piece" in m.error


def test_cancel_decelerates_within_the_cap_and_comes_to_rest(cell):
    world, robot = cell
    accel = 1.0
    m = mo.move_linear(world, robot, np.array([0.2, 0.55, 0.2]), mo.down_quat(0.5), 0.4, accel)
    assert m.poll(110) is mo.MotionStatus.RUNNING
    n_before = len(m.log)
    m.cancel()
    assert m.run() is mo.MotionStatus.FAILED and m.error == "cancelled"
    t = np.array([s[0] for s in m.log])
    x = np.array([s[1] for s in m.log])
    speed = np.linalg.norm(np.diff(x, axis=0), axis=1) / np.diff(t)
    assert speed[n_before - 2] > 0.3  # it was moving fast when cancelled
    decel = -np.diff(speed[n_before - 2:]) / np.diff(t)[n_before - 1:]
    assert decel.max() < 1.2 * accel
    assert np.max(np.abs(robot.joint_velocities())) < 0.01
    assert np.linalg.norm(robot.tcp_velocity()[0]) < 1e-3
    assert np.linalg.norm(x[-1] - np.array([0.2, 0.55, 0.2])) > 0.05  # stopped short


def test_poll_advances_at_most_the_given_number_of_steps(cell):
    world, robot = cell
    m = mo.move_joints(world, robot, robot.default_home_q() + 0.2, speed_rad_s=1.0)
    t0 = world.sim_time_s
    assert m.poll(10) is mo.MotionStatus.RUNNING
    assert m.steps == 10 and world.sim_time_s == pytest.approx(t0 + 10 * world.dt_s)
    assert m.robot_time_s == pytest.approx(10 * world.dt_s)
    assert m.run() is mo.MotionStatus.SUCCEEDED
    assert np.allclose(robot.joint_positions(), robot.default_home_q() + 0.2, atol=1e-3)


def test_moves_that_do_not_touch_pieces_leave_them_where_they_are(cell):
    world, robot = cell
    _add(world, "L", -0.1, 0.40)
    _add(world, "Z", 0.08, 0.50)
    world.settle(0.3, min_time_s=1.0)  # resting contacts converge slowly at contact ERP 0.02
    before = {k: world.cube_centres(k) for k in ("L", "Z")}
    moves = [
        mo.move_linear(world, robot, np.array([-0.1, 0.42, 0.10]), mo.down_quat(0.3), 0.3, 1.0),
        mo.move_linear(world, robot, np.array([0.1, 0.50, 0.10]), mo.down_quat(-1.0), 0.3, 1.0),
        mo.move_joints(world, robot, robot.default_home_q(), 1.5),
    ]
    for m in moves:
        assert m.run() is mo.MotionStatus.SUCCEEDED, m.error
        assert not m.piece_contacts()
    for k, c in before.items():
        assert np.max(np.abs(world.cube_centres(k) - c)) < 1e-4


def test_push_moves_the_piece_along_the_segment(cell):
    world, robot = cell
    _add(world, "T", 0.0, 0.45)
    world.settle(0.3)
    before = world.cube_centres("T").mean(axis=0)
    # TCP ends at x = 0: the leading pad face (8 mm ahead) passes T's face (x = -12.5 mm).
    m = mo.push(world, robot, np.array([-0.07, 0.45]), np.array([0.0, 0.45]), 0.05, 0.5, 0.005)
    assert m.run() is mo.MotionStatus.SUCCEEDED, m.error
    assert m.result["touched"] == ["T"]
    assert min(pos[2] for _, pos in m.log) == pytest.approx(0.005 + 0.015, abs=1e-3)
    world.settle(1.0)
    moved = world.cube_centres("T").mean(axis=0) - before
    assert moved[0] == pytest.approx(0.0205, abs=0.005)
    assert abs(moved[1]) < 0.005
