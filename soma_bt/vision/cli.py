"""The `vision` command: take a frame with the real cell's camera (`capture`) and learn HSV
colour ranges from an image of known pieces (`calibrate`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import cv2
import numpy as np

from soma_bt.arguments import EXIT_BAD_INPUT, EXIT_FAILURE, EXIT_SUCCESS
from soma_bt.soma.pieces import LETTERS
from soma_bt.vision.segmentation import calibrate_hsv, default_hsv_ranges, save_hsv


def register(subparsers: Any) -> None:
    """Add the `vision` command and its sub-commands to an argparse subparsers object."""
    parser = subparsers.add_parser(
        "vision", help="vision tools (a real camera frame, HSV calibration)",
        description="Vision tools for the Soma-piece camera pipeline.")
    commands = parser.add_subparsers(dest="vision_command", metavar="COMMAND", required=True)
    capture = commands.add_parser(
        "capture", help="take one RealSense frame to calibrate from (the robot is not moved)",
        description="Open the real cell's RealSense exactly as `soma-bt run --backend ur` "
                    "does ([realsense] and [camera] of the cell file: the same stream modes "
                    "and the same colour lock of exposure, gain and white balance), take one "
                    "frame and write its colour image (and, with --depth, its depth). The "
                    "robot is not connected to or moved: jog the arm to the scan pose first "
                    "(the TCP pose [scan] in the cell file), with the pieces under the camera. "
                    "Prints the colour lock in effect; put those values into [realsense] so "
                    "that a run locks the same ones, then calibrate with `soma-bt vision "
                    "calibrate --image FRAME.png`.")
    capture.add_argument("--cell", required=True, metavar="cell.toml",
                         help="the real cell's file, as the run takes it")
    capture.add_argument("-o", "--output", required=True, metavar="FRAME.png",
                         help="colour image to write (8-bit RGB PNG)")
    capture.add_argument("--depth", metavar="DEPTH.png",
                         help="also write the depth: 16-bit PNG, millimetres, 0 = no reading")
    capture.set_defaults(func=run_capture)
    calib = commands.add_parser(
        "calibrate", help="learn HSV ranges from an image of known pieces",
        description="Cluster the saturated pixels of an RGB image by hue, match the clusters "
                    "to the nominal piece colours and write the learned HSV ranges (TOML).")
    calib.add_argument("--image", required=True, metavar="RGB.png",
                       help="image showing the pieces (any format OpenCV reads)")
    calib.add_argument("--letters", default="".join(LETTERS), metavar="LETTERS",
                       help="letters of the pieces in the image (default: all, VLTZABP)")
    calib.add_argument("-o", "--output", required=True, metavar="HSV.toml",
                       help="file to write")
    calib.set_defaults(func=run_calibrate)


def _fail(message: str, command: str = "calibrate", code: int = EXIT_BAD_INPUT) -> int:
    print(f"soma-bt vision {command}: error: {message}", file=sys.stderr)
    return code


def _png_output_problem(option: str, path: Path) -> str | None:
    """Why a PNG cannot be written at `path` (named by its option), or None."""
    if path.is_dir():
        return f"{option} {path}: is a directory"
    if not path.parent.is_dir():
        return f"{option} {path}: output folder {path.parent} does not exist"
    if path.suffix.lower() != ".png":
        return f"{option} {path}: the file is written as PNG: name it .png"
    return None


def run_capture(args: argparse.Namespace, rs: ModuleType | Any | None = None) -> int:
    """Take one frame with the RealSense as a run opens it (the colour lock applies) and write
    it; returns 0, 2 on bad input, 1 when the camera cannot be opened, locked or deliver a
    frame (one line each). The robot is not touched, so the camera-to-world pose is unknown:
    the frame is taken with the identity, which the images do not carry. `rs`: a stand-in for
    pyrealsense2 (tests); None imports it."""
    from soma_bt.cell.base import CellFault
    from soma_bt.cell.config import CellConfigError, load_cell_config
    from soma_bt.cell.frame import write_frame_pngs
    from soma_bt.cell.ur.camera import COLOUR_CONTROLS, RealSenseCamera, cell_number

    try:
        cfg = load_cell_config(args.cell)
    except CellConfigError as exc:
        more = len(exc.problems) - 1
        return _fail(str(exc.problems[0]) + (f" (and {more} more: `soma-bt cell check "
                                              f"{args.cell}` lists them)" if more else ""),
                     "capture")
    out = Path(args.output)
    depth = None if args.depth is None else Path(args.depth)
    for option, path in (("-o", out), ("--depth", depth)):
        problem = None if path is None else _png_output_problem(option, path)
        if problem:
            return _fail(problem, "capture")
    if depth is not None and depth.resolve() == out.resolve():
        return _fail(f"--depth {depth}: the same file as -o", "capture")
    try:
        camera = RealSenseCamera(cfg.realsense, cfg.camera, rs=rs)
    except CellFault as exc:
        return _fail(str(exc), "capture", EXIT_FAILURE)
    try:
        for note in camera.notes:
            print(note)
        frame = camera.capture(np.eye(4), 0.0)
    except CellFault as exc:
        return _fail(str(exc), "capture", EXIT_FAILURE)
    except RuntimeError as exc:          # librealsense's errors (a device gone mid-capture)
        return _fail(f"camera: {exc}", "capture", EXIT_FAILURE)
    finally:
        camera.close()
    try:
        write_frame_pngs(frame, out, depth)
    except OSError as exc:
        return _fail(f"{exc.filename or out}: cannot write: {exc.strerror}", "capture")
    width, height = frame.size
    print(f"wrote {out} ({width}x{height} RGB)")
    if depth is not None:
        readings = float(np.count_nonzero(frame.depth_m > 0)) / frame.depth_m.size
        print(f"wrote {depth} (16-bit PNG, millimetres, 0 = no reading; readings at "
              f"{readings:.0%} of the pixels)")
    given = {c.key for c in COLOUR_CONTROLS if getattr(cfg.realsense, c.key) != c.freeze}
    # (a sensor with none of the controls has nothing to keep: its note says so)
    if camera.colour_lock and set(camera.colour_lock) <= given:
        print(f"[realsense] of {args.cell} gives these values: a run locks the same ones")
    elif camera.colour_lock:
        print(f"to keep these values (a run would freeze what its auto controls settle on "
              f"under that run's light), put them in [realsense] of {args.cell}:")
        print("[realsense]")
        for key, value in camera.colour_lock.items():
            print(f"{key} = {cell_number(value)}")
    print(f"then: soma-bt vision calibrate --image {out} --letters LETTERS -o hsv.toml "
          "(LETTERS: the pieces in the frame; default all seven)")
    return EXIT_SUCCESS


def run_calibrate(args: argparse.Namespace) -> int:
    """Calibrate and write the ranges; returns 0, or 2 on bad input (with one clear line)."""
    letters = [c for c in args.letters.strip().upper() if not c.isspace()]
    unknown = sorted({c for c in letters if c not in LETTERS})
    if not letters:
        return _fail("--letters is empty")
    if unknown:
        return _fail(f"unknown piece letters {''.join(unknown)} (pieces are {''.join(LETTERS)})")
    path = Path(args.image)
    if not path.is_file():
        return _fail(f"{path}: no such image file")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        return _fail(f"{path}: not an image OpenCV can read")
    out = Path(args.output)
    if not out.parent.exists():
        return _fail(f"{out.parent}: output folder does not exist")
    try:
        ranges = calibrate_hsv(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), letters)
    except ValueError as exc:
        return _fail(f"{path}: {exc}")
    try:
        save_hsv(ranges, out)
    except OSError as exc:
        return _fail(f"{out}: cannot write: {exc.strerror}")
    defaults = default_hsv_ranges()
    for k in LETTERS:
        r = ranges[k]
        note = "" if k in letters else "  (default)"
        if k in letters and r == defaults[k]:
            note = "  (unchanged)"
        print(f"{k}: h {r.h_lo:3d}-{r.h_hi:3d}  s {r.s_lo:3d}-{r.s_hi:3d}  "
              f"v {r.v_lo:3d}-{r.v_hi:3d}{note}")
    print(f"wrote {out}")
    return EXIT_SUCCESS
