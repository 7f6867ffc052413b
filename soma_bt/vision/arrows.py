"""Push arrows from overlap regions (paper §5.2.1): PCA of the region, bottom reference point,
arrow lengthened by the end-effector length.

Rule for the direction (documented contract for the planner). The overlap region of two pieces
in contact is a band along the seam between them, so its longest PCA axis runs along the seam.
The push follows that axis *away from the robot*: it starts at the region's end nearest the
robot, found from the paper's reference point (the region cell with the largest image row,
i.e. nearest the robot in the scan image; the end on the reference point's side of the centroid,
further than 1/8 of the region's length from it), and travels through the whole seam and on by the
end-effector length. A finger driven along the seam from its open end wedges the two pieces
apart sideways, so the push separates the pair; starting at the robot's side keeps the robot
from reaching over the pieces. When the reference point lies at the middle of the axis (the
seam runs across the image), the sign is taken pointing away from the robot base.

Arrow points are on the table plane (z = table height); the planner chooses the finger height.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from soma_bt.cell.frame import Frame
from soma_bt.vision.contacts import Overlap
from soma_bt.vision.raster import TableGrid

_AXIS_RESOLUTION_M = 0.001  # cell spacing used for the PCA and the end points
_BOTTOM_ROW_TOL_PX = 0.5   # cells this close to the lowest image row share the bottom row


@dataclass
class PushArrow:
    """A push along an overlap region: world start/end (3,) on the table plane, their pixels
    (2,) [u, v], the unit push direction in the table plane (2,), the paper's reference point
    (world (3,) and pixel (2,)), the region area (m^2), its elongation (ratio of the PCA
    standard deviations, >= 1) and whether the region was large enough for a reliable axis."""

    pair: tuple[str, str]
    start_m: np.ndarray
    end_m: np.ndarray
    start_px: np.ndarray
    end_px: np.ndarray
    direction_xy: np.ndarray
    reference_m: np.ndarray
    reference_px: np.ndarray
    area_m2: float
    elongation: float
    reliable: bool = True

    @property
    def length_m(self) -> float:
        """Arrow length in metres."""
        return float(np.linalg.norm(self.end_m - self.start_m))


def largest_component(row0: int, col0: int, mask: np.ndarray,
                      stride: int = 1) -> tuple[np.ndarray, np.ndarray, int]:
    """The largest 8-connected component of a cell window (`mask` whose cell (0, 0) is grid
    cell (row0, col0)): its global (rows, cols) on every `stride`-th grid row and column, and
    its full cell count."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), 0
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    off_r, off_c = (-row0) % stride, (-col0) % stride  # first local index on the stride grid
    sub_r, sub_c = np.nonzero(lab[off_r::stride, off_c::stride] == best)
    rows, cols = sub_r * stride + off_r + row0, sub_c * stride + off_c + col0
    if len(rows) < 3:
        sub_r, sub_c = np.nonzero(lab == best)
        rows, cols = sub_r + row0, sub_c + col0
    return rows, cols, int(stats[best, cv2.CC_STAT_AREA])


def push_arrow(overlap: Overlap, grid: TableGrid, frame: Frame, end_effector_length_m: float,
               min_area_m2: float, robot_xy_m: np.ndarray | None = None) -> PushArrow | None:
    """The push arrow of an overlap region (its largest connected part), marked unreliable when
    that part is smaller than `min_area_m2`; None when it has fewer than 3 cells. See the module
    docstring for the direction rule. Cells are thinned to about 1 mm spacing first."""
    # The axis and the end points need no finer than ~1 mm: thin the cells to that grid.
    stride = max(1, round(_AXIS_RESOLUTION_M / grid.pitch_m))
    rows, cols, n_cells = largest_component(overlap.row0, overlap.col0, overlap.mask, stride)
    area = n_cells * grid.pitch_m ** 2
    if len(rows) < 3:
        return None
    xy = grid.centres_m(rows, cols)
    centre = xy.mean(axis=0)
    rel = xy - centre
    evals, evecs = np.linalg.eigh(rel.T @ rel / max(1, len(rel) - 1))
    axis = evecs[:, 1]
    elongation = float(np.sqrt(max(evals[1], 0.0) / max(evals[0], 1e-18)))
    # The paper's reference point: the region cells in the largest image row.
    world_to_cam = np.linalg.inv(frame.camera_to_world)
    cam = xy @ world_to_cam[:3, :2].T + (world_to_cam[:3, 2] * grid.table_z_m
                                         + world_to_cam[:3, 3])
    v_px = frame.pixels(cam)[:, 1]
    # All cells within half a pixel of the lowest row make the reference point: along a seam
    # across the image the bottom row is the whole band, and the first of its cells (argmax)
    # put the point at its left end, so such pushes always went right, whatever the side of
    # the robot.
    ref = xy[v_px >= v_px.max() - _BOTTOM_ROW_TOL_PX].mean(axis=0)
    along = (xy - centre) @ axis
    ref_along = float((ref - centre) @ axis)
    span = float(along.max() - along.min())
    if abs(ref_along) > span / 8.0:
        sign = -1.0 if ref_along > 0 else 1.0
    else:
        robot = np.zeros(2) if robot_xy_m is None else np.asarray(robot_xy_m, float)[:2]
        sign = 1.0 if float((centre - robot) @ axis) >= 0 else -1.0
    direction = axis * sign
    along = (xy - centre) @ direction
    start_xy = centre + direction * float(along.min())
    end_xy = centre + direction * (float(along.max()) + end_effector_length_m)
    z = grid.table_z_m
    start = np.array([*start_xy, z])
    end = np.array([*end_xy, z])
    px = frame.project(np.stack([start, end, np.array([*ref, z])]))
    return PushArrow(overlap.pair, start, end, px[0], px[1], direction, np.array([*ref, z]),
                     px[2], float(area), elongation, bool(area >= min_area_m2))
