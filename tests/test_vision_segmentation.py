"""Vision segmentation: HSV ranges, masks against the renderer's truth, calibration, HSV files,
and the `vision calibrate` and `vision capture` commands."""

import argparse
import sys
import tomllib

import cv2
import numpy as np
import pytest
from test_planning_helpers import NARROW_CFG
from test_realsense_fakes import SETTLED, FakeFrameSet, H, W, fake_rs

from soma_bt.cell.config import CellConfig
from soma_bt.cell.sim.camera import render
from soma_bt.cell.sim.world import SimWorld
from soma_bt.physics.params import nominal_params
from soma_bt.soma.pieces import LETTERS, PIECES, rest_poses
from soma_bt.transforms import quaternion_from_matrix
from soma_bt.vision import cli as vision_cli
from soma_bt.vision import evaluate as ev
from soma_bt.vision.degrade import add_noise, rgb_noise
from soma_bt.vision.evaluate import resting_origin, scan_camera
from soma_bt.vision.segmentation import (
    HsvFileError,
    HsvRange,
    SegmentationParams,
    calibrate_hsv,
    default_hsv_ranges,
    load_hsv,
    save_hsv,
    segment,
)

CFG = CellConfig()
S = CFG.task.cube_size_m


@pytest.fixture(scope="module")
def seven():
    """All seven pieces apart on the table in assorted rest poses, rendered from the scan
    camera: (frame, letter -> true mask from the renderer's segmentation buffer)."""
    world = SimWorld(CFG, nominal_params(CFG))
    try:
        for i, letter in enumerate(LETTERS):
            poses = rest_poses(letter)
            rot = poses[i % len(poses)].rotation.astype(float)
            xy = np.array([-0.18 + 0.06 * i, 0.36 + 0.12 * (i % 2)])
            world.add_piece(letter, resting_origin(letter, rot, xy, S),
                            quaternion_from_matrix(rot))
        world.settle(0.5)
        frame, seg_ids = render(world.client, scan_camera(), CFG.camera)
        truth = {k: seg_ids == b for k, b in world.piece_ids.items()}
    finally:
        world.close()
    return frame, truth


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


def test_default_ranges_partition_the_hue_circle_and_wrap_red():
    ranges = default_hsv_ranges()
    assert ranges["V"].wraps and not ranges["L"].wraps
    hues = np.arange(180, dtype=np.uint8)
    hsv = np.stack([hues, np.full(180, 200, np.uint8), np.full(180, 200, np.uint8)], axis=1)
    owners = np.array([[r.contains(hsv)[i] for r in ranges.values()] for i in range(180)])
    assert owners.sum(axis=1).max() == 1  # no hue in two ranges
    red = np.array([[175, 220, 200], [3, 220, 200], [90, 220, 200]], np.uint8)
    assert ranges["V"].contains(red).tolist() == [True, True, False]
    grey = np.array([[30, 20, 200]], np.uint8)
    assert not any(r.contains(grey)[0] for r in ranges.values())


@pytest.mark.parametrize("brightness", [1.0, 0.7, 1.3])
def test_masks_match_the_renderer_truth(seven, brightness):
    frame, truth = seven
    if brightness != 1.0:
        frame = add_noise(frame, np.random.default_rng(3), brightness=brightness)
    seg = segment(frame.rgb)
    assert sorted(seg.pieces) == sorted(LETTERS)
    for letter, mask in truth.items():
        assert _iou(seg.pieces[letter].mask, mask) > 0.97, letter
        assert seg.pieces[letter].contours
    assert np.all((seg.labels >= 0) == np.any(np.stack([p.mask for p in seg.pieces.values()]),
                                                0))


def test_calibration_segments_as_well_as_the_defaults(seven):
    frame, truth = seven
    learned = calibrate_hsv(frame, LETTERS)
    assert set(learned) == set(LETTERS)
    seg_default, seg_learned = segment(frame.rgb), segment(frame.rgb, learned)
    for letter, mask in truth.items():
        assert _iou(seg_learned.pieces[letter].mask, mask) >= \
            _iou(seg_default.pieces[letter].mask, mask) - 0.01
    # Learned from the nominal image, still right at -30 % brightness and with noise.
    dark = add_noise(frame, np.random.default_rng(1), brightness=0.7)
    seg_dark = segment(dark.rgb, learned)
    for letter, mask in truth.items():
        assert _iou(seg_dark.pieces[letter].mask, mask) > 0.95, letter


def test_calibration_of_a_subset_keeps_the_other_defaults(seven):
    frame, _ = seven
    learned = calibrate_hsv(frame, "LTB")
    defaults = default_hsv_ranges()
    assert learned["V"] == defaults["V"] and learned["P"] == defaults["P"]
    assert learned["B"] != defaults["B"]
    # letters given as an iterator are read once, not used up after the first letter
    assert calibrate_hsv(frame, (k for k in "LTB")) == learned
    with pytest.raises(ValueError):
        calibrate_hsv(frame, "LX")


def test_hsv_file_round_trip_and_errors(tmp_path):
    ranges = default_hsv_ranges()
    ranges["V"] = HsvRange(170, 6, 100, 255, 30, 250)
    path = save_hsv(ranges, tmp_path / "hsv.toml")
    assert load_hsv(path) == ranges
    bad = tmp_path / "bad.toml"
    for text, word in [("[Q]\nh = [1, 2]\ns = [0, 255]\nv = [0, 255]\n", "unknown piece"),
                       ("[V]\nh = [1, 200]\ns = [0, 255]\nv = [0, 255]\n", "0..179"),
                       ("[V]\nh = [1, 2]\ns = [200, 100]\nv = [0, 255]\n", "lo 200 > hi"),
                       ("[V\n", "TOML")]:
        bad.write_text(text)
        with pytest.raises(HsvFileError, match=word):
            load_hsv(bad)
    with pytest.raises(HsvFileError, match="file not found"):
        load_hsv(tmp_path / "missing.toml")
    # every problem, one line each (not only the first)
    bad.write_text("[V]\nh = [0, 200]\ns = [0, 255]\nv = [0, 255]\n[L]\nh = 'x'\n"
                   "s = [0, 255]\nv = [0, 255]\n")
    with pytest.raises(HsvFileError) as err:
        load_hsv(bad)
    assert str(err.value).splitlines() == [
        f"{bad}: V.h: values must be in 0..179, got [0, 200]",
        f"{bad}: L.h: expected [lo, hi] integers, got 'x'"]
    # an editor's byte-order mark is no error; text that is not UTF-8 is named so
    bad.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    assert load_hsv(bad) == ranges
    bad.write_bytes(b"\xff\xfe[V]\n")
    with pytest.raises(HsvFileError, match="not UTF-8 text"):
        load_hsv(bad)


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    vision_cli.register(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(argv)


def _run(argv: list[str]) -> int:
    args = _parse(argv)
    return args.func(args)


def test_cli_calibrate_writes_a_loadable_file(seven, tmp_path, capsys):
    frame, _ = seven
    image = tmp_path / "rgb.png"
    cv2.imwrite(str(image), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
    out = tmp_path / "hsv.toml"
    assert _run(["vision", "calibrate", "--image", str(image), "-o", str(out)]) == 0
    assert set(load_hsv(out)) == set(LETTERS)
    assert "wrote" in capsys.readouterr().out


def test_cli_bad_input_exits_2(tmp_path, capsys):
    junk = tmp_path / "junk.png"
    junk.write_text("not an image")
    grey = tmp_path / "grey.png"
    cv2.imwrite(str(grey), np.full((40, 40, 3), 128, np.uint8))
    out = str(tmp_path / "o.toml")
    cases = [(["--image", str(tmp_path / "none.png")], "no such image"),
             (["--image", str(junk)], "not an image"),
             (["--image", str(grey), "--letters", "VQ"], "unknown piece letters Q"),
             (["--image", str(grey)], "no saturated pixels")]
    for extra, message in cases:
        assert _run(["vision", "calibrate", *extra, "-o", out]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1
    assert _run(["vision", "calibrate", "--image", str(grey), "-o",
                 str(tmp_path / "no" / "o.toml")]) == 2


# --- vision capture, on the stand-in for pyrealsense2 (a W x H colour stream) ---------------
CAPTURE_CELL = f"""[camera]
width_px = {W}
height_px = {H}
fx_px = {474.4 * W / 640}
fy_px = {471.1 * H / 480}
cx_px = {(W - 1) / 2}
cy_px = {(H - 1) / 2}

[realsense]
warmup_frames = 20
frame_timeout_s = 0.5
retries = 1
"""


def _pieces_image() -> np.ndarray:
    """The seven piece colours as patches on the grey table, under a warm colour cast (a white
    balance the built-in ranges were not made for: P's patch is outside its range)."""
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[:] = CFG.table.colour_rgb
    for i, letter in enumerate(LETTERS):
        rgb[16:32, 1 + 9 * i:9 + 9 * i] = PIECES[letter].colour_rgb
    cast = np.array([1.3, 1.0, 0.7])
    return np.clip(rgb * cast, 0, 255).astype(np.uint8)


def _patch_hsv(image: np.ndarray, i: int) -> np.ndarray:
    patch = np.ascontiguousarray(image[16:32, 1 + 9 * i:9 + 9 * i])
    return cv2.cvtColor(patch, cv2.COLOR_RGB2HSV).reshape(-1, 3)


def _capture(argv: list[str], rs) -> int:
    return vision_cli.run_capture(_parse(["vision", "capture", *argv]), rs=rs)


def test_capture_writes_the_frame_calibrate_learns_from(tmp_path, capsys):
    cell = tmp_path / "cell.toml"
    cell.write_text(CAPTURE_CELL)
    image = _pieces_image()
    rs = fake_rs([None] * 20 + [FakeFrameSet(21, rgb=image)])       # the warm-up, one frame
    frame, depth = tmp_path / "frame.png", tmp_path / "depth.png"
    assert _capture(["--cell", str(cell), "-o", str(frame), "--depth", str(depth)], rs) == 0
    pipe = rs.the_pipeline
    assert ("color", W, H, "rgb8", 30) in pipe.config.streams and pipe.stopped
    back = cv2.imread(str(frame), cv2.IMREAD_COLOR)
    assert np.array_equal(cv2.cvtColor(back, cv2.COLOR_BGR2RGB), image)
    mm = cv2.imread(str(depth), cv2.IMREAD_UNCHANGED)
    assert mm.dtype == np.uint16 and mm.shape == (H, W)
    assert mm[0, 0] == 0 and np.all(mm.reshape(-1)[1:] == 500)     # 4000 x 1/8 mm, no reading
    out = capsys.readouterr().out
    assert "camera: colour locked: exposure_us = 31200 (frozen)" in out
    assert f"wrote {frame} ({W}x{H} RGB)" in out and f"then: soma-bt vision calibrate --image " \
        f"{frame}" in out
    # The frozen values, printed as [realsense] lines: put into the cell file, the camera sets
    # them at start (no auto control left to drift) and says the file gives them.
    block = out[out.rindex("[realsense]\n"):out.index("then:")]
    keep = tomllib.loads(block)["realsense"]
    assert keep == {"exposure_us": SETTLED["exposure"] * 100, "gain": SETTLED["gain"],
                    "white_balance_k": SETTLED["white_balance"]}
    cell.write_text(CAPTURE_CELL + "".join(f"{k} = {v}\n" for k, v in keep.items()))
    rs = fake_rs([None] * 20 + [FakeFrameSet(21, rgb=image)])
    assert _capture(["--cell", str(cell), "-o", str(frame)], rs) == 0
    assert all(waited == 0 for _, _, waited in rs.the_pipeline.colour.sets)
    assert "exposure_us = 31200 (set), gain = 80 (set), white_balance_k = 3900 (set)" in \
        capsys.readouterr().out
    # The frame is what `vision calibrate` learns from: under the cast, each patch in its range
    # (P's is not in the built-in one).
    assert not default_hsv_ranges()["P"].contains(_patch_hsv(image, LETTERS.index("P"))).any()
    hsv = tmp_path / "hsv.toml"
    assert _run(["vision", "calibrate", "--image", str(frame), "-o", str(hsv)]) == 0
    learned = load_hsv(hsv)
    for i, letter in enumerate(LETTERS):
        assert learned[letter].contains(_patch_hsv(image, i)).all(), letter


def test_capture_bad_input_exits_2_before_the_camera_opens(tmp_path, capsys):
    cell = tmp_path / "cell.toml"
    cell.write_text(CAPTURE_CELL)
    bad = tmp_path / "bad.toml"
    bad.write_text("[realsense]\nretries = 99\nwarmup = 3\n")
    frame = str(tmp_path / "frame.png")
    cases = [(["--cell", str(tmp_path / "none.toml"), "-o", frame], "file not found"),
             (["--cell", str(bad), "-o", frame], "realsense.retries: must be <= 20, got 99 (and "
                                                 "1 more: `soma-bt cell check"),
             (["--cell", str(cell), "-o", str(tmp_path / "no" / "f.png")],
              "output folder " + str(tmp_path / "no") + " does not exist"),
             (["--cell", str(cell), "-o", str(tmp_path)], "is a directory"),
             (["--cell", str(cell), "-o", str(tmp_path / "f.jpg")], "name it .png"),
             (["--cell", str(cell), "-o", frame, "--depth", str(tmp_path / "no" / "d.png")],
              "--depth"),
             (["--cell", str(cell), "-o", frame, "--depth", frame], "the same file as -o")]
    for argv, words in cases:
        rs = fake_rs([])
        assert _capture(argv, rs) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("soma-bt vision capture: error: ") and words in err, err
        assert err.count("\n") == 1
        assert rs.the_pipeline.config is None                    # the camera was not opened
    assert not (tmp_path / "frame.png").exists()


def test_capture_without_pyrealsense2_exits_1_saying_how_to_install(tmp_path, capsys,
                                                                    monkeypatch):
    cell = tmp_path / "cell.toml"
    cell.write_text(CAPTURE_CELL)
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    assert _capture(["--cell", str(cell), "-o", str(tmp_path / "f.png")], None) == 1
    err = capsys.readouterr().err
    assert "pyrealsense2 is not installed: pip install soma-bt[realsense]" in err
    assert err.count("\n") == 1 and not (tmp_path / "f.png").exists()


def test_a_camera_fault_exits_1_and_the_camera_is_closed(tmp_path, capsys):
    cell = tmp_path / "cell.toml"
    cell.write_text(CAPTURE_CELL)
    out = str(tmp_path / "f.png")
    rs = fake_rs([])                                    # no frame ever arrives
    assert _capture(["--cell", str(cell), "-o", out], rs) == 1
    captured = capsys.readouterr()
    assert "camera: colour locked:" in captured.out
    assert "soma-bt vision capture: error: camera: no usable frame after 2 attempts" in \
        captured.err
    assert rs.the_pipeline.stopped and not (tmp_path / "f.png").exists()
    cell.write_text(CAPTURE_CELL + "gain = 200\n")      # the lock refused at start
    rs = fake_rs([])
    assert _capture(["--cell", str(cell), "-o", out], rs) == 1
    assert "realsense.gain = 200: outside this RealSense's range" in capsys.readouterr().err
    assert rs.the_pipeline.stopped


# --- what a real camera adds: dark noise ------------------------------------


def _found(frame, params: SegmentationParams | None = None) -> set[str]:
    return set(segment(frame.rgb, None, params).pieces)


def test_colour_noise_on_dark_greys_is_no_piece():
    # four-a shows V, L, T, Z; noise of 15 on the robot's dark grey (chroma ~25, saturation
    # over 120) made a P of it while grey pixels counted by saturation alone. (In the former
    # built-in cell, whose bin stands at the view's edge; the default's is out of view.)
    es = ev.build_scene(NARROW_CFG, "formation", {"formation_name": "four-a", "seed": 0})
    frame = rgb_noise(es.frame, np.random.default_rng([0, 0, 5]), 15.0)
    assert _found(frame) == set(es.truth)
    assert _found(frame, SegmentationParams(min_chroma=0)) - set(es.truth) == {"P"}


@pytest.mark.parametrize("row", [100, 103])
def test_a_thin_sliver_of_a_piece_is_found_wherever_it_falls_on_the_coarse_grid(row):
    # The coloured blobs' bounding box is found on a 4x smaller image; a 2-pixel strip across
    # two of its blocks covered each by a quarter (64 of 255) and was dropped (> 64).
    from soma_bt.soma.pieces import PIECES

    rgb = np.full((480, 640, 3), 128, np.uint8)
    rgb[row:row + 2, 200:310] = PIECES["L"].colour_rgb
    assert "L" in segment(rgb).pieces
