"""Where a piece could lie unseen (`vision.occlusion.hidden_spots`): on frames whose depth is
worked out by hand (a camera straight above the table, a roof over part of it), and on a
rendered frame of a hidden piece."""

from __future__ import annotations

import numpy as np
from test_planning_helpers import CFG, HIDDEN_A, HIDDEN_A_LAST, S, blocks_cell, perceived

from soma_bt.behaviours.context import HIDING_REACH_M
from soma_bt.cell.frame import Frame
from soma_bt.vision.occlusion import SPOT_STEP, hidden_spots

HEIGHT_M = 0.7                     # the camera, straight above (0, 0.45) on the table
W, H, F = 640, 480, 500.0
ROOF = (-0.05, 0.05, 0.40, 0.50)   # x0, x1, y0, y1 of a roof 2 cubes above the table


def frame_over(roof: tuple[float, float, float, float] | None = None,
               roof_z_m: float = 2 * S) -> Frame:
    """The camera looking straight down: planar depth is the height above what each pixel's
    ray meets first, the table or a thin roof over `roof`."""
    k = np.array([[F, 0.0, W / 2], [0.0, F, H / 2], [0.0, 0.0, 1.0]])
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])       # optical z down, y towards -y
    pose[:3, 3] = [0.0, 0.45, HEIGHT_M]
    depth = np.full((H, W), HEIGHT_M, np.float32)
    if roof is not None:
        u, v = np.meshgrid(np.arange(W), np.arange(H))
        z = HEIGHT_M - roof_z_m
        x = (u - W / 2) / F * z
        y = 0.45 - (v - H / 2) / F * z
        under = (x >= roof[0]) & (x <= roof[1]) & (y >= roof[2]) & (y <= roof[3])
        depth[under] = z
    return Frame(np.zeros((H, W, 3), np.uint8), depth, k, pose)


def test_an_open_table_hides_nothing() -> None:
    assert len(hidden_spots(frame_over(), {}, S, np.array([[0.0, 0.45]]), 0.1)) == 0


def test_a_cube_fits_under_a_roof_and_nowhere_else() -> None:
    spots = hidden_spots(frame_over(ROOF), {}, S, np.array([[0.0, 0.45]]), 0.1)
    assert len(spots) > 0 and np.allclose(spots[:, 2], S / 2)
    # under the roof, about half a cube inside its edge: the ring of sample points reaches
    # 0.45 cube out, and the rays to its points pass under the roof a little further in
    x0, x1, y0, y1 = ROOF
    assert np.all((spots[:, 0] > x0 + 0.3 * S) & (spots[:, 0] < x1 - 0.3 * S))
    assert np.all((spots[:, 1] > y0 + 0.3 * S) & (spots[:, 1] < y1 - 0.3 * S))
    assert spots[:, 0].min() < x0 + 0.5 * S and spots[:, 1].max() > y1 - 0.5 * S
    assert np.any(np.linalg.norm(spots[:, :2] - [0.0, 0.45], axis=1) < SPOT_STEP * S)


def test_only_spots_within_reach_count() -> None:
    far = np.array([[0.2, 0.45]])                 # 15 cm from the roof's edge
    assert len(hidden_spots(frame_over(ROOF), {}, S, far, 0.1)) == 0
    near = hidden_spots(frame_over(ROOF), {}, S, far, 0.2)
    assert len(near) and np.all(np.linalg.norm(near[:, :2] - far, axis=1) <= 0.2 + 1e-9)


def test_nothing_hides_inside_a_perceived_cube() -> None:
    frame = frame_over(ROOF)
    free = hidden_spots(frame, {}, S, np.array([[0.0, 0.45]]), 0.1)
    held = hidden_spots(frame, {"V": np.array([[0.0, 0.45, S / 2]])}, S,
                        np.array([[0.0, 0.45]]), 0.1)
    assert len(held) < len(free)
    assert np.all(np.linalg.norm(held - [0.0, 0.45, S / 2], axis=1) >= 0.9 * S)


def test_no_reading_is_not_seeing_past() -> None:
    frame = frame_over()
    frame.depth_m[200:280, 280:360] = 0.0          # a hole in the depth image
    spots = hidden_spots(frame, {}, S, np.array([[0.0, 0.45]]), 0.1)
    # 80 px at 0.7 m span 11.2 cm on the table: the spots keep inside the hole's square
    assert len(spots) > 0 and np.all(np.abs(spots[:, :2] - [0.0, 0.45]) < 0.056)


def test_the_rendered_hidden_piece_lies_in_the_spots() -> None:
    """pure_push seven-e (`HIDDEN_A`): the camera sees nothing of A, under T. Every one of A's
    cubes on the table lies within a grid step of a spot, and no spot lies where the camera
    sees the table (30 cm away) or inside a seen piece."""
    cell = blocks_cell(CFG, HIDDEN_A)
    try:
        scene = perceived(cell)
        assert scene.piece("A") is None
        spots = scene.hidden_spots(HIDDEN_A_LAST[:, :2], HIDING_REACH_M)
        a = np.array(HIDDEN_A["A"][1])
        on_table = a[a[:, 2] < S]
        d = np.linalg.norm(on_table[:, None, :2] - spots[None, :, :2], axis=2).min(axis=1)
        assert np.all(d <= SPOT_STEP * S)
        # the spots stay around T and B, where A lies
        assert np.all(np.linalg.norm(spots[:, :2] - a[:, :2].mean(axis=0), axis=1) < 0.06)
        seen = np.vstack([p.pose.cube_centres_m for p in scene.pieces])
        assert np.linalg.norm(spots[:, None] - seen[None], axis=2).min() >= 0.9 * S
    finally:
        cell.close()
