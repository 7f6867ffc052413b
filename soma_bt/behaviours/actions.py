"""Action leaves: capture, perceive, plan and execute a scatter, pick the nearest isolated
piece, plan and execute a push, move home.

Motions never block a tick: a motion leaf starts its motion in `initialise()`, returns RUNNING
while the cell reports the motion RUNNING, and cancels it (a safe stop) in `terminate()` when
the tree preempts it. A motion the safety envelope refuses, or a cell fault, makes the leaf
return FAILURE with the reason in its feedback message and in the task context's errors.

Planning and perception run inside one tick (they are synchronous calls); their wall time goes
to the context's `compute_s`.

Faults the tree recovers from: a dropped frame is captured again on the next tick (`Capture`'s
`retries`); a piece whose place failed (the gripper was empty: the grasp slipped) is not picked,
and a piece recorded as picked that a later look sees on the table again stops counting as
picked (`Perceive`), so the tree picks it again.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import py_trees
from py_trees.common import Status
from py_trees.ports import BehaviourWithPorts, PortInformation

from soma_bt.behaviours import blackboard as bb
from soma_bt.behaviours.context import TaskContext
from soma_bt.behaviours.parameters import Minimum, parameter
from soma_bt.cell.base import CameraFault, CellFault, Motion, MotionStatus
from soma_bt.cell.frame import Frame
from soma_bt.cell.safety import SafetyError
from soma_bt.planning.plans import PickPlan, PushPlan, ScatterPlan

if TYPE_CHECKING:
    from soma_bt.vision.scene import Scene


class SomaLeaf(BehaviourWithPorts):
    """Base of the soma_bt leaves: holds the task context the registry binds."""

    def __init__(self, name: str, ctx: TaskContext, **kwargs: Any) -> None:
        super().__init__(name=name, **kwargs)
        self.ctx = ctx

    def fail(self, message: str) -> Status:
        """Record an error and return FAILURE."""
        self.feedback_message = message
        self.ctx.error(self.name, message)
        return Status.FAILURE

    def picked_input(self) -> list[str]:
        """The `picked` input without the pieces seen back on the table since their pick."""
        return self.ctx.confirmed(self.get_input(bb.PICKED))


class MotionLeaf(SomaLeaf):
    """Base of the leaves that move the robot: subclasses start the first motion in `start()`
    and may chain another in `finished()`. Each leg of a motion's route the cell reports
    (`Motion.step`) is emitted once, as a "step" event, when the motion enters it."""

    def __init__(self, name: str, ctx: TaskContext, **kwargs: Any) -> None:
        super().__init__(name=name, ctx=ctx, **kwargs)
        self.motion: Motion | None = None
        self.motion_status: MotionStatus | None = None
        self._start_error: str | None = None
        self._step: str | None = None
        self._begun = False

    def start(self) -> Motion | None:
        """Return the first motion, or None after `refuse()` (update() then fails)."""
        raise NotImplementedError

    def finished(self, motion: Motion) -> Motion | Status:
        """The current motion succeeded: return the next motion or the final status."""
        return Status.SUCCESS

    def begun(self, motion: Motion) -> None:
        """The first motion was not refused at its first poll: it runs (or ran). Counting and
        "start" events go here, so that a motion the backend refused is not counted."""

    def refuse(self, message: str) -> None:
        """Mark the start as refused (update() then returns FAILURE with this message)."""
        self._start_error = message

    def initialise(self) -> None:
        """Start the motion (checked by the safety envelope before anything moves)."""
        self.motion, self.motion_status, self._start_error = None, None, None
        self._step = None
        self._begun = False
        try:
            self.motion = self.start()
        except (SafetyError, CellFault) as exc:
            self._start_error = str(exc)
        if self.motion is not None:
            self.motion_status = MotionStatus.RUNNING
            self.feedback_message = "moving"

    def update(self) -> Status:
        """RUNNING while the robot moves; SUCCESS / FAILURE when the motion(s) end."""
        if self.motion is None:
            return self.fail(self._start_error or "no motion started")
        self.motion_status = self.motion.poll()
        if not self._begun:
            self._begun = True
            if not self.motion.refused:
                self.begun(self.motion)
        step = self.motion.step
        if step is not None and step != self._step:
            self._step = step
            self.ctx.emit("step", self.name, step)
        if self.motion_status is MotionStatus.RUNNING:
            return Status.RUNNING
        if self.motion_status is MotionStatus.FAILED:
            return self.fail(self.motion.error or "motion failed")
        try:
            following = self.finished(self.motion)
        except (SafetyError, CellFault) as exc:
            return self.fail(str(exc))
        if isinstance(following, Status):
            return following
        self.motion, self.motion_status = following, MotionStatus.RUNNING
        return Status.RUNNING

    def terminate(self, new_status: Status) -> None:
        """On preemption (INVALID) cancel a motion still running: the robot stops safely."""
        if (new_status == Status.INVALID and self.motion is not None
                and self.motion_status is MotionStatus.RUNNING):
            self.motion.cancel()
            self.motion_status = MotionStatus.FAILED
            self.feedback_message = "cancelled"
            self.ctx.emit("action", self.name, "cancelled", phase="cancel")


class Capture(MotionLeaf, register=False):
    """Move to the scan pose, then take one RGB-D frame; a dropped (or late) frame, or one
    vision cannot use (`Frame.defect`: e.g. no depth readings), is tried again on the next
    tick, `retries` times (parameter, default 2, at least 0: a tree file is refused below; from
    Python, below 0 counts as 0).

    Writes `frame` (Frame). RUNNING while moving and retrying; SUCCESS once the frame is
    written; FAILURE if the move is refused or fails, the camera delivered nothing usable
    `retries` + 1 times in a row (`CameraFault`), or the capture found the cell itself at
    fault (the robot, the physics: no retry, with the cell's reason).
    """

    INPUT_PORTS: dict[str, PortInformation] = {}
    OUTPUT_PORTS = {bb.FRAME: bb.frame_port("the frame taken at the scan pose")}
    PARAMETER_MINIMUMS = {"retries": Minimum(0)}

    def __init__(self, name: str, ctx: TaskContext, retries: int = 2, **kwargs: Any) -> None:
        super().__init__(name=name, ctx=ctx, **kwargs)
        self.retries = max(0, parameter(retries, int))
        self.attempts = 0
        self._at_scan = False

    def initialise(self) -> None:
        """Start the move to the scan pose, with no capture attempt yet."""
        self.attempts, self._at_scan = 0, False
        super().initialise()

    def start(self) -> Motion:
        """Start the move to the scan pose."""
        self.ctx.emit("action", self.name, "moving to the scan pose", phase="start")
        return self.ctx.cell.move_to_scan()

    def update(self) -> Status:
        """Move (see MotionLeaf), then capture; at the scan pose, capture again."""
        if self._at_scan:
            return self._capture()
        return super().update()

    def finished(self, motion: Motion) -> Status:
        """At the scan pose: capture."""
        self._at_scan = True
        return self._capture()

    def _capture(self) -> Status:
        """One capture attempt: SUCCESS with the frame written, RUNNING to retry, FAILURE."""
        self.attempts += 1
        try:
            frame = self.ctx.cell.capture()
            problem = frame.defect()
            if problem is not None:          # delivered, but nothing vision could use
                raise CameraFault(f"camera: unusable frame: {problem}")
        except CameraFault as exc:
            reason = str(exc) if str(exc).startswith("camera") else f"camera: {exc}"
            if self.attempts > self.retries:
                return self.fail(f"{reason}; no frame in {self.attempts} attempt(s), giving up")
            self.feedback_message = (f"{reason}; retrying (retry {self.attempts} of "
                                     f"{self.retries})")
            self.ctx.emit("action", self.name, self.feedback_message, phase="retry")
            return Status.RUNNING
        except CellFault as exc:             # the robot or the physics: a retry cannot help
            return self.fail(str(exc))
        self._set_output(bb.FRAME, frame)
        self.feedback_message = "captured"
        self.ctx.emit("frame", self.name, "captured a frame", frame=frame)
        return Status.SUCCESS


class Perceive(SomaLeaf, register=False):
    """Segment the frame into pieces, contacts, clusters and isolated pieces.

    Reads `frame` (Frame); writes `scene` (Scene). SUCCESS when a scene is written; FAILURE
    when vision raises on the frame. Counts one perception and its wall time.
    """

    INPUT_PORTS = {bb.FRAME: bb.frame_port("the frame to perceive")}
    OUTPUT_PORTS = {bb.SCENE: bb.scene_port("the perceived scene")}

    def update(self) -> Status:
        """Run vision on the frame."""
        frame: Frame = self.get_input(bb.FRAME)
        from soma_bt.vision.scene import perceive  # vision loads only when a tree runs

        try:
            with self.ctx.timed("perception"):
                scene = perceive(frame, self.ctx.cfg, hsv=self.ctx.hsv)
        except (ValueError, RuntimeError) as exc:
            return self.fail(f"vision: {exc}")
        self.ctx.stats.perceptions += 1
        letters = [p.letter for p in scene.pieces]
        for k in self.ctx.looked(letters, {p.letter: p.fitted_pose.cube_centres_m
                                           for p in scene.pieces}):
            self.ctx.error(self.name, f"{k} is on the table again after its place (it slipped "
                                      "or fell out): not picked, it will be picked again")
            self.ctx.emit("unpicked", self.name, f"{k} back on the table", piece=k)
        self._set_output(bb.SCENE, scene)
        self.feedback_message = (f"{len(letters)} pieces, {len(scene.clusters)} clusters, "
                                 f"isolated {''.join(scene.isolated) or '-'}")
        self.ctx.emit("scene", self.name, self.feedback_message, scene=scene, frame=frame)
        return Status.SUCCESS


class PlanScatter(SomaLeaf, register=False):
    """Plan one scatter strike in the virtual world built from the scene.

    Reads `scene`; writes `scatter_plan` (ScatterPlan). SUCCESS with a plan; FAILURE when no
    strike is found, or when perceived pieces rest on pieces the camera cannot see (the
    virtual world cannot be built: the tree pushes instead). Its wall time counts as planning.
    Input port `singulate_first` (bool, default false): rank a strike that singulates every
    piece in the virtual world above a safe one that leaves a cluster, for a tree that fails
    on a cluster as on a lost piece (`scatter_once`; `ScatterOptions.singulate_first`). The
    default suits a tree that pushes what the strike leaves. A port, not a parameter, so a
    SubTree instance can set it (`<SubTree ID="ScatterOnce" singulate_first="true"/>`).
    """

    SINGULATE_FIRST = "singulate_first"
    INPUT_PORTS = {
        bb.SCENE: bb.scene_port(),
        SINGULATE_FIRST: PortInformation(bool, False, "rank singulating strikes above safe ones",
                                         default_value=False),
    }
    OUTPUT_PORTS = {bb.SCATTER_PLAN: PortInformation(ScatterPlan, True, "the planned strike")}

    def update(self) -> Status:
        """Call the scatter planner."""
        from soma_bt.planning.scatter import ScatterOptions, plan_scatter  # load when run

        scene = self.get_input(bb.SCENE)
        tcp = self.ctx.cell.tcp_position()
        opts = ScatterOptions(singulate_first=self.get_input(self.SINGULATE_FIRST))
        with self.ctx.timed("planning"):
            plan = plan_scatter(scene, self.ctx.cfg, self.ctx.params, tcp, options=opts)
        if plan is None:
            hidden = scene.resting_on_unseen()
            if hidden:
                return self.fail(f"no scatter strike: {', '.join(hidden)} rest on pieces the "
                                 "camera cannot see, so the virtual world cannot predict a strike")
            return self.fail("no scatter strike found for this scene")
        self._set_output(bb.SCATTER_PLAN, plan)
        predicted = " ".join("+".join(g) for g in plan.predicted_groups)
        self.feedback_message = (f"strike {plan.piece} at {plan.speed_mps:.2f} m/s, "
                                 f"{plan.rollouts} rollouts"
                                 + (f", predicted to leave {predicted}" if predicted else "")
                                 + (f"; {plan.checked}" if plan.checked else ""))
        self.ctx.emit("scatter_plan", self.name, self.feedback_message, plan=plan, scene=scene)
        return Status.SUCCESS


class ExecuteScatter(MotionLeaf, register=False):
    """Strike as planned.

    Reads `scatter_plan`. RUNNING during the strike; SUCCESS when it is done; FAILURE when the
    strike is refused (strike caps, workspace box) or fails. Counts one scatter once it starts
    (not one the cell refused).
    """

    INPUT_PORTS = {bb.SCATTER_PLAN: PortInformation(ScatterPlan, True, "the strike to run")}
    OUTPUT_PORTS: dict[str, PortInformation] = {}
    SPEED_TOLERANCE = 0.10   # a strike this much off its planned speed at the contact is noted

    def start(self) -> Motion:
        """Start the strike."""
        plan: ScatterPlan = self.get_input(bb.SCATTER_PLAN)
        return self.ctx.cell.strike(plan.contact_point_m, plan.direction, plan.speed_mps)

    def begun(self, motion: Motion) -> None:
        """Count the scatter (a strike the cell refused is none)."""
        plan: ScatterPlan = self.get_input(bb.SCATTER_PLAN)
        self.ctx.stats.scatters += 1
        self.ctx.emit("action", self.name, f"striking {plan.piece} at {plan.speed_mps:.2f} m/s",
                      phase="start", plan=plan)

    def finished(self, motion: Motion) -> Status:
        """Report the strike as done, with the TCP speed the cell measured at the contact
        (`contact_speed_mps`: the simulated arm's just before it touched the first piece, the
        real arm's where it passed the planned contact point), and a note when it is more
        than `SPEED_TOLERANCE` off the planned speed: the scatter was not the planned one."""
        plan: ScatterPlan = self.get_input(bb.SCATTER_PLAN)
        measured = motion.result.get("contact_speed_mps")
        if measured is None:
            self.ctx.emit("scatter_done", self.name, "strike done")
            return Status.SUCCESS
        self.ctx.emit("scatter_done", self.name, f"strike done: {measured:.2f} m/s at the "
                                                 f"contact (planned {plan.speed_mps:.2f})",
                      contact_speed_mps=float(measured), planned_speed_mps=plan.speed_mps)
        if abs(measured - plan.speed_mps) > self.SPEED_TOLERANCE * plan.speed_mps:
            self.ctx.emit("note", self.name, f"the strike crossed the contact at "
                                             f"{measured:.2f} m/s, not the planned "
                                             f"{plan.speed_mps:.2f} m/s: the scatter was not the "
                                             "planned one (a reduced safety mode, a speed "
                                             "limit or the speed slider slowed it?)")
        return Status.SUCCESS


class PickNearestIsolated(MotionLeaf, register=False):
    """Pick the isolated piece nearest the gripper that has not been picked yet and place it
    in the bin, with a bounded number of attempts per piece.

    Reads `scene` and its own `picked`; writes `picked` (the letter appended) once the piece is
    in the bin, and rewrites it without the pieces seen back on the table since their pick.
    RUNNING while picking and placing; SUCCESS once placed; FAILURE when no isolated piece can
    be grasped, or the pick or the place fails (e.g. the gripper is empty at the place: the
    grasp slipped; the piece is then not picked). Counts one pick when placed.

    Attempts (parameter `max_attempts`, default 3; -1: no limit; a tree file is refused below -1
    and at 0; from Python, any negative is no limit and 0 counts as 1): every
    pick this leaf starts is one attempt at that piece, counted per piece for the whole run in
    the task context (`pick_attempts`, shared by every picking leaf of the tree). A grasp that
    fails, a place that is refused, a motion the safety envelope refuses, and a pick that a
    later look undoes (the piece is seen on the table again after its place) each use one; a
    pick halted by the tree (a guard, a Parallel's sibling) gives its attempt back.
    Picking another piece leaves a piece's count alone, and the count is not renewed when a
    push or a new look moves the piece: pushes are not bounded themselves, so a count they
    reset could again let a grasp that never holds run until the tick budget. Attempt k at a
    piece uses its k-th best grasp (`plan_pick(rank=...)`, cycling): a retry does not repeat
    the grasp that just failed.

    The leaf gives up on a piece - FAILURE, with the error `giving up on V: 3 pick attempts
    failed (max_attempts 3); last: ...`, booked in the context's `given_up` for `NoneGivenUp` -
    when the last allowed attempt at it fails, or when it would start a pick while a piece on
    the table, not picked, has no attempt left (its last pick was undone by a look). It then
    moves nothing: once a piece is given up the task cannot succeed, so the tree stops.

    One exception, once per piece: when the last allowed attempt fails at a piece the scene
    showed tilted (standing on its edges: `Scene.tilted`, whose poses are unreliable), the leaf
    waits for the next look instead. If that look sees the piece lying on a face, its count
    starts again; if it still stands on its edges, the leaf gives up. A failed grasp often
    lays such a piece flat: on pure_push seven-e (one CPU's run of it), B stood 45° on two
    edges, each of three grasps touched it on one side only, and the third left it on a face,
    in a pose vision models and the grasps hold.
    """

    INPUT_PORTS = {bb.SCENE: bb.scene_port()}
    OUTPUT_PORTS = {bb.PICKED: bb.picked_port()}
    PARAMETER_MINIMUMS = {"max_attempts": Minimum(1, or_no_limit=True)}

    def __init__(self, name: str, ctx: TaskContext, max_attempts: int = 3,
                 **kwargs: Any) -> None:
        super().__init__(name=name, ctx=ctx, **kwargs)
        limit = parameter(max_attempts, int)
        self.max_attempts: int | None = None if limit < 0 else max(1, limit)
        self.plan: PickPlan | None = None
        self.stage = "pick"
        self._attempt: str | None = None
        self._robot_t0: float | None = None   # robot time its motions started at

    def start(self) -> Motion | None:
        """Give up on a piece with no attempt left; else choose and plan the pick, start it."""
        from soma_bt.planning.pick import order_picks, plan_pick  # planners load only when run

        self.plan = None
        self._robot_t0 = self.ctx.cell.robot_time_s
        scene = self.get_input(bb.SCENE)
        picked = self._picked_so_far()
        self._renew_laid_flat(scene)
        spent = [p.letter for p in scene.pieces
                 if p.letter not in picked and not self._attempts_left(p.letter)]
        if spent:
            k = spent[0]
            last = self.ctx.tilted_last_look.pop(k, None)
            self.refuse(self.ctx.given_up.get(k) or self._give_up(
                k, f"{last} ({k} still stands on its edges after one more look)" if last
                else f"{k} was seen on the table again after its place"))
            return None
        with self.ctx.timed("planning"):
            order = order_picks(scene, self.ctx.cell.tcp_position())
            for letter in (k for k in order if k not in picked and not self.ctx.pick_waits(k)):
                # a retry takes the next-best grasp, not the one that just failed
                self.plan = plan_pick(scene, letter, self.ctx.cfg,
                                      rank=self.ctx.pick_attempts.get(letter, 0))
                if self.plan is not None:
                    break
        if self.plan is None:
            self.refuse("no isolated piece left that can be grasped")
            return None
        p = self.plan
        self._attempt = p.piece
        n = self.ctx.pick_started(p.piece)
        self.ctx.emit("pick_plan", self.name, f"picking {p.piece}", plan=p, scene=scene)
        self.ctx.emit("action", self.name, f"picking {p.piece} (attempt {self._nth(n)})",
                      phase="start", plan=p)
        return self.ctx.cell.pick(p.piece, p.grasp_m, p.yaw_rad, p.opening_m)

    def finished(self, motion: Motion) -> Motion | Status:
        """After the grasp, start the place; after the place, record the pick."""
        assert self.plan is not None
        if self.stage == "pick":
            self.stage = "place"
            self.feedback_message = f"placing {self.plan.piece}"
            return self.ctx.cell.place()
        self._attempt = None
        picked = self._picked_so_far() + [self.plan.piece]
        self._set_output(bb.PICKED, picked)
        self.ctx.stats.picks += 1
        self.ctx.placed_piece(self.plan.piece)
        self.feedback_message = f"picked {self.plan.piece}"
        self.ctx.emit("picked", self.name, self.feedback_message, piece=self.plan.piece,
                      picked=picked)
        return Status.SUCCESS

    def fail(self, message: str) -> Status:
        """Record an error and return FAILURE; a failed attempt says which attempt it was, and
        the last allowed one gives the piece up."""
        k, self._attempt = self._attempt, None
        if k is None:
            return super().fail(message)
        failed = f"pick attempt {self._nth(self.ctx.pick_attempts.get(k, 0))} at {k} failed: " \
                 f"{message}"
        if self._attempts_left(k):
            return super().fail(failed)
        # the scene the attempt was planned on (no look runs while this leaf does)
        if k in self.get_input(bb.SCENE).tilted and k not in self.ctx.attempts_renewed:
            self.ctx.tilted_last_look[k] = message
            return super().fail(f"{failed}; {k} stands on its edges: one more look before "
                                "giving up on it")
        return super().fail(self._give_up(k, message))

    def initialise(self) -> None:
        """Start with the grasp."""
        self.stage = "pick"
        self._attempt = None
        super().initialise()

    def _renew_laid_flat(self, scene: Scene) -> None:
        """Start the count again of each piece waiting for one more look that this scene sees
        lying on a face (see the class doc)."""
        seen = {p.letter for p in scene.pieces}
        for k in [k for k in self.ctx.tilted_last_look if k in seen and k not in scene.tilted]:
            del self.ctx.tilted_last_look[k]
            self.ctx.attempts_renewed.add(k)
            self.ctx.pick_attempts[k] = 0
            self.ctx.emit("note", self.name, f"{k} lies on a face now: its pick attempts start "
                          "again")

    def _nth(self, n: int) -> str:
        """'n of max_attempts' (just 'n' without a limit)."""
        return f"{n} of {self.max_attempts}" if self.max_attempts is not None else str(n)

    def _attempts_left(self, letter: str) -> bool:
        """Whether another pick of `letter` may start."""
        return self.max_attempts is None or \
            self.ctx.pick_attempts.get(letter, 0) < self.max_attempts

    def _give_up(self, letter: str, last: str) -> str:
        """Book `letter` as given up; returns the error."""
        n = self.ctx.pick_attempts.get(letter, 0)
        message = (f"giving up on {letter}: {n} pick attempt{'s' if n != 1 else ''} failed "
                   f"(max_attempts {self.max_attempts}); last: {last}")
        self.ctx.give_up(letter, message)
        return message

    def _picked_so_far(self) -> list[str]:
        """`picked` as written so far, rewritten without the pieces seen back on the table."""
        written = list(self.get_last_output(bb.PICKED))
        picked = self.ctx.confirmed(written)
        if picked != written:
            self._set_output(bb.PICKED, picked)
            self.ctx.back_on_table.difference_update(written)
        return picked

    def terminate(self, new_status: Status) -> None:
        """Cancel on preemption; book the robot time spent picking and placing, once (a
        finished leaf is stopped again when its parent starts over: that books nothing).
        Halted (INVALID) while picking or placing, the leaf gives the attempt back: no grasp
        failed, and a guard that halts the pick must not use up the piece's attempts."""
        super().terminate(new_status)
        if self.motion is not None and self._robot_t0 is not None:
            self.ctx.stats.pick_place_robot_s += self.ctx.cell.robot_time_s - self._robot_t0
        self._robot_t0 = None
        k, self._attempt = self._attempt, None
        if new_status == Status.INVALID and k is not None:
            self.ctx.pick_halted(k)
            self.ctx.emit("note", self.name, f"pick of {k} halted: that attempt does not count")


class PlanPush(SomaLeaf, register=False):
    """Plan a push along the PCA axis of the contact region nearest the gripper.

    Reads `scene` and `picked` (pieces already picked are left out of the scene); writes
    `push_plan` (PushPlan). SUCCESS with a plan; FAILURE when no push is found.
    Parameter `unpredicted` (default false): when the virtual world can predict none of the
    pushes (its settled pieces lie under every start), take the one the kinematic model ranks
    best (`plan_push`'s `unpredicted`), and say so; when no push line has a free start at all
    (pieces leaning on each other), give a tilted piece of a cluster room
    (`tilted_cluster_push`). Right after a `PlanPush` that found no
    push on the same scene and picks (`TaskContext.failed_push`), it takes that push from the
    failed decision's candidates (`unpredicted_push`) instead of planning again.
    """

    INPUT_PORTS = {bb.SCENE: bb.scene_port(), bb.PICKED: bb.picked_port()}
    OUTPUT_PORTS = {bb.PUSH_PLAN: PortInformation(PushPlan, True, "the planned push")}

    def __init__(self, name: str, ctx: TaskContext, unpredicted: bool = False,
                 **kwargs: Any) -> None:
        super().__init__(name=name, ctx=ctx, **kwargs)
        self.unpredicted = parameter(unpredicted, bool)

    def update(self) -> Status:
        """Call the push planner."""
        from soma_bt.planning.push import (  # planners load when run
            PushDecision,
            PushOptions,
            plan_push,
            tilted_cluster_push,
            unpredicted_push,
        )

        seen, picked = self.get_input(bb.SCENE), tuple(self.picked_input())
        scene = without_picked(seen, list(picked))
        failed = self.ctx.failed_push
        again = (self.unpredicted and failed is not None and failed[0] is seen
                 and failed[1] == picked)
        # a failed decision's candidates were ranked and rolled out already
        decision = failed[2] if again else PushDecision()
        with self.ctx.timed("planning"):
            if again:
                plan = unpredicted_push(scene, decision, PushOptions())
            else:
                plan = plan_push(scene, self.ctx.cfg, self.ctx.cell.tcp_position(),
                                 params=self.ctx.params, decision=decision,
                                 unpredicted=self.unpredicted)
            if plan is None and self.unpredicted:    # the last resort: a leaning pair
                plan = tilted_cluster_push(scene, self.ctx.cfg, decision=decision)
        self.ctx.failed_push = (seen, picked, decision) if plan is None else None
        if decision.pool_note is not None and not again:  # same decision, slower: say why
            self.ctx.emit("note", self.name, f"push rollouts ran in this process, one at a "
                                             f"time: {decision.pool_note}")
        if plan is None:
            return self.fail("no push found for the remaining clusters")
        self._set_output(bb.PUSH_PLAN, plan)
        self.feedback_message = f"push {plan.pushed} away from {'/'.join(plan.pair)}"
        if decision.kind == "unpredicted":
            self.feedback_message += (" (unpredicted: the virtual world's settled pieces lie "
                                      "under every push start)")
        elif decision.kind == "tilted":
            self.feedback_message += (" (room for a tilted piece: no push line of its cluster "
                                      "has a free start)")
        self.ctx.emit("push_plan", self.name, self.feedback_message, plan=plan, scene=scene)
        return Status.SUCCESS


class PushBeforePick(SomaLeaf, register=False):
    """What the leaves that push an isolated piece before its pick share (`PlanTiltedPush`,
    `PlanPushOffUnseen`, `PlanPushFromHidden`): their ports, the `max_pushes` parameter
    (default 2), pieces taken nearest the gripper first, the per-letter push counts, and the
    pieces they are done with, left to be picked as they lie (with a "note" event saying
    why). Not a node itself."""

    INPUT_PORTS = {bb.SCENE: bb.scene_port(), bb.PICKED: bb.picked_port()}
    OUTPUT_PORTS = {bb.PUSH_PLAN: PortInformation(PushPlan, True, "the planned push")}
    PARAMETER_MINIMUMS = {"max_pushes": Minimum(0)}

    def __init__(self, name: str, ctx: TaskContext, max_pushes: int = 2,
                 **kwargs: Any) -> None:
        super().__init__(name=name, ctx=ctx, **kwargs)
        self.max_pushes = max(0, parameter(max_pushes, int))

    def nearest_first(self, scene: Scene, letters: list[str]) -> list[str]:
        """The letters by their piece's distance to the gripper, in the table plane."""
        tcp = np.asarray(self.ctx.cell.tcp_position(), float)[:2]
        return sorted(letters,
                      key=lambda k: float(np.linalg.norm(scene.piece(k).centroid_m[:2] - tcp)))

    def counted(self, pushes: dict[str, int], letter: str) -> int:
        """Count one more push of `letter` in `pushes`; returns its number."""
        pushes[letter] = pushes.get(letter, 0) + 1
        return pushes[letter]

    def planned(self, plan: PushPlan, scene: Scene, message: str) -> Status:
        """Write the plan, say and log it; SUCCESS."""
        self._set_output(bb.PUSH_PLAN, plan)
        self.feedback_message = message
        self.ctx.emit("push_plan", self.name, message, plan=plan, scene=scene)
        return Status.SUCCESS

    def leave(self, left: set[str], letter: str, why: str) -> None:
        """Be done with a piece (add it to `left`): it is picked as it lies."""
        left.add(letter)
        self.ctx.emit("note", self.name, f"{why}: picking it as it lies")


class PlanTiltedPush(PushBeforePick, register=False):
    """Plan a push that slides a tilted isolated piece (on cube edges, leaning) away from the
    others before it is picked (`planning.push.plan_tilted_push`): its pose, and so the grasp
    planned on it, can be a cube off, and fingers closing off-centre shove it that far.

    Pieces are taken nearest the gripper first. A piece that already has the room
    (`tilted_room_needed_m`: the clearance plus a cube, to every other piece, by what the
    camera saw of it) is passed over; one that has had `max_pushes` such pushes this run (parameter,
    default 2; a push that failed counts), or has no such push, is left to be picked as it
    lies (`TaskContext.left_tilted`, with a "note" event saying why).

    Reads `scene`, `picked`; writes `push_plan`. SUCCESS with a plan; FAILURE, recording no
    error, when no tilted piece is left to push (the tree then picks).
    """

    def update(self) -> Status:
        """Plan the push of the nearest tilted piece that needs and has one."""
        from soma_bt.behaviours.conditions import remaining_tilted
        from soma_bt.planning.push import plan_tilted_push, tilted_room_m, tilted_room_needed_m

        scene = without_picked(self.get_input(bb.SCENE), self.picked_input())
        room = tilted_room_needed_m(self.ctx.cfg)
        left = self.ctx.left_tilted
        for letter in self.nearest_first(scene, remaining_tilted(scene, [], left)):
            with self.ctx.timed("planning"):
                near = tilted_room_m(scene, letter)
                if near >= room:             # room enough, for now: picked as it lies
                    continue
                if self.ctx.tilted_pushes.get(letter, 0) >= self.max_pushes:
                    self.leave(left, letter, f"{letter} is tilted, {near * 1e3:.0f} mm from the "
                                             f"nearest piece after {self.max_pushes} pushes")
                    continue
                plan = plan_tilted_push(scene, letter, self.ctx.cfg)
            if plan is None:
                self.leave(left, letter, f"{letter} is tilted, {near * 1e3:.0f} mm from the "
                                         "nearest piece, and no push gives it more room")
                continue
            n = self.counted(self.ctx.tilted_pushes, letter)
            what = (f"push tilted {letter} away from the others" if plan.pushed == letter else
                    f"push {plan.pushed} away from tilted {letter}")
            return self.planned(plan, scene, f"{what} ({letter} {near * 1e3:.0f} mm from the "
                                             f"nearest; push {n} of {self.max_pushes})")
        self.feedback_message = "no tilted piece left to push"
        return Status.FAILURE


class PlanPushOffUnseen(PushBeforePick, register=False):
    """Plan a push that slides an isolated piece resting on something the camera does not see
    (a piece it hides: `Scene.resting_on_unseen`) off it before it is picked
    (`planning.push.plan_push_off_unseen`): picked where it lies, it is not isolated from the
    hidden piece.

    Pieces are taken nearest the gripper first. One that has had `max_pushes` such pushes
    this run (parameter, default 2; a push that failed counts), or has no such push, is left
    to be picked as it lies (`TaskContext.left_on_unseen`, with a "note" event saying why).

    Reads `scene`, `picked`; writes `push_plan`. SUCCESS with a plan; FAILURE, recording no
    error, when no such piece is left to push (the tree then picks).
    """

    def update(self) -> Status:
        """Plan the push of the nearest piece resting on unseen that has one left."""
        from soma_bt.behaviours.conditions import remaining_on_unseen
        from soma_bt.planning.push import plan_push_off_unseen

        scene = without_picked(self.get_input(bb.SCENE), self.picked_input())
        left = self.ctx.left_on_unseen
        for letter in self.nearest_first(scene, remaining_on_unseen(scene, [], left)):
            if self.ctx.unseen_pushes.get(letter, 0) >= self.max_pushes:
                self.leave(left, letter, f"{letter} still rests on something unseen after "
                                         f"{self.max_pushes} pushes")
                continue
            with self.ctx.timed("planning"):
                plan = plan_push_off_unseen(scene, letter, self.ctx.cfg)
            if plan is None:
                self.leave(left, letter, f"{letter} rests on something unseen and no push "
                                         "slides it off")
                continue
            n = self.counted(self.ctx.unseen_pushes, letter)
            return self.planned(plan, scene, f"push {letter} off what it rests on, unseen "
                                             f"(push {n} of {self.max_pushes})")
        self.feedback_message = "no piece resting on unseen left to push"
        return Status.FAILURE


class PlanPushFromHidden(PushBeforePick, register=False):
    """Plan a push that slides an isolated piece away from spots where a piece the last look
    missed may lie hidden (`TaskContext.hidden_spots`: under an overhang, in a tall stack's
    shadow) before it is picked (`planning.push.plan_push_from_hidden`): picked beside them,
    it may not be isolated from the hidden piece.

    Pieces are taken nearest the gripper first, each pushed at most `max_pushes` times this
    run (parameter, default 2; a push that failed counts). One with no such push (boxed in by
    the workspace's edge and the pieces that hide the spots: P in pure_push seven-e) or with
    its pushes used up waits, while the scene has a cluster left to push, for the next push
    (`TaskContext.waiting_by_hidden`: `AnyIsolated` and `PickNearestIsolated` pass it over
    until then), since pushing the cluster may uncover the hidden piece. With no cluster left,
    or no push made since it last waited, it is left to be picked as it lies
    (`TaskContext.left_by_hidden`, with a "note" event saying why).

    Reads `scene`, `picked`; writes `push_plan`. SUCCESS with a plan; FAILURE, recording no
    error, when no such piece is left to push (the tree then picks).
    """

    def update(self) -> Status:
        """Plan the push of the nearest piece beside hidden spots that has one left."""
        from soma_bt.behaviours.conditions import remaining_by_hidden
        from soma_bt.planning.push import plan_push_from_hidden

        full = self.get_input(bb.SCENE)
        picked = self.picked_input()
        spots = self.ctx.hidden_spots(full, picked)
        scene = without_picked(full, picked)
        left = self.ctx.left_by_hidden
        near = remaining_by_hidden(full, picked, self.ctx, spots)
        for letter in self.nearest_first(scene, near):
            if self.ctx.hidden_pushes.get(letter, 0) < self.max_pushes:
                with self.ctx.timed("planning"):
                    plan = plan_push_from_hidden(scene, letter, spots, self.ctx.cfg)
                if plan is not None:
                    n = self.counted(self.ctx.hidden_pushes, letter)
                    return self.planned(plan, scene, f"push {letter} away from where a missing "
                                        f"piece may lie hidden (push {n} of {self.max_pushes})")
                why = f"{letter} lies beside spots a missing piece may hide in and no push " \
                      "slides it away"
            else:
                why = f"{letter} still lies beside spots a missing piece may hide in after " \
                      f"{self.max_pushes} pushes"
            if scene.clusters and self.ctx.waiting_by_hidden.get(letter, -1) < \
                    self.ctx.stats.pushes:
                self.ctx.waiting_by_hidden[letter] = self.ctx.stats.pushes
                self.ctx.emit("note", self.name, f"{why}: its pick waits for the next push")
            else:
                self.leave(left, letter, why)
        self.feedback_message = "no piece beside hidden spots left to push"
        return Status.FAILURE


class ExecutePush(MotionLeaf, register=False):
    """Push as planned, with the closed gripper.

    Reads `push_plan`. RUNNING while pushing; SUCCESS when done; FAILURE when refused or
    failed. Counts one push once it starts (not one the cell refused).
    """

    INPUT_PORTS = {bb.PUSH_PLAN: PortInformation(PushPlan, True, "the push to run")}
    OUTPUT_PORTS: dict[str, PortInformation] = {}

    def start(self) -> Motion:
        """Start the push."""
        plan: PushPlan = self.get_input(bb.PUSH_PLAN)
        return self.ctx.cell.push(plan.start_m, plan.end_m, plan.speed_mps, plan.tip_height_m)

    def begun(self, motion: Motion) -> None:
        """Count the push (a push the cell refused is none)."""
        plan: PushPlan = self.get_input(bb.PUSH_PLAN)
        self.ctx.stats.pushes += 1
        self.ctx.emit("action", self.name, f"pushing {plan.pushed}", phase="start", plan=plan)


class MoveHome(MotionLeaf, register=False):
    """Move the robot to its home pose.

    Reads and writes nothing. RUNNING while moving; SUCCESS there; FAILURE if refused/failed.
    """

    INPUT_PORTS: dict[str, PortInformation] = {}
    OUTPUT_PORTS: dict[str, PortInformation] = {}

    def start(self) -> Motion:
        """Start the move home."""
        self.ctx.emit("action", self.name, "moving home", phase="start")
        return self.ctx.cell.move_home()


def without_picked(scene: Scene, picked: list[str]) -> Scene:
    """The scene without the pieces already picked (they have left the table): their
    contacts go, and the others are grouped again (`Scene.without`)."""
    if not picked:
        return scene
    return scene.without(picked)


ACTIONS: dict[str, type[py_trees.behaviour.Behaviour]] = {
    cls.__name__: cls for cls in (Capture, Perceive, PlanScatter, ExecuteScatter,
                                  PickNearestIsolated, PlanPush, PlanTiltedPush,
                                  PlanPushOffUnseen, PlanPushFromHidden, ExecutePush, MoveHome)
}
