"""`soma-bt cell ...`: write and check cell files."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from soma_bt.cell.config import (
    DEFAULT_HEADER,
    CellConfig,
    CellConfigError,
    config_to_toml,
    load_cell_config,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `cell` command and its sub-commands."""
    cell = subparsers.add_parser("cell", help="cell files: write the defaults, check a file")
    sub = cell.add_subparsers(dest="cell_command", required=True)
    init = sub.add_parser("init", help="write the default cell file, every key commented")
    init.add_argument("-o", "--output", type=Path, help="file to write (default: stdout)")
    init.add_argument("--force", action="store_true", help="overwrite an existing file")
    init.set_defaults(func=_init)
    check = sub.add_parser("check", help="validate cell files")
    check.add_argument("files", nargs="+", type=Path)
    check.set_defaults(func=_check)


def _init(args: argparse.Namespace) -> int:
    text = config_to_toml(CellConfig(), DEFAULT_HEADER)
    if args.output is None:
        sys.stdout.write(text)
        return 0
    if args.output.exists() and not args.force:
        print(f"{args.output}: exists; use --force to overwrite", file=sys.stderr)
        return 2
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(text, encoding="utf-8")
    print(args.output)
    return 0


def _check(args: argparse.Namespace) -> int:
    status = 0
    for path in args.files:
        try:
            load_cell_config(path)
            print(f"{path}: ok")
        except CellConfigError as err:
            print(err)
            status = 2
    return status
