"""The seven Soma-cube pieces: their unit cells and colours.

A piece's *canonical frame* is the frame its cells are written in: cell (0, 0, 0) centred at
the origin, one cell per cube edge. A piece body in a world carries this frame; its pose is the
pose of the canonical frame.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

LETTERS: tuple[str, ...] = ("V", "L", "T", "Z", "A", "B", "P")


def block(letter: str, quaternion_xyzw: Sequence[float], cubes_m: np.ndarray) -> dict:
    """One piece in the run summary's BLOCK form (DESIGN §5): its letter, orientation and
    world-frame cube centres (m), rounded to the micrometre."""
    return {"piece": letter, "quaternion": [round(float(v), 6) for v in quaternion_xyzw],
            "cubes": np.round(np.asarray(cubes_m, float), 6).tolist()}


@dataclass(frozen=True)
class Piece:
    """One Soma piece: its letter, unit cells (n, 3) ints in the canonical frame, and colour."""

    letter: str
    cells: np.ndarray
    colour_rgb: tuple[int, int, int]

    @property
    def n_cubes(self) -> int:
        return int(self.cells.shape[0])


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


# --- rotations, congruence and identification ------------------------------------------------

Cell = tuple[int, int, int]
CellKey = tuple[Cell, ...]


def _proper_rotations() -> np.ndarray:
    """All 24 signed permutation matrices with determinant +1, identity first, read-only."""
    mats: list[np.ndarray] = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            mat = np.zeros((3, 3), dtype=int)
            for row, (col, sign) in enumerate(zip(perm, signs, strict=True)):
                mat[row, col] = sign
            if round(np.linalg.det(mat)) == 1:
                mats.append(mat)
    array = np.stack(mats)
    array.setflags(write=False)
    return array


ROTATIONS: np.ndarray = _proper_rotations()
"""The 24 proper rotations of the cube, shape (24, 3, 3) int, read-only; index 0 is identity."""

YAW_TURNS: np.ndarray = np.stack(
    [np.linalg.matrix_power(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]]), k) for k in range(4)]
)
YAW_TURNS.setflags(write=False)
"""Quarter turns about the vertical axis, (4, 3, 3) int: k * 90 degrees counter-clockwise."""


def _as_cells(cells: np.ndarray | Sequence[Sequence[int]]) -> np.ndarray:
    array = np.asarray(cells, dtype=int).reshape(-1, 3)
    return array


def normalised(cells: np.ndarray | Sequence[Sequence[int]]) -> CellKey:
    """Return the cells translated so their min corner is (0, 0, 0), as sorted int tuples."""
    array = _as_cells(cells)
    if array.shape[0] == 0:
        return ()
    shifted = array - array.min(axis=0)
    return tuple(sorted((int(x), int(y), int(z)) for x, y, z in shifted))


def _orientation_keys(cells: np.ndarray) -> dict[CellKey, int]:
    """Map each distinct normalised orientation of `cells` to the first rotation index giving it."""
    keys: dict[CellKey, int] = {}
    for index, rot in enumerate(ROTATIONS):
        keys.setdefault(normalised(cells @ rot.T), index)
    return keys


# letter -> {normalised orientation -> rotation index}; built once at import (7 x 24 keys).
_ORIENTATIONS: MappingProxyType[str, MappingProxyType[CellKey, int]] = MappingProxyType(
    {letter: MappingProxyType(_orientation_keys(piece.cells)) for letter, piece in PIECES.items()}
)
# normalised orientation -> letter, for every orientation of every piece.
_SHAPE_TO_LETTER: MappingProxyType[CellKey, str] = MappingProxyType(
    {key: letter for letter, keys in _ORIENTATIONS.items() for key in keys}
)


def find_placement(
    letter: str, cells: np.ndarray | Sequence[Sequence[int]]
) -> tuple[np.ndarray, np.ndarray] | None:
    """Find a proper rotation R and translation t mapping the piece's canonical cells onto `cells`.

    Returns (R (3, 3) int, t (3,) int) with {R @ c + t} == set(cells), or None when the cells
    are not congruent to the piece by a proper rotation (mirror images never match).
    """
    orientations = _ORIENTATIONS.get(letter)
    if orientations is None:
        raise KeyError(f"unknown piece letter {letter!r}")
    array = _as_cells(cells)
    if array.shape[0] != PIECES[letter].n_cubes or len({tuple(c) for c in array}) != len(array):
        return None
    index = orientations.get(normalised(array))
    if index is None:
        return None
    rot = ROTATIONS[index].copy()
    rotated = PIECES[letter].cells @ rot.T
    translation = array.min(axis=0) - rotated.min(axis=0)
    return rot, translation.astype(int)


def identify(cells: np.ndarray | Sequence[Sequence[int]]) -> str | None:
    """Return the letter of the piece congruent (proper rotation + translation) to `cells`."""
    return _SHAPE_TO_LETTER.get(normalised(cells))


def congruence_key(cells: np.ndarray | Sequence[Sequence[int]]) -> CellKey:
    """Return a key equal for two cell sets exactly when they are congruent by a proper rotation."""
    array = _as_cells(cells)
    return min(normalised(array @ rot.T) for rot in ROTATIONS)


def mirrored(cells: np.ndarray | Sequence[Sequence[int]]) -> np.ndarray:
    """Return the cells reflected through the x = 0 plane (the mirror image)."""
    return _as_cells(cells) * np.array([-1, 1, 1])


# --- support and rest poses -----------------------------------------------------------------

_SUPPORT_TOLERANCE = 1e-9


def _convex_hull_ccw(points: np.ndarray) -> np.ndarray:
    """Return the vertices of the 2-D convex hull of `points`, counter-clockwise, no collinear."""
    unique = sorted({(float(x), float(y)) for x, y in points})
    if len(unique) <= 2:
        return np.array(unique, dtype=float).reshape(-1, 2)

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    for point in unique:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], point) <= 0:
            lower.pop()
        lower.append(point)
    upper: list[tuple[float, float]] = []
    for point in reversed(unique):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], point) <= 0:
            upper.pop()
        upper.append(point)
    return np.array(lower[:-1] + upper[:-1], dtype=float)


_SQUARE_CORNERS = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])


def com_supported(
    cells: np.ndarray | Sequence[Sequence[int]],
    support_cells: np.ndarray | Sequence[Sequence[int]],
) -> bool:
    """Return True when the xy centroid of `cells` lies strictly inside the convex hull of the
    unit squares under `support_cells` (on the hull's edge, or no support, counts as False)."""
    array = _as_cells(cells)
    support = _as_cells(support_cells)
    if array.shape[0] == 0 or support.shape[0] == 0:
        return False
    centroid = array[:, :2].mean(axis=0)
    corners = (support[:, None, :2] + _SQUARE_CORNERS[None, :, :]).reshape(-1, 2)
    hull = _convex_hull_ccw(corners)
    edges = np.roll(hull, -1, axis=0) - hull
    to_point = centroid[None, :] - hull
    crosses = edges[:, 0] * to_point[:, 1] - edges[:, 1] * to_point[:, 0]
    return bool(np.all(crosses > _SUPPORT_TOLERANCE))


@dataclass(frozen=True, eq=False)
class RestPose:
    """A stable way for a piece to lie on a flat table, unique up to yaw and translation.

    `rotation` maps canonical cells to the resting orientation; `cells` gives that orientation
    translated so the min corner is (0, 0, 0), i.e. the lowest cells sit at z = 0.
    """

    letter: str
    index: int
    rotation: np.ndarray
    n_support_cells: int
    height_cells: int

    @property
    def cells(self) -> np.ndarray:
        """The piece's cells in this pose, min corner at the origin, (n, 3) int."""
        rotated = PIECES[self.letter].cells @ self.rotation.T
        return rotated - rotated.min(axis=0)


def _yaw_key(cells: np.ndarray) -> CellKey:
    """Return a key equal for two cell sets exactly when they differ by yaw and translation."""
    return min(normalised(cells @ turn.T) for turn in YAW_TURNS)


def _compute_rest_poses(letter: str) -> tuple[RestPose, ...]:
    canonical = PIECES[letter].cells
    found: dict[CellKey, tuple[int, int, int]] = {}  # yaw key -> (n_support, height, rot index)
    for index, rot in enumerate(ROTATIONS):
        rotated = canonical @ rot.T
        rotated = rotated - rotated.min(axis=0)
        support = rotated[rotated[:, 2] == 0]
        if not com_supported(rotated, support):
            continue
        key = _yaw_key(rotated)
        if key not in found:
            found[key] = (int(support.shape[0]), int(rotated[:, 2].max()) + 1, index)
    ordered = sorted(found.items(), key=lambda item: (-item[1][0], item[1][1], item[1][2]))
    poses = []
    for pose_index, (_key, (n_support, height, rot_index)) in enumerate(ordered):
        rot = ROTATIONS[rot_index].copy()
        rot.setflags(write=False)
        poses.append(RestPose(letter, pose_index, rot, n_support, height))
    return tuple(poses)


_REST_POSES: MappingProxyType[str, tuple[RestPose, ...]] = MappingProxyType(
    {letter: _compute_rest_poses(letter) for letter in LETTERS}
)
_REST_POSE_KEYS: MappingProxyType[str, MappingProxyType[CellKey, int]] = MappingProxyType(
    {
        letter: MappingProxyType({_yaw_key(pose.cells): pose.index for pose in poses})
        for letter, poses in _REST_POSES.items()
    }
)


def rest_poses(letter: str) -> tuple[RestPose, ...]:
    """Return the stable rest poses of a piece on a flat table, most support cells first.

    Poses are unique up to yaw and translation; ties are broken by lower height, then by the
    index in ROTATIONS of the first rotation reaching the pose (so a canonical orientation that
    already rests stably, like the flat V, L, T, Z, A, B, P, comes first with identity).
    Raises KeyError for an unknown letter.
    """
    return _REST_POSES[letter]


def flat_rest_pose(letter: str) -> RestPose:
    """Return the piece's flattest rest pose (index 0 of `rest_poses`)."""
    return _REST_POSES[letter][0]


def rest_pose_of(letter: str, cells: np.ndarray | Sequence[Sequence[int]]) -> RestPose | None:
    """Return the rest pose these cells of `letter` are in (any yaw/translation), or None."""
    index = _REST_POSE_KEYS[letter].get(_yaw_key(_as_cells(cells)))
    return None if index is None else _REST_POSES[letter][index]
