"""BehaviorTree.CPP v4 control nodes that py_trees' XML parser does not know, as py_trees
composites and decorators with (empty) ports, so the parser finds them in the node registry.

| tag | BT.CPP meaning |
|---|---|
| ReactiveSequence / ReactiveFallback | sequence / fallback that re-ticks from the first child |
| SequenceWithMemory | sequence that resumes at the running or failed child |
| KeepRunningUntilFailure | child SUCCESS -> RUNNING (child restarts), FAILURE -> FAILURE |
| RetryUntilSuccessful num_attempts | child FAILURE -> retry, up to N attempts (-1: forever) |
| Repeat num_cycles | child SUCCESS -> run again, N times in all (-1: forever) |
| ForceSuccess / ForceFailure | finished child -> SUCCESS / FAILURE |
| AlwaysSuccess / AlwaysFailure | leaves returning SUCCESS / FAILURE |

RetryUntilSuccessful and Repeat run one attempt or cycle per tick, returning RUNNING between
them, where BT.CPP loops a child that finishes at once within the same tick: the statuses
are BT.CPP's, the tick count is not. Both count again from zero when they start anew (after
they finished, or were halted).
"""

from __future__ import annotations

import typing
from typing import Any

import py_trees
from py_trees.common import Status
from py_trees.ports import PortInformation, PortsMixin

from soma_bt.behaviours.parameters import Minimum

NO_PORTS: dict[str, PortInformation] = {}


class ReactiveSequence(PortsMixin, py_trees.composites.Sequence):
    """BT.CPP ReactiveSequence: a py_trees Sequence without memory."""

    INPUT_PORTS = NO_PORTS
    OUTPUT_PORTS = NO_PORTS

    def __init__(self, name: str, children: list[py_trees.behaviour.Behaviour] | None = None,
                 **kwargs: Any) -> None:
        super().__init__(name=name, memory=False, children=children, **kwargs)


class SequenceWithMemory(PortsMixin, py_trees.composites.Sequence):
    """BT.CPP SequenceWithMemory: a sequence that never ticks again a child that succeeded.

    Like `<Sequence>` it resumes at the RUNNING child; unlike it, after a child's FAILURE (or a
    halt) the next tick resumes at that child, not at the first (BT.CPP keeps its index then
    too). It starts again from the first child only once every child has succeeded. Returns
    the status of the child it stopped at, SUCCESS when all succeeded.
    """

    INPUT_PORTS = NO_PORTS
    OUTPUT_PORTS = NO_PORTS

    def __init__(self, name: str, children: list[py_trees.behaviour.Behaviour] | None = None,
                 **kwargs: Any) -> None:
        super().__init__(name=name, memory=True, children=children, **kwargs)
        self.resume_at: py_trees.behaviour.Behaviour | None = None

    def tick(self) -> typing.Iterator[py_trees.behaviour.Behaviour]:
        """Tick the children from the one the last tick stopped at."""
        if self.status != Status.RUNNING:
            start = self.resume_at if self.resume_at in self.children else None
            self.current_child = start or (self.children[0] if self.children else None)
            for child in self.children:
                if child.status != Status.INVALID:
                    child.stop(Status.INVALID)
            self.initialise()
        if self.current_child is None:
            self.resume_at = None
            self.stop(Status.SUCCESS)
            yield self
            return
        index = self.children.index(self.current_child)
        for child in self.children[index:]:
            self.current_child = child
            yield from child.tick()
            if child.status == Status.RUNNING:
                self.status = Status.RUNNING
                yield self
                return
            if child.status != Status.SUCCESS:
                self.resume_at = child
                self.stop(child.status)
                yield self
                return
        self.resume_at = None
        self.stop(Status.SUCCESS)
        yield self

    def stop(self, new_status: Status = Status.INVALID) -> None:
        """As a Sequence's stop; a halt (INVALID) keeps the child to resume at."""
        if new_status == Status.INVALID and self.status == Status.RUNNING:
            self.resume_at = self.current_child
        super().stop(new_status)


class ReactiveFallback(PortsMixin, py_trees.composites.Selector):
    """BT.CPP ReactiveFallback: a py_trees Selector without memory."""

    INPUT_PORTS = NO_PORTS
    OUTPUT_PORTS = NO_PORTS

    def __init__(self, name: str, children: list[py_trees.behaviour.Behaviour] | None = None,
                 **kwargs: Any) -> None:
        super().__init__(name=name, memory=False, children=children, **kwargs)


class KeepRunningUntilFailure(PortsMixin, py_trees.decorators.Decorator):
    """Child SUCCESS -> RUNNING (the child starts again next tick); FAILURE -> FAILURE."""

    INPUT_PORTS = NO_PORTS
    OUTPUT_PORTS = NO_PORTS

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour, **kwargs: Any) -> None:
        super().__init__(name=name, child=child, **kwargs)

    def update(self) -> Status:
        """RUNNING unless the child failed."""
        if self.decorated.status == Status.FAILURE:
            return Status.FAILURE
        return Status.RUNNING


class RetryUntilSuccessful(PortsMixin, py_trees.decorators.Decorator):
    """Child FAILURE -> RUNNING and the child runs again, until `num_attempts` attempts have
    failed (then FAILURE; -1 retries forever); child SUCCESS -> SUCCESS."""

    INPUT_PORTS = NO_PORTS
    OUTPUT_PORTS = NO_PORTS
    PARAMETER_MINIMUMS = {"num_attempts": Minimum(1, or_no_limit=True)}

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour, num_attempts: int = 3,
                 **kwargs: Any) -> None:
        super().__init__(name=name, child=child, **kwargs)
        self.num_attempts = int(num_attempts)
        self.failures = 0

    def initialise(self) -> None:
        """Reset the failure count."""
        self.failures = 0

    def update(self) -> Status:
        """See the class docstring."""
        status = self.decorated.status
        if status == Status.FAILURE:
            self.failures += 1
            if 0 <= self.num_attempts <= self.failures:
                self.feedback_message = f"failed {self.failures} of {self.num_attempts} attempts"
                return Status.FAILURE
            self.feedback_message = f"attempt {self.failures + 1}"
            return Status.RUNNING
        return status


class Repeat(PortsMixin, py_trees.decorators.Decorator):
    """BT.CPP Repeat: child SUCCESS -> run it again, until it has succeeded `num_cycles` times
    (then SUCCESS; -1 repeats forever); child FAILURE -> FAILURE."""

    INPUT_PORTS = NO_PORTS
    OUTPUT_PORTS = NO_PORTS
    PARAMETER_MINIMUMS = {"num_cycles": Minimum(1, or_no_limit=True)}

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour, num_cycles: int = 1,
                 **kwargs: Any) -> None:
        super().__init__(name=name, child=child, **kwargs)
        self.num_cycles = int(num_cycles)
        self.successes = 0

    def initialise(self) -> None:
        """Reset the success count."""
        self.successes = 0

    def update(self) -> Status:
        """See the class docstring."""
        status = self.decorated.status
        if status == Status.SUCCESS:
            self.successes += 1
            self.feedback_message = f"cycle {self.successes} of {self.num_cycles}"
            if 0 <= self.num_cycles <= self.successes:
                return Status.SUCCESS
            return Status.RUNNING
        return status


class ForceSuccess(PortsMixin, py_trees.decorators.Decorator):
    """RUNNING while the child runs, SUCCESS once it has finished either way."""

    INPUT_PORTS = NO_PORTS
    OUTPUT_PORTS = NO_PORTS

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour, **kwargs: Any) -> None:
        super().__init__(name=name, child=child, **kwargs)

    def update(self) -> Status:
        """SUCCESS unless the child is running."""
        return Status.RUNNING if self.decorated.status == Status.RUNNING else Status.SUCCESS


class ForceFailure(PortsMixin, py_trees.decorators.Decorator):
    """RUNNING while the child runs, FAILURE once it has finished either way."""

    INPUT_PORTS = NO_PORTS
    OUTPUT_PORTS = NO_PORTS

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour, **kwargs: Any) -> None:
        super().__init__(name=name, child=child, **kwargs)

    def update(self) -> Status:
        """FAILURE unless the child is running."""
        return Status.RUNNING if self.decorated.status == Status.RUNNING else Status.FAILURE


class AlwaysSuccess(PortsMixin, py_trees.behaviour.Behaviour):
    """A leaf that returns SUCCESS."""

    INPUT_PORTS = NO_PORTS
    OUTPUT_PORTS = NO_PORTS

    def update(self) -> Status:
        """SUCCESS."""
        return Status.SUCCESS


class AlwaysFailure(PortsMixin, py_trees.behaviour.Behaviour):
    """A leaf that returns FAILURE."""

    INPUT_PORTS = NO_PORTS
    OUTPUT_PORTS = NO_PORTS

    def update(self) -> Status:
        """FAILURE."""
        return Status.FAILURE


CONTROL_NODES: dict[str, type] = {
    cls.__name__: cls for cls in (
        ReactiveSequence, SequenceWithMemory, ReactiveFallback, KeepRunningUntilFailure,
        RetryUntilSuccessful, Repeat, ForceSuccess, ForceFailure, AlwaysSuccess, AlwaysFailure)
}
