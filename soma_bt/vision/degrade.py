"""What a real RGB-D camera does to a frame, applied to rendered frames to test vision with
(evaluation code: the pipeline itself never degrades a frame).

A rendered frame is ideal: colour and depth registered to the pixel, exact depth, sharp edges,
the colours the renderer was given. A RealSense such as the paper's SR305 gives none of that.
Each function takes a Frame and a numpy Generator and returns a new Frame:

- `add_noise`: brightness, Gaussian RGB and depth noise (the benchmark's "noisy" frames);
- `depth_noise`: Gaussian depth noise, optionally spatially correlated;
- `misregister`: depth displaced against colour by whole pixels (a registration error);
- `flying_pixels`: readings across depth edges mixed between the near and the far side;
- `edge_holes`: readings missing in clumps along depth edges;
- `blur`: the colour image blurred (focus, motion, demosaicing);
- `rgb_noise`, `white_balance` (channel gains, brightness, gamma), `desaturate`.

`SENSOR_CONDITIONS` names one-parameter settings of each and two combined SR305-like chains;
`benchmarks/vision.py --sensor` scores perception under every one.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from soma_bt.cell.frame import Frame

Degradation = Callable[[Frame, np.random.Generator], Frame]


def _with(frame: Frame, rgb: np.ndarray | None = None, depth: np.ndarray | None = None) -> Frame:
    return Frame(frame.rgb.copy() if rgb is None else rgb,
                 frame.depth_m.copy() if depth is None else depth.astype(np.float32),
                 frame.intrinsics.copy(), frame.camera_to_world.copy(), frame.time_s)


def _rgb(values: np.ndarray) -> np.ndarray:
    return np.clip(values, 0, 255).astype(np.uint8)


def add_noise(frame: Frame, rng: np.random.Generator, rgb_sigma: float = 5.0,
              depth_sigma_m: float = 0.001, brightness: float = 1.0) -> Frame:
    """A copy of the frame with brightness scaled, Gaussian RGB noise (sigma in 0-255 units)
    and Gaussian depth noise on valid readings."""
    rgb = frame.rgb.astype(np.float32) * brightness + rng.normal(0, rgb_sigma, frame.rgb.shape)
    depth = frame.depth_m.astype(np.float32)
    noisy = depth + rng.normal(0, depth_sigma_m, depth.shape).astype(np.float32)
    depth = np.where(depth > 0, np.maximum(noisy, 1e-3), 0.0).astype(np.float32)
    return _with(frame, _rgb(rgb), depth)


def depth_edges(depth_m: np.ndarray, jump_m: float = 0.004, width_px: int = 1) -> np.ndarray:
    """(H, W) bool: pixels whose 3x3 neighbourhood spans more than `jump_m` of depth, the band
    widened to `width_px`."""
    d = depth_m.astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    edges = ((cv2.dilate(d, k) - cv2.erode(d, k)) > jump_m).astype(np.uint8)
    if width_px > 1:
        edges = cv2.dilate(edges, np.ones((width_px, width_px), np.uint8))
    return edges > 0


def depth_noise(frame: Frame, rng: np.random.Generator, sigma_m: float = 0.002,
                correlation_px: float = 0.0) -> Frame:
    """Gaussian depth noise of `sigma_m` on valid readings, blurred over `correlation_px`
    (and rescaled to `sigma_m`) when that is > 0."""
    noise = rng.normal(0, sigma_m, frame.depth_m.shape).astype(np.float32)
    if correlation_px > 0:
        noise = cv2.GaussianBlur(noise, (0, 0), correlation_px)
        noise *= sigma_m / max(float(noise.std()), 1e-12)
    d = frame.depth_m.astype(np.float32)
    return _with(frame, depth=np.where(d > 0, np.maximum(d + noise, 1e-3), 0.0))


def misregister(frame: Frame, rng: np.random.Generator, dx_px: int = 1,
                dy_px: int = 0) -> Frame:
    """Depth displaced by (dx_px, dy_px) whole pixels against colour; the uncovered border has
    no reading."""
    src = frame.depth_m
    out = np.zeros_like(src)
    h, w = src.shape
    ys, yd = (slice(0, h - dy_px), slice(dy_px, h)) if dy_px >= 0 else \
        (slice(-dy_px, h), slice(0, h + dy_px))
    xs, xd = (slice(0, w - dx_px), slice(dx_px, w)) if dx_px >= 0 else \
        (slice(-dx_px, w), slice(0, w + dx_px))
    out[yd, xd] = src[ys, xs]
    return _with(frame, depth=out)


def flying_pixels(frame: Frame, rng: np.random.Generator, share: float = 0.5,
                  width_px: int = 2) -> Frame:
    """Readings within `width_px` of a depth edge get, with probability `share`, a depth drawn
    uniformly between the nearest and the farthest reading around them."""
    d = frame.depth_m.astype(np.float32)
    k = np.ones((2 * width_px + 1, 2 * width_px + 1), np.uint8)
    near = cv2.erode(np.where(d > 0, d, np.float32(1e3)), k)
    far = cv2.dilate(d, k)
    pick = depth_edges(d, width_px=2 * width_px - 1) & (d > 0) & (rng.random(d.shape) < share)
    mix = rng.random(d.shape).astype(np.float32)
    out = d.copy()
    out[pick] = (near + mix * (far - near))[pick]
    return _with(frame, depth=out)


def edge_holes(frame: Frame, rng: np.random.Generator, share: float = 0.3,
               width_px: int = 3) -> Frame:
    """No reading on about `share` of the depth-edge band (`width_px` wide), in clumps."""
    band = depth_edges(frame.depth_m, width_px=width_px)
    if not band.any():
        return _with(frame)
    field = cv2.GaussianBlur(rng.random(band.shape).astype(np.float32), (0, 0), 1.5)
    drop = band & (field >= np.quantile(field[band], 1.0 - share))
    return _with(frame, depth=np.where(drop, 0.0, frame.depth_m))


def blur(frame: Frame, rng: np.random.Generator, sigma_px: float = 1.0) -> Frame:
    """The colour image blurred by a Gaussian of `sigma_px`."""
    return _with(frame, rgb=cv2.GaussianBlur(frame.rgb, (0, 0), sigma_px))


def rgb_noise(frame: Frame, rng: np.random.Generator, sigma: float = 8.0) -> Frame:
    """Gaussian noise of `sigma` (0-255 units) on every colour channel."""
    return _with(frame, rgb=_rgb(frame.rgb.astype(np.float32)
                                 + rng.normal(0, sigma, frame.rgb.shape)))


def white_balance(frame: Frame, rng: np.random.Generator,
                  gains: tuple[float, float, float] = (1.0, 1.0, 1.0), brightness: float = 1.0,
                  gamma: float = 1.0) -> Frame:
    """Colour channels scaled by `gains` (R, G, B) and `brightness` after a `gamma` curve."""
    rgb = (frame.rgb.astype(np.float32) / 255.0) ** gamma
    return _with(frame, rgb=_rgb(rgb * np.array(gains, np.float32) * brightness * 255.0))


def desaturate(frame: Frame, rng: np.random.Generator, factor: float = 0.7) -> Frame:
    """Saturation scaled by `factor`."""
    hsv = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 1] *= factor
    return _with(frame, rgb=cv2.cvtColor(_rgb(hsv), cv2.COLOR_HSV2RGB))


def chain(*steps: Degradation) -> Degradation:
    """One degradation applying `steps` in order."""
    def run(frame: Frame, rng: np.random.Generator) -> Frame:
        for step in steps:
            frame = step(frame, rng)
        return frame
    return run


def _sr305(scale: float) -> Degradation:
    def flying(f: Frame, r: np.random.Generator) -> Frame:
        return flying_pixels(f, r, 0.3 * scale, 1 if scale < 1.5 else 2)

    def holes(f: Frame, r: np.random.Generator) -> Frame:
        return edge_holes(f, r, 0.2 * scale, 3)

    def noise(f: Frame, r: np.random.Generator) -> Frame:
        return depth_noise(f, r, 0.0015 * scale)

    def shift(f: Frame, r: np.random.Generator) -> Frame:
        return misregister(f, r, round(scale), round(scale) // 2)

    def soft(f: Frame, r: np.random.Generator) -> Frame:
        return blur(f, r, 0.7 * scale)

    def colour(f: Frame, r: np.random.Generator) -> Frame:
        return white_balance(rgb_noise(f, r, 6.0 * scale), r, (1.1, 1.0, 0.9), 0.8)

    return chain(flying, holes, noise, shift, soft, colour)


SENSOR_CONDITIONS: dict[str, Degradation] = {
    "depth noise 2 mm": lambda f, r: depth_noise(f, r, 0.002),
    "depth noise 4 mm": lambda f, r: depth_noise(f, r, 0.004),
    "depth noise 2 mm corr 3 px": lambda f, r: depth_noise(f, r, 0.002, 3.0),
    "misregistered 1 px": lambda f, r: misregister(f, r, 1, 0),
    "misregistered 2 px": lambda f, r: misregister(f, r, 2, 0),
    "misregistered 3 px down": lambda f, r: misregister(f, r, 0, 3),
    "flying pixels 60 % 2 px": lambda f, r: flying_pixels(f, r, 0.6, 2),
    "flying pixels 100 % 3 px": lambda f, r: flying_pixels(f, r, 1.0, 3),
    "edge holes 60 % 5 px": lambda f, r: edge_holes(f, r, 0.6, 5),
    "colour blur 1 px": lambda f, r: blur(f, r, 1.0),
    "colour blur 1.5 px": lambda f, r: blur(f, r, 1.5),
    "colour noise 15": lambda f, r: rgb_noise(f, r, 15.0),
    "dark x0.5 + noise 10": lambda f, r: rgb_noise(white_balance(f, r, brightness=0.5), r, 10.0),
    "warm white balance": lambda f, r: white_balance(f, r, (1.15, 1.0, 0.85)),
    "desaturated x0.7": lambda f, r: desaturate(f, r, 0.7),
    "SR305-like, mild": _sr305(1.0),
    "SR305-like, bad": _sr305(2.0),
}
