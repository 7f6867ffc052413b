"""Condition leaves over the perceived scene and the pieces picked so far. They never tick
longer than one tick and never write to the blackboard.

Pieces already picked are left out: the scene they were perceived in may be older than the
pick, and a picked piece is no longer on the table. A piece seen on the table again after its
pick (the grasp slipped) is not picked any more. The exception is `TableClear`, the final
check: it counts every piece the scene holds, so a scene older than the last pick never passes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import py_trees
from py_trees.common import Status

from soma_bt.behaviours import blackboard as bb
from soma_bt.behaviours.actions import SomaLeaf, without_picked
from soma_bt.behaviours.context import TaskContext
from soma_bt.behaviours.parameters import Minimum, parameter

if TYPE_CHECKING:
    from soma_bt.vision.scene import Scene


def remaining_clusters(scene: Scene, picked: list[str]) -> list[list[str]]:
    """The clusters of the pieces of the scene not yet picked (`without_picked`)."""
    return without_picked(scene, picked).clusters


def remaining_isolated(scene: Scene, picked: list[str]) -> list[str]:
    """The isolated pieces of the scene not yet picked (`without_picked`)."""
    return without_picked(scene, picked).isolated


class AllPicked(SomaLeaf, register=False):
    """Every piece the task must pick has been picked (the context's `expected` letters, else
    every piece perceived so far, the scene's included).

    Reads `scene`, `picked`. SUCCESS when none is left, else FAILURE. With `report` (parameter,
    default false; the final check of a tree) a FAILURE with a piece left that is not in view
    is recorded as the run's error, naming each piece left and whether it is on the table,
    missing from view (lost) or never seen. (Pieces left on the table are explained by the
    error of the leaf that failed.)
    """

    INPUT_PORTS = {bb.SCENE: bb.scene_port(), bb.PICKED: bb.picked_port()}
    OUTPUT_PORTS: dict = {}

    def __init__(self, name: str, ctx: TaskContext, report: bool = False,
                 **kwargs: Any) -> None:
        super().__init__(name=name, ctx=ctx, **kwargs)
        self.report = parameter(report, bool)

    def update(self) -> Status:
        """Compare the required pieces with the picked ones."""
        scene = self.get_input(bb.SCENE)
        picked = set(self.picked_input())
        required = self.ctx.required_letters()
        if self.ctx.expected is None:
            required |= {p.letter for p in scene.pieces}
        left = sorted(required - picked)
        self.feedback_message = f"left: {''.join(left)}" if left else "all picked"
        if not left:
            return Status.SUCCESS
        if self.report and any(scene.piece(k) is None for k in left):
            return self.fail("not every piece was picked: " + "; ".join(
                self._whereabouts(k, scene) for k in left))
        return Status.FAILURE

    def _whereabouts(self, letter: str, scene: Scene) -> str:
        if scene.piece(letter) is not None:
            return f"{letter} is still on the table"
        if letter in self.ctx.seen:
            looks = self.ctx.unseen_looks.get(letter, 0)
            return (f"{letter} lost: missing from view for the last {looks} look(s) (off the "
                    "table or out of the camera's view)")
        return f"{letter} was never seen"


class NoneMissing(SomaLeaf, register=False):
    """No piece the task still needs has been lost. A piece seen before, not picked, and
    missed by the last `looks` looks in a row (parameter, default 2) is lost: off the table
    or out of the camera's view — unless a piece seen now stands above where it was last seen
    (it may lie under that piece: `TaskContext.covered`).

    Parameter `in_workspace` (default false): a piece the last look saw with its centre
    outside the workspace rectangle is lost too (`TaskContext.outside_workspace`), for a tree
    that picks nothing (`scatter_once`): the run summary counts such a piece lost unless it
    is picked later. A picking tree leaves it false and picks the piece where it lies.

    Reads `picked` (and the context's record of the looks). SUCCESS when none is lost;
    FAILURE, recorded as the run's error naming the pieces, when one is.
    """

    INPUT_PORTS = {bb.PICKED: bb.picked_port()}
    OUTPUT_PORTS: dict = {}
    PARAMETER_MINIMUMS = {"looks": Minimum(1)}

    def __init__(self, name: str, ctx: TaskContext, looks: int = 2, in_workspace: bool = False,
                 **kwargs: Any) -> None:
        super().__init__(name=name, ctx=ctx, **kwargs)
        self.looks = max(1, parameter(looks, int))
        self.in_workspace = parameter(in_workspace, bool)

    def update(self) -> Status:
        """Look for required pieces missing from the recent looks."""
        picked = self.picked_input()
        missing = self.ctx.missing(picked, self.looks)
        outside = self.ctx.outside_workspace(picked) if self.in_workspace else {}
        if not missing and not outside:
            self.feedback_message = "none missing"
            return Status.SUCCESS
        why = []
        if missing:
            why.append(f"{', '.join(missing)} missing from view for the last {self.looks} "
                       "look(s) (off the table or out of the camera's view)")
        if outside:
            ws = self.ctx.cfg.workspace
            at = ", ".join(f"{k} at ({c[0]:.4f}, {c[1]:.4f})" for k, c in outside.items())
            why.append(f"{at} m, outside the workspace (x {ws.min_m[0]:g}..{ws.max_m[0]:g}, "
                       f"y {ws.min_m[1]:g}..{ws.max_m[1]:g} m)")
        return self.fail("lost: " + "; ".join(why))


class NoneGivenUp(SomaLeaf, register=False):
    """No piece has been given up: the picking leaf gives a piece up once all its pick
    attempts have failed (`PickNearestIsolated`'s `max_attempts`), and then the task cannot
    succeed.

    Reads the context's record of the given-up pieces (no ports). SUCCESS when none is; FAILURE
    when one is, without a new error (the picking leaf recorded it when it gave up, naming the
    piece and its attempts).
    """

    INPUT_PORTS: dict = {}
    OUTPUT_PORTS: dict = {}

    def update(self) -> Status:
        """Look for given-up pieces."""
        given_up = sorted(self.ctx.given_up)
        self.feedback_message = (f"given up: {''.join(given_up)}" if given_up
                                 else "none given up")
        return Status.FAILURE if given_up else Status.SUCCESS


class TableClear(SomaLeaf, register=False):
    """The camera sees no piece left on the table: the scene holds no piece at all - picked or
    not, expected or not (the final check once every piece is believed picked: a grasp that
    slipped unnoticed leaves its piece in view).

    Reads `scene` and `picked`; writes nothing. SUCCESS when the scene holds no piece, else
    FAILURE. With `report` (parameter, default false) a FAILURE is recorded as the run's error:
    `the table is not clear: the last look saw ...` naming the pieces seen that are not picked;
    or, when every piece seen is one recorded as picked (so the scene was perceived before those
    picks: no look at the table since), `cannot tell whether the table is clear: no look at the
    table since the pick of ...`. (A look sees no picked piece: Perceive un-picks every placed
    piece it sees.)
    """

    INPUT_PORTS = {bb.SCENE: bb.scene_port("the last look at the table"),
                   bb.PICKED: bb.picked_port()}
    OUTPUT_PORTS: dict = {}

    def __init__(self, name: str, ctx: TaskContext, report: bool = False,
                 **kwargs: Any) -> None:
        super().__init__(name=name, ctx=ctx, **kwargs)
        self.report = parameter(report, bool)

    def update(self) -> Status:
        """Count the pieces of the scene."""
        seen = [p.letter for p in self.get_input(bb.SCENE).pieces]
        if not seen:
            self.feedback_message = "table clear"
            return Status.SUCCESS
        picked = set(self.picked_input())
        on_table = [k for k in seen if k not in picked]
        if on_table:
            message = f"the table is not clear: the last look saw {', '.join(on_table)}"
        else:
            message = ("cannot tell whether the table is clear: no look at the table since "
                       f"the pick of {', '.join(seen)}")
        if self.report:
            return self.fail(message)
        self.feedback_message = message
        return Status.FAILURE


class AnyCluster(SomaLeaf, register=False):
    """Some pieces not yet picked are closer to each other than the clearance.

    Reads `scene`, `picked`. SUCCESS when a cluster remains, else FAILURE.
    """

    INPUT_PORTS = {bb.SCENE: bb.scene_port(), bb.PICKED: bb.picked_port()}
    OUTPUT_PORTS: dict = {}

    def update(self) -> Status:
        """Look for a cluster of unpicked pieces."""
        clusters = remaining_clusters(self.get_input(bb.SCENE), self.picked_input())
        self.feedback_message = " ".join("".join(c) for c in clusters) or "no cluster"
        return Status.SUCCESS if clusters else Status.FAILURE


class AllIsolated(SomaLeaf, register=False):
    """No cluster is left among the pieces not yet picked (the opposite of AnyCluster).

    Reads `scene`, `picked`. SUCCESS when every remaining piece is isolated, else FAILURE.
    """

    INPUT_PORTS = {bb.SCENE: bb.scene_port(), bb.PICKED: bb.picked_port()}
    OUTPUT_PORTS: dict = {}

    def update(self) -> Status:
        """Look for a cluster of unpicked pieces."""
        clusters = remaining_clusters(self.get_input(bb.SCENE), self.picked_input())
        self.feedback_message = ("clusters " + " ".join("".join(c) for c in clusters)
                                 if clusters else "all isolated")
        return Status.FAILURE if clusters else Status.SUCCESS


class AnyIsolated(SomaLeaf, register=False):
    """Some piece not yet picked is isolated (graspable), and its pick does not wait for a push
    (`TaskContext.pick_waits`: a piece beside where a missing one may hide, that no push could
    slide away) unless parameter `waiting` (default false) counts such pieces too.

    Reads `scene`, `picked`. SUCCESS when there is one, else FAILURE.
    """

    INPUT_PORTS = {bb.SCENE: bb.scene_port(), bb.PICKED: bb.picked_port()}
    OUTPUT_PORTS: dict = {}

    def __init__(self, name: str, ctx: TaskContext, waiting: bool = False,
                 **kwargs: Any) -> None:
        super().__init__(name=name, ctx=ctx, **kwargs)
        self.waiting = parameter(waiting, bool)

    def update(self) -> Status:
        """Look for an isolated unpicked piece."""
        left = [k for k in remaining_isolated(self.get_input(bb.SCENE), self.picked_input())
                if self.waiting or not self.ctx.pick_waits(k)]
        self.feedback_message = f"isolated: {''.join(left)}" if left else "none isolated"
        return Status.SUCCESS if left else Status.FAILURE


class AnyUncovered(SomaLeaf, register=False):
    """Some piece the task needs, not yet picked, was out of the scene's view, and a piece has
    been placed in the bin since that look (`TaskContext.placed_since_look`): the placed piece
    may have lain on it, and the next look may see it. (seven-e at reality gap 0.2: A lay
    hidden under T for seven looks; once T was picked nothing looked again, and A was reported
    lost on the table.)

    Reads `scene`, `picked`. SUCCESS when there is such a piece, else FAILURE (after the next
    look, a piece still out of view is `NoneMissing`'s to judge).
    """

    INPUT_PORTS = {bb.SCENE: bb.scene_port(), bb.PICKED: bb.picked_port()}
    OUTPUT_PORTS: dict = {}

    def update(self) -> Status:
        """Look for needed pieces out of view since a pick."""
        scene = self.get_input(bb.SCENE)
        picked = set(self.picked_input())
        hidden = sorted(k for k in self.ctx.required_letters() - picked
                        if scene.piece(k) is None)
        placed = self.ctx.placed_since_look
        if hidden and placed:
            self.feedback_message = (f"{''.join(hidden)} out of view, "
                                     f"{''.join(placed)} picked since")
            return Status.SUCCESS
        self.feedback_message = "nothing out of view since a pick"
        return Status.FAILURE


class PickedSinceLook(SomaLeaf, register=False):
    """A piece has been placed in the bin since the last look (`TaskContext.placed_since_look`):
    the grasp reached into the table, so the scene may no longer be what is there, and a
    planner that found nothing in it may find something in a new look. (hybrid seven-e in one
    reality at gap 0.2: the push planner found no push for V and Z in a look taken before A
    and T were picked, and nothing looked again.)

    Reads the context's record of the pieces placed since the look (no ports). SUCCESS when
    one has been, else FAILURE.
    """

    INPUT_PORTS: dict = {}
    OUTPUT_PORTS: dict = {}

    def update(self) -> Status:
        """Look for picks since the look."""
        placed = self.ctx.placed_since_look
        if placed:
            self.feedback_message = f"{''.join(placed)} picked since the last look"
            return Status.SUCCESS
        self.feedback_message = "nothing picked since the last look"
        return Status.FAILURE


def remaining_tilted(scene: Scene, picked: list[str], left: set[str]) -> list[str]:
    """Isolated pieces of the scene not yet picked that stand tilted (`Scene.tilted`: on an
    edge, leaning), but for those in `left` (the tilted-piece leaf is done with them)."""
    tilted = set(scene.tilted)
    return [k for k in remaining_isolated(scene, picked) if k in tilted and k not in left]


class AnyTilted(SomaLeaf, register=False):
    """Some isolated piece not yet picked stands tilted (on cube edges, leaning: its pose
    explains too little of what the camera sees of it) and the tilted-piece leaf is not done
    with it (`TaskContext.left_tilted`).

    Reads `scene`, `picked`. SUCCESS when there is one, else FAILURE.
    """

    INPUT_PORTS = {bb.SCENE: bb.scene_port(), bb.PICKED: bb.picked_port()}
    OUTPUT_PORTS: dict = {}

    def update(self) -> Status:
        """Look for a tilted isolated unpicked piece."""
        left = remaining_tilted(self.get_input(bb.SCENE), self.picked_input(),
                                self.ctx.left_tilted)
        self.feedback_message = f"tilted: {''.join(left)}" if left else "none tilted"
        return Status.SUCCESS if left else Status.FAILURE


def remaining_on_unseen(scene: Scene, picked: list[str], left: set[str]) -> list[str]:
    """Isolated pieces of the scene not yet picked that rest on something the camera does not
    see (`Scene.resting_on_unseen`: a piece lies hidden beneath them, so they are not isolated
    from it), but for those in `left` (the leaf pushing them off is done with them)."""
    resting = set(scene.resting_on_unseen())
    if not resting:
        return []
    return [k for k in remaining_isolated(scene, picked) if k in resting and k not in left]


class AnyOnUnseen(SomaLeaf, register=False):
    """Some isolated piece not yet picked rests on something the camera does not see (a piece
    it hides), and the leaf pushing such pieces off is not done with it
    (`TaskContext.left_on_unseen`).

    Reads `scene`, `picked`. SUCCESS when there is one, else FAILURE.
    """

    INPUT_PORTS = {bb.SCENE: bb.scene_port(), bb.PICKED: bb.picked_port()}
    OUTPUT_PORTS: dict = {}

    def update(self) -> Status:
        """Look for an isolated unpicked piece resting on an unseen one."""
        left = remaining_on_unseen(self.get_input(bb.SCENE), self.picked_input(),
                                   self.ctx.left_on_unseen)
        self.feedback_message = (f"resting on unseen: {''.join(left)}" if left
                                 else "none resting on unseen")
        return Status.SUCCESS if left else Status.FAILURE


def remaining_by_hidden(scene: Scene, picked: list[str], ctx: TaskContext,
                        spots_m: np.ndarray | None = None) -> list[str]:
    """Isolated pieces of the scene not yet picked that lie closer than
    `planning.push.hidden_room_needed_m` (by what the camera saw of them) to a spot where a
    missing piece may lie hidden (`TaskContext.hidden_spots`, unless the caller has them:
    `spots_m`): they may not be isolated from it. Those the leaf pushing them away is done
    with (`TaskContext.left_by_hidden`) are left out."""
    spots = ctx.hidden_spots(scene, picked) if spots_m is None else spots_m
    if not len(spots):
        return []
    from soma_bt.planning.push import hidden_room_m, hidden_room_needed_m

    need = hidden_room_needed_m(ctx.cfg)
    rest = without_picked(scene, picked)
    return [k for k in rest.isolated
            if k not in ctx.left_by_hidden and hidden_room_m(rest, k, spots) < need]


class AnyByHidden(SomaLeaf, register=False):
    """Some isolated piece not yet picked lies beside a spot where a piece the last look missed
    may lie hidden (`remaining_by_hidden`), and the leaf pushing such pieces away is not done
    with it (`TaskContext.left_by_hidden`).

    Reads `scene`, `picked`. SUCCESS when there is one, else FAILURE.
    """

    INPUT_PORTS = {bb.SCENE: bb.scene_port(), bb.PICKED: bb.picked_port()}
    OUTPUT_PORTS: dict = {}

    def update(self) -> Status:
        """Look for an isolated unpicked piece beside hidden spots."""
        near = remaining_by_hidden(self.get_input(bb.SCENE), self.picked_input(), self.ctx)
        self.feedback_message = (f"beside hidden spots: {''.join(near)}" if near
                                 else "none beside hidden spots")
        return Status.SUCCESS if near else Status.FAILURE


CONDITIONS: dict[str, type[py_trees.behaviour.Behaviour]] = {
    cls.__name__: cls for cls in (AllPicked, AnyByHidden, AnyCluster, AllIsolated, AnyIsolated,
                                  AnyOnUnseen, AnyTilted, AnyUncovered, NoneMissing,
                                  NoneGivenUp, PickedSinceLook, TableClear)
}
