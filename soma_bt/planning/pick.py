"""The pick planner: a grasp for an isolated piece, checked against every neighbour, a place
pose above the bin, and the order of the picks (paper §5.2.2: nearest to the gripper first).

Grasp candidates. For each of the piece's two horizontal axes a (the finger closing axis) and
each row of cubes along a (cubes sharing the same coordinate across a, any layer), the fingers
close on the row's two end faces: the grasp is centred on the row, the width is the row's
length. Rows whose cubes are not contiguous are skipped. A candidate is kept when

- the open pads, lowered around the row, touch no other cube of the piece itself, and
- neither open pad (nor the gripper body, for neighbours taller than the pads' top) comes
  within `margin_m` of any neighbour's footprint (the finger-clearance check),
- the grasp pose is reachable (UR5 inverse kinematics).

A piece standing on its edges (vision's free fit of a `Scene.tilted` piece: no face down)
is grasped across a canonical axis that lies level (within `LEVEL_TOLERANCE`): the faces
normal to it stand vertical. Its rows are the lines of cubes along that axis; the pads'
sweep may graze the piece's own cubes by `EDGE_OWN_TOLERANCE_M` (the fit's error). A P on two
cube edges is so grasped across its hub and the cube beside it, 50 mm wide, by the L-shaped
face on one side and the raised cube's face on the other. When no such grasp is valid the
piece is planned in its face-lying pose, as before the fit.

The best candidate is the narrowest grasp nearest the piece's centre of mass (across one cube
where possible), with the widest finger slack that stays clear of the neighbours.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from soma_bt.cell.config import CellConfig
from soma_bt.cell.paths import down_rotation
from soma_bt.cell.safety import SafetyEnvelope, SafetyError
from soma_bt.footprints import (
    open_pads_xy,
    polygon_distance,
    rectangle_xy,
)
from soma_bt.planning.plans import PickPlan
from soma_bt.planning.virtual_world import (
    PerceivedPiece,
    perceived_piece,
    perceived_pieces,
)
from soma_bt.robot import ur5
from soma_bt.robot.ur5 import UR5Params
from soma_bt.soma.pieces import LETTERS, PIECES
from soma_bt.transforms import pose_of, rot_z
from soma_bt.vision.scene import Scene

PLACE_ABOVE_FLOOR_M = 0.03       # release height above the bin walls
SLACKS_M = (0.010, 0.008, 0.006, 0.004)   # finger clearance to the piece per side, tried in turn
LEVEL_TOLERANCE = 0.17           # |z component| of a canonical axis counted level (~10 deg)
EDGE_OWN_TOLERANCE_M = 0.002     # own cubes the pads may graze on a piece on its edges


@dataclass(frozen=True)
class GraspCandidate:
    """One way to grasp a piece: closing axis (unit, table plane), centre, width, height."""

    axis_xy: np.ndarray
    centre_xy: np.ndarray
    width_m: float
    offset_m: float              # horizontal distance of the grasp centre from the COM
    fingertip_z_m: float
    own_tolerance_m: float = 0.0  # how far the pads' sweep may reach into the piece's cubes

    @property
    def yaw_rad(self) -> float:
        """Yaw of the closing axis about world z, in (-pi/2, pi/2]."""
        yaw = math.atan2(self.axis_xy[1], self.axis_xy[0])
        if yaw <= -math.pi / 2:
            yaw += math.pi
        elif yaw > math.pi / 2:
            yaw -= math.pi
        return yaw


def horizontal_axes(piece: PerceivedPiece) -> list[np.ndarray]:
    """The piece's two most horizontal canonical axes, as unit vectors in the table plane."""
    rot = np.asarray(piece.rotation, float)
    order = np.argsort(np.abs(rot[2, :]))[:2]
    out = []
    for k in order:
        v = rot[:2, k]
        out.append(v / np.linalg.norm(v))
    return out


def lies_on_a_face(piece: PerceivedPiece) -> bool:
    """Whether every canonical axis of the piece is level or vertical (a face down)."""
    z = np.abs(np.asarray(piece.rotation, float)[2, :])
    return bool(np.all(np.minimum(z, 1.0 - z) < LEVEL_TOLERANCE))


def grasp_candidates(piece: PerceivedPiece, cfg: CellConfig) -> list[GraspCandidate]:
    """Every row grasp of the piece (see the module doc), before any clearance check."""
    if not lies_on_a_face(piece):
        return edge_grasp_candidates(piece, cfg)
    size = piece.cube_size_m
    pitch = piece.cube_pitch_m
    g = cfg.gripper_geometry()
    pad_z = g.pad_size_m[2]
    com = piece.centroid_m[:2]
    cubes = piece.cubes_m
    tip = max(0.004, piece.top_m() + 0.002 - pad_z)
    out = []
    for a in horizontal_axes(piece):
        b = np.array([-a[1], a[0]])
        along = (cubes[:, :2] - com) @ a
        across = (cubes[:, :2] - com) @ b
        # Rows and their steps are counted in cubes from a cube, where they are whole numbers;
        # from the centre of mass (half a cube off for Z, A and B) rounding split one row in
        # two or merged two rows into one.
        step_along = np.round((along - along[0]) / pitch).astype(int)
        step_across = np.round((across - across[0]) / pitch).astype(int)
        rows: dict[int, list[int]] = {}
        for i, c in enumerate(step_across):
            rows.setdefault(int(c), []).append(i)
        for members in rows.values():
            idx = step_along[members]
            steps = sorted(set(idx.tolist()))
            if steps[-1] - steps[0] + 1 != len(steps):
                continue                                    # a hole in the row
            lo, hi = along[members].min(), along[members].max()
            width = float(hi - lo + size)
            if width > g.stroke_m - 2 * SLACKS_M[-1]:
                continue
            mid_along = 0.5 * (lo + hi)
            mid_across = float(across[members].mean())
            centre = com + mid_along * a + mid_across * b
            out.append(GraspCandidate(a, centre, width, float(np.linalg.norm(centre - com)),
                                      tip))
    return out


def edge_grasp_candidates(piece: PerceivedPiece, cfg: CellConfig) -> list[GraspCandidate]:
    """Row grasps of a piece on its edges: across each level canonical axis, on each line of
    cubes along it (see the module doc); none when no axis lies level."""
    size = piece.cube_size_m
    g = cfg.gripper_geometry()
    rot = np.asarray(piece.rotation, float)
    cells = PIECES[piece.letter].cells
    cubes = piece.cubes_m
    com = piece.centroid_m[:2]
    tip = max(0.004, piece.top_m() + 0.002 - g.pad_size_m[2])
    out = []
    for k in range(3):
        if abs(rot[2, k]) >= LEVEL_TOLERANCE:
            continue
        a = rot[:2, k] / np.linalg.norm(rot[:2, k])
        b = np.array([-a[1], a[0]])
        rest = [j for j in range(3) if j != k]
        rows: dict[tuple[int, int], list[int]] = {}
        for i, cell in enumerate(cells):
            rows.setdefault((int(cell[rest[0]]), int(cell[rest[1]])), []).append(i)
        for members in rows.values():
            steps = sorted(int(cells[i, k]) for i in members)
            if steps[-1] - steps[0] + 1 != len(steps):
                continue                                    # a hole in the row
            along = (cubes[members, :2] - com) @ a
            width = float(along.max() - along.min() + size)
            if width > g.stroke_m - 2 * SLACKS_M[-1]:
                continue
            centre = com + 0.5 * (along.min() + along.max()) * a \
                + float(((cubes[members, :2] - com) @ b).mean()) * b
            out.append(GraspCandidate(a, centre, width, float(np.linalg.norm(centre - com)),
                                      tip, EDGE_OWN_TOLERANCE_M))
    return out


def _pad_rects(c: GraspCandidate, opening_m: float, cfg: CellConfig,
               grow_m: float = 0.0) -> list[np.ndarray]:
    """Footprints of the two open finger pads (grown by `grow_m`)."""
    pad_t, pad_w, _ = cfg.gripper_geometry().pad_size_m
    return open_pads_xy(c.centre_xy, c.axis_xy, opening_m, pad_t, pad_w, grow_m)


def _body_rect(c: GraspCandidate, cfg: CellConfig, grow_m: float = 0.0) -> np.ndarray:
    bx, by, _ = cfg.gripper_geometry().body_size_m
    return rectangle_xy(c.centre_xy, c.axis_xy, bx / 2 + grow_m, by / 2 + grow_m)


def finger_clearance(c: GraspCandidate, opening_m: float, piece: PerceivedPiece,
                     others: list[PerceivedPiece], cfg: CellConfig) -> float:
    """Smallest distance from the open pads (or the gripper body, over neighbours taller than
    the pads' top) to a neighbour's footprint; negative when the pads would hit the piece's
    own cubes outside the grasped row."""
    pad_z = cfg.gripper_geometry().pad_size_m[2]
    pads = _pad_rects(c, opening_m, cfg)
    # Own cubes: the pads sweep from the open position to the row's end faces.
    pad_t = cfg.gripper_geometry().pad_size_m[0]
    for sign in (1.0, -1.0):
        inner = c.width_m / 2 + c.own_tolerance_m
        outer = opening_m / 2 + pad_t
        centre = c.centre_xy + sign * 0.5 * (inner + outer) * c.axis_xy
        sweep = rectangle_xy(centre, c.axis_xy, 0.5 * (outer - inner) - 1e-4,
                             cfg.gripper_geometry().pad_size_m[1] / 2)
        for poly in piece.cube_polygons_xy():
            if polygon_distance(sweep, poly) <= 0.0:
                return -1.0
    best = math.inf
    body = _body_rect(c, cfg)
    body_bottom = c.fingertip_z_m + pad_z
    for o in others:
        tops = o.cube_tops_m()
        for poly, top in zip(o.cube_polygons_xy(), tops, strict=True):
            for pad in pads:
                best = min(best, polygon_distance(pad, poly))
            if top > body_bottom - 0.002:
                best = min(best, polygon_distance(body, poly))
        if best <= 0.0:
            return 0.0
    return best


def reachable(cfg: CellConfig, grasp_m: np.ndarray, yaw_rad: float) -> bool:
    """True when the UR5 can put the TCP at the grasp pose (fingers down, closing axis at yaw,
    or the half turn of it)."""
    g = cfg.gripper_geometry()
    base = pose_of(cfg.robot.base_position_m, rot_z(math.radians(cfg.robot.base_yaw_deg)))
    for yaw in (yaw_rad, yaw_rad + math.pi):
        target = pose_of(grasp_m, down_rotation(yaw))
        if ur5.ik(np.linalg.inv(base) @ target, np.array(ur5.HOME_Q), UR5Params(),
                  g.tcp_transform()) is not None:
            return True
    return False


def place_position(cfg: CellConfig, letter: str) -> np.ndarray:
    """Release point above the bin: one of a 2 x 2 grid of spots (by letter), so pieces land
    side by side; at the bin walls' height plus `PLACE_ABOVE_FLOOR_M`."""
    b = cfg.bin
    k = LETTERS.index(letter) % 4 if letter in LETTERS else 0
    dx = (b.size_m[0] / 4) * (1 if k % 2 else -1)
    dy = (b.size_m[1] / 4) * (1 if k // 2 else -1)
    return np.array([b.centre_m[0] + dx, b.centre_m[1] + dy,
                     b.wall_height_m + PLACE_ABOVE_FLOOR_M])


def plan_pick(scene: Scene, letter: str, cfg: CellConfig, *,
              margin_m: float = 0.003, rank: int = 0) -> PickPlan | None:
    """Grasp and place for one perceived piece; None when the piece is not in the scene or no
    grasp keeps both open fingers at least `margin_m` from every neighbour. `rank` picks the
    rank-th best grasp (cycling through the valid ones): a retry after a failed grasp tries
    the next one instead of repeating what just failed. A piece on its edges with no valid
    grasp across a level axis is planned in its face-lying pose (see the module doc)."""
    start = time.perf_counter()
    pieces = perceived_pieces(scene)
    piece = next((pc for pc in pieces if pc.letter == letter), None)
    if piece is None:
        return None
    others = [pc for pc in pieces if pc.letter != letter]
    valid = _valid_grasps(piece, others, cfg, margin_m)
    if not valid and not lies_on_a_face(piece):
        sp = scene.piece(letter)
        piece = perceived_piece(sp, sp.pose)
        valid = _valid_grasps(piece, others, cfg, margin_m)
    if not valid:
        return None
    valid.sort(key=lambda v: (v[0], v[1]))
    _, _, c, opening = valid[rank % len(valid)]
    grasp = np.array([*c.centre_xy, c.fingertip_z_m + cfg.gripper_geometry().tcp_above_tip_m])
    return PickPlan(letter, grasp, c.yaw_rad, float(opening), place_position(cfg, letter),
                    time.perf_counter() - start)


def _valid_grasps(piece: PerceivedPiece, others: list[PerceivedPiece], cfg: CellConfig,
                  margin_m: float) -> list[tuple[float, int, GraspCandidate, float]]:
    """(score, index, candidate, opening) of every grasp that clears the neighbours by
    `margin_m`, keeps its pads out of the bin and is reachable, with the widest slack that
    does; lower scores are better."""
    tcp_above_tip = cfg.gripper_geometry().tcp_above_tip_m
    envelope = SafetyEnvelope.from_config(cfg)
    valid: list[tuple[float, int, GraspCandidate, float]] = []
    for i, c in enumerate(grasp_candidates(piece, cfg)):
        for slack in SLACKS_M:
            opening = c.width_m + 2 * slack
            if opening > cfg.gripper.stroke_m:
                continue
            clear = finger_clearance(c, opening, piece, others, cfg)
            if clear < margin_m:
                continue
            grasp = np.array([*c.centre_xy, c.fingertip_z_m + tcp_above_tip])
            try:       # the pads of a piece beside the bin would come down on its wall
                envelope.check_grasp_clear(grasp, c.axis_xy, opening, "pick")
            except SafetyError:
                continue
            if not reachable(cfg, grasp, c.yaw_rad):
                break
            # Narrow, centred grasps first; then more slack and more clearance.
            score = (c.offset_m + 0.5 * (c.width_m - piece.cube_size_m)
                     - 0.2 * slack - 0.05 * min(clear, 0.02))
            valid.append((score, i, c, opening))
            break
    return valid


def order_picks(scene: Scene, tcp_position_m: np.ndarray) -> list[str]:
    """The scene's isolated pieces, nearest to the gripper (horizontally) first."""
    tcp = np.asarray(tcp_position_m, float)[:2]
    iso = set(scene.isolated)
    pieces = [pc for pc in perceived_pieces(scene) if pc.letter in iso]
    return [pc.letter for pc in sorted(
        pieces, key=lambda pc: (float(np.linalg.norm(pc.centroid_m[:2] - tcp)), pc.letter))]
