"""The RealSense driver against a stand-in for the pyrealsense2 module (no camera here), and the
optional-import error."""

from __future__ import annotations

import sys
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from test_realsense_fakes import (
    DEPTH_SCALE,
    SETTLED,
    FakeFrame,
    FakeFrameSet,
    H,
    W,
    colour_intrinsics,
    fake_rs,
)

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
    note = cam.notes[0]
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


# --- the colour lens distortion -----------------------------------------------------------
# A wide colour stream (77 degrees across) for these tests: with k1 = 0.1 its corner pixels
# move by about 10 px.
DW, DH, DF, DPP = 320, 240, 200.0, (159.3, 120.6)
K_WIDE = np.array([[DF, 0.0, DPP[0]], [0.0, DF, DPP[1]], [0.0, 0.0, 1.0]])


def wide_camera(monkeypatch, model: str, coeffs: tuple[float, ...], frames: list,
                machine: str = "x86_64") -> RealSenseCamera:
    """A RealSense whose colour stream is `DW` x `DH` with the given distortion, on a CPU
    `machine` (librealsense's align differs between x86 and the others)."""
    monkeypatch.setattr("soma_bt.cell.ur.camera.platform.machine", lambda: machine)
    rs = fake_rs([FakeFrameSet(1, raw=np.full((DH, DW), 4000, np.uint16),
                               rgb=np.zeros((DH, DW, 3), np.uint8))] + frames,
                 intrinsics=colour_intrinsics(DW, DH, DF, DF, DPP[0], DPP[1], model, coeffs))
    return RealSenseCamera(RealCameraConfig(warmup_frames=1),
                           CameraConfig(width_px=DW, height_px=DH), rs=rs)


def ideal_dots() -> np.ndarray:
    """Pinhole pixel positions (N, 2) of a 7 x 5 grid of dots over the whole image."""
    u, v = np.meshgrid(np.linspace(20.0, DW - 21.0, 7), np.linspace(16.0, DH - 17.0, 5))
    return np.stack([u.ravel(), v.ravel()], axis=1)


def draw_dots(centres_px: np.ndarray, sigma_px: float = 1.2) -> np.ndarray:
    """A grey image (DH, DW, 3) uint8 with a bright Gaussian dot at each (u, v)."""
    v, u = np.mgrid[0:DH, 0:DW].astype(float)
    light = np.zeros((DH, DW))
    for cu, cv in centres_px:
        light += np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2.0 * sigma_px ** 2))
    grey = np.clip(30.0 + 220.0 * light, 0, 255).round().astype(np.uint8)
    return np.repeat(grey[:, :, None], 3, axis=2)


def dot_centres(rgb: np.ndarray, near_px: np.ndarray, half_px: int = 4) -> np.ndarray:
    """The brightness-weighted centre (N, 2) of the dot nearest each given position."""
    light = rgb[:, :, 0].astype(float) - 30.0
    out = []
    for cu, cv in near_px:
        u0, v0 = int(round(cu)), int(round(cv))
        v, u = np.mgrid[v0 - half_px:v0 + half_px + 1, u0 - half_px:u0 + half_px + 1]
        w = np.clip(light[v, u], 0.0, None)
        out.append([np.sum(w * u) / np.sum(w), np.sum(w * v) / np.sum(w)])
    return np.array(out)


def rs_modified_projection(c: tuple[float, ...], x: np.ndarray,
                           y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """librealsense's projection (rsutil.h, rs2_project_point_to_pixel) of normalised points
    for modified_brown_conrady and inverse_brown_conrady: the radial factor first, then the
    tangential terms at the radially distorted point (with the undistorted radius)."""
    r2 = x * x + y * y
    f = 1 + c[0] * r2 + c[1] * r2 * r2 + c[4] * r2 * r2 * r2
    x, y = x * f, y * f
    return (x + 2 * c[2] * x * y + c[3] * (r2 + 2 * x * x),
            y + 2 * c[3] * x * y + c[2] * (r2 + 2 * y * y))


def test_no_distortion_leaves_frames_bit_for_bit(monkeypatch):
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (DH, DW, 3), dtype=np.uint8)
    raw = rng.integers(0, 8000, (DH, DW), dtype=np.uint16)
    raw[rng.random((DH, DW)) < 0.1] = 0
    for model, coeffs, words in [("none", (0.0,) * 5, "model none)"),
                                 ("inverse_brown_conrady", (0.0,) * 5,
                                  "model inverse_brown_conrady, all coefficients 0)")]:
        cam = wide_camera(monkeypatch, model, coeffs, [FakeFrameSet(2, rgb=rgb, raw=raw)])
        frame = cam.capture(np.eye(4), 0.0)
        assert np.array_equal(frame.rgb, rgb)
        assert np.array_equal(frame.depth_m, raw.astype(np.float32) * np.float32(DEPTH_SCALE))
        assert np.allclose(frame.intrinsics, K_WIDE)
        assert cam.notes[1] == ("camera: colour lens distortion: none reported (librealsense "
                                f"{words}; frames are used as the device gives them")


def test_brown_conrady_dots_come_back_to_their_pinhole_pixels(monkeypatch):
    # The distorted image is rendered with OpenCV's own projection (its distortion model is
    # librealsense's brown_conrady): each dot drawn where the lens puts its pinhole pixel.
    coeffs = (0.1, -0.03, 0.01, -0.008, 0.005)
    ideal = ideal_dots()
    rays = np.column_stack([(ideal - DPP) / DF, np.ones(len(ideal))])
    seen, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K_WIDE, np.array(coeffs))
    seen = seen.reshape(-1, 2)
    assert np.max(np.linalg.norm(seen - ideal, axis=1)) > 8.0     # the lens moves them a lot
    cam = wide_camera(monkeypatch, "brown_conrady", coeffs,
                      [FakeFrameSet(2, rgb=draw_dots(seen),
                                    raw=np.full((DH, DW), 4000, np.uint16))])
    frame = cam.capture(np.eye(4), 0.0)
    assert np.allclose(frame.intrinsics, K_WIDE)                   # the pinhole K, unchanged
    assert np.max(np.linalg.norm(dot_centres(frame.rgb, ideal) - ideal, axis=1)) < 0.5
    assert cam.notes[1].startswith("camera: colour lens distortion undone at capture: "
                                   "librealsense model brown_conrady, k1 = 0.1, k2 = -0.03, "
                                   "p1 = 0.01, p2 = -0.008, k3 = 0.005 (pixels move up to ")


def test_inverse_brown_conrady_round_trip(monkeypatch):
    # A D455-like colour stream (barrel distortion, its model inverse_brown_conrady), with
    # larger coefficients: librealsense projects a point into its image with the modified
    # Brown-Conrady formula, so the undistorted frame must bring each dot back.
    coeffs = (-0.15, 0.07, 0.012, -0.01, -0.02)
    ideal = ideal_dots()
    xd, yd = rs_modified_projection(coeffs, (ideal[:, 0] - DPP[0]) / DF,
                                    (ideal[:, 1] - DPP[1]) / DF)
    seen = np.column_stack([xd * DF + DPP[0], yd * DF + DPP[1]])
    assert np.max(np.linalg.norm(seen - ideal, axis=1)) > 8.0
    for machine in ("x86_64", "aarch64"):
        cam = wide_camera(monkeypatch, "inverse_brown_conrady", coeffs,
                          [FakeFrameSet(2, rgb=draw_dots(seen),
                                        raw=np.full((DH, DW), 4000, np.uint16))], machine)
        frame = cam.capture(np.eye(4), 0.0)
        assert np.max(np.linalg.norm(dot_centres(frame.rgb, ideal) - ideal, axis=1)) < 0.5
        # barrel distortion: the whole pinhole image lies inside the captured one
        assert "lies outside" not in cam.notes[1]


def piece_scene(seen_corner_px: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """A red block near the top-left corner in colour and depth (each depth pixel of it its
    own value near 3000 units, a hole of no reading in it), on a grey table at 4000 units."""
    rgb = np.full((DH, DW, 3), 90, np.uint8)
    rng = np.random.default_rng(5)
    raw = np.full((DH, DW), 4000, np.uint16)
    u0, v0 = seen_corner_px
    rgb[v0:v0 + 30, u0:u0 + 40] = (220, 20, 20)
    raw[v0:v0 + 30, u0:u0 + 40] = rng.integers(2900, 3100, (30, 40), dtype=np.uint16)
    raw[v0 + 10:v0 + 20, u0 + 15:u0 + 25] = 0
    return rgb, raw


def test_depth_is_remapped_to_the_nearest_pixel_with_the_colour(monkeypatch):
    coeffs = (0.1, -0.03, 0.01, -0.008, 0.005)
    rgb, raw = piece_scene((12, 10))
    cam = wide_camera(monkeypatch, "modified_brown_conrady", coeffs,
                      [FakeFrameSet(2, rgb=rgb, raw=raw)])
    frame = cam.capture(np.eye(4), 0.0)
    assert "aligned depth remapped to the nearest pixel" in cam.notes[1]
    # nearest: every depth is one of the captured ones (none interpolated across the block's
    # silhouette), and a pixel with no reading stays one
    scaled = raw.astype(np.float32) * np.float32(DEPTH_SCALE)
    assert np.all(np.isin(frame.depth_m, np.append(scaled, 0.0)))
    piece_colour = frame.rgb[:, :, 0] > 155
    piece_depth = (frame.depth_m > 0) & (frame.depth_m < 3500 * DEPTH_SCALE)
    ys, xs = np.nonzero(piece_depth)
    box = np.zeros((DH, DW), bool)
    box[ys.min():ys.max() + 1, xs.min():xs.max() + 1] = True
    hole = box & (frame.depth_m == 0)
    assert np.count_nonzero(hole) > 50 and np.all(piece_colour[hole])
    # the lens moved the block by several pixels here ...
    seen = rgb[:, :, 0] > 155
    assert np.count_nonzero(piece_colour & seen) < 0.7 * np.count_nonzero(seen)
    # ... and depth moved with the colour: the same block (to a pixel at its edges)
    block = piece_depth | hole
    assert np.count_nonzero(piece_colour & block) > 0.85 * np.count_nonzero(piece_colour | block)


def test_on_x86_the_aligned_depth_of_an_inverse_brown_conrady_stream_is_left_as_aligned(
        monkeypatch):
    # librealsense's SSE align (x86) puts depth into the colour image at the pinhole pixels
    # for this model; its generic align (other CPUs) in the distorted image, like the colour.
    coeffs = (-0.15, 0.07, 0.012, -0.01, -0.02)
    rgb, raw = piece_scene((12, 10))
    cam = wide_camera(monkeypatch, "inverse_brown_conrady", coeffs,
                      [FakeFrameSet(2, rgb=rgb, raw=raw)], "x86_64")
    frame = cam.capture(np.eye(4), 0.0)
    assert np.array_equal(frame.depth_m, raw.astype(np.float32) * np.float32(DEPTH_SCALE))
    assert not np.array_equal(frame.rgb, rgb)
    assert "aligned depth left as aligned (librealsense's SSE align" in cam.notes[1]
    cam = wide_camera(monkeypatch, "inverse_brown_conrady", coeffs,
                      [FakeFrameSet(2, rgb=rgb, raw=raw)], "aarch64")
    frame = cam.capture(np.eye(4), 0.0)
    assert not np.array_equal(frame.depth_m, raw.astype(np.float32) * np.float32(DEPTH_SCALE))
    assert "aligned depth remapped to the nearest pixel" in cam.notes[1]


@pytest.mark.parametrize("model", ["ftheta", "kannala_brandt4", "rs2_distortion_7"])
def test_a_fisheye_or_unknown_distortion_model_is_refused_at_start_naming_it(monkeypatch,
                                                                           model):
    rs = fake_rs([], intrinsics=colour_intrinsics(DW, DH, DF, DF, DPP[0], DPP[1], model,
                                                  (0.9, 0.0, 0.0, 0.0, 0.0)))
    with pytest.raises(CellFault, match=f"lens distortion model is {model}, a "):
        RealSenseCamera(RealCameraConfig(warmup_frames=5), CameraConfig(width_px=DW,
                                                                        height_px=DH), rs=rs)
    assert rs.the_pipeline.waits == 0 and rs.the_pipeline.stopped      # before the warm-up
