"""`Frame.defect`: what makes a camera frame unusable for vision; a frame written as PNGs; the
projection into the camera."""

import cv2
import numpy as np
import pytest

from soma_bt.cell.config import CellConfig
from soma_bt.cell.frame import MIN_DEPTH_COVERAGE, Frame, depth_to_mm, write_frame_pngs


def frame(depth: np.ndarray | None = None, **kw) -> Frame:
    cfg = CellConfig()
    fields = {"rgb": np.zeros((6, 10, 3), np.uint8),
              "depth_m": np.full((6, 10), 0.4, np.float32) if depth is None else depth,
              "intrinsics": cfg.intrinsics(), "camera_to_world": cfg.scan_tcp_pose()}
    return Frame(**{**fields, **kw})


def test_a_whole_frame_has_no_defect() -> None:
    assert frame().defect() is None


def test_a_depth_stream_that_delivered_nothing_is_a_defect() -> None:
    assert "depth readings at 0%" in frame(np.zeros((6, 10), np.float32)).defect()
    assert "depth readings at 0%" in frame(np.full((6, 10), np.nan, np.float32)).defect()


def test_holes_in_the_depth_are_no_defect_above_the_minimum_coverage() -> None:
    depth = np.full((6, 10), 0.4, np.float32)
    depth.reshape(-1)[: int(depth.size * (1 - MIN_DEPTH_COVERAGE)) - 1] = 0.0
    assert frame(depth).defect() is None
    depth.reshape(-1)[: int(depth.size * (1 - MIN_DEPTH_COVERAGE)) + 1] = np.nan
    assert "needed" in frame(depth).defect()


@pytest.mark.parametrize(("kw", "words"), [
    ({"rgb": np.zeros((6, 10), np.uint8)}, "rgb must be (H, W, 3) uint8"),
    ({"rgb": np.zeros((6, 10, 3), np.float32)}, "rgb must be (H, W, 3) uint8"),
    ({"depth_m": np.full((5, 10), 0.4, np.float32)}, "depth shape (5, 10) differs"),
    ({"intrinsics": np.eye(4)}, "3x3 intrinsics"),
    ({"camera_to_world": np.full((4, 4), np.nan)}, "not finite"),
    # a saved depth PNG loaded as it is (uint16 millimetres) crashed vision (77 GiB asked for)
    ({"depth_m": np.full((6, 10), 400, np.uint16)}, "depth must be float metres, got uint16"),
    ({"depth_m": np.full((6, 10), 400.0, np.float32)}, "400 m away at the median"),
])
def test_malformed_frames_say_what_is_wrong(kw: dict, words: str) -> None:
    assert words in frame(**kw).defect()


def test_depth_in_millimetres_rounds_and_keeps_no_reading_at_zero() -> None:
    depth = np.array([[0.4996, 0.5004, 0.0, np.nan], [-0.1, np.inf, 0.0004, 70.0]], np.float32)
    assert depth_to_mm(depth).tolist() == [[500, 500, 0, 0], [0, 0, 0, 65535]]
    assert depth_to_mm(depth).dtype == np.uint16


def test_a_frame_written_as_pngs_reads_back_as_it_was(tmp_path) -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (6, 10, 3), dtype=np.uint8)
    depth = rng.uniform(0.1, 3.0, (6, 10)).astype(np.float32)
    depth[0, :3] = 0.0
    f = frame(depth, rgb=rgb)
    write_frame_pngs(f, tmp_path / "rgb.png", tmp_path / "depth.png")
    back = cv2.cvtColor(cv2.imread(str(tmp_path / "rgb.png"), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert np.array_equal(back, rgb)
    mm = cv2.imread(str(tmp_path / "depth.png"), cv2.IMREAD_UNCHANGED)
    assert mm.dtype == np.uint16 and np.array_equal(mm, depth_to_mm(depth))
    assert np.all(mm[0, :3] == 0) and np.abs(mm / 1000.0 - depth)[1:].max() <= 0.0005
    with pytest.raises(OSError):
        write_frame_pngs(f, tmp_path / "missing" / "rgb.png")


def test_camera_points_give_the_planar_depth_and_deproject_undoes_project() -> None:
    f = frame()
    points = np.array([[0.0, 0.45, 0.0], [0.1, 0.4, 0.02], [-0.05, 0.5, 0.05]])
    cam = f.camera_points(points)
    np.testing.assert_allclose(cam[:, 2], (points - f.camera_to_world[:3, 3])
                               @ f.camera_to_world[:3, 2], atol=1e-12)
    np.testing.assert_allclose(f.deproject(f.project(points), cam[:, 2]), points, atol=1e-9)
