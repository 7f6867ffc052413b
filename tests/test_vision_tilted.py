"""The free fit of a piece standing on its edges: the cubes it puts where they are, the scene
JSON and summary blocks that carry it, and no fit for a piece lying on a face."""

from dataclasses import replace

import numpy as np
import pytest
from test_planning_helpers import CFG, ON_EDGES_QUAT, on_edges_cell, perceived, yaw_quat

from soma_bt.vision.segmentation import segment
from soma_bt.vision.tilted import fit_tilted_pose


def _worst_match_m(a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance from a cube of either set to the nearest cube of the other."""
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return float(max(d.min(axis=0).max(), d.min(axis=1).max()))


@pytest.mark.parametrize("name", sorted(ON_EDGES_QUAT))
def test_a_piece_on_two_edges_is_fitted_to_its_true_cubes(name):
    letter = name[0]
    cell = on_edges_cell(CFG, letter, ON_EDGES_QUAT[name], (0.02, 0.44))
    try:
        true = cell.world.cube_centres(letter)
        assert np.ptp(true[:, 2]) > 0.015                      # it still stands on its edges
        scene = perceived(cell)
    finally:
        cell.close()
    assert scene.tilted == [letter]
    piece = scene.piece(letter)
    fit = piece.tilted_pose
    assert fit is not None and fit.explained > 0.9 > 0.5 > piece.pose.explained
    assert fit.rest_index is None and fit.base_level == 0
    assert _worst_match_m(fit.cube_centres_m, true) < 0.003
    assert _worst_match_m(piece.pose.cube_centres_m, true) > 0.01   # the face-lying pose is off
    assert piece.fitted_pose is fit
    assert np.allclose(piece.block()["cubes"], fit.cube_centres_m, atol=1e-6)
    data = next(p for p in scene.to_json()["pieces"] if p["piece"] == letter)
    assert data["tilted_fit"]["explained"] == round(fit.explained, 3)
    assert np.allclose(data["tilted_fit"]["cubes"], fit.cube_centres_m, atol=1e-5)


def test_a_piece_lying_on_a_face_gets_no_free_fit():
    cell = on_edges_cell(CFG, "L", yaw_quat(0.4), (0.02, 0.44))
    try:
        scene = perceived(cell)
    finally:
        cell.close()
    piece = scene.piece("L")
    assert scene.tilted == [] and piece.tilted_pose is None and piece.fitted_pose is piece.pose
    assert "tilted_fit" not in scene.to_json()["pieces"][0]


@pytest.fixture(scope="module")
def p_on_edges():
    """A frame of P standing on two edges, alone on the table, and the scene vision makes."""
    cell = on_edges_cell(CFG, "P", ON_EDGES_QUAT["P-hub"], (0.02, 0.44))
    try:
        frame = cell.capture()
        scene = perceived(cell)
    finally:
        cell.close()
    return frame, scene


def test_no_fit_is_kept_that_explains_less_than_the_face_lying_pose(p_on_edges):
    frame, scene = p_on_edges
    seg = segment(frame.rgb)
    pose = scene.piece("P").pose
    fit = fit_tilted_pose(frame, seg, "P", pose)
    assert fit is not None and fit.explained > 0.9
    # a face-lying pose that already explained everything leaves nothing for the fit to add
    assert fit_tilted_pose(frame, seg, "P", replace(pose, explained=1.0)) is None
    assert fit_tilted_pose(frame, seg, "V", pose) is None      # no V in the frame


def test_depth_holes_over_most_of_the_piece_leave_the_fit_its_scale(p_on_edges):
    # A structured-light camera reads nothing (0) on many of a piece's pixels: the fit's
    # pixel scale comes from the readings, not from a median the holes drag to 0.
    frame, scene = p_on_edges
    seg = segment(frame.rgb)
    rows, cols = np.nonzero(seg.pieces["P"].mask)
    holes = (rows + cols) % 3 != 0                     # two pixels in three read nothing
    depth = frame.depth_m.copy()
    depth[rows[holes], cols[holes]] = 0.0
    fit = fit_tilted_pose(replace(frame, depth_m=depth), seg, "P", scene.piece("P").pose)
    assert fit is not None and fit.explained > 0.9
