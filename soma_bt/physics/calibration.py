"""Calibration experiments in the simulated cell (paper §4.1): the UR5 strikes single pieces,
and strikes pieces into resting ones, while a fixed camera over the table records frames; the
vision module's colour segmentation tracks each piece's centroid per frame. The tracks and the
experiments' metadata are what `estimation.estimate` turns into physical parameters.

The reality is the sim backend's `SimCell` (true parameters drawn with the cell's reality gap and
the seed). Between experiments the pieces are set out on the table by hand (set-up); during an
experiment only the robot and physics move them. The tracks come from rendered frames only,
never from the simulator's state; the true parameters are returned beside them for evaluation.

Experiment geometry: every strike is along world +y through the piece's centre of mass, on a
back face wide enough for the finger pad; a pair collision puts the target's centre of mass on
the striker's line, so both impacts are central (the estimator's assumption).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from soma_bt.cell.config import CameraConfig, CellConfig
from soma_bt.cell.frame import Frame
from soma_bt.cell.sim import camera as sim_camera
from soma_bt.cell.sim.cell import SimCell, SimOptions
from soma_bt.cell.sim.motion import MotionStatus
from soma_bt.physics.estimation import (
    CalibrationEvents,
    Correction,
    Estimate,
    PairExperiment,
    StrikeExperiment,
    TrackPoint,
    correct_by_replay,
    estimate,
)
from soma_bt.physics.params import PhysicalParams
from soma_bt.soma.pieces import LETTERS, PIECES
from soma_bt.transforms import quaternion_from_matrix
from soma_bt.vision.raster import mask_points
from soma_bt.vision.segmentation import segment

Tracker = Callable[[Frame], dict[str, np.ndarray]]
"""A tracker maps one frame to the (x, y) world centroid (m) of every piece it sees."""


class CalibrationError(RuntimeError):
    """A calibration experiment could not be run (the message says which and why)."""


@dataclass(frozen=True)
class FixedCamera:
    """The calibration camera: fixed at the side of the strike line, looking across it at a low
    angle: the strikes run along the image rows, and the gripper body, which hangs just above
    the struck piece, stays above the piece's lower top faces in the image. Rendered small for
    speed."""

    position_m: tuple[float, float, float] = (0.5, 0.41, 0.25)
    look_at_m: tuple[float, float, float] = (0.0, 0.41, 0.0)
    width_px: int = 320
    height_px: int = 240
    fx_px: float = 500.0

    def config(self, base: CameraConfig) -> CameraConfig:
        """The camera model (pinhole intrinsics, depth range) as a CameraConfig."""
        return CameraConfig(width_px=self.width_px, height_px=self.height_px, fx_px=self.fx_px,
                            fy_px=self.fx_px, cx_px=(self.width_px - 1) / 2.0,
                            cy_px=(self.height_px - 1) / 2.0, near_m=0.1, far_m=2.0,
                            in_flange_xyz_m=base.in_flange_xyz_m,
                            in_flange_rpy_deg=base.in_flange_rpy_deg)

    def camera_to_world(self) -> np.ndarray:
        """4x4 pose of the optical frame: z towards `look_at_m`, x level (image rows level)."""
        pos = np.asarray(self.position_m, float)
        z = np.asarray(self.look_at_m, float) - pos
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        t = np.eye(4)
        t[:3, :3] = np.column_stack([x, np.cross(z, x), z])
        t[:3, 3] = pos
        return t


class SegmentationTracker:
    """Per-frame piece centroids from the vision module's HSV segmentation: each piece's mask
    pixels are deprojected with the depth image, and the mean (x, y) of the points on the top
    faces of its bottom layer (height one cube, locally level in the image) is its centroid.
    Those faces stay visible from a low side view even under the gripper body (which hangs just
    above a two-layer piece); faces only, because the side faces show more or less as the piece
    moves."""

    def __init__(self, cube_size_m: float, band_m: float = 0.002, level_tol_m: float = 0.0005,
                 min_points: int = 15) -> None:
        self.cube_size_m = cube_size_m
        self.band_m = band_m
        self.level_tol_m = level_tol_m
        self.min_points = min_points

    def __call__(self, frame: Frame) -> dict[str, np.ndarray]:
        """Letter -> (x, y) centroid (m) of every piece seen with enough top-face pixels."""
        seg = segment(frame.rgb)
        out: dict[str, np.ndarray] = {}
        for letter, piece in seg.pieces.items():
            uv, pts = mask_points(frame, piece)
            if len(pts) < self.min_points:
                continue
            # a level face: the pixel below in the image is on the same height
            x0, y0, w, h = piece.bbox
            z = np.full((h + 1, w), np.nan)
            z[uv[:, 1] - y0, uv[:, 0] - x0] = pts[:, 2]
            below = z[uv[:, 1] - y0 + 1, uv[:, 0] - x0]
            sel = ((np.abs(pts[:, 2] - self.cube_size_m) < self.band_m)
                   & (np.abs(below - pts[:, 2]) < self.level_tol_m))
            if sel.sum() >= self.min_points:
                out[letter] = pts[sel, :2].mean(axis=0)
        return out


# --- experiment geometry ----------------------------------------------------------------------

def _rz(yaw_rad: float) -> np.ndarray:
    """`transforms.rot_z` with exact quarter turns (cos and sin rounded there), which the
    experiments' piece placements are built on."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    if abs(c) < 1e-12 or abs(s) < 1e-12:  # exact quarter turns
        c, s = round(c), round(s)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], float)


def _covered_half_width(intervals: list[tuple[float, float]], centre: float) -> float:
    """Largest w with [centre - w, centre + w] inside the union of the intervals."""
    merged: list[list[float]] = []
    for a, b in sorted(intervals):
        if merged and a <= merged[-1][1] + 1e-9:
            merged[-1][1] = max(merged[-1][1], b)
        else:
            merged.append([a, b])
    for a, b in merged:
        if a - 1e-9 <= centre <= b + 1e-9:
            return max(min(centre - a, b - centre), 0.0)
    return 0.0


@dataclass(frozen=True)
class Placement:
    """A piece resting in its canonical rest pose turned by `yaw_rad` about z, for strikes
    along +y: its centre of mass, its rearmost (-y) and foremost (+y) extent relative to the
    centre of mass, and how far its back and front faces extend either side of the
    centre-of-mass line (0 when the rearmost point is a vertical edge)."""

    letter: str
    yaw_rad: float
    com_m: np.ndarray  # centre of mass relative to the canonical origin, world axes
    back_y_m: float
    front_y_m: float
    back_half_width_m: float
    front_half_width_m: float

    def rotation(self) -> np.ndarray:
        """World rotation of the canonical frame."""
        return _rz(self.yaw_rad)

    def origin_for(self, com_xy_m: np.ndarray, cube_size_m: float) -> np.ndarray:
        """Canonical-frame origin that puts the centre of mass at `com_xy_m` on the table."""
        return np.array([com_xy_m[0] - self.com_m[0], com_xy_m[1] - self.com_m[1],
                         cube_size_m / 2.0])


def _corners_xy(letter: str, cube_size_m: float, yaw_rad: float) -> tuple[np.ndarray,
                                                                           np.ndarray]:
    """Footprint corners (N, 2) of a piece turned by yaw, and its centre of mass (2,)."""
    cells = PIECES[letter].cells * cube_size_m
    h = cube_size_m / 2.0
    offsets = np.array([[dx, dy, 0.0] for dx in (-h, h) for dy in (-h, h)])
    pts = (cells[:, None, :] + offsets[None]).reshape(-1, 3) @ _rz(yaw_rad).T
    return pts[:, :2], (cells @ _rz(yaw_rad).T).mean(axis=0)[:2]


def placements(letter: str, cube_size_m: float) -> list[Placement]:
    """The four quarter-turn placements of a piece with their face room."""
    out = []
    for k in range(4):
        yaw = k * math.pi / 2.0
        cells = PIECES[letter].cells @ _rz(yaw).T * cube_size_m
        com = cells.mean(axis=0)
        ys = cells[:, 1]
        half = cube_size_m / 2.0
        back = [(x - half, x + half) for x, y, _ in cells if abs(y - ys.min()) < 1e-9]
        front = [(x - half, x + half) for x, y, _ in cells if abs(y - ys.max()) < 1e-9]
        out.append(Placement(letter, yaw, com, ys.min() - half - com[1],
                             ys.max() + half - com[1], _covered_half_width(back, com[0]),
                             _covered_half_width(front, com[0])))
    return out


def strike_placement(letter: str, cube_size_m: float, pad_half_width_m: float) -> Placement:
    """The placement whose back face gives the finger pad the most room (the pad must fit)."""
    best = max(placements(letter, cube_size_m), key=lambda p: p.back_half_width_m)
    if best.back_half_width_m < pad_half_width_m:
        raise CalibrationError(f"piece {letter}: no back face {2 * pad_half_width_m * 1000:.0f} "
                               "mm wide around its centre of mass")
    return best


def vertex_placement(letter: str, cube_size_m: float, step_deg: float = 0.05,
                     min_gap_m: float = 0.002) -> Placement:
    """A yaw that puts one vertical edge of the piece rearmost, straight behind its centre of
    mass, with the faces meeting there as far from square-on as possible: struck on that edge
    by a flat face moving along +y, the piece gets a central impact with a single contact line
    (a face-to-face contact would leave the solver free to spin both pieces)."""
    best: tuple[float, float] | None = None
    for deg in np.arange(0.0, 360.0, step_deg):
        yaw = math.radians(float(deg))
        corners, com = _corners_xy(letter, cube_size_m, yaw)
        rel = corners - com
        order = np.argsort(rel[:, 1])
        rear = rel[order[0]]
        others = rel[np.linalg.norm(rel - rear, axis=1) > 1e-9]
        if abs(rear[0]) > 1e-4 or others[:, 1].min() - rear[1] < min_gap_m:
            continue
        sharp = min(float(deg) % 90.0, 90.0 - float(deg) % 90.0)
        if best is None or sharp > best[0] + 1e-9:
            best = (sharp, yaw)
    if best is None:
        raise CalibrationError(f"piece {letter}: no yaw puts an edge behind its centre of mass")
    yaw = best[1]
    corners, com = _corners_xy(letter, cube_size_m, yaw)
    cells = PIECES[letter].cells @ _rz(yaw).T * cube_size_m
    rel = corners - com
    return Placement(letter, yaw, cells.mean(axis=0), float(rel[:, 1].min()),
                     float(rel[:, 1].max()), 0.0, 0.0)


def pair_placements(striker: str, target: str, cube_size_m: float,
                    pad_half_width_m: float) -> tuple[Placement, Placement]:
    """Striker and target placements for a central collision: the striker square-on, its back
    face fitting the finger pad and its front face wide around its centre-of-mass line; the
    target turned so that one of its vertical edges, straight behind its centre of mass, meets
    that front face."""
    fits = [a for a in placements(striker, cube_size_m) if a.back_half_width_m >= pad_half_width_m]
    if not fits:
        raise CalibrationError(f"pair {striker}->{target}: no back face of {striker} fits the "
                               "finger pad")
    a = max(fits, key=lambda p: p.front_half_width_m)
    if a.front_half_width_m < 0.004:
        raise CalibrationError(f"pair {striker}->{target}: the front face of {striker} is too "
                               "narrow around its centre of mass")
    return a, vertex_placement(target, cube_size_m)


# --- the experiments --------------------------------------------------------------------------

@dataclass
class CalibrationPlan:
    """Which experiments to run and how."""

    strike_letters: tuple[str, ...] = LETTERS
    pairs: tuple[tuple[str, str], ...] = tuple(
        (a, b) for x in LETTERS if x != "T" for a, b in (("T", x), (x, "T")))
    strike_speed_mps: float = 0.3
    pair_speed_mps: float = 0.6
    pair_gap_m: float = 0.06  # striker front face to target back face, first pair
    # successive pairs add 0, 1, 2, 3 steps to the gap: the collisions then fall at different
    # phases of the physics step, so the step's effect on restitution averages out
    pair_gap_step_m: float = 0.0011
    start_com_xy_m: tuple[float, float] = (0.0, 0.37)
    fps: float = 120.0
    camera: FixedCamera = field(default_factory=FixedCamera)
    still_time_s: float = 0.12  # recording stops once the tracks are still this long
    still_tol_m: float = 0.0003
    max_record_s: float = 2.5
    weigh_pieces: bool = True  # put the pieces on a scale: total_mass_kg in the events


@dataclass
class CalibrationRecord:
    """What a calibration run produced: tracks, event metadata, the reality's true values."""

    tracks: list[TrackPoint]
    events: CalibrationEvents
    true_params: PhysicalParams
    frames: int
    wall_time_s: float
    frame_log: list[Frame] = field(default_factory=list)


class _Recorder:
    """Renders the fixed camera and tracks the pieces every n physics steps."""

    def __init__(self, cell: SimCell, plan: CalibrationPlan, tracker: Tracker,
                 keep_frames: bool) -> None:
        self.cell = cell
        self.plan = plan
        self.tracker = tracker
        self.cam_cfg = plan.camera.config(cell.config.camera)
        self.pose = plan.camera.camera_to_world()
        self.every = max(1, int(round(1.0 / (plan.fps * cell.world.dt_s))))
        self.tracks: list[TrackPoint] = []
        self.frames = 0
        self.keep_frames = keep_frames
        self.frame_log: list[Frame] = []
        self._steps = 0

    def capture(self, letters: tuple[str, ...]) -> dict[str, np.ndarray]:
        """Render one frame, track it, store the samples of `letters`; returns them."""
        frame, _ = sim_camera.render(self.cell.world.client, self.pose, self.cam_cfg,
                                     self.cell.world.sim_time_s)
        self.frames += 1
        if self.keep_frames:
            self.frame_log.append(frame)
        seen = self.tracker(frame)
        for k in letters:
            if k in seen:
                x, y = seen[k]
                self.tracks.append(TrackPoint(frame.time_s, k, float(x), float(y)))
        return {k: v for k, v in seen.items() if k in letters}

    def tick(self, letters: tuple[str, ...]) -> dict[str, np.ndarray] | None:
        """Called after every physics step: captures on every n-th (returns its samples)."""
        self._steps += 1
        if self._steps % self.every == 0:
            return self.capture(letters)
        return None


class _Stillness:
    """Decides when to stop filming: the pieces have moved and are now still."""

    def __init__(self, letters: tuple[str, ...], plan: CalibrationPlan) -> None:
        self.letters = letters
        self.need = max(2, int(math.ceil(plan.still_time_s * plan.fps)))
        self.tol = plan.still_tol_m
        self.history: list[dict[str, np.ndarray]] = []
        self.first: dict[str, np.ndarray] = {}
        self.moved = False

    def done(self, seen: dict[str, np.ndarray]) -> bool:
        """Add one frame's samples; True once every piece is still after some motion."""
        for k, v in seen.items():
            self.first.setdefault(k, v)
            if np.linalg.norm(v - self.first[k]) > 0.002:
                self.moved = True
        self.history.append(seen)
        recent = self.history[-self.need:]
        if not self.moved or len(recent) < self.need:
            return False
        if any(len(h) < len(self.letters) for h in recent):
            return False
        span = max(float(np.max(np.ptp([h[k] for h in recent], axis=0))) for k in self.letters)
        return span < self.tol


def _strike(cell: SimCell, rec: _Recorder, letters: tuple[str, ...], contact_m: np.ndarray,
            speed_mps: float, plan: CalibrationPlan, what: str) -> tuple[float, float, dict]:
    """Run one strike along +y, filming from when the gripper sets off along its line until
    the pieces are still; returns (t_start, t_end, strike result)."""
    world = cell.world
    motion = cell.strike(contact_m, np.array([0.0, 1.0, 0.0]), speed_mps)
    filming, filmed = False, False
    still = _Stillness(letters, plan)
    t_start = t_end = world.sim_time_s
    while motion.poll() is MotionStatus.RUNNING:
        if not filming and not filmed:
            tcp = cell.tcp_position()
            if (tcp[2] < contact_m[2] + 0.01 and abs(tcp[0] - contact_m[0]) < 0.01
                    and np.linalg.norm(cell.robot.tcp_velocity()[0]) > 0.02):
                filming = True
                t_start = world.sim_time_s
        elif filming:
            seen = rec.tick(letters)
            if seen is not None and (still.done(seen)
                                     or world.sim_time_s - t_start > plan.max_record_s):
                filming, filmed = False, True
                t_end = world.sim_time_s
    if motion.status is not MotionStatus.SUCCEEDED or not motion.result.get("contact"):
        raise CalibrationError(f"{what}: strike failed: {motion.error or 'no contact'}")
    while not filmed:
        world.step(rec.every)
        seen = rec.capture(letters)
        t_end = world.sim_time_s
        filmed = still.done(seen) or t_end - t_start > plan.max_record_s
    return t_start, t_end, motion.result


def _tcp_height(cell: SimCell) -> float:
    """TCP height that puts the fingertips 6 mm above the table (the gripper body then clears
    the top of a two-layer piece, 2 cubes high)."""
    return cell.robot.gripper.tcp_above_tip_m + 0.006


def scale_reading_kg(mass_kg: Mapping[str, float], letters: Iterable[str]) -> float:
    """What a scale reads with the pieces `letters` on it: their masses summed in letter
    order. A fixed order, because a set of letters iterates in the order of the process's
    hash seed and a float sum's last bit follows the order: summed as the set came, the
    estimate (and every run planned with it) differed between processes."""
    return float(sum(mass_kg[k] for k in sorted(set(letters))))


def run_calibration(cfg: CellConfig, seed: int = 0, plan: CalibrationPlan | None = None,
                    tracker: Tracker | None = None, keep_frames: bool = False,
                    true_params: PhysicalParams | None = None) -> CalibrationRecord:
    """Run the plan's strike and pair experiments in a simulated cell whose reality is drawn
    with `seed` and the cell's reality gap (or `true_params`); returns the tracks, the events
    and the true values (for evaluation only)."""
    plan = CalibrationPlan() if plan is None else plan
    tracker = SegmentationTracker(cfg.task.cube_size_m) if tracker is None else tracker
    wall = time.perf_counter()
    cell = SimCell(cfg, seed=seed, true_params=true_params,
                   options=SimOptions(steps_per_poll=1, settle_time_s=0.2))
    try:
        world = cell.world
        size = cfg.task.cube_size_m
        pad_half = cell.robot.gripper.pad_size_m[1] / 2.0 + 0.001
        pad_thick = cell.robot.gripper.pad_size_m[0]
        rec = _Recorder(cell, plan, tracker, keep_frames)
        events = CalibrationEvents()
        com0 = np.asarray(plan.start_com_xy_m, float)
        z_tcp = _tcp_height(cell)
        for letter in plan.strike_letters:
            pl = strike_placement(letter, size, pad_half)
            world.add_piece(letter, pl.origin_for(com0, size),
                            quaternion_from_matrix(pl.rotation()))
            world.settle(0.5)
            contact = np.array([com0[0], com0[1] + pl.back_y_m - pad_thick, z_tcp])
            t0, t1, res = _strike(cell, rec, (letter,), contact, plan.strike_speed_mps, plan,
                                  f"strike {letter}")
            events.strikes.append(StrikeExperiment(letter, t0, t1,
                                                   float(res["contact_speed_mps"]),
                                                   plan.strike_speed_mps))
            world.remove_piece(letter)
        for k, (striker, target) in enumerate(plan.pairs):
            pa, pb = pair_placements(striker, target, size, pad_half)
            gap = plan.pair_gap_m + (k % 4) * plan.pair_gap_step_m
            com_b = com0 + np.array([0.0, pa.front_y_m + gap - pb.back_y_m])
            world.add_piece(striker, pa.origin_for(com0, size),
                            quaternion_from_matrix(pa.rotation()))
            world.add_piece(target, pb.origin_for(com_b, size),
                            quaternion_from_matrix(pb.rotation()))
            world.settle(0.5)
            contact = np.array([com0[0], com0[1] + pa.back_y_m - pad_thick, z_tcp])
            t0, t1, res = _strike(cell, rec, (striker, target), contact, plan.pair_speed_mps,
                                  plan, f"pair {striker}->{target}")
            events.pairs.append(PairExperiment(striker, target, t0, t1,
                                               float(res["contact_speed_mps"]),
                                               plan.pair_speed_mps))
            world.remove_piece(striker)
            world.remove_piece(target)
        truth = cell.true_params
        assert truth is not None
        if plan.weigh_pieces:
            weighed = set(plan.strike_letters) | {k for pair in plan.pairs for k in pair}
            events.total_mass_kg = scale_reading_kg(truth.mass_kg, weighed)
        return CalibrationRecord(rec.tracks, events, truth, rec.frames,
                                 time.perf_counter() - wall, rec.frame_log)
    finally:
        cell.close()


def plan_for_events(events: CalibrationEvents) -> CalibrationPlan:
    """The calibration plan that recorded `events`, assuming the experiments were set out as this
    module sets them out (placements, gaps, start position): its strikes and pairs in order, at
    their commanded speeds (else the mean measured one). Raises CalibrationError when the
    commanded speeds differ between experiments of one kind, which this module's plans never
    do."""
    def speed(commanded: list[float | None], measured: list[float | None], what: str,
              default: float) -> float:
        given = sorted({round(v, 6) for v in commanded if v is not None})
        if len(given) > 1:
            raise CalibrationError(f"the {what} were commanded at {len(given)} different "
                                   "speeds: not a soma-bt calibration plan, so they cannot be "
                                   "replayed")
        seen = [v for v in measured if v is not None]
        return given[0] if given else float(np.mean(seen)) if seen else default

    base = CalibrationPlan()
    return CalibrationPlan(
        strike_letters=tuple(s.piece for s in events.strikes),
        pairs=tuple((q.striker, q.target) for q in events.pairs),
        strike_speed_mps=speed([s.commanded_speed_mps for s in events.strikes],
                               [s.gripper_speed_mps for s in events.strikes], "strikes",
                               base.strike_speed_mps),
        pair_speed_mps=speed([q.commanded_speed_mps for q in events.pairs],
                             [q.gripper_speed_mps for q in events.pairs], "pair collisions",
                             base.pair_speed_mps),
        weigh_pieces=events.total_mass_kg is not None)


@dataclass
class Replay:
    """An estimate corrected by replay (`estimation.correct_by_replay`)."""

    estimate: Estimate  # corrected
    corrections: list[Correction]  # each with the value read back from the replay
    wall_time_s: float


def replay_corrected(cfg: CellConfig, raw: Estimate, plan: CalibrationPlan,
                     defaults: PhysicalParams) -> Replay:
    """Replay `plan` in a simulated cell whose truth is `raw.params` (the virtual world the
    planner will use: same engine, same contact settings), estimate from its tracks as from the
    recorded ones, and correct `raw` by the estimator's bias that shows. About as long as the
    calibration itself (35-45 s for the full plan here)."""
    wall = time.perf_counter()
    rec = run_calibration(cfg, plan=plan, true_params=raw.params)
    replayed = estimate(rec.tracks, rec.events, defaults)
    corrected, fixes = correct_by_replay(raw, replayed)
    return Replay(corrected, fixes, time.perf_counter() - wall)
