"""What a campaign's strikes were planned to do, against what they did. A diagnostic.

For each row of a campaign (`soma-bt bench`'s results.jsonl) whose run struck, its first
strike is planned again from the same look (`scatter_misses.plan_again`: the cell built as
the run built it, the planner called as `PlanScatter` calls it; nothing is struck), and set
beside what the run's strike did in the cell (the row's losses and pushes, evaluation data).
Runs plan again what they planned where numpy takes the campaign's SIMD paths, so run this
with `NPY_DISABLE_CPU_FEATURES` as `benchmarks/campaign.sh` exports it.

Printed per row: whether the strike was flagged risky (a piece lost in an uncertainty sample:
`ScatterPlan.checked`), the smallest distance of a predicted rest to the workspace's edge, and
what the cell did; then per gap: strikes, flagged, lost in the cell, the losses the flagged
strikes' sample fractions add up to, and pushes per run with and without the flag. Its figures
are in docs/experiments.md, "Risky strikes and the uncertainty samples, measured".

    .venv/bin/python benchmarks/strike_flags.py [--results docs/results] [--tree hybrid]
        [--pieces 7] [--limit N]
"""

from __future__ import annotations

import argparse
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scatter_misses import plan_again, plan_cell

from soma_bt.planning.plans import ScatterPlan
from soma_bt.planning.workers import RolloutWorkers

RISKY = re.compile(r"lost a piece in (\d+) of (\d+) samples")


@dataclass
class Flagged:
    """One row's strike: as planned, and what the cell did."""

    key: str
    gap: float
    risky_share: float | None      # losses / samples of a flagged strike, None if not flagged
    edge_m: float                  # smallest predicted rest distance to the workspace's edge
    lost: list[str]
    pushes: int


def edge_m(plan: ScatterPlan, lo: np.ndarray, hi: np.ndarray) -> float:
    """Smallest distance of a predicted piece's centre of mass to the workspace's edge."""
    com = [np.asarray(b["cubes"], float).mean(axis=0)[:2] for b in plan.predicted_blocks]
    return float(min(min((c - lo).min(), (hi - c).min()) for c in com)) if com else np.inf


def flagged(row: dict, plan: ScatterPlan) -> Flagged:
    """The row's strike as `plan` planned it, beside the row's outcome."""
    ws = plan_cell(row).workspace
    m = RISKY.search(plan.checked)
    return Flagged(row["key"], float(row["gap"]),
                   int(m.group(1)) / int(m.group(2)) if m else None,
                   edge_m(plan, np.asarray(ws.min_m, float), np.asarray(ws.max_m, float)),
                   list(row["lost"]), int(row["counts"]["pushes"]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--results", type=Path, default=Path("docs/results"),
                    help="a campaign directory (its results.jsonl)")
    ap.add_argument("--tree", default="hybrid")
    ap.add_argument("--pieces", type=int, default=7)
    ap.add_argument("--limit", type=int, default=0, help="at most this many rows (0: all)")
    ap.add_argument("--workers", type=int, default=None, help="rollout workers (default: cores)")
    args = ap.parse_args()
    rows = [json.loads(line) for line in (args.results / "results.jsonl").open()]
    rows = [r for r in rows if r["tree"] == args.tree and r["pieces"] == args.pieces
            and r["counts"]["scatters"] > 0]
    out: list[Flagged] = []
    with RolloutWorkers(args.workers) as pool:
        for row in rows[:args.limit or None]:
            plan = plan_again(row, pool)
            if plan is None:
                print(f"{row['key']}: no strike when planned again")
                continue
            f = flagged(row, plan)
            out.append(f)
            flag = ("safe" if f.risky_share is None
                    else f"risky ({f.risky_share:.2f} of its samples lost a piece)")
            print(f"{f.key}: {flag}, nearest predicted rest {f.edge_m * 100:.1f} cm inside the "
                  f"edge; the cell lost {', '.join(f.lost) or 'nothing'}, {f.pushes} pushes",
                  flush=True)
    for gap in sorted({f.gap for f in out}):
        at = [f for f in out if f.gap == gap]
        risky = [f for f in at if f.risky_share is not None]
        safe = [f for f in at if f.risky_share is None]

        def pushes(fs: list[Flagged]) -> str:
            return f"{np.mean([f.pushes for f in fs]):.2f}" if fs else "-"

        print(f"\ngap {gap:g}: {len(at)} strikes, {len(risky)} flagged risky; the cell lost a "
              f"piece after {sum(bool(f.lost) for f in risky)} flagged and "
              f"{sum(bool(f.lost) for f in safe)} other strikes; the flagged strikes' sample "
              f"fractions add up to {sum(f.risky_share for f in risky):.1f} losses; pushes per "
              f"run {pushes(risky)} flagged, {pushes(safe)} not")
    ranked = sorted(out, key=lambda f: f.edge_m)
    lost = [i + 1 for i, f in enumerate(ranked) if f.lost]
    print(f"\n{sum(f.edge_m < 0.035 for f in out)} of {len(out)} strikes rest a piece within "
          f"3.5 cm of the edge in the virtual world; the strikes that lost a piece rank "
          f"{lost or 'none'} by that distance (1: closest)")


if __name__ == "__main__":
    main()
