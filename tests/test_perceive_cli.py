"""`soma-bt perceive`: a simulated frame perceived and written out."""

import json

from soma_bt.cli import main


def test_perceive_writes_scene_and_overlays(tmp_path, capsys):
    out = tmp_path / "p"
    assert main(["perceive", "--formation", "three-a", "--out", str(out)]) == 0
    scene = json.loads((out / "scene.json").read_text())
    truth = json.loads((out / "truth.json").read_text())
    letters = sorted(p["piece"] for p in scene["pieces"])
    assert letters == sorted(b["piece"] for b in truth["blocks"]) == ["L", "T", "V"]
    assert sorted(sorted(c) for c in scene["clusters"]) == [["L", "T", "V"]]
    assert scene["contacts"] and all("arrow" in c for c in scene["contacts"])
    for name in ("rgb", "depth", "masks", "thick_contours", "overlaps", "arrows"):
        assert (out / f"{name}.png").stat().st_size > 1000


def test_perceive_after_a_strike_and_bad_input(tmp_path, capsys):
    assert main(["perceive", "--formation", "three-a", "--scatter", "9.0",
                 "--out", str(tmp_path / "x")]) == 2
    assert "max_strike_speed_mps" in capsys.readouterr().out
    assert main(["perceive", "--formation", "no-such", "--out", str(tmp_path / "y")]) == 2


def test_perceive_hsv_builtin_is_the_built_in_ranges(tmp_path, capsys):
    out = tmp_path / "p"
    assert main(["perceive", "--formation", "three-a", "--hsv", "builtin", "--out", str(out)]) == 0
    scene = json.loads((out / "scene.json").read_text())
    assert sorted(p["piece"] for p in scene["pieces"]) == ["L", "T", "V"]
