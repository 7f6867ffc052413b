"""The `estimate` command: physical parameters from calibration experiments (paper §4).

Two sources: tracks recorded elsewhere (`--tracks CSV` with its events sidecar), or the
simulated cell, whose reality (seed, reality gap) runs the calibration experiments, films them
and tracks the pieces; then the estimates are printed beside the reality's true values.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from soma_bt import arguments
from soma_bt.arguments import EXIT_BAD_INPUT, EXIT_SUCCESS
from soma_bt.cell.config import CellConfigError, load_cell_config
from soma_bt.physics.estimation import (
    Estimate,
    EstimationError,
    TrackError,
    compare_params,
    estimate,
    events_path_for,
    read_events,
    read_tracks_csv,
    write_events,
    write_tracks_csv,
)
from soma_bt.physics.params import PhysicalParams, nominal_params, params_to_toml
from soma_bt.soma.pieces import LETTERS

if TYPE_CHECKING:  # the calibration pulls in the simulator: loaded only when it runs
    from soma_bt.physics.calibration import CalibrationPlan

REFERENCE = "T"  # every pair experiment of the simulated calibration involves this piece


def register(subparsers: Any) -> None:
    """Add the `estimate` command to an argparse subparsers object."""
    parser = subparsers.add_parser(
        "estimate", help="estimate friction, restitution and masses from calibration strikes",
        description="Estimate the pieces' physical parameters (paper §4) from tracked "
                    "calibration experiments: from --tracks/--events files, or by running the "
                    "experiments in the simulated cell (default) and comparing with its "
                    "true values.")
    parser.add_argument("--cell", metavar="FILE", help="cell file (default: built-in defaults)")
    parser.add_argument("--seed", type=arguments.seed, default=0, metavar="S",
                        help="sim: seed of the reality's true parameters (default 0)")
    parser.add_argument("--gap", type=float, metavar="G",
                        help="sim: reality gap, overrides the cell file's reality.gap")
    parser.add_argument("--pieces", default="".join(LETTERS), metavar="LETTERS",
                        help=f"sim: pieces to calibrate, e.g. TLA (default all; {REFERENCE}, "
                             "the reference of the pair collisions, is always included)")
    parser.add_argument("--tracks", metavar="CSV", help="tracks file (time_s,piece,x_m,y_m)")
    parser.add_argument("--events", metavar="FILE",
                        help="events sidecar of --tracks (default: <tracks>.events.toml)")
    parser.add_argument("--save-tracks", metavar="CSV",
                        help="sim: also write the recorded tracks (and their events sidecar)")
    parser.add_argument("--replay", action=argparse.BooleanOptionalAction, default=None,
                        help="replay the experiments in the virtual world with the estimate as "
                             "its truth and remove the estimator's bias that shows (about as "
                             "long as the calibration; default: on for the simulated "
                             "calibration, off for --tracks, whose experiments must then have "
                             "been set out as the simulated calibration sets them out)")
    parser.add_argument("--out", required=True, metavar="FILE", help="parameter file to write")
    parser.set_defaults(func=run_estimate)


def _fail(message: str) -> int:
    print(f"estimate: {message}")
    return EXIT_BAD_INPUT


def _plan_for(pieces: str) -> CalibrationPlan:
    """Strikes of the given pieces (plus the reference) and pairs with the reference both ways."""
    from soma_bt.physics.calibration import CalibrationPlan

    letters = tuple(k for k in LETTERS if k in set(pieces) | {REFERENCE})
    pairs = tuple((a, b) for x in letters if x != REFERENCE
                  for a, b in ((REFERENCE, x), (x, REFERENCE)))
    return CalibrationPlan(strike_letters=letters, pairs=pairs)


def _print_estimate(est: Estimate, true: PhysicalParams | None,
                    letters: tuple[str, ...]) -> None:
    """The estimated values (with standard errors), beside the true ones when known."""
    if true is None:
        print(f"{'parameter':32s} {'estimate':>10s} {'std err':>10s}")
        p = est.params
        rows = [(f"friction_piece_table.{k}", p.friction_piece_table[k]) for k in letters]
        rows += [("restitution_piece_gripper", p.restitution_piece_gripper),
                 ("restitution_piece_piece", p.restitution_piece_piece)]
        rows += [(f"mass_kg.{k}", p.mass_kg[k]) for k in letters]
        for name, value in rows:
            sig = est.sigma.get(name)
            if name.startswith("mass_kg.") and sig is not None:
                sig *= value  # stored relative
            err = "" if sig is None else f"{sig:10.4f}"
            print(f"{name:32s} {value:10.4f} {err:>10s}")
    else:
        print(f"{'parameter':32s} {'estimate':>10s} {'true':>10s} {'error':>8s}")
        for e in compare_params(est.params, true, letters):
            print(f"{e.name:32s} {e.estimated:10.4f} {e.true:10.4f} "
                  f"{100 * e.relative_error:+7.2f}%")
        for k in letters:
            print(f"{'mass_kg.' + k:32s} {est.params.mass_kg[k]:10.5f} {true.mass_kg[k]:10.5f} "
                  f"{100 * (est.params.mass_kg[k] / true.mass_kg[k] - 1):+7.2f}%")
    for note in est.notes:
        print(f"note: {note}")


def run_estimate(args: argparse.Namespace) -> int:
    """Run the command; returns 0, or 2 with one line naming the problem on bad input."""
    try:
        cfg = load_cell_config(args.cell)
    except CellConfigError as exc:
        return _fail(str(exc.problems[0]) if exc.problems else str(exc))
    if args.gap is not None:
        if not (math.isfinite(args.gap) and 0.0 <= args.gap <= 0.9):
            return _fail(f"--gap must be in [0, 0.9], got {args.gap}")
        cfg.reality.gap = float(args.gap)
    out = Path(args.out)
    if not out.parent.is_dir():
        return _fail(f"--out {out}: directory {out.parent} does not exist")
    defaults = nominal_params(cfg)
    true: PhysicalParams | None = None
    if args.tracks is None:
        if args.events is not None:
            return _fail("--events needs --tracks")
        unknown = sorted(set(args.pieces) - set(LETTERS))
        if unknown or not args.pieces:
            return _fail(f"--pieces {args.pieces!r}: unknown piece letter(s) "
                         f"{', '.join(unknown) or '(none given)'}; use letters of "
                         f"{''.join(LETTERS)}")
        from soma_bt.physics.calibration import CalibrationError, run_calibration

        plan = _plan_for(args.pieces)
        try:
            rec = run_calibration(cfg, args.seed, plan)
        except CalibrationError as exc:
            return _fail(str(exc))
        tracks, events, true = rec.tracks, rec.events, rec.true_params
        letters = plan.strike_letters
        print(f"soma-bt estimate: simulated cell, reality seed {args.seed}, gap "
              f"{cfg.reality.gap:g}: {len(events.strikes)} strikes, {len(events.pairs)} pair "
              f"collisions, {rec.frames} frames tracked in {rec.wall_time_s:.1f} s")
        if args.save_tracks:
            try:
                write_tracks_csv(args.save_tracks, tracks)
                write_events(events_path_for(args.save_tracks), events)
            except OSError as exc:
                return _fail(f"--save-tracks {args.save_tracks}: {exc.strerror or exc}")
    else:
        try:
            tracks = read_tracks_csv(args.tracks)
            events = read_events(args.events or events_path_for(args.tracks))
        except TrackError as exc:
            return _fail(str(exc))
        used = {s.piece for s in events.strikes}
        used |= {k for q in events.pairs for k in (q.striker, q.target)}
        letters = tuple(k for k in LETTERS if k in used)
        print(f"soma-bt estimate: {args.tracks}: {len(events.strikes)} strikes, "
              f"{len(events.pairs)} pair collisions, {len(tracks)} samples")
    try:
        est = estimate(tracks, events, defaults)
    except EstimationError as exc:
        return _fail(str(exc))
    if args.replay if args.replay is not None else args.tracks is None:
        from soma_bt.physics.calibration import (
            CalibrationError,
            plan_for_events,
            replay_corrected,
        )

        try:
            replay = replay_corrected(cfg, est, plan_for_events(events), defaults)
        except (CalibrationError, EstimationError) as exc:
            return _fail(f"replay: {exc}")
        est = replay.estimate
        print(f"replayed the experiments in the virtual world in {replay.wall_time_s:.1f} s: "
              f"{len(replay.corrections)} parameter(s) corrected for the estimator's bias")
    _print_estimate(est, true, letters)
    source = (f"simulated calibration, seed {args.seed}, gap {cfg.reality.gap:g}"
              if true is not None else f"tracks {args.tracks}")
    try:
        out.write_text(params_to_toml(est.params, comment=f"soma-bt estimate: {source}"),
                       encoding="utf-8")
    except OSError as exc:
        return _fail(f"--out {out}: {exc.strerror or exc}")
    print(f"wrote {out}")
    return EXIT_SUCCESS
