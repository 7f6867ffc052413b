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
  then the capture fails with a CameraFault.
  The colour sensor's exposure, gain and white balance are locked for the run (vision's HSV
  ranges hold only under the ones they were calibrated under, and auto-exposure / auto white
  balance drifting between frames turns one piece's colour into another's): a value given in
  [realsense] (`exposure_us`, `gain`, `white_balance_k`) is set, with its auto control off,
  before the warm-up frames; one left at its default is left to the auto control over the
  warm-up frames, then frozen by switching the auto control off. A frozen value is not read
  and written back: while an auto control runs, librealsense reports the last manual value,
  not the one the auto control chose (librealsense issues #1624, #2549, #9437), and writing
  that back would undo the settling; what is read once the auto control is off is what is in
  effect. The values in effect are read back and kept in `colour_lock` (cell-file units) and
  `notes` (the run logs them). An explicit value the device has no control for, or outside the
  device's range, is a CameraFault naming the key, the value and the range, raised at start
  (before the robot connects).
  The colour stream's lens distortion (the intrinsics' `model` and `coeffs`) is undone at
  capture, so that every frame is the ideal pinhole frame of the intrinsics K that it carries
  and nothing downstream knows of a lens: `lens.undistortion` builds the maps once at start, each
  frame's colour is remapped bilinearly, its aligned depth to the nearest pixel (0 stays "no
  reading", no depth is interpolated across a silhouette) where librealsense's align left it
  in the distorted image (see `lens.align_distorts_depth`). The SR305's colour stream reports no
  distortion (librealsense's sr300 driver); a model none, or all coefficients 0, leaves the
  frames as they are. The fisheye models (ftheta, kannala_brandt4) are refused at start.
- `SimulatedCamera`: renders a pybullet world of a formation (nominal physics, settled once)
  with the simulated camera: for tests of the `ur` backend against the fake controller.
"""

from __future__ import annotations

import platform
import time
from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from soma_bt.cell.base import CameraFault, CellFault
from soma_bt.cell.config import CameraConfig, CellConfig, RealCameraConfig
from soma_bt.cell.frame import Frame
from soma_bt.cell.ur.lens import DISTORTION_MODELS, undistortion

if TYPE_CHECKING:
    from soma_bt.soma.formation import Formation

INSTALL_HINT = "pip install soma-bt[realsense]  (pins pyrealsense2==2.54.2.5684 for the SR305)"
FPS = 30
DEPTH_SIZE_PX = (640, 480)       # SR305 depth modes: 640x480 (and 640x240) only
EXPOSURE_UNIT_US = 100.0         # a colour sensor's exposure option counts 100 us (UVC's unit)


@dataclass(frozen=True)
class ColourControl:
    """One locked control of the colour sensor: its [realsense] key, the `rs.option` it sets,
    the auto control that drives it, the key's units per device unit and the key's value that
    means "freeze what the auto control left"."""

    key: str
    option: str
    auto: str
    per_unit: float
    freeze: float


COLOUR_CONTROLS = (
    ColourControl("exposure_us", "exposure", "enable_auto_exposure", EXPOSURE_UNIT_US, 0.0),
    ColourControl("gain", "gain", "enable_auto_exposure", 1.0, -1.0),
    ColourControl("white_balance_k", "white_balance", "enable_auto_white_balance", 1.0, 0.0),
)
# An auto control is switched off before the warm-up frames when the value it settles is given
# (exposure, white balance), else after them: a given gain alone does not cut the settling short.
AUTO_SETTLES = {"enable_auto_exposure": "exposure_us",
                "enable_auto_white_balance": "white_balance_k"}


def cell_number(value: float) -> str:
    """A value as a cell file would hold it (no exponent below 10^7)."""
    return f"{value:.7g}"


class Camera(Protocol):
    """What `UrCell` needs of a camera (and, optionally, `notes`: lines about its set-up the
    run logs, as `RealSenseCamera`'s colour lock)."""

    def capture(self, camera_to_world: np.ndarray, time_s: float) -> Frame:
        """One RGB-D frame taken now, with the given extrinsics (raises CameraFault)."""
        ...

    def close(self) -> None:
        """Release the device."""
        ...


def import_realsense() -> ModuleType:
    """`pyrealsense2`, or a CameraFault saying how to install it."""
    try:
        import pyrealsense2
    except ImportError as exc:
        raise CameraFault(f"camera: pyrealsense2 is not installed: {INSTALL_HINT}") from exc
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
            raise CameraFault(f"camera: cannot start the RealSense ({which}, colour "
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
        self.colour_lock: dict[str, float] = {}     # key -> value in effect (cell-file units)
        self.notes: list[str] = []                  # facts of the set-up, for the run's log
        try:
            model = self._distortion_model(intr.model)
            self.undistortion = undistortion(model, intr.coeffs, self.intrinsics, self.size_px,
                                             platform.machine())
            self._lock_colour(profile.get_device())
        except BaseException:
            self.close()
            raise
        self.notes.append(self.undistortion.note() if self.undistortion is not None else
                          f"camera: colour lens distortion: none reported (librealsense model "
                          f"{model}{', all coefficients 0' if model != 'none' else ''}); frames "
                          "are used as the device gives them")

    def _distortion_model(self, model: Any) -> str:
        """The name of an `rs.distortion` value (its str() when pyrealsense2 names it not)."""
        for name in DISTORTION_MODELS:
            if model == getattr(self.rs.distortion, name, None):
                return name
        return str(model)

    # --- the colour lock --------------------------------------------------------------------
    def _given(self, control: ColourControl) -> float | None:
        value = float(getattr(self.real, control.key))
        return None if value == control.freeze else value

    def _colour_sensor(self, device: Any) -> Any:
        """The device's colour sensor (`first_color_sensor`, else the sensor that streams the
        colour stream)."""
        try:
            return device.first_color_sensor()
        except RuntimeError:
            pass
        for sensor in device.query_sensors():
            if any(p.stream_type() == self.rs.stream.color
                   for p in sensor.get_stream_profiles()):
                return sensor
        raise CameraFault("camera: the RealSense has no colour sensor")

    def _device_value(self, sensor: Any, control: ColourControl, value: float) -> float:
        """A given value in device units, on the device's steps; CameraFault naming the key when
        the device has no such control or the value is outside its range."""
        option = getattr(self.rs.option, control.option)
        shown = f"realsense.{control.key} = {cell_number(value)}"
        if not sensor.supports(option):
            raise CameraFault(f"camera: {shown}: this RealSense's colour sensor has no "
                              f"{control.option} control (set {control.key} = "
                              f"{cell_number(control.freeze)} to leave it as it is)")
        r = sensor.get_option_range(option)
        device = value / control.per_unit
        if not r.min <= device <= r.max:
            step = f" in steps of {cell_number(r.step * control.per_unit)}" if r.step > 0 else ""
            lo, hi = (cell_number(v * control.per_unit) for v in (r.min, r.max))
            raise CameraFault(f"camera: {shown}: outside this RealSense's range {lo}..{hi}{step}")
        if r.step > 0:
            device = min(r.min + round((device - r.min) / r.step) * r.step, r.max)
        return device

    def _set(self, sensor: Any, option_name: str, value: float, key: str) -> None:
        try:
            sensor.set_option(getattr(self.rs.option, option_name), value)
        except RuntimeError as exc:
            raise CameraFault(f"camera: setting the colour sensor's {option_name} to "
                              f"{cell_number(value)} (realsense.{key}) failed: {exc}") from exc

    def _switch_off(self, sensor: Any, auto: str, values: dict[str, float]) -> None:
        """Switch an auto control off (if the sensor has it) and set the given values it
        drives."""
        if sensor.supports(getattr(self.rs.option, auto)):
            self._set(sensor, auto, 0.0, AUTO_SETTLES[auto])
        for control in COLOUR_CONTROLS:
            if control.auto == auto and control.key in values:
                self._set(sensor, control.option, values[control.key], control.key)

    def _lock_colour(self, device: Any) -> None:
        """Lock exposure, gain and white balance (see the module docstring); runs the warm-up
        frames."""
        sensor = self._colour_sensor(device)
        values: dict[str, float] = {}
        problems: list[str] = []
        for control in COLOUR_CONTROLS:        # every given value checked before any is set
            given = self._given(control)
            if given is None:
                continue
            try:
                values[control.key] = self._device_value(sensor, control, given)
            except CellFault as exc:
                problems.append(str(exc).removeprefix("camera: "))
        if problems:
            raise CameraFault("camera: " + "; ".join(problems))
        early = [auto for auto, key in AUTO_SETTLES.items() if key in values]
        for auto in early:
            self._switch_off(sensor, auto, values)
        for _ in range(self.real.warmup_frames):
            self._wait()
        for auto in AUTO_SETTLES:
            if auto not in early:
                self._switch_off(sensor, auto, values)
        told: list[str] = []
        for control in COLOUR_CONTROLS:
            option = getattr(self.rs.option, control.option)
            if not sensor.supports(option):
                told.append(f"{control.key}: no such control")
                continue
            try:
                value = float(sensor.get_option(option)) * control.per_unit
            except RuntimeError as exc:
                raise CameraFault(f"camera: reading the colour sensor's {control.option} "
                                  f"failed: {exc}") from exc
            self.colour_lock[control.key] = value
            how = "set" if control.key in values else "frozen"
            told.append(f"{control.key} = {cell_number(value)} ({how})")
        self.notes.append(f"camera: colour locked: {', '.join(told)}; frozen = left by its "
                          "auto control, switched off after the "
                          f"{self.real.warmup_frames} warm-up frames (at start when "
                          f"{' / '.join(AUTO_SETTLES.values())} is given); to keep a value from "
                          "run to run, put it in [realsense]")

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
        """A fresh aligned frame; retried `retries` times, then CameraFault."""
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
            if self.undistortion is not None:
                rgb, raw = self.undistortion.apply(np.ascontiguousarray(rgb, dtype=np.uint8),
                                                   np.ascontiguousarray(raw))
            depth_m = raw.astype(np.float32) * np.float32(self.depth_scale_m)
            return Frame(rgb=np.ascontiguousarray(rgb, dtype=np.uint8), depth_m=depth_m,
                         intrinsics=self.intrinsics.copy(),
                         camera_to_world=np.asarray(camera_to_world, float).copy(),
                         time_s=time_s)
        raise CameraFault(f"camera: no usable frame after {self.real.retries + 1} attempts "
                          f"({'; '.join(problems)})")

    def close(self) -> None:
        """Stop streaming."""
        try:
            self.pipeline.stop()
        except RuntimeError:
            return


class SimulatedCamera:
    """Renders a settled pybullet world of a formation (tests of the `ur` backend)."""

    def __init__(self, config: CellConfig, formation: Formation | None = None) -> None:
        from soma_bt.cell.sim.world import SimWorld
        from soma_bt.physics.params import nominal_params

        self.config = config
        self.world = SimWorld(config, nominal_params(config))
        if formation is not None:
            self.world.place_formation(formation)
        self.world.settle(1.0)

    def capture(self, camera_to_world: np.ndarray, time_s: float) -> Frame:
        """Render the world from the pose."""
        from soma_bt.cell.sim import camera as sim_camera

        frame, _ = sim_camera.render(self.world.client, camera_to_world, self.config.camera,
                                     time_s)
        return frame

    def remove(self, letter: str) -> None:
        """Take a piece out of the world (a test harness mirroring a place in the bin)."""
        if letter in self.world.pieces:
            self.world.remove_piece(letter)

    def close(self) -> None:
        """Disconnect the world."""
        self.world.close()
