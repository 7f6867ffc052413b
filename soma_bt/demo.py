"""`soma-bt demo`: the simulated cell's own demonstration.

Loads a formation into the simulated cell, captures a frame from the scan pose, strikes the
formation once (straight at the middle of its near side, aimed from the formation file, not from
the simulator), lets the pieces come to rest and reports the true state: positions, the
piece-to-piece distances, clusters at the clearance and lost pieces. Writes the frames as PNG
and the true state as JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from soma_bt import arguments
from soma_bt.arguments import EXIT_BAD_INPUT, EXIT_FAILURE, EXIT_SUCCESS
from soma_bt.cell.config import CellConfig, CellConfigError, load_cell_config
from soma_bt.soma.formation import (
    Formation,
    FormationError,
    cube_centres_world,
    load_formation,
    placement_problems,
)

if TYPE_CHECKING:
    from soma_bt.cell.sim.cell import SimCell


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `demo` command."""
    demo = subparsers.add_parser("demo", help="simulated cell demo: load, strike once, report")
    demo.add_argument("--formation", default="seven-a", help="shipped name or TOML file")
    demo.add_argument("--cell", type=Path, help="cell file (default: built-in defaults)")
    demo.add_argument("--seed", type=arguments.seed, default=0)
    demo.add_argument("--speed", type=float, default=0.4, help="strike speed, m/s")
    demo.add_argument("--out", type=Path, default=Path("logs/demo"), help="output directory")
    demo.set_defaults(func=run_demo)


def load_inputs(cell_file: Path | None, formation: str) -> tuple[CellConfig, Formation] | None:
    """The cell file (None: the defaults) and the formation of a simulated-cell command; None,
    after printing why, when either is refused."""
    try:
        cfg, form = load_cell_config(cell_file), load_formation(formation)
    except (CellConfigError, FormationError) as err:
        print(err)
        return None
    misplaced = placement_problems(form, cfg.task.cube_size_m, cfg.workspace.min_m,
                                   cfg.workspace.max_m)
    if misplaced:    # refused as `soma-bt run` refuses it, before the cell is built
        print("\n".join(str(p) for p in misplaced))
        return None
    return cfg, form


def run_demo(args: argparse.Namespace) -> int:
    """Run the demo; 0 when the strike ran, 1 when it failed, 2 on bad input."""
    inputs = load_inputs(args.cell, args.formation)
    if inputs is None:
        return EXIT_BAD_INPUT
    cfg, formation = inputs
    import cv2  # the simulator and OpenCV load only when a demo actually runs

    from soma_bt.cell.base import MotionStatus
    from soma_bt.cell.safety import SafetyError
    from soma_bt.cell.sim.cell import SimCell
    from soma_bt.soma.distance import clusters, pairwise_distances

    t0 = time.perf_counter()
    cell = SimCell(cfg, formation, seed=args.seed)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        before = cell.capture()
        cv2.imwrite(str(args.out / "before.png"), before.rgb[:, :, ::-1])
        contact, direction = strike_from_formation(cell)
        print(f"formation {formation.name}: {len(formation.pieces)} pieces; striking at "
              f"{np.round(contact, 3).tolist()} towards {np.round(direction, 2).tolist()} "
              f"at {args.speed} m/s")
        try:
            motion = cell.strike(contact, direction, args.speed)
        except SafetyError as err:
            print(err)
            return EXIT_BAD_INPUT
        status = motion.run()
        cell.world.settle(3.0)
        back = cell.move_to_scan().run()
        after = cell.capture()
        cv2.imwrite(str(args.out / "after.png"), after.rgb[:, :, ::-1])
        geoms = cell.world.geometries()
        dists = pairwise_distances(geoms)
        groups = clusters(geoms, cfg.task.clearance_m)
        report = {
            "formation": formation.name, "seed": args.seed, "strike_speed_mps": args.speed,
            "strike": status.value, "contact_speed_mps": motion.result.get("contact_speed_mps"),
            "robot_s": round(cell.robot_time_s, 3), "wall_s": round(time.perf_counter() - t0, 3),
            "clusters": groups, "lost": cell.lost(),
            "min_distance_m": round(min(dists.values()), 4) if dists else None,
            "blocks": cell.true_blocks(),
        }
        (args.out / "state.json").write_text(json.dumps(report, indent=1))
        print(f"strike {status.value} (contact speed "
              f"{report['contact_speed_mps'] or float('nan'):.3f} m/s); back to scan "
              f"{back.value}; robot time {report['robot_s']} s")
        for (a, b), d in sorted(dists.items(), key=lambda kv: kv[1]):
            print(f"  {a}-{b}: {d * 1000:6.1f} mm")
        print(f"clusters at {cfg.task.clearance_m * 1000:.0f} mm: "
              f"{' '.join(''.join(g) for g in groups)}; lost: {report['lost'] or 'none'}")
        print(f"wrote {args.out}/before.png, after.png, state.json")
        return EXIT_SUCCESS if status is MotionStatus.SUCCEEDED else EXIT_FAILURE
    finally:
        cell.close()


def strike_from_formation(cell: SimCell) -> tuple[np.ndarray, np.ndarray]:
    """Aim at the middle of the formation's near (-y) side, pushing towards +y, from the
    formation file's own layout (the demo knows what it set up)."""
    f = cell.formation
    cfg = cell.config
    centre = f.centre_xy_m or tuple(cfg.workspace_centre_m())
    cubes = cube_centres_world(f, cfg.task.cube_size_m, centre, math.radians(f.yaw_deg))
    pts = np.concatenate(list(cubes.values()))
    pts = pts[pts[:, 2] < cfg.task.cube_size_m]  # bottom layer
    direction = np.array([0.0, 1.0, 0.0])
    near = pts[np.argmin(pts[:, 1])]
    finger_half = cfg.gripper.finger_width_m / 2
    contact = np.array([near[0], near[1] - cfg.task.cube_size_m / 2 - finger_half - 0.002,
                        0.012 + 0.015])
    return contact, direction
