"""3-D pose of each detected piece from its mask and the depth image.

A piece at rest has its cube edges horizontal and vertical, so from above it is a set of square
columns on a grid turned by the piece's yaw, each column topped at a whole number of cube
heights. The estimate works in four steps:

1. **Yaw (mod 90°) and grid offset** from the straight edges of the mask outline, deprojected
   to the table plane. Outline points next to something nearer the camera (an occluding piece)
   or on the image border are not edges of the piece and are left out. Each straight stretch
   is fitted with a line; the dominant direction mod 90° is the yaw, and the edge positions
   mod the cube size give the grid offset along both axes.
2. **Column evidence.** For every column of that grid around the piece and every height level,
   sample points on the cube top are projected into the image: a sample *sees the top at
   level L* when the pixel there has the piece's colour and the depth of that top; it *sees an
   empty column* when the ray passes the level-1 cube centre and hits something farther away;
   otherwise (occluded, no depth) it says nothing.
3. **Discrete match.** Every orientation of the piece (the stable rest poses on the table, and
   for a piece lying on other pieces any orientation one or two levels up), every quarter turn
   and every placement in the grid is scored by the samples it agrees with minus those it
   contradicts. The best one gives the rest orientation, the cells and the levels.
4. **Pose.** Yaw, grid offset and the matched cells give the canonical-frame pose (origin and
   rotation, as `SimWorld.add_piece` takes it) and the cube centres.

Confidence in [0, 1] combines the share of agreeing samples, the margin over the runner-up
and whether the piece is cut by the image border. Pieces without pixels are never invented.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import MappingProxyType

import cv2
import numpy as np

from soma_bt.cell.frame import Frame
from soma_bt.soma.pieces import (
    LETTERS,
    PIECES,
    ROTATIONS,
    YAW_TURNS,
    normalised,
    rest_pose_of,
    rest_poses,
)
from soma_bt.transforms import rot_z
from soma_bt.vision.depth import nearest_other_depth, noise_tolerance_m
from soma_bt.vision.segmentation import PieceMask, Segmentation

TILTED_EXPLAINED = 0.7
"""A pose that explains less than this share of its piece's visible depth (`PiecePose.explained`)
marks the piece as tilted: standing on an edge or leaning, in no orientation vision models, so
its pose (and any grasp or push planned on it) may be a cube off. Measured: 0.89-1.0 for every
piece of the shipped and 26 random formations; 0.22 (T), 0.33 (A), 0.40 (V) for the pieces a
strike on random-7-s9 left standing on edges, whose poses were 18-19 mm off. `vision.tilted`
fits such pieces freely, and keeps a fit only when it explains at least this share."""
MAX_LEVEL = 4  # highest column top considered, in cube heights above the table
_SAMPLE_FRACTIONS = (0.2, 0.5, 0.8)  # sample grid on a cube top, as fractions of its edge


@dataclass
class PoseParams:
    """Tuning of the pose estimate (dimensionless unless a unit is in the name)."""

    edge_min_points: int = 6  # fewest outline points for a fitted edge
    edge_max_rms_px: float = 1.0  # straightness of a fitted edge (pixel units)
    angle_window_deg: float = 6.0  # edges within this of the dominant direction count
    occluder_depth_fraction: float = 0.4  # a neighbour this many cube sizes nearer occludes
    top_depth_fraction: float = 0.3  # a cube top is seen when depth is within this x cube
    elevated_penalty_samples: float = 4.0  # prior against a piece lying on other pieces


@dataclass
class PiecePose:
    """Estimated pose of one piece.

    `origin_m` (3,) and `rotation` (3x3) are the pose of the canonical frame (what
    `SimWorld.add_piece` takes, with the quaternion of `rotation`); `cube_centres_m` (N, 3);
    `position_m` (3,) the centroid of the cubes; `yaw_rad` the turn about the vertical from the
    listed rest orientation; `rest_index` the index into `rest_poses(letter)` (None when the
    orientation is no rest pose, e.g. lying across other pieces); `base_level` the number of
    cube heights below the piece's lowest cubes (0 = on the table); `confidence` in [0, 1];
    `cube_size_m` the cube edge the cubes were placed with; `alternative_poses` other poses
    that explain the image about as well (hidden parts the camera cannot decide between;
    (origin_m, rotation) each, as `origin_m` and `rotation`), whose cube centres
    (`alternative_cubes_m`) make contacts conservative. `explained`: the share of the piece's
    visible pixels whose depth the pose renders within half the `top_depth_fraction` of a cube
    (0.89-1.0 on every piece of the shipped and 26 random formations; a piece standing on an
    edge or leaning, which no listed orientation models, explains 0.2-0.4 while its footprint
    may still fit with confidence 0.99).
    """

    letter: str
    origin_m: np.ndarray
    rotation: np.ndarray
    cube_centres_m: np.ndarray
    position_m: np.ndarray
    yaw_rad: float
    rest_index: int | None
    base_level: int
    confidence: float
    cube_size_m: float
    alternative_poses: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    explained: float = 1.0

    @property
    def alternative_cubes_m(self) -> tuple[np.ndarray, ...]:
        """Cube centres (N, 3) of each alternative pose, in the order of `alternative_poses`."""
        cells_m = PIECES[self.letter].cells * self.cube_size_m
        return tuple(origin + cells_m @ rotation.T for origin, rotation in self.alternative_poses)


@dataclass(frozen=True)
class _Candidate:
    """One orientation of a piece on the column grid: rotation from the canonical frame
    (integer 3x3), yaw of it relative to its rest pose (quarter turns), the normalised cells,
    the occupied columns (a, c, top level), the cells below each column top (a, c, z, whether
    a cube is there), the footprint size, the height and the rest pose index (None if not a
    rest pose)."""

    rotation: np.ndarray
    turn: int
    cells: np.ndarray
    columns: tuple[tuple[int, int, int], ...]
    below: tuple[tuple[int, int, int, bool], ...]
    size: tuple[int, int]
    height: int
    rest_index: int | None


def _columns(cells: np.ndarray) -> tuple[tuple[tuple[int, int, int], ...],
                                         tuple[tuple[int, int, int, bool], ...]]:
    """(a, c, top level) of each occupied column, and (a, c, z, present) of every cell position
    below a column top."""
    tops: dict[tuple[int, int], int] = {}
    for x, y, z in cells:
        tops[(int(x), int(y))] = max(tops.get((int(x), int(y)), 0), int(z) + 1)
    occupied = {(int(x), int(y), int(z)) for x, y, z in cells}
    below = tuple((a, c, z, (a, c, z) in occupied) for (a, c), t in sorted(tops.items())
                  for z in range(t - 1))
    return tuple(sorted((a, c, t) for (a, c), t in tops.items())), below


def _make_candidates(letter: str) -> tuple[_Candidate, ...]:
    """All distinct orientations of a piece (rest poses first, each with its 4 quarter turns)."""
    canonical = PIECES[letter].cells
    seen: set[tuple] = set()
    out = []
    rotations: list[tuple[np.ndarray, int]] = []
    for pose in rest_poses(letter):
        rotations += [(YAW_TURNS[k] @ pose.rotation, k) for k in range(4)]
    rotations += [(rot, 0) for rot in ROTATIONS]
    for rot, turn in rotations:
        key = normalised(canonical @ rot.T)
        if key in seen:
            continue
        seen.add(key)
        cells = np.array(key, dtype=int)
        rest = rest_pose_of(letter, cells)
        size = (int(cells[:, 0].max()) + 1, int(cells[:, 1].max()) + 1)
        columns, below = _columns(cells)
        out.append(_Candidate(np.asarray(rot, int), turn, cells, columns, below, size,
                              int(cells[:, 2].max()) + 1, None if rest is None else rest.index))
    return tuple(out)


_CANDIDATES = MappingProxyType({k: _make_candidates(k) for k in LETTERS})


# --- step 1: edges ----------------------------------------------------------------------------


@dataclass
class _Edge:
    angle_rad: float  # direction of travel along the outline, in [0, 2 pi)
    centre_xy: np.ndarray  # on the outline, corrected half a pixel outwards
    weight: float


def _outline_edges(frame: Frame, piece: PieceMask, labels: np.ndarray, letter_index: int,
                   cube_m: float, params: PoseParams) -> list[_Edge]:
    """Straight edges of the piece outline in world xy (see step 1 of the module docstring)."""
    height, width = labels.shape
    nearest_other, x0, y0 = nearest_other_depth(frame, labels, piece, letter_index, 2, 3,
                                                pieces_only=False)
    focal = float(frame.intrinsics[0, 0])
    edges: list[_Edge] = []
    for contour in piece.contours:
        pts = contour.reshape(-1, 2)
        n = len(pts)
        if n < 4 * params.edge_min_points:
            continue
        u, v = pts[:, 0], pts[:, 1]
        d = frame.depth_m[v, u].astype(float)
        bad = ((u <= 0) | (v <= 0) | (u >= width - 1) | (v >= height - 1) | (d <= 0)
               | (nearest_other[v - y0, u - x0] < d - params.occluder_depth_fraction * cube_m))
        world = frame.deproject(pts.astype(float), np.where(d > 0, d, 1.0))[:, :2]
        area2 = float(np.sum(world[:, 0] * np.roll(world[:, 1], -1)
                             - np.roll(world[:, 0], -1) * world[:, 1]))
        ccw = area2 > 0
        poly = cv2.approxPolyDP(contour, 1.5, True).reshape(-1, 2)
        lookup = np.full(nearest_other.shape, -1, np.int64)
        lookup[v - y0, u - x0] = np.arange(n)
        corners = sorted({int(i) for i in lookup[poly[:, 1] - y0, poly[:, 0] - x0] if i >= 0})
        if len(corners) < 3:
            continue
        for k, i0 in enumerate(corners):
            i1 = corners[(k + 1) % len(corners)]
            span = (i1 - i0) % n
            idx = (i0 + np.arange(2, span - 1)) % n
            idx = idx[~bad[idx]]
            if len(idx) < params.edge_min_points:
                continue
            seg = world[idx]
            mean = seg.mean(axis=0)
            _, sing, vt = np.linalg.svd(seg - mean, full_matrices=False)
            direction = vt[0]
            if float((seg[-1] - seg[0]) @ direction) < 0:
                direction = -direction
            mpp = float(np.median(d[idx])) / focal
            rms_px = sing[1] / math.sqrt(len(idx)) / mpp if len(sing) > 1 else 0.0
            if rms_px > params.edge_max_rms_px:
                continue
            outward = np.array([direction[1], -direction[0]]) if ccw else \
                np.array([-direction[1], direction[0]])
            centre = mean + outward * 0.5 * mpp
            angle = math.atan2(direction[1], direction[0]) % (2 * math.pi)
            edges.append(_Edge(angle, centre, float(len(idx))))
    return edges


def _dominant_angle(angles_rad: np.ndarray, weights: np.ndarray, period_rad: float,
                    window_rad: float) -> tuple[float, np.ndarray]:
    """Weighted circular mode then mean of angles modulo `period_rad`; returns the angle in
    [0, period) and the selector of the angles within `window_rad` of it."""
    phase = (angles_rad % period_rad) * (2 * math.pi / period_rad)
    bins = 90
    hist = np.bincount((phase / (2 * math.pi) * bins).astype(int) % bins, weights, bins)
    hist = hist + np.roll(hist, 1) + np.roll(hist, -1)
    mode = (int(np.argmax(hist)) + 0.5) * (2 * math.pi / bins)
    diff = np.angle(np.exp(1j * (phase - mode)))
    near = np.abs(diff) <= window_rad * (2 * math.pi / period_rad)
    mean = float(np.angle(np.sum(weights[near] * np.exp(1j * phase[near]))))
    return (mean % (2 * math.pi)) * period_rad / (2 * math.pi), near


def _grid_frame(edges: list[_Edge], points_xy: np.ndarray, cube_m: float,
                params: PoseParams) -> tuple[float, float, float, float]:
    """Yaw (mod 90°, rad), grid offsets (x', y') mod the cube size, and the share of edge
    weight supporting the yaw."""
    window = math.radians(params.angle_window_deg)
    if edges:
        angles = np.array([e.angle_rad for e in edges])
        weights = np.array([e.weight for e in edges])
        yaw, near = _dominant_angle(angles, weights, math.pi / 2, window)
        support = float(weights[near].sum() / weights.sum())
    else:
        (_, _), (_, _), rect_deg = cv2.minAreaRect(points_xy.astype(np.float32))
        yaw, support, near = math.radians(rect_deg) % (math.pi / 2), 0.0, np.zeros(0, bool)
    c, s = math.cos(yaw), math.sin(yaw)
    offsets = []
    aligned = points_xy @ np.array([[c, -s], [s, c]])
    for axis in (0, 1):
        values, wts = [], []
        for e, ok in zip(edges, near, strict=True):
            if not ok:
                continue
            rel = (e.angle_rad - yaw) % math.pi  # 0: edge along x' (gives y'), pi/2: along y'
            along_x = min(rel, math.pi - rel) < window
            if along_x == (axis == 1):
                pos = e.centre_xy @ np.array([c, s]) if axis == 0 else \
                    e.centre_xy @ np.array([-s, c])
                values.append(pos)
                wts.append(e.weight)
        if values:
            off, _ = _dominant_angle(np.array(values) * (2 * math.pi / cube_m), np.array(wts),
                                     2 * math.pi, 2 * math.pi / 5)
            offsets.append(off * cube_m / (2 * math.pi))
        else:
            offsets.append(float(np.percentile(aligned[:, axis], 1.0)) % cube_m)
    return yaw, offsets[0], offsets[1], support


# --- steps 2-4 --------------------------------------------------------------------------------


def _evidence(frame: Frame, labels: np.ndarray, letter_index: int, corners_xy: np.ndarray,
              cube_m: float, table_z_m: float,
              params: PoseParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample counts per column and level L = 1..MAX_LEVEL, each (n_columns, MAX_LEVEL):
    `top` the piece's own top seen at level L; `contra` something seen at or behind the level-L
    top position that is not the piece's top there (so no top at L); `free` the ray passes the
    level-L cube centre and hits something farther (no cube there). `corners_xy`
    (n_columns, 3, 2): each column's corner and its two aligned edge vectors (cube long)."""
    height, width = labels.shape
    f = np.array(_SAMPLE_FRACTIONS)
    fu, fv = np.meshgrid(f, f)
    fu, fv = fu.ravel(), fv.ravel()
    origin, ex, ey = corners_xy[:, 0], corners_xy[:, 1], corners_xy[:, 2]
    xy = (origin[:, None, :] + fu[None, :, None] * ex[:, None, :]
          + fv[None, :, None] * ey[:, None, :])  # (n, 9, 2)
    n, m = xy.shape[:2]
    levels = np.arange(1, MAX_LEVEL + 1)
    z = np.concatenate([table_z_m + (levels - 0.5) * cube_m, table_z_m + levels * cube_m])
    pts = np.concatenate([np.broadcast_to(xy[:, :, None, :], (n, m, len(z), 2)),
                          np.broadcast_to(z[None, None, :, None], (n, m, len(z), 1))], axis=-1)
    flat = pts.reshape(-1, 3)
    cam = frame.camera_points(flat)
    expected = cam[:, 2]                          # the planar depth of each sample point
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = np.rint(frame.pixels(cam)).T
    valid = (expected > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    ui = np.where(valid, u, 0).astype(np.int64)
    vi = np.where(valid, v, 0).astype(np.int64)
    d = np.where(valid, frame.depth_m[vi, ui], 0.0)
    lab = np.where(valid, labels[vi, ui], -2)
    valid &= d > 0
    shape = (n, m, len(z))
    d, lab, valid, expected = (a.reshape(shape) for a in (d, lab, valid, expected))
    mids, tops = slice(0, MAX_LEVEL), slice(MAX_LEVEL, 2 * MAX_LEVEL)
    tol_top = params.top_depth_fraction * cube_m
    d_top, e_top, own = d[..., tops], expected[..., tops], lab[..., tops] == letter_index
    ok = valid[..., tops]
    top = ok & own & (np.abs(d_top - e_top) < tol_top)
    # Not in front of that top, yet not the piece's own top there: no top at that level.
    contra = ok & ~top & (d_top > e_top - tol_top)
    free = valid[..., mids] & (d[..., mids] > expected[..., mids] + 0.25 * cube_m)
    return top.sum(axis=1).astype(float), contra.sum(axis=1).astype(float), \
        free.sum(axis=1).astype(float)


@dataclass
class _Hypothesis:
    score: float
    agree: float
    known: float
    cand: _Candidate
    base: int
    a0: int
    c0: int


def _match(top: np.ndarray, contra: np.ndarray, free: np.ndarray, shape: tuple[int, int],
           letter: str, params: PoseParams, keep: int = 6) -> list[_Hypothesis]:
    """The `keep` best hypotheses (candidate, base level, placement in the (na, nc) column
    window) by evidence score, best first.

    A column with model top level T >= 1 scores top[T] - contra[T]; an empty column scores
    free[1] - sum(top) (free ray to the table, and none of the piece's own tops seen); a cell
    position below a model top scores -free if the model has a cube there, +free if not.
    """
    na, nc = shape
    top = top.reshape(na, nc, MAX_LEVEL)
    contra = contra.reshape(na, nc, MAX_LEVEL)
    free = free.reshape(na, nc, MAX_LEVEL)
    empty_score = free[..., 0] - top.sum(axis=-1)
    empty_known = free[..., 0] + top.sum(axis=-1)
    gain = (top - contra) - empty_score[..., None]  # gain[..., T - 1]
    gain_known = (top + contra) - empty_known[..., None]
    gain_agree = top - free[..., :1]
    base_score = float(empty_score.sum())
    base_known = float(empty_known.sum())
    base_agree = float(free[..., 0].sum())
    seen = np.flatnonzero(top.sum(axis=(0, 1)) > 0)
    highest = int(seen.max()) + 1 if len(seen) else MAX_LEVEL  # highest top level seen
    found: list[_Hypothesis] = []
    for cand in _CANDIDATES[letter]:
        w, h = cand.size
        if w > na or h > nc:
            continue
        # A model standing above every top seen would have been seen: skip it.
        for base in range(0, highest - cand.height + 1):
            if base == 0 and cand.rest_index is None:
                continue
            shape_out = (na - w + 1, nc - h + 1)
            total = np.full(shape_out, base_score - base * params.elevated_penalty_samples)
            known = np.full(shape_out, base_known)
            agree = np.full(shape_out, base_agree)
            for a, c, t in cand.columns:
                window = (slice(a, a + shape_out[0]), slice(c, c + shape_out[1]), base + t - 1)
                total += gain[window]
                known += gain_known[window]
                agree += gain_agree[window]
            for a, c, z, present in cand.below:
                window = (slice(a, a + shape_out[0]), slice(c, c + shape_out[1]), base + z)
                total += free[window] * (-1.0 if present else 1.0)
            flat = total.ravel()
            best2 = np.argpartition(flat, -2)[-2:] if flat.size > 2 else np.arange(flat.size)
            for k in best2:
                i0, j0 = divmod(int(k), shape_out[1])
                found.append(_Hypothesis(float(flat[k]), float(agree[i0, j0]),
                                         float(known[i0, j0]), cand, base, i0, j0))
    found.sort(key=lambda hyp: -hyp.score)
    return found[:keep]


def render_depth(frame: Frame, uv_px: np.ndarray, centres_m: np.ndarray, rotation: np.ndarray,
                 cube_m: float) -> np.ndarray:
    """Planar depth (N,) at pixels (N, 2) of a set of cubes (K, 3) sharing `rotation`, by ray
    casting (slab method); inf where the ray misses every cube."""
    k_inv = np.linalg.inv(frame.intrinsics)
    rays_cam = np.column_stack([uv_px.astype(float), np.ones(len(uv_px))]) @ k_inv.T
    rays = rays_cam @ frame.camera_to_world[:3, :3].T  # world direction, planar depth t
    eye = frame.camera_to_world[:3, 3]
    o = (eye - centres_m) @ rotation  # (K, 3) eye in each cube frame
    d = rays @ rotation  # (N, 3)
    half = cube_m / 2.0
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d[:, None, :]
        t1 = (-half - o[None]) * inv
        t2 = (half - o[None]) * inv
    t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
    hit = (t_far >= t_near) & (t_far > 0)
    depth = np.where(hit, np.maximum(t_near, 0.0), np.inf)
    return depth.min(axis=1)


def _render_score(frame: Frame, uv_in: np.ndarray, d_in: np.ndarray, uv_out: np.ndarray,
                  d_out: np.ndarray, centres: np.ndarray, rotation: np.ndarray,
                  cube_m: float, tol_m: float) -> float:
    """Pixels explained minus pixels contradicted by a hypothesis: inside the mask, the model
    depth should match; outside it, the model must not stand in front of what is seen."""
    pred_in = render_depth(frame, uv_in, centres, rotation, cube_m)
    pred_out = render_depth(frame, uv_out, centres, rotation, cube_m)
    good = np.abs(pred_in - d_in) < tol_m
    blocked = pred_out < d_out - tol_m
    return float(good.sum() - (~good).sum() - blocked.sum())


def render_pixels(frame: Frame, piece: PieceMask, labels: np.ndarray, pad_px: int,
                  step: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixels (every `step`-th row and column) of the piece's mask and of the rest of its
    bounding box padded by `pad_px`, with their depths, for `_render_score`."""
    height, width = labels.shape
    x, y, w, h = piece.bbox
    pad = pad_px
    x0, y0 = max(x - pad, 0), max(y - pad, 0)
    x1, y1 = min(x + w + pad, width), min(y + h + pad, height)
    vs, us = np.mgrid[y0:y1:step, x0:x1:step]
    us, vs = us.ravel(), vs.ravel()
    depth = frame.depth_m[vs, us].astype(float)
    ok = depth > 0
    inside = piece.mask[vs, us] & ok
    outside = ~piece.mask[vs, us] & ok
    uv = np.stack([us, vs], axis=1)
    return uv[inside], depth[inside], uv[outside], depth[outside]


def estimate_pose(frame: Frame, seg: Segmentation, letter: str, cube_m: float,
                  table_z_m: float = 0.0, params: PoseParams | None = None,
                  points_xy: np.ndarray | None = None,
                  depth_noise_m: float = 0.0) -> PiecePose | None:
    """Pose of one segmented piece (see the module docstring), or None when it has no
    pixels with depth or no orientation fits. `points_xy` (N, 2): the piece's deprojected
    pixels in world xy (computed from the mask when omitted); `depth_noise_m`: the frame's
    depth noise (`vision.depth`), which widens the tolerance of `explained`."""
    params = PoseParams() if params is None else params
    piece = seg.pieces.get(letter)
    if piece is None:
        return None
    index = LETTERS.index(letter)
    if points_xy is None:
        vs, us = np.nonzero(piece.raw_mask)
        depth = frame.depth_m[vs, us].astype(float)
        ok = depth > 0
        points_xy = frame.deproject(np.stack([us[ok], vs[ok]], axis=1), depth[ok])[:, :2]
    if len(points_xy) < 3:
        return None
    edges = _outline_edges(frame, piece, seg.labels, index, cube_m, params)
    yaw, off_x, off_y, support = _grid_frame(edges, points_xy, cube_m, params)
    c, s = math.cos(yaw), math.sin(yaw)
    axes = np.array([[c, s], [-s, c]])  # rows: x', y' unit vectors in world xy
    aligned = points_xy @ axes.T
    col = np.floor((aligned - [off_x, off_y]) / cube_m).astype(int)
    lo = col.min(axis=0) - 1
    hi = col.max(axis=0) + 1
    longest = max(max(cand.size) for cand in _CANDIDATES[letter])
    for k in (0, 1):
        short = longest + 2 - (hi[k] - lo[k] + 1)
        if short > 0:
            lo[k] -= short // 2
            hi[k] += short - short // 2
    na, nc = int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)
    ia, ic = np.meshgrid(np.arange(na) + lo[0], np.arange(nc) + lo[1], indexing="ij")
    corner_aligned = np.stack([off_x + ia.ravel() * cube_m, off_y + ic.ravel() * cube_m], axis=1)
    corner_world = corner_aligned @ axes  # aligned -> world xy
    ex = np.broadcast_to(axes[0] * cube_m, corner_world.shape)
    ey = np.broadcast_to(axes[1] * cube_m, corner_world.shape)
    top, contra, free = _evidence(frame, seg.labels, index,
                                  np.stack([corner_world, ex, ey], axis=1), cube_m, table_z_m,
                                  params)
    hyps = _match(top, contra, free, (na, nc), letter, params)
    if not hyps:
        return None
    rot_yaw = rot_z(yaw)

    def realise(hyp: _Hypothesis) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rotation = rot_yaw @ hyp.cand.rotation.astype(float)
        # Normalised cell (a, c, z) sits in window column (a0 + a, c0 + c) at level base + z.
        cell0_aligned = np.array([off_x + (lo[0] + hyp.a0 + 0.5) * cube_m,
                                  off_y + (lo[1] + hyp.c0 + 0.5) * cube_m])
        cell0 = np.array([*(cell0_aligned @ axes), table_z_m + (hyp.base + 0.5) * cube_m])
        m = (PIECES[letter].cells @ hyp.cand.rotation.T).min(axis=0)
        origin = cell0 - rot_yaw @ (m * cube_m)
        return origin, rotation, origin + (PIECES[letter].cells * cube_m) @ rotation.T

    per_column = float(len(_SAMPLE_FRACTIONS) ** 2)
    tied = [h for h in hyps if h.score >= hyps[0].score - per_column]
    margin = min(1.0, max(0.0, (hyps[0].score - hyps[1].score) / per_column)) \
        if len(hyps) > 1 else 1.0
    chosen = hyps[0]
    rivals: list[_Hypothesis] = []
    if len(tied) > 1:
        cam_z = (np.column_stack([points_xy, np.zeros(len(points_xy))])
                 - frame.camera_to_world[:3, 3]) @ frame.camera_to_world[:3, 2]
        cube_px = int(math.ceil(frame.intrinsics[0, 0] * cube_m / float(np.median(cam_z))))
        uv_in, d_in, uv_out, d_out = render_pixels(frame, piece, seg.labels, cube_px + 2)
        # One evidence sample stands for about this many render pixels (step 2).
        px_per_sample = (cube_px / 2.0) ** 2 / len(_SAMPLE_FRACTIONS) ** 2
        combined = [_render_score(frame, uv_in, d_in, uv_out, d_out, realise(h)[2], rot_yaw,
                                  cube_m, params.top_depth_fraction * cube_m / 2)
                    + px_per_sample * h.score for h in tied]
        order = np.argsort(combined, kind="stable")[::-1]
        chosen = tied[int(order[0])]
        gap = combined[int(order[0])] - combined[int(order[1])]
        # Rivals as plausible as the choice, at its level (lying on the table or on the same
        # pieces): they differ only in parts the camera cannot see.
        rivals = [tied[int(k)] for k in order[1:]
                  if combined[int(k)] >= combined[int(order[0])] - px_per_sample * per_column
                  and tied[int(k)].base == chosen.base]
        margin = min(1.0, max(0.0, gap / (px_per_sample * per_column)))
    origin, rotation, centres = realise(chosen)
    uv_mask, d_mask, _, _ = render_pixels(frame, piece, seg.labels, 0)
    tolerance = noise_tolerance_m(params.top_depth_fraction * cube_m / 2, depth_noise_m)
    explained = float(np.mean(np.abs(render_depth(frame, uv_mask, centres, rot_yaw, cube_m)
                                     - d_mask) < tolerance)) if len(d_mask) else 0.0
    agree_share = max(0.0, chosen.agree / max(chosen.known, 1.0))
    confidence = agree_share * (0.5 + 0.5 * margin) * (0.5 if piece.touches_border else 1.0)
    confidence *= 0.5 + 0.5 * support
    cand, base = chosen.cand, chosen.base
    yaw_total = (yaw + cand.turn * math.pi / 2 + math.pi) % (2 * math.pi) - math.pi
    realised = [realise(h) for h in rivals]
    return PiecePose(letter, origin, rotation, centres, centres.mean(axis=0), yaw_total,
                     cand.rest_index, int(base), float(min(1.0, confidence)), cube_m,
                     tuple((r[0], r[1]) for r in realised), explained)
