"""Test doubles for the behaviour, tree, telemetry and run tests (imported by them), with tests
of the doubles themselves.

`FakeCell` implements the Cell protocol over a toy table: pieces are points, motions last a few
polls, a push moves the piece nearest its start, a strike spreads the pieces, pick + place
remove one. `install_fakes` swaps vision and the planners for toy versions over that table
(tests only: the shipped code never sees these).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from itertools import combinations
from types import SimpleNamespace

import numpy as np
import py_trees
import pytest

from soma_bt.cell.base import MotionStatus
from soma_bt.cell.config import CellConfig
from soma_bt.cell.frame import Frame
from soma_bt.cell.paths import PUSH_HEIGHT_M
from soma_bt.cell.safety import SafetyEnvelope, SafetyError
from soma_bt.planning.plans import PickPlan, PushPlan, ScatterPlan
from soma_bt.vision.scene import Contact, Scene

PIECE_SIZE_M = 0.05   # a toy piece is a 5 cm disc
CUBE_M = 0.025        # ... one cube high: on the table at z = CUBE_M / 2, perched on one above


@dataclass
class FakePiece:
    """A perceived toy piece (stands in for vision's ScenePiece inside a real Scene)."""

    letter: str
    position_m: np.ndarray
    mask: np.ndarray = field(default_factory=lambda: np.zeros((8, 8), bool))
    contours: list = field(default_factory=list)
    explained: float = 1.0  # share of its depth the pose explains (vision's PiecePose)
    tilted_pose: SimpleNamespace | None = None  # vision's free fit of a tilted piece

    @property
    def centroid_m(self) -> np.ndarray:
        """Centroid of the visible surface: the position."""
        return np.asarray(self.position_m, float)

    @property
    def pose(self) -> SimpleNamespace:
        """The toy piece's pose: one cube at its position."""
        return SimpleNamespace(cube_centres_m=np.asarray(self.position_m, float).reshape(1, 3),
                               explained=self.explained, cube_size_m=CUBE_M)

    @property
    def fitted_pose(self) -> SimpleNamespace:
        """The free fit when there is one, else the pose (as vision's ScenePiece)."""
        return self.pose if self.tilted_pose is None else self.tilted_pose

    def block(self) -> dict:
        """The piece as one cube (BLOCK form)."""
        return {"piece": self.letter, "quaternion": [0.0, 0.0, 0.0, 1.0],
                "cubes": [self.position_m.tolist()]}


def perceive_positions(positions: dict[str, np.ndarray], frame: Frame | None = None,
                       clearance_m: float = 0.02, tilted: set[str] | frozenset = frozenset()
                       ) -> Scene:
    """Clusters and isolated pieces of toy pieces at these positions; the `tilted` ones are
    perceived standing on edges (their poses explain 0.3 of their depth). A piece under a
    higher one (their centres closer across than a piece's radius) is out of view."""
    positions = {k: p for k, p in positions.items()
                 if not any(np.linalg.norm(q[:2] - p[:2]) < PIECE_SIZE_M / 2 and q[2] > p[2]
                            for j, q in positions.items() if j != k)}
    letters = sorted(positions)
    parent = {k: k for k in letters}

    def root(k: str) -> str:
        while parent[k] != k:
            k = parent[k]
        return k

    contacts = []
    for a, b in combinations(letters, 2):
        gap = np.linalg.norm(positions[a][:2] - positions[b][:2]) - PIECE_SIZE_M
        if gap < clearance_m:
            parent[root(a)] = root(b)
            centre = (np.asarray(positions[a]) + np.asarray(positions[b])) / 2
            contacts.append(Contact(pair=(a, b), region=None, region_centre_m=centre,
                                    arrow=None))
    groups: dict[str, list[str]] = {}
    for k in letters:
        groups.setdefault(root(k), []).append(k)
    clusters = sorted((g for g in groups.values() if len(g) > 1), key=len, reverse=True)
    isolated = sorted(g[0] for g in groups.values() if len(g) == 1)
    pieces = [FakePiece(k, np.asarray(positions[k], float), explained=0.3 if k in tilted else 1.0)
              for k in letters]
    return Scene(frame=frame, pieces=pieces, contacts=contacts, clusters=clusters,  # type: ignore
                 isolated=isolated, missing=[], grid=None, radius_cells=0.0,
                 clearance_m=clearance_m)


class FakeMotion:
    """A motion lasting `polls` polls of 0.1 s robot time each: its first half in the step
    "<kind>: approach", the rest in "<kind>: work"."""

    def __init__(self, cell: FakeCell, kind: str, polls: int, effect=None,
                 fail: str | None = None, target: np.ndarray | None = None,
                 refuse: str | None = None) -> None:
        self.cell, self.kind, self.left, self.effect, self.fail = cell, kind, polls, effect, fail
        self.target = target
        self.refuse = refuse                # FAILED at the first poll, nothing moved
        self.refused = False
        self.error: str | None = None
        self.result: dict = {}
        self.status = MotionStatus.RUNNING
        self._polls = polls

    @property
    def step(self) -> str | None:
        if self.status is not MotionStatus.RUNNING:
            return None
        return f"{self.kind}: " + ("approach" if self.left > self._polls / 2 else "work")

    def poll(self) -> MotionStatus:
        if self.status is not MotionStatus.RUNNING:
            return self.status
        if self.refuse is not None:
            self.status, self.error, self.refused = MotionStatus.FAILED, self.refuse, True
            return self.status
        if self.cell.interrupt_on == self.kind:
            raise KeyboardInterrupt
        self.cell.robot_time += 0.1
        self.left -= 1
        if self.left <= 0:
            if self.fail:
                self.status, self.error = MotionStatus.FAILED, self.fail
            else:
                if self.effect is not None:
                    self.effect()
                if self.target is not None:
                    self.cell.tcp = np.asarray(self.target, float)
                self.status = MotionStatus.SUCCEEDED
        return self.status

    def cancel(self) -> None:
        if self.status is MotionStatus.RUNNING:
            self.status, self.error = MotionStatus.FAILED, "cancelled"
            self.cell.cancelled.append(self.kind)


class FakeCell:
    """A toy Cell (see the module docstring)."""

    backend = "fake"

    def __init__(self, positions: dict[str, tuple[float, ...]], polls: int = 3,
                 fail: dict[str, str] | None = None, tilted: set[str] | None = None,
                 refuse: dict[str, str] | None = None) -> None:
        self.config = CellConfig()
        self.envelope = SafetyEnvelope.from_config(self.config)
        self.positions = {k: np.array([*p[:2], p[2] if len(p) > 2 else CUBE_M / 2])
                          for k, p in positions.items()}   # (x, y) on the table, or (x, y, z)
        self.held_at: dict[str, np.ndarray] = {}   # letter -> where it was when grasped
        self.polls = polls
        self.fail = fail or {}
        self.refuse = refuse or {}           # kind -> why the backend refuses such a motion
        self.robot_time = 0.0
        self.tilted = set(tilted or ())      # pieces standing on edges (a push does not fix it)
        self.tcp = np.array(self.config.scan.tcp_position_m, float)
        self.held: str | None = None
        self.picked: list[str] = []
        self.cancelled: list[str] = []
        self.calls: list[str] = []
        self.scatter_options: list = []      # the ScatterOptions each plan_scatter call got
        self.interrupt_on: str | None = None
        self.no_push_from_hidden = False     # the toy planner finds no push away from hidden
        self.closed = False

    @property
    def robot_time_s(self) -> float:
        return self.robot_time

    def capture(self) -> Frame:
        self.calls.append("capture")
        k = self.config.intrinsics()
        return Frame(np.zeros((8, 8, 3), np.uint8), np.full((8, 8), 0.4, np.float32), k,
                     self.config.scan_tcp_pose(), self.robot_time)

    def tcp_position(self) -> np.ndarray:
        return self.tcp.copy()

    def _motion(self, kind: str, effect=None, target=None) -> FakeMotion:
        self.calls.append(kind)
        return FakeMotion(self, kind, self.polls, effect, self.fail.get(kind), target,
                          self.refuse.get(kind))

    def move_to_scan(self) -> FakeMotion:
        return self._motion("scan", target=self.config.scan.tcp_position_m)

    def move_home(self) -> FakeMotion:
        return self._motion("home", target=self.config.scan.tcp_position_m)

    def strike(self, contact_point_m, direction, speed_mps) -> FakeMotion:
        self.envelope.check_strike([np.asarray(contact_point_m, float)], speed_mps, 1.0)

        def spread() -> None:
            # apart, and kept 3 cm inside the workspace, as a planned strike keeps its pieces
            # (scatter_once counts a piece outside it lost: NoneMissing in_workspace)
            centre = np.mean(list(self.positions.values()), axis=0)
            lo = np.asarray(self.config.workspace.min_m) + 0.03
            hi = np.asarray(self.config.workspace.max_m) - 0.03
            for k, p in self.positions.items():
                q = centre + (p - centre) * 4.0
                q[:2] = np.clip(q[:2], lo, hi)
                self.positions[k] = q
        return self._motion("strike", spread)

    def push(self, start_m, end_m, speed_mps, tip_height_m=PUSH_HEIGHT_M) -> FakeMotion:
        start, end = np.asarray(start_m, float), np.asarray(end_m, float)
        self.envelope.check_move([start, end], speed_mps, 1.0, "push")

        def move() -> None:
            k = min(self.positions, key=lambda k: np.linalg.norm(self.positions[k] - start))
            self.positions[k] = self.positions[k] + (end - start) * [1.0, 1.0, 0.0]
            if not any(np.linalg.norm(q[:2] - self.positions[k][:2]) < PIECE_SIZE_M
                       for j, q in self.positions.items() if j != k):
                self.positions[k][2] = CUBE_M / 2           # off what it lay on: on the table
        return self._motion("push", move, end)

    def pick(self, piece, grasp_m, yaw_rad, opening_m) -> FakeMotion:
        self.envelope.check_points([np.asarray(grasp_m, float)], "pick")

        def grasp() -> None:
            self.held = piece
            if piece in self.positions:
                self.held_at[piece] = self.positions[piece].copy()
        return self._motion("pick", grasp, grasp_m)

    def place(self) -> FakeMotion:
        def release() -> None:
            self.positions.pop(self.held, None)
            self.picked.append(self.held)
            self.held = None
        return self._motion("place", release)

    def stop(self) -> None:
        self.calls.append("stop")

    def close(self) -> None:
        self.closed = True


# --- toy vision and planners ------------------------------------------------------------------

def toy_functions(cell: FakeCell) -> dict[tuple[str, str], object]:
    """(module, name) -> toy replacement, reading the fake cell's table (tests only)."""

    def perceive(frame, cfg, hsv=None):
        return perceive_positions(dict(cell.positions), frame, tilted=cell.tilted)

    def tilted_room_m(scene, letter):
        at = next(p.position_m for p in scene.pieces if p.letter == letter)
        return min((float(np.linalg.norm(p.position_m[:2] - at[:2])) - PIECE_SIZE_M
                    for p in scene.pieces if p.letter != letter), default=np.inf)

    def plan_tilted_push(scene, letter, cfg, options=None):
        at = next(p.position_m for p in scene.pieces if p.letter == letter)
        near = min((p for p in scene.pieces if p.letter != letter),
                   key=lambda p: np.linalg.norm(p.position_m[:2] - at[:2]))
        d = at - near.position_m
        d = d / max(np.linalg.norm(d), 1e-9)
        return PushPlan(pair=(letter, near.letter), pushed=letter, start_m=at,
                        end_m=at + d * 0.04, speed_mps=0.1)

    def plan_push_off_unseen(scene, letter, cfg, options=None):
        at = next(p.position_m for p in scene.pieces if p.letter == letter)
        return PushPlan(pair=(letter, "?"), pushed=letter, start_m=at,
                        end_m=at + np.array([0.08, 0.0, 0.0]), speed_mps=0.1)

    def hidden_spots(frame, cubes_m, size_m, near_xy_m, reach_m, **kwargs):
        # the toy pieces the last toy look hid (under a higher one) near those points
        near = np.asarray(near_xy_m, float).reshape(-1, 2)
        spots = [np.asarray(p, float) for k, p in cell.positions.items() if k not in cubes_m
                 and np.linalg.norm(near - np.asarray(p)[:2], axis=1).min() <= reach_m]
        return np.array(spots).reshape(-1, 3)

    def hidden_room_m(scene, letter, spots_m):
        at = next(p.position_m for p in scene.pieces if p.letter == letter)
        return min((float(np.linalg.norm(s[:2] - at[:2])) - PIECE_SIZE_M for s in spots_m),
                   default=np.inf)

    def plan_push_from_hidden(scene, letter, spots_m, cfg, options=None):
        at = next(p.position_m for p in scene.pieces if p.letter == letter)
        if cell.no_push_from_hidden:
            return None
        spot = min(spots_m, key=lambda s: np.linalg.norm(s[:2] - at[:2]))
        d = np.array([*(at[:2] - spot[:2]), 0.0])
        d = d / max(np.linalg.norm(d), 1e-9)
        return PushPlan(pair=(letter, "?"), pushed=letter, start_m=at, end_m=at + d * 0.08,
                        speed_mps=0.1)

    def plan_scatter(scene, cfg, params, tcp_position_m, options=None):
        cell.scatter_options.append(options)
        centre = np.mean([p.position_m for p in scene.pieces], axis=0)
        return ScatterPlan(piece=scene.pieces[0].letter, contact_point_m=centre,
                           direction=np.array([0.0, 1.0, 0.0]), speed_mps=0.8,
                           predicted_min_gap_m=0.03, rollouts=4,
                           predicted_blocks=[p.block() for p in scene.pieces],
                           predicted_groups=[[p.letter] for p in scene.pieces],
                           checked="checked with the full strike: number 1 of 2 singulates")

    def plan_push(scene, cfg, tcp_position_m, params=None, decision=None, unpredicted=False):
        for cluster in scene.clusters:
            if len(cluster) >= 2:
                a, b = cluster[0], cluster[1]
                pa = next(p.position_m for p in scene.pieces if p.letter == a)
                pb = next(p.position_m for p in scene.pieces if p.letter == b)
                d = (pb - pa) / max(np.linalg.norm(pb - pa), 1e-9)
                return PushPlan(pair=(a, b), pushed=b, start_m=pb, end_m=pb + d * 0.08,
                                speed_mps=0.1)
        return None

    def order_picks(scene, tcp_position_m):
        by = {p.letter: p.position_m for p in scene.pieces}
        return sorted(scene.isolated, key=lambda k: np.linalg.norm(by[k] - tcp_position_m))

    def plan_pick(scene, letter, cfg, rank=0):
        p = next(p for p in scene.pieces if p.letter == letter)
        return PickPlan(piece=letter, grasp_m=p.position_m, yaw_rad=0.0, opening_m=0.06,
                        place_m=np.array([0.38, 0.3, 0.1]))

    return {("soma_bt.vision.scene", "perceive"): perceive,
            ("soma_bt.planning.scatter", "plan_scatter"): plan_scatter,
            ("soma_bt.planning.push", "plan_push"): plan_push,
            ("soma_bt.planning.push", "plan_tilted_push"): plan_tilted_push,
            ("soma_bt.planning.push", "plan_push_off_unseen"): plan_push_off_unseen,
            ("soma_bt.planning.push", "tilted_room_m"): tilted_room_m,
            ("soma_bt.vision.scene", "hidden_spots"): hidden_spots,
            ("soma_bt.planning.push", "hidden_room_m"): hidden_room_m,
            ("soma_bt.planning.push", "plan_push_from_hidden"): plan_push_from_hidden,
            ("soma_bt.planning.pick", "order_picks"): order_picks,
            ("soma_bt.planning.pick", "plan_pick"): plan_pick}


def install_fakes(monkeypatch: pytest.MonkeyPatch, cell: FakeCell) -> None:
    """Swap vision and the planners for the toy versions while a test runs (each replaces a
    function that exists where the leaves call it: a renamed one fails here, not silently)."""
    for (module, name), fn in toy_functions(cell).items():
        monkeypatch.setattr(importlib.import_module(module), name, fn)


def predict_no_push(monkeypatch: pytest.MonkeyPatch, cell: FakeCell
                    ) -> tuple[list[object], list[object]]:
    """After `install_fakes`: the push planner predicts no push (the virtual world's settled
    pieces under every start), unless asked for the unpredicted one, and `unpredicted_push`
    takes the toy push from a failed decision. Returns the decisions `plan_push` filled and
    those `unpredicted_push` took, as the calls come."""
    push = importlib.import_module("soma_bt.planning.push")
    toy = push.plan_push
    planned: list[object] = []
    taken: list[object] = []

    def plan_push(scene, *args, decision=None, unpredicted=False, **kwargs):
        planned.append(decision)
        return toy(scene, *args, **kwargs) if unpredicted else None

    def unpredicted_push(scene, decision, opts):
        taken.append(decision)
        decision.kind = "unpredicted"
        return toy(scene, cell.config, cell.tcp)

    monkeypatch.setattr(push, "plan_push", plan_push)
    monkeypatch.setattr(push, "unpredicted_push", unpredicted_push)
    return planned, taken


THREE_CLUSTERED = {"V": (0.0, 0.45), "L": (0.052, 0.45), "T": (0.2, 0.35)}


@pytest.fixture(autouse=True)
def clean_blackboard():
    py_trees.blackboard.Blackboard.clear()
    yield
    py_trees.blackboard.Blackboard.clear()


# --- tests of the doubles -----------------------------------------------------------------------

def test_toy_perception_finds_the_cluster_and_the_isolated_piece() -> None:
    scene = perceive_positions({k: np.array([*v, 0.0]) for k, v in THREE_CLUSTERED.items()})
    assert scene.clusters[0] == ["L", "V"]
    assert scene.isolated == ["T"]


def test_toy_perception_hides_a_piece_under_a_perched_one_until_a_push_drops_it() -> None:
    cell = FakeCell({"V": (0.0, 0.45), "T": (0.2, 0.35, 1.5 * CUBE_M), "L": (0.2, 0.35)})
    scene = perceive_positions(dict(cell.positions))
    assert [p.letter for p in scene.pieces] == ["T", "V"] and scene.resting_on_unseen() == ["T"]
    m = cell.push(cell.positions["T"], cell.positions["T"] + [0.08, 0.0, 0.0], 0.1)
    while m.poll() is MotionStatus.RUNNING:
        pass
    assert cell.positions["T"][2] == CUBE_M / 2
    assert sorted(perceive_positions(dict(cell.positions)).isolated) == ["L", "T", "V"]


def test_fake_motion_runs_for_its_polls_and_cancels() -> None:
    cell = FakeCell(THREE_CLUSTERED, polls=2)
    m = cell.move_home()
    assert m.poll() is MotionStatus.RUNNING
    assert m.poll() is MotionStatus.SUCCEEDED
    m2 = cell.move_to_scan()
    m2.cancel()
    assert m2.poll() is MotionStatus.FAILED and cell.cancelled == ["scan"]
    with pytest.raises(SafetyError):
        cell.pick("V", np.array([5.0, 0.0, 0.0]), 0.0, 0.05)
