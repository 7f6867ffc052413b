"""How good can one strike be? Every strike line and speed, rolled out in the virtual world.

For each formation the simulated cell is built, the arm moves to the scan pose (as the trees'
first `Capture` does), one frame is rendered and perceived, and the virtual world is built from
that scene as the scatter planner builds it (nominal parameters, lattice-refined poses). Then
every strike the fingers can deliver (`strike_candidates` along `--directions` directions and
the sideways `--offsets` of each piece's line) is rolled out at every speed of `--speeds` the
arm and the envelope accept. Prints per formation the number of pieces the strikes isolate (a
histogram, and "lost" for strikes that lose a piece), the best one, the share that singulate
every piece, how many pieces the strikes that lose one would leave apart were the workspace
unbounded (the lost pieces counted as apart), and what the planner itself chose with its
budget.

This is the measurement behind the README's "why" of the missed one-strike targets: on seven
packed pieces the best of ~6,000 strikes isolates 5 of 7 (0.03-0.2 % of them), and a typical
best of ~200 isolates 3; at `bdce3c0` one of 10,426 strikes on three formations singulated all
7 in the virtual world, and not in the cell; on 3-4 pieces 1-8 % singulate, in bands a few
0.04 m/s wide (docs/experiments.md).

`--band` then takes, of every strike line, the longest run of consecutive grid speeds that
singulate in the virtual world, and strikes the centre of the longest run of all in the
simulated cell itself (at reality gap 0, nominal parameters): does a strike with margin in
speed on both sides singulate the cell?

    .venv/bin/python benchmarks/strike_grid.py [--formations seven-a,random-7-s1,...]
        [--directions 16] [--offsets=-0.5,0,0.5] [--speeds 0.3:1.5:0.15] [--no-plan] [--band]
        [--cell FILE]

A formation is a shipped name, a file, or `random-N-sK` (the bench's seeded random
formation: flat for even K). `--cell` takes a cell file (`soma-bt cell init -o FILE`): its
`[physics]` values are then both the virtual world's and the cell's (reality gap 0), so the
grid says how far the one-strike figures depend on the nominal physics.
"""

from __future__ import annotations

import argparse
import collections
import re
import sys
import time

import numpy as np

from soma_bt.cell.base import MotionStatus
from soma_bt.cell.config import CellConfig, CellConfigError, load_cell_config
from soma_bt.cell.sim.cell import SimCell
from soma_bt.physics.params import nominal_params
from soma_bt.planning.scatter import (
    ScatterOptions,
    max_safe_speed,
    plan_scatter,
    planning_pieces,
    strike_candidates,
)
from soma_bt.planning.virtual_world import VirtualWorld
from soma_bt.planning.workers import RolloutJob, RolloutWorkers
from soma_bt.soma.distance import isolated
from soma_bt.soma.formation import Formation, load_formation
from soma_bt.soma.generate import random_formation
from soma_bt.vision.scene import perceive

RANDOM = re.compile(r"random-(\d+)-s(\d+)(-flat)?$")


def formation_of(name: str) -> Formation:
    """A shipped formation or file, or the bench's seeded random one (`random-N-sK`)."""
    m = RANDOM.match(name)
    if m:
        seed = int(m.group(2))
        return random_formation(int(m.group(1)), seed, flat=seed % 2 == 0)
    return load_formation(name)


def speeds_of(text: str) -> list[float]:
    """'lo:hi:step' (inclusive) or a comma list, in m/s."""
    if ":" in text:
        lo, hi, step = (float(x) for x in text.split(":"))
        return [round(v, 4) for v in np.arange(lo, hi + step / 2, step)]
    return [float(x) for x in text.split(",")]


def grid(name: str, cfg: CellConfig, pool: RolloutWorkers, args: argparse.Namespace) -> str:
    """One formation's line of the report."""
    cell = SimCell(cfg, formation_of(name), seed=0)
    try:
        cell.move_to_scan().run()          # as the tree's Capture: the look it plans on
        scene = perceive(cell.capture(), cfg)
        tcp = cell.tcp_position()
    finally:
        cell.close()
    params = nominal_params(cfg)
    planned = ""
    if not args.no_plan:
        t0 = time.perf_counter()
        plan = plan_scatter(scene, cfg, params, tcp, workers=pool)
        planned = ("planner: no strike" if plan is None else
                   f"planner: {len(plan.predicted_isolated)} isolated in {plan.rollouts} "
                   f"rollouts, {time.perf_counter() - t0:.1f} s")
    opts = ScatterOptions()
    pieces = planning_pieces(scene, opts)
    vw = VirtualWorld.from_pieces(pieces, cfg, params, tcp)
    try:
        cands = strike_candidates(list(vw.spec.pieces), cfg, vw, args.directions,
                                  opts.tip_height_m, args.offsets)
        jobs, lines = [], []
        for i, c in enumerate(cands):
            cap = max_safe_speed(c, cfg, vw)
            for v in args.speeds:
                if v <= cap:
                    jobs.append(RolloutJob(vw.spec, c.strike(v)))
                    lines.append(i)
    finally:
        vw.close()
    t0 = time.perf_counter()
    every = pool.run(jobs)
    results = [r for r in every if r.ok]
    wall = time.perf_counter() - t0
    hist: collections.Counter = collections.Counter()
    for r in results:
        hist["lost" if r.lost else len(r.isolated)] += 1
    kept = [r for r in results if not r.lost]
    best = max(kept, key=lambda r: len(r.isolated), default=None)
    n = len(pieces)
    done = sum(1 for r in kept if len(r.isolated) == n)
    shown = ", ".join(f"{k}: {v}" for k, v in sorted(hist.items(), key=lambda kv: str(kv[0])))
    best_text = ("none" if best is None else
                 f"{len(best.isolated)} ({best.strike.piece} at {best.strike.speed_mps:.2f} m/s)")
    # Were the workspace unbounded: a strike that loses a piece has thrown it clear, so count
    # its lost pieces as apart with the isolated ones (does the workspace bound the figures?)
    losing = [r for r in results if r.lost]
    apart = max((len(r.isolated) + len(r.lost) for r in losing), default=0)
    all_apart = sum(1 for r in losing if len(r.isolated) + len(r.lost) == n)
    parts = [f"{name} ({n} pieces): {len(cands)} strike lines, {len(results)} rollouts in "
             f"{wall:.0f} s", f"isolated {{{shown}}}", f"best {best_text}",
             f"singulating {done} ({100.0 * done / max(len(results), 1):.2f} %)",
             f"of the strikes that lose a piece, lost ones counted as apart: best {apart}, "
             f"all {n} apart {all_apart}"]
    parts += [planned] if planned else []
    parts += [band(name, cfg, lines, every, n)] if args.band else []
    return "; ".join(parts)


def band(name: str, cfg: CellConfig, lines: list[int], results: list, n: int) -> str:
    """Strike the centre of the longest run of consecutive grid speeds (on one line) that
    singulate in the virtual world, in the simulated cell, and say whether it singulated."""
    runs: dict[int, list[list]] = collections.defaultdict(lambda: [[]])
    for i, r in zip(lines, results, strict=True):     # each line's speeds come in order
        if r.ok and not r.lost and len(r.isolated) == n:
            runs[i][-1].append(r.strike)
        elif runs[i][-1]:
            runs[i].append([])
    longest = max((run for line_runs in runs.values() for run in line_runs), key=len,
                  default=[])
    if not longest:
        return "band: no strike singulates in the virtual world"
    strike = longest[len(longest) // 2]
    cell = SimCell(cfg, formation_of(name), seed=0)
    try:
        cell.move_to_scan().run()          # the strike starts where the tree's would
        status = cell.strike(np.asarray(strike.contact_point_m), np.asarray(strike.direction),
                             strike.speed_mps).run()
        cell.world.settle(3.0)
        apart = isolated(cell.world.geometries(), cfg.task.clearance_m)
        lost = cell.lost()
    finally:
        cell.close()
    ok = status is MotionStatus.SUCCEEDED and len(apart) == n and not lost
    return (f"band: {len(longest)} speeds {longest[0].speed_mps:.2f}-"
            f"{longest[-1].speed_mps:.2f} m/s on {strike.piece}, centre "
            f"{strike.speed_mps:.2f} m/s in the cell: "
            + ("singulated" if ok else f"{len(apart)} isolated, lost {lost or 'none'}"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--formations", default="seven-a,seven-b,random-7-s1,random-7-s3,"
                                            "random-4-s9,random-4-s0-flat,random-3-s3")
    ap.add_argument("--directions", type=int, default=16)
    ap.add_argument("--offsets", type=lambda s: tuple(float(x) for x in s.split(",")),
                    default=(0.0,), help="sideways offsets of the strike lines (cube sizes); "
                    "write --offsets=-0.5,0,0.5 when the first is negative")
    ap.add_argument("--speeds", type=speeds_of, default=speeds_of("0.3:1.5:0.15"),
                    help="strike speeds, m/s: lo:hi:step or a comma list")
    ap.add_argument("--no-plan", action="store_true", help="skip the planner's own decision")
    ap.add_argument("--band", action="store_true", help="strike the centre of the widest "
                    "singulating speed band in the simulated cell")
    ap.add_argument("--workers", type=int, default=None, help="rollout workers (default: cores)")
    ap.add_argument("--cell", default=None, help="cell file (default: the built-in simulated "
                    "cell): its [physics] values are the virtual world's and the reality's")
    args = ap.parse_args()
    try:
        cfg = load_cell_config(args.cell)
    except CellConfigError as exc:     # bad input: refused before anything runs, as the CLI
        print(f"strike_grid.py: {exc}", file=sys.stderr)
        raise SystemExit(2) from exc
    with RolloutWorkers(args.workers) as pool:
        for name in args.formations.split(","):
            print(grid(name, cfg, pool, args), flush=True)


if __name__ == "__main__":
    main()
