"""The `soma-bt` command line. Each sub-package registers its own commands."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Sequence

from soma_bt import __version__
from soma_bt.arguments import EXIT_FAILURE, EXIT_SIGINT


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every sub-command registered."""
    from soma_bt import demo, perceive
    from soma_bt import run as run_cli
    from soma_bt.bench import cli as bench_cli
    from soma_bt.cell import cli as cell_cli
    from soma_bt.physics import cli as estimate_cli
    from soma_bt.soma import cli as formation_cli
    from soma_bt.vision import cli as vision_cli

    parser = argparse.ArgumentParser(
        prog="soma-bt", description="Behaviour-tree executive that singulates and picks the "
                                    "seven Soma-cube pieces on a UR5 cell.")
    parser.add_argument("--version", action="version", version=f"soma-bt {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    formation_cli.register(sub)
    cell_cli.register(sub)
    run_cli.register(sub)
    perceive.register(sub)
    vision_cli.register(sub)
    estimate_cli.register(sub)
    bench_cli.register(sub)
    demo.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the process exit code (0 ok, 1 task failure, 2 bad input)."""
    try:
        # Building the parser imports every command's module (numpy, OpenCV, ...): a Ctrl-C
        # in that second or so is an interrupt too, not a traceback from the import.
        args = build_parser().parse_args(argv)
    except KeyboardInterrupt:
        # Nothing has started, so leave at once: an interrupt inside an extension module's
        # initialisation can leave CPython's "unhandled KeyboardInterrupt" mark set, and the
        # interpreter then killed itself with SIGINT on its way out (status -2 instead of 130,
        # 7 of 40 tries).
        print("interrupted", file=sys.stderr, flush=True)
        os._exit(EXIT_SIGINT)
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_SIGINT
    except BrokenPipeError:
        # The reader of our output went away (`soma-bt tree show hybrid | head`): end quietly.
        # Point stdout at /dev/null so the interpreter's final flush does not fail again.
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
