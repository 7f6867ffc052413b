"""Soma pieces: shapes, rotations, congruence, rest poses and support."""

from __future__ import annotations

import itertools
import subprocess
import sys

import numpy as np
import pytest

from soma_bt.soma.pieces import (
    LETTERS,
    PIECES,
    ROTATIONS,
    YAW_TURNS,
    com_supported,
    congruence_key,
    find_placement,
    flat_rest_pose,
    identify,
    mirrored,
    normalised,
    rest_pose_of,
    rest_poses,
)


def _cell_set(cells: np.ndarray) -> set[tuple[int, int, int]]:
    return {tuple(int(v) for v in c) for c in cells}


def _yaw_equivalent(a: np.ndarray, b: np.ndarray) -> bool:
    return any(normalised(a @ turn.T) == normalised(b) for turn in YAW_TURNS)


def test_twenty_seven_cubes_v_has_three() -> None:
    assert sum(piece.n_cubes for piece in PIECES.values()) == 27
    assert PIECES["V"].n_cubes == 3
    assert all(PIECES[letter].n_cubes == 4 for letter in "LTZABP")
    assert tuple(PIECES) == LETTERS == ("V", "L", "T", "Z", "A", "B", "P")


def test_seven_distinct_shapes() -> None:
    keys = {congruence_key(PIECES[letter].cells) for letter in LETTERS}
    assert len(keys) == 7
    for a, b in itertools.permutations(LETTERS, 2):
        assert find_placement(a, PIECES[b].cells) is None, (a, b)


def test_each_piece_identifies_as_itself() -> None:
    for letter in LETTERS:
        assert identify(PIECES[letter].cells) == letter
    assert identify([(0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1, 0)]) is None  # a square


def test_a_and_b_are_mirror_images_and_never_match() -> None:
    assert find_placement("B", PIECES["A"].cells) is None
    assert find_placement("A", PIECES["B"].cells) is None
    assert identify(mirrored(PIECES["A"].cells)) == "B"
    assert identify(mirrored(PIECES["B"].cells)) == "A"
    for rot in ROTATIONS:
        assert identify(PIECES["A"].cells @ rot.T) == "A"
        assert identify(PIECES["B"].cells @ rot.T) == "B"


def test_other_pieces_are_their_own_mirror_image() -> None:
    for letter in "VLTZP":
        assert identify(mirrored(PIECES[letter].cells)) == letter


def test_rotations_are_the_24_proper_cube_rotations() -> None:
    assert ROTATIONS.shape == (24, 3, 3)
    assert np.issubdtype(ROTATIONS.dtype, np.integer)
    assert len({r.tobytes() for r in ROTATIONS}) == 24
    for rot in ROTATIONS:
        assert round(np.linalg.det(rot)) == 1
        np.testing.assert_array_equal(rot @ rot.T, np.eye(3, dtype=int))
    np.testing.assert_array_equal(ROTATIONS[0], np.eye(3, dtype=int))
    # closed under composition: a group
    keys = {r.tobytes() for r in ROTATIONS}
    for a, b in itertools.product(ROTATIONS, repeat=2):
        assert (a @ b).astype(ROTATIONS.dtype).tobytes() in keys


def test_rotations_are_read_only() -> None:
    with pytest.raises(ValueError):
        ROTATIONS[0, 0, 0] = 5
    with pytest.raises(ValueError):
        PIECES["L"].cells[0, 0] = 9


def test_normalised_is_translation_and_order_invariant() -> None:
    cells = np.array([(3, 5, 1), (2, 5, 1), (2, 6, 2)])
    key = normalised(cells)
    assert key == ((0, 0, 0), (0, 1, 1), (1, 0, 0))
    assert normalised(cells[::-1] + np.array([-7, 4, 10])) == key
    assert normalised(cells + np.array([1, 0, 0])) == key
    assert normalised(np.array([(0, 0, 0), (0, 0, 1)])) != normalised([(0, 0, 0), (1, 0, 0)])


@pytest.mark.parametrize("letter", LETTERS)
def test_find_placement_recovers_rotation_and_translation(letter: str) -> None:
    rng = np.random.default_rng(7)
    canonical = PIECES[letter].cells
    for index in range(24):
        rot = ROTATIONS[index]
        shift = rng.integers(-5, 6, size=3)
        target = canonical @ rot.T + shift
        shuffled = target[rng.permutation(len(target))]
        placement = find_placement(letter, shuffled)
        assert placement is not None
        found_rot, found_t = placement
        assert round(np.linalg.det(found_rot)) == 1
        assert _cell_set(canonical @ found_rot.T + found_t) == _cell_set(target)


def test_find_placement_rejects_wrong_count_and_duplicates() -> None:
    cells = PIECES["L"].cells
    assert find_placement("L", cells[:3]) is None
    assert find_placement("L", np.vstack([cells, [[5, 5, 5]]])) is None
    assert find_placement("V", np.array([(0, 0, 0), (0, 0, 0), (1, 0, 0)])) is None
    with pytest.raises(KeyError):
        find_placement("Q", cells)


def test_com_supported_strict_inside_hull() -> None:
    pair = [(0, 0, 0), (1, 0, 0)]
    assert com_supported(pair, pair)
    assert not com_supported(pair, [(0, 0, 0)])  # centroid exactly on the edge
    assert not com_supported([(0, 0, 0), (1, 0, 0), (2, 0, 0)], [(0, 0, 0)])
    assert not com_supported(pair, np.zeros((0, 3), dtype=int))
    # the convex hull, not the union of squares: diagonal squares bridge the gap
    assert com_supported([(1, 0, 1), (0, 0, 0)], [(0, 0, 0), (1, 1, 0)])
    assert not com_supported([(2, 0, 1), (2, 0, 0)], [(0, 0, 0), (1, 1, 0)])


@pytest.mark.parametrize("letter", LETTERS)
def test_rest_poses_are_stable_and_consistent(letter: str) -> None:
    poses = rest_poses(letter)
    assert poses
    for index, pose in enumerate(poses):
        cells = pose.cells
        assert pose.letter == letter and pose.index == index
        assert round(np.linalg.det(pose.rotation)) == 1
        rotated = PIECES[letter].cells @ pose.rotation.T
        assert normalised(rotated) == normalised(cells)
        assert cells[:, 2].min() == 0
        support = cells[cells[:, 2] == 0]
        assert pose.n_support_cells == len(support)
        assert pose.height_cells == cells[:, 2].max() + 1
        assert pose.height_cells in (1, 2, 3)
        assert com_supported(cells, support)
        assert rest_pose_of(letter, cells) is pose


@pytest.mark.parametrize("letter", LETTERS)
def test_rest_poses_are_distinct_up_to_yaw(letter: str) -> None:
    poses = rest_poses(letter)
    for a, b in itertools.combinations(poses, 2):
        assert not _yaw_equivalent(a.cells, b.cells), (a.index, b.index)


@pytest.mark.parametrize("letter", LETTERS)
def test_rest_poses_cover_every_stable_orientation(letter: str) -> None:
    poses = rest_poses(letter)
    for rot in ROTATIONS:
        cells = PIECES[letter].cells @ rot.T
        cells = cells - cells.min(axis=0)
        stable = com_supported(cells, cells[cells[:, 2] == 0])
        matches = [p for p in poses if _yaw_equivalent(cells, p.cells)]
        assert len(matches) == (1 if stable else 0)


def test_flat_rest_pose_first() -> None:
    for letter in LETTERS:
        poses = rest_poses(letter)
        assert flat_rest_pose(letter) is poses[0]
        assert poses[0].n_support_cells == max(p.n_support_cells for p in poses)
        assert [p.n_support_cells for p in poses] == sorted(
            (p.n_support_cells for p in poses), reverse=True
        )
    for letter in "VLTZ":
        pose = flat_rest_pose(letter)
        assert pose.n_support_cells == PIECES[letter].n_cubes and pose.height_cells == 1
        np.testing.assert_array_equal(pose.rotation, np.eye(3, dtype=int))
    for letter in "ABP":
        pose = flat_rest_pose(letter)
        assert pose.n_support_cells == 3 and pose.height_cells == 2


def test_rest_pose_counts() -> None:
    counts = {letter: len(rest_poses(letter)) for letter in LETTERS}
    assert counts == {"V": 3, "L": 5, "T": 4, "Z": 3, "A": 2, "B": 2, "P": 2}


def test_unstable_orientation_is_not_a_rest_pose() -> None:
    # L lying with its long arm raised on the short arm: centre of mass beyond the one cell
    cells = np.array([(0, 0, 0), (0, 0, 1), (1, 0, 1), (2, 0, 1)])
    assert identify(cells) == "L"
    assert rest_pose_of("L", cells) is None


def test_import_loads_no_simulator_vision_or_recording() -> None:
    # The pieces are plain data: tools that only read formations must not pay for pybullet,
    # OpenCV or rerun (how long an import takes is a benchmark's business, not a test's).
    heavy = ("pybullet", "cv2", "rerun", "py_trees")
    code = (f"import sys, soma_bt.soma.pieces; "
            f"print(' '.join(m for m in {heavy!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
