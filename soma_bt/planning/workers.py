"""Parallel virtual-world rollouts: a pool of worker processes, one per core, each holding its
own pybullet virtual worlds.

Workers are started from a fork server (a clean process that has imported the simulator but
holds no pybullet client and no threads), so they are cheap to start and safe to start from a
process that logs to Rerun or runs its own simulator. Each job carries its `WorldSpec`; a
worker keeps the last few worlds it built (keyed by the spec's content hash), so consecutive
rollouts of one decision rebuild only the pieces. pybullet DIRECT is deterministic: a job gives
the same result in any worker and in-process.

With `n_workers=0` the pool runs the jobs in the calling process (same code, no processes).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import time
from collections import OrderedDict
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait

from soma_bt.planning.virtual_world import RolloutResult, Strike, VirtualWorld, WorldSpec

_PRELOAD = ["numpy", "pybullet", "soma_bt.planning.virtual_world"]
CACHE_WORLDS = 10   # virtual worlds a worker keeps (a decision's scene and its samples)


@dataclass(frozen=True)
class RolloutJob:
    """One rollout to run: the world it runs in, the strike, how to drive it, a label."""

    spec: WorldSpec
    strike: Strike
    mode: str = "line"
    max_time_s: float = 4.0
    tag: str = ""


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

    def run(self, job: RolloutJob) -> RolloutResult:
        """Run one job; a failure inside the simulator becomes a result with `error` set."""
        try:
            return self.get(job.spec).rollout(job.strike, job.mode, job.max_time_s, job.tag)
        except Exception as exc:  # a broken rollout must not kill the pool
            return RolloutResult(job.strike, [], 0.0, [], [], error=f"rollout failed: {exc!r}",
                                 tag=job.tag)

    def close(self) -> None:
        """Disconnect every world."""
        for world in self._worlds.values():
            world.close()
        self._worlds.clear()


def _worker_main(conn: Connection) -> None:
    """Worker loop: receive jobs, send results, stop on None."""
    cache = WorldCache()
    with contextlib.suppress(EOFError, KeyboardInterrupt):   # the pool went away: just stop
        while True:
            job = conn.recv()
            if job is None:
                break
            conn.send(cache.run(job))
    cache.close()
    conn.close()


class RolloutWorkers:
    """A process pool for rollouts (a context manager); see the module docstring."""

    def __init__(self, n_workers: int | None = None) -> None:
        n = (os.cpu_count() or 1) if n_workers is None else n_workers
        self.n_workers = max(0, int(n))
        self.rollouts = 0
        self.busy_s = 0.0
        self.fallback_reason: str | None = None
        self._held: dict[int, OrderedDict[str, None]] = {}
        self._local = WorldCache() if self.n_workers == 0 else None
        self._procs: list[mp.process.BaseProcess] = []
        self._conns: list[Connection] = []
        if self.n_workers:
            ctx = mp.get_context("forkserver")
            ctx.set_forkserver_preload(_PRELOAD)
            for _ in range(self.n_workers):
                ours, theirs = ctx.Pipe()
                proc = ctx.Process(target=_worker_main, args=(theirs,), daemon=True)
                proc.start()
                theirs.close()
                self._procs.append(proc)
                self._conns.append(ours)

    def __enter__(self) -> RolloutWorkers:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self, jobs: list[RolloutJob]) -> list[RolloutResult]:
        """Run the jobs (in parallel when there are workers); results in job order. If a
        worker process cannot run (e.g. a main script without the `__main__` guard that
        process pools need), the pool falls back to running in this process."""
        start = time.perf_counter()
        results: list[RolloutResult | None] = [None] * len(jobs)
        if self._local is None:
            try:
                self._run_parallel(jobs, results)
            except (EOFError, OSError) as exc:
                self.fallback_reason = f"rollout workers unavailable ({exc!r}); running serially"
                self.close()
                self._local = WorldCache()
        if self._local is not None:
            for i, job in enumerate(jobs):
                if results[i] is None:
                    results[i] = self._local.run(job)
        self.rollouts += len(jobs)
        self.busy_s += time.perf_counter() - start
        return [r for r in results if r is not None]

    def _run_parallel(self, jobs: list[RolloutJob], results: list[RolloutResult | None]) -> None:
        """Keep every worker busy; a free worker takes the next job whose world it already
        holds (so each sample world is built once), else the next job."""
        pending = list(enumerate(jobs))
        running: dict[Connection, int] = {}

        def give(conn: Connection) -> None:
            held = self._held.setdefault(id(conn), OrderedDict())
            pick = next((k for k, (_, job) in enumerate(pending) if job.spec.key in held), 0)
            i, job = pending.pop(pick)
            held[job.spec.key] = None
            held.move_to_end(job.spec.key)
            while len(held) > CACHE_WORLDS:
                held.popitem(last=False)
            conn.send(job)
            running[conn] = i

        for conn in self._conns:
            if pending:
                give(conn)
        while running:
            for conn in wait(list(running)):
                i = running.pop(conn)
                results[i] = conn.recv()
                if pending:
                    give(conn)

    def close(self) -> None:
        """Stop the workers (or drop the in-process worlds)."""
        if self._local is not None:
            self._local.close()
        for conn in self._conns:
            with contextlib.suppress(BrokenPipeError, OSError):   # the worker is already gone
                conn.send(None)
                conn.close()
        for proc in self._procs:
            proc.join(timeout=2.0)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=1.0)
        self._conns.clear()
        self._procs.clear()
        self._held.clear()
