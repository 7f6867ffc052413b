"""Depth readings a real camera gets wrong: the noise level, and readings from behind a piece.

A rendered frame's depth is exact and registered to colour to the pixel. A real RGB-D camera
(the paper's SR305) is neither: its depth is noisy, it is registered to colour only to a pixel
or two, and across a silhouette it mixes the near and the far surface ("flying pixels"). So a
pixel coloured as a piece can carry the depth of the table behind it. Deprojected, that reading
lands on the table up to a cube's height x tan(view angle) outside the piece (14 mm at the
image border), widens its footprint and shrinks its gaps to its neighbours.

- `depth_noise_m`: the depth noise, measured on the table around the pieces (robust standard
  deviation of the readings about the table's plane). The tolerances that say whether a pose
  explains a piece's depth widen with it (`vision.poses`, `vision.tilted`).
- `stray_readings`: which of a piece's points are readings from behind it. A point the camera
  saw low on a piece (below a quarter of a cube above the table) is the foot of a wall, and
  the wall rises above it at the same place; a reading from behind the silhouette lies on the
  table with nothing of the piece above it, unless another, nearer piece beside it in the
  image may hide the rest of the wall (a piece next to a taller one). Flying pixels that land
  higher are left alone: they lie within 3/4 of a cube's height x tan(view angle) of it.
- `drop_stray_depth`: the frame with those readings removed (depth 0, no reading), which the
  rest of vision already treats as a hole.

On rendered frames both are no-ops: the noise is far below every tolerance and no reading lies
behind a piece (checked over the vision benchmark's scenes and the campaign's runs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from soma_bt.cell.frame import Frame
from soma_bt.soma.pieces import LETTERS
from soma_bt.vision.raster import mask_points
from soma_bt.vision.segmentation import PieceMask, Segmentation

MAD_TO_SIGMA = 1.4826  # standard deviation of a normal distribution per median absolute deviation
EXPLAINED_SIGMAS = 2.5  # a depth tolerance spans at least this many noise sigmas (98.8 % inside)


@dataclass(frozen=True)
class DepthParams:
    """`window_pad_px`, `row_step`: the table is sampled this far around the pieces' bounding
    box, on every row_step-th row;
    `table_band_m`: readings within this of the table's median height count as table;
    `min_readings`: fewer table readings than this give no noise estimate (0);
    `low_fraction`: a piece's point lower than this x cube above the table needs support;
    `support_radius_m`, `support_rise_m`: support is a point of the same piece at least the rise
    higher within the radius (top-down); both widen to `support_sigmas` x the depth noise;
    `occluder_fraction`: another piece this many cubes nearer, within 2 px in the image, may
    hide the wall above a low point, which is then kept (as `vision.poses` treats occluders)."""

    window_pad_px: int = 40
    row_step: int = 4
    table_band_m: float = 0.010
    min_readings: int = 200
    low_fraction: float = 0.25
    support_radius_m: float = 0.003
    support_rise_m: float = 0.002
    support_sigmas: float = 3.0
    occluder_fraction: float = 0.4


def depth_noise_m(frame: Frame, seg: Segmentation, params: DepthParams | None = None) -> float:
    """Robust standard deviation (m) of the depth readings on the table around the pieces (on
    every `row_step`-th row): of their heights about the plane fitted to the readings near the
    table's median height, so a table off z = 0 or tilted against the camera measures alike;
    0.0 when too few are seen. (Differences of neighbouring readings, used before, read a real
    camera's noise, which is correlated over a few pixels, several times too low: 0.3 mm for 2
    mm correlated over 3 px.)"""
    params = DepthParams() if params is None else params
    if not seg.pieces:
        return 0.0
    boxes = np.array([p.bbox for p in seg.pieces.values()])
    h, w = frame.depth_m.shape
    pad = params.window_pad_px
    x0, y0 = max(int(boxes[:, 0].min()) - pad, 0), max(int(boxes[:, 1].min()) - pad, 0)
    x1 = min(int((boxes[:, 0] + boxes[:, 2]).max()) + pad, w)
    y1 = min(int((boxes[:, 1] + boxes[:, 3]).max()) + pad, h)
    step = params.row_step
    depth = frame.depth_m[y0:y1:step, x0:x1].astype(float)
    free = (seg.labels[y0:y1:step, x0:x1] < 0) & (depth > 0)
    vs, us = np.nonzero(free)
    if len(vs) < params.min_readings:
        return 0.0
    height = frame.deproject(np.stack([us + x0, vs * step + y0], axis=1), depth[vs, us])[:, 2]
    table = np.abs(height - np.median(height)) < params.table_band_m
    if int(table.sum()) < params.min_readings:
        return 0.0
    # the table plane z = a + b u + c v over the readings' pixels (u, v)
    uv1 = np.stack([us[table] + x0, vs[table] * step + y0, np.ones(int(table.sum()))], axis=1)
    coef, *_ = np.linalg.lstsq(uv1.astype(float), height[table], rcond=None)
    residual = height[table] - uv1 @ coef
    mad = float(np.median(np.abs(residual - np.median(residual))))
    return MAD_TO_SIGMA * mad


def noise_tolerance_m(tolerance_m: float, noise_m: float) -> float:
    """A depth tolerance widened to `EXPLAINED_SIGMAS` x the depth noise where that is wider:
    at 4 mm of noise a 3.75 mm tolerance leaves a third of a flat piece's readings unexplained,
    and every piece looks tilted."""
    return max(tolerance_m, EXPLAINED_SIGMAS * noise_m)


def stray_readings(points_m: np.ndarray, cube_m: float, table_z_m: float = 0.0,
                   noise_m: float = 0.0, params: DepthParams | None = None) -> np.ndarray:
    """(N,) bool over one piece's world points (N, 3): True for a point lower than
    `low_fraction` of a cube above the table with no point of the piece at least the support
    rise higher within the support radius (see the module docstring)."""
    params = DepthParams() if params is None else params
    out = np.zeros(len(points_m), bool)
    low = np.flatnonzero(points_m[:, 2] < table_z_m + params.low_fraction * cube_m)
    if not len(low):
        return out
    radius = max(params.support_radius_m, params.support_sigmas * noise_m)
    rise = max(params.support_rise_m, params.support_sigmas * noise_m)
    # Most low points are the foot of a wall seen right above them: a grid of the highest
    # point per cell, its maximum over a block of cells that lies inside the radius wherever
    # the point sits in its cell, proves their support; the exact search runs on the rest.
    cell = radius / 6.0
    block = max(int(radius / (cell * math.sqrt(2.0))) - 1, 0)
    ij = np.floor((points_m[:, :2] - points_m[:, :2].min(axis=0)) / cell).astype(np.int64)
    top = np.full(tuple(ij.max(axis=0) + 1), -np.inf)
    np.maximum.at(top, (ij[:, 0], ij[:, 1]), points_m[:, 2])
    near = cv2.dilate(top, np.ones((2 * block + 1, 2 * block + 1), np.uint8),
                      borderType=cv2.BORDER_CONSTANT, borderValue=-np.inf)
    proven = near[ij[low, 0], ij[low, 1]] >= points_m[low, 2] + rise
    open_ = low[~proven]
    if not len(open_):
        return out
    pairs = cKDTree(points_m[open_, :2]).sparse_distance_matrix(
        cKDTree(points_m[:, :2]), radius, output_type="ndarray")
    best = np.full(len(open_), -np.inf)
    np.maximum.at(best, pairs["i"], points_m[pairs["j"], 2])
    out[open_] = best < points_m[open_, 2] + rise
    return out


def nearest_other_depth(frame: Frame, labels: np.ndarray, piece: PieceMask, index: int,
                        window_px: int, pad_px: int, pieces_only: bool
                        ) -> tuple[np.ndarray, int, int]:
    """The nearest depth (m, inf where none) of anything but the piece (label `index`) within
    `window_px` of each pixel of its bounding box padded by `pad_px`, as one erosion over that
    box; with `pieces_only`, of other pieces only (not the table). Returns the array and the
    box's top-left pixel (x0, y0): an occluder test compares a pixel's own depth with it."""
    h, w = labels.shape
    x, y, bw, bh = piece.bbox
    x0, y0 = max(x - pad_px, 0), max(y - pad_px, 0)
    x1, y1 = min(x + bw + pad_px, w), min(y + bh + pad_px, h)
    lab, dep = labels[y0:y1, x0:x1], frame.depth_m[y0:y1, x0:x1].astype(np.float32)
    other = (lab != index) & (dep > 0)
    if pieces_only:
        other &= lab >= 0
    nearest = cv2.erode(np.where(other, dep, np.float32(np.inf)),
                        np.ones((2 * window_px + 1,) * 2, np.uint8),
                        borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
    return nearest, x0, y0


def _occluded(frame: Frame, labels: np.ndarray, piece: PieceMask, index: int, uv: np.ndarray,
              nearer_m: float, window_px: int = 2) -> np.ndarray:
    """(N,) bool: pixels (N, 2) of `piece` with a pixel of another piece at least `nearer_m`
    nearer within `window_px`: the rest of a wall whose foot they are may be hidden behind
    it."""
    nearest, x0, y0 = nearest_other_depth(frame, labels, piece, index, window_px, window_px,
                                          pieces_only=True)
    u, v = uv[:, 0], uv[:, 1]
    return nearest[v - y0, u - x0] < frame.depth_m[v, u] - nearer_m


def drop_stray_depth(frame: Frame, seg: Segmentation, cube_m: float, table_z_m: float = 0.0,
                     noise_m: float = 0.0,
                     params: DepthParams | None = None) -> tuple[Frame, int]:
    """The frame without the pieces' stray readings (depth 0 there) and how many were dropped;
    the same Frame object when none is. A low point next to a nearer piece in the image is
    kept: that piece may hide the rest of its wall (a piece beside a taller one)."""
    params = DepthParams() if params is None else params
    drop_u: list[np.ndarray] = []
    drop_v: list[np.ndarray] = []
    for letter, piece in seg.pieces.items():
        uv, points = mask_points(frame, piece)
        if not len(points):
            continue
        stray = stray_readings(points, cube_m, table_z_m, noise_m, params)
        if not stray.any():
            continue
        which = np.flatnonzero(stray)
        hidden = _occluded(frame, seg.labels, piece, LETTERS.index(letter), uv[which],
                           params.occluder_fraction * cube_m)
        which = which[~hidden]
        if len(which):
            drop_u.append(uv[which, 0])
            drop_v.append(uv[which, 1])
    if not drop_u:
        return frame, 0
    depth = frame.depth_m.copy()
    us, vs = np.concatenate(drop_u), np.concatenate(drop_v)
    depth[vs, us] = 0.0
    return Frame(frame.rgb, depth, frame.intrinsics, frame.camera_to_world, frame.time_s), \
        int(len(us))
