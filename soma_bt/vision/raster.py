"""A metric top-down raster of the table: piece footprints without perspective.

Every masked pixel is deprojected with its depth to a world point; its (x, y) falls in one
cell of a square grid on the table plane. Side faces seen near the image border deproject onto
the face itself, i.e. onto the footprint's edge, so perspective does not widen or shift a
footprint and gaps between footprints are metric.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from soma_bt.cell.frame import Frame
from soma_bt.vision.segmentation import PieceMask, Segmentation


@dataclass(frozen=True)
class TableGrid:
    """A square grid on the table plane z = `table_z_m`.

    Cell (row, col) has its centre at x = x_min + (col + 0.5) * pitch, y = y_max - (row + 0.5)
    * pitch: rows run from far (+y) to near the robot (-y), like the scan image.
    """

    x_min_m: float
    y_max_m: float
    pitch_m: float
    shape: tuple[int, int]
    table_z_m: float = 0.0

    def cell_of(self, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) int arrays of the cells holding world points (N, 2+)."""
        xy = np.atleast_2d(xy_m)
        cols = np.floor((xy[:, 0] - self.x_min_m) / self.pitch_m).astype(np.int64)
        rows = np.floor((self.y_max_m - xy[:, 1]) / self.pitch_m).astype(np.int64)
        return rows, cols

    def centres_m(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """World (x, y) (N, 2) of cell centres."""
        x = self.x_min_m + (np.asarray(cols, float) + 0.5) * self.pitch_m
        y = self.y_max_m - (np.asarray(rows, float) + 0.5) * self.pitch_m
        return np.stack([x, y], axis=1)

    def centres_world_m(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """World points (N, 3) of cell centres on the table plane."""
        xy = self.centres_m(rows, cols)
        return np.column_stack([xy, np.full(len(xy), self.table_z_m)])


@dataclass
class Footprint:
    """One piece's footprint in a TableGrid: `mask` (h, w) bool whose cell (0, 0) is grid cell
    (row0, col0); `points_m` the deprojected world points (N, 3) it was made from."""

    letter: str
    row0: int
    col0: int
    mask: np.ndarray
    points_m: np.ndarray

    @property
    def n_cells(self) -> int:
        """Number of footprint cells."""
        return int(self.mask.sum())

    def cells(self) -> tuple[np.ndarray, np.ndarray]:
        """Global (rows, cols) of the footprint cells."""
        r, c = np.nonzero(self.mask)
        return r + self.row0, c + self.col0


def mask_points(frame: Frame, piece: PieceMask) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) [u, v] of a piece mask with a depth reading, and their world points
    (N, 3). Only pixels inside the HSV range count: pixels added by closing may belong to
    whatever lies behind the piece's silhouette (the table, seen far off by perspective)."""
    x, y, w, h = piece.bbox
    vs, us = np.nonzero(piece.raw_mask[y:y + h, x:x + w])
    us = us + x
    vs = vs + y
    depth = frame.depth_m[vs, us].astype(float)
    ok = depth > 0
    uv = np.stack([us[ok], vs[ok]], axis=1)
    return uv, frame.deproject(uv, depth[ok])


def build_footprints(frame: Frame, seg: Segmentation, pitch_m: float, pad_m: float,
                     table_z_m: float = 0.0) -> tuple[TableGrid, dict[str, Footprint]]:
    """Rasterise every segmented piece on a table grid of `pitch_m` covering all pieces plus
    `pad_m`. Each deprojected pixel marks the cell it falls in; the footprint is then closed
    with a square kernel just wider than the pixel spacing at the piece (in cells) to fill the
    splatting holes. Returns the grid and letter -> Footprint."""
    points = {}
    for letter, piece in seg.pieces.items():
        _, pts = mask_points(frame, piece)
        if len(pts):
            points[letter] = pts
    if not points:
        grid = TableGrid(0.0, 0.0, pitch_m, (1, 1), table_z_m)
        return grid, {}
    allpts = np.concatenate(list(points.values()))
    lo = allpts[:, :2].min(axis=0) - pad_m
    hi = allpts[:, :2].max(axis=0) + pad_m
    shape = (int(np.ceil((hi[1] - lo[1]) / pitch_m)) + 1, int(np.ceil((hi[0] - lo[0]) / pitch_m))
             + 1)
    grid = TableGrid(float(lo[0]), float(hi[1]), pitch_m, shape, table_z_m)
    focal_px = float(min(frame.intrinsics[0, 0], frame.intrinsics[1, 1]))
    out = {}
    for letter, pts in points.items():
        cam_z = (pts - frame.camera_to_world[:3, 3]) @ frame.camera_to_world[:3, 2]
        spacing_cells = float(cam_z.max()) / focal_px / pitch_m
        size = 2 * int(np.ceil(spacing_cells)) - 1
        kernel = np.ones((size, size), np.uint8)
        m = size // 2 + 1
        rows, cols = grid.cell_of(pts)
        r0, c0 = int(rows.min()) - m, int(cols.min()) - m
        local = np.zeros((int(rows.max()) - r0 + m + 1, int(cols.max()) - c0 + m + 1), np.uint8)
        local[rows - r0, cols - c0] = 1
        local = cv2.morphologyEx(local, cv2.MORPH_CLOSE, kernel, borderType=cv2.BORDER_CONSTANT,
                                 borderValue=0)
        out[letter] = Footprint(letter, r0, c0, local > 0, pts)
    return grid, out


def complete_footprint(footprint: Footprint, grid: TableGrid, cube_centres_m: np.ndarray,
                       rotation: np.ndarray, cube_m: float, shrink_m: float) -> Footprint:
    """The footprint united with the top-down squares of a pose's cubes, each shrunk by
    `shrink_m` per side, so parts of the piece hidden from the camera count too; seen edges
    stay where they were observed. Returns a new Footprint in a window holding both."""
    half = cube_m / 2.0 - shrink_m
    if half <= 0 or len(cube_centres_m) == 0:
        return footprint
    corners = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    # A cube seen from above is a square along the pose's most level canonical axis: the
    # rotation's top-left 2x2 block, used before, has rank 1 for a piece standing on an end
    # (a canonical axis vertical) and drew its squares as lines.
    rot = np.asarray(rotation, float)
    level = rot[:2, int(np.argmin(np.abs(rot[2, :])))]
    a = level / np.linalg.norm(level)
    turn = np.array([[a[0], -a[1]], [a[1], a[0]]])
    squares = cube_centres_m[:, None, :2] + corners[None] @ turn.T
    # grid (col, row) coordinates with cell centres at integers
    cols = (squares[..., 0] - grid.x_min_m) / grid.pitch_m - 0.5
    rows = (grid.y_max_m - squares[..., 1]) / grid.pitch_m - 0.5
    r0 = min(footprint.row0, int(np.floor(rows.min())) - 1)
    c0 = min(footprint.col0, int(np.floor(cols.min())) - 1)
    r1 = max(footprint.row0 + footprint.mask.shape[0], int(np.ceil(rows.max())) + 2)
    c1 = max(footprint.col0 + footprint.mask.shape[1], int(np.ceil(cols.max())) + 2)
    canvas = np.zeros((r1 - r0, c1 - c0), np.uint8)
    shift = 4
    polys = [np.round(np.stack([c - c0, r - r0], axis=1) * (1 << shift)).astype(np.int32)
             for c, r in zip(cols, rows, strict=True)]
    cv2.fillPoly(canvas, polys, 1, lineType=cv2.LINE_8, shift=shift)
    fr, fc = footprint.row0 - r0, footprint.col0 - c0
    canvas[fr:fr + footprint.mask.shape[0], fc:fc + footprint.mask.shape[1]] |= \
        footprint.mask.astype(np.uint8)
    return Footprint(footprint.letter, r0, c0, canvas > 0, footprint.points_m)
