"""Tree overhead per tick: the executive's own cost, without and with Rerun logging.

Runs a shipped tree on a backend twice, once without telemetry and once with the Rerun
recorder (camera images included), and measures each tick's wall time minus the time spent
inside the cell (motions, captures: a timing proxy wraps it) and inside perception and planning
(the task context's compute time). What is left is the tree: traversal, leaves' own code,
blackboard, and (second pass) the telemetry. Prints medians and 95th percentiles.
Targets: median <= 1 ms without logging, <= 10 ms with Rerun logging.

    .venv/bin/python benchmarks/tree_overhead.py [--tree hybrid] [--formation three-a]
        [--backend sim|dry-run] [--max-ticks 600]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import py_trees
from py_trees.common import Status

from soma_bt.behaviours.context import TaskContext
from soma_bt.cell.base import Cell
from soma_bt.run import RunOptions, make_cell, prepare
from soma_bt.telemetry.recording import Recorder, TreeLogger
from soma_bt.trees.loader import build_tree


class TimedMotion:
    """A motion whose polls are timed into the proxy's clock."""

    def __init__(self, motion: Any, proxy: TimedCell) -> None:
        self._motion, self._proxy = motion, proxy

    def poll(self) -> Any:
        return self._proxy.timed(self._motion.poll)

    def cancel(self) -> None:
        self._proxy.timed(self._motion.cancel)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._motion, name)


class TimedCell:
    """Wraps a cell: wall time inside its methods and its motions' polls accumulates in
    `inside_s`."""

    def __init__(self, cell: Cell) -> None:
        self._cell = cell
        self.inside_s = 0.0

    def timed(self, fn: Any, *args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            self.inside_s += time.perf_counter() - t0

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._cell, name)
        if not callable(attr):
            return attr

        def call(*args: Any, **kwargs: Any) -> Any:
            out = self.timed(attr, *args, **kwargs)
            return TimedMotion(out, self) if hasattr(out, "poll") else out
        return call

    @property
    def robot_time_s(self) -> float:
        return self._cell.robot_time_s


def measure(options: RunOptions, record: bool, max_ticks: int) -> tuple[list[float], str, int]:
    """Per-tick overheads (s) of one run, the final status and the ticks run."""
    inputs = prepare(options)
    raw = make_cell(options.backend, inputs, options.seed)
    cell = TimedCell(raw)
    ctx = TaskContext(cell, params=inputs.params, expected=inputs.formation.letters)  # type: ignore[arg-type]
    py_trees.blackboard.Blackboard.clear()
    root = build_tree(inputs.tree_file, ctx)
    tree = py_trees.trees.BehaviourTree(root)
    recorder = logger = None
    tmp = tempfile.TemporaryDirectory()
    if record:
        recorder = Recorder(Path(tmp.name) / "bench.rrd", inputs.cfg, images=True)
        ctx.sinks.append(recorder)
        logger = TreeLogger(recorder, root)
        tree.visitors.append(logger.visitor)
    overheads = []
    try:
        for tick in range(1, max_ticks + 1):
            inside0, compute0 = cell.inside_s, ctx.stats.compute_s
            t0 = time.perf_counter()
            tree.tick()
            if logger is not None and recorder is not None:
                logger.after_tick(tick, raw.robot_time_s)
                recorder.log_tcp(cell.tcp_position())
                recorder.log_stats(ctx.stats, raw.robot_time_s)
            wall = time.perf_counter() - t0
            overheads.append(wall - (cell.inside_s - inside0) - (ctx.stats.compute_s - compute0))
            if root.status in (Status.SUCCESS, Status.FAILURE):
                break
    finally:
        if root.status == Status.RUNNING:
            root.stop(Status.INVALID)
        if recorder is not None:
            recorder.close()
        raw.close()
        tmp.cleanup()
    return overheads, root.status.value, len(overheads)


def report(name: str, values: list[float]) -> str:
    ms = sorted(v * 1000 for v in values)
    p95 = ms[min(len(ms) - 1, int(0.95 * len(ms)))]
    return (f"{name:28s} median {statistics.median(ms):7.3f} ms   p95 {p95:7.3f} ms   "
            f"max {ms[-1]:8.3f} ms   ({len(ms)} ticks)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tree", default="hybrid")
    parser.add_argument("--formation", default="three-a")
    parser.add_argument("--backend", default="sim", choices=("sim", "dry-run"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-ticks", type=int, default=600)
    args = parser.parse_args()
    options = RunOptions(tree=args.tree, formation=args.formation, backend=args.backend,
                         seed=args.seed, gap=0.0, progress=False)
    plain, status_a, _ = measure(options, False, args.max_ticks)
    logged, status_b, _ = measure(options, True, args.max_ticks)
    print(f"tree {args.tree}, formation {args.formation}, backend {args.backend} "
          f"(runs ended {status_a} / {status_b})")
    print(report("without logging", plain) + "   target <= 1 ms")
    print(report("with Rerun (images)", logged) + "   target <= 10 ms")


if __name__ == "__main__":
    main()
