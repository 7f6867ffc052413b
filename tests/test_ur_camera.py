"""The RealSense driver against a stand-in for the pyrealsense2 module (no camera here), and the
optional-import error."""

from __future__ import annotations

import sys
from types import SimpleNamespace

import numpy as np
import pytest

from soma_bt.cell.base import CellFault
from soma_bt.cell.config import CameraConfig, RealCameraConfig
from soma_bt.cell.ur.camera import RealSenseCamera, import_realsense

W, H = 64, 48
DEPTH_SCALE = 0.000125          # SR305: 1/8 mm per unit


class _Frame:
    def __init__(self, data: np.ndarray, number: int) -> None:
        self.data, self.number = data, number

    def get_data(self) -> np.ndarray:
        return self.data

    def get_frame_number(self) -> int:
        return self.number


class _FrameSet:
    def __init__(self, number: int, depth: bool = True) -> None:
        raw = np.full((H, W), 4000, np.uint16)
        raw[0, 0] = 0                                    # no reading
        rgb = np.zeros((H, W, 3), np.uint8)
        rgb[..., 0] = 200
        self.depth = _Frame(raw, number) if depth else None
        self.color = _Frame(rgb, number)
        self.aligned = False


class _Pipeline:
    def __init__(self, script: list) -> None:
        self.script = script            # per try_wait call: a _FrameSet, or None (dropped)
        self.config = None
        self.stopped = False
        self.waits = 0

    def start(self, config):
        self.config = config
        intr = SimpleNamespace(fx=380.0, fy=381.0, ppx=31.5, ppy=23.2, width=W, height=H)
        stream = SimpleNamespace(as_video_stream_profile=lambda: SimpleNamespace(
            get_intrinsics=lambda: intr))
        sensor = SimpleNamespace(get_depth_scale=lambda: DEPTH_SCALE)
        return SimpleNamespace(get_device=lambda: SimpleNamespace(
            first_depth_sensor=lambda: sensor), get_stream=lambda which: stream)

    def try_wait_for_frames(self, timeout_ms: int):
        self.waits += 1
        item = self.script.pop(0) if self.script else None
        return (item is not None), item

    def poll_for_frames(self):
        return None

    def stop(self) -> None:
        self.stopped = True


class _Config:
    def __init__(self) -> None:
        self.device, self.streams = None, []

    def enable_device(self, serial: str) -> None:
        self.device = serial

    def enable_stream(self, *args) -> None:
        self.streams.append(args)


class _Align:
    def __init__(self, to) -> None:
        self.to = to

    def process(self, frames: _FrameSet):
        frames.aligned = True
        return SimpleNamespace(get_depth_frame=lambda: frames.depth,
                               get_color_frame=lambda: frames.color)


def fake_rs(script: list) -> SimpleNamespace:
    pipeline = _Pipeline(script)
    return SimpleNamespace(
        stream=SimpleNamespace(depth="depth", color="color"),
        format=SimpleNamespace(z16="z16", rgb8="rgb8"),
        pipeline=lambda: pipeline, config=_Config, align=_Align, the_pipeline=pipeline)


def camera(script: list, **real: object) -> tuple[RealSenseCamera, SimpleNamespace]:
    rs = fake_rs(script)
    cfg = RealCameraConfig(serial="123456", frame_timeout_s=0.5, retries=2, warmup_frames=2)
    for key, value in real.items():
        setattr(cfg, key, value)
    return RealSenseCamera(cfg, CameraConfig(width_px=W, height_px=H), rs=rs), rs


def test_frames_are_aligned_scaled_and_carry_the_device_intrinsics():
    cam, rs = camera([_FrameSet(1), _FrameSet(2), _FrameSet(3)])
    pipe = rs.the_pipeline
    assert pipe.config.device == "123456"
    assert ("depth", 640, 480, "z16", 30) in pipe.config.streams      # the SR305's depth mode
    assert ("color", W, H, "rgb8", 30) in pipe.config.streams
    assert pipe.waits == 2                                     # warm-up frames skipped
    pose = np.eye(4)
    pose[:3, 3] = (0.1, 0.2, 0.5)
    frame = cam.capture(pose, 12.5)
    assert frame.rgb.shape == (H, W, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth_m.dtype == np.float32
    assert frame.depth_m[1, 1] == pytest.approx(4000 * DEPTH_SCALE)
    assert frame.depth_m[0, 0] == 0.0
    assert np.allclose(frame.intrinsics, [[380.0, 0, 31.5], [0, 381.0, 23.2], [0, 0, 1]])
    assert np.allclose(frame.camera_to_world, pose) and frame.time_s == 12.5
    cam.close()
    assert pipe.stopped


def test_depth_stays_at_the_sr305_depth_mode_whatever_the_colour_size():
    # An SR305 has no 1280x720 depth mode: asking depth at the colour size is refused at
    # start; depth at 640x480 aligned to a 1280x720 colour stream is what works.
    rs = fake_rs([])
    RealSenseCamera(RealCameraConfig(warmup_frames=0), CameraConfig(width_px=1280, height_px=720,
                                                                    cx_px=639.5, cy_px=359.5),
                    rs=rs)
    streams = rs.the_pipeline.config.streams
    assert ("depth", 640, 480, "z16", 30) in streams and ("color", 1280, 720, "rgb8", 30) in streams


def test_a_refused_stream_mode_is_a_clear_fault_at_start():
    rs = fake_rs([])

    def refuse(config):
        raise RuntimeError("Couldn't resolve requests")

    rs.the_pipeline.start = refuse
    with pytest.raises(CellFault, match=r"colour 64x48 rgb8 and depth 640x480 z16 @ 30 Hz.*"
                                        r"Couldn't resolve requests"):
        RealSenseCamera(RealCameraConfig(), CameraConfig(width_px=W, height_px=H), rs=rs)


def test_a_frame_of_the_wrong_size_is_retried_not_a_crash():
    small = _FrameSet(3)
    small.depth = _Frame(np.zeros((H // 2, W // 2), np.uint16), 3)      # not aligned
    cam, _ = camera([_FrameSet(1), _FrameSet(2), small, _FrameSet(4)])
    assert cam.capture(np.eye(4), 0.0).depth_m.shape == (H, W)
    cam, _ = camera([_FrameSet(1), _FrameSet(2), small, None, None])
    with pytest.raises(CellFault, match="depth 24x32"):
        cam.capture(np.eye(4), 0.0)


def test_dropped_and_repeated_frames_are_retried_then_fail_clearly():
    warm = [_FrameSet(1), _FrameSet(2)]
    cam, _ = camera(warm + [None, _FrameSet(3, depth=False), _FrameSet(4)])
    assert cam.capture(np.eye(4), 0.0).depth_m.shape == (H, W)   # third attempt succeeds
    cam, _ = camera([_FrameSet(1), _FrameSet(2), _FrameSet(7), _FrameSet(7), None, None])
    cam.capture(np.eye(4), 0.0)
    with pytest.raises(CellFault) as err:
        cam.capture(np.eye(4), 0.0)
    message = str(err.value)
    assert "no usable frame after 3 attempts" in message
    assert "frame 7 repeated" in message and "no frame within 0.5 s" in message


def test_missing_pyrealsense2_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(CellFault, match=r"pip install soma-bt\[realsense\]"):
        import_realsense()
    with pytest.raises(CellFault, match="pyrealsense2 is not installed"):
        RealSenseCamera(RealCameraConfig(), CameraConfig())
