"""The simulated RGB-D camera: pybullet's TinyRenderer (headless) from a camera pose and
pinhole intrinsics, returning a `Frame` with planar depth in metres."""

from __future__ import annotations

import numpy as np
import pybullet as p

from soma_bt.cell.config import CameraConfig
from soma_bt.cell.frame import Frame

# OpenCV optical frame (x right, y down, z forward) -> OpenGL eye frame (x right, y up, z back).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def projection_matrix(cam: CameraConfig) -> np.ndarray:
    """OpenGL projection matrix (4x4, row-major) equivalent to the pinhole intrinsics, with
    integer pixel coordinates at pixel centres and row 0 at the top of the image.

    TinyRenderer's pixel grid sits half a pixel off OpenGL's (pixel centres at integer NDC
    steps), so the principal-point terms carry that half pixel: measured, a box centred on
    the optical axis rendered centred at (cx + 0.5, cy - 0.5) with the textbook terms, a
    0.4 mm bias of every perceived position at the scan height (tests/test_sim_camera.py)."""
    w, h, n, f = cam.width_px, cam.height_px, cam.near_m, cam.far_m
    return np.array([
        [2 * cam.fx_px / w, 0.0, 1.0 - 2 * cam.cx_px / w, 0.0],
        [0.0, 2 * cam.fy_px / h, (2 * cam.cy_px + 2) / h - 1.0, 0.0],
        [0.0, 0.0, -(f + n) / (f - n), -2 * f * n / (f - n)],
        [0.0, 0.0, -1.0, 0.0],
    ])


def depth_from_buffer(buffer: np.ndarray, near_m: float, far_m: float) -> np.ndarray:
    """Planar depth in metres from pybullet's non-linear depth buffer."""
    return (far_m * near_m / (far_m - (far_m - near_m) * buffer)).astype(np.float32)


def render(client: int, camera_to_world: np.ndarray, cam: CameraConfig,
           time_s: float = 0.0, shadow: bool = False) -> tuple[Frame, np.ndarray]:
    """Render one frame; returns the Frame and pybullet's segmentation buffer (body ids).

    The segmentation buffer is simulator ground truth: only evaluation code may read it.
    """
    view = np.linalg.inv(camera_to_world @ _CV_TO_GL)
    proj = projection_matrix(cam)
    width, height, rgba, depth, seg = p.getCameraImage(
        cam.width_px, cam.height_px,
        viewMatrix=view.T.reshape(-1).tolist(), projectionMatrix=proj.T.reshape(-1).tolist(),
        renderer=p.ER_TINY_RENDERER, shadow=int(shadow),
        flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX, physicsClientId=client)
    rgb = np.asarray(rgba, np.uint8).reshape(height, width, 4)[:, :, :3].copy()
    depth_m = depth_from_buffer(np.asarray(depth, np.float32).reshape(height, width),
                                cam.near_m, cam.far_m)
    depth_m[depth_m >= cam.far_m * 0.999] = 0.0
    seg_ids = np.asarray(seg, np.int64).reshape(height, width)
    body_ids = np.where(seg_ids >= 0, seg_ids & ((1 << 24) - 1), -1)
    frame = Frame(rgb=rgb, depth_m=depth_m, intrinsics=np.array(
        [[cam.fx_px, 0, cam.cx_px], [0, cam.fy_px, cam.cy_px], [0, 0, 1]], float),
        camera_to_world=np.asarray(camera_to_world, float).copy(), time_s=time_s)
    return frame, body_ids
