"""The seven Soma-cube pieces: their unit cells and colours (DESIGN §3).

A piece's *canonical frame* is the frame its cells are written in: cell (0, 0, 0) centred at
the origin, one cell per cube edge. A piece body in a world carries this frame; its pose is the
pose of the canonical frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

LETTERS: tuple[str, ...] = ("V", "L", "T", "Z", "A", "B", "P")


@dataclass(frozen=True)
class Piece:
    """One Soma piece: its letter, unit cells (n, 3) ints in the canonical frame, and colour."""

    letter: str
    cells: np.ndarray
    colour_rgb: tuple[int, int, int]

    @property
    def n_cubes(self) -> int:
        return int(self.cells.shape[0])

    @property
    def centroid_cells(self) -> np.ndarray:
        """Centre of mass of the piece in cell units (all cubes of equal mass)."""
        return self.cells.mean(axis=0)


def _cells(*rows: tuple[int, int, int]) -> np.ndarray:
    array = np.array(rows, dtype=int)
    array.setflags(write=False)
    return array


# Hues ~50° apart at full saturation: separable in HSV under brightness changes. The table and
# the robot are low-saturation greys, so no piece colour can be confused with them.
PIECES: MappingProxyType[str, Piece] = MappingProxyType(
    {
        "V": Piece("V", _cells((0, 0, 0), (1, 0, 0), (0, 1, 0)), (220, 30, 30)),  # red
        "L": Piece("L", _cells((0, 0, 0), (1, 0, 0), (2, 0, 0), (0, 1, 0)), (240, 140, 20)),
        "T": Piece("T", _cells((0, 0, 0), (1, 0, 0), (2, 0, 0), (1, 1, 0)), (230, 220, 30)),
        "Z": Piece("Z", _cells((0, 0, 0), (1, 0, 0), (1, 1, 0), (2, 1, 0)), (40, 190, 50)),
        "A": Piece("A", _cells((0, 0, 0), (1, 0, 0), (1, 1, 0), (1, 1, 1)), (30, 200, 210)),
        "B": Piece("B", _cells((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 0, 1)), (40, 70, 230)),
        "P": Piece("P", _cells((0, 0, 0), (1, 0, 0), (1, 1, 0), (1, 0, 1)), (200, 50, 210)),
    }
)
