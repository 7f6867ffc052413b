"""The scatter planner (paper §4.3, §5.1): one dynamic strike chosen in the virtual world.

1. Candidates. For each of `directions` horizontal directions u and each perceived piece, a
   central strike: the TCP line runs through the piece's centre of mass along u, at a fingertip
   height that clears every piece the gripper body would pass over. A candidate is kept when
   the closed fingers reach that piece first (no other piece lies in the fingers' path before
   it), the contact pose is reachable, and the strike fits the safety envelope. The contact
   point is the TCP position at which the leading finger pad touches the piece.
2. Ranking. The paper's rule is the baseline: the direction of maximum impulse, i.e. the
   largest arm effective mass 1 / (n^T J M^-1 J^T n) at the contact pose. Beyond the paper,
   candidates are also ranked by the open workspace ahead of the formation along u and by how
   squarely the line crosses the formation; the baseline and the best others (different
   pieces or directions) are simulated.
3. Speed (the paper's feedback routine). Start from the analytic speed of eqs (20)-(21) that
   makes the struck piece slide the spread the formation needs; roll the strike out in the
   virtual world; raise the speed from the error between the desired and the predicted minimum
   gap (gap grows about as v^2, so v <- v sqrt(g* / g), limited to x1.15..x1.8), back off by
   bisection when a piece leaves the workspace or the arm refuses the speed, stop when the
   desired gap (clearance + margin) is reached. Otherwise the best speed that loses no piece.
4. Robustness. The best few candidates are re-run with parameters drawn around the estimate
   (the estimate's uncertainty); the strike with the best mean outcome wins — most isolated
   pieces, then the largest minimum gap, and no piece lost.

All rollouts of one step run in parallel in `RolloutWorkers` (one process per core).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from soma_bt.cell.config import CellConfig
from soma_bt.cell.sim import motion
from soma_bt.physics.impulse import strike_speed_for_distance
from soma_bt.physics.params import PhysicalParams
from soma_bt.planning.plans import ScatterPlan
from soma_bt.planning.virtual_world import (
    PerceivedPiece,
    RolloutResult,
    Strike,
    VirtualWorld,
    WorldSpec,
    check_strike_envelope,
    clip_to_strip,
    perceived_pieces,
)
from soma_bt.planning.workers import RolloutJob, RolloutWorkers
from soma_bt.soma.distance import clusters


@dataclass
class ScatterOptions:
    """Knobs of the scatter planner (defaults tuned for <= 2 s per decision on 2 cores)."""

    margin_m: float = 0.01            # desired gap = clearance + margin
    directions: int = 16              # strike directions tried around the formation
    candidates: int = 4               # candidates simulated
    iterations: int = 4               # feedback rounds per candidate
    finalists: int = 2                # candidates re-run under parameter uncertainty
    samples: int = 2                  # parameter samples per finalist
    param_spread: float = 0.1         # relative half-width of the parameter samples
    pose_sigma_m: float = 0.001       # perceived-position noise of the samples (per axis)
    yaw_sigma_rad: float = 0.01       # perceived-yaw noise of the samples
    border_m: float = 0.015           # a predicted rest this close to the workspace border
                                      # counts as half lost
    tip_height_m: float = 0.004       # fingertips above the table while striking
    min_speed_mps: float = 0.15
    mode: str = "line"                # rollout mode (see virtual_world)
    seed: int = 0


@dataclass
class StrikeCandidate:
    """A geometrically possible central strike and its ranking features."""

    piece: str
    direction: np.ndarray
    contact_point_m: np.ndarray
    effective_mass_kg: float
    open_space_m: float
    squareness: float                 # |cos| between u and the line to the formation centre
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
                      offsets: tuple[float, ...] = (0.0,)) -> list[StrikeCandidate]:
    """Strikes the fingers can deliver (see module doc) along `n_directions` directions, on
    lines through each piece's centre of mass shifted sideways by `offsets` (fractions of a
    cube; 0 = the paper's central impact), with the effective arm mass and the open space;
    sorted by the ranking prior (best first)."""
    centre = np.vstack([pc.cubes_m for pc in pieces])[:, :2].mean(axis=0)
    out: list[StrikeCandidate] = []
    for k in range(n_directions):
        ang = 2.0 * math.pi * k / n_directions
        u = np.array([math.cos(ang), math.sin(ang)])
        n = np.array([-u[1], u[0]])
        open_space = _open_space(pieces, u, cfg)
        seen: list[float] = []
        for pc in pieces:
            for off in offsets:
                w = float(pc.centroid_m[:2] @ n) + off * pc.cube_size_m
                if any(abs(w - s) < 2e-3 for s in seen):
                    continue
                seen.append(w)
                line = _line_candidate(pieces, u, w, cfg, tip_height_m)
                if line is None:
                    continue
                hit, contact = line
                if off == 0.0 and hit is not pc:
                    continue                   # another piece is in the fingers' way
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
        c.prior = (0.4 * c.effective_mass_kg / m_max + 0.4 * max(c.open_space_m, 0.0) / s_max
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
    """How good a predicted outcome is: isolated pieces, a bonus for all of them, the minimum
    gap up to the desired one, a heavy penalty per lost piece and half of it per piece at
    rest near the workspace border (-inf when the strike was refused)."""
    if not r.ok:
        return -math.inf
    done = not r.lost and len(r.isolated) == n_pieces
    gap = min(max(r.min_gap_m, 0.0), desired_gap_m) / desired_gap_m
    risk = border_risk(r, cfg, border_m) if cfg is not None and border_m > 0 else 0
    return len(r.isolated) + (1.0 if done else 0.0) + 0.5 * gap - 3.0 * len(r.lost) - 1.5 * risk


@dataclass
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
    best: RolloutResult | None = None
    best_value: float = -math.inf
    done: bool = False
    history: list[tuple[float, float, int, int]] = field(default_factory=list)

    def update(self, r: RolloutResult, v_min: float) -> None:
        v = self.speed
        value = outcome_value(r, self.n_pieces, self.desired, self.cfg, self.border_m)
        self.history.append((round(v, 3), round(r.min_gap_m, 4), len(r.isolated), len(r.lost)))
        if value > self.best_value:
            self.best, self.best_value = r, value
        if not r.ok or r.lost or border_risk(r, self.cfg, self.border_m):
            self.v_bad = min(self.v_bad, v)
            nxt = 0.5 * (self.v_ok + v) if self.v_ok > 0 else 0.7 * v
        else:
            self.v_ok = max(self.v_ok, v)
            if r.min_gap_m >= self.desired:
                self.done = True
                return
            ratio = math.sqrt(self.desired / max(r.min_gap_m, 0.002))
            nxt = v * min(max(ratio, 1.15), 1.8)
            if math.isfinite(self.v_bad):
                nxt = min(nxt, 0.5 * (v + self.v_bad))
        nxt = min(max(nxt, v_min), self.cap)
        if abs(nxt - v) < 0.02 or (v >= self.cap - 1e-9 and nxt >= self.cap - 1e-9) or (
                nxt <= v_min + 1e-9 and v <= v_min + 1e-9):
            self.done = True
        self.speed = nxt


def seed_speed(cand: StrikeCandidate, pieces: list[PerceivedPiece], params: PhysicalParams,
               desired_gap_m: float) -> tuple[float, float]:
    """Analytic speeds (eqs (20)-(21), finite arm mass): the first guess, at which the struck
    piece alone would slide the spread the formation needs (about one desired gap per piece),
    and the bound at which it would slide the whole open space ahead (a piece would be lost)."""
    mu = float(np.mean(list(params.friction_piece_table.values())))

    def speed(distance_m: float) -> float:
        return strike_speed_for_distance(max(distance_m, 0.0), mu,
                                         params.restitution_piece_gripper,
                                         m_arm_eff=cand.effective_mass_kg,
                                         m_piece=params.mass_kg[cand.piece])

    return speed(desired_gap_m * len(pieces)), speed(cand.open_space_m + 0.05)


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
    piece moved and turned by the perception noise; the pieces settle when it is built."""
    pieces = tuple(pc.translated(rng.normal(0.0, opts.pose_sigma_m, 2))
                   .turned(float(rng.normal(0.0, opts.yaw_sigma_rad))) for pc in spec.pieces)
    params = perturbed_params(spec.params, opts.param_spread, rng)
    return WorldSpec(spec.cfg, params, pieces, spec.home_q, settle_s=0.5).keyed()


def _max_safe_speed(cand: StrikeCandidate, cfg: CellConfig, vw: VirtualWorld) -> float:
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


def plan_scatter(scene: object, cfg: CellConfig, params: PhysicalParams,
                 tcp_position_m: np.ndarray, *, options: ScatterOptions | None = None,
                 workers: RolloutWorkers | None = None) -> ScatterPlan | None:
    """Plan one scatter strike for a perceived scene with estimated parameters (never the
    truth); returns the plan with its predicted outcome, or None when no piece is clustered
    or no strike is possible. `workers`: a pool to reuse (default: one for this call)."""
    opts = options or ScatterOptions()
    start = time.perf_counter()
    pieces = perceived_pieces(scene)
    if len(pieces) < 2 or all(len(c) == 1 for c in clusters(
            [pc.geometry() for pc in pieces], cfg.task.clearance_m)):
        return None
    own_pool = workers is None
    pool = RolloutWorkers() if own_pool else workers
    vw = VirtualWorld.from_pieces(pieces, cfg, params, tcp_position_m)
    try:
        return _plan(vw, cfg, params, opts, pool, start)
    finally:
        vw.close()
        if own_pool:
            pool.close()


def _plan(vw: VirtualWorld, cfg: CellConfig, params: PhysicalParams, opts: ScatterOptions,
          pool: RolloutWorkers, start: float) -> ScatterPlan | None:
    spec: WorldSpec = vw.spec
    pieces = list(spec.pieces)
    n = len(pieces)
    desired = cfg.task.clearance_m + opts.margin_m
    cands = strike_candidates(pieces, cfg, vw, opts.directions, opts.tip_height_m)
    searches: list[_Search] = []
    for c in _select(cands, max(opts.candidates * 2, opts.candidates)):
        cap = _max_safe_speed(c, cfg, vw)
        if cap < opts.min_speed_mps:
            continue
        v_seed, v_open = seed_speed(c, pieces, params, desired)
        v0 = min(max(min(v_seed, 0.8 * v_open), opts.min_speed_mps), cap)
        search = _Search(c, v0, cap, desired, n, cfg, opts.border_m)
        search.v_bad = max(1.2 * v_open, 1.15 * v0)
        searches.append(search)
        if len(searches) >= opts.candidates:
            break
    if not searches:
        return None
    rollouts = 0
    for _ in range(opts.iterations):
        active = [s for s in searches if not s.done]
        if not active:
            break
        results = pool.run([RolloutJob(spec, s.cand.strike(s.speed), opts.mode)
                            for s in active])
        rollouts += len(results)
        for s, r in zip(active, results, strict=True):
            s.update(r, opts.min_speed_mps)
    ranked = sorted((s for s in searches if s.best is not None and s.best.ok),
                    key=lambda s: -s.best_value)
    if not ranked:
        return None
    finalists = ranked[:max(1, opts.finalists)]
    robust = {id(s): [s.best_value] for s in finalists}
    if opts.samples > 0:
        rng = np.random.default_rng(opts.seed)
        sample_specs = [perturbed_spec(spec, opts, rng) for _ in range(opts.samples)]
        jobs = [RolloutJob(sp, s.best.strike, opts.mode, tag=f"sample{i}")
                for s in finalists for i, sp in enumerate(sample_specs)]
        results = pool.run(jobs)
        rollouts += len(results)
        for k, s in enumerate(finalists):
            for r in results[k * opts.samples:(k + 1) * opts.samples]:
                robust[id(s)].append(outcome_value(r, n, desired, cfg, opts.border_m))
    chosen = max(finalists, key=lambda s: (float(np.mean(robust[id(s)])), s.best_value))
    best = chosen.best
    described = []
    for s in searches:
        d = s.cand.describe()
        d.update(history=s.history, value=round(s.best_value, 3),
                 robust_value=(round(float(np.mean(robust[id(s)])), 3)
                               if id(s) in robust else None),
                 speed_mps=round(s.best.strike.speed_mps, 4) if s.best else None,
                 chosen=s is chosen)
        described.append(d)
    return ScatterPlan(best.strike.piece, np.asarray(best.strike.contact_point_m, float),
                       np.asarray(best.strike.direction, float), float(best.strike.speed_mps),
                       float(best.min_gap_m), list(best.isolated), list(best.lost), rollouts,
                       time.perf_counter() - start, best.blocks, described)
