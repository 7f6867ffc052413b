"""The push planner: from the contact nearest the gripper and its PCA arrow, a closed-gripper
push whose path sweeps no other piece; executed in the simulated cell it separates the pair
(judged with the true distances)."""

import numpy as np
import pytest
from test_planning_helpers import CFG, S, cell_with, perceived, true_outcome

from soma_bt.cell.sim.cell import SimCell
from soma_bt.planning.push import PushOptions, plan_push, push_candidates
from soma_bt.planning.virtual_world import (
    perceived_contacts,
    perceived_pieces,
    polygons_overlap,
    rectangle_xy,
    swept_xy,
)
from soma_bt.soma.distance import piece_distance
from soma_bt.soma.formation import parse_formation

PAIRS = {
    "seam": 'name = "seam"\nlayers = ["""\nVVLLL\nV...L\n"""]\n',
    "corner": 'name = "corner"\nlayers = ["""\nZZ...\n.ZZ..\nTTT..\n.T...\n"""]\n',
    "stair": 'name = "stair"\nlayers = ["""\nTTT.\n.TZ.\n.ZZ.\n.Z..\n"""]\n',
}


def _swept_footprint(plan) -> np.ndarray:
    g = CFG.gripper_geometry()
    d = plan.end_m[:2] - plan.start_m[:2]
    u = d / np.linalg.norm(d)
    return swept_xy(rectangle_xy(plan.start_m[:2], u, g.pad_size_m[0], g.pad_size_m[1] / 2), d)


@pytest.mark.parametrize("name", sorted(PAIRS))
def test_push_separates_a_two_piece_contact(name):
    cell = SimCell(CFG, parse_formation(PAIRS[name], name), seed=0)
    try:
        scene = perceived(cell)
        assert len(scene.clusters) == 1
        plan = plan_push(scene, CFG, cell.tcp_position())
        assert plan is not None
        assert plan.pushed in plan.pair and set(plan.pair) == set(scene.clusters[0])
        assert plan.speed_mps <= CFG.safety.max_speed_mps
        tip = plan.start_m[2] - CFG.gripper_geometry().tcp_above_tip_m
        assert abs(tip - PushOptions().push_tip_height_m) < 1e-9
        m = cell.push(plan.start_m, plan.end_m, plan.speed_mps)
        assert m.run().value == "SUCCEEDED", m.error
        assert set(m.result["touched"]) <= {plan.pushed}, m.result["touched"]
        cell.world.settle(1.0)
        gap, iso, lost = true_outcome(cell)            # evaluation: the simulator's truth
        assert not lost and gap >= CFG.task.clearance_m, f"true gap {gap:.4f} m"
    finally:
        cell.close()


def test_push_path_sweeps_no_other_piece_and_uses_the_nearest_contact():
    # Two contacts: V-L near the robot (low y), and T-Z far; a third piece A right behind L.
    cell = cell_with(CFG, [
        ("V", -0.10, 0.36, 0.0), ("L", -0.10 + 2 * S + 0.0005, 0.36, 0.0),
        ("T", -0.05, 0.55, 0.0), ("Z", -0.05 + 3 * S + 0.0005, 0.55, 0.0),
        ("A", 0.10, 0.36 - 0.005, 0.0)])
    try:
        scene = perceived(cell)
        plan = plan_push(scene, CFG, np.array([-0.05, 0.30, 0.30]))
        assert plan is not None and set(plan.pair) == {"L", "V"}
        pieces = {pc.letter: pc for pc in perceived_pieces(scene)}
        sweep = _swept_footprint(plan)
        for k, pc in pieces.items():
            if k != plan.pushed:
                assert not any(polygons_overlap(sweep, poly) for poly in pc.cube_polygons_xy())
        m = cell.push(plan.start_m, plan.end_m, plan.speed_mps)
        assert m.run().value == "SUCCEEDED", m.error
        assert set(m.result["touched"]) <= {plan.pushed}
        cell.world.settle(1.0)
        geo = {g.letter: g for g in cell.world.geometries()}   # evaluation only
        assert piece_distance(geo["V"], geo["L"]) >= CFG.task.clearance_m
    finally:
        cell.close()


def test_blocked_arrow_falls_back_to_another_direction():
    cell = SimCell(CFG, parse_formation(PAIRS["seam"], "seam"), seed=0)
    try:
        scene = perceived(cell)
        contact = perceived_contacts(scene)[0]
        pieces = perceived_pieces(scene)
        cands = push_candidates(contact, pieces, CFG, PushOptions())
        assert cands and min(c.rank for c in cands) == 0       # the arrow itself works
        # a wall of margin: nothing fits when the sweep must keep 10 cm from other pieces
        assert not push_candidates(contact, pieces, CFG, PushOptions(sweep_margin_m=0.1))
        ranks = {c.rank for c in cands}
        assert len(ranks) > 1                                   # fallbacks exist
    finally:
        cell.close()
