"""How far does a grasp move the piece it picks? A diagnostic.

A pick is safe when the piece is isolated at the moment the fingers close (DESIGN §6), but the
tree decides it from the last look, before the gripper comes down. Vision's isolation margin
(`VisionParams.isolation_margin_m`) covers the perception error at the clearance; this
measures what the grasp adds. Each run (the simulated cell, `soma_bt.run`) goes through a cell
that keeps the simulator's true state when a pick is commanded (read here, as evaluation code
may, never by the tree); the summary's `picks[i].table` is the state when the fingers close.
Printed per pick: how far the picked piece's centre of mass moved across the table in
between, and its distance to the nearest other piece before and after; then the medians, the
largest move and the picks whose nearest distance fell by more than `--report-mm`.

    .venv/bin/python benchmarks/grasp_shift.py [--tree hybrid] [--formations seven-a,...]
        [--seed 0] [--gap 0]
"""

from __future__ import annotations

import argparse
import io
import tempfile
from pathlib import Path

import numpy as np

from soma_bt.bench.judge import check_pick
from soma_bt.cell.sim.cell import SimCell
from soma_bt.run import Inputs, RunOptions, run

SHIPPED = ("three-a,three-b,three-c,four-a,four-b,four-c,"
           "seven-a,seven-b,seven-c,seven-d,seven-e")


class _CommandedState(SimCell):
    """The simulated cell, keeping the true state of the table each time a pick starts."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.at_command: list[tuple[str, list[dict]]] = []

    def pick(self, piece: str, *args, **kwargs):
        self.at_command.append((piece, self.true_blocks()))
        return super().pick(piece, *args, **kwargs)


def _centre(blocks: list[dict], letter: str) -> np.ndarray:
    return next(np.asarray(b["cubes"], float).mean(axis=0) for b in blocks
                if b["piece"] == letter)


def _nearest_m(blocks: list[dict], letter: str, size_m: float) -> float:
    """Distance from `letter` to the nearest other piece in `blocks` (inf when alone), as the
    bench's judge measures a pick (`check_pick`)."""
    d = check_pick({"piece": letter, "table": {"blocks": blocks}}, size_m, 0.0).distance_m
    return float("inf") if d is None else d


def shifts(tree: str, formation: str, seed: int, gap: float) -> list[dict]:
    """One run: per completed pick, the piece's move (m) from the command to the fingers'
    closing and its nearest distance (m) at both."""
    cells: list[_CommandedState] = []

    def factory(inputs: Inputs) -> SimCell:
        cells.append(_CommandedState(inputs.cfg, inputs.formation, seed=seed,
                                     faults=inputs.faults))
        return cells[-1]

    with tempfile.TemporaryDirectory() as tmp:
        result = run(RunOptions(tree=tree, formation=formation, seed=seed, gap=gap,
                                record=False, progress=False,
                                summary=Path(tmp) / "summary.json"),
                     out=io.StringIO(), cell_factory=factory)
    summary = result.summary
    size = float(summary["cube_size"])
    commanded = list(cells[0].at_command)
    out = []
    for p in summary["picks"]:
        # the latest command of this piece before its close (a failed grasp is tried again)
        k = max(i for i, (letter, _) in enumerate(commanded) if letter == p["piece"])
        before = commanded[k][1]
        commanded = commanded[k + 1:]
        after = p["table"]["blocks"]
        out.append({"run": f"{tree} {formation} seed {seed} gap {gap:g}", "piece": p["piece"],
                    "move_m": float(np.linalg.norm((_centre(after, p["piece"])
                                                    - _centre(before, p["piece"]))[:2])),
                    "nearest_before_m": _nearest_m(before, p["piece"], size),
                    "nearest_after_m": _nearest_m(after, p["piece"], size)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tree", default="hybrid")
    ap.add_argument("--formations", default=SHIPPED)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gap", type=float, default=0.0)
    ap.add_argument("--report-mm", type=float, default=0.5,
                    help="list the picks whose nearest distance fell by more than this")
    args = ap.parse_args()
    rows = []
    for name in args.formations.split(","):
        for r in shifts(args.tree, name, args.seed, args.gap):
            rows.append(r)
            print(f"{r['run']}: {r['piece']} moved {r['move_m'] * 1e3:5.2f} mm, nearest "
                  f"{r['nearest_before_m'] * 1e3:6.2f} -> {r['nearest_after_m'] * 1e3:6.2f} mm",
                  flush=True)
    if not rows:
        print("no picks")
        return
    moves = np.array([r["move_m"] for r in rows]) * 1e3
    near = [r for r in rows if np.isfinite(r["nearest_before_m"])]
    falls = np.array([r["nearest_before_m"] - r["nearest_after_m"] for r in near]) * 1e3
    print(f"\n{len(rows)} picks: move median {np.median(moves):.2f} mm, max {moves.max():.2f} "
          f"mm; nearest distance fell by median {np.median(falls):.2f} mm, at most "
          f"{falls.max():.2f} mm ({len(near)} picks with a neighbour)")
    for r, f in zip(near, falls, strict=True):
        if f > args.report_mm:
            print(f"  {r['run']}: {r['piece']} {f:.2f} mm closer to its nearest "
                  f"({r['nearest_after_m'] * 1e3:.2f} mm at the close)")


if __name__ == "__main__":
    main()
