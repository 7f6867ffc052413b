"""Parameter estimation from tracks (paper §4): synthetic tracks with noise, file formats."""

import math

import numpy as np
import pytest

from soma_bt.cell.config import CellConfig
from soma_bt.physics.estimation import (
    CalibrationEvents,
    EstimationError,
    PairExperiment,
    StrikeExperiment,
    TrackError,
    TrackPoint,
    compare_params,
    correct_by_replay,
    estimate,
    events_path_for,
    fit_slide,
    read_events,
    read_tracks_csv,
    slide_positions,
    write_events,
    write_tracks_csv,
)
from soma_bt.physics.params import draw_true_params, load_params, nominal_params, params_to_toml
from soma_bt.soma.pieces import LETTERS

G = 9.81
FPS = 120.0
NOISE_M = 0.0001  # 3x the rms of the calibration tracker on rendered frames


def _samples(letter, t, xy, rng, noise=NOISE_M):
    xy = xy + rng.normal(0.0, noise, xy.shape)
    return [TrackPoint(float(ti), letter, float(x), float(y))
            for ti, (x, y) in zip(t, xy, strict=True)]


def _line(start, direction, s):
    return np.asarray(start) + np.outer(s, direction)


def synthetic_strike(letter, t_start, v_grip, e_pg, mu, rng, start=(0.0, 0.4),
                     direction=(0.0, 1.0)):
    """A piece at rest struck at t_start + 0.1 s: eq (20) then eq (21), sampled at FPS."""
    t = t_start + np.arange(0.0, 0.1 + (1 + e_pg) * v_grip / (mu * G) + 0.15, 1.0 / FPS)
    t_hit = t_start + 0.1 + 0.3 / FPS
    s = slide_positions(t, t_hit, 0.0, (1 + e_pg) * v_grip, mu, G)
    return _samples(letter, t, _line(start, direction, s), rng), t[-1]


def synthetic_pair(a, b, t_start, v_grip, e_pg, e_pp, mu_a, mu_b, m_a, m_b, gap, rng,
                   start=(0.0, 0.4), direction=(0.0, 1.0)):
    """a struck by the gripper slides `gap` into b at rest: central impact of eqs (13)-(15)."""
    t_hit = t_start + 0.1 + 0.37 / FPS
    v0 = (1 + e_pg) * v_grip
    dec_a = mu_a * G
    tau = (v0 - math.sqrt(v0**2 - 2 * dec_a * gap)) / dec_a
    t_c = t_hit + tau
    v_pre = v0 - dec_a * tau
    rho = m_b / m_a
    va, vb = v_pre * (1 - rho * e_pp) / (1 + rho), v_pre * (1 + e_pp) / (1 + rho)
    t_end = t_c + max(abs(va) / dec_a, vb / (mu_b * G)) + 0.15
    t = t_start + np.arange(0.0, t_end - t_start, 1.0 / FPS)
    sa = np.where(t < t_c, slide_positions(t, t_hit, 0.0, v0, mu_a, G),
                  slide_positions(t, t_c, gap, va, mu_a, G))
    sb = slide_positions(t, t_c, 0.0, vb, mu_b, G)
    d = np.asarray(direction, float)
    pts = _samples(a, t, _line(start, d, sa), rng)
    pts += _samples(b, t, _line(np.asarray(start) + d * (gap + 0.05), d, sb), rng)
    return pts, t[-1]


STAR = tuple((a, b) for x in LETTERS if x != "T" for a, b in (("T", x), (x, "T")))


def synthetic_calibration(true, rng, pairs=None, gaps=(0.04,)):
    """Strikes of every piece, and pair collisions (default: every piece with T, both ways)."""
    pts, events, t = [], CalibrationEvents(total_mass_kg=sum(true.mass_kg.values())), 0.0
    for k, letter in enumerate(LETTERS):
        v = 0.35 + 0.05 * k
        new, t_end = synthetic_strike(letter, t, v, true.restitution_piece_gripper,
                                      true.friction_piece_table[letter], rng)
        pts += new
        events.strikes.append(StrikeExperiment(letter, t, t_end, v))
        t = t_end + 0.5
    for k, (a, b) in enumerate(pairs or STAR):
        gap = gaps[k % len(gaps)]
        new, t_end = synthetic_pair(a, b, t, 0.45, true.restitution_piece_gripper,
                                    true.restitution_piece_piece, true.friction_piece_table[a],
                                    true.friction_piece_table[b], true.mass_kg[a],
                                    true.mass_kg[b], gap, rng)
        pts += new
        events.pairs.append(PairExperiment(a, b, t, t_end, 0.45))
        t = t_end + 0.5
    return pts, events


@pytest.fixture
def truth():
    cfg = CellConfig()
    cfg.reality.gap = 0.15
    return cfg, draw_true_params(cfg, seed=3)


def test_fit_slide_recovers_speed_and_friction():
    rng = np.random.default_rng(0)
    pts, _ = synthetic_strike("L", 0.0, 0.5, 0.6, 0.33, rng, direction=(0.6, 0.8))
    t = np.array([p.time_s for p in pts])
    xy = np.array([[p.x_m, p.y_m] for p in pts])
    fit = fit_slide(t, xy, "L")
    assert fit.mu == pytest.approx(0.33, rel=0.02)
    assert fit.speed_mps == pytest.approx(0.8, rel=0.02)
    assert fit.direction == pytest.approx([0.6, 0.8], abs=0.01)
    assert fit.t_impact_s == pytest.approx(0.1 + 0.3 / FPS, abs=0.003)
    assert fit.mu_sigma < 0.01


def test_estimator_recovers_known_parameters_from_noisy_tracks(truth):
    cfg, true = truth
    rng = np.random.default_rng(1)
    pts, events = synthetic_calibration(true, rng)
    # outliers: a tracking glitch in a few frames must not matter
    for i in rng.choice(len(pts), 8, replace=False):
        p = pts[i]
        pts[i] = TrackPoint(p.time_s, p.piece, p.x_m + 0.01, p.y_m - 0.01)
    est = estimate(pts, events, nominal_params(cfg))
    for err in compare_params(est.params, true):
        limit = 0.03 if err.name.startswith("mass") else 0.05
        assert abs(err.relative_error) < limit, (err.name, err.estimated, err.true)
    for k in LETTERS:
        assert est.params.mass_kg[k] == pytest.approx(true.mass_kg[k], rel=0.03)
    assert est.params.friction_piece_piece == nominal_params(cfg).friction_piece_piece
    assert any("friction_piece_piece" in n for n in est.notes)
    text = params_to_toml(est.params)
    assert "restitution_piece_piece" in text


def test_mass_standard_errors_are_the_relative_errors_of_the_fit(truth):
    cfg, true = truth
    errors, sigmas = [], []
    for seed in range(4):
        est = estimate(*synthetic_calibration(true, np.random.default_rng(10 + seed)),
                       nominal_params(cfg))
        for k in LETTERS:
            errors.append(est.params.mass_kg[k] / true.mass_kg[k] - 1.0)
            sigmas.append(est.sigma[f"mass_kg.{k}"])
    # relative errors of a few per cent at most (the free scale, fixed by the weighed total,
    # once inflated them to ~5, i.e. 500 %), and they cover the errors actually made
    assert max(sigmas) < 0.03
    z = np.asarray(errors) / np.asarray(sigmas)
    assert np.mean(np.abs(z) < 3.0) > 0.9


def _shifted(est, **changes):
    """A copy of est.params with some values changed, as a replay would read them back."""
    from dataclasses import replace
    return type(est)(replace(est.params, **changes), est.strike_fits, est.pair_fits,
                     dict(est.sigma), [])


def test_replay_corrects_only_the_bias_beyond_three_standard_errors(truth):
    cfg, true = truth
    est = estimate(*synthetic_calibration(true, np.random.default_rng(5)), nominal_params(cfg))
    p, sig = est.params, est.sigma
    read = dict(p.mass_kg)
    read["L"] *= 1.0 + 5.0 * sig["mass_kg.L"]  # a bias
    read["V"] *= 1.0 + 1.0 * sig["mass_kg.V"]  # noise
    friction = dict(p.friction_piece_table)
    friction["T"] += 1.5 * sig["friction_piece_table.T"]  # noise
    replayed = _shifted(est, mass_kg=read, friction_piece_table=friction,
                        restitution_piece_gripper=p.restitution_piece_gripper
                        + 8.0 * sig["restitution_piece_gripper"])
    fixed, corrections = correct_by_replay(est, replayed)
    assert {c.name for c in corrections} == {"restitution_piece_gripper", "mass_kg.L"}
    q = fixed.params
    assert q.restitution_piece_gripper == pytest.approx(
        p.restitution_piece_gripper - 8.0 * sig["restitution_piece_gripper"])
    assert q.friction_piece_table == p.friction_piece_table
    assert q.restitution_piece_piece == p.restitution_piece_piece
    # L lighter by its bias, and the weighed total kept
    assert sum(q.mass_kg.values()) == pytest.approx(sum(p.mass_kg.values()))
    ratio = {k: q.mass_kg[k] / p.mass_kg[k] for k in LETTERS}
    assert ratio["L"] / ratio["V"] == pytest.approx(1.0 / (1.0 + 5.0 * sig["mass_kg.L"]))
    assert ratio["V"] == pytest.approx(ratio["T"])
    assert any("restitution_piece_gripper" in n and "by replay" in n for n in fixed.notes)
    # a replay that reads everything back: nothing to correct, and the note says so
    same, none = correct_by_replay(est, est)
    assert none == [] and same.params == est.params
    assert any("nothing corrected" in n for n in same.notes)


def test_estimator_without_pairs_keeps_defaults_and_says_so(truth):
    cfg, true = truth
    rng = np.random.default_rng(2)
    pts, t_end = synthetic_strike("T", 0.0, 0.5, true.restitution_piece_gripper,
                                  true.friction_piece_table["T"], rng)
    events = CalibrationEvents(strikes=[StrikeExperiment("T", 0.0, t_end, 0.5)])
    defaults = nominal_params(cfg)
    est = estimate(pts, events, defaults)
    assert est.params.friction_piece_table["T"] == pytest.approx(
        true.friction_piece_table["T"], rel=0.03)
    assert est.params.friction_piece_table["L"] == defaults.friction_piece_table["L"]
    assert est.params.mass_kg == defaults.mass_kg
    assert any("no pair experiment" in n for n in est.notes)


def test_disconnected_pairs_are_refused(truth):
    cfg, true = truth
    rng = np.random.default_rng(4)
    pts, events = synthetic_calibration(true, rng, pairs=[("V", "L"), ("T", "Z")])
    with pytest.raises(EstimationError, match="do not connect"):
        estimate(pts, events, nominal_params(cfg))


def test_a_piece_that_never_moves_is_an_error(truth):
    cfg, _ = truth
    pts = [TrackPoint(i / FPS, "V", 0.0, 0.4) for i in range(100)]
    events = CalibrationEvents(strikes=[StrikeExperiment("V", 0.0, 1.0, 0.5)])
    with pytest.raises(EstimationError, match=r"strike\[1\] \(V\).*moved only"):
        estimate(pts, events, nominal_params(cfg))


# --- file formats -----------------------------------------------------------------------------

def test_tracks_and_events_round_trip(tmp_path, truth):
    cfg, true = truth
    rng = np.random.default_rng(5)
    pts, events = synthetic_calibration(true, rng, pairs=[("V", "L")])
    csv_path = tmp_path / "tracks.csv"
    write_tracks_csv(csv_path, pts)
    write_events(events_path_for(csv_path), events)
    back = read_tracks_csv(csv_path)
    assert len(back) == len(pts)
    assert back[10].piece == pts[10].piece
    assert back[10].x_m == pytest.approx(pts[10].x_m, abs=1e-6)
    ev = read_events(tmp_path / "tracks.events.toml")
    assert ev.total_mass_kg == pytest.approx(events.total_mass_kg)
    assert [s.piece for s in ev.strikes] == list(LETTERS)
    assert ev.pairs[0].striker == "V" and ev.pairs[0].gripper_speed_mps == 0.45
    assert ev.strikes[0].arm_effective_mass_kg == math.inf
    est = estimate(back, ev, nominal_params(cfg))
    out = tmp_path / "params.toml"
    out.write_text(params_to_toml(est.params))
    loaded = load_params(out, nominal_params(cfg))
    assert loaded.restitution_piece_gripper == pytest.approx(est.params.restitution_piece_gripper)


@pytest.mark.parametrize("text,message", [
    ("", r"tracks\.csv:1: empty file"),
    ("time,piece,x,y\n", r"tracks\.csv:1: header must be time_s,piece,x_m,y_m"),
    ("time_s,piece,x_m,y_m\n", r"tracks\.csv:1: no samples"),
    ("time_s,piece,x_m,y_m\n0.0,L,0.1,0.2\n0.1,Q,0.1,0.2\n", r"tracks\.csv:3: piece: unknown"),
    ("time_s,piece,x_m,y_m\n0.0,L,0.1\n", r"tracks\.csv:2: expected 4 fields, got 3"),
    ("time_s,piece,x_m,y_m\n\n0.0,L,abc,0.2\n", r"tracks\.csv:3: x_m: not a number: 'abc'"),
    ("time_s,piece,x_m,y_m\nnan,L,0.1,0.2\n", r"tracks\.csv:2: time_s: must be finite"),
])
def test_tracks_csv_errors_name_file_line_and_reason(tmp_path, text, message):
    path = tmp_path / "tracks.csv"
    path.write_text(text)
    with pytest.raises(TrackError, match=message):
        read_tracks_csv(path)


def test_missing_tracks_file(tmp_path):
    with pytest.raises(TrackError, match=r"nope\.csv: cannot read"):
        read_tracks_csv(tmp_path / "nope.csv")


@pytest.mark.parametrize("text,message", [
    ("[[strike]\n", r"ev\.toml: TOML syntax error"),
    ("colour = 1\n", r"ev\.toml:1: colour: unknown key"),
    ('[[strike]]\npiece = "L"\nt_start_s = 0.0\nt_end_s = 1.0\n',
     r"ev\.toml:1: strike\[1\]: missing gripper_speed_mps"),
    ('[[strike]]\npiece = "L"\nt_start_s = 0.0\nt_end_s = 1.0\ngripper_speed_mps = 0.4\n\n'
     '[[strike]]\npiece = "Q"\nt_start_s = 0.0\nt_end_s = 1.0\ngripper_speed_mps = 0.4\n',
     r"ev\.toml:8: strike\[2\]\.piece: unknown piece letter 'Q'"),
    ('[[pair]]\nstriker = "L"\ntarget = "T"\nt_start_s = 2.0\nt_end_s = 1.0\n',
     r"ev\.toml:5: pair\[1\]: t_end_s must be after t_start_s"),
    ('[[pair]]\nstriker = "L"\ntarget = "L"\nt_start_s = 0.0\nt_end_s = 1.0\n',
     r"ev\.toml:3: pair\[1\]: striker and target must differ"),
    ('[[pair]]\nstriker = "L"\ntarget = "T"\nt_start_s = 0.0\nt_end_s = 1.0\n'
     'gripper_speed_mps = -1\n', r"ev\.toml:6: pair\[1\]\.gripper_speed_mps: expected a number"),
    ('[[pair]]\nstriker = "L"\ntarget = "T"\nt_start_s = 0.0\nt_end_s = 1.0\nspin = 2\n',
     r"ev\.toml:6: pair\[1\]\.spin: unknown key"),
    ("total_mass_kg = 'heavy'\n", r"ev\.toml:1: total_mass_kg: expected a number"),
])
def test_events_errors_name_file_line_and_reason(tmp_path, text, message):
    path = tmp_path / "ev.toml"
    path.write_text(text)
    with pytest.raises(TrackError, match=message):
        read_events(path)
