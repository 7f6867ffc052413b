"""Reading TOML input files (`soma_bt.tomlfiles`): every loader a user's file goes through
refuses what Python's parser chokes on with its own error naming the file, never a crash."""

from collections.abc import Callable
from pathlib import Path

import pytest

from soma_bt import tomlfiles
from soma_bt.cell.config import CellConfig, CellConfigError, load_cell_config
from soma_bt.physics.estimation import TrackError, read_events
from soma_bt.physics.params import ParamsError, load_params, nominal_params
from soma_bt.soma.formation import FormationError, load_formation
from soma_bt.vision.segmentation import HsvFileError, load_hsv

DEEP = "[" * 5000 + "]" * 5000
HUGE = "1" + "0" * 5000          # past Python's 4300-digit int conversion limit

# loader, its error, a valid document, the document with `{}` as one value
LOADERS: list[tuple[Callable[[Path], object], type[Exception], str, str]] = [
    (load_formation, FormationError, 'name = "t"\nlayers = ["VV\\nV."]\n',
     'name = "t"\nlayers = {}\n'),
    (load_cell_config, CellConfigError, "[task]\nclearance_m = 0.03\n",
     "[table]\nsize_m = {}\n"),
    (lambda p: load_params(p, nominal_params(CellConfig())), ParamsError,
     "friction_piece_piece = 0.3\n", "friction_piece_piece = {}\n"),
    (load_hsv, HsvFileError, "[V]\nh = [0, 10]\ns = [0, 255]\nv = [0, 255]\n",
     "[V]\nh = {}\n"),
    (read_events, TrackError, "total_mass_kg = 0.2\n", "total_mass_kg = {}\n"),
]
IDS = ["formation", "cell", "params", "hsv", "events"]


@pytest.mark.parametrize("load, error, valid, template", LOADERS, ids=IDS)
def test_every_loader_refuses_deep_nesting_and_huge_integers(tmp_path, load, error, valid,
                                                            template) -> None:
    path = tmp_path / "f.toml"
    for value, words in ((DEEP, "TOML nested too deeply"), (HUGE, "TOML value out of range")):
        path.write_text(template.format(value))
        with pytest.raises(error) as err:
            load(path)
        assert str(err.value).startswith(f"{path}: {words}"), str(err.value)


@pytest.mark.parametrize("load, error, valid, template", LOADERS, ids=IDS)
def test_every_loader_reads_past_a_byte_order_mark_and_names_other_encodings(
        tmp_path, load, error, valid, template) -> None:
    path = tmp_path / "f.toml"
    path.write_bytes(b"\xef\xbb\xbf" + valid.encode())
    load(path)
    path.write_bytes(b"\xff\xfe" + valid.encode("utf-16-le"))
    with pytest.raises(error, match="cannot read: not UTF-8 text"):
        load(path)
    with pytest.raises(error, match="file not found"):
        load(tmp_path / "missing.toml")
    with pytest.raises(error, match="is a directory"):
        load(tmp_path)


def test_reasons_carry_no_file_name() -> None:
    """The loaders add the file: the reason alone is what is wrong."""
    with pytest.raises(tomlfiles.TomlFileError) as err:
        tomlfiles.parse("a = [1,\n")
    assert str(err.value).startswith("TOML syntax error: ")
    assert tomlfiles.parse("\ufeffa = 1\n") == {"a": 1}
