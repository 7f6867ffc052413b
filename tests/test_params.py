"""Parameter files (`--params`, what `soma-bt estimate` writes): read back, keys omitted keep
the defaults, and every problem is refused naming the file and the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from soma_bt.cell.config import CellConfig
from soma_bt.physics.params import ParamsError, load_params, nominal_params, params_to_toml

NOMINAL = nominal_params(CellConfig())


def refusal(tmp_path: Path, data: bytes | str) -> list[str]:
    path = tmp_path / "p.toml"
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    with pytest.raises(ParamsError) as err:
        load_params(path, NOMINAL)
    assert str(err.value) == "\n".join(err.value.problems)
    assert all(p.startswith(f"{path}: ") for p in err.value.problems)
    return err.value.problems


def test_written_file_reads_back_and_omitted_keys_keep_the_defaults(tmp_path: Path) -> None:
    path = tmp_path / "p.toml"
    path.write_text(params_to_toml(NOMINAL, comment="estimate"))
    assert load_params(path, NOMINAL).mass_kg == NOMINAL.mass_kg
    path.write_text("friction_piece_piece = 0.25\n[mass_kg]\nV = 0.03\n")
    loaded = load_params(path, NOMINAL)
    assert loaded.friction_piece_piece == 0.25 and loaded.mass_kg["V"] == 0.03
    assert loaded.mass_kg["L"] == NOMINAL.mass_kg["L"]


def test_every_problem_is_refused_at_once(tmp_path: Path) -> None:
    problems = refusal(tmp_path, "friction_piece_piece = -0.1\nrestitution_piece_piece = 2\n"
                                 "[mass_kg]\nV = 0.0\n[friction_piece_table]\nQ = 0.3\n")
    assert [p.split(": ")[1] for p in problems] == [
        "friction_piece_piece", "restitution_piece_piece", "mass_kg.V",
        "friction_piece_table.Q"]


@pytest.mark.parametrize(("text", "words"), [
    ("mass_kg = 0.03\n", "mass_kg: expected a table of piece letters"),
    ("friction_piece_pice = 0.3\n", "unknown key (did you mean friction_piece_piece?)"),
    ("friction_piece_piece = nan\n", "expected a number in [0.0, 2.0], got nan"),
    ("friction_piece_piece =\n", "TOML syntax error"),
    (b"\x82\xff = 1\n", "cannot read: not UTF-8 text"),
])
def test_bad_files_name_the_key_and_the_reason(tmp_path: Path, text: str | bytes,
                                               words: str) -> None:
    (problem,) = refusal(tmp_path, text)
    assert words in problem


def test_a_byte_order_mark_is_read_past(tmp_path: Path) -> None:
    path = tmp_path / "p.toml"
    path.write_bytes(b"\xef\xbb\xbffriction_piece_piece = 0.25\n")
    assert load_params(path, NOMINAL).friction_piece_piece == 0.25
