"""The task context every soma_bt leaf is built with: the cell, the estimated physical
parameters, the run's counters and times, and the sinks that hear about what happens.

One `TaskContext` serves one tree. Leaves get it through their constructor (the node registry
binds it), never through a global; the run summary and the telemetry read the same object, so
the counters accumulate in exactly one place.
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import MISSING, dataclass, field, fields
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from py_trees.ports_utils import strip_trailing_uuid4

from soma_bt.cell.base import Cell
from soma_bt.cell.config import CellConfig
from soma_bt.cell.paths import MAX_PUSH_LENGTH_M
from soma_bt.physics.params import PhysicalParams, nominal_params

if TYPE_CHECKING:                      # the planners and vision load only when a leaf runs
    from soma_bt.planning.push import PushDecision
    from soma_bt.vision.scene import Scene

LOGGER = logging.getLogger("soma_bt.behaviours")
HIDING_REACH_M = MAX_PUSH_LENGTH_M  # how far from its last seen spot a pushed piece may hide


@dataclass
class RunStats:
    """Counters and times of one run (what the run summary's `counts` and `times` read).

    `perception_s` and `planning_s` are wall-clock seconds; `pick_place_robot_s` is the robot
    time spent in pick-and-place motions (excluded from the singulation time).
    """

    scatters: int = 0
    pushes: int = 0
    picks: int = 0
    perceptions: int = 0
    ticks: int = 0
    perception_s: float = 0.0
    planning_s: float = 0.0
    pick_place_robot_s: float = 0.0

    @property
    def compute_s(self) -> float:
        """Wall-clock seconds of perception and planning."""
        return self.perception_s + self.planning_s

    def counts(self) -> dict[str, int]:
        """The summary's `counts` object."""
        return {"scatters": self.scatters, "pushes": self.pushes, "picks": self.picks,
                "perceptions": self.perceptions, "ticks": self.ticks}

    def times(self, robot_s: float) -> dict[str, float]:
        """The summary's `times` object, given the robot's moving time."""
        compute = self.compute_s
        singulation = max(robot_s - self.pick_place_robot_s, 0.0) + compute
        return {"singulation_s": round(singulation, 4), "robot_s": round(robot_s, 4),
                "compute_s": round(compute, 4), "total_s": round(robot_s + compute, 4)}


@dataclass
class Event:
    """Something a leaf did: `kind` (e.g. "frame", "scene", "scatter_plan", "action"), the
    leaf's name, a one-line message and the data (frames, scenes, plans)."""

    kind: str
    source: str
    message: str = ""
    data: dict[str, Any] = field(default_factory=dict)


class EventSink(Protocol):
    """Anything that wants to hear about events (the Rerun recorder, the progress line)."""

    def on_event(self, event: Event) -> None:
        """Handle one event; must not raise."""
        ...


_UUID = re.compile(r"_[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}")


def clean_name(name: str) -> str:
    """A dotted node name without the uuid suffixes py_trees' XML parser gives its nodes."""
    return ".".join(p for p in (_UUID.sub("", strip_trailing_uuid4(part))
                                for part in name.split(".")) if p)


_ACROSS_RUNS = ("stats", "sinks", "errors")   # TaskContext records kept over the tree's runs


@dataclass
class TaskContext:
    """What the soma_bt leaves share: see the module docstring.

    `expected` lists the piece letters the task must pick (a task specification, not a
    measurement); when None, the task is done once every piece ever perceived is picked.
    `hsv` optionally overrides the vision's colour thresholds.

    What the looks so far say (kept by Perceive and the picking leaf through `looked` and
    `placed_piece`): `seen`, every letter ever perceived; `unseen_looks`, per letter seen
    before, how many looks in a row have missed it; `last_cubes`, the cubes last seen of each
    piece (those missed by no look since are the last look's: see `covered`); `placed`, the letters
    placed in the bin and not seen since; `placed_since_look`, those placed since the last look
    (one of them may have lain on a piece that look missed); `back_on_table`, letters recorded
    as picked that a later look saw on the table again (the grasp slipped): they are not
    picked.

    What the picking leaf keeps (`pick_started`, `give_up`): `pick_attempts`, per letter, how
    many picks of it have been started in this run (each failed grasp, refused place or pick a
    later look undid uses one); `given_up`, the letters whose attempts ran out, each with the
    error that said so; `tilted_last_look`, letters whose last attempt failed while they stood
    on their edges, waiting for one more look (with that attempt's error), and
    `attempts_renewed`, those whose count that look started again (once per piece).

    What the tilted-piece leaf keeps (`PlanTiltedPush`): `tilted_pushes`, per letter, how many
    pushes it has planned to give that tilted piece room; `left_tilted`, the letters it is done
    with (pushes used up, or none found): they are picked as they lie. Likewise for pieces
    resting on something unseen (`PlanPushOffUnseen`): `unseen_pushes` and `left_on_unseen`;
    and for pieces beside spots where a missing piece may hide (`PlanPushFromHidden`):
    `hidden_pushes` and `left_by_hidden`, and `waiting_by_hidden`, those whose pick it put off
    until the next push, each with the number of pushes made then (`pick_waits`).

    What the push leaf keeps (`PlanPush`): `failed_push`, the last push decision that found
    nothing, as (scene, picked letters, `PushDecision`), so that `PlanPush unpredicted="true"`
    on the same scene and picks takes its push from that decision instead of planning again.
    """

    cell: Cell
    params: PhysicalParams | None = None
    hsv: dict | None = None
    expected: list[str] | None = None
    stats: RunStats = field(default_factory=RunStats)
    sinks: list[EventSink] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    seen: set[str] = field(default_factory=set)
    unseen_looks: dict[str, int] = field(default_factory=dict)
    placed: list[str] = field(default_factory=list)
    placed_since_look: list[str] = field(default_factory=list)
    back_on_table: set[str] = field(default_factory=set)
    pick_attempts: dict[str, int] = field(default_factory=dict)
    given_up: dict[str, str] = field(default_factory=dict)
    tilted_last_look: dict[str, str] = field(default_factory=dict)
    attempts_renewed: set[str] = field(default_factory=set)
    last_cubes: dict[str, np.ndarray] = field(default_factory=dict)
    tilted_pushes: dict[str, int] = field(default_factory=dict)
    left_tilted: set[str] = field(default_factory=set)
    unseen_pushes: dict[str, int] = field(default_factory=dict)
    left_on_unseen: set[str] = field(default_factory=set)
    hidden_pushes: dict[str, int] = field(default_factory=dict)
    left_by_hidden: set[str] = field(default_factory=set)
    waiting_by_hidden: dict[str, int] = field(default_factory=dict)
    # a factory, so that `new_run` forgets it too
    failed_push: tuple[Scene, tuple[str, ...], PushDecision] | None = field(
        default_factory=lambda: None)

    def __post_init__(self) -> None:
        if self.params is None:
            self.params = nominal_params(self.cell.config)

    @property
    def cfg(self) -> CellConfig:
        """The cell's configuration."""
        return self.cell.config

    def new_run(self) -> None:
        """Forget what the last run of the tree learned, for a tree started again after it
        finished: every record above with a default (looks, pick attempts, given-up and tilted
        pieces) starts empty; `stats`, `sinks` and `errors` add up over the runs, and the
        task's settings (cell, params, hsv, expected) stay."""
        for f in fields(self):
            if f.default_factory is not MISSING and f.name not in _ACROSS_RUNS:
                setattr(self, f.name, f.default_factory())

    def emit(self, kind: str, source: str, message: str = "", **data: Any) -> None:
        """Tell every sink about an event. A failing sink is logged, never fatal: telemetry
        must not stop the robot."""
        event = Event(kind, source, message, data)
        for sink in self.sinks:
            try:
                sink.on_event(event)
            except Exception:  # noqa: BLE001
                LOGGER.exception("event sink %r failed on %s", sink, kind)

    def error(self, source: str, message: str) -> None:
        """Record an error (it goes to the summary and to the sinks as an "error" event);
        `source`, a node's name, is recorded without the parser's uuids."""
        self.errors.append(f"{clean_name(source)}: {message}")
        self.emit("error", source, message)

    def required_letters(self) -> set[str]:
        """The pieces the task must pick: `expected`, else every piece perceived so far."""
        return set(self.expected) if self.expected is not None else set(self.seen)

    def looked(self, letters: Iterable[str],
               cubes_m: Mapping[str, np.ndarray] | None = None) -> list[str]:
        """Book one look that saw `letters` (with their perceived cube centres (N, 3), when
        given: `last_cubes` keeps each piece's last seen cubes). Returns the placed letters it
        saw on the table again: from now on they are not picked (`confirmed` leaves them out)."""
        now = set(letters)
        for k in now & set(cubes_m or {}):
            self.last_cubes[k] = np.asarray(cubes_m[k], float).reshape(-1, 3)
        for k in self.seen - now:
            self.unseen_looks[k] = self.unseen_looks.get(k, 0) + 1
        for k in now:
            self.unseen_looks[k] = 0
        self.seen |= now
        self.placed_since_look = []
        back = [k for k in self.placed if k in now]
        for k in back:
            self.placed.remove(k)
            self.back_on_table.add(k)
            self.stats.picks -= 1
        return back

    def placed_piece(self, letter: str) -> None:
        """Book a piece placed in the bin (the picking leaf has just counted the pick)."""
        self.placed.append(letter)
        self.placed_since_look.append(letter)
        self.back_on_table.discard(letter)

    def pick_started(self, letter: str) -> int:
        """Book one more pick attempt at `letter`; returns its number (1 for the first)."""
        self.pick_attempts[letter] = self.pick_attempts.get(letter, 0) + 1
        return self.pick_attempts[letter]

    def pick_halted(self, letter: str) -> None:
        """Give back the attempt at `letter` a halted pick had booked."""
        self.pick_attempts[letter] = max(0, self.pick_attempts.get(letter, 0) - 1)

    def give_up(self, letter: str, message: str) -> None:
        """Book `letter` as given up (its pick attempts ran out) with the error saying so."""
        self.given_up[letter] = message

    def confirmed(self, picked: Iterable[str]) -> list[str]:
        """The picked letters without those seen back on the table since."""
        return [k for k in picked if k not in self.back_on_table]

    def covered(self, letter: str) -> bool:
        """Whether a piece the last look missed may lie hidden under the pieces it saw:
        a cube seen now stands above the spot of one of its last seen cubes (within 0.6 cube
        across, at least half a cube higher), as when a push tips a piece onto another; or a
        piece seen now rests on something unseen (`vision.scene.resting_on_unseen`), or a
        cube seen now overhangs room for a piece (`vision.scene.overhangs`), within
        HIDING_REACH_M of its last seen cubes (a push moves a piece at most that far): a push
        can drive a piece under others, as A under P, T and B in pure_push seven-e, or under
        the bar of a T standing on its stem (the same in the reality of seed 1 at gap 0.2 on
        the wider workspace)."""
        last = self.last_cubes.get(letter)
        seen_now = {k: c for k, c in self.last_cubes.items() if self.unseen_looks.get(k) == 0}
        if last is None or not seen_now:
            return False
        size = self.cfg.task.cube_size_m

        def across(now: np.ndarray) -> np.ndarray:       # [last cube, cube seen now]
            return np.linalg.norm(now[None, :, :2] - last[:, None, :2], axis=2)

        now = np.vstack(list(seen_now.values()))
        if np.any((across(now) < 0.6 * size) & (now[None, :, 2] > last[:, None, 2] + 0.5 * size)):
            return True
        from soma_bt.vision.scene import overhangs, resting_on_unseen  # loaded when a tree runs

        if any(np.any(across(seen_now[k]) < HIDING_REACH_M)
               for k in resting_on_unseen(seen_now, size)):
            return True
        room = overhangs(seen_now, size)
        return bool(len(room)) and bool(np.any(across(room) < HIDING_REACH_M))

    def hidden_spots(self, scene: Scene, picked: Iterable[str]) -> np.ndarray:
        """Where the pieces the task still needs that the last look missed (seen before, not
        picked) may lie hidden: the spots of `scene`, that look's, within HIDING_REACH_M of
        their last seen cubes where a cube could lie that its frame shows nothing of
        (`Scene.hidden_spots`; `scene` with every piece it saw, picked ones too: nothing hides
        inside them). Cube centres (K, 3); none when no such piece is missing. Its time counts
        as perception."""
        left = self.required_letters() - set(self.confirmed(picked))
        near = [self.last_cubes[k][:, :2] for k in sorted(left)
                if self.unseen_looks.get(k, 0) >= 1 and k in self.last_cubes]
        if not near:
            return np.zeros((0, 3))
        with self.timed("perception"):                  # it reads the frame's depth
            return scene.hidden_spots(np.vstack(near), HIDING_REACH_M)

    def pick_waits(self, letter: str) -> bool:
        """Whether the pick of `letter` waits for a push: `PlanPushFromHidden` put it off and
        no push has been made since (`waiting_by_hidden`)."""
        return self.waiting_by_hidden.get(letter) == self.stats.pushes

    def missing(self, picked: Iterable[str], looks: int) -> list[str]:
        """Pieces the task needs, not picked, seen before and missed by the last `looks` looks
        in a row (a piece hidden from the first look on is not missing: it was never seen;
        nor is one another piece may cover now: `covered`)."""
        left = self.required_letters() - set(self.confirmed(picked))
        return sorted(k for k in left if self.unseen_looks.get(k, 0) >= max(1, looks)
                      and not self.covered(k))

    def outside_workspace(self, picked: Iterable[str]) -> dict[str, np.ndarray]:
        """Pieces the task needs, not picked, that the last look saw with their centre (the
        mean of their perceived cubes) outside the cell's workspace rectangle, where the run
        summary's `lost` counts a piece (DESIGN §5) unless it is picked later, though the
        camera still sees it. Letter -> perceived centre (x, y), m."""
        lo = np.asarray(self.cfg.workspace.min_m, float)
        hi = np.asarray(self.cfg.workspace.max_m, float)
        left = self.required_letters() - set(self.confirmed(picked))
        out = {}
        for k in sorted(left):
            cubes = self.last_cubes.get(k)
            if cubes is None or self.unseen_looks.get(k, 0) != 0:
                continue
            centre = cubes[:, :2].mean(axis=0)
            if np.any(centre < lo) or np.any(centre > hi):
                out[k] = centre
        return out

    @contextmanager
    def timed(self, what: str) -> Iterator[None]:
        """Add the wall time of the block to `perception_s` or `planning_s`."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            dt = time.perf_counter() - t0
            if what == "perception":
                self.stats.perception_s += dt
            else:
                self.stats.planning_s += dt
