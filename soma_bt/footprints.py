"""2-D footprints in the table plane: convex polygons (k, 2) in world x, y (m), as the
planners and the safety envelope measure fingers, pads and pieces against each other."""

from __future__ import annotations

import math

import numpy as np


def convex_hull_xy(points: np.ndarray) -> np.ndarray:
    """Convex hull (k, 2) of 2-D points, counter-clockwise (monotone chain)."""
    pts = np.unique(np.round(np.asarray(points, float), 12), axis=0)
    if len(pts) <= 2:
        return pts

    def cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
        return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))

    lower: list[np.ndarray] = []
    for q in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], q) <= 0:
            lower.pop()
        lower.append(q)
    upper: list[np.ndarray] = []
    for q in pts[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], q) <= 0:
            upper.pop()
        upper.append(q)
    return np.array(lower[:-1] + upper[:-1])


def rectangle_xy(centre_xy: np.ndarray, axis_xy: np.ndarray, half_along_m: float,
                 half_across_m: float) -> np.ndarray:
    """Corners (4, 2), counter-clockwise, of a rectangle with one side along `axis_xy`."""
    a = np.asarray(axis_xy, float)[:2]
    a = a / np.linalg.norm(a)
    b = np.array([-a[1], a[0]])
    c = np.asarray(centre_xy, float)[:2]
    return np.array([c - half_along_m * a - half_across_m * b,
                     c + half_along_m * a - half_across_m * b,
                     c + half_along_m * a + half_across_m * b,
                     c - half_along_m * a + half_across_m * b])


def open_pads_xy(centre_xy: np.ndarray, axis_xy: np.ndarray, opening_m: float,
                 pad_thickness_m: float, pad_width_m: float, grow_m: float = 0.0
                 ) -> list[np.ndarray]:
    """Footprints of a parallel gripper's two pads opened `opening_m` apart about `centre_xy`
    along the finger axis `axis_xy` (a unit vector), each grown by `grow_m`."""
    out = []
    for sign in (1.0, -1.0):
        centre = centre_xy + sign * (opening_m / 2 + pad_thickness_m / 2) * axis_xy
        out.append(rectangle_xy(centre, axis_xy, pad_thickness_m / 2 + grow_m,
                                pad_width_m / 2 + grow_m))
    return out


def swept_xy(polygon: np.ndarray, delta_xy: np.ndarray) -> np.ndarray:
    """Region (convex polygon) a convex polygon covers while translated by `delta_xy`."""
    poly = np.asarray(polygon, float)
    return convex_hull_xy(np.vstack([poly, poly + np.asarray(delta_xy, float)[:2]]))


def _axes(poly: np.ndarray) -> np.ndarray:
    edges = np.roll(poly, -1, axis=0) - poly
    normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
    norms = np.linalg.norm(normals, axis=1)
    return normals[norms > 1e-15] / norms[norms > 1e-15, None]


def polygons_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """True when two convex polygons intersect (separating-axis test; touching counts)."""
    for axis in np.vstack([_axes(a), _axes(b)]):
        pa, pb = a @ axis, b @ axis
        if pa.max() < pb.min() - 1e-12 or pb.max() < pa.min() - 1e-12:
            return False
    return True


def _point_segment(pts: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> np.ndarray:
    d = s1 - s0
    t = np.clip(((pts - s0) @ d) / max(float(d @ d), 1e-300), 0.0, 1.0)
    return np.linalg.norm(pts - (s0 + t[:, None] * d), axis=1)


def polygon_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Minimum distance between two convex polygons (0 when they intersect)."""
    if polygons_overlap(a, b):
        return 0.0
    best = math.inf
    for p_, q_ in ((a, b), (b, a)):
        for i in range(len(q_)):
            best = min(best, float(_point_segment(p_, q_[i], q_[(i + 1) % len(q_)]).min()))
    return best


def clip_to_strip(polygon: np.ndarray, normal_xy: np.ndarray, lo_m: float,
                  hi_m: float) -> np.ndarray:
    """The part (k, 2) of a convex polygon with lo <= x . normal <= hi (may be empty)."""
    poly = [np.asarray(v, float) for v in polygon]
    n = np.asarray(normal_xy, float)[:2]
    for sign, bound in ((1.0, hi_m), (-1.0, -lo_m)):
        out: list[np.ndarray] = []
        for i, cur in enumerate(poly):
            prev = poly[i - 1]
            fc, fp = sign * (cur @ n) - bound, sign * (prev @ n) - bound
            if fc <= 0:
                if fp > 0:
                    out.append(prev + (cur - prev) * (fp / (fp - fc)))
                out.append(cur)
            elif fp <= 0:
                out.append(prev + (cur - prev) * (fp / (fp - fc)))
        poly = out
        if not poly:
            break
    return np.array(poly).reshape(-1, 2)
