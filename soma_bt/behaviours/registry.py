"""The node registry: XML tag -> node constructor, for py_trees' XML parser, and the static
description of every node (kind, ports, parameters) the tree validator checks files against.

The soma_bt leaves need the task context; `node_registry(ctx)` binds it with
`functools.partial`. The BT.CPP control nodes (`soma_bt.behaviours.control`) need nothing.
User nodes come in through `extra`: a `SomaLeaf` subclass gets the context bound too.
"""

from __future__ import annotations

import functools
import inspect
import typing
from dataclasses import dataclass, field
from typing import Any

import py_trees
from py_trees.ports import PortInformation, PortsMixin, get_ports_registry

from soma_bt.behaviours.actions import ACTIONS, SomaLeaf
from soma_bt.behaviours.conditions import CONDITIONS
from soma_bt.behaviours.context import TaskContext
from soma_bt.behaviours.control import CONTROL_NODES
from soma_bt.behaviours.parameters import minimums

SOMA_NODES: dict[str, type] = {**ACTIONS, **CONDITIONS}
"""The soma_bt leaves, by tag."""

_NOT_PARAMETERS = {"self", "name", "child", "children", "ctx", "behaviour_class_name"}


@dataclass(frozen=True)
class NodeSpec:
    """What a tag is: `kind` leaf / decorator / composite, its ports and its constructor
    parameters (name -> (type, required))."""

    tag: str
    cls: type
    kind: str
    inputs: dict[str, PortInformation] = field(default_factory=dict)
    outputs: dict[str, PortInformation] = field(default_factory=dict)
    parameters: dict[str, tuple[Any, bool]] = field(default_factory=dict)

    @property
    def ports(self) -> dict[str, PortInformation]:
        """Inputs and outputs together."""
        return {**self.inputs, **self.outputs}


def _node_class(entry: Any) -> type:
    """The class behind a registry entry (a class or a partial of one)."""
    if isinstance(entry, functools.partial):
        return _node_class(entry.func)
    if inspect.isclass(entry):
        return entry
    raise TypeError(f"registry entry {entry!r} is neither a class nor a partial of one")


def constructor_parameters(cls: type) -> dict[str, tuple[Any, bool]]:
    """Keyword parameters of a node constructor an XML attribute may set: name -> (type,
    required). Walks the MRO like py_trees' own type-hint collection."""
    out: dict[str, tuple[Any, bool]] = {}
    for klass in cls.__mro__:
        if klass is object or "__init__" not in vars(klass):
            continue
        try:
            sig = inspect.signature(klass.__init__)
        except (TypeError, ValueError):
            continue
        try:
            hints = typing.get_type_hints(klass.__init__)
        except Exception:  # noqa: BLE001 - an unresolvable annotation just means "any"
            hints = {}
        for pname, param in sig.parameters.items():
            if pname in _NOT_PARAMETERS or pname in out or param.kind in (
                    inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD):
                continue
            annotation = hints.get(pname, Any)
            out[pname] = (annotation, param.default is inspect.Parameter.empty)
    return out


def spec_of(tag: str, entry: Any) -> NodeSpec:
    """The NodeSpec of a registry entry."""
    cls = _node_class(entry)
    if issubclass(cls, py_trees.decorators.Decorator):
        kind = "decorator"
    elif issubclass(cls, py_trees.composites.Composite):
        kind = "composite"
    else:
        kind = "leaf"
    inputs = dict(cls.input_ports()) if issubclass(cls, PortsMixin) else {}
    outputs = dict(cls.output_ports()) if issubclass(cls, PortsMixin) else {}
    params = {k: v for k, v in constructor_parameters(cls).items() if k not in inputs
              and k not in outputs}
    if isinstance(entry, functools.partial):
        params = {k: v for k, v in params.items() if k not in entry.keywords}
    return NodeSpec(tag, cls, kind, inputs, outputs, params)


def static_registry(extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Every tag the loader knows, unbound (for validation): py_trees' auto-registry of
    PortsMixin classes, the BT.CPP control nodes, the soma_bt leaves, then `extra`."""
    return {**get_ports_registry(), **CONTROL_NODES, **SOMA_NODES, **(extra or {})}


def node_registry(ctx: TaskContext | None, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The registry to hand py_trees' parser: as `static_registry`, with the task context
    bound into every soma_bt leaf (and into every `SomaLeaf` subclass in `extra`)."""
    out: dict[str, Any] = {}
    for tag, entry in static_registry(extra).items():
        cls = _node_class(entry)
        if inspect.isclass(entry) and issubclass(cls, SomaLeaf):
            out[tag] = functools.partial(entry, ctx=ctx)
        else:
            out[tag] = entry
    return out


def describe_nodes() -> str:
    """A table of the soma_bt and control nodes with their ports (`soma-bt tree nodes`),
    under a header line."""
    lines = [f"{'tag':24s} {'kind':9s} ports (in/out, blackboard type) and parameters=type"]
    for tag, entry in {**SOMA_NODES, **CONTROL_NODES}.items():
        spec = spec_of(tag, entry)
        bounds = minimums(spec.cls)
        ports = ", ".join(
            [f"{k}: in {_type_name(v.data_type)}" for k, v in spec.inputs.items()]
            + [f"{k}: out {_type_name(v.data_type)}" for k, v in spec.outputs.items()]
            + [f"{k}={_type_name(t)}" + (f" ({bounds[k]})" if k in bounds else "")
               for k, (t, _) in spec.parameters.items()])
        lines.append(f"{tag:24s} {spec.kind:9s} {ports}")
    return "\n".join(lines)


def _type_name(tp: Any) -> str:
    return tp.__name__ if isinstance(tp, type) else str(tp).replace("typing.", "")
