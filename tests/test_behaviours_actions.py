"""Action leaves: non-blocking motions, cancellation on preemption, refusals, outputs and
counters."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import py_trees
import pytest
from py_trees.common import Status
from test_behaviours_fakes import (  # noqa: F401 - fixture
    CUBE_M,
    THREE_CLUSTERED,
    FakeCell,
    clean_blackboard,
    install_fakes,
    perceive_positions,
    predict_no_push,
)

from soma_bt.behaviours.actions import (
    Capture,
    ExecutePush,
    ExecuteScatter,
    MoveHome,
    Perceive,
    PickNearestIsolated,
    PlanPush,
    PlanPushFromHidden,
    PlanPushOffUnseen,
    PlanScatter,
    PlanTiltedPush,
)
from soma_bt.behaviours.context import TaskContext
from soma_bt.cell.base import CellFault, MotionStatus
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


def test_capture_retries_a_frame_without_depth_then_gives_up() -> None:
    """A frame the camera delivers with no depth readings is a camera fault: tried again on
    the next tick, and after `retries` + 1 such frames the leaf fails saying why."""
    cell = FakeCell(THREE_CLUSTERED, polls=1)
    good = cell.capture
    frames = iter([False, True])

    def capture():
        frame = good()
        if not next(frames, False):
            frame.depth_m = np.zeros_like(frame.depth_m)
        return frame

    cell.capture = capture
    node = wired(Capture, TaskContext(cell), frame="frame")
    statuses = [node.tick_once() or node.status for _ in range(2)]
    assert statuses == [Status.RUNNING, Status.SUCCESS]
    assert float(get("frame").depth_m.min()) > 0
    frames = iter([])                                 # no good frame any more
    ctx = TaskContext(cell)
    node = Capture(name="Capture", ctx=ctx, retries=1)
    node.setup_ports({"frame": "/frame"})
    statuses = [node.tick_once() or node.status for _ in range(2)]
    assert statuses == [Status.RUNNING, Status.FAILURE]
    assert "camera: unusable frame: depth readings at 0% of the pixels" in ctx.errors[-1]


def test_a_robot_fault_found_by_the_capture_fails_it_at_once() -> None:
    # The real cell checks the robot before it reads the camera: a protective stop is the
    # robot's fault, not a dropped frame, so it is neither retried nor called a camera fault.
    cell = FakeCell(THREE_CLUSTERED, polls=1)

    def capture():
        cell.calls.append("capture")
        raise CellFault("robot: protective stop (safety mode PROTECTIVE_STOP)")
    cell.capture = capture
    ctx = TaskContext(cell)
    node = wired(Capture, ctx, frame="frame")
    node.tick_once()
    assert node.status == Status.FAILURE and cell.calls.count("capture") == 1
    assert ctx.errors[-1] == "Capture: robot: protective stop (safety mode PROTECTIVE_STOP)"


def test_preempted_motion_is_cancelled() -> None:
    cell = FakeCell(THREE_CLUSTERED, polls=10)
    node = wired(MoveHome, TaskContext(cell))
    node.tick_once()
    assert node.status == Status.RUNNING
    node.stop(Status.INVALID)
    assert cell.cancelled == ["home"]


def test_a_motion_leaf_reports_each_step_of_the_route_once() -> None:
    """The leg the cell says the arm is in goes out as a "step" event when it changes (the
    recording's text log shows it), once per leg, in order."""
    cell = FakeCell(THREE_CLUSTERED, polls=6)
    ctx = TaskContext(cell)
    steps: list[str] = []
    ctx.sinks.append(type("S", (), {"on_event": lambda self, e: e.kind == "step" and
                                    steps.append(e.message)})())
    node = wired(MoveHome, ctx)
    while node.tick_once() or node.status == Status.RUNNING:
        pass
    assert node.status == Status.SUCCESS
    assert steps == ["home: approach", "home: work"]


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
    letters = " ".join(p.letter for p in scene_of(cell).pieces)
    assert plan.feedback_message.endswith(
        f"4 rollouts, predicted to leave {letters}; checked with the full strike: number 1 of 2 "
        "singulates")
    strike = wired(ExecuteScatter, ctx, scatter_plan="plan")
    strike.tick_once()
    assert strike.status == Status.RUNNING
    strike.tick_once()
    assert strike.status == Status.SUCCESS
    assert ctx.stats.scatters == 1
    assert "scatter_plan" in events and "scatter_done" in events
    assert [o.singulate_first for o in cell.scatter_options] == [False]


def test_plan_scatter_singulate_first_reaches_the_planner(monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    # An input port (scatter_once's tree gives it a value, test_trees); unwired, it is false
    # (the test above).
    cell = FakeCell(THREE_CLUSTERED)
    install_fakes(monkeypatch, cell)
    put("scene", scene_of(cell))
    put("first", True)
    plan = wired(PlanScatter, TaskContext(cell), scene="scene", scatter_plan="plan",
                 singulate_first="first")
    plan.tick_once()
    assert plan.status == Status.SUCCESS
    assert [o.singulate_first for o in cell.scatter_options] == [True]


@pytest.mark.parametrize("leaf, kind", [(ExecuteScatter, "strike"), (ExecutePush, "push")])
def test_a_motion_the_cell_refuses_is_not_counted(leaf, kind) -> None:
    # The real cell refuses a strike while the pendant's slider is below 100 % (and any
    # backend a pose out of reach) by a motion that fails at its first poll, nothing sent:
    # no scatter or push happened, so none is counted and no "start" is reported.
    why = f"{kind}: the teach pendant's speed slider is at 90 %"
    cell = FakeCell(THREE_CLUSTERED, refuse={kind: why})
    events: list[tuple[str, str]] = []
    ctx = TaskContext(cell, sinks=[SimpleNamespace(
        on_event=lambda e: events.append((e.kind, e.message)))])
    put("plan", ScatterPlan("V", np.array([0.0, 0.45, 0.03]), np.array([1.0, 0, 0]), 0.8, 0.0))
    put("push", PushPlan(("V", "L"), "V", np.array([0.0, 0.40, 0.018]),
                         np.array([0.0, 0.45, 0.018]), 0.08))
    node = wired(leaf, ctx, **({"scatter_plan": "plan"} if kind == "strike"
                               else {"push_plan": "push"}))
    node.tick_once()
    assert node.status == Status.FAILURE and why in ctx.errors[-1]
    assert (ctx.stats.scatters, ctx.stats.pushes) == (0, 0)
    assert not [m for k, m in events if k == "action"], events
    cell.refuse = {}                                  # the same leaf, not refused: counted
    node.tick_once()
    while node.status == Status.RUNNING:
        node.tick_once()
    assert node.status == Status.SUCCESS
    assert (ctx.stats.scatters, ctx.stats.pushes) == ((1, 0) if kind == "strike" else (0, 1))


@pytest.mark.parametrize("contact_mps, note", [(0.78, False), (0.60, True)])
def test_a_strike_says_how_fast_it_crossed_the_contact(contact_mps, note) -> None:
    """The strike's speed at the contact is what the scatter was planned on; a real arm under
    a reduced safety mode or a tool speed limit strikes slower, and nothing said so. The
    'strike done' line now gives the cell's measurement, with a note when it is more than
    10 % off the plan."""
    cell = FakeCell(THREE_CLUSTERED)
    real = cell.strike

    def measured(*args):
        motion = real(*args)
        motion.result["contact_speed_mps"] = contact_mps
        return motion

    cell.strike = measured
    events: list[tuple[str, str]] = []
    ctx = TaskContext(cell, sinks=[SimpleNamespace(
        on_event=lambda e: events.append((e.kind, e.message)))])
    put("plan", ScatterPlan("V", np.array([0.0, 0.45, 0.03]), np.array([1.0, 0, 0]), 0.8, 0.0))
    strike = wired(ExecuteScatter, ctx, scatter_plan="plan")
    while strike.status != Status.SUCCESS:
        strike.tick_once()
        assert strike.status in (Status.RUNNING, Status.SUCCESS)
    assert ("scatter_done", f"strike done: {contact_mps:.2f} m/s at the contact (planned "
                            "0.80)") in events
    notes = [m for k, m in events if k == "note"]
    assert notes == ([f"the strike crossed the contact at {contact_mps:.2f} m/s, not the "
                      "planned 0.80 m/s: the scatter was not the planned one (a reduced "
                      "safety mode, a speed limit or the speed slider slowed it?)"]
                     if note else [])


def test_no_strike_planned_over_hidden_pieces_says_why() -> None:
    from test_planning_helpers import formation_cell, perceived

    cell = formation_cell("seven-e")
    try:
        ctx = TaskContext(cell)
        put("scene", perceived(cell))
        plan = wired(PlanScatter, ctx, scene="scene", scatter_plan="plan")
        plan.tick_once()
        assert plan.status == Status.FAILURE
        assert "P, T rest on pieces the camera cannot see" in ctx.errors[-1]
    finally:
        cell.close()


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


# --- bounded pick attempts ----------------------------------------------------------------------

def tick_until_done(node: py_trees.behaviour.Behaviour, max_ticks: int = 50) -> Status:
    """Tick one leaf until it ends (SUCCESS or FAILURE)."""
    for _ in range(max_ticks):
        node.tick_once()
        if node.status in (Status.SUCCESS, Status.FAILURE):
            return node.status
    raise AssertionError(f"{node.name} still {node.status}")


def test_pick_gives_up_on_a_piece_after_max_attempts(monkeypatch: pytest.MonkeyPatch) -> None:
    cell = FakeCell({"V": (0.0, 0.45)}, polls=1, fail={"pick": "the fingers closed on nothing"})
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell)
    put("scene", scene_of(cell))
    node = PickNearestIsolated(name="Pick", ctx=ctx, max_attempts="2")   # as from a tree file
    node.setup_ports({"scene": "/scene", "picked": "/picked"})
    assert tick_until_done(node) == Status.FAILURE
    assert ctx.errors[-1] == ("Pick: pick attempt 1 of 2 at V failed: the fingers closed on "
                              "nothing")
    assert ctx.given_up == {}
    assert tick_until_done(node) == Status.FAILURE
    assert ctx.errors[-1] == ("Pick: giving up on V: 2 pick attempts failed (max_attempts 2); "
                              "last: the fingers closed on nothing")
    assert set(ctx.given_up) == {"V"} and ctx.pick_attempts == {"V": 2}
    assert tick_until_done(node) == Status.FAILURE        # given up: nothing moves any more
    assert cell.calls.count("pick") == 2 and "giving up on V" in node.feedback_message
    assert ctx.stats.picks == 0 and get("picked") == []


def test_pick_attempts_count_per_piece_across_other_picks(monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    cell = FakeCell({"V": (0.0, 0.45), "T": (0.2, 0.35)}, polls=1)
    install_fakes(monkeypatch, cell)
    tried: list[str] = []
    real_pick = cell.pick

    def pick(piece, *args):                       # V never holds, T does
        tried.append(piece)
        motion = real_pick(piece, *args)
        motion.fail = "V slips" if piece == "V" else None
        return motion
    monkeypatch.setattr(cell, "pick", pick)

    import soma_bt.planning.pick as pick_module

    def order_picks(scene, tcp):                  # V first, unless V was tried last
        return sorted(scene.isolated, key=lambda k: (tried[-1:] == [k], k != "V"))
    monkeypatch.setattr(pick_module, "order_picks", order_picks)
    ctx = TaskContext(cell)
    put("scene", scene_of(cell))
    node = wired(PickNearestIsolated, ctx, scene="scene", picked="picked")   # default: 3
    statuses = [tick_until_done(node) for _ in range(4)]
    # V fails, T is picked in between, then V fails twice more: T's pick renewed nothing.
    assert tried == ["V", "T", "V", "V"]
    assert statuses.count(Status.SUCCESS) == 1 and get("picked") == ["T"]
    assert ctx.pick_attempts == {"V": 3, "T": 1}
    assert "giving up on V: 3 pick attempts failed (max_attempts 3)" in ctx.errors[-1]
    assert tick_until_done(node) == Status.FAILURE and tried.count("V") == 3


def test_a_pick_undone_by_a_later_look_uses_an_attempt(monkeypatch: pytest.MonkeyPatch) -> None:
    cell = FakeCell({"V": (0.0, 0.45)}, polls=1)
    install_fakes(monkeypatch, cell)

    def place_that_drops():                       # the piece falls back, unnoticed
        cell.held = None
        return cell._motion("place")
    monkeypatch.setattr(cell, "place", place_that_drops)
    ctx = TaskContext(cell)
    put("frame", cell.capture())
    look = wired(Perceive, ctx, frame="frame", scene="scene")
    node = PickNearestIsolated(name="Pick", ctx=ctx, max_attempts=2)
    node.setup_ports({"scene": "/scene", "picked": "/picked"})
    for attempt in (1, 2):
        look.tick_once()
        assert tick_until_done(node) == Status.SUCCESS and ctx.pick_attempts == {"V": attempt}
    look.tick_once()                              # V is seen on the table again
    assert tick_until_done(node) == Status.FAILURE
    assert ctx.errors[-1] == ("Pick: giving up on V: 2 pick attempts failed (max_attempts 2); "
                              "last: V was seen on the table again after its place")
    assert cell.calls.count("pick") == 2 and ctx.stats.picks == 0


def test_pick_attempts_without_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    cell = FakeCell({"V": (0.0, 0.45)}, polls=1, fail={"pick": "no grip"})
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell)
    put("scene", scene_of(cell))
    node = PickNearestIsolated(name="Pick", ctx=ctx, max_attempts=-1)
    node.setup_ports({"scene": "/scene", "picked": "/picked"})
    for _ in range(5):
        assert tick_until_done(node) == Status.FAILURE
    assert ctx.errors[-1] == "Pick: pick attempt 5 at V failed: no grip" and not ctx.given_up


def test_a_halted_pick_gives_its_attempt_back(monkeypatch: pytest.MonkeyPatch) -> None:
    # A guard that halts the pick three times (max_attempts 2) must not give the piece up: no
    # grasp failed. Before, each halt used an attempt, and the third gave V up unpicked.
    cell = FakeCell({"V": (0.0, 0.45)}, polls=3)
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell)
    put("scene", scene_of(cell))
    node = PickNearestIsolated(name="Pick", ctx=ctx, max_attempts=2)
    node.setup_ports({"scene": "/scene", "picked": "/picked"})
    for _ in range(3):
        node.tick_once()
        assert node.status == Status.RUNNING and ctx.pick_attempts == {"V": 1}
        node.stop(Status.INVALID)                  # the guard halts it mid-grasp
        assert ctx.pick_attempts == {"V": 0}
    assert tick_until_done(node) == Status.SUCCESS
    assert get("picked") == ["V"] and not ctx.given_up and ctx.pick_attempts == {"V": 1}
    assert cell.calls.count("pick") == 4


def tilted_pick_node(monkeypatch: pytest.MonkeyPatch) -> tuple[FakeCell, TaskContext,
                                                                 PickNearestIsolated]:
    """V alone, standing on its edges, and grasps that touch it on one side only."""
    cell = FakeCell({"V": (0.0, 0.45)}, polls=1, tilted={"V"},
                    fail={"pick": "touch left: nothing, right: V; no grasp"})
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell)
    node = PickNearestIsolated(name="Pick", ctx=ctx, max_attempts=2)
    node.setup_ports({"scene": "/scene", "picked": "/picked"})
    return cell, ctx, node


def look(cell: FakeCell) -> None:
    put("scene", perceive_positions(dict(cell.positions), cell.capture(), tilted=cell.tilted))


def test_a_tilted_piece_whose_attempts_ran_out_is_picked_once_a_look_sees_it_flat(
        monkeypatch: pytest.MonkeyPatch) -> None:
    cell, ctx, node = tilted_pick_node(monkeypatch)
    look(cell)
    assert tick_until_done(node) == Status.FAILURE
    assert tick_until_done(node) == Status.FAILURE            # the last attempt: no give-up
    assert ctx.errors[-1].endswith("V stands on its edges: one more look before giving up on "
                                   "it") and ctx.given_up == {}
    cell.tilted, cell.fail = set(), {}                        # the grasp laid it on a face
    look(cell)
    assert tick_until_done(node) == Status.SUCCESS and get("picked") == ["V"]
    assert ctx.pick_attempts == {"V": 1} and ctx.attempts_renewed == {"V"}
    assert cell.calls.count("pick") == 3


def test_a_tilted_piece_gets_one_more_look_once(monkeypatch: pytest.MonkeyPatch) -> None:
    cell, ctx, node = tilted_pick_node(monkeypatch)
    look(cell)
    for _ in range(2):
        tick_until_done(node)
    look(cell)                                                # still on its edges: give up
    assert tick_until_done(node) == Status.FAILURE and set(ctx.given_up) == {"V"}
    assert ctx.errors[-1] == ("Pick: giving up on V: 2 pick attempts failed (max_attempts 2); "
                              "last: touch left: nothing, right: V; no grasp (V still stands "
                              "on its edges after one more look)")
    assert cell.calls.count("pick") == 2
    # renewed once, a piece that falls back onto its edges is given up at its last attempt
    cell, ctx, node = tilted_pick_node(monkeypatch)
    look(cell)
    for _ in range(2):
        tick_until_done(node)
    cell.tilted = set()
    look(cell)
    assert tick_until_done(node) == Status.FAILURE and ctx.attempts_renewed == {"V"}
    cell.tilted = {"V"}
    look(cell)
    assert tick_until_done(node) == Status.FAILURE
    assert "giving up on V: 2 pick attempts failed" in ctx.errors[-1]
    assert set(ctx.given_up) == {"V"} and cell.calls.count("pick") == 4


def test_push_plan_rolls_out_with_the_tasks_estimated_parameters(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The fallback's virtual world runs on the parameters the task was given (--params),
    not on the cell file's nominal ones."""
    import soma_bt.planning.push as push_module
    from soma_bt.physics.params import nominal_params

    cell = FakeCell(THREE_CLUSTERED, polls=1)
    install_fakes(monkeypatch, cell)
    estimate = nominal_params(cell.config)
    estimate.restitution_piece_piece = 0.123
    ctx = TaskContext(cell, params=estimate)
    seen: list[object] = []
    real = push_module.plan_push

    def spy(*args, **kwargs):
        seen.append(kwargs.get("params"))
        return real(*args, **kwargs)

    monkeypatch.setattr(push_module, "plan_push", spy)
    put("scene", scene_of(cell))
    plan = wired(PlanPush, ctx, scene="scene", push_plan="push")
    plan.tick_once()
    assert plan.status == Status.SUCCESS and seen == [estimate]


def test_push_plan_says_when_its_rollouts_ran_in_this_process(monkeypatch) -> None:
    """A pool whose worker processes could not start runs the same rollouts here, slower;
    nothing said so. PlanPush now notes it (to the log and the recording), and plans."""
    from soma_bt.planning import push as push_module

    cell = FakeCell(THREE_CLUSTERED, polls=1)
    install_fakes(monkeypatch, cell)
    real = push_module.plan_push

    def workerless(*args, **kwargs):
        plan = real(*args, **kwargs)
        kwargs["decision"].pool_note = "rollout workers cannot start (test)"
        return plan

    monkeypatch.setattr(push_module, "plan_push", workerless)
    notes: list[str] = []
    ctx = TaskContext(cell, sinks=[SimpleNamespace(
        on_event=lambda e: notes.append(e.message) if e.kind == "note" else None)])
    put("scene", scene_of(cell))
    plan = wired(PlanPush, ctx, scene="scene", push_plan="push")
    plan.tick_once()
    assert plan.status == Status.SUCCESS
    assert notes == ["push rollouts ran in this process, one at a time: rollout workers "
                     "cannot start (test)"]


def test_the_unpredicted_push_comes_from_the_failed_decision(monkeypatch) -> None:
    """`PlanPush unpredicted="true"` right after a `PlanPush` that found no push, on the same
    scene and picks, takes its push from that decision's candidates (`unpredicted_push`)
    instead of rolling them all out again; on a new look it plans again."""
    cell = FakeCell(THREE_CLUSTERED, polls=1)
    install_fakes(monkeypatch, cell)
    planned, taken = predict_no_push(monkeypatch, cell)
    ctx = TaskContext(cell)
    put("scene", scene_of(cell))
    put("picked", [])
    first = wired(PlanPush, ctx, scene="scene", picked="picked", push_plan="push")
    second = PlanPush(name="PlanUnpredictedPush", ctx=ctx, unpredicted="true")
    second.setup_ports({"scene": "/scene", "picked": "/picked", "push_plan": "/push"})
    first.tick_once()
    assert first.status == Status.FAILURE and len(planned) == 1
    second.tick_once()
    assert second.status == Status.SUCCESS and "unpredicted" in second.feedback_message
    assert len(planned) == 1 and taken == planned         # the same decision, not planned again
    assert ctx.failed_push is None
    first.tick_once()                                     # fails again on the same look ...
    put("scene", scene_of(cell))                          # ... then a new look
    second.tick_once()
    assert second.status == Status.SUCCESS and len(planned) == 3 and len(taken) == 1


def test_the_last_push_gives_a_tilted_piece_of_a_stuck_cluster_room(monkeypatch) -> None:
    """When no push line of a cluster has a free start (pieces leaning on each other), only
    `PlanPush unpredicted="true"`, the tree's last resort, pushes one of its tilted pieces
    (`tilted_cluster_push`); the first `PlanPush` fails as before."""
    import importlib

    cell = FakeCell(THREE_CLUSTERED, tilted={"L"})
    install_fakes(monkeypatch, cell)
    push = importlib.import_module("soma_bt.planning.push")
    monkeypatch.setattr(push, "plan_push", lambda *a, **k: None)
    monkeypatch.setattr(push, "unpredicted_push", lambda *a, **k: None)
    ctx = TaskContext(cell)
    put("scene", perceive_positions(dict(cell.positions), tilted={"L"}))
    put("picked", [])
    first = wired(PlanPush, ctx, scene="scene", picked="picked", push_plan="push")
    last = PlanPush(name="PlanUnpredictedPush", ctx=ctx, unpredicted="true")
    last.setup_ports({"scene": "/scene", "picked": "/picked", "push_plan": "/push"})
    first.tick_once()
    assert first.status == Status.FAILURE
    last.tick_once()
    assert last.status == Status.SUCCESS and get("push").pushed == "L"
    assert "room for a tilted piece" in last.feedback_message and ctx.failed_push is None


def test_tilted_push_for_a_crowded_piece_up_to_max_pushes(monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    cell = FakeCell({"V": (0.0, 0.45), "T": (0.08, 0.45)}, tilted={"T"})
    install_fakes(monkeypatch, cell)
    notes: list[str] = []
    ctx = TaskContext(cell, sinks=[SimpleNamespace(
        on_event=lambda e: notes.append(e.message) if e.kind == "note" else None)])
    put("scene", perceive_positions(dict(cell.positions), tilted={"T"}))
    put("picked", [])
    for n in (1, 2):
        node = wired(PlanTiltedPush, ctx, scene="scene", picked="picked", push_plan="push_plan")
        node.tick_once()
        assert node.status == Status.SUCCESS
        assert get("push_plan").pushed == "T" and ctx.tilted_pushes == {"T": n}
        assert "push 2 of 2" in node.feedback_message if n == 2 else True
    node.tick_once()                         # still crowded after max_pushes (2): as it lies
    assert node.status == Status.FAILURE
    assert ctx.left_tilted == {"T"} and ctx.errors == []
    assert notes == ["T is tilted, 30 mm from the nearest piece after 2 pushes: picking it as "
                     "it lies"]


def test_no_tilted_push_for_a_piece_with_room(monkeypatch: pytest.MonkeyPatch) -> None:
    cell = FakeCell({"V": (0.0, 0.45), "T": (0.2, 0.45)}, tilted={"T"})
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell)
    put("scene", perceive_positions(dict(cell.positions), tilted={"T"}))
    node = wired(PlanTiltedPush, ctx, scene="scene", picked="picked", push_plan="push_plan")
    node.tick_once()
    assert node.status == Status.FAILURE
    assert ctx.tilted_pushes == {} and ctx.left_tilted == set() and ctx.errors == []


def test_push_off_unseen_for_a_perched_piece_up_to_max_pushes(monkeypatch: pytest.MonkeyPatch
                                                               ) -> None:
    cell = FakeCell({"V": (0.0, 0.45), "T": (0.2, 0.35, 1.5 * CUBE_M), "L": (0.2, 0.35)})
    install_fakes(monkeypatch, cell)
    notes: list[str] = []
    ctx = TaskContext(cell, sinks=[SimpleNamespace(
        on_event=lambda e: notes.append(e.message) if e.kind == "note" else None)])
    put("scene", perceive_positions(dict(cell.positions)))
    put("picked", [])
    for n in (1, 2):
        node = wired(PlanPushOffUnseen, ctx, scene="scene", picked="picked",
                     push_plan="push_plan")
        node.tick_once()
        assert node.status == Status.SUCCESS
        assert get("push_plan").pushed == "T" and ctx.unseen_pushes == {"T": n}
        assert f"push {n} of 2" in node.feedback_message
    node.tick_once()                        # still perched after max_pushes (2): as it lies
    assert node.status == Status.FAILURE
    assert ctx.left_on_unseen == {"T"} and ctx.errors == []
    assert notes == ["T still rests on something unseen after 2 pushes: picking it as it lies"]


def test_no_push_off_unseen_for_pieces_on_the_table(monkeypatch: pytest.MonkeyPatch) -> None:
    cell = FakeCell({"V": (0.0, 0.45), "T": (0.2, 0.45)})
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell)
    put("scene", perceive_positions(dict(cell.positions)))
    node = wired(PlanPushOffUnseen, ctx, scene="scene", picked="picked", push_plan="push_plan")
    node.tick_once()
    assert node.status == Status.FAILURE
    assert ctx.unseen_pushes == {} and ctx.left_on_unseen == set() and ctx.errors == []


def test_push_from_hidden_spots_or_a_wait_for_the_next_push() -> None:
    """pure_push seven-e (`HIDDEN_A`): P and Z lie beside where the A the last look missed may
    hide. P, nearest the gripper, has no push away (boxed in) and waits for the next push, as
    T and B are a cluster to push; Z gets one. With no push made since, P is picked as it lies
    next time; Z, its pushes used up, waits."""
    from test_planning_helpers import CFG, HIDDEN_A, HIDDEN_A_LAST, blocks_cell, perceived

    cell = blocks_cell(CFG, HIDDEN_A)
    try:
        scene = perceived(cell)
        notes: list[str] = []
        ctx = TaskContext(cell, sinks=[SimpleNamespace(
            on_event=lambda e: notes.append(e.message) if e.kind == "note" else None)])
        ctx.looked("ABPTZ", {"A": HIDDEN_A_LAST})
        ctx.looked([p.letter for p in scene.pieces],
                   {p.letter: p.pose.cube_centres_m for p in scene.pieces})
        put("scene", scene)
        put("picked", [])
        node = wired(PlanPushFromHidden, ctx, scene="scene", picked="picked",
                     push_plan="push_plan")
        node.tick_once()
        assert node.status == Status.SUCCESS and get("push_plan").pushed == "Z"
        assert ctx.hidden_pushes == {"Z": 1} and ctx.waiting_by_hidden == {"P": 0}
        assert ctx.pick_waits("P") and notes == [
            "P lies beside spots a missing piece may hide in and no push slides it away: its "
            "pick waits for the next push"]
        node.tick_once()                        # no push made since P waited: as it lies
        assert node.status == Status.SUCCESS and ctx.hidden_pushes == {"Z": 2}
        assert ctx.left_by_hidden == {"P"} and notes[-1].endswith("picking it as it lies")
        node.tick_once()                        # Z's pushes used up: it waits
        assert node.status == Status.FAILURE and ctx.waiting_by_hidden == {"P": 0, "Z": 0}
        assert notes[-1] == ("Z still lies beside spots a missing piece may hide in after 2 "
                             "pushes: its pick waits for the next push") and ctx.errors == []
    finally:
        cell.close()


def test_pick_place_robot_time_is_booked_once(monkeypatch: pytest.MonkeyPatch) -> None:
    # A finished pick leaf is stopped again when its sequence starts over (after a push, say):
    # the robot time since then is not pick-and-place time.
    cell = FakeCell({"V": (0.0, 0.45)}, polls=2, fail={"pick": "the fingers closed on nothing"})
    install_fakes(monkeypatch, cell)
    ctx = TaskContext(cell)
    put("scene", scene_of(cell))
    node = wired(PickNearestIsolated, ctx, scene="scene", picked="picked")
    assert tick_until_done(node) == Status.FAILURE
    assert ctx.stats.pick_place_robot_s == pytest.approx(0.2)
    push = cell.push(np.array([0.2, 0.3, 0.01]), np.array([0.25, 0.3, 0.01]), 0.1)
    while push.poll() is MotionStatus.RUNNING:
        pass
    node.stop(Status.INVALID)
    assert ctx.stats.pick_place_robot_s == pytest.approx(0.2)
