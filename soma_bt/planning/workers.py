"""Parallel virtual-world rollouts: a pool of worker processes, one per core, each holding its
own pybullet virtual worlds.

Workers are started from a fork server (a clean process that has imported the simulator but
holds no pybullet client and no threads), so they are cheap to start and safe to start from a
process that logs to Rerun or runs its own simulator. Each job carries its `WorldSpec`; a
worker keeps the last few worlds it built (keyed by the spec's content hash), so consecutive
rollouts of one decision rebuild only the pieces. pybullet DIRECT is deterministic: a job gives
the same result in any worker and in-process. Workers start without the caller's main script
(`main_script_hidden`): a user's script without the `__main__` guard is not run again in them.

Jobs: `RolloutJob` (a scatter strike, `VirtualWorld.rollout`) and `PushJob` (a push,
`VirtualWorld.rollout_push`). With `n_workers=0` the pool runs the jobs in the calling process
(same code, no processes); with `inline=True` the calling process runs jobs too while the
workers run theirs (`width` = workers + 1 at once).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait

from soma_bt.planning.virtual_world import (
    Push,
    PushRolloutResult,
    RolloutResult,
    Strike,
    VirtualWorld,
    WorldSpec,
)
from soma_bt.processes import main_script_hidden

_PRELOAD = ["numpy", "pybullet", "soma_bt.planning.virtual_world"]
CACHE_WORLDS = 10   # virtual worlds a worker keeps (a decision's scene and its samples)
CRASH_PREFIX = "rollout failed: "   # the error of a rollout the simulator raised in


class RolloutCrash(RuntimeError):
    """Every rollout of a decision raised inside the simulator: a bug, not the scene's
    answer, so the planner says so instead of reporting that no strike or push exists."""


@dataclass(frozen=True)
class RolloutJob:
    """One rollout to run: the world it runs in, the strike, how to drive it, a label."""

    spec: WorldSpec
    strike: Strike
    mode: str = "line"
    max_time_s: float = 4.0
    tag: str = ""

    def run_in(self, world: VirtualWorld) -> RolloutResult:
        """The rollout in `world` (built from `spec`)."""
        return world.rollout(self.strike, self.mode, self.max_time_s, self.tag)

    def failed(self, error: str) -> RolloutResult:
        """The result of a rollout that could not run."""
        return RolloutResult(self.strike, [], 0.0, [], error=error, tag=self.tag)


@dataclass(frozen=True)
class PushJob:
    """One push rollout to run: the world it runs in and the push."""

    spec: WorldSpec
    push: Push

    def run_in(self, world: VirtualWorld) -> PushRolloutResult:
        """The push rollout in `world` (built from `spec`)."""
        return world.rollout_push(self.push)

    def failed(self, error: str) -> PushRolloutResult:
        """The result of a push rollout that could not run."""
        return PushRolloutResult(self.push, [], 0.0, [], [], error=error)


Job = RolloutJob | PushJob
Result = RolloutResult | PushRolloutResult


class WorldCache:
    """The last `capacity` virtual worlds built, by spec key (least recently used dropped)."""

    def __init__(self, capacity: int = CACHE_WORLDS) -> None:
        self.capacity = capacity
        self._worlds: OrderedDict[str, VirtualWorld] = OrderedDict()

    def get(self, spec: WorldSpec) -> VirtualWorld:
        """The world of `spec`, built on first use."""
        key = spec.key or spec.keyed().key
        world = self._worlds.get(key)
        if world is None:
            world = VirtualWorld(spec)
            self._worlds[key] = world
            while len(self._worlds) > self.capacity:
                self._worlds.popitem(last=False)[1].close()
        self._worlds.move_to_end(key)
        return world

    def holds(self, spec: WorldSpec) -> bool:
        """True when the world of `spec` is built."""
        return (spec.key or spec.keyed().key) in self._worlds

    def run(self, job: Job) -> Result:
        """Run one job; a failure inside the simulator becomes a result with `error` set."""
        try:
            return job.run_in(self.get(job.spec))
        except Exception as exc:  # a broken rollout must not kill the pool
            return job.failed(f"{CRASH_PREFIX}{exc!r}")

    def close(self) -> None:
        """Disconnect every world."""
        for world in self._worlds.values():
            world.close()
        self._worlds.clear()


def _worker_main(conn: Connection) -> None:
    """Worker loop: receive jobs, send results, stop on None."""
    cache = WorldCache()
    # The pool went away (its process stopped on a signal, or closed the pipe while this
    # worker was still rolling a job out: the result has no one to go to): just stop.
    with contextlib.suppress(EOFError, BrokenPipeError, ConnectionResetError,
                             KeyboardInterrupt):
        while True:
            job = conn.recv()
            if job is None:
                break
            conn.send(cache.run(job))
    cache.close()
    conn.close()


class RolloutWorkers:
    """A process pool for rollouts (a context manager); see the module docstring."""

    def __init__(self, n_workers: int | None = None, *, inline: bool = False) -> None:
        n = (os.cpu_count() or 1) if n_workers is None else n_workers
        self.n_workers = max(0, int(n))
        self.inline = inline
        self.rollouts = 0
        self.crashes: list[str] = []      # the errors of the rollouts that raised, in order
        self.busy_s = 0.0
        self.fallback_reason: str | None = None
        self._held: dict[int, OrderedDict[str, None]] = {}
        self._local = WorldCache() if inline or self.n_workers == 0 else None
        self._procs: list[mp.process.BaseProcess] = []
        self._conns: list[Connection] = []
        if self.n_workers:
            try:
                ctx = mp.get_context("forkserver")
                ctx.set_forkserver_preload(_PRELOAD)
                for _ in range(self.n_workers):
                    ours, theirs = ctx.Pipe()
                    proc = ctx.Process(target=_worker_main, args=(theirs,), daemon=True)
                    with main_script_hidden():
                        proc.start()
                    theirs.close()
                    self._procs.append(proc)
                    self._conns.append(ours)
            except (OSError, RuntimeError, ValueError) as exc:   # no worker processes here
                self._serial(f"rollout workers cannot start ({exc!r}); running serially")

    def __enter__(self) -> RolloutWorkers:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def width(self) -> int:
        """How many rollouts run at once."""
        return max(1, len(self._conns) + int(self.inline))

    def run(self, jobs: Sequence[Job]) -> list[Result]:
        """Run the jobs (in parallel when there are workers); results in job order. If a
        worker process cannot run, the pool falls back to running in this process."""
        start = time.perf_counter()
        results: list[Result | None] = [None] * len(jobs)
        if self._conns:
            try:
                self._run_parallel(jobs, results)
            except (EOFError, OSError) as exc:
                self._serial(f"rollout workers unavailable ({exc!r}); running serially")
        if any(r is None for r in results):
            local = self._local if self._local is not None else self._serial(None)
            for i, job in enumerate(jobs):
                if results[i] is None:
                    results[i] = local.run(job)
        out = [r for r in results if r is not None]
        self.rollouts += len(jobs)
        self.crashes += [r.error for r in out if r.error and r.error.startswith(CRASH_PREFIX)]
        self.busy_s += time.perf_counter() - start
        return out

    def mark(self) -> tuple[int, int]:
        """Where the pool stands (rollouts, crashes), for `raise_if_all_crashed`."""
        return self.rollouts, len(self.crashes)

    def raise_if_all_crashed(self, since: tuple[int, int]) -> None:
        """Raise RolloutCrash when every rollout since `since` (a `mark`) raised."""
        n = self.rollouts - since[0]
        crashed = self.crashes[since[1]:]
        if n and len(crashed) == n:
            raise RolloutCrash(f"all {n} virtual-world rollouts of the decision raised in the "
                               f"simulator (a bug, not the scene): {crashed[0]}")

    def _serial(self, reason: str | None) -> WorldCache:
        """Stop the workers and run in this process from now on (noting why)."""
        if reason is not None:
            self.fallback_reason = reason
        self.close()
        self._local = WorldCache()
        return self._local

    def _run_parallel(self, jobs: Sequence[Job], results: list[Result | None]) -> None:
        """Keep every worker (and, inline, this process) busy; a free worker takes the next
        job whose world it already holds (so each sample world is built once), else the next
        job."""
        pending = list(enumerate(jobs))
        running: dict[Connection, int] = {}

        def take(held: Callable[[WorldSpec], bool]) -> tuple[int, Job]:
            return pending.pop(next((k for k, (_, job) in enumerate(pending)
                                     if held(job.spec)), 0))

        def give(conn: Connection) -> None:
            held = self._held.setdefault(id(conn), OrderedDict())
            i, job = take(lambda spec: spec.key in held)
            held[job.spec.key] = None
            held.move_to_end(job.spec.key)
            while len(held) > CACHE_WORLDS:
                held.popitem(last=False)
            conn.send(job)
            running[conn] = i

        for conn in self._conns:
            if pending:
                give(conn)
        local = self._local if self.inline else None
        while running or pending:
            if pending and local is not None:    # this process's share, between the workers'
                i, job = take(local.holds)
                results[i] = local.run(job)
                ready = wait(list(running), timeout=0)
            else:
                ready = wait(list(running))
            for conn in ready:
                i = running.pop(conn)
                results[i] = conn.recv()
                if pending:
                    give(conn)

    def close(self) -> None:
        """Stop the workers (and drop the in-process worlds)."""
        if self._local is not None:
            self._local.close()
        for conn in self._conns:
            with contextlib.suppress(BrokenPipeError, OSError):   # the worker is already gone
                conn.send(None)
            conn.close()                                          # its end, in any case
        for proc in self._procs:
            proc.join(timeout=2.0)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=1.0)
        self._conns.clear()
        self._procs.clear()
        self._held.clear()
