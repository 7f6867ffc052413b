"""Node parameters: the values a tree file gives a node as XML attributes (`retries="2"`),
converted to their type, and the least value a node accepts.

A node class declares its bounds in `PARAMETER_MINIMUMS` (parameter name -> `Minimum`); the
tree validator refuses a file whose value is out of bounds (file:line: reason), and the
constructors clamp what Python callers pass.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from py_trees.ports import convert_str_to_type


def parameter(value: Any, tp: type) -> Any:
    """A constructor parameter as `tp`: from a tree file it arrives as a string (converted the
    way the tree validator checks it), from Python as a value."""
    if isinstance(value, str):
        ok, converted = convert_str_to_type(value, tp)
        if ok:
            return converted
    return tp(value)


@dataclass(frozen=True)
class Minimum:
    """The least value an integer parameter takes; `or_no_limit`: -1 too, meaning no limit."""

    least: int
    or_no_limit: bool = False

    def accepts(self, value: int) -> bool:
        """Whether `value` is within bounds."""
        return value >= self.least or (self.or_no_limit and value == -1)

    def __str__(self) -> str:
        return (f"-1 (no limit) or at least {self.least}" if self.or_no_limit
                else f"at least {self.least}")


def minimums(cls: type) -> dict[str, Minimum]:
    """The parameter bounds a node class declares (none: {})."""
    return dict(getattr(cls, "PARAMETER_MINIMUMS", {}))
