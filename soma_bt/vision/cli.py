"""The `vision` command: learn HSV colour ranges from an image of known pieces."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import cv2

from soma_bt.soma.pieces import LETTERS
from soma_bt.vision.segmentation import calibrate_hsv, default_hsv_ranges, save_hsv

EXIT_OK = 0
EXIT_BAD_INPUT = 2


def register(subparsers: Any) -> None:
    """Add the `vision` command and its sub-commands to an argparse subparsers object."""
    parser = subparsers.add_parser(
        "vision", help="vision tools (HSV calibration)",
        description="Vision tools for the Soma-piece camera pipeline.")
    commands = parser.add_subparsers(dest="vision_command", metavar="COMMAND", required=True)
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


def _fail(message: str) -> int:
    print(f"soma-bt vision calibrate: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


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
    return EXIT_OK
