"""Vision segmentation: HSV ranges, masks against the renderer's truth, calibration, HSV files,
and the `vision calibrate` command."""

import argparse

import cv2
import numpy as np
import pytest

from soma_bt.cell.config import CellConfig
from soma_bt.cell.sim.camera import render
from soma_bt.cell.sim.world import SimWorld, quaternion_from_matrix
from soma_bt.physics.params import nominal_params
from soma_bt.soma.pieces import LETTERS, rest_poses
from soma_bt.vision import cli as vision_cli
from soma_bt.vision.degrade import add_noise
from soma_bt.vision.evaluate import resting_origin, scan_camera
from soma_bt.vision.segmentation import (
    HsvFileError,
    HsvRange,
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
    with pytest.raises(HsvFileError, match="cannot read"):
        load_hsv(tmp_path / "missing.toml")


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    vision_cli.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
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
