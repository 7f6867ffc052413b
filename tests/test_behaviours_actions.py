"""Action leaves: non-blocking motions, cancellation on preemption, refusals, outputs and
counters."""

from __future__ import annotations

import numpy as np
import py_trees
import pytest
from py_trees.common import Status
from test_behaviours_fakes import (  # noqa: F401 - fixture
    THREE_CLUSTERED,
    FakeCell,
    clean_blackboard,
    install_fakes,
    perceive_positions,
)

from soma_bt.behaviours.actions import (
    Capture,
    ExecutePush,
    ExecuteScatter,
    MoveHome,
    Perceive,
    PickNearestIsolated,
    PlanPush,
    PlanScatter,
)
from soma_bt.behaviours.context import TaskContext
from soma_bt.planning.plans import PushPlan, ScatterPlan


def wired(cls: type, ctx: TaskContext, **ports: str) -> py_trees.behaviour.Behaviour:
    """A leaf with its ports wired to /<key>."""
    node = cls(name=cls.__name__, ctx=ctx)
    node.setup_ports({port: f"/{key}" for port, key in ports.items()})
    return node


def put(key: str, value: object) -> None:
    py_trees.blackboard.Blackboard.set(f"/{key}", value)


def get(key: str) -> object:
    return py_trees.blackboard.Blackboard.get(f"/{key}")


def scene_of(cell: FakeCell):
    return perceive_positions(dict(cell.positions), cell.capture())


def test_capture_runs_while_moving_then_writes_the_frame() -> None:
    cell = FakeCell(THREE_CLUSTERED, polls=3)
    ctx = TaskContext(cell)
    node = wired(Capture, ctx, frame="frame")
    statuses = [node.tick_once() or node.status for _ in range(3)]
    assert statuses == [Status.RUNNING, Status.RUNNING, Status.SUCCESS]
    assert get("frame").rgb.shape == (8, 8, 3)
    assert cell.calls == ["scan", "capture"]


def test_preempted_motion_is_cancelled() -> None:
    cell = FakeCell(THREE_CLUSTERED, polls=10)
    node = wired(MoveHome, TaskContext(cell))
    node.tick_once()
    assert node.status == Status.RUNNING
    node.stop(Status.INVALID)
    assert cell.cancelled == ["home"]


def test_failed_motion_fails_the_leaf_with_its_error() -> None:
    cell = FakeCell(THREE_CLUSTERED, polls=1, fail={"home": "joint limit"})
    ctx = TaskContext(cell)
    node = wired(MoveHome, ctx)
    node.tick_once()
    assert node.status == Status.FAILURE
    assert "joint limit" in node.feedback_message and "joint limit" in ctx.errors[-1]


def test_perceive_counts_and_writes_the_scene(monkeypatch: pytest.MonkeyPatch) -> None:
    cell = FakeCell(THREE_CLUSTERED)
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell)
    put("frame", cell.capture())
    node = wired(Perceive, ctx, frame="frame", scene="scene")
    node.tick_once()
    assert node.status == Status.SUCCESS
    assert get("scene").isolated == ["T"]
    assert ctx.stats.perceptions == 1 and ctx.stats.perception_s >= 0.0
    assert ctx.seen == {"V", "L", "T"}


def test_scatter_plan_then_strike(monkeypatch: pytest.MonkeyPatch) -> None:
    cell = FakeCell(THREE_CLUSTERED, polls=2)
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell)
    events = []
    ctx.sinks.append(type("S", (), {"on_event": lambda self, e: events.append(e.kind)})())
    put("scene", scene_of(cell))
    plan = wired(PlanScatter, ctx, scene="scene", scatter_plan="plan")
    plan.tick_once()
    assert plan.status == Status.SUCCESS and isinstance(get("plan"), ScatterPlan)
    strike = wired(ExecuteScatter, ctx, scatter_plan="plan")
    strike.tick_once()
    assert strike.status == Status.RUNNING
    strike.tick_once()
    assert strike.status == Status.SUCCESS
    assert ctx.stats.scatters == 1
    assert "scatter_plan" in events and "scatter_done" in events


def test_strike_refused_by_the_envelope_moves_nothing() -> None:
    cell = FakeCell(THREE_CLUSTERED)
    ctx = TaskContext(cell)
    put("plan", ScatterPlan("V", np.array([0.0, 0.45, 0.01]), np.array([1.0, 0, 0]), 9.0, 0.0))
    strike = wired(ExecuteScatter, ctx, scatter_plan="plan")
    strike.tick_once()
    assert strike.status == Status.FAILURE
    assert "max_strike_speed_mps" in strike.feedback_message
    assert ctx.stats.scatters == 0 and "strike" not in cell.calls


def test_pick_nearest_isolated_picks_places_and_records(monkeypatch: pytest.MonkeyPatch
                                                        ) -> None:
    cell = FakeCell({"V": (0.0, 0.45), "T": (0.2, 0.35)}, polls=2)
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell)
    put("scene", scene_of(cell))
    node = wired(PickNearestIsolated, ctx, scene="scene", picked="picked")
    assert get("picked") == []
    for _ in range(4):
        node.tick_once()
    assert node.status == Status.SUCCESS
    first = get("picked")
    assert len(first) == 1 and cell.picked == first
    assert ctx.stats.picks == 1 and ctx.stats.pick_place_robot_s == pytest.approx(0.4)
    for _ in range(4):
        node.tick_once()
    assert sorted(get("picked")) == ["T", "V"]
    node.tick_once()
    assert node.status == Status.FAILURE      # nothing isolated is left to pick


def test_push_plan_leaves_picked_pieces_out_and_executes(monkeypatch: pytest.MonkeyPatch
                                                         ) -> None:
    cell = FakeCell(THREE_CLUSTERED, polls=1)
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell)
    put("scene", scene_of(cell))
    put("picked", ["T"])
    plan = wired(PlanPush, ctx, scene="scene", picked="picked", push_plan="push")
    plan.tick_once()
    assert plan.status == Status.SUCCESS
    push_plan = get("push")
    assert isinstance(push_plan, PushPlan) and set(push_plan.pair) == {"L", "V"}
    push = wired(ExecutePush, ctx, push_plan="push")
    push.tick_once()
    assert push.status == Status.SUCCESS and ctx.stats.pushes == 1


def test_no_push_when_nothing_is_clustered(monkeypatch: pytest.MonkeyPatch) -> None:
    cell = FakeCell({"V": (0.0, 0.45), "T": (0.2, 0.35)})
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell)
    put("scene", scene_of(cell))
    plan = wired(PlanPush, ctx, scene="scene", push_plan="push")
    plan.tick_once()
    assert plan.status == Status.FAILURE and "no push" in ctx.errors[-1]
