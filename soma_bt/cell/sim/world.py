"""The simulated table world: one pybullet DIRECT client with the table, the bin and the Soma
pieces as compound rigid bodies of cubes.

The same class builds the sim backend's "reality" (true parameters) and the planner's virtual
world (estimated parameters, perceived poses). After set-up no piece is ever moved by hand:
`step()` is the only thing that changes the world.

Contact coefficients: Bullet combines two bodies' coefficients by multiplying them. A pair value
is realised with per-body values: table friction f_t = mean(mu_pt) / sqrt(mu_pp), piece friction
f_i = mu_pt_i / f_t (so piece-table = mu_pt_i exactly, piece-piece = mu_pp exactly when the
pieces share one table friction); piece restitution sqrt(e_pp); gripper (and arm) restitution
e_pg / sqrt(e_pp); table restitution 0 (pieces do not bounce on the cloth).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from soma_bt.cell.config import BIN_WALL_M, CellConfig
from soma_bt.physics.impulse import G_MPS2
from soma_bt.physics.params import PhysicalParams
from soma_bt.soma.distance import PieceGeometry
from soma_bt.soma.formation import Formation, piece_poses_world
from soma_bt.soma.pieces import PIECES, block
from soma_bt.transforms import matrix_from_quaternion, quaternion_from_matrix

TABLE_THICKNESS_M = 0.04
FLOOR_Z_M = -0.75  # the room's floor: a piece knocked off the table lands there


@dataclass(frozen=True)
class PieceBody:
    """How a piece body's frame relates to its canonical frame.

    pybullet reports a body's pose at its centre of mass with its principal axes. A point x_c
    of the canonical frame is at world position + R_body @ R_pc.T @ (x_c - com_c).
    """

    letter: str
    body_id: int
    pitch_m: float
    cube_size_m: float
    com_canonical_m: np.ndarray  # (3,)
    principal_to_canonical: np.ndarray  # R_pc (3x3), columns = principal axes in canonical

    def canonical_offsets_m(self) -> np.ndarray:
        """Cube centres in the canonical frame (N, 3)."""
        return PIECES[self.letter].cells * self.pitch_m


class SimWorld:
    """Table, bin and pieces in their own pybullet DIRECT client; see the module docstring."""

    def __init__(self, cfg: CellConfig, params: PhysicalParams,
                 client: int | None = None) -> None:
        """A new world in a new DIRECT client, or in `client` (one `detach` handed over),
        which `resetSimulation` empties: Bullet then deletes its dynamics world and makes a
        new one, so the new world steps exactly as in a fresh client. Reusing a client saves
        the connect, which takes 14-20 ms while any other client is open (2 ms otherwise)."""
        self.cfg = cfg
        self.params = params
        self.dt_s = cfg.physics.time_step_s
        self.sim_time_s = 0.0
        self.client = p.connect(p.DIRECT) if client is None else client
        p.resetSimulation(physicsClientId=self.client)
        p.setGravity(0, 0, -G_MPS2, physicsClientId=self.client)
        p.setPhysicsEngineParameter(fixedTimeStep=self.dt_s, numSolverIterations=50,
                                    deterministicOverlappingPairs=1,
                                    restitutionVelocityThreshold=0.02,
                                    # Bullet's default contact ERP adds separation speed to
                                    # every impact (restitution read ~0.02-0.06 high); 0.02
                                    # keeps resting contacts firm (< 0.01 mm sink).
                                    contactERP=0.02,
                                    physicsClientId=self.client)
        mu_pt = np.array(list(params.friction_piece_table.values()))
        self._table_friction = float(mu_pt.mean() / np.sqrt(max(params.friction_piece_piece,
                                                                 1e-6)))
        self._piece_restitution = float(np.sqrt(params.restitution_piece_piece))
        self.gripper_restitution = (params.restitution_piece_gripper
                                    / max(self._piece_restitution, 1e-6))
        self.floor_id = self._static_box([3.0, 3.0, 0.05], [0.0, 0.0, FLOOR_Z_M - 0.05],
                                         [0.35, 0.33, 0.3, 1.0])
        self.table_id = self._make_table()
        self.bin_id = self._make_bin()
        self.pieces: dict[str, PieceBody] = {}
        self.removed: set[str] = set()

    # --- construction ---------------------------------------------------------------------
    def _static_box(self, half_extents: list[float], position: list[float],
                    rgba: list[float]) -> int:
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half_extents,
                                     physicsClientId=self.client)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half_extents, rgbaColor=rgba,
                                  physicsClientId=self.client)
        body = p.createMultiBody(0.0, col, vis, basePosition=position,
                                 physicsClientId=self.client)
        return body

    def _make_table(self) -> int:
        t = self.cfg.table
        rgba = [c / 255.0 for c in t.colour_rgb] + [1.0]
        body = self._static_box([t.size_m[0] / 2, t.size_m[1] / 2, TABLE_THICKNESS_M / 2],
                                [t.centre_m[0], t.centre_m[1], -TABLE_THICKNESS_M / 2], rgba)
        p.changeDynamics(body, -1, lateralFriction=self._table_friction, restitution=0.0,
                         physicsClientId=self.client)
        return body

    def _make_bin(self) -> int:
        b = self.cfg.bin
        (cx, cy), (sx, sy), h = b.centre_m, b.size_m, b.wall_height_m
        wall = BIN_WALL_M
        halves = [[sx / 2 + wall, sy / 2 + wall, wall / 2],
                  [wall / 2, sy / 2 + wall, h / 2], [wall / 2, sy / 2 + wall, h / 2],
                  [sx / 2 + wall, wall / 2, h / 2], [sx / 2 + wall, wall / 2, h / 2]]
        offsets = [[0, 0, wall / 2], [-(sx + wall) / 2, 0, h / 2], [(sx + wall) / 2, 0, h / 2],
                   [0, -(sy + wall) / 2, h / 2], [0, (sy + wall) / 2, h / 2]]
        col = p.createCollisionShapeArray([p.GEOM_BOX] * 5, halfExtents=halves,
                                          collisionFramePositions=offsets,
                                          physicsClientId=self.client)
        vis = p.createVisualShapeArray([p.GEOM_BOX] * 5, halfExtents=halves,
                                       visualFramePositions=offsets,
                                       rgbaColors=[[0.25, 0.25, 0.27, 1.0]] * 5,
                                       physicsClientId=self.client)
        body = p.createMultiBody(0.0, col, vis, basePosition=[cx, cy, 0.0],
                                 physicsClientId=self.client)
        p.changeDynamics(body, -1, lateralFriction=0.8, restitution=0.0,
                         physicsClientId=self.client)
        return body

    def place_formation(self, f: Formation) -> None:
        """Create the formation's pieces on the table where its file puts them (at its centre,
        default the workspace centre, and yaw); set-up only. Refuses a formation whose cube
        size is not the cell's."""
        size = f.cube_size_m or self.cfg.task.cube_size_m
        if abs(size - self.cfg.task.cube_size_m) > 1e-9:
            raise ValueError(f"{f.source}: cube_size {size} differs from the cell's "
                             f"{self.cfg.task.cube_size_m}")
        centre = f.centre_xy_m or tuple(self.cfg.workspace_centre_m())
        for letter, (pos, quat) in piece_poses_world(f, size, centre,
                                                     math.radians(f.yaw_deg)).items():
            self.add_piece(letter, pos, quat, pitch_m=size + f.gap_m)

    def add_piece(self, letter: str, position_m: np.ndarray, quaternion_xyzw: np.ndarray,
                  pitch_m: float | None = None) -> int:
        """Create a piece body whose canonical frame has the given world pose; cubes of edge
        cube_size sit on a pitch of `pitch_m` (default: the cube size). Returns the body id."""
        if letter in self.pieces:
            raise ValueError(f"piece {letter} already in the world")
        size = self.cfg.task.cube_size_m
        pitch = size if pitch_m is None else pitch_m
        offsets = PIECES[letter].cells * pitch
        com = offsets.mean(axis=0)
        mass = self.params.mass_kg[letter]
        # Inertia of solid cubes about the centre of mass, then its principal axes.
        n = len(offsets)
        inertia = np.zeros((3, 3))
        for off in offsets - com:
            inertia += (mass / n) * (size**2 / 6.0 * np.eye(3)
                                     + (off @ off) * np.eye(3) - np.outer(off, off))
        eigvals, axes = np.linalg.eigh(inertia)
        if np.linalg.det(axes) < 0:
            axes[:, 2] *= -1
        local = (offsets - com) @ axes  # cube centres in the principal frame
        box_quat = quaternion_from_matrix(axes.T)
        half = [[size / 2] * 3] * n
        client = self.client
        col = p.createCollisionShapeArray([p.GEOM_BOX] * n, halfExtents=half,
                                          collisionFramePositions=local.tolist(),
                                          collisionFrameOrientations=[box_quat.tolist()] * n,
                                          physicsClientId=client)
        rgba = [c / 255.0 for c in PIECES[letter].colour_rgb] + [1.0]
        vis = p.createVisualShapeArray([p.GEOM_BOX] * n, halfExtents=half,
                                       visualFramePositions=local.tolist(),
                                       visualFrameOrientations=[box_quat.tolist()] * n,
                                       rgbaColors=[rgba] * n, physicsClientId=client)
        r_canon = matrix_from_quaternion(quaternion_xyzw)
        r_body = r_canon @ axes
        pos_body = np.asarray(position_m, float) + r_canon @ com
        body = p.createMultiBody(mass, col, vis, basePosition=pos_body.tolist(),
                                 baseOrientation=quaternion_from_matrix(r_body).tolist(),
                                 physicsClientId=client)
        p.changeDynamics(body, -1, localInertiaDiagonal=eigvals.tolist(),
                         lateralFriction=self.params.friction_piece_table[letter]
                         / self._table_friction,
                         restitution=self._piece_restitution, rollingFriction=0.0,
                         spinningFriction=0.0, linearDamping=0.0, angularDamping=0.0,
                         physicsClientId=client)
        self.pieces[letter] = PieceBody(letter, body, pitch, size, com, axes)
        return body

    def apply_gripper_contact(self, body_id: int, link_ids: list[int]) -> None:
        """Give robot links the restitution that realises the piece-gripper coefficient."""
        for link in link_ids:
            p.changeDynamics(body_id, link, restitution=self.gripper_restitution,
                             physicsClientId=self.client)

    # --- simulation -----------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        """Advance physics by n steps and the simulated clock by n * dt."""
        for _ in range(n):
            p.stepSimulation(physicsClientId=self.client)
        self.sim_time_s += n * self.dt_s

    def remove_piece(self, letter: str) -> None:
        """Take a piece out of the cell (it has been placed in the bin and carried away)."""
        body = self.pieces.pop(letter)
        p.removeBody(body.body_id, physicsClientId=self.client)
        self.removed.add(letter)

    def close(self) -> None:
        """Disconnect the pybullet client."""
        if self.client >= 0 and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = -1

    def detach(self) -> int:
        """Give up the pybullet client without disconnecting it, for a new `SimWorld` to
        start over in; this world is closed."""
        client, self.client = self.client, -1
        return client

    # --- state ----------------------------------------------------------------------------
    @property
    def piece_ids(self) -> dict[str, int]:
        """Letter -> body id of the pieces still in the world."""
        return {k: b.body_id for k, b in self.pieces.items()}

    def piece_at_body(self, body_id: int) -> str | None:
        """The letter of a piece body, or None."""
        for k, b in self.pieces.items():
            if b.body_id == body_id:
                return k
        return None

    def piece_pose(self, letter: str) -> tuple[np.ndarray, np.ndarray]:
        """World pose of the piece's canonical frame: position (3,), rotation (3x3)."""
        b = self.pieces[letter]
        pos, quat = p.getBasePositionAndOrientation(b.body_id, physicsClientId=self.client)
        r_body = matrix_from_quaternion(quat)
        r_canon = r_body @ b.principal_to_canonical.T
        return np.asarray(pos) - r_canon @ b.com_canonical_m, r_canon

    def cube_centres(self, letter: str) -> np.ndarray:
        """World centres (N, 3) of the piece's cubes."""
        origin, rot = self.piece_pose(letter)
        return origin + self.pieces[letter].canonical_offsets_m() @ rot.T

    def geometries(self) -> list[PieceGeometry]:
        """Exact geometry of every piece in the world (for evaluation and the virtual world)."""
        out = []
        for k in self.pieces:
            _, rot = self.piece_pose(k)
            out.append(PieceGeometry(k, self.cube_centres(k), rot, self.cfg.task.cube_size_m))
        return out

    def blocks(self) -> list[dict]:
        """Every piece in the world in the run summary's BLOCK form."""
        out = []
        for k in self.pieces:
            _, rot = self.piece_pose(k)
            out.append(block(k, quaternion_from_matrix(rot), self.cube_centres(k)))
        return out

    def velocities(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Linear and angular velocity of every piece."""
        out = {}
        for k, b in self.pieces.items():
            lin, ang = p.getBaseVelocity(b.body_id, physicsClientId=self.client)
            out[k] = (np.asarray(lin), np.asarray(ang))
        return out

    def at_rest(self, lin_mps: float = 0.003, ang_rad_s: float = 0.05) -> bool:
        """True when every piece moves slower than the given speeds."""
        return all(np.linalg.norm(v) < lin_mps and np.linalg.norm(w) < ang_rad_s
                   for v, w in self.velocities().values())

    def settle(self, max_time_s: float = 5.0, min_time_s: float = 0.0) -> float:
        """Step until every piece is at rest, for at least `min_time_s` and at most
        `max_time_s` (or min_time_s if larger); returns the sim seconds used."""
        start = self.sim_time_s
        while self.sim_time_s - start < max(max_time_s, min_time_s):
            self.step(8)
            if self.sim_time_s - start >= min_time_s and self.at_rest():
                break
        return self.sim_time_s - start

    def lost_pieces(self) -> list[str]:
        """Pieces that left the table or the workspace (their centre of mass is outside the
        workspace rectangle, below the table top or above the robot's reach - the safety box's
        top -, or no longer a finite point: the physics blew up)."""
        lo = np.asarray(self.cfg.workspace.min_m)
        hi = np.asarray(self.cfg.workspace.max_m)
        ceiling = float(self.cfg.safety.tcp_max_m[2])
        lost = []
        for k in self.pieces:
            com = self.cube_centres(k).mean(axis=0)
            if not np.all(np.isfinite(com)) or com[2] < 0.0 or com[2] > ceiling \
                    or np.any(com[:2] < lo) or np.any(com[:2] > hi):
                lost.append(k)
        return lost
