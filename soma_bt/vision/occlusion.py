"""Where on the table a piece could lie that the camera does not see.

A piece the camera saw before and misses now may lie hidden: under another piece's overhang,
or in the shadow of a tall stack (pure_push seven-e: pushes drove A under a T perched on B,
and the camera saw nothing of it for four looks). The pieces it saw beside that spot are not
isolated from it, though the scene says they are.

`hidden_spots` asks the depth image: a cube on the table whose every point lies behind what
the camera saw (no reading further than it along its ray) could be there unseen; a cube with
one point the camera saw past (the table, or a piece, behind it) cannot. The test samples the
cube's inscribed upright cylinder, which a cube lying on a face contains at any yaw, so a spot
that fails it holds no such cube however turned. (A hidden piece lies on the table with a
face down: one standing on its edges under another is not looked for.) Spots inside a
perceived cube are taken: nothing hides in a piece.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from soma_bt.cell.frame import Frame
from soma_bt.vision.depth import noise_tolerance_m

SPOT_STEP = 0.2          # spots lie on a grid of this x cube
RING_FRACTION = 0.45     # the sample points: the axis and a ring this x cube from it (inside
RING_POINTS = 8          # the inscribed cylinder's 0.5), this many on the ring, at these
HEIGHTS = (0.1, 0.5, 0.9)  # heights x cube above the table
SEEN_PAST_M = 0.004      # a reading this much further than a point saw past it (the frame's
                         # depth noise widens it: `noise_tolerance_m`)
SOLID_FRACTION = 0.9     # a spot closer than this x cube to a perceived cube's centre is in it


def hidden_spots(frame: Frame, cubes_m: Mapping[str, np.ndarray], size_m: float,
                 near_xy_m: np.ndarray, reach_m: float, *, table_z_m: float = 0.0,
                 depth_noise_m: float = 0.0) -> np.ndarray:
    """Centres (K, 3) of the spots on the table, within `reach_m` of any of the points
    `near_xy_m` (N, 2) (a missing piece's last seen cubes), where a cube of edge `size_m`
    could lie on a face without the camera seeing any of it: every sample point of its
    inscribed upright cylinder projects into the image onto a reading no further than itself
    (or onto no reading, or outside the image), and it is not inside one of the perceived
    cubes `cubes_m` (letter -> (M, 3) centres). Empty when nothing could hide there."""
    near = np.asarray(near_xy_m, float).reshape(-1, 2)
    if not len(near) or size_m <= 0.0 or reach_m <= 0.0:
        return np.zeros((0, 3))
    step = SPOT_STEP * size_m
    lo, hi = near.min(axis=0) - reach_m, near.max(axis=0) + reach_m
    xs = np.arange(lo[0], hi[0] + 1e-9, step)
    ys = np.arange(lo[1], hi[1] + 1e-9, step)
    xy = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    xy = xy[np.linalg.norm(xy[:, None] - near[None], axis=2).min(axis=1) <= reach_m]
    spots = np.column_stack([xy, np.full(len(xy), table_z_m + size_m / 2.0)])
    solid = [np.asarray(c, float).reshape(-1, 3) for c in cubes_m.values()]
    if solid and len(spots):
        seen = np.vstack(solid)
        inside = np.linalg.norm(spots[:, None] - seen[None], axis=2).min(axis=1)
        spots = spots[inside >= SOLID_FRACTION * size_m]
    if not len(spots):
        return spots
    turns = 2.0 * np.pi * np.arange(RING_POINTS) / RING_POINTS
    ring = np.vstack([[0.0, 0.0], RING_FRACTION * size_m * np.column_stack([np.cos(turns),
                                                                           np.sin(turns)])])
    offsets = np.array([[x, y, (h - 0.5) * size_m] for h in HEIGHTS for x, y in ring])
    points = (spots[:, None] + offsets[None]).reshape(-1, 3)
    cam = frame.camera_points(points)
    depth = np.asarray(frame.depth_m)
    h, w = depth.shape
    ahead = cam[:, 2] > 1e-6
    uv = np.full((len(points), 2), -1, int)
    uv[ahead] = np.rint(frame.pixels(cam[ahead])).astype(int)
    in_image = ahead & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    reading = np.zeros(len(points))
    reading[in_image] = depth[uv[in_image, 1], uv[in_image, 0]]
    tol = noise_tolerance_m(SEEN_PAST_M, depth_noise_m)
    with np.errstate(invalid="ignore"):
        seen_past = in_image & np.isfinite(reading) & (reading > 0) & (reading > cam[:, 2] + tol)
    return spots[~seen_past.reshape(len(spots), -1).any(axis=1)]
