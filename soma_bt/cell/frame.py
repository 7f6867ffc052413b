"""One RGB-D camera frame: what every backend's camera delivers and all that vision may see."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEPTH_PNG_MAX_MM = 65535        # a 16-bit depth PNG holds millimetres up to this

# Least share of pixels with a depth reading for a frame to be used: a depth stream that
# delivers (almost) nothing, all zeros or NaN, is a camera fault, not an empty table.
MIN_DEPTH_COVERAGE = 0.2
MAX_MEDIAN_DEPTH_M = 10.0   # a table cell's camera reads nothing this far: other units


@dataclass
class Frame:
    """An RGB-D frame with its calibration.

    `rgb` (H, W, 3) uint8; `depth_m` (H, W) float32 planar depth in metres (0 = no reading);
    `intrinsics` 3x3 pinhole matrix K; `camera_to_world` 4x4 pose of the OpenCV optical frame
    (x right, y down, z forward) in the world; `time_s` the clock when it was taken.
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    intrinsics: np.ndarray
    camera_to_world: np.ndarray
    time_s: float = 0.0

    def defect(self) -> str | None:
        """Why vision cannot use this frame (array shapes or types, depth that is not float
        metres, a calibration that is not finite, a depth stream with readings at under
        `MIN_DEPTH_COVERAGE` of the pixels), or None when it can."""
        rgb, depth = np.asarray(self.rgb), np.asarray(self.depth_m)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            return f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}"
        if depth.shape != rgb.shape[:2]:
            return f"depth shape {depth.shape} differs from rgb {rgb.shape[:2]}"
        if not np.issubdtype(depth.dtype, np.floating):
            return (f"depth must be float metres, got {depth.dtype} (a {depth.dtype} depth "
                    "image is in sensor units or millimetres: scale it to metres first)")
        k, pose = np.asarray(self.intrinsics), np.asarray(self.camera_to_world)
        if k.shape != (3, 3) or pose.shape != (4, 4):
            return "the frame needs 3x3 intrinsics and a 4x4 camera_to_world"
        if not (np.all(np.isfinite(k)) and np.all(np.isfinite(pose))):
            return "intrinsics or camera_to_world not finite"
        if depth.size == 0:
            return "an empty frame"
        with np.errstate(invalid="ignore"):
            reading = np.isfinite(depth) & (depth > 0)
        coverage = float(np.count_nonzero(reading)) / depth.size
        if coverage < MIN_DEPTH_COVERAGE:
            return (f"depth readings at {coverage:.0%} of the pixels (at least "
                    f"{MIN_DEPTH_COVERAGE:.0%} needed): the depth stream delivered no image")
        # The units need no exact median: every 4th row and column of the readings tell them
        # (the whole image's took 6 ms, and every frame is checked twice).
        sample = depth[::4, ::4][reading[::4, ::4]]
        median_m = float(np.median(sample if sample.size else depth[reading]))
        if median_m > MAX_MEDIAN_DEPTH_M:
            return (f"depth readings {median_m:.4g} m away at the median: depth must be in "
                    f"metres (the cell's camera looks at a table under {MAX_MEDIAN_DEPTH_M:g} m "
                    "away)")
        return None

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return int(self.rgb.shape[1]), int(self.rgb.shape[0])

    def camera_points(self, points_world_m: np.ndarray) -> np.ndarray:
        """World points (N, 3) in the optical frame (N, 3); z is their planar depth."""
        pts = np.atleast_2d(np.asarray(points_world_m, float))
        world_to_cam = np.linalg.inv(self.camera_to_world)
        return pts @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]

    def pixels(self, camera_points_m: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) [u, v] of points (N, 3) in the optical frame."""
        uvw = camera_points_m @ self.intrinsics.T
        return uvw[:, :2] / uvw[:, 2:3]

    def project(self, points_world_m: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) [u, v] of world points (N, 3); pixel centres are integers."""
        return self.pixels(self.camera_points(points_world_m))

    def deproject(self, uv_px: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """World points (N, 3) of pixels (N, 2) at planar depths (N,)."""
        uv = np.atleast_2d(np.asarray(uv_px, float))
        z = np.asarray(depth_m, float).reshape(-1)
        k = self.intrinsics
        x = (uv[:, 0] - k[0, 2]) / k[0, 0] * z
        y = (uv[:, 1] - k[1, 2]) / k[1, 1] * z
        cam = np.stack([x, y, z], axis=1)
        return cam @ self.camera_to_world[:3, :3].T + self.camera_to_world[:3, 3]


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """Planar depth as a depth PNG holds it: uint16 millimetres, rounded to the nearest, 0 = no
    reading (0, negative or not finite), clipped at `DEPTH_PNG_MAX_MM`."""
    depth = np.asarray(depth_m, np.float64)
    mm = np.where(np.isfinite(depth) & (depth > 0), np.rint(depth * 1000.0), 0.0)
    return np.clip(mm, 0, DEPTH_PNG_MAX_MM).astype(np.uint16)


def _write_png(path: Path, image: np.ndarray) -> None:
    import cv2

    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(f"{path}: OpenCV cannot encode a {image.shape} {image.dtype} PNG")
    Path(path).write_bytes(data.tobytes())


def write_frame_pngs(frame: Frame, rgb_path: str | Path,
                     depth_path: str | Path | None = None) -> None:
    """Write a frame's colour image as an 8-bit RGB PNG (what `soma-bt vision calibrate
    --image` reads) and, with `depth_path`, its depth as a 16-bit PNG in millimetres
    (`depth_to_mm`). The files are PNG whatever their names; raises OSError when one cannot be
    written."""
    _write_png(Path(rgb_path), np.ascontiguousarray(np.asarray(frame.rgb)[:, :, ::-1]))
    if depth_path is not None:
        _write_png(Path(depth_path), depth_to_mm(frame.depth_m))
