"""A free 3-D pose for a piece standing on its edges (`Scene.tilted`).

`poses.estimate_pose` models pieces lying on a face: cube edges horizontal and vertical. A
strike or a failed grasp sometimes leaves a piece leaning on two cube edges, about 45° from
every face, where that pose explains a third of what the camera sees and any grasp planned on
it closes beside the piece. This module fits the piece's model (its cubes, of the known edge)
to the depth of its pixels in any orientation:

1. **Starts.** Every proper rotation of the piece's cells turned 45° about a horizontal axis
   (the attitudes of a piece on two cube edges), at eight yaws from the principal direction
   of its pixels, standing on the table under their centroid; plus the face-lying pose.
2. **Score.** Each is rendered at the piece's pixels (`poses.render_depth`): inside its mask
   the model's depth should match the measured depth, around it the model must not stand in
   front of what is seen, and the model must not sink into the table.
3. **Refine.** The best starts are refined in all six degrees of freedom (robust least
   squares on those residuals); the one that explains most pixels is kept.

The result is a `PiecePose` (rest_index None) whose `explained` share says how well it fits;
`fit_tilted_pose` returns it only when it explains at least `TiltedFitParams.min_explained`
and more than the face-lying pose did. Only the frame and the segmentation are used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from soma_bt.cell.frame import Frame
from soma_bt.soma.pieces import PIECES, ROTATIONS
from soma_bt.transforms import rot_z
from soma_bt.vision.depth import noise_tolerance_m
from soma_bt.vision.poses import (
    TILTED_EXPLAINED,
    PiecePose,
    render_depth,
    render_pixels,
)
from soma_bt.vision.segmentation import Segmentation


@dataclass
class TiltedFitParams:
    """Tuning of the free fit (lengths as fractions of the cube edge unless named)."""

    pixel_step: int = 3              # every step-th pixel row and column is rendered
    yaws: int = 8                    # start yaws, 45° apart, from the pixels' principal axis
    refined: int = 3                 # best starts refined
    clip_fraction: float = 0.5       # a residual counts at most this x cube
    scale_fraction: float = 0.08     # robust-loss scale, x cube
    table_weight: float = 4.0        # weight of sinking into the table, per pixel residual
    min_explained: float = TILTED_EXPLAINED  # least share of the mask's depth a fit explains
    explained_fraction: float = 0.15  # a pixel is explained within this x cube


def _tilted_attitudes(letter: str) -> list[np.ndarray]:
    """Distinct rotations (canonical -> world, before yaw) of a piece leaning 45° on its
    edges, plus the identity-like face-lying rotations: each proper cube rotation, turned
    45° about the world x axis."""
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    cells = PIECES[letter].cells.astype(float)
    out: list[np.ndarray] = []
    seen: set[tuple] = set()
    for rk in ROTATIONS:
        rot = rx @ rk.astype(float)
        pts = cells @ rot.T
        key = tuple(sorted(map(tuple, np.round(pts - pts.mean(axis=0), 3).tolist())))
        if key in seen:
            continue
        seen.add(key)
        out.append(rot)
    return out


def _corner_offsets(cube_m: float) -> np.ndarray:
    h = cube_m / 2.0
    return np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)])


class _Problem:
    """The pixels of one piece and the residuals of a pose hypothesis."""

    def __init__(self, frame: Frame, uv_in: np.ndarray, d_in: np.ndarray, uv_out: np.ndarray,
                 d_out: np.ndarray, letter: str, cube_m: float, table_z_m: float,
                 params: TiltedFitParams, depth_noise_m: float = 0.0) -> None:
        self.frame, self.uv_in, self.d_in, self.uv_out, self.d_out = \
            frame, uv_in, d_in, uv_out, d_out
        self.explained_m = noise_tolerance_m(params.explained_fraction * cube_m, depth_noise_m)
        self.offsets_m = PIECES[letter].cells * cube_m
        self.cube_m, self.table_z_m, self.params = cube_m, table_z_m, params
        self.clip_m = params.clip_fraction * cube_m
        self.corners = _corner_offsets(cube_m)

    def centres(self, origin_m: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """Cube centres (N, 3) of the pose."""
        return origin_m + self.offsets_m @ rotation.T

    def residuals(self, origin_m: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """Inside the mask: rendered minus measured depth (a miss counts the clip); around
        it: how far the model stands in front of what is seen; the lowest corner's depth
        below the table."""
        centres = self.centres(origin_m, rotation)
        pred_in = render_depth(self.frame, self.uv_in, centres, rotation, self.cube_m)
        r_in = np.clip(np.nan_to_num(pred_in - self.d_in, posinf=self.clip_m),
                       -self.clip_m, self.clip_m)
        pred_out = render_depth(self.frame, self.uv_out, centres, rotation, self.cube_m)
        r_out = np.clip(np.nan_to_num(self.d_out - pred_out, neginf=0.0), 0.0, self.clip_m)
        lowest = float((centres[:, None, :] + self.corners @ rotation.T)[..., 2].min())
        sink = max(0.0, self.table_z_m - lowest) * self.params.table_weight
        return np.concatenate([r_in, r_out, [sink] * 8])

    def explained(self, origin_m: np.ndarray, rotation: np.ndarray) -> float:
        """Share of the mask's pixels whose depth the pose renders within
        `explained_fraction` of a cube (wider under depth noise)."""
        centres = self.centres(origin_m, rotation)
        pred = render_depth(self.frame, self.uv_in, centres, rotation, self.cube_m)
        return float(np.mean(np.abs(pred - self.d_in) < self.explained_m))

    def cost(self, origin_m: np.ndarray, rotation: np.ndarray) -> float:
        """Robust cost of a pose (the refinement's loss)."""
        r = self.residuals(origin_m, rotation) / (self.params.scale_fraction * self.cube_m)
        return float(np.sum(2.0 * (np.sqrt(1.0 + r * r) - 1.0)))


def fit_tilted_pose(frame: Frame, seg: Segmentation, letter: str, rest_pose: PiecePose,
                    table_z_m: float = 0.0,
                    params: TiltedFitParams | None = None,
                    depth_noise_m: float = 0.0) -> PiecePose | None:
    """A free 3-D pose of a piece standing on its edges (see the module doc), or None when no
    fit explains at least `min_explained` of its pixels' depth and more than `rest_pose`.
    `depth_noise_m` (`vision.depth`) widens the tolerance of `explained`."""
    params = TiltedFitParams() if params is None else params
    piece = seg.pieces.get(letter)
    if piece is None:
        return None
    cube = rest_pose.cube_size_m
    depth = frame.depth_m[piece.mask]
    depth = depth[np.isfinite(depth) & (depth > 0)]    # 0 = no reading: a hole, not a depth
    cam_z = float(np.median(depth)) if depth.size else 0.0
    if cam_z <= 0.0:
        return None
    cube_px = int(math.ceil(frame.intrinsics[0, 0] * cube / cam_z))
    uv_in, d_in, uv_out, d_out = render_pixels(frame, piece, seg.labels, cube_px + 2,
                                               params.pixel_step)
    if len(d_in) < 10:
        return None
    problem = _Problem(frame, uv_in, d_in, uv_out, d_out, letter, cube, table_z_m, params,
                       depth_noise_m)
    points = frame.deproject(uv_in, d_in)
    centre_xy = points[:, :2].mean(axis=0)
    spread = np.cov((points[:, :2] - centre_xy).T)
    w, v = np.linalg.eigh(spread)
    axis = v[:, int(np.argmax(w))]
    yaw0 = math.atan2(axis[1], axis[0])

    starts: list[tuple[float, np.ndarray, np.ndarray]] = []
    corners = _corner_offsets(cube)
    for attitude in _tilted_attitudes(letter):
        for k in range(params.yaws):
            rot = rot_z(yaw0 + k * 2 * math.pi / params.yaws) @ attitude
            centres = problem.offsets_m @ rot.T
            lowest = float((centres[:, None, :] + corners @ rot.T)[..., 2].min())
            origin = np.array([*(centre_xy - centres[:, :2].mean(axis=0)), table_z_m - lowest])
            starts.append((problem.cost(origin, rot), origin, rot))
    starts.append((problem.cost(rest_pose.origin_m, rest_pose.rotation),
                   np.asarray(rest_pose.origin_m, float), np.asarray(rest_pose.rotation, float)))
    starts.sort(key=lambda s: s[0])

    scale = params.scale_fraction * cube
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    mean_offset = problem.offsets_m.mean(axis=0)
    for _, origin0, rot0 in starts[:params.refined]:
        com0 = problem.centres(origin0, rot0).mean(axis=0)

        def pose(x: np.ndarray, rot0: np.ndarray = rot0, com0: np.ndarray = com0,
                 mean_offset: np.ndarray = mean_offset) -> tuple[np.ndarray, np.ndarray]:
            rot = Rotation.from_rotvec(x[:3]).as_matrix() @ rot0
            return com0 + x[3:] - rot @ mean_offset, rot   # turn about the centre of mass

        def fun(x: np.ndarray, pose=pose) -> np.ndarray:
            return problem.residuals(*pose(x))

        sol = least_squares(fun, np.zeros(6), loss="soft_l1", f_scale=scale,
                            diff_step=np.array([0.02, 0.02, 0.02, 0.002, 0.002, 0.002]),
                            x_scale=np.array([0.1, 0.1, 0.1, 0.005, 0.005, 0.005]),
                            max_nfev=60)
        origin, rot = pose(sol.x)
        share = problem.explained(origin, rot)
        if best is None or share > best[0]:
            best = (share, origin, rot)
    assert best is not None
    share, origin, rot = best
    if share < params.min_explained or share <= rest_pose.explained:
        return None
    centres = problem.centres(origin, rot)
    yaw = math.atan2(rot[1, 0], rot[0, 0])
    return PiecePose(letter, origin, rot, centres, centres.mean(axis=0), yaw, None, 0,
                     share, cube, (), share)
