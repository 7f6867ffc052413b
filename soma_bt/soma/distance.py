"""Distances between pieces as solid cubes, clusters and isolation: a piece is isolated when
its distance to every other piece is at least the clearance; a cluster is a connected group
of pieces closer than that.

A piece is given by its cube centres (N, 3) in metres and its orientation (3x3 rotation; all its
cubes share it). Distance between two pieces = the minimum Euclidean distance between their
solid cubes: exact for oriented boxes, computed from vertex-to-box and edge-to-edge distances
(the closest points of two disjoint convex polyhedra lie on a vertex-face, edge-edge or
vertex-vertex pair, all of which these cover), with overlap detected by segment clipping.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations
from typing import TypeVar

import numpy as np

from soma_bt.transforms import matrix_from_quaternion

CUBE_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
"""Corners (8, 3) of the cube [-1, 1]^3; times half the edge, a cube's corner offsets."""
CUBE_CORNERS.setflags(write=False)
_EDGES = np.array([(i, j) for i in range(8) for j in range(i + 1, 8)
                   if np.sum(CUBE_CORNERS[i] != CUBE_CORNERS[j]) == 1])


@dataclass(frozen=True)
class PieceGeometry:
    """Cube centres (N, 3) m and orientation (3x3) of one piece; `size_m` is the cube edge."""

    letter: str
    centres_m: np.ndarray
    rotation: np.ndarray
    size_m: float


def geometry_from_block(block: dict, size_m: float) -> PieceGeometry:
    """A PieceGeometry from a run-summary BLOCK ({"piece", "quaternion", "cubes"})."""
    return PieceGeometry(block["piece"], np.asarray(block["cubes"], float),
                         matrix_from_quaternion(block["quaternion"]), size_m)


def _points_to_box(points: np.ndarray, centre: np.ndarray, rot: np.ndarray,
                   half: float) -> np.ndarray:
    local = (points - centre) @ rot
    excess = np.maximum(np.abs(local) - half, 0.0)
    return np.linalg.norm(excess, axis=-1)


def _segment_segment(p1: np.ndarray, q1: np.ndarray, p2: np.ndarray,
                     q2: np.ndarray) -> np.ndarray:
    """Distances between segment sets broadcast against each other ((..., 3) arrays)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = np.sum(d1 * d1, -1)
    e = np.sum(d2 * d2, -1)
    f = np.sum(d2 * r, -1)
    c = np.sum(d1 * r, -1)
    b = np.sum(d1 * d2, -1)
    denom = a * e - b * b
    s = np.where(denom > 1e-18, np.clip((b * f - c * e) / np.where(denom > 1e-18, denom, 1), 0, 1),
                 0.0)
    t = (b * s + f) / e
    t_clipped = np.clip(t, 0, 1)
    s = np.where(t != t_clipped, np.clip((b * t_clipped - c) / a, 0, 1), s)
    t = t_clipped
    diff = (p1 + d1 * s[..., None]) - (p2 + d2 * t[..., None])
    return np.linalg.norm(diff, axis=-1)


def _segments_hit_box(p: np.ndarray, q: np.ndarray, centre: np.ndarray, rot: np.ndarray,
                      half: float) -> bool:
    """True when any segment (p[i], q[i]) passes through the box (slab clipping)."""
    a = (p - centre) @ rot
    d = (q - p) @ rot
    t0 = np.zeros(len(a))
    t1 = np.ones(len(a))
    for k in range(3):
        dk = d[:, k]
        small = np.abs(dk) < 1e-15
        inside = np.abs(a[:, k]) <= half
        with np.errstate(divide="ignore", invalid="ignore"):
            ta = (-half - a[:, k]) / dk
            tb = (half - a[:, k]) / dk
        lo = np.where(small, np.where(inside, -np.inf, np.inf), np.minimum(ta, tb))
        hi = np.where(small, np.where(inside, np.inf, -np.inf), np.maximum(ta, tb))
        t0 = np.maximum(t0, lo)
        t1 = np.minimum(t1, hi)
    return bool(np.any(t0 <= t1))


def cube_distance(c1: np.ndarray, r1: np.ndarray, c2: np.ndarray, r2: np.ndarray,
                  size_m: float) -> float:
    """Minimum distance between two solid cubes of edge `size_m` (0 when they overlap)."""
    half = size_m / 2.0
    v1 = c1 + (CUBE_CORNERS * half) @ r1.T
    v2 = c2 + (CUBE_CORNERS * half) @ r2.T
    best = min(_points_to_box(v1, c2, r2, half).min(), _points_to_box(v2, c1, r1, half).min())
    if best <= 0.0:
        return 0.0
    e1p, e1q = v1[_EDGES[:, 0]], v1[_EDGES[:, 1]]
    e2p, e2q = v2[_EDGES[:, 0]], v2[_EDGES[:, 1]]
    if _segments_hit_box(e1p, e1q, c2, r2, half) or _segments_hit_box(e2p, e2q, c1, r1, half):
        return 0.0
    edge = _segment_segment(e1p[:, None], e1q[:, None], e2p[None], e2q[None]).min()
    return float(min(best, edge))


def piece_distance(a: PieceGeometry, b: PieceGeometry) -> float:
    """Minimum distance between the solid cubes of two pieces (metres)."""
    size = max(a.size_m, b.size_m)
    reach = size * np.sqrt(3.0)
    gaps = np.linalg.norm(a.centres_m[:, None] - b.centres_m[None], axis=-1) - reach
    lower = max(float(gaps.min()), 0.0)
    best = np.inf
    for i, j in sorted(np.ndindex(gaps.shape), key=lambda ij: gaps[ij]):
        if gaps[i, j] >= best:
            break
        best = min(best, cube_distance(a.centres_m[i], a.rotation, b.centres_m[j], b.rotation,
                                       size))
        if best <= lower:
            break
    return float(best)


def pairwise_distances(pieces: list[PieceGeometry]) -> dict[tuple[str, str], float]:
    """Distance for every unordered pair of pieces, keyed by (letter, letter) sorted."""
    return {tuple(sorted((a.letter, b.letter))): piece_distance(a, b)
            for a, b in combinations(pieces, 2)}


Node = TypeVar("Node", str, int)   # what `group` groups: piece letters or indices


def group(letters: list[Node], pairs: list[tuple[Node, Node]]) -> list[list[Node]]:
    """Connected groups of `letters` (piece letters, or indices) under the edges `pairs`,
    largest first, each sorted."""
    parent = {k: k for k in letters}

    def root(k: Node) -> Node:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    for a, b in pairs:
        parent[root(a)] = root(b)
    groups: dict[Node, list[Node]] = {}
    for k in letters:
        groups.setdefault(root(k), []).append(k)
    return sorted((sorted(g) for g in groups.values()), key=lambda g: (-len(g), g))


def clusters(pieces: list[PieceGeometry], clearance_m: float,
             distances: dict[tuple[str, str], float] | None = None) -> list[list[str]]:
    """Connected groups of pieces closer than the clearance; singletons are isolated pieces.
    `distances`: the pieces' `pairwise_distances`, when the caller has them already."""
    distances = pairwise_distances(pieces) if distances is None else distances
    return group([p.letter for p in pieces],
                 [pair for pair, d in distances.items() if d < clearance_m])


def isolated(pieces: list[PieceGeometry], clearance_m: float,
             distances: dict[tuple[str, str], float] | None = None) -> list[str]:
    """Letters of the pieces at least `clearance_m` from every other piece (`distances` as
    for `clusters`)."""
    return singletons(clusters(pieces, clearance_m, distances))


def singletons(groups: list[list[str]]) -> list[str]:
    """The letters of the groups of one (the isolated pieces of `clusters`), sorted."""
    return sorted(g[0] for g in groups if len(g) == 1)
