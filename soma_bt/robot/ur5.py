"""UR5 (CB3) kinematics in pure numpy: DH forward kinematics, the geometric Jacobian and the
analytic inverse kinematics (all 8 solutions), shared by the simulated and the real backend.

Frames follow the standard DH convention T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i); frame 0
is the robot base frame (UR's "base" with z up), frame 6 is the flange (tool0). A TCP is given
as a 4x4 transform tool0 -> TCP (`tool_offset`). Units: m, rad, kg, N*m.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from soma_bt.transforms import pose_of

TWO_PI = 2.0 * math.pi
N_JOINTS = 6


def cylinder_inertia(mass_kg: float, radius_m: float, length_m: float,
                     axis: int) -> tuple[float, float, float]:
    """Principal moments (kg*m^2) of a solid cylinder whose axis is x (0), y (1) or z (2)."""
    along = 0.5 * mass_kg * radius_m**2
    across = mass_kg * (3.0 * radius_m**2 + length_m**2) / 12.0
    moments = [across, across, across]
    moments[axis] = along
    return (moments[0], moments[1], moments[2])


_MASSES_KG = (3.7, 8.393, 2.275, 1.219, 1.219, 0.1879)

# Solid-cylinder inertias in each DH frame: (radius, length, axis) of the link's main body.
_INERTIA_DIAG = tuple(
    cylinder_inertia(m, r, length, axis)
    for m, (r, length, axis) in zip(
        _MASSES_KG,
        ((0.06, 0.15, 1), (0.06, 0.425, 0), (0.05, 0.39225, 0),
         (0.04, 0.12, 1), (0.04, 0.12, 1), (0.0375, 0.035, 2)),
        strict=True,
    )
)


@dataclass(frozen=True)
class UR5Params:
    """CB3 UR5 kinematic and dynamic parameters (standard DH, UR's published values).

    `com_m[i]` is link i+1's centre of mass in DH frame i+1; `inertia_diag_kgm2[i]` its
    principal moments about axes parallel to that frame.
    """

    d_m: tuple[float, ...] = (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823)
    a_m: tuple[float, ...] = (0.0, -0.425, -0.39225, 0.0, 0.0, 0.0)
    alpha_rad: tuple[float, ...] = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
    mass_kg: tuple[float, ...] = _MASSES_KG
    base_mass_kg: float = 4.0
    com_m: tuple[tuple[float, float, float], ...] = (
        (0.0, -0.02561, 0.00193),
        (0.2125, 0.0, 0.11336),
        (0.15, 0.0, 0.0265),
        (0.0, -0.0018, 0.01634),
        (0.0, 0.0018, 0.01634),
        (0.0, 0.0, -0.001159),
    )
    inertia_diag_kgm2: tuple[tuple[float, float, float], ...] = _INERTIA_DIAG
    q_min_rad: tuple[float, ...] = (-TWO_PI, -TWO_PI, -math.pi, -TWO_PI, -TWO_PI, -TWO_PI)
    q_max_rad: tuple[float, ...] = (TWO_PI, TWO_PI, math.pi, TWO_PI, TWO_PI, TWO_PI)
    qd_max_rad_s: tuple[float, ...] = (math.pi,) * 6
    torque_max_nm: tuple[float, ...] = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)

    def dh_link_transform(self, i: int) -> np.ndarray:
        """Tz(d_i) Tx(a_i) Rx(alpha_i) of joint i (0-based): DH frame i+1 in the frame after
        joint i's rotation."""
        return _dh(0.0, self.d_m[i], self.a_m[i], self.alpha_rad[i])


UR5 = UR5Params()
"""The default (immutable) UR5 parameters."""

HOME_Q = (math.pi / 2, -1.75, 1.9, -1.72, -math.pi / 2, 0.0)
"""An elbow-up, tool-down configuration (rad), the flange 0.41 m from the base along its -y:
the seed of reach checks and the simulated arm's home when its IK finds none."""


def _dh(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """Rz(theta) Tz(d) Tx(a) Rx(alpha) as a 4x4 matrix."""
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array([
        [ct, -st * ca, st * sa, a * ct],
        [st, ct * ca, -ct * sa, a * st],
        [0.0, sa, ca, d],
        [0.0, 0.0, 0.0, 1.0],
    ])


def fk_all(q: np.ndarray, params: UR5Params = UR5) -> list[np.ndarray]:
    """Poses of DH frames 0..6 in the base frame (7 matrices, 4x4); frame 6 is tool0."""
    frames = [np.eye(4)]
    t = np.eye(4)
    for i in range(N_JOINTS):
        t = t @ _dh(float(q[i]), params.d_m[i], params.a_m[i], params.alpha_rad[i])
        frames.append(t)
    return frames


def fk(q: np.ndarray, params: UR5Params = UR5,
       tool_offset: np.ndarray | None = None) -> np.ndarray:
    """4x4 flange (tool0) pose in the base frame, or of the TCP when `tool_offset` is given."""
    t = fk_all(q, params)[-1]
    return t if tool_offset is None else t @ tool_offset


def fk_jacobian(q: np.ndarray, params: UR5Params = UR5,
                tool_offset: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The TCP (or flange) pose (4x4) and its geometric Jacobian (6x6) in one pass."""
    frames = fk_all(q, params)
    end = frames[-1] if tool_offset is None else frames[-1] @ tool_offset
    point = end[:3, 3]
    # Vectorised over the joints: np.cross per joint dominated the control loop's cost.
    axes = np.array([f[:3, 2] for f in frames[:N_JOINTS]])       # (6, 3) joint axes
    arms = point - np.array([f[:3, 3] for f in frames[:N_JOINTS]])  # (6, 3) lever arms
    jac = np.empty((6, N_JOINTS))
    jac[0] = axes[:, 1] * arms[:, 2] - axes[:, 2] * arms[:, 1]
    jac[1] = axes[:, 2] * arms[:, 0] - axes[:, 0] * arms[:, 2]
    jac[2] = axes[:, 0] * arms[:, 1] - axes[:, 1] * arms[:, 0]
    jac[3:] = axes.T
    return end, jac


def jacobian(q: np.ndarray, params: UR5Params = UR5,
             tool_offset: np.ndarray | None = None) -> np.ndarray:
    """(6, 6) geometric Jacobian in the base frame (rows: linear velocity, then angular) of the
    TCP point (the flange origin when `tool_offset` is None)."""
    return fk_jacobian(q, params, tool_offset)[1]


def rotation_error(r_target: np.ndarray, r_actual: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) that takes r_actual to r_target, in the common (base) frame."""
    r = r_target @ r_actual.T
    cos = float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))
    angle = math.acos(cos)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle < 1e-9:
        return 0.5 * axis
    if math.pi - angle < 1e-6:
        # Near pi: axis from the diagonal of (R + I) / 2 = a a^T.
        aat = (r + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(aat)))
        a = aat[:, k] / math.sqrt(max(aat[k, k], 1e-12))
        return angle * a
    return angle * axis / (2.0 * math.sin(angle))


def pose_error(t_target: np.ndarray, t_actual: np.ndarray) -> np.ndarray:
    """(6,) error: position difference, then rotation vector, both in the base frame."""
    return np.concatenate([t_target[:3, 3] - t_actual[:3, 3],
                           rotation_error(t_target[:3, :3], t_actual[:3, :3])])


def _wrap_near(angle: float, ref: float) -> float:
    """`angle` plus a multiple of 2 pi, as close as possible to `ref`."""
    return angle + TWO_PI * round((ref - angle) / TWO_PI)


def _fit_limits(q: np.ndarray, seed: np.ndarray, params: UR5Params) -> np.ndarray | None:
    """Wrap each angle near the seed and into the joint limits; None when impossible."""
    out = np.empty(N_JOINTS)
    for i in range(N_JOINTS):
        lo, hi = params.q_min_rad[i], params.q_max_rad[i]
        best = None
        base = _wrap_near(float(q[i]), float(seed[i]))
        for cand in (base, base - TWO_PI, base + TWO_PI):
            if lo - 1e-9 <= cand <= hi + 1e-9 and (
                    best is None or abs(cand - seed[i]) < abs(best - seed[i])):
                best = cand
        if best is None:
            return None
        out[i] = min(max(best, lo), hi)
    return out


def ik_all(t_target: np.ndarray, params: UR5Params = UR5,
           tool_offset: np.ndarray | None = None, q6_default: float = 0.0) -> list[np.ndarray]:
    """All analytic IK solutions (up to 8, angles in (-pi, pi]) of a flange pose (or a TCP
    pose with `tool_offset`). At a wrist singularity theta6 is set to `q6_default`."""
    t06 = np.asarray(t_target, float)
    if tool_offset is not None:
        t06 = t06 @ np.linalg.inv(tool_offset)
    d, a, alpha = params.d_m, params.a_m, params.alpha_rad
    p05 = t06 @ np.array([0.0, 0.0, -d[5], 1.0])
    r = math.hypot(p05[0], p05[1])
    if r < abs(d[3]) - 1e-12 or r < 1e-12:
        return []
    psi = math.atan2(p05[1], p05[0])
    phi = math.asin(max(-1.0, min(1.0, d[3] / r)))
    sols: list[np.ndarray] = []
    for th1 in (psi + phi, psi + math.pi - phi):
        s1, c1 = math.sin(th1), math.cos(th1)
        c5 = (t06[0, 3] * s1 - t06[1, 3] * c1 - d[3]) / d[5]
        if abs(c5) > 1.0 + 1e-9:
            continue
        c5 = max(-1.0, min(1.0, c5))
        t01 = _dh(th1, d[0], a[0], alpha[0])
        t16 = np.linalg.inv(t01) @ t06
        for th5 in (math.acos(c5), -math.acos(c5)):
            s5 = math.sin(th5)
            if abs(s5) < 1e-9:
                th6 = q6_default
            else:
                th6 = math.atan2(-t16[2, 1] / s5, t16[2, 0] / s5)
            t45 = _dh(th5, d[4], a[4], alpha[4])
            t56 = _dh(th6, d[5], a[5], alpha[5])
            t14 = t16 @ np.linalg.inv(t45 @ t56)
            x, y = t14[0, 3], t14[1, 3]
            c3 = (x * x + y * y - a[1] ** 2 - a[2] ** 2) / (2.0 * a[1] * a[2])
            if abs(c3) > 1.0 + 1e-9:
                continue
            c3 = max(-1.0, min(1.0, c3))
            for th3 in (math.acos(c3), -math.acos(c3)):
                s3 = math.sin(th3)
                th2 = math.atan2(y, x) - math.atan2(a[2] * s3, a[1] + a[2] * c3)
                th234 = math.atan2(t14[1, 0], t14[0, 0])
                th4 = th234 - th2 - th3
                q = np.array([th1, th2, th3, th4, th5, th6])
                sols.append(np.arctan2(np.sin(q), np.cos(q)))
    return sols


def elbow_up(t_target: np.ndarray, params: UR5Params = UR5,
             tool_offset: np.ndarray | None = None) -> np.ndarray | None:
    """The elbow-up, wrist-below solution for a flange (or TCP) pose nearest all-zero joints,
    the arm's working configuration over the table; any solution when none is elbow-up, None
    when the pose is unreachable."""
    sols = ik_all(t_target, params, tool_offset)
    pool = [q for q in sols if -math.pi < q[1] < 0.0 < q[2] and q[4] < 0.0] or sols
    return min(pool, key=lambda q: float(np.sum(q**2))) if pool else None


def refine(q: np.ndarray, t_target: np.ndarray, params: UR5Params = UR5,
           tool_offset: np.ndarray | None = None, iterations: int = 8,
           damping: float = 1e-6) -> np.ndarray:
    """A few damped-least-squares steps that reduce the pose error of q; returns the new q."""
    q = np.array(q, float)
    for _ in range(iterations):
        pose, jac = fk_jacobian(q, params, tool_offset)
        err = pose_error(t_target, pose)
        if np.linalg.norm(err[:3]) < 1e-9 and np.linalg.norm(err[3:]) < 1e-9:
            break
        q = q + jac.T @ np.linalg.solve(jac @ jac.T + damping * np.eye(6), err)
    return q


def ik(t_target: np.ndarray, q_seed: np.ndarray, params: UR5Params = UR5,
       tool_offset: np.ndarray | None = None, tol_m: float = 1e-6,
       tol_rad: float = 1e-5) -> np.ndarray | None:
    """Joint angles reaching a flange pose (or TCP pose with `tool_offset`): the analytic
    solution nearest the seed (angles wrapped near it, inside the limits), refined by DLS.
    Returns None when the pose is unreachable."""
    seed = np.asarray(q_seed, float)
    candidates = []
    for sol in ik_all(t_target, params, tool_offset, q6_default=float(seed[5])):
        fitted = _fit_limits(sol, seed, params)
        if fitted is not None:
            candidates.append(fitted)
    candidates.sort(key=lambda c: float(np.sum((c - seed) ** 2)))
    for cand in candidates:
        q = refine(cand, t_target, params, tool_offset)
        err = pose_error(t_target, fk(q, params, tool_offset))
        lo, hi = np.asarray(params.q_min_rad), np.asarray(params.q_max_rad)
        if (np.linalg.norm(err[:3]) < tol_m and np.linalg.norm(err[3:]) < tol_rad
                and np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9)):
            return q
    return None


def rotation_exp(rotvec: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix of a rotation vector (Rodrigues)."""
    v = np.asarray(rotvec, float)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


def pose_to_matrix(pose: Sequence[float] | np.ndarray) -> np.ndarray:
    """4x4 transform of a UR pose [x, y, z, rx, ry, rz] (rotation vector)."""
    v = np.asarray(pose, float)
    return pose_of(v[:3], rotation_exp(v[3:6]))


def matrix_to_pose(t: np.ndarray) -> list[float]:
    """UR pose [x, y, z, rx, ry, rz] (rotation vector) of a 4x4 transform."""
    rotvec = rotation_error(t[:3, :3], np.eye(3))
    return [float(x) for x in (*t[:3, 3], *rotvec)]
