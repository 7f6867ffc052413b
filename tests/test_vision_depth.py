"""vision.depth: the depth noise estimate and readings from behind a piece, on rendered frames
degraded as a real camera would (vision.degrade)."""

from __future__ import annotations

import numpy as np
import pytest
from test_planning_helpers import NARROW_CFG

from soma_bt.cell.config import CellConfig
from soma_bt.cell.frame import Frame
from soma_bt.soma.pieces import PIECES
from soma_bt.vision import evaluate as ev
from soma_bt.vision.degrade import depth_noise, misregister
from soma_bt.vision.depth import (
    DepthParams,
    depth_noise_m,
    drop_stray_depth,
    noise_tolerance_m,
    stray_readings,
)
from soma_bt.vision.scene import VisionParams, perceive
from soma_bt.vision.segmentation import segment

CFG = CellConfig()
CUBE = CFG.task.cube_size_m
NO_STRAY_CHECK = VisionParams(depth=DepthParams(low_fraction=-1.0))  # no point counts as low


@pytest.fixture(scope="module")
def scattered():
    """Seven flat pieces scattered over the former built-in workspace (11 cm inside the
    camera's view; at the wider default's edge, 5 cm inside, a flat A seen obliquely at
    x -0.23 m is fitted as tilted under one of six draws of 4 mm correlated depth noise),
    rendered."""
    return ev.build_scene(NARROW_CFG, "scattered", {"seed": 7, "n_pieces": 7, "flat": True})


def _areas(scene) -> dict[str, int]:
    return {p.letter: p.footprint.n_cells for p in scene.pieces}


def test_a_rendered_frame_is_left_as_it_is(scattered):
    seg = segment(scattered.frame.rgb)
    assert depth_noise_m(scattered.frame, seg) == pytest.approx(0.0, abs=1e-5)
    frame, dropped = drop_stray_depth(scattered.frame, seg, CUBE)
    assert frame is scattered.frame and dropped == 0
    scene = perceive(scattered.frame, CFG)
    assert scene.to_json()["depth"] == {"noise_m": 0.0, "stray_readings": 0}


@pytest.mark.parametrize(("sigma_m", "correlation_px"),
                         [(0.001, 0.0), (0.004, 0.0), (0.002, 3.0), (0.004, 3.0)])
def test_the_noise_estimate_reads_the_noise_added(scattered, sigma_m, correlation_px):
    # A real camera's noise is correlated over a few pixels: differences of neighbouring
    # readings read 2 mm correlated over 3 px as 0.3 mm.
    frame = depth_noise(scattered.frame, np.random.default_rng(1), sigma_m, correlation_px)
    assert depth_noise_m(frame, segment(frame.rgb)) == pytest.approx(sigma_m, rel=0.15)


def test_correlated_depth_noise_does_not_make_flat_pieces_tilted(scattered):
    frame = depth_noise(scattered.frame, np.random.default_rng(2), 0.004, correlation_px=3.0)
    scene = perceive(frame, CFG)
    assert len(scene.pieces) == 7 and scene.tilted == []


def test_depth_noise_does_not_make_flat_pieces_tilted(scattered):
    # At 4 mm of noise a fixed 3.75 mm tolerance left about a third of every piece's readings
    # unexplained, and every piece was taken for one standing on its edges.
    frame = depth_noise(scattered.frame, np.random.default_rng(2), 0.004)
    scene = perceive(frame, CFG)
    assert scene.depth_noise_m > 0.003
    assert len(scene.pieces) == 7 and scene.tilted == []
    assert noise_tolerance_m(0.00375, scene.depth_noise_m) > 0.00375


def test_misregistered_depth_does_not_widen_footprints(scattered):
    clean = _areas(perceive(scattered.frame, CFG))
    total = sum(clean.values())
    frame = misregister(scattered.frame, None, 2, 0)
    checked = perceive(frame, CFG)
    unchecked = perceive(frame, CFG, params=NO_STRAY_CHECK)
    growth = sum(_areas(checked).values()) - total
    unchecked_growth = sum(_areas(unchecked).values()) - total
    assert checked.stray_depth_readings > 100 and unchecked.stray_depth_readings == 0
    assert unchecked_growth > 0.03 * total          # readings of the table outside each piece
    assert abs(growth) < 0.3 * unchecked_growth


def test_stray_readings_are_low_points_with_nothing_of_the_piece_above():
    wall = np.array([[0.0, y, z] for y in np.linspace(0, 0.02, 21)
                     for z in np.linspace(0.0, CUBE, 26)])
    top = np.array([[x, y, CUBE] for x in np.linspace(-0.02, 0.0, 21)
                    for y in np.linspace(0, 0.02, 21)])
    behind = np.array([[0.012, y, 0.0005] for y in np.linspace(0, 0.02, 11)])
    high_flyer = np.array([[0.004, 0.01, 0.3 * CUBE]])
    points = np.concatenate([wall, top, behind, high_flyer])
    stray = stray_readings(points, CUBE)
    n = len(wall) + len(top)
    assert not stray[:n].any()                      # the wall's foot has the wall above it
    assert stray[n:n + len(behind)].all()           # on the table, nothing above
    assert not stray[-1]                        # higher than a quarter cube: left alone
    # Under depth noise the support search widens: 3 sigma of radius and rise.
    assert stray_readings(points, CUBE, noise_m=0.005)[n:n + len(behind)].sum() == 0


def _synthetic(beside_tower: bool) -> tuple[Frame, int]:
    """A top-down 120x120 frame of the table 0.5 m below with an L-coloured patch 3 mm above
    it (low, nothing of it higher: a wall foot or a reading from behind), and optionally a
    Z-coloured patch 75 mm high right beside it. Returns the frame and the patch's pixels."""
    rgb = np.full((120, 120, 3), 90, np.uint8)
    depth = np.full((120, 120), 0.5, np.float32)
    rgb[50:70, 40:60] = PIECES["L"].colour_rgb
    depth[50:70, 40:60] = 0.497
    if beside_tower:
        rgb[50:70, 60:80] = PIECES["Z"].colour_rgb
        depth[50:70, 60:80] = 0.425
    k = np.array([[600.0, 0.0, 60.0], [0.0, 600.0, 60.0], [0.0, 0.0, 1.0]])
    cam = np.diag([1.0, -1.0, -1.0, 1.0])
    cam[2, 3] = 0.5
    return Frame(rgb, depth, k, cam), 400


def test_a_low_patch_beside_a_taller_piece_keeps_its_readings_next_to_it():
    alone, n = _synthetic(beside_tower=False)
    _, dropped = drop_stray_depth(alone, segment(alone.rgb), CUBE)
    assert dropped == n                          # nothing above it: readings from behind
    beside, _ = _synthetic(beside_tower=True)
    out, dropped = drop_stray_depth(beside, segment(beside.rgb), CUBE)
    # The two columns next to the tower may be the foot of a wall it hides: kept.
    assert dropped == n - 2 * 20
    assert (out.depth_m[50:70, 58:60] > 0).all() and (out.depth_m[50:70, 40:58] == 0).all()
