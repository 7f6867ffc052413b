"""The scatter planner (paper §4.3, §5.1): one dynamic strike chosen in the virtual world.

1. Candidates. Along `directions` horizontal directions u (a grid turned `direction_offset_deg`
   from the formation's face normals: face-on impacts on several faces at once are the least
   predictable) and for each perceived piece, a central strike: the TCP line runs through the
   piece's centre of mass along u, at a fingertip height that lets the gripper body pass over
   every piece it meets first. A candidate is kept when the closed fingers reach that piece
   first, the contact pose is reachable (IK), and — at its speed — the strike fits the safety
   envelope and the primitive's own check (`motion.plan_strike`: reach, joint speeds). The
   contact point is the TCP position at which the leading finger pad touches the piece.
2. Ranking. The paper's rule is the baseline and always searched first: the direction of
   maximum impulse, i.e. the largest arm effective mass 1 / (n^T J M^-1 J^T n) at the contact
   pose. The others follow by a prior that favours open workspace ahead of the formation
   (measured on the shipped formations, the effective mass barely predicts success).
3. Speed: the paper's feedback routine, per candidate. Start from the analytic speed of eqs
   (20)-(21) (`physics.impulse.strike_speed_for_distance`) at which the struck piece would
   slide the spread the formation needs (capped below the speed that would slide it out of
   the open space); roll out; raise the speed from the error between the desired and the
   predicted minimum gap (the gap grows about as v^2: v <- v sqrt(g*/g), limited to
   x1.15..x1.8), bisect back when a piece is lost (or rests within `border_m` of the
   workspace border) or the arm refuses the speed; stop when the desired gap (clearance +
   margin) is reached.
4. The feedback search runs in the scene's own virtual world (the paper's single
   prediction), built from lattice-refined poses (`planning.lattice`: a packed group's pieces
   snapped onto their common cube lattice, ~0.07 mm from the truth instead of ~0.4 mm): a
   strike on a packed formation is chaotic, and only the exact scene predicts which speed
   separates which pieces (measured: with refined poses the prediction matches the cell's
   outcome at reality gap 0). Robustness, beyond the paper (up to five pieces; on 6-7 the
   whole budget goes to the search, `effective_options`): the best (candidate, speed) arms
   then go through successive halving on uncertainty samples — parameters drawn around the
   estimate, poses jittered by the perception noise, the cube pitch spread by
   `pitch_spread_m` around the modelled one (vision reports solid cubes of the nominal edge;
   the modelled piece has a `cube_joint_m` joint between its cubes, as the cell's pieces).
   The winner: no piece lost in any sample (nor within 10 % of a speed that lost one), then
   singulating every piece in the scene's world, then the best mean outcome — isolated
   pieces, a bonus for all of them, the minimum gap up to the desired one. With
   `singulate_first` (a tree that fails on a cluster as on a lost piece: `scatter_once`) the
   first two swap: a strike that singulates outranks a safe one that leaves a cluster.
5. Up to SMALL_FORMATION pieces, the best-ranked safe strikes that singulate in the scene's
   world (at most VERIFIED; with `singulate_first` risky ones too) are rolled out again there
   with the cell's full strike primitive (transit from where the arm is, settle, line)
   instead of the planning line, which starts the arm at rest on the line; the first that
   singulates that way too, losing nothing and resting nothing within `border_m` of the
   workspace border, is struck (`_verified`).
   When none does, the search counts as finding no singulating strike (and is widened).
6. The plan reports the rollout of the chosen strike in the scene's virtual world as its
   prediction (the full primitive's, when it was verified).
7. Hidden parts (up to SMALL_FORMATION pieces). When vision cannot tell between poses of a
   piece that explain the frame equally well (`PiecePose.alternative_poses`: a cube the
   camera cannot see, as V's lower cube under an overhang), each alternative is a hypothesis
   of its own (at most MAX_HYPOTHESES worlds in all): the strike is planned in each, every
   hypothesis' strike is rolled out in the others' worlds, and the strike that singulates,
   losing nothing, in the most of them wins (then the scene's own choice). Measured on
   random-3-s3, whose V vision places the wrong way round: the strike planned on the other
   hypothesis singulates in both worlds and in the cell; the one planned on vision's choice
   singulated only in its own world, and not in the cell.

All rollouts of a step run in parallel in `RolloutWorkers` (one process per core); the
rollout budget (`effective_options`: 36 for 6-7 pieces) keeps a 7-piece decision at 2-3 s on
2 cores (benchmarks/planning.py). Up to four pieces the search is longer, and a second,
wider one follows when the first finds no safe singulating strike (`widened_options`). The
outcome of a strike on a packed formation is chaotic (sub-millimetre differences change which
pieces separate): see benchmarks/planning.py.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from soma_bt.cell.config import CellConfig
from soma_bt.cell.sim import motion
from soma_bt.footprints import (
    clip_to_strip,
)
from soma_bt.physics.impulse import strike_speed_for_distance
from soma_bt.physics.params import PhysicalParams
from soma_bt.planning.lattice import LatticeOptions, formation_yaw, snap_to_lattice
from soma_bt.planning.plans import ScatterPlan
from soma_bt.planning.virtual_world import (
    PerceivedPiece,
    RolloutResult,
    Strike,
    VirtualWorld,
    WorldSpec,
    check_strike_envelope,
    perceived_pieces,
)
from soma_bt.planning.workers import RolloutJob, RolloutWorkers
from soma_bt.soma.distance import clusters
from soma_bt.vision.scene import Scene

LOST_PENALTY = 6.0   # value of one lost piece (a lost piece fails the whole run)
LOSS_SPEED_MARGIN = 0.9  # a strike within 10 % of a speed that lost a piece counts as risky


@dataclass
class ScatterOptions:
    """Knobs of the scatter planner (the budgets of `effective_options`: 2-3 s per 7-piece
    decision on 2 cores, 3-7 s per 3-4-piece one)."""

    margin_m: float = 0.01            # desired gap = clearance + margin
    directions: int = 16              # strike directions tried around the formation
    direction_offset_deg: float = 7.5  # grid offset from the pieces' face normals (face-on
                                       # impacts on several faces at once are the least
                                       # predictable)
    offsets: tuple[float, ...] = (0.0,)  # strike lines' sideways offsets (cube sizes)
    iterations: int = 3               # feedback rounds per candidate
    rollouts: int | None = None       # rollout budget (None: see `effective_options`)
    search_share: float = 0.5         # share of the budget for the feedback search
    samples: int = 8                  # uncertainty samples (0: plan on the estimate alone)
    param_spread: float = 0.1         # relative half-width of the parameter samples
    # The samples' pose and pitch noise is wider than the simulated camera's error after the
    # lattice refinement (0.058 mm RMS per axis, 0.0012 rad): kept, as the conservative side
    # for a real camera; samples with the measured noise changed little (docs/experiments.md,
    # "Risky strikes and the uncertainty samples, measured").
    pose_sigma_m: float = 0.0005      # perceived-position noise of the samples (per axis)
    yaw_sigma_rad: float = 0.004      # perceived-yaw noise of the samples
    cube_joint_m: float = 0.0005      # modelled joint between a piece's cubes: pitch =
                                      # edge + joint (vision reports solid edge-size cubes)
    pitch_spread_m: float = 0.001     # the samples' pitch spread around that (full width)
    border_m: float = 0.03            # a predicted rest this close to the workspace border
                                      # counts as half lost
    tip_height_m: float = 0.004       # fingertips above the table while striking
    min_speed_mps: float = 0.15
    spread_per_piece: float = 2.0     # seed: the struck piece slides this many desired gaps
                                      # per piece of the formation
    mode: str = "line"                # rollout mode (see virtual_world)
    step_range: tuple[float, float] = (1.15, 1.8)  # feedback speed step limits (x v)
    lattice: LatticeOptions | None = field(default_factory=LatticeOptions)
                                      # snap packed groups onto their cube lattice before
                                      # planning (see planning.lattice; None: off)
    verify: int = 0                   # up to this many singulating strikes re-checked with
                                      # the cell's full primitive (`effective_options`)
    singulate_first: bool = False     # rank singulating above safe (`_Arm.rank`): for a
                                      # tree that fails on a cluster as on a lost piece
    seed: int = 0


@dataclass(eq=False)
class StrikeCandidate:
    """A geometrically possible central strike and its ranking features."""

    piece: str
    direction: np.ndarray
    contact_point_m: np.ndarray
    effective_mass_kg: float
    open_space_m: float
    squareness: float                 # cos from u to the struck piece's line to the formation
                                      # centre, 0 when u points away from it
    prior: float = 0.0
    baseline: bool = False            # the paper's choice (max effective mass)
    offset_m: float = 0.0             # line's sideways offset from the struck piece's COM

    def strike(self, speed_mps: float) -> Strike:
        """This candidate at a speed."""
        return Strike(self.piece, self.contact_point_m, self.direction, float(speed_mps))

    def describe(self) -> dict:
        """A plain dict for logs and the plan's `candidates`."""
        return {"piece": self.piece,
                "direction": np.round(self.direction, 4).tolist(),
                "contact_point_m": np.round(self.contact_point_m, 4).tolist(),
                "effective_mass_kg": round(self.effective_mass_kg, 3),
                "open_space_m": round(self.open_space_m, 4), "offset_m": round(self.offset_m, 4),
                "baseline": self.baseline}


# ----------------------------------------------------------------------------------------
# Candidates


def _first_face(piece: PerceivedPiece, u: np.ndarray, n: np.ndarray, w_lo: float,
                w_hi: float, min_top_m: float = -math.inf) -> float:
    """Smallest coordinate along u of the piece's footprint inside the strip
    w_lo <= x . n <= w_hi (only cubes whose top is above `min_top_m`); inf if none."""
    best = math.inf
    half = piece.cube_size_m / 2.0
    for centre, poly in zip(piece.cubes_m, piece.cube_polygons_xy(), strict=True):
        if centre[2] + half <= min_top_m:
            continue
        part = clip_to_strip(poly, n, w_lo, w_hi)
        if len(part):
            best = min(best, float((part @ u).min()))
    return best


def _open_space(pieces: list[PerceivedPiece], u: np.ndarray, cfg: CellConfig) -> float:
    """Free workspace ahead of the formation along u: from its farthest point along u to the
    workspace border (measured on the ray through the formation centre)."""
    pts = np.vstack([np.vstack(pc.cube_polygons_xy()) for pc in pieces])
    centre = pts.mean(axis=0)
    lo, hi = np.asarray(cfg.workspace.min_m), np.asarray(cfg.workspace.max_m)
    reach = math.inf
    for axis in range(2):
        if abs(u[axis]) > 1e-9:
            bound = hi[axis] if u[axis] > 0 else lo[axis]
            reach = min(reach, (bound - centre[axis]) / u[axis])
    return float(reach - ((pts - centre) @ u).max())


def _line_candidate(pieces: list[PerceivedPiece], u: np.ndarray, w: float, cfg: CellConfig,
                    tip_height_m: float) -> tuple[PerceivedPiece, np.ndarray] | None:
    """The piece the closed fingers moving along u on the line x . n = w touch first, and the
    TCP contact point (fingertip height raised so the gripper body passes over every piece
    it would meet first); None when the line misses or the fingers would have to be too high."""
    g = cfg.gripper_geometry()
    pad_t, pad_w, pad_z = g.pad_size_m
    body_x, body_y, _ = g.body_size_m
    n = np.array([-u[1], u[0]])
    faces = [(_first_face(pc, u, n, w - pad_w / 2, w + pad_w / 2), pc) for pc in pieces]
    face, hit = min(faces, key=lambda f: f[0])
    if not math.isfinite(face):
        return None
    touch = face - pad_t               # TCP coordinate along u at the first touch
    tip = tip_height_m
    for o in pieces:                   # the gripper body must pass over what it meets first
        for _ in range(3):
            body_face = _first_face(o, u, n, w - body_y / 2 - 1e-3, w + body_y / 2 + 1e-3,
                                    tip + pad_z - 1e-3)
            if o is hit and body_face >= face - 5e-4:
                body_face = math.inf   # its own top is met together with the pads
            if body_face >= touch + body_x / 2 + 1e-3:
                break
            tip = o.top_m() + 0.003 - pad_z
    if tip > 0.4 * hit.cube_size_m:
        return None
    contact_xy = w * n + touch * u
    return hit, np.array([*contact_xy, tip + g.tcp_above_tip_m])


def strike_candidates(pieces: list[PerceivedPiece], cfg: CellConfig, vw: VirtualWorld,
                      n_directions: int = 16, tip_height_m: float = 0.004,
                      offsets: tuple[float, ...] = (0.0,),
                      direction_offset_deg: float = 7.5) -> list[StrikeCandidate]:
    """Strikes the fingers can deliver (see module doc) along `n_directions` directions
    (a grid turned `direction_offset_deg` from the formation's face normals), on lines
    through each piece's centre of mass shifted sideways by `offsets` (fractions of a cube;
    0 = the paper's central impact), with the effective arm mass and the open space; sorted
    by the ranking prior (best first)."""
    centre = np.vstack([pc.cubes_m for pc in pieces])[:, :2].mean(axis=0)
    base = formation_yaw(pieces) + math.radians(direction_offset_deg)
    out: list[StrikeCandidate] = []
    for k in range(n_directions):
        ang = base + 2.0 * math.pi * k / n_directions
        u = np.array([math.cos(ang), math.sin(ang)])
        n = np.array([-u[1], u[0]])
        open_space = _open_space(pieces, u, cfg)
        seen: list[float] = []
        for pc in pieces:
            for off in offsets:
                w = float(pc.centroid_m[:2] @ n) + off * pc.cube_size_m
                if any(abs(w - s) < 2e-3 for s in seen):
                    continue
                line = _line_candidate(pieces, u, w, cfg, tip_height_m)
                if line is None:
                    seen.append(w)
                    continue
                hit, contact = line
                if off == 0.0 and hit is not pc:
                    # another piece is in the fingers' way; the line is not marked seen, so
                    # that piece's own central strike on it is still made (pieces in line)
                    continue
                seen.append(w)
                u3 = np.array([*u, 0.0])
                q = vw.robot.ik_tcp(contact, motion.down_quat(ang), vw.home_q)
                if q is None:
                    continue
                com = hit.centroid_m[:2]
                to_centre = centre - com
                dist = float(np.linalg.norm(to_centre))
                square = 1.0 if dist < 1e-6 else max(0.0, float(to_centre @ u) / dist)
                cand = StrikeCandidate(hit.letter, u3, contact, vw.effective_mass(u3, q),
                                       open_space, square)
                cand.offset_m = float(w - com @ n)
                out.append(cand)
    if not out:
        return out
    m_max = max(c.effective_mass_kg for c in out)
    s_max = max(max(c.open_space_m for c in out), 1e-6)
    for c in out:
        c.prior = (0.2 * c.effective_mass_kg / m_max + 0.6 * max(c.open_space_m, 0.0) / s_max
                   + 0.2 * c.squareness)
    central = [c for c in out if abs(c.offset_m) < 1e-3] or out
    max(central, key=lambda c: c.effective_mass_kg).baseline = True
    return sorted(out, key=lambda c: -c.prior)


def _select(cands: list[StrikeCandidate], k: int) -> list[StrikeCandidate]:
    """The baseline and the best-ranked others, no two with the same piece and a direction
    within 30 degrees."""
    chosen = [c for c in cands if c.baseline][:1]
    for c in cands:
        if len(chosen) >= k:
            break
        if any(c.piece == o.piece and float(c.direction @ o.direction) > math.cos(math.pi / 6)
               for o in chosen):
            continue
        chosen.append(c)
    return chosen


# ----------------------------------------------------------------------------------------
# Speed search and scoring


def border_risk(r: RolloutResult, cfg: CellConfig, border_m: float) -> int:
    """Pieces (not lost) whose predicted centre of mass rests within `border_m` of the
    workspace border: the next to be lost under a small error."""
    lo = np.asarray(cfg.workspace.min_m) + border_m
    hi = np.asarray(cfg.workspace.max_m) - border_m
    risky = 0
    for b in r.blocks:
        if b["piece"] in r.lost:
            continue
        com = np.asarray(b["cubes"], float).mean(axis=0)[:2]
        risky += int(np.any(com < lo) or np.any(com > hi))
    return risky


def outcome_value(r: RolloutResult, n_pieces: int, desired_gap_m: float,
                  cfg: CellConfig | None = None, border_m: float = 0.0) -> float:
    """How good a predicted outcome is (-inf when the strike was refused): a heavy penalty per
    lost piece and half of it per piece at rest near the workspace border, plus

    - up to SMALL_FORMATION pieces, where one strike can singulate them: the isolated
      pieces, a bonus for all of them and the minimum gap up to the desired one;
    - on more, where it cannot (of ~10,000 strikes on three 7-piece formations one
      singulates in the virtual world, and not in the cell) and pushes part what it
      leaves, one push per piece beyond one in each group: the groups it leaves (isolated
      pieces count as groups of one), so the fewest pushes, with a tenth per isolated
      piece to break ties. This is the paper's "scatter the initial cluster of seven
      blocks into several small groups"."""
    if not r.ok:
        return -math.inf
    done = not r.lost and len(r.isolated) == n_pieces
    risk = border_risk(r, cfg, border_m) if cfg is not None and border_m > 0 else 0
    penalty = LOST_PENALTY * len(r.lost) + 0.5 * LOST_PENALTY * risk
    if n_pieces > SMALL_FORMATION:
        return len(r.groups) + 0.1 * len(r.isolated) + (1.0 if done else 0.0) - penalty
    gap = min(max(r.min_gap_m, 0.0), desired_gap_m) / desired_gap_m
    return len(r.isolated) + (1.0 if done else 0.0) + 0.5 * gap - penalty


@dataclass(eq=False)
class _Search:
    """The feedback speed search of one candidate."""

    cand: StrikeCandidate
    speed: float
    cap: float
    desired: float
    n_pieces: int
    cfg: CellConfig
    border_m: float
    v_ok: float = 0.0
    v_bad: float = math.inf
    v_lost_seen: float = math.inf     # lowest speed at which a rollout lost a piece
    done: bool = False
    history: list[tuple[float, float, int, int]] = field(default_factory=list)

    def update(self, r: RolloutResult, v_min: float,
               step_range: tuple[float, float] = (1.15, 1.8)) -> None:
        """The paper's feedback step: the next speed from this rollout's outcome (raise from
        the gap error, bisect back after a loss or a refusal); sets `done` when the desired
        gap is reached or the speed stops changing."""
        v = self.speed
        self.history.append((round(v, 3), round(r.min_gap_m, 4), len(r.isolated), len(r.lost)))
        if r.lost:
            self.v_lost_seen = min(self.v_lost_seen, v)
        if not r.ok or r.lost or border_risk(r, self.cfg, self.border_m):
            self.v_bad = min(self.v_bad, v)
            nxt = 0.5 * (self.v_ok + v) if self.v_ok > 0 else 0.7 * v
        else:
            self.v_ok = max(self.v_ok, v)
            if r.min_gap_m >= self.desired:
                self.done = True
                return
            ratio = math.sqrt(self.desired / max(r.min_gap_m, 0.002))
            nxt = v * min(max(ratio, step_range[0]), step_range[1])
            if math.isfinite(self.v_bad):
                nxt = min(nxt, 0.5 * (v + self.v_bad))
        nxt = min(max(nxt, v_min), self.cap)
        if abs(nxt - v) < 0.02 or (v >= self.cap - 1e-9 and nxt >= self.cap - 1e-9) or (
                nxt <= v_min + 1e-9 and v <= v_min + 1e-9):
            self.done = True
        self.speed = nxt


def seed_speed(cand: StrikeCandidate, pieces: list[PerceivedPiece], params: PhysicalParams,
               desired_gap_m: float, spread_per_piece: float = 2.0) -> tuple[float, float]:
    """Analytic speeds (eqs (20)-(21), finite arm mass): the first guess, at which the struck
    piece alone would slide the spread the formation needs (`spread_per_piece` desired gaps
    per piece: the impulse is shared along the formation), and the bound at which it would
    slide the whole open space ahead (a piece would be lost)."""
    mu = float(params.friction_piece_table[cand.piece])     # the struck piece's own

    def speed(distance_m: float) -> float:
        return strike_speed_for_distance(max(distance_m, 0.0), mu,
                                         params.restitution_piece_gripper,
                                         m_arm_eff=cand.effective_mass_kg,
                                         m_piece=params.mass_kg[cand.piece])

    return (speed(spread_per_piece * desired_gap_m * len(pieces)),
            speed(cand.open_space_m + 0.05))


def perturbed_params(params: PhysicalParams, spread: float,
                     rng: np.random.Generator) -> PhysicalParams:
    """Parameters drawn uniformly in estimate x [1 - spread, 1 + spread] (per piece for mass
    and table friction; restitutions capped below 1)."""
    def jitter(v: float, hi: float = math.inf) -> float:
        return float(min(v * (1.0 + rng.uniform(-spread, spread)), hi))

    return PhysicalParams(
        {k: jitter(v) for k, v in params.mass_kg.items()},
        {k: jitter(v) for k, v in params.friction_piece_table.items()},
        jitter(params.friction_piece_piece), jitter(params.restitution_piece_piece, 0.98),
        jitter(params.restitution_piece_gripper, 0.98), source=f"{params.source} (sample)")


def perturbed_spec(spec: WorldSpec, opts: ScatterOptions, rng: np.random.Generator) -> WorldSpec:
    """A sample of what the scene may really be: parameters drawn around the estimate, every
    piece moved and turned by the perception noise and its cube spacing drawn in
    modelled pitch +- pitch_spread / 2; the pieces settle when it is built."""
    delta = float(rng.uniform(-0.5, 0.5)) * opts.pitch_spread_m
    pieces = tuple(pc.with_pitch(pc.cube_pitch_m + delta)
                   .translated(rng.normal(0.0, opts.pose_sigma_m, 2))
                   .turned(float(rng.normal(0.0, opts.yaw_sigma_rad))) for pc in spec.pieces)
    params = perturbed_params(spec.params, opts.param_spread, rng)
    return WorldSpec(spec.cfg, params, pieces, spec.home_q, settle_s=0.5).keyed()


def max_safe_speed(cand: StrikeCandidate, cfg: CellConfig, vw: VirtualWorld) -> float:
    """Highest speed (<= the strike cap) the envelope and the arm accept for a candidate."""
    cap = cfg.safety.max_strike_speed_mps
    for _ in range(8):
        s = cand.strike(cap)
        if check_strike_envelope(s, cfg) is None and not isinstance(vw.plan(s), str):
            return cap
        cap *= 0.85
    return 0.0


# ----------------------------------------------------------------------------------------
# The planner


def planning_pieces(scene: Scene, opts: ScatterOptions) -> list[PerceivedPiece]:
    """The pieces the scatter planner's virtual world is built from: the scene's, with the
    modelled cube joint (`cube_joint_m`) where vision gave no pitch, a packed group snapped
    onto its cube lattice (`opts.lattice`; see planning.lattice)."""
    pieces = [pc if pc.pitch_m is not None else pc.with_pitch(pc.cube_size_m + opts.cube_joint_m)
              for pc in perceived_pieces(scene)]
    if opts.lattice is not None and pieces:
        pieces, _ = snap_to_lattice(pieces, pieces[0].cube_pitch_m, opts.lattice)
    return pieces


MAX_HYPOTHESES = 3
"""At most this many worlds (the scene's and its hidden-part alternatives) per decision."""


def hypothesis_scenes(scene: Scene) -> list[Scene]:
    """The scene, then the scene with one piece in one of its alternative poses (vision could
    not tell them apart), up to MAX_HYPOTHESES scenes in all. A piece fitted on its edges
    has none (its alternatives are of the face-lying pose its fit replaces)."""
    out = [scene]
    for i, sp in enumerate(scene.pieces):
        if sp.tilted_pose is not None:
            continue
        for (origin, rotation), cubes in zip(sp.pose.alternative_poses,
                                             sp.pose.alternative_cubes_m, strict=True):
            if len(out) >= MAX_HYPOTHESES:
                return out
            pose = replace(sp.pose, origin_m=origin, rotation=rotation, cube_centres_m=cubes,
                           position_m=cubes.mean(axis=0), alternative_poses=())
            pieces = list(scene.pieces)
            pieces[i] = replace(sp, pose=pose)
            out.append(replace(scene, pieces=pieces))
    return out


def plan_scatter(scene: Scene, cfg: CellConfig, params: PhysicalParams,
                 tcp_position_m: np.ndarray, *, options: ScatterOptions | None = None,
                 workers: RolloutWorkers | None = None) -> ScatterPlan | None:
    """Plan one scatter strike for a perceived scene with estimated parameters (never the
    truth); returns the plan with its predicted outcome, or None when no piece is clustered,
    when pieces rest on something the camera does not see (`Scene.resting_on_unseen`: the
    virtual world, built from what it saw, would drop them and predict nothing of the cell;
    measured on seven-e, the assembled cube, whose top view shows 4 of its 7 pieces: the
    strike planned for those 4 threw T and Z off the table), or when no strike is possible.
    Hidden parts vision could not decide are planned for as hypotheses (module doc, 7.).
    `workers`: a pool to reuse (default: one for this call)."""
    opts = options or ScatterOptions()
    start = time.perf_counter()
    if scene.resting_on_unseen():
        return None
    pieces = planning_pieces(scene, opts)
    if len(pieces) < 2 or all(len(c) == 1 for c in clusters(
            [pc.geometry() for pc in pieces], cfg.task.clearance_m)):
        return None
    scenes = hypothesis_scenes(scene) if len(pieces) <= SMALL_FORMATION else [scene]
    own_pool = workers is None
    pool = RolloutWorkers() if own_pool else workers
    since = pool.mark()
    worlds: list[VirtualWorld] = []
    try:
        found = []
        for i, hyp in enumerate(scenes):
            worlds.append(VirtualWorld.from_pieces(pieces if i == 0 else
                                                   planning_pieces(hyp, opts),
                                                   cfg, params, tcp_position_m))
            found.append(_decide(worlds[-1], cfg, params, opts, len(pieces), pool, start))
        if all(f is None for f in found):
            pool.raise_if_all_crashed(since)
            return None
        if len(worlds) == 1:
            return found[0][0]
        return _across_hypotheses(found, worlds, pool, start)
    finally:
        for vw in worlds:
            vw.close()
        if own_pool:
            pool.close()


def _decide(vw: VirtualWorld, cfg: CellConfig, params: PhysicalParams, opts: ScatterOptions,
            n_pieces: int, pool: RolloutWorkers, start: float
            ) -> tuple[ScatterPlan, tuple, list[RolloutResult]] | None:
    """The search of one world (widened up to SMALL_FORMATION pieces when the first finds no
    safe singulating strike): as `_plan`."""
    found = _plan(vw, cfg, params, effective_options(opts, n_pieces), pool, start)
    safe_and_singulating = found is not None and found[1][0] and found[1][1]
    if n_pieces <= SMALL_FORMATION and not opts.rollouts and not safe_and_singulating:
        # No safe singulating strike on the central lines: widen the search.
        wide = _plan(vw, cfg, params, widened_options(opts), pool, start)
        first = opts.singulate_first
        if wide is not None and (found is None
                                 or rank_order(wide[1], first) > rank_order(found[1], first)):
            used = found[0].rollouts if found is not None else 0
            found = (replace(wide[0], rollouts=wide[0].rollouts + used), wide[1],
                     wide[2] + (found[2] if found is not None else []))
    return found


def _across_hypotheses(found: list[tuple[ScatterPlan, tuple, list[RolloutResult]] | None],
                       worlds: list[VirtualWorld], pool: RolloutWorkers,
                       start: float) -> ScatterPlan:
    """Roll each hypothesis' plan, and the other strikes that singulated in its world, out in
    the other hypotheses' worlds; the strike that singulates, losing nothing, in the most
    worlds wins (then: safe in the most, then a hypothesis' own choice, then the scene's)."""
    n_pieces = len(worlds[0].spec.pieces)
    entries = []                           # (hypothesis, own result or None for the plan)
    for i, f in enumerate(found):
        if f is not None:
            entries.append((i, None))
            entries.extend((i, r) for r in f[2])
    jobs, owners = [], []
    score = []
    for k, (i, r) in enumerate(entries):
        plan, key = found[i][0], found[i][1]
        if r is None:                      # its own world, as its search ranked it
            own_safe, own_done = bool(key[0]), bool(key[0] and key[1])
            strike = Strike(plan.piece, np.asarray(plan.contact_point_m),
                            np.asarray(plan.direction), plan.speed_mps)
        else:                              # it singulated there, losing nothing
            own_safe, own_done, strike = True, True, r.strike
        score.append([int(own_done), int(own_safe)])
        for j, vw in enumerate(worlds):
            if j != i:
                jobs.append(RolloutJob(vw.spec, strike))
                owners.append(k)
    for k, r in zip(owners, pool.run(jobs), strict=True):
        safe = r.ok and not r.lost
        score[k][0] += int(safe and len(r.isolated) == n_pieces)
        score[k][1] += int(safe)
    best = max(range(len(entries)),
               key=lambda k: (*score[k], entries[k][1] is None, -entries[k][0], -k))
    i, r = entries[best]
    plan = found[i][0]
    if r is not None:                      # the prediction of its own world
        plan = replace(plan, piece=r.strike.piece,
                       contact_point_m=np.asarray(r.strike.contact_point_m, float),
                       direction=np.asarray(r.strike.direction, float),
                       speed_mps=float(r.strike.speed_mps), predicted_min_gap_m=r.min_gap_m,
                       predicted_lost=list(r.lost),
                       predicted_blocks=r.blocks, predicted_groups=list(r.groups))
    rollouts = sum(f[0].rollouts for f in found if f is not None) + len(jobs)
    return replace(plan, rollouts=rollouts, planning_time_s=time.perf_counter() - start)


SINGULATING_KEPT = 6
"""Strikes besides the chosen one that a search keeps for the check across hypotheses."""


SMALL_FORMATION = 4
"""Formations of up to this many pieces get the long search of `effective_options`."""

VERIFIED = 4
"""Singulating strikes of a small formation's search re-checked with the cell's full
primitive (`_verified`); one batch of rollouts on 2 cores is 2 rounds."""


def effective_options(opts: ScatterOptions, n_pieces: int) -> ScatterOptions:
    """The options a decision on `n_pieces` runs with, unless the caller set `rollouts`.

    - Up to SMALL_FORMATION pieces: one strike can singulate them, but the speeds that do lie
      in narrow bands (measured on four-c: 7 of 237 candidate x speed rollouts on a 0.1 m/s
      grid), so the feedback search takes finer steps (x1.06..x1.35) over 6 rounds with 70 %
      of a 100-rollout budget (their rollouts are cheap: ~4 s per decision).
    - 6-7 pieces: 36 rollouts, all for the feedback search in the scene's world (12
      candidate strikes of 3 rounds each; no uncertainty samples), the strikes valued by the
      groups they leave (`outcome_value`). Against 18 rollouts split in halves (3
      candidates) valued by the isolated pieces, on 35 seven-piece formations at reality gap
      0 on the AMD EPYC: the strikes left 3.00 groups instead of 2.21, hybrid pushed 4.66
      times instead of 5.29, and singulation_s fell 42.6 -> 40.3 s although planning took
      1.3 s more per run. The samples had the last quarter before `a1a5451` (9 candidates),
      halving the best two arms on four samples each: they rarely changed the strike, and
      ranking without their safety gate changed 4 of 45 runs; spent on 3 more candidates,
      the 45 formations of `--random 40` at gap 0 pushed 3.16 instead of 3.40 times (paired
      -0.24 +- 0.15; docs/experiments.md, "Risky strikes and the uncertainty samples").
    - Five pieces: 160 / n rollouts."""
    if opts.rollouts:
        return opts
    if n_pieces <= SMALL_FORMATION:
        return replace(opts, rollouts=100, iterations=6, search_share=0.7,
                       step_range=(1.06, 1.35), verify=VERIFIED)
    if n_pieces >= 6:
        return replace(opts, rollouts=36, search_share=1.0)
    return replace(opts, rollouts=int(160 / max(n_pieces, 1)))


def widened_options(opts: ScatterOptions) -> ScatterOptions:
    """The second search of a small formation, run only when the first found no strike that
    singulates without risking a piece: 24 directions and strike lines also half a cube to
    either side of each centre of mass, the same fine feedback steps, 200 more rollouts.
    Measured on 26 shipped and seeded random 3-4-piece formations (one scatter_once run
    each at reality gaps 0 and 0.2, planning on nominal parameters): 30 of 52 singulated
    with the first search alone, 40 with this second stage (22 / 26 at gap 0). Replacing
    the first search by the wider one gave 37 but lost two shipped formations at gap 0 (the
    outcome is chaotic; more candidates is more chances of a strike that singulates only
    in the virtual world), hence a second stage that leaves a found strike alone."""
    return replace(effective_options(opts, SMALL_FORMATION), rollouts=200,
                   directions=max(opts.directions, 24),
                   offsets=tuple(dict.fromkeys((*opts.offsets, 0.0, -0.5, 0.5))))


@dataclass(eq=False)
class _Arm:
    """One strike (candidate at a speed) and its values on the uncertainty samples."""

    search: _Search
    result: RolloutResult
    values: dict[int, float] = field(default_factory=dict)   # sample index -> value
    losses: int = 0                                           # samples that lost a piece
    nominal_done: bool = False        # singulates every piece in the scene's virtual world

    @property
    def mean(self) -> float:
        return float(np.mean(list(self.values.values()))) if self.values else -math.inf

    def record(self, sample: int, r: RolloutResult, value: float) -> None:
        """Add one sample's outcome."""
        self.values[sample] = value
        self.losses += int(bool(r.lost) or not r.ok)

    def key(self) -> tuple[bool, bool, float, int]:
        """Ranking: no piece lost in any sample (and not within 10 % of a speed that lost
        one) first, then singulating in the scene's own virtual world, then the mean value."""
        safe = (self.losses == 0 and self.result.strike.speed_mps
                <= LOSS_SPEED_MARGIN * self.search.v_lost_seen)
        return (safe, self.nominal_done, self.mean, len(self.values))

    def rank(self, singulate_first: bool) -> tuple[bool, bool, float, int]:
        """The order the search picks by: `key`, or with `singulate_first` singulating in the
        scene's world before safe (see `rank_order`)."""
        return rank_order(self.key(), singulate_first)


def rank_order(key: tuple, singulate_first: bool) -> tuple:
    """A ranking key (`_Arm.key`) in the order a search compares them: as it is (safe, then
    singulating), or with `singulate_first` singulating, then safe.

    Why a tree may want the swap: the hybrid tree pushes what a strike leaves clustered, but
    fails on a lost piece, so it strikes safe. `scatter_once` fails on either, and a safe strike
    predicted to leave a cluster leaves one. Measured on its 196 runs of the campaign on 3-4
    pieces (reality gaps 0 and 0.2): 11 more singulated with the swap and 2 fewer
    (docs/experiments.md, "scatter_once plans singulating first")."""
    return (key[1], key[0], *key[2:]) if singulate_first else key


def _verified(order: list[_Arm], spec: WorldSpec, opts: ScatterOptions,
              pool: RolloutWorkers, n_pieces: int, cfg: CellConfig
              ) -> tuple[tuple[_Arm, RolloutResult] | None, int, str]:
    """The best-ranked of the first `opts.verify` safe strikes (any, with
    `opts.singulate_first`) that singulate in the scene's world which also singulates, losing
    nothing and resting nothing within `opts.border_m` of the workspace border (as the speed
    search holds its rollouts to), when the scene's world runs the cell's full primitive
    (transit from where the arm is, settle, line, retract) instead of the planning line: that
    arm and its full rollout, or None; the rollouts run; and what the check found, for the
    plan's `checked`.

    Why: the planning line starts the arm at rest on the strike line, the cell's primitive
    after its transit and a 0.3 s settle, and on a packed formation that residue moves the
    outcome. Measured with `benchmarks/strike_truth.py` on the 66 shipped and random-3/4-s0
    to s29 formations at reality gap 0: of the 12 planned strikes that singulated on the line
    and not in the cell, the full primitive in the same perceived world predicted the cell's
    clusters for 6; of the 53 that singulated on the line and in the cell, it predicted a
    cluster for 1."""
    todo = [a for a in order if a.nominal_done and (opts.singulate_first or a.key()[0])
            ][:opts.verify]
    if not todo:
        return None, 0, ""
    results = pool.run([RolloutJob(spec, a.result.strike, "full", tag="verify")
                        for a in todo])
    for k, (a, r) in enumerate(zip(todo, results, strict=True)):
        if (r.ok and not r.lost and len(r.isolated) == n_pieces
                and not border_risk(r, cfg, opts.border_m)):
            return (a, r), len(results), (f"checked with the full strike: number {k + 1} of "
                                          f"{len(todo)} singulates")
    return None, len(results), f"checked with the full strike: none of {len(todo)} singulates"


def _plan(vw: VirtualWorld, cfg: CellConfig, params: PhysicalParams, opts: ScatterOptions,
          pool: RolloutWorkers, start: float
          ) -> tuple[ScatterPlan, tuple, list[RolloutResult]] | None:
    """One search with `opts` as given: the plan, its strike's ranking key (`_Arm.key`:
    safe, singulates in the scene's world, ...) and the other strikes that singulated in the
    scene's world, best first (at most SINGULATING_KEPT); None when no strike is
    possible."""
    spec: WorldSpec = vw.spec
    pieces = list(spec.pieces)
    n = len(pieces)
    desired = cfg.task.clearance_m + opts.margin_m
    budget = int(opts.rollouts)          # effective_options always sets it
    cands = strike_candidates(pieces, cfg, vw, opts.directions, opts.tip_height_m, opts.offsets,
                              opts.direction_offset_deg)
    queue = _select(cands, len(cands))
    rng = np.random.default_rng(opts.seed)
    # Sample 0 is the scene's own virtual world (the paper's single prediction); the others
    # are uncertainty samples around it.
    samples = [spec] + [perturbed_spec(spec, opts, rng) for _ in range(opts.samples)]

    def value(r: RolloutResult) -> float:
        return outcome_value(r, n, desired, cfg, opts.border_m)

    # Phase 1: the paper's feedback routine, candidates side by side, in the scene's virtual
    # world (sample 0): on a packed formation the outcome is chaotic, so only the exact
    # scene predicts which speed separates which pieces (tested: with lattice-refined poses
    # this prediction matches the cell's outcome at reality gap 0).
    searches: list[_Search] = []
    arms: list[_Arm] = []
    used = 0
    phase1 = max(1, int(budget * opts.search_share))
    n_cands = max(1, phase1 // opts.iterations)
    while len(searches) < n_cands and queue:
        c = queue.pop(0)
        cap = max_safe_speed(c, cfg, vw)
        if cap < opts.min_speed_mps:
            continue
        v_seed, v_open = seed_speed(c, pieces, params, desired, opts.spread_per_piece)
        v0 = min(max(min(v_seed, 0.8 * v_open), opts.min_speed_mps), cap)
        search = _Search(c, v0, cap, desired, n, cfg, opts.border_m)
        search.v_bad = max(1.2 * v_open, 1.15 * v0)
        searches.append(search)
    for _ in range(opts.iterations):
        active = [s for s in searches if not s.done][:max(0, phase1 - used)]
        if not active:
            break
        results = pool.run([RolloutJob(samples[0], s.cand.strike(s.speed), opts.mode,
                                       tag="sample0") for s in active])
        used += len(results)
        for s, r in zip(active, results, strict=True):
            if r.ok:
                arm = _Arm(s, r, nominal_done=not r.lost and len(r.isolated) == n)
                arm.record(0, r, value(r))
                arms.append(arm)
            s.update(r, opts.min_speed_mps, opts.step_range)
    arms = [a for a in arms if math.isfinite(a.mean)]
    if not arms:
        return None
    # Phase 2: successive halving of the best strikes on further samples.
    first = opts.singulate_first
    arms.sort(key=lambda a: a.rank(first), reverse=True)
    pool_arms: list[_Arm] = []
    for a in arms:
        if not any(a.search is b.search and abs(a.result.strike.speed_mps
                                                - b.result.strike.speed_mps) < 0.03
                   for b in pool_arms):
            pool_arms.append(a)
    eliminated: list[_Arm] = []           # arms the halving dropped, the last dropped first
    left = budget - used
    width = max(1, min(len(pool_arms), left // max(1, (len(samples) + 1) // 2)))
    pool_arms = pool_arms[:width]
    while len(samples) > 1 and left > 0 and pool_arms:
        jobs, owners = [], []
        per_arm = max(1, min(left // len(pool_arms), (len(samples) + 1) // 2))
        for i, sample in enumerate(samples):
            for a in pool_arms:
                if i not in a.values and sum(1 for o in owners if o[0] is a) < per_arm:
                    jobs.append(RolloutJob(sample, a.result.strike, opts.mode,
                                           tag=f"sample{i}"))
                    owners.append((a, i))
        jobs, owners = jobs[:left], owners[:left]
        if not jobs:
            break
        for (a, i), r in zip(owners, pool.run(jobs), strict=True):
            a.record(i, r, value(r))
            if r.lost:
                a.search.v_lost_seen = min(a.search.v_lost_seen, r.strike.speed_mps)
        used += len(jobs)
        left = budget - used
        if len(pool_arms) == 1:
            break
        pool_arms.sort(key=lambda a: a.rank(first), reverse=True)
        keep = max(1, len(pool_arms) // 2)
        eliminated = pool_arms[keep:] + eliminated
        pool_arms = pool_arms[:keep]
    chosen = max(pool_arms or arms, key=lambda a: a.rank(first))
    # The prediction reported with the plan: the strike in the virtual world of the scene
    # (every arm's first rollout ran there), with the full primitive when it was verified.
    best = chosen.result
    key = chosen.key()
    by_rank = sorted(arms, key=lambda a: a.rank(first), reverse=True)
    checked = ""
    if opts.verify > 0 and chosen.nominal_done:
        # Ranked as the halving left them: the winner, the last dropped, ..., then the rest.
        order = list(dict.fromkeys([chosen, *eliminated, *by_rank]))
        verified, ran, checked = _verified(order, samples[0], opts, pool, n, cfg)
        used += ran
        if verified is not None:
            chosen, best = verified
            key = chosen.key()
        else:                  # singulates on the planning line only: not a found strike
            key = (key[0], False, *key[2:])
    if not key[0]:         # struck although risky (no safe strike, or `singulate_first`): say why
        why = (f"lost a piece in {chosen.losses} of {len(chosen.values)} samples"
               if chosen.losses else "within 10 % of a speed that lost a piece")
        checked = "; ".join(t for t in (checked, f"risky: {why}") if t)
    described = []
    for s in searches:
        d = s.cand.describe()
        mine = [a for a in arms if a.search is s]
        d.update(history=s.history,
                 arms=[{"speed_mps": round(a.result.strike.speed_mps, 3),
                        "mean_value": round(a.mean, 3), "samples": len(a.values)}
                       for a in mine],
                 chosen=s is chosen.search)
        described.append(d)
    plan = ScatterPlan(best.strike.piece, np.asarray(best.strike.contact_point_m, float),
                       np.asarray(best.strike.direction, float), float(best.strike.speed_mps),
                       float(best.min_gap_m), list(best.lost), used,
                       time.perf_counter() - start, best.blocks, described,
                       list(best.groups), checked)
    others = [a.result for a in by_rank if a.nominal_done and a is not chosen][:SINGULATING_KEPT]
    return plan, key, others
