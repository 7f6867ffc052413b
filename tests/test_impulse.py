"""The impulse model (paper §3): hand-computed cases, and against pybullet collisions."""

import math

import numpy as np
import pybullet as p
import pytest

from soma_bt.cell.config import CellConfig
from soma_bt.cell.sim.world import SimWorld
from soma_bt.physics.impulse import (
    RigidBody,
    arm_piece_impulse,
    classify_contact,
    contact_jacobian,
    distance_for_strike_speed,
    effective_mass,
    heavy_arm_impulse,
    pair_impulse,
    piece_inertia,
    planar_body,
    post_impact_speeds,
    post_impact_velocity,
    restitution_velocity_change,
    sliding_displacement,
    sliding_distance,
    sliding_time,
    sliding_velocity,
    strike_speed_for_distance,
)
from soma_bt.physics.params import nominal_params
from soma_bt.transforms import quaternion_from_matrix, rot_z

CFG = CellConfig()
S = CFG.task.cube_size_m
X = np.array([1.0, 0.0, 0.0])


def _ball(m: float, v: float = 0.0) -> RigidBody:
    return RigidBody(m, np.eye(3) * 1e-4, np.array([v, 0.0, 0.0]))


# --- hand-computed cases ---------------------------------------------------------------------

def test_restitution_law_eq1():
    assert restitution_velocity_change([1.0, 0, 0], [0.2, 0, 0], X, 0.5) == pytest.approx(-1.2)
    assert restitution_velocity_change([0, 2.0, 0], [0, 0, 0], X, 0.5) == pytest.approx(0.0)


def test_equal_masses_elastic_exchange_velocities():
    r = pair_impulse(_ball(0.04, 0.8), _ball(0.04), np.zeros(3), np.zeros(3), X, 1.0)
    assert r.a.velocity_mps[0] == pytest.approx(0.0, abs=1e-12)
    assert r.b.velocity_mps[0] == pytest.approx(0.8)
    assert r.impulse_ns == pytest.approx(0.04 * 0.8)


def test_plastic_impact_common_velocity_and_momentum():
    r = pair_impulse(_ball(0.03, 0.9), _ball(0.06, 0.1), np.zeros(3), np.zeros(3), X, 0.0)
    common = (0.03 * 0.9 + 0.06 * 0.1) / 0.09
    assert r.a.velocity_mps[0] == pytest.approx(common)
    assert r.b.velocity_mps[0] == pytest.approx(common)


def test_pair_eq25_restitution_and_separating_bodies():
    r = pair_impulse(_ball(0.03, 0.9), _ball(0.05, 0.2), np.zeros(3), np.zeros(3), X, 0.4)
    e = (r.b.velocity_mps[0] - r.a.velocity_mps[0]) / (0.9 - 0.2)
    assert e == pytest.approx(0.4)
    apart = pair_impulse(_ball(0.03, -0.5), _ball(0.05), np.zeros(3), np.zeros(3), X, 0.4)
    assert apart.impulse_ns == 0.0


def test_off_centre_impact_spin():
    # A thin rod along y (I_zz = m L^2 / 12) hit at its end by a point mass moving along +x.
    m, length, v = 0.04, 0.1, 1.0
    rod = RigidBody(m, np.diag([1.0, 1.0, m * length**2 / 12.0]))
    r_b = np.array([0.0, length / 2.0, 0.0])
    r = pair_impulse(_ball(0.02, v), rod, np.zeros(3), r_b, X, 1.0)
    # j = (1 + e) v / (1/m_a + 1/m_b + (r x n)_z^2 / I_zz)
    j = 2.0 * v / (1 / 0.02 + 1 / m + (length / 2) ** 2 / (m * length**2 / 12.0))
    assert r.impulse_ns == pytest.approx(j)
    assert r.b.velocity_mps[0] == pytest.approx(j / m)
    # r x (j x) = (0, L/2, 0) x (j, 0, 0) = (0, 0, -j L/2): clockwise spin
    assert r.b.angular_velocity_rad_s[2] == pytest.approx(-j * length / 2 / (m * length**2 / 12))
    # the contact point separates at e times the approach speed
    sep = r.b.point_velocity(r_b)[0] - r.a.velocity_mps[0]
    assert sep == pytest.approx(v)
    # energy is conserved for e = 1
    ke = (0.5 * 0.02 * r.a.velocity_mps @ r.a.velocity_mps + 0.5 * m * r.b.velocity_mps
          @ r.b.velocity_mps + 0.5 * m * length**2 / 12 * r.b.angular_velocity_rad_s[2] ** 2)
    assert ke == pytest.approx(0.5 * 0.02 * v**2)


def test_effective_mass_of_a_point_mass_arm():
    # Two prismatic joints x, y carrying masses: M = diag(m1, m2), J = I (planar point).
    jac = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    mass = np.diag([2.0, 5.0])
    assert effective_mass(jac, mass, X) == pytest.approx(2.0)
    assert effective_mass(jac, mass, [0, 1.0, 0]) == pytest.approx(5.0)
    diag = np.array([1.0, 1.0, 0.0]) / math.sqrt(2)
    assert effective_mass(jac, mass, diag) == pytest.approx(1.0 / (0.5 / 2 + 0.5 / 5))


def test_contact_jacobian_offset():
    # one revolute joint about z at the origin, TCP at (0.5, 0, 0): J = [v; w] = [0 .5 0; 0 0 1]
    jac6 = np.array([[0.0], [0.5], [0.0], [0.0], [0.0], [1.0]])
    jc = contact_jacobian(jac6, np.array([0.1, 0.0, 0.0]))  # contact 0.1 m further out
    assert jc[:, 0] == pytest.approx([0.0, 0.6, 0.0])
    with pytest.raises(ValueError):
        contact_jacobian(np.zeros((4, 2)))


def test_heavy_arm_limit_of_eq6_is_eq16():
    jac = np.eye(3)
    piece = RigidBody(0.038, np.eye(3) * 4e-6)
    v_arm = np.array([0.5, 0.0, 0.0])
    for m_arm, tol in ((1e6, 1e-5), (3.0, 0.02)):
        r = arm_piece_impulse(jac, np.eye(3) * m_arm, X, v_arm, piece, np.zeros(3), 0.6)
        heavy = heavy_arm_impulse(0.038, v_arm, np.zeros(3), X, 0.6)
        assert r.impulse_ns == pytest.approx(heavy, rel=tol)
    r = arm_piece_impulse(jac, np.eye(3) * 1e6, X, v_arm, piece, np.zeros(3), 0.6)
    assert r.piece.velocity_mps[0] == pytest.approx(post_impact_velocity(0.0, 0.5, 0.6), rel=1e-5)
    assert r.arm_contact_velocity_mps[0] == pytest.approx(0.5, abs=1e-6)


def test_eq6_finite_arm_mass_and_momentum():
    jac = np.eye(3)
    m_arm, m_piece, e, v = 2.0, 0.04, 0.5, 0.6
    r = arm_piece_impulse(jac, np.eye(3) * m_arm, X, [v, 0, 0], RigidBody(m_piece), np.zeros(3), e)
    v_arm_after, v_piece_after = post_impact_speeds(v, 0.0, e, m_arm, m_piece)
    assert r.piece.velocity_mps[0] == pytest.approx(v_piece_after)
    assert r.arm_contact_velocity_mps[0] == pytest.approx(v_arm_after)
    assert m_arm * v == pytest.approx(m_arm * v_arm_after + m_piece * v_piece_after)
    assert v_piece_after - v_arm_after == pytest.approx(e * v)
    assert r.delta_joint_velocity_rad_s == pytest.approx([v_arm_after - v, 0, 0])


def test_eq6_off_centre_piece_spins():
    m = 0.038
    _, inertia = piece_inertia("L", m, S)
    piece = planar_body(m, inertia, np.zeros(3))
    lever = np.array([-0.02, -0.01, 0.0])  # hit on the back face, below the centre of mass
    r = arm_piece_impulse(np.eye(3), np.eye(3) * 1e6, X, [0.5, 0, 0], piece, lever, 0.6)
    w_env = 1 / m + (lever[1] ** 2) / inertia[2, 2]
    assert r.impulse_ns == pytest.approx(1.6 * 0.5 / w_env, rel=1e-5)
    assert r.piece.angular_velocity_rad_s[2] > 0  # pushed +x below the centre: counter-clockwise
    assert r.piece.velocity_mps[0] < post_impact_velocity(0.0, 0.5, 0.6)


def test_eq20_post_impact_velocity():
    assert post_impact_velocity(0.0, 0.5, 0.6) == pytest.approx(0.8)
    assert post_impact_velocity(0.2, 0.5, 0.5) == pytest.approx(-0.1 + 0.75)
    vec = post_impact_velocity(np.zeros(2), np.array([0.3, 0.4]), 1.0)
    assert vec == pytest.approx([0.6, 0.8])


def test_eq21_sliding():
    v0, mu = 0.8, 0.35
    assert sliding_distance(v0, mu) == pytest.approx(v0**2 / (2 * mu * 9.81))
    assert sliding_time(v0, mu) == pytest.approx(v0 / (mu * 9.81))
    assert sliding_velocity(v0, mu, 0.1) == pytest.approx(v0 - mu * 9.81 * 0.1)
    assert sliding_velocity(v0, mu, 10.0) == 0.0
    assert sliding_velocity(np.array([0.6, 0.8]), mu, 0.1) == pytest.approx(
        np.array([0.6, 0.8]) * (1 - mu * 9.81 * 0.1))
    t = np.array([0.0, 0.1, 5.0])
    assert sliding_displacement(v0, mu, t) == pytest.approx(
        [0.0, v0 * 0.1 - 0.5 * mu * 9.81 * 0.01, sliding_distance(v0, mu)])


def test_push_versus_scatter_eq22_23():
    heavy = classify_contact(math.inf, 0.04, 0.6, 0.5, mu=0.35)
    assert heavy.mode == "scatter" and heavy.piece_velocity_after_mps == pytest.approx(0.8)
    assert heavy.recontact_time_s == pytest.approx(2 * 0.3 / (0.35 * 9.81))
    plastic = classify_contact(5.0, 0.04, 0.0, 0.5)
    assert plastic.mode == "push"
    assert plastic.arm_velocity_after_mps == pytest.approx(plastic.piece_velocity_after_mps)
    assert classify_contact(5.0, 0.04, 0.3, 0.5).mode == "scatter"


def test_strike_speed_inverse():
    d, mu, e = 0.12, 0.35, 0.6
    v = strike_speed_for_distance(d, mu, e)
    assert sliding_distance(post_impact_velocity(0.0, v, e), mu) == pytest.approx(d)
    v_finite = strike_speed_for_distance(d, mu, e, m_arm_eff=3.0, m_piece=0.04)
    _, v_piece = post_impact_speeds(v_finite, 0.0, e, 3.0, 0.04)
    assert sliding_distance(v_piece, mu) == pytest.approx(d)
    assert v_finite > v
    assert distance_for_strike_speed(v_finite, mu, e, m_arm_eff=3.0, m_piece=0.04) == \
        pytest.approx(d)
    with pytest.raises(ValueError):
        strike_speed_for_distance(d, mu, e, m_arm_eff=3.0)
    with pytest.raises(ValueError):
        strike_speed_for_distance(d, 0.0, e)


# --- against pybullet ------------------------------------------------------------------------

def _collide(params, striker: str, target: str, target_offset_m: np.ndarray, target_yaw_deg: float,
             v0: float):
    """Slide `striker` along +x into `target` at rest; return the model's prediction and the
    measured velocities right after the first contact step."""
    world = SimWorld(CFG, params)
    try:
        world.add_piece(striker, np.array([-0.1, 0.45, S / 2]), np.array([0, 0, 0, 1.0]))
        world.add_piece(target, np.array([-0.1, 0.45, S / 2]) + target_offset_m,
                        quaternion_from_matrix(rot_z(math.radians(target_yaw_deg))))
        world.settle(0.3)
        ia, ib = world.piece_ids[striker], world.piece_ids[target]
        p.resetBaseVelocity(ia, [v0, 0, 0], [0, 0, 0], physicsClientId=world.client)
        for _ in range(200):
            before = world.velocities()
            com = {k: np.array(p.getBasePositionAndOrientation(b, physicsClientId=world.client)[0])
                   for k, b in ((striker, ia), (target, ib))}
            world.step(1)
            contacts = [c for c in p.getContactPoints(ia, ib, physicsClientId=world.client)
                        if c[9] > 0]
            if contacts:
                break
        else:
            raise AssertionError("no collision")
        after = world.velocities()
        force = np.array([c[9] for c in contacts])
        point = (np.array([c[6] for c in contacts]) * force[:, None]).sum(0) / force.sum()
        normal = -np.array(contacts[0][7])  # contactNormalOnB points from b to a
        bodies = []
        for k in (striker, target):
            _, inertia = piece_inertia(k, params.mass_kg[k], S, world.piece_pose(k)[1])
            bodies.append(planar_body(params.mass_kg[k], inertia, before[k][0], before[k][1][2]))
        levers = [np.r_[(point - com[k])[:2], 0.0] for k in (striker, target)]
        pred = pair_impulse(bodies[0], bodies[1], levers[0], levers[1], normal,
                            params.restitution_piece_piece)
        # table friction acts in the same solver step: add its velocity change back
        dv = params.friction_piece_table[striker] * 9.81 * world.dt_s
        meas = []
        for k in (striker, target):
            v = after[k][0][:2]
            speed = np.linalg.norm(v)
            meas.append((v + (v / speed * dv if speed > 1e-6 else 0.0), after[k][1][2]))
        v_app = float(np.linalg.norm(before[striker][0][:2]))
        return pred, meas, v_app
    finally:
        world.close()


@pytest.mark.parametrize("striker,target,e", [("L", "T", 0.5), ("T", "V", 0.3), ("Z", "L", 0.7)])
def test_central_piece_collision_matches_eqs_13_15(striker, target, e):
    params = nominal_params(CFG)
    params.restitution_piece_piece = e
    # centres of mass on one line along x (y offset = difference of the pieces' com y)
    com_s = PIECE_COM[striker]
    com_t = PIECE_COM[target]
    offset = np.array([3 * S + 0.015, com_s[1] - com_t[1], 0.0])
    pred, meas, v_app = _collide(params, striker, target, offset, 0.0, 0.7)
    for body, (v, _w) in zip((pred.a, pred.b), meas, strict=True):
        assert np.linalg.norm(v - body.velocity_mps[:2]) < 0.15 * v_app
    assert np.linalg.norm(meas[1][0]) == pytest.approx(np.linalg.norm(pred.b.velocity_mps),
                                                       rel=0.15)


PIECE_COM = {k: piece_inertia(k, 1.0, S)[0] for k in ("V", "L", "T", "Z")}


@pytest.mark.parametrize("yaw_deg,dy", [(30.0, 0.02), (45.0, -0.015)])
def test_off_centre_piece_collision_spin_matches_eqs_13_15(yaw_deg, dy):
    params = nominal_params(CFG)
    params.friction_piece_piece = 0.02  # the model's frictionless contact
    pred, meas, v_app = _collide(params, "L", "T", np.array([3 * S + 0.03, dy, 0.0]), yaw_deg,
                                 0.7)
    for body, (v, w) in zip((pred.a, pred.b), meas, strict=True):
        assert np.linalg.norm(v - body.velocity_mps[:2]) < 0.15 * v_app
        assert w == pytest.approx(body.angular_velocity_rad_s[2], rel=0.15, abs=0.5)
    assert abs(pred.b.angular_velocity_rad_s[2]) > 3.0  # a real spin, not noise


@pytest.mark.parametrize("letter,v0", [("L", 0.4), ("T", 0.8), ("A", 0.6)])
def test_sliding_distance_and_time_match_eq21(letter, v0):
    world = SimWorld(CFG, nominal_params(CFG))
    try:
        world.add_piece(letter, np.array([-0.1, 0.45, S / 2]), np.array([0, 0, 0, 1.0]))
        world.settle(0.3)
        body = world.piece_ids[letter]
        start = world.cube_centres(letter).mean(axis=0)
        p.resetBaseVelocity(body, [v0, 0, 0], [0, 0, 0], physicsClientId=world.client)
        t0 = world.sim_time_s
        while np.linalg.norm(world.velocities()[letter][0]) > 1e-4:
            world.step(1)
        travelled = np.linalg.norm((world.cube_centres(letter).mean(axis=0) - start)[:2])
        mu = world.params.friction_piece_table[letter]
        assert travelled == pytest.approx(sliding_distance(v0, mu), rel=0.15)
        assert world.sim_time_s - t0 == pytest.approx(sliding_time(v0, mu), rel=0.15, abs=0.01)
    finally:
        world.close()


@pytest.mark.parametrize("letter,speed", [("L", 0.3), ("T", 0.5)])
def test_ur5_strike_matches_eq20_and_eq6(letter, speed):
    from soma_bt.cell.sim.cell import SimCell, SimOptions
    from soma_bt.cell.sim.motion import MotionStatus
    from soma_bt.physics.calibration import strike_placement

    cell = SimCell(CFG, seed=0, options=SimOptions(steps_per_poll=1, settle_time_s=0.1))
    try:
        world, robot = cell.world, cell.robot
        place = strike_placement(letter, S, robot.gripper.pad_size_m[1] / 2)
        com = np.array([0.0, 0.37])
        world.add_piece(letter, place.origin_for(com, S), quaternion_from_matrix(place.rotation()))
        world.settle(0.3)
        contact = np.array([com[0], com[1] + place.back_y_m - robot.gripper.pad_size_m[0],
                            robot.gripper.tcp_above_tip_m + 0.006])
        direction = np.array([0.0, 1.0, 0.0])
        motion = cell.strike(contact, direction, speed)
        peak, q_at_contact = 0.0, None
        while motion.poll() is MotionStatus.RUNNING:
            v = float(world.velocities()[letter][0] @ direction)
            if v > peak:
                peak, q_at_contact = v, robot.joint_positions()
        assert motion.status is MotionStatus.SUCCEEDED and motion.result["contact"]
        v_arm = motion.result["contact_speed_mps"]
        assert v_arm == pytest.approx(speed, rel=0.05)
        params = world.params
        e, m = params.restitution_piece_gripper, params.mass_kg[letter]
        # the measured peak comes one physics step after the impact: add that step's friction
        peak += params.friction_piece_table[letter] * 9.81 * world.dt_s
        assert peak == pytest.approx(post_impact_velocity(0.0, v_arm, e), rel=0.15)
        # eq (6) with the arm's passive joint-space inertia: a lower bound (the position
        # servo's motors stiffen the arm during the impact, towards the heavy-arm eq (20))
        m_arm = robot.effective_mass(direction, q_at_contact)
        jac, mass = robot.tcp_jacobian(q_at_contact), robot.mass_matrix(q_at_contact)
        assert effective_mass(jac, mass, direction) == pytest.approx(m_arm, rel=1e-6)
        _, v_piece = post_impact_speeds(v_arm, 0.0, e, m_arm, m)
        assert v_piece < post_impact_velocity(0.0, v_arm, e)
        assert peak == pytest.approx(v_piece, rel=0.15)
    finally:
        cell.close()
