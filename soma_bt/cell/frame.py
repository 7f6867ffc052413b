"""One RGB-D camera frame: what every backend's camera delivers and all that vision may see."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return int(self.rgb.shape[1]), int(self.rgb.shape[0])

    def project(self, points_world_m: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) [u, v] of world points (N, 3); pixel centres are integers."""
        pts = np.atleast_2d(np.asarray(points_world_m, float))
        world_to_cam = np.linalg.inv(self.camera_to_world)
        cam = pts @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
        uvw = cam @ self.intrinsics.T
        return uvw[:, :2] / uvw[:, 2:3]

    def deproject(self, uv_px: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """World points (N, 3) of pixels (N, 2) at planar depths (N,)."""
        uv = np.atleast_2d(np.asarray(uv_px, float))
        z = np.asarray(depth_m, float).reshape(-1)
        k = self.intrinsics
        x = (uv[:, 0] - k[0, 2]) / k[0, 0] * z
        y = (uv[:, 1] - k[1, 2]) / k[1, 1] * z
        cam = np.stack([x, y, z], axis=1)
        return cam @ self.camera_to_world[:3, :3].T + self.camera_to_world[:3, 3]
