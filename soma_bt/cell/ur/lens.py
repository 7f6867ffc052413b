"""The lens distortion of a RealSense colour stream, undone at capture (`RealSenseCamera`).

librealsense reports each stream's distortion model and five coefficients with its
intrinsics. `undistortion` builds, once, the remap that puts every captured pixel where the
pinhole camera of the stream's K would have seen it, so a Frame is an ideal pinhole frame and
nothing downstream knows of a lens.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from soma_bt.cell.base import CameraFault

# librealsense's distortion models (rs2_distortion in rs_types.h), as pyrealsense2's
# `rs.distortion` names them; a Brown-Conrady stream's `coeffs` are [k1, k2, p1, p2, k3].
BROWN_CONRADY_MODELS = ("brown_conrady", "modified_brown_conrady", "inverse_brown_conrady")
FISHEYE_MODELS = ("ftheta", "kannala_brandt4")
DISTORTION_MODELS = ("none", *BROWN_CONRADY_MODELS, *FISHEYE_MODELS)
COEFF_NAMES = ("k1", "k2", "p1", "p2", "k3")
# CPUs whose librealsense builds align with SSE (-mssse3 on every Unix build but ARM and
# POWER, __SSSE3__ defined on Windows: librealsense's CMake/*_config.cmake).
SSE_MACHINES = frozenset({"x86_64", "amd64", "x86", "i386", "i686"})


def distort_normalised(model: str, coeffs: Sequence[float], x: np.ndarray,
                       y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the pinhole point of normalised coordinates (x, y) = (X/Z, Y/Z) lies in the
    distorted image (normalised coordinates too), as librealsense 2.54's
    `rs2_project_point_to_pixel` (rsutil.h) maps it for a Brown-Conrady model: radial factor
    f = 1 + k1 r^2 + k2 r^4 + k3 r^6 (r of the pinhole point), then the tangential terms
    2 p1 x y + p2 (r^2 + 2 x^2) and p1 (r^2 + 2 y^2) + 2 p2 x y, taken at the pinhole point for
    brown_conrady (OpenCV's model) and at the radially distorted point (x f, y f) for
    modified_brown_conrady and inverse_brown_conrady (librealsense projects the two alike, and
    since 2021 (its pull request #8523) deprojects inverse_brown_conrady by this projection's
    iterative inverse: its docs' older reading, coefficients that map the distorted point to
    the pinhole one, is no longer what the library computes)."""
    k1, k2, p1, p2, k3 = (float(c) for c in coeffs)
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xr, yr = x * radial, y * radial
    tx, ty = (x, y) if model == "brown_conrady" else (xr, yr)
    return (xr + 2.0 * p1 * tx * ty + p2 * (r2 + 2.0 * tx * tx),
            yr + 2.0 * p2 * tx * ty + p1 * (r2 + 2.0 * ty * ty))


def align_distorts_depth(model: str, machine: str) -> bool:
    """Whether librealsense's align (depth to colour) leaves the depth in the colour stream's
    distorted image, given the colour's model and the CPU (`platform.machine()`): its generic
    code projects depth into the colour image with `rs2_project_point_to_pixel`, every model's
    distortion included, but its SSE code (x86 builds, the PyPI wheels) applies only
    modified_brown_conrady's and places depth at the pinhole pixels of K for the others
    (src/proc/sse/sse-align.cpp, `align_depth_to_other`). A CUDA build (`align_cuda`, Jetson)
    also applies only modified_brown_conrady's; it is not told apart from the generic code."""
    return model == "modified_brown_conrady" or machine.lower() not in SSE_MACHINES


@dataclass(frozen=True)
class Undistortion:
    """The remap of a distorted colour stream's frames onto the pinhole image of its K:
    `map_x`, `map_y` (H, W) float32 are where each pinhole pixel lies in the captured image;
    `depth`: whether the aligned depth lies in the distorted image too (then it is remapped to
    the nearest pixel) or was placed at the pinhole pixels by librealsense's align (left as it
    is); `shift_px` the largest distance a pixel moves; `outside` the share of the pinhole
    image that falls outside the captured one (black, no depth)."""

    model: str
    coeffs: tuple[float, ...]
    map_x: np.ndarray
    map_y: np.ndarray
    depth: bool
    shift_px: float
    outside: float

    def apply(self, rgb: np.ndarray, raw_depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A captured colour image (H, W, 3) and its aligned depth (H, W) in device units, as
        the pinhole camera would have taken them."""
        import cv2

        rgb = cv2.remap(rgb, self.map_x, self.map_y, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if self.depth:
            raw_depth = cv2.remap(raw_depth, self.map_x, self.map_y, cv2.INTER_NEAREST,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return rgb, raw_depth

    def note(self) -> str:
        """What is done, for the run's log."""
        coeffs = ", ".join(f"{n} = {c:.6g}" for n, c in zip(COEFF_NAMES, self.coeffs, strict=True))
        depth = ("aligned depth remapped to the nearest pixel" if self.depth else
                 "aligned depth left as aligned (librealsense's SSE align places depth at the "
                 f"pinhole pixels for {self.model})")
        outside = (f"; {self.outside:.1%} of the pinhole image lies outside the captured one "
                   "(black, no depth)" if self.outside > 0 else "")
        return (f"camera: colour lens distortion undone at capture: librealsense model "
                f"{self.model}, {coeffs} (pixels move up to {self.shift_px:.1f} px); colour "
                f"remapped bilinearly onto the pinhole intrinsics, {depth}{outside}")


def undistortion(model: str, coeffs: Sequence[float], intrinsics: np.ndarray,
                 size_px: tuple[int, int], machine: str) -> Undistortion | None:
    """The remap that undoes a colour stream's lens distortion (librealsense `model` and its 5
    `coeffs`; `intrinsics` K, `size_px` (width, height), `machine` the CPU, for
    `align_distorts_depth`), or None for no distortion (model none, or every coefficient 0).
    CameraFault naming the model for a fisheye or an unknown one."""
    if model in FISHEYE_MODELS or model not in DISTORTION_MODELS:
        kind = "a fisheye model" if model in FISHEYE_MODELS else "a model unknown to soma-bt"
        raise CameraFault(f"camera: the colour stream's lens distortion model is {model}, {kind}: "
                          "soma-bt undoes librealsense's Brown-Conrady models only ("
                          f"{', '.join(BROWN_CONRADY_MODELS)})")
    coeffs = tuple(float(c) for c in coeffs)
    if len(coeffs) != len(COEFF_NAMES):
        raise CameraFault(f"camera: the colour stream's lens distortion {model} has "
                          f"{len(coeffs)} coefficients, not {len(COEFF_NAMES)}")
    if model == "none" or not any(coeffs):
        return None
    k = np.asarray(intrinsics, float)
    w, h = size_px
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    xd, yd = distort_normalised(model, coeffs, (u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1])
    map_x, map_y = xd * k[0, 0] + k[0, 2], yd * k[1, 1] + k[1, 2]
    inside = (map_x > -0.5) & (map_x < w - 0.5) & (map_y > -0.5) & (map_y < h - 0.5)
    return Undistortion(model=model, coeffs=coeffs, map_x=map_x.astype(np.float32),
                        map_y=map_y.astype(np.float32),
                        depth=align_distorts_depth(model, machine),
                        shift_px=float(np.max(np.hypot(map_x - u, map_y - v))),
                        outside=float(1.0 - np.mean(inside)))
