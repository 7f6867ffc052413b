"""The simulated UR5 + gripper inside an existing pybullet client.

The arm is driven only through pybullet's own joint motors (position control with a velocity
feed-forward, the UR5 torque limits as maximum forces and its joint velocity limit), so its
inertia takes part in every contact. `reset_joints` is for set-up only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from soma_bt.cell.sim.urdf import (
    ARM_JOINTS,
    ARM_LINKS,
    FINGER_JOINTS,
    FINGER_LINKS,
    write_urdf,
)
from soma_bt.physics.impulse import effective_mass
from soma_bt.robot import ur5
from soma_bt.robot.gripper import GripperGeometry
from soma_bt.robot.ur5 import UR5, UR5Params
from soma_bt.transforms import pose_of


@dataclass(frozen=True)
class MotorGains:
    """pybullet motor gains. Each step a motor drives its joint velocity to
    qd_target + position_gain * (q_target - q) / dt (velocity_gain weights the velocity term),
    within its force limit."""

    arm_position_gain: float = 0.3
    arm_velocity_gain: float = 1.0
    finger_position_gain: float = 0.2
    finger_velocity_gain: float = 1.0


def default_camera_in_flange() -> np.ndarray:
    """Placeholder hand-eye transform: optical centre 85 mm along tool y, 30 mm along tool z,
    optical axes parallel to the tool axes (the cell file's default)."""
    t = np.eye(4)
    t[:3, 3] = (0.0, 0.085, 0.03)
    return t


def pybullet_pose(position: np.ndarray | tuple, quat_xyzw: np.ndarray | tuple) -> np.ndarray:
    """4x4 transform of a position (3,) and a quaternion [x, y, z, w], by pybullet's own
    quaternion -> matrix conversion (not `transforms.matrix_from_quaternion`'s floats)."""
    return pose_of(position, np.asarray(p.getMatrixFromQuaternion(quat_xyzw)).reshape(3, 3))


def quat_from_matrix(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion [x, y, z, w] of a 3x3 rotation matrix (Shepperd's method).

    Not `transforms.quaternion_from_matrix`: it picks its branch otherwise (trace >= every
    diagonal entry), and the arm's targets and the virtual world's pieces take its floats."""
    m = np.asarray(rot, float)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    diag = (m[0, 0], m[1, 1], m[2, 2])
    if trace >= max(diag):
        s = 2.0 * math.sqrt(1.0 + trace)
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s,
                      (m[1, 0] - m[0, 1]) / s, 0.25 * s])
    else:
        i = int(np.argmax(diag))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1e-300, 1.0 + m[i, i] - m[j, j] - m[k, k]))
        q = np.zeros(4)
        q[i] = 0.25 * s
        q[j] = (m[j, i] + m[i, j]) / s
        q[k] = (m[k, i] + m[i, k]) / s
        q[3] = (m[k, j] - m[j, k]) / s
    return q / np.linalg.norm(q)


class SimRobot:
    """UR5 + two-finger gripper loaded as one fixed-base multibody into `client`."""

    def __init__(self, client: int, base_position_m: np.ndarray | tuple = (0.0, 0.0, 0.0),
                 base_yaw_rad: float = 0.0, params: UR5Params = UR5,
                 gripper: GripperGeometry | None = None,
                 camera_in_flange: np.ndarray | None = None,
                 gains: MotorGains | None = None) -> None:
        self.client = client
        self.params = params
        self.gripper = GripperGeometry() if gripper is None else gripper
        self.gains = MotorGains() if gains is None else gains
        self.camera_in_flange = (default_camera_in_flange() if camera_in_flange is None
                                 else np.asarray(camera_in_flange, float))
        self.tcp_offset = self.gripper.tcp_transform()
        base_quat = p.getQuaternionFromEuler([0.0, 0.0, base_yaw_rad])
        self.base_pose = pybullet_pose(np.asarray(base_position_m, float), base_quat)
        self._base_inv = np.linalg.inv(self.base_pose)
        path = write_urdf(params, self.gripper, self.camera_in_flange)
        self.body_id = p.loadURDF(str(path), basePosition=list(base_position_m),
                                  baseOrientation=base_quat, useFixedBase=True,
                                  flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client)
        joints, links = {}, {}
        for j in range(p.getNumJoints(self.body_id, physicsClientId=client)):
            info = p.getJointInfo(self.body_id, j, physicsClientId=client)
            joints[info[1].decode()] = j
            links[info[12].decode()] = j
        self.arm_joints: tuple[int, ...] = tuple(joints[n] for n in ARM_JOINTS)
        self.finger_joints: tuple[int, ...] = tuple(joints[n] for n in FINGER_JOINTS)
        self.arm_link_ids: tuple[int, ...] = tuple(links[n] for n in ARM_LINKS)
        self.finger_link_ids: tuple[int, ...] = tuple(links[n] for n in FINGER_LINKS)
        self.tool0_link: int = links["tool0"]
        self.gripper_body_link: int = links["gripper_body"]
        self.tcp_link: int = links["tcp"]
        self.camera_link: int = links["camera"]
        self.link_ids: tuple[int, ...] = (-1, *sorted(links.values()))
        for link in self.link_ids:
            p.changeDynamics(self.body_id, link, linearDamping=0.0, angularDamping=0.0,
                             jointDamping=0.0, physicsClientId=client)
        for j, qd_max in zip(self.arm_joints, params.qd_max_rad_s, strict=True):
            p.changeDynamics(self.body_id, j, maxJointVelocity=qd_max, physicsClientId=client)
        for link in self.finger_link_ids:
            p.changeDynamics(self.body_id, link, lateralFriction=1.0, physicsClientId=client)
        self.commanded_q = np.zeros(6)
        self.commanded_qd = np.zeros(6)
        self.held_piece: str | None = None
        self.held_body: int | None = None
        self._held_constraint: int | None = None
        self.reset_joints(self.default_home_q())

    # --- set-up ---------------------------------------------------------------------------
    def default_home_q(self) -> np.ndarray:
        """An elbow-up, tool-down configuration with the TCP 0.30 m above the table, 0.40 m in
        front of the base along world +y."""
        target = np.eye(4)
        target[:3, :3] = np.diag([1.0, -1.0, -1.0])
        target[:3, 3] = self.base_pose[:3, 3] + (0.0, 0.40, 0.30)
        q = ur5.elbow_up(self._base_inv @ target, self.params, self.tcp_offset)
        if q is None:
            return np.array(ur5.HOME_Q)
        return q

    def reset_joints(self, q: np.ndarray, opening_m: float | None = None) -> None:
        """Set-up only: put the arm (and the fingers) at rest at q and hold it there."""
        q = np.asarray(q, float)
        for j, v in zip(self.arm_joints, q, strict=True):
            p.resetJointState(self.body_id, j, float(v), 0.0, physicsClientId=self.client)
        finger = self.gripper.finger_position_m(0.0 if opening_m is None else opening_m)
        for j in self.finger_joints:
            p.resetJointState(self.body_id, j, finger, 0.0, physicsClientId=self.client)
        self.command_joints(q, np.zeros(6))
        self.command_gripper(2.0 * finger)

    # --- commands -------------------------------------------------------------------------
    def command_joints(self, q_target: np.ndarray, qd_target: np.ndarray | None = None) -> None:
        """Set the arm motors' position and velocity targets (torque limits as max forces)."""
        q_target = np.asarray(q_target, float)
        qd = np.zeros(6) if qd_target is None else np.asarray(qd_target, float)
        self.commanded_q = q_target.copy()
        self.commanded_qd = qd.copy()
        g = self.gains
        p.setJointMotorControlArray(
            self.body_id, list(self.arm_joints), p.POSITION_CONTROL,
            targetPositions=q_target.tolist(), targetVelocities=qd.tolist(),
            forces=list(self.params.torque_max_nm),
            positionGains=[g.arm_position_gain] * 6, velocityGains=[g.arm_velocity_gain] * 6,
            physicsClientId=self.client)

    def command_gripper(self, opening_m: float, force_n: float | None = None,
                        speed_mps: float | None = None) -> None:
        """Drive both fingers towards an opening between the pads, each at `speed_mps` (default:
        the finger speed), pushing with at most `force_n` each (default: the maximum grip
        force)."""
        target = self.gripper.finger_position_m(opening_m)
        speed = self.gripper.finger_speed_mps if speed_mps is None else speed_mps
        force = self.gripper.max_force_n if force_n is None else min(force_n,
                                                                     self.gripper.max_force_n)
        for j in self.finger_joints:
            p.setJointMotorControl2(self.body_id, j, p.POSITION_CONTROL, targetPosition=target,
                                    targetVelocity=0.0, force=force, maxVelocity=speed,
                                    positionGain=self.gains.finger_position_gain,
                                    velocityGain=self.gains.finger_velocity_gain,
                                    physicsClientId=self.client)

    def hold_fingers(self, force_n: float | None = None) -> None:
        """Stop both fingers where they are now, resisting with at most `force_n` each."""
        force = self.gripper.max_force_n if force_n is None else min(force_n,
                                                                     self.gripper.max_force_n)
        for j, q in zip(self.finger_joints, self.finger_positions(), strict=True):
            p.setJointMotorControl2(self.body_id, j, p.POSITION_CONTROL, targetPosition=float(q),
                                    targetVelocity=0.0, force=force,
                                    maxVelocity=self.gripper.finger_speed_mps,
                                    positionGain=self.gains.finger_position_gain,
                                    velocityGain=self.gains.finger_velocity_gain,
                                    physicsClientId=self.client)

    # --- holding a piece -----------------------------------------------------------------
    def attach(self, body_id: int, letter: str, max_force_n: float = 100.0) -> int:
        """Hold a piece the fingers are gripping: a fixed constraint TCP <-> piece at their
        *current* relative pose (nothing is moved; from now on the arm carries the piece
        through the constraint). Returns the constraint id."""
        if self._held_constraint is not None:
            raise RuntimeError(f"already holding {self.held_piece}")
        parent = p.getLinkState(self.body_id, self.tcp_link, computeForwardKinematics=1,
                                physicsClientId=self.client)
        child_pos, child_quat = p.getBasePositionAndOrientation(body_id,
                                                                physicsClientId=self.client)
        rel = (np.linalg.inv(pybullet_pose(parent[0], parent[1]))
               @ pybullet_pose(child_pos, child_quat))
        cid = p.createConstraint(self.body_id, self.tcp_link, body_id, -1, p.JOINT_FIXED,
                                 [0.0, 0.0, 0.0], rel[:3, 3].tolist(), [0.0, 0.0, 0.0],
                                 parentFrameOrientation=quat_from_matrix(rel[:3, :3]).tolist(),
                                 childFrameOrientation=[0.0, 0.0, 0.0, 1.0],
                                 physicsClientId=self.client)
        p.changeConstraint(cid, maxForce=max_force_n, physicsClientId=self.client)
        self._held_constraint, self.held_piece, self.held_body = cid, letter, body_id
        return cid

    def release(self) -> str | None:
        """Remove the holding constraint; returns the letter that was held (or None)."""
        letter = self.held_piece
        if self._held_constraint is not None:
            p.removeConstraint(self._held_constraint, physicsClientId=self.client)
        self._held_constraint, self.held_piece, self.held_body = None, None, None
        return letter

    # --- state ----------------------------------------------------------------------------
    def joint_positions(self) -> np.ndarray:
        """Arm joint angles (6,) rad."""
        states = p.getJointStates(self.body_id, self.arm_joints, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def joint_velocities(self) -> np.ndarray:
        """Arm joint velocities (6,) rad/s."""
        states = p.getJointStates(self.body_id, self.arm_joints, physicsClientId=self.client)
        return np.array([s[1] for s in states])

    def finger_positions(self) -> np.ndarray:
        """Both finger joint positions (2,) m (0 = closed)."""
        states = p.getJointStates(self.body_id, self.finger_joints, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def finger_velocities(self) -> np.ndarray:
        """Both finger joint velocities (2,) m/s (positive = opening)."""
        states = p.getJointStates(self.body_id, self.finger_joints, physicsClientId=self.client)
        return np.array([s[1] for s in states])

    def gripper_opening(self) -> float:
        """Distance between the finger pads' inner faces, m."""
        return float(np.sum(self.finger_positions()))

    def _link_frame(self, link: int) -> np.ndarray:
        state = p.getLinkState(self.body_id, link, computeForwardKinematics=1,
                               physicsClientId=self.client)
        return pybullet_pose(state[4], state[5])

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World TCP position (3,) and orientation quaternion [x, y, z, w] (4,)."""
        state = p.getLinkState(self.body_id, self.tcp_link, computeForwardKinematics=1,
                               physicsClientId=self.client)
        return np.asarray(state[4]), np.asarray(state[5])

    def tcp_velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """World linear (3,) m/s and angular (3,) rad/s velocity of the TCP."""
        state = p.getLinkState(self.body_id, self.tcp_link, computeLinkVelocity=1,
                               computeForwardKinematics=1, physicsClientId=self.client)
        return np.asarray(state[6]), np.asarray(state[7])

    def flange_pose(self) -> np.ndarray:
        """4x4 world <- tool0 (flange) transform."""
        return self._link_frame(self.tool0_link)

    def camera_pose(self) -> np.ndarray:
        """4x4 world <- camera (OpenCV optical frame) transform."""
        return self._link_frame(self.camera_link)

    # --- models ---------------------------------------------------------------------------
    def _all_positions(self, q: np.ndarray | None) -> list[float]:
        q = self.joint_positions() if q is None else np.asarray(q, float)
        return [*q.tolist(), *self.finger_positions().tolist()]

    def mass_matrix(self, q: np.ndarray | None = None) -> np.ndarray:
        """(6, 6) joint-space mass matrix of the arm (fingers locked) at q (default: now)."""
        m = p.calculateMassMatrix(self.body_id, self._all_positions(q),
                                  physicsClientId=self.client)
        return np.asarray(m)[:6, :6]

    def tcp_jacobian(self, q: np.ndarray | None = None) -> np.ndarray:
        """(6, 6) world-frame TCP Jacobian (linear rows, then angular) of the arm joints."""
        pos = self._all_positions(q)
        zeros = [0.0] * len(pos)
        lin, ang = p.calculateJacobian(self.body_id, self.tcp_link, [0.0, 0.0, 0.0], pos,
                                       zeros, zeros, physicsClientId=self.client)
        return np.vstack([np.asarray(lin), np.asarray(ang)])[:, :6]

    def effective_mass(self, direction_world: np.ndarray, q: np.ndarray | None = None) -> float:
        """Apparent mass (kg) of the arm at the TCP along a world direction (the paper's eq (6)
        manipulator term, `physics.impulse.effective_mass`, with this arm's J and M)."""
        return effective_mass(self.tcp_jacobian(q), self.mass_matrix(q), direction_world)

    # --- kinematics helpers (numpy model, base <-> world) ---------------------------------
    def world_to_base(self, t_world: np.ndarray) -> np.ndarray:
        """A 4x4 world pose expressed in the robot base frame."""
        return self._base_inv @ t_world

    def fk_tcp_world(self, q: np.ndarray) -> np.ndarray:
        """4x4 world TCP pose of q from the numpy DH model."""
        return self.base_pose @ ur5.fk(q, self.params, self.tcp_offset)

    def ik_tcp(self, pos: np.ndarray, quat_xyzw: np.ndarray,
               q_seed: np.ndarray | None = None) -> np.ndarray | None:
        """Arm joints putting the TCP at a world pose (nearest the seed, default: the current
        joints); None when unreachable."""
        seed = self.joint_positions() if q_seed is None else np.asarray(q_seed, float)
        target = self.world_to_base(pybullet_pose(pos, quat_xyzw))
        return ur5.ik(target, seed, self.params, self.tcp_offset)
