"""Regression of the whole vision pipeline on a fixed set of rendered scenes, against the
simulator truth (read here by the evaluation code only)."""

import json

import numpy as np
import pytest

from soma_bt.cell.config import CellConfig
from soma_bt.cell.frame import Frame
from soma_bt.cell.sim.camera import render
from soma_bt.cell.sim.world import SimWorld
from soma_bt.physics.params import nominal_params
from soma_bt.transforms import matrix_from_quaternion, quaternion_from_matrix, rot_z
from soma_bt.vision import evaluate as ev
from soma_bt.vision.degrade import add_noise
from soma_bt.vision.scene import (
    SCENE_SCHEMA,
    overhangs,
    perceive,
    quaternion_xyzw,
    resting_on_unseen,
)

CFG = CellConfig()
S = CFG.task.cube_size_m
C = CFG.task.clearance_m

SPECS = [
    ("formation", {"formation_name": "three-a", "seed": 1}),
    ("formation", {"formation_name": "four-c", "seed": 2}),
    ("formation", {"formation_name": "seven-b", "seed": 3}),
    ("formation", {"formation_name": None, "seed": 5, "n_pieces": 7, "flat": False}),
    ("formation", {"formation_name": None, "seed": 6, "n_pieces": 4, "flat": True}),
    ("scattered", {"seed": 7, "n_pieces": 3, "flat": True}),
    ("scattered", {"seed": 8, "n_pieces": 4, "flat": False}),
    ("scattered", {"seed": 9, "n_pieces": 7, "flat": False}),
]


@pytest.fixture(scope="module")
def scenes():
    """The rendered regression scenes with their truth."""
    return [ev.build_scene(CFG, kind, kwargs) for kind, kwargs in SPECS]


@pytest.fixture(scope="module")
def results(scenes):
    """(perceived scene, comparison) per regression scene, clean frames."""
    out = []
    for es in scenes:
        scene = perceive(es.frame, CFG)
        out.append((scene, ev.compare(es, scene, CFG)))
    return out


def test_every_visible_piece_is_found_and_identified(results):
    for _, r in results:
        assert r.missed == [] and r.false_detections == [] and r.wrong_identity == [], r.name


def test_clusters_agree_with_the_true_distances(results):
    pairs = [p for _, r in results for p in r.pairs]
    assert len(pairs) > 40
    for p in pairs:
        if not p.agrees:
            assert abs(p.distance_m - C) <= 0.003, (p.pair, p.distance_m)
    assert sum(p.agrees for p in pairs) / len(pairs) >= 0.98


def test_pose_errors_meet_the_targets(results):
    poses = [p for _, r in results for p in r.poses]
    pos = np.array([p.position_error_m for p in poses])
    rot = np.array([p.rotation_error_deg for p in poses if p.rest_correct])
    assert np.median(pos) <= 0.003 and np.median(rot) <= 3.0
    assert np.mean([p.rest_correct for p in poses]) >= 0.95
    for p in poses:
        assert 0.0 <= p.confidence <= 1.0


def test_noisy_frames_stay_within_twice_the_targets(scenes):
    rng = np.random.default_rng(4)
    poses, pairs = [], []
    for i, es in enumerate(scenes):
        frame = add_noise(es.frame, rng, brightness=0.7 if i % 2 else 1.3)
        r = ev.compare(es, perceive(frame, CFG), CFG)
        assert r.missed == [] and r.false_detections == [], r.name
        poses += r.poses
        pairs += r.pairs
    assert np.median([p.position_error_m for p in poses]) <= 0.006
    assert np.median([p.rotation_error_deg for p in poses if p.rest_correct]) <= 6.0
    assert np.mean([p.rest_correct for p in poses]) >= 0.9
    assert sum(p.agrees for p in pairs) / len(pairs) >= 0.96
    assert all(abs(p.distance_m - C) <= 0.006 for p in pairs if not p.agrees)


def test_estimated_poses_spawn_the_same_pieces_in_a_virtual_world(scenes, results):
    es, (scene, _) = scenes[6], results[6]
    world = SimWorld(CFG, nominal_params(CFG))
    try:
        for piece in scene.pieces:
            pose = piece.pose
            world.add_piece(piece.letter, pose.origin_m, quaternion_from_matrix(pose.rotation))
        for piece in scene.pieces:
            got = world.cube_centres(piece.letter).mean(axis=0)
            want = es.truth[piece.letter].centres_m.mean(axis=0)
            assert np.linalg.norm(got - want) < 0.003
            assert np.allclose(np.sort(world.cube_centres(piece.letter), axis=0),
                               np.sort(piece.pose.cube_centres_m, axis=0), atol=1e-6)
    finally:
        world.close()


def test_json_overlays_and_without(results):
    scene, _ = results[2]
    data = json.loads(json.dumps(scene.to_json()))
    assert data["schema"] == SCENE_SCHEMA
    assert {p["piece"] for p in data["pieces"]} == {p.letter for p in scene.pieces}
    for c in data["contacts"]:
        assert len(c["arrow"]["start"]) == 3 and len(c["arrow"]["end"]) == 3
    assert data["missing"] == scene.missing
    images = scene.overlays()
    assert set(images) == {"masks", "thick_contours", "overlaps", "arrows", "topdown"}
    for name, img in images.items():
        assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3, name
    assert images["masks"].shape[:2] == scene.frame.rgb.shape[:2]
    gone = scene.clusters[0][0]
    smaller = scene.without([gone])
    assert gone not in [p.letter for p in smaller.pieces]
    assert all(gone not in c.pair for c in smaller.contacts)
    assert gone not in smaller.missing
    assert sorted(sum(smaller.clusters, []) + smaller.isolated) == \
        sorted(p.letter for p in smaller.pieces)
    block = scene.pieces[0].block()
    assert len(block["cubes"]) == len(scene.pieces[0].pose.cube_centres_m)


def test_pieces_out_of_view_or_hidden_are_missing_not_invented():
    world = SimWorld(CFG, nominal_params(CFG))
    try:
        rot = np.eye(3)
        world.add_piece("T", ev.resting_origin("T", rot, np.array([0.0, 0.45]), S),
                        quaternion_from_matrix(rot))
        world.add_piece("Z", ev.resting_origin("Z", rot, np.array([0.45, 0.45]), S),
                        quaternion_from_matrix(rot))  # on the table, beyond the image
        world.settle(0.3)
        frame, seg_ids = render(world.client, ev.scan_camera(), CFG.camera)
        assert not (seg_ids == world.piece_ids["Z"]).any()
    finally:
        world.close()
    scene = perceive(frame, CFG)
    assert [p.letter for p in scene.pieces] == ["T"]
    assert "Z" in scene.missing and scene.isolated == ["T"]
    # In the assembled cube (seven-e) two pieces are completely hidden.
    es = ev.formation_scene(CFG, "seven-e", seed=0)
    hidden = {k for k, t in es.truth.items() if t.visible_px == 0}
    scene = perceive(es.frame, CFG)
    assert hidden and hidden <= set(scene.missing)
    assert not hidden & {p.letter for p in scene.pieces}


def test_bad_frames_are_refused():
    scene_frame = ev.formation_scene(CFG, "three-a", seed=0).frame
    bad = Frame(scene_frame.rgb[:, :, 0], scene_frame.depth_m, scene_frame.intrinsics,
                   scene_frame.camera_to_world)
    with pytest.raises(ValueError, match="rgb"):
        perceive(bad, CFG)
    bad = Frame(scene_frame.rgb, scene_frame.depth_m[:10], scene_frame.intrinsics,
                   scene_frame.camera_to_world)
    with pytest.raises(ValueError, match="depth"):
        perceive(bad, CFG)


def test_pieces_resting_on_hidden_ones_are_named(results):
    # seven-e, the assembled cube: the top view shows L, T, Z and P; T and P lie on the
    # hidden pieces, Z lies on P, L stands on the table
    scene = perceive(ev.formation_scene(CFG, "seven-e", seed=0).frame, CFG)
    assert scene.resting_on_unseen() == ["P", "T"]
    # one-layer formations and loose scenes have nothing hidden
    assert all(not sc.resting_on_unseen() for sc, _ in results)
    # a T on its stem holds its bar up by itself; raised a cube, it lies on something unseen
    on_stem = np.array([[0.0, 0.4, S / 2], [0.0, 0.4, 1.5 * S], [-S, 0.4, 1.5 * S],
                        [S, 0.4, 1.5 * S]])
    assert resting_on_unseen({"T": on_stem}, S) == []
    lifted = on_stem + np.array([0.0, 0.0, S])
    assert resting_on_unseen({"T": lifted}, S) == ["T"]
    # ... unless the cube under its stem is seen
    assert resting_on_unseen({"T": lifted, "V": np.array([[0.0, 0.4, S / 2]])}, S) == []



def test_overhangs_are_raised_cubes_with_room_for_a_piece_under_them():
    on_stem = np.array([[0.0, 0.4, S / 2], [0.0, 0.4, 1.5 * S], [-S, 0.4, 1.5 * S],
                        [S, 0.4, 1.5 * S]])
    room = overhangs({"T": on_stem}, S)        # the bar's ends; its middle is on the stem
    assert sorted(room[:, 0].round(4).tolist()) == [-S, S]
    v_under = np.array([[S, 0.4, S / 2]])
    assert overhangs({"T": on_stem, "V": v_under}, S)[:, 0].round(4).tolist() == [-S]
    flat = on_stem * [1, 1, 0] + [0, 0, S / 2]
    assert len(overhangs({"T": flat}, S)) == 0
    assert len(overhangs({}, S)) == 0


ARCH_QUAT = np.array([-0.284829, -0.64714, 0.65911, -0.256236])
"""V as a strike left it on random-7-s9: an arch on two cube edges, its third cube up."""


def _arch_scene(flat: dict[str, float]) -> tuple:
    """V standing as an arch at x = -0.01 m beside flat pieces at these x (m), y = 0.43 m;
    the perceived scene and the true cube centres."""
    world = SimWorld(CFG, nominal_params(CFG))
    try:
        world.add_piece("V", np.array([-0.01, 0.43, 0.0357]), ARCH_QUAT, pitch_m=S + 0.0005)
        rot = np.eye(3)
        for letter, x in flat.items():
            world.add_piece(letter, ev.resting_origin(letter, rot, np.array([x, 0.43]), S),
                            quaternion_from_matrix(rot))
        world.settle(0.3)
        cubes = {k: world.cube_centres(k) for k in world.pieces}
        frame, _ = render(world.client, ev.scan_camera(), CFG.camera)
    finally:
        world.close()
    return perceive(frame, CFG), cubes


def test_a_piece_standing_on_edges_is_reported_tilted(results):
    scene, cubes = _arch_scene({"L": 0.08})
    z = cubes["V"][:, 2]
    assert np.ptp(z) > 0.01 and z.min() > S / 2 + 0.003  # it still stands on its edges
    assert scene.tilted == ["V"]
    assert scene.piece("V").pose.explained < 0.5 < 0.9 < scene.piece("L").pose.explained
    data = scene.to_json()
    assert data["tilted"] == ["V"]
    assert {p["piece"]: p["explained"] < 0.7 for p in data["pieces"]} == {"V": True, "L": False}
    # every piece lying on a face in the regression scenes explains its depth
    assert all(not sc.tilted for sc, _ in results)
    assert min(p.pose.explained for sc, _ in results for p in sc.pieces) > 0.85


@pytest.mark.parametrize("axis", [(1, 1, 0), (1, -1, 0), (0, 1, -1), (1, 0, -1), (1, -1, 1)])
def test_scene_quaternions_give_back_the_rotation_also_for_half_turns(axis):
    # An upside-down piece is a half turn (w = 0), where the old formula's signs came from a
    # skew part that is zero: the half turn about (1, -1, 0) came out about (1, 1, 0).
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    for rot in (2 * np.outer(a, a) - np.eye(3),                       # half turn about a
                rot_z(0.7) @ (2 * np.outer(a, a) - np.eye(3)),        # ... then a yaw
                rot_z(2.0)):
        q = quaternion_xyzw(rot)
        assert q[3] >= 0 and np.isclose(np.linalg.norm(q), 1.0)
        assert np.allclose(matrix_from_quaternion(q), rot, atol=1e-12)
