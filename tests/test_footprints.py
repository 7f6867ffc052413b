"""soma_bt.footprints: convex polygons in the table plane."""

import numpy as np
import pytest

from soma_bt.footprints import (
    clip_to_strip,
    convex_hull_xy,
    open_pads_xy,
    polygon_distance,
    polygons_overlap,
    rectangle_xy,
    swept_xy,
)


def test_hull_rectangle_and_distance():
    pts = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]], float)
    hull = convex_hull_xy(pts)
    assert len(hull) == 4
    a = rectangle_xy(np.array([0.0, 0.0]), np.array([1.0, 0.0]), 0.5, 0.25)
    b = rectangle_xy(np.array([2.0, 0.0]), np.array([0.0, 1.0]), 0.5, 0.5)
    assert polygon_distance(a, b) == pytest.approx(1.0)
    assert not polygons_overlap(a, b)
    c = rectangle_xy(np.array([0.9, 0.2]), np.array([1.0, 1.0]), 0.5, 0.5)
    assert polygons_overlap(a, c) and polygon_distance(a, c) == 0.0


def test_sweep_and_strip_clipping():
    sq = rectangle_xy(np.array([0.0, 0.0]), np.array([1.0, 0.0]), 0.5, 0.5)
    swept = swept_xy(sq, np.array([3.0, 0.0]))
    assert np.ptp(swept[:, 0]) == pytest.approx(4.0)
    part = clip_to_strip(sq, np.array([0.0, 1.0]), 0.25, 1.0)
    assert part[:, 1].min() == pytest.approx(0.25) and part[:, 1].max() == pytest.approx(0.5)
    assert len(clip_to_strip(sq, np.array([0.0, 1.0]), 0.6, 1.0)) == 0


def test_open_pads_sit_either_side_of_the_opening():
    pads = open_pads_xy(np.array([0.0, 0.0]), np.array([1.0, 0.0]), 0.04, 0.008, 0.022)
    xs = sorted((p[:, 0].min(), p[:, 0].max()) for p in pads)
    assert xs[0] == pytest.approx((-0.028, -0.02)) and xs[1] == pytest.approx((0.02, 0.028))
    assert all(np.ptp(p[:, 1]) == pytest.approx(0.022) for p in pads)
    grown = open_pads_xy(np.array([0.0, 0.0]), np.array([1.0, 0.0]), 0.04, 0.008, 0.022, 0.001)
    assert np.ptp(grown[0][:, 1]) == pytest.approx(0.024)
