"""The simulated table world: pieces as compound bodies, true state, rest, lost pieces, camera."""

import numpy as np
import pytest

from soma_bt.cell.config import CellConfig, rpy_matrix
from soma_bt.cell.sim.camera import render
from soma_bt.cell.sim.world import SimWorld
from soma_bt.physics.params import draw_true_params, nominal_params
from soma_bt.soma.pieces import PIECES
from soma_bt.transforms import pose_of, quaternion_from_matrix

CFG = CellConfig()
S = CFG.task.cube_size_m


@pytest.fixture
def world():
    w = SimWorld(CFG, nominal_params(CFG))
    yield w
    w.close()


def test_piece_cubes_follow_the_canonical_pose(world):
    rot = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)  # 90 deg about z
    origin = np.array([0.05, 0.45, S / 2])
    world.add_piece("L", origin, quaternion_from_matrix(rot))
    expected = origin + PIECES["L"].cells * S @ rot.T
    got = world.cube_centres("L")
    assert np.allclose(np.sort(got, axis=0), np.sort(expected, axis=0), atol=1e-6)
    block = world.blocks()[0]
    assert block["piece"] == "L" and len(block["cubes"]) == 4
    assert np.allclose(np.abs(block["quaternion"]),
                       np.abs(quaternion_from_matrix(rot)), atol=1e-6)


def test_piece_at_rest_stays_at_rest(world):
    world.add_piece("T", np.array([0.0, 0.45, S / 2]), np.array([0, 0, 0, 1.0]))
    world.settle(0.5)
    before = world.cube_centres("T")
    world.step(480)
    assert np.max(np.abs(world.cube_centres("T") - before)) < 1e-4
    assert world.at_rest()
    assert world.sim_time_s >= 480 * world.dt_s


def test_sliding_distance_matches_coulomb_friction(world):
    import pybullet as p
    world.add_piece("L", np.array([-0.1, 0.45, S / 2]), np.array([0, 0, 0, 1.0]))
    world.settle(0.3)
    body = world.piece_ids["L"]
    v0 = 0.6
    p.resetBaseVelocity(body, [v0, 0, 0], [0, 0, 0], physicsClientId=world.client)
    start = world.cube_centres("L").mean(axis=0)
    world.step(1)
    v_meas = np.linalg.norm(p.getBaseVelocity(body, physicsClientId=world.client)[0])
    world.settle(3.0)
    travelled = np.linalg.norm((world.cube_centres("L").mean(axis=0) - start)[:2])
    mu = CFG.physics.friction_piece_table
    predicted = v_meas**2 / (2 * mu * 9.81)
    assert abs(travelled - predicted) / predicted < 0.3


def test_true_parameters_follow_the_reality_gap():
    exact = draw_true_params(CFG, seed=1)
    assert exact.friction_piece_piece == CFG.physics.friction_piece_piece
    cfg = CellConfig()
    cfg.reality.gap = 0.2
    a, b = draw_true_params(cfg, 1), draw_true_params(cfg, 2)
    assert a.mass_kg != b.mass_kg and a.mass_kg == draw_true_params(cfg, 1).mass_kg
    for _k, v in a.friction_piece_table.items():
        assert 0.8 * 0.35 - 1e-12 <= v <= 1.2 * 0.35 + 1e-12


def test_lost_piece_detection(world):
    world.add_piece("V", np.array([0.0, 0.45, S / 2]), np.array([0, 0, 0, 1.0]))
    world.add_piece("Z", np.array([0.3, 0.45, S / 2]), np.array([0, 0, 0, 1.0]))
    assert world.lost_pieces() == ["Z"]
    ceiling = CFG.safety.tcp_max_m[2]                # above the safety box: lost too
    world.add_piece("L", np.array([0.0, 0.5, ceiling + 0.05]), np.array([0, 0, 0, 1.0]))
    assert world.lost_pieces() == ["Z", "L"]


def test_camera_table_depth_and_projection(world):
    world.add_piece("T", np.array([0.02, 0.47, S / 2]), np.array([0, 0, 0, 1.0]))
    cam_pose = pose_of([0.0, 0.45, 0.5], rpy_matrix([180, 0, 0]))
    frame, seg = render(world.client, cam_pose, CFG.camera)
    assert frame.rgb.shape == (480, 640, 3) and frame.depth_m.dtype == np.float32
    # table plane: planar depth 0.5 m wherever the table is seen
    table = seg == world.table_id
    assert table.sum() > 100000
    assert np.max(np.abs(frame.depth_m[table] - 0.5)) < 0.002
    # projection of a known point (top-face centre of a cube) lands on the piece, at its depth
    top = world.cube_centres("T")[1] + [0, 0, S / 2]
    u, v = frame.project(top[None])[0]
    assert seg[int(round(v)), int(round(u))] == world.piece_ids["T"]
    assert abs(frame.depth_m[int(round(v)), int(round(u))] - (0.5 - top[2])) < 0.002
    # the top face's corners project within 1 px of the piece's silhouette edge
    corner = world.cube_centres("T")[0] + [-S / 2, -S / 2, S / 2]
    cu, cv = frame.project(corner[None])[0]
    inside = seg[int(np.floor(cv - 1.5)), int(np.ceil(cu + 1.5))] == world.piece_ids["T"]
    outside = seg[int(np.ceil(cv + 1.5)), int(np.floor(cu - 1.5))] != world.piece_ids["T"]
    assert inside and outside
    # deprojection inverts projection
    back = frame.deproject(np.array([[u, v]]), np.array([0.5 - top[2]]))[0]
    assert np.linalg.norm(back - top) < 1e-9


def test_camera_renders_on_the_pinhole_model_to_a_tenth_of_a_pixel(world):
    # A box centred on the optical axis must render centred on (cx, cy): the projection
    # matrix compensates TinyRenderer's half-pixel grid (without it the silhouette sits at
    # (cx + 0.5, cy - 0.5) and every perceived position is biased by ~0.4 mm).
    import pybullet as p

    half = [0.02, 0.02, 0.0125]
    box = p.createMultiBody(0, p.createCollisionShape(p.GEOM_BOX, halfExtents=half,
                                                      physicsClientId=world.client),
                            p.createVisualShape(p.GEOM_BOX, halfExtents=half,
                                                physicsClientId=world.client),
                            basePosition=[0.03, 0.42, 0.0125], physicsClientId=world.client)
    frame, seg = render(world.client, pose_of([0.03, 0.42, 0.45], rpy_matrix([180, 0, 0])),
                        CFG.camera)
    ys, xs = np.nonzero(seg == box)
    assert len(xs) > 1000
    assert abs(xs.mean() - CFG.camera.cx_px) < 0.1
    assert abs(ys.mean() - CFG.camera.cy_px) < 0.1
