"""Colour segmentation (paper §5.2.1): RGB -> HSV, one mask per piece colour, closing, contours.

Hue is in OpenCV units (0-179, two degrees per unit), saturation and value 0-255. A range with
`h_lo > h_hi` wraps through 0 (red). A pixel inside two letters' ranges goes to the letter whose
range centre is nearest in hue, so every pixel has at most one letter.
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from soma_bt import tomlfiles
from soma_bt.cell.frame import Frame
from soma_bt.soma.pieces import LETTERS, PIECES

HUE_PERIOD = 180  # OpenCV hue units per turn
_MAX_HALF_WIDTH = 15  # default ranges span at most +-30 degrees of hue around the nominal colour
_DEFAULT_S_LO = 120  # greys (table, robot, bin) stay below ~100 even with noise at -30 %
_DEFAULT_V_LO = 40  # side faces at -30 % brightness are still above ~70


class HsvFileError(ValueError):
    """An HSV range file was refused; the message names the file, the key and the reason."""


@dataclass(frozen=True)
class HsvRange:
    """An HSV box for one piece colour, OpenCV units; h_lo > h_hi wraps through hue 0."""

    h_lo: int
    h_hi: int
    s_lo: int = _DEFAULT_S_LO
    s_hi: int = 255
    v_lo: int = _DEFAULT_V_LO
    v_hi: int = 255

    @property
    def wraps(self) -> bool:
        """True when the hue interval passes through 0 (h_lo > h_hi)."""
        return self.h_lo > self.h_hi

    @property
    def h_centre(self) -> float:
        """Centre of the hue interval (OpenCV units, in [0, 180))."""
        hi = self.h_hi + HUE_PERIOD if self.wraps else self.h_hi
        return ((self.h_lo + hi) / 2.0) % HUE_PERIOD

    def contains(self, hsv: np.ndarray) -> np.ndarray:
        """Boolean mask of the HSV pixels (..., 3) uint8 inside this range (the test
        segmentation applies, `_in_range`)."""
        pixels = np.ascontiguousarray(np.asarray(hsv, np.uint8).reshape(-1, 1, 3))
        return (_in_range(pixels, self) > 0).reshape(np.shape(hsv)[:-1])


@dataclass
class SegmentationParams:
    """Post-processing of the colour masks (pixel units)."""

    close_kernel_px: int = 3  # square closing kernel: fills one-pixel holes and cracks
    min_area_px: int = 40  # connected parts smaller than this are noise (a cube top is ~500)
    # Dark greys: their colour noise has a high saturation but little chroma (max - min of
    # R, G, B, 0-255); the pieces' darkest faces have 90 at nominal light, 45 at half of it.
    min_chroma: int = 40


@dataclass
class PieceMask:
    """One letter's segmentation: mask (H, W) bool, external contours (each (N, 1, 2) int32,
    image coordinates), area in pixels, bounding box (x, y, w, h), and `raw_mask` (H, W) bool,
    the mask's pixels that are inside the HSV range themselves (not added by closing)."""

    letter: str
    mask: np.ndarray
    contours: list[np.ndarray]
    area_px: int
    bbox: tuple[int, int, int, int]
    raw_mask: np.ndarray

    @property
    def touches_border(self) -> bool:
        """True when the mask reaches the image border (the piece may be cut off)."""
        x, y, w, h = self.bbox
        rows, cols = self.mask.shape
        return x <= 0 or y <= 0 or x + w >= cols or y + h >= rows


@dataclass
class Segmentation:
    """Masks of the letters found in one image; `labels` (H, W) int8 holds the index into
    LETTERS of each pixel's letter, -1 for none (after closing and area filtering)."""

    labels: np.ndarray
    pieces: dict[str, PieceMask] = field(default_factory=dict)


def hue_distance(a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray:
    """Circular distance between hues (OpenCV units), in [0, 90]."""
    d = np.abs(np.asarray(a, float) - np.asarray(b, float)) % HUE_PERIOD
    return np.minimum(d, HUE_PERIOD - d)


def nominal_hsv(letter: str) -> tuple[float, float, float]:
    """HSV (OpenCV units, unrounded) of a piece's nominal colour."""
    r, g, b = (c / 255.0 for c in PIECES[letter].colour_rgb)
    h, s, v = colorsys.rgb_to_hsv(r, g, b)
    return h * HUE_PERIOD, s * 255.0, v * 255.0


def _hue_partition(centres: Mapping[str, float], max_half_width: float) -> dict[str, tuple]:
    """Integer hue interval (lo, hi) per letter (lo > hi wraps): contiguous, non-overlapping
    intervals meeting at the midpoints between neighbouring centres on the hue circle (the
    upper neighbour owns the midpoint), each at most `max_half_width` from its own centre."""
    order = sorted(centres, key=lambda k: centres[k] % HUE_PERIOD)
    n = len(order)
    out = {}
    for i, letter in enumerate(order):
        c = centres[letter] % HUE_PERIOD
        if n == 1:
            lo, hi = c - max_half_width, c + max_half_width
        else:
            lo_mid = c - ((c - centres[order[i - 1]]) % HUE_PERIOD) / 2.0
            hi_mid = c + ((centres[order[(i + 1) % n]] - c) % HUE_PERIOD) / 2.0
            lo = max(math.ceil(lo_mid), math.ceil(c - max_half_width))
            hi = min(math.ceil(hi_mid) - 1, math.floor(c + max_half_width))
        out[letter] = (int(lo) % HUE_PERIOD, int(hi) % HUE_PERIOD)
    return out


def default_hsv_ranges() -> dict[str, HsvRange]:
    """HSV ranges fitting the nominal piece palette: hue intervals halfway between neighbouring
    colours (at most +-30 degrees), saturation >= 120 and value >= 40 so that greys are out and
    brightness changes of +-30 % stay in."""
    centres = {k: nominal_hsv(k)[0] for k in LETTERS}
    return {k: HsvRange(lo, hi) for k, (lo, hi) in _hue_partition(centres, _MAX_HALF_WIDTH).items()}


def _in_range(hsv: np.ndarray, rng: HsvRange) -> np.ndarray:
    """uint8 0/255 mask of an HSV range (two cv2.inRange calls when the hue wraps)."""
    if not rng.wraps:
        return cv2.inRange(hsv, (rng.h_lo, rng.s_lo, rng.v_lo), (rng.h_hi, rng.s_hi, rng.v_hi))
    upper = cv2.inRange(hsv, (rng.h_lo, rng.s_lo, rng.v_lo), (HUE_PERIOD - 1, rng.s_hi, rng.v_hi))
    lower = cv2.inRange(hsv, (0, rng.s_lo, rng.v_lo), (rng.h_hi, rng.s_hi, rng.v_hi))
    return cv2.bitwise_or(upper, lower)


def _resolve(hsv: np.ndarray, masks: dict[str, np.ndarray],
             ranges: Mapping[str, HsvRange]) -> None:
    """Give pixels inside several letters' ranges to the letter with the nearest hue centre
    (masks are changed in place)."""
    count = np.zeros(hsv.shape[:2], np.uint8)
    for m in masks.values():
        count += m & 1
    clash = count > 1
    if not clash.any():
        return
    hue = hsv[..., 0][clash].astype(float)
    letters = list(masks)
    dist = np.stack([np.where(masks[k][clash] > 0, hue_distance(hue, ranges[k].h_centre),
                              np.inf) for k in letters])
    best = np.argmin(dist, axis=0)
    for i, k in enumerate(letters):
        masks[k][clash] = np.where(best == i, 255, 0).astype(np.uint8)


def segment(rgb: np.ndarray, ranges: Mapping[str, HsvRange] | None = None,
            params: SegmentationParams | None = None) -> Segmentation:
    """Segment an RGB image (H, W, 3) uint8 into one mask per piece colour: HSV thresholds,
    closing, parts below the minimum area dropped, external contours. Work is confined to the
    bounding box of the pixels saturated enough for any range. A pixel keeps the letter whose
    raw range it is in; closing only adds unclaimed pixels. Returns a Segmentation holding
    only the letters found."""
    ranges = default_hsv_ranges() if ranges is None else ranges
    params = SegmentationParams() if params is None else params
    height, width = rgb.shape[:2]
    labels = np.full((height, width), -1, np.int8)
    out = Segmentation(labels)
    letters = [k for k in LETTERS if k in ranges]
    if not letters:
        return out
    hsv_full = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    s_min = min(ranges[k].s_lo for k in letters)
    v_min = min(ranges[k].v_lo for k in letters)
    coloured = cv2.inRange(hsv_full, (0, s_min, v_min), (HUE_PERIOD - 1, 255, 255))
    # Bounding box of the coloured blobs, found on a 4x smaller image so that isolated noisy
    # pixels do not stretch it over the whole frame.
    block = 4
    small = cv2.resize(coloured, (width // block, height // block),
                       interpolation=cv2.INTER_AREA)
    # a block a quarter covered counts (64): a 2-pixel strip across two blocks is one
    x, y, w, h = cv2.boundingRect((small >= 64).astype(np.uint8))
    if w == 0 or h == 0:
        return out
    x, y, w, h = x * block - block, y * block - block, w * block + 2 * block, h * block + 2 * block
    pad = params.close_kernel_px
    rx0, ry0 = max(x - pad, 0), max(y - pad, 0)
    rx1, ry1 = min(x + w + pad, width), min(y + h + pad, height)
    hsv = hsv_full[ry0:ry1, rx0:rx1]
    masks = {k: _in_range(hsv, ranges[k]) for k in letters}
    if params.min_chroma > 0:
        r, g, b = cv2.split(np.ascontiguousarray(rgb[ry0:ry1, rx0:rx1]))
        chroma = cv2.subtract(cv2.max(cv2.max(r, g), b), cv2.min(cv2.min(r, g), b))
        coloured_enough = cv2.inRange(chroma, params.min_chroma, 255)
        for k in masks:
            masks[k] = cv2.bitwise_and(masks[k], coloured_enough)
    _resolve(hsv, masks, ranges)
    raw_label = np.full(hsv.shape[:2], -1, np.int8)
    for k, m in masks.items():
        raw_label[m > 0] = LETTERS.index(k)
    final = labels[ry0:ry1, rx0:rx1]
    kernel = np.ones((params.close_kernel_px, params.close_kernel_px), np.uint8)
    for letter, raw in masks.items():
        bx, by, bw, bh = cv2.boundingRect(raw)
        if bw == 0 or bh == 0:
            continue
        x0, y0 = max(bx - pad, 0), max(by - pad, 0)
        x1, y1 = min(bx + bw + pad, raw.shape[1]), min(by + bh + pad, raw.shape[0])
        roi = raw[y0:y1, x0:x1]
        if params.close_kernel_px > 1:
            roi = cv2.morphologyEx(roi, cv2.MORPH_CLOSE, kernel)
        index = LETTERS.index(letter)
        owner = raw_label[y0:y1, x0:x1]
        free = final[y0:y1, x0:x1] < 0
        roi = ((roi > 0) & ((owner < 0) | (owner == index)) & free).astype(np.uint8)
        n, comp, stats, _ = cv2.connectedComponentsWithStats(roi, connectivity=8)
        keep = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= params.min_area_px) + 1
        if keep.size == 0:
            continue
        if keep.size < n - 1:
            roi = np.isin(comp, keep).astype(np.uint8)
        ox, oy = x0 + rx0, y0 + ry0
        contours, _ = cv2.findContours(roi, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE,
                                       offset=(ox, oy))
        sel = roi > 0
        final[y0:y1, x0:x1][sel] = index
        mask = np.zeros((height, width), bool)
        mask[oy:oy + roi.shape[0], ox:ox + roi.shape[1]] = sel
        raw_kept = np.zeros((height, width), bool)
        raw_kept[oy:oy + roi.shape[0], ox:ox + roi.shape[1]] = sel & (raw[y0:y1, x0:x1] > 0)
        cx, cy, cw, ch = cv2.boundingRect(roi)
        out.pieces[letter] = PieceMask(letter, mask, list(contours), int(sel.sum()),
                                       (cx + ox, cy + oy, cw, ch), raw_kept)
    return out


# --- calibration ------------------------------------------------------------------------------


def calibrate_hsv(frame: Frame | np.ndarray, letters_present: Iterable[str],
                  base: Mapping[str, HsvRange] | None = None,
                  brightness_margin: float = 0.3) -> dict[str, HsvRange]:
    """Learn HSV ranges from an image whose pieces are known.

    Saturated pixels (Otsu threshold on S) are clustered by hue (k-means on the hue circle,
    one cluster per present letter, started from the nominal hues); clusters are assigned to
    letters by Hungarian matching of circular hue distance to the nominal colours. Each
    present letter gets the hue span of its cluster (0.5-99.5 percentiles, widened by 2 units,
    never past the midpoint to a neighbouring cluster), and S/V floors lowered by
    `brightness_margin` below the cluster's 1st percentile. Letters not present keep `base`
    (default: `default_hsv_ranges()`). Returns ranges for every letter in `base`.
    Raises ValueError when a present letter is unknown or no saturated pixels are found.
    """
    rgb = frame.rgb if isinstance(frame, Frame) else np.asarray(frame)
    present = set(letters_present)              # once: an iterator is read only once
    letters = [k for k in LETTERS if k in present]
    unknown = present - set(LETTERS)
    if unknown:
        raise ValueError(f"unknown piece letters {sorted(unknown)}")
    out = dict(default_hsv_ranges() if base is None else base)
    if not letters:
        return out
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    sat = hsv[..., 1]
    otsu, _ = cv2.threshold(sat, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    pixels = hsv[sat > max(float(otsu), 60.0)]
    if len(pixels) < 10 * len(letters):
        raise ValueError("no saturated pixels to calibrate from")
    hue = pixels[:, 0].astype(float)
    angle = hue * (2 * np.pi / HUE_PERIOD)
    points = np.stack([np.cos(angle), np.sin(angle)], axis=1).astype(np.float32)
    nominal = np.array([nominal_hsv(k)[0] for k in letters], float)
    init = np.argmin(hue_distance(hue[:, None], nominal[None]), axis=1).astype(np.int32)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-4)
    _, lab, centres = cv2.kmeans(points, len(letters), init.reshape(-1, 1).copy(), criteria, 1,
                                 cv2.KMEANS_USE_INITIAL_LABELS)
    lab = lab.ravel()
    centre_hue = (np.arctan2(centres[:, 1], centres[:, 0]) % (2 * np.pi)) * HUE_PERIOD / (
        2 * np.pi)
    cost = hue_distance(centre_hue[:, None], nominal[None])
    rows, cols = linear_sum_assignment(cost)
    learned_centres = {letters[c]: float(centre_hue[r]) for r, c in zip(rows, cols, strict=True)}
    limits = _hue_partition(learned_centres, 45.0)
    for r, c in zip(rows, cols, strict=True):
        letter = letters[c]
        members = pixels[lab == r]
        if len(members) == 0:
            continue
        centre = learned_centres[letter]
        offset = (members[:, 0].astype(float) - centre + 90.0) % HUE_PERIOD - 90.0
        lo_off, hi_off = np.percentile(offset, [0.5, 99.5])
        lim_lo, lim_hi = limits[letter]
        max_lo = (centre - lim_lo) % HUE_PERIOD
        max_hi = (lim_hi - centre) % HUE_PERIOD
        lo = math.floor(centre + max(lo_off - 2.0, -max_lo)) % HUE_PERIOD
        hi = math.ceil(centre + min(hi_off + 2.0, max_hi)) % HUE_PERIOD
        s_lo = int(max(otsu * 0.5, np.percentile(members[:, 1], 1) * (1 - brightness_margin)))
        v_lo = int(np.percentile(members[:, 2], 1) * (1 - brightness_margin))
        out[letter] = HsvRange(int(lo), int(hi), s_lo, 255, max(v_lo, 1), 255)
    return out


# --- files ------------------------------------------------------------------------------------

_HEADER = ("# soma-bt HSV ranges, OpenCV units: H 0-179 (two degrees per unit), S and V 0-255.\n"
           "# h = [lo, hi] with lo > hi wraps through 0 (red).\n")


def hsv_to_toml(ranges: Mapping[str, HsvRange]) -> str:
    """The ranges as TOML text, one table per letter."""
    lines = [_HEADER]
    for k in LETTERS:
        if k in ranges:
            r = ranges[k]
            lines += [f"[{k}]", f"h = [{r.h_lo}, {r.h_hi}]", f"s = [{r.s_lo}, {r.s_hi}]",
                      f"v = [{r.v_lo}, {r.v_hi}]", ""]
    return "\n".join(lines)


def save_hsv(ranges: Mapping[str, HsvRange], path: str | Path) -> Path:
    """Write the ranges to a TOML file; returns the path."""
    target = Path(path)
    target.write_text(hsv_to_toml(ranges), encoding="utf-8")
    return target


def _pair(letter: str, table: dict, key: str, top: int) -> tuple[tuple[int, int] | None,
                                                                   str | None]:
    """One [lo, hi] of a letter's table, or why it is wrong."""
    value = table.get(key)
    if (not isinstance(value, list) or len(value) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)):
        return None, f"{letter}.{key}: expected [lo, hi] integers, got {value!r}"
    lo, hi = value
    if not (0 <= lo <= top and 0 <= hi <= top):
        return None, f"{letter}.{key}: values must be in 0..{top}, got {value}"
    if key != "h" and lo > hi:
        return None, f"{letter}.{key}: lo {lo} > hi {hi}"
    return (lo, hi), None


def load_hsv(path: str | Path) -> dict[str, HsvRange]:
    """Read an HSV range file; letters it omits keep the defaults. Raises HsvFileError with
    one line per problem."""
    path = Path(path)
    try:
        _, data = tomlfiles.load(path)
    except tomlfiles.TomlFileError as exc:
        raise HsvFileError(f"{path}: {exc}") from exc
    out = default_hsv_ranges()
    problems: list[str] = []
    for letter, table in data.items():
        if letter not in LETTERS:
            problems.append(f"{letter}: unknown piece letter")
            continue
        if not isinstance(table, dict):
            problems.append(f"{letter}: expected a table with h, s, v")
            continue
        extra = set(table) - {"h", "s", "v"}
        if extra:
            problems.append(f"{letter}: unknown keys {sorted(extra)}")
        pairs = {}
        for key, top in (("h", HUE_PERIOD - 1), ("s", 255), ("v", 255)):
            pairs[key], reason = _pair(letter, table, key, top)
            if reason is not None:
                problems.append(reason)
        if not extra and all(v is not None for v in pairs.values()):
            (h0, h1), (s0, s1), (v0, v1) = pairs["h"], pairs["s"], pairs["v"]
            out[letter] = HsvRange(h0, h1, s0, s1, v0, v1)
    if problems:
        raise HsvFileError("\n".join(f"{path}: {p}" for p in problems))
    return out
