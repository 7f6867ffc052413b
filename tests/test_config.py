"""Cell configuration: defaults, validation errors naming key and reason, commented writer."""

import tomllib

import numpy as np
import pytest

from soma_bt.cell.config import (
    DEFAULT_HEADER,
    CellConfig,
    CellConfigError,
    config_from_dict,
    config_to_toml,
    load_cell_config,
)


def test_defaults_match_the_brief():
    cfg = CellConfig()
    assert cfg.task.cube_size_m == 0.025
    assert cfg.task.clearance_m == 0.02
    assert cfg.physics.cube_mass_kg == 0.0095
    assert all(0.95 <= r <= 1.05 for r in cfg.physics.mass_ratios.values())
    assert cfg.physics.friction_piece_table == 0.35
    assert cfg.physics.friction_piece_piece == 0.3
    assert cfg.physics.restitution_piece_piece == 0.5
    assert cfg.physics.restitution_piece_gripper == 0.6
    assert cfg.gripper.stroke_m == 0.085
    assert (cfg.camera.width_px, cfg.camera.height_px) == (640, 480)
    hfov = 2 * np.degrees(np.arctan(cfg.camera.width_px / 2 / cfg.camera.fx_px))
    vfov = 2 * np.degrees(np.arctan(cfg.camera.height_px / 2 / cfg.camera.fy_px))
    assert abs(hfov - 68) < 1 and abs(vfov - 54) < 1


def test_written_default_file_round_trips_and_documents_every_key(tmp_path):
    text = config_to_toml(CellConfig(), DEFAULT_HEADER)
    path = tmp_path / "cell.toml"
    path.write_text(text)
    loaded = load_cell_config(path)
    assert loaded.physics == CellConfig().physics
    assert loaded.safety == CellConfig().safety
    data = tomllib.loads(text)
    lines = text.splitlines()
    for section, keys in data.items():
        for key in keys:
            i = next(n for n, line in enumerate(lines) if line.startswith(f"{key} = "))
            assert lines[i - 1].startswith("# "), f"{section}.{key} has no comment"


@pytest.mark.parametrize("data, key, words", [
    ({"physics": {"friction_piece_table": -1}}, "physics.friction_piece_table", ">= 0"),
    ({"physics": {"friction_piece_table": "high"}}, "physics.friction_piece_table", "number"),
    ({"camera": {"width_px": 640.5}}, "camera.width_px", "integer"),
    ({"table": {"size_m": [1.0]}}, "table.size_m", "expected 2 values"),
    ({"safety": {"max_spede_mps": 1}}, "safety.max_spede_mps", "unknown key"),
    ({"robots": {}}, "robots", "unknown section"),
    ({"workspace": {"min_m": [0.3, 0.3], "max_m": [0.2, 0.6]}}, "workspace.max_m", "larger"),
    ({"physics": {"mass_ratios": {"Q": 1.0}}}, "physics.mass_ratios", "unknown piece"),
    ({"safety": {"max_strike_speed_mps": 0.1}}, "safety.max_strike_speed_mps", "at least"),
    ({"safety": {"max_strike_accel_mps2": 1.0}}, "safety.max_strike_accel_mps2", "at least"),
    ({"task": {"cube_size": 0.025}}, "task.cube_size", "unknown key (did you mean cube_size_m?)"),
    # TOML integers are unbounded: past the float range is a reason, not a crash
    ({"camera": {"width_px": 10**400}}, "camera.width_px", "out of range (a number of 401 "
                                                           "digits)"),
    ({"robot": {"base_yaw_deg": -10**400}}, "robot.base_yaw_deg", "out of range"),
    # what a run would find out only when the motion or the look is refused
    ({"safety": {"max_speed_mps": 0.3}}, "safety.max_speed_mps",
     "0.3 m/s is below the 0.5 m/s every transit runs at: every transit would be refused"),
    ({"safety": {"max_accel_mps2": 1.5}}, "safety.max_accel_mps2",
     "1.5 m/s^2 is below the 2 m/s^2 every transit accelerates at"),
    ({"bin": {"centre_m": [0.6, 0.3]}}, "bin.centre_m", "bin must lie on the table"),
    ({"workspace": {"max_m": [0.22, 0.85]}}, "workspace", "workspace must lie on the table"),
    ({"bin": {"centre_m": [0.2, 0.4]}}, "bin.centre_m", "bin overlaps the workspace"),
    # clear of the workspace, but not of the open pads of a grasp at its edge
    ({"bin": {"centre_m": [0.42, 0.3]}}, "bin.centre_m",
     "the bin's wall stands 0.045 m from the workspace, within the 0.052 m an open gripper's "
     "pads reach past a grasp at the workspace's edge"),
    ({"safety": {"tcp_max_m": [0.3, 0.75, 0.7]}}, "bin.centre_m",
     "bin centre outside the safety box"),
    ({"safety": {"tcp_min_m": [0.0, 0.05, 0.004]}}, "safety.tcp_min_m",
     "the safety box must hold the workspace"),
    ({"scan": {"tcp_position_m": [0.0, 0.535, 0.9]}}, "scan.tcp_position_m",
     "outside the safety box"),
    ({"robot": {"base_position_m": [2.0, 0.0, 0.0]},
      "table": {"size_m": [5.0, 5.0]}, "safety": {"tcp_max_m": [3.0, 0.75, 0.7]}},
     "scan.tcp_position_m", "out of the UR5's reach"),
    ({"scan": {"tcp_rpy_deg": [0.0, 0.0, 0.0]}}, "scan",
     "the camera does not see the whole workspace: workspace corner [-0.29, 0.245] is at depth"),
    ({"scan": {"tcp_position_m": [0.0, 0.535, 0.2]}}, "scan",
     "the camera does not see the whole workspace: workspace corner [-0.29, 0.245] is at pixel"),
])
def test_bad_values_are_refused_naming_key_and_reason(data, key, words):
    with pytest.raises(CellConfigError) as err:
        config_from_dict(data, "cell.toml")
    line = str(err.value)
    assert line.startswith(f"cell.toml: {key}: ")
    assert words in line


def test_all_problems_are_reported_at_once():
    with pytest.raises(CellConfigError) as err:
        config_from_dict({"physics": {"cube_mass_kg": 0}, "camera": {"fx_px": "x"}}, "c.toml")
    assert len(err.value.problems) == 2


def test_toml_syntax_error_names_the_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[physics\nfoo = 1\n")
    with pytest.raises(CellConfigError) as err:
        load_cell_config(path)
    assert str(path) in str(err.value) and "TOML syntax error" in str(err.value)


def test_a_file_that_is_not_text_is_refused_and_a_byte_order_mark_read_past(tmp_path):
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\x82\xff[task]\n")
    with pytest.raises(CellConfigError, match="cannot read: not UTF-8 text"):
        load_cell_config(binary)
    bom = tmp_path / "bom.toml"
    bom.write_bytes(b"\xef\xbb\xbf[task]\nclearance_m = 0.03\n")
    assert load_cell_config(bom).task.clearance_m == 0.03


def test_missing_file_is_refused(tmp_path):
    with pytest.raises(CellConfigError, match="file not found"):
        load_cell_config(tmp_path / "nope.toml")
