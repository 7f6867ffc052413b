"""Why did a scatter_once run miss? Its strike planned again, beside what the cell left.

For every scatter_once row of a campaign that did not succeed (`results.jsonl`), the simulated
cell is built as the run built it (formation, seed, reality gap), the arm moves to the scan
pose and looks, and the scatter planner plans as the tree's `PlanScatter` does, with the
run's parameters (its reality's estimate, or the nominal ones) and `singulate_first` as
`scatter_once.xml` sets it. Nothing is struck. Prints per miss the groups the plan predicts
("A+L V": A and L together, V apart), the groups the run's strike left in the cell (from the
row, evaluation data) and what the check with the full primitive found
(`ScatterPlan.checked`, with "risky: ..." for a strike that lost a piece in a sample).

A miss whose plan predicts a cluster is the planner's: it found no strike that singulates. One
whose plan predicts every piece apart is the virtual world's: the strike singulated there, with
the full primitive too, and not in the cell. The figures are in docs/experiments.md
("scatter_once plans singulating first"). Run it with the campaign's numpy settings
(`NPY_DISABLE_CPU_FEATURES` as `benchmarks/campaign.sh` exports it) to plan what the runs
planned.

    .venv/bin/python benchmarks/scatter_misses.py [--results docs/results/results.jsonl]
        [--pieces 3,4]
"""

from __future__ import annotations

import argparse
import json

from strike_grid import formation_of
from strike_truth import shown

from soma_bt.bench.campaign import BUILT_IN_CELL, row_cell
from soma_bt.cell.config import CellConfig, load_cell_config
from soma_bt.cell.sim.cell import SimCell
from soma_bt.physics.params import load_params, nominal_params
from soma_bt.planning.plans import ScatterPlan
from soma_bt.planning.scatter import ScatterOptions, plan_scatter
from soma_bt.planning.workers import RolloutWorkers
from soma_bt.vision.scene import perceive


def plan_cell(row: dict) -> CellConfig:
    """The cell a campaign row ran on (`row_cell`), at the row's reality gap."""
    name, _ = row_cell(row)
    cfg = load_cell_config(None if name == BUILT_IN_CELL else name)
    cfg.reality.gap = float(row["gap"])
    return cfg


def plan_again(row: dict, pool: RolloutWorkers) -> ScatterPlan | None:
    """A campaign row's first strike planned again from the same look, nothing struck: the
    cell built as the run built it (its cell, formation, seed, reality gap), the arm at the
    scan pose as after the tree's first `Capture`, and the planner called as `PlanScatter`
    calls it (the row's parameters; `singulate_first` for scatter_once, as its tree sets it).
    None when the planner finds no strike."""
    cfg = plan_cell(row)
    params = nominal_params(cfg)
    if row.get("params", "nominal") != "nominal":
        params = load_params(row["params"], params)
    cell = SimCell(cfg, formation_of(row["formation"]), seed=int(row["seed"]))
    try:
        cell.move_to_scan().run()          # as the tree's Capture: the look it plans on
        scene = perceive(cell.capture(), cfg)
        return plan_scatter(scene, cfg, params, cell.tcp_position(), workers=pool,
                            options=ScatterOptions(
                                singulate_first=row["tree"] == "scatter_once"))
    finally:
        cell.close()


def replan(row: dict, pool: RolloutWorkers) -> str:
    """One miss's line of the report."""
    plan = plan_again(row, pool)
    head = f"{row['formation']} seed {row['seed']} gap {row['gap']}:"
    if plan is None:
        return f"{head} no strike planned | cell {shown(row['groups_after_scatter'])}"
    return (f"{head} predicted {shown(plan.predicted_groups)} | cell "
            f"{shown(row['groups_after_scatter'])} ({'; '.join(row['reasons'])})"
            + (f" | {plan.checked}" if plan.checked else ""))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", default="docs/results/results.jsonl")
    ap.add_argument("--pieces", default="3,4", help="comma list of piece counts")
    ap.add_argument("--workers", type=int, default=None, help="rollout workers (default: cores)")
    args = ap.parse_args()
    pieces = {int(n) for n in args.pieces.split(",")}
    with open(args.results, encoding="utf-8") as f:
        rows = [json.loads(line) for line in f if line.strip()]
    misses = [r for r in rows if r["tree"] == "scatter_once" and r["pieces"] in pieces
              and not r["success"]]
    with RolloutWorkers(args.workers) as pool:
        for row in misses:
            print(replan(row, pool), flush=True)


if __name__ == "__main__":
    main()
