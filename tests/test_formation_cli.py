"""The `formation` CLI command, driven through argparse as soma_bt.cli wires it."""

from __future__ import annotations

from pathlib import Path

import pytest

from soma_bt.soma.formation import check_formation, load_formation, shipped_formation_names

VALID = '''name = "mine"
layers = ["""
VVLLL
V..TL
..TTT
"""]
'''


def main(argv: list[str]) -> int:
    """`soma-bt ARGV` through the command's own entry point."""
    from soma_bt.cli import main as soma_bt

    return soma_bt(argv)


def test_check_valid_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text(VALID)
    b.write_text(VALID.replace("mine", "other"))
    assert main(["formation", "check", str(a), str(b)]) == 0
    assert capsys.readouterr().out.splitlines() == [f"{a}: ok", f"{b}: ok"]


def test_check_reports_each_problem(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good, bad = tmp_path / "good.toml", tmp_path / "bad.toml"
    good.write_text(VALID)
    bad.write_text(VALID.replace("V..TL", "X..TL").replace("..TTT", "..TT."))
    missing = tmp_path / "missing.toml"
    assert main(["formation", "check", str(good), str(bad), str(missing)]) == 2
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"{good}: ok"
    assert any(line.startswith(f"{bad}: X: unknown letter") for line in lines)
    assert any(line.startswith(f"{bad}: T: wrong number of cells") for line in lines)
    assert any(line.startswith(f"{bad}: V: wrong number of cells") for line in lines)
    assert f"{missing}: file not found" in lines
    assert len(lines) == 5


def test_check_fits_the_formation_to_the_cell(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "big.toml"
    path.write_text(VALID.replace("layers", "cube_size = 0.03\nlayers"))
    assert main(["formation", "check", str(path)]) == 2
    assert "differs from the cell's task.cube_size_m 0.025 m" in capsys.readouterr().out
    cell = tmp_path / "cell.toml"
    cell.write_text("[task]\ncube_size_m = 0.03\n")
    assert main(["formation", "check", "--cell", str(cell), str(path)]) == 0
    assert capsys.readouterr().out.splitlines() == [f"{path}: ok"]


def test_show_shipped_and_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["formation", "show", "four-c"]) == 0
    out = capsys.readouterr().out
    formation = load_formation("four-c")
    assert "name: four-c" in out and formation.description in out
    assert "layer 1 (bottom):" in out and "layer 2:" in out
    for row in formation.layers[0].split("\n"):
        assert f"  {row}" in out
    assert "  Z: 4 cells" in out and "rest pose 2" in out and "support cells 2" in out
    path = tmp_path / "mine.toml"
    path.write_text(VALID)
    assert main(["formation", "show", str(path)]) == 0
    assert "name: mine" in capsys.readouterr().out


def test_show_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["formation", "show", "no-such-name"]) == 2
    assert "seven-a" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text(VALID.replace("VVLLL", "VVLL."))
    assert main(["formation", "show", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: L: wrong number of cells" in err


def test_random_writes_a_valid_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_file = tmp_path / "r.toml"
    argv = ["formation", "random", "--pieces", "5", "--seed", "9", "-o", str(out_file)]
    assert main(argv) == 0
    assert capsys.readouterr().out.strip() == str(out_file)
    assert check_formation(out_file) == []
    formation = load_formation(out_file)
    assert formation.n_pieces == 5 and formation.name == "random-5-s9"
    first = out_file.read_text()
    assert main(argv) == 0
    assert out_file.read_text() == first  # same seed, same file
    flat_file = tmp_path / "f.toml"
    assert (
        main(
            ["formation", "random", "--pieces", "7", "--seed", "1", "--flat", "-o", str(flat_file)]
        )
        == 0
    )
    assert load_formation(flat_file).name == "random-7-s1-flat"


def test_random_refuses_bad_piece_count(tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as info:
        main(["formation", "random", "--pieces", "9", "--seed", "1", "-o", str(tmp_path / "x")])
    assert info.value.code == 2


def test_random_unwritable_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "no-dir" / "r.toml"
    assert main(["formation", "random", "--pieces", "3", "--seed", "1", "-o", str(target)]) == 2
    assert str(target) in capsys.readouterr().err


def test_list_shows_every_shipped_formation(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["formation", "list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    names = shipped_formation_names()
    assert [line.split("\t")[0] for line in lines] == names
    for line in lines:
        name, count, description = line.split("\t")
        assert count == f"{load_formation(name).n_pieces} pieces"
        assert description == load_formation(name).description


def test_formation_needs_a_sub_command() -> None:
    with pytest.raises(SystemExit):
        main(["formation"])
