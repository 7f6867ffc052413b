"""The pick planner: grasps across a narrow side, centred over the piece, refused when a
finger would touch a neighbour; place above the bin; nearest pieces first; grasps planned
from frames work in the simulated cell."""

import math

import numpy as np
import pytest
from test_planning_helpers import (
    CFG,
    NARROW_CFG,
    ON_EDGES_QUAT,
    S,
    cell_with,
    formation_cell,
    on_edges_cell,
    perceived,
)

from soma_bt.cell.safety import SafetyEnvelope, SafetyError
from soma_bt.planning.pick import (
    edge_grasp_candidates,
    finger_clearance,
    grasp_candidates,
    lies_on_a_face,
    order_picks,
    place_position,
    plan_pick,
)
from soma_bt.planning.virtual_world import PerceivedPiece, perceived_pieces
from soma_bt.transforms import matrix_from_quaternion


def test_grasp_is_across_one_cube_and_near_the_centre_of_mass():
    cell = cell_with(CFG, [("L", -0.05, 0.45, 0.3)])
    try:
        scene = perceived(cell)
        plan = plan_pick(scene, "L", CFG)
        assert plan is not None
        piece = perceived_pieces(scene)[0]
        assert S + 0.004 < plan.opening_m <= S + 0.021          # across one cube
        com = piece.centroid_m[:2]
        assert np.linalg.norm(plan.grasp_m[:2] - com) < 0.75 * S
        # the closing axis is one of the piece's horizontal axes
        axis = np.array([math.cos(plan.yaw_rad), math.sin(plan.yaw_rad)])
        rot = piece.rotation
        assert max(abs(axis @ rot[:2, 0]), abs(axis @ rot[:2, 1])) > 0.999
        z_tip = plan.grasp_m[2] - CFG.gripper_geometry().tcp_above_tip_m
        assert 0.002 < z_tip < S / 2
        # evaluation: the grasp holds in the simulated cell, and the piece goes to the bin
        m = cell.pick("L", plan.grasp_m, plan.yaw_rad, plan.opening_m)
        assert m.run().value == "SUCCEEDED", m.error
        assert cell.place().run().value == "SUCCEEDED"
    finally:
        cell.close()


@pytest.mark.parametrize(("letter", "rows"), [("Z", [1, 1, 2, 2, 2]), ("A", [1, 1, 2, 2]),
                                             ("B", [1, 1, 2, 2]), ("L", [1, 1, 1, 2, 3])])
def test_the_rows_of_a_flat_piece_are_found_at_every_yaw(letter, rows):
    # Z, A and B have their centre of mass half a cube off their cubes: rows counted from it
    # were split or merged by rounding (Z: a 75 mm "row" across both rows at 45 degrees, the
    # central 2-cube row missing at 0 degrees), at 40 of 91 yaws.
    from soma_bt.transforms import rot_z

    for deg in range(0, 91, 3):
        piece = PerceivedPiece(letter, np.array([0.0, 0.45, 0.0125]), rot_z(math.radians(deg)),
                               CFG.task.cube_size_m, pitch_m=CFG.task.cube_size_m + 0.0005)
        widths = sorted(round(g.width_m / CFG.task.cube_size_m)
                        for g in grasp_candidates(piece, CFG))
        assert widths == rows, (letter, deg)


def test_a_retry_takes_the_next_best_grasp():
    cell = cell_with(CFG, [("L", -0.05, 0.45, 0.3)])
    try:
        scene = perceived(cell)
        plans = [plan_pick(scene, "L", CFG, rank=k) for k in range(12)]
        assert all(p is not None for p in plans)
        key = [(tuple(np.round(p.grasp_m, 4)), round(p.yaw_rad, 4)) for p in plans]
        assert key[0] == (tuple(np.round(plan_pick(scene, "L", CFG).grasp_m, 4)),
                          round(plan_pick(scene, "L", CFG).yaw_rad, 4))
        assert key[1] != key[0]                      # the retry differs from the first try
        n = len(set(key))
        assert n >= 2 and key[n] == key[0]           # and the ranks cycle
    finally:
        cell.close()


def test_pick_refuses_a_grasp_whose_finger_would_touch_a_neighbour():
    cell = formation_cell("seven-a")       # T is boxed in by A, Z, V and L
    try:
        scene = perceived(cell)
        assert plan_pick(scene, "T", CFG) is None
        pieces = {pc.letter: pc for pc in perceived_pieces(scene)}
        others = [pc for k, pc in pieces.items() if k != "T"]
        for c in grasp_candidates(pieces["T"], CFG):
            assert finger_clearance(c, c.width_m + 0.008, pieces["T"], others, CFG) < 0.003
    finally:
        cell.close()


def test_close_neighbour_steers_the_grasp_and_the_fingers_stay_clear():
    # V alone would be grasped across its corner cube; an L 8 mm away blocks that side.
    cell = cell_with(CFG, [("V", 0.0, 0.45, 0.0), ("L", 0.0 + 2 * S + 0.008, 0.45, 0.0)])
    try:
        scene = perceived(cell)
        plan = plan_pick(scene, "V", CFG)
        assert plan is not None
        pieces = {pc.letter: pc for pc in perceived_pieces(scene)}
        blocked = [c for c in grasp_candidates(pieces["V"], CFG)
                   if finger_clearance(c, c.width_m + 0.008, pieces["V"], [pieces["L"]],
                                       CFG) < 0.003]
        assert blocked, "the neighbour should block some grasps"
        for c in blocked:   # the plan is none of the blocked grasps
            assert np.linalg.norm(c.centre_xy - plan.grasp_m[:2]) > 1e-3 or \
                abs(math.sin(c.yaw_rad - plan.yaw_rad)) > 0.5
        m = cell.pick("V", plan.grasp_m, plan.yaw_rad, plan.opening_m)
        assert m.run().value == "SUCCEEDED", m.error     # no neighbour touched on descent
    finally:
        cell.close()


def test_a_piece_beside_the_bin_is_grasped_with_the_pads_clear_of_its_wall():
    """V 3.5 cm from the bin's wall (x 0.295 m), outside the workspace where a push may leave
    a piece: the grasps across its best axis would put a pad on the wall (the planner chose
    one before the envelope kept the fingers out of the bin); the one planned is clear of it
    and holds. (On the former built-in cell, whose bin stands 7.5 cm from the workspace; the
    default's bin wall is 5 cm from the edge of the camera's view.)"""
    cfg = NARROW_CFG
    cell = cell_with(cfg, [("V", 0.26, 0.30, 0.4)])
    env = SafetyEnvelope.from_config(cfg)
    try:
        scene = perceived(cell, cfg)
        refused = 0
        for c in grasp_candidates(perceived_pieces(scene)[0], cfg):
            tcp = np.array([*c.centre_xy, c.fingertip_z_m + cfg.gripper_geometry().tcp_above_tip_m])
            try:
                env.check_grasp_clear(tcp, c.axis_xy, c.width_m + 0.01, "pick V")
            except SafetyError:
                refused += 1
        assert refused >= 1
        plan = plan_pick(scene, "V", cfg)
        assert plan is not None
        env.check_grasp_clear(plan.grasp_m, np.array([math.cos(plan.yaw_rad),
                                                      math.sin(plan.yaw_rad)]),
                              plan.opening_m, "pick V")
        m = cell.pick("V", plan.grasp_m, plan.yaw_rad, plan.opening_m)
        assert m.run().value == "SUCCEEDED", m.error
        assert cell.place().run().value == "SUCCEEDED"
    finally:
        cell.close()


def test_picks_nearest_to_the_gripper_first_and_place_above_the_bin():
    cell = cell_with(CFG, [("V", -0.12, 0.36, 0.0), ("T", 0.10, 0.56, 0.0),
                           ("Z", 0.0, 0.45, 0.5)])
    try:
        scene = perceived(cell)
        assert order_picks(scene, np.array([-0.12, 0.30, 0.3])) == ["V", "Z", "T"]
        assert order_picks(scene, np.array([0.15, 0.60, 0.3]))[0] == "T"
    finally:
        cell.close()
    b = CFG.bin
    for letter in "VLTZABP":
        pos = place_position(CFG, letter)
        assert abs(pos[0] - b.centre_m[0]) < b.size_m[0] / 2 - 0.02
        assert abs(pos[1] - b.centre_m[1]) < b.size_m[1] / 2 - 0.02
        assert pos[2] > b.wall_height_m


@pytest.mark.parametrize("letter", ["V", "Z", "P"])
def test_planned_grasps_of_scattered_pieces_hold(letter):
    cell = cell_with(CFG, [(letter, 0.02, 0.44, 0.7)])
    try:
        plan = plan_pick(perceived(cell), letter, CFG)
        assert plan is not None
        m = cell.pick(letter, plan.grasp_m, plan.yaw_rad, plan.opening_m)
        assert m.run().value == "SUCCEEDED", m.error
    finally:
        cell.close()


def test_a_piece_on_its_edges_is_grasped_across_its_level_axis():
    rot = matrix_from_quaternion(ON_EDGES_QUAT["P-hub"])
    tilted = PerceivedPiece("P", np.array([0.0, 0.44, 0.018]), rot, S)
    flat = PerceivedPiece("P", np.array([0.0, 0.44, S / 2]), np.eye(3), S)
    assert lies_on_a_face(flat) and not lies_on_a_face(tilted)
    level = rot[:2, 2] / np.linalg.norm(rot[:2, 2])        # canonical z lies level here
    assert abs(rot[2, 2]) < 0.05
    cands = grasp_candidates(tilted, CFG)
    assert [c.centre_xy.tolist() for c in cands] == \
        [c.centre_xy.tolist() for c in edge_grasp_candidates(tilted, CFG)]
    # one grasp per line of cubes along z: the hub and its raised neighbour, and each foot
    assert sorted(round(c.width_m, 4) for c in cands) == [S, S, 2 * S]
    assert all(abs(abs(float(c.axis_xy @ level)) - 1.0) < 1e-9 for c in cands)
    assert all(c.own_tolerance_m > 0 for c in cands)
    # the pads reach the raised cube's face: their tops are above the piece
    pad_z = CFG.gripper_geometry().pad_size_m[2]
    assert all(c.fingertip_z_m + pad_z > tilted.top_m() for c in cands)


@pytest.mark.parametrize("name", ["P-hub", "P-side"])
def test_a_p_standing_on_two_edges_is_picked_and_placed(name):
    cell = on_edges_cell(CFG, "P", ON_EDGES_QUAT[name], (0.02, 0.44))
    try:
        scene = perceived(cell)
        assert scene.tilted == ["P"] and scene.piece("P").tilted_pose is not None
        plan = plan_pick(scene, "P", CFG)
        assert plan is not None
        assert 2 * S < plan.opening_m <= 2 * S + 0.02          # across hub and neighbour
        m = cell.pick("P", plan.grasp_m, plan.yaw_rad, plan.opening_m)
        assert m.run().value == "SUCCEEDED", m.error
        assert cell.place().run().value == "SUCCEEDED"
        assert cell.picked == ["P"] and cell.true_blocks() == []
    finally:
        cell.close()
