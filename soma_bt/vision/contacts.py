"""Thick contours and contacts (paper §5.2.1) on the metric table raster.

The paper thickens every piece contour so that the contours of two adjacent pieces overlap. Here
the thickness follows from the clearance c and the raster pitch p (metres per cell at the table
plane, the raster being metric): each footprint is grown outwards by R = (c + p) / (2 p) cells,
i.e. its *thick contour* is its outline drawn c + p wide, half outside and half inside.

Why R. A footprint is the set of cells hit by the piece's deprojected pixels, so its boundary
cells sit on the piece outline (to within a cell), and the estimated gap between two pieces is
the distance D p between their nearest cell centres. A cell is in the grown footprint when its
centre is closer than R cells to a footprint cell centre. Two grown footprints share a cell
when some cell centre x has d_A(x) < R and d_B(x) < R. Along a grid axis, with c an even
number of cells and R = c / (2 p) + 1/2, the middle cell between two footprints D cells apart is
within R of both exactly when D <= c / p. Hence

    thick contours of A and B overlap  <=>  estimated gap(A, B) <= clearance,

exactly along the grid axes and to within one cell (p) in other directions. Measured on
rendered pairs, the estimated gap is within +-0.5 mm of the true one at p = 0.5 mm.
`raster_pitch_for` picks the pitch so that the clearance is an even number of cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import combinations

import cv2
import numpy as np

from soma_bt.soma.distance import group, singletons
from soma_bt.vision.raster import Footprint, TableGrid


@dataclass
class Overlap:
    """The overlap region of two pieces' thick contours: `mask` (h, w) bool whose cell (0, 0)
    is grid cell (row0, col0); `pair` is sorted."""

    pair: tuple[str, str]
    row0: int
    col0: int
    mask: np.ndarray

    @property
    def n_cells(self) -> int:
        """Number of cells in the region."""
        return int(np.count_nonzero(self.mask))

    @property
    def rows(self) -> np.ndarray:
        """Global grid rows of the region's cells."""
        return np.nonzero(self.mask)[0] + self.row0

    @property
    def cols(self) -> np.ndarray:
        """Global grid columns of the region's cells."""
        return np.nonzero(self.mask)[1] + self.col0

    def centre_cell(self) -> tuple[float, float]:
        """Mean (row, col) of the region's cells (grid units)."""
        r, c = np.nonzero(self.mask)
        return float(r.mean()) + self.row0, float(c.mean()) + self.col0


@dataclass
class ContactResult:
    """Contacts of one frame: the grid, the thick-contour radius (cells), the overlap regions,
    the clusters (connected groups of the overlap graph, largest first, singletons included)
    and the isolated letters."""

    grid: TableGrid
    radius_cells: float
    overlaps: list[Overlap] = field(default_factory=list)
    clusters: list[list[str]] = field(default_factory=list)
    isolated: list[str] = field(default_factory=list)


def raster_pitch_for(clearance_m: float, target_pitch_m: float) -> float:
    """The grid pitch nearest `target_pitch_m` that divides the clearance into an even number
    of cells."""
    if clearance_m <= 0:
        return target_pitch_m
    return clearance_m / (2 * max(1, round(clearance_m / (2 * target_pitch_m))))


def thick_radius_cells(clearance_m: float, pitch_m: float) -> float:
    """Growth radius R = (c + p) / (2 p) in cells that makes grown footprints overlap exactly
    when their estimated gap is at most the clearance c (see the module docstring)."""
    return (clearance_m + pitch_m) / (2.0 * pitch_m)


@dataclass
class _Grown:
    row0: int
    col0: int
    mask: np.ndarray  # bool

    @property
    def row1(self) -> int:
        return self.row0 + self.mask.shape[0]

    @property
    def col1(self) -> int:
        return self.col0 + self.mask.shape[1]


def grow(footprint: Footprint, radius_cells: float) -> _Grown:
    """The footprint grown by the open disc of `radius_cells` (exact Euclidean distance
    transform), in its own window of the global grid."""
    k = max(0, math.ceil(radius_cells))
    padded = cv2.copyMakeBorder(footprint.mask.astype(np.uint8), k, k, k, k,
                                cv2.BORDER_CONSTANT, value=0)
    outside = cv2.distanceTransform(1 - padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return _Grown(footprint.row0 - k, footprint.col0 - k, outside < radius_cells)


def thick_contour(footprint: Footprint, radius_cells: float) -> tuple[int, int, np.ndarray]:
    """The thick contour of a footprint: cells closer than R to its outline, outside or
    inside. Returns (row0, col0, mask) of its window in the global grid."""
    grown = grow(footprint, radius_cells)
    k = footprint.row0 - grown.row0
    padded = cv2.copyMakeBorder(footprint.mask.astype(np.uint8), k, k, k, k,
                                cv2.BORDER_CONSTANT, value=0)
    inside = cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return grown.row0, grown.col0, grown.mask & (inside <= radius_cells)


def _overlap(a: _Grown, b: _Grown) -> tuple[int, int, np.ndarray] | None:
    r0, r1 = max(a.row0, b.row0), min(a.row1, b.row1)
    c0, c1 = max(a.col0, b.col0), min(a.col1, b.col1)
    if r0 >= r1 or c0 >= c1:
        return None
    both = (a.mask[r0 - a.row0:r1 - a.row0, c0 - a.col0:c1 - a.col0]
            & b.mask[r0 - b.row0:r1 - b.row0, c0 - b.col0:c1 - b.col0])
    if not both.any():
        return None
    return r0, c0, both


def find_contacts(grid: TableGrid, footprints: dict[str, Footprint],
                  clearance_m: float) -> ContactResult:
    """Grow every footprint by the clearance radius, intersect them pairwise and group the
    pieces. Returns the overlaps (one per pair in contact), clusters and isolated letters."""
    radius = thick_radius_cells(clearance_m, grid.pitch_m)
    grown = {k: grow(f, radius) for k, f in footprints.items()}
    result = ContactResult(grid, radius)
    for a, b in combinations(sorted(grown), 2):
        hit = _overlap(grown[a], grown[b])
        if hit is not None:
            result.overlaps.append(Overlap((a, b), *hit))
    result.clusters = group(sorted(footprints), [o.pair for o in result.overlaps])
    result.isolated = singletons(result.clusters)
    return result
