"""The behaviour trees: shipped XML files and the loader that turns them into py_trees trees.

`load_tree(name_or_path, cell, **options)` returns the tree's root behaviour, ready to be
ticked on its own or inserted into a larger py_trees tree.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import py_trees

from soma_bt.behaviours.context import TaskContext
from soma_bt.cell.base import Cell
from soma_bt.physics.params import PhysicalParams
from soma_bt.trees.loader import (
    SHIPPED_DIR,
    TreeError,
    TreeProblem,
    build_tree,
    check_tree_file,
    render_tree,
    shipped_tree_names,
    tree_path,
)

__all__ = ["SHIPPED_DIR", "TreeError", "TreeProblem", "check_tree_file", "load_tree",
           "render_tree", "shipped_tree_names", "tree_path"]


def load_tree(name_or_path: str | Path, cell: Cell, *, context: TaskContext | None = None,
              params: PhysicalParams | None = None, hsv: dict | None = None,
              expected: list[str] | None = None, nodes: dict[str, Any] | None = None,
              main_tree_id: str | None = None) -> py_trees.behaviour.Behaviour:
    """Load a shipped tree (`hybrid`, `pure_push`, `scatter_once`) or a tree file, validated,
    with its leaves driving `cell`.

    Options: `context` the TaskContext to use (read its `stats` for counters and times; made
    from `cell`, `params`, `hsv`, `expected` when absent); `nodes` extra tags -> node classes
    for a user's own leaves; `main_tree_id` which BehaviorTree of the file to build.
    Raises TreeError (with file:line: reason) for a bad file.
    """
    if context is None:
        context = TaskContext(cell, params=params, hsv=hsv, expected=expected)
    elif context.cell is not cell:
        raise ValueError("load_tree: the context drives another cell")
    return build_tree(tree_path(name_or_path), context, nodes, main_tree_id)
