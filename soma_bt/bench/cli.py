"""`soma-bt bench`: run a benchmark campaign (or resume it) and write its report."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from soma_bt.arguments import EXIT_BAD_INPUT, EXIT_SIGINT, EXIT_SUCCESS
from soma_bt.bench.campaign import (
    DEFAULT_TIMEOUT_S,
    RESULTS_FILE,
    BenchInputError,
    CampaignOutcome,
    Settings,
    check_trees,
    default_jobs,
    load_rows,
    plan_formations,
    plan_jobs,
    resume_conflicts,
    run_campaign,
)
from soma_bt.cell.config import CellConfigError, load_cell_config
from soma_bt.telemetry.summary import blocked_directory

DEFAULT_OUT = Path("logs/bench")
T = TypeVar("T")


def _list_of(kind: Callable[[str], T]) -> Callable[[str], list[T]]:
    def parse(text: str) -> list[T]:
        try:
            items = [kind(x.strip()) for x in text.split(",") if x.strip()]
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{text!r}: {exc}") from None
        if not items:
            raise argparse.ArgumentTypeError("empty list")
        return items
    return parse


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `bench` command."""
    p = subparsers.add_parser(
        "bench", help="benchmark campaign: trees x formations x seeds x reality gaps",
        description="Run every tree x formation x seed x gap on the simulated cell in worker "
                    "processes, resuming what DIR/results.jsonl already holds, then write "
                    "DIR/table.md, table.csv and PNG plots (from every row in DIR).")
    p.add_argument("--trees", type=_list_of(str), default=["hybrid", "pure_push",
                                                           "scatter_once"],
                   help="comma list of shipped trees or tree files "
                        "(default hybrid,pure_push,scatter_once)")
    p.add_argument("--pieces", type=_list_of(int), default=[3, 4, 7],
                   help="piece counts: filter the shipped formations, size the random ones "
                        "(default 3,4,7)")
    p.add_argument("--formations", nargs="+", metavar="NAME|FILE",
                   help="formations to run instead of the shipped ones (not filtered)")
    p.add_argument("--random", type=int, default=0, metavar="N",
                   help="add N seeded random formations per piece count, alternately flat "
                        "and mixed rest poses (default 0)")
    p.add_argument("--seeds", type=int, default=1, metavar="K",
                   help="reality seeds 0..K-1 per formation at each gap above 0, each "
                        "drawing the reality's physical parameters (default 1); gap 0 runs "
                        "seed 0 only: its reality is the nominal one whatever the seed")
    p.add_argument("--gap", type=_list_of(float), default=[0.0, 0.2],
                   help="comma list of reality gaps (default 0,0.2)")
    p.add_argument("--jobs", type=int, default=None, metavar="J",
                   help=f"worker processes (default: all cores, here {default_jobs()})")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, metavar="DIR",
                   help=f"campaign directory; rerun with the same DIR to resume "
                        f"(default {DEFAULT_OUT})")
    p.add_argument("--recordings", action="store_true",
                   help="write a Rerun recording per run (off by default)")
    p.add_argument("--max-ticks", type=int, default=20000, metavar="N",
                   help="tick budget per run (default 20000)")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="S",
                   help=f"wall-clock seconds per run before it is stopped as TIMEOUT "
                        f"(default {DEFAULT_TIMEOUT_S:g})")
    p.add_argument("--no-calibrate", dest="calibrate", action="store_false",
                   help="at reality gap > 0, plan with the nominal parameters (default: first "
                        "estimate them in that reality, as `soma-bt estimate` does, once per "
                        "seed and gap, kept in DIR/params/)")
    p.add_argument("--cell", type=Path, default=None, metavar="FILE",
                   help="cell file of the simulated cell every run and calibration uses "
                        "(default: the built-in one): its geometry, workspace, camera, "
                        "safety envelope and nominal physics")
    p.add_argument("--retry-errors", action="store_true",
                   help="also rerun rows that crashed (ERROR) or timed out (TIMEOUT)")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: rewrite the tables and plots from DIR/results.jsonl")
    p.set_defaults(func=bench_command)


def _problems(args: argparse.Namespace) -> list[str]:
    out = []
    if any(not 1 <= n <= 7 for n in args.pieces):
        out.append(f"--pieces {args.pieces}: each between 1 and 7")
    if any(not (math.isfinite(g) and 0.0 <= g <= 0.9) for g in args.gap):
        out.append(f"--gap {args.gap}: each reality gap in [0, 0.9]")
    if args.random < 0:
        out.append(f"--random {args.random}: must be at least 0")
    if args.seeds < 1:
        out.append(f"--seeds {args.seeds}: must be at least 1")
    if args.jobs is not None and args.jobs < 1:
        out.append(f"--jobs {args.jobs}: must be at least 1")
    if args.max_ticks < 1:
        out.append(f"--max-ticks {args.max_ticks}: must be at least 1")
    if not args.timeout > 0:
        out.append(f"--timeout {args.timeout}: must be positive")
    for flag, values in (("--gap", [f"{g:g}" for g in args.gap]),
                         ("--pieces", [str(n) for n in args.pieces])):
        twice = sorted({v for v in values if values.count(v) > 1})
        if twice:   # else the same runs would be planned twice
            out.append(f"{flag} {','.join(values)}: {', '.join(twice)} given twice")
    if args.cell is not None:
        try:
            load_cell_config(args.cell)
        except CellConfigError as exc:     # each line names the file, the key and the reason
            out += [f"--cell {p}" for p in exc.problems]
    return out + _out_problems(args.out) + check_trees(args.trees)


def _out_problems(out_dir: Path) -> list[str]:
    """Whether DIR can be the campaign directory (an existing one resumes)."""
    blocked = blocked_directory(out_dir)
    if blocked is None:
        return []
    here, why = blocked
    return [f"--out {out_dir}: {here} is a file, not a directory" if why == "file"
            else f"--out {out_dir}: {here} is not writable"]


def bench_command(args: argparse.Namespace) -> int:
    """Run the `bench` command; returns the exit code (0 done, 2 bad input, 130 stopped)."""
    out_dir: Path = args.out
    if args.report_only:
        if out_dir.exists() and not out_dir.is_dir():
            print(f"--out {out_dir}: is a file, not a directory", file=sys.stderr)
            return EXIT_BAD_INPUT
        try:
            rows = list(load_rows(out_dir / RESULTS_FILE).values())
        except BenchInputError as exc:
            print(exc, file=sys.stderr)
            return EXIT_BAD_INPUT
        if not rows:
            print(f"--report-only: no rows in {out_dir / RESULTS_FILE}", file=sys.stderr)
            return EXIT_BAD_INPUT
        _report(out_dir, rows)
        return EXIT_SUCCESS
    problems = _problems(args)
    if problems and args.formations and not args.random:
        # the formations' problems too, at once (with --random, planning writes the random
        # formations into DIR: not before the rest is known good)
        try:
            plan_formations(args.pieces, args.formations, 0, out_dir, args.cell)
        except BenchInputError as exc:     # a bad --cell is already among the problems
            problems += [p for p in str(exc).splitlines() if p not in problems]
    if problems:
        print("\n".join(problems), file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        formations = plan_formations(args.pieces, args.formations, args.random, out_dir,
                                     args.cell)
    except BenchInputError as exc:
        print(exc, file=sys.stderr)
        return EXIT_BAD_INPUT
    jobs = plan_jobs(args.trees, formations, args.seeds, args.gap)
    if not jobs:
        print(f"no runs: no formation with {args.pieces} pieces (add --random N or "
              "--formations)", file=sys.stderr)
        return EXIT_BAD_INPUT
    settings = Settings(out_dir=out_dir, max_ticks=args.max_ticks, timeout_s=args.timeout,
                        recordings=args.recordings, calibrate=args.calibrate,
                        cell=args.cell)   # as given: the rows name it so, as its formations
    try:
        conflicts = resume_conflicts(jobs, settings, load_rows(out_dir / RESULTS_FILE))
    except BenchInputError as exc:
        conflicts = [str(exc)]
    if conflicts:
        print("\n".join(conflicts), file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:      # e.g. under /proc: writable by the checks above, yet no mkdir
        print(f"--out {out_dir}: cannot be made: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    shifted = sum(g > 0 for g in args.gap)
    realities = (f"{args.seeds} seeds x {shifted} gaps" if shifted == len(args.gap) else
                 f"(1 + {args.seeds} seeds x {shifted}) gaps" if shifted else "gap 0")
    print(f"bench: {len(jobs)} runs ({len(args.trees)} trees x {len(formations)} formations x "
          f"{realities}) in {out_dir}", file=sys.stderr)
    if args.seeds > 1 and shifted < len(args.gap):
        print("bench: at gap 0, seed 0 only (the reality is the nominal one whatever the seed)",
              file=sys.stderr)
    outcome = run_campaign(jobs, settings, args.jobs, retry_errors=args.retry_errors)
    rows = list(load_rows(out_dir / RESULTS_FILE).values())
    _print_outcome(outcome)
    if rows:
        _report(out_dir, rows)
    if outcome.interrupted:
        print("interrupted: rerun the same command to resume", file=sys.stderr)
        return EXIT_SIGINT
    return EXIT_SUCCESS


def _print_outcome(outcome: CampaignOutcome) -> None:
    new = outcome.new_rows
    ok = sum(r["success"] for r in new)
    crashed = sum(r["status"] in ("ERROR", "TIMEOUT") for r in new)
    print(f"bench: {outcome.planned} runs planned, {outcome.skipped} already done, "
          f"{len(new)} run now in {outcome.wall_s:.0f} s: {ok} succeeded, {len(new) - ok} "
          f"failed ({crashed} crashed or timed out)")


def _report(out_dir: Path, rows: list[dict]) -> None:
    from soma_bt.bench.report import paired_ratio, write_report  # matplotlib: only to report

    paths = write_report(out_dir, rows)
    for pieces, what in ((7, "7 pieces"), (None, "all piece counts")):
        for gap in sorted({float(r["gap"]) for r in rows}):
            r = paired_ratio(rows, gap, pieces)
            if r.ratio is not None:
                print(f"singulation_s pure_push / hybrid, same formations, {what}, gap {gap:g}: "
                      f"{r.ratio:.2f} ({r.pairs} pairs; {r.pure_push_mean_s:.2f} s / "
                      f"{r.hybrid_mean_s:.2f} s; paper 4.5)")
    print(f"report ({len(rows)} rows): " + ", ".join(str(p) for p in paths))


def main(argv: list[str] | None = None) -> int:
    """`python -m soma_bt.bench ...`: the bench command on its own (same options)."""
    parser = argparse.ArgumentParser(prog="soma-bt")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["bench", *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        return EXIT_SIGINT
