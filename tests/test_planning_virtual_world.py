"""The virtual world: built from a perceived scene and estimated parameters, its rollouts
agree with the cell's strike primitive, are deterministic across processes, and predict the
simulated reality (gap 0) within 2 cm on average."""

import numpy as np
import pybullet as p
import pytest
from test_planning_helpers import CFG, formation_cell, perceived

from soma_bt.cell.paths import checked_strike
from soma_bt.cell.safety import SafetyEnvelope
from soma_bt.physics.params import nominal_params
from soma_bt.planning.scatter import ScatterOptions, plan_scatter, strike_candidates
from soma_bt.planning.virtual_world import (
    PerceivedPiece,
    Push,
    Strike,
    VirtualWorld,
    check_strike_envelope,
    perceived_pieces,
)
from soma_bt.planning.workers import RolloutJob, RolloutWorkers
from soma_bt.transforms import rot_z


def centres(blocks: list[dict]) -> dict[str, np.ndarray]:
    return {b["piece"]: np.mean(np.asarray(b["cubes"], float), axis=0) for b in blocks}


@pytest.fixture(scope="module")
def three_a():
    """The perceived three-a formation, its virtual world and a strike on it."""
    cell = formation_cell("three-a")
    scene = perceived(cell)
    tcp = cell.tcp_position()
    cell.close()
    pieces = [pc.with_pitch(pc.cube_size_m + 0.0005) for pc in perceived_pieces(scene)]
    vw = VirtualWorld.from_pieces(pieces, CFG, nominal_params(CFG), tcp)
    cands = strike_candidates(vw.start_pieces, CFG, vw)
    yield scene, vw, cands
    vw.close()


def test_world_uses_the_given_parameters_and_perceived_poses(three_a):
    scene, vw, _ = three_a
    params = nominal_params(CFG)
    assert sorted(vw.world.piece_ids) == sorted(pc.letter for pc in perceived_pieces(scene))
    assert len(vw.start_pieces) == len(vw.world.piece_ids) == 3
    for letter, body in vw.world.piece_ids.items():
        mass = p.getDynamicsInfo(body, -1, physicsClientId=vw.world.client)[0]
        assert mass == pytest.approx(params.mass_kg[letter])
    seen = {pc.letter: pc.centroid_m for pc in perceived_pieces(scene)}
    for pc in vw.start_pieces:      # settled once: the perceived poses, to a millimetre
        assert np.linalg.norm(pc.centroid_m[:2] - seen[pc.letter][:2]) < 1e-3


def test_short_rollouts_agree_with_the_full_strike_primitive(three_a):
    _, vw, cands = three_a
    strike = cands[0].strike(0.6)
    full = vw.rollout(strike, "full")
    assert full.ok and full.contact_piece == strike.piece
    for mode in ("line", "near"):
        r = vw.rollout(strike, mode)
        assert r.ok and r.contact_piece == strike.piece and r.at_rest
        a, b = centres(full.blocks), centres(r.blocks)
        err = np.mean([np.linalg.norm(a[k] - b[k]) for k in a])
        assert err < 0.003, f"{mode} rollout differs from the full strike by {err:.4f} m"
        assert r.steps < full.steps / 3


def test_rollouts_are_deterministic_in_workers(three_a):
    _, vw, cands = three_a
    jobs = [RolloutJob(vw.spec, c.strike(v)) for c in cands[:2] for v in (0.5, 0.8)]
    here = [vw.rollout(j.strike) for j in jobs]
    with RolloutWorkers(2) as pool:
        there = pool.run(jobs)
        assert pool.fallback_reason is None
    assert [r.blocks for r in here] == [r.blocks for r in there]


def test_a_rollout_after_others_steps_as_in_a_new_client(three_a):
    _, vw, cands = three_a
    strike = cands[1].strike(0.7)
    client = vw.world.client
    vw.rollout(cands[0].strike(0.9))      # leaves contacts, solver caches, a moved arm
    again = vw.rollout(strike)
    assert vw.world.client == client      # the client is reused, not connected anew
    new = VirtualWorld(vw.spec)
    try:
        first = new.rollout(strike)
    finally:
        new.close()
    assert again.blocks == first.blocks and again.steps == first.steps


def test_strike_waypoints_follow_the_cell_and_the_envelope():
    s = Strike("V", np.array([0.0, 0.40, 0.02]), np.array([1.0, 0.0, 0.0]), 1.0)
    path = s.path(CFG)
    cell = checked_strike(SafetyEnvelope.from_config(CFG), s.contact_point_m, s.direction, 1.0)
    assert (path.approach_m, path.stop_m, path.accel_mps2, path.retract_m) == (
        cell.approach_m, cell.stop_m, cell.accel_mps2, cell.retract_m)   # as the cell strikes
    assert np.allclose(path.waypoints, cell.waypoints)
    assert np.allclose(path.waypoints[0], s.contact_point_m - path.approach_m * s.direction)
    assert check_strike_envelope(s, CFG) is None
    assert "max_strike_speed_mps" in check_strike_envelope(s.with_speed(2.0), CFG)


def test_virtual_world_predicts_the_reality_at_gap_zero():
    """The planner's strike for two shipped formations (perceived from frames, nominal
    parameters = the truth at gap 0): predicted rest positions vs the real ones."""
    errors = []
    with RolloutWorkers() as pool:
        for name in ("three-b", "four-a"):
            cell = formation_cell(name)
            try:
                scene = perceived(cell)
                start = {pc.letter: pc.centroid_m for pc in perceived_pieces(scene)}
                # a short search (40 rollouts): the prediction of whatever strike it picks
                # is what is checked
                plan = plan_scatter(scene, CFG, nominal_params(CFG), cell.tcp_position(),
                                    options=ScatterOptions(rollouts=40), workers=pool)
                motion = cell.strike(plan.contact_point_m, plan.direction, plan.speed_mps)
                motion.run()
                assert motion.error is None
                cell.world.settle(3.0)
                pred, real = centres(plan.predicted_blocks), centres(cell.true_blocks())
                moved = np.mean([np.linalg.norm(real[k][:2] - start[k][:2]) for k in real])
                assert moved > 0.02, f"{name}: the strike should move the pieces"
                errors.append(np.mean([np.linalg.norm(pred[k][:2] - real[k][:2])
                                       for k in pred]))
            finally:
                cell.close()
    assert np.mean(errors) < 0.02, f"mean predicted-vs-real position errors {errors} m"


def test_a_push_that_starts_on_a_piece_of_the_world_is_refused():
    # The rollout starts the arm at the push start, its descent skipped: a start whose pads
    # cover a piece of the (settled) world is refused, naming the piece; 6 mm behind it runs.
    s = CFG.task.cube_size_m
    pitch = s + 0.0005
    lpiece = PerceivedPiece("L", np.array([-0.03, 0.44, s / 2]), rot_z(0.0), s, pitch_m=pitch)
    vw = VirtualWorld.from_pieces([lpiece], CFG, nominal_params(CFG), np.array([0.0, 0.3, 0.4]))
    try:
        cubes = vw.start_pieces[0].cubes_m
        tcp_z = 0.003 + CFG.gripper_geometry().tcp_above_tip_m
        pad_t = CFG.gripper_geometry().pad_size_m[0]
        rear_y = float(cubes[:, 1].min()) - s / 2
        x = float(cubes[:, 0].min())                     # behind the end cube (0, 0)
        on = np.array([x, rear_y + 0.004, tcp_z])        # the pads 4 mm into L
        r = vw.rollout_push(Push("L", on, on + np.array([0.0, 0.03, 0.0]), 0.08))
        assert not r.ok and "come down on L" in r.error and not r.pieces, r.error
        assert r.start_on == "L"
        behind = np.array([x, rear_y - pad_t - 0.006, tcp_z])
        r = vw.rollout_push(Push("L", behind, behind + np.array([0.0, 0.03, 0.0]), 0.08))
        assert r.ok and r.touched == ["L"], r.error
        assert r.start_on is None
    finally:
        vw.close()
