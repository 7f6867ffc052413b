"""UR5 kinematics (pure numpy): DH forward kinematics, Jacobian, analytic IK."""

import math

import numpy as np
import pytest

from soma_bt.robot import ur5
from soma_bt.robot.gripper import GripperGeometry

P = ur5.UR5
TOOL = GripperGeometry().tcp_transform()
HOME = np.array([-1.847, -1.813, 1.812, -1.569, -1.571, -0.276])


def _down(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


def test_fk_zero_pose_matches_the_dh_table_by_hand():
    t = ur5.fk(np.zeros(6))
    d, a = P.d_m, P.a_m
    # Arm stretched along -x; the wrist offsets d4, d6 along -y; d5 down from the shoulder.
    assert np.allclose(t[:3, 3], [a[1] + a[2], -(d[3] + d[5]), d[0] - d[4]], atol=1e-12)
    assert np.allclose(t[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    assert np.allclose(t[:3, 3], [-0.81725, -0.19145, -0.005491], atol=1e-6)


def test_fk_all_chains_the_dh_transforms():
    q = np.array([0.3, -1.2, 1.0, -0.4, 0.7, 2.0])
    frames = ur5.fk_all(q)
    assert len(frames) == 7 and np.allclose(frames[0], np.eye(4))
    for i in range(6):
        ct, st = math.cos(q[i]), math.sin(q[i])
        rz = np.array([[ct, -st, 0, 0], [st, ct, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        assert np.allclose(frames[i + 1], frames[i] @ rz @ P.dh_link_transform(i), atol=1e-12)
    assert np.allclose(ur5.fk(q, tool_offset=TOOL), frames[-1] @ TOOL)


def test_jacobian_matches_finite_differences_of_fk():
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(-math.pi, math.pi, 6)
        jac = ur5.jacobian(q, tool_offset=TOOL)
        t0 = ur5.fk(q, tool_offset=TOOL)
        h = 1e-7
        for i in range(6):
            dq = np.zeros(6)
            dq[i] = h
            t1 = ur5.fk(q + dq, tool_offset=TOOL)
            num = ur5.pose_error(t1, t0) / h
            assert np.allclose(jac[:, i], num, atol=1e-5)


def test_ik_all_contains_the_configuration_that_made_the_pose():
    rng = np.random.default_rng(4)
    for _ in range(200):
        q = rng.uniform(-math.pi, math.pi, 6)
        t = ur5.fk(q)
        sols = ur5.ik_all(t)
        assert 1 <= len(sols) <= 8
        for s in sols:
            assert np.linalg.norm(ur5.pose_error(t, ur5.fk(s))) < 1e-8
        wrapped = [np.arctan2(np.sin(s - q), np.cos(s - q)) for s in sols]
        assert min(np.max(np.abs(w)) for w in wrapped) < 1e-6


def test_ik_reaches_random_tool_down_workspace_poses_within_1mm():
    rng = np.random.default_rng(5)
    for _ in range(60):
        target = np.eye(4)
        target[:3, :3] = _down(rng.uniform(-math.pi, math.pi))
        target[:3, 3] = (rng.uniform(-0.22, 0.22), rng.uniform(0.28, 0.62),
                         rng.uniform(0.02, 0.30))
        q = ur5.ik(target, HOME, tool_offset=TOOL)
        assert q is not None
        reached = ur5.fk(q, tool_offset=TOOL)
        assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) < 1e-3
        assert np.linalg.norm(ur5.rotation_error(target[:3, :3], reached[:3, :3])) < 1e-4
        assert np.all(q >= np.asarray(P.q_min_rad)) and np.all(q <= np.asarray(P.q_max_rad))
        # Nearest to the seed among every valid analytic solution.
        others = []
        for s in ur5.ik_all(target, tool_offset=TOOL, q6_default=HOME[5]):
            s = np.array([ur5._wrap_near(v, r) for v, r in zip(s, HOME, strict=True)])
            others.append(float(np.sum((s - HOME) ** 2)))
        assert float(np.sum((q - HOME) ** 2)) <= min(others) + 1e-6


def test_ik_wraps_angles_next_to_the_seed():
    q_true = np.array([0.4, -1.3, 1.5, -1.8, -1.6, -0.2])
    seed = q_true.copy()
    seed[5] += 2 * math.pi - 0.05
    seed[0] -= 2 * math.pi
    q = ur5.ik(ur5.fk(q_true), seed)
    assert q is not None
    assert abs(q[5] - (q_true[5] + 2 * math.pi)) < 1e-6
    assert abs(q[0] - (q_true[0] - 2 * math.pi)) < 1e-6


def test_ik_unreachable_pose_returns_none():
    target = np.eye(4)
    target[:3, 3] = (1.5, 0.2, 0.3)
    assert ur5.ik(target, HOME) is None
    assert ur5.ik_all(target) == []


def test_params_carry_the_published_numbers():
    assert P.d_m == (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823)
    assert P.a_m == (0.0, -0.425, -0.39225, 0.0, 0.0, 0.0)
    assert sum(P.mass_kg) == pytest.approx(16.9939)
    assert P.torque_max_nm == (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)
    assert all(v == pytest.approx(math.pi) for v in P.qd_max_rad_s)
    assert all(min(i) > 0 for i in P.inertia_diag_kgm2)


def test_gripper_tcp_offset_from_body_and_pads():
    g = GripperGeometry()
    assert g.tcp_offset_m == pytest.approx(0.090 + 0.045 - 0.015)
    assert g.finger_travel_m == pytest.approx(0.0425)
    assert g.finger_position_m(0.2) == pytest.approx(0.0425)
    assert np.allclose(g.tcp_transform()[:3, 3], [0, 0, 0.12])
