"""The dry-run cell: it moves nothing, refuses what the envelope refuses, ends when the plan
cannot progress, and estimates each motion's duration as the simulated cell takes it."""

from __future__ import annotations

import numpy as np
import pytest

from soma_bt.cell.base import CellFault, MotionStatus
from soma_bt.cell.config import CellConfig
from soma_bt.cell.dryrun import GRIPPER_TIME_S, DryRunCell
from soma_bt.cell.paths import linear_profile, pick_legs
from soma_bt.cell.safety import SafetyError
from soma_bt.cell.sim.cell import SimCell
from soma_bt.soma.formation import load_formation


def test_dry_run_cell_moves_nothing_and_estimates_durations() -> None:
    cfg = CellConfig()
    cell = DryRunCell(cfg, load_formation("three-a"))
    try:
        before = cell.world.blocks()
        frame = cell.capture()
        assert frame.rgb.shape == (cfg.camera.height_px, cfg.camera.width_px, 3)
        assert (frame.depth_m > 0).mean() > 0.5
        m = cell.push(np.array([0.0, 0.4, 0.01]), np.array([0.05, 0.4, 0.01]), 0.1)
        assert m.poll() is MotionStatus.SUCCEEDED and cell.robot_time_s > 0.5
        assert np.allclose(cell.tcp_position()[:2], [0.05, 0.4])
        pick = cell.pick("V", np.array([0.0, 0.45, 0.02]), 0.0, 0.05)
        assert pick.poll() is MotionStatus.SUCCEEDED
        assert cell.place().poll() is MotionStatus.SUCCEEDED
        with pytest.raises(SafetyError):
            cell.strike(np.array([0.0, 0.45, 0.01]), np.array([1.0, 0.0, 0.0]), 5.0)
        # nothing moved; the placed V left the rendered table, as if carried to the bin
        assert cell.world.blocks() == [b for b in before if b["piece"] != "V"]
        assert any("would push" in line for line in cell.log)
        # a cancelled motion takes no time and leaves the TCP where it was
        t, tcp = cell.robot_time_s, cell.tcp_position()
        cell.move_to_scan().cancel()
        assert cell.robot_time_s == t and np.allclose(cell.tcp_position(), tcp)
        # a push repeating the previous one (no pick in between) ends the dry run
        cell.push(np.array([0.0, 0.4, 0.01]), np.array([0.05, 0.4, 0.01]), 0.1).poll()
        with pytest.raises(CellFault, match="repeats the previous one"):
            cell.push(np.array([0.0, 0.4, 0.01]), np.array([0.05, 0.4, 0.01]), 0.1)
    finally:
        cell.close()


def test_dry_run_durations_match_the_simulated_arm() -> None:
    """The same commands on the simulated cell and in a dry run: every arm motion's estimate is
    within 3 % of the simulated arm's time (the routes, the rotation-limited legs and the
    joint moves to the scan pose as the sim moves; before, scan moves were timed as straight
    lines and came out 30 % short). The pieces sit far from these motions."""
    cfg = CellConfig()
    far_away = load_formation("three-a")
    sim, dry = SimCell(cfg, far_away, seed=0), DryRunCell(cfg, far_away)
    commands = [
        ("push", lambda c: c.push(np.array([-0.18, 0.31, 0.01]), np.array([-0.18, 0.40, 0.01]),
                                  0.08)),
        ("scan", lambda c: c.move_to_scan()),
        ("push", lambda c: c.push(np.array([0.17, 0.58, 0.01]), np.array([0.10, 0.58, 0.01]),
                                  0.08)),
        ("strike", lambda c: c.strike(np.array([-0.15, 0.33, 0.03]), np.array([0.3, 1.0, 0.0]),
                                      0.6)),
        ("scan", lambda c: c.move_to_scan()),
    ]
    try:
        for kind, command in commands:
            t0 = sim.robot_time_s
            assert command(sim).run() is MotionStatus.SUCCEEDED
            sim_s = sim.robot_time_s - t0
            motion = command(dry)
            assert motion.poll() is MotionStatus.SUCCEEDED
            assert motion.duration_s == pytest.approx(sim_s, rel=0.03), kind
            assert np.linalg.norm(dry.tcp_position() - sim.tcp_position()) < 0.005, kind
    finally:
        sim.close()
        dry.close()


def test_dry_run_refuses_what_the_simulated_arm_cannot_do() -> None:
    """A pose inside the envelope box but beyond the UR5's reach, a pick or a strike that
    would put the fingertips into the table, a strike too fast for a joint: both the
    simulated cell and the dry run refuse them (FAILED at the first poll, the same reason),
    and in the dry run nothing happens."""
    cfg = CellConfig()
    sim, dry = SimCell(cfg, load_formation("three-a"), seed=0), DryRunCell(cfg)
    far = (np.array([0.45, 0.72, 0.01]), np.array([0.52, 0.72, 0.01]))   # in the box
    try:
        assert sim.push(*far, 0.08).run() is MotionStatus.FAILED  # (found on its way there)
        t0, tcp0 = dry.robot_time_s, dry.tcp_position()
        motion = dry.push(*far, 0.08)
        assert motion.poll() is MotionStatus.FAILED and "is unreachable" in motion.error
        assert motion.refused
        assert dry.robot_time_s == t0 and np.allclose(dry.tcp_position(), tcp0)
        assert any(line.endswith("is unreachable") and "refused: push" in line
                   for line in dry.log)
        low = np.array([0.0, 0.45, 0.005])                 # fingertips 5 mm under the table
        for cell in (sim, dry):
            pick = cell.pick("V", low, 0.0, 0.05)
            status = pick.run() if cell is sim else pick.poll()
            assert status is MotionStatus.FAILED and "into the table" in pick.error
            assert pick.refused
            strike = cell.strike(low, np.array([1.0, 0.0, 0.0]), 0.5)
            status = strike.run() if cell is sim else strike.poll()
            assert status is MotionStatus.FAILED and "into the table" in strike.error
            # across the front of the base at 1.4 m/s: the base joint would be too fast
            fast = cell.strike(np.array([0.0, 0.30, 0.03]), np.array([1.0, 0.0, 0.0]), 1.4)
            status = fast.run() if cell is sim else fast.poll()
            assert status is MotionStatus.FAILED and "of its speed limit" in fast.error
            assert fast.refused
        # the refused pick holds nothing: the next pick is planned, not refused as "holding"
        ok = dry.pick("V", np.array([0.0, 0.45, 0.02]), 0.0, 0.05)
        assert ok.poll() is MotionStatus.SUCCEEDED and not ok.refused
    finally:
        sim.close()
        dry.close()


def test_dry_run_times_the_fingers_as_the_real_cell_moves_them() -> None:
    """The fingers open or close while the arm travels (a push after a place, fingers open,
    takes no longer than with them closed) and the grasp waits for them where it is (a pick
    takes its arm legs' time plus GRIPPER_TIME_S)."""
    cfg = CellConfig()
    push = (np.array([-0.18, 0.31, 0.01]), np.array([-0.18, 0.40, 0.01]), 0.08)
    closed, opened = DryRunCell(cfg), DryRunCell(cfg)
    try:
        plain = closed.push(*push)
        assert plain.poll() is MotionStatus.SUCCEEDED
        here = cfg.scan_tcp_pose()              # where a dry run starts
        grasp = np.array([0.0, 0.45, 0.02])
        pick = opened.pick("V", grasp, 0.0, 0.05)
        assert pick.poll() is MotionStatus.SUCCEEDED
        arm_s, pose = 0.0, here
        for leg in pick_legs(here, "V", grasp, 0.0, 0.05):
            if leg.pose is not None:
                profile = linear_profile(pose, leg.pose, leg.speed_mps, leg.accel_mps2)
                arm_s, pose = arm_s + (profile.duration if profile else 0.0), leg.pose
        assert pick.duration_s == pytest.approx(arm_s + GRIPPER_TIME_S)
        assert opened.place().poll() is MotionStatus.SUCCEEDED
        assert opened.move_to_scan().poll() is MotionStatus.SUCCEEDED
        after_place = opened.push(*push)
        assert after_place.poll() is MotionStatus.SUCCEEDED
        assert after_place.duration_s == pytest.approx(plain.duration_s)
    finally:
        closed.close()
        opened.close()


@pytest.mark.parametrize("motion, limit", [
    # a strike line of no length (no horizontal direction): was timed as a strike
    (lambda c: c.strike(np.array([0.0, 0.42, 0.03]), np.zeros(3), 0.5), "strike_direction"),
    (lambda c: c.strike(np.array([0.0, 0.42, 0.03]), np.array([0.0, 0.0, 1.0]), 0.5),
     "strike_direction"),
    # a push of no length, a pick opening the fingers past their stroke or not at all
    (lambda c: c.push(np.array([0.0, 0.45, 0.018]), np.array([0.0, 0.45, 0.018]), 0.05),
     "push_length"),
    (lambda c: c.pick("V", np.array([0.0, 0.45, 0.03]), 0.0, 0.5), "gripper_opening"),
    (lambda c: c.pick("V", np.array([0.0, 0.45, 0.03]), 0.0, -0.01), "gripper_opening"),
])
def test_dry_run_refuses_a_motion_that_makes_no_sense(motion, limit) -> None:
    """The simulated arm refused these (its primitives); the dry run timed them as if fine."""
    cell = DryRunCell(CellConfig())
    try:
        with pytest.raises(SafetyError) as err:
            motion(cell)
        assert err.value.limit == limit
        assert cell.robot_time_s == 0.0 and not any("would" in line for line in cell.log)
    finally:
        cell.close()


def test_dry_run_checks_a_push_where_it_runs_not_at_the_planned_height() -> None:
    """The push line runs at push height (TCP 18 mm up) whatever z the plan gives: with the
    box floor above that, a plan at z 5 cm passed the envelope and ran below the box."""
    cfg = CellConfig()
    cfg.safety.tcp_min_m = [-0.45, 0.05, 0.03]
    cell = DryRunCell(cfg)
    try:
        with pytest.raises(SafetyError, match=r"tcp_box: push \(push: down\).* on z"):
            cell.push(np.array([0.0, 0.45, 0.05]), np.array([0.05, 0.45, 0.05]), 0.05)
    finally:
        cell.close()


def test_dry_run_takes_one_motion_at_a_time() -> None:
    cell = DryRunCell(CellConfig())
    try:
        first = cell.push(np.array([0.0, 0.4, 0.018]), np.array([0.05, 0.4, 0.018]), 0.05)
        with pytest.raises(SafetyError, match="one_motion"):
            cell.move_to_scan()
        assert first.poll() is MotionStatus.SUCCEEDED
        assert cell.move_to_scan().poll() is MotionStatus.SUCCEEDED
    finally:
        cell.close()
