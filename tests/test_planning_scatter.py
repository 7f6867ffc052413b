"""The scatter planner: candidates (the paper's max-impulse baseline among them), safe and
reachable strikes, and strikes planned from rendered frames that, executed in the simulated
reality, lose no piece and singulate formations in one strike (judged with the true state)."""

from dataclasses import replace

import numpy as np
import pytest
from test_planning_helpers import CFG, formation_cell, perceived, true_outcome

from soma_bt.physics.params import nominal_params
from soma_bt.planning.scatter import (
    ScatterOptions,
    hypothesis_scenes,
    outcome_value,
    plan_scatter,
    planning_pieces,
    seed_speed,
    strike_candidates,
)
from soma_bt.planning.virtual_world import (
    PerceivedPiece,
    RolloutResult,
    Strike,
    VirtualWorld,
    check_strike_envelope,
    perceived_pieces,
)
from soma_bt.planning.workers import RolloutWorkers
from soma_bt.soma.distance import clusters, geometry_from_block

SHIPPED = ["three-a", "three-b", "three-c", "four-a", "four-b", "four-c"]


@pytest.fixture(scope="module")
def pool():
    with RolloutWorkers() as workers:
        yield workers


def test_candidates_reach_their_piece_first_and_the_baseline_has_max_impulse():
    cell = formation_cell("four-a")
    scene = perceived(cell)
    tcp = cell.tcp_position()
    cell.close()
    vw = VirtualWorld.from_pieces(perceived_pieces(scene), CFG, nominal_params(CFG), tcp)
    try:
        cands = strike_candidates(vw.start_pieces, CFG, vw)
        assert len(cands) >= 8
        baseline = [c for c in cands if c.baseline]
        assert len(baseline) == 1
        assert baseline[0].effective_mass_kg == max(c.effective_mass_kg for c in cands)
        for c in cands[:6]:
            r = vw.rollout(c.strike(0.4))
            assert r.ok and r.contact_piece == c.piece
            assert abs(np.linalg.norm(c.direction) - 1.0) < 1e-9 and c.direction[2] == 0.0
        v_seed, v_open = seed_speed(cands[0], vw.start_pieces, nominal_params(CFG), 0.03)
        assert 0.1 < v_seed < v_open < 3.0
        # the struck piece's own friction sets the speed, not the mean over all seven
        import dataclasses

        struck = cands[0].piece
        def with_friction(letter: str, mu: float):
            params = nominal_params(CFG)
            return dataclasses.replace(params, friction_piece_table={
                **params.friction_piece_table, letter: mu})
        other = next(k for k in "ABLPTVZ" if k != struck)
        assert seed_speed(cands[0], vw.start_pieces, with_friction(other, 0.9), 0.03) == \
            (v_seed, v_open)
        assert seed_speed(cands[0], vw.start_pieces, with_friction(struck, 0.9), 0.03)[0] > \
            v_seed
    finally:
        vw.close()


def test_outcome_value_prefers_isolation_and_punishes_losses():
    def result(iso: list[str], lost: list[str], gap: float) -> RolloutResult:
        return RolloutResult(None, [], gap, lost, groups=[[k] for k in iso])

    a = outcome_value(result(["A", "B", "C"], [], 0.03), 3, 0.03)
    b = outcome_value(result(["A"], [], 0.001), 3, 0.03)
    c = outcome_value(result(["A", "B"], ["C"], 0.05), 3, 0.03)
    assert a > b > c


def test_a_seven_piece_strike_is_valued_by_the_groups_it_leaves():
    # after a 7-piece strike every group of n pieces takes n - 1 pushes: four groups with one
    # piece isolated beat two groups with one isolated, which the isolated count alone ties
    def result(groups: list[list[str]], lost: list[str] = ()) -> RolloutResult:
        return RolloutResult(None, [], 0.0, list(lost), groups=groups)

    four = outcome_value(result([["A", "B"], ["L", "P"], ["T", "V"], ["Z"]]), 7, 0.03)
    two = outcome_value(result([["A", "B", "L", "P", "T", "V"], ["Z"]]), 7, 0.03)
    three_none = outcome_value(result([["A", "B", "L"], ["P", "T"], ["V", "Z"]]), 7, 0.03)
    lost = outcome_value(result([["A"], ["B"], ["L"], ["P"], ["T"], ["V"]], ["Z"]), 7, 0.03)
    assert four > three_none > two > lost
    # up to four pieces the isolated count still decides
    assert (outcome_value(result([["A"], ["B", "L", "T"]]), 4, 0.03)
            > outcome_value(result([["A", "B"], ["L", "T"]]), 4, 0.03))


def test_plan_is_safe_reachable_and_explained(pool):
    # a short search (24 rollouts, not a 3-piece decision's 100-300): what is checked here is
    # the plan's safety, reach, explanation and replay, not how well it singulates
    cell = formation_cell("three-a")
    opts = ScatterOptions(rollouts=24)
    try:
        scene = perceived(cell)
        plan = plan_scatter(scene, CFG, nominal_params(CFG), cell.tcp_position(),
                            options=opts, workers=pool)
        assert plan is not None and plan.rollouts > 10
        assert 0.0 < plan.speed_mps <= CFG.safety.max_strike_speed_mps
        from soma_bt.planning.virtual_world import Strike
        strike = Strike(plan.piece, plan.contact_point_m, plan.direction, plan.speed_mps)
        assert check_strike_envelope(strike, CFG) is None
        assert plan.predicted_blocks and plan.planning_time_s > 0
        # the predicted groups hold every piece not lost once, and are the clusters of the
        # predicted blocks at the clearance
        groups = plan.predicted_groups
        assert sorted(k for g in groups for k in g) == sorted(
            p.letter for p in scene.pieces if p.letter not in plan.predicted_lost)
        at_rest = [geometry_from_block(b, CFG.task.cube_size_m) for b in plan.predicted_blocks
                   if b["piece"] not in plan.predicted_lost]
        assert sorted(map(sorted, clusters(at_rest, CFG.task.clearance_m))) == sorted(
            map(sorted, groups))
        assert any(d["chosen"] for d in plan.candidates)
        assert any(d["baseline"] for d in plan.candidates)
        # the same scene, the same plan: rollouts are deterministic in any worker
        again = plan_scatter(scene, CFG, nominal_params(CFG), cell.tcp_position(),
                             options=opts, workers=pool)
        assert np.allclose(again.contact_point_m, plan.contact_point_m)
        assert again.speed_mps == plan.speed_mps
    finally:
        cell.close()


def test_a_seven_piece_decision_spends_its_rollouts_on_the_search(pool):
    """seven-a with the default budget: 36 rollouts at most, all in the scene's own world,
    on up to 12 candidate strikes (the samples rarely changed a 7-piece strike; 3 more
    candidates pushed less: docs/experiments.md, "Risky strikes and the uncertainty
    samples, measured"). At the former split, 9 candidates and the best two arms on four
    samples each, this fails."""
    cell = formation_cell("seven-a")
    try:
        plan = plan_scatter(perceived(cell), CFG, nominal_params(CFG), cell.tcp_position(),
                            workers=pool)
    finally:
        cell.close()
    assert plan is not None and plan.rollouts <= 36
    assert 9 < len(plan.candidates) <= 12
    arms = [a for d in plan.candidates for a in d["arms"]]
    assert 0 < len(arms) <= plan.rollouts and all(a["samples"] == 1 for a in arms)
    assert sum(d["chosen"] for d in plan.candidates) == 1


def test_no_plan_when_nothing_is_clustered(pool):
    from test_planning_helpers import cell_with
    cell = cell_with(CFG, [("V", -0.08, 0.45, 0.0), ("T", 0.06, 0.45, 0.3)])
    try:
        assert plan_scatter(perceived(cell), CFG, nominal_params(CFG), cell.tcp_position(),
                            workers=pool) is None
    finally:
        cell.close()


def test_no_plan_when_pieces_rest_on_hidden_ones(pool):
    # seven-e, the assembled cube: the camera sees 4 of 7 pieces, two of them on hidden ones.
    # A virtual world of those 4 would drop them; the strike once planned so threw T and Z
    # off the table.
    cell = formation_cell("seven-e")
    try:
        scene = perceived(cell)
        assert scene.clusters and scene.resting_on_unseen()
        assert plan_scatter(scene, CFG, nominal_params(CFG), cell.tcp_position(),
                            workers=pool) is None
    finally:
        cell.close()


def test_strikes_planned_from_frames_singulate_in_the_simulated_reality(pool):
    """Each shipped 3- and 4-piece formation (reality gap 0): perceive, plan, strike the real
    (simulated) cell, judge with the true distances. One strike must singulate every one of
    them without losing a piece (the outcome is chaotic; it transfers because the planner
    searches the scene's own virtual world built from lattice-refined poses)."""
    singulated, report = [], []
    for name in SHIPPED:
        cell = formation_cell(name)
        try:
            plan = plan_scatter(perceived(cell), CFG, nominal_params(CFG),
                                cell.tcp_position(), options=ScatterOptions(), workers=pool)
            assert plan is not None, name
            motion = cell.strike(plan.contact_point_m, plan.direction, plan.speed_mps)
            motion.run()
            assert motion.error is None, f"{name}: {motion.error}"
            assert motion.result["contact_piece"] == plan.piece
            cell.world.settle(3.0)
            gap, iso, lost = true_outcome(cell)
            report.append(f"{name}: isolated {''.join(iso) or '-'} lost {lost}")
            assert not lost, f"{name}: the strike lost {lost}"
            if len(iso) == len(cell.world.pieces):
                singulated.append(name)
        finally:
            cell.close()
    assert singulated == list(SHIPPED), "; ".join(report)


def assert_strike_singulates(cell, plan) -> None:
    """Strike the simulated cell as planned; every piece ends isolated, none lost."""
    cell.strike(plan.contact_point_m, plan.direction, plan.speed_mps).run()
    cell.world.settle(3.0)
    _, iso, lost = true_outcome(cell)
    assert not lost and sorted(iso) == sorted(cell.world.pieces)


def test_a_wider_second_search_runs_when_the_central_lines_find_nothing(pool):
    """random-3-s1 (a seeded mixed formation; reality gap 0). When the search of the central
    lines finds no safe singulating strike, the planner widens it (more directions, strike
    lines off the centres of mass) and takes the wider search's strike, which singulates the
    cell. Here the central search is given no directions at all, so that it finds nothing on
    any machine: whether the central lines find a strike is chaotic, and differs between CPUs
    (on one machine they found none here, on another one did)."""
    from soma_bt.cell.sim.cell import SimCell
    from soma_bt.soma.generate import random_formation

    cell = SimCell(CFG, random_formation(3, 1, flat=False), seed=0)
    try:
        plan = plan_scatter(perceived(cell), CFG, nominal_params(CFG), cell.tcp_position(),
                            options=ScatterOptions(directions=0), workers=pool)
        assert plan is not None
        assert plan.rollouts > 100                 # more than a central search's budget
        assert any(abs(c["offset_m"]) > 1e-3 for c in plan.candidates)  # off-centre lines
        assert sorted(plan.predicted_isolated) == sorted(cell.world.pieces)
        assert_strike_singulates(cell, plan)
    finally:
        cell.close()


def test_a_hidden_cube_vision_cannot_place_is_planned_for_both_ways(pool):
    """random-3-s3 (reality gap 0): V stands with one cube overhanging an empty cell, so from
    above its lower cube could sit under either top; vision reports the other pose as an
    alternative (it picks the wrong one here). The planner plans for both hypotheses and
    takes a strike that singulates in both worlds, and it loses nothing in the cell. (Whether
    it also singulates the cell is chaotic and differs between CPUs: it did on the machine
    the planner was built on, where a strike planned on vision's choice alone isolated only
    A; on an AMD EPYC it isolated V alone.)"""
    from soma_bt.cell.sim.cell import SimCell
    from soma_bt.soma.generate import random_formation

    cell = SimCell(CFG, random_formation(3, 3, flat=False), seed=0)
    try:
        scene = perceived(cell)
        hypotheses = hypothesis_scenes(scene)
        assert len(hypotheses) == 2
        v = next(sp for sp in scene.pieces if sp.letter == "V").pose
        (origin, rotation), = v.alternative_poses
        other = next(sp for sp in hypotheses[1].pieces if sp.letter == "V").pose
        assert np.allclose(other.cube_centres_m, v.alternative_cubes_m[0])
        assert np.allclose(other.origin_m, origin) and not other.alternative_poses
        truth = next(b for b in cell.world.blocks() if b["piece"] == "V")["cubes"]
        assert np.abs(np.sort(other.cube_centres_m, axis=0) - np.sort(truth, axis=0)).max() \
            < 0.003                                   # the alternative is the true pose
        opts = ScatterOptions()
        plan = plan_scatter(scene, CFG, nominal_params(CFG), cell.tcp_position(),
                            options=opts, workers=pool)
        assert plan is not None and sorted(plan.predicted_isolated) == ["A", "L", "V"]
        strike = Strike(plan.piece, np.asarray(plan.contact_point_m), np.asarray(plan.direction),
                        plan.speed_mps)
        for hyp in hypotheses:                    # each world as the planner built it
            vw = VirtualWorld.from_pieces(planning_pieces(hyp, opts), CFG, nominal_params(CFG),
                                          cell.tcp_position())
            try:
                r = vw.rollout(strike)
            finally:
                vw.close()
            assert r.ok and not r.lost and sorted(r.isolated) == ["A", "L", "V"]
        cell.strike(plan.contact_point_m, plan.direction, plan.speed_mps).run()
        cell.world.settle(3.0)
        assert true_outcome(cell)[2] == []
    finally:
        cell.close()


def test_strike_lines_do_not_depend_on_the_order_of_the_pieces():
    # T and L in a row along x: the line through both centres hits T first from the left and
    # L first from the right. A line rejected for one piece (the other is in the way) used to
    # be marked seen, so the other piece's own strike on it was never made: which two
    # strikes existed depended on the pieces' order.
    from soma_bt.transforms import rot_z

    t = PerceivedPiece("T", np.array([-0.08, 0.45, 0.0125]), rot_z(0.0), CFG.task.cube_size_m)
    l_ = PerceivedPiece("L", np.array([0.06, 0.45, 0.0125]), rot_z(0.0), CFG.task.cube_size_m)
    found = []
    for pieces in ([t, l_], [l_, t]):
        vw = VirtualWorld.from_pieces(pieces, CFG, nominal_params(CFG), None)
        try:
            cands = strike_candidates(vw.start_pieces, CFG, vw, direction_offset_deg=0.0)
        finally:
            vw.close()
        found.append(sorted((c.piece, round(float(np.degrees(np.arctan2(c.direction[1],
                                                                          c.direction[0])))))
                            for c in cands))
    assert found[0] == found[1]
    assert ("T", 0) in found[0] and ("L", -180) in found[0]   # each struck along the row


def near_border(r: RolloutResult, letter: str) -> RolloutResult:
    """`r` with `letter`'s piece moved to rest 1 cm inside the workspace's -x edge (within
    `ScatterOptions.border_m`), nothing else changed."""
    blocks = [dict(b) for b in r.blocks]
    for b in blocks:
        if b["piece"] == letter:
            cubes = np.asarray(b["cubes"], float)
            cubes[:, 0] += CFG.workspace.min_m[0] + 0.01 - cubes[:, 0].mean()
            b["cubes"] = cubes.tolist()
    return replace(r, blocks=blocks)


@pytest.mark.parametrize("fault", ["cluster", "border"])
def test_a_strike_that_singulates_only_on_the_planning_line_gives_way(monkeypatch, fault):
    """A small formation's singulating strikes are re-checked with the cell's full primitive
    (transit, settle, line) in the scene's world, best-ranked first: the first that also
    singulates there is struck, and its full rollout is the plan's prediction. Here the full
    rollout of the first is made to leave every piece together (on random-4-s19 and -s21 at
    reality gap 0 the cell did so), or to rest the struck piece within the border margin (at
    gap 0.2 three-c's strike threw L, predicted so by the full rollout, out of view); when
    every check fails, the best strike on the line is still planned (the tree strikes once).
    Rollouts run in this process, so that the test's stand-in for the full rollout is the one
    the planner calls."""
    original = VirtualWorld.rollout
    cell = formation_cell("three-a")
    try:
        scene, tcp = perceived(cell), cell.tcp_position()
    finally:
        cell.close()
    opts = ScatterOptions(rollouts=40, iterations=4, verify=4)
    for clustered_checks in (1, 4):
        full: list[Strike] = []

        def rollout(self, strike, mode="line", max_time_s=4.0, tag="", _n=clustered_checks,
                    _full=full):
            r = original(self, strike, mode, max_time_s, tag)
            if mode != "full":
                return r
            _full.append(strike)
            if len(_full) > _n:
                return r
            if fault == "border":
                return near_border(r, strike.piece)
            return replace(r, groups=[sorted(k for g in r.groups for k in g)])

        monkeypatch.setattr(VirtualWorld, "rollout", rollout)
        with RolloutWorkers(0, inline=True) as pool:
            plan = plan_scatter(scene, CFG, nominal_params(CFG), tcp, options=opts,
                                workers=pool)
        assert plan is not None and full
        planned = Strike(plan.piece, plan.contact_point_m, plan.direction, plan.speed_mps)

        def same(a: Strike, b: Strike) -> bool:
            return (a.piece == b.piece and a.speed_mps == b.speed_mps
                    and np.allclose(a.contact_point_m, b.contact_point_m))
        assert 2 <= len(full) <= opts.verify           # one batch, best-ranked first
        if clustered_checks == 1:
            assert same(planned, full[1]) and not same(planned, full[0])
            assert plan.checked == (f"checked with the full strike: number 2 of {len(full)} "
                                    "singulates")
        else:                                  # every check left a cluster or a risk
            assert same(planned, full[0])              # the best on the line
            assert plan.checked == (f"checked with the full strike: none of {len(full)} "
                                    "singulates")
        # the prediction is a singulating one either way: the full rollout, or the line's
        assert sorted(plan.predicted_isolated) == sorted(p.letter for p in scene.pieces)


def test_singulate_first_strikes_a_risky_singulating_strike_over_a_safe_cluster(monkeypatch):
    """Every strike that singulates is made to lose a piece on the uncertainty samples (not
    in the scene's own world): by default the search then strikes a safe one that leaves a
    cluster (hybrid pushes a cluster but fails on a lost piece); with `singulate_first`
    (scatter_once, which fails on either) it strikes one that singulates, checked with the
    full primitive, and says it is risky. Rollouts run in this process, so that the test's
    stand-in is the one the planner calls."""
    original = VirtualWorld.rollout
    singulating: set[tuple] = set()         # strikes that singulate in the scene's world

    def rollout(self, strike, mode="line", max_time_s=4.0, tag=""):
        r = original(self, strike, mode, max_time_s, tag)
        which = (strike.piece, strike.speed_mps, *np.round(strike.contact_point_m, 6))
        if tag == "sample0" and r.ok and not r.lost and len(r.isolated) == len(r.blocks):
            singulating.add(which)
        elif tag.startswith("sample") and tag != "sample0" and which in singulating:
            return replace(r, lost=[strike.piece])
        return r

    monkeypatch.setattr(VirtualWorld, "rollout", rollout)
    cell = formation_cell("three-a")
    try:
        scene, tcp = perceived(cell), cell.tcp_position()
    finally:
        cell.close()
    letters = sorted(p.letter for p in scene.pieces)
    plans = {}
    for first in (False, True):
        opts = ScatterOptions(rollouts=60, search_share=0.34, iterations=4, verify=4,
                              singulate_first=first)
        with RolloutWorkers(0, inline=True) as pool:
            plans[first] = plan_scatter(scene, CFG, nominal_params(CFG), tcp, options=opts,
                                        workers=pool)
    safe, risky = plans[False], plans[True]
    assert safe is not None and risky is not None
    assert sorted(safe.predicted_isolated) != letters and "risky" not in safe.checked
    assert sorted(risky.predicted_isolated) == letters
    assert risky.checked.startswith("checked with the full strike: number ")
    assert "; risky: lost a piece in " in risky.checked
