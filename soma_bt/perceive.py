"""`soma-bt perceive`: build a formation in the simulated cell (optionally strike it first),
capture one frame from the scan pose, run perception and write what it saw.

Writes to DIR: `scene.json` (pieces with letter and pose, clusters as lists of letters,
contacts with 3-D arrows, missing pieces), `rgb.png`, `depth.png` (16-bit millimetres) and one
PNG per overlay (masks, thick contours, overlap regions, arrows, top-down raster), and
`truth.json` with the simulator's true blocks beside it for comparison (never read by
perception).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from soma_bt import arguments
from soma_bt.arguments import EXIT_BAD_INPUT, EXIT_SUCCESS
from soma_bt.demo import load_inputs, strike_from_formation
from soma_bt.run import hsv_argument, hsv_file


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `perceive` command."""
    p = subparsers.add_parser("perceive", help="capture a simulated frame and perceive it")
    p.add_argument("--formation", required=True, help="shipped name or TOML file")
    p.add_argument("--seed", type=arguments.seed, default=0)
    p.add_argument("--cell", type=Path, help="cell file (default: built-in defaults)")
    p.add_argument("--hsv", type=hsv_argument, metavar="FILE|builtin",
                   help="HSV ranges file (from `soma-bt vision calibrate`); `builtin` (the "
                        "default): the built-in ranges")
    p.add_argument("--scatter", type=float, metavar="SPEED",
                   help="strike the formation at SPEED m/s first (from its near side)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.set_defaults(func=run_perceive)


def run_perceive(args: argparse.Namespace) -> int:
    """Run it; 0 on success, 2 on bad input."""
    inputs = load_inputs(args.cell, args.formation)
    if inputs is None:
        return EXIT_BAD_INPUT
    cfg, formation = inputs
    import cv2

    from soma_bt.cell.frame import write_frame_pngs
    from soma_bt.cell.safety import SafetyError
    from soma_bt.cell.sim.cell import SimCell
    from soma_bt.vision.scene import perceive

    cell = SimCell(cfg, formation, seed=args.seed)
    try:
        if args.scatter is not None:
            contact, direction = strike_from_formation(cell)
            try:
                status = cell.strike(contact, direction, args.scatter).run()
            except SafetyError as err:
                print(err)
                return EXIT_BAD_INPUT
            cell.world.settle(3.0)
            cell.move_to_scan().run()
            print(f"strike at {args.scatter} m/s: {status.value}")
        frame = cell.capture()
        t0 = time.perf_counter()
        try:
            scene = perceive(frame, cfg, hsv=hsv_file(args.hsv))
        except ValueError as err:
            print(err)
            return EXIT_BAD_INPUT
        elapsed_ms = (time.perf_counter() - t0) * 1000
        out: Path = args.out
        out.mkdir(parents=True, exist_ok=True)
        (out / "scene.json").write_text(json.dumps(scene.to_json(), indent=1))
        (out / "truth.json").write_text(json.dumps({"blocks": cell.true_blocks()}, indent=1))
        write_frame_pngs(frame, out / "rgb.png", out / "depth.png")
        for name, image in scene.overlays().items():
            cv2.imwrite(str(out / f"{name}.png"), image)
        print(f"{len(scene.pieces)} pieces seen in {elapsed_ms:.0f} ms; clusters: "
              f"{' '.join(''.join(c) for c in scene.clusters) or 'none'}; isolated: "
              f"{''.join(scene.isolated) or 'none'}; missing: {''.join(scene.missing) or 'none'}"
              + (f"; tilted (pose unreliable): {''.join(scene.tilted)}" if scene.tilted else ""))
        for piece in scene.pieces:
            pose = piece.pose
            print(f"  {piece.letter}: at {np.round(pose.position_m, 4).tolist()} yaw "
                  f"{math.degrees(pose.yaw_rad):6.1f} deg, rest pose {pose.rest_index}, "
                  f"confidence {piece.confidence:.2f}, explains {100 * pose.explained:.0f} % "
                  "of its depth")
        print(f"wrote {out}/scene.json and overlays")
        return EXIT_SUCCESS
    finally:
        cell.close()
