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


def test_missing_file_is_refused(tmp_path):
    with pytest.raises(CellConfigError, match="cannot read"):
        load_cell_config(tmp_path / "nope.toml")
