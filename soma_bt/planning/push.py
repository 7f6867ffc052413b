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
   than it was (or than the clearance) anywhere along the way, or driving into a piece it
   touches (its partner included).
4. The gripper's swept footprint (closed pads, plus the gripper body over pieces taller than
   the pads' top, grown by `sweep_margin_m`) must not touch any piece but the pushed one, its
   footprint at the start must not touch the pushed one either (`start_clear`: the gripper
   comes down there), the pushed piece must stay in the workspace, and the path must be
   inside the safety box.
Among the feasible pushes of the best direction the most central, then the shortest, is taken,
once the virtual world agrees (`check_clean`, `_checked_clean`): rolled out there, it must
leave the pair apart (at clearance + `robust_margin_m`); if not, it is tried up to
`max_extensions` x `extend_m` longer, and a contact whose push never does gives way to the
next one. (Pushed off its centre a piece turns rather than slides with the pads. Measured on
14 seven-piece formations, the check cut the pushes per run from 8.7 to 5.6 for hybrid and
from 7.0 to 6.3 for pure_push.) When no contact's clean push passes and the fallback finds
nothing either, the first clean push is taken unchecked.

Fallback (packed clusters have no clean push): pushes that are executable but not clean, ranked
by predicted progress.

5. Candidates, for every cluster: the pieces of the cluster pushed along the PCA arrows of its
   contacts, their reverses and turns (a turn by 90 degrees splits the pair at its seam; the
   weakest contact, the smallest overlap region, first), the cluster's face axes and diagonals,
   and away from / tangentially to the cluster's centroid; on lines through the piece's centre
   of mass, beside it and at its edges (the pads biting `min_bite_m` into it: these keep the
   gripper body off tall cubes). A candidate is kept only when the closed pads' footprint at
   the start (grown by `start_margin_m`) and the gripper body over tall cubes touch no
   perceived piece, the pads meet the pushed piece first, and the path is inside the safety
   envelope. When the body would come down on a tall cube at the usual start (`gap_m` behind
   the piece), the push gets a run-up far enough back for the body to clear the piece; it
   then meets the tall cubes while pushing (pieces leaning on each other, the assembled
   cube's upper layers: before, such clusters had no push at all).
6. A kinematic sweep model ranks them: the pads drive every piece in front of them (and those
   in front of those) along the push, the rest stays; lengths from `fallback_lengths_m`, the
   shortest one with the best predicted outcome. Outcome = (pieces kept inside the workspace,
   no cluster left without a free push start, isolated pieces, groups, - clearance deficit:
   the sum over pairs of how much closer than the clearance they are).
7. The best candidates (at least `min_rollouts`, at most `max_rollouts`; pushing the same
   piece in nearly the same direction as a better one dropped) are rolled out in the virtual
   world (`VirtualWorld.rollout_push`: the cell's push primitive on the virtual arm,
   perceived pieces, estimated parameters), in waves of
   1 + `workers` at once (`RolloutWorkers` with `inline`: this process runs one of each wave,
   `workers` worker processes the others); past `min_rollouts` they stop early once a rollout
   has made progress and is as good as the next candidate's kinematic prediction. Rollouts
   are judged as they run, from the virtual world's settled poses: progress against that
   table (`PushDecision.before`), inside the workspace when every piece the push moved ends
   inside (`rollout_outcome`), and a push starting on a settled piece is refused. A rollout
   leaving a cluster with no free push start (`stuck`) ranks below any that does not. The
   best rolled-out outcome wins, lengthened by `extend_m` steps (at most `max_extensions`
   waves) while its rollout falls short of the kinematic prediction and a longer one does
   better. None only when no candidate is executable at all (none has a free start, or every
   rollout refused). Counts, not wall time, bound the search: a run replays push for push.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from soma_bt.cell.config import CellConfig
from soma_bt.cell.paths import (
    MAX_PUSH_LENGTH_M,
    MAX_PUSH_TIP_HEIGHT_M,
    PUSH_HEIGHT_M,
    checked_push,
)
from soma_bt.cell.safety import SafetyEnvelope, SafetyError
from soma_bt.footprints import (
    clip_to_strip,
    convex_hull_xy,
    polygons_overlap,
    rectangle_xy,
    swept_xy,
)
from soma_bt.physics.params import PhysicalParams, nominal_params
from soma_bt.planning.lattice import formation_yaw
from soma_bt.planning.plans import PushPlan
from soma_bt.planning.virtual_world import (
    PerceivedContact,
    PerceivedPiece,
    Push,
    PushRolloutResult,
    VirtualWorld,
    WorldSpec,
    gripper_lands_on,
    gripper_meets,
    perceived_contacts,
    perceived_pieces,
)
from soma_bt.planning.workers import PushJob, RolloutWorkers
from soma_bt.soma.distance import group, piece_distance
from soma_bt.vision.scene import Scene

FALLBACK_TURNS_DEG = (180.0, 30.0, -30.0, 60.0, -60.0, 90.0, -90.0, 120.0, -120.0, 150.0, -150.0)
_ACROSS_TOL_M = 0.0015    # cubes side by side closer than this across the push slide past
_AHEAD_TOL_M = 0.004      # a cube up to this far behind another's front (overlap) is in front
SOURCE_PRIORITY = {"arrow": 0, "split": 1, "axis": 2, "radial": 3, "tangent": 4}  # ties


@dataclass
class PushOptions:
    """Knobs of the push planner."""

    margin_m: float = 0.012          # the pair ends at least clearance + margin apart
    speed_mps: float = 0.08
    push_tip_height_m: float = PUSH_HEIGHT_M  # fingertips above the table while pushing
    gap_m: float = 0.006             # leading pad face to the pushed piece at the start
    sweep_margin_m: float = 0.003    # the swept gripper keeps this far from other pieces
    max_length_m: float = MAX_PUSH_LENGTH_M
    min_travel_m: float = 0.015      # the least a clean push drives its piece: vision judges
                                     # contact by footprints, the length comes from the fitted
                                     # poses, and where they disagree (hybrid seven-e at gap
                                     # 0.2: T 31-38 mm from B by pose, touching by footprint)
                                     # 2 mm pushes changed nothing, 77 times
    step_m: float = 0.002
    workspace_margin_m: float = 0.01
    line_offsets_m: tuple[float, ...] = (0.0, 0.003, 0.006, 0.009)  # away from the partner
    # fallback: executable pushes that are not clean, ranked by predicted progress
    start_margin_m: float = 0.003    # the closed pads' start footprint keeps this far from pieces
    body_margin_m: float = 0.0015    # the gripper body at the start keeps this far from tall cubes
    min_bite_m: float = 0.006        # the pads overlap the pushed piece at least this much across
    fallback_offsets_m: tuple[float, ...] = (0.0, -0.006, 0.006, -0.012, 0.012)
    fallback_lengths_m: tuple[float, ...] = (0.02, 0.04, 0.06, 0.08, 0.10)
    extend_m: float = 0.025          # a rollout falling short of the model is tried this longer
    max_fallback_length_m: float = MAX_PUSH_LENGTH_M
    max_rollouts: int = 8
    min_rollouts: int = 4            # rolled out whatever the time and the early stop say
    max_extensions: int = 2          # waves of lengthened pushes after the best rollout
    check_clean: bool = True         # roll a clean push out before taking it (`_checked_clean`)
    # No wall-clock budget: the rollout counts bound a decision (about 2 s here), and a run
    # replays push for push (with a time budget, how many rollouts fit depended on the
    # machine's load, and so did the chosen push: seven-e took 12 to 63 pushes).
    workers: int = 1                 # extra rollout processes (0: all in this process)
    robust_margin_m: float = 0.006   # a rolled-out piece counts as isolated from clearance + this
    direction_tolerance_deg: float = 6.0  # candidate directions closer than this are merged
    tilted_margin_m: float = 0.025   # a tilted piece is picked this far beyond the clearance
                                     # from the others (its pose can be a cube off)
    hidden_margin_m: float = 0.005   # a push from hidden spots aims this far beyond the room
                                     # they need (`hidden_room_needed_m`): pushes slide short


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


# ----------------------------------------------------------------------------------------
# Fast footprint geometry: the pieces as cube arrays


class _Table:
    """The perceived pieces as cube arrays for fast kinematic predictions: their distances
    (`base`, and with pieces moved), centres of mass and the workspace."""

    def __init__(self, pieces: list[PerceivedPiece], cfg: CellConfig) -> None:
        self.pieces = pieces
        self.letters = [pc.letter for pc in pieces]
        self.index = {k: i for i, k in enumerate(self.letters)}
        counts = [len(pc.cubes_m) for pc in pieces]
        self.owner = np.repeat(np.arange(len(pieces)), counts)
        self.starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(int)
        self.centres = np.vstack([pc.cubes_m for pc in pieces])
        self.rot = np.concatenate([np.repeat(np.asarray(pc.rotation, float)[None], k, axis=0)
                                   for pc, k in zip(pieces, counts, strict=True)])
        self.corners = np.concatenate([pc.corners_m() for pc in pieces])     # (N, 8, 3)
        self.tops = self.corners[..., 2].max(axis=1)
        self.half = np.repeat([pc.cube_size_m / 2.0 for pc in pieces], counts)
        self.coms = np.array([pc.centroid_m[:2] for pc in pieces])
        lo = np.asarray(cfg.workspace.min_m, float)
        hi = np.asarray(cfg.workspace.max_m, float)
        self.ws_lo, self.ws_hi = lo, hi
        n = len(pieces)
        self.base = self._update(np.zeros((n, n)), np.zeros((n, 2)), np.arange(n))

    def distances(self, shift: np.ndarray) -> np.ndarray:
        """Piece distances (P, P) with piece i moved by shift[i] (2,) in the table plane (cube
        boxes, corners to boxes: exact for pieces lying flat); inf on the diagonal."""
        moved = np.nonzero(np.any(np.abs(shift) > 0.0, axis=1))[0]
        if len(moved) == 0:
            return self.base.copy()
        return self._update(self.base.copy(), shift, moved)

    def _update(self, out: np.ndarray, shift: np.ndarray, moved: np.ndarray) -> np.ndarray:
        """`out` with the rows and columns of the `moved` pieces recomputed."""
        off = np.zeros((len(self.pieces), 3))
        off[:, :2] = shift
        corners = self.corners + off[self.owner][:, None, :]
        centres = self.centres + off[self.owner]
        sel = np.isin(self.owner, moved)
        n_all, n_sel = len(self.owner), int(sel.sum())
        # corners of the moved cubes in every box, every corner in the moved boxes
        rel = corners[sel][None] - centres[:, None, None, :]              # (N, m, 8, 3)
        local = (rel.reshape(n_all, -1, 3) @ self.rot).reshape(n_all, n_sel, 8, 3)
        a = np.linalg.norm(np.maximum(np.abs(local) - self.half[:, None, None, None], 0.0),
                           axis=-1).min(axis=-1)                          # (N, m)
        rel = corners[None] - centres[sel][:, None, None, :]              # (m, N, 8, 3)
        local = (rel.reshape(n_sel, -1, 3) @ self.rot[sel]).reshape(n_sel, n_all, 8, 3)
        b = np.linalg.norm(np.maximum(np.abs(local) - self.half[sel][:, None, None, None], 0.0),
                           axis=-1).min(axis=-1)                          # (m, N)
        cube = np.minimum(a, b.T)
        counts = np.bincount(self.owner[sel], minlength=len(self.pieces))[moved]
        sel_starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(int)
        block = np.minimum.reduceat(np.minimum.reduceat(cube, self.starts, axis=0),
                                    sel_starts, axis=1)                   # (P, moved)
        out[:, moved] = block
        out[moved, :] = block.T
        np.fill_diagonal(out, math.inf)
        return out

    def inside(self, shift: np.ndarray, margin_m: float, moved: np.ndarray) -> bool:
        """True when the centre of mass of every moved piece (mask (P,)), shifted by shift
        (P, 2), is inside the workspace shrunk by margin_m."""
        com = (self.coms + shift)[moved]
        return bool(np.all(com >= self.ws_lo + margin_m) and np.all(com <= self.ws_hi - margin_m))


@dataclass
class _Projection:
    """Every cube's extent along a push direction u (c..d) and across it (a..b), and which
    pieces each piece drives when it moves along u (hit[X, Y]: free travel before X meets Y,
    inf when it never does)."""

    u: np.ndarray
    n: np.ndarray
    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    hit: np.ndarray


def _project(table: _Table, u: np.ndarray) -> _Projection:
    """The cubes' extents along and across u and the pieces' drive matrix (footprints taken
    as their bounding intervals in the (u, n) frame: exact for faces along u, conservative
    for turned pieces)."""
    n = np.array([-u[1], u[0]])
    xy = table.corners[..., :2]
    pu, pn = xy @ u, xy @ n
    a, b, c, d = pn.min(axis=1), pn.max(axis=1), pu.min(axis=1), pu.max(axis=1)
    across = np.minimum(b[:, None], b[None, :]) - np.maximum(a[:, None], a[None, :])
    ahead = c[None, :] - d[:, None]                                   # cube x meets cube y
    valid = (across > _ACROSS_TOL_M) & (ahead >= -_AHEAD_TOL_M)
    valid &= table.owner[:, None] != table.owner[None, :]
    cube = np.where(valid, np.maximum(ahead, 0.0), math.inf)
    hit = np.minimum.reduceat(np.minimum.reduceat(cube, table.starts, axis=0),
                              table.starts, axis=1)
    return _Projection(u, n, a, b, c, d, hit)


def moving_distances(moving: PerceivedPiece, static: list[PerceivedPiece],
                     shifts_m: np.ndarray) -> np.ndarray:
    """Distances (K, S) from `moving` translated by each shift (K, 2) to each static piece:
    cube corners to cube boxes both ways, exact for pieces lying flat (rotated about the
    vertical only), at most slightly long for tilted ones."""
    if not static:
        return np.zeros((len(shifts_m), 0))
    off = np.zeros((len(shifts_m), 3))
    off[:, :2] = shifts_m
    half = moving.cube_size_m / 2.0
    m_rot = np.asarray(moving.rotation, float)
    m_corners = moving.corners_m().reshape(-1, 3)                           # (n8, 3)
    s_centres = np.vstack([o.cubes_m for o in static])                     # (M, 3)
    s_corners = np.concatenate([o.corners_m() for o in static]).reshape(-1, 3)
    s_rot = np.concatenate([np.repeat(np.asarray(o.rotation, float)[None], len(o.cubes_m), 0)
                            for o in static])                              # (M, 3, 3)
    s_half = np.repeat([o.cube_size_m / 2.0 for o in static], [len(o.cubes_m) for o in static])
    # moving corners in the static boxes' frames: fixed part + the shift in each frame
    base = np.einsum("pc,mcd->pmd", m_corners, s_rot) - np.einsum("mc,mcd->md", s_centres,
                                                                   s_rot)[None]
    local = base[None] + (off @ s_rot.transpose(1, 0, 2).reshape(3, -1)).reshape(
        len(off), 1, len(s_rot), 3)                                        # (K, n8, M, 3)
    a = np.linalg.norm(np.maximum(np.abs(local) - s_half[:, None], 0.0), axis=-1).min(axis=1)
    # static corners in the moving boxes' frames
    m_centres = moving.cubes_m
    base = (s_corners[:, None, :] - m_centres[None]) @ m_rot               # (M8, n, 3)
    local = base[None] - (off @ m_rot)[:, None, None, :]                   # (K, M8, n, 3)
    b = np.linalg.norm(np.maximum(np.abs(local) - half, 0.0), axis=-1).min(axis=2)
    b = b.reshape(len(off), len(s_rot), 8).min(axis=2)                     # (K, M)
    starts = np.concatenate([[0], np.cumsum([len(o.cubes_m) for o in static])[:-1]])
    return np.minimum.reduceat(np.minimum(a, b), starts.astype(int), axis=1)


def _flat(piece: PerceivedPiece) -> bool:
    """True when the piece's cube edges are vertical or horizontal (rotated about z only)."""
    return bool(np.max(np.abs(np.asarray(piece.rotation, float)[2])) > 1.0 - 1e-6)


def free_travel(moving: PerceivedPiece, other: PerceivedPiece, u: np.ndarray) -> float:
    """How far `moving` can translate along u (2,) before it drives into `other` (cubes whose
    extents across u overlap, the other's ahead; inf when it never meets it)."""
    n = np.array([-u[1], u[0]])
    best = math.inf
    for pa in moving.cube_polygons_xy():
        a_n, a_u = pa @ n, pa @ u
        for pb in other.cube_polygons_xy():
            b_n, b_u = pb @ n, pb @ u
            across = min(a_n.max(), b_n.max()) - max(a_n.min(), b_n.min())
            ahead = float(b_u.min() - a_u.max())
            if across > _ACROSS_TOL_M and ahead >= -_AHEAD_TOL_M:
                best = min(best, max(ahead, 0.0))
    return best


def start_clear(start_xy: np.ndarray, u: np.ndarray, pieces: list[PerceivedPiece],
                cfg: CellConfig, margin_m: float, opts: PushOptions) -> bool:
    """True when the closed pads at a push start (TCP at start_xy, pushing along u), grown by
    margin_m, and the gripper body over cubes taller than the pads' top, grown by
    `body_margin_m` at most, overlap no piece (the pushed one included): the gripper can come
    down there."""
    return gripper_lands_on(start_xy, u, cfg.gripper_geometry(), opts.push_tip_height_m, pieces,
                            margin_m, min(margin_m, opts.body_margin_m)) is None


# ----------------------------------------------------------------------------------------
# Clean pushes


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
                opts: PushOptions, table: _Table | None = None,
                proj: _Projection | None = None) -> float | None:
    """Shortest displacement of `pushed` along u (2,) (to `step_m`), at least `min_travel_m`,
    that leaves it `target_m` from the partner without approaching any other piece on the way
    (below its start distance or the clearance, or driving into a piece it touches) and
    without driving into the partner; None when no length up to `max_length_m` works.
    Lengths are evaluated in chunks (`moving_distances`), the answer is confirmed with the
    exact distance for tilted pieces. `table` / `proj` (the pieces' start distances and free
    travels along u) save work."""
    lengths = opts.step_m * np.arange(1, int(round(opts.max_length_m / opts.step_m)) + 1)
    pieces = [partner, *others]
    if table is not None:
        row = table.index[pushed.letter]
        d0 = np.array([table.base[row, table.index[o.letter]] for o in pieces])
    else:
        d0 = moving_distances(pushed, pieces, np.zeros((1, 2)))[0]
    keep = [0] + [k for k in range(1, len(pieces)) if d0[k] < opts.max_length_m + 0.05]
    pieces, d0 = [pieces[k] for k in keep], d0[keep]

    def travel(o: PerceivedPiece) -> float:
        if table is not None and proj is not None:
            return float(proj.hit[table.index[pushed.letter], table.index[o.letter]])
        return free_travel(pushed, o, u)

    reach = min([travel(o) + 5e-4 for k, o in enumerate(pieces) if k == 0 or d0[k] < 5e-4],
                default=math.inf)                  # touching: it must not be driven into
    lengths = lengths[lengths <= reach]
    floors = np.minimum(d0, clearance_m) - 5e-4
    floors[0] = d0[0] - 5e-4
    first = None
    for lo in range(0, len(lengths), 12):          # in chunks: most pushes end early
        chunk = lengths[lo:lo + 12]
        dist = moving_distances(pushed, pieces, chunk[:, None] * np.asarray(u)[None, :])
        blocked = np.any(dist < floors[None, :], axis=1)
        stop = blocked | ((dist[:, 0] >= target_m) & (chunk >= opts.min_travel_m - 1e-9))
        if np.any(stop):
            k = int(np.argmax(stop))
            if blocked[k]:
                return None
            first = lo + k
            break
    if first is None:
        return None
    if all(_flat(o) for o in [pushed, *pieces]):
        return float(lengths[first])               # exact already
    geo0 = pushed.geometry()
    exact_floor = {o.letter: min(piece_distance(geo0, o.geometry()), clearance_m) - 5e-4
                   for o in pieces[1:]}
    for length in lengths[first:]:                 # confirm (tilted pieces: step on exactly)
        geo = pushed.translated(u * length).geometry()
        if any(piece_distance(geo, o.geometry()) < exact_floor[o.letter] for o in pieces[1:]):
            return None
        if piece_distance(geo, partner.geometry()) >= target_m and (
                length >= opts.min_travel_m - 1e-9):
            return float(length)
    return None


def _inside_workspace(piece: PerceivedPiece, cfg: CellConfig, margin_m: float) -> bool:
    pts = piece.corners_m()[..., :2].reshape(-1, 2)
    lo = np.asarray(cfg.workspace.min_m) + margin_m
    hi = np.asarray(cfg.workspace.max_m) - margin_m
    return bool(np.all(pts >= lo) and np.all(pts <= hi))


def _sweep_clear(start_xy: np.ndarray, end_xy: np.ndarray, u: np.ndarray,
                 pushed: str, pieces: list[PerceivedPiece], cfg: CellConfig,
                 opts: PushOptions) -> bool:
    """True when the closed gripper moving start -> end touches no piece but the pushed one
    (pads at every height; the body over pieces taller than the pads' top)."""
    g = cfg.gripper_geometry()
    pad_t, pad_w, pad_z = g.pad_size_m
    bx, by, _ = g.body_size_m
    grow = opts.sweep_margin_m
    pads = swept_xy(rectangle_xy(start_xy, u, pad_t + grow, pad_w / 2 + grow), end_xy - start_xy)
    body = swept_xy(rectangle_xy(start_xy, u, bx / 2 + grow, by / 2 + grow), end_xy - start_xy)
    others = [o for o in pieces if o.letter != pushed]
    tip = opts.push_tip_height_m
    return gripper_meets(pads, body, tip, tip + pad_z, others) is None


def _enveloped(start_xy: np.ndarray, end_xy: np.ndarray, tcp_z_m: float,
               envelope: SafetyEnvelope, cfg: CellConfig, opts: PushOptions
               ) -> tuple[np.ndarray, np.ndarray] | None:
    """The TCP's start and end (3,) of a push at tcp_z_m, or None when the safety envelope
    refuses the path (lifted 8 cm above both ends)."""
    start, end = np.array([*start_xy, tcp_z_m]), np.array([*end_xy, tcp_z_m])
    lift = np.array([0.0, 0.0, 0.08])
    try:
        envelope.check_move([start + lift, start, end, end + lift], opts.speed_mps,
                            min(1.0, cfg.safety.max_accel_mps2), "push")
    except SafetyError:
        return None
    return start, end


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
    table = _Table(pieces, cfg)
    out = []
    for rank, u in _directions(contact):
        if first_only and out:
            break
        n = np.array([-u[1], u[0]])
        proj = _project(table, u)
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
                                         cfg.task.clearance_m, opts, table, proj)
                    if length is None:
                        break
                end_xy = start_xy + (opts.gap_m + length) * u
                if not _inside_workspace(pushed.translated(u * length), cfg,
                                         opts.workspace_margin_m):
                    break
                if not _sweep_clear(start_xy, end_xy, u, name, pieces, cfg, opts):
                    continue
                if not start_clear(start_xy, u, pieces, cfg, opts.sweep_margin_m, opts):
                    continue                             # it would come down on the piece
                path = _enveloped(start_xy, end_xy, tcp_z, envelope, cfg, opts)
                if path is None:
                    break
                out.append(PushCandidate(contact, name, u, *path, length, rank, offset))
                break
    return out


# ----------------------------------------------------------------------------------------
# Fallback: executable pushes that are not clean, ranked by predicted progress


@dataclass(frozen=True)
class Outcome:
    """A (predicted) table after a push: every piece in the workspace, isolated pieces, groups
    (connected pieces closer than the clearance, singletons included), the clearance deficit
    (sum over pairs of how much closer than the clearance they are) and whether a remaining
    cluster would have no free push start at all (`stuck`; rollouts only)."""

    inside: bool
    isolated: int
    groups: int
    deficit_m: float
    stuck: bool = False

    def progress(self) -> tuple[bool, bool, int, int]:
        """The discrete part of the ranking key."""
        return self.inside, not self.stuck, self.isolated, self.groups

    def key(self) -> tuple[bool, bool, int, int, int]:
        """Ranking key, best largest (the deficit in 0.5 mm steps)."""
        return (*self.progress(), -int(round(self.deficit_m / 5e-4)))


def outcome_of(dist: np.ndarray, clearance_m: float, isolated_m: float,
               inside: bool = True) -> Outcome:
    """The outcome of a piece distance matrix (P, P) (inf on the diagonal)."""
    n = len(dist)
    if n == 0:
        return Outcome(inside, 0, 0, 0.0)
    iso = int(np.sum(dist.min(axis=1) >= isolated_m)) if n > 1 else 1
    groups = len(_groups(dist < clearance_m))
    upper = dist[np.triu_indices(n, 1)]
    deficit = float(np.sum(np.maximum(clearance_m - upper, 0.0)))
    return Outcome(inside, iso, groups, deficit)


@dataclass
class FallbackCandidate:
    """An executable push that is not clean, its kinematic prediction and its rollout."""

    cluster: int                     # index of the cluster in the planner's order
    pushed: str
    source: str                      # which generator proposed the direction
    direction: np.ndarray            # (2,) unit
    offset_m: float                  # push line's shift from the pushed piece's COM
    start_m: np.ndarray              # (3,) TCP
    end_m: np.ndarray                # (3,) TCP
    length_m: float                  # how far the pushed piece moves
    predicted: Outcome               # by the kinematic sweep model
    rollout: PushRolloutResult | None = None
    rolled: Outcome | None = None    # by the virtual world

    def rank_key(self) -> tuple:
        """Order for rolling out: best prediction, nearest cluster, generator, centred, short."""
        return (tuple(-v for v in self.predicted.key()), self.cluster,
                SOURCE_PRIORITY.get(self.source, 9), abs(self.offset_m), self.length_m)

    def lengthened(self, extra_m: float) -> FallbackCandidate:
        """The same push driven `extra_m` further (not rolled out yet)."""
        d = np.array([*self.direction, 0.0])
        return replace(self, end_m=self.end_m + extra_m * d, length_m=self.length_m + extra_m,
                       rollout=None, rolled=None)


@dataclass
class PushDecision:
    """How `plan_push` decided (for telemetry and tests)."""

    kind: str = "none"               # "clean", "fallback", "unpredicted" or "none"
    candidates: int = 0              # fallback candidates generated
    rollouts: int = 0
    chosen: FallbackCandidate | None = None
    rolled: list[FallbackCandidate] = field(default_factory=list)
    total_s: float = 0.0
    pool_note: str | None = None     # why the rollouts ran in this process (None: as planned)
    before: Outcome | None = None    # the fallback's table before the push (settled poses)


def _unit(angle_rad: float) -> np.ndarray:
    """The table-plane unit vector at an angle."""
    return np.array([math.cos(angle_rad), math.sin(angle_rad)])


def fallback_directions(scene: Scene, cluster: list[str], pieces: list[PerceivedPiece],
                        opts: PushOptions) -> list[tuple[str, np.ndarray]]:
    """Push directions for one cluster (see the module doc), nearly equal ones merged."""
    members = [pc for pc in pieces if pc.letter in cluster]
    contacts = sorted(((sc.region.n_cells, pc) for sc, pc in
                       zip(scene.contacts, perceived_contacts(scene), strict=True)
                       if set(sc.pair) <= set(cluster)), key=lambda t: t[0])
    out: list[tuple[str, np.ndarray]] = []
    if contacts:                                  # split the weakest contact at its seam
        arrow = _directions(contacts[0][1])[0][1]
        out += [("split", np.array([-arrow[1], arrow[0]])),
                ("split", np.array([arrow[1], -arrow[0]]))]
    for _, pcontact in contacts:
        out += [("arrow", u) for _, u in _directions(pcontact)]
    yaw = formation_yaw(members) if members else 0.0
    out += [("axis", _unit(yaw + k * math.pi / 4)) for k in range(8)]
    if len(members) > 1:
        centre = np.mean([pc.centroid_m[:2] for pc in members], axis=0)
        for pc in members:
            r = pc.centroid_m[:2] - centre
            if float(np.linalg.norm(r)) > 1e-6:
                r = r / np.linalg.norm(r)
                out += [("radial", r), ("tangent", np.array([-r[1], r[0]])),
                        ("tangent", np.array([r[1], -r[0]]))]
    merged: list[tuple[str, np.ndarray]] = []
    tol = math.cos(math.radians(opts.direction_tolerance_deg))
    for source, u in out:
        u = u / np.linalg.norm(u)
        if all(float(u @ v) < tol for _, v in merged):
            merged.append((source, u))
    return merged


def _line_start(table: _Table, proj: _Projection, p: int, w: float, cfg: CellConfig,
                opts: PushOptions) -> tuple[float, float] | None:
    """TCP start coordinate along u of a push of piece p on the line x . n = w, and the gap
    from the leading pad face to the piece there: `gap_m`, or — when the gripper body would
    come down on a tall cube (the piece's own or a neighbour's, e.g. pieces leaning on each
    other) — a run-up far enough back for the body to clear the piece (it then meets the tall
    cubes while pushing, as the pads do). None when the pads would not meet the piece first,
    would bite less than `min_bite_m` of it, or no start (pads grown by `start_margin_m`, the
    body over tall cubes) is free."""
    g = cfg.gripper_geometry()
    pad_t, pad_w, pad_z = g.pad_size_m
    bx, by, _ = g.body_size_m
    hw, m = pad_w / 2.0, opts.start_margin_m
    own = table.owner == p
    across = np.minimum(proj.b, w + hw) - np.maximum(proj.a, w - hw)
    mine = own & (across > 5e-4)
    if not mine.any():
        return None
    rear = float(proj.c[mine].min())
    bottom = table.centres[:, 2] < table.half * 1.5
    front = mine & bottom & (proj.c <= rear + 0.002)
    if float(across[front].sum()) < opts.min_bite_m:
        return None
    tall = table.tops > opts.push_tip_height_m + pad_z - 0.002
    mb = opts.body_margin_m
    run_up = max(opts.gap_m, bx / 2 + mb + 0.002 - pad_t)
    for gap in (opts.gap_m, run_up) if run_up > opts.gap_m else (opts.gap_m,):
        s = rear - gap - pad_t
        if np.any((proj.b > w - hw - m) & (proj.a < w + hw + m) & (proj.d > s - pad_t - m)
                  & (proj.c < s + pad_t + m)):
            continue                              # the pads would come down on a piece
        if np.any(~own & (across > 5e-4) & (proj.d > s + pad_t) & (proj.c < rear - 5e-4)):
            continue                              # another piece is met first
        if np.any(tall & (proj.b > w - by / 2 - mb) & (proj.a < w + by / 2 + mb)
                  & (proj.d > s - bx / 2 - mb) & (proj.c < s + bx / 2 + mb)):
            continue                              # the gripper body would land on a piece
        return s, gap
    return None


def _line_offsets(table: _Table, proj: _Projection, p: int, centre_w: float, cfg: CellConfig,
                  opts: PushOptions) -> list[float]:
    """Push lines for piece p (offsets from its centre of mass across u): `fallback_offsets_m`
    and the two edge lines whose pads bite just `min_bite_m` (+2 mm) into the piece's sides
    (they keep the gripper body off tall cubes)."""
    hw = cfg.gripper_geometry().pad_size_m[1] / 2.0
    own = table.owner == p
    lo, hi = float(proj.a[own].min()), float(proj.b[own].max())
    bite = opts.min_bite_m + 0.002
    out = list(opts.fallback_offsets_m)
    for w in (lo + bite - hw, hi - bite + hw):
        off = w - centre_w
        if all(abs(off - o) > 0.003 for o in out):
            out.append(off)
    return out


def _travel(table: _Table, proj: _Projection, s: float, w: float, length_m: float,
            cfg: CellConfig, opts: PushOptions, gap_m: float | None = None) -> np.ndarray:
    """How far (P,) the kinematic sweep model moves each piece when the TCP goes from s to
    s + gap + length along u on the line w: the pads (and the body over tall cubes) drive the
    pieces they meet, which drive the pieces in front of them."""
    g = cfg.gripper_geometry()
    pad_t, pad_w, pad_z = g.pad_size_m
    bx, by, _ = g.body_size_m
    tcp_travel = (opts.gap_m if gap_m is None else gap_m) + length_m

    def source(half_across: float, front: float, mask: np.ndarray) -> np.ndarray:
        across = np.minimum(proj.b, w + half_across) - np.maximum(proj.a, w - half_across)
        ahead = proj.c - front
        ok = mask & (across > _ACROSS_TOL_M) & (ahead >= -_AHEAD_TOL_M)
        return np.where(ok, np.maximum(ahead, 0.0), math.inf)

    tall = table.tops > opts.push_tip_height_m + pad_z - 0.002
    cube = np.minimum(source(pad_w / 2.0, s + pad_t, np.ones(len(tall), bool)),
                      source(by / 2.0, s + bx / 2.0, tall))
    t = tcp_travel - np.minimum.reduceat(cube, table.starts)
    t = np.maximum(t, 0.0)
    for _ in range(len(t)):
        new = np.maximum(t, (t[:, None] - proj.hit).max(axis=0))
        if float(np.max(new - t)) < 1e-6:
            break
        t = new
    return t


def predict_sweep(pieces: list[PerceivedPiece], cfg: CellConfig, pushed: str,
                  direction: np.ndarray, length_m: float, offset_m: float = 0.0,
                  options: PushOptions | None = None) -> dict[str, float] | None:
    """The kinematic sweep model alone: how far each piece moves when the closed pads push
    `pushed` by `length_m` along `direction` (2,) on a line `offset_m` beside its centre of
    mass; None when that push has no free start."""
    opts = options or PushOptions()
    table = _Table(pieces, cfg)
    u = np.asarray(direction, float)[:2] / np.linalg.norm(np.asarray(direction, float)[:2])
    proj = _project(table, u)
    p = table.index[pushed]
    w = float(table.coms[p] @ proj.n) + offset_m
    start = _line_start(table, proj, p, w, cfg, opts)
    if start is None:
        return None
    s, gap = start
    t = _travel(table, proj, s, w, length_m, cfg, opts, gap)
    return {k: float(t[i]) for i, k in enumerate(table.letters)}


def fallback_candidates(scene: Scene, pieces: list[PerceivedPiece], cfg: CellConfig,
                        tcp_xy: np.ndarray, opts: PushOptions) -> list[FallbackCandidate]:
    """Every executable push of a cluster piece from a free start (module doc, 5 and 6), each
    with its best length by the kinematic model; clusters nearest the TCP first."""
    table = _Table(pieces, cfg)
    g = cfg.gripper_geometry()
    tcp_z = opts.push_tip_height_m + g.tcp_above_tip_m
    envelope = SafetyEnvelope.from_config(cfg)
    clearance = cfg.task.clearance_m
    iso_m = clearance + opts.margin_m

    def reach(cluster: list[str]) -> float:
        return min(float(np.linalg.norm(table.coms[table.index[k]] - tcp_xy)) for k in cluster)

    clusters = sorted((c for c in scene.clusters if len([k for k in c if k in table.index]) > 1),
                      key=reach)
    out: list[FallbackCandidate] = []
    memo: dict[tuple[int, bytes], Outcome] = {}    # (direction, travels) -> outcome
    memo_dirs: list[np.ndarray] = []
    for ci, cluster in enumerate(clusters):
        letters = [k for k in cluster if k in table.index]
        for source, u in fallback_directions(scene, letters, pieces, opts):
            proj = _project(table, u)
            memo_dirs.append(u)
            for letter in letters:
                p = table.index[letter]
                centre_w = float(table.coms[p] @ proj.n)
                seen: set[tuple] = set()
                for off in _line_offsets(table, proj, p, centre_w, cfg, opts):
                    w = centre_w + off
                    line = _line_start(table, proj, p, w, cfg, opts)
                    if line is None:
                        continue
                    s, gap = line
                    best: tuple[Outcome, float] | None = None
                    for length in opts.fallback_lengths_m:
                        t = np.round(_travel(table, proj, s, w, length, cfg, opts, gap), 4)
                        key = (len(memo_dirs), t.tobytes())
                        oc = memo.get(key)
                        if oc is None:
                            shift = t[:, None] * u[None, :]
                            inside = table.inside(shift, opts.workspace_margin_m, t > 0)
                            oc = memo[key] = outcome_of(table.distances(shift), clearance,
                                                        iso_m, inside)
                        if best is None or oc.key() > best[0].key():
                            best = (oc, length)
                    assert best is not None
                    oc, length = best
                    sig = (oc.key(), length)
                    if sig in seen:                 # a neighbouring line predicts the same
                        continue
                    seen.add(sig)
                    start = np.array([*(w * proj.n + s * u), tcp_z])
                    end = start + np.array([*(u * (gap + length)), 0.0])
                    try:
                        checked_push(envelope, start, end, opts.speed_mps)
                    except SafetyError:
                        continue
                    out.append(FallbackCandidate(ci, letter, source, u, off, start, end, length,
                                                 oc))
    return out


MOVED_M = 0.001   # a rolled-out piece whose centre of mass moved this far was moved by the push


def rollout_outcome(r: PushRolloutResult, cfg: CellConfig, opts: PushOptions,
                    start: list[PerceivedPiece] | tuple[PerceivedPiece, ...] = ()) -> Outcome:
    """The outcome the virtual world predicts (isolated at clearance + `robust_margin_m`;
    `stuck` when a cluster it leaves has no free push start). Inside the workspace (shrunk by
    `workspace_margin_m`) means: nothing lost, and every piece the push moved (`MOVED_M` from
    its pose in `start`, the poses the rollout began from; every piece when `start` is empty)
    ends inside. The kinematic predictions judge only the pieces they move too: a piece left
    in the margin untouched is no push's fault, and would otherwise mark every rollout
    outside."""
    clearance = cfg.task.clearance_m
    if not r.pieces:
        return Outcome(not r.lost, 0, 0, 0.0)
    table = _Table(r.pieces, cfg)
    before = {pc.letter: pc.centroid_m[:2] for pc in start}
    moved = np.array([k not in before or float(np.linalg.norm(
        table.coms[i] - before[k])) >= MOVED_M for i, k in enumerate(table.letters)])
    lo = np.asarray(cfg.workspace.min_m) + opts.workspace_margin_m
    hi = np.asarray(cfg.workspace.max_m) - opts.workspace_margin_m
    coms = table.coms[moved]
    inside = not r.lost and bool(np.all(coms >= lo) and np.all(coms <= hi))
    oc = outcome_of(table.base, clearance, clearance + opts.robust_margin_m, inside)
    return replace(oc, stuck=_stuck(table, cfg, opts))


def _stuck(table: _Table, cfg: CellConfig, opts: PushOptions, n_directions: int = 16) -> bool:
    """True when some cluster of the table (pieces closer than the clearance) has no free push
    start along `n_directions` directions and the cluster's face axes (the gripper body cannot
    come down beside two tall pieces close together, for one)."""
    near = table.base < cfg.task.clearance_m
    groups = _groups(near)
    clusters = [g for g in groups if len(g) > 1]
    for cluster in clusters:
        yaw = formation_yaw([table.pieces[i] for i in cluster])
        angles = [2 * math.pi * k / n_directions for k in range(n_directions)]
        angles += [yaw + k * math.pi / 4 for k in range(8)]
        free = False
        for angle in angles:
            proj = _project(table, _unit(angle))
            for p in cluster:
                centre_w = float(table.coms[p] @ proj.n)
                if any(_line_start(table, proj, p, centre_w + off, cfg, opts) is not None
                       for off in _line_offsets(table, proj, p, centre_w, cfg, opts)):
                    free = True
                    break
            if free:
                break
        if not free:
            return True
    return False


def _groups(near: np.ndarray) -> list[list[int]]:
    """Connected groups of a symmetric adjacency matrix (P, P), as sorted index lists."""
    rows, cols = np.nonzero(np.triu(near, 1))
    pairs = [(int(a), int(b)) for a, b in zip(rows, cols, strict=True)]
    return group(list(range(len(near))), pairs)


def _diverse(cands: list[FallbackCandidate], min_turn_deg: float = 20.0) -> list[FallbackCandidate]:
    """The candidates in rank order, dropping those that push the same piece in nearly the
    same direction as a better one."""
    tol = math.cos(math.radians(min_turn_deg))
    out: list[FallbackCandidate] = []
    for c in sorted(cands, key=FallbackCandidate.rank_key):
        if any(o.pushed == c.pushed and float(o.direction @ c.direction) > tol for o in out):
            continue
        out.append(c)
    return out


def _push_of(cand: FallbackCandidate, opts: PushOptions) -> Push:
    """The candidate as the virtual world's push."""
    return Push(cand.pushed, cand.start_m, cand.end_m, opts.speed_mps, opts.push_tip_height_m)


def _record(pool: RolloutWorkers, spec: WorldSpec, cands: list[FallbackCandidate],
            cfg: CellConfig, opts: PushOptions) -> list[FallbackCandidate]:
    """Roll the candidates out (one wave) and store their predicted outcomes."""
    jobs = [PushJob(spec, _push_of(c, opts)) for c in cands]
    for cand, r in zip(cands, pool.run(jobs), strict=True):
        cand.rollout = r
        cand.rolled = rollout_outcome(r, cfg, opts, spec.pieces) if r.ok else None
    return cands


# ----------------------------------------------------------------------------------------
# The planner


def plan_fallback(scene: Scene, cfg: CellConfig, tcp_position_m: np.ndarray,
                  params: PhysicalParams, opts: PushOptions,
                  decision: PushDecision, spec: WorldSpec | None = None
                  ) -> FallbackCandidate | None:
    """The best executable push that is not clean (module doc, 5 to 7); None when there is
    none. `spec`: the settled virtual world of these pieces, when the caller built it
    already (`VirtualWorld.from_pieces(...).spec`)."""
    started: list[RolloutWorkers] = []           # the workers start while candidates are made
    starter = threading.Thread(
        target=lambda: started.append(RolloutWorkers(opts.workers, inline=True)), daemon=True)
    starter.start()
    pieces = perceived_pieces(scene)
    try:
        cands = fallback_candidates(scene, pieces, cfg, np.asarray(tcp_position_m, float)[:2],
                                    opts)
    finally:
        starter.join()
    pool = started[0] if started else RolloutWorkers(0)
    since = pool.mark()
    # The waves are those of the planned pool whether or not its processes started: a pool
    # that fell back to running here (`fallback_reason`) runs them one by one, slower, and the
    # decision is the same (a wave as wide as the pool that happened to start made another).
    width = 1 + max(0, opts.workers)
    decision.candidates = len(cands)
    if not cands:
        pool.close()
        return None
    envelope = SafetyEnvelope.from_config(cfg)
    clearance = cfg.task.clearance_m
    with pool:
        if spec is None:                         # every rollout runs in a world built from it
            settled = VirtualWorld.from_pieces(pieces, cfg, params, tcp_position_m)
            spec = settled.spec
            settled.close()
        # Progress is judged as the rollouts judge it, from where they start: the settled
        # poses (a piece vision placed a little off may come to rest against another), at
        # the rollouts' isolation margin. The kinematic predictions keep the perceived poses
        # and the wider `margin_m`: they move pieces rigidly with the pads, with no turning
        # and no give, and rank candidates only; the rollouts decide.
        now = decision.before = outcome_of(_Table(list(spec.pieces), cfg).base, clearance,
                                           clearance + opts.robust_margin_m)
        order = _diverse(cands)
        rolled: list[FallbackCandidate] = []

        def best_of(cs: list[FallbackCandidate]) -> FallbackCandidate | None:
            ok = [c for c in cs if c.rolled is not None]
            return max(ok, key=lambda c: (c.rolled.key(), [-v for v in c.rank_key()[0]]),
                       default=None)

        i = 0
        while i < len(order):
            best = best_of(rolled)
            room = opts.max_rollouts - len(rolled)
            if best is not None and (room <= 0 or len(rolled) >= opts.min_rollouts and (
                    best.rolled.progress() > now.progress() and
                    best.rolled.progress() >= order[i].predicted.progress())):
                break                        # budget spent, or nothing left looks better
            wave = order[i:i + (min(width, room) if best is not None else width)]
            i += len(wave)
            rolled += _record(pool, spec, wave, cfg, opts)
        best = best_of(rolled)
        if best is None:
            pool.raise_if_all_crashed(since)
            decision.rolled, decision.rollouts = rolled, len(rolled)
            return None                      # no candidate could be executed
        for _ in range(opts.max_extensions):
            if best.rolled.progress() >= best.predicted.progress():
                break
            longer = []                      # the rollout fell short: push further
            for k in range(1, width + 1):
                c = best.lengthened(k * opts.extend_m)
                if c.length_m > opts.max_fallback_length_m + 1e-9:
                    break
                try:
                    checked_push(envelope, c.start_m, c.end_m, opts.speed_mps)
                except SafetyError:
                    break
                longer.append(c)
            if not longer:
                break
            rolled += _record(pool, spec, longer, cfg, opts)
            better = [c for c in longer if c.rolled is not None
                      and c.rolled.key() > best.rolled.key()]
            if not better:
                break
            best = max(better, key=lambda c: c.rolled.key())
        decision.pool_note = pool.fallback_reason if started else \
            "the rollout workers did not start"
    decision.rolled = rolled
    decision.rollouts = len(rolled)
    return best


def unpredicted_push(scene: Scene, decision: PushDecision, opts: PushOptions
                     ) -> PushPlan | None:
    """After a fallback that rolled out no push: the best-ranked candidate (kinematic model)
    whose rollout was refused only because a piece of the settled virtual world lay under its
    start (the planner checked that start clear of the pieces the camera saw), as a plan with
    no prediction; None when there is none. Sets `decision.kind` to "unpredicted"."""
    for cand in decision.rolled:                 # in rank order
        if cand.rollout is not None and cand.rollout.start_on is not None:
            decision.kind, decision.chosen = "unpredicted", cand
            return _fallback_plan(scene, cand, decision, opts)
    return None


def _fallback_plan(scene: Scene, cand: FallbackCandidate, decision: PushDecision,
                   opts: PushOptions) -> PushPlan:
    """A fallback candidate as the plan: the rest state its rollout predicted (none when the
    rollout was refused), and the decision's other rolled-out candidates."""
    rollout = cand.rollout
    return PushPlan((cand.pushed, _partner(scene, cand)), cand.pushed, cand.start_m,
                    cand.end_m, opts.speed_mps, decision.total_s,
                    tip_height_m=opts.push_tip_height_m,
                    predicted_blocks=[pc.block() for pc in rollout.pieces]
                    if rollout is not None and rollout.ok else [],
                    candidates=[_candidate_record(c) for c in decision.rolled if c is not cand])


def _partner(scene: Scene, cand: FallbackCandidate) -> str:
    """The piece the push separates the pushed one from: among its perceived contacts, the
    one the rollout leaves farthest from it."""
    partners = [a if b == cand.pushed else b for a, b in (c.pair for c in scene.contacts)
                if cand.pushed in (a, b)]
    if not partners:
        return cand.pushed
    if cand.rollout is None or not cand.rollout.ok:
        return partners[0]
    after = {pc.letter: pc for pc in cand.rollout.pieces}
    if cand.pushed not in after:
        return partners[0]
    moved = after[cand.pushed].geometry()
    return max(partners, key=lambda k: piece_distance(moved, after[k].geometry())
               if k in after else math.inf)


def _candidate_record(cand: FallbackCandidate) -> dict:
    """A rolled-out fallback candidate as the plan's (and the recording's) plain record;
    `isolated` and `groups` are None when its rollout was refused."""
    rolled = cand.rolled
    return {"pushed": cand.pushed, "start_m": np.asarray(cand.start_m, float).tolist(),
            "end_m": np.asarray(cand.end_m, float).tolist(),
            "isolated": None if rolled is None else rolled.isolated,
            "groups": None if rolled is None else rolled.groups}


def _checked_clean(vw: VirtualWorld, plan: PushPlan, pieces: list[PerceivedPiece],
                   cfg: CellConfig, opts: PushOptions, decision: PushDecision) -> PushPlan | None:
    """The clean push, or it lengthened by up to `max_extensions` x `extend_m`, whose rollout
    in the virtual world leaves the pushed piece isolated from its partner (at clearance +
    `robust_margin_m`) without losing a piece or bringing two others closer; None when no
    length does. (The kinematic model behind clean pushes assumes the piece slides with the
    pads; pushed off its centre it turns, and measured on pure_push random-7-s43 a clean push
    from 17.7 mm left the pair 14.3 mm apart.)"""
    envelope = SafetyEnvelope.from_config(cfg)
    isolated_m = cfg.task.clearance_m + opts.robust_margin_m
    # The rollouts start from the virtual world's settled poses, not the perceived ones: a
    # piece vision placed a little off comes to rest before the push, and the push must not
    # be blamed for that.
    start = {pc.letter: pc for pc in vw.start_pieces}
    letters = [pc.letter for pc in pieces if pc.letter in start]
    before = _Table([start[k] for k in letters], cfg).base
    u = np.asarray(plan.end_m, float) - np.asarray(plan.start_m, float)
    u[2] = 0.0
    u /= max(float(np.linalg.norm(u)), 1e-12)
    for k in range(opts.max_extensions + 1):
        end = np.asarray(plan.end_m, float) + k * opts.extend_m * u
        if k and float(np.linalg.norm((end - plan.start_m)[:2])) - opts.gap_m > (
                opts.max_length_m + 1e-9):
            break                                        # the piece would go too far
        try:
            checked_push(envelope, plan.start_m, end, plan.speed_mps)
        except SafetyError:
            break
        r = vw.rollout_push(Push(plan.pushed, plan.start_m, end, plan.speed_mps,
                                 plan.tip_height_m))
        decision.rollouts += 1
        if not r.ok or r.lost:
            continue
        after = {pc.letter: pc for pc in r.pieces}
        a, b = plan.pair
        if a not in after or b not in after:
            continue
        if piece_distance(after[a].geometry(), after[b].geometry()) < isolated_m:
            continue
        if any(k not in after for k in letters):
            continue
        table = _Table([after[k] for k in letters], cfg).base
        if np.any((table < cfg.task.clearance_m) & (table < before - 1e-3)):
            continue                                     # drove two pieces together
        return replace(plan, end_m=end, predicted_blocks=[pc.block() for pc in r.pieces])
    return None


def plan_push(scene: Scene, cfg: CellConfig, tcp_position_m: np.ndarray, *,
              options: PushOptions | None = None, params: PhysicalParams | None = None,
              decision: PushDecision | None = None, unpredicted: bool = False
              ) -> PushPlan | None:
    """The clean push for the contact nearest the end effector (the next ones when its pushes
    are all blocked); when no contact has one, the executable push with the best outcome the
    virtual world predicts (module doc). None only when no push can be executed at all.
    `params`: the virtual world's physical parameters (default: the cell file's nominal
    values); `decision`, when given, is filled in with how the push was chosen.

    `unpredicted`: when the virtual world could roll out none of the fallback's pushes because
    its settled pieces lie under every start (a piece that rests on something the camera does
    not see falls in it, and lands where the camera saw none), the push the kinematic model
    ranks best, whose start is clear of every piece the camera saw (`unpredicted_push`)."""
    opts = options or PushOptions()
    decision = decision if decision is not None else PushDecision()
    start = time.perf_counter()
    pieces = perceived_pieces(scene)
    tcp = np.asarray(tcp_position_m, float)[:2]
    contacts = sorted(perceived_contacts(scene),
                      key=lambda c: float(np.linalg.norm(np.asarray(c.region_centre_m)[:2]
                                                         - tcp)))
    params = nominal_params(cfg) if params is None else params
    unchecked: PushPlan | None = None
    vw: VirtualWorld | None = None
    try:
        for contact in contacts:
            cands = push_candidates(contact, pieces, cfg, opts, first_only=True)
            if not cands:
                continue
            best = min(cands, key=lambda c: (c.rank, c.offset_m, c.length_m))
            plan = PushPlan(tuple(contact.pair), best.pushed, best.start_m, best.end_m,
                            opts.speed_mps, tip_height_m=opts.push_tip_height_m)
            if not opts.check_clean:
                decision.kind, decision.total_s = "clean", time.perf_counter() - start
                plan.planning_time_s = decision.total_s
                return plan
            unchecked = unchecked or plan
            if vw is None:
                vw = VirtualWorld.from_pieces(pieces, cfg, params, tcp_position_m)
            checked = _checked_clean(vw, plan, pieces, cfg, opts, decision)
            if checked is not None:
                decision.kind, decision.total_s = "clean", time.perf_counter() - start
                checked.planning_time_s = decision.total_s
                return checked
    finally:
        if vw is not None:
            vw.close()
    if not scene.clusters:
        decision.total_s = time.perf_counter() - start
        return None
    chosen = plan_fallback(scene, cfg, tcp_position_m, params, opts, decision,
                           spec=vw.spec if vw is not None else None)
    decision.total_s = time.perf_counter() - start
    if chosen is None:
        if unchecked is not None:                # better than nothing: the paper's push
            decision.kind = "clean"
            unchecked.planning_time_s = decision.total_s
            return unchecked
        return unpredicted_push(scene, decision, opts) if unpredicted else None
    decision.kind, decision.chosen = "fallback", chosen
    assert chosen.rollout is not None and chosen.rollout.ok  # only rolled-out ones are chosen
    return _fallback_plan(scene, chosen, decision, opts)


# ----------------------------------------------------------------------------------------
# Room for tilted pieces: pushed away from the others before they are picked

TILTED_DIRECTIONS = 16
TILTED_MAX_POINTS = 400
_SEEN_TOL_M = 0.002       # distances between footprints' points are this noisy


def _points_to_piece_xy(points_xy: np.ndarray, piece: PerceivedPiece) -> float:
    """Smallest table-plane distance from 2-D points to a piece's cubes (boxes; each point
    taken at the height of the cube's centre)."""
    cubes = piece.cubes_m
    p = np.zeros((len(points_xy), len(cubes), 3))
    p[..., :2] = points_xy[:, None, :]
    p[..., 2] = cubes[None, :, 2]
    local = (p - cubes[None]) @ np.asarray(piece.rotation, float)
    out = np.linalg.norm(np.maximum(np.abs(local) - piece.cube_size_m / 2.0, 0.0), axis=-1)
    return float(out.min()) if out.size else math.inf


def _thinned(points: np.ndarray, at_most: int) -> np.ndarray:
    """Every k-th point, k chosen so that at most `at_most` remain."""
    step = max(1, int(math.ceil(len(points) / at_most)))
    return points[::step]


@dataclass
class _Seen:
    """A piece as the camera saw it (its footprint's world points), and distances from
    translated copies of it to the other pieces, by their footprints and by their poses."""

    letter: str
    points_m: np.ndarray                                        # (N, 3), thinned
    others: dict[str, tuple[PerceivedPiece | None, cKDTree | None]]  # letter -> (pose, points)

    @classmethod
    def of(cls, scene: Scene, letter: str) -> _Seen | None:
        sp = scene.piece(letter)
        if sp is None or not len(sp.footprint.points_m):
            return None
        poses = {p.letter: p for p in perceived_pieces(scene)}
        others = {}
        for p in scene.pieces:
            if p.letter != letter:
                xy = _thinned(np.asarray(p.footprint.points_m, float), TILTED_MAX_POINTS)[:, :2]
                others[p.letter] = (poses[p.letter], cKDTree(xy) if len(xy) else None)
        return cls(letter, _thinned(np.asarray(sp.footprint.points_m, float), TILTED_MAX_POINTS),
                   others)

    def distance_m(self, other: str, shift_xy: np.ndarray | None = None) -> float:
        """Distance to one other piece, this one moved by shift_xy (2,)."""
        xy = self.points_m[:, :2] + (0.0 if shift_xy is None else np.asarray(shift_xy)[None])
        pose, tree = self.others[other]
        seen = math.inf if tree is None else float(tree.query(xy)[0].min())
        return seen if pose is None else min(seen, _points_to_piece_xy(xy, pose))

    def nearest_m(self, shift_xy: np.ndarray | None = None, *,
                  besides: str | None = None) -> float:
        """Distance to the nearest other piece (but `besides`), this one moved by shift_xy
        (2,)."""
        return min((self.distance_m(k, shift_xy) for k in self.others if k != besides),
                   default=math.inf)


def tilted_room_needed_m(cfg: CellConfig, options: PushOptions | None = None) -> float:
    """The room a tilted piece is given before its pick: the clearance plus
    `tilted_margin_m`."""
    return cfg.task.clearance_m + (options or PushOptions()).tilted_margin_m


def tilted_room_m(scene: Scene, letter: str) -> float:
    """How far a piece is from the nearest other piece by what the camera saw of it (its
    footprint's points; the others by footprints and poses): unlike its pose's, this holds
    for a tilted piece too. inf when it is alone or not in the scene."""
    seen = _Seen.of(scene, letter)
    return math.inf if seen is None else seen.nearest_m()


def plan_tilted_push(scene: Scene, letter: str, cfg: CellConfig, *,
                     options: PushOptions | None = None) -> PushPlan | None:
    """A push that gives a tilted piece (standing on cube edges, leaning: `Scene.tilted`)
    room: `tilted_margin_m` beyond the clearance from the other pieces
    (`tilted_room_needed_m`).

    Vision fits poses lying on a face, so a tilted piece's pose - and the grasp planned on it -
    can be a cube off: fingers closing where the pose says shove the piece that far (hybrid
    random-7-s9 at gap 0.2: T 29 mm from V, its pose 18.5 mm off, shoved to 11 mm from V as
    the fingers closed). With that much room the shove keeps it isolated. (A push does not lay
    such a piece flat: in that run pieces standing on two cube edges slid and turned on them
    when pushed. Tipping the V arch over a support edge 18 mm from its centre of mass takes a
    push higher than 18 mm / friction 0.3 = 60 mm, taller than the piece.)

    The tilted piece itself is slid away from every other piece (`_room_push`); when it has no
    such push (boxed in by the workspace's edge, say), the pieces too close to it, nearest
    first, are each slid away from it. None when the piece is not in the scene or nothing can
    be pushed so."""
    opts = options or PushOptions()
    target = tilted_room_needed_m(cfg, opts)
    seen = _Seen.of(scene, letter)
    if seen is None:
        return None
    plan = _room_push(seen, None, target, cfg, opts)
    if plan is not None:
        return plan
    near = sorted((d, k) for k in seen.others if (d := seen.distance_m(k)) < target)
    for _, other in near:
        mover = _Seen.of(scene, other)
        plan = None if mover is None else _room_push(mover, letter, target, cfg, opts)
        if plan is not None:
            return plan
    return None


def tilted_cluster_push(scene: Scene, cfg: CellConfig, *, options: PushOptions | None = None,
                        decision: PushDecision | None = None) -> PushPlan | None:
    """The last push for clusters that no push line has a free start for: room for one of
    their tilted pieces (`plan_tilted_push`), clusters and their pieces in the scene's order.
    Pieces leaning on each other are tall all over, so the gripper body would come down on one
    wherever the pads could meet the other (hybrid random-7-s69 on docs/results-wide's cell:
    V leaning on P, none of 280 lines free); a room push plans on what the camera saw of the
    piece and slid V off P, flat. Sets `decision.kind` to "tilted"; None when no cluster has a
    tilted piece with such a push."""
    tilted = set(scene.tilted)
    for cluster in scene.clusters:
        for letter in (k for k in cluster if k in tilted):
            plan = plan_tilted_push(scene, letter, cfg, options=options)
            if plan is not None:
                if decision is not None:
                    decision.kind = "tilted"
                return plan
    return None


UNSEEN = "?"              # the partner of a push off something the camera does not see


def plan_push_off_unseen(scene: Scene, letter: str, cfg: CellConfig, *,
                         options: PushOptions | None = None) -> PushPlan | None:
    """A push that slides a piece resting on something the camera does not see
    (`Scene.resting_on_unseen`) off it, before it is picked: picked there it is not isolated
    (pure_push seven-e at reality gap 0.2: T perched on its stem on A, which it hid from the
    camera for seven looks; picked so, "unsafe pick: T 0.0 mm from A").

    What it rests on lies under its cubes that nothing seen holds up (`Scene.unseen_support`):
    the push (`_room_push`, on what the camera saw of the piece) slides it until its footprint
    is the clearance from the spots under those cubes, with the fingertips `push_tip_height_m`
    above the piece's lowest cube bottom instead of the table, so that the pads drive the piece
    and pass over what it rests on, which its friction on the table keeps in place. The pair of
    the plan is (letter, `UNSEEN`). None when the piece is not such a piece or has no such
    push."""
    opts = options or PushOptions()
    support = scene.unseen_support().get(letter)
    seen = _Seen.of(scene, letter)
    sp = scene.piece(letter)
    if support is None or seen is None or sp is None:
        return None
    size = sp.pose.cube_size_m
    rotation = np.asarray(sp.pose.rotation, float)
    grid = (np.stack(np.meshgrid(*[np.linspace(-0.5, 0.5, 5)] * 3), -1).reshape(-1, 3)
            * size) @ rotation.T                         # a cube's volume, in the world frame
    under = (support[:, None, :] + grid[None]).reshape(-1, 3)[:, :2]
    seen.others[UNSEEN] = (None, cKDTree(under))
    bottom_m = float(np.asarray(sp.pose.cube_centres_m)[:, 2].min()) - size / 2.0
    raised = replace(opts, push_tip_height_m=max(bottom_m, 0.0) + opts.push_tip_height_m)
    if raised.push_tip_height_m > MAX_PUSH_TIP_HEIGHT_M:
        return None                          # higher than any push runs (push_route)
    return _room_push(seen, UNSEEN, cfg.task.clearance_m, cfg, raised)


def hidden_room_needed_m(cfg: CellConfig) -> float:
    """The room a piece beside spots where a missing piece may lie hidden
    (`Scene.hidden_spots`) is given before its pick: the clearance from a cube at any of those
    spots whatever its yaw, so the clearance plus half a cube's diagonal from the spots'
    centres."""
    return cfg.task.clearance_m + cfg.task.cube_size_m * math.sqrt(0.5)


def _seen_from_hidden(scene: Scene, letter: str, spots_m: np.ndarray) -> _Seen | None:
    """`_Seen` of a piece with the hidden spots' centres as the other piece `UNSEEN`."""
    seen = _Seen.of(scene, letter)
    spots = np.asarray(spots_m, float).reshape(-1, 3)
    if seen is None or not len(spots):
        return None
    seen.others[UNSEEN] = (None, cKDTree(spots[:, :2]))
    return seen


def hidden_room_m(scene: Scene, letter: str, spots_m: np.ndarray) -> float:
    """How far a piece is, by what the camera saw of it (its footprint's points), from the
    centres of hidden spots (K, 3). inf when it is not in the scene or there are none."""
    seen = _seen_from_hidden(scene, letter, spots_m)
    return math.inf if seen is None else seen.distance_m(UNSEEN)


def plan_push_from_hidden(scene: Scene, letter: str, spots_m: np.ndarray, cfg: CellConfig, *,
                          options: PushOptions | None = None) -> PushPlan | None:
    """A push that slides a piece away from spots where a missing piece may lie hidden
    (`Scene.hidden_spots`, (K, 3) centres) until it is `hidden_room_needed_m` from them,
    before it is picked: picked beside them, it may not be isolated from the hidden piece
    (pure_push seven-e on the wider workspace: P and Z picked 19.7 and 15.5 mm from an A that
    a T perched on B hid). The push (`_room_push`, on what the camera saw of the piece) keeps
    it from every other piece as a room push does, but keeps it isolated: no closer to any
    than vision's clearance (`Scene.clearance_m`) unless it already is. It aims
    `hidden_margin_m` beyond the room needed, since the piece may slide short or turn. The
    pair of the plan is (letter, `UNSEEN`). None when the piece is not in the scene, there
    are no spots, or it has no such push."""
    opts = options or PushOptions()
    seen = _seen_from_hidden(scene, letter, spots_m)
    if seen is None:
        return None
    return _room_push(seen, UNSEEN, hidden_room_needed_m(cfg) + opts.hidden_margin_m, cfg,
                      opts, keep_m=scene.clearance_m + 2 * _SEEN_TOL_M)


def _room_push(seen: _Seen, away_from: str | None, target_m: float, cfg: CellConfig,
               opts: PushOptions, keep_m: float | None = None) -> PushPlan | None:
    """The shortest push sliding the piece `seen` until it is `target_m` from `away_from` (from
    every other piece when None), planned on what the camera saw of it: its footprint's world
    points. For each of `TILTED_DIRECTIONS` directions the closed pads come down behind
    those points (`gap_m` off, on the line through their centroid; further back when the
    gripper body would come down on a part taller than the pads) at push height, and drive
    the piece the shortest length (`step_m` steps, `min_travel_m` to `max_length_m`) that
    does it, without the piece coming closer on the way to any other piece than it is now or
    `keep_m` (default the clearance), less `_SEEN_TOL_M`. The gripper must come down clear of
    every piece, its sweep touch no other piece, the piece stay inside the workspace less its
    margin (or go no further out than it already is) and the path inside the safety
    envelope. The shortest push wins (ties: the one leaving most room, then the first
    direction)."""
    mover = seen.letter
    pts = seen.points_m
    xy = pts[:, :2]
    centre = xy.mean(axis=0)                  # the push line: through the seen centroid
    # The piece pushed away from (`away_from`, the unseen support included) is not a
    # neighbour to keep: counted, it would set the floor at ~0 and let the push drive the
    # piece into any other.
    keep = cfg.task.clearance_m if keep_m is None else keep_m
    floor = min(seen.nearest_m(besides=away_from), keep) - _SEEN_TOL_M
    others = [pose for pose, _ in seen.others.values() if pose is not None]
    g = cfg.gripper_geometry()
    pad_t, pad_w, pad_z = g.pad_size_m
    bx, by, _ = g.body_size_m
    tall = pts[:, 2] > opts.push_tip_height_m + pad_z - 0.002    # what the gripper body meets
    tcp_z = opts.push_tip_height_m + g.tcp_above_tip_m
    envelope = SafetyEnvelope.from_config(cfg)
    lo = np.minimum(np.asarray(cfg.workspace.min_m) + opts.workspace_margin_m, xy.min(axis=0))
    hi = np.maximum(np.asarray(cfg.workspace.max_m) - opts.workspace_margin_m, xy.max(axis=0))
    hull = convex_hull_xy(xy)                # (a piece in the margin may stay there)
    steps = opts.step_m * np.arange(1, int(round(opts.max_length_m / opts.step_m)) + 1)
    best: tuple[float, float, PushPlan] | None = None
    for k in range(TILTED_DIRECTIONS):
        u = _unit(2.0 * math.pi * k / TILTED_DIRECTIONS)
        n = np.array([-u[1], u[0]])
        w = float(centre @ n)
        across = np.abs(xy @ n - w)
        strip = across <= pad_w / 2 + opts.sweep_margin_m
        if not np.any(strip):
            continue
        rear = float((xy[strip] @ u).min())
        start_s = rear - pad_t - opts.gap_m
        under_body = tall & (across <= by / 2 + opts.body_margin_m)
        if np.any(under_body):                   # run-up: the body comes down clear of it
            start_s = min(start_s, float((xy[under_body] @ u).min()) - bx / 2
                          - opts.body_margin_m)
        start_xy = w * n + start_s * u
        pads = rectangle_xy(start_xy, u, pad_t + opts.sweep_margin_m,
                            pad_w / 2 + opts.sweep_margin_m)
        if polygons_overlap(pads, hull) or not start_clear(start_xy, u, others, cfg,
                                                           opts.sweep_margin_m, opts):
            continue
        length = room = None
        for s in steps:
            if best is not None and s > best[0] + 1e-9:
                break
            moved = xy + s * u
            if np.any(moved < lo) or np.any(moved > hi):
                break
            nearest = seen.nearest_m(s * u, besides=away_from)
            if nearest < floor:
                break                            # driven towards a neighbour
            d = nearest if away_from is None else seen.distance_m(away_from, s * u)
            if d >= target_m and s >= opts.min_travel_m - 1e-9:
                length, room = float(s), d
                break
        if length is None or room is None:
            continue
        end_xy = w * n + (rear - pad_t + length) * u
        if not _sweep_clear(start_xy, end_xy, u, mover, others, cfg, opts):
            continue
        path = _enveloped(start_xy, end_xy, tcp_z, envelope, cfg, opts)
        if path is None:
            continue
        start, end = path
        if best is None or length < best[0] - 1e-9 or room > best[1] + 1e-9:
            partner = away_from if away_from is not None else min(seen.others,
                                                                  key=seen.distance_m)
            best = (length, room, PushPlan((mover, partner), mover, start, end, opts.speed_mps,
                                           tip_height_m=opts.push_tip_height_m))
    return None if best is None else best[2]
