"""Simulation speed of the full simulated cell (UR5, gripper, 7 pieces).

Prints the real-time factor of physics stepping (no rendering) while the arm is idle, while it
pushes through the formation, and during a strike; and the render time per camera frame at
640x480 and 320x240. Target: >= 3x real time on a 2-core machine.

    .venv/bin/python benchmarks/sim_speed.py [--formation seven-a] [--seconds 5]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from soma_bt.cell.base import MotionStatus
from soma_bt.cell.config import CellConfig
from soma_bt.cell.sim.camera import render
from soma_bt.cell.sim.cell import SimCell
from soma_bt.soma.formation import load_formation


def _rtf(cell: SimCell, run) -> tuple[float, float]:
    t_sim0, t0 = cell.sim_time_s, time.perf_counter()
    run()
    wall = time.perf_counter() - t0
    sim = cell.sim_time_s - t_sim0
    return sim / wall, sim


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--formation", default="seven-a")
    ap.add_argument("--seconds", type=float, default=5.0, help="idle physics seconds")
    args = ap.parse_args()
    cfg = CellConfig()
    cell = SimCell(cfg, load_formation(args.formation), seed=0)
    n = int(args.seconds / cell.world.dt_s)

    def idle() -> None:
        for _ in range(n):
            cell.robot.command_joints(cell.home_q, np.zeros(6))
            cell.world.step()

    idle_rtf, _ = _rtf(cell, idle)
    centre = cfg.workspace_centre_m()

    def push() -> None:
        m = cell.push(np.array([centre[0] - 0.02, centre[1] - 0.12, 0.018]),
                      np.array([centre[0] - 0.02, centre[1] + 0.02, 0.018]), 0.1)
        while m.poll() is MotionStatus.RUNNING:
            pass

    push_rtf, push_s = _rtf(cell, push)
    cell.world.settle(2.0)
    back = cell.move_to_scan()
    while back.poll() is MotionStatus.RUNNING:
        pass

    def strike() -> None:
        m = cell.strike(np.array([centre[0], centre[1] - 0.12, 0.027]),
                        np.array([0.0, 1.0, 0.0]), 0.8)
        while m.poll() is MotionStatus.RUNNING:
            pass
        cell.world.settle(3.0)

    strike_rtf, strike_s = _rtf(cell, strike)
    times = {}
    for w, h in ((640, 480), (320, 240)):
        cam = CellConfig().camera
        cam.width_px, cam.height_px = w, h
        cam.fx_px, cam.fy_px = cam.fx_px * w / 640, cam.fy_px * h / 480
        cam.cx_px, cam.cy_px = (w - 1) / 2, (h - 1) / 2
        samples = []
        for _ in range(10):
            t0 = time.perf_counter()
            render(cell.world.client, cell.robot.camera_pose(), cam)
            samples.append(time.perf_counter() - t0)
        times[f"{w}x{h}"] = statistics.median(samples) * 1000
    cell.close()
    print(f"formation {args.formation}, dt {cfg.physics.time_step_s:.5f} s")
    print(f"real-time factor, arm idle, 7 pieces at rest : {idle_rtf:6.1f}x")
    print(f"real-time factor, push through the formation : {push_rtf:6.1f}x ({push_s:.2f} s sim)")
    print(f"real-time factor, strike + pieces settling   : {strike_rtf:6.1f}x "
          f"({strike_s:.2f} s sim)")
    for k, v in times.items():
        print(f"render {k:>8}: {v:6.1f} ms per RGB-D frame (median of 10)")


if __name__ == "__main__":
    main()
