"""Motion geometry every backend shares: the waypoints of a strike, a push, a pick and a place,
each checked against the safety envelope before a backend executes it, and their routes as
legs (`Leg`: a straight TCP move or a finger step, in order): `strike_legs`, `push_legs`,
`pick_legs`, `place_legs`, each transit by `transit_route`.

One place for these keeps the simulated cell, the real cell, dry-run and the planners' virtual
world moving the TCP along the same lines: the real cell sends the legs as moveL and gripper
steps, the simulated arm moves through them (checking contacts as it goes), the dry run times
them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from soma_bt.cell.config import CellConfig
from soma_bt.cell.safety import SafetyEnvelope, SafetyError
from soma_bt.robot import ur5
from soma_bt.robot.gripper import GripperGeometry
from soma_bt.transforms import pose_of

# Transits (and the lifts of pushes, picks and places) on every backend run at, and are
# envelope-checked at, these; the real cell's moveL / moveJ and the simulated arm alike.
TRANSIT_SPEED_MPS = 0.5
TRANSIT_ACCEL_MPS2 = 2.0
TRANSIT_Z_M = 0.15               # TCP height above the table the gripper travels at
ANGULAR_SPEED_RAD_S = 1.5        # tool rotation during a linear move
ANGULAR_ACCEL_RAD_S2 = 4.0
JOINT_SPEED_RAD_S = 1.5          # joint-space moves (home, scan pose)
JOINT_ACCEL_RAD_S2 = 2.0
PUSH_ACCEL_MPS2 = 1.0
PUSH_HEIGHT_M = 0.003            # fingertips above the table while pushing
MAX_PUSH_TIP_HEIGHT_M = 0.08     # the highest a push passes over pieces (two cubes and more)
MIN_TIP_HEIGHT_M = 0.002         # no motion brings the fingertips closer to the table
MAX_JOINT_SPEED_RATIO = 0.98     # no strike needs more of any joint's speed limit
MAX_PUSH_LENGTH_M = 0.15         # the farthest a push drives a piece
PUSH_LIFT_M = 0.08               # the TCP comes down to a push start and leaves from its end
PICK_APPROACH_M = 0.08           # a pick comes down to this height above its grasp point...
DESCENT_SPEED_MPS = 0.05         # ...and descends from there to it at this speed
DESCENT_ACCEL_MPS2 = 0.5
STRIKE_FOLLOW_THROUGH_M = 0.02   # full speed kept this far past the contact point
STRIKE_RETRACT_M = 0.06          # lift after a strike has stopped
PLACE_HEIGHT_M = 0.06            # release height above the bin floor


@dataclass(frozen=True)
class Trapezoid:
    """Trapezoidal (or triangular) speed profile over a distance from rest to rest."""

    length: float
    v_max: float
    a_max: float

    @property
    def v_peak(self) -> float:
        """Highest speed reached."""
        return min(self.v_max, math.sqrt(max(self.length, 0.0) * self.a_max))

    @property
    def t_accel(self) -> float:
        """Duration of the acceleration (and of the deceleration) phase."""
        return self.v_peak / self.a_max

    @property
    def duration(self) -> float:
        """Total time, s."""
        if self.length <= 0.0:
            return 0.0
        vp = self.v_peak
        return 2.0 * self.t_accel + (self.length - vp * self.t_accel) / vp

    def at(self, t: float) -> tuple[float, float]:
        """Distance travelled and speed at time t."""
        if self.length <= 0.0:
            return 0.0, 0.0
        ta, vp, total = self.t_accel, self.v_peak, self.duration
        t = min(max(t, 0.0), total)
        if t < ta:
            return 0.5 * self.a_max * t * t, self.a_max * t
        if t <= total - ta:
            return 0.5 * vp * ta + vp * (t - ta), vp
        rest = total - t
        return self.length - 0.5 * self.a_max * rest * rest, self.a_max * rest


def linear_profile(here_world: np.ndarray, target_world: np.ndarray, speed_mps: float,
                   accel_mps2: float, angular_speed_rad_s: float = ANGULAR_SPEED_RAD_S,
                   angular_accel_rad_s2: float = ANGULAR_ACCEL_RAD_S2) -> Trapezoid | None:
    """The profile of a straight TCP move between two 4x4 poses, over the unit path parameter:
    position and rotation share it, so the slower of the two sets its pace. None when the
    poses coincide."""
    length = float(np.linalg.norm(target_world[:3, 3] - here_world[:3, 3]))
    angle = float(np.linalg.norm(ur5.rotation_error(target_world[:3, :3], here_world[:3, :3])))
    v_u, a_u = math.inf, math.inf
    if length > 1e-9:
        v_u, a_u = speed_mps / length, accel_mps2 / length
    if angle > 1e-9:
        v_u = min(v_u, angular_speed_rad_s / angle)
        a_u = min(a_u, angular_accel_rad_s2 / angle)
    return Trapezoid(1.0, v_u, a_u) if math.isfinite(v_u) else None


def min_tcp_z_m(geometry: GripperGeometry) -> float:
    """The lowest TCP height any motion may go to: fingertips MIN_TIP_HEIGHT_M above the table."""
    return geometry.tcp_above_tip_m + MIN_TIP_HEIGHT_M


def into_the_table(kind: str, tcp_z_m: float, geometry: GripperGeometry) -> str | None:
    """Why a strike or pick at TCP height `tcp_z_m` is refused (its fingertips would go into
    the table), or None."""
    lowest = min_tcp_z_m(geometry)
    if tcp_z_m >= lowest:
        return None
    return (f"{kind}: TCP height {tcp_z_m:.4f} m puts the fingertips into the table "
            f"(minimum {lowest:.4f} m)")


def down_rotation(yaw_rad: float) -> np.ndarray:
    """World rotation of the TCP pointing down (tool z = -world z), finger axis (tool x) at
    `yaw_rad` in the table plane."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


def nearest_symmetric_yaw(yaw_rad: float, tcp_world: np.ndarray) -> float:
    """The parallel gripper is symmetric under a half turn: yaw or yaw + pi, whichever is
    nearer the yaw of the tool pose `tcp_world` (4x4)."""
    current = math.atan2(tcp_world[1, 0], tcp_world[0, 0])
    return yaw_rad + math.pi * round((current - yaw_rad) / math.pi)


def follow_ik(poses_world: list[np.ndarray], base_inv: np.ndarray, tool_offset: np.ndarray,
              q_seed: np.ndarray) -> tuple[np.ndarray, int | None]:
    """The UR5's joints through TCP poses (4x4, world) in turn, each by IK nearest the joints
    before it, from `q_seed`: the last joints reached, and the index of the first pose out of
    reach (None when the arm reaches every one)."""
    q = np.asarray(q_seed, float)
    for i, pose in enumerate(poses_world):
        reached = ur5.ik(base_inv @ pose, q, tool_offset=tool_offset)
        if reached is None:
            return q, i
        q = reached
    return q, None


def ordinary_rate_problems(max_speed_mps: float, max_accel_mps2: float
                           ) -> list[tuple[str, str]]:
    """Why ordinary-move caps (`[safety] max_speed_mps`, `max_accel_mps2`) below the rates
    every backend moves at would refuse a run's motions, as (key, reason); empty when none.
    Transits are the fastest ordinary moves (pushes run at 0.08 m/s, pick descents at 0.05);
    they run at fixed rates, so a lower cap refused every transit mid-run, after `cell check`
    had passed the file."""
    out = []
    slower = ("; to run the arm slower, lower the teach pendant's speed slider (a strike is "
              "then refused: `--tree pure_push` runs without one)")
    if max_speed_mps < TRANSIT_SPEED_MPS:
        out.append(("max_speed_mps", f"{max_speed_mps:g} m/s is below the {TRANSIT_SPEED_MPS:g} "
                                     "m/s every transit runs at: every transit would be "
                                     f"refused{slower}"))
    fastest = max(TRANSIT_ACCEL_MPS2, PUSH_ACCEL_MPS2)
    if max_accel_mps2 < fastest:
        out.append(("max_accel_mps2", f"{max_accel_mps2:g} m/s^2 is below the {fastest:g} m/s^2 "
                                      "every transit accelerates at: every transit would be "
                                      f"refused{slower}"))
    return out


def transit_route(here_world: np.ndarray, target_world: np.ndarray,
                  z_m: float = TRANSIT_Z_M) -> list[np.ndarray]:
    """The 4x4 poses a transit stops at, every backend alike: up to the transit height `z_m`
    if lower, straight across above the target (never below `z_m`), then straight down to
    it. Each leg is a rest-to-rest linear move."""
    z_t = max(z_m, float(target_world[2, 3]))
    route = []
    z_here = float(here_world[2, 3])
    if z_here < z_t - 1e-4:
        up = here_world.copy()
        up[2, 3] = z_here = z_t
        route.append(up)
    above = target_world.copy()
    above[2, 3] = max(z_t, z_here)
    return [*route, above, target_world.copy()]


@dataclass(frozen=True)
class Transit:
    """How the gripper travels between places: up to `z_m` (TCP height above the table) if
    lower, straight across (never below `z_m`), then straight down, at these rates."""

    speed_mps: float = TRANSIT_SPEED_MPS
    accel_mps2: float = TRANSIT_ACCEL_MPS2
    z_m: float = TRANSIT_Z_M
    angular_speed_rad_s: float = ANGULAR_SPEED_RAD_S
    angular_accel_rad_s2: float = ANGULAR_ACCEL_RAD_S2


DEFAULT_TRANSIT = Transit()


@dataclass(frozen=True)
class Leg:
    """One step of a motion's route, in the order every backend makes them, named by `label`
    in logs and errors. Three kinds:

    - an arm move (`pose` set): a straight, rest-to-rest TCP move to `pose` (4x4, world) at
      these rates;
    - a finger move (`opening_m` set) to that opening. With `wait` the route goes on once the
      fingers have stopped (`grasp`: they close on a piece, and the motion fails when they
      close on nothing); without it the fingers move while the arm makes the next legs;
    - a wait for the fingers (neither set): the route goes on once a finger move started
      earlier has ended.
    """

    label: str
    pose: np.ndarray | None = None
    speed_mps: float = TRANSIT_SPEED_MPS
    accel_mps2: float = TRANSIT_ACCEL_MPS2
    angular_speed_rad_s: float = ANGULAR_SPEED_RAD_S
    angular_accel_rad_s2: float = ANGULAR_ACCEL_RAD_S2
    opening_m: float | None = None
    grasp: bool = False
    wait: bool = True
    strike: bool = False      # the strike line: checked against the strike caps

    @property
    def fingers(self) -> bool:
        """True for a finger move (no arm motion)."""
        return self.opening_m is not None

    @property
    def fingers_ready(self) -> bool:
        """True for a wait for the fingers."""
        return self.pose is None and self.opening_m is None


def transit_legs(here_world: np.ndarray, target_world: np.ndarray, label: str,
                 transit: Transit = DEFAULT_TRANSIT) -> list[Leg]:
    """The legs of `transit_route` from `here_world` to `target_world`, named after `label`."""
    route = transit_route(here_world, target_world, transit.z_m)
    names = ["up to the transit height"] * (len(route) - 2) + ["across", "down"]
    return [Leg(f"{label}: {name}", pose, transit.speed_mps, transit.accel_mps2,
                transit.angular_speed_rad_s, transit.angular_accel_rad_s2)
            for pose, name in zip(route, names, strict=True)]


def _raised(pose: np.ndarray, height_m: float) -> np.ndarray:
    up = pose.copy()
    up[2, 3] += height_m
    return up


def _lift(label: str, pose: np.ndarray, height_m: float, transit: Transit) -> Leg:
    """Straight up by `height_m` from `pose`, at the transit's rates."""
    return Leg(label, _raised(pose, height_m), transit.speed_mps, transit.accel_mps2,
               transit.angular_speed_rad_s, transit.angular_accel_rad_s2)


def rotation_along(direction: np.ndarray, here_world: np.ndarray) -> np.ndarray:
    """The tool-down rotation with the finger axis along the horizontal `direction` (of a
    strike or a push), the half turn nearer the tool's yaw in `here_world`."""
    return down_rotation(nearest_symmetric_yaw(math.atan2(direction[1], direction[0]),
                                               here_world))


def strike_legs(here_world: np.ndarray, path: StrikePath, rotation: np.ndarray,
                transit: Transit = DEFAULT_TRANSIT) -> list[Leg]:
    """Transit to the start of the strike line while the fingers close, the line through the
    contact point to where it stops (at the strike's speed and acceleration), retract up."""
    w = path.waypoints
    line_end = pose_of(w[2], rotation)
    return [Leg("close the fingers", opening_m=0.0, wait=False),
            *transit_legs(here_world, pose_of(w[0], rotation), "strike", transit),
            Leg("strike: fingers closed"),
            Leg("strike line", line_end, path.speed_mps, path.accel_mps2, strike=True),
            _lift("strike: retract", line_end, path.retract_m, transit)]


def push_legs(here_world: np.ndarray, start_tcp_m: np.ndarray, end_tcp_m: np.ndarray,
              speed_mps: float, accel_mps2: float = PUSH_ACCEL_MPS2,
              transit: Transit = DEFAULT_TRANSIT) -> list[Leg]:
    """Transit down to the push's start (TCP position, world) while the fingers close, the
    push line to its end at `speed_mps`, lift to the transit height. The fingers point along
    the push (the half turn nearer the tool's yaw)."""
    a, b = np.asarray(start_tcp_m, float), np.asarray(end_tcp_m, float)
    rot = rotation_along(b - a, here_world)
    end = pose_of(b, rot)
    return [Leg("close the fingers", opening_m=0.0, wait=False),
            *transit_legs(here_world, pose_of(a, rot), "push", transit),
            Leg("push: fingers closed"),
            Leg("push line", end, speed_mps, accel_mps2),
            _lift("push: lift", end, max(0.0, transit.z_m - b[2]), transit)]


def push_tcp_points(start_m: np.ndarray, end_m: np.ndarray, geometry: GripperGeometry,
                    tip_height_m: float = PUSH_HEIGHT_M) -> tuple[np.ndarray, np.ndarray]:
    """The TCP positions (world) of a push from `start_m` to `end_m` (their x, y) with the
    fingertips `tip_height_m` above the table (PUSH_HEIGHT_M but for a push that passes over
    a piece, as off one the camera does not see)."""
    tcp_z = tip_height_m + geometry.tcp_above_tip_m
    return (np.array([start_m[0], start_m[1], tcp_z]),
            np.array([end_m[0], end_m[1], tcp_z]))


def pick_legs(here_world: np.ndarray, piece: str, grasp_tcp_m: np.ndarray, yaw_rad: float,
              opening_m: float, approach_m: float = PICK_APPROACH_M,
              descent_speed_mps: float = DESCENT_SPEED_MPS,
              descent_accel_mps2: float = DESCENT_ACCEL_MPS2,
              transit: Transit = DEFAULT_TRANSIT) -> list[Leg]:
    """Transit to `approach_m` above the grasp (TCP position, world) while the fingers open,
    descend to it, close on the piece, lift (to the transit height, at least `approach_m`).
    The finger axis at `yaw_rad` or the half turn nearer the tool's yaw."""
    g = np.asarray(grasp_tcp_m, float)
    rot = down_rotation(nearest_symmetric_yaw(yaw_rad, here_world))
    grasp = pose_of(g, rot)
    return [Leg("open the fingers", opening_m=opening_m, wait=False),
            *transit_legs(here_world, _raised(grasp, approach_m), f"pick {piece}", transit),
            Leg(f"pick {piece}: fingers open"),
            Leg(f"pick {piece}: descend", grasp, descent_speed_mps, descent_accel_mps2),
            Leg(f"close on {piece}", opening_m=0.0, grasp=True),
            _lift(f"pick {piece}: lift", grasp, max(approach_m, transit.z_m - g[2]), transit)]


def place_legs(here_world: np.ndarray, piece: str, target_tcp_m: np.ndarray,
               release_opening_m: float, transit: Transit = DEFAULT_TRANSIT) -> list[Leg]:
    """Transit (tool rotation kept) to the release point (TCP position, world), open the
    fingers to `release_opening_m`, lift to the transit height."""
    t = np.asarray(target_tcp_m, float)
    release = pose_of(t, here_world[:3, :3])
    return [*transit_legs(here_world, release, f"place {piece}", transit),
            Leg(f"release {piece}", opening_m=release_opening_m),
            _lift("place: lift", release, max(0.0, transit.z_m - t[2]), transit)]


@dataclass(frozen=True)
class StrikePath:
    """A strike's straight line: accelerate over `approach_m` to `speed_mps`, cross the contact
    point at full speed, keep it for STRIKE_FOLLOW_THROUGH_M, stop within `stop_m` of the
    contact point, retract upwards by `retract_m`."""

    contact_m: np.ndarray
    direction: np.ndarray          # (3,) horizontal unit vector
    speed_mps: float
    accel_mps2: float
    approach_m: float
    stop_m: float
    retract_m: float = STRIKE_RETRACT_M   # how far the TCP lifts once the strike has stopped

    @property
    def waypoints(self) -> list[np.ndarray]:
        """[start, contact, stop, retracted] TCP positions."""
        c, d = self.contact_m, self.direction
        end = c + d * self.stop_m
        return [c - d * self.approach_m, c, end, end + np.array([0.0, 0.0, self.retract_m])]


def strike_path(contact_m: np.ndarray, direction: np.ndarray, speed_mps: float,
                accel_mps2: float) -> StrikePath:
    """The strike line through the contact point along the horizontal part of `direction`."""
    d = np.asarray(direction, float)
    d = np.array([d[0], d[1], 0.0]) / max(float(np.linalg.norm(d[:2])), 1e-12)
    d_acc = speed_mps**2 / (2.0 * accel_mps2)
    return StrikePath(np.asarray(contact_m, float), d, float(speed_mps), float(accel_mps2),
                      approach_m=1.3 * d_acc + 0.03, stop_m=STRIKE_FOLLOW_THROUGH_M + d_acc)


def strike_joint_speed_ratio(path: StrikePath, rotation: np.ndarray, base_inv: np.ndarray,
                             tool_offset: np.ndarray, q_seed: np.ndarray, dt_s: float = 0.004,
                             params: ur5.UR5Params = ur5.UR5) -> float | None:
    """The most any UR5 joint needs of its speed limit along the strike line (the TCP at
    `rotation`, following the strike's profile), the joints followed by IK from the start
    pose nearest `q_seed`; None when a point of the line is out of the arm's reach. Pure
    kinematics: the backends that cannot roll the line out on a model arm check with this."""
    d = path.direction
    start = path.contact_m - d * path.approach_m
    profile = Trapezoid(path.approach_m + path.stop_m, path.speed_mps, path.accel_mps2)
    q = ur5.ik(base_inv @ pose_of(start, rotation), q_seed, params, tool_offset)
    if q is None:
        return None
    qd_max = np.asarray(params.qd_max_rad_s)
    peak = 0.0
    for k in range(1, math.ceil(profile.duration / dt_s) + 1):
        t = min(k * dt_s, profile.duration)
        q_next = ur5.ik(base_inv @ pose_of(start + profile.at(t)[0] * d, rotation), q, params,
                        tool_offset)
        if q_next is None:
            return None
        peak = max(peak, float(np.max(np.abs(q_next - q) / dt_s / qd_max)))
        q = q_next
    return peak


def too_fast_for_the_joints(speed_mps: float, direction: np.ndarray,
                            ratio: float) -> str | None:
    """Why a strike is refused when a joint would need more than MAX_JOINT_SPEED_RATIO of its
    speed limit, or None."""
    if ratio <= MAX_JOINT_SPEED_RATIO:
        return None
    return (f"strike: at {speed_mps:.3f} m/s in direction "
            f"{np.round(np.asarray(direction)[:2], 3).tolist()} a joint would need "
            f"{ratio * 100:.0f}% of its speed limit (max {MAX_JOINT_SPEED_RATIO * 100:.0f}%)")


def strike_kinematics_problem(path: StrikePath, rotation: np.ndarray, base_inv: np.ndarray,
                              tool_offset: np.ndarray, q_seed: np.ndarray) -> str | None:
    """Why the UR5 cannot make this strike line (a point out of its reach, or a joint too
    fast: `strike_joint_speed_ratio`), or None."""
    ratio = strike_joint_speed_ratio(path, rotation, base_inv, tool_offset, q_seed)
    if ratio is None:
        return "strike: the strike line leaves the arm's reach"
    return too_fast_for_the_joints(path.speed_mps, path.direction, ratio)


def checked_strike(envelope: SafetyEnvelope, contact_m: np.ndarray, direction: np.ndarray,
                   speed_mps: float) -> StrikePath:
    """The strike at the envelope's strike acceleration cap; raises SafetyError when any of it
    is out of the envelope, when its line would take the closed fingers into a keep-out region
    (the bin), or when `direction` is not a finite horizontal vector (a strike line of no
    length, or a slanted one, is no strike)."""
    d = np.asarray(direction, float).reshape(-1)
    horizontal = float(np.linalg.norm(d[:2])) if d.shape in ((2,), (3,)) else 0.0
    if (not np.all(np.isfinite(d)) or horizontal < 1e-9
            or (d.shape == (3,) and abs(d[2]) > 1e-6 * float(np.linalg.norm(d)))):
        raise SafetyError("strike_direction", f"strike: direction {d.tolist()} must be a "
                                              "finite horizontal vector")
    path = strike_path(contact_m, direction, speed_mps, envelope.max_strike_accel_mps2)
    envelope.check_strike(path.waypoints, speed_mps, path.accel_mps2)
    start, _, stop, _ = path.waypoints
    envelope.check_line_clear(start, stop, "strike")
    return path


def checked_push(envelope: SafetyEnvelope, start_m: np.ndarray, end_m: np.ndarray,
                 speed_mps: float) -> list[np.ndarray]:
    """[above start, start, end, above end] of a push (the closed fingers along it clear of the
    keep-out regions); raises SafetyError when refused."""
    start, end = np.asarray(start_m, float), np.asarray(end_m, float)
    lift = np.array([0.0, 0.0, PUSH_LIFT_M])
    points = [start + lift, start, end, end + lift]
    envelope.check_move(points, speed_mps, PUSH_ACCEL_MPS2, "push")
    envelope.check_line_clear(start, end, "push")
    return points


def checked_pick(envelope: SafetyEnvelope, grasp_m: np.ndarray) -> list[np.ndarray]:
    """[above, grasp] of a pick; raises SafetyError when refused."""
    grasp = np.asarray(grasp_m, float)
    points = [grasp + np.array([0.0, 0.0, PICK_APPROACH_M]), grasp]
    envelope.check_move(points, TRANSIT_SPEED_MPS, TRANSIT_ACCEL_MPS2, "pick")
    return points


def place_target(cfg: CellConfig) -> np.ndarray:
    """Where a held piece is released: over the bin's centre, PLACE_HEIGHT_M above the table."""
    b = cfg.bin
    return np.array([b.centre_m[0], b.centre_m[1], PLACE_HEIGHT_M])


def checked_place(envelope: SafetyEnvelope, cfg: CellConfig) -> list[np.ndarray]:
    """[above, release point] of a place (above: at the transit height, where the place comes
    down from and lifts back to); raises SafetyError when refused."""
    target = place_target(cfg)
    points = [np.array([target[0], target[1], max(TRANSIT_Z_M, target[2])]), target]
    envelope.check_move(points, TRANSIT_SPEED_MPS, TRANSIT_ACCEL_MPS2, "place")
    return points


def check_route(envelope: SafetyEnvelope, legs: Sequence[Leg], what: str,
                stroke_m: float) -> None:
    """Refuse a motion's whole route (`*_legs`, from where the TCP is) before any of it runs:
    every arm leg must end at a finite pose inside the TCP box (the box is convex and each
    leg a straight line, so the leg stays inside) and keep to its caps (the strike line to
    the strike caps, transits, lifts, descents and push lines to the ordinary ones), every
    finger move must stay within [0, `stroke_m`]. Raises SafetyError naming the limit."""
    for leg in legs:
        if leg.opening_m is not None and not 0.0 <= leg.opening_m <= stroke_m + 1e-9:
            raise SafetyError("gripper_opening", f"{what} ({leg.label}): opening "
                                                 f"{leg.opening_m} m outside [0, {stroke_m:.3f}] m")
        if leg.pose is None:
            continue
        if not np.all(np.isfinite(leg.pose)):
            raise SafetyError("tcp_box", f"{what} ({leg.label}): the pose is not finite")
        if leg.strike:
            envelope.check_strike([leg.pose[:3, 3]], leg.speed_mps, leg.accel_mps2)
        else:
            envelope.check_move([leg.pose[:3, 3]], leg.speed_mps, leg.accel_mps2,
                                f"{what} ({leg.label})")


def strike_route(envelope: SafetyEnvelope, here_world: np.ndarray, contact_m: np.ndarray,
                 direction: np.ndarray, speed_mps: float, stroke_m: float
                 ) -> tuple[StrikePath, np.ndarray, list[Leg]]:
    """A strike every backend makes from the TCP pose `here_world`: its line, the tool
    rotation along it and its legs, all checked (`checked_strike`, `check_route`); raises
    SafetyError when refused."""
    path = checked_strike(envelope, contact_m, direction, speed_mps)
    rot = rotation_along(path.direction, here_world)
    legs = strike_legs(here_world, path, rot)
    check_route(envelope, legs, "strike", stroke_m)
    return path, rot, legs


def check_push_height(tip_height_m: float) -> None:
    """Refuses (SafetyError "push_height") fingertips outside [PUSH_HEIGHT_M,
    MAX_PUSH_TIP_HEIGHT_M] above the table: lower would drag the pads on it, higher is no push
    any piece needs."""
    if not PUSH_HEIGHT_M - 1e-9 <= tip_height_m <= MAX_PUSH_TIP_HEIGHT_M:
        raise SafetyError("push_height", f"push: fingertips {tip_height_m} m above the table, "
                                         f"outside [{PUSH_HEIGHT_M}, {MAX_PUSH_TIP_HEIGHT_M}] m")


def push_route(envelope: SafetyEnvelope, here_world: np.ndarray, start_m: np.ndarray,
               end_m: np.ndarray, speed_mps: float, geometry: GripperGeometry,
               tip_height_m: float = PUSH_HEIGHT_M) -> tuple[np.ndarray, np.ndarray, list[Leg]]:
    """A push every backend makes from `here_world`: the checked start and end (the points
    given, `checked_push`), and its legs, checked where they really run (the TCP with the
    fingertips `tip_height_m` above the table, `push_tcp_points`; `check_route`); a push of
    no length, or with the fingertips outside [PUSH_HEIGHT_M, MAX_PUSH_TIP_HEIGHT_M], is
    refused too. Raises SafetyError when refused."""
    _, start, end, _ = checked_push(envelope, start_m, end_m, speed_mps)
    check_push_height(tip_height_m)
    a, b = push_tcp_points(start, end, geometry, tip_height_m)
    if np.linalg.norm(b - a) < 1e-6:
        raise SafetyError("push_length", "push: start and end coincide")
    envelope.check_line_clear(a, b, "push")        # where the fingers really run
    legs = push_legs(here_world, a, b, speed_mps)
    check_route(envelope, legs, "push", geometry.stroke_m)
    return start, end, legs


def pick_route(envelope: SafetyEnvelope, here_world: np.ndarray, piece: str,
               grasp_m: np.ndarray, yaw_rad: float, opening_m: float,
               geometry: GripperGeometry) -> tuple[np.ndarray, list[Leg]]:
    """A pick every backend makes from `here_world`: the checked grasp point (`checked_pick`)
    and its legs (`check_route`); the fingers must open, to at most their stroke, at a finite
    yaw, and their open pads come down clear of the keep-out regions (the bin). Raises
    SafetyError when refused."""
    _, grasp = checked_pick(envelope, grasp_m)
    if not (math.isfinite(opening_m) and 0.0 < opening_m <= geometry.stroke_m):
        raise SafetyError("gripper_opening", f"pick {piece}: opening {opening_m} m outside "
                                             f"(0, {geometry.stroke_m:.3f}] m")
    if not math.isfinite(yaw_rad):
        raise SafetyError("tcp_box", f"pick {piece}: yaw {yaw_rad} is not finite")
    envelope.check_grasp_clear(grasp, np.array([math.cos(yaw_rad), math.sin(yaw_rad)]),
                               opening_m, f"pick {piece}")
    legs = pick_legs(here_world, piece, grasp, yaw_rad, opening_m)
    check_route(envelope, legs, f"pick {piece}", geometry.stroke_m)
    return grasp, legs


def place_route(envelope: SafetyEnvelope, here_world: np.ndarray, piece: str,
                cfg: CellConfig, geometry: GripperGeometry) -> tuple[np.ndarray, list[Leg]]:
    """A place every backend makes from `here_world`: the release point over the bin
    (`checked_place`) and its legs (`check_route`). Raises SafetyError when refused."""
    _, target = checked_place(envelope, cfg)
    legs = place_legs(here_world, piece, target, geometry.stroke_m)
    check_route(envelope, legs, f"place {piece}", geometry.stroke_m)
    return target, legs


def scan_joints(cfg: CellConfig) -> np.ndarray | None:
    """The joints of the scan pose the arm moves to (also home): its elbow-up solution, the
    same every time. An inverse kinematics seeded from wherever the arm is can land on another
    arm configuration when the wrist has wound a turn, and the joint move would sweep the arm
    round to it (out of the TCP box: `checked_joint_move`). None when the pose is out of
    reach."""
    target = np.linalg.inv(cfg.robot_base_pose()) @ cfg.scan_tcp_pose()
    tool = cfg.gripper_geometry().tcp_transform()
    seed = ur5.elbow_up(target, tool_offset=tool)
    return None if seed is None else ur5.ik(target, seed, tool_offset=tool)


@dataclass(frozen=True)
class JointLeg:
    """One joint move of a route: the joint target (rad) and the joint speed and acceleration
    it runs at (`checked_joint_move`), and the step's name."""

    q: np.ndarray
    speed_rad_s: float
    accel_rad_s2: float
    label: str


def scan_route(envelope: SafetyEnvelope, q_from: np.ndarray, q_scan: np.ndarray,
               base_pose: np.ndarray, tool_offset: np.ndarray, kind: str) -> list[JointLeg]:
    """The joint moves from `q_from` to the scan pose `q_scan` (`kind`: "scan" or "home").
    One when its TCP keeps in the box. When it would not, and the arm stands in another
    configuration (elbow down, after a push at the far edge of the workspace, whose joint move
    to the elbow-up scan pose swung the TCP 0.2 mm past the box: hybrid seven-e, reality seed
    2 at gap 0.2), first the TCP is lifted straight up to the scan pose's height in the
    configuration it is in, then the joint move runs from there. Raises SafetyError (the
    direct move's) when neither keeps in the box."""
    q0 = np.asarray(q_from, float)
    try:
        return [JointLeg(np.asarray(q_scan, float),
                         *checked_joint_move(envelope, q0, q_scan, base_pose, tool_offset, kind),
                         f"{kind}: joint move")]
    except SafetyError as direct:
        if direct.limit != "tcp_box" or q0.shape != (6,) or not np.all(np.isfinite(q0)):
            raise
        here = base_pose @ ur5.fk(q0, tool_offset=tool_offset)
        scan_z = float((base_pose @ ur5.fk(np.asarray(q_scan, float),
                                           tool_offset=tool_offset))[2, 3])
        if here[2, 3] >= scan_z - 1e-3:
            raise
        raised = here.copy()
        raised[2, 3] = scan_z
        q_up = ur5.ik(np.linalg.inv(base_pose) @ raised, q0, tool_offset=tool_offset)
        if q_up is None:
            raise
        try:
            up = checked_joint_move(envelope, q0, q_up, base_pose, tool_offset,
                                    f"{kind}: lift")
            over = checked_joint_move(envelope, q_up, q_scan, base_pose, tool_offset, kind)
        except SafetyError:
            raise direct from None
        return [JointLeg(q_up, *up, f"{kind}: lift"),
                JointLeg(np.asarray(q_scan, float), *over, f"{kind}: joint move")]


def checked_joint_move(envelope: SafetyEnvelope, q_from: np.ndarray, q_to: np.ndarray,
                       base_pose: np.ndarray, tool_offset: np.ndarray, what: str,
                       step_rad: float = 0.01) -> tuple[float, float]:
    """The joint speed and acceleration (rad/s, rad/s^2) to run a joint move at, after
    refusing it when its TCP would leave the box on the way. A joint move is no straight TCP
    line, so its path (the joints interpolated linearly, as the controller and the simulated
    arm move them) is sampled every `step_rad` of the largest joint's travel. The move runs at
    JOINT_SPEED_RAD_S and JOINT_ACCEL_RAD_S2 unless its TCP would then pass the envelope's
    `max_joint_tcp_speed_mps` somewhere on the path; then both are scaled down (speed by k,
    acceleration by k^2), which slows the same path uniformly in time: at full joint speed the
    TCP's steepest point then moves at the cap (the bound holds wherever the joints are still
    speeding up or slowing down). Raises SafetyError when refused."""
    q0, q1 = np.asarray(q_from, float), np.asarray(q_to, float)
    if q0.shape != (6,) or q1.shape != (6,) or not (np.all(np.isfinite(q0))
                                                    and np.all(np.isfinite(q1))):
        raise SafetyError("tcp_box", f"{what}: joint positions are not finite")
    span = float(np.max(np.abs(q1 - q0)))
    n = max(1, math.ceil(span / step_rad))
    points = np.array([(base_pose @ ur5.fk(q0 + (q1 - q0) * (k / n),
                                           tool_offset=tool_offset))[:3, 3]
                       for k in range(n + 1)])
    envelope.check_points(points, f"{what} (joint move)")
    if span < 1e-9:
        return JOINT_SPEED_RAD_S, JOINT_ACCEL_RAD_S2
    # TCP metres per radian of the largest joint's travel, at its steepest sample.
    m_per_rad = float(np.max(np.linalg.norm(np.diff(points, axis=0), axis=1))) / (span / n)
    k = min(1.0, envelope.max_joint_tcp_speed_mps / max(m_per_rad * JOINT_SPEED_RAD_S, 1e-12))
    return JOINT_SPEED_RAD_S * k, JOINT_ACCEL_RAD_S2 * k * k
