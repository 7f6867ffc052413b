"""`soma-bt cell ...`: write and check cell files.

`cell init` writes the defaults with every key commented; `--backend ur --robot-host HOST`
writes a real-cell file: that host, and safety limits lower than the simulator's for the strike
(a real UR5 and a real table are not to be struck at the simulator's 1.5 m/s). `cell check`
validates files; `--backend ur` adds the checks the real cell needs (host, timeouts, ports).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from soma_bt.arguments import EXIT_BAD_INPUT, EXIT_SUCCESS
from soma_bt.cell.config import (
    DEFAULT_HEADER,
    CellConfig,
    CellConfigError,
    ConfigProblem,
    config_from_dict,
    config_to_toml,
    load_cell_config,
)

REAL_MAX_STRIKE_SPEED_MPS = 1.0
REAL_MAX_STRIKE_ACCEL_MPS2 = 6.0
# On a real cell no move but the strike passes the ordinary moves' cap: the joint moves (home,
# scan pose) too run no faster at the TCP (the simulator's default, 1.5 m/s, slows none).
REAL_MAX_JOINT_TCP_SPEED_MPS = 0.5

UR_HEADER = (
    "# soma-bt cell file for the REAL cell (`soma-bt run --backend ur --cell THIS_FILE`).\n"
    "# Every key is optional; a missing key takes the default shown.\n"
    "# Units are in the key names (_m metres, _s seconds, _deg degrees, _px pixels).\n"
    "# Measure and set before the first run: [robot] base pose, [camera] intrinsics and the\n"
    "# hand-eye transform (in_flange_*), [table], [workspace], [bin], [scan] and the [safety]\n"
    "# box. The strike caps are lower than the simulator's on purpose: raise them only after\n"
    "# watching strikes at the lower speed. Check the file with `soma-bt cell check --backend\n"
    "# ur FILE` before connecting."
)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `cell` command and its sub-commands."""
    cell = subparsers.add_parser("cell", help="cell files: write the defaults, check a file")
    sub = cell.add_subparsers(dest="cell_command", required=True)
    init = sub.add_parser("init", help="write the default cell file, every key commented")
    init.add_argument("-o", "--output", type=Path, help="file to write (default: stdout)")
    init.add_argument("--force", action="store_true", help="overwrite an existing file")
    init.add_argument("--backend", choices=("sim", "ur"), default="sim",
                      help="sim (default) or ur: a real-cell file with lower strike and "
                           "joint-move caps")
    init.add_argument("--robot-host", help="robot controller address (required with "
                                           "--backend ur)")
    init.set_defaults(func=_init)
    check = sub.add_parser("check", help="validate cell files")
    check.add_argument("files", nargs="+", type=Path)
    check.add_argument("--backend", choices=("sim", "ur"), default="sim",
                       help="ur: also the real cell's checks (host, timeouts, ports)")
    check.set_defaults(func=_check)


def real_cell_config(robot_host: str) -> CellConfig:
    """The defaults of a real cell: the host, lower strike caps, joint moves no faster at the
    TCP than ordinary moves. Raises CellConfigError."""
    from soma_bt.cell.ur.backend import check_ur_config

    cfg = CellConfig(source="--robot-host")
    cfg.ur.robot_host = robot_host
    cfg.safety.max_strike_speed_mps = REAL_MAX_STRIKE_SPEED_MPS
    cfg.safety.max_strike_accel_mps2 = REAL_MAX_STRIKE_ACCEL_MPS2
    cfg.safety.max_joint_tcp_speed_mps = REAL_MAX_JOINT_TCP_SPEED_MPS
    check_ur_config(cfg)
    return cfg


def _init(args: argparse.Namespace) -> int:
    if args.backend == "ur":
        if not args.robot_host:
            print("cell init --backend ur: --robot-host HOST is required", file=sys.stderr)
            return EXIT_BAD_INPUT
        try:
            cfg = real_cell_config(args.robot_host)
        except CellConfigError as err:
            print(err, file=sys.stderr)
            return EXIT_BAD_INPUT
        text = config_to_toml(cfg, UR_HEADER)
        problems = _roundtrip_problems(text, str(args.output or "<stdout>"))
        if problems:
            print("\n".join(str(p) for p in problems), file=sys.stderr)
            return EXIT_BAD_INPUT
    else:
        if args.robot_host:
            print("cell init: --robot-host needs --backend ur", file=sys.stderr)
            return EXIT_BAD_INPUT
        text = config_to_toml(CellConfig(), DEFAULT_HEADER)
    if args.output is None:
        sys.stdout.write(text)
        return EXIT_SUCCESS
    if args.output.exists() and not args.force:
        print(f"{args.output}: exists; use --force to overwrite", file=sys.stderr)
        return EXIT_BAD_INPUT
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(text, encoding="utf-8")
    print(args.output)
    return EXIT_SUCCESS


def _check(args: argparse.Namespace) -> int:
    status = 0
    for path in args.files:
        try:
            cfg = load_cell_config(path)
            if args.backend == "ur":
                from soma_bt.cell.ur.backend import check_ur_config

                check_ur_config(cfg)
            print(f"{path}: ok")
        except CellConfigError as err:
            print(err)
            status = 2
    return status


def _roundtrip_problems(text: str, source: str) -> list[ConfigProblem]:
    """Problems of a written file read back (empty when it loads)."""
    import tomllib

    try:
        config_from_dict(tomllib.loads(text), source)
    except CellConfigError as err:
        return err.problems
    return []
