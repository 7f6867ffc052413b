"""Do push rollouts predict the cell better with the modelled cube joint? A diagnostic.

The cell's pieces have a 0.5 mm joint between their cubes (pitch 25.5 mm, as the formations'
`gap`); vision reports solid 25 mm cubes, and the push planner's virtual world is built from
them as they are, while the scatter planner's adds the joint (`ScatterOptions.cube_joint_m`).
For each formation (reality gap 0) and up to `--rounds` looks, the push the planner chooses is
rolled out in two virtual worlds built from the same perceived pieces, one at the perceived
pitch and one with the joint added (centres of mass kept), then executed in the cell. Printed:
per push, each world's error in the pieces' centres of mass against the cell's true rest poses
(read here, as evaluation code may, never by a planner), and the mean over all pushes. Its
figures are in docs/experiments.md ("The fallback judged from the settled world").

    .venv/bin/python benchmarks/push_pitch.py [--formations four-a,seven-a,...] [--rounds 3]
"""

from __future__ import annotations

import argparse

import numpy as np
from strike_grid import formation_of

from soma_bt.cell.config import CellConfig
from soma_bt.cell.sim.cell import SimCell
from soma_bt.physics.params import nominal_params
from soma_bt.planning.push import PushDecision, plan_push
from soma_bt.planning.scatter import ScatterOptions
from soma_bt.planning.virtual_world import Push, VirtualWorld, perceived_pieces
from soma_bt.vision.scene import perceive

JOINTS_M = (0.0, ScatterOptions().cube_joint_m)


def errors_mm(name: str, cfg: CellConfig, rounds: int) -> list[tuple[str, list[float]]]:
    """Per push of one formation: a label and each world's mean centre-of-mass error (mm)."""
    params = nominal_params(cfg)
    cell = SimCell(cfg, formation_of(name), seed=0, true_params=params)
    out = []
    try:
        for k in range(rounds):
            cell.move_to_scan().run()
            scene = perceive(cell.capture(), cfg)
            if not scene.clusters:
                break
            tcp = cell.tcp_position()
            decision = PushDecision()
            plan = plan_push(scene, cfg, tcp, decision=decision, params=params)
            if plan is None:
                break
            push = Push(plan.pushed, plan.start_m, plan.end_m, plan.speed_mps, plan.tip_height_m)
            rolled = []
            for joint in JOINTS_M:
                pieces = [pc.with_pitch(pc.cube_size_m + joint) if joint else pc
                          for pc in perceived_pieces(scene)]
                vw = VirtualWorld.from_pieces(pieces, cfg, params, tcp)
                try:
                    rolled.append(vw.rollout_push(push))
                finally:
                    vw.close()
            cell.push(plan.start_m, plan.end_m, plan.speed_mps, plan.tip_height_m).run()
            cell.world.settle(1.0)
            truth = {g.letter: g.centres_m.mean(axis=0)[:2] for g in cell.world.geometries()}
            errs = [float(np.mean([np.linalg.norm(pc.centroid_m[:2] - truth[pc.letter])
                                   for pc in r.pieces])) * 1e3 if r.ok else float("nan")
                    for r in rolled]
            out.append((f"{name} look {k}: {decision.kind} push of {plan.pushed}", errs))
    finally:
        cell.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--formations", default="four-a,seven-a,seven-b,seven-c,seven-d")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    cfg = CellConfig()
    every: list[list[float]] = []
    for name in args.formations.split(","):
        for label, errs in errors_mm(name, cfg, args.rounds):
            every.append(errs)
            print(f"{label}: " + ", ".join(f"joint {j * 1e3:.1f} mm {e:.2f} mm"
                                           for j, e in zip(JOINTS_M, errs, strict=True)),
                  flush=True)
    means = np.nanmean(np.array(every), axis=0)
    print(f"{len(every)} pushes, mean error: " + ", ".join(
        f"joint {j * 1e3:.1f} mm {m:.2f} mm" for j, m in zip(JOINTS_M, means, strict=True)))


if __name__ == "__main__":
    main()
