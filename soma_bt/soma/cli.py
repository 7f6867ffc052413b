"""The `formation` command: check, show, list and generate formation files."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from soma_bt import arguments
from soma_bt.arguments import EXIT_BAD_INPUT, EXIT_SUCCESS
from soma_bt.soma.formation import (
    Formation,
    FormationError,
    check_formation,
    load_formation,
    placement_problems,
    save_formation,
    shipped_formation_names,
    support_cells,
)
from soma_bt.soma.generate import random_formation
from soma_bt.soma.pieces import LETTERS, rest_pose_of


def register(subparsers: Any) -> None:
    """Add the `formation` command and its sub-commands to an argparse subparsers object."""
    parser = subparsers.add_parser(
        "formation",
        help="check, show, list or generate Soma formation files",
        description="Check, show, list or generate Soma formation files (TOML).",
    )
    commands = parser.add_subparsers(dest="formation_command", metavar="COMMAND", required=True)

    check = commands.add_parser("check", help="validate formation files")
    check.add_argument("files", nargs="+", metavar="FILE", help="formation TOML files")
    check.add_argument("--cell", type=Path, metavar="FILE",
                       help="cell file the formations must fit (cube size, workspace); "
                            "default: the built-in cell")
    check.set_defaults(func=run_check)

    show = commands.add_parser("show", help="print a formation's layers and pieces")
    show.add_argument("formation", metavar="NAME|FILE", help="shipped name or TOML file")
    show.set_defaults(func=run_show)

    random = commands.add_parser("random", help="write a seeded random formation file")
    random.add_argument(
        "--pieces", type=int, required=True, choices=range(1, len(LETTERS) + 1), metavar="N"
    )
    random.add_argument("--seed", type=arguments.seed, required=True, metavar="S")
    random.add_argument("--flat", action="store_true", help="flattest rest poses only")
    random.add_argument("-o", "--output", required=True, metavar="FILE", help="file to write")
    random.set_defaults(func=run_random)

    listing = commands.add_parser("list", help="list the shipped formations")
    listing.set_defaults(func=run_list)


def run_check(args: argparse.Namespace) -> int:
    """Validate each file, and that it fits the cell as `soma-bt run` sets it up; print
    `FILE: ok` or one line per problem. Returns the exit code."""
    from soma_bt.cell.config import CellConfigError, load_cell_config

    try:
        cfg = load_cell_config(args.cell)
    except CellConfigError as exc:
        print(exc)
        return EXIT_BAD_INPUT
    status = EXIT_SUCCESS
    for file in args.files:
        problems = check_formation(file)
        if not problems:
            problems = placement_problems(load_formation(Path(file)), cfg.task.cube_size_m,
                                          cfg.workspace.min_m, cfg.workspace.max_m)
        if problems:
            status = EXIT_BAD_INPUT
            for problem in problems:
                print(problem)
        else:
            print(f"{file}: ok")
    return status


def describe_formation(formation: Formation) -> str:
    """Return a human-readable description: settings, layers as grids and the piece list."""
    lines = [f"name: {formation.name}", f"source: {formation.source}"]
    if formation.description:
        lines.append(f"description: {formation.description}")
    cube = "default" if formation.cube_size_m is None else f"{formation.cube_size_m:g} m"
    centre = (
        "default"
        if formation.centre_xy_m is None
        else f"[{formation.centre_xy_m[0]:g}, {formation.centre_xy_m[1]:g}] m"
    )
    lines.append(
        f"cube_size: {cube}  centre: {centre}  yaw: {formation.yaw_deg:g} deg  "
        f"gap: {formation.gap_m:g} m"
    )
    for z, layer in enumerate(formation.layers):
        label = " (bottom)" if z == 0 else ""
        lines.append(f"layer {z + 1}{label}:")
        lines.extend(f"  {row}" for row in layer.split("\n"))
    lines.append(f"pieces ({formation.n_pieces}):")
    for letter in formation.letters:
        cells = formation.pieces[letter]
        pose = rest_pose_of(letter, cells)
        n_support = len(support_cells(formation.pieces, letter))
        cell_text = " ".join(f"({x},{y},{z})" for x, y, z in cells.tolist())
        pose_text = "-" if pose is None else str(pose.index)
        lines.append(
            f"  {letter}: {len(cells)} cells {cell_text}  rest pose {pose_text}  "
            f"support cells {n_support}"
        )
    return "\n".join(lines)


def run_show(args: argparse.Namespace) -> int:
    """Print a formation's description; returns 0, or 2 after printing its problems."""
    try:
        formation = load_formation(args.formation)
    except FormationError as exc:
        print(exc, file=sys.stderr)
        return EXIT_BAD_INPUT
    print(describe_formation(formation))
    return EXIT_SUCCESS


def run_random(args: argparse.Namespace) -> int:
    """Write a random formation to the output file and print its path; returns the exit code."""
    try:
        formation = random_formation(args.pieces, args.seed, flat=args.flat)
        path = save_formation(formation, Path(args.output))
    except (ValueError, OSError) as exc:
        print(f"{args.output}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(path)
    return EXIT_SUCCESS


def run_list(args: argparse.Namespace) -> int:
    """Print each shipped formation with its piece count and description; returns the exit
    code (2 when a shipped file is invalid)."""
    status = EXIT_SUCCESS
    for name in shipped_formation_names():
        try:
            formation = load_formation(name)
        except FormationError as exc:
            print(exc, file=sys.stderr)
            status = EXIT_BAD_INPUT
            continue
        print(f"{name}\t{formation.n_pieces} pieces\t{formation.description}")
    return status
