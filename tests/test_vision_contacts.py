"""Thick contours and contacts on the metric raster, and push arrows along the contact seam."""

import math

import numpy as np
import pybullet as p
import pytest

from soma_bt.cell.config import CellConfig
from soma_bt.cell.sim.camera import render
from soma_bt.cell.sim.world import SimWorld
from soma_bt.physics.params import nominal_params
from soma_bt.soma.distance import piece_distance
from soma_bt.transforms import quaternion_from_matrix, rot_z
from soma_bt.vision.contacts import (
    find_contacts,
    raster_pitch_for,
    thick_radius_cells,
)
from soma_bt.vision.evaluate import resting_origin, scan_camera
from soma_bt.vision.raster import Footprint, TableGrid
from soma_bt.vision.scene import VisionParams, perceive

CFG = CellConfig()
S = CFG.task.cube_size_m
C = CFG.task.clearance_m


def test_pitch_makes_the_clearance_an_even_number_of_cells():
    for target in (0.0005, 0.0007, 0.001):
        pitch = raster_pitch_for(C, target)
        cells = C / pitch
        assert abs(cells - round(cells)) < 1e-9 and round(cells) % 2 == 0
    assert raster_pitch_for(0.02, 0.0005) == pytest.approx(0.0005)
    assert thick_radius_cells(0.02, 0.0005) == pytest.approx(20.5)


@pytest.mark.parametrize("axis", [0, 1])
def test_grown_footprints_overlap_exactly_below_the_clearance(axis):
    """Two square footprints D cells apart (nearest cell centres) along a grid axis are in
    contact exactly when D * pitch <= clearance."""
    pitch = raster_pitch_for(C, 0.0005)
    n_c = round(C / pitch)
    grid = TableGrid(0.0, 1.0, pitch, (400, 400))
    square = np.ones((30, 30), bool)
    for d in range(n_c - 3, n_c + 4):
        a = Footprint("L", 100, 100, square, np.zeros((0, 3)))
        offset = (100 + 29 + d, 100) if axis == 0 else (100, 100 + 29 + d)
        b = Footprint("T", *offset, square, np.zeros((0, 3)))
        result = find_contacts(grid, {"L": a, "T": b}, C)
        assert bool(result.overlaps) == (d * pitch <= C + 1e-12), d
        assert result.isolated == ([] if d * pitch <= C + 1e-12 else ["L", "T"])


def _pair_world(gap_m: float, yaw: float, shift: float = 0.0) -> SimWorld:
    """L with T beside its long side (along the turned x axis) at a gap, both flat."""
    world = SimWorld(CFG, nominal_params(CFG))
    rot = rot_z(yaw)
    base = np.array([-0.01, 0.40])
    world.add_piece("L", resting_origin("L", rot, base, S), quaternion_from_matrix(rot))
    other = base + rot[:2, :2] @ np.array([shift, 2 * S + gap_m])
    world.add_piece("T", resting_origin("T", rot, other, S), quaternion_from_matrix(rot))
    return world


@pytest.mark.parametrize("gap_mm,yaw_deg", [(17.0, 0.0), (19.0, 33.0), (21.0, 33.0),
                                            (23.0, 71.0), (0.3, 12.0)])
def test_rendered_pairs_are_judged_against_the_true_distance(gap_mm, yaw_deg):
    world = _pair_world(gap_mm / 1000, math.radians(yaw_deg), shift=-S)
    try:
        g = {x.letter: x for x in world.geometries()}
        true_close = piece_distance(g["L"], g["T"]) < C
        frame, _ = render(world.client, scan_camera(), CFG.camera)
    finally:
        world.close()
    scene = perceive(frame, CFG, params=VisionParams(isolation_margin_m=0.0))  # raw judgement
    assert sorted(p.letter for p in scene.pieces) == ["L", "T"]
    assert bool(scene.contacts) == true_close
    assert scene.clusters == ([["L", "T"]] if true_close else [])
    assert scene.isolated == ([] if true_close else ["L", "T"])


@pytest.mark.parametrize("gap_mm,clustered", [(20.6, True), (21.0, True), (23.0, False)])
def test_the_isolation_margin_keeps_picks_off_the_threshold(gap_mm, clustered):
    # By default pieces closer than clearance + 1.5 mm count as touching: a piece judged
    # isolated is safe to pick although perception errs by a fraction of a millimetre.
    world = _pair_world(gap_mm / 1000, math.radians(33.0), shift=-S)
    try:
        frame, _ = render(world.client, scan_camera(), CFG.camera)
    finally:
        world.close()
    scene = perceive(frame, CFG)
    assert scene.clearance_m == pytest.approx(C + VisionParams().isolation_margin_m)
    assert scene.clusters == ([["L", "T"]] if clustered else [])
    assert scene.isolated == ([] if clustered else ["L", "T"])


def test_push_arrow_runs_along_the_seam_and_separates_the_pair():
    yaw = math.radians(100.0)  # the long seam runs roughly away from the robot (+y)
    world = _pair_world(0.0003, yaw)
    try:
        frame, _ = render(world.client, scan_camera(), CFG.camera)
        scene = perceive(frame, CFG)
        assert [c.pair for c in scene.contacts] == [("L", "T")]
        arrow = scene.contacts[0].arrow
        assert arrow.reliable
        seam = rot_z(yaw)[:2, 0]
        assert abs(float(arrow.direction_xy @ seam)) > 0.97  # the PCA long axis
        assert arrow.end_m[1] > arrow.start_m[1]  # from the robot side, away from it
        assert arrow.start_px[1] > arrow.end_px[1]  # starts low in the image
        assert arrow.length_m > CFG.gripper.finger_width_m
        # The two pieces lie on either side of the arrow line.
        normal = np.array([-arrow.direction_xy[1], arrow.direction_xy[0]])
        sides = [float((scene.piece(k).pose.position_m[:2] - arrow.start_m[:2]) @ normal)
                 for k in ("L", "T")]
        assert sides[0] * sides[1] < 0
        # A thin finger driven along the arrow wedges the pieces apart.
        g = {x.letter: x for x in world.geometries()}
        before = piece_distance(g["L"], g["T"])
        start = arrow.start_m[:2] - arrow.direction_xy * 0.01
        end = arrow.end_m[:2]
        col = p.createCollisionShape(p.GEOM_CYLINDER, radius=0.004, height=0.04,
                                     physicsClientId=world.client)
        finger = p.createMultiBody(1.0, col, -1, [*start, S], physicsClientId=world.client)
        joint = p.createConstraint(finger, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0],
                                   [*start, S], physicsClientId=world.client)
        for i in range(241):
            q = start + (end - start) * i / 240
            p.changeConstraint(joint, [*q, S], maxForce=200, physicsClientId=world.client)
            world.step(1)
        p.removeBody(finger, physicsClientId=world.client)
        world.settle(1.0)
        g = {x.letter: x for x in world.geometries()}
        assert piece_distance(g["L"], g["T"]) > before + 0.002
    finally:
        world.close()


@pytest.mark.parametrize("standing", [False, True])
def test_a_completed_footprint_covers_each_cube_square_whatever_the_rest_pose(standing):
    # A piece standing on an end has a vertical canonical axis: its cubes' squares were drawn
    # from the rotation's 2x2 block, of rank 1 then, as lines (40 cells instead of ~2200).
    from soma_bt.vision.raster import complete_footprint

    grid = TableGrid(-0.3, 0.8, 0.0005, (1600, 1200))
    empty = Footprint("V", 800, 600, np.zeros((1, 1), bool), np.zeros((0, 3)))
    tip = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])          # canonical y up
    rot = rot_z(math.radians(30)) @ (tip if standing else np.eye(3))
    fp = complete_footprint(empty, grid, np.array([[0.0, 0.45, 0.0125]]), rot, 0.025, 0.001)
    square_cells = (0.023 / 0.0005) ** 2
    assert fp.mask.sum() == pytest.approx(square_cells, rel=0.1)


@pytest.mark.parametrize("centre_x_m", [-0.085, 0.165])
def test_a_seam_across_the_image_is_pushed_away_from_the_robot(centre_x_m):
    # A band along x: every cell of its bottom image row is as low as the others, and the
    # first of them (argmax) put the reference point at the band's left end, so the push went
    # +x on either side of the robot. With the bottom row's mean, the reference point lies at
    # the middle and the push points away from the robot base (x = 0).
    from soma_bt.cell.frame import Frame
    from soma_bt.vision.arrows import push_arrow
    from soma_bt.vision.contacts import Overlap

    pitch = 0.0005
    grid = TableGrid(-0.3, 0.8, pitch, (1600, 1200))
    col0 = int(round((centre_x_m - 0.02 - grid.x_min_m) / pitch))
    row0 = int(round((grid.y_max_m - 0.452) / pitch))
    band = Overlap(("L", "T"), row0, col0, np.ones((8, 80), bool))     # 40 x 4 mm, along x
    frame = Frame(np.zeros((480, 640, 3), np.uint8), np.full((480, 640), 0.4, np.float32),
                  CFG.intrinsics(), CFG.scan_tcp_pose())
    arrow = push_arrow(band, grid, frame, 0.02, 1e-6, np.zeros(2))
    assert abs(arrow.direction_xy[0]) > 0.99                          # along the seam
    assert np.sign(arrow.direction_xy[0]) == np.sign(centre_x_m)      # away from the robot
