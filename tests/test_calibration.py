"""Calibration experiments in the simulated cell, the tracker, and the `estimate` command."""

import math
import os
import subprocess
import sys

import numpy as np
import pytest
from test_estimation import synthetic_calibration

from soma_bt.cell.config import CellConfig
from soma_bt.cell.sim import camera as sim_camera
from soma_bt.cell.sim.world import SimWorld
from soma_bt.physics.calibration import (
    CalibrationError,
    CalibrationPlan,
    FixedCamera,
    SegmentationTracker,
    pair_placements,
    placements,
    plan_for_events,
    replay_corrected,
    run_calibration,
    scale_reading_kg,
    strike_placement,
    vertex_placement,
)
from soma_bt.physics.estimation import (
    compare_params,
    estimate,
    events_path_for,
    write_events,
    write_tracks_csv,
)
from soma_bt.physics.params import draw_true_params, load_params, nominal_params
from soma_bt.soma.pieces import LETTERS, PIECES
from soma_bt.transforms import quaternion_from_matrix

S = 0.025
PAD_HALF = 0.012


def test_strike_placements_give_the_pad_a_central_back_face():
    for k in LETTERS:
        p = strike_placement(k, S, PAD_HALF)
        assert p.back_half_width_m >= PAD_HALF
        cells = PIECES[k].cells @ p.rotation().T * S
        assert np.allclose(cells.mean(axis=0), p.com_m)
        assert p.back_y_m == pytest.approx(cells[:, 1].min() - S / 2 - p.com_m[1])
    assert len(placements("L", S)) == 4


def test_vertex_placement_puts_an_edge_straight_behind_the_centre_of_mass():
    for k in LETTERS:
        p = vertex_placement(k, S)
        cells = PIECES[k].cells @ p.rotation().T * S
        h = S / 2
        corners = np.array([c + np.array([dx, dy, 0.0]) @ p.rotation().T
                            for c in cells for dx in (-h, h) for dy in (-h, h)])
        rel = corners[:, :2] - cells.mean(axis=0)[:2]
        rear = rel[np.argmin(rel[:, 1])]
        assert abs(rear[0]) < 2e-4 and rear[1] == pytest.approx(p.back_y_m)
        deg = math.degrees(p.yaw_rad) % 90
        assert min(deg, 90 - deg) > 20  # a sharp edge, far from a face-to-face contact
    a, b = pair_placements("T", "A", S, PAD_HALF)
    assert a.back_half_width_m >= PAD_HALF and a.front_half_width_m > 0.004


def _track_once(cfg, letter, com_xy, other=None):
    world = SimWorld(cfg, nominal_params(cfg))
    try:
        place = strike_placement(letter, S, PAD_HALF)
        world.add_piece(letter, place.origin_for(np.asarray(com_xy), S),
                        quaternion_from_matrix(place.rotation()))
        if other is not None:
            world.add_piece(other, np.array([0.0, 0.47, S / 2]), np.array([0, 0, 0, 1.0]))
        cam = FixedCamera()
        frame, _ = sim_camera.render(world.client, cam.camera_to_world(), cam.config(cfg.camera))
        return SegmentationTracker(S)(frame), world.cube_centres(letter).mean(axis=0)[:2]
    finally:
        world.close()


def test_tracker_follows_the_piece_centre_on_the_table():
    cfg = CellConfig()
    seen, com = _track_once(cfg, "L", (0.01, 0.40), other="V")
    assert set(seen) == {"L", "V"}
    # image rows run along world y: about a millimetre there (the top-face selection drops
    # edge pixels unevenly on asymmetric shapes: measured -1.1 mm for L and V, -0.15 mm for T,
    # the same at every position, so displacements are unbiased); x is foreshortened
    assert seen["L"][1] == pytest.approx(com[1], abs=1.5e-3)
    assert seen["L"][0] == pytest.approx(com[0], abs=2.5e-3)
    # displacements along the strike line are what the fits use; a two-layer piece's upper
    # cube hides a view-dependent part of its lower faces (a drift of ~1.5 mm per 10 cm)
    for letter, tol in (("L", 3e-4), ("T", 3e-4), ("A", 2.5e-3)):
        a, ca = _track_once(cfg, letter, (0.0, 0.36))
        b, cb = _track_once(cfg, letter, (0.0, 0.46))
        assert (b[letter] - a[letter])[1] == pytest.approx((cb - ca)[1], abs=tol)


@pytest.fixture(scope="module")
def calibration():
    cfg = CellConfig()
    cfg.reality.gap = 0.15
    plan = CalibrationPlan(strike_letters=("L", "T", "A"),
                           pairs=(("T", "L"), ("L", "T"), ("T", "A"), ("A", "T")))
    return cfg, run_calibration(cfg, seed=1, plan=plan)


def test_the_scale_reads_the_same_in_every_process():
    # The weighed mass enters the estimate; summed in a set's order, its last bit followed
    # the process's string hash seed and so did every gap > 0 run planned with it.
    cfg = CellConfig()
    cfg.reality.gap = 0.2
    masses = draw_true_params(cfg, 0).mass_kg
    script = ("import sys; from soma_bt.physics.calibration import scale_reading_kg; "
              f"print(repr(scale_reading_kg({masses!r}, set('{''.join(LETTERS)}'))))")
    readings = {subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                               check=True, env={**os.environ, "PYTHONHASHSEED": str(seed)}
                               ).stdout.strip() for seed in range(4)}
    assert readings == {repr(scale_reading_kg(masses, LETTERS))}
    assert float(readings.pop()) == pytest.approx(sum(masses.values()), rel=1e-12)


def test_simulated_calibration_recovers_the_reality(calibration):
    cfg, rec = calibration
    assert rec.true_params.mass_kg == draw_true_params(cfg, 1).mass_kg
    assert len(rec.events.strikes) == 3 and len(rec.events.pairs) == 4
    for s in rec.events.strikes:  # the arm's measured contact speed, near the commanded one
        assert s.gripper_speed_mps == pytest.approx(s.commanded_speed_mps, rel=0.03)
    est = estimate(rec.tracks, rec.events, nominal_params(cfg))
    for err in compare_params(est.params, rec.true_params, ("L", "T", "A")):
        limit = 0.03 if err.name.startswith("mass_ratio") else 0.10
        assert abs(err.relative_error) < limit, (err.name, err.estimated, err.true)


def test_the_events_give_back_the_plan_that_recorded_them(calibration):
    _, rec = calibration
    assert plan_for_events(rec.events) == CalibrationPlan(
        strike_letters=("L", "T", "A"), pairs=(("T", "L"), ("L", "T"), ("T", "A"), ("A", "T")))
    rec.events.strikes[1].commanded_speed_mps = 0.4
    try:
        with pytest.raises(CalibrationError, match="strikes were commanded at 2 different"):
            plan_for_events(rec.events)
    finally:
        rec.events.strikes[1].commanded_speed_mps = rec.events.strikes[0].commanded_speed_mps


def test_replay_removes_the_estimators_bias_on_the_gripper_restitution(calibration):
    cfg, rec = calibration
    raw = estimate(rec.tracks, rec.events, nominal_params(cfg))
    replay = replay_corrected(cfg, raw, plan_for_events(rec.events), nominal_params(cfg))
    true = rec.true_params.restitution_piece_gripper
    # the impact model reads pybullet's restitution high (measured: +4.5 % here, 0.03 in the
    # replay too); the replay shows it, and the corrected value is within 2 %
    assert raw.params.restitution_piece_gripper > true * 1.03
    assert [c.name for c in replay.corrections] == ["restitution_piece_gripper"]
    assert replay.estimate.params.restitution_piece_gripper == pytest.approx(true, rel=0.02)
    # nothing else moved: frictions and masses show no bias beyond their errors
    assert replay.estimate.params.friction_piece_table == raw.params.friction_piece_table
    assert replay.estimate.params.mass_kg == raw.params.mass_kg


def test_calibration_tracks_come_from_frames(calibration):
    _, rec = calibration
    t = np.array(sorted({p.time_s for p in rec.tracks}))
    steps = np.round(np.diff(t) * 240.0)
    assert set(steps[steps < 10].astype(int)) == {2}  # 120 frames/s within each experiment
    assert rec.frames >= len(t)


# --- the command ------------------------------------------------------------------------------

def _run(argv: list[str]) -> int:
    """`soma-bt estimate ARGV` through the command's own entry point."""
    from soma_bt.cli import main

    return main(["estimate", *argv])


def test_cli_estimates_from_track_files(tmp_path, capsys):
    cfg = CellConfig()
    cfg.reality.gap = 0.15
    true = draw_true_params(cfg, 3)
    pts, events = synthetic_calibration(true, np.random.default_rng(0))
    tracks = tmp_path / "tracks.csv"
    write_tracks_csv(tracks, pts)
    write_events(events_path_for(tracks), events)
    out = tmp_path / "params.toml"
    assert _run(["--tracks", str(tracks), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "restitution_piece_piece" in text and f"wrote {out}" in text
    loaded = load_params(out, nominal_params(cfg))
    assert loaded.restitution_piece_gripper == pytest.approx(true.restitution_piece_gripper,
                                                             rel=0.02)
    assert loaded.mass_kg["P"] == pytest.approx(true.mass_kg["P"], rel=0.03)


def test_cli_simulated_calibration_prints_errors(tmp_path, capsys):
    out = tmp_path / "p.toml"
    saved = tmp_path / "rec.csv"
    # T alone, the reference (strikes only, 10 s here; with a pair collision both ways, 33 s):
    # what the pairs give is tested on the module's calibration above
    assert _run(["--pieces", "T", "--seed", "2", "--gap", "0.1", "--save-tracks", str(saved),
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "gap 0.1" in text and "friction_piece_table.T" in text and "%" in text
    assert "restitution_piece_piece and mass_kg: no pair experiment, defaults kept" in text
    assert "replayed the experiments in the virtual world" in text
    assert saved.exists() and events_path_for(saved).exists()
    cfg = CellConfig()
    cfg.reality.gap = 0.1
    true = draw_true_params(cfg, 2)
    est = load_params(out, nominal_params(cfg))
    assert est.friction_piece_table["T"] == pytest.approx(true.friction_piece_table["T"],
                                                          rel=0.1)
    # the saved recording gives the same estimate again, replayed as the simulated one was
    assert _run(["--tracks", str(saved), "--replay", "--out", str(tmp_path / "q.toml")]) == 0
    assert "replayed the experiments" in capsys.readouterr().out
    again = load_params(tmp_path / "q.toml", nominal_params(cfg))
    assert again.friction_piece_table["T"] == pytest.approx(est.friction_piece_table["T"],
                                                            rel=1e-4)
    assert again.restitution_piece_gripper == pytest.approx(est.restitution_piece_gripper,
                                                            rel=1e-4)
    # without the replay, tracks are estimated as they are: the gripper restitution reads high
    assert _run(["--tracks", str(saved), "--out", str(tmp_path / "r.toml")]) == 0
    assert "replayed" not in capsys.readouterr().out
    plain = load_params(tmp_path / "r.toml", nominal_params(cfg))
    assert plain.restitution_piece_gripper > est.restitution_piece_gripper + 0.01


@pytest.mark.parametrize("argv,message", [
    (["--tracks", "missing.csv"], "missing.csv: cannot read"),
    (["--events", "e.toml"], "--events needs --tracks"),
    (["--pieces", "LQ"], "unknown piece letter(s) Q"),
    (["--gap", "2"], "--gap must be in [0, 0.9]"),
    (["--cell", "nope.toml"], "nope.toml: file not found"),
])
def test_cli_bad_input_exits_2_with_one_line(tmp_path, capsys, argv, message, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert _run([*argv, "--out", "p.toml"]) == 2
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 and message in lines[0]


def test_cli_refuses_to_replay_experiments_it_did_not_plan(tmp_path, capsys):
    cfg = CellConfig()
    pts, events = synthetic_calibration(draw_true_params(cfg, 3), np.random.default_rng(0))
    for k, s in enumerate(events.strikes):
        s.commanded_speed_mps = 0.3 + 0.05 * k
    tracks = tmp_path / "tracks.csv"
    write_tracks_csv(tracks, pts)
    write_events(events_path_for(tracks), events)
    out = tmp_path / "p.toml"
    assert _run(["--tracks", str(tracks), "--replay", "--out", str(out)]) == 2
    text = capsys.readouterr().out.strip().splitlines()
    assert text[-1].startswith("estimate: replay: the strikes were commanded at 7 different")
    assert not out.exists()


def test_cli_bad_csv_line(tmp_path, capsys):
    bad = tmp_path / "t.csv"
    bad.write_text("time_s,piece,x_m,y_m\n0.0,L,0.1,oops\n")
    assert _run(["--tracks", str(bad), "--out", str(tmp_path / "p.toml")]) == 2
    assert f"{bad}:2: y_m: not a number" in capsys.readouterr().out


def test_cli_missing_out_dir(tmp_path, capsys):
    assert _run(["--tracks", "x.csv", "--out", str(tmp_path / "no" / "p.toml")]) == 2
    assert "does not exist" in capsys.readouterr().out
