"""Physical parameter estimation from tracked piece trajectories (paper §4.1-§4.2).

Input: the pieces' planar centroid tracks from a fixed camera, and what was done in each
calibration experiment.

Tracks CSV: header `time_s,piece,x_m,y_m`, one row per piece per frame (seconds on one clock,
world metres on the table plane; rows in any order, blank lines ignored).

Events sidecar (TOML, usually `<tracks>.events.toml`): which experiment happened when.

    total_mass_kg = 0.257     # optional: the weighed mass of all tracked pieces (mass scale)

    [[strike]]                # a piece at rest struck by the gripper
    piece = "L"
    t_start_s = 0.0           # the window of its track samples; the piece must be at rest
    t_end_s = 1.2             #   at both ends of the window
    gripper_speed_mps = 0.50  # gripper speed at the contact (measured, else commanded)
    commanded_speed_mps = 0.5 # optional
    arm_effective_mass_kg = 8.0  # optional (eq (6) correction; default: infinite, eq (24))

    [[pair]]                  # `striker`, struck by the gripper, slides into `target` at rest
    striker = "L"
    target = "T"
    t_start_s = 1.5
    t_end_s = 3.0
    gripper_speed_mps = 0.55  # optional (adds a piece-gripper restitution sample)

Method (assumptions: central, frictionless impacts (paper §3.1), pieces slide without spinning,
Coulomb friction with the table, pieces at rest at both ends of each window):
- Each track is projected on its direction of motion and fitted, by robust least squares over
  all its samples except those within `guard_s` of an impact, with the piecewise model of
  eq (21): at rest until the impact, then s = v0 tau - mu g tau^2 / 2 until it stops. This gives
  the post-impact speed v0 and the friction piece-table mu = deceleration / g (eq (17)).
- Restitution piece-gripper, eq (24) with v_a = 0: e = v0 (1 + m_a / m_arm) / v_I - 1.
- Pair collisions: the target's track gives the collision time t_c and its speed after it;
  the striker's track is fitted with two slides (before and after t_c, one friction), giving its
  speeds just before (v_a) and after (v_a'). Restitution piece-piece: eq (25), e = (v_b' - v_a')
  / v_a, averaged over the pairs. Mass ratios: momentum exchange (eqs (7)/(8)), m_b / m_a =
  (v_a - v_a') / v_b', combined over all pairs by weighted least squares on log masses (the pairs
  must connect the pieces; measuring a pair both ways cancels biases common to both directions,
  e.g. table friction during the contact). Absolute masses need one scale: the weighed
  `total_mass_kg` when given, else the tracked pieces' total default mass.
- Piece-piece friction is not identifiable from central impacts: it keeps its default.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from soma_bt import tomlfiles
from soma_bt.physics.impulse import G_MPS2, sliding_displacement
from soma_bt.physics.params import PhysicalParams
from soma_bt.soma.pieces import LETTERS

TRACK_HEADER = ("time_s", "piece", "x_m", "y_m")
MIN_MOTION_M = 0.002
SPEED_FLOOR_REL = 0.005


class TrackError(ValueError):
    """A tracks or events file was refused (the message names the file, line and reason)."""


class EstimationError(ValueError):
    """The experiments do not determine a parameter (the message says which and why)."""


# --- data -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrackPoint:
    """One tracked centroid of one piece in one frame."""

    time_s: float
    piece: str
    x_m: float
    y_m: float


@dataclass
class StrikeExperiment:
    """A piece at rest struck once by the gripper; its track window [t_start_s, t_end_s]."""

    piece: str
    t_start_s: float
    t_end_s: float
    gripper_speed_mps: float
    commanded_speed_mps: float | None = None
    arm_effective_mass_kg: float = math.inf


@dataclass
class PairExperiment:
    """`striker`, struck by the gripper, slides into `target` at rest."""

    striker: str
    target: str
    t_start_s: float
    t_end_s: float
    gripper_speed_mps: float | None = None
    commanded_speed_mps: float | None = None
    arm_effective_mass_kg: float = math.inf


@dataclass
class CalibrationEvents:
    """The event metadata of a tracks file (the sidecar)."""

    strikes: list[StrikeExperiment] = field(default_factory=list)
    pairs: list[PairExperiment] = field(default_factory=list)
    total_mass_kg: float | None = None


# --- tracks CSV -------------------------------------------------------------------------------

def write_tracks_csv(path: str | Path, tracks: list[TrackPoint]) -> None:
    """Write tracks as CSV with the header `time_s,piece,x_m,y_m`."""
    with Path(path).open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(TRACK_HEADER)
        for pt in tracks:
            writer.writerow([f"{pt.time_s:.6f}", pt.piece, f"{pt.x_m:.7f}", f"{pt.y_m:.7f}"])


def read_tracks_csv(path: str | Path) -> list[TrackPoint]:
    """Read a tracks CSV; raises TrackError naming the file, the line and the reason."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise TrackError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    rows = list(csv.reader(text.splitlines()))
    numbered = [(i + 1, row) for i, row in enumerate(rows) if any(c.strip() for c in row)]
    if not numbered:
        raise TrackError(f"{path}:1: empty file, expected the header {','.join(TRACK_HEADER)}")
    line, header = numbered[0]
    if tuple(c.strip() for c in header) != TRACK_HEADER:
        raise TrackError(f"{path}:{line}: header must be {','.join(TRACK_HEADER)}, "
                         f"got {','.join(header)}")
    out: list[TrackPoint] = []
    for line, row in numbered[1:]:
        if len(row) != 4:
            raise TrackError(f"{path}:{line}: expected 4 fields, got {len(row)}")
        piece = row[1].strip()
        if piece not in LETTERS:
            raise TrackError(f"{path}:{line}: piece: unknown piece letter {piece!r}")
        values = []
        for name, cell in zip(("time_s", "x_m", "y_m"), (row[0], row[2], row[3]), strict=True):
            try:
                value = float(cell)
            except ValueError:
                raise TrackError(f"{path}:{line}: {name}: not a number: {cell.strip()!r}") \
                    from None
            if not math.isfinite(value):
                raise TrackError(f"{path}:{line}: {name}: must be finite, got {cell.strip()}")
            values.append(value)
        out.append(TrackPoint(values[0], piece, values[1], values[2]))
    if not out:
        raise TrackError(f"{path}:{numbered[0][0]}: no samples after the header")
    return out


# --- events sidecar (TOML) --------------------------------------------------------------------

def events_path_for(tracks_path: str | Path) -> Path:
    """The default sidecar path of a tracks CSV: `<name>.events.toml` beside it."""
    p = Path(tracks_path)
    return p.with_name(p.stem + ".events.toml")


def write_events(path: str | Path, events: CalibrationEvents) -> None:
    """Write the event metadata sidecar (format in the module docstring)."""
    lines = ["# soma-bt calibration events (sidecar of a tracks CSV)"]

    def num(name: str, value: float | None) -> None:
        if value is not None and math.isfinite(value):
            lines.append(f"{name} = {float(value)!r}")

    num("total_mass_kg", events.total_mass_kg)
    for s in events.strikes:
        lines += ["", "[[strike]]", f'piece = "{s.piece}"']
        num("t_start_s", s.t_start_s)
        num("t_end_s", s.t_end_s)
        num("gripper_speed_mps", s.gripper_speed_mps)
        num("commanded_speed_mps", s.commanded_speed_mps)
        num("arm_effective_mass_kg", s.arm_effective_mass_kg)
    for q in events.pairs:
        lines += ["", "[[pair]]", f'striker = "{q.striker}"', f'target = "{q.target}"']
        num("t_start_s", q.t_start_s)
        num("t_end_s", q.t_end_s)
        num("gripper_speed_mps", q.gripper_speed_mps)
        num("commanded_speed_mps", q.commanded_speed_mps)
        num("arm_effective_mass_kg", q.arm_effective_mass_kg)
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def _table_lines(text: str, name: str) -> list[int]:
    """1-based line numbers of the `[[name]]` headers in a TOML text."""
    return [i + 1 for i, line in enumerate(text.splitlines())
            if line.strip().replace(" ", "") == f"[[{name}]]"]


def _key_line(text: str, start: int, key: str) -> int:
    """Line of `key = ...` in the table starting at line `start` (else the header line)."""
    lines = text.splitlines()
    for i in range(start, len(lines)):
        stripped = lines[i].strip()
        if stripped.startswith("["):
            break
        if stripped.split("=", 1)[0].strip() == key:
            return i + 1
    return start


def read_events(path: str | Path) -> CalibrationEvents:
    """Read an events sidecar; raises TrackError naming the file, the line and the reason."""
    path = Path(path)
    try:
        text, data = tomlfiles.load(path)
    except tomlfiles.TomlFileError as exc:
        raise TrackError(f"{path}: {exc}") from exc
    events = CalibrationEvents()
    for key in data:
        if key not in ("total_mass_kg", "strike", "pair"):
            line = next((i + 1 for i, ln in enumerate(text.splitlines())
                         if ln.strip().split("=", 1)[0].strip().strip("[]") == key), 1)
            raise TrackError(f"{path}:{line}: {key}: unknown key (known: total_mass_kg, "
                             "[[strike]], [[pair]])")
    if "total_mass_kg" in data:
        events.total_mass_kg = _number(path, _key_line(text, 0, "total_mass_kg"),
                                       "total_mass_kg", data["total_mass_kg"], 1e-6)
    specs = {
        "strike": (("piece", "t_start_s", "t_end_s", "gripper_speed_mps"),
                   ("commanded_speed_mps", "arm_effective_mass_kg")),
        "pair": (("striker", "target", "t_start_s", "t_end_s"),
                 ("gripper_speed_mps", "commanded_speed_mps", "arm_effective_mass_kg")),
    }
    for name, (required, optional) in specs.items():
        tables = data.get(name, [])
        if not isinstance(tables, list):
            raise TrackError(f"{path}:{_key_line(text, 0, name)}: {name}: write it as "
                             f"[[{name}]] tables")
        headers = _table_lines(text, name)
        for k, table in enumerate(tables):
            start = headers[k] if k < len(headers) else 1
            where = f"{name}[{k + 1}]"
            for key in table:
                if key not in required + optional:
                    raise TrackError(f"{path}:{_key_line(text, start, key)}: {where}.{key}: "
                                     f"unknown key (known: {', '.join(required + optional)})")
            for key in required:
                if key not in table:
                    raise TrackError(f"{path}:{start}: {where}: missing {key}")
            values: dict[str, object] = {}
            for key, raw in table.items():
                line = _key_line(text, start, key)
                if key in ("piece", "striker", "target"):
                    if raw not in LETTERS:
                        raise TrackError(f"{path}:{line}: {where}.{key}: unknown piece letter "
                                         f"{raw!r}")
                    values[key] = raw
                elif key in ("t_start_s", "t_end_s"):
                    values[key] = _number(path, line, f"{where}.{key}", raw, -math.inf)
                else:
                    values[key] = _number(path, line, f"{where}.{key}", raw, 1e-9)
            if values["t_end_s"] <= values["t_start_s"]:  # type: ignore[operator]
                raise TrackError(f"{path}:{_key_line(text, start, 't_end_s')}: {where}: "
                                 "t_end_s must be after t_start_s")
            if name == "strike":
                events.strikes.append(StrikeExperiment(**values))  # type: ignore[arg-type]
            else:
                if values["striker"] == values["target"]:
                    raise TrackError(f"{path}:{_key_line(text, start, 'target')}: {where}: "
                                     "striker and target must differ")
                events.pairs.append(PairExperiment(**values))  # type: ignore[arg-type]
    return events


def _number(path: Path, line: int, key: str, value: object, lo: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            math.isfinite(value) or value == math.inf) or value < lo:
        raise TrackError(f"{path}:{line}: {key}: expected a number >= {lo:g}, got {value!r}")
    return float(value)


def track_of(tracks: list[TrackPoint], piece: str, t_start_s: float = -math.inf,
             t_end_s: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
    """One piece's samples in a time window, sorted by time: times (N,), positions (N, 2)."""
    rows = sorted((pt.time_s, pt.x_m, pt.y_m) for pt in tracks
                  if pt.piece == piece and t_start_s <= pt.time_s <= t_end_s)
    arr = np.asarray(rows, float).reshape(-1, 3)
    return arr[:, 0], arr[:, 1:]


# --- track fits -------------------------------------------------------------------------------

def slide_positions(t_s: np.ndarray, t0_s: float, s0_m: float, v0_mps: float, mu: float,
                    g: float = G_MPS2) -> np.ndarray:
    """Eq (21) integrated: position along a line of a piece at rest at s0 until t0, then sliding
    from the signed speed v0 with deceleration mu g until it stops (vectorised over t)."""
    slid = sliding_displacement(v0_mps, max(mu, 1e-9), np.asarray(t_s, float) - t0_s, g)
    return s0_m + math.copysign(1.0, v0_mps) * slid


@dataclass
class SlideFit:
    """A piece's slide after an impact, fitted to its track (eqs (17), (21))."""

    piece: str
    t_impact_s: float
    speed_mps: float  # v0 just after the impact
    speed_sigma_mps: float
    mu: float  # deceleration / g
    mu_sigma: float
    direction: np.ndarray  # (2,) unit direction of motion
    start_xy_m: np.ndarray  # (2,) rest position before the impact
    distance_m: float
    rms_m: float  # residual RMS of the used samples
    lateral_m: float  # largest deviation from the straight line
    n_used: int


@dataclass
class PairFit:
    """A pair collision fitted to both tracks."""

    striker: str
    target: str
    t_strike_s: float  # gripper hits the striker
    striker_speed_mps: float  # striker speed just after the gripper
    t_collision_s: float
    v_before_mps: float  # striker just before the collision, along the target's direction
    v_striker_after_mps: float  # signed, along the target's direction
    v_target_after_mps: float
    sigma_before_mps: float
    sigma_striker_after_mps: float
    sigma_target_after_mps: float
    mu_striker: float
    mu_target: float
    mu_fitted: bool  # frictions fitted here (else taken from strike experiments)
    rms_m: float


def _rest_stats(t: np.ndarray, xy: np.ndarray, what: str, require_motion: bool = True
                ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Start position, unit direction, net distance and position noise of a track."""
    if len(t) < 12:
        raise EstimationError(f"{what}: only {len(t)} track samples (need >= 12)")
    k = max(4, len(t) // 12)
    start = np.median(xy[:k], axis=0)
    end = np.median(xy[-k:], axis=0)
    d = end - start
    dist = float(np.linalg.norm(d))
    if dist < MIN_MOTION_M and require_motion:
        raise EstimationError(f"{what}: the piece moved only {dist * 1000:.1f} mm")
    u = d / dist if dist > 1e-9 else np.array([1.0, 0.0])
    s0 = (xy[:k] - start) @ u
    noise = 1.4826 * float(np.median(np.abs(s0 - np.median(s0))))
    return start, u, dist, max(noise, 5e-5)


def _onset_guess(t: np.ndarray, s: np.ndarray, dist: float, noise: float,
                 t_after: float = -math.inf) -> tuple[float, float]:
    """Impact time and slide duration guessed from threshold crossings of s(t)/dist."""
    frac = min(max(6.0 * noise / dist, 0.05), 0.3)
    moving = np.nonzero((s > frac * dist) & (t > t_after))[0]
    nearly = np.nonzero((s > 0.95 * dist) & (t > t_after))[0]
    if len(moving) == 0 or len(nearly) == 0:
        raise EstimationError("could not find the start of the motion")
    t_a, t_b = float(t[moving[0]]), float(t[nearly[0]])
    tau_a, tau_b = 1.0 - math.sqrt(1.0 - frac), 1.0 - math.sqrt(0.05)
    duration = max((t_b - t_a) / (tau_b - tau_a), 1e-3)
    return t_a - tau_a * duration, duration


def _sigmas(res: object, n_params: int) -> np.ndarray:
    """Standard errors of least-squares parameters from the Jacobian and the residuals."""
    jac = np.asarray(res.jac, float)  # type: ignore[attr-defined]
    fun = np.asarray(res.fun, float)  # type: ignore[attr-defined]
    dof = max(len(fun) - n_params, 1)
    cov = np.linalg.pinv(jac.T @ jac) * float(fun @ fun) / dof
    return np.sqrt(np.maximum(np.diag(cov), 0.0))


def fit_slide(t: np.ndarray, xy: np.ndarray, piece: str = "?", g: float = G_MPS2,
              guard_s: float = 0.01, mu: float | None = None) -> SlideFit:
    """Fit a struck piece's track (at rest, impact, slide to rest) with eq (21): robust least
    squares on the position along the direction of motion, samples within `guard_s` of the
    impact discarded. `mu` fixes the friction instead of fitting it. Returns a SlideFit."""
    t = np.asarray(t, float)
    xy = np.asarray(xy, float)
    start, u, dist, noise = _rest_stats(t, xy, f"piece {piece}")
    s = (xy - start) @ u
    lateral = float(np.max(np.abs((xy - start) @ np.array([-u[1], u[0]]))))
    t_i, duration = _onset_guess(t, s, dist, noise)
    v_guess = 2.0 * dist / duration
    mu_guess = v_guess / (duration * g) if mu is None else mu
    fixed_mu = mu

    def model(x: np.ndarray, tt: np.ndarray) -> np.ndarray:
        m = fixed_mu if fixed_mu is not None else x[3]
        return slide_positions(tt, x[1], x[0], x[2], m, g)

    x0 = [0.0, t_i, v_guess] + ([] if fixed_mu is not None else [mu_guess])
    lo = [-0.05, t[0], 1e-4] + ([] if fixed_mu is not None else [1e-3])
    hi = [0.05, t[-1], 20.0] + ([] if fixed_mu is not None else [5.0])
    x0 = np.clip(x0, np.array(lo) + 1e-9, np.array(hi) - 1e-9)
    mask = np.ones(len(t), bool)
    res = None
    for _ in range(2):
        tt, ss = t[mask], s[mask]
        res = least_squares(lambda x, tt=tt, ss=ss: model(x, tt) - ss, x0, bounds=(lo, hi),
                            loss="soft_l1", f_scale=max(3.0 * noise, 2e-4), x_scale="jac")
        x0 = res.x
        mask = np.abs(t - res.x[1]) > guard_s
        if mask.sum() < 8:
            raise EstimationError(f"piece {piece}: too few samples away from the impact")
    sig = _sigmas(res, len(x0))
    fitted_mu = float(res.x[3]) if fixed_mu is None else float(fixed_mu)
    return SlideFit(piece=piece, t_impact_s=float(res.x[1]), speed_mps=float(res.x[2]),
                    speed_sigma_mps=float(sig[2]), mu=fitted_mu,
                    mu_sigma=float(sig[3]) if fixed_mu is None else 0.0, direction=u,
                    start_xy_m=start + res.x[0] * u, distance_m=dist,
                    rms_m=float(np.sqrt(np.mean(res.fun**2))), lateral_m=lateral,
                    n_used=int(mask.sum()))


def _two_slides(t: np.ndarray, t0: float, s0: float, v0: float, mu: float, tc: float,
                v_after: float, g: float) -> np.ndarray:
    """Striker position: slide from v0 at t0, then from v_after at the collision time tc."""
    s_c = float(slide_positions(np.array([tc]), t0, s0, v0, mu, g)[0])
    return np.where(t < tc, slide_positions(t, t0, s0, v0, mu, g),
                    slide_positions(t, tc, s_c, v_after, mu, g))


def fit_pair(ta: np.ndarray, xya: np.ndarray, tb: np.ndarray, xyb: np.ndarray,
             striker: str = "a", target: str = "b", g: float = G_MPS2, guard_s: float = 0.01,
             mu_striker: float | None = None, mu_target: float | None = None) -> PairFit:
    """Fit a pair collision: the target's track (eq (21) from the collision) and the striker's
    (eq (21) from the gripper's hit, then again from the collision, one friction), jointly with
    a shared collision time; samples within `guard_s` of either impact discarded. Frictions
    given are held fixed. Returns the speeds before/after the collision with their errors."""
    ta, xya, tb, xyb = (np.asarray(v, float) for v in (ta, xya, tb, xyb))
    fb = fit_slide(tb, xyb, target, g, guard_s, mu_target)
    a_start, a_dir, a_dist, a_noise = _rest_stats(ta, xya, f"striker {striker}", False)
    k = max(4, len(ta) // 12)
    ub = fb.direction
    b0 = fb.start_xy_m
    if a_dist < MIN_MOTION_M:
        a_dir = (b0 - a_start) / np.linalg.norm(b0 - a_start)
    ua = a_dir
    sa = (xya - a_start) @ ua
    sb = (xyb - b0) @ ub
    tc = fb.t_impact_s
    t0, duration = _onset_guess(ta, sa, max(float(np.median(sa[-k:])), MIN_MOTION_M), a_noise)
    t0 = min(t0, tc - 1e-3)
    mu_a0 = mu_striker if mu_striker is not None else fb.mu
    near_c = (ta > tc - 0.02) & (ta < tc)
    s_c = float(np.median(sa[near_c])) if near_c.any() else float(np.interp(tc, ta, sa))
    tau = max(tc - t0, 1e-3)
    v0_guess = max((s_c + 0.5 * mu_a0 * g * tau**2) / tau, 0.05)
    d_after = float(np.median(sa[-k:])) - s_c
    v_after_guess = math.copysign(math.sqrt(2 * mu_a0 * g * abs(d_after)), d_after)
    free_mu = mu_striker is None and mu_target is None
    cosang = float(ua @ ub)

    def unpack(x: np.ndarray) -> tuple[float, float]:
        if free_mu:
            return float(x[7]), float(x[8])
        return float(mu_a0), float(fb.mu)

    def residuals(x: np.ndarray, ma: np.ndarray, mb: np.ndarray) -> np.ndarray:
        mu_a, mu_b = unpack(x)
        ra = _two_slides(ta[ma], x[1], x[0], x[2], mu_a, x[3], x[4], g) - sa[ma]
        rb = slide_positions(tb[mb], x[3], x[5], x[6], mu_b, g) - sb[mb]
        return np.concatenate([ra, rb])

    x0 = [0.0, t0, v0_guess, tc, v_after_guess, 0.0, fb.speed_mps]
    lo = [-0.05, ta[0], 1e-3, ta[0], -20.0, -0.05, 1e-4]
    hi = [0.05, ta[-1], 20.0, ta[-1], 20.0, 0.05, 20.0]
    if free_mu:
        x0 += [mu_a0, fb.mu]
        lo += [1e-3, 1e-3]
        hi += [5.0, 5.0]
    x0 = np.clip(x0, np.array(lo) + 1e-9, np.array(hi) - 1e-9)
    noise = max(a_noise, 5e-5)
    ma = np.ones(len(ta), bool)
    mb = np.ones(len(tb), bool)
    res = None
    for _ in range(2):
        res = least_squares(residuals, x0, args=(ma, mb), bounds=(lo, hi), loss="soft_l1",
                            f_scale=max(3.0 * noise, 2e-4), x_scale="jac")
        x0 = res.x
        ma = (np.abs(ta - res.x[1]) > guard_s) & (np.abs(ta - res.x[3]) > guard_s)
        mb = np.abs(tb - res.x[3]) > guard_s
    sig = _sigmas(res, len(x0))
    mu_a, mu_b = unpack(res.x)
    x = res.x
    v_before = max(x[2] - mu_a * g * (x[3] - x[1]), 0.0)
    # sigma of v_before: from v0 and the two times (first-order, ignoring correlations)
    sig_before = math.hypot(sig[2], mu_a * g * math.hypot(sig[1], sig[3]))
    return PairFit(striker=striker, target=target, t_strike_s=float(x[1]),
                   striker_speed_mps=float(x[2]), t_collision_s=float(x[3]),
                   v_before_mps=float(v_before * cosang), v_striker_after_mps=float(x[4] * cosang),
                   v_target_after_mps=float(x[6]), sigma_before_mps=float(sig_before),
                   sigma_striker_after_mps=float(sig[4]), sigma_target_after_mps=float(sig[6]),
                   mu_striker=mu_a, mu_target=mu_b, mu_fitted=free_mu,
                   rms_m=float(np.sqrt(np.mean(res.fun**2))))


# --- estimation -------------------------------------------------------------------------------

@dataclass
class Estimate:
    """Estimated parameters, the fits they came from, standard errors (absolute; relative for
    `mass_kg.<letter>`) and notes on what kept its default and why."""

    params: PhysicalParams
    strike_fits: list[SlideFit]
    pair_fits: list[PairFit]
    sigma: dict[str, float]
    notes: list[str]


def _weighted_mean(values: list[float], sigmas: list[float], floor: float) -> tuple[float, float]:
    """Inverse-variance mean and its standard error (errors floored at `floor`, and widened to
    the scatter of the values when that is larger)."""
    v = np.asarray(values, float)
    w = 1.0 / np.maximum(np.asarray(sigmas, float), floor) ** 2
    mean = float(np.sum(w * v) / np.sum(w))
    err = float(1.0 / math.sqrt(np.sum(w)))
    if len(v) > 1:
        err = max(err, float(np.std(v, ddof=1) / math.sqrt(len(v))))
    return mean, err


def pair_restitution(fit: PairFit) -> tuple[float, float]:
    """Eq (25) with the target at rest: e = (v_b' - v_a') / v_a, and its standard error."""
    e = (fit.v_target_after_mps - fit.v_striker_after_mps) / fit.v_before_mps
    rel = math.hypot(fit.sigma_target_after_mps, fit.sigma_striker_after_mps)
    sig = math.hypot(rel / fit.v_before_mps, e * fit.sigma_before_mps / fit.v_before_mps)
    return e, sig


def pair_mass_ratio(fit: PairFit) -> tuple[float, float]:
    """Momentum exchange (eqs (7)/(8)) with the target at rest: m_b / m_a = (v_a - v_a') / v_b',
    and its relative standard error (floored at 0.5 %)."""
    dv = fit.v_before_mps - fit.v_striker_after_mps
    rho = dv / fit.v_target_after_mps
    rel = math.hypot(math.hypot(fit.sigma_before_mps, fit.sigma_striker_after_mps) / dv,
                     fit.sigma_target_after_mps / fit.v_target_after_mps)
    return rho, max(rel, SPEED_FLOOR_REL)


def solve_restitution_and_masses(fits: list[PairFit], masses_kg: dict[str, float],
                                 total_mass_kg: float | None = None
                                 ) -> tuple[float, dict[str, float], dict[str, float]]:
    """Restitution piece-piece as the weighted mean of eq (25) over the pair fits, and the
    pieces' masses from the momentum-exchange ratios by weighted least squares on log masses
    (a pair measured both ways cancels biases common to both directions, such as table friction
    during the contact); masses scaled to `total_mass_kg` (else to the total of `masses_kg` over
    the pieces involved). Returns (e, masses, sigmas: e's, and each mass's relative error)."""
    if not fits:
        raise EstimationError("no pair experiments")
    letters = sorted({f.striker for f in fits} | {f.target for f in fits}, key=LETTERS.index)
    parent = {k: k for k in letters}

    def root(k: str) -> str:
        while parent[k] != k:
            k = parent[k]
        return k

    for f in fits:
        parent[root(f.striker)] = root(f.target)
    if len({root(k) for k in letters}) > 1:
        raise EstimationError("the pair experiments do not connect the pieces "
                              f"{', '.join(letters)}: their mass ratios are not determined")
    for f in fits:
        if f.v_target_after_mps <= 0 or f.v_before_mps <= f.v_striker_after_mps:
            raise EstimationError(f"pair {f.striker}->{f.target}: no momentum exchange seen")
    e_vals, e_sigs = zip(*(pair_restitution(f) for f in fits), strict=True)
    e, e_sig = _weighted_mean(list(e_vals), list(e_sigs), 0.005)
    index = {k: i for i, k in enumerate(letters)}
    rows, rhs, weights = [], [], []
    for f in fits:
        rho, rel = pair_mass_ratio(f)
        row = np.zeros(len(letters))
        row[index[f.target]], row[index[f.striker]] = 1.0, -1.0
        rows.append(row)
        rhs.append(math.log(rho))
        weights.append(1.0 / rel)
    gauge = np.ones(len(letters)) / len(letters)  # the scale is free: fix the mean log mass
    a = np.vstack([np.asarray(rows) * np.asarray(weights)[:, None], gauge])
    b = np.concatenate([np.asarray(rhs) * np.asarray(weights), [0.0]])
    logm, *_ = np.linalg.lstsq(a, b, rcond=None)
    resid = a[:-1] @ logm - b[:-1]
    dof = max(len(fits) - (len(letters) - 1), 1)
    scale2 = max(float(resid @ resid) / dof, 1.0) if len(fits) > len(letters) - 1 else 1.0
    # the covariance within the gauge (mean log mass fixed: the scale comes from the weighed
    # total, not from these ratios); the gauge row itself would add the free scale's variance
    w_rows = a[:-1]
    cov = np.linalg.pinv(w_rows.T @ w_rows) * scale2
    total = total_mass_kg if total_mass_kg is not None else sum(masses_kg[k] for k in letters)
    m = np.exp(logm)
    m *= total / m.sum()
    masses = {k: float(m[index[k]]) for k in letters}
    sigmas = {"restitution_piece_piece": e_sig}
    sigmas.update({k: float(math.sqrt(max(cov[index[k], index[k]], 0.0))) for k in letters})
    return float(min(max(e, 0.0), 1.0)), masses, sigmas


def estimate(tracks: list[TrackPoint], events: CalibrationEvents, defaults: PhysicalParams,
             g: float = G_MPS2, guard_s: float = 0.01) -> Estimate:
    """Estimate the physical parameters from tracks and their events (method in the module
    docstring); parameters no experiment determines keep `defaults`. Returns an Estimate whose
    `params` is a PhysicalParams (write it with `params_to_toml`)."""
    notes: list[str] = []
    sigma: dict[str, float] = {}
    strike_fits: list[SlideFit] = []
    e_values: list[float] = []
    e_sigmas: list[float] = []
    mu_samples: dict[str, tuple[list[float], list[float]]] = {}
    for i, ex in enumerate(events.strikes):
        t, xy = track_of(tracks, ex.piece, ex.t_start_s, ex.t_end_s)
        try:
            fit = fit_slide(t, xy, ex.piece, g, guard_s)
        except EstimationError as exc:
            raise EstimationError(f"strike[{i + 1}] ({ex.piece}): {exc}") from exc
        strike_fits.append(fit)
        mu_samples.setdefault(ex.piece, ([], []))
        mu_samples[ex.piece][0].append(fit.mu)
        mu_samples[ex.piece][1].append(fit.mu_sigma)
        corr = 1.0 + defaults.mass_kg[ex.piece] / ex.arm_effective_mass_kg
        e_values.append(fit.speed_mps * corr / ex.gripper_speed_mps - 1.0)  # eq (24)
        e_sigmas.append(fit.speed_sigma_mps * corr / ex.gripper_speed_mps)
    friction = dict(defaults.friction_piece_table)
    for k, (vals, sigs) in mu_samples.items():
        friction[k], sigma[f"friction_piece_table.{k}"] = _weighted_mean(vals, sigs, 0.002)
    pair_fits: list[PairFit] = []
    mu_from_pairs: set[str] = set()
    for i, ex in enumerate(events.pairs):
        ta, xya = track_of(tracks, ex.striker, ex.t_start_s, ex.t_end_s)
        tb, xyb = track_of(tracks, ex.target, ex.t_start_s, ex.t_end_s)
        known = ex.striker in mu_samples and ex.target in mu_samples
        try:
            fit = fit_pair(ta, xya, tb, xyb, ex.striker, ex.target, g, guard_s,
                           friction[ex.striker] if known else None,
                           friction[ex.target] if known else None)
        except EstimationError as exc:
            raise EstimationError(f"pair[{i + 1}] ({ex.striker}->{ex.target}): {exc}") from exc
        pair_fits.append(fit)
        if ex.gripper_speed_mps is not None:
            corr = 1.0 + defaults.mass_kg[ex.striker] / ex.arm_effective_mass_kg
            e_values.append(fit.striker_speed_mps * corr / ex.gripper_speed_mps - 1.0)
            e_sigmas.append(0.02)  # a short slide before the collision: a weak sample
        if fit.mu_fitted:
            for k, m in ((ex.striker, fit.mu_striker), (ex.target, fit.mu_target)):
                if k not in mu_samples and k not in mu_from_pairs:
                    friction[k] = m
                    mu_from_pairs.add(k)
                    notes.append(f"friction_piece_table.{k} from pair[{i + 1}] only")
    e_pg = defaults.restitution_piece_gripper
    if e_values:
        e_pg, sigma["restitution_piece_gripper"] = _weighted_mean(e_values, e_sigmas, 0.005)
        e_pg = float(min(max(e_pg, 0.0), 1.0))
    else:
        notes.append("restitution_piece_gripper: no strike experiment, default kept")
    e_pp = defaults.restitution_piece_piece
    masses = dict(defaults.mass_kg)
    if pair_fits:
        e_pp, fitted, sig = solve_restitution_and_masses(pair_fits, defaults.mass_kg,
                                                         events.total_mass_kg)
        if events.total_mass_kg is not None and set(fitted) != set(LETTERS):
            notes.append("total_mass_kg given but not every piece is in a pair experiment: "
                         "it is taken as the mass of the pieces that are")
        masses.update(fitted)
        sigma["restitution_piece_piece"] = sig.pop("restitution_piece_piece")
        sigma.update({f"mass_kg.{k}": v for k, v in sig.items()})
        missing = [k for k in LETTERS if k not in fitted]
        if missing:
            notes.append(f"mass_kg of {', '.join(missing)}: in no pair experiment, default kept")
    else:
        notes.append("restitution_piece_piece and mass_kg: no pair experiment, defaults kept")
    missing_mu = [k for k in LETTERS if k not in mu_samples and k not in mu_from_pairs]
    if missing_mu:
        notes.append(f"friction_piece_table of {', '.join(missing_mu)}: no experiment, "
                     "default kept")
    notes.append("friction_piece_piece: not identifiable from central impacts, default kept")
    params = PhysicalParams(mass_kg=masses, friction_piece_table=friction,
                            friction_piece_piece=defaults.friction_piece_piece,
                            restitution_piece_piece=float(e_pp),
                            restitution_piece_gripper=float(e_pg), source="<estimated>")
    return Estimate(params, strike_fits, pair_fits, sigma, notes)


# --- the estimator's own bias, measured by replay --------------------------------------------

REPLAY_THRESHOLD_SIGMA = 3.0


@dataclass(frozen=True)
class Correction:
    """One parameter corrected by replay: the estimate, what the estimator read back from a
    replay whose truth was that estimate, and the corrected value (estimate - bias)."""

    name: str
    estimated: float
    replayed: float
    corrected: float
    sigma: float


def _relative(name: str) -> bool:
    return name.startswith("mass_kg.")


def _get(params: PhysicalParams, name: str) -> float:
    kind, _, letter = name.partition(".")
    value = getattr(params, kind)
    return float(value[letter] if letter else value)


def correct_by_replay(est: Estimate, replayed: Estimate,
                      threshold_sigma: float = REPLAY_THRESHOLD_SIGMA
                      ) -> tuple[Estimate, list[Correction]]:
    """Remove the estimator's own bias: `replayed` is what `estimate` read from the same
    experiments replayed in the virtual world with `est.params` as its truth, so replayed - est
    is the bias the method adds in that physics (measured: the impact model reads the
    piece-gripper restitution 0.022-0.026 high in pybullet, 8-12 standard errors, for three
    different realities). A parameter is corrected (est - bias; masses by their ratio, then
    scaled back to the same total) only where the bias exceeds `threshold_sigma` standard
    errors of the estimate: below that the difference is the replay's noise, and subtracting
    it would double the estimate's variance. Returns the corrected Estimate and the
    corrections made."""
    fixes: list[Correction] = []
    values: dict[str, float] = {}
    for name, sig in est.sigma.items():
        a, b = _get(est.params, name), _get(replayed.params, name)
        bias = b / a - 1.0 if _relative(name) else b - a   # masses: relative, as their sigma
        fixed = a / (1.0 + bias) if _relative(name) else a - bias
        if abs(bias) > threshold_sigma * sig:
            values[name] = fixed
            fixes.append(Correction(name, a, b, fixed, sig))
    p = est.params
    masses = dict(p.mass_kg)
    fixed_masses = {n.partition(".")[2]: v for n, v in values.items() if _relative(n)}
    if fixed_masses:
        fitted = [k for k in masses if f"mass_kg.{k}" in est.sigma]
        total = sum(masses[k] for k in fitted)
        masses.update(fixed_masses)
        scale = total / sum(masses[k] for k in fitted)
        masses.update({k: masses[k] * scale for k in fitted})
    friction = dict(p.friction_piece_table)
    friction.update({n.partition(".")[2]: v for n, v in values.items()
                     if n.startswith("friction_piece_table.")})

    def restitution(name: str, value: float) -> float:
        return float(min(max(values.get(name, value), 0.0), 1.0))

    params = replace(p, mass_kg=masses, friction_piece_table=friction,
                     restitution_piece_piece=restitution("restitution_piece_piece",
                                                         p.restitution_piece_piece),
                     restitution_piece_gripper=restitution("restitution_piece_gripper",
                                                           p.restitution_piece_gripper))
    notes = list(est.notes)
    notes += [f"{c.name}: {c.estimated:.4g} corrected to {c.corrected:.4g} by replay (read "
              f"back as {c.replayed:.4g})" for c in fixes]
    if not fixes:
        notes.append(f"replay: no bias above {threshold_sigma:g} standard errors, "
                     "nothing corrected")
    return Estimate(params, est.strike_fits, est.pair_fits, dict(est.sigma), notes), fixes


# --- comparison -------------------------------------------------------------------------------

@dataclass
class ParameterError:
    """One estimated parameter against its true value."""

    name: str
    estimated: float
    true: float

    @property
    def relative_error(self) -> float:
        """(estimated - true) / true."""
        return (self.estimated - self.true) / self.true if self.true else math.inf


def compare_params(estimated: PhysicalParams, true: PhysicalParams,
                   letters: tuple[str, ...] = LETTERS) -> list[ParameterError]:
    """Estimated vs true values: table friction per piece, both restitutions, and each piece's
    mass ratio m_i / sum(m) over `letters` (independent of the mass scale)."""
    out = [ParameterError(f"friction_piece_table.{k}", estimated.friction_piece_table[k],
                          true.friction_piece_table[k]) for k in letters]
    out.append(ParameterError("restitution_piece_gripper", estimated.restitution_piece_gripper,
                              true.restitution_piece_gripper))
    out.append(ParameterError("restitution_piece_piece", estimated.restitution_piece_piece,
                              true.restitution_piece_piece))
    est_total = sum(estimated.mass_kg[k] for k in letters)
    true_total = sum(true.mass_kg[k] for k in letters)
    out += [ParameterError(f"mass_ratio.{k}", estimated.mass_kg[k] / est_total,
                           true.mass_kg[k] / true_total) for k in letters]
    return out
