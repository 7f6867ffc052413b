"""The simulated cell through its Cell interface: set-up, camera, safety, pick and place."""

import math

import numpy as np
import pytest

from soma_bt.cell.base import Cell, MotionStatus
from soma_bt.cell.config import CellConfig
from soma_bt.cell.dryrun import DryRunCell
from soma_bt.cell.safety import SafetyError
from soma_bt.cell.sim.cell import SimCell
from soma_bt.soma.formation import cube_centres_world, load_formation, parse_formation

CFG = CellConfig()
S = CFG.task.cube_size_m


@pytest.fixture(scope="module")
def cell():
    c = SimCell(CFG, load_formation("three-a"), seed=0)
    yield c
    c.close()


def test_sim_cell_implements_the_cell_interface(cell):
    assert isinstance(cell, Cell)
    assert cell.backend == "sim"


def test_formation_is_placed_where_the_file_says(cell):
    f = cell.formation
    expected = cube_centres_world(f, S, tuple(CFG.workspace_centre_m()), math.radians(f.yaw_deg))
    for letter, cubes in expected.items():
        got = cell.world.cube_centres(letter)
        assert np.max(np.abs(np.sort(got, axis=0) - np.sort(cubes, axis=0))) < 1e-3
    assert cell.lost() == []


def test_scan_camera_looks_down_at_the_workspace(cell):
    frame = cell.capture()
    assert frame.rgb.shape == (CFG.camera.height_px, CFG.camera.width_px, 3)
    centre = np.array([*CFG.workspace_centre_m(), 0.0])
    u, v = frame.project(centre[None])[0]
    assert abs(u - CFG.camera.cx_px) < 40 and abs(v - CFG.camera.cy_px) < 40
    # the camera's optical axis points down: the table is at one depth across the image
    corners = frame.depth_m[[20, 20, -20], [20, -20, 20]]  # the bin sits in the 4th corner
    assert np.ptp(corners) < 0.02
    tcp = cell.tcp_position()
    assert np.linalg.norm(tcp - np.asarray(CFG.scan.tcp_position_m)) < 1e-3


def test_out_of_envelope_strike_is_refused_and_nothing_moves(cell):
    q0 = cell.robot.joint_positions().copy()
    blocks0 = cell.true_blocks()
    with pytest.raises(SafetyError) as err:
        cell.strike(np.array([0.0, 0.4, 0.027]), np.array([0, 1.0, 0]), 5.0)
    assert err.value.limit == "max_strike_speed_mps"
    with pytest.raises(SafetyError) as err:
        cell.push(np.array([0.0, 0.4, -0.05]), np.array([0, 0.5, 0.02]), 0.1)
    assert err.value.limit == "tcp_box"
    assert np.allclose(cell.robot.joint_positions(), q0)
    assert cell.true_blocks() == blocks0


def test_a_pick_or_push_into_the_bin_is_refused_and_nothing_moves(cell):
    q0 = cell.robot.joint_positions().copy()
    blocks0 = cell.true_blocks()
    with pytest.raises(SafetyError) as err:     # open fingers along x beside the bin's wall
        cell.pick("V", np.array([0.32, 0.30, 0.019]), 0.0, 0.045)
    assert err.value.limit == "keep_out"
    with pytest.raises(SafetyError) as err:     # a push whose line ends in the wall
        cell.push(np.array([0.30, 0.30, 0.05]), np.array([0.35, 0.30, 0.05]), 0.05)
    assert err.value.limit == "keep_out"        # checked at push height, not the plan's z
    assert np.allclose(cell.robot.joint_positions(), q0)
    assert cell.true_blocks() == blocks0


def test_isolated_piece_is_picked_into_the_bin_and_logged():
    f = parse_formation('name = "lone"\nlayers = ["""\nTTT\n.T.\n"""]\n', "<test>")
    c = SimCell(CFG, f, seed=0)
    try:
        cubes = c.world.cube_centres("T")
        bar = cubes[np.argsort(cubes[:, 1])][-3:]  # the three-cube bar (far row)
        grasp = bar.mean(axis=0)
        grasp[2] = 0.018
        m = c.pick("T", grasp, math.pi / 2, 0.06)  # closing axis along y, across the bar
        assert m.run() is MotionStatus.SUCCEEDED, m.error
        assert c.picks_log and c.picks_log[0]["piece"] == "T"
        assert [b["piece"] for b in c.picks_log[0]["table"]["blocks"]] == ["T"]
        assert c.place().run() is MotionStatus.SUCCEEDED
        assert c.picked == ["T"] and c.true_blocks() == [] and c.lost() == []
        assert c.robot_time_s > 1.0
    finally:
        c.close()


def test_struck_piece_slides_as_coulomb_friction_predicts():
    """A piece struck by the arm slides v^2 / (2 mu g) for its measured post-impact speed."""
    f = parse_formation('name = "one"\nlayers = ["""\nLLL\nL..\n"""]\n', "<test>")
    c = SimCell(CFG, f, seed=0)
    try:
        cubes = c.world.cube_centres("L")
        contact = np.array([cubes[:, 0].mean(), cubes[:, 1].min() - S / 2 - 0.012, 0.027])
        start = c.world.cube_centres("L").mean(axis=0)
        m = c.strike(contact, np.array([0.0, 1.0, 0.0]), 0.3)
        peak = 0.0
        peak_pos = start
        while m.poll() is MotionStatus.RUNNING:
            v = np.linalg.norm(c.world.velocities()["L"][0][:2])
            if v > peak:
                peak, peak_pos = v, c.world.cube_centres("L").mean(axis=0)
        assert m.status is MotionStatus.SUCCEEDED, m.error
        c.world.settle(3.0)
        travelled = np.linalg.norm((c.world.cube_centres("L").mean(axis=0) - peak_pos)[:2])
        predicted = peak**2 / (2 * CFG.physics.friction_piece_table * 9.81)
        assert peak > 0.3  # e > 0: the piece leaves faster than the gripper (scatter)
        assert abs(travelled - predicted) / predicted < 0.3
    finally:
        c.close()


def test_transits_are_held_to_the_ordinary_speed_cap():
    """A push (0.08 m/s) and a strike (strike caps) were checked at their own line's speed
    only; their transits and lifts run at 0.5 m/s, over a cell file's lower ordinary cap."""
    cfg = CellConfig()
    cfg.safety.max_speed_mps = 0.3
    slow = SimCell(cfg)
    try:
        q = slow.robot.joint_positions()
        with pytest.raises(SafetyError, match=r"max_speed_mps: push \(push: across\)"):
            slow.push(np.array([0.0, 0.40, 0.018]), np.array([0.05, 0.40, 0.018]), 0.08)
        with pytest.raises(SafetyError, match=r"max_speed_mps: strike \(strike: across\)"):
            slow.strike(np.array([0.0, 0.42, 0.03]), np.array([1.0, 0.0, 0.0]), 0.5)
        assert np.allclose(slow.robot.joint_positions(), q)
    finally:
        slow.close()


def test_joint_moves_are_held_to_the_joint_moves_tcp_speed_cap():
    """Moves to the scan pose ran at 1.5 rad/s, up to 0.8 m/s at the TCP, whatever the cell
    file said. With `max_joint_tcp_speed_mps` at 0.2 the simulated arm's TCP stays under it
    (here back from a push in the box's near corner), and a dry run times the slowed move as
    the simulated arm takes it."""
    def scan_from_the_corner(cfg: CellConfig) -> tuple[float, float]:
        sim, dry = SimCell(cfg), DryRunCell(cfg)
        try:
            corner = np.array([-0.36, 0.12, 0.01]), np.array([-0.36, 0.20, 0.01])
            assert sim.push(*corner, 0.08).run() is MotionStatus.SUCCEEDED
            assert dry.push(*corner, 0.08).poll() is MotionStatus.SUCCEEDED
            n, t0 = len(sim.tcp_path), sim.robot_time_s
            assert sim.move_to_scan().run() is MotionStatus.SUCCEEDED
            seconds = sim.robot_time_s - t0
            path = np.array(sim.tcp_path[n - 1:])
            dt = seconds / (len(path) - 1)        # one poll's worth of physics per point
            fastest = float(np.max(np.linalg.norm(np.diff(path, axis=0), axis=1))) / dt
            motion = dry.move_to_scan()
            assert motion.poll() is MotionStatus.SUCCEEDED
            assert motion.duration_s == pytest.approx(seconds, rel=0.03)
            return fastest, seconds
        finally:
            sim.close()
            dry.close()

    fast, fast_s = scan_from_the_corner(CellConfig())
    cfg = CellConfig()
    cfg.safety.max_joint_tcp_speed_mps = 0.2
    slow, slow_s = scan_from_the_corner(cfg)
    assert fast > 0.5
    assert 0.15 < slow < 0.2 * 1.05
    assert slow_s > 2.0 * fast_s


def test_a_motion_started_while_another_runs_is_refused(cell):
    first = cell.move_to_scan()
    with pytest.raises(SafetyError, match="one_motion"):
        cell.push(np.array([0.0, 0.40, 0.018]), np.array([0.05, 0.40, 0.018]), 0.08)
    assert first.run() is MotionStatus.SUCCEEDED


def test_a_push_failing_on_the_way_leaves_the_arm_where_it_stopped():
    """Far in the box corner the reference runs through a singularity into a joint limit and
    the push fails on the way: the motors kept that runaway reference as their target, the arm
    then drove 23 cm below the table (out of the box) and the next move to scan dragged it
    there. Now the arm holds where it stopped and the next motion starts from there."""
    sim = SimCell(CellConfig())
    try:
        far = sim.push(np.array([0.45, 0.72, 0.01]), np.array([0.52, 0.72, 0.01]), 0.08)
        assert far.run() is MotionStatus.FAILED
        stopped = sim.tcp_position()
        sim.world.step(240)
        assert np.linalg.norm(sim.tcp_position() - stopped) < 0.005
        n = len(sim.tcp_path)
        assert sim.move_to_scan().run() is MotionStatus.SUCCEEDED
        assert min(p[2] for p in sim.tcp_path[n:]) > 0.3
        assert np.allclose(sim.tcp_position(), sim.config.scan.tcp_position_m, atol=0.005)
    finally:
        sim.close()


def test_a_physics_blow_up_stops_the_motion_and_the_cell_refuses_every_later_command():
    import pybullet as p

    from soma_bt.cell.base import CellFault

    sim = SimCell(CFG, load_formation("three-a"), seed=0)
    try:
        push = sim.push(np.array([-0.05, 0.45, 0.01]), np.array([0.0, 0.45, 0.01]), 0.08)
        p.resetBaseVelocity(sim.world.piece_ids["T"], [0.0, 0.0, 300.0], [0.0, 0.0, 0.0],
                            physicsClientId=sim.world.client)   # no motion of the cell does this
        assert push.run() is MotionStatus.FAILED
        assert "physics: the simulation blew up" in sim.fault
        for command in (sim.move_to_scan, sim.move_home, sim.capture):
            with pytest.raises(CellFault, match="physics: the simulation blew up"):
                command()
        assert "T" in sim.world.lost_pieces()                   # it rose above the safety box
    finally:
        sim.close()
