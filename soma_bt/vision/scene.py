"""What vision perceived in one frame (`Scene`) and the one entry point `perceive`.

Pipeline: HSV segmentation -> metric top-down footprints -> 3-D poses (which also fill in the
footprint parts hidden from the camera) -> thick contours and their pairwise overlaps ->
clusters / isolated pieces -> PCA push arrows. Only the frame (RGB,
depth, intrinsics, camera pose) and the cell configuration are used: no simulator state.

`clusters` holds the groups of two or more pieces closer than the clearance; isolated pieces
are in `isolated`; `missing` lists the letters not seen at all.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from soma_bt.cell.config import CellConfig
from soma_bt.cell.frame import Frame
from soma_bt.soma.distance import group, singletons
from soma_bt.soma.pieces import LETTERS, block
from soma_bt.transforms import quaternion_from_matrix
from soma_bt.vision.arrows import PushArrow, push_arrow
from soma_bt.vision.contacts import (
    ContactResult,
    Overlap,
    find_contacts,
    raster_pitch_for,
)
from soma_bt.vision.depth import DepthParams, depth_noise_m, drop_stray_depth
from soma_bt.vision.occlusion import hidden_spots
from soma_bt.vision.overlay import draw_overlays
from soma_bt.vision.poses import TILTED_EXPLAINED, PiecePose, PoseParams, estimate_pose
from soma_bt.vision.raster import Footprint, TableGrid, build_footprints, complete_footprint
from soma_bt.vision.segmentation import (
    HsvRange,
    PieceMask,
    SegmentationParams,
    load_hsv,
    segment,
)
from soma_bt.vision.tilted import TiltedFitParams, fit_tilted_pose

SCENE_SCHEMA = "soma-bt/scene/1"


@dataclass
class VisionParams:
    """Settings of `perceive` beyond the cell file.

    `raster_pitch_m`: target cell size of the top-down raster (adjusted so the clearance is an
    even number of cells); `end_effector_length_m`: how far a push arrow runs past its overlap
    region (None: the gripper's finger width from the cell file); `min_overlap_area_m2`:
    overlap regions smaller than this get an arrow marked unreliable;
    `completion_min_confidence`: a pose at least this confident fills in the parts of its
    footprint the camera cannot see (its cube squares shrunk by `completion_shrink_m` per side),
    so occluded pieces still touch their neighbours; the squares of equally plausible
    alternative poses are added too (conservative: a hidden part that may be there counts);
    `isolation_margin_m`: pieces closer than clearance + this count as touching (the Scene's
    `clearance_m`), so a piece judged isolated is safe to pick despite the perception error
    at the threshold (a campaign without it picked pieces 19.7-19.9 mm from a neighbour; set
    0 to measure the raw agreement with the true distances); `tilted`: the free fit of a
    piece standing on its edges (`vision.tilted`), None to fit none; `depth`: the depth noise
    estimate and the removal of readings from behind a piece (`vision.depth`).
    """

    raster_pitch_m: float = 0.0005
    end_effector_length_m: float | None = None
    min_overlap_area_m2: float = 20e-6
    completion_min_confidence: float = 0.3
    completion_shrink_m: float = 0.001
    isolation_margin_m: float = 0.0015
    segmentation: SegmentationParams = field(default_factory=SegmentationParams)
    poses: PoseParams = field(default_factory=PoseParams)
    tilted: TiltedFitParams | None = field(default_factory=TiltedFitParams)
    depth: DepthParams = field(default_factory=DepthParams)


@dataclass
class ScenePiece:
    """One perceived piece: mask (H, W) bool, external contours (pixels), centroid of its
    visible surface points (3,), the estimated pose (lying on a face), its confidence, the
    top-down footprint, whether the image border cuts it and, for a piece standing on its
    edges (`Scene.tilted`), the free 3-D pose fitted to its depth (`vision.tilted`; None when
    no fit explains it)."""

    letter: str
    mask: np.ndarray
    contours: list[np.ndarray]
    centroid_m: np.ndarray
    pose: PiecePose
    confidence: float
    footprint: Footprint
    truncated: bool
    tilted_pose: PiecePose | None = None

    @property
    def fitted_pose(self) -> PiecePose:
        """The pose that explains the piece best: the tilted fit when there is one, else the
        face-lying pose. Planners and the summary use this one."""
        return self.pose if self.tilted_pose is None else self.tilted_pose

    @property
    def contour(self) -> np.ndarray:
        """The largest external contour, (N, 1, 2) int32 pixels."""
        return max(self.contours, key=lambda c: cv2.contourArea(c))

    def block(self) -> dict:
        """The perceived piece (its `fitted_pose`) in the run summary's BLOCK form."""
        pose = self.fitted_pose
        return block(self.letter, quaternion_xyzw(pose.rotation), pose.cube_centres_m)


@dataclass
class Contact:
    """Two pieces closer than the clearance: the pair (sorted), the overlap region of their
    thick contours, its 3-D centre on the table and the push arrow along it."""

    pair: tuple[str, str]
    region: Overlap
    region_centre_m: np.ndarray
    arrow: PushArrow

    @property
    def arrow_start_m(self) -> np.ndarray:
        """World start (3,) of the push arrow."""
        return self.arrow.start_m

    @property
    def arrow_end_m(self) -> np.ndarray:
        """World end (3,) of the push arrow."""
        return self.arrow.end_m


@dataclass
class Scene:
    """Everything perceived in one frame; see the module docstring."""

    frame: Frame
    pieces: list[ScenePiece]
    contacts: list[Contact]
    clusters: list[list[str]]
    isolated: list[str]
    missing: list[str]
    grid: TableGrid
    radius_cells: float
    clearance_m: float
    timings_s: dict[str, float] = field(default_factory=dict)
    depth_noise_m: float = 0.0
    stray_depth_readings: int = 0

    def piece(self, letter: str) -> ScenePiece | None:
        """The perceived piece of a letter, or None."""
        return next((p for p in self.pieces if p.letter == letter), None)

    def without(self, letters: Iterable[str]) -> Scene:
        """The scene with some pieces removed (e.g. picked): their contacts go, clusters and
        isolated pieces are regrouped; removed letters are not reported missing."""
        gone = set(letters)
        pieces = [p for p in self.pieces if p.letter not in gone]
        contacts = [c for c in self.contacts if not gone & set(c.pair)]
        groups = group(sorted(p.letter for p in pieces), [c.pair for c in contacts])
        return replace(self, pieces=pieces, contacts=contacts,
                       clusters=[g for g in groups if len(g) > 1],
                       isolated=singletons(groups),
                       missing=[k for k in self.missing if k not in gone])

    @property
    def tilted(self) -> list[str]:
        """The pieces whose pose explains less than TILTED_EXPLAINED of their visible depth:
        not lying on a face (standing on an edge, leaning), so their poses are unreliable."""
        return [p.letter for p in self.pieces if p.pose.explained < TILTED_EXPLAINED]

    def resting_on_unseen(self) -> list[str]:
        """The perceived pieces that rest on something the camera does not see (see the
        module function `resting_on_unseen`): pieces are hidden beneath them."""
        return sorted(self.unseen_support())

    def unseen_support(self) -> dict[str, np.ndarray]:
        """Those pieces, each with its cubes (K, 3) that nothing seen holds up (the module
        function `unseen_support`): the hidden pieces lie under them."""
        return unseen_support(*self._cubes())

    def _cubes(self) -> tuple[dict[str, np.ndarray], float]:
        """The perceived pieces' cube centres by letter, and their cube edge (0 when none)."""
        size = min((p.pose.cube_size_m for p in self.pieces), default=0.0)
        return {p.letter: p.pose.cube_centres_m for p in self.pieces}, size

    def hidden_spots(self, near_xy_m: np.ndarray, reach_m: float) -> np.ndarray:
        """Spots on the table within `reach_m` of the points `near_xy_m` (N, 2) where a cube
        could lie that this frame shows nothing of (`vision.occlusion.hidden_spots`): cube
        centres (K, 3)."""
        cubes, size = self._cubes()
        return hidden_spots(self.frame, cubes, size, near_xy_m, reach_m,
                            depth_noise_m=self.depth_noise_m)

    def to_json(self) -> dict:
        """JSON-ready summary: pieces with their pose (and, for a tilted piece, `tilted_fit`:
        the free fit's origin, quaternion, cubes and explained share, or None), clusters,
        isolated, contacts with the 3-D (and pixel) push arrows, missing letters."""
        def vec(a: np.ndarray, nd: int = 5) -> list[float]:
            return [round(float(v), nd) for v in np.asarray(a).ravel()]

        pieces = []
        for p in self.pieces:
            pose = p.pose
            pieces.append({
                "piece": p.letter, "position": vec(pose.position_m),
                "origin": vec(pose.origin_m), "quaternion": vec(quaternion_xyzw(pose.rotation), 6),
                "yaw_deg": round(math.degrees(pose.yaw_rad), 2), "rest_index": pose.rest_index,
                "base_level": pose.base_level, "confidence": round(p.confidence, 3),
                "explained": round(pose.explained, 3),
                "truncated": p.truncated, "cubes": [vec(c) for c in pose.cube_centres_m]})
            fit = p.tilted_pose
            if p.letter in self.tilted:
                pieces[-1]["tilted_fit"] = None if fit is None else {
                    "origin": vec(fit.origin_m),
                    "quaternion": vec(quaternion_xyzw(fit.rotation), 6),
                    "cubes": [vec(c) for c in fit.cube_centres_m],
                    "explained": round(fit.explained, 3)}
        contacts = []
        for c in self.contacts:
            a = c.arrow
            contacts.append({
                "pair": list(c.pair), "region_centre": vec(c.region_centre_m),
                "region_area_m2": round(c.region.n_cells * self.grid.pitch_m ** 2, 8),
                "arrow": {"start": vec(a.start_m), "end": vec(a.end_m),
                          "start_px": vec(a.start_px, 1), "end_px": vec(a.end_px, 1),
                          "direction": vec(a.direction_xy, 4), "reliable": a.reliable}})
        return {"schema": SCENE_SCHEMA, "time_s": self.frame.time_s,
                "clearance": self.clearance_m, "pieces": pieces, "clusters": self.clusters,
                "isolated": self.isolated, "tilted": self.tilted, "contacts": contacts,
                "missing": self.missing,
                "depth": {"noise_m": round(self.depth_noise_m, 6),
                          "stray_readings": self.stray_depth_readings}}

    def overlays(self) -> dict[str, np.ndarray]:
        """BGR uint8 debug images: `masks`, `thick_contours`, `overlaps`, `arrows` over the
        camera image, and `topdown`, the metric raster with footprints, thick contours,
        overlaps and arrows."""
        return draw_overlays(self)


def resting_on_unseen(cubes_m: Mapping[str, np.ndarray], size_m: float) -> list[str]:
    """Letters of the pieces (world cube centres (N, 3), table top z = 0) that rest on
    something not among these cubes (`unseen_support`). In a top view, pieces hidden under
    others (the upper layers of the assembled 3x3x3 cube) show up so."""
    return sorted(unseen_support(cubes_m, size_m))


def unseen_support(cubes_m: Mapping[str, np.ndarray], size_m: float) -> dict[str, np.ndarray]:
    """The pieces (world cube centres (N, 3), table top z = 0) that rest on something not
    among these cubes, each with its cubes (K, 3) that nothing seen holds up: a piece with a
    cube whose bottom is half a cube or more above the table with none of these cubes right
    under it, unless the piece holds that cube up by itself (its centre of mass is over one of
    its feet: the cubes on the table or right on another piece's cube; a T on its stem holds
    its bar up). Whatever the piece rests on lies under those cubes."""
    letters = sorted(cubes_m)
    if not letters or size_m <= 0.0:
        return {}
    arrays = {k: np.asarray(cubes_m[k], float).reshape(-1, 3) for k in letters}

    held: dict[str, np.ndarray] = {}
    for k in letters:
        c = arrays[k]
        others = [arrays[j] for j in letters if j != k]
        on_other = (_cube_right_under(c, np.vstack(others), size_m) if others
                    else np.zeros(len(c), bool))
        raised = c[:, 2] >= size_m
        unheld = raised & ~on_other & ~_cube_right_under(c, c, size_m)
        if not np.any(unheld):
            continue
        feet = c[~raised | on_other]
        com = c[:, :2].mean(axis=0)
        if len(feet) and np.any(np.all(np.abs(feet[:, :2] - com) <= 0.5 * size_m + 1e-4,
                                       axis=1)):
            continue                                     # holds itself up
        held[k] = c[unheld]
    return held


def overhangs(cubes_m: Mapping[str, np.ndarray], size_m: float) -> np.ndarray:
    """The cubes (world cube centres (N, 3) per piece, table top z = 0), as (K, 3), whose
    bottom is a cube's height or more above the table with none of these cubes right under
    them: room for a piece the camera cannot see. Unlike `unseen_support`, a piece that holds
    such a cube up by itself counts too: a T on its stem overhangs with its bar's ends, and a
    push can drive a flat piece under one."""
    arrays = [np.asarray(c, float).reshape(-1, 3) for c in cubes_m.values()]
    if not arrays or size_m <= 0.0:
        return np.zeros((0, 3))
    allc = np.vstack(arrays)
    high = allc[allc[:, 2] >= 1.4 * size_m]
    if not len(high):
        return high
    return high[~_cube_right_under(high, allc, size_m)]


def _cube_right_under(cubes: np.ndarray, others: np.ndarray, size_m: float) -> np.ndarray:
    """For each cube (N, 3): whether one of `others` (M, 3) sits right under it, a cube lower
    within 0.6 cube across (the stack of two cubes of `unseen_support` and `overhangs`)."""
    d_xy = np.linalg.norm(cubes[:, None, :2] - others[None, :, :2], axis=2)
    drop = cubes[:, None, 2] - others[None, :, 2]
    return np.any((d_xy < 0.6 * size_m) & (drop > 0.5 * size_m) & (drop < 1.5 * size_m),
                  axis=1)


def quaternion_xyzw(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion [x, y, z, w] (w >= 0) of a rotation matrix, as the scene JSON and the
    perceived BLOCKs hold it. (Vision's earlier formula took the signs of x, y and z from the
    matrix's skew part, which is zero for a half turn: an upside-down piece turned about a
    diagonal got the other diagonal's quaternion.)"""
    q = quaternion_from_matrix(rotation)
    return -q if q[3] < 0 else q


def _check_frame(frame: Frame) -> None:
    problem = frame.defect()
    if problem is not None:
        raise ValueError(f"frame: {problem}")


def _nan_as_no_reading(frame: Frame) -> Frame:
    """The frame with non-finite depth readings as 0, the "no reading" the rest of vision
    knows (a NaN passed every `d <= 0` test and was deprojected as a reading); the frame
    itself when every reading is finite (a rendered one)."""
    depth = np.asarray(frame.depth_m)
    finite = np.isfinite(depth)
    if finite.all():
        return frame
    return replace(frame, depth_m=np.where(finite, depth, 0).astype(depth.dtype))


def _resolve_hsv(hsv: Mapping[str, HsvRange] | str | Path | None) -> Mapping[str, HsvRange] | None:
    if hsv is None or isinstance(hsv, Mapping):
        return hsv
    return load_hsv(hsv)


def _fallback_arrow(region: Overlap, grid: TableGrid, frame: Frame,
                    pieces: dict[str, ScenePiece], length_m: float,
                    robot_xy_m: np.ndarray) -> PushArrow:
    """An unreliable arrow for a region too small for PCA: through its centre, across the line
    joining the two pieces' centroids, pointing away from the robot base at `robot_xy_m`."""
    xy = grid.centres_m(region.rows, region.cols)
    centre = xy.mean(axis=0)
    a, b = (pieces[k].centroid_m[:2] for k in region.pair)
    join = b - a
    direction = np.array([-join[1], join[0]])
    norm = float(np.linalg.norm(direction))
    direction = np.array([0.0, 1.0]) if norm < 1e-9 else direction / norm
    if float(direction @ (centre - robot_xy_m)) < 0:
        direction = -direction
    z = grid.table_z_m
    start = np.array([*centre, z])
    end = np.array([*(centre + direction * length_m), z])
    px = frame.project(np.stack([start, end]))
    return PushArrow(region.pair, start, end, px[0], px[1], direction, start.copy(),
                     px[0].copy(), len(xy) * grid.pitch_m ** 2, 1.0, False)


def perceive(frame: Frame, cfg: CellConfig,
             hsv: Mapping[str, HsvRange] | str | Path | None = None,
             params: VisionParams | None = None) -> Scene:
    """Perceive one RGB-D frame: pieces with masks, contours and poses, contacts with push
    arrows, clusters, isolated and missing pieces. `hsv` overrides the colour ranges (a dict
    or an HSV TOML file). Raises ValueError on a malformed frame or HSV file."""
    _check_frame(frame)
    frame = _nan_as_no_reading(frame)
    params = VisionParams() if params is None else params
    ranges = _resolve_hsv(hsv)
    clearance = cfg.task.clearance_m + params.isolation_margin_m
    cube = cfg.task.cube_size_m
    table_z = 0.0
    t0 = time.perf_counter()
    seg = segment(frame.rgb, ranges, params.segmentation)
    t1 = time.perf_counter()
    # Depth as a real camera gives it: noisy, and off by a pixel or two at silhouettes. The
    # geometry below works on `seen`, the frame without the readings from behind a piece;
    # on a rendered frame `seen` is `frame` itself.
    noise = depth_noise_m(frame, seg, params.depth)
    seen, strays = drop_stray_depth(frame, seg, cube, table_z, noise, params.depth)
    pitch = raster_pitch_for(clearance, params.raster_pitch_m)
    grid, footprints = build_footprints(seen, seg, pitch, clearance + 4 * pitch, table_z)
    t2 = time.perf_counter()

    pieces: dict[str, ScenePiece] = {}
    for letter in LETTERS:
        if letter not in footprints:
            continue
        mask: PieceMask = seg.pieces[letter]
        fp = footprints[letter]
        pose = estimate_pose(seen, seg, letter, cube, table_z, params.poses,
                             points_xy=fp.points_m[:, :2], depth_noise_m=noise)
        if pose is None:
            continue
        if pose.confidence >= params.completion_min_confidence or pose.alternative_cubes_m:
            cubes = np.concatenate([pose.cube_centres_m, *pose.alternative_cubes_m])
            fp = complete_footprint(fp, grid, cubes, pose.rotation, cube,
                                    params.completion_shrink_m)
            footprints[letter] = fp
        tilted = fit_tilted_pose(seen, seg, letter, pose, table_z, params.tilted, noise) \
            if params.tilted is not None and pose.explained < TILTED_EXPLAINED else None
        pieces[letter] = ScenePiece(letter, mask.mask, mask.contours, fp.points_m.mean(axis=0),
                                    pose, pose.confidence, fp, mask.touches_border, tilted)
    t3 = time.perf_counter()
    result: ContactResult = find_contacts(grid, {k: footprints[k] for k in pieces}, clearance)
    t4 = time.perf_counter()

    ee = cfg.gripper.finger_width_m if params.end_effector_length_m is None else \
        params.end_effector_length_m
    robot_xy = np.asarray(cfg.robot.base_position_m, float)[:2]
    contacts = []
    for region in result.overlaps:
        arrow = push_arrow(region, grid, seen, ee, params.min_overlap_area_m2, robot_xy)
        if arrow is None:
            arrow = _fallback_arrow(region, grid, seen, pieces, ee, robot_xy)
        row, col = region.centre_cell()
        centre = grid.centres_world_m(np.array([row]), np.array([col]))[0]
        contacts.append(Contact(region.pair, region, centre, arrow))
    t5 = time.perf_counter()
    timings = {"segmentation_s": t1 - t0, "footprints_s": t2 - t1, "poses_s": t3 - t2,
               "contacts_s": t4 - t3, "arrows_s": t5 - t4,
               "seg_contacts_arrows_s": (t2 - t0) + (t5 - t3)}

    letters = sorted(pieces)
    groups = group(letters, [c.pair for c in contacts])
    ordered = [pieces[k] for k in LETTERS if k in pieces]
    return Scene(frame, ordered, contacts, [g for g in groups if len(g) > 1],
                 singletons(groups),
                 [k for k in LETTERS if k not in pieces], grid, result.radius_cells, clearance,
                 timings, noise, strays)
