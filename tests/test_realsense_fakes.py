"""A stand-in for the pyrealsense2 module (no camera here): the streams, frames, align and a
colour sensor with librealsense's options, for the tests of `RealSenseCamera` and of the
commands that open one."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

W, H = 64, 48
DEPTH_SCALE = 0.000125          # SR305: 1/8 mm per unit


class FakeFrame:
    """One stream's frame: its data and frame number."""

    def __init__(self, data: np.ndarray, number: int) -> None:
        self.data, self.number = data, number

    def get_data(self) -> np.ndarray:
        return self.data

    def get_frame_number(self) -> int:
        return self.number


class FakeFrameSet:
    """A frameset as the pipeline delivers it: depth `raw` in device units (default: 4000
    units, 0.5 m, but no reading at pixel (0, 0)), and colour `rgb` (default: red 200
    everywhere); `depth=False`: the depth stream is missing."""

    def __init__(self, number: int, depth: bool = True, rgb: np.ndarray | None = None,
                 raw: np.ndarray | None = None) -> None:
        if raw is None:
            raw = np.full((H, W), 4000, np.uint16)
            raw[0, 0] = 0                                # no reading
        if rgb is None:
            rgb = np.zeros((H, W, 3), np.uint8)
            rgb[..., 0] = 200
        self.depth = FakeFrame(raw, number) if depth else None
        self.color = FakeFrame(rgb, number)
        self.aligned = False


# The SR300-family colour sensor's options (min, max, step): exposure in 100 us units.
RANGES = {"exposure": (39.0, 10000.0, 1.0), "gain": (0.0, 128.0, 1.0),
          "white_balance": (2800.0, 6500.0, 10.0), "enable_auto_exposure": (0.0, 1.0, 1.0),
          "enable_auto_white_balance": (0.0, 1.0, 1.0)}
AUTO_OF = {"exposure": "enable_auto_exposure", "gain": "enable_auto_exposure",
           "white_balance": "enable_auto_white_balance"}
STALE = {"exposure": 156.0, "gain": 64.0, "white_balance": 4600.0}     # the last manual values
SETTLED = {"exposure": 312.0, "gain": 80.0, "white_balance": 3900.0}   # what the auto controls
                                                                       # settle on


class _ColourSensor:
    """A colour sensor's options as librealsense shows them: while an auto control runs, the
    value it drives moves towards what it settles on (one step per frame) but reads back as
    the last manual value; switched off, the sensor keeps the value the auto control left,
    and that is what reads back. Setting a driven value while its auto control runs, or a
    value out of range, fails as the device does."""

    def __init__(self, pipeline: _Pipeline, missing: tuple[str, ...] = ()) -> None:
        self.pipeline = pipeline
        self.ranges = {k: v for k, v in RANGES.items() if k not in missing}
        self.manual = dict(STALE)
        self.effect = dict(STALE)                 # what the image is taken with
        self.auto = {"enable_auto_exposure": 1.0, "enable_auto_white_balance": 1.0}
        self.sets: list[tuple[str, float, int]] = []      # (option, value, frames waited)
        pipeline.on_frame.append(self.frame)

    def frame(self) -> None:
        for option, auto in AUTO_OF.items():
            if self.auto[auto]:
                self.effect[option] += (SETTLED[option] - self.effect[option]) / 2

    def supports(self, option: str) -> bool:
        return option in self.ranges

    def get_option_range(self, option: str) -> SimpleNamespace:
        lo, hi, step = self.ranges[option]
        return SimpleNamespace(min=lo, max=hi, step=step, default=lo)

    def get_option(self, option: str) -> float:
        if option not in self.ranges:
            raise RuntimeError(f"object doesn't support option #{option}")
        return self.auto[option] if option in self.auto else self.manual[option]

    def set_option(self, option: str, value: float) -> None:
        lo, hi, _ = self.ranges[option]
        if not lo <= value <= hi:
            raise RuntimeError(f"out of range value for argument \"value\" ({value})")
        if option in self.auto:
            if self.auto[option] and not value:              # off: keep what auto left
                for driven, auto in AUTO_OF.items():
                    if auto == option:
                        self.manual[driven] = self.effect[driven] = float(
                            round(self.effect[driven]))
            self.auto[option] = float(value)
        elif self.auto[AUTO_OF[option]]:
            raise RuntimeError(f"{option} is driven by its auto control")
        else:
            self.manual[option] = self.effect[option] = float(value)
        self.sets.append((option, float(value), self.pipeline.waits))


# librealsense's rs2_distortion values, as pyrealsense2's rs.distortion names them
DISTORTIONS = ("none", "modified_brown_conrady", "inverse_brown_conrady", "ftheta",
               "brown_conrady", "kannala_brandt4")


def colour_intrinsics(width: int = W, height: int = H, fx: float = 380.0, fy: float = 381.0,
                      ppx: float = 31.5, ppy: float = 23.2, model: str = "none",
                      coeffs: tuple[float, ...] = (0.0,) * 5) -> SimpleNamespace:
    """The colour stream's intrinsics as pyrealsense2 gives them (`rs.intrinsics`)."""
    return SimpleNamespace(width=width, height=height, fx=fx, fy=fy, ppx=ppx, ppy=ppy,
                           model=model, coeffs=list(coeffs))


class _Pipeline:
    def __init__(self, script: list, missing: tuple[str, ...] = (),
                 first_color_sensor: bool = True,
                 intrinsics: SimpleNamespace | None = None) -> None:
        self.script = script            # per try_wait call: a FakeFrameSet, or None (dropped)
        self.intrinsics = intrinsics if intrinsics is not None else colour_intrinsics()
        self.config = None
        self.stopped = False
        self.waits = 0
        self.on_frame: list = []
        self.colour = _ColourSensor(self, missing)
        self.first_color_sensor = first_color_sensor

    def start(self, config):
        self.config = config
        intr = self.intrinsics
        stream = SimpleNamespace(as_video_stream_profile=lambda: SimpleNamespace(
            get_intrinsics=lambda: intr))
        depth = SimpleNamespace(get_depth_scale=lambda: DEPTH_SCALE,
                                get_stream_profiles=lambda: [SimpleNamespace(
                                    stream_type=lambda: "depth")])
        self.colour.get_stream_profiles = lambda: [SimpleNamespace(stream_type=lambda: "color")]

        def first_color_sensor():
            if not self.first_color_sensor:
                raise RuntimeError("Could not find requested sensor type!")
            return self.colour

        return SimpleNamespace(get_device=lambda: SimpleNamespace(
            first_depth_sensor=lambda: depth, first_color_sensor=first_color_sensor,
            query_sensors=lambda: [depth, self.colour]), get_stream=lambda which: stream)

    def try_wait_for_frames(self, timeout_ms: int):
        self.waits += 1
        for tell in self.on_frame:
            tell()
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

    def process(self, frames: FakeFrameSet):
        frames.aligned = True
        return SimpleNamespace(get_depth_frame=lambda: frames.depth,
                               get_color_frame=lambda: frames.color)


def fake_rs(script: list, missing: tuple[str, ...] = (), first_color_sensor: bool = True,
            intrinsics: SimpleNamespace | None = None) -> SimpleNamespace:
    """A stand-in for pyrealsense2; `missing`: colour sensor options the device has not;
    `intrinsics`: the colour stream's (`colour_intrinsics`; default W x H, no distortion)."""
    pipeline = _Pipeline(script, missing, first_color_sensor, intrinsics)
    return SimpleNamespace(
        stream=SimpleNamespace(depth="depth", color="color"),
        format=SimpleNamespace(z16="z16", rgb8="rgb8"),
        option=SimpleNamespace(**{name: name for name in RANGES}),
        distortion=SimpleNamespace(**{name: name for name in DISTORTIONS}),
        pipeline=lambda: pipeline, config=_Config, align=_Align, the_pipeline=pipeline)
