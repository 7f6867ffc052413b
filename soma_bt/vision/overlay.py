"""Debug images of a perceived scene (BGR uint8, ready for cv2.imwrite)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from soma_bt.soma.pieces import PIECES
from soma_bt.vision.contacts import thick_contour

if TYPE_CHECKING:
    from soma_bt.vision.scene import Scene

_RELIABLE_BGR = (60, 255, 60)
_UNRELIABLE_BGR = (0, 200, 255)


def _bgr(letter: str) -> tuple[int, int, int]:
    r, g, b = PIECES[letter].colour_rgb
    return int(b), int(g), int(r)


def _dimmed(scene: Scene) -> np.ndarray:
    bgr = cv2.cvtColor(np.ascontiguousarray(scene.frame.rgb), cv2.COLOR_RGB2BGR)
    return (bgr * 0.45).astype(np.uint8)


def _label(img: np.ndarray, text: str, uv: np.ndarray, colour: tuple[int, int, int]) -> None:
    org = (int(uv[0]) - 6, int(uv[1]) + 6)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour, 1, cv2.LINE_AA)


def _paint_cells(img: np.ndarray, scene: Scene, row0: int, col0: int, mask: np.ndarray,
                 colour: tuple[int, int, int]) -> None:
    """Paint raster cells (on the table plane) into the camera image."""
    r, c = np.nonzero(mask)
    if len(r) == 0:
        return
    uv = np.rint(scene.frame.project(scene.grid.centres_world_m(r + row0, c + col0)))
    h, w = img.shape[:2]
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    canvas = np.zeros((h, w), np.uint8)
    canvas[uv[ok, 1].astype(int), uv[ok, 0].astype(int)] = 1
    canvas = cv2.dilate(canvas, np.ones((2, 2), np.uint8))
    img[canvas > 0] = colour


def _draw_arrows(img: np.ndarray, scene: Scene) -> None:
    for contact in scene.contacts:
        a = contact.arrow
        colour = _RELIABLE_BGR if a.reliable else _UNRELIABLE_BGR
        start = tuple(int(round(v)) for v in a.start_px)
        end = tuple(int(round(v)) for v in a.end_px)
        cv2.arrowedLine(img, start, end, colour, 2, cv2.LINE_AA, tipLength=0.2)
        cv2.circle(img, tuple(int(round(v)) for v in a.reference_px), 3, (255, 255, 255), -1)


def draw_overlays(scene: Scene) -> dict[str, np.ndarray]:
    """`masks`, `thick_contours`, `overlaps`, `arrows` (over the camera image) and `topdown`
    (the metric raster) images of a scene; see `Scene.overlays`."""
    out: dict[str, np.ndarray] = {}
    base = _dimmed(scene)

    masks = base.copy()
    for p in scene.pieces:
        masks[p.mask] = _bgr(p.letter)
    for p in scene.pieces:
        _label(masks, p.letter, scene.frame.project(p.centroid_m[None])[0], (255, 255, 255))
    out["masks"] = masks

    thick = base.copy()
    focal = float(scene.frame.intrinsics[0, 0])
    width_m = scene.clearance_m + scene.grid.pitch_m
    for p in scene.pieces:
        cam_z = float((p.centroid_m - scene.frame.camera_to_world[:3, 3])
                      @ scene.frame.camera_to_world[:3, 2])
        px = max(1, int(round(width_m * focal / cam_z)))
        layer = thick.copy()
        cv2.drawContours(layer, p.contours, -1, _bgr(p.letter), px, cv2.LINE_AA)
        thick = cv2.addWeighted(thick, 0.4, layer, 0.6, 0.0)
    out["thick_contours"] = thick

    over = masks.copy()
    for c in scene.contacts:
        _paint_cells(over, scene, c.region.row0, c.region.col0, c.region.mask, (255, 255, 255))
    out["overlaps"] = over

    arrows = over.copy()
    _draw_arrows(arrows, scene)
    out["arrows"] = arrows

    out["topdown"] = _topdown(scene)
    return out


def _topdown(scene: Scene) -> np.ndarray:
    """The metric raster: footprints, thick contours, overlaps and arrows, +y up."""
    grid = scene.grid
    img = np.full((*grid.shape, 3), 40, np.uint8)
    for p in scene.pieces:
        r0, c0, band = thick_contour(p.footprint, scene.radius_cells)
        _blit(img, r0, c0, band, tuple(int(v * 0.5) for v in _bgr(p.letter)))
    for p in scene.pieces:
        fp = p.footprint
        _blit(img, fp.row0, fp.col0, fp.mask, _bgr(p.letter))
    for c in scene.contacts:
        _blit(img, c.region.row0, c.region.col0, c.region.mask, (255, 255, 255))
    for c in scene.contacts:
        a = c.arrow
        pts = []
        for xyz in (a.start_m, a.end_m):
            col = (xyz[0] - grid.x_min_m) / grid.pitch_m
            row = (grid.y_max_m - xyz[1]) / grid.pitch_m
            pts.append((int(round(col)), int(round(row))))
        cv2.arrowedLine(img, pts[0], pts[1], _RELIABLE_BGR if a.reliable else _UNRELIABLE_BGR,
                        3, cv2.LINE_AA, tipLength=0.15)
    return img


def _blit(img: np.ndarray, row0: int, col0: int, mask: np.ndarray,
          colour: tuple[int, int, int]) -> None:
    """Paint a window mask into the raster image, clipped to it."""
    h, w = img.shape[:2]
    r0, c0 = max(row0, 0), max(col0, 0)
    r1, c1 = min(row0 + mask.shape[0], h), min(col0 + mask.shape[1], w)
    if r0 >= r1 or c0 >= c1:
        return
    sub = mask[r0 - row0:r1 - row0, c0 - col0:c1 - col0]
    img[r0:r1, c0:c1][sub] = colour
