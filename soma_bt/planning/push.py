"""The push planner (paper §5.2): a quasi-static push with the closed gripper that separates
the pair in contact nearest to the end effector.

1. Contacts are taken nearest first (the overlap region's centre to the TCP, in the table
   plane); the first one with a feasible push wins.
2. Direction: vision's PCA arrow (along the seam, away from the robot; see
   `soma_bt.vision.arrows`) first, then the reverse, then the arrow turned by +-30 and +-60
   degrees (fallbacks when the arrow's path is blocked).
3. For a direction u and each piece of the pair as the pushed one, the push runs through the
   pushed piece's centre of mass (or up to 9 mm beside it, away from the partner, when the
   gripper would otherwise graze the partner): the TCP starts behind it (its leading pad face
   `gap_m` from the piece), at push height (fingertips `push_tip_height_m` above the table), and
   drives it by the shortest length L (searched in 2 mm steps) after which the pair is at
   least clearance + margin apart, without the pushed piece coming closer to a third piece
   than it was (or than the clearance) anywhere along the way.
4. The gripper's swept footprint (closed pads, plus the gripper body over pieces taller than
   the pads' top, grown by `sweep_margin_m`) must not touch any piece but the pushed one, the
   pushed piece must stay in the workspace, and the path must be inside the safety box.
Among the feasible pushes of the best direction the most central, then the shortest, is taken.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from soma_bt.cell.config import CellConfig
from soma_bt.cell.safety import SafetyEnvelope, SafetyError
from soma_bt.planning.plans import PushPlan
from soma_bt.planning.virtual_world import (
    PerceivedContact,
    PerceivedPiece,
    clip_to_strip,
    perceived_contacts,
    perceived_pieces,
    polygons_overlap,
    rectangle_xy,
    swept_xy,
)
from soma_bt.soma.distance import piece_distance
from soma_bt.vision.scene import Scene

FALLBACK_TURNS_DEG = (180.0, 30.0, -30.0, 60.0, -60.0, 90.0, -90.0, 120.0, -120.0, 150.0, -150.0)


@dataclass
class PushOptions:
    """Knobs of the push planner."""

    margin_m: float = 0.012          # the pair ends at least clearance + margin apart
    speed_mps: float = 0.08
    push_tip_height_m: float = 0.003  # fingertips above the table while pushing
    gap_m: float = 0.006             # leading pad face to the pushed piece at the start
    sweep_margin_m: float = 0.003    # the swept gripper keeps this far from other pieces
    max_length_m: float = 0.15
    step_m: float = 0.002
    workspace_margin_m: float = 0.01
    line_offsets_m: tuple[float, ...] = (0.0, 0.003, 0.006, 0.009)  # away from the partner


@dataclass
class PushCandidate:
    """A feasible push and why it was chosen."""

    contact: PerceivedContact
    pushed: str
    direction: np.ndarray           # (2,) unit
    start_m: np.ndarray
    end_m: np.ndarray
    length_m: float                 # how far the pushed piece moves
    rank: int                       # 0 = the arrow, then the fallbacks in order
    offset_m: float = 0.0           # push line's shift from the COM, away from the partner


def _rear_face(piece: PerceivedPiece, u: np.ndarray, n: np.ndarray, w: float,
               half_w: float) -> float:
    """Smallest coordinate along u of the piece's footprint in the strip |x.n - w| <= half_w."""
    best = math.inf
    for poly in piece.cube_polygons_xy():
        part = clip_to_strip(poly, n, w - half_w, w + half_w)
        if len(part):
            best = min(best, float((part @ u).min()))
    return best


def push_length(pushed: PerceivedPiece, partner: PerceivedPiece, others: list[PerceivedPiece],
                u: np.ndarray, target_m: float, clearance_m: float,
                opts: PushOptions) -> float | None:
    """Shortest displacement of `pushed` along u (2,) (to `step_m`) that leaves it `target_m`
    from the partner without approaching any other piece (below its start distance or the
    clearance) on the way; None when no length up to `max_length_m` works. Coarse steps of
    4 x `step_m` first, then the last coarse interval refined."""
    geo0 = pushed.geometry()
    near = [o for o in others if piece_distance(geo0, o.geometry()) < opts.max_length_m + 0.05]
    floors = {o.letter: min(piece_distance(geo0, o.geometry()), clearance_m) - 5e-4
              for o in near}
    d_partner0 = piece_distance(geo0, partner.geometry())

    def state(length: float) -> str:
        geo = pushed.translated(u * length).geometry()
        d_partner = piece_distance(geo, partner.geometry())
        if d_partner < d_partner0 - 5e-4:
            return "blocked"              # the push drives the piece into its partner
        if any(piece_distance(geo, o.geometry()) < floors[o.letter] for o in near):
            return "blocked"
        return "done" if d_partner >= target_m else "short"

    coarse = 4 * opts.step_m
    prev = 0.0
    for k in range(1, int(opts.max_length_m / coarse) + 1):
        length = k * coarse
        st = state(length)
        if st == "blocked":
            return None
        if st == "done":
            for j in range(1, 4):
                fine = prev + j * opts.step_m
                if state(fine) == "done":
                    return fine
            return length
        prev = length
    return None


def _inside_workspace(piece: PerceivedPiece, cfg: CellConfig, margin_m: float) -> bool:
    pts = np.vstack(piece.cube_polygons_xy())
    lo = np.asarray(cfg.workspace.min_m) + margin_m
    hi = np.asarray(cfg.workspace.max_m) - margin_m
    return bool(np.all(pts >= lo) and np.all(pts <= hi))


def _sweep_clear(start_xy: np.ndarray, end_xy: np.ndarray, u: np.ndarray,
                 pushed: PerceivedPiece, pieces: list[PerceivedPiece], cfg: CellConfig,
                 opts: PushOptions) -> bool:
    """True when the closed gripper moving start -> end touches no piece but the pushed one
    (pads at every height; the body over pieces taller than the pads' top)."""
    g = cfg.gripper_geometry()
    pad_t, pad_w, pad_z = g.pad_size_m
    bx, by, _ = g.body_size_m
    grow = opts.sweep_margin_m
    pads = swept_xy(rectangle_xy(start_xy, u, pad_t + grow, pad_w / 2 + grow), end_xy - start_xy)
    body = swept_xy(rectangle_xy(start_xy, u, bx / 2 + grow, by / 2 + grow), end_xy - start_xy)
    body_bottom = opts.push_tip_height_m + pad_z
    for o in pieces:
        if o.letter == pushed.letter:
            continue
        for poly, top in zip(o.cube_polygons_xy(), o.cube_tops_m(), strict=True):
            if polygons_overlap(pads, poly):
                return False
            if top > body_bottom - 0.002 and polygons_overlap(body, poly):
                return False
    return True


def _directions(contact: PerceivedContact) -> list[tuple[int, np.ndarray]]:
    d = np.asarray(contact.arrow_end_m, float)[:2] - np.asarray(contact.arrow_start_m, float)[:2]
    norm = float(np.linalg.norm(d))
    d = np.array([0.0, 1.0]) if norm < 1e-9 else d / norm
    out = [(0, d)]
    for rank, turn in enumerate(FALLBACK_TURNS_DEG, start=1):
        a = math.radians(turn)
        rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        out.append((rank, rot @ d))
    return out


def push_candidates(contact: PerceivedContact, pieces: list[PerceivedPiece], cfg: CellConfig,
                    opts: PushOptions, first_only: bool = False) -> list[PushCandidate]:
    """Every feasible push separating one contact's pair (see the module doc), arrow first;
    with `first_only`, only those of the first direction that has any."""
    by_letter = {pc.letter: pc for pc in pieces}
    if not set(contact.pair) <= set(by_letter):
        return []
    g = cfg.gripper_geometry()
    pad_t, pad_w, _ = g.pad_size_m
    tcp_z = opts.push_tip_height_m + g.tcp_above_tip_m
    target = cfg.task.clearance_m + opts.margin_m
    envelope = SafetyEnvelope.from_config(cfg)
    out = []
    for rank, u in _directions(contact):
        if first_only and out:
            break
        n = np.array([-u[1], u[0]])
        for name in contact.pair:
            pushed = by_letter[name]
            partner = by_letter[contact.pair[1] if name == contact.pair[0] else contact.pair[0]]
            others = [o for o in pieces if o.letter not in contact.pair]
            com = pushed.centroid_m[:2]
            away = 1.0 if float((com - partner.centroid_m[:2]) @ n) >= 0 else -1.0
            length = None
            for offset in opts.line_offsets_m:
                w = float(com @ n) + away * offset
                rear = _rear_face(pushed, u, n, w, pad_w / 2)
                if not math.isfinite(rear):
                    break
                start_s = rear - pad_t - opts.gap_m      # TCP coordinate along u
                start_xy = w * n + start_s * u
                if length is None:
                    length = push_length(pushed, partner, others, u, target,
                                         cfg.task.clearance_m, opts)
                    if length is None:
                        break
                end_xy = start_xy + (opts.gap_m + length) * u
                if not _inside_workspace(pushed.translated(u * length), cfg,
                                         opts.workspace_margin_m):
                    break
                if not _sweep_clear(start_xy, end_xy, u, pushed, pieces, cfg, opts):
                    continue
                start, end = np.array([*start_xy, tcp_z]), np.array([*end_xy, tcp_z])
                lift = np.array([0.0, 0.0, 0.08])
                try:
                    envelope.check_move([start + lift, start, end, end + lift], opts.speed_mps,
                                        min(1.0, cfg.safety.max_accel_mps2), "push")
                except SafetyError:
                    break
                out.append(PushCandidate(contact, name, u, start, end, length, rank, offset))
                break
    return out


def plan_push(scene: Scene, cfg: CellConfig, tcp_position_m: np.ndarray, *,
              options: PushOptions | None = None) -> PushPlan | None:
    """The push for the contact nearest the end effector (the next ones when its pushes are
    all blocked); None when no contact has a feasible push."""
    opts = options or PushOptions()
    start = time.perf_counter()
    pieces = perceived_pieces(scene)
    tcp = np.asarray(tcp_position_m, float)[:2]
    contacts = sorted(perceived_contacts(scene),
                      key=lambda c: float(np.linalg.norm(np.asarray(c.region_centre_m)[:2]
                                                         - tcp)))
    for contact in contacts:
        cands = push_candidates(contact, pieces, cfg, opts, first_only=True)
        if not cands:
            continue
        best = min(cands, key=lambda c: (c.rank, c.offset_m, c.length_m))
        return PushPlan(tuple(contact.pair), best.pushed, best.start_m, best.end_m,
                        opts.speed_mps, time.perf_counter() - start)
    return None
