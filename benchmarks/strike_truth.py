"""Is a one-strike miss perception or physics? The planned strike, replayed from the truth.

For each formation the simulated cell is built at reality gap 0, the arm moves to the scan
pose (as the trees' first `Capture` does), one frame is perceived and
the scatter planner plans as the tree does (nominal parameters). The planned strike is then
rolled out in two virtual worlds, in the planning mode ("line") and with the cell's full
primitive ("full"): the one the planner built (lattice-refined perceived poses) and one built
from the cell's *true* poses and cube pitch. Then in `--jitter` worlds whose true poses are
moved by `--sigmas` (per axis, in the table plane), and finally in the cell itself. A
diagnostic: the true poses are read here, as evaluation code may, never by a planner.

Prints per formation the groups each world predicts ("A+L V": A and L together, V apart), how
many jittered worlds singulate, and what the cell left. Its figures on random-3-s2-flat and
random-3-s3 are in docs/experiments.md ("Why a one-strike miss on 3 pieces misses").

    .venv/bin/python benchmarks/strike_truth.py [--formations random-3-s2-flat,random-3-s3]
        [--jitter 16] [--sigmas 0.00001,0.00005,0.0002]
"""

from __future__ import annotations

import argparse

import numpy as np
from strike_grid import formation_of

from soma_bt.cell.config import CellConfig
from soma_bt.cell.sim.cell import SimCell
from soma_bt.physics.params import nominal_params
from soma_bt.planning.scatter import ScatterOptions, plan_scatter, planning_pieces
from soma_bt.planning.virtual_world import PerceivedPiece, Strike, VirtualWorld
from soma_bt.planning.workers import RolloutJob, RolloutWorkers
from soma_bt.soma.distance import clusters
from soma_bt.vision.scene import perceive


def shown(groups: list[list[str]]) -> str:
    """Groups as text: 'A+L V'."""
    return " ".join("+".join(g) for g in groups)


def replay(name: str, cfg: CellConfig, pool: RolloutWorkers, jitter: int,
           sigmas: list[float]) -> str:
    """One formation's line of the report."""
    params = nominal_params(cfg)
    cell = SimCell(cfg, formation_of(name), seed=0)
    try:
        cell.move_to_scan().run()          # as the tree's Capture: the look it plans on
        scene = perceive(cell.capture(), cfg)
        tcp = cell.tcp_position()
        plan = plan_scatter(scene, cfg, params, tcp, workers=pool)
        if plan is None:
            return f"{name}: no strike planned"
        strike = Strike(plan.piece, plan.contact_point_m, plan.direction, plan.speed_mps)
        truth = [PerceivedPiece(k, *cell.world.piece_pose(k), cfg.task.cube_size_m,
                                pitch_m=body.pitch_m) for k, body in cell.world.pieces.items()]
        parts = [f"{name}: strike {strike.piece} at {strike.speed_mps:.2f} m/s"]
        for label, pieces in (("vision", planning_pieces(scene, ScatterOptions())),
                              ("truth", truth)):
            vw = VirtualWorld.from_pieces(pieces, cfg, params, tcp)
            try:
                modes = [f"{m} {shown(vw.rollout(strike, mode=m).groups)}"
                         for m in ("line", "full")]
            finally:
                vw.close()
            parts.append(f"{label}: " + ", ".join(modes))
        rng = np.random.default_rng(0)
        for sigma in sigmas:
            specs = []
            for _ in range(jitter):
                moved = [pc.translated(rng.normal(0.0, sigma, 2)) for pc in truth]
                vw = VirtualWorld.from_pieces(moved, cfg, params, tcp)
                specs.append(vw.spec)
                vw.close()
            results = pool.run([RolloutJob(s, strike) for s in specs])
            apart = sum(1 for r in results if r.ok and not r.lost
                        and len(r.isolated) == len(truth))
            parts.append(f"truth moved {sigma * 1000:.2f} mm: {apart}/{jitter} apart")
        cell.strike(np.asarray(strike.contact_point_m), np.asarray(strike.direction),
                    strike.speed_mps).run()
        cell.world.settle(3.0)
        parts.append(f"cell {shown(clusters(cell.world.geometries(), cfg.task.clearance_m))}")
    finally:
        cell.close()
    return "; ".join(parts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--formations", default="random-3-s2-flat,random-3-s3")
    ap.add_argument("--jitter", type=int, default=16, help="jittered worlds per sigma")
    ap.add_argument("--sigmas", default="0.00001,0.00005,0.0002",
                    help="comma list of pose jitters (m, per axis)")
    ap.add_argument("--workers", type=int, default=None, help="rollout workers (default: cores)")
    args = ap.parse_args()
    cfg = CellConfig()
    sigmas = [float(x) for x in args.sigmas.split(",")]
    with RolloutWorkers(args.workers) as pool:
        for name in args.formations.split(","):
            print(replay(name.strip(), cfg, pool, args.jitter, sigmas), flush=True)


if __name__ == "__main__":
    main()
