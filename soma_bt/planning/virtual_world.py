"""The planners' model of the table: the perceived pieces, their footprints, and the virtual
world — a pybullet `SimWorld` built from what the camera saw and the *estimated* physical
parameters, with the same UR5 and gripper as the cell, in which scatter strikes are rolled out.

No ground truth enters here: pieces come from a vision `Scene`, parameters from the
caller (an estimate or a parameter file), never from the simulated reality.

Rollouts. A `VirtualWorld` is built once per decision from a `WorldSpec`; every rollout starts
in an emptied pybullet client (`resetSimulation`: a new dynamics world, so it steps as in a
fresh client) with the pieces at their settled perceived poses (never moved by hand while
simulating) and the arm at the start of the strike. (Re-creating only the bodies in the same
dynamics world is not enough: Bullet keeps contact and solver caches across steps, and such a
rollout depends on the ones before it; pybullet's saveState/restoreState is not bit-identical
either.) Three ways to drive the strike:

- ``"full"``: the cell's own `motion.strike` primitive from the home pose (transit, settle,
  line, retract) — the reference, slow (about 3 s of simulated transit before the line).
- ``"line"`` (default for planning): the arm starts at rest at the start of the strike line
  (the pose `plan_strike` returns) and follows exactly the primitive's line: the same
  trapezoidal profile, the same per-step Newton tracking of the kinematic reference and the
  same motor commands, then the same vertical retract. The only approximation is that the arm
  starts perfectly at rest instead of after the primitive's 0.3 s settle (residual joint
  speeds below 0.005 rad/s).
- ``"near"``: the arm starts 1 cm before the contact point already at the commanded speed
  (joint velocities J^-1 v); skips the acceleration, about 30 % fewer steps. It neglects the
  tracking transient of the acceleration phase. `tests/test_planning_virtual_world.py`
  validates both against ``"full"``.

Pushes (`VirtualWorld.rollout_push`) run the cell's own `motion.push` primitive (the same
line at the push speed and acceleration, the same tracking and motor commands) with the arm
starting at rest `PUSH_APPROACH_M` above the push start (default: at it) instead of after the
transit from the scan pose and the descent; the lift after the line is as high (none by
default: the pieces are at rest by then). The start must be clear of every piece (the closed
pads, and the body over cubes taller than the pads), so the skipped transit and descent touch
nothing; a push starting on a piece of the world is refused (`gripper_meets`).

Every rollout ends when all pieces are at rest (checked every 4 steps after the line, twice in
a row) or after `max_time_s`. pybullet DIRECT is deterministic: the same rollout of the same
`WorldSpec` gives the same result in any process and in any order.
"""

from __future__ import annotations

import hashlib
import math
import pickle
import time
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any

import numpy as np
import pybullet as p

from soma_bt.cell.config import CellConfig
from soma_bt.cell.paths import (
    PUSH_ACCEL_MPS2,
    PUSH_HEIGHT_M,
    StrikePath,
    check_push_height,
    checked_push,
    checked_strike,
    nearest_symmetric_yaw,
    strike_path,
)
from soma_bt.cell.safety import SafetyEnvelope, SafetyError
from soma_bt.cell.sim import motion
from soma_bt.cell.sim.robot import SimRobot, quat_from_matrix
from soma_bt.cell.sim.world import SimWorld
from soma_bt.footprints import convex_hull_xy, polygons_overlap, rectangle_xy
from soma_bt.physics.params import PhysicalParams
from soma_bt.robot import ur5
from soma_bt.robot.gripper import GripperGeometry
from soma_bt.robot.ur5 import UR5Params
from soma_bt.soma.distance import (
    CUBE_CORNERS,
    PieceGeometry,
    clusters,
    isolated,
    pairwise_distances,
    singletons,
)
from soma_bt.soma.pieces import PIECES, block
from soma_bt.transforms import rot_z
from soma_bt.vision.poses import PiecePose
from soma_bt.vision.scene import Scene, ScenePiece

NEAR_START_M = 0.01              # "near" rollouts start this far before the contact point
PUSH_APPROACH_M = 0.0            # push rollouts start with the TCP this far above the start
REST_SPEED_MPS = 0.02            # a piece this slow slides < 0.1 mm more (v^2 / 2 mu g)
REST_SPIN_RAD_S = 0.2


# ----------------------------------------------------------------------------------------
# Perceived pieces


@dataclass(frozen=True, eq=False)
class PerceivedPiece:
    """One piece as the planners know it: its canonical-frame pose (cell (0, 0, 0) centred at
    `origin_m`, rotation canonical -> world) and the cube edge."""

    letter: str
    origin_m: np.ndarray
    rotation: np.ndarray
    cube_size_m: float
    confidence: float = 1.0
    pitch_m: float | None = None     # cube spacing inside the piece (default: the cube edge)

    @property
    def cube_pitch_m(self) -> float:
        """Spacing of the piece's cubes."""
        return self.cube_size_m if self.pitch_m is None else float(self.pitch_m)

    @cached_property
    def cubes_m(self) -> np.ndarray:
        """World centres (N, 3) of the piece's cubes."""
        offsets = PIECES[self.letter].cells * self.cube_pitch_m
        return np.asarray(self.origin_m, float) + offsets @ np.asarray(self.rotation).T

    @property
    def centroid_m(self) -> np.ndarray:
        """Centre of mass (3,) (all cubes weigh the same)."""
        return self.cubes_m.mean(axis=0)

    def quaternion_xyzw(self) -> np.ndarray:
        """Orientation of the canonical frame as a unit quaternion [x, y, z, w]."""
        return quat_from_matrix(np.asarray(self.rotation, float))

    def geometry(self) -> PieceGeometry:
        """The piece as a `PieceGeometry` for exact distances."""
        return PieceGeometry(self.letter, self.cubes_m, np.asarray(self.rotation, float),
                             self.cube_size_m)

    def corners_m(self) -> np.ndarray:
        """World corners (N, 8, 3) of every cube."""
        half = self.cube_size_m / 2.0
        return self.cubes_m[:, None, :] + (CUBE_CORNERS * half) @ np.asarray(self.rotation).T

    def block(self) -> dict:
        """The piece in the run summary's BLOCK form (`SimWorld.blocks`)."""
        return block(self.letter, self.quaternion_xyzw(), self.cubes_m)

    def top_m(self) -> float:
        """Height of the piece's highest point above the table."""
        return float(self.corners_m()[..., 2].max())

    def cube_polygons_xy(self) -> list[np.ndarray]:
        """Top-view footprint: one convex polygon (k, 2) per cube."""
        return self._polygons

    @cached_property
    def _polygons(self) -> list[np.ndarray]:
        return [convex_hull_xy(c[:, :2]) for c in self.corners_m()]

    def cube_tops_m(self) -> np.ndarray:
        """Height of each cube's highest point (N,)."""
        return self.corners_m()[..., 2].max(axis=1)

    def turned(self, yaw_rad: float) -> PerceivedPiece:
        """The same piece turned about the vertical through its centre of mass."""
        rz = rot_z(yaw_rad)
        com = self.centroid_m
        return replace(self, origin_m=com + rz @ (np.asarray(self.origin_m, float) - com),
                       rotation=rz @ np.asarray(self.rotation, float))

    def with_pitch(self, pitch_m: float) -> PerceivedPiece:
        """The same piece with another cube spacing, its centre of mass kept in place."""
        cells_mean = PIECES[self.letter].cells.mean(axis=0)
        rot = np.asarray(self.rotation, float)
        origin = self.centroid_m - rot @ (cells_mean * pitch_m)
        return replace(self, origin_m=origin, pitch_m=float(pitch_m))

    def translated(self, delta_m: np.ndarray) -> PerceivedPiece:
        """The same piece moved by a world vector (3,) (or (2,) in the table plane)."""
        d = np.zeros(3)
        d[:len(delta_m)] = np.asarray(delta_m, float)
        return replace(self, origin_m=np.asarray(self.origin_m, float) + d)


@dataclass(frozen=True)
class PerceivedContact:
    """A contact between two perceived pieces: the overlap region's 3-D centre and the push
    arrow (3-D start and end on the table) vision derived from it."""

    pair: tuple[str, str]
    region_centre_m: np.ndarray
    arrow_start_m: np.ndarray
    arrow_end_m: np.ndarray


def perceived_pieces(scene: Scene) -> list[PerceivedPiece]:
    """The pieces of a vision `Scene` as planner pieces (missing pieces are simply absent), each
    in its `fitted_pose` (a piece standing on its edges in its free fit, when it has one)."""
    return [perceived_piece(sp) for sp in scene.pieces]


def perceived_piece(sp: ScenePiece, pose: PiecePose | None = None) -> PerceivedPiece:
    """One perceived piece as a planner piece, in `pose` (default: its `fitted_pose`)."""
    pose = sp.fitted_pose if pose is None else pose
    return PerceivedPiece(sp.letter, np.asarray(pose.origin_m, float),
                          np.asarray(pose.rotation, float), float(pose.cube_size_m),
                          float(sp.confidence))


def perceived_contacts(scene: Scene) -> list[PerceivedContact]:
    """The contacts of a vision `Scene` (pair, overlap-region centre, 3-D push arrow)."""
    out = []
    for c in scene.contacts:
        a, b = c.pair
        out.append(PerceivedContact((a, b), np.asarray(c.region_centre_m, float),
                                    np.asarray(c.arrow_start_m, float),
                                    np.asarray(c.arrow_end_m, float)))
    return out


# ----------------------------------------------------------------------------------------
# The gripper against perceived pieces (footprints: soma_bt.footprints)


def gripper_meets(pads: np.ndarray, body: np.ndarray, tip_height_m: float,
                  body_bottom_m: float, pieces: list[PerceivedPiece]) -> str | None:
    """The first piece (letter) with a cube that reaches the fingertips' height and that the
    pads' footprint overlaps, or one taller than the gripper body's bottom that the body's
    footprint overlaps (heights above the table, 2 mm tolerance); None when the gripper meets
    none."""
    for o in pieces:
        for poly, top in zip(o.cube_polygons_xy(), o.cube_tops_m(), strict=True):
            if top > tip_height_m - 0.002 and polygons_overlap(pads, poly):
                return o.letter
            if top > body_bottom_m - 0.002 and polygons_overlap(body, poly):
                return o.letter
    return None


def gripper_lands_on(start_xy: np.ndarray, u: np.ndarray, gripper: GripperGeometry,
                     tip_height_m: float, pieces: list[PerceivedPiece], pad_margin_m: float = 0.0,
                     body_margin_m: float = 0.0) -> str | None:
    """The first piece (letter) the closed gripper would come down on at a push start (TCP at
    `start_xy`, pushing along `u`, fingertips `tip_height_m` above the table): its pads'
    footprint grown by `pad_margin_m`, its body's by `body_margin_m` (`gripper_meets`); None
    when the start is free."""
    pad_t, pad_w, pad_z = gripper.pad_size_m
    bx, by, _ = gripper.body_size_m
    pads = rectangle_xy(start_xy, u, pad_t + pad_margin_m, pad_w / 2 + pad_margin_m)
    body = rectangle_xy(start_xy, u, bx / 2 + body_margin_m, by / 2 + body_margin_m)
    return gripper_meets(pads, body, tip_height_m, tip_height_m + pad_z, pieces)


# ----------------------------------------------------------------------------------------
# Strikes and rollouts


@dataclass(frozen=True)
class Strike:
    """A scatter strike: the TCP crosses `contact_point_m` along the horizontal `direction`
    at `speed_mps` (the piece it should touch first is `piece`)."""

    piece: str
    contact_point_m: np.ndarray
    direction: np.ndarray
    speed_mps: float

    def with_speed(self, speed_mps: float) -> Strike:
        """The same strike at another speed."""
        return replace(self, speed_mps=float(speed_mps))

    def path(self, cfg: CellConfig) -> StrikePath:
        """The line the cell drives for this strike (`soma_bt.cell.paths.strike_path` at the
        envelope's strike acceleration cap, as `checked_strike`; not checked)."""
        return strike_path(self.contact_point_m, self.direction, self.speed_mps,
                           cfg.safety.max_strike_accel_mps2)


def check_strike_envelope(strike: Strike, cfg: CellConfig) -> str | None:
    """None when the safety envelope accepts the strike, else its refusal message."""
    try:
        checked_strike(SafetyEnvelope.from_config(cfg), strike.contact_point_m, strike.direction,
                       strike.speed_mps)
    except SafetyError as exc:   # the message says which limit
        return str(exc)
    return None


@dataclass
class RolloutResult:
    """What the virtual world predicts for one strike (pieces at rest, or at `max_time_s`)."""

    strike: Strike
    blocks: list[dict]
    min_gap_m: float
    lost: list[str]
    contact_piece: str | None = None     # the piece the gripper touched first
    contact_speed_mps: float | None = None
    at_rest: bool = True
    sim_time_s: float = 0.0
    steps: int = 0
    wall_s: float = 0.0
    error: str | None = None             # the strike was refused (nothing simulated)
    tag: str = ""                        # caller's label (e.g. parameter sample)
    groups: list[list[str]] = field(default_factory=list)  # clusters at the clearance,
    # isolated pieces as groups of one (not lost pieces), largest first

    @property
    def ok(self) -> bool:
        """True when the strike ran."""
        return self.error is None

    @property
    def isolated(self) -> list[str]:
        """The pieces isolated at rest (the groups of one), sorted."""
        return singletons(self.groups)


@dataclass(frozen=True)
class Push:
    """A closed-gripper push: the TCP moves from `start_m` to `end_m` (3,) with the fingertips
    `tip_height_m` above the table at `speed_mps`; `pushed` is the piece it should drive
    first."""

    pushed: str
    start_m: np.ndarray
    end_m: np.ndarray
    speed_mps: float
    tip_height_m: float = PUSH_HEIGHT_M


@dataclass
class PushRolloutResult:
    """What the virtual world predicts for one push (pieces at rest, or at `max_time_s`)."""

    push: Push
    pieces: list[PerceivedPiece]         # every piece still on the table, at rest
    min_gap_m: float
    isolated: list[str]
    lost: list[str]
    touched: list[str] = field(default_factory=list)  # pieces the gripper touched
    at_rest: bool = True
    sim_time_s: float = 0.0
    wall_s: float = 0.0
    error: str | None = None             # the push was refused or failed (nothing predicted)
    start_on: str | None = None          # refused: the gripper would start on this piece

    @property
    def ok(self) -> bool:
        """True when the push ran."""
        return self.error is None


@dataclass(frozen=True, eq=False)
class WorldSpec:
    """Everything a virtual world is built from (plain, picklable): cell, parameters, the
    perceived pieces and the arm's joints when the strike starts (the home pose)."""

    cfg: CellConfig
    params: PhysicalParams
    pieces: tuple[PerceivedPiece, ...]
    home_q: np.ndarray
    settle_s: float = 0.0            # let the pieces settle once when the world is built
    key: str = field(default="", compare=False)

    def keyed(self) -> WorldSpec:
        """This spec with `key` set to a hash of its content."""
        raw = pickle.dumps((self.cfg, self.params,
                            [(pc.letter, np.asarray(pc.origin_m), np.asarray(pc.rotation),
                              pc.cube_size_m, pc.pitch_m) for pc in self.pieces],
                            np.asarray(self.home_q), self.settle_s))
        return replace(self, key=hashlib.sha1(raw).hexdigest()[:16])


def home_joints(cfg: CellConfig, robot: SimRobot, tcp_position_m: np.ndarray | None) -> np.ndarray:
    """Arm joints with the TCP at `tcp_position_m` in the scan orientation (the cell's home /
    scan pose when None or unreachable)."""
    scan = cfg.scan_tcp_pose()
    quat = quat_from_matrix(scan[:3, :3])
    q_scan = robot.ik_tcp(scan[:3, 3], quat, robot.default_home_q())
    if q_scan is None:
        q_scan = robot.default_home_q()
    if tcp_position_m is None:
        return np.asarray(q_scan)
    q = robot.ik_tcp(np.asarray(tcp_position_m, float), quat, q_scan)
    return np.asarray(q_scan if q is None else q)


class VirtualWorld:
    """A `SimWorld` (estimated parameters) with the cell's arm and the perceived pieces."""

    def __init__(self, spec: WorldSpec) -> None:
        self.spec = spec
        self.cfg = spec.cfg
        self.home_q = np.asarray(spec.home_q, float)
        self._start: tuple[PerceivedPiece, ...] = tuple(spec.pieces)
        self._build()
        if spec.settle_s > 0:
            self.world.settle(spec.settle_s)
            self._start = tuple(self.current_pieces())
            self._clean = False

    def _build(self, client: int | None = None) -> None:
        """An empty pybullet client (a new one, or `client` emptied) with the table, the arm
        at home and the start pieces."""
        self.world = SimWorld(self.cfg, self.spec.params, client)
        self.robot = self._load_robot()
        self._place_pieces()
        self._clean = True

    @classmethod
    def from_pieces(cls, pieces: list[PerceivedPiece], cfg: CellConfig, params: PhysicalParams,
                    tcp_position_m: np.ndarray | None = None,
                    settle_s: float = 1.0) -> VirtualWorld:
        """Build from perceived pieces and let them settle once (resolves the small overlaps
        and hovering of perceived poses). `spec` then holds the settled poses: a world built
        from it (e.g. in a worker) starts exactly where this one does."""
        probe = cls(WorldSpec(cfg, params, tuple(pieces), np.zeros(6)))
        home = home_joints(cfg, probe.robot, tcp_position_m)
        probe.home_q = home
        probe.robot.reset_joints(home, opening_m=0.0)
        probe.world.settle(settle_s)
        probe._start = tuple(probe.current_pieces())
        probe._clean = False
        probe.spec = WorldSpec(cfg, params, probe._start, home).keyed()
        return probe

    @property
    def start_pieces(self) -> list[PerceivedPiece]:
        """The pieces' poses every rollout starts from."""
        return list(self._start)

    def _load_robot(self) -> SimRobot:
        cfg = self.cfg
        robot = SimRobot(self.world.client, np.asarray(cfg.robot.base_position_m),
                         math.radians(cfg.robot.base_yaw_deg), UR5Params(),
                         cfg.gripper_geometry(), cfg.camera_in_flange())
        self.world.apply_gripper_contact(robot.body_id, robot.link_ids)
        return robot

    # --- pieces -----------------------------------------------------------------------------
    def _place_pieces(self) -> None:
        for pc in self._start:
            self.world.add_piece(pc.letter, np.asarray(pc.origin_m, float), pc.quaternion_xyzw(),
                                 pitch_m=pc.cube_pitch_m)
        self.robot.reset_joints(self.home_q, opening_m=0.0)

    def reset(self) -> None:
        """Start over: the client emptied, the pieces at their start poses and the arm at
        home. Bullet keeps internal state across steps (contact and solver caches) that
        removing and re-creating bodies does not clear, so a rollout rebuilt that way would
        depend on the ones before it; `resetSimulation` (in `SimWorld`) makes a new dynamics
        world, and every rollout steps as in a fresh client."""
        if self._clean:
            return
        self._build(self.world.detach())

    def current_pieces(self) -> list[PerceivedPiece]:
        """The pieces' poses in the virtual world now."""
        out = []
        for k in self.world.pieces:
            origin, rot = self.world.piece_pose(k)
            body = self.world.pieces[k]
            out.append(PerceivedPiece(k, origin, rot, body.cube_size_m, pitch_m=body.pitch_m))
        return out

    def close(self) -> None:
        """Disconnect the pybullet client."""
        self.world.close()

    # --- robot models -----------------------------------------------------------------------
    def plan(self, strike: Strike) -> motion.StrikePlan | str:
        """The primitive's own check and plan of a strike from the home pose (or the reason
        it refuses: unreachable line, joint speed limits...)."""
        path = strike.path(self.cfg)
        return motion.plan_strike(self.robot, path.contact_m, path.direction, path.speed_mps,
                                  path.accel_mps2, path.approach_m, path.stop_m, self.world.dt_s,
                                  q_seed=self.home_q)

    def effective_mass(self, direction: np.ndarray, q: np.ndarray) -> float:
        """The arm's apparent mass (kg) at the TCP along `direction` at joints q."""
        return self.robot.effective_mass(direction, q)

    # --- rollouts ---------------------------------------------------------------------------
    def rollout(self, strike: Strike, mode: str = "line", max_time_s: float = 4.0,
                tag: str = "") -> RolloutResult:
        """Simulate one strike from the spec's poses until the pieces rest; see module doc."""
        t_wall = time.perf_counter()
        self.reset()
        self._clean = False
        world = self.world
        t0 = world.sim_time_s
        plan = self.plan(strike)
        if isinstance(plan, str):
            return RolloutResult(strike, [], 0.0, [], error=plan, tag=tag)
        contact: dict[str, Any] = {}
        if mode == "full":
            path = strike.path(self.cfg)
            m = motion.strike(world, self.robot, path.contact_m, path.direction,
                              strike.speed_mps, path.accel_mps2, path.approach_m, path.stop_m,
                              path.retract_m)
            m.run()
            if m.error:
                return RolloutResult(strike, [], 0.0, [], error=m.error, tag=tag)
            contact = {"piece": m.result.get("contact_piece"),
                       "speed": m.result.get("contact_speed_mps")}
            rest = self._until_rest(t0 + max_time_s + m.robot_time_s)
        elif mode in ("line", "near"):
            self._drive_line(strike, plan, mode == "near", contact)
            rest = self._until_rest(t0 + max_time_s)
        else:
            raise ValueError(f"unknown rollout mode {mode!r} (full, line or near)")
        return self._result(strike, contact, rest, t0, t_wall, tag)

    def rollout_push(self, push: Push, max_time_s: float = 3.0) -> PushRolloutResult:
        """Simulate one push with the cell's `motion.push` primitive (envelope-checked like
        `SimCell.push`) from the spec's poses until the pieces rest; see the module doc."""
        t_wall = time.perf_counter()
        self.reset()
        self._clean = False
        world, robot = self.world, self.robot
        t0 = world.sim_time_s

        def refused(why: str, start_on: str | None = None) -> PushRolloutResult:
            return PushRolloutResult(push, [], 0.0, [], [], error=why, start_on=start_on,
                                     wall_s=time.perf_counter() - t_wall)

        try:
            _, start, end, _ = checked_push(SafetyEnvelope.from_config(self.cfg), push.start_m,
                                            push.end_m, push.speed_mps)
            check_push_height(push.tip_height_m)
        except SafetyError as exc:
            return refused(str(exc))
        d = end[:2] - start[:2]
        if float(np.linalg.norm(d)) < 1e-6:
            return refused("push: start and end coincide")
        # The arm starts at the push start, its transit and descent skipped: a start on a
        # piece of this world (settled, so not quite where the planner saw it) would put the
        # fingers inside it, and what followed would predict nothing the cell does.
        on = gripper_lands_on(start[:2], d / float(np.linalg.norm(d)), robot.gripper,
                              push.tip_height_m, list(self._start))
        if on is not None:
            return refused(f"push: the gripper would come down on {on} at the start "
                           f"{np.round(start[:2], 4).tolist()}", start_on=on)
        tcp_z = push.tip_height_m + robot.gripper.tcp_above_tip_m
        tool = robot.fk_tcp_world(self.home_q)
        yaw = nearest_symmetric_yaw(math.atan2(d[1], d[0]), tool)
        above = np.array([start[0], start[1], tcp_z + PUSH_APPROACH_M])
        q = robot.ik_tcp(above, motion.down_quat(yaw), self.home_q)
        if q is None:
            return refused(f"push: start {np.round(above, 4).tolist()} is unreachable")
        robot.reset_joints(q, opening_m=0.0)
        transit = replace(motion.DEFAULT_TRANSIT, z_m=tcp_z + PUSH_APPROACH_M)
        m = motion.push(world, robot, start, end, push.speed_mps, PUSH_ACCEL_MPS2,
                        push.tip_height_m, transit)
        m.run(timeout_s=30.0)
        if m.error:
            return refused(m.error)
        rest = self._until_rest(world.sim_time_s + max_time_s)
        lost = world.lost_pieces()
        geoms = [g for g in world.geometries() if g.letter not in lost]
        dists = pairwise_distances(geoms)
        clearance = self.cfg.task.clearance_m
        return PushRolloutResult(
            push, [pc for pc in self.current_pieces() if pc.letter not in lost],
            min(dists.values()) if dists else math.inf,
            isolated(geoms, clearance, dists),
            sorted(lost), list(m.result.get("touched", [])), rest, world.sim_time_s - t0,
            time.perf_counter() - t_wall)

    def _drive_line(self, strike: Strike, plan: motion.StrikePlan, near: bool,
                    contact: dict[str, Any]) -> None:
        """The primitive's strike line and retract, from rest at its start (or from 1 cm
        before the contact point at full speed)."""
        robot, world, dt = self.robot, self.world, self.world.dt_s
        params, tool = robot.params, robot.tcp_offset
        path = strike.path(self.cfg)
        rot = plan.rotation
        goal = np.eye(4)
        goal[:3, :3] = rot
        n = math.ceil(plan.profile.duration / dt)
        k0 = 0
        q_ref = np.asarray(plan.q_start, float)
        if near:
            d_acc = strike.speed_mps**2 / (2 * path.accel_mps2)
            s_start = max(path.approach_m - NEAR_START_M, d_acc)
            k0 = int(math.floor(self._time_at(plan.profile, s_start) / dt))
            s0, v0 = plan.profile.at(k0 * dt)
            goal[:3, 3] = plan.start_m + s0 * plan.direction
            q = robot.ik_tcp(goal[:3, 3], quat_from_matrix(rot), q_ref)
            q_ref = q_ref if q is None else q
            jac = ur5.jacobian(q_ref, params, tool)
            twist = np.concatenate([robot.base_pose[:3, :3].T @ (v0 * plan.direction),
                                    np.zeros(3)])
            qd = np.linalg.solve(jac, twist)
            robot.reset_joints(q_ref, opening_m=0.0)
            for j, qv, qdv in zip(robot.arm_joints, q_ref, qd, strict=True):
                p.resetJointState(robot.body_id, j, float(qv), float(qdv),
                                  physicsClientId=world.client)
        else:
            robot.reset_joints(q_ref, opening_m=0.0)
        pieces = {b.body_id: k for k, b in world.pieces.items()}

        def track(target_pos: np.ndarray, q: np.ndarray) -> np.ndarray:
            goal[:3, 3] = target_pos
            pose, jac = ur5.fk_jacobian(q, params, tool)
            err = ur5.pose_error(robot.world_to_base(goal), pose)
            q_next = q + jac.T @ np.linalg.solve(jac @ jac.T + 1e-6 * np.eye(6), err)
            robot.command_joints(q, (q_next - q) / dt)
            return q_next

        for k in range(k0 + 1, n + 1):
            speed_before = float(np.linalg.norm(robot.tcp_velocity()[0])) if not contact else 0.0
            q_ref = track(plan.start_m + plan.profile.at(k * dt)[0] * plan.direction, q_ref)
            world.step(1)
            if not contact:
                hit = motion.first_piece_touched(world.client, robot.body_id, pieces)
                if hit:
                    contact.update(piece=hit, speed=speed_before)
        up = motion.Trapezoid(path.retract_m, motion.DEFAULT_TRANSIT.speed_mps,
                              motion.DEFAULT_TRANSIT.accel_mps2)
        for k in range(1, math.ceil(up.duration / dt) + 1):
            q_ref = track(plan.end_m + np.array([0.0, 0.0, up.at(k * dt)[0]]), q_ref)
            world.step(1)
            if k % 4 == 0 and self._pieces_resting():
                break
        robot.command_joints(q_ref, np.zeros(6))

    @staticmethod
    def _time_at(profile: motion.Trapezoid, distance_m: float) -> float:
        """Time at which a trapezoidal profile has covered `distance_m` (in its cruise)."""
        ta, vp = profile.t_accel, profile.v_peak
        return ta + (distance_m - 0.5 * vp * ta) / vp

    def _pieces_resting(self) -> bool:
        return self.world.at_rest(REST_SPEED_MPS, REST_SPIN_RAD_S)

    def _until_rest(self, t_end_s: float) -> bool:
        """Step until the pieces rest (two checks in a row) or the clock reaches t_end_s."""
        calm = 0
        while self.world.sim_time_s < t_end_s:
            if self._pieces_resting():
                calm += 1
                if calm >= 2:
                    return True
            else:
                calm = 0
            self.world.step(4)
        return False

    def _result(self, strike: Strike, contact: dict[str, Any], rest: bool, t0: float,
                t_wall: float, tag: str) -> RolloutResult:
        world = self.world
        lost = world.lost_pieces()
        geoms = [g for g in world.geometries() if g.letter not in lost]
        dists = pairwise_distances(geoms)
        clearance = self.cfg.task.clearance_m
        groups = clusters(geoms, clearance, dists)
        return RolloutResult(
            strike, world.blocks(), min(dists.values()) if dists else math.inf, sorted(lost),
            contact.get("piece"), contact.get("speed"), rest,
            world.sim_time_s - t0, int(round((world.sim_time_s - t0) / world.dt_s)),
            time.perf_counter() - t_wall, None, tag, groups)
