"""Exact distances between solid cubes and pieces; clusters and isolation."""

import math

import numpy as np

from soma_bt.soma.distance import (
    PieceGeometry,
    clusters,
    cube_distance,
    group,
    isolated,
    piece_distance,
)
from soma_bt.transforms import rot_z

S = 0.025
I3 = np.eye(3)


def rz(deg):
    return rot_z(math.radians(deg))


def test_face_to_face_gap():
    assert abs(cube_distance(np.zeros(3), I3, np.array([S + 0.01, 0, 0]), I3, S) - 0.01) < 1e-12


def test_overlap_is_zero_even_without_a_vertex_inside():
    # a cube rotated 45 degrees about z, overlapping face-on: no vertex of either lies inside
    d = cube_distance(np.zeros(3), I3, np.array([S * 0.95, 0, 0]), rz(45), S)
    assert d == 0.0


def test_edge_to_edge_distance():
    # second cube rotated 45 deg about z and lifted: closest features are edges
    c2 = np.array([S / 2 + S * np.sqrt(2) / 2 + 0.004, 0, 0])
    d = cube_distance(np.zeros(3), I3, c2, rz(45), S)
    assert abs(d - 0.004) < 1e-9


def test_against_dense_sampling():
    rng = np.random.default_rng(3)
    g = np.linspace(-S / 2, S / 2, 9)
    pts = np.stack(np.meshgrid(g, g, g), -1).reshape(-1, 3)
    for _ in range(20):
        r1, r2 = rz(rng.uniform(0, 90)), rz(rng.uniform(0, 90))
        c2 = np.array([rng.uniform(0.03, 0.05), rng.uniform(-0.02, 0.02), 0.0])
        p1, p2 = pts @ r1.T, c2 + pts @ r2.T
        sampled = np.min(np.linalg.norm(p1[:, None] - p2[None], axis=-1))
        exact = cube_distance(np.zeros(3), r1, c2, r2, S)
        assert exact <= sampled + 1e-12
        assert sampled - exact < S / 8 * np.sqrt(3)


def test_clusters_and_isolated():
    a = PieceGeometry("V", np.array([[0, 0, 0], [S, 0, 0]]), I3, S)
    b = PieceGeometry("L", np.array([[2 * S + 0.005, 0, 0]]), I3, S)
    c = PieceGeometry("T", np.array([[0.2, 0, 0]]), I3, S)
    assert abs(piece_distance(a, b) - 0.005) < 1e-12
    assert clusters([a, b, c], 0.02) == [["L", "V"], ["T"]]
    assert isolated([a, b, c], 0.02) == ["T"]
    assert isolated([a, b, c], 0.004) == ["L", "T", "V"]


def test_grouping_of_a_pair_graph():
    assert group(list("ABCDE"), [("A", "B"), ("B", "C"), ("D", "E")]) == \
        [["A", "B", "C"], ["D", "E"]]
    assert group(list("ABC"), []) == [["A"], ["B"], ["C"]]
