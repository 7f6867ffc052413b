"""The RealSense driver against a stand-in for the pyrealsense2 module (no camera here), and the
optional-import error."""

from __future__ import annotations

import sys
from types import SimpleNamespace

import numpy as np
import pytest
from test_realsense_fakes import DEPTH_SCALE, SETTLED, FakeFrame, FakeFrameSet, H, W, fake_rs

from soma_bt.cell.base import CellFault
from soma_bt.cell.config import CameraConfig, RealCameraConfig
from soma_bt.cell.ur.camera import RealSenseCamera, import_realsense


def camera(script: list, missing: tuple[str, ...] = (),
           **real: object) -> tuple[RealSenseCamera, SimpleNamespace]:
    rs = fake_rs(script, missing)
    cfg = RealCameraConfig(serial="123456", frame_timeout_s=0.5, retries=2, warmup_frames=2)
    for key, value in real.items():
        setattr(cfg, key, value)
    return RealSenseCamera(cfg, CameraConfig(width_px=W, height_px=H), rs=rs), rs


def test_frames_are_aligned_scaled_and_carry_the_device_intrinsics():
    cam, rs = camera([FakeFrameSet(1), FakeFrameSet(2), FakeFrameSet(3)])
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
    small = FakeFrameSet(3)
    small.depth = FakeFrame(np.zeros((H // 2, W // 2), np.uint16), 3)      # not aligned
    cam, _ = camera([FakeFrameSet(1), FakeFrameSet(2), small, FakeFrameSet(4)])
    assert cam.capture(np.eye(4), 0.0).depth_m.shape == (H, W)
    cam, _ = camera([FakeFrameSet(1), FakeFrameSet(2), small, None, None])
    with pytest.raises(CellFault, match="depth 24x32"):
        cam.capture(np.eye(4), 0.0)


def test_dropped_and_repeated_frames_are_retried_then_fail_clearly():
    warm = [FakeFrameSet(1), FakeFrameSet(2)]
    cam, _ = camera(warm + [None, FakeFrameSet(3, depth=False), FakeFrameSet(4)])
    assert cam.capture(np.eye(4), 0.0).depth_m.shape == (H, W)   # third attempt succeeds
    cam, _ = camera([FakeFrameSet(1), FakeFrameSet(2), FakeFrameSet(7), FakeFrameSet(7), None,
                     None])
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


def test_by_default_the_auto_controls_settle_over_the_warm_up_then_are_frozen():
    cam, rs = camera([], warmup_frames=20)
    sensor = rs.the_pipeline.colour
    # both auto controls switched off after the 20 warm-up frames, and nothing else set: the
    # values they left are kept, not overwritten by what read back while they ran (STALE)
    assert sensor.sets == [("enable_auto_exposure", 0.0, 20),
                           ("enable_auto_white_balance", 0.0, 20)]
    assert cam.colour_lock == {"exposure_us": SETTLED["exposure"] * 100,
                               "gain": SETTLED["gain"],
                               "white_balance_k": SETTLED["white_balance"]}
    assert sensor.effect == SETTLED and sensor.auto == {"enable_auto_exposure": 0.0,
                                                        "enable_auto_white_balance": 0.0}
    for _ in range(5):                       # locked: later frames change nothing
        rs.the_pipeline.try_wait_for_frames(100)
    assert sensor.effect == SETTLED
    [note] = cam.notes
    assert ("camera: colour locked: exposure_us = 31200 (frozen), gain = 80 (frozen), "
            "white_balance_k = 3900 (frozen)") in note and "20 warm-up frames" in note


def test_values_in_the_cell_file_are_set_with_the_auto_controls_off_before_the_warm_up():
    cam, rs = camera([], exposure_us=20000.0, gain=32.0, white_balance_k=5000.0)
    sensor = rs.the_pipeline.colour
    assert sensor.sets == [("enable_auto_exposure", 0.0, 0), ("exposure", 200.0, 0),
                           ("gain", 32.0, 0), ("enable_auto_white_balance", 0.0, 0),
                           ("white_balance", 5000.0, 0)]
    assert cam.colour_lock == {"exposure_us": 20000.0, "gain": 32.0, "white_balance_k": 5000.0}
    assert "exposure_us = 20000 (set), gain = 32 (set), white_balance_k = 5000 (set)" in \
        cam.notes[0]
    # a value between the device's steps is set on the nearest step (white balance: 10 K)
    cam, rs = camera([], white_balance_k=5004.0)
    assert ("white_balance", 5000.0, 0) in rs.the_pipeline.colour.sets


def test_one_value_given_leaves_the_others_to_settle_and_freeze():
    # white balance given: auto white balance off at once; auto-exposure still settles over
    # the warm-up (a gain given alone does not cut it short either)
    cam, rs = camera([], warmup_frames=20, white_balance_k=5000.0, gain=10.0)
    sensor = rs.the_pipeline.colour
    assert sensor.sets == [("enable_auto_white_balance", 0.0, 0), ("white_balance", 5000.0, 0),
                           ("enable_auto_exposure", 0.0, 20), ("gain", 10.0, 20)]
    assert cam.colour_lock == {"exposure_us": SETTLED["exposure"] * 100, "gain": 10.0,
                               "white_balance_k": 5000.0}
    assert "exposure_us = 31200 (frozen), gain = 10 (set)" in cam.notes[0]


@pytest.mark.parametrize("key, value, words", [
    ("exposure_us", 1000.0, "realsense.exposure_us = 1000: outside this RealSense's range "
                            "3900..1000000 in steps of 100"),
    ("gain", 200.0, "realsense.gain = 200: outside this RealSense's range 0..128 in steps of 1"),
    ("white_balance_k", 9000.0, "realsense.white_balance_k = 9000: outside this RealSense's "
                                "range 2800..6500 in steps of 10"),
])
def test_a_value_outside_the_device_range_is_refused_at_start_naming_the_key(key, value,
                                                                           words):
    rs = fake_rs([])
    cfg = RealCameraConfig(warmup_frames=2)
    setattr(cfg, key, value)
    with pytest.raises(CellFault) as err:
        RealSenseCamera(cfg, CameraConfig(width_px=W, height_px=H), rs=rs)
    assert words in str(err.value)
    assert rs.the_pipeline.colour.sets == [] and rs.the_pipeline.waits == 0   # nothing touched
    assert rs.the_pipeline.stopped


def test_every_bad_value_is_named_in_one_fault():
    rs = fake_rs([], missing=("gain",))
    cfg = RealCameraConfig(exposure_us=1000.0, gain=10.0)
    with pytest.raises(CellFault) as err:
        RealSenseCamera(cfg, CameraConfig(width_px=W, height_px=H), rs=rs)
    message = str(err.value)
    assert "realsense.exposure_us = 1000: outside" in message
    assert "realsense.gain = 10: this RealSense's colour sensor has no gain control (set gain = " \
           "-1 to leave it as it is)" in message


def test_a_control_the_device_has_not_is_refused_when_given_and_skipped_when_frozen():
    rs = fake_rs([], missing=("white_balance", "enable_auto_white_balance"))
    with pytest.raises(CellFault, match="realsense.white_balance_k = 5000: this RealSense's "
                                        "colour sensor has no white_balance control"):
        RealSenseCamera(RealCameraConfig(white_balance_k=5000.0),
                        CameraConfig(width_px=W, height_px=H), rs=rs)
    cam, rs = camera([], missing=("white_balance", "enable_auto_white_balance"))
    assert set(cam.colour_lock) == {"exposure_us", "gain"}
    assert "white_balance_k: no such control" in cam.notes[0]
    assert [option for option, _, _ in rs.the_pipeline.colour.sets] == ["enable_auto_exposure"]


def test_the_colour_sensor_is_found_among_the_sensors_without_first_color_sensor():
    rs = fake_rs([], first_color_sensor=False)
    cam = RealSenseCamera(RealCameraConfig(warmup_frames=1, exposure_us=10000.0),
                          CameraConfig(width_px=W, height_px=H), rs=rs)
    assert cam.colour_lock["exposure_us"] == 10000.0
