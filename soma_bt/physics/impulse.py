"""The paper's impulse model (§3, eqs (1)-(23); Imran et al.): manipulator-to-piece and
piece-to-piece impacts, sliding under Coulomb friction, the push-versus-scatter condition, and
the analytic strike speed the scatter planner starts its search from.

Conventions (SI units throughout):
- `n` is the unit contact normal pointing *from* the striking body (the gripper, or piece a)
  *into* the struck body (the piece, or piece b): the struck body is pushed along +n.
- Impulses are returned as the non-negative magnitude `impulse_ns` (N*s) that the striking body
  gives the struck one along +n. The paper's F_ext of eqs (6), (15) and (16) is the impulse on
  the striking body, i.e. F_ext = -impulse_ns * n.
- A lever arm r is the vector from a body's centre of mass to the contact point (world frame);
  inertia tensors are about the centre of mass, in the world frame.
- Impacts are frictionless (the paper's central-impact assumption): the impulse acts along n.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from soma_bt.soma.pieces import PIECES

G_MPS2 = 9.81
"""Gravity (m/s^2): the models' and the simulated worlds'."""


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, float).reshape(3)
    norm = float(np.linalg.norm(v))
    if norm < 1e-12:
        raise ValueError("contact normal must be non-zero")
    return v / norm


def _cross_matrix(r: np.ndarray) -> np.ndarray:
    x, y, z = np.asarray(r, float).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


@dataclass
class RigidBody:
    """A free rigid body just before an impact: mass, world inertia about the centre of mass,
    linear velocity of the centre of mass and angular velocity."""

    mass_kg: float
    inertia_kgm2: np.ndarray = field(default_factory=lambda: np.eye(3) * 1e-6)
    velocity_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    angular_velocity_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def point_velocity(self, lever_arm_m: np.ndarray) -> np.ndarray:
        """Velocity of the body point at `lever_arm_m` from the centre of mass (eqs (11)/(12))."""
        return (np.asarray(self.velocity_mps, float)
                + np.cross(self.angular_velocity_rad_s, lever_arm_m))

    def inverse_effective_mass(self, lever_arm_m: np.ndarray, n: np.ndarray) -> float:
        """n^T G I^-1 G^T n of a free body at a contact point: 1/m + (r x n)^T I^-1 (r x n)
        (the environment term of eq (6), the body terms of eq (15)); returns 1/kg."""
        rn = np.cross(lever_arm_m, _unit(n))
        return 1.0 / self.mass_kg + float(rn @ np.linalg.solve(self.inertia_kgm2, rn))

    def after_impulse(self, impulse_ns: np.ndarray, lever_arm_m: np.ndarray) -> RigidBody:
        """The body after an impulse vector applied at the lever arm (eqs (7)-(10)):
        v' = v + P/m, w' = w + I^-1 (r x P)."""
        impulse = np.asarray(impulse_ns, float).reshape(3)
        dv = impulse / self.mass_kg
        dw = np.linalg.solve(self.inertia_kgm2, np.cross(lever_arm_m, impulse))
        return replace(self, velocity_mps=np.asarray(self.velocity_mps, float) + dv,
                       angular_velocity_rad_s=np.asarray(self.angular_velocity_rad_s, float)
                       + dw)


def piece_inertia(letter: str, mass_kg: float, cube_size_m: float,
                  rotation: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Centre of mass in the piece's canonical frame (3,) and the inertia tensor (3x3, about
    the centre of mass, rotated into the world by `rotation`) of a piece of solid cubes."""
    offsets = PIECES[letter].cells * cube_size_m
    com = offsets.mean(axis=0)
    inertia = np.zeros((3, 3))
    cube_mass = mass_kg / len(offsets)
    for off in offsets - com:
        inertia += cube_mass * (cube_size_m**2 / 6.0 * np.eye(3)
                                + (off @ off) * np.eye(3) - np.outer(off, off))
    rot = np.eye(3) if rotation is None else np.asarray(rotation, float)
    return com, rot @ inertia @ rot.T


def planar_body(mass_kg: float, inertia_kgm2: np.ndarray, velocity_mps: np.ndarray,
                yaw_rate_rad_s: float = 0.0, locked_inertia_kgm2: float = 1e3) -> RigidBody:
    """A piece lying on the table as a planar body: the table's normal force removes roll and
    pitch, so only translation in x-y and yaw remain. Keeps I_zz about the vertical axis and
    makes the roll/pitch inertia effectively infinite; use lever arms with z = 0 with it."""
    izz = float(np.asarray(inertia_kgm2, float)[2, 2])
    v = np.asarray(velocity_mps, float).reshape(-1)
    return RigidBody(mass_kg, np.diag([locked_inertia_kgm2, locked_inertia_kgm2, izz]),
                     np.array([v[0], v[1], 0.0]), np.array([0.0, 0.0, float(yaw_rate_rad_s)]))


# --- eq (1) ---------------------------------------------------------------------------------

def restitution_velocity_change(v_i_mps: np.ndarray, v_env_mps: np.ndarray, n: np.ndarray,
                                e: float) -> float:
    """Eq (1): the change of the relative normal contact velocity an impact causes,
    (dv_I - dv_env)^T n = -(1 + e) (v_I - v_env)^T n; returns m/s (negative when approaching)."""
    rel = np.asarray(v_i_mps, float) - np.asarray(v_env_mps, float)
    return float(-(1.0 + e) * (rel @ _unit(n)))


# --- manipulator terms of eqs (3)-(6) ---------------------------------------------------------

def contact_jacobian(jac: np.ndarray, contact_offset_m: np.ndarray | None = None) -> np.ndarray:
    """The linear-velocity Jacobian (3 x n) of the contact point: J itself when J is 3 x n; for
    a 6 x n TCP Jacobian [J_v; J_w], J_v - [r]x J_w with r = contact point - TCP (world)."""
    jac = np.asarray(jac, float)
    if jac.shape[0] == 3:
        if contact_offset_m is not None and np.any(contact_offset_m):
            raise ValueError("a contact offset needs the 6 x n Jacobian")
        return jac
    if jac.shape[0] != 6:
        raise ValueError(f"Jacobian must be 3 x n or 6 x n, got {jac.shape}")
    if contact_offset_m is None:
        return jac[:3]
    return jac[:3] - _cross_matrix(contact_offset_m) @ jac[3:]


def arm_inverse_effective_mass(jac: np.ndarray, mass_matrix: np.ndarray, n: np.ndarray,
                               contact_offset_m: np.ndarray | None = None) -> float:
    """n^T J M^-1 J^T n, the manipulator term of eq (6) (eq (4) projected on n); returns 1/kg."""
    jc = contact_jacobian(jac, contact_offset_m)
    u = _unit(n)
    g = jc.T @ u
    return float(g @ np.linalg.solve(np.asarray(mass_matrix, float), g))


def effective_mass(J: np.ndarray, M: np.ndarray, n: np.ndarray,
                   contact_offset_m: np.ndarray | None = None) -> float:
    """The arm's effective mass along n at the contact point: 1 / (n^T J M^-1 J^T n) (eq (6)'s
    manipulator term inverted); returns kg."""
    return 1.0 / arm_inverse_effective_mass(J, M, n, contact_offset_m)


@dataclass
class ArmImpact:
    """Result of a manipulator-to-piece impact (eq (6) with eqs (3)-(5))."""

    impulse_ns: float  # magnitude given to the piece along +n; F_ext on the arm is -impulse * n
    piece: RigidBody  # the piece just after the impact
    arm_contact_velocity_mps: np.ndarray  # v_I' of the arm's contact point
    delta_joint_velocity_rad_s: np.ndarray  # eq (3): M^-1 J^T F_ext


def arm_piece_impulse(J: np.ndarray, M: np.ndarray, n: np.ndarray,
                      arm_velocity_mps: np.ndarray, piece: RigidBody, lever_arm_m: np.ndarray,
                      e: float, contact_offset_m: np.ndarray | None = None) -> ArmImpact:
    """Eq (6): impulse of a manipulator (joint-space inertia M, Jacobian J) hitting a free piece,
    F = -(1 + e) (v_I - v_env)^T n / (n^T {J M^-1 J^T + G I^-1 G^T} n), and the velocities after
    it (eqs (3)-(5)). `arm_velocity_mps` is v_I of the arm's contact point; returns ArmImpact
    (zero impulse when the bodies are not approaching)."""
    u = _unit(n)
    v_env = piece.point_velocity(lever_arm_m)
    approach = float((np.asarray(arm_velocity_mps, float) - v_env) @ u)
    jc = contact_jacobian(J, contact_offset_m)
    w_arm = arm_inverse_effective_mass(jc, M, u)
    w_env = piece.inverse_effective_mass(lever_arm_m, u)
    impulse = (1.0 + e) * approach / (w_arm + w_env) if approach > 0 else 0.0
    f_ext = -impulse * u  # on the arm
    dq = np.linalg.solve(np.asarray(M, float), jc.T @ f_ext)
    return ArmImpact(impulse_ns=float(impulse), piece=piece.after_impulse(impulse * u, lever_arm_m),
                     arm_contact_velocity_mps=np.asarray(arm_velocity_mps, float) + jc @ dq,
                     delta_joint_velocity_rad_s=dq)


# --- eqs (13)-(15) ----------------------------------------------------------------------------

@dataclass
class PairImpact:
    """Result of a frictionless impact between two free bodies (eqs (13)-(15))."""

    impulse_ns: float  # magnitude given to b along +n (a receives -impulse * n)
    a: RigidBody  # body a just after the impact
    b: RigidBody  # body b just after the impact


def pair_impulse(a: RigidBody, b: RigidBody, lever_arm_a_m: np.ndarray,
                 lever_arm_b_m: np.ndarray, n: np.ndarray, e: float) -> PairImpact:
    """Eqs (13)-(15): central impact of body a into body b with rotation,
    j = (1 + e) (vbar_a - vbar_b)^T n / (1/m_a + 1/m_b + [(r_a x n)^T I_a^-1 (r_a x n)
    + (r_b x n)^T I_b^-1 (r_b x n)]), vbar the contact-point velocities (eqs (11)/(12));
    returns the impulse and both bodies after it (zero impulse when separating)."""
    u = _unit(n)
    approach = float((a.point_velocity(lever_arm_a_m) - b.point_velocity(lever_arm_b_m)) @ u)
    denom = a.inverse_effective_mass(lever_arm_a_m, u) + b.inverse_effective_mass(lever_arm_b_m, u)
    impulse = (1.0 + e) * approach / denom if approach > 0 else 0.0
    return PairImpact(float(impulse), a.after_impulse(-impulse * u, lever_arm_a_m),
                      b.after_impulse(impulse * u, lever_arm_b_m))


# --- eqs (16)-(20) ----------------------------------------------------------------------------

def heavy_arm_impulse(m_piece_kg: float, v_arm_mps: np.ndarray, v_piece_mps: np.ndarray,
                      n: np.ndarray, e: float) -> float:
    """Eq (16): impulse magnitude on the piece when the arm is much heavier than the piece,
    (1 + e) m_a (v_I - v_a)^T n (the paper's F_ext = -this along n); returns N*s (>= 0)."""
    approach = float((np.asarray(v_arm_mps, float) - np.asarray(v_piece_mps, float)) @ _unit(n))
    return (1.0 + e) * m_piece_kg * max(approach, 0.0)


def post_impact_velocity(v_piece_mps: np.ndarray | float, v_arm_mps: np.ndarray | float,
                         e: float) -> np.ndarray | float:
    """Eqs (19)/(20): the piece's velocity just after a heavy arm hits it,
    v_a' = -e v_a + (1 + e) v_I (central impact, along the line of the velocities)."""
    out = -e * np.asarray(v_piece_mps, float) + (1.0 + e) * np.asarray(v_arm_mps, float)
    return float(out) if out.ndim == 0 else out


def post_impact_speeds(v_arm_mps: float, v_piece_mps: float, e: float,
                       m_arm_eff_kg: float = math.inf,
                       m_piece_kg: float = 1.0) -> tuple[float, float]:
    """1-D impact along n of an arm of effective mass m_arm_eff (eq (6) with the arm term
    1/m_arm_eff, central) and a piece: returns (v_I', v_a'); m_arm_eff = inf gives eq (20)."""
    approach = v_arm_mps - v_piece_mps
    if approach <= 0:
        return float(v_arm_mps), float(v_piece_mps)
    inv_arm = 0.0 if math.isinf(m_arm_eff_kg) else 1.0 / m_arm_eff_kg
    impulse = (1.0 + e) * approach / (inv_arm + 1.0 / m_piece_kg)
    return float(v_arm_mps - impulse * inv_arm), float(v_piece_mps + impulse / m_piece_kg)


# --- eq (21) ----------------------------------------------------------------------------------

def sliding_velocity(v0_mps: np.ndarray | float, mu: float, t_s: float,
                     g: float = G_MPS2) -> np.ndarray | float:
    """Eq (21) with F_ext = 0 (after contact is lost): v(t) = v0 - (v0/|v0|) mu g t until the
    piece stops, then 0; scalar speed or planar/3-D velocity vector."""
    v0 = np.asarray(v0_mps, float)
    speed = float(np.linalg.norm(v0))
    if speed == 0.0:
        return v0 * 0.0 if v0.ndim else 0.0
    scale = max(speed - mu * g * max(t_s, 0.0), 0.0) / speed
    return v0 * scale if v0.ndim else float(v0) * scale


def sliding_distance(v0_mps: float, mu: float, g: float = G_MPS2) -> float:
    """Eq (21) integrated to rest: the distance a piece slides from speed v0, v0^2 / (2 mu g)."""
    return float(v0_mps) ** 2 / (2.0 * mu * g)


def sliding_time(v0_mps: float, mu: float, g: float = G_MPS2) -> float:
    """Eq (21) solved for v = 0: the time a piece slides from speed v0, v0 / (mu g)."""
    return abs(float(v0_mps)) / (mu * g)


def sliding_displacement(v0_mps: float, mu: float, t_s: np.ndarray | float,
                         g: float = G_MPS2) -> np.ndarray | float:
    """Eq (21) integrated: distance slid after time t from speed v0, v0 t - mu g t^2 / 2 until
    the piece stops, then v0^2 / (2 mu g) (vectorised over t)."""
    decel = mu * g
    tau = np.clip(np.asarray(t_s, float), 0.0, sliding_time(v0_mps, mu, g))
    out = abs(v0_mps) * tau - 0.5 * decel * tau**2
    return out if np.ndim(out) else float(out)


# --- eqs (22)/(23) ----------------------------------------------------------------------------

@dataclass
class ContactOutcome:
    """Push (eq (22): the piece stays with the gripper) or scatter (eq (23): it leaves faster)."""

    mode: Literal["push", "scatter"]
    arm_velocity_after_mps: float  # v_I'
    piece_velocity_after_mps: float  # v_a'(t_o)
    recontact_time_s: float  # when a gripper moving on at v_I catches the sliding piece again


def classify_contact(m_arm_eff_kg: float, m_piece_kg: float, e: float, v_arm_mps: float,
                     v_piece_mps: float = 0.0, mu: float | None = None, g: float = G_MPS2,
                     rel_tol: float = 1e-3) -> ContactOutcome:
    """Eqs (22)/(23): after the impact (eq (6), 1-D) the piece is *scattered* when it leaves the
    gripper faster than the gripper moves, v_a' > v_I' (beyond rel_tol * v_I), else *pushed*.
    With a friction coefficient mu, `recontact_time_s` is when a gripper that keeps its commanded
    speed v_I meets the decelerating piece again, 2 (v_a' - v_I) / (mu g) (inf without mu)."""
    v_arm_after, v_piece_after = post_impact_speeds(v_arm_mps, v_piece_mps, e, m_arm_eff_kg,
                                                    m_piece_kg)
    scatter = v_piece_after - v_arm_after > rel_tol * max(abs(v_arm_mps), 1e-9)
    if not scatter:
        recontact = 0.0
    elif mu is None or mu <= 0:
        recontact = math.inf
    else:
        recontact = max(2.0 * (v_piece_after - v_arm_mps) / (mu * g), 0.0)
    return ContactOutcome("scatter" if scatter else "push", v_arm_after, v_piece_after,
                          recontact)


# --- the planner's analytic seed (eqs (20), (21) and (6)) --------------------------------------

def strike_speed_for_distance(distance_m: float, mu: float, e: float, g: float = G_MPS2,
                              m_arm_eff: float = math.inf,
                              m_piece: float | None = None) -> float:
    """The gripper speed that makes a piece at rest slide `distance_m` after a central strike:
    v_a' = sqrt(2 mu g d) (eq (21)), v_I = v_a' (1 + m_piece / m_arm_eff) / (1 + e) (eq (20),
    with the finite-arm-mass correction of eq (6)); returns m/s."""
    if distance_m < 0 or mu <= 0 or not 0.0 <= e <= 1.0:
        raise ValueError("need distance_m >= 0, mu > 0 and 0 <= e <= 1")
    v_piece = math.sqrt(2.0 * mu * g * distance_m)
    if math.isinf(m_arm_eff):
        ratio = 0.0
    elif m_piece is None:
        raise ValueError("a finite m_arm_eff needs m_piece")
    else:
        ratio = m_piece / m_arm_eff
    return v_piece * (1.0 + ratio) / (1.0 + e)


def distance_for_strike_speed(speed_mps: float, mu: float, e: float, g: float = G_MPS2,
                              m_arm_eff: float = math.inf,
                              m_piece: float | None = None) -> float:
    """Inverse of `strike_speed_for_distance`: the sliding distance after a central strike at
    `speed_mps` (eqs (6), (20), (21)); returns m."""
    ratio = 0.0 if math.isinf(m_arm_eff) else (m_piece or 0.0) / m_arm_eff
    if not math.isinf(m_arm_eff) and m_piece is None:
        raise ValueError("a finite m_arm_eff needs m_piece")
    return sliding_distance(speed_mps * (1.0 + e) / (1.0 + ratio), mu, g)
