"""The embedded simulated cell: the `Cell` backend over the pybullet reality.

It builds a `SimWorld` with *true* parameters drawn for the run (the reality gap), places the
formation, stands the UR5 with its gripper and eye-in-hand camera beside the table, and turns
each `Cell` call into a non-blocking motion of the simulated arm. Every motion is checked by the
safety envelope before anything moves.

Evaluation hooks (`true_blocks`, `lost`, `picks_log`) expose the simulator's true state for the
run summary and the tests; behaviours and planners must never read them.

A physics blow-up (a piece's or the arm's state no longer finite, or a piece faster than
`MAX_PIECE_SPEED_MPS`, which no motion of the cell can cause) is a cell fault, as a protective
stop is on the real cell: the motion running is stopped safely (decelerate and hold) and ends
FAILED with it, and every later command raises CellFault with it (`fault`).

A piece placed in the bin is taken out of the simulation once released: it has left the cell,
and keeping it would only cost contact computations. A place counts as a pick only when the
piece ends in the bin; a place with an empty gripper (the grasp slipped) is refused.

Injected faults (`faults`, a `FaultPlan`: slipped grasps, knocked pieces, dropped frames) are
applied through small hooks by a `soma_bt.cell.sim.faults.FaultInjector`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from soma_bt.cell.base import CellFault, MotionStatus, check_idle
from soma_bt.cell.config import CellConfig
from soma_bt.cell.frame import Frame
from soma_bt.cell.paths import (
    PUSH_ACCEL_MPS2,
    PUSH_HEIGHT_M,
    STRIKE_RETRACT_M,
    pick_route,
    place_route,
    push_route,
    scan_route,
    strike_route,
)
from soma_bt.cell.safety import SafetyEnvelope
from soma_bt.cell.sim import camera as sim_camera
from soma_bt.cell.sim import motion as primitives
from soma_bt.cell.sim.faults import FaultInjector, FaultPlan
from soma_bt.cell.sim.robot import SimRobot, quat_from_matrix
from soma_bt.cell.sim.world import SimWorld
from soma_bt.physics.params import PhysicalParams, draw_true_params
from soma_bt.robot.ur5 import UR5Params
from soma_bt.soma.formation import Formation

MAX_PIECE_SPEED_MPS = 20.0    # beyond this a piece was not moved by the cell: physics blew up


@dataclass
class SimOptions:
    """How the simulated cell runs: physics steps per tick and camera rendering."""

    steps_per_poll: int = 8        # 8 x 1/240 s = 1/30 s of robot motion per tick
    shadow: bool = False
    settle_time_s: float = 1.0     # set-up: resting contacts converge within about 1 s


class SimCellMotion:
    """A `Motion` of the simulated cell: polls advance the arm's primitive by a tick."""

    def __init__(self, cell: SimCell, motion: primitives.SimMotion, kind: str,
                 piece: str | None = None) -> None:
        self._cell = cell
        self._motion = motion
        self.kind = kind
        self.piece = piece
        self.error: str | None = None
        self.result: dict = {}
        self.status = MotionStatus.RUNNING

    @property
    def refused(self) -> bool:
        """Refused by the arm's primitive before any physics step (see `Motion`)."""
        return (self.status is MotionStatus.FAILED and self._motion.steps == 0
                and self.error != "cancelled")

    @property
    def step(self) -> str | None:
        """The route leg the arm is in now (None once finished)."""
        return self._motion.step if self.status is MotionStatus.RUNNING else None

    def poll(self) -> MotionStatus:
        """Advance by one tick's worth of physics; returns the status."""
        if self.status is not MotionStatus.RUNNING:
            return self.status
        world = self._cell.world
        t0 = world.sim_time_s
        faults = self._cell.injector
        if faults is None:
            status = self._motion.poll(self._cell.options.steps_per_poll)
        else:  # one physics step at a time, so that a fault can act between steps
            status = MotionStatus.RUNNING
            for _ in range(self._cell.options.steps_per_poll):
                faults.before_step(self._cell, self)
                status = self._motion.poll(1)
                if status is not MotionStatus.RUNNING:
                    break
        self._cell._robot_time_s += world.sim_time_s - t0
        self._cell._tcp_path.append(self._cell.tcp_position())
        blew_up = self._cell.physics_fault()
        if blew_up is not None:
            self._motion.cancel(blew_up)          # decelerate and hold (no-op when it ended)
            while self._motion.poll(self._cell.options.steps_per_poll) is MotionStatus.RUNNING:
                pass
            self.status = MotionStatus.FAILED
            self.error = blew_up
            self._cell._motion_finished(self)
            return self.status
        self.status = status
        if self.status is not MotionStatus.RUNNING:
            self.result.update(self._motion.result)
            self.error = self._motion.error
            self._cell._motion_finished(self)
        return self.status

    def cancel(self) -> None:
        """Safe stop: decelerate and hold; the motion ends FAILED."""
        if self.status is MotionStatus.RUNNING:
            self._motion.cancel()
            while self._motion.poll(self._cell.options.steps_per_poll) is MotionStatus.RUNNING:
                pass
            self.status = MotionStatus.FAILED
            self.error = self.error or "cancelled"
            self._cell._motion_finished(self)

    def run(self, timeout_s: float = 60.0) -> MotionStatus:
        """Poll to the end (for scripts and tests); FAILED on timeout."""
        start = self._cell.world.sim_time_s
        while self.poll() is MotionStatus.RUNNING:
            if self._cell.world.sim_time_s - start > timeout_s:
                self.cancel()
                self.error = f"{self.kind} timed out after {timeout_s} s"
        return self.status


@dataclass
class _Held:
    piece: str
    motion: SimCellMotion | None = None


@dataclass
class SimCell:
    """The simulated cell (see module docstring). `seed` draws the reality's parameters."""

    config: CellConfig
    formation: Formation | None = None
    seed: int = 0
    true_params: PhysicalParams | None = None
    options: SimOptions = field(default_factory=SimOptions)
    backend: str = "sim"
    faults: FaultPlan | None = None

    def __post_init__(self) -> None:
        cfg = self.config
        self.envelope = SafetyEnvelope.from_config(cfg)
        if self.true_params is None:
            self.true_params = draw_true_params(cfg, self.seed)
        self.world = SimWorld(cfg, self.true_params)
        self.robot = SimRobot(self.world.client, np.asarray(cfg.robot.base_position_m),
                              math.radians(cfg.robot.base_yaw_deg), UR5Params(),
                              cfg.gripper_geometry(), cfg.camera_in_flange())
        self.world.apply_gripper_contact(self.robot.body_id, self.robot.link_ids)
        scan = cfg.scan_tcp_pose()
        self._scan_quat = quat_from_matrix(scan[:3, :3])
        q_scan = self.robot.ik_tcp(scan[:3, 3], self._scan_quat, self.robot.default_home_q())
        if q_scan is None:
            raise CellFault(f"{cfg.source}: scan pose {cfg.scan.tcp_position_m} is out of reach")
        self.home_q = np.asarray(q_scan)
        self.robot.reset_joints(self.home_q, opening_m=0.0)
        self._robot_time_s = 0.0
        self._tcp_path: list[np.ndarray] = []
        self.picks_log: list[dict] = []
        self._lost: set[str] = set()
        self._held: _Held | None = None
        self._running: SimCellMotion | None = None   # the last motion handed out
        self._picked: list[str] = []
        self.injector = FaultInjector(self.faults) if self.faults and self.faults.faults \
            else None
        self.fault: str | None = None    # a physics blow-up: the cell refuses every command
        if self.formation is not None:
            self.place_formation(self.formation)
        self.world.settle(self.options.settle_time_s, min_time_s=self.options.settle_time_s)

    # --- set-up ---------------------------------------------------------------------------
    def place_formation(self, f: Formation) -> None:
        """Create the formation's pieces on the table (set-up only, before any motion)."""
        self.world.place_formation(f)

    # --- Cell interface ---------------------------------------------------------------------
    @property
    def robot_time_s(self) -> float:
        """Simulated seconds the robot spent moving."""
        return self._robot_time_s

    @property
    def sim_time_s(self) -> float:
        """The simulated clock."""
        return self.world.sim_time_s

    def capture(self) -> Frame:
        """Render one RGB-D frame from the eye-in-hand camera at its current pose (raises
        CellFault for an injected dropped frame, or after a physics blow-up)."""
        if self.fault is not None:
            raise CellFault(self.fault)
        if self.injector is not None:
            self.injector.before_capture(self)
        frame, _ = sim_camera.render(self.world.client, self.robot.camera_pose(),
                                     self.config.camera, self.world.sim_time_s,
                                     self.options.shadow)
        return frame

    def tcp_position(self) -> np.ndarray:
        """Current TCP position in the world."""
        return np.asarray(self.robot.tcp_pose()[0], float)

    def move_to_scan(self) -> SimCellMotion:
        """Joint move to the scan pose (also the home pose)."""
        return self._joint_move(self.home_q, "scan")

    def move_home(self) -> SimCellMotion:
        """Joint move home (the scan pose)."""
        return self._joint_move(self.home_q, "home")

    def _joint_move(self, q: np.ndarray, kind: str) -> SimCellMotion:
        check_idle(self._running, kind)
        self.envelope.check_points([self.config.scan_tcp_pose()[:3, 3]], kind)
        legs = scan_route(self.envelope, self.robot.commanded_q, q, self.robot.base_pose,
                          self.robot.tcp_offset, kind)
        return self._start(primitives.move_joint_legs(self.world, self.robot, legs), kind)

    def strike(self, contact_point_m: np.ndarray, direction: np.ndarray,
               speed_mps: float) -> SimCellMotion:
        """Scatter strike through the contact point at the commanded speed (envelope-checked)."""
        check_idle(self._running, "strike")
        path, _, _ = strike_route(self.envelope, self._here(), contact_point_m, direction,
                                  speed_mps, self.robot.gripper.stroke_m)
        return self._start(primitives.strike(self.world, self.robot, path.contact_m,
                                             path.direction, speed_mps, path.accel_mps2,
                                             path.approach_m, path.stop_m, STRIKE_RETRACT_M),
                           "strike")

    def push(self, start_m: np.ndarray, end_m: np.ndarray, speed_mps: float,
             tip_height_m: float = PUSH_HEIGHT_M) -> SimCellMotion:
        """Closed-gripper push along start -> end, fingertips `tip_height_m` above the table."""
        check_idle(self._running, "push")
        start, end, _ = push_route(self.envelope, self._here(), start_m, end_m, speed_mps,
                                   self.robot.gripper, tip_height_m)
        return self._start(primitives.push(self.world, self.robot, start, end, speed_mps,
                                           PUSH_ACCEL_MPS2, tip_height_m), "push")

    def pick(self, piece: str, grasp_m: np.ndarray, yaw_rad: float,
             opening_m: float) -> SimCellMotion:
        """Grasp `piece` at grasp_m with the closing axis at yaw_rad (envelope-checked)."""
        check_idle(self._running, "pick")
        if self._held is not None:
            raise CellFault(f"pick {piece}: already holding {self._held.piece}")
        grasp, _ = pick_route(self.envelope, self._here(), piece, grasp_m, yaw_rad, opening_m,
                              self.robot.gripper)
        # The table is recorded the moment the fingers close (the summary's picks[i].table).
        motion = self._start(primitives.pick(self.world, self.robot, grasp, yaw_rad, opening_m,
                                             on_grasp=lambda *_: self._on_grasp(piece),
                                             piece=piece),
                             "pick", piece)
        self._held = _Held(piece, motion)
        return motion

    def place(self) -> SimCellMotion:
        """Carry the held piece over the bin and release it."""
        check_idle(self._running, "place")
        if self._held is None:
            raise CellFault("place: the gripper holds nothing")
        if self.robot.held_piece != self._held.piece:   # the gripper's object detection
            letter, self._held = self._held.piece, None
            self._mark_failed(letter, "slipped: the gripper was empty at the place")
            raise CellFault(f"place {letter}: the gripper is empty (the grasp slipped)")
        target, _ = place_route(self.envelope, self._here(), self._held.piece, self.config,
                                self.robot.gripper)
        return self._start(primitives.place(self.world, self.robot, target), "place",
                           self._held.piece)

    def stop(self) -> None:
        """Hold the arm where it is (protective stop)."""
        q = self.robot.joint_positions()
        if np.all(np.isfinite(q)):
            self.robot.command_joints(q, np.zeros_like(q))

    def physics_fault(self) -> str | None:
        """The cell's fault after a physics blow-up (see the module docstring), checked now;
        None while the physics is sound."""
        if self.fault is not None:
            return self.fault
        problem = None
        if not np.all(np.isfinite(self.robot.joint_positions())):
            problem = "the arm's joint state is no longer finite"
        for k, (lin, ang) in self.world.velocities().items():
            if problem is not None:
                break
            if not (np.all(np.isfinite(self.world.piece_pose(k)[0])) and np.all(np.isfinite(lin))
                    and np.all(np.isfinite(ang))):
                problem = f"{k}'s pose is no longer finite"
            elif (speed := float(np.linalg.norm(lin))) > MAX_PIECE_SPEED_MPS:
                problem = (f"{k} flies at {speed:.0f} m/s (no motion of the cell moves a piece "
                           f"faster than {MAX_PIECE_SPEED_MPS:g} m/s)")
        if problem is not None:
            self.fault = (f"physics: the simulation blew up: {problem}; the arm was stopped and "
                          "the cell takes no more commands")
        return self.fault

    def close(self) -> None:
        """Disconnect the simulator."""
        self.world.close()

    # --- internals --------------------------------------------------------------------------
    def _here(self) -> np.ndarray:
        """The TCP pose (4x4, world) a motion started now leaves from: the arm's reference,
        where the primitive plans its route from (`paths.*_route` checks that route)."""
        return self.robot.fk_tcp_world(self.robot.commanded_q)

    def _start(self, motion: primitives.SimMotion, kind: str,
               piece: str | None = None) -> SimCellMotion:
        if self.fault is not None:
            raise CellFault(self.fault)
        if self.injector is not None:
            self.injector.on_motion(self, kind)
        self._running = SimCellMotion(self, motion, kind, piece)
        return self._running

    def _on_grasp(self, piece: str) -> None:
        self._log_grasp(piece)
        if self.injector is not None:
            self.injector.on_grasp(self, piece)

    def _log_grasp(self, piece: str) -> None:
        self.picks_log.append({"piece": piece, "time_s": round(self.world.sim_time_s, 4),
                               "table": {"blocks": self.world.blocks()}})

    def _mark_failed(self, piece: str, why: str) -> None:
        if self.picks_log and self.picks_log[-1]["piece"] == piece:
            self.picks_log[-1].setdefault("failed", why)

    def _in_bin(self, letter: str) -> bool:
        b = self.config.bin
        com = self.world.cube_centres(letter).mean(axis=0)
        return bool(np.all(np.abs(com[:2] - np.asarray(b.centre_m)) <= np.asarray(b.size_m) / 2)
                    and com[2] < b.wall_height_m + self.config.task.cube_size_m)

    def _motion_finished(self, m: SimCellMotion) -> None:
        if m.kind == "pick":
            got = m.result.get("piece")
            if m.status is MotionStatus.SUCCEEDED and got != m.piece:
                m.status = MotionStatus.FAILED
                m.error = f"pick {m.piece}: the fingers closed on {got}"
            if m.status is not MotionStatus.SUCCEEDED:
                self._held = None
                self._mark_failed(m.piece, m.error or "failed")
        elif m.kind == "place" and m.status is MotionStatus.SUCCEEDED and self._held:
            letter = self._held.piece
            self._held = None
            if letter in self.world.pieces and self._in_bin(letter):
                self.world.remove_piece(letter)
                self._picked.append(letter)
            elif letter in self.world.pieces:
                self._mark_failed(letter, "not in the bin after the place")
        self._update_lost()

    def _update_lost(self) -> None:
        held = self._held.piece if self._held else None
        self._lost.update(k for k in self.world.lost_pieces() if k != held)

    # --- evaluation hooks (never for behaviours or planners) ---------------------------------
    def true_blocks(self) -> list[dict]:
        """True BLOCKs of every piece still in the cell."""
        return self.world.blocks()

    def lost(self) -> list[str]:
        """Pieces that left the table or the workspace other than by being picked."""
        self._update_lost()
        return sorted(self._lost - set(self._picked))

    @property
    def picked(self) -> list[str]:
        """Pieces placed in the bin, in order."""
        return list(self._picked)

    @property
    def tcp_path(self) -> list[np.ndarray]:
        """TCP positions sampled once per poll (for telemetry)."""
        return self._tcp_path
