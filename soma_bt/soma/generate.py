"""Seeded random formations: pieces packed touching in one cluster on the table."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from soma_bt.soma.formation import (
    Formation,
    formation_to_toml,
    layers_from_cells,
    parse_formation,
)
from soma_bt.soma.pieces import LETTERS, PIECES, YAW_TURNS, rest_poses

_SIDE_STEPS = np.array([(1, 0), (-1, 0), (0, 1), (0, -1)], dtype=int)
_SIDE_STEPS.setflags(write=False)


def _choose_letters(
    n_pieces: int, rng: np.random.Generator, letters: Sequence[str] | None
) -> list[str]:
    """Return the letters to place, in placement order."""
    if not 1 <= n_pieces <= len(LETTERS):
        raise ValueError(f"n_pieces must be in 1..{len(LETTERS)}, got {n_pieces}")
    if letters is None:
        chosen = list(rng.choice(np.array(LETTERS), size=n_pieces, replace=False))
        return [str(letter) for letter in chosen]
    chosen = list(letters)
    unknown = [letter for letter in chosen if letter not in PIECES]
    if unknown:
        raise ValueError(f"unknown piece letters {unknown}; pieces are {' '.join(LETTERS)}")
    if len(set(chosen)) != len(chosen):
        raise ValueError(f"piece letters repeat: {chosen}")
    if len(chosen) != n_pieces:
        raise ValueError(f"n_pieces={n_pieces} but {len(chosen)} letters given: {chosen}")
    return [chosen[i] for i in rng.permutation(len(chosen))]


def _oriented_cells(letter: str, flat: bool, rng: np.random.Generator) -> np.ndarray:
    """Return the piece's cells in a random rest pose and grid yaw, min corner at the origin."""
    poses = rest_poses(letter)
    pose = poses[0] if flat else poses[int(rng.integers(len(poses)))]
    cells = pose.cells @ YAW_TURNS[int(rng.integers(4))].T
    return cells - cells.min(axis=0)


def _place(
    cells: np.ndarray,
    occupied: set[tuple[int, int, int]],
    columns: set[tuple[int, int]],
    rng: np.random.Generator,
) -> np.ndarray:
    """Return `cells` translated in xy to the best free spot touching the cluster.

    A spot is legal when the piece's footprint shares no column with earlier pieces (so no
    overlap and no stacking) and at least one of its cubes touches a cube of the cluster face
    to face. Best = most touching faces, then smallest xy bounding box, random among ties.
    """
    if not occupied:
        return cells
    footprint = np.array(sorted({(int(x), int(y)) for x, y, _ in cells}), dtype=int)
    cluster_xy = np.array(sorted(columns), dtype=int)
    low = cluster_xy.min(axis=0) - footprint.max(axis=0) - 1
    high = cluster_xy.max(axis=0) + 1
    cluster_min, cluster_max = cluster_xy.min(axis=0), cluster_xy.max(axis=0)
    best: list[tuple[int, int, np.ndarray]] = []
    for tx in range(int(low[0]), int(high[0]) + 1):
        for ty in range(int(low[1]), int(high[1]) + 1):
            shift = np.array([tx, ty], dtype=int)
            moved_xy = footprint + shift
            if any((int(x), int(y)) in columns for x, y in moved_xy):
                continue
            moved = cells + np.array([tx, ty, 0])
            contacts = sum(
                (int(x + dx), int(y + dy), int(z)) in occupied
                for x, y, z in moved
                for dx, dy in _SIDE_STEPS
            )
            if contacts == 0:
                continue
            span = np.maximum(cluster_max, moved_xy.max(axis=0)) - np.minimum(
                cluster_min, moved_xy.min(axis=0)
            )
            area = int((span[0] + 1) * (span[1] + 1))
            best.append((-contacts, area, moved))
    if not best:
        raise RuntimeError("no legal placement next to the cluster (cannot happen)")
    top = min((contacts, area) for contacts, area, _ in best)
    ties = [moved for contacts, area, moved in best if (contacts, area) == top]
    return ties[int(rng.integers(len(ties)))]


def random_formation(
    n_pieces: int, seed: int, flat: bool = False, letters: Sequence[str] | None = None
) -> Formation:
    """Return a seeded random formation of `n_pieces` pieces packed touching in one cluster.

    Every piece rests on the table in a random stable rest pose (only the flattest one when
    `flat`) with a random quarter-turn yaw; the formation gets a random yaw in [0, 360) degrees.
    The same arguments always give the same formation. Raises ValueError on bad arguments.
    """
    rng = np.random.default_rng(seed)
    order = _choose_letters(n_pieces, rng, letters)
    occupied: set[tuple[int, int, int]] = set()
    columns: set[tuple[int, int]] = set()
    placed: dict[str, np.ndarray] = {}
    for letter in order:
        cells = _place(_oriented_cells(letter, flat, rng), occupied, columns, rng)
        placed[letter] = cells
        occupied.update((int(x), int(y), int(z)) for x, y, z in cells)
        columns.update((int(x), int(y)) for x, y, _ in cells)
    corner = np.concatenate(list(placed.values())).min(axis=0)
    pieces = {letter: placed[letter] - corner for letter in LETTERS if letter in placed}
    yaw_deg = round(float(rng.uniform(0.0, 360.0)), 2) % 360.0
    name = f"random-{n_pieces}-s{seed}" + ("-flat" if flat else "")
    mode = "flattest rest poses" if flat else "random rest poses"
    draft = Formation(
        name=name,
        description=f"random cluster of {n_pieces} pieces ({' '.join(pieces)}), {mode}, "
        f"seed {seed}",
        layers=layers_from_cells(pieces),
        pieces=pieces,
        yaw_deg=yaw_deg,
    )
    # Round-trip through the validator: a generated formation is held to the file rules.
    return parse_formation(formation_to_toml(draft), "<generated>")
