"""Tree files: the shipped trees load and run; bad files are refused with file:line: reason;
a user's file reuses the shipped subtrees; a shipped tree goes into a larger Python tree."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import py_trees
import pytest
from py_trees.common import Status
from py_trees.ports import PortInformation
from test_behaviours_fakes import (  # noqa: F401 - fixture
    CUBE_M,
    THREE_CLUSTERED,
    FakeCell,
    clean_blackboard,
    install_fakes,
    predict_no_push,
)

from soma_bt.behaviours.actions import SomaLeaf
from soma_bt.behaviours.context import TaskContext
from soma_bt.cell.base import CameraFault
from soma_bt.trees import SHIPPED_DIR, TreeError, check_tree_file, load_tree, render_tree
from soma_bt.trees.loader import shipped_tree_names


def tick_until_done(root: py_trees.behaviour.Behaviour, max_ticks: int = 3000) -> int:
    """Tick until SUCCESS or FAILURE; returns the ticks used."""
    for i in range(1, max_ticks + 1):
        root.tick_once()
        if root.status in (Status.SUCCESS, Status.FAILURE):
            return i
    raise AssertionError(f"still {root.status} after {max_ticks} ticks")


def write(tmp_path: Path, text: str, name: str = "t.xml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# --- shipped trees ---------------------------------------------------------------------------

def test_shipped_trees_are_listed_and_valid() -> None:
    assert {"hybrid", "pure_push", "scatter_once"} <= set(shipped_tree_names())
    for path in SHIPPED_DIR.glob("*.xml"):
        problems, _ = check_tree_file(path)
        assert problems == [], path


def test_render_shows_nodes_and_wiring() -> None:
    from soma_bt.trees.loader import build_tree, tree_path

    text = render_tree(build_tree(tree_path("hybrid"), None))
    # a port given a value (scatter.xml's default for the ScatterOnce subtree) shows it
    assert "PlanScatter  scene=/scene singulate_first=false scatter_plan=/scatter_plan" in text
    assert "PickNearestIsolated" in text and "KeepRunningUntilFailure" in text
    # and the parameters each soma_bt node was built with, as a tree file writes them
    assert "PickNearestIsolated  scene=/scene picked=/picked max_attempts=3" in text
    assert "AllPicked  scene=/scene picked=/picked report=true" in text
    # scatter_once sets it on its ScatterOnce instance
    once = render_tree(build_tree(tree_path("scatter_once"), None))
    assert "PlanScatter  scene=/scene singulate_first=true scatter_plan=/scatter_plan" in once
    # it picks nothing, so a piece outside the workspace is lost there (hybrid picks it)
    assert "NoneLost (NoneMissing)  picked=/picked looks=1 in_workspace=true" in once
    assert "NoneLost (NoneMissing)  picked=/picked looks=2 in_workspace=false" in text


@pytest.mark.parametrize("name", ["hybrid", "pure_push"])
def test_singulation_trees_pick_every_piece(monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    cell = FakeCell(THREE_CLUSTERED)
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell, expected=["V", "L", "T"])
    root = load_tree(name, cell, context=ctx)
    tick_until_done(root)
    assert root.status == Status.SUCCESS
    assert sorted(cell.picked) == ["L", "T", "V"]
    stats = ctx.stats
    assert stats.picks == 3
    assert stats.scatters == (1 if name == "hybrid" else 0)
    assert [o.singulate_first for o in cell.scatter_options] == ([False] if name == "hybrid"
                                                                  else [])
    assert stats.pushes == (0 if name == "hybrid" else 1)
    assert stats.perceptions >= 2
    assert cell.calls[-1] == "home"


@pytest.mark.parametrize("name", ["hybrid", "pure_push"])
def test_a_crowded_tilted_piece_is_pushed_for_room_before_its_pick(
        monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    # T stands on edges 30 mm from V: isolated, but with less room than a cube beyond the
    # clearance. It is pushed (the toy pushes it 40 mm off) before any pick; a push does not
    # make it lie flat, and the pick takes it as it lies.
    cell = FakeCell({"V": (0.0, 0.45), "T": (0.08, 0.45)}, tilted={"T"})
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell, expected=["V", "T"])
    root = load_tree(name, cell, context=ctx)
    tick_until_done(root)
    assert root.status == Status.SUCCESS
    assert sorted(cell.picked) == ["T", "V"]
    assert cell.calls.index("push") < cell.calls.index("pick")
    assert ctx.tilted_pushes == {"T": 1}     # 70 mm from V after it: room enough
    assert ctx.stats.pushes == 1 and ctx.errors == []


def test_scatter_once_strikes_and_picks_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    cell = FakeCell(THREE_CLUSTERED)
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell)
    root = load_tree("scatter_once", cell, context=ctx)
    tick_until_done(root)
    assert root.status == Status.SUCCESS
    assert ctx.stats.scatters == 1 and ctx.stats.picks == 0 and cell.picked == []
    # it fails on a cluster as on a lost piece, so it plans singulating first (hybrid does not)
    assert [o.singulate_first for o in cell.scatter_options] == [True]


def test_a_lost_piece_makes_the_tree_fail(monkeypatch: pytest.MonkeyPatch) -> None:
    cell = FakeCell({"V": (0.0, 0.45), "T": (0.2, 0.35)})
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell, expected=["V", "L", "T"])   # L is nowhere to be seen
    root = load_tree("pure_push", cell, context=ctx)
    tick_until_done(root)
    assert root.status == Status.FAILURE
    assert sorted(cell.picked) == ["T", "V"]


@pytest.mark.parametrize("name", ["hybrid", "pure_push"])
def test_a_piece_hidden_under_the_last_one_picked_is_looked_for_and_picked(
        monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    # L lies under T, out of view, until T is picked (seven-e at gap 0.2 in the campaign: A
    # under T); the tree must look again then, not report L lost.
    cell = FakeCell({"V": (0.0, 0.45), "T": (0.2, 0.35)})
    install_fakes(monkeypatch, cell)
    real_place = cell.place

    def place():
        if cell.held == "T":
            cell.positions["L"] = cell.positions["T"].copy()     # uncovered where T lay
        return real_place()
    monkeypatch.setattr(cell, "place", place)
    ctx = TaskContext(cell, expected=["V", "L", "T"])
    root = load_tree(name, cell, context=ctx)
    tick_until_done(root)
    assert root.status == Status.SUCCESS, ctx.errors
    assert sorted(cell.picked) == ["L", "T", "V"] and cell.picked[-1] == "L"
    assert cell.positions == {} and ctx.errors == []


@pytest.mark.parametrize("name", ["hybrid", "pure_push"])
def test_a_piece_perched_on_a_hidden_one_is_pushed_off_before_its_pick(
        monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    # T perched on L hides it (pure_push seven-e at gap 0.2: T on A); picked there, T is not
    # isolated: it must be pushed off first, and L found and picked after.
    cell = FakeCell({"V": (0.0, 0.45), "T": (0.2, 0.35, 1.5 * CUBE_M), "L": (0.2, 0.35)})
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell, expected=["V", "L", "T"])
    root = load_tree(name, cell, context=ctx)
    tick_until_done(root)
    assert root.status == Status.SUCCESS, ctx.errors
    assert sorted(cell.picked) == ["L", "T", "V"] and cell.positions == {}
    assert cell.held_at["T"][2] == CUBE_M / 2                # picked on the table, off L
    assert ctx.unseen_pushes == {"T": 1} and ctx.left_on_unseen == set()


# L, seen before, hidden under T, which B holds up, so T is in a cluster: V lies 3 cm from both
# T and L (isolated by what the camera sees, but closer to the hidden L than a hidden piece's
# room, `hidden_room_needed_m`). pure_push seven-e on the wider workspace: P and Z were picked
# 19.7 and 15.5 mm from an A that a T perched on B hid.
_HIDDEN_L = {"B": (0.255, 0.35), "T": (0.2, 0.35, 1.5 * CUBE_M), "L": (0.2, 0.35),
             "V": (0.2, 0.43)}


def _hidden_l_context(cell: FakeCell) -> TaskContext:
    ctx = TaskContext(cell, expected=["B", "L", "T", "V"])
    ctx.seen.add("L")                                    # seen by a look before this run's
    ctx.last_cubes["L"] = np.array([[0.2, 0.35, CUBE_M / 2]])
    return ctx


@pytest.mark.parametrize("name", ["hybrid", "pure_push"])
def test_a_piece_beside_where_a_missing_one_may_hide_is_pushed_away_before_its_pick(
        monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    from soma_bt.planning.push import hidden_room_needed_m

    cell = FakeCell(dict(_HIDDEN_L))
    install_fakes(monkeypatch, cell)
    ctx = _hidden_l_context(cell)
    if name == "hybrid":        # the toy strike would spread the pieces: the same look after it
        monkeypatch.setattr(cell, "strike", lambda *a: cell._motion("strike"))
    root = load_tree(name, cell, context=ctx)
    tick_until_done(root)
    assert root.status == Status.SUCCESS, ctx.errors
    assert sorted(cell.picked) == ["B", "L", "T", "V"] and cell.picked[0] == "V"
    assert ctx.hidden_pushes == {"V": 1} and ctx.left_by_hidden == set()
    gap = np.linalg.norm(cell.held_at["V"][:2] - [0.2, 0.35]) - 0.05      # toy discs, 5 cm
    assert gap >= hidden_room_needed_m(cell.config)


def test_a_piece_no_push_slides_away_from_where_a_missing_one_may_hide_waits_for_a_push(
        monkeypatch: pytest.MonkeyPatch) -> None:
    cell = FakeCell(dict(_HIDDEN_L))
    install_fakes(monkeypatch, cell)
    cell.no_push_from_hidden = True
    ctx = _hidden_l_context(cell)
    root = load_tree("pure_push", cell, context=ctx)
    tick_until_done(root)
    assert root.status == Status.SUCCESS, ctx.errors
    # the cluster's push (T off L) came before V's pick, and uncovered L
    assert cell.calls.index("push") < cell.calls.index("pick")
    assert ctx.waiting_by_hidden == {"V": 0} and ctx.hidden_pushes == {}
    assert ctx.left_by_hidden == set() and sorted(cell.picked) == ["B", "L", "T", "V"]


def test_no_push_in_a_look_from_before_a_pick_looks_again(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # The push planner finds nothing for V/L in the look taken before T was picked (hybrid
    # seven-e in one reality at gap 0.2: V and Z); the tree must look again and plan in that
    # look, not fail. Without a pick since the look, no second look: the tree fails. (pure_push:
    # hybrid's toy strike leaves nothing to push; both run the same Singulate subtree.)
    import soma_bt.planning.push as push_module

    for picks_first, expected in ((True, Status.SUCCESS), (False, Status.FAILURE)):
        py_trees.blackboard.Blackboard.clear()
        cell = FakeCell(THREE_CLUSTERED if picks_first else
                        {k: v for k, v in THREE_CLUSTERED.items() if k != "T"})
        install_fakes(monkeypatch, cell)
        toy_plan = push_module.plan_push
        looks: list[object] = []                      # the scenes the planner was given

        def plan_push(scene, *args, _toy=toy_plan, _looks=looks, **kwargs):
            _looks.append(scene)
            return None if scene is _looks[0] else _toy(scene, *args, **kwargs)
        monkeypatch.setattr(push_module, "plan_push", plan_push)
        ctx = TaskContext(cell, expected=sorted(cell.positions))
        root = load_tree("pure_push", cell, context=ctx)
        tick_until_done(root)
        assert root.status == expected, ctx.errors
        nothing = "PlanPush: no push found for the remaining clusters"
        assert ctx.errors[0].endswith(nothing)
        if picks_first:
            assert sorted(cell.picked) == ["L", "T", "V"] and looks[-1] is not looks[0]
        else:
            assert cell.picked == [] and all(scene is looks[0] for scene in looks)


def test_a_push_the_virtual_world_cannot_predict_is_taken_before_giving_up(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # The push planner predicts no push for V/L (the virtual world's settled pieces lie under
    # every start: pure_push seven-e in one reality at gap 0.2), in a fresh look: the tree asks
    # for the unpredicted push the kinematic model ranks best, from that failed decision, and
    # goes on.
    cell = FakeCell({k: v for k, v in THREE_CLUSTERED.items() if k != "T"})
    install_fakes(monkeypatch, cell)
    decisions, taken = predict_no_push(monkeypatch, cell)
    ctx = TaskContext(cell, expected=["L", "V"])
    root = load_tree("pure_push", cell, context=ctx)
    tick_until_done(root)
    assert root.status == Status.SUCCESS, ctx.errors
    assert sorted(cell.picked) == ["L", "V"] and taken[:1] == decisions[:1]


def drop_silently_on_place(monkeypatch: pytest.MonkeyPatch, cell: FakeCell, places: set[int],
                           then=None) -> list[str]:
    """Make the given places (1-based) drop their piece back onto the table, unnoticed (a
    gripper without object detection); returns the letters of every place, in order."""
    real_place = cell.place
    done: list[str] = []

    def place():
        done.append(cell.held)
        if len(done) not in places:
            motion = real_place()
        else:
            cell.held = None                      # it fell back where it was
            motion = cell._motion("place")
        if then is not None:
            then(len(done))
        return motion
    monkeypatch.setattr(cell, "place", place)
    return done


@pytest.mark.parametrize("name", ["hybrid", "pure_push"])
def test_a_last_pick_that_slipped_unnoticed_is_seen_and_picked_again(
        monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    cell = FakeCell(THREE_CLUSTERED)
    install_fakes(monkeypatch, cell)
    places = drop_silently_on_place(monkeypatch, cell, {3})
    ctx = TaskContext(cell, expected=["V", "L", "T"])
    root = load_tree(name, cell, context=ctx)
    tick_until_done(root)
    assert root.status == Status.SUCCESS
    assert len(places) == 4 and places[3] == places[2]        # the last piece, placed again
    assert sorted(cell.picked) == ["L", "T", "V"] and cell.positions == {}
    assert ctx.stats.picks == 3
    assert cell.calls[-3:] == ["scan", "capture", "home"]     # a last look, then home


def test_a_last_look_that_sees_a_stray_piece_fails_the_tree(monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    cell = FakeCell(THREE_CLUSTERED)
    install_fakes(monkeypatch, cell)

    def stray(n: int) -> None:                     # something lands on the table
        if n == 3:
            cell.positions["Z"] = np.array([0.1, 0.3, 0.0125])
    drop_silently_on_place(monkeypatch, cell, set(), then=stray)
    ctx = TaskContext(cell, expected=["V", "L", "T"])
    root = load_tree("pure_push", cell, context=ctx)
    tick_until_done(root)
    assert root.status == Status.FAILURE and sorted(cell.picked) == ["L", "T", "V"]
    assert ctx.errors[-1].endswith("the table is not clear: the last look saw Z")
    assert "home" not in cell.calls


def test_a_failed_last_look_never_counts_as_a_clear_table(monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    cell = FakeCell(THREE_CLUSTERED)
    install_fakes(monkeypatch, cell)
    real_capture = cell.capture

    def capture():
        if not cell.positions:                    # the camera dies before the last look
            raise CameraFault("camera: no frame")
        return real_capture()
    monkeypatch.setattr(cell, "capture", capture)
    ctx = TaskContext(cell, expected=["V", "L", "T"])
    root = load_tree("hybrid", cell, context=ctx)
    tick_until_done(root)
    assert root.status == Status.FAILURE and sorted(cell.picked) == ["L", "T", "V"]
    assert any("camera: no frame" in e and "giving up" in e for e in ctx.errors)
    assert "cannot tell whether the table is clear" in ctx.errors[-1]


def test_a_pick_that_never_holds_ends_the_tree_after_max_attempts(
        monkeypatch: pytest.MonkeyPatch) -> None:
    cell = FakeCell(THREE_CLUSTERED, fail={"pick": "the fingers closed on nothing"})
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell, expected=["V", "L", "T"])
    root = load_tree("hybrid", cell, context=ctx)
    ticks = tick_until_done(root)
    assert root.status == Status.FAILURE and ticks < 200
    assert cell.calls.count("pick") == 3 and cell.picked == []
    (piece,) = ctx.pick_attempts
    assert ctx.errors[-1].endswith(f"giving up on {piece}: 3 pick attempts failed "
                                   "(max_attempts 3); last: the fingers closed on nothing")


MY_PICK = """<?xml version="1.0"?>
<root BTCPP_format="4" main_tree_to_execute="t">
  <Include file="perceive.xml"/>
  <BehaviorTree ID="t">
    <Sequence>
      <SubTree ID="PerceiveScene" frame="{frame}" scene="{scene}"/>
      <RetryUntilSuccessful num_attempts="5">
        <PickNearestIsolated scene="{scene}" picked="{picked}" max_attempts="2"/>
      </RetryUntilSuccessful>
    </Sequence>
  </BehaviorTree>
</root>
"""


def test_max_attempts_is_a_tree_parameter(monkeypatch: pytest.MonkeyPatch,
                                          tmp_path: Path) -> None:
    cell = FakeCell(THREE_CLUSTERED, fail={"pick": "no grip"})
    install_fakes(monkeypatch, cell)
    path = write(tmp_path, MY_PICK)
    assert check_tree_file(path)[0] == []
    ctx = TaskContext(cell)
    root = load_tree(path, cell, context=ctx)
    tick_until_done(root)
    assert root.status == Status.FAILURE
    assert cell.calls.count("pick") == 2            # five tries of the leaf, two picks
    assert "giving up on T: 2 pick attempts failed (max_attempts 2)" in ctx.errors[-1]


# --- refusals -------------------------------------------------------------------------------

HEAD = '<?xml version="1.0"?>\n<root BTCPP_format="4">\n'


@pytest.mark.parametrize(("body", "line", "words"), [
    ('  <BehaviorTree ID="t">\n    <Sequence>\n      <Capture frame="{frame}">\n'
     '    </Sequence>\n  </BehaviorTree>\n</root>\n', 6, "malformed XML"),
    ('  <BehaviorTree ID="t">\n    <Sequence>\n      <Captur frame="{frame}"/>\n'
     '    </Sequence>\n  </BehaviorTree>\n</root>\n', 5, "unknown node <Captur> (did you mean "
                                                       "<Capture>?)"),
    ('  <BehaviorTree ID="t">\n    <Capture frame="{frame}" colour="red"/>\n'
     '  </BehaviorTree>\n</root>\n', 4, "unknown port 'colour' on <Capture>"),
    ('  <BehaviorTree ID="t">\n    <Perceive scene="{scene}"/>\n'
     '  </BehaviorTree>\n</root>\n', 4, "missing port 'frame' on <Perceive>"),
    ('  <BehaviorTree ID="t">\n    <RetryUntilSuccessful num_attempts="many">\n'
     '      <MoveHome/>\n    </RetryUntilSuccessful>\n  </BehaviorTree>\n</root>\n', 4,
     "parameter 'num_attempts' of <RetryUntilSuccessful> takes int"),
    ('  <BehaviorTree ID="t">\n    <Sequence>\n      <Capture frame="{x}"/>\n'
     '      <Perceive frame="{frame}" scene="{x}"/>\n    </Sequence>\n'
     '  </BehaviorTree>\n</root>\n', 6, "wrong port type: port 'scene' of <Perceive>"),
    ('  <BehaviorTree ID="t">\n    <Perceive frame="not a frame" scene="{scene}"/>\n'
     '  </BehaviorTree>\n</root>\n', 4, "wrong port type: port 'frame' of <Perceive> takes Frame"),
    ('  <BehaviorTree ID="t">\n    <SubTree ID="Nowhere"/>\n'
     '  </BehaviorTree>\n</root>\n', 4, "missing subtree 'Nowhere'"),
    ('  <BehaviorTree ID="t">\n    <SubTree ID="a"/>\n  </BehaviorTree>\n'
     '  <BehaviorTree ID="a">\n    <SubTree ID="b"/>\n  </BehaviorTree>\n'
     '  <BehaviorTree ID="b">\n    <SubTree ID="a"/>\n  </BehaviorTree>\n</root>\n', 10,
     "subtree cycle: a -> b -> a"),
    ('  <include path="singulate.xml"/>\n  <BehaviorTree ID="t">\n    <MoveHome/>\n'
     '  </BehaviorTree>\n</root>\n', 3, '<include path="..."> is not read'),
    ('  <BehaviorTree ID="t">\n    <SubTree ID="s" colour="{c}"/>\n  </BehaviorTree>\n'
     '  <BehaviorTree ID="s">\n    <MoveHome/>\n  </BehaviorTree>\n</root>\n', 4,
     "unknown port 'colour' of subtree 's'"),
    ('  <BehaviorTree ID="t">\n    <Inverter/>\n  </BehaviorTree>\n</root>\n', 4,
     "decorator: it takes exactly one child"),
    # a value a SubTree gives is checked against the port it reaches, and refused where the
    # user wrote it (not in scatter.xml, where the port is)
    ('  <Include file="scatter.xml"/>\n  <BehaviorTree ID="t">\n'
     '    <SubTree ID="ScatterOnce" frame="{frame}" scene="{scene}" picked="{picked}"\n'
     '             scatter_plan="{plan}" singulate_first="maybe"/>\n'
     '  </BehaviorTree>\n</root>\n', 5,
     "{singulate_first} is the value 'maybe', but it reaches port 'singulate_first' of "
     "<PlanScatter> at "),
    ('  <BehaviorTree ID="t">\n    <PickNearestIsolated scene="{scene}" max_attempts="twice"/>'
     '\n  </BehaviorTree>\n</root>\n', 4,
     "parameter 'max_attempts' of <PickNearestIsolated> takes int"),
    # py_trees' parser reads any memory other than true/false as false
    ('  <BehaviorTree ID="t">\n    <Sequence memory="yes">\n      <MoveHome/>\n'
     '    </Sequence>\n  </BehaviorTree>\n</root>\n', 4,
     "parameter 'memory' of <Sequence> takes true or false, not 'yes'"),
    # the parser cannot build these: refused by the check, not by a run's tree build
    ('  <BehaviorTree ID="t">\n    <Parallel policy="success_on_selected">\n'
     '      <MoveHome/>\n    </Parallel>\n  </BehaviorTree>\n</root>\n', 4,
     "policy 'success_on_selected' of <Parallel> is not read by py_trees' parser"),
    ('  <BehaviorTree ID="t">\n    <Sequence name="s">\n      <Sequence>\n'
     '        <MoveHome name="home"/>\n      </Sequence>\n      <MoveHome name="home"/>\n'
     '    </Sequence>\n  </BehaviorTree>\n</root>\n', 8, "two nodes would be named 's.home'"),
    ('  <Include file="t.xml"/>\n  <BehaviorTree ID="t">\n    <MoveHome/>\n'
     '  </BehaviorTree>\n</root>\n', 3, "'t.xml' includes the file being loaded"),
    ('  <BehaviorTree ID="t">\n    <ReactiveSequence memory="true">\n      <MoveHome/>\n'
     '    </ReactiveSequence>\n  </BehaviorTree>\n</root>\n', 4,
     "py_trees' parser refuses it"),
    # a soma_bt / BT.CPP node written in another case would reach py_trees' own node
    ('  <BehaviorTree ID="t">\n    <repeat num_cycles="2">\n      <MoveHome/>\n'
     '    </repeat>\n  </BehaviorTree>\n</root>\n', 4,
     "<repeat>: node tags are case-sensitive, write <Repeat>"),
    # parameters out of their bounds (`PARAMETER_MINIMUMS`), not silently clamped
    ('  <BehaviorTree ID="t">\n    <Capture frame="{frame}" retries="-3"/>\n'
     '  </BehaviorTree>\n</root>\n', 4, "parameter 'retries' of <Capture> must be at least 0"),
    ('  <BehaviorTree ID="t">\n    <Repeat num_cycles="-5">\n      <MoveHome/>\n'
     '    </Repeat>\n  </BehaviorTree>\n</root>\n', 4,
     "parameter 'num_cycles' of <Repeat> must be -1 (no limit) or at least 1, not '-5'"),
    ('  <BehaviorTree ID="t">\n    <PickNearestIsolated scene="{scene}" max_attempts="0"/>'
     '\n  </BehaviorTree>\n</root>\n', 4,
     "parameter 'max_attempts' of <PickNearestIsolated> must be -1 (no limit) or at least 1"),
    ('  <BehaviorTree ID="t">\n    <NoneMissing picked="{picked}" looks="0"/>\n'
     '  </BehaviorTree>\n</root>\n', 4, "parameter 'looks' of <NoneMissing> must be at least 1"),
    # nested past what the checks, the parser and a tick can walk by recursion (at 1000 the
    # check crashed with RecursionError); the element at depth 101 is named, on its line
    ('  <BehaviorTree ID="t">\n' + "<Sequence>\n" * 98 + "<MoveHome/>\n"
     + "</Sequence>\n" * 98 + "  </BehaviorTree>\n</root>\n", 102,
     "<MoveHome> is nested more than 100 elements deep"),
    # a value too long to quote is cut short (this one is past Python's int conversion limit)
    ('  <BehaviorTree ID="t">\n    <Repeat num_cycles="1' + "0" * 4300 + '">\n'
     '      <MoveHome/>\n    </Repeat>\n  </BehaviorTree>\n</root>\n', 4,
     "parameter 'num_cycles' of <Repeat> takes int, not '1000000000"),
])
def test_bad_files_are_refused_with_file_line_reason(tmp_path: Path, body: str, line: int,
                                                     words: str) -> None:
    path = write(tmp_path, HEAD + body)
    problems, _ = check_tree_file(path)
    assert problems, "expected a refusal"
    text = [str(p) for p in problems]
    assert any(t.startswith(f"{path}:{line}: ") and words in t for t in text), text
    cell = FakeCell(THREE_CLUSTERED)
    with pytest.raises(TreeError):
        load_tree(path, cell)


def test_unknown_shipped_name_is_refused() -> None:
    with pytest.raises(TreeError, match="no shipped tree of that name"):
        load_tree("hybird", FakeCell(THREE_CLUSTERED))


# --- composition ----------------------------------------------------------------------------

class PlaceInRow(SomaLeaf):
    """A user's leaf: reads `picked` and writes the row it would lay them out in (a test
    double for "then assemble / lay out the pieces")."""

    INPUT_PORTS = {"picked": PortInformation(list[str], True, "picked letters")}
    OUTPUT_PORTS = {"row": PortInformation(list[str], True, "the pieces in a row")}

    def update(self) -> Status:
        self._set_output("row", sorted(self.get_input("picked")))
        return Status.SUCCESS


USER_TREE = """<?xml version="1.0"?>
<root BTCPP_format="4" main_tree_to_execute="singulate_then_row">
  <Include file="perceive.xml"/>
  <Include file="singulate.xml"/>
  <BehaviorTree ID="LayOut" picked="{picked}" row="{row}">
    <Sequence name="LayOut">
      <MoveHome name="HomeBeforeLayout"/>
      <PlaceInRow picked="{picked}" row="{row}"/>
    </Sequence>
  </BehaviorTree>
  <BehaviorTree ID="singulate_then_row">
    <Sequence name="singulate_then_row">
      <SubTree ID="PerceiveScene" name="Look" frame="{frame}" scene="{scene}"/>
      <SubTree ID="Singulate" name="Singulate" frame="{frame}" scene="{scene}"
               picked="{picked}" push_plan="{push_plan}"/>
      <SubTree ID="LayOut" name="Layout" picked="{picked}" row="{row}"/>
    </Sequence>
  </BehaviorTree>
</root>
"""


def test_user_file_reuses_the_shipped_subtrees(monkeypatch: pytest.MonkeyPatch,
                                               tmp_path: Path) -> None:
    cell = FakeCell(THREE_CLUSTERED)
    install_fakes(monkeypatch, cell)
    path = write(tmp_path, USER_TREE, "mine.xml")
    assert check_tree_file(path, {"PlaceInRow": PlaceInRow})[0] == []
    root = load_tree(path, cell, nodes={"PlaceInRow": PlaceInRow}, expected=["V", "L", "T"])
    tick_until_done(root)
    assert root.status == Status.SUCCESS
    assert py_trees.blackboard.Blackboard.get("/row") == ["L", "T", "V"]


def test_user_file_with_an_undefined_node_is_refused(tmp_path: Path) -> None:
    path = write(tmp_path, USER_TREE.replace("PlaceInRow", "PlaceInCircle"), "mine.xml")
    problems, _ = check_tree_file(path)
    assert any("unknown node <PlaceInCircle>" in str(p) for p in problems)


class Report(py_trees.behaviour.Behaviour):
    """A plain py_trees leaf of the user's: succeeds once it saw every piece picked."""

    def __init__(self) -> None:
        super().__init__("Report")
        self.board = self.attach_blackboard_client("Report")
        self.board.register_key("/picked", access=py_trees.common.Access.READ)
        self.seen: list[str] = []

    def update(self) -> Status:
        self.seen = list(self.board.get("/picked"))
        return Status.SUCCESS


def test_shipped_tree_inserted_into_a_python_tree(monkeypatch: pytest.MonkeyPatch) -> None:
    cell = FakeCell(THREE_CLUSTERED)
    install_fakes(monkeypatch, cell)
    singulate = load_tree("hybrid", cell, expected=["V", "L", "T"])
    report = Report()
    root = py_trees.composites.Sequence("singulate, then report", memory=True,
                                        children=[singulate, report])
    tree = py_trees.trees.BehaviourTree(root)
    for _ in range(3000):
        tree.tick()
        if root.status != Status.RUNNING:
            break
    assert root.status == Status.SUCCESS
    assert sorted(report.seen) == ["L", "T", "V"]


def test_preempting_the_tree_cancels_the_motion(monkeypatch: pytest.MonkeyPatch) -> None:
    cell = FakeCell(THREE_CLUSTERED, polls=50)
    install_fakes(monkeypatch, cell)
    root = load_tree("hybrid", cell)
    for _ in range(5):
        root.tick_once()
    assert root.status == Status.RUNNING
    root.stop(Status.INVALID)
    assert cell.cancelled == ["scan"]


class PutBack(py_trees.behaviour.Behaviour):
    """A user's leaf: lays the picked pieces out on the table again, as they first stood."""

    def __init__(self, cell: FakeCell) -> None:
        super().__init__("PutBack")
        self.cell = cell

    def update(self) -> Status:
        self.cell.positions = {k: np.array([x, y, 0.0125]) for k, (x, y)
                               in THREE_CLUSTERED.items()}
        return Status.SUCCESS


def test_a_tree_ticked_again_after_it_finished_starts_a_new_run(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # A user's outer Repeat: each run singulates the pieces put back by the last. A new run
    # reads no scene and no picks of the last, and its pick attempts start again (they used
    # to add up until the fourth run gave every piece up).
    cell = FakeCell(THREE_CLUSTERED)
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell, expected=["V", "L", "T"])
    singulate = load_tree("pure_push", cell, context=ctx)
    once = py_trees.composites.Sequence("singulate, put back", memory=True,
                                        children=[singulate, PutBack(cell)])
    tick_until_done(once)
    assert once.status == Status.SUCCESS
    once.tick_once()                                          # the second run starts
    assert singulate.status == Status.RUNNING
    assert not py_trees.blackboard.Blackboard.exists("/scene")
    assert py_trees.blackboard.Blackboard.get("/picked") == []
    for _ in range(3):
        tick_until_done(once)
        assert once.status == Status.SUCCESS
    assert sorted(cell.picked) == sorted(4 * ["L", "T", "V"])
    assert ctx.pick_attempts == {"L": 1, "T": 1, "V": 1} and ctx.given_up == {}
    assert ctx.errors == [] and ctx.stats.picks == 12         # counters add up over runs
