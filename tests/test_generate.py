"""Seeded random formations: valid, one connected cluster, on the table, deterministic."""

from __future__ import annotations

import numpy as np
import pytest

from soma_bt.soma.formation import (
    Formation,
    formation_to_toml,
    parse_formation,
    validate_pieces,
)
from soma_bt.soma.generate import random_formation
from soma_bt.soma.pieces import LETTERS, PIECES, find_placement, flat_rest_pose, rest_pose_of

CASES = [(n, seed, flat) for n in range(1, 8) for seed in range(15) for flat in (False, True)]


def _connected(formation: Formation) -> bool:
    """Breadth-first search over the face adjacency of every cube, across pieces."""
    cells = {tuple(int(v) for v in c) for cs in formation.pieces.values() for c in cs}
    start = next(iter(cells))
    seen, frontier = {start}, [start]
    while frontier:
        x, y, z = frontier.pop()
        for dx, dy, dz in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
            neighbour = (x + dx, y + dy, z + dz)
            if neighbour in cells and neighbour not in seen:
                seen.add(neighbour)
                frontier.append(neighbour)
    return seen == cells


def test_case_count_is_large() -> None:
    assert len(CASES) >= 200


@pytest.mark.parametrize(("n", "seed", "flat"), CASES)
def test_random_formation_is_valid_connected_and_on_the_table(
    n: int, seed: int, flat: bool
) -> None:
    formation = random_formation(n, seed, flat=flat)
    assert formation.n_pieces == n
    assert formation.source == "<generated>"
    assert formation.name == f"random-{n}-s{seed}" + ("-flat" if flat else "")
    assert 0.0 <= formation.yaw_deg < 360.0
    # the validator accepts it, also read back from its TOML text
    assert validate_pieces(formation.pieces, "gen") == []
    again = parse_formation(formation_to_toml(formation), "gen")
    assert again.layers == formation.layers
    assert _connected(formation)
    owner: dict[tuple[int, int], str] = {}
    for letter, cells in formation.pieces.items():
        assert find_placement(letter, cells) is not None
        assert len(cells) == PIECES[letter].n_cubes
        assert cells[:, 2].min() == 0  # rests on the table
        pose = rest_pose_of(letter, cells)
        assert pose is not None
        if flat:
            assert pose is flat_rest_pose(letter)
        for x, y, _ in cells.tolist():
            # no stacking: a column of cells belongs to one piece only
            assert owner.setdefault((x, y), letter) == letter


def test_deterministic_per_seed() -> None:
    for n, flat in ((7, False), (4, True), (3, False)):
        a = random_formation(n, 42, flat=flat)
        b = random_formation(n, 42, flat=flat)
        assert a.layers == b.layers and a.yaw_deg == b.yaw_deg and a.name == b.name
        for letter in a.pieces:
            np.testing.assert_array_equal(a.pieces[letter], b.pieces[letter])


def test_different_across_seeds() -> None:
    for n, flat in ((7, False), (7, True), (4, False)):
        layouts = {tuple(random_formation(n, seed, flat=flat).layers) for seed in range(40)}
        assert len(layouts) >= 35
        yaws = {random_formation(n, seed, flat=flat).yaw_deg for seed in range(40)}
        assert len(yaws) >= 35


def test_subsets_vary_and_letters_are_honoured() -> None:
    subsets = {tuple(random_formation(3, seed).letters) for seed in range(30)}
    assert len(subsets) >= 10
    formation = random_formation(3, 5, letters=["Z", "A", "B"])
    assert formation.letters == ["Z", "A", "B"]
    assert random_formation(7, 1).letters == list(LETTERS)


@pytest.mark.parametrize(
    ("n", "letters"),
    [(0, None), (8, None), (2, ["V"]), (1, ["Q"]), (2, ["V", "V"])],
)
def test_bad_arguments_are_refused(n: int, letters: list[str] | None) -> None:
    with pytest.raises(ValueError):
        random_formation(n, 0, letters=letters)


def test_clusters_are_compact() -> None:
    for seed in range(30):
        formation = random_formation(7, seed, flat=True)
        footprint = np.concatenate(list(formation.pieces.values()))
        footprint = footprint[footprint[:, 2] == 0][:, :2]
        extent = footprint.max(axis=0) - footprint.min(axis=0) + 1
        # 24 footprint cells; a loose chain of seven pieces would need far more room
        assert extent[0] * extent[1] <= 2.5 * len(footprint)


def test_non_flat_mode_uses_other_rest_poses() -> None:
    poses = {
        rest_pose_of(letter, cells).index
        for seed in range(20)
        for letter, cells in random_formation(7, seed).pieces.items()
    }
    assert len(poses) >= 3 and max(poses) >= 2
