"""Condition leaves over the perceived scene and the pieces picked so far. They never tick
longer than one tick and never write to the blackboard.

Pieces already picked are left out: the scene they were perceived in may be older than the
pick, and a picked piece is no longer on the table. A piece seen on the table again after its
pick (the grasp slipped) is not picked any more.
"""

from __future__ import annotations

from typing import Any

import py_trees
from py_trees.common import Status

from soma_bt.behaviours import blackboard as bb
from soma_bt.behaviours.actions import SomaLeaf, parameter
from soma_bt.behaviours.context import TaskContext


def remaining_clusters(scene: Any, picked: list[str]) -> list[list[str]]:
    """Clusters of the scene with at least two pieces not yet picked."""
    done = set(picked)
    out = []
    for cluster in scene.clusters:
        left = [k for k in cluster if k not in done]
        if len(left) >= 2:
            out.append(left)
    return out


def remaining_isolated(scene: Any, picked: list[str]) -> list[str]:
    """Isolated pieces of the scene not yet picked."""
    return [k for k in scene.isolated if k not in set(picked)]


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

    def _whereabouts(self, letter: str, scene: Any) -> str:
        if scene.piece(letter) is not None:
            return f"{letter} is still on the table"
        if letter in self.ctx.seen:
            looks = self.ctx.unseen_looks.get(letter, 0)
            return (f"{letter} lost: missing from view for the last {looks} look(s) (off the "
                    "table or out of the workspace)")
        return f"{letter} was never seen"


class NoneMissing(SomaLeaf, register=False):
    """No piece the task still needs has gone missing from view. A piece seen before, not
    picked, and missed by the last `looks` looks in a row (parameter, default 2) is lost: off
    the table or out of the camera's view.

    Reads `picked` (and the context's record of the looks). SUCCESS when none is missing;
    FAILURE, recorded as the run's error naming the pieces, when one is.
    """

    INPUT_PORTS = {bb.PICKED: bb.picked_port()}
    OUTPUT_PORTS: dict = {}

    def __init__(self, name: str, ctx: TaskContext, looks: int = 2, **kwargs: Any) -> None:
        super().__init__(name=name, ctx=ctx, **kwargs)
        self.looks = max(1, parameter(looks, int))

    def update(self) -> Status:
        """Look for required pieces missing from the recent looks."""
        missing = self.ctx.missing(self.picked_input(), self.looks)
        if not missing:
            self.feedback_message = "none missing"
            return Status.SUCCESS
        return self.fail(f"lost: {', '.join(missing)} missing from view for the last "
                         f"{self.looks} look(s) (off the table or out of the workspace)")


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
    """Some piece not yet picked is isolated (graspable).

    Reads `scene`, `picked`. SUCCESS when there is one, else FAILURE.
    """

    INPUT_PORTS = {bb.SCENE: bb.scene_port(), bb.PICKED: bb.picked_port()}
    OUTPUT_PORTS: dict = {}

    def update(self) -> Status:
        """Look for an isolated unpicked piece."""
        left = remaining_isolated(self.get_input(bb.SCENE), self.picked_input())
        self.feedback_message = f"isolated: {''.join(left)}" if left else "none isolated"
        return Status.SUCCESS if left else Status.FAILURE


CONDITIONS: dict[str, type[py_trees.behaviour.Behaviour]] = {
    cls.__name__: cls for cls in (AllPicked, AnyCluster, AllIsolated, AnyIsolated, NoneMissing)
}
