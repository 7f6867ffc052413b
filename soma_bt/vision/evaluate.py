"""Evaluation of the vision module against simulator truth (evaluation code: it reads the true
state and the renderer's segmentation buffer, which the vision pipeline never does).

Scenes are built in a `SimWorld`, rendered from the scan camera, perceived, and compared with
the truth: detection and identity of every visible piece, the isolated/clustered judgement of
every pair against the exact `pairwise_distances` at the clearance, and pose errors.

Scene kinds: *formation* (a shipped or seeded random formation placed on the table) and
*scattered* (pieces in random rest poses and yaws at random places, some placed next to another
piece at a gap drawn around the clearance or touching).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from soma_bt.cell.config import CellConfig, rpy_matrix
from soma_bt.cell.frame import Frame
from soma_bt.cell.sim.camera import render
from soma_bt.cell.sim.world import SimWorld
from soma_bt.physics.params import nominal_params
from soma_bt.soma.distance import PieceGeometry, pairwise_distances, piece_distance
from soma_bt.soma.formation import load_formation, piece_poses_world, shipped_formation_names
from soma_bt.soma.generate import random_formation
from soma_bt.soma.pieces import LETTERS, PIECES, ROTATIONS, normalised, rest_pose_of, rest_poses
from soma_bt.transforms import pose_of, quaternion_from_matrix, rot_z
from soma_bt.vision.degrade import add_noise
from soma_bt.vision.scene import Scene, VisionParams, perceive

SCAN_CAMERA_XYZ_M = (0.0, 0.45, 0.5)  # straight down over the workspace centre
SCAN_CAMERA_RPY_DEG = (180.0, 0.0, 0.0)
MIN_VISIBLE_PX = 100  # a piece with fewer true pixels need not be detected
TILT_LIMIT_DEG = 5.0  # a piece tilted more than this is in no rest pose


def scan_camera() -> np.ndarray:
    """4x4 camera_to_world of the evaluation scan camera."""
    return pose_of(SCAN_CAMERA_XYZ_M, rpy_matrix(SCAN_CAMERA_RPY_DEG))


@dataclass
class TruthPiece:
    """True state of one piece: cube centres (N, 3), canonical-frame rotation, rest pose
    index (None when tilted or in no rest orientation), base level and visible pixels."""

    letter: str
    centres_m: np.ndarray
    rotation: np.ndarray
    rest_index: int | None
    base_level: int
    visible_px: int


@dataclass
class EvalScene:
    """A rendered evaluation scene with its truth: per-piece state, exact pairwise distances
    and the renderer's per-pixel segmentation as letter indices (-1 elsewhere)."""

    name: str
    kind: str
    n_pieces: int
    flat: bool
    frame: Frame
    truth: dict[str, TruthPiece]
    distances_m: dict[tuple[str, str], float]
    true_labels: np.ndarray


def true_rest(letter: str, rotation: np.ndarray, centres_m: np.ndarray,
              cube_m: float) -> tuple[int | None, int]:
    """(rest pose index or None, base level) of a piece from its true rotation and cubes."""
    up = rotation.T @ np.array([0.0, 0.0, 1.0])
    axis = int(np.argmax(np.abs(up)))
    base = int(round(float(centres_m[:, 2].min()) / cube_m - 0.5))
    if math.degrees(math.acos(min(1.0, abs(float(up[axis]))))) > TILT_LIMIT_DEG:
        return None, base
    want = np.zeros(3, int)
    want[axis] = int(np.sign(up[axis]))
    for rot in ROTATIONS:
        if np.array_equal(rot[2], want):
            pose = rest_pose_of(letter, PIECES[letter].cells @ rot.T)
            return (None if pose is None else pose.index), base
    return None, base


def _symmetries(letter: str) -> list[np.ndarray]:
    key = normalised(PIECES[letter].cells)
    return [rot.astype(float) for rot in ROTATIONS
            if normalised(PIECES[letter].cells @ rot.T) == key]


def rotation_error_deg(letter: str, r_true: np.ndarray, r_est: np.ndarray) -> float:
    """Smallest rotation angle (deg) between the true and estimated orientation over the
    piece's own symmetries."""
    best = 180.0
    for sym in _symmetries(letter):
        rel = r_true.T @ r_est @ sym.T
        angle = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(rel) - 1.0) / 2.0))))
        best = min(best, angle)
    return best


def _capture(world: SimWorld, cfg: CellConfig, name: str, kind: str, flat: bool) -> EvalScene:
    frame, seg_ids = render(world.client, scan_camera(), cfg.camera)
    cube = cfg.task.cube_size_m
    truth = {}
    geoms = world.geometries()
    for g in geoms:
        rest, base = true_rest(g.letter, g.rotation, g.centres_m, cube)
        body = world.piece_ids[g.letter]
        truth[g.letter] = TruthPiece(g.letter, g.centres_m, g.rotation, rest, base,
                                     int((seg_ids == body).sum()))
    labels = np.full(seg_ids.shape, -1, np.int8)
    for letter, body in world.piece_ids.items():
        labels[seg_ids == body] = LETTERS.index(letter)
    return EvalScene(name, kind, len(geoms), flat, frame, truth, pairwise_distances(geoms),
                     labels)


def formation_scene(cfg: CellConfig, formation_name: str | None, seed: int,
                    n_pieces: int = 7, flat: bool = False) -> EvalScene:
    """A shipped formation (by name) or a random one (name None: `n_pieces`, `flat`), placed at
    a seeded random yaw and offset near the workspace centre, settled and rendered."""
    rng = np.random.default_rng([seed, 7])
    form = load_formation(formation_name) if formation_name else \
        random_formation(n_pieces, seed, flat=flat)
    cube = cfg.task.cube_size_m
    centre = cfg.workspace_centre_m() + rng.uniform(-0.04, 0.04, 2)
    poses = piece_poses_world(form, cube, centre, float(rng.uniform(0, 2 * math.pi)))
    world = SimWorld(cfg, nominal_params(cfg))
    try:
        for letter, (pos, quat) in poses.items():
            world.add_piece(letter, pos, quat, pitch_m=cube + form.gap_m)
        world.settle(1.0)
        flat_form = all(int(c[:, 2].max()) == 0 for c in form.pieces.values())
        return _capture(world, cfg, form.name, "formation", flat_form)
    finally:
        world.close()


def _geometry(letter: str, origin: np.ndarray, rot: np.ndarray, cube: float) -> PieceGeometry:
    return PieceGeometry(letter, origin + (PIECES[letter].cells * cube) @ rot.T, rot, cube)


def resting_origin(letter: str, rot: np.ndarray, xy: np.ndarray, cube: float) -> np.ndarray:
    """Canonical-frame origin (3,) putting a piece with rotation `rot` at (x, y), its lowest
    cubes on the table (10 um above it)."""
    low = float(((PIECES[letter].cells * cube) @ rot.T)[:, 2].min())
    return np.array([xy[0], xy[1], cube / 2.0 - low + 1e-5])


def scattered_scene(cfg: CellConfig, n_pieces: int, seed: int, flat: bool,
                    near_share: float = 0.6) -> EvalScene:
    """Pieces in random rest poses (the flattest when `flat`) and yaws at random places; each
    piece after the first is, with probability `near_share`, put next to a placed piece at a
    gap drawn touching (0.2-0.5 mm, a third of them) or within +-6 mm of the clearance."""
    rng = np.random.default_rng([seed, 11])
    cube = cfg.task.cube_size_m
    clearance = cfg.task.clearance_m
    lo = np.asarray(cfg.workspace.min_m) + 0.03
    hi = np.asarray(cfg.workspace.max_m) - 0.03
    letters = [str(k) for k in rng.choice(np.array(LETTERS), n_pieces, replace=False)]
    placed: list[PieceGeometry] = []
    poses: list[tuple[str, np.ndarray, np.ndarray]] = []
    for letter in letters:
        options = rest_poses(letter)
        rest = options[0] if flat else options[int(rng.integers(len(options)))]
        for _attempt in range(200):
            rot = rot_z(float(rng.uniform(0, 2 * math.pi))) @ rest.rotation.astype(float)
            if placed and rng.random() < near_share:
                anchor = placed[int(rng.integers(len(placed)))]
                target = float(rng.uniform(2e-4, 5e-4)) if rng.random() < 1 / 3 else \
                    float(clearance + rng.uniform(-0.006, 0.006))
                direction = rot_z(float(rng.uniform(0, 2 * math.pi)))[:2, 0]
                start = anchor.centres_m.mean(axis=0)[:2]
                t_lo, t_hi = 0.0, 0.25
                for _ in range(40):
                    t = (t_lo + t_hi) / 2
                    cand = _geometry(letter, resting_origin(letter, rot, start + direction * t,
                                                             cube), rot, cube)
                    if piece_distance(cand, anchor) < target:
                        t_lo = t
                    else:
                        t_hi = t
                origin = resting_origin(letter, rot, start + direction * t_hi, cube)
            else:
                origin = resting_origin(letter, rot, rng.uniform(lo, hi), cube)
            cand = _geometry(letter, origin, rot, cube)
            centroid = cand.centres_m.mean(axis=0)[:2]
            if np.any(centroid < lo) or np.any(centroid > hi):
                continue
            if all(piece_distance(cand, other) >= 1.5e-4 for other in placed):
                placed.append(cand)
                poses.append((letter, origin, rot))
                break
    world = SimWorld(cfg, nominal_params(cfg))
    try:
        for letter, origin, rot in poses:
            world.add_piece(letter, origin, quaternion_from_matrix(rot))
        world.settle(0.5)
        name = f"scattered-{n_pieces}-s{seed}" + ("-flat" if flat else "")
        return _capture(world, cfg, name, "scattered", flat)
    finally:
        world.close()


def scene_specs(n_scenes: int, seed: int = 0) -> list[tuple[str, dict]]:
    """A deterministic mix of scene specifications (kind, kwargs): every shipped formation,
    random formations and scattered scenes of 3, 4 and 7 pieces, flat and mixed."""
    specs: list[tuple[str, dict]] = []
    shipped = shipped_formation_names()
    i = 0
    while len(specs) < n_scenes:
        slot = i % 4
        n = (3, 4, 7)[(i // 4) % 3]
        flat = (i // 12) % 2 == 0
        s = seed * 100003 + i
        if slot == 0 and i // 4 < 2 * len(shipped):
            specs.append(("formation", {"formation_name": shipped[(i // 4) % len(shipped)],
                                        "seed": s}))
        elif slot in (0, 1):
            specs.append(("formation", {"formation_name": None, "seed": s, "n_pieces": n,
                                        "flat": flat}))
        else:
            specs.append(("scattered", {"seed": s, "n_pieces": n, "flat": flat}))
        i += 1
    return specs


def build_scene(cfg: CellConfig, kind: str, kwargs: dict) -> EvalScene:
    """Build one scene from a specification returned by `scene_specs`."""
    if kind == "formation":
        return formation_scene(cfg, **kwargs)
    return scattered_scene(cfg, **kwargs)


def iter_scenes(cfg: CellConfig, n_scenes: int, seed: int = 0) -> Iterator[EvalScene]:
    """Build and render the scenes of `scene_specs` one by one."""
    for kind, kwargs in scene_specs(n_scenes, seed):
        yield build_scene(cfg, kind, kwargs)


# --- comparison -------------------------------------------------------------------------------


@dataclass
class PairResult:
    """One pair of visible pieces: true distance, true and perceived closeness."""

    pair: tuple[str, str]
    distance_m: float
    true_close: bool
    perceived_close: bool

    @property
    def agrees(self) -> bool:
        """True when vision's judgement matches the truth."""
        return self.true_close == self.perceived_close


@dataclass
class PoseResult:
    """Pose errors of one detected visible piece."""

    letter: str
    position_error_m: float
    rotation_error_deg: float
    rest_correct: bool
    confidence: float
    occluded_share: float


@dataclass
class SceneResult:
    """Everything compared in one scene."""

    name: str
    kind: str
    n_pieces: int
    flat: bool
    visible: list[str]
    detected: list[str]
    missed: list[str]
    false_detections: list[str]
    wrong_identity: list[str]
    mask_iou: dict[str, float] = field(default_factory=dict)
    pairs: list[PairResult] = field(default_factory=list)
    poses: list[PoseResult] = field(default_factory=list)
    timings_s: dict[str, float] = field(default_factory=dict)


def compare(es: EvalScene, scene: Scene, cfg: CellConfig) -> SceneResult:
    """Compare a perceived scene with its truth."""
    clearance_m, cube = cfg.task.clearance_m, cfg.task.cube_size_m
    visible = sorted(k for k, t in es.truth.items() if t.visible_px >= MIN_VISIBLE_PX)
    detected = sorted(p.letter for p in scene.pieces)
    missed = [k for k in visible if k not in detected]
    false = [k for k in detected if k not in es.truth or es.truth[k].visible_px == 0]
    ious = {}  # mask IoU with the renderer's truth; below 0.5 counts as a wrong identity
    for p in scene.pieces:
        t = es.truth.get(p.letter)
        if t is None or t.visible_px < MIN_VISIBLE_PX:
            continue
        true_mask = es.true_labels == LETTERS.index(p.letter)
        ious[p.letter] = float((p.mask & true_mask).sum() / max(1, (p.mask | true_mask).sum()))
    wrong = sorted(k for k, iou in ious.items() if iou < 0.5)
    close = {c.pair for c in scene.contacts}
    res = SceneResult(es.name, es.kind, es.n_pieces, es.flat, visible, detected, missed, false,
                      wrong, ious, timings_s=dict(scene.timings_s))
    seen = [k for k in visible if k in detected]
    for i, a in enumerate(seen):
        for b in seen[i + 1:]:
            pair = tuple(sorted((a, b)))
            d = es.distances_m[pair]
            res.pairs.append(PairResult(pair, d, d < clearance_m, pair in close))
    for p in scene.pieces:
        t = es.truth.get(p.letter)
        if t is None or t.visible_px < MIN_VISIBLE_PX:
            continue
        pos_err = float(np.linalg.norm(p.pose.position_m - t.centres_m.mean(axis=0)))
        rot_err = rotation_error_deg(p.letter, t.rotation, p.pose.rotation)
        rest_ok = p.pose.rest_index == t.rest_index and p.pose.base_level == t.base_level
        top_px = max(1.0, _expected_px(t, scene.frame, cube))
        res.poses.append(PoseResult(p.letter, pos_err, rot_err, rest_ok, p.confidence,
                                    max(0.0, 1.0 - t.visible_px / top_px)))
    return res


def _expected_px(t: TruthPiece, frame: Frame, cube_m: float) -> float:
    """Rough pixel count of a piece's tops if nothing occluded it (for the occlusion share)."""
    focal = float(frame.intrinsics[0, 0])
    cam_z = (t.centres_m - frame.camera_to_world[:3, 3]) @ frame.camera_to_world[:3, 2]
    columns: list[np.ndarray] = []
    for c in t.centres_m[:, :2]:
        if all(np.linalg.norm(c - d) > cube_m / 2 for d in columns):
            columns.append(c)
    return len(columns) * (focal * cube_m / float(cam_z.mean())) ** 2


@dataclass
class Summary:
    """Benchmark figures over many scenes (see `summarise`)."""

    n_scenes: int
    n_visible: int
    n_missed: int
    n_false: int
    n_wrong_identity: int
    mask_iou_median: float
    n_pairs: int
    pair_agreement: float
    n_disagree: int
    n_disagree_outside_3mm: int
    position_median_mm: float
    position_p90_mm: float
    rotation_median_deg: float
    rotation_p90_deg: float
    rest_correct: float
    n_poses: int
    timings_median_ms: dict[str, float]


def summarise(results: list[SceneResult], clearance_m: float,
              band_m: float = 0.003) -> Summary:
    """Aggregate scene results: detection, pair agreement (and disagreements further than
    `band_m` from the clearance), pose error medians / 90th percentiles, rest-pose accuracy,
    median timings."""
    pairs = [p for r in results for p in r.pairs]
    disagree = [p for p in pairs if not p.agrees]
    outside = [p for p in disagree if abs(p.distance_m - clearance_m) > band_m]
    poses = [p for r in results for p in r.poses]
    pos = np.array([p.position_error_m for p in poses]) * 1000 if poses else np.zeros(1)
    rot_ok = [p.rotation_error_deg for p in poses if p.rest_correct]
    rot = np.array(rot_ok) if rot_ok else np.zeros(1)
    keys = sorted({k for r in results for k in r.timings_s})
    timings = {k: float(np.median([r.timings_s[k] for r in results if k in r.timings_s])) * 1000
               for k in keys}
    return Summary(
        len(results), sum(len(r.visible) for r in results), sum(len(r.missed) for r in results),
        sum(len(r.false_detections) for r in results),
        sum(len(r.wrong_identity) for r in results),
        float(np.median([v for r in results for v in r.mask_iou.values()] or [0.0])), len(pairs),
        1.0 - len(disagree) / max(1, len(pairs)), len(disagree), len(outside),
        float(np.median(pos)), float(np.percentile(pos, 90)), float(np.median(rot)),
        float(np.percentile(rot, 90)),
        sum(p.rest_correct for p in poses) / max(1, len(poses)), len(poses), timings)


def run(cfg: CellConfig, n_scenes: int, seed: int = 0, noise: bool = False,
        params: VisionParams | None = None) -> tuple[list[SceneResult], list[SceneResult]]:
    """Build, perceive and compare `n_scenes` scenes; returns (clean results, noisy results)
    (the noisy list is empty unless `noise`). Noisy frames get RGB sigma 5/255, depth sigma
    1 mm and a brightness factor alternating 0.7 / 1.3."""
    clean, noisy = [], []
    for i, es in enumerate(iter_scenes(cfg, n_scenes, seed)):
        t0 = time.perf_counter()
        scene = perceive(es.frame, cfg, params=params)
        scene.timings_s["perceive_s"] = time.perf_counter() - t0
        clean.append(compare(es, scene, cfg))
        if noise:
            rng = np.random.default_rng([seed, i, 99])
            frame = add_noise(es.frame, rng, brightness=0.7 if i % 2 == 0 else 1.3)
            t0 = time.perf_counter()
            scene = perceive(frame, cfg, params=params)
            scene.timings_s["perceive_s"] = time.perf_counter() - t0
            noisy.append(compare(es, scene, cfg))
    return clean, noisy
