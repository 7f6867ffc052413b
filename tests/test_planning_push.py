"""The push planner: from the contact nearest the gripper and its PCA arrow, a closed-gripper
push whose path sweeps no other piece; executed in the simulated cell it separates the pair
(judged with the true distances). On packed formations, where no such push exists, the
fallback's push starts clear of every perceived piece, the virtual world predicts it as the
cell executes it, and rounds of push -> perceive -> plan singulate pieces."""

from dataclasses import replace

import numpy as np
import pytest
from test_planning_helpers import (
    CFG,
    HIDDEN_A,
    HIDDEN_A_LAST,
    S,
    blocks_cell,
    cell_with,
    formation_cell,
    perceived,
    true_outcome,
    yaw_quat,
)

from soma_bt.cell.base import MotionStatus
from soma_bt.cell.sim.cell import SimCell
from soma_bt.footprints import (
    polygons_overlap,
    rectangle_xy,
    swept_xy,
)
from soma_bt.physics.params import nominal_params
from soma_bt.planning.pick import plan_pick
from soma_bt.planning.push import (
    UNSEEN,
    PushDecision,
    PushOptions,
    fallback_candidates,
    hidden_room_m,
    hidden_room_needed_m,
    plan_fallback,
    plan_push,
    plan_push_from_hidden,
    plan_push_off_unseen,
    plan_tilted_push,
    predict_sweep,
    push_candidates,
    rollout_outcome,
    tilted_cluster_push,
    tilted_room_m,
)
from soma_bt.planning.virtual_world import (
    PerceivedPiece,
    Push,
    PushRolloutResult,
    VirtualWorld,
    perceived_contacts,
    perceived_pieces,
)
from soma_bt.planning.workers import PushJob, RolloutWorkers
from soma_bt.soma.distance import pairwise_distances, piece_distance
from soma_bt.soma.formation import load_formation, parse_formation
from soma_bt.transforms import rot_z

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


def test_a_push_planned_at_another_height_is_run_at_that_height():
    # The plan carries the height it was planned at, which is the height the cell and the
    # virtual world push at (they take it from tip_height_m, not from the TCP's z).
    cell = SimCell(CFG, parse_formation(PAIRS["seam"], "seam"), seed=0)
    try:
        scene = perceived(cell)
        tcp = cell.tcp_position()
    finally:
        cell.close()
    for check in (True, False):
        opts = PushOptions(push_tip_height_m=0.006, check_clean=check)
        plan = plan_push(scene, CFG, tcp, options=opts)
        assert plan is not None and plan.tip_height_m == pytest.approx(0.006)
        assert plan.start_m[2] == pytest.approx(0.006 + CFG.gripper_geometry().tcp_above_tip_m)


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


# --- packed formations: the fallback -------------------------------------------------------


def _start_is_clear(plan, scene) -> bool:
    """The closed pads at the push start, grown by the planner's start margin, and the gripper
    body over tall cubes overlap no perceived piece."""
    g = CFG.gripper_geometry()
    opts = PushOptions()
    d = plan.end_m[:2] - plan.start_m[:2]
    u = d / np.linalg.norm(d)
    pads = rectangle_xy(plan.start_m[:2], u, g.pad_size_m[0] + opts.start_margin_m,
                        g.pad_size_m[1] / 2 + opts.start_margin_m)
    body = rectangle_xy(plan.start_m[:2], u, g.body_size_m[0] / 2, g.body_size_m[1] / 2)
    body_bottom = opts.push_tip_height_m + g.pad_size_m[2]
    for pc in perceived_pieces(scene):
        for poly, top in zip(pc.cube_polygons_xy(), pc.cube_tops_m(), strict=True):
            if polygons_overlap(pads, poly):
                return False
            if top > body_bottom - 0.002 and polygons_overlap(body, poly):
                return False
    return True


def _true_state(cell) -> tuple[list[str], float, list[str]]:
    """Evaluation only: truly isolated pieces, the clearance deficit (sum over pairs of how
    much closer than the clearance they are) and lost pieces."""
    gap, iso, lost = true_outcome(cell)
    d = pairwise_distances(cell.world.geometries())
    return iso, sum(max(0.0, CFG.task.clearance_m - v) for v in d.values()), lost


def test_sweep_model_drives_the_pieces_in_front_and_slides_past_the_others():
    cell = SimCell(CFG, parse_formation(PAIRS["seam"], "seam"), seed=0)
    try:
        pieces = perceived_pieces(perceived(cell))
        by = {pc.letter: pc.centroid_m[:2] for pc in pieces}
        along = by["L"] - by["V"]                       # V's column cube touches L's row end
        along = np.array([np.sign(along[0]), 0.0])
        t = predict_sweep(pieces, CFG, "V", along, 0.04)
        assert t is not None and t["V"] == pytest.approx(0.04, abs=1e-6)
        assert t["L"] > 0.03                            # L is in front: driven along
        across = [predict_sweep(pieces, CFG, "V", np.array([0.0, sign]), 0.04)
                  for sign in (1.0, -1.0)]              # along the V-L seam: L slides past
        assert any(t is not None for t in across)
        assert all(t["L"] == 0.0 and t["V"] == pytest.approx(0.04, abs=1e-6)
                   for t in across if t is not None)
        assert predict_sweep(pieces, CFG, "V", along, 0.04,
                             options=PushOptions(start_margin_m=0.2)) is None
    finally:
        cell.close()


def test_push_rollout_predicts_the_cell():
    """A non-clean push on a packed block (it drives three pieces): the virtual world's
    rollout with the real push primitive ends where the cell does (reality gap 0)."""
    cfg = CFG
    cell = SimCell(cfg, load_formation("four-a"), seed=0, true_params=nominal_params(cfg))
    try:
        scene = perceived(cell)
        vw = VirtualWorld.from_pieces(perceived_pieces(scene), cfg, nominal_params(cfg),
                                      cell.tcp_position())
        z = next(pc for pc in vw.start_pieces if pc.letter == "Z")
        top_row = z.cubes_m[z.cubes_m[:, 1] > z.cubes_m[:, 1].max() - 0.005]
        tcp_z = PushOptions().push_tip_height_m + cfg.gripper_geometry().tcp_above_tip_m
        start = np.array([top_row[:, 0].mean(), top_row[:, 1].max() + S / 2 + 0.014, tcp_z])
        end = start + np.array([0.0, -0.066, 0.0])
        r = vw.rollout_push(Push("Z", start, end, 0.08))
        with RolloutWorkers(1, inline=True) as pool:    # a worker process predicts the same
            here, there = pool.run([PushJob(vw.spec, Push("Z", start, end, 0.08))] * 2)
            assert pool.fallback_reason is None
        vw.close()
        assert r.ok and r.touched == ["Z"] and not r.lost
        for a, b, c in zip(r.pieces, here.pieces, there.pieces, strict=True):
            assert np.allclose(a.origin_m, b.origin_m) and np.allclose(a.origin_m, c.origin_m)
        m = cell.push(start, end, 0.08)
        assert m.run().value == "SUCCEEDED", m.error
        cell.world.settle(1.0)
        truth = {g.letter: g.centres_m.mean(axis=0) for g in cell.world.geometries()}
        moved = 0.0
        for pc in r.pieces:                             # evaluation: the simulator's truth
            assert np.linalg.norm(pc.centroid_m[:2] - truth[pc.letter][:2]) < 0.004, pc.letter
            moved = max(moved, float(np.linalg.norm(pc.centroid_m[:2] - next(
                q for q in vw.start_pieces if q.letter == pc.letter).centroid_m[:2])))
        assert moved > 0.03
    finally:
        cell.close()


@pytest.mark.parametrize("name,rounds", [("four-a", 3), ("seven-a", 3)])
def test_rounds_of_pushes_singulate_a_packed_formation(name, rounds):
    cell = formation_cell(name)
    try:
        iso0, deficit0, _ = _true_state(cell)
        assert not iso0
        decisions = []
        for k in range(rounds):
            assert cell.move_to_scan().run().value == "SUCCEEDED"
            scene = perceived(cell)
            if not scene.clusters:
                break
            decision = PushDecision()
            plan = plan_push(scene, CFG, cell.tcp_position(), decision=decision)
            assert plan is not None, f"round {k}: no push"
            decisions.append(decision)
            if k == 0:                                   # packed: no clean push exists
                assert decision.kind == "fallback"
                assert 1 <= decision.rollouts <= PushOptions().max_rollouts + 2
                best = max(c.rolled.key() for c in decision.rolled if c.rolled is not None)
                assert decision.chosen.rolled.key() == best
                # the plan carries what the virtual world predicted, for the recording
                assert plan.predicted_blocks == [pc.block() for pc in
                                                 decision.chosen.rollout.pieces]
                assert {b["piece"] for b in plan.predicted_blocks} == {
                    p.letter for p in scene.pieces}
                assert len(plan.candidates) == decision.rollouts - 1
            assert _start_is_clear(plan, scene), f"round {k}: the start is on a piece"
            assert any(plan.pushed in c for c in scene.clusters)
            tip = plan.start_m[2] - CFG.gripper_geometry().tcp_above_tip_m
            assert abs(tip - PushOptions().push_tip_height_m) < 1e-9
            m = cell.push(plan.start_m, plan.end_m, plan.speed_mps)
            assert m.run().value == "SUCCEEDED", m.error
            cell.world.settle(1.0)
        iso, deficit, lost = _true_state(cell)           # evaluation: the simulator's truth
        assert not lost
        assert len(iso) >= 1 and deficit < deficit0, (iso, deficit, deficit0)
    finally:
        cell.close()


def test_no_free_start_means_no_push():
    cell = formation_cell("four-a")
    try:
        scene = perceived(cell)
        pieces = perceived_pieces(scene)
        tight = PushOptions(start_margin_m=0.3)          # every start is "on a piece"
        assert not fallback_candidates(scene, pieces, CFG, cell.tcp_position()[:2], tight)
        assert plan_push(scene, CFG, cell.tcp_position(), options=tight) is None
    finally:
        cell.close()


def test_two_tall_pieces_close_together_get_an_edge_push():
    """A and P (one raised cube each) 6 mm apart, as a hybrid run once left them: the gripper
    body (48 mm above the table while pushing) cannot come down over a raised cube (50 mm), so
    only pushes at a piece's edge have a free start; the planner finds one."""
    cell = SimCell(CFG, None, seed=0)
    try:
        cell.world.add_piece("A", np.array([0.090393, 0.529424, 0.012491]),
                             np.array([0.000339, 0.000163, -0.343173, 0.939272]))
        cell.world.add_piece("P", np.array([0.014572, 0.537383, 0.012489]),
                             np.array([0.000242, 1.5e-05, -0.459831, 0.888006]))
        cell.world.settle(1.0)                           # set-up only
        scene = perceived(cell)
        assert scene.clusters == [["A", "P"]]
        decision = PushDecision()
        plan = plan_push(scene, CFG, cell.tcp_position(), decision=decision)
        assert plan is not None and decision.kind == "fallback"
        assert _start_is_clear(plan, scene)
        m = cell.push(plan.start_m, plan.end_m, plan.speed_mps)
        assert m.run().value == "SUCCEEDED", m.error
        cell.world.settle(1.0)
        gap, _, lost = true_outcome(cell)                # evaluation: the simulator's truth
        assert not lost and gap >= CFG.task.clearance_m, f"true gap {gap:.4f} m"
    finally:
        cell.close()


def test_a_tall_cube_at_the_rear_gets_a_run_up_instead_of_no_push():
    # B's raised cube sits over its rear cell: at the usual start the gripper body would come
    # down on it; the push starts far enough back for the body to clear the piece instead
    # (pieces leaning on each other and the assembled cube had no push at all before).
    from soma_bt.planning.virtual_world import PerceivedPiece

    b = PerceivedPiece("B", np.array([0.0, 0.45, S / 2]), np.eye(3), S, pitch_m=S + 0.0005)
    t = predict_sweep([b], CFG, "B", np.array([1.0, 0.0]), 0.03)
    assert t is not None
    # the body, lower than the tall cube's top, meets it first and drives the piece: at least
    # the push length, plus the run-up less the body's clearance
    assert 0.03 <= t["B"] < 0.03 + CFG.gripper_geometry().body_size_m[0]


def test_the_fallback_chooses_the_same_push_however_slow_the_machine(monkeypatch):
    """Rollout counts, not wall time, bound a fallback decision: on a machine where every
    clock reading is 10 s later the planner rolls out the same candidates and picks the same
    push (with a time budget a loaded machine made other choices, and runs did not replay).
    Nor does it matter whether the rollout workers start: where no process can be started the
    rollouts run here one at a time, in the same waves (they were as wide as the pool that
    started, and the decision changed), and the decision says why it ran so.
    On two shipped 7-piece formations whose first look needs a fallback; at least one of the
    decisions must roll out past `min_rollouts` (where a time budget would have cut it).
    Which one does depends on the CPU's floating-point paths: seven-e did on the machine the
    planner was built on, seven-b (and not seven-e) on an AMD EPYC."""
    import types

    from soma_bt.planning import push as push_module

    def unstartable(n_workers: int | None = None, *, inline: bool = False) -> RolloutWorkers:
        pool = RolloutWorkers(0, inline=inline)
        pool.fallback_reason = "rollout workers cannot start (test)"
        return pool

    real_time = push_module.time
    counts: dict[str, list[int]] = {}
    for name in ("seven-b", "seven-e"):
        cell = formation_cell(name)
        try:
            scene = perceived(cell)
            plans = []
            for machine in ("as is", "slow", "no workers"):
                clock = iter(range(0, 10**6, 10))
                monkeypatch.setattr(push_module, "time", types.SimpleNamespace(
                    perf_counter=lambda c=clock: next(c)) if machine == "slow" else real_time)
                monkeypatch.setattr(push_module, "RolloutWorkers",
                                    unstartable if machine == "no workers" else RolloutWorkers)
                decision = PushDecision()
                plans.append(plan_push(scene, CFG, cell.tcp_position(), decision=decision))
                counts.setdefault(name, []).append(decision.rollouts)
                assert decision.kind == "fallback", name
                assert (decision.pool_note is None) == (machine != "no workers"), machine
            assert len(set(counts[name])) == 1, (name, counts[name])
            for other in plans[1:]:
                assert other.pushed == plans[0].pushed, name
                assert np.allclose(other.start_m, plans[0].start_m), name
                assert np.allclose(other.end_m, plans[0].end_m), name
        finally:
            cell.close()
    assert max(c[0] for c in counts.values()) > PushOptions().min_rollouts, counts


def test_a_clean_push_is_rolled_out_and_lengthened_until_it_separates_the_pair():
    """The kinematic model of clean pushes assumes the piece slides with the pads; the plan is
    rolled out first and driven further while the rollout leaves the pair too close. Here the
    model is told to stop 5 mm short of the clearance: unchecked, the push leaves the pair in
    contact; checked, it is lengthened and separates it in the cell."""
    short = PushOptions(margin_m=-0.005)
    lengths, gaps = {}, {}
    for check in (False, True):
        cell = SimCell(CFG, parse_formation(PAIRS["seam"], "seam"), seed=0)
        try:
            scene = perceived(cell)
            decision = PushDecision()
            plan = plan_push(scene, CFG, cell.tcp_position(), decision=decision,
                             options=replace(short, check_clean=check))
            assert plan is not None and decision.kind == "clean"
            assert (decision.rollouts >= 1) is check
            assert bool(plan.predicted_blocks) is check     # the rollout taken, if any
            lengths[check] = float(np.linalg.norm(plan.end_m - plan.start_m))
            m = cell.push(plan.start_m, plan.end_m, plan.speed_mps)
            assert m.run().value == "SUCCEEDED", m.error
            cell.world.settle(1.0)
            gaps[check], _, lost = true_outcome(cell)     # evaluation: the simulator's truth
            assert not lost
        finally:
            cell.close()
    assert lengths[True] > lengths[False]
    assert gaps[False] < CFG.task.clearance_m <= gaps[True], gaps


def test_a_clean_push_drives_its_piece_at_least_the_minimum_travel():
    # Two flat pieces whose fitted poses are already 30 mm apart while vision's footprints
    # still touch (a tall or tipped piece's footprint reaches past its pose: hybrid seven-e at
    # gap 0.2 pushed T 2 mm, 77 times): the push still drives the piece min_travel_m.
    from soma_bt.planning.push import push_length
    from soma_bt.planning.virtual_world import PerceivedPiece

    pitch = S + 0.0005
    v = PerceivedPiece("V", np.array([0.0, 0.45, S / 2]), np.eye(3), S, pitch_m=pitch)
    t = PerceivedPiece("T", np.array([pitch + S + 0.030, 0.45, S / 2]), np.eye(3), S,
                       pitch_m=pitch)
    assert piece_distance(v.geometry(), t.geometry()) == pytest.approx(0.030, abs=1e-6)
    u = np.array([1.0, 0.0])
    target = CFG.task.clearance_m + PushOptions().margin_m            # 32 mm
    opts = PushOptions()
    short = push_length(t, v, [], u, target, CFG.task.clearance_m, replace(opts, min_travel_m=0))
    assert short is not None and short < 0.006
    assert push_length(t, v, [], u, target, CFG.task.clearance_m, opts) == pytest.approx(
        opts.min_travel_m, abs=opts.step_m)


ARCH_QUAT = np.array([-0.284829, -0.64714, 0.65911, -0.256236])  # V on two cube edges, an arch


def test_a_crowded_tilted_piece_is_pushed_until_it_has_room():
    # V stands as an arch 31 mm from a flat L: isolated, but its pose (vision fits it lying on
    # a face) cannot be trusted to a cube. The push, planned on V's footprint, gives it the
    # clearance plus a cube (45 mm) in the simulated cell, judged with the true distance.
    cell = SimCell(CFG, None, seed=0)
    try:
        cell.world.add_piece("V", np.array([-0.01, 0.43, 0.0357]), ARCH_QUAT, pitch_m=S + 0.0005)
        cell.world.add_piece("L", np.array([0.07, 0.43, S / 2]), yaw_quat(0.0))
        cell.world.settle(1.0)
        scene = perceived(cell)
        assert scene.tilted == ["V"] and scene.isolated == ["L", "V"]
        before = pairwise_distances(cell.world.geometries())[("L", "V")]
        assert tilted_room_m(scene, "V") == pytest.approx(before, abs=0.002)
        target = CFG.task.clearance_m + PushOptions().tilted_margin_m
        assert before < target
        plan = plan_tilted_push(scene, "V", CFG)
        assert plan is not None and plan.pushed == "V" and plan.pair == ("V", "L")
        motion = cell.push(plan.start_m, plan.end_m, plan.speed_mps)
        assert motion.run() is MotionStatus.SUCCEEDED, motion.error
        cell.world.settle(1.0)
        after = pairwise_distances(cell.world.geometries())[("L", "V")]
        assert after > target - 0.003 and not cell.world.lost_pieces()
        assert tilted_room_m(perceived(cell), "V") >= target - 0.003
    finally:
        cell.close()


T_ON_V_XY = (-0.05, 0.43)


def t_on_v_cell(*others: tuple[str, np.ndarray]) -> SimCell:
    """A cell with T lying flat on V, one cube up, at `T_ON_V_XY` (V hidden under it from the
    camera), and `others` lying flat at their origins, settled."""
    cell = SimCell(CFG, None, seed=0)
    x, y = T_ON_V_XY
    cell.world.add_piece("V", np.array([x + S + 0.0005, y, S / 2]), yaw_quat(np.pi / 2))
    cell.world.add_piece("T", np.array([x, y, 1.5 * S + 0.0005]), yaw_quat(0.0))
    for letter, origin in others:
        cell.world.add_piece(letter, origin, yaw_quat(0.0))
    cell.world.settle(1.0)
    return cell


def test_a_piece_perched_on_a_hidden_one_is_pushed_off_it():
    # T lies flat on V, one cube up, and hides it from the camera (as T hid A in pure_push
    # seven-e at reality gap 0.2). The pads push at the height of T's bottom, over V: T comes
    # off onto the table, V stays nearly where it was, and the look after sees both apart.
    # (At the usual push height the pads drive V too, and V carries T along.)
    cell = t_on_v_cell()
    try:
        v_before = cell.world.geometries()[0].centres_m.copy()
        scene = perceived(cell)
        assert [p.letter for p in scene.pieces] == ["T"] and scene.isolated == ["T"]
        assert scene.resting_on_unseen() == ["T"]
        t = scene.piece("T")
        up = replace(t, pose=replace(t.pose, cube_centres_m=t.pose.cube_centres_m + [0, 0, 0.06]))
        assert plan_push_off_unseen(replace(scene, pieces=[up]), "T", CFG) is None  # 85 mm up
        plan = plan_push_off_unseen(scene, "T", CFG)
        assert plan is not None and plan.pushed == "T" and plan.pair == ("T", UNSEEN)
        assert plan.tip_height_m == pytest.approx(S + PushOptions().push_tip_height_m, abs=0.003)
        assert plan.start_m[2] == pytest.approx(
            plan.tip_height_m + CFG.gripper_geometry().tcp_above_tip_m)
        motion = cell.push(plan.start_m, plan.end_m, plan.speed_mps, plan.tip_height_m)
        assert motion.run() is MotionStatus.SUCCEEDED, motion.error
        cell.world.settle(1.0)
        v, t = cell.world.geometries()
        assert (v.letter, t.letter) == ("V", "T") and not cell.world.lost_pieces()
        assert t.centres_m[:, 2].min() < S                             # on the table
        assert np.abs(v.centres_m - v_before).max() < 0.015             # V stayed
        after = perceived(cell)
        assert sorted(after.isolated) == ["T", "V"] and after.resting_on_unseen() == []
        assert plan_push_off_unseen(after, "T", CFG) is None
    finally:
        cell.close()


def test_a_piece_pushed_off_a_hidden_one_is_not_driven_into_a_seen_neighbour():
    # T lies on a hidden V, and Z lies 40 mm south of T. Sliding T south is as short a way off
    # V as any (about 75 mm), but it would drive T into Z: the push goes another way.
    x, y = T_ON_V_XY
    cell = t_on_v_cell(("Z", np.array([x, y - 2 * S - 0.040, S / 2])))
    try:
        scene = perceived(cell)
    finally:
        cell.close()
    assert sorted(p.letter for p in scene.pieces) == ["T", "Z"]
    assert scene.resting_on_unseen() == ["T"]
    plan = plan_push_off_unseen(scene, "T", CFG)
    assert plan is not None and plan.pushed == "T"
    shift = (plan.end_m - plan.start_m)[:2]
    t_xy = np.asarray(scene.piece("T").footprint.points_m)[:, :2]
    z_xy = np.asarray(scene.piece("Z").footprint.points_m)[:, :2]
    for f in np.linspace(0.0, 1.0, 11):               # on the way and where it ends
        gaps = np.linalg.norm((t_xy + f * shift)[:, None] - z_xy[None], axis=-1)
        assert gaps.min() > CFG.task.clearance_m - 0.003, (f, shift)


def test_the_virtual_world_pushes_at_the_height_asked():
    # T lies on V, one cube up. Rolled out with the fingertips over V (3 mm above V's top),
    # the push drives T alone; at the usual 3 mm it drives V, which carries T along. A height
    # no backend would run is refused, as the cell refuses it.
    pitch = S + 0.0005
    x, y = -0.05, 0.43
    v = PerceivedPiece("V", np.array([x + pitch, y, S / 2]), rot_z(np.pi / 2), S,
                       pitch_m=pitch)
    t = PerceivedPiece("T", np.array([x, y, 1.5 * S + 0.0005]), np.eye(3), S, pitch_m=pitch)
    vw = VirtualWorld.from_pieces([v, t], CFG, nominal_params(CFG), np.array([0.0, 0.3, 0.4]))
    try:
        start = {pc.letter: pc for pc in vw.start_pieces}
        t_cubes = start["T"].cubes_m
        centre = t_cubes.mean(axis=0)
        tip_above_tcp = CFG.gripper_geometry().tcp_above_tip_m
        run_up = CFG.gripper_geometry().body_size_m[0] / 2 + 0.003
        moved = {}
        for tip in (PushOptions().push_tip_height_m, S + 0.003):
            # a run-up: the gripper body comes down clear of T, as the planner's pushes do
            a = np.array([centre[0], t_cubes[:, 1].min() - S / 2 - run_up, tip + tip_above_tcp])
            b = a + np.array([0.0, 0.075 + run_up, 0.0])
            r = vw.rollout_push(Push("T", a, b, 0.08, tip))
            assert r.ok and not r.lost, r.error
            after = {pc.letter: pc for pc in r.pieces}
            moved[tip] = {k: float(np.linalg.norm(after[k].centroid_m[:2]
                                                  - start[k].centroid_m[:2])) for k in "TV"}
        low, high = moved[PushOptions().push_tip_height_m], moved[S + 0.003]
        assert low["V"] > 0.03 and high["V"] < 0.01 and high["T"] > 0.03, moved
        refused = vw.rollout_push(Push("T", a, b, 0.08, 0.12))
        assert not refused.ok and "push_height" in refused.error
    finally:
        vw.close()


def test_a_boxed_in_tilted_piece_gets_room_by_pushing_its_neighbour():
    # the arch in the workspace's corner, L 31 mm from it along the near edge and Z 43 mm
    # beyond it: V has no push of its own, so L is slid away from it and V is left alone.
    # L turns as it goes and falls short of the planned room; the look after each push shows
    # that. With V's free fit (vision.tilted) the pads may no longer come down in the 37 mm
    # between V and L, so the second push comes from the side and gains less: as the tree
    # does after two pushes, V is then picked as it lies, by the grasp planned on its fit.
    lo = np.asarray(CFG.workspace.min_m)
    cell = SimCell(CFG, None, seed=0)
    try:
        y = lo[1] + 0.03
        cell.world.add_piece("V", np.array([lo[0] + 0.03, y, 0.0357]), ARCH_QUAT,
                             pitch_m=S + 0.0005)
        cell.world.add_piece("L", np.array([lo[0] + 0.11, y, S / 2]), yaw_quat(0.0))
        cell.world.add_piece("Z", np.array([lo[0], lo[1] + 0.10, S / 2]), yaw_quat(0.0))
        cell.world.settle(1.0)
        scene = perceived(cell)
        assert scene.tilted == ["V"] and "V" in scene.isolated
        target = CFG.task.clearance_m + PushOptions().tilted_margin_m
        room = [pairwise_distances(cell.world.geometries())[("L", "V")]]
        assert room[0] < target
        v_before = cell.world.cube_centres("V")
        for _ in range(2):             # as the tree does: push, look, at most twice for V
            if tilted_room_m(scene, "V") >= target:
                break
            plan = plan_tilted_push(scene, "V", CFG)
            assert plan is not None and plan.pushed == "L" and plan.pair == ("L", "V")
            motion = cell.push(plan.start_m, plan.end_m, plan.speed_mps)
            assert motion.run() is MotionStatus.SUCCEEDED, motion.error
            cell.world.settle(1.0)
            assert cell.move_to_scan().run() is MotionStatus.SUCCEEDED
            scene = perceived(cell)
            room.append(pairwise_distances(cell.world.geometries())[("L", "V")])
        assert room[1] > room[0] + 0.004 and room[-1] >= room[1]
        assert np.abs(cell.world.cube_centres("V") - v_before).max() < 0.002
        pick = plan_pick(scene, "V", CFG)
        assert pick is not None
        motion = cell.pick("V", pick.grasp_m, pick.yaw_rad, pick.opening_m)
        assert motion.run() is MotionStatus.SUCCEEDED, motion.error
    finally:
        cell.close()


COLUMN = '''name = "column"
layers = ["""
VVTTT........
V..T.........
.............
.......L..ZZ.
...........ZZ
""", """
.............
.............
.............
.......L.....
.............
""", """
.............
.............
.............
.......LL....
.............
"""]
'''


def _tipped_column():
    """The COLUMN formation's scene with L, a column standing on one cube, perceived tipped
    15 degrees towards Z (vision placed it a little off), and the TCP."""
    cell = SimCell(CFG, parse_formation(COLUMN, "column"), seed=0)
    try:
        scene = perceived(cell)
        tcp = cell.tcp_position()
    finally:
        cell.close()
    assert [set(c) for c in scene.clusters] == [{"V", "T"}]
    column = scene.piece("L").fitted_pose
    cubes = column.cube_centres_m
    pivot = np.array([cubes[:, 0].min() + S / 2, 0.0, 0.0])  # the base's edge facing Z
    pivot[1] = cubes[cubes[:, 2].argmin(), 1]
    c, s = np.cos(np.radians(15.0)), np.sin(np.radians(15.0))
    tip = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # about +y: the top to +x
    tipped = replace(column, origin_m=pivot + tip @ (np.asarray(column.origin_m) - pivot),
                     rotation=tip @ np.asarray(column.rotation))
    sp = scene.piece("L")
    scene = replace(scene, pieces=[replace(p, pose=tipped, tilted_pose=None) if p is sp else p
                                   for p in scene.pieces])
    return scene, tcp


def test_a_clean_push_is_not_blamed_for_a_piece_that_settles_onto_another():
    """The clean-push check compares the rollout with the virtual world it starts from: L of
    the tipped column falls onto Z while that world settles, before any push; the V-T push
    must not be refused as one that drove L and Z together."""
    scene, tcp = _tipped_column()
    pieces = perceived_pieces(scene)
    vw = VirtualWorld.from_pieces(pieces, CFG, nominal_params(CFG), tcp)
    try:
        settled = {pc.letter: pc for pc in vw.start_pieces}
    finally:
        vw.close()
    by_letter = {pc.letter: pc for pc in pieces}
    assert piece_distance(by_letter["L"].geometry(), by_letter["Z"].geometry()) > (
        CFG.task.clearance_m)
    assert piece_distance(settled["L"].geometry(), settled["Z"].geometry()) < 0.005

    decision = PushDecision()
    plan = plan_push(scene, CFG, tcp, decision=decision)
    assert plan is not None and decision.kind == "clean", decision
    assert set(plan.pair) == {"V", "T"}


def test_the_fallback_judges_progress_from_the_table_its_rollouts_start_from():
    """The fallback's "before the push" is the settled virtual world its rollouts start from:
    in the tipped column (above), vision sees V-T, L and Z as three groups, L and Z more than
    the clearance apart; in the world they settle in, L has fallen against Z, two groups."""
    scene, tcp = _tipped_column()
    by_letter = {pc.letter: pc for pc in perceived_pieces(scene)}
    assert piece_distance(by_letter["L"].geometry(), by_letter["Z"].geometry()) > (
        CFG.task.clearance_m)
    decision = PushDecision()
    plan_fallback(scene, CFG, tcp, nominal_params(CFG), PushOptions(workers=0), decision)
    assert decision.before is not None and decision.rollouts >= 1
    assert decision.before.groups == 2 and decision.before.isolated == 0, decision.before


def test_a_rollout_is_outside_only_when_the_push_moved_a_piece_out():
    """A piece resting in the workspace margin that the push leaves alone does not make the
    rollout "outside" (as the kinematic predictions judge it); a push that moves it does."""
    pitch = S + 0.0005
    lo = np.asarray(CFG.workspace.min_m)
    opts = PushOptions()
    v = PerceivedPiece("V", np.array([lo[0] + 0.004 - pitch / 3, 0.40, S / 2]), rot_z(0.0),
                       S, pitch_m=pitch)                # its centre of mass in the margin
    t = PerceivedPiece("T", np.array([0.02, 0.45, S / 2]), rot_z(0.0), S, pitch_m=pitch)
    vw = VirtualWorld.from_pieces([v, t], CFG, nominal_params(CFG), np.array([0.0, 0.3, 0.4]))
    try:
        start = {pc.letter: pc for pc in vw.start_pieces}
        assert start["V"].centroid_m[0] < lo[0] + opts.workspace_margin_m
        tcp_z = opts.push_tip_height_m + CFG.gripper_geometry().tcp_above_tip_m
        behind = CFG.gripper_geometry().pad_size_m[0] + opts.gap_m + S / 2
        outcomes = {}
        for letter in "TV":
            c = start[letter].cubes_m[0]
            a = np.array([c[0], c[1] - behind, tcp_z])
            r = vw.rollout_push(Push(letter, a, a + np.array([0.0, 0.04, 0.0]), 0.08))
            assert r.ok and r.touched == [letter] and not r.lost, r.error
            outcomes[letter] = (rollout_outcome(r, CFG, opts, vw.start_pieces),
                                rollout_outcome(r, CFG, opts))
        assert outcomes["T"][0].inside and not outcomes["T"][1].inside
        assert not outcomes["V"][0].inside
    finally:
        vw.close()


def test_a_push_no_rollout_can_predict_is_taken_only_when_asked_and_only_for_settled_starts(
        monkeypatch):
    """When the virtual world refuses every fallback push because its settled pieces lie under
    the starts (pure_push seven-e in one reality at gap 0.2: T, perched on a hidden piece, fell
    while the world settled), the planner finds no push; asked for an unpredicted one, it
    takes the best-ranked candidate, whose start is clear of every perceived piece. A refusal
    of another kind (an unreachable start) gives no unpredicted push."""
    from soma_bt.planning import push as push_module

    monkeypatch.setattr(push_module, "RolloutWorkers",
                        lambda n_workers=None, *, inline=False: RolloutWorkers(0, inline=True))
    cell = formation_cell("seven-b")               # its first look needs the fallback
    try:
        scene, tcp = perceived(cell), cell.tcp_position()
    finally:
        cell.close()
    for why, on, expected in (("the gripper would come down on B", "B", True),
                              ("push: start [0.0, 0.4, 0.1] is unreachable", None, False)):
        def refuse(self, push, max_time_s=3.0, _why=why, _on=on):
            return PushRolloutResult(push, [], 0.0, [], [], error=_why, start_on=_on)
        monkeypatch.setattr(VirtualWorld, "rollout_push", refuse)
        decision = PushDecision()
        assert plan_push(scene, CFG, tcp, decision=decision) is None
        assert decision.kind == "none" and 1 < decision.rollouts <= decision.candidates
        decision = PushDecision()
        plan = plan_push(scene, CFG, tcp, decision=decision, unpredicted=True)
        assert (plan is not None) == expected, why
        if expected:
            first = decision.rolled[0]
            assert decision.kind == "unpredicted" and decision.chosen is first
            assert plan.pushed == first.pushed and np.allclose(plan.start_m, first.start_m)
            assert plan.predicted_blocks == [] and len(plan.candidates) == len(
                decision.rolled) - 1
            assert _start_is_clear(plan, scene)


# Hybrid random-7-s69 on the built-in cell (gap 0; run when its wider workspace was the cell
# file of docs/results-wide): what was left after four pushes and five picks, V leaning on P
# at the far side of the workspace (true quaternion, cube centres).
LEANING_PAIR = {
    "V": ([0.911716, 0.204131, -0.30108, -0.19093],
          [[-0.1169, 0.62459, 0.0331], [-0.09814, 0.63701, 0.02109], [-0.11034, 0.60307, 0.02109]]),
    "P": ([-0.477577, 0.748592, -0.448992, -0.099678],
          [[-0.14244, 0.63291, 0.02161], [-0.1558, 0.61696, 0.03635], [-0.17631, 0.62054, 0.02164],
           [-0.14867, 0.59739, 0.02164]]),
}


def test_a_leaning_pair_no_push_line_can_start_at_gets_a_room_push():
    """Leaning on each other, both pieces are tall all over: wherever the pads could meet one,
    the gripper body would come down on the other, so `plan_push` finds nothing, even as the
    last resort. `tilted_cluster_push` slides a tilted one off (a room push, planned on what
    the camera saw of it), and in the cell that parts the pair."""
    cfg = CFG
    cell = blocks_cell(cfg, LEANING_PAIR)
    try:
        scene = perceived(cell, cfg)
        assert scene.clusters == [["P", "V"]] and set(scene.tilted) == {"P", "V"}
        assert plan_push(scene, cfg, cell.tcp_position(), unpredicted=True) is None
        decision = PushDecision()
        plan = tilted_cluster_push(scene, cfg, decision=decision)
        assert plan is not None and decision.kind == "tilted" and plan.pushed in ("P", "V")
        m = cell.push(plan.start_m, plan.end_m, plan.speed_mps)
        assert m.run() == MotionStatus.SUCCEEDED, m.error
        _, isolated, lost = true_outcome(cell, cfg)
        assert sorted(isolated) == ["P", "V"] and lost == []
    finally:
        cell.close()


def test_a_piece_beside_where_a_hidden_piece_may_lie_is_pushed_clear_of_it():
    """pure_push seven-e (`HIDDEN_A`): the camera sees nothing of A under T, and P and Z,
    isolated by what it sees, lie 19.7 and 15.5 mm from A. Both lie closer to the spots
    where a piece could hide unseen than a hidden cube's room; Z has a push that slides it
    clear, and in the cell it leaves Z the clearance from A. P has none: the workspace's near
    edge, T and B over the spots, and Z beside it box it in."""
    from soma_bt.behaviours.context import HIDING_REACH_M

    cell = blocks_cell(CFG, HIDDEN_A)
    try:
        scene = perceived(cell)
        assert scene.piece("A") is None and sorted(scene.isolated) == ["P", "Z"]
        spots = scene.hidden_spots(HIDDEN_A_LAST[:, :2], HIDING_REACH_M)
        need = hidden_room_needed_m(CFG)
        assert hidden_room_m(scene, "Z", spots) < need and hidden_room_m(scene, "P", spots) < need
        assert plan_push_from_hidden(scene, "Z", np.zeros((0, 3)), CFG) is None
        assert plan_push_from_hidden(scene, "P", spots, CFG) is None
        plan = plan_push_from_hidden(scene, "Z", spots, CFG)
        assert plan is not None and plan.pair == ("Z", UNSEEN) and plan.pushed == "Z"
        truth = {g.letter: g for g in cell.world.geometries()}
        assert piece_distance(truth["Z"], truth["A"]) < CFG.task.clearance_m
        m = cell.push(plan.start_m, plan.end_m, plan.speed_mps, plan.tip_height_m)
        assert m.run() == MotionStatus.SUCCEEDED, m.error
        truth = {g.letter: g for g in cell.world.geometries()}
        assert piece_distance(truth["Z"], truth["A"]) >= CFG.task.clearance_m
        assert cell.move_to_scan().run() == MotionStatus.SUCCEEDED
        after = perceived(cell)
        assert "Z" in after.isolated and hidden_room_m(after, "Z", spots) >= need
    finally:
        cell.close()
