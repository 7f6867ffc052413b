"""`python -m soma_bt.cell.fake_ur`: run the fake UR controller on 127.0.0.1."""

from __future__ import annotations

import argparse
import asyncio
import sys
from collections.abc import Sequence

from soma_bt.cell.fake_ur.robot import HOME_Q, FakeRobot
from soma_bt.cell.fake_ur.server import FakeController, FakeOptions, parse_injection

READY_LINE = "FAKE_UR READY"


def build_parser() -> argparse.ArgumentParser:
    """The command-line options."""
    p = argparse.ArgumentParser(
        prog="python -m soma_bt.cell.fake_ur",
        description="Fake UR controller on 127.0.0.1 for tests (RTDE, dashboard, script "
                    "upload, Robotiq URCap socket). The unmodified ur_rtde clients only use "
                    "the standard ports 30004 / 29999 / 30003.")
    p.add_argument("--port-base", type=int, default=30000,
                   help="RTDE on BASE+4, script on BASE+3, dashboard on BASE-1, gripper on "
                        "BASE+33352 (default 30000: the standard ports)")
    p.add_argument("--rtde-port", type=int, help="override the RTDE port")
    p.add_argument("--dashboard-port", type=int, help="override the dashboard port")
    p.add_argument("--script-port", type=int, help="override the script port")
    p.add_argument("--gripper-port", type=int, help="override the Robotiq URCap port")
    p.add_argument("--inject", action="append", default=[], metavar="KIND[@T]",
                   help="fault at T s after start: protective_stop, estop, drop, silent "
                        "(repeatable; silent without @T = accept but never answer)")
    p.add_argument("--initial-q", type=float, nargs=6, default=list(HOME_Q), metavar="Q",
                   help="joint positions at start (rad)")
    p.add_argument("--step-hz", type=float, default=250.0, help="control loop rate")
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="robot seconds per wall-clock second (> 1: faster than real time)")
    p.add_argument("--max-lifetime-s", type=float, default=600.0,
                   help="exit after this long whatever happens")
    p.add_argument("--parent-pid", type=int, help="exit when this process is gone (the parent "
                                                 "process is always watched)")
    p.add_argument("--verbose", action="store_true", help="log every recipe and command")
    p.add_argument("--dump-script", metavar="FILE", help="write each uploaded program here")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run until dropped, orphaned or out of lifetime; 2 on bad options."""
    args = build_parser().parse_args(argv)
    base = args.port_base
    try:
        injections = [parse_injection(text) for text in args.inject]
    except ValueError as exc:
        print(exc, file=sys.stderr)
        return 2
    ports = [args.rtde_port or base + 4, args.dashboard_port or base - 1,
             args.script_port or base + 3, args.gripper_port or base + 33352]
    if any(not 0 < port < 65536 for port in ports) or args.step_hz <= 0 \
            or not 0 < args.time_scale <= 20:
        print("ports must be in 1..65535, --step-hz positive, --time-scale in (0, 20]",
              file=sys.stderr)
        return 2
    options = FakeOptions(rtde_port=ports[0], dashboard_port=ports[1], script_port=ports[2],
                          gripper_port=ports[3], step_hz=args.step_hz, time_scale=args.time_scale,
                          max_lifetime_s=args.max_lifetime_s, parent_pid=args.parent_pid,
                          injections=injections, verbose=args.verbose,
                          dump_script=args.dump_script)
    controller = FakeController(options, FakeRobot(q=args.initial_q, time_scale=args.time_scale))

    def ready() -> None:
        print(f"{READY_LINE} rtde={ports[0]} dashboard={ports[1]} script={ports[2]} "
              f"gripper={ports[3]}", flush=True)

    try:
        asyncio.run(controller.run(ready))
    except OSError as exc:
        print(f"fake UR: cannot listen: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
