"""Load BehaviorTree.CPP v4 XML trees with py_trees' own parser, after validating them.

py_trees' parser (`py_trees.parsers.behaviour_tree_xml`) reports no line numbers, checks some
things with `assert` and recurses forever on a subtree cycle. So every file is checked here
first, with line numbers, and refused with `file:line: reason` for: malformed XML, an unknown
node, an unknown or missing port or parameter, a value of the wrong type for a port or a key
shared by ports of different types, a missing subtree or included file, a subtree cycle. Only
a file that passes goes to the parser, with the soma_bt node registry.

Included files (`<Include file="..."/>` or `<Import src="..."/>`) are looked for beside the
including file, then in the shipped trees folder, so a user's tree can include the shipped
subtrees by file name.
"""

from __future__ import annotations

import difflib
import re
import typing
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from xml.parsers import expat

import py_trees
from py_trees.parsers import behaviour_tree_xml as bt_xml
from py_trees.ports import PortsMixin
from py_trees.ports_utils import convert_str_to_type

from soma_bt.behaviours.context import TaskContext, clean_name
from soma_bt.behaviours.parameters import minimums, parameter
from soma_bt.behaviours.registry import (
    NodeSpec,
    constructor_parameters,
    node_registry,
    spec_of,
    static_registry,
)

SHIPPED_DIR = Path(__file__).resolve().parent
_KEY = re.compile(r"^\{([A-Za-z_][A-Za-z0-9_./-]*)\}$")
_SUBTREE_TAGS = ("subtree", "subtreeplus")
_PARALLEL_POLICIES = ("success_on_all", "success_on_one")   # success_on_selected: the parser
                                                              # cannot say which children


@dataclass
class TreeProblem:
    """One reason a tree file is refused: file, line (None when unknown) and reason."""

    file: str
    line: int | None
    reason: str

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: {self.reason}" if self.line else \
            f"{self.file}: {self.reason}"


class TreeError(ValueError):
    """A tree was refused; `problems` lists every problem found."""

    def __init__(self, problems: list[TreeProblem]) -> None:
        self.problems = problems
        super().__init__("\n".join(str(p) for p in problems))


# --------------------------------------------------------------------------------------------
# Finding trees


def shipped_tree_names() -> list[str]:
    """Names of the shipped trees (files that say which tree to execute)."""
    names = []
    for path in sorted(SHIPPED_DIR.glob("*.xml")):
        try:
            if ET.parse(path).getroot().get("main_tree_to_execute"):
                names.append(path.stem)
        except ET.ParseError:
            continue
    return names


def tree_path(name_or_path: str | Path) -> Path:
    """The file of a shipped tree name (no path separator, no `.xml`) or of a path."""
    text = str(name_or_path)
    if isinstance(name_or_path, Path) or "/" in text or "\\" in text or text.endswith(".xml"):
        return Path(name_or_path)
    path = SHIPPED_DIR / f"{text}.xml"
    if not path.is_file():
        raise TreeError([TreeProblem(f"<shipped:{text}>", None, "no shipped tree of that name "
                                     f"(shipped: {', '.join(shipped_tree_names())})")])
    return path


# --------------------------------------------------------------------------------------------
# XML with line numbers


def _parse_xml(path: Path) -> tuple[ET.Element, dict[int, int]]:
    """Parse a file into ElementTree elements and {id(element): line}; raises ExpatError."""
    parser = expat.ParserCreate()
    builder = ET.TreeBuilder()
    lines: dict[int, int] = {}

    def start(tag: str, attrs: dict[str, str]) -> None:
        lines[id(builder.start(tag, attrs))] = parser.CurrentLineNumber

    parser.StartElementHandler = start
    parser.EndElementHandler = builder.end
    parser.Parse(path.read_bytes(), True)
    return builder.close(), lines


MAX_DEPTH = 100
"""The deepest nesting of elements a tree file may have (a shipped file: 8). At 1000 the
checks ran out of Python's recursion limit; py_trees ticks by recursion too."""


def _too_deep(root: ET.Element) -> ET.Element | None:
    """The first element nested deeper than MAX_DEPTH (walked without recursion), or None."""
    stack = [(root, 1)]
    while stack:
        elem, depth = stack.pop()
        if depth > MAX_DEPTH:
            return elem
        stack.extend((kid, depth + 1) for kid in reversed(elem))
    return None


def _shown_value(value: str, limit: int = 60) -> str:
    """An attribute's value as a message quotes it (a long one cut short)."""
    return value if len(value) <= limit else f"{value[:limit - 3]}..."


def _key_name(value: str) -> str | None:
    """The key of a `{key}` reference, None for a plain value; ValueError if malformed."""
    if "{" not in value and "}" not in value:
        return None
    match = _KEY.match(value)
    if not match:
        raise ValueError(f"malformed key reference '{value}' (write {{key}})")
    return match.group(1)


def _type_name(tp: Any) -> str:
    if tp is Any:
        return "any value"
    return tp.__name__ if isinstance(tp, type) and not typing.get_args(tp) else \
        str(tp).replace("typing.", "")


def _compatible(a: Any, b: Any) -> bool:
    if a is Any or b is Any or a is object or b is object or a == b:
        return True
    return (typing.get_origin(a) or a) == (typing.get_origin(b) or b) and not (
        typing.get_args(a) and typing.get_args(b))


def _convertible(value: str, tp: Any) -> bool:
    """Whether an XML string converts to the type (as py_trees' ports would convert it)."""
    if tp is Any or tp is object or tp is str:
        return True
    try:
        ok, _ = convert_str_to_type(value, tp)
    except (ValueError, TypeError):
        return False
    return bool(ok)


# --------------------------------------------------------------------------------------------
# Validation


@dataclass
class _Use:
    """A port wired to a blackboard key: its type and where."""

    data_type: Any
    tag: str
    port: str
    elem: ET.Element


@dataclass(frozen=True)
class _Value:
    """A value (not a blackboard key) a SubTree gives one of its template's keys, and the
    element that gives it (the instance, or the template's default)."""

    text: str
    source: ET.Element


class _Checker:
    """Validates one tree file and the files it includes (see the module docstring)."""

    def __init__(self, registry: dict[str, Any], search_paths: list[Path]) -> None:
        self.registry = registry
        self.search_paths = search_paths
        self.specs: dict[str, NodeSpec] = {}
        self.problems: list[TreeProblem] = []
        self.where: dict[int, tuple[str, int]] = {}
        self.keep: list[ET.Element] = []
        self.trees: dict[str, ET.Element] = {}
        self.main_doc_trees: list[str] = []
        self.main_root: ET.Element | None = None
        self.main_path: Path | None = None
        self.names: dict[str, ET.Element] = {}
        self.uses: dict[str, list[_Use]] = {}
        self._counter = 0

    # --- reporting ----------------------------------------------------------------------
    def problem(self, elem: ET.Element | None, reason: str, file: str = "",
                line: int | None = None) -> None:
        if elem is not None and id(elem) in self.where:
            file, line = self.where[id(elem)]
        self.problems.append(TreeProblem(file, line, reason))

    def at(self, elem: ET.Element) -> str:
        file, line = self.where.get(id(elem), ("?", 0))
        return f"{file}:{line}"

    # --- loading ------------------------------------------------------------------------
    def load(self, path: Path, visited: set[Path], main: bool = False) -> None:
        resolved = path.resolve()
        if resolved in visited:
            return
        visited.add(resolved)
        name = str(path)
        try:
            root, lines = _parse_xml(path)
        except OSError as exc:
            self.problem(None, f"cannot read: {exc.strerror or exc}", name)
            return
        except expat.ExpatError as exc:
            self.problem(None, f"malformed XML: {expat.ErrorString(exc.code)} "
                               f"(column {exc.offset + 1})", name, exc.lineno)
            return
        self.keep.append(root)
        for elem in root.iter():
            self.where[id(elem)] = (name, lines.get(id(elem), 0))
        deep = _too_deep(root)
        if deep is not None:
            self.problem(deep, f"<{deep.tag}> is nested more than {MAX_DEPTH} elements deep "
                               "(the checks, py_trees' parser and every tick walk the tree by "
                               "recursion)")
            return
        if main:
            self.main_root, self.main_path = root, resolved
        if root.tag != "root":
            self.problem(root, f'the document element is <{root.tag}>; expected '
                               f'<root BTCPP_format="4">')
            return
        fmt = root.get("BTCPP_format")
        if fmt is not None and fmt != "4":
            self.problem(root, f'BTCPP_format="{fmt}": only BehaviorTree.CPP format 4 is read')
        for child in root:
            tag = child.tag
            if tag.lower() in ("import", "include"):
                self._include(child, path, visited)
            elif tag == "BehaviorTree":
                tid = child.get("ID")
                if not tid:
                    self.problem(child, "<BehaviorTree> without an ID")
                elif tid in self.trees:
                    self.problem(child, f"BehaviorTree ID '{tid}' is defined twice (also at "
                                        f"{self.at(self.trees[tid])})")
                else:
                    self.trees[tid] = child
                    if main:
                        self.main_doc_trees.append(tid)
            elif tag != "TreeNodesModel":
                self.problem(child, f"unexpected <{tag}> at the top level (expected "
                                    '<BehaviorTree ID="..."> or <Include file="..."/>)')

    def _include(self, elem: ET.Element, including: Path, visited: set[Path]) -> None:
        src = elem.get("src") or elem.get("file")
        if src is None:
            if "path" in elem.attrib:
                self.problem(elem, f'<{elem.tag} path="..."> is not read by py_trees\' parser: '
                                   f'write <Include file="{elem.get("path")}"/>')
            else:
                self.problem(elem, f'<{elem.tag}> needs a file="..." attribute')
            return
        dirs = [including.parent, *self.search_paths]
        candidates = [Path(src)] if Path(src).is_absolute() else [d / src for d in dirs]
        for c in candidates:
            if c.is_file():
                if c.resolve() == self.main_path:
                    # py_trees' parser would read the main file's trees a second time and
                    # refuse the file with an ID collision.
                    self.problem(elem, f"'{src}' includes the file being loaded "
                                       f"({self.main_path.name}): remove the include")
                    return
                self.load(c, visited)
                return
        self.problem(elem, f"included file '{src}' not found (looked in "
                           f"{', '.join(str(d) for d in dirs)})")

    # --- node kinds ---------------------------------------------------------------------
    def spec(self, tag: str) -> NodeSpec | None:
        if tag in self.specs:
            return self.specs[tag]
        spec: NodeSpec | None = None
        if tag in self.registry:
            spec = spec_of(tag, self.registry[tag])
        elif tag.lower() in ("sequence", "selector", "fallback"):
            spec = NodeSpec(tag, py_trees.composites.Sequence, "composite",
                            parameters={"memory": (bool, False)})
        elif tag.lower() == "parallel":
            spec = NodeSpec(tag, py_trees.composites.Parallel, "composite",
                            parameters={"policy": (str, False)})
        elif tag.lower() in bt_xml.DECORATOR_NODES:
            spec = spec_of(tag, bt_xml.DECORATOR_NODES[tag.lower()])
        if spec is not None:
            self.specs[tag] = spec
        return spec

    def known_tags(self) -> list[str]:
        builtin = ["Sequence", "Fallback", "Selector", "Parallel", "SubTree", "SubTreePlus"]
        decorators = [cls.__name__ for cls in bt_xml.DECORATOR_NODES.values()]
        return sorted(set(self.registry) | set(builtin) | set(decorators))

    # --- structure ----------------------------------------------------------------------
    def check_trees(self) -> None:
        for tid, bt in self.trees.items():
            kids = list(bt)
            if len(kids) != 1:
                self.problem(bt, f"BehaviorTree '{tid}' must hold exactly one root node, it "
                                 f"holds {len(kids)}")
            for attr, value in bt.attrib.items():
                if attr != "ID":
                    self._check_reference(bt, attr, value)
            for kid in kids:
                self.check_node(kid)
        self.check_cycles()

    def _check_reference(self, elem: ET.Element, attr: str, value: str) -> str | None:
        try:
            return _key_name(value)
        except ValueError as exc:
            self.problem(elem, f"attribute {attr}: {exc}")
            return None

    def subtree_ports(self, tid: str) -> set[str]:
        """Names a SubTree instance may remap: every {key} used in the template."""
        bt = self.trees[tid]
        names = set()
        for elem in bt.iter():
            for attr, value in elem.attrib.items():
                if elem is bt and attr != "ID":
                    names.add(attr)
                try:
                    key = _key_name(value)
                except ValueError:
                    continue
                if key is not None:
                    names.add(key)
        return names

    def check_node(self, elem: ET.Element) -> None:
        tag = elem.tag
        if tag.lower() in _SUBTREE_TAGS:
            self._check_subtree(elem)
            return
        twin = next((k for k in self.registry if k != tag and k.lower() == tag.lower()), None)
        if twin is not None:
            # py_trees' parser matches its own composites and decorators in any case, soma_bt's
            # nodes only as written: <repeat> would be py_trees' Repeat, not BT.CPP's
            self.problem(elem, f"<{tag}>: node tags are case-sensitive, write <{twin}>")
            for kid in elem:
                self.check_node(kid)
            return
        spec = self.spec(tag)
        if spec is None:
            close = difflib.get_close_matches(tag, self.known_tags(), n=1)
            hint = f" (did you mean <{close[0]}>?)" if close else ""
            self.problem(elem, f"unknown node <{tag}>{hint}")
            for kid in elem:
                self.check_node(kid)
            return
        n = len(elem)
        if spec.kind == "leaf" and n:
            self.problem(elem, f"<{tag}> is a leaf: it takes no children, it has {n}")
        elif spec.kind == "decorator" and n != 1:
            self.problem(elem, f"<{tag}> is a decorator: it takes exactly one child, it has {n}")
        elif spec.kind == "composite" and n == 0:
            self.problem(elem, f"<{tag}> has no children")
        self._check_attributes(elem, spec)
        for kid in elem:
            self.check_node(kid)

    def _check_subtree(self, elem: ET.Element) -> None:
        sid = elem.get("ID")
        if len(elem):
            self.problem(elem, f"<{elem.tag}> takes no children")
        if not sid:
            self.problem(elem, f"<{elem.tag}> without an ID")
            return
        if sid not in self.trees:
            close = difflib.get_close_matches(sid, list(self.trees), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else \
                " (define it, or <Include file=...> the file that does)"
            self.problem(elem, f"missing subtree '{sid}'{hint}")
            return
        ports = self.subtree_ports(sid)
        for attr, value in elem.attrib.items():
            if attr in ("ID", "name"):
                continue
            if attr.startswith("_"):
                self.problem(elem, f"attribute {attr} is not supported by py_trees' parser: "
                                   "remap each port explicitly")
                continue
            self._check_reference(elem, attr, value)
            if attr not in ports:
                self.problem(elem, f"unknown port '{attr}' of subtree '{sid}' (its ports: "
                                   f"{', '.join(sorted(ports)) or 'none'})")

    def _check_attributes(self, elem: ET.Element, spec: NodeSpec) -> None:
        tag = elem.tag
        for attr, value in elem.attrib.items():
            if attr == "name":
                continue
            shown = _shown_value(value)
            key = self._check_reference(elem, attr, value)
            if attr in spec.ports:
                port = spec.ports[attr]
                if key is not None:
                    continue
                if attr in spec.outputs:
                    self.problem(elem, f"output port '{attr}' of <{tag}> needs a blackboard key, "
                                       f'e.g. {attr}="{{{attr}}}"')
                elif not _convertible(value, port.data_type):
                    self.problem(elem, f"wrong port type: port '{attr}' of <{tag}> takes "
                                       f"{_type_name(port.data_type)}, not '{shown}'")
            elif attr in spec.parameters:
                tp, _ = spec.parameters[attr]
                if key is not None:
                    self.problem(elem, f"parameter '{attr}' of <{tag}> takes a value, not a "
                                       f"blackboard key")
                elif tag.lower() == "parallel" and spec.cls is py_trees.composites.Parallel:
                    if value == "success_on_selected":
                        self.problem(elem, f"policy '{shown}' of <{tag}> is not read by "
                                           "py_trees' parser (it cannot say which children); "
                                           f"use {' or '.join(_PARALLEL_POLICIES)}")
                    elif value not in _PARALLEL_POLICIES:
                        self.problem(elem, f"policy '{shown}' of <{tag}> must be one of "
                                           f"{', '.join(_PARALLEL_POLICIES)}")
                elif (attr == "memory" and spec.cls is py_trees.composites.Sequence
                      and tag not in self.registry and value.lower() not in ("true", "false")):
                    # py_trees' parser reads any other word as false
                    self.problem(elem, f"wrong type: parameter 'memory' of <{tag}> takes true "
                                       f"or false, not '{shown}'")
                elif not _convertible(value, tp):
                    self.problem(elem, f"wrong type: parameter '{attr}' of <{tag}> takes "
                                       f"{_type_name(tp)}, not '{shown}'")
                elif ((bound := minimums(spec.cls).get(attr)) is not None
                      and not bound.accepts(parameter(value, tp))):
                    self.problem(elem, f"parameter '{attr}' of <{tag}> must be {bound}, "
                                       f"not '{shown}'")
            else:
                known = sorted(spec.ports) + sorted(spec.parameters)
                self.problem(elem, f"unknown port '{attr}' on <{tag}> (it has: "
                                   f"{', '.join(known) or 'no ports'})")
        for pname, info in spec.ports.items():
            if info.required and not info.has_default and pname not in elem.attrib:
                direction = "input" if pname in spec.inputs else "output"
                self.problem(elem, f"missing port '{pname}' on <{tag}> ({direction}, "
                                   f"{_type_name(info.data_type)})")
        for pname, (tp, required) in spec.parameters.items():
            if required and pname not in elem.attrib:
                self.problem(elem, f"missing parameter '{pname}' on <{tag}> ({_type_name(tp)})")

    def check_cycles(self) -> None:
        graph: dict[str, list[ET.Element]] = {}
        for tid, bt in self.trees.items():
            graph[tid] = [e for e in bt.iter() if e.tag.lower() in _SUBTREE_TAGS
                          and e.get("ID") in self.trees]
        done: set[str] = set()
        reported: set[frozenset[str]] = set()

        def visit(tid: str, stack: list[str]) -> None:
            for ref in graph[tid]:
                sid = ref.get("ID", "")
                if sid in stack:
                    cycle = stack[stack.index(sid):] + [sid]
                    if frozenset(cycle) not in reported:
                        reported.add(frozenset(cycle))
                        self.problem(ref, f"subtree cycle: {' -> '.join(cycle)}")
                elif sid not in done:
                    visit(sid, stack + [sid])
            done.add(tid)

        for tid in self.trees:
            if tid not in done:
                visit(tid, [tid])

    # --- wiring: keys and their types, from the main tree ---------------------------------
    def wire(self, elem: ET.Element, table: dict[str, Any], ns: str, stack: list[str]) -> None:
        tag = elem.tag
        if tag.lower() in _SUBTREE_TAGS:
            sid = elem.get("ID")
            if not sid or sid not in self.trees or sid in stack:
                return
            bt = self.trees[sid]
            new: dict[str, Any] = {}
            # a value the instance gives (or the template's default) is checked against the
            # ports it reaches, and a wrong one reported where it was written
            for attr, value, source in [*((a, v, bt) for a, v in bt.attrib.items()
                                          if a not in elem.attrib),
                                        *((a, v, elem) for a, v in elem.attrib.items())]:
                if attr in ("ID", "name"):
                    continue
                try:
                    key = _key_name(value)
                except ValueError:
                    continue
                new[attr] = self._resolve(key, table, ns) if key is not None else \
                    _Value(value, source)
            self._counter += 1
            name = elem.get("name") or f"{sid}_{self._counter}"
            for kid in bt:
                self.wire(kid, new, ns.rstrip("/") + "/" + name, stack + [sid])
            return
        spec = self.spec(tag)
        if spec is not None:
            for attr, value in elem.attrib.items():
                if attr not in spec.ports:
                    continue
                try:
                    key = _key_name(value)
                except ValueError:
                    continue
                if key is None:
                    continue
                target = self._resolve(key, table, ns)
                port = spec.ports[attr]
                if isinstance(target, _Value):
                    if not _convertible(target.text, port.data_type):
                        self.problem(target.source, f"wrong port type: {{{key}}} is the value "
                                                    f"'{_shown_value(target.text)}', but it "
                                                    f"reaches port '{attr}' of <{tag}> at "
                                                    f"{self.at(elem)}, which takes "
                                                    f"{_type_name(port.data_type)}")
                    continue
                self.uses.setdefault(target, []).append(_Use(port.data_type, tag, attr, elem))
        for kid in elem:
            self.wire(kid, table, ns, stack)

    def check_names(self, elem: ET.Element, prefix: str, anchor: ET.Element | None,
                    stack: list[str]) -> None:
        """Refuse two nodes py_trees' parser would give the same dotted name (it refuses the
        tree). It names a node `prefix.name` when the node has a name, else something unique;
        an unnamed parent passes its prefix on to its children, a SubTree adds its own name.
        `anchor` is the SubTree of the main tree a node comes in by (reported instead)."""
        if elem.tag.lower() in _SUBTREE_TAGS:
            sid, name = elem.get("ID"), elem.get("name")
            if not name or not sid or sid not in self.trees or sid in stack:
                return    # an unnamed instance gets a unique name: all below it is unique
            for kid in self.trees[sid]:
                self.check_names(kid, f"{prefix}.{name}" if prefix else name,
                                 anchor if anchor is not None else elem, stack + [sid])
            return
        name = elem.get("name")
        if name:
            full = f"{prefix}.{name}" if prefix else name
            where = anchor if anchor is not None else elem
            if full in self.names:
                self.problem(where, f"two nodes would be named '{full}' (the other at "
                                    f"{self.at(self.names[full])}): py_trees' parser needs "
                                    "unique names; rename one, or name their parents apart")
            else:
                self.names[full] = where
            prefix = full
        for kid in elem:
            self.check_names(kid, prefix, anchor, stack)

    @staticmethod
    def _resolve(key: str, table: dict[str, Any], ns: str) -> Any:
        if key not in table:
            table[key] = key if key.startswith("/") else ns.rstrip("/") + "/" + key
        return table[key]

    def check_types(self) -> None:
        for target, uses in self.uses.items():
            first = uses[0]
            for use in uses[1:]:
                if not _compatible(first.data_type, use.data_type):
                    self.problem(use.elem, f"wrong port type: port '{use.port}' of <{use.tag}> "
                                           f"is {_type_name(use.data_type)}, but the key "
                                           f"{target} holds {_type_name(first.data_type)} "
                                           f"(port '{first.port}' of <{first.tag}> at "
                                           f"{self.at(first.elem)})")
                    break

    # --- the whole check ----------------------------------------------------------------
    def main_tree(self, path: Path, requested: str | None) -> str | None:
        root = self.main_root
        if root is None:
            return None
        want = requested or root.get("main_tree_to_execute")
        if want:
            if want not in self.trees:
                self.problem(root, f"main tree '{want}' is not defined (trees: "
                                   f"{', '.join(self.trees) or 'none'})")
                return None
            return want
        if len(self.main_doc_trees) == 1:
            return self.main_doc_trees[0]
        if path.stem in self.main_doc_trees:
            return path.stem
        if not self.main_doc_trees:
            self.problem(root, "no <BehaviorTree> in the file")
        return None


def check_tree_file(path: str | Path, extra_nodes: dict[str, Any] | None = None,
                    main_tree_id: str | None = None) -> tuple[list[TreeProblem], str | None]:
    """Validate a tree file and what it includes; returns the problems and the main tree ID
    (None for a library of subtrees: several trees and no main_tree_to_execute)."""
    path = Path(path)
    checker = _Checker(static_registry(extra_nodes), [SHIPPED_DIR])
    checker.load(path, set(), main=True)
    if checker.problems and checker.main_root is None:
        return checker.problems, None
    checker.check_trees()
    main = checker.main_tree(path, main_tree_id)
    if not checker.problems:
        # A file without a main tree is a library of subtrees: wire each of its own trees.
        tids = [main] if main is not None else checker.main_doc_trees
        for tid in tids:
            for kid in checker.trees[tid]:
                checker.wire(kid, {}, "/", [tid])
                checker.check_names(kid, "", None, [tid])
            checker.check_types()
            checker.uses.clear()
            checker.names.clear()
        if not checker.problems and not extra_nodes:
            # What the checks above do not foresee, py_trees' parser refuses when it builds
            # the tree: build each one once (no task context, so a user's leaves, which may
            # need it, are left to build_tree).
            for tid in tids:
                checker.problems += _parse_problems(path, tid, checker)
    return checker.problems, main


def _parse(path: Path, main: str | None, registry: dict[str, Any]) -> py_trees.behaviour.Behaviour:
    return bt_xml.parse_behaviour_tree_xml(str(path), main_tree_id=main, node_registry=registry,
                                           search_paths=[str(SHIPPED_DIR)])


_FAILED_TAG = re.compile(r"instantiate '([^']+)'")


def _parse_problems(path: Path, tid: str, checker: _Checker) -> list[TreeProblem]:
    """The refusal of py_trees' parser building tree `tid`, at the first element of the tag it
    names (if it names one)."""
    try:
        _parse(path, tid, node_registry(None))
    except Exception as exc:  # noqa: BLE001 - whatever the parser raises, refuse the file
        match = _FAILED_TAG.search(str(exc))
        tag = match.group(1).lower() if match else None
        elem = next((e for root in checker.keep for e in root.iter()
                     if tag is not None and e.tag.lower() == tag), None)
        file, line = checker.where.get(id(elem), (str(path), None)) if elem is not None \
            else (str(path), None)
        return [TreeProblem(file, line, f"py_trees' parser refuses it: "
                                        f"{type(exc).__name__}: {exc}")]
    return []


def build_tree(path: str | Path, ctx: TaskContext | None,
               extra_nodes: dict[str, Any] | None = None,
               main_tree_id: str | None = None) -> py_trees.behaviour.Behaviour:
    """Validate the file, then build its tree with py_trees' parser and the node registry
    bound to `ctx` (None builds a tree for display only). Raises TreeError."""
    path = Path(path)
    problems, main = check_tree_file(path, extra_nodes, main_tree_id)
    if not problems and main is None:
        problems = [TreeProblem(str(path), None, "several BehaviorTrees and no "
                                "main_tree_to_execute: say which one to run")]
    if problems:
        raise TreeError(problems)
    registry = node_registry(ctx, extra_nodes)
    try:
        root = _parse(path, main, registry)
    except Exception as exc:  # noqa: BLE001 - whatever the parser raises, refuse the file
        raise TreeError([TreeProblem(str(path), None, f"{type(exc).__name__}: {exc}")]) from exc
    if ctx is not None:
        _RunStart(root, ctx)
    return root


# --------------------------------------------------------------------------------------------
# Runs


class _RunStart:
    """Makes a tree ticked again after it finished (SUCCESS or FAILURE: a user's outer Repeat
    or Retry) start a new run: the task context forgets what the last run learned
    (`TaskContext.new_run`) and every output port of the tree is emptied
    (`picked` is none again), so no scene, frame or plan of the last run is read as fresh.
    A tree halted while running (INVALID) resumes the same run: the pieces it picked stay
    picked. Hooks the root's `initialise` and `terminate`."""

    def __init__(self, root: py_trees.behaviour.Behaviour, ctx: TaskContext) -> None:
        self.root, self.ctx, self.finished = root, ctx, False
        self._initialise, self._terminate = root.initialise, root.terminate
        root.initialise = self.initialise          # type: ignore[method-assign]
        root.terminate = self.terminate            # type: ignore[method-assign]

    def initialise(self) -> None:
        """Start a new run if the last one finished, then the root's own initialise."""
        if self.finished:
            self.finished = False
            self.ctx.new_run()
            for node in self.root.iterate():
                if isinstance(node, PortsMixin) and node._blackboard_client is not None:
                    node.reset_all_output_ports()
        self._initialise()

    def terminate(self, new_status: py_trees.common.Status) -> None:
        """Note a finished run, then the root's own terminate."""
        if new_status in (py_trees.common.Status.SUCCESS, py_trees.common.Status.FAILURE):
            self.finished = True
        self._terminate(new_status)


# --------------------------------------------------------------------------------------------
# Display


def display_name(node: py_trees.behaviour.Behaviour) -> str:
    """A node's name without the parser's uuid suffixes, relative to its parent's name (so a
    subtree instance shows as `Instance.RootName`)."""
    name = node.name or ""
    parent = node.parent
    if parent is not None and name.startswith(parent.name + "."):
        name = name[len(parent.name) + 1:]
    elif parent is not None:
        name = name.split(".")[-1]
    return clean_name(name) or type(node).__name__


def port_keys(node: py_trees.behaviour.Behaviour) -> dict[str, str]:
    """Port name -> blackboard key of a ports node (empty for other nodes); an input port
    given a value in the tree file (`singulate_first="true"`) shows that value."""
    if not isinstance(node, PortsMixin) or node._blackboard_client is None:
        return {}
    ports = {**node.input_ports(), **node.output_ports()}
    out = {}
    for port in ports:
        key = node._get_blackboard_key(port)
        out[port] = _shown(node.get_input(port)) if "__const" in key else key
    return out


def _symbol(node: py_trees.behaviour.Behaviour) -> str:
    if isinstance(node, py_trees.composites.Sequence):
        return "[-]" if node.memory else "[~]"
    if isinstance(node, py_trees.composites.Selector):
        return "[o]" if node.memory else "[?]"
    if isinstance(node, py_trees.composites.Parallel):
        return "[=]"
    if isinstance(node, py_trees.decorators.Decorator):
        return "-^-"
    return "-->"


def node_parameters(node: py_trees.behaviour.Behaviour) -> dict[str, Any]:
    """The parameters a soma_bt node was built with (`max_attempts`, `retries`, ...: name ->
    value), read back from the node; {} for py_trees' own nodes."""
    cls = type(node)
    if not cls.__module__.startswith("soma_bt."):
        return {}
    ports = set(port_keys(node))
    return {k: getattr(node, k) for k in constructor_parameters(cls)
            if k not in ports and hasattr(node, k)}


def _shown(value: Any) -> str:
    if value is None:
        return "-1"                      # a limit of None: none (-1 in a tree file)
    return str(value).lower() if isinstance(value, bool) else str(value)


def render_tree(root: py_trees.behaviour.Behaviour) -> str:
    """The tree as indented text: symbol, name, class, port wiring and parameters (the
    recording's `tree` document shows the statuses: `telemetry.recording.TreeLogger`)."""
    lines: list[str] = []

    def walk(node: py_trees.behaviour.Behaviour, depth: int) -> None:
        name = display_name(node)
        cls = type(node).__name__
        label = name if name == cls else f"{name} ({cls})"
        ports = port_keys(node)
        shown = [f"{k}={v}" for k, v in ports.items()]
        shown += [f"{k}={_shown(v)}" for k, v in node_parameters(node).items()]
        wiring = ("  " + " ".join(shown)) if shown else ""
        lines.append(f"{'    ' * depth}{_symbol(node)} {label}{wiring}")
        for child in node.children:
            walk(child, depth + 1)

    walk(root, 0)
    return "\n".join(lines)
