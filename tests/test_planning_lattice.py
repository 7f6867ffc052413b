"""Lattice refinement: a packed group's perceived poses snapped onto their common cube lattice."""

import math

import numpy as np
from test_planning_helpers import CFG, formation_cell, perceived

from soma_bt.planning.lattice import formation_yaw, piece_yaw, snap_to_lattice
from soma_bt.planning.virtual_world import PerceivedPiece, perceived_pieces
from soma_bt.soma.formation import load_formation, piece_poses_world
from soma_bt.soma.pieces import PIECES
from soma_bt.transforms import rot_z

S = CFG.task.cube_size_m
PITCH = S + 0.0005


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _formation_pieces(name: str, yaw_deg: float) -> list[PerceivedPiece]:
    poses = piece_poses_world(load_formation(name), S, (0.02, 0.45), math.radians(yaw_deg))
    return [PerceivedPiece(k, pos, _quat_matrix(q), S, pitch_m=PITCH)
            for k, (pos, q) in sorted(poses.items())]


def _max_cube_error(a: list[PerceivedPiece], b: list[PerceivedPiece]) -> float:
    return max(float(np.abs(x.cubes_m - y.cubes_m).max()) for x, y in zip(a, b, strict=True))


def test_noisy_poses_of_a_packed_formation_snap_back_onto_the_lattice():
    truth = _formation_pieces("seven-b", 23.0)
    rng = np.random.default_rng(3)
    noisy = [pc.translated(rng.normal(0, 0.0005, 2)).turned(float(rng.normal(0, 0.005)))
             for pc in truth]
    assert _max_cube_error(noisy, truth) > 0.0008
    refined, report = snap_to_lattice(noisy, PITCH)
    assert report.snapped == [sorted(pc.letter for pc in truth)]
    # every piece's errors average out over the 27 cubes: well below the perception noise
    assert _max_cube_error(refined, truth) < 0.0004
    # one yaw for the whole group, the mean of the noisy ones
    yaws = [piece_yaw(pc.rotation) for pc in refined]
    assert max(yaws) - min(yaws) < 1e-9
    assert abs(formation_yaw(refined) - math.radians(23.0)) < 0.004


def test_pieces_at_different_angles_are_left_as_perceived():
    truth = _formation_pieces("three-a", 0.0)
    turned = [truth[0].turned(math.radians(10.0))] + truth[1:]
    refined, report = snap_to_lattice(turned, PITCH)
    assert report.snapped == []
    assert report.skipped and "yaws differ" in report.skipped[0][1]
    assert _max_cube_error(refined, turned) < 1e-12


def test_a_piece_off_the_lattice_leaves_its_group_alone():
    truth = _formation_pieces("three-a", 0.0)
    # slide one piece 4 mm along a lattice axis's diagonal: still touching, off the lattice
    shifted = [truth[0].translated(np.array([0.0028, 0.0028]))] + truth[1:]
    refined, report = snap_to_lattice(shifted, PITCH)
    assert report.snapped == []
    assert "off the lattice" in report.skipped[0][1]
    assert _max_cube_error(refined, shifted) < 1e-12


def test_isolated_pieces_are_untouched():
    a = PerceivedPiece("V", np.array([0.0, 0.4, S / 2]), rot_z(0.3), S, pitch_m=PITCH)
    b = PerceivedPiece("L", np.array([0.15, 0.5, S / 2]), rot_z(0.31), S, pitch_m=PITCH)
    refined, report = snap_to_lattice([a, b], PITCH)
    assert report.snapped == [] and report.skipped == []
    assert _max_cube_error(refined, [a, b]) < 1e-12


def test_rendered_formation_is_refined_to_a_tenth_of_a_millimetre():
    """From a rendered frame through vision: the refined cubes lie within 0.2 mm of the
    simulator's true cubes (evaluation only), the perceived ones are several times worse."""
    cell = formation_cell("four-a")
    try:
        pieces = [pc.with_pitch(PITCH) for pc in perceived_pieces(perceived(cell))]
        refined, report = snap_to_lattice(pieces, PITCH)
        assert len(report.snapped) == 1 and len(report.snapped[0]) == 4

        def worst(pcs: list[PerceivedPiece]) -> float:
            out = 0.0
            for pc in pcs:
                t = cell.world.cube_centres(pc.letter)
                d = np.linalg.norm(pc.cubes_m[:, None, :] - t[None], axis=2)
                out = max(out, float(d.min(axis=1).max()))
            return out

        assert worst(refined) < 0.0002
        assert worst(pieces) > 2 * worst(refined)
        assert all(len(PIECES[pc.letter].cells) == len(pc.cubes_m) for pc in refined)
    finally:
        cell.close()
