"""Cameras of the real cell, pluggable into `UrCell(cfg, camera=...)`.

A camera takes the camera-to-world pose (the cell computes it from the TCP pose and the
hand-eye transform) and returns a `Frame` in the same form as the simulated camera's: RGB
uint8, planar depth float32 in metres (0 = no reading), the 3x3 intrinsics, that pose.

- `RealSenseCamera`: an Intel RealSense (the paper's SR305) through `pyrealsense2`, an optional
  extra (`pip install soma-bt[realsense]`; SR305 support ends after librealsense 2.54, hence
  the pin 2.54.2.5684). The colour stream at the [camera] size, the depth stream at the SR305's
  depth mode (640x480: its coded-light depth sensor has no other full-frame mode, whatever the
  colour size), depth aligned to colour (so the frame has the colour size), the colour
  stream's intrinsics read from the device, the device's depth scale applied (SR305: 1/8 mm
  per unit, not the D400's 1 mm). The
  hand-eye transform is the one of the colour optical frame (x right, y down, z forward).
  Frames queued during the motion are drained first; a dropped or late frame (none within
  `frame_timeout_s`, a missing stream, a repeated frame number) is retried `retries` times,
  then the capture fails with a CellFault.
- `SimulatedCamera`: renders a pybullet world of a formation (nominal physics, settled once)
  with the simulated camera: for tests of the `ur` backend against the fake controller.
"""

from __future__ import annotations

import time
from types import ModuleType
from typing import Any, Protocol

import numpy as np

from soma_bt.cell.base import CellFault
from soma_bt.cell.config import CameraConfig, CellConfig, RealCameraConfig
from soma_bt.cell.frame import Frame

INSTALL_HINT = "pip install soma-bt[realsense]  (pins pyrealsense2==2.54.2.5684 for the SR305)"
FPS = 30
DEPTH_SIZE_PX = (640, 480)       # SR305 depth modes: 640x480 (and 640x240) only


class Camera(Protocol):
    """What `UrCell` needs of a camera."""

    def capture(self, camera_to_world: np.ndarray, time_s: float) -> Frame:
        """One RGB-D frame taken now, with the given extrinsics (raises CellFault)."""
        ...

    def close(self) -> None:
        """Release the device."""
        ...


def import_realsense() -> ModuleType:
    """`pyrealsense2`, or a CellFault saying how to install it."""
    try:
        import pyrealsense2
    except ImportError as exc:
        raise CellFault(f"camera: pyrealsense2 is not installed: {INSTALL_HINT}") from exc
    return pyrealsense2


class RealSenseCamera:
    """An Intel RealSense RGB-D camera (see the module docstring)."""

    def __init__(self, real: RealCameraConfig, camera: CameraConfig,
                 rs: ModuleType | Any | None = None) -> None:
        self.rs = rs if rs is not None else import_realsense()
        self.real, self.camera = real, camera
        self.timeout_ms = max(1, round(1000 * real.frame_timeout_s))
        self._last_frame_number: int | None = None
        rs = self.rs
        self.pipeline = rs.pipeline()
        config = rs.config()
        if real.serial:
            config.enable_device(real.serial)
        config.enable_stream(rs.stream.depth, DEPTH_SIZE_PX[0], DEPTH_SIZE_PX[1], rs.format.z16,
                             FPS)
        config.enable_stream(rs.stream.color, camera.width_px, camera.height_px,
                             rs.format.rgb8, FPS)
        try:
            profile = self.pipeline.start(config)
        except RuntimeError as exc:
            which = f"serial {real.serial}" if real.serial else "any device"
            raise CellFault(f"camera: cannot start the RealSense ({which}, colour "
                            f"{camera.width_px}x{camera.height_px} rgb8 and depth "
                            f"{DEPTH_SIZE_PX[0]}x{DEPTH_SIZE_PX[1]} z16 @ {FPS} Hz; "
                            "rs-enumerate-devices lists the modes the device has): "
                            f"{exc}") from exc
        self.depth_scale_m = float(profile.get_device().first_depth_sensor().get_depth_scale())
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self.intrinsics = np.array([[intr.fx, 0.0, intr.ppx], [0.0, intr.fy, intr.ppy],
                                    [0.0, 0.0, 1.0]])
        self.size_px = (int(intr.width), int(intr.height))
        self.align = rs.align(rs.stream.color)
        for _ in range(real.warmup_frames):
            self._wait()

    def _wait(self) -> Any | None:
        ok, frames = self.pipeline.try_wait_for_frames(self.timeout_ms)
        return frames if ok else None

    def _drain(self) -> None:
        """Drop the framesets queued while the robot moved."""
        for _ in range(16):
            frames = self.pipeline.poll_for_frames()
            if not frames:
                return

    def capture(self, camera_to_world: np.ndarray, time_s: float) -> Frame:
        """A fresh aligned frame; retried `retries` times, then CellFault."""
        self._drain()
        problems: list[str] = []
        for _ in range(self.real.retries + 1):
            t0 = time.monotonic()
            frames = self._wait()
            if frames is None:
                problems.append(f"no frame within {self.real.frame_timeout_s:g} s")
                continue
            aligned = self.align.process(frames)
            depth, color = aligned.get_depth_frame(), aligned.get_color_frame()
            if not depth or not color:
                problems.append("a stream was missing in the frameset")
                continue
            number = int(color.get_frame_number())
            if number == self._last_frame_number:
                problems.append(f"frame {number} repeated")
                continue
            if time.monotonic() - t0 > self.real.frame_timeout_s:
                problems.append("frame late")
                continue
            rgb, raw = np.asanyarray(color.get_data()), np.asanyarray(depth.get_data())
            w, h = self.size_px
            if rgb.shape != (h, w, 3) or raw.shape != (h, w):
                problems.append(f"frame sizes colour {'x'.join(map(str, rgb.shape[:2]))}, depth "
                                f"{'x'.join(map(str, raw.shape[:2]))}, not {h}x{w} (rows x "
                                "columns; depth not aligned to colour?)")
                continue
            self._last_frame_number = number
            depth_m = raw.astype(np.float32) * np.float32(self.depth_scale_m)
            return Frame(rgb=np.ascontiguousarray(rgb, dtype=np.uint8), depth_m=depth_m,
                         intrinsics=self.intrinsics.copy(),
                         camera_to_world=np.asarray(camera_to_world, float).copy(),
                         time_s=time_s)
        raise CellFault(f"camera: no usable frame after {self.real.retries + 1} attempts "
                        f"({'; '.join(problems)})")

    def close(self) -> None:
        """Stop streaming."""
        try:
            self.pipeline.stop()
        except RuntimeError:
            return


class SimulatedCamera:
    """Renders a settled pybullet world of a formation (tests of the `ur` backend)."""

    def __init__(self, config: CellConfig, formation: Any | None = None) -> None:
        from soma_bt.cell.sim.world import SimWorld
        from soma_bt.physics.params import nominal_params

        self.config = config
        self.world = SimWorld(config, nominal_params(config))
        if formation is not None:
            self.world.place_formation(formation)
        self.world.settle(1.0)
        self.captures = 0

    def capture(self, camera_to_world: np.ndarray, time_s: float) -> Frame:
        """Render the world from the pose."""
        from soma_bt.cell.sim import camera as sim_camera

        frame, _ = sim_camera.render(self.world.client, camera_to_world, self.config.camera,
                                     time_s)
        self.captures += 1
        return frame

    def remove(self, letter: str) -> None:
        """Take a piece out of the world (a test harness mirroring a place in the bin)."""
        if letter in self.world.pieces:
            self.world.remove_piece(letter)

    def close(self) -> None:
        """Disconnect the world."""
        self.world.close()
