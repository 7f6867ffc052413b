"""The simulated UR5 + gripper in pybullet: URDF frames vs the DH model, models, motors."""

import colorsys
import math
import re
import subprocess
import sys

import numpy as np
import pybullet as p
import pytest

from soma_bt.cell.sim.robot import SimRobot, pybullet_pose, quat_from_matrix
from soma_bt.cell.sim.urdf import ur5_gripper_urdf, write_urdf
from soma_bt.robot import ur5
from soma_bt.robot.gripper import GripperGeometry

CAMERA = np.array([[1.0, 0, 0, 0.0], [0, 1, 0, 0.085], [0, 0, 1, 0.03], [0, 0, 0, 1]])


@pytest.fixture
def client():
    cid = p.connect(p.DIRECT)
    p.setGravity(0, 0, -9.81, physicsClientId=cid)
    yield cid
    p.disconnect(cid)


@pytest.fixture
def robot(client):
    return SimRobot(client, camera_in_flange=CAMERA)


def test_fk_agrees_with_pybullet_tool0_at_50_configurations(client):
    robot = SimRobot(client, (0.1, -0.05, 0.0), 0.4, camera_in_flange=CAMERA)
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(-math.pi, math.pi, 6)
        robot.reset_joints(q)
        flange = robot.flange_pose()
        model = robot.base_pose @ ur5.fk(q)
        assert np.linalg.norm(flange[:3, 3] - model[:3, 3]) < 1e-3
        assert np.linalg.norm(ur5.rotation_error(flange[:3, :3], model[:3, :3])) < 1e-3
        assert np.allclose(robot.joint_positions(), q, atol=1e-9)


def test_tcp_and_camera_frames_hang_off_the_flange(robot):
    robot.reset_joints(np.array([0.3, -1.4, 1.2, -1.3, -1.5, 0.6]))
    flange = robot.flange_pose()
    pos, quat = robot.tcp_pose()
    assert np.allclose(pybullet_pose(pos, quat), flange @ robot.gripper.tcp_transform(), atol=1e-6)
    assert np.allclose(robot.camera_pose(), flange @ CAMERA, atol=1e-6)


def test_pybullet_jacobian_and_mass_matrix_match_the_models(robot):
    q = np.array([-1.5, -1.7, 1.8, -1.6, -1.57, 0.2])
    jac = robot.tcp_jacobian(q)
    assert np.allclose(jac, ur5.jacobian(q, tool_offset=robot.tcp_offset), atol=1e-6)
    m = robot.mass_matrix(q)
    assert m.shape == (6, 6) and np.allclose(m, m.T, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(m) > 0)


def test_effective_mass_is_positive_and_direction_dependent(robot):
    q = robot.default_home_q()
    masses = {name: robot.effective_mass(np.array(n), q)
              for name, n in {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1)}.items()}
    assert all(v > 0 for v in masses.values())
    assert max(masses.values()) / min(masses.values()) > 1.5
    assert robot.effective_mass(np.array([0, 0, -2.0]), q) == pytest.approx(masses["z"])
    # Bounded by the total moving mass (arm links + gripper).
    total = sum(robot.params.mass_kg) + robot.gripper.mass_kg
    assert max(masses.values()) < total


def test_motors_hold_the_arm_against_gravity(client, robot):
    q = robot.default_home_q()
    robot.reset_joints(q)
    for _ in range(240):
        p.stepSimulation(physicsClientId=client)
    assert np.max(np.abs(robot.joint_positions() - q)) < 1e-4


def test_arm_follows_a_velocity_command_within_the_speed_limit(client, robot):
    q0 = robot.default_home_q()
    robot.reset_joints(q0)
    qd = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 5.0])  # above the 3.14 rad/s limit
    q = q0.copy()
    dt = 1.0 / 240.0
    for _ in range(120):
        robot.command_joints(q, qd)
        q = q + qd * dt
        p.stepSimulation(physicsClientId=client)
    assert abs(robot.joint_velocities()[5]) <= math.pi + 1e-3
    assert abs(robot.joint_velocities()[5]) > 3.0


def test_gripper_moves_at_the_finger_speed(client, robot):
    robot.reset_joints(robot.default_home_q(), opening_m=0.0)
    robot.command_gripper(0.08)
    for _ in range(24):  # 0.1 s
        p.stepSimulation(physicsClientId=client)
    g = robot.gripper
    assert robot.gripper_opening() == pytest.approx(2 * g.finger_speed_mps * 0.1, rel=0.15)
    for _ in range(120):
        p.stepSimulation(physicsClientId=client)
    assert robot.gripper_opening() == pytest.approx(0.08, abs=1e-3)
    assert np.allclose(robot.finger_positions(), 0.04, atol=1e-3)


def test_gripper_moves_at_a_given_speed(client, robot):
    """`speed_mps` replaces the finger speed (a pick closes at the grasp speed)."""
    robot.reset_joints(robot.default_home_q(), opening_m=0.08)
    speed = robot.gripper.grasp_speed_mps
    robot.command_gripper(0.0, speed_mps=speed)
    for _ in range(48):  # 0.2 s
        p.stepSimulation(physicsClientId=client)
    assert robot.gripper_opening() == pytest.approx(0.08 - 2 * speed * 0.2, rel=0.05)
    assert np.allclose(robot.finger_velocities(), -speed, rtol=0.05)


def test_ik_tcp_with_base_offset_and_yaw(client):
    robot = SimRobot(client, (0.05, -0.02, 0.0), -0.3, camera_in_flange=CAMERA)
    rng = np.random.default_rng(2)
    for _ in range(10):
        pos = np.array([rng.uniform(-0.2, 0.2), rng.uniform(0.3, 0.6), rng.uniform(0.02, 0.3)])
        yaw = rng.uniform(-math.pi, math.pi)
        c, s = math.cos(yaw), math.sin(yaw)
        quat = quat_from_matrix(np.array([[c, s, 0], [s, -c, 0], [0, 0, -1.0]]))
        q = robot.ik_tcp(pos, quat, robot.default_home_q())
        assert q is not None
        robot.reset_joints(q)
        got_pos, got_quat = robot.tcp_pose()
        assert np.linalg.norm(got_pos - pos) < 1e-3
        assert abs(abs(float(np.dot(got_quat, quat))) - 1.0) < 1e-6
    assert robot.ik_tcp(np.array([2.0, 0.0, 0.2]), quat) is None


def test_links_and_joints_are_what_the_lead_needs(robot):
    assert len(robot.arm_joints) == 6 and len(robot.finger_joints) == 2
    assert len(robot.finger_link_ids) == 2
    assert set(robot.finger_link_ids) <= set(robot.link_ids) and -1 in robot.link_ids
    info = [p.getJointInfo(robot.body_id, j, physicsClientId=robot.client)
            for j in robot.arm_joints]
    assert [i[10] for i in info] == list(robot.params.torque_max_nm)
    assert all(i[2] == p.JOINT_REVOLUTE for i in info)
    fingers = [p.getJointInfo(robot.body_id, j, physicsClientId=robot.client)
               for j in robot.finger_joints]
    assert all(f[2] == p.JOINT_PRISMATIC for f in fingers)
    # No collision shapes on the tcp and camera frames, real ones on the pads.
    assert p.getCollisionShapeData(robot.body_id, robot.tcp_link, physicsClientId=robot.client) \
        == ()
    assert p.getCollisionShapeData(robot.body_id, robot.camera_link,
                                   physicsClientId=robot.client) == ()
    for link in robot.finger_link_ids:
        assert len(p.getCollisionShapeData(robot.body_id, link, physicsClientId=robot.client)) == 1


def test_urdf_colours_are_low_saturation_greys():
    text = ur5_gripper_urdf(ur5.UR5, GripperGeometry(), CAMERA)
    colours = re.findall(r'rgba="([^"]+)"', text)
    assert colours
    for rgba in colours:
        r, g, b, _ = (float(v) for v in rgba.split())
        assert colorsys.rgb_to_hsv(r, g, b)[1] < 0.1


def test_processes_with_one_set_up_share_one_urdf_file(tmp_path):
    first = write_urdf(ur5.UR5, GripperGeometry(), CAMERA)
    again = write_urdf(ur5.UR5, GripperGeometry(), CAMERA)
    other = write_urdf(ur5.UR5, GripperGeometry(),
                       CAMERA @ pybullet_pose([0, 0, 0.01], [0, 0, 0, 1]))
    script = ("import numpy as np; from soma_bt.cell.sim.urdf import write_urdf; "
              "from soma_bt.robot import ur5; from soma_bt.robot.gripper import GripperGeometry; "
              f"print(write_urdf(ur5.UR5, GripperGeometry(), np.array({CAMERA.tolist()})))")
    elsewhere = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                               check=True).stdout.strip()
    assert first == again and str(first) == elsewhere and first.read_text().startswith("<")
    assert other != first and other.parent == first.parent
    assert write_urdf(ur5.UR5, GripperGeometry(), CAMERA, directory=tmp_path).parent == tmp_path
