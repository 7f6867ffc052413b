"""Motion primitives of the simulated UR5 as non-blocking motions.

A `SimMotion` wraps a generator that sets the arm's motor targets for one physics step and
yields; `poll(n)` runs at most n physics steps (so a behaviour tree keeps ticking while the arm
moves), `run()` runs to the end, `cancel()` switches to a safe stop.

Control: every primitive keeps a kinematic joint reference q_ref (numpy DH model). Each step
the reference takes one Newton step towards the desired TCP pose at the end of the step
(J^-1 of the pose error, damped), and the pybullet motors get position target q_ref(now) and
velocity target (q_ref(next) - q_ref(now)) / dt, within the UR5 torque limits; the motors then
track the reference deadbeat while they have the torque, and the arm's inertia and limits act
in every contact.

Physics moves the pieces: the robot only touches them. A grasp that holds (both
finger pads touch the same piece) is completed with a fixed constraint TCP <-> piece at their
current relative pose; from then on the arm carries the piece through that constraint, and
`place` removes it. No piece pose is ever set.

The strike, push, pick and place primitives move through the legs of `paths.strike_legs`,
`push_legs`, `pick_legs` and `place_legs`, the same route the real cell sends and the dry run
times, and add what only the physics can tell: contacts along the line, the piece under the
fingers, a neighbour touched during the descent, whether the grasp holds.

Safety envelope checks are the caller's; primitives only refuse what they cannot execute
(unreachable poses, joint limits or joint speed limits, too short approach for a strike...).
A refused motion ends FAILED on its first poll without any physics step.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Generator
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import pybullet as p

from soma_bt.cell.base import MotionStatus
from soma_bt.cell.paths import (
    ANGULAR_ACCEL_RAD_S2,
    ANGULAR_SPEED_RAD_S,
    DEFAULT_TRANSIT,
    DESCENT_ACCEL_MPS2,
    DESCENT_SPEED_MPS,
    JOINT_ACCEL_RAD_S2,
    JOINT_SPEED_RAD_S,
    PICK_APPROACH_M,
    JointLeg,
    Leg,
    StrikePath,
    Transit,
    Trapezoid,
    down_rotation,
    into_the_table,
    linear_profile,
    pick_legs,
    place_legs,
    push_legs,
    rotation_along,
    strike_legs,
    too_fast_for_the_joints,
)
from soma_bt.cell.sim.robot import SimRobot, pybullet_pose, quat_from_matrix
from soma_bt.robot import ur5
from soma_bt.transforms import pose_of

Body = Generator[None, None, None]



RUNAWAY_TOL_RAD = 0.05
"""A failed motion's reference farther than this from the arm's joints is dropped (the motors
hold the arm where it is)."""


class MotionFailed(Exception):
    """Raised inside a motion body to end it FAILED with this message."""


class World(Protocol):
    """What the primitives need of the simulated world (`SimWorld` provides it)."""

    client: int
    dt_s: float
    sim_time_s: float

    @property
    def piece_ids(self) -> dict[str, int]: ...

    def step(self, n: int = 1) -> None: ...

    def piece_at_body(self, body_id: int) -> str | None: ...


def down_quat(yaw_rad: float) -> np.ndarray:
    """World quaternion [x, y, z, w] of the TCP pointing down (tool z = -world z) with the
    finger axis (tool x) at `yaw_rad` in the table plane."""
    return quat_from_matrix(down_rotation(yaw_rad))


def _dls(jac: np.ndarray, vec: np.ndarray, damping: float = 1e-6) -> np.ndarray:
    """Damped least-squares solution of jac @ x = vec."""
    return jac.T @ np.linalg.solve(jac @ jac.T + damping * np.eye(jac.shape[0]), vec)


class _Reference:
    """The kinematic joint reference of the arm and the motor commands derived from it."""

    def __init__(self, robot: SimRobot, dt_s: float) -> None:
        self.robot = robot
        self.dt = dt_s
        self.q = robot.commanded_q.copy()
        self.qd = robot.commanded_qd.copy()
        self.lo = np.asarray(robot.params.q_min_rad)
        self.hi = np.asarray(robot.params.q_max_rad)
        self.qd_max = np.asarray(robot.params.qd_max_rad_s)
        self.peak_qd_ratio = 0.0

    def tcp_base(self, q: np.ndarray | None = None) -> np.ndarray:
        """4x4 base-frame TCP pose of q (default: the reference)."""
        return ur5.fk(self.q if q is None else q, self.robot.params, self.robot.tcp_offset)

    def tcp_world(self) -> np.ndarray:
        """4x4 world TCP pose of the reference."""
        return self.robot.base_pose @ self.tcp_base()

    def newton(self, q: np.ndarray, target_base: np.ndarray) -> np.ndarray:
        """One damped Newton step from q towards a base-frame TCP pose."""
        pose, jac = ur5.fk_jacobian(q, self.robot.params, self.robot.tcp_offset)
        return q + _dls(jac, ur5.pose_error(target_base, pose))

    def command(self, q_next: np.ndarray, command: bool = True) -> None:
        """Advance the reference to q_next (end of the coming step) and command the motors:
        position q_ref(now), velocity (q_next - q_ref(now)) / dt."""
        if np.any(q_next < self.lo - 1e-6) or np.any(q_next > self.hi + 1e-6):
            i = int(np.argmax(np.maximum(self.lo - q_next, q_next - self.hi)))
            raise MotionFailed(f"joint {i + 1} would leave its limit "
                               f"[{self.lo[i]:.3f}, {self.hi[i]:.3f}] rad")
        qd = (q_next - self.q) / self.dt
        self.peak_qd_ratio = max(self.peak_qd_ratio, float(np.max(np.abs(qd) / self.qd_max)))
        if command:
            self.robot.command_joints(self.q, qd)
        self.q, self.qd = q_next, qd

    def track_world(self, target_world: np.ndarray, command: bool = True) -> None:
        """Follow a world TCP pose reached at the end of the coming step."""
        self.command(self.newton(self.q, self.robot.world_to_base(target_world)), command)

    def hold(self) -> None:
        """Command the motors to hold the reference at rest."""
        self.qd = np.zeros(6)
        self.robot.command_joints(self.q, self.qd)


class SimMotion:
    """One running motion: call `poll(max_steps)` until it is no longer RUNNING.

    `.error` says why it FAILED; `.result` holds what the primitive measured; `.log` lists
    TCP samples (sim time s, world position (3,)); `.robot_time_s` is the simulated time spent.
    """

    def __init__(self, world: World, robot: SimRobot, name: str,
                 body: Callable[[SimMotion], Body], stop_accel_mps2: float = 1.0,
                 stop_angular_accel_rad_s2: float = 4.0) -> None:
        self.world = world
        self.robot = robot
        self.name = name
        self.status = MotionStatus.RUNNING
        self.error: str | None = None
        self.result: dict[str, Any] = {}
        self.step: str | None = None        # the route leg running now (`paths.Leg.label`)
        self.robot_time_s = 0.0
        self.log: list[tuple[float, np.ndarray]] = []
        self.steps = 0                      # physics steps so far
        self.stop_accel_mps2 = stop_accel_mps2
        self.stop_angular_accel_rad_s2 = stop_angular_accel_rad_s2
        self.ref = _Reference(robot, world.dt_s)
        self.tcp_pos = robot.tcp_pose()[0]
        self.tcp_vel = np.zeros(3)
        self._body_factory = body
        self._gen: Body | None = None
        self._pending_error: str | None = None
        self._stopping = False

    # --- driving --------------------------------------------------------------------------
    def poll(self, max_steps: int = 1) -> MotionStatus:
        """Run at most `max_steps` physics steps of the motion; returns the status."""
        if self._gen is None and self.status is MotionStatus.RUNNING:
            self.ref = _Reference(self.robot, self.world.dt_s)
            self._gen = self._body_factory(self)
        for _ in range(max_steps):
            if self.status is not MotionStatus.RUNNING:
                break
            try:
                next(self._gen)
            except StopIteration:
                self._finish(None)
                break
            except MotionFailed as exc:
                if self._moving() and not self._stopping:
                    self._pending_error = str(exc)
                    self._gen = self._stop_body()
                    continue
                self._finish(str(exc))
                break
            except Exception as exc:
                self._finish(f"{type(exc).__name__}: {exc}")
                self.ref.hold()
                raise
            self.world.step(1)
            self.steps += 1
            self.robot_time_s += self.world.dt_s
            state = p.getLinkState(self.robot.body_id, self.robot.tcp_link,
                                   computeLinkVelocity=1, computeForwardKinematics=1,
                                   physicsClientId=self.world.client)
            self.tcp_pos, self.tcp_vel = np.asarray(state[4]), np.asarray(state[6])
            self.log.append((self.world.sim_time_s, self.tcp_pos))
        return self.status

    def run(self, timeout_s: float = 120.0) -> MotionStatus:
        """Block until the motion ends (cancelling it after `timeout_s` of robot time)."""
        chunk = 240
        while self.poll(chunk) is MotionStatus.RUNNING:
            if self.robot_time_s > timeout_s and self._pending_error is None:
                self.cancel(f"timeout after {timeout_s:.1f} s")
        return self.status

    def cancel(self, reason: str = "cancelled") -> None:
        """Stop safely: decelerate the TCP to rest within the acceleration cap, hold there;
        the motion then ends FAILED with `reason` as its error."""
        if self.status is not MotionStatus.RUNNING or self._pending_error is not None:
            return
        self._pending_error = reason
        if self._gen is None:
            self.ref = _Reference(self.robot, self.world.dt_s)
        else:
            self._gen.close()
        self._gen = self._stop_body()

    @property
    def done(self) -> bool:
        """True once the motion has SUCCEEDED or FAILED."""
        return self.status is not MotionStatus.RUNNING

    def _moving(self) -> bool:
        return bool(np.max(np.abs(self.ref.qd)) > 1e-6)

    def _finish(self, error: str | None) -> None:
        error = self._pending_error if self._pending_error is not None else error
        if error is not None:
            self._hold_where_the_arm_is()
        self.error = error
        self.status = MotionStatus.FAILED if error is not None else MotionStatus.SUCCEEDED
        self.step = None
        self.result["robot_time_s"] = self.robot_time_s

    def _hold_where_the_arm_is(self) -> None:
        """A failed motion leaves the motors holding the arm where it is. A reference that
        ran away from the arm (a Newton step through a singularity, then a joint limit, even
        while stopping) would otherwise stay the motors' target: the arm would drive there
        after the motion ended (below the table, out of the safety box) and the next motion
        would start from it."""
        ref = getattr(self, "ref", None)
        q = self.robot.joint_positions()
        if ref is None or not np.all(np.isfinite(q)) or \
                float(np.max(np.abs(q - ref.q))) <= RUNAWAY_TOL_RAD:
            return
        ref.q = np.asarray(q, float).copy()
        ref.hold()

    def _stop_body(self) -> Body:
        self._stopping = True
        yield from decelerate(self, self.stop_accel_mps2, self.stop_angular_accel_rad_s2)
        yield from settle_arm(self)

    # --- sensing helpers for bodies ---------------------------------------------------------
    def piece_contacts(self, links: tuple[int, ...] | None = None) -> dict[str, set[int]]:
        """Pieces the robot touches now: letter -> robot link ids in contact (optionally only
        the given links)."""
        out: dict[str, set[int]] = {}
        pieces = {b: k for k, b in self.world.piece_ids.items()}
        for c in p.getContactPoints(bodyA=self.robot.body_id,
                                    physicsClientId=self.world.client):
            letter = pieces.get(c[2])
            if letter is not None and (links is None or c[3] in links):
                out.setdefault(letter, set()).add(c[3])
        return out


# ----------------------------------------------------------------------------------------
# Building blocks (generators yielding once per physics step)


def decelerate(m: SimMotion, accel_mps2: float, angular_accel_rad_s2: float) -> Body:
    """Bring the reference TCP twist linearly to zero within the acceleration caps."""
    ref = m.ref
    jac = ur5.jacobian(ref.q, m.robot.params, m.robot.tcp_offset)
    twist = jac @ ref.qd  # base frame
    t_stop = max(np.linalg.norm(twist[:3]) / accel_mps2,
                 np.linalg.norm(twist[3:]) / angular_accel_rad_s2)
    n = math.ceil(t_stop / ref.dt)
    for k in range(1, n + 1):
        factor = 1.0 - k / n
        jac = ur5.jacobian(ref.q, m.robot.params, m.robot.tcp_offset)
        ref.command(ref.q + _dls(jac, twist * factor) * ref.dt)
        yield
    ref.hold()


def settle_arm(m: SimMotion, max_time_s: float = 0.5, tol_rad_s: float = 0.01) -> Body:
    """Hold the reference until the arm's joints are at rest (or the time runs out)."""
    m.ref.hold()
    for _ in range(max(1, int(max_time_s / m.ref.dt))):
        yield
        if np.max(np.abs(m.robot.joint_velocities())) < tol_rad_s:
            return


def hold(m: SimMotion, time_s: float) -> Body:
    """Hold the reference for a while."""
    m.ref.hold()
    for _ in range(int(round(time_s / m.ref.dt))):
        yield


def linear(m: SimMotion, target_world: np.ndarray, speed_mps: float, accel_mps2: float,
           angular_speed_rad_s: float = ANGULAR_SPEED_RAD_S,
           angular_accel_rad_s2: float = ANGULAR_ACCEL_RAD_S2,
           stop_when: Callable[[], bool] | None = None) -> Generator[None, None, bool]:
    """Straight TCP line from the reference pose to a world pose, trapezoidal profile,
    orientation slerped. Returns True if `stop_when` ended it early (the arm still moves)."""
    ref = m.ref
    start = ref.tcp_world()
    p0, r0 = start[:3, 3], start[:3, :3]
    dp = target_world[:3, 3] - p0
    phi = ur5.rotation_error(target_world[:3, :3], r0)
    profile = linear_profile(start, target_world, speed_mps, accel_mps2, angular_speed_rad_s,
                             angular_accel_rad_s2)
    if profile is None:
        return False
    n = max(1, math.ceil(profile.duration / ref.dt))
    goal = np.eye(4)
    for k in range(1, n + 1):
        u, _ = profile.at(k * ref.dt)
        goal[:3, :3] = ur5.rotation_exp(u * phi) @ r0
        goal[:3, 3] = p0 + u * dp
        ref.track_world(goal)
        yield
        if stop_when is not None and stop_when():
            return True
    ref.hold()
    return False


def follow(m: SimMotion, leg: Leg,
           stop_when: Callable[[], bool] | None = None) -> Generator[None, None, bool]:
    """One arm leg of a shared route (`paths.Leg`) as a `linear` move (`m.step` names it)."""
    assert leg.pose is not None, f"{leg.label} is a finger move"
    m.step = leg.label
    return (yield from linear(m, leg.pose, leg.speed_mps, leg.accel_mps2,
                              leg.angular_speed_rad_s, leg.angular_accel_rad_s2, stop_when))


def joint_move(m: SimMotion, q_goal: np.ndarray, speed_rad_s: float,
               accel_rad_s2: float) -> Body:
    """Synchronised joint-space trapezoidal move of the reference to q_goal."""
    ref = m.ref
    q0 = ref.q.copy()
    delta = np.asarray(q_goal, float) - q0
    span = float(np.max(np.abs(delta)))
    if span < 1e-9:
        ref.hold()
        return
    profile = Trapezoid(span, speed_rad_s, accel_rad_s2)
    n = max(1, math.ceil(profile.duration / ref.dt))
    for k in range(1, n + 1):
        s, _ = profile.at(k * ref.dt)
        ref.command(q0 + delta * (s / span))
        yield
    ref.hold()


def wait_gripper(m: SimMotion, max_time_s: float = 1.0, min_time_s: float = 0.05) -> Body:
    """Hold the arm while the fingers move; ends when they have stopped."""
    m.ref.hold()
    still = 0
    for k in range(int(max_time_s / m.ref.dt)):
        yield
        if np.max(np.abs(m.robot.finger_velocities())) < 2e-3:
            still += 1
        else:
            still = 0
        if still >= 4 and (k + 1) * m.ref.dt >= min_time_s:
            return


def close_on(m: SimMotion, target: str, force_n: float | None,
             max_time_s: float | None = None) -> Body:
    """Close the fingers at the grasp speed (`GripperGeometry.grasp_speed_mps`, force limit
    `force_n`) until both pads touch `target` (then the fingers stop there: the pads press no
    harder than needed, which keeps pybullet's contacts between light pieces and strong
    motors stable) or they stall, within `max_time_s` (default: time to close from fully open,
    and half a second). A pad that springs off the piece as they stop (a bounce: seen on a P
    standing on its edges, held by one pad 1 mm away) closes on again, as a real gripper keeps
    squeezing."""
    robot = m.robot
    speed = robot.gripper.grasp_speed_mps
    if max_time_s is None:
        max_time_s = robot.gripper.finger_travel_m / speed + 0.5
    robot.command_gripper(0.0, force_n, speed)
    m.ref.hold()
    still = 0
    steps = int(max_time_s / m.ref.dt)
    while steps > 0:
        yield
        steps -= 1
        if _both_pads_touch(m, target):
            robot.hold_fingers(force_n)
            for _ in range(4):
                yield
            steps -= 4
            if _both_pads_touch(m, target):
                return
            robot.command_gripper(0.0, force_n, speed)
            continue
        still = still + 1 if np.max(np.abs(robot.finger_velocities())) < 2e-3 else 0
        if still >= 6:
            return


def _both_pads_touch(m: SimMotion, target: str) -> bool:
    left, right = (m.piece_contacts((link,)) for link in m.robot.finger_link_ids)
    return target in left and target in right


def _xyz(point: np.ndarray | tuple, z: float | None = None) -> np.ndarray:
    v = np.asarray(point, float).reshape(-1)
    if v.shape[0] == 2:
        return np.array([v[0], v[1], 0.0 if z is None else z])
    out = v[:3].copy()
    if z is not None:
        out[2] = z
    return out


# ----------------------------------------------------------------------------------------
# Primitives


def move_linear(world: World, robot: SimRobot, pos: np.ndarray, quat: np.ndarray,
                speed_mps: float = 0.1, accel_mps2: float = 0.5,
                angular_speed_rad_s: float = ANGULAR_SPEED_RAD_S,
                angular_accel_rad_s2: float = ANGULAR_ACCEL_RAD_S2
                ) -> SimMotion:
    """Straight TCP line to a world pose (position (3,), quaternion xyzw) with a trapezoidal
    speed profile; orientation slerped along the way."""
    target = pybullet_pose(pos, quat)

    def body(m: SimMotion) -> Body:
        if robot.ik_tcp(target[:3, 3], quat, m.ref.q) is None:
            raise MotionFailed(f"move_linear: target {np.round(target[:3, 3], 4).tolist()} "
                               "is unreachable")
        yield from linear(m, target, speed_mps, accel_mps2, angular_speed_rad_s,
                          angular_accel_rad_s2)
        yield from settle_arm(m, 0.2)

    return SimMotion(world, robot, "move_linear", body, accel_mps2, angular_accel_rad_s2)


def move_joints(world: World, robot: SimRobot, q: np.ndarray,
                speed_rad_s: float = JOINT_SPEED_RAD_S,
                accel_rad_s2: float = JOINT_ACCEL_RAD_S2,
                label: str = "joint move") -> SimMotion:
    """Synchronised joint-space move (home / scan poses); `label` names its one step."""
    return move_joint_legs(world, robot, [JointLeg(np.asarray(q, float), speed_rad_s,
                                                   accel_rad_s2, label)])


def move_joint_legs(world: World, robot: SimRobot, legs: list[JointLeg]) -> SimMotion:
    """Synchronised joint-space moves one after the other (`paths.scan_route`), each its own
    step; the arm settles at the end."""
    def body(m: SimMotion) -> Body:
        lo, hi = m.ref.lo, m.ref.hi
        goals = [np.asarray(leg.q, float) for leg in legs]
        for q_goal in goals:
            if q_goal.shape != (6,) or np.any(q_goal < lo) or np.any(q_goal > hi):
                raise MotionFailed(f"move_joints: target {np.round(q_goal, 3).tolist()} is "
                                   "outside the joint limits")
        for leg, q_goal in zip(legs, goals, strict=True):
            m.step = leg.label
            yield from joint_move(m, q_goal, min(leg.speed_rad_s, float(np.min(m.ref.qd_max))),
                                  leg.accel_rad_s2)
        yield from settle_arm(m, 0.2)

    return SimMotion(world, robot, "move_joints", body, 2.0)


@dataclass(frozen=True)
class StrikePlan:
    """A checked strike: TCP start, contact and end points (world), tool rotation, profile."""

    start_m: np.ndarray
    contact_m: np.ndarray
    end_m: np.ndarray
    direction: np.ndarray
    rotation: np.ndarray
    profile: Trapezoid
    q_start: np.ndarray
    peak_joint_speed_ratio: float


STRIKE_MARGIN_M = 0.02
"""The commanded speed is reached at least this far before the contact point."""


def plan_strike(robot: SimRobot, contact_point: np.ndarray, direction: np.ndarray,
                speed_mps: float, accel_mps2: float, approach_m: float,
                follow_through_m: float, dt_s: float,
                q_seed: np.ndarray | None = None) -> StrikePlan | str:
    """Check a strike and plan it; returns the plan or the reason it cannot be executed.

    The TCP moves along the straight line through `contact_point` in `direction`
    (horizontal), from `approach_m` before it to `follow_through_m` after it, at `speed_mps`
    from at least STRIKE_MARGIN_M before the contact point, accelerating and stopping at
    `accel_mps2`. The joint speeds of the whole line are checked against the UR5 limits.
    """
    c = _xyz(contact_point)
    u = np.asarray(direction, float).reshape(-1)[:3]
    if u.shape[0] == 2:
        u = np.append(u, 0.0)
    if np.linalg.norm(u[:2]) < 1e-9 or abs(u[2]) > 1e-6 * np.linalg.norm(u):
        return f"strike: direction {np.round(u, 4).tolist()} must be horizontal"
    u = u / np.linalg.norm(u)
    if speed_mps <= 0 or accel_mps2 <= 0:
        return "strike: speed and acceleration must be positive"
    low = into_the_table("strike", float(c[2]), robot.gripper)
    if low is not None:
        return low
    d_acc = speed_mps**2 / (2 * accel_mps2)
    if d_acc > approach_m - STRIKE_MARGIN_M:
        return (f"strike: reaching {speed_mps:.3f} m/s at {accel_mps2:.2f} m/s^2 takes "
                f"{d_acc:.3f} m; the approach {approach_m:.3f} m must be at least "
                f"{d_acc + STRIKE_MARGIN_M:.3f} m")
    if d_acc > follow_through_m:
        return (f"strike: stopping from {speed_mps:.3f} m/s at {accel_mps2:.2f} m/s^2 takes "
                f"{d_acc:.3f} m, more than the follow-through {follow_through_m:.3f} m")
    seed = robot.commanded_q if q_seed is None else np.asarray(q_seed, float)
    rot = rotation_along(u, robot.fk_tcp_world(seed))
    start, end = c - approach_m * u, c + follow_through_m * u
    quat = quat_from_matrix(rot)
    q_start = robot.ik_tcp(start, quat, seed)
    if q_start is None or robot.ik_tcp(end, quat, q_start) is None:
        return "strike: the start or the end of the strike line is unreachable"
    profile = Trapezoid(approach_m + follow_through_m, speed_mps, accel_mps2)
    # Kinematic roll-out of the line: joint speeds and limits.
    ref = _Reference(robot, dt_s)
    ref.q, ref.qd = q_start.copy(), np.zeros(6)
    goal = pose_of(start, rot)
    n = math.ceil(profile.duration / dt_s)
    try:
        for k in range(1, n + 1):
            goal[:3, 3] = start + profile.at(k * dt_s)[0] * u
            ref.track_world(goal, command=False)
    except MotionFailed as exc:
        return f"strike: {exc}"
    too_fast = too_fast_for_the_joints(speed_mps, u, ref.peak_qd_ratio)
    if too_fast is not None:
        return too_fast
    return StrikePlan(start, c, end, u, rot, profile, q_start, ref.peak_qd_ratio)


def strike(world: World, robot: SimRobot, contact_point: np.ndarray, direction: np.ndarray,
           speed_mps: float, accel_mps2: float, approach_m: float, follow_through_m: float,
           retract_m: float, transit: Transit = DEFAULT_TRANSIT) -> SimMotion:
    """Scatter strike with the closed gripper (fingers down, finger axis along the strike):
    transit to the start of the line, accelerate over the approach, cross `contact_point` at
    `speed_mps`, stop within the follow-through, retract upward by `retract_m`. The line's
    lengths depend on the speed: `paths.strike_route` gives them (`StrikePath`).

    `contact_point` is a point of the TCP path (its z is the TCP height). `.result`:
    contact (bool), contact_piece, contact_speed_mps (TCP speed just before the first contact
    with any piece), contact_speed_after_mps, contact_time_s, commanded_speed_mps,
    peak_joint_speed_ratio."""
    def body(m: SimMotion) -> Body:
        plan = plan_strike(robot, contact_point, direction, speed_mps, accel_mps2, approach_m,
                           follow_through_m, world.dt_s, m.ref.q)
        if isinstance(plan, str):
            raise MotionFailed(plan)
        m.result.update(contact=False, contact_piece=None, contact_speed_mps=None,
                        commanded_speed_mps=speed_mps,
                        peak_joint_speed_ratio=plan.peak_joint_speed_ratio)
        path = StrikePath(plan.contact_m, plan.direction, speed_mps, accel_mps2, approach_m,
                          follow_through_m, retract_m)
        close, *approach, ready, line, retract = strike_legs(m.ref.tcp_world(), path,
                                                             plan.rotation, transit)
        robot.command_gripper(close.opening_m)     # the fingers close during the transit
        yield from _transit_legs(m, approach)
        if robot.gripper_opening() > 1e-3:
            m.step = ready.label
            yield from wait_gripper(m)
        yield from settle_arm(m, 0.3, 0.005)
        m.step = line.label
        ref = m.ref
        pieces = {b: k for k, b in world.piece_ids.items()}
        goal = pose_of(plan.start_m, plan.rotation)
        n = math.ceil(plan.profile.duration / ref.dt)
        speed_before = float(np.linalg.norm(m.tcp_vel))
        for k in range(1, n + 1):
            goal[:3, 3] = plan.start_m + plan.profile.at(k * ref.dt)[0] * plan.direction
            ref.track_world(goal)
            speed_before = float(np.linalg.norm(m.tcp_vel))
            yield
            if not m.result["contact"]:
                touched = first_piece_touched(world.client, robot.body_id, pieces)
                if touched:
                    m.result.update(contact=True, contact_piece=touched,
                                    contact_speed_mps=speed_before,
                                    contact_speed_after_mps=float(np.linalg.norm(m.tcp_vel)),
                                    contact_time_s=world.sim_time_s,
                                    contact_tcp_m=m.tcp_pos.copy())
        ref.hold()                                 # the line ends at line.pose
        yield from follow(m, retract)
        yield from settle_arm(m, 0.2)

    return SimMotion(world, robot, "strike", body, accel_mps2)


def first_piece_touched(client: int, robot_body: int, pieces: dict[int, str]) -> str | None:
    """The piece (letter, by body id in `pieces`) the robot touches deepest now, or None. On the
    step of a strike's first contact the deepest was reached first: a fast strike (1 m/s is
    4 mm per 240 Hz step) can reach two pieces within one step."""
    depth: dict[str, float] = {}
    for c in p.getContactPoints(bodyA=robot_body, physicsClientId=client):
        letter = pieces.get(c[2])
        if letter is not None:
            depth[letter] = min(depth.get(letter, math.inf), float(c[8]))
    return min(depth, key=lambda k: (depth[k], k)) if depth else None


def _reachable(m: SimMotion, target_world: np.ndarray) -> None:
    """Refuse the motion when the arm cannot reach `target_world` (4x4)."""
    if m.robot.ik_tcp(target_world[:3, 3], quat_from_matrix(target_world[:3, :3]),
                      m.ref.q) is None:
        raise MotionFailed(f"{m.name}: pose {np.round(target_world[:3, 3], 4).tolist()} "
                           "is unreachable")


def _transit_legs(m: SimMotion, legs: list[Leg]) -> Body:
    """A route's transit legs, refused first when their end is out of reach."""
    _reachable(m, legs[-1].pose)
    for leg in legs:
        yield from follow(m, leg)


def push(world: World, robot: SimRobot, start: np.ndarray, end: np.ndarray,
         speed_mps: float = 0.05, accel_mps2: float = 0.5, height_m: float = 0.003,
         transit: Transit = DEFAULT_TRANSIT) -> SimMotion:
    """Push with the closed gripper: lower it at `start` (x, y) until the fingertips are
    `height_m` above the table (the TCP is `tcp_above_tip_m` higher), move slowly along the
    segment to `end`, lift. `.result["touched"]`: letters of the pieces touched."""
    tcp_z = height_m + robot.gripper.tcp_above_tip_m
    a, b = _xyz(start, tcp_z), _xyz(end, tcp_z)

    def body(m: SimMotion) -> Body:
        if height_m < 0.001:
            raise MotionFailed(f"push: fingertip height {height_m:.4f} m is below the "
                               "minimum 0.001 m above the table")
        if np.linalg.norm(b - a) < 1e-6:
            raise MotionFailed("push: start and end coincide")
        close, *approach, ready, line, lift = push_legs(m.ref.tcp_world(), a, b, speed_mps,
                                                        accel_mps2, transit)
        if robot.ik_tcp(b, quat_from_matrix(line.pose[:3, :3]), m.ref.q) is None:
            raise MotionFailed(f"push: end {np.round(b, 4).tolist()} is unreachable")
        touched: set[str] = set()
        robot.command_gripper(close.opening_m)     # the fingers close during the transit
        yield from _transit_legs(m, approach)
        if robot.gripper_opening() > 1e-3:
            m.step = ready.label
            yield from wait_gripper(m)

        def record() -> bool:
            touched.update(m.piece_contacts())
            return False

        yield from follow(m, line, stop_when=record)
        m.result["touched"] = sorted(touched)
        yield from follow(m, lift)
        yield from settle_arm(m, 0.2)

    return SimMotion(world, robot, "push", body, accel_mps2)


def _target_under(world: World, tcp_world: np.ndarray, radius_m: float = 0.012) -> int | None:
    """Body id of the piece between the fingers: the first piece hit by vertical rays from
    the TCP down to just under the table, the ray through the TCP first, then rings of rays
    out to `radius_m` (nearest ring first, most hits within it). A grasp centred on a piece's
    centre of mass may sit over a joint between its cubes or a concave corner (a T's, an
    L's): the piece is still between the fingers."""
    origin = tcp_world[:3, 3]
    rings = [[(0.0, 0.0)]] + [
        [(r * math.cos(a), r * math.sin(a)) for a in np.linspace(0, 2 * math.pi, 12,
                                                                   endpoint=False)]
        for r in np.linspace(radius_m / 3, radius_m, 3)]
    starts, ends = [], []
    for ring in rings:
        for dx, dy in ring:
            starts.append([origin[0] + dx, origin[1] + dy, origin[2]])
            ends.append([origin[0] + dx, origin[1] + dy, -0.005])
    hits = p.rayTestBatch(starts, ends, physicsClientId=world.client)
    k = 0
    for ring in rings:
        bodies = [int(h[0]) for h in hits[k:k + len(ring)]
                  if h[0] >= 0 and world.piece_at_body(int(h[0])) is not None]
        k += len(ring)
        if bodies:
            return max(set(bodies), key=bodies.count)
    return None


def pick(world: World, robot: SimRobot, grasp_pos: np.ndarray, grasp_yaw_rad: float,
         opening_m: float, force_n: float | None = None, approach_m: float = PICK_APPROACH_M,
         descent_speed_mps: float = DESCENT_SPEED_MPS,
         descent_accel_mps2: float = DESCENT_ACCEL_MPS2,
         transit: Transit = DEFAULT_TRANSIT,
         on_grasp: Callable[[SimMotion], None] | None = None,
         piece: str = "the piece") -> SimMotion:
    """Pick the piece under `grasp_pos` (TCP position at the grasp, world): approach above,
    open to `opening_m`, descend, close with `force_n`, lift.

    The target is the piece between the fingers at the start of the descent (`_target_under`:
    the piece below the TCP or within 12 mm of it). If a finger
    or the gripper touches any other piece during the descent, the arm stops, lifts and the
    motion FAILS naming that neighbour. After closing, the grasp holds only if both finger
    pads touch the target (and no finger touches another piece): then a fixed constraint
    TCP <-> piece is created at their current relative pose (physics carries the piece; no
    teleport). Otherwise the gripper opens, lifts and the motion FAILS.

    `.result`: piece, grasp_time_s (sim time when the fingers closed), table_at_grasp (the
    world's `blocks()` at that moment when the world has it). `on_grasp(motion)` is called at
    that moment too. `piece` (the planned one) names the steps.
    """
    g = _xyz(grasp_pos)

    def body(m: SimMotion) -> Body:
        low = into_the_table("pick", float(g[2]), robot.gripper)
        if low is not None:
            raise MotionFailed(low)
        if robot.held_piece is not None:
            raise MotionFailed(f"pick: already holding {robot.held_piece}")
        if not 0.0 < opening_m <= robot.gripper.stroke_m:
            raise MotionFailed(f"pick: opening {opening_m:.4f} m outside (0, "
                               f"{robot.gripper.stroke_m:.3f}] m")
        open_, *approach, ready, descend, close, lift = pick_legs(
            m.ref.tcp_world(), piece, g, grasp_yaw_rad, opening_m, approach_m,
            descent_speed_mps, descent_accel_mps2, transit)
        if robot.ik_tcp(g, quat_from_matrix(descend.pose[:3, :3]), m.ref.q) is None:
            raise MotionFailed(f"pick: grasp {np.round(g, 4).tolist()} is unreachable")
        robot.command_gripper(open_.opening_m)     # the fingers open during the transit
        yield from _transit_legs(m, approach)
        m.step = ready.label
        yield from wait_gripper(m, 1.0)
        target_body = _target_under(world, m.ref.tcp_world())
        target = None if target_body is None else world.piece_at_body(target_body)
        if target is None:
            raise MotionFailed(f"pick: no piece under the grasp point "
                               f"{np.round(g[:2], 4).tolist()}")
        m.result["target"] = target
        neighbour: list[str] = []

        def touches_neighbour() -> bool:
            others = sorted(k for k in m.piece_contacts() if k != target)
            neighbour.extend(others)
            return bool(others)

        stopped = yield from follow(m, descend, stop_when=touches_neighbour)
        if stopped:
            yield from decelerate(m, 2.0, 8.0)
            yield from follow(m, lift)
            yield from settle_arm(m, 0.2)
            raise MotionFailed(f"pick {target}: the gripper touched neighbour "
                               f"{', '.join(sorted(set(neighbour)))} during the descent; "
                               "lifted, nothing grasped")
        yield from settle_arm(m, 0.2, 0.005)
        m.step = close.label
        yield from close_on(m, target, force_n)
        left, right = (set(m.piece_contacts((link,))) for link in robot.finger_link_ids)
        if left == {target} and right == {target}:
            robot.attach(world.piece_ids[target], target)
            m.result.update(piece=target, grasp_time_s=world.sim_time_s)
            blocks = getattr(world, "blocks", None)
            if callable(blocks):
                m.result["table_at_grasp"] = blocks()
            if on_grasp is not None:
                on_grasp(m)
            yield from follow(m, lift)
            yield from settle_arm(m, 0.2)
            return
        robot.command_gripper(opening_m)
        yield from wait_gripper(m, 0.5)
        yield from follow(m, lift)
        yield from settle_arm(m, 0.2)

        def names(s: set[str]) -> str:
            return ", ".join(sorted(s)) or "nothing"

        raise MotionFailed(f"pick {target}: after closing the fingers touch "
                           f"left: {names(left)}, right: {names(right)}; no grasp")

    return SimMotion(world, robot, "pick", body, descent_accel_mps2)


def place(world: World, robot: SimRobot, place_pos: np.ndarray,
          transit: Transit = DEFAULT_TRANSIT, release_opening_m: float | None = None
          ) -> SimMotion:
    """Carry the held piece to `place_pos` (TCP position at release, world; e.g. above the bin
    floor) via the transit height, lower, release (remove the constraint, open), lift.
    `.result["piece"]`: the letter placed."""
    target_pos = _xyz(place_pos)

    def body(m: SimMotion) -> Body:
        letter = robot.held_piece
        if letter is None:
            raise MotionFailed("place: nothing is held")
        *approach, release, lift = place_legs(m.ref.tcp_world(), letter, target_pos,
                                              robot.gripper.stroke_m, transit)
        yield from _transit_legs(m, approach)
        m.step = release.label
        yield from settle_arm(m, 0.2, 0.01)
        robot.release()
        # By default the fingers open 2 cm wider than the piece they held, not to the stroke:
        # less finger travel beside pieces already in the bin.
        opening = robot.gripper_opening() + 0.02 if release_opening_m is None \
            else release_opening_m
        robot.command_gripper(min(opening, release.opening_m))
        yield from wait_gripper(m, 0.5)
        m.result["piece"] = letter
        yield from follow(m, lift)
        yield from settle_arm(m, 0.2)

    return SimMotion(world, robot, "place", body, transit.accel_mps2)
