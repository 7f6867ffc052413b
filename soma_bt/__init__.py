"""soma-bt: a behaviour-tree task executive that singulates the seven Soma-cube pieces."""

from typing import Any

__version__ = "0.1.0"

__all__ = ["load_tree"]


def __getattr__(name: str) -> Any:
    """`soma_bt.load_tree` on first use: it pulls in vision and OpenCV, which plain
    `import soma_bt.soma...` should not pay for."""
    if name == "load_tree":
        from soma_bt.trees import load_tree

        return load_tree
    raise AttributeError(f"module 'soma_bt' has no attribute {name!r}")
