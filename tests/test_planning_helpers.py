"""Shared set-up for the planning tests (scenes come from rendered frames through `perceive`)
and the perceived pieces the planners read."""

import math
from pathlib import Path

import numpy as np
import pytest

from soma_bt.bench.campaign import LEGACY_CELL
from soma_bt.cell.config import CellConfig, load_cell_config
from soma_bt.cell.sim.cell import SimCell
from soma_bt.planning.virtual_world import (
    PerceivedPiece,
    perceived_pieces,
)
from soma_bt.soma.distance import CUBE_CORNERS, isolated, pairwise_distances
from soma_bt.soma.formation import load_formation
from soma_bt.soma.pieces import PIECES
from soma_bt.transforms import matrix_from_quaternion
from soma_bt.vision.scene import perceive

CFG = CellConfig()
S = CFG.task.cube_size_m
# The built-in cell before the wider workspace: its bin stands in the camera's view, 7.5 cm
# from a workspace that keeps 11 cm from the view's edge.
NARROW_CFG = load_cell_config(Path(__file__).parents[1] / LEGACY_CELL)


def yaw_quat(yaw_rad: float) -> np.ndarray:
    """Quaternion [x, y, z, w] of a turn about z."""
    return np.array([0.0, 0.0, math.sin(yaw_rad / 2), math.cos(yaw_rad / 2)])


def cell_with(cfg: CellConfig, placements: list[tuple[str, float, float, float]],
              seed: int = 0) -> SimCell:
    """A simulated cell with flat pieces placed at (letter, x, y, yaw) (set-up only)."""
    cell = SimCell(cfg, None, seed=seed)
    for letter, x, y, yaw in placements:
        cell.world.add_piece(letter, np.array([x, y, S / 2]), yaw_quat(yaw))
    cell.world.settle(1.0)
    return cell


ON_EDGES_QUAT = {
    "P-hub": np.array([0.514483, -0.484709, 0.707048, -0.021179]),
    "P-side": np.array([0.856939, 0.345277, 0.354901, -0.143122]),
    "B": np.array([-0.440961, 0.811869, 0.182624, 0.336259]),
}
"""Pieces left standing on two cube edges by campaign runs (c007004, gap 0): P with its hub's
neighbours down on random-7-s59, P with a raised neighbour on random-7-s81, B on
random-7-s81."""


def on_edges_cell(cfg: CellConfig, letter: str, quat_xyzw: np.ndarray, xy: tuple[float, float],
                  seed: int = 0) -> SimCell:
    """A simulated cell with one piece in a given (tilted) attitude, its centre of mass over
    (x, y), its lowest corner on the table, settled (set-up only)."""
    cell = SimCell(cfg, None, seed=seed)
    pitch = S + 0.0005
    rot = matrix_from_quaternion(quat_xyzw)
    offsets = (PIECES[letter].cells * pitch) @ rot.T
    corners = CUBE_CORNERS * S / 2
    lowest = float((offsets[:, None, :] + corners @ rot.T)[..., 2].min())
    origin = np.array([*(np.asarray(xy) - offsets[:, :2].mean(axis=0)), 1e-4 - lowest])
    cell.world.add_piece(letter, origin, np.asarray(quat_xyzw, float), pitch_m=pitch)
    cell.world.settle(1.0)
    return cell


def blocks_cell(cfg: CellConfig, blocks: dict[str, tuple[list[float], list[list[float]]]],
                seed: int = 0, settle_s: float = 0.5) -> SimCell:
    """A simulated cell with pieces placed as a run summary's true BLOCKs left them: letter ->
    (quaternion [x, y, z, w], cube centres), the cube pitch taken from the centres; settled
    (set-up only)."""
    cell = SimCell(cfg, None, seed=seed)
    for letter, (quat, cubes) in blocks.items():
        c, q = np.array(cubes, float), np.array(quat, float)
        d = np.linalg.norm(c[:, None] - c[None], axis=2)
        pitch = float(d[d > 1e-6].min())
        origin = c.mean(axis=0) - matrix_from_quaternion(q) @ (PIECES[letter].cells
                                                              * pitch).mean(axis=0)
        cell.world.add_piece(letter, origin, q, pitch)
    cell.world.settle(settle_s)
    return cell


# pure_push seven-e on the wider workspace (gap 0, numpy on its AVX-512 paths, at 1f77e43):
# the true state as the gripper closed on P. A lies hidden under T, which stands on its stem
# on B; P and Z, isolated by what the camera sees, lie 19.7 and 15.5 mm from A. A's last seen
# cubes (perceived four looks earlier, before pushes drove it under T) are HIDDEN_A_LAST.
HIDDEN_A = {
    "T": ([-0.594847, -0.382405, 0.38225, 0.594818],
          [[-0.11202, 0.35678, 0.06297], [-0.10143, 0.37997, 0.06297],
           [-0.09084, 0.40317, 0.06298], [-0.10143, 0.37998, 0.03747]]),
    "Z": ([0.0, 0.0, -0.024713, 0.999695],
          [[-0.23154, 0.34036, 0.01249], [-0.20607, 0.3391, 0.01249],
           [-0.20481, 0.36457, 0.01249], [-0.17934, 0.36331, 0.01249]]),
    "A": ([-0.000318, 9e-06, -0.806912, 0.590672],
          [[-0.12831, 0.38714, 0.01248], [-0.13601, 0.36284, 0.01249],
           [-0.11171, 0.35513, 0.01248], [-0.11169, 0.35514, 0.03798]]),
    "B": ([0.685771, -0.172455, -0.685697, -0.172617],
          [[-0.08995, 0.40306, 0.03799], [-0.08994, 0.40307, 0.01249],
           [-0.10201, 0.3806, 0.01248], [-0.11241, 0.41513, 0.03799]]),
    "P": ([0.673508, 0.215372, -0.673487, 0.215447],
          [[-0.13728, 0.31105, 0.03799], [-0.13727, 0.31104, 0.01249],
           [-0.12248, 0.29028, 0.01249], [-0.15804, 0.29624, 0.01249]]),
}
HIDDEN_A_LAST = np.array([[-0.097, 0.442, 0.012], [-0.11, 0.42, 0.012], [-0.088, 0.408, 0.013],
                          [-0.088, 0.408, 0.038]])


def formation_cell(name: str, cfg: CellConfig = CFG, seed: int = 0) -> SimCell:
    """A simulated cell with a shipped formation."""
    return SimCell(cfg, load_formation(name), seed=seed)


def perceived(cell: SimCell, cfg: CellConfig = CFG):
    """The scene vision perceives in a frame rendered at the cell's current pose."""
    return perceive(cell.capture(), cfg)


def true_outcome(cell: SimCell, cfg: CellConfig = CFG) -> tuple[float, list[str], list[str]]:
    """Evaluation only: true minimum gap, isolated pieces and lost pieces."""
    geoms = cell.world.geometries()
    lost = cell.world.lost_pieces()
    d = pairwise_distances([g for g in geoms if g.letter not in lost])
    return (min(d.values()) if d else math.inf,
            isolated([g for g in geoms if g.letter not in lost], cfg.task.clearance_m), lost)


def test_perceived_piece_geometry_follows_its_pose():
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    pc = PerceivedPiece("L", np.array([0.0, 0.4, S / 2]), rot, S)
    assert pc.cubes_m.shape == (4, 3)
    assert pc.top_m() == pytest.approx(S)
    moved = pc.translated(np.array([0.01, 0.0]))
    assert np.allclose(moved.cubes_m - pc.cubes_m, [0.01, 0.0, 0.0])
    turned = pc.turned(math.pi / 2)
    assert np.allclose(turned.centroid_m, pc.centroid_m)
    assert len(pc.cube_polygons_xy()) == 4


def test_scene_adapter_reads_what_vision_perceived():
    cell = formation_cell("three-a")
    try:
        scene = perceived(cell)
        pieces = perceived_pieces(scene)
        assert sorted(pc.letter for pc in pieces) == ["L", "T", "V"]
        truth = {g.letter: g.centres_m.mean(axis=0) for g in cell.world.geometries()}
        for pc in pieces:      # evaluation only: vision's poses are close to the truth
            assert np.linalg.norm(pc.centroid_m - truth[pc.letter]) < 0.004
    finally:
        cell.close()
