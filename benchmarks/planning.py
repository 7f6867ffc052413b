"""Scatter planning: decision time, rollout throughput, prediction error, real outcome.

For every (formation, yaw, reality gap, seed) the simulated cell is built, the arm moves to the
scan pose (as the trees' first `Capture` does), one frame is rendered and perceived, the
scatter planner plans from that scene with the *nominal* parameters as its estimate (at reality
gap 0.2 the true values differ by up to 20 %), the strike is executed in the cell and the true
outcome is judged from the simulator's state.

Prints per piece count and reality gap: median (and max) wall time per scatter decision with
the number of rollouts, rollouts per second of the pool, the mean absolute error between
predicted and real minimum gap (gaps capped at 0.1 m), the mean per-piece position error of
the predicted rest poses, and the share of strikes that singulated every piece / lost a piece.
Also a rollout-throughput measurement: the same rollouts serially in-process and in the pool.
Aim: <= 2 s per decision for 7 pieces on 2 cores; the 36-rollout budget of
`planning.scatter.effective_options` takes 1.8 s median (max 2.2 s) on the AMD EPYC (README,
Benchmarks).

    .venv/bin/python benchmarks/planning.py [--formations seven-a,seven-b,...] [--yaws 0,45]
        [--gaps 0,0.2] [--seeds 0] [--workers N]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import time

import numpy as np

from soma_bt.cell.config import CellConfig
from soma_bt.cell.sim.cell import SimCell
from soma_bt.physics.params import nominal_params
from soma_bt.planning.scatter import ScatterOptions, plan_scatter, strike_candidates
from soma_bt.planning.virtual_world import VirtualWorld, perceived_pieces
from soma_bt.planning.workers import RolloutJob, RolloutWorkers
from soma_bt.soma.distance import isolated, pairwise_distances
from soma_bt.soma.formation import load_formation
from soma_bt.vision.scene import perceive

GAP_CAP_M = 0.1


def _centres(blocks: list[dict]) -> dict[str, np.ndarray]:
    return {b["piece"]: np.mean(np.asarray(b["cubes"], float), axis=0)[:2] for b in blocks}


def one_case(cfg: CellConfig, name: str, yaw_deg: float, seed: int, pool: RolloutWorkers,
             opts: ScatterOptions) -> dict | None:
    """Perceive, plan, strike, judge one case; None when no plan."""
    formation = dataclasses.replace(load_formation(name), yaw_deg=yaw_deg)
    cell = SimCell(cfg, formation, seed=seed)
    try:
        cell.move_to_scan().run()          # as the tree's Capture: the look it plans on
        scene = perceive(cell.capture(), cfg)
        estimate = nominal_params(cfg)
        t0 = time.perf_counter()
        plan = plan_scatter(scene, cfg, estimate, cell.tcp_position(), options=opts,
                            workers=pool)
        wall = time.perf_counter() - t0
        if plan is None:
            return None
        motion = cell.strike(plan.contact_point_m, plan.direction, plan.speed_mps)
        motion.run()
        cell.world.settle(3.0)
        # Evaluation only: the simulator's true state.
        geoms = cell.world.geometries()
        lost = cell.lost()
        on_table = [g for g in geoms if g.letter not in lost]
        dists = pairwise_distances(on_table)
        real_gap = min(dists.values()) if dists else math.inf
        iso = isolated(on_table, cfg.task.clearance_m)
        pred, real = _centres(plan.predicted_blocks), _centres(cell.true_blocks())
        pos_err = [float(np.linalg.norm(pred[k] - real[k])) for k in pred if k in real]
        return {"formation": name, "yaw": yaw_deg, "n": len(geoms), "wall_s": wall,
                "rollouts": plan.rollouts,
                "gap_err_m": abs(min(plan.predicted_min_gap_m, GAP_CAP_M)
                                 - min(real_gap, GAP_CAP_M)),
                "pos_err_m": float(np.mean(pos_err)) if pos_err else math.nan,
                "singulated": len(iso) == len(geoms) and not lost, "lost": len(lost),
                "isolated": len(iso)}
    finally:
        cell.close()


def throughput(cfg: CellConfig, pool: RolloutWorkers, n_jobs: int = 16) -> tuple[float, float]:
    """Rollouts per second of a 7-piece scene: serially in this process, and in the pool."""
    cell = SimCell(cfg, load_formation("seven-a"), seed=0)
    cell.move_to_scan().run()
    scene = perceive(cell.capture(), cfg)
    tcp = cell.tcp_position()
    cell.close()
    vw = VirtualWorld.from_pieces(perceived_pieces(scene), cfg, nominal_params(cfg), tcp)
    cands = strike_candidates(list(vw.spec.pieces), cfg, vw)
    jobs = [RolloutJob(vw.spec, cands[i % len(cands)].strike(0.5 + 0.3 * (i % 3) / 2))
            for i in range(n_jobs)]
    t0 = time.perf_counter()
    for job in jobs:
        vw.rollout(job.strike, job.mode)
    serial = n_jobs / (time.perf_counter() - t0)
    pool.run(jobs[:2])                       # the workers build their world first
    t0 = time.perf_counter()
    pool.run(jobs)
    parallel = n_jobs / (time.perf_counter() - t0)
    vw.close()
    return serial, parallel


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--formations", default="seven-a,seven-b,seven-c,seven-d,seven-e")
    ap.add_argument("--yaws", default="0,45")
    ap.add_argument("--gaps", default="0,0.2")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--workers", type=int, default=None, help="rollout workers (default: cores)")
    args = ap.parse_args()
    opts = ScatterOptions()
    rows = []
    with RolloutWorkers(args.workers) as pool:
        serial, parallel = throughput(CellConfig(), pool)
        print(f"rollouts/s (7 pieces): {serial:.1f} in-process, {parallel:.1f} with "
              f"{pool.n_workers} workers")
        for gap in (float(g) for g in args.gaps.split(",")):
            cfg = CellConfig()
            cfg.reality.gap = gap
            for name in args.formations.split(","):
                for yaw in (float(y) for y in args.yaws.split(",")):
                    for seed in (int(s) for s in args.seeds.split(",")):
                        r = one_case(cfg, name, yaw, seed, pool, opts)
                        if r is None:
                            print(f"  {name} yaw {yaw:g} gap {gap:g} seed {seed}: no plan")
                            continue
                        r["gap"] = gap
                        rows.append(r)
                        print(f"  {name} yaw {yaw:4g} gap {gap:g} seed {seed}: "
                              f"{r['wall_s']:.2f} s, {r['rollouts']} rollouts, gap error "
                              f"{r['gap_err_m'] * 1000:.1f} mm, pose error "
                              f"{r['pos_err_m'] * 1000:.1f} mm, isolated {r['isolated']}/"
                              f"{r['n']}, lost {r['lost']}", flush=True)
        busy = pool.rollouts / pool.busy_s if pool.busy_s > 0 else math.nan
    print(f"\npool throughput over the campaign: {busy:.1f} rollouts/s")
    print(f"{'pieces':>6} {'gap':>4} {'cases':>5} {'median s':>8} {'max s':>6} "
          f"{'rollouts':>8} {'gap err mm':>10} {'pos err mm':>10} {'singulated':>10} "
          f"{'lost':>5}")
    for n in sorted({r["n"] for r in rows}):
        for gap in sorted({r["gap"] for r in rows}):
            sel = [r for r in rows if r["n"] == n and r["gap"] == gap]
            if not sel:
                continue
            print(f"{n:>6} {gap:>4g} {len(sel):>5} "
                  f"{statistics.median(r['wall_s'] for r in sel):>8.2f} "
                  f"{max(r['wall_s'] for r in sel):>6.2f} "
                  f"{statistics.median(r['rollouts'] for r in sel):>8.0f} "
                  f"{1000 * statistics.mean(r['gap_err_m'] for r in sel):>10.1f} "
                  f"{1000 * statistics.mean(r['pos_err_m'] for r in sel):>10.1f} "
                  f"{sum(r['singulated'] for r in sel):>5}/{len(sel):<4} "
                  f"{sum(r['lost'] > 0 for r in sel):>5}")


if __name__ == "__main__":
    main()
