"""Condition leaves and the BT.CPP control nodes."""

from __future__ import annotations

import numpy as np
import py_trees
import pytest
from py_trees.common import Status
from test_behaviours_fakes import (  # noqa: F401 - fixture
    CUBE_M,
    THREE_CLUSTERED,
    FakeCell,
    clean_blackboard,
    perceive_positions,
)
from test_planning_helpers import CFG, HIDDEN_A, HIDDEN_A_LAST, blocks_cell, perceived

from soma_bt.behaviours import control
from soma_bt.behaviours.conditions import (
    AllIsolated,
    AllPicked,
    AnyByHidden,
    AnyCluster,
    AnyIsolated,
    AnyOnUnseen,
    AnyTilted,
    AnyUncovered,
    NoneGivenUp,
    NoneMissing,
    PickedSinceLook,
    TableClear,
    remaining_by_hidden,
)
from soma_bt.behaviours.context import TaskContext
from soma_bt.vision.scene import resting_on_unseen


def status_of(cls: type, ctx: TaskContext, picked: list[str] | None = None) -> Status:
    if picked is not None:
        py_trees.blackboard.Blackboard.set("/picked", picked)
    node = cls(name=cls.__name__, ctx=ctx)
    ports = {"scene": "/scene", "picked": "/picked"}
    node.setup_ports({k: v for k, v in ports.items()
                      if k in {**cls.INPUT_PORTS, **cls.OUTPUT_PORTS}})
    node.tick_once()
    return node.status


@pytest.fixture
def ctx() -> TaskContext:
    cell = FakeCell(THREE_CLUSTERED)
    py_trees.blackboard.Blackboard.set("/scene", perceive_positions(dict(cell.positions)))
    return TaskContext(cell)


def test_conditions_on_a_clustered_scene(ctx: TaskContext) -> None:
    assert status_of(AnyCluster, ctx) == Status.SUCCESS
    assert status_of(AllIsolated, ctx) == Status.FAILURE
    assert status_of(AnyIsolated, ctx) == Status.SUCCESS
    assert status_of(AllPicked, ctx) == Status.FAILURE


def test_any_tilted_sees_isolated_unpicked_tilted_pieces_not_left() -> None:
    cell = FakeCell(THREE_CLUSTERED, tilted={"T"})
    ctx = TaskContext(cell)
    py_trees.blackboard.Blackboard.set("/scene", perceive_positions(dict(cell.positions),
                                                                    tilted={"T"}))
    assert status_of(AnyTilted, ctx) == Status.SUCCESS
    assert status_of(AnyTilted, ctx, ["T"]) == Status.FAILURE       # picked
    py_trees.blackboard.Blackboard.set("/picked", [])
    ctx.left_tilted.add("T")                                         # to be picked as it lies
    assert status_of(AnyTilted, ctx) == Status.FAILURE
    # a tilted piece in a cluster is the push planner's, not this branch's
    py_trees.blackboard.Blackboard.set("/scene", perceive_positions(dict(cell.positions),
                                                                    tilted={"V"}))
    assert status_of(AnyTilted, TaskContext(cell)) == Status.FAILURE


def test_any_on_unseen_sees_isolated_unpicked_pieces_perched_on_hidden_ones() -> None:
    cell = FakeCell({"V": (0.0, 0.45), "T": (0.2, 0.35, 1.5 * CUBE_M), "L": (0.2, 0.35)})
    ctx = TaskContext(cell)
    py_trees.blackboard.Blackboard.set("/scene", perceive_positions(dict(cell.positions)))
    assert status_of(AnyOnUnseen, ctx) == Status.SUCCESS
    assert status_of(AnyOnUnseen, ctx, ["T"]) == Status.FAILURE     # picked
    py_trees.blackboard.Blackboard.set("/picked", [])
    ctx.left_on_unseen.add("T")                                      # to be picked as it lies
    assert status_of(AnyOnUnseen, ctx) == Status.FAILURE
    # on the table, nothing rests on an unseen piece
    py_trees.blackboard.Blackboard.set("/scene", perceive_positions(dict(FakeCell(
        THREE_CLUSTERED).positions)))
    assert status_of(AnyOnUnseen, TaskContext(cell)) == Status.FAILURE


def test_picked_pieces_are_left_out(ctx: TaskContext) -> None:
    assert status_of(AnyIsolated, ctx, ["T"]) == Status.FAILURE
    assert status_of(AnyCluster, ctx, ["T", "V"]) == Status.FAILURE
    assert status_of(AllIsolated, ctx, ["V"]) == Status.SUCCESS
    assert status_of(AllPicked, ctx, ["T", "V"]) == Status.FAILURE
    assert status_of(AllPicked, ctx, ["T", "V", "L"]) == Status.SUCCESS


def test_all_picked_wants_every_expected_piece(ctx: TaskContext) -> None:
    ctx.expected = ["V", "L", "T", "Z"]
    assert status_of(AllPicked, ctx, ["T", "V", "L"]) == Status.FAILURE


def table_clear(ctx: TaskContext, positions: dict, picked: list[str],
                report: bool = True) -> Status:
    py_trees.blackboard.Blackboard.set("/scene", perceive_positions(positions))
    py_trees.blackboard.Blackboard.set("/picked", picked)
    node = TableClear(name="TableClear", ctx=ctx, report="true" if report else "false")
    node.setup_ports({"scene": "/scene", "picked": "/picked"})
    node.tick_once()
    return node.status


def test_table_clear_only_when_the_scene_holds_no_piece(ctx: TaskContext) -> None:
    assert table_clear(ctx, {}, ["V", "L", "T"]) == Status.SUCCESS and ctx.errors == []
    # A piece in view that is not picked (a look un-picks what it sees): not clear.
    t = {"T": np.array([0.2, 0.35, 0.0])}
    assert table_clear(ctx, t, ["V", "L"]) == Status.FAILURE
    assert ctx.errors[-1] == "TableClear: the table is not clear: the last look saw T"
    # Every piece in view is recorded as picked: the scene is older than those picks.
    assert table_clear(ctx, t, ["V", "L", "T"]) == Status.FAILURE
    assert ctx.errors[-1] == ("TableClear: cannot tell whether the table is clear: no look at "
                              "the table since the pick of T")
    # Without `report` it records nothing.
    assert table_clear(ctx, t, [], report=False) == Status.FAILURE and len(ctx.errors) == 2


def test_any_uncovered_wants_a_piece_out_of_view_and_a_pick_since_the_look(ctx) -> None:
    ctx.expected = ["V", "L", "T", "Z"]               # Z is not in the scene
    assert status_of(AnyUncovered, ctx, []) == Status.FAILURE      # nothing picked since
    ctx.placed_piece("T")
    assert status_of(AnyUncovered, ctx, ["T"]) == Status.SUCCESS
    ctx.looked(["V", "L"])                           # that look missed Z again
    assert status_of(AnyUncovered, ctx, ["T"]) == Status.FAILURE
    ctx.placed_piece("V")
    ctx.expected = ["V", "L", "T"]                   # every needed piece is in view
    assert status_of(AnyUncovered, ctx, ["T", "V"]) == Status.FAILURE


def test_picked_since_look_wants_a_piece_placed_since_the_last_look(ctx) -> None:
    assert status_of(PickedSinceLook, ctx) == Status.FAILURE
    ctx.placed_piece("T")
    assert status_of(PickedSinceLook, ctx) == Status.SUCCESS
    ctx.looked(["V", "L"])
    assert status_of(PickedSinceLook, ctx) == Status.FAILURE


def test_none_given_up_reads_the_context(ctx: TaskContext) -> None:
    node = NoneGivenUp(name="NoneGivenUp", ctx=ctx)
    node.tick_once()
    assert node.status == Status.SUCCESS
    ctx.give_up("V", "giving up on V: 3 pick attempts failed")
    node.tick_once()
    assert node.status == Status.FAILURE and node.feedback_message == "given up: V"
    assert ctx.errors == []                       # the picking leaf recorded the error


class Script(py_trees.behaviour.Behaviour):
    """Returns the statuses of a script, one per tick."""

    def __init__(self, *statuses: Status) -> None:
        super().__init__("script")
        self.script = list(statuses)
        self.ticks = 0

    def update(self) -> Status:
        self.ticks += 1
        return self.script.pop(0)


def run(node: py_trees.behaviour.Behaviour, ticks: int) -> list[Status]:
    out = []
    for _ in range(ticks):
        node.tick_once()
        out.append(node.status)
    return out


S, F, R = Status.SUCCESS, Status.FAILURE, Status.RUNNING


def test_keep_running_until_failure() -> None:
    node = control.KeepRunningUntilFailure("k", Script(S, R, S, F))
    assert run(node, 4) == [R, R, R, F]


def test_retry_until_successful() -> None:
    assert run(control.RetryUntilSuccessful("r", Script(F, F, S), num_attempts=3), 3) == [R, R, S]
    assert run(control.RetryUntilSuccessful("r", Script(F, F), num_attempts=2), 2) == [R, F]


def test_repeat_num_cycles() -> None:
    assert run(control.Repeat("r", Script(S, S, S), num_cycles=3), 3) == [R, R, S]
    assert run(control.Repeat("r", Script(S, F), num_cycles=3), 2) == [R, F]


def test_force_and_always() -> None:
    assert run(control.ForceSuccess("f", Script(R, F)), 2) == [R, S]
    assert run(control.ForceFailure("f", Script(S)), 1) == [F]
    assert run(control.AlwaysSuccess(name="a"), 1) == [S]
    assert run(control.AlwaysFailure(name="a"), 1) == [F]


def test_reactive_sequence_reticks_from_the_first_child() -> None:
    first = Script(S, S, S)
    node = control.ReactiveSequence("rs", children=[first, Script(R, R, S)])
    assert run(node, 3) == [R, R, S]
    assert first.ticks == 3
    memory_first = Script(S, S, S)
    with_memory = control.SequenceWithMemory("sm", children=[memory_first, Script(R, R, S)])
    assert run(with_memory, 3) == [R, R, S]
    assert memory_first.ticks == 1


def test_sequence_with_memory_resumes_at_the_failed_child() -> None:
    # BT.CPP: after a FAILURE (or a halt) the next tick resumes at that child; the children
    # that succeeded are not ticked again until every child has succeeded.
    first, second = Script(S, S), Script(F, R, S, S)
    node = control.SequenceWithMemory("sm", children=[first, second])
    assert run(node, 2) == [F, R]
    assert (first.ticks, second.ticks) == (1, 2)
    node.stop(Status.INVALID)                     # halted while the second child runs
    assert run(node, 2) == [S, S]
    assert (first.ticks, second.ticks) == (2, 4)  # resumed at the second, then from the first


def test_none_missing_fails_for_a_vanished_piece_but_not_for_a_covered_one(ctx):
    s = ctx.cfg.task.cube_size_m
    v = np.array([[0.0, 0.45, s / 2], [s, 0.45, s / 2], [0.0, 0.45 + s, s / 2]])
    t = np.array([[0.1, 0.45, s / 2]])
    ctx.expected = ["V", "T"]
    ctx.looked(["V", "T"], {"V": v, "T": t})
    for _ in range(2):                                    # V vanished, nothing where it was
        ctx.looked(["T"], {"T": t})
    assert status_of(NoneMissing, ctx, []) is Status.FAILURE
    assert "V" in ctx.errors[-1] and "missing from view" in ctx.errors[-1]
    # T now stands on V's last spot, a cube higher: V may lie under it, it is not lost
    on_top = np.array([[s, 0.45, 1.5 * s]])
    ctx.looked(["T"], {"T": on_top})
    assert status_of(NoneMissing, ctx, []) is Status.SUCCESS
    # at the same height it cannot be under T: lost again
    ctx.looked(["T"], {"T": np.array([[s, 0.45, s / 2]])})
    assert status_of(NoneMissing, ctx, []) is Status.FAILURE


def none_missing_in_workspace(ctx: TaskContext, picked: list[str]) -> Status:
    py_trees.blackboard.Blackboard.set("/picked", picked)
    node = NoneMissing(name="NoneMissing", ctx=ctx, in_workspace="true")   # as a tree file
    node.setup_ports({"picked": "/picked"})
    node.tick_once()
    return node.status


def test_none_missing_in_workspace_fails_for_a_piece_seen_outside_the_workspace(ctx):
    # For a tree that picks nothing (scatter_once) a piece whose centre left the workspace
    # rectangle is lost, though the camera still sees it (random-4-s9, reality seed 4, gap
    # 0.2: the strike put B there and the tree said SUCCESS). A picking tree picks it.
    s = ctx.cfg.task.cube_size_m
    lo, hi = ctx.cfg.workspace.min_m, ctx.cfg.workspace.max_m
    inside = np.array([[0.0, 0.45, s / 2], [s, 0.45, s / 2]])
    # B's centre 5 mm beyond the far (+y) edge, one cube of it still inside
    beyond = np.array([[0.05, hi[1] - 0.0075, s / 2], [0.05, hi[1] + 0.0175, s / 2]])
    ctx.expected = ["V", "B"]
    ctx.looked(["V", "B"], {"V": inside, "B": beyond})
    assert status_of(NoneMissing, ctx, []) is Status.SUCCESS     # the default: picked there
    assert none_missing_in_workspace(ctx, []) is Status.FAILURE
    assert ctx.errors[-1].endswith(f"lost: B at (0.0500, {hi[1] + 0.005:.4f}) m, outside the "
                                   f"workspace (x {lo[0]:g}..{hi[0]:g}, y {lo[1]:g}..{hi[1]:g} m)")
    # picked, it is no longer the task's concern
    assert none_missing_in_workspace(ctx, ["B"]) is Status.SUCCESS
    # 5 mm inside the edge it is on the table the task covers
    ctx.looked(["V", "B"], {"V": inside, "B": beyond - [0.0, 0.01, 0.0]})
    assert none_missing_in_workspace(ctx, []) is Status.SUCCESS
    # missed by the last look, it is judged by the looks rule alone (not lost after one)
    ctx.looked(["V", "B"], {"V": inside, "B": beyond})
    ctx.looked(["V"], {"V": inside})
    assert none_missing_in_workspace(ctx, []) is Status.SUCCESS


def test_none_missing_waits_while_a_seen_cube_rests_on_nothing_seen_nearby(ctx):
    s = ctx.cfg.task.cube_size_m
    a = np.array([[0.0, 0.45, s / 2], [s, 0.45, s / 2]])
    ctx.expected = ["A", "P"]
    # P stands on its own cubes: a cube over a cube, nothing hidden
    propped = np.array([[0.06, 0.45, s / 2], [0.06, 0.45, 1.5 * s]])
    ctx.looked(["A", "P"], {"A": a, "P": np.array([[0.06, 0.50, s / 2]])})
    for _ in range(2):
        ctx.looked(["P"], {"P": propped})
    assert status_of(NoneMissing, ctx, []) is Status.FAILURE
    # P lies a cube up on nothing seen, 6 cm from where A was: A may have been pushed under
    # it (pure_push seven-e)
    ctx.looked(["P"], {"P": np.array([[0.06, 0.45, 1.5 * s], [0.06 + s, 0.45, 1.5 * s]])})
    assert status_of(NoneMissing, ctx, []) is Status.SUCCESS
    # the same overhang farther than a push reaches: A cannot be under it
    far = np.array([[0.25, 0.45, 1.5 * s], [0.25 + s, 0.45, 1.5 * s]])
    ctx.looked(["P"], {"P": far})
    assert status_of(NoneMissing, ctx, []) is Status.FAILURE


def test_none_missing_waits_while_a_seen_cube_overhangs_room_for_it(ctx):
    """pure_push seven-e, reality seed 1, gap 0.2, on the wider workspace: pushes drove A under
    the bar of T, which stands on its stem on B. T holds its bar up by itself (so it rests on
    nothing unseen), but its bar's far end overhangs a piece's height of room 3 cm from where
    A was last seen."""
    s = ctx.cfg.task.cube_size_m
    ctx.expected = ["A", "B", "T"]
    a = np.array([[-0.095, 0.441, s / 2], [-0.108, 0.42, s / 2], [-0.087, 0.407, s / 2],
                  [-0.087, 0.407, 1.5 * s]])
    b = np.array([[-0.059, 0.424, s / 2], [-0.054, 0.448, s / 2], [-0.054, 0.448, 1.5 * s],
                  [-0.078, 0.454, 1.5 * s]])            # the perceived cubes of that look
    t_on_stem = np.array([[-0.048, 0.394, 2.5 * s], [-0.055, 0.418, 2.5 * s],
                          [-0.063, 0.442, 2.5 * s], [-0.055, 0.418, 1.5 * s]])
    ctx.looked(["A", "B", "T"], {"A": a, "B": b + [0.1, 0, 0], "T": t_on_stem + [0.2, 0, 0]})

    def hidden_twice(**moved: np.ndarray) -> Status:
        for _ in range(2):
            ctx.looked(["B", "T"], {"B": moved.get("b", b), "T": moved.get("t", t_on_stem)})
        return status_of(NoneMissing, ctx, [])

    assert not resting_on_unseen({"B": b, "T": t_on_stem}, s)   # each holds itself up
    assert hidden_twice() is Status.SUCCESS
    # the same pair a push's reach away: A cannot be under them
    assert hidden_twice(b=b + [0.25, 0, 0], t=t_on_stem + [0.25, 0, 0]) is Status.FAILURE
    # lying flat they hide nothing
    flat = [1, 1, 0]
    assert hidden_twice(b=b * flat + [0, 0, s / 2],
                        t=t_on_stem * flat + [0, 0, s / 2]) is Status.FAILURE


def _hidden_a_scene() -> tuple[object, TaskContext]:
    """`HIDDEN_A` perceived, and a context whose looks saw A (at `HIDDEN_A_LAST`), then missed
    it."""
    cell = blocks_cell(CFG, HIDDEN_A)
    scene = perceived(cell)
    cell.close()
    ctx = TaskContext(cell)
    ctx.looked("ABPTZ", {"A": HIDDEN_A_LAST})
    ctx.looked([p.letter for p in scene.pieces],
               {p.letter: p.pose.cube_centres_m for p in scene.pieces})
    py_trees.blackboard.Blackboard.set("/scene", scene)
    return scene, ctx


def test_any_by_hidden_sees_isolated_pieces_beside_where_a_missing_one_may_hide() -> None:
    """pure_push seven-e: P and Z, isolated by what the camera sees, lie 19.7 and 15.5 mm from
    the A it misses under T."""
    scene, ctx = _hidden_a_scene()
    assert scene.isolated == ["P", "Z"] and ctx.unseen_looks["A"] == 1
    assert remaining_by_hidden(scene, [], ctx) == ["P", "Z"]
    assert status_of(AnyByHidden, ctx, []) == Status.SUCCESS
    assert status_of(AnyByHidden, ctx, ["P", "Z"]) == Status.FAILURE       # picked
    ctx.left_by_hidden |= {"P", "Z"}                                       # picked as they lie
    assert status_of(AnyByHidden, ctx, []) == Status.FAILURE
    fresh = TaskContext(ctx.cell)                     # A never seen: nothing is missing
    fresh.looked([p.letter for p in scene.pieces])
    assert status_of(AnyByHidden, fresh, []) == Status.FAILURE


def test_any_isolated_passes_over_a_pick_that_waits_for_a_push_unless_told() -> None:
    scene, ctx = _hidden_a_scene()
    py_trees.blackboard.Blackboard.set("/picked", [])

    def isolated(**params: object) -> Status:
        node = AnyIsolated(name="AnyIsolated", ctx=ctx, **params)
        node.setup_ports({"scene": "/scene", "picked": "/picked"})
        node.tick_once()
        return node.status

    ctx.waiting_by_hidden["P"] = ctx.stats.pushes
    assert ctx.pick_waits("P") and isolated() == Status.SUCCESS            # Z is pickable
    ctx.waiting_by_hidden["Z"] = ctx.stats.pushes
    assert isolated() == Status.FAILURE and isolated(waiting=True) == Status.SUCCESS
    ctx.stats.pushes += 1                                                  # the push came
    assert not ctx.pick_waits("P") and isolated() == Status.SUCCESS
