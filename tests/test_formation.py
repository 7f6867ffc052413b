"""Formation files: parsing, validation, shipped formations and world placement."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from soma_bt.soma.formation import (
    DEFAULT_GAP_M,
    Formation,
    FormationError,
    FormationProblem,
    check_formation,
    cube_centres_world,
    formation_to_toml,
    load_formation,
    parse_formation,
    piece_poses_world,
    placement_problems,
    quaternion_xyzw_from_matrix,
    save_formation,
    shipped_formation_names,
)
from soma_bt.soma.pieces import LETTERS, PIECES, ROTATIONS, flat_rest_pose, rest_pose_of
from soma_bt.transforms import matrix_from_quaternion

DESIGN_EXAMPLE = '''
name = "three-a"
layers = ["""
VVLLL
V..TL
..TTT
"""]
'''


def _toml(*layers: str, extra: str = "") -> str:
    quoted = ", ".join(f'"""\n{layer}\n"""' for layer in layers)
    return f'name = "test"\n{extra}\nlayers = [{quoted}]\n'


def _problems(text: str) -> list[FormationProblem]:
    with pytest.raises(FormationError) as info:
        parse_formation(text, "bad.toml")
    assert str(info.value) == "\n".join(str(p) for p in info.value.problems)
    return info.value.problems


def _only(problems: list[FormationProblem], letter: str | None) -> FormationProblem:
    matching = [p for p in problems if p.letter == letter]
    assert len(matching) == 1, problems
    return matching[0]


def _as_set(cells: np.ndarray) -> set[tuple[int, int, int]]:
    return {tuple(int(v) for v in c) for c in cells}


# --- parsing -------------------------------------------------------------------------------


def test_design_example_parses_with_grid_coordinates() -> None:
    formation = parse_formation(DESIGN_EXAMPLE, "example.toml")
    assert formation.name == "three-a" and formation.source == "example.toml"
    assert formation.letters == ["V", "L", "T"]
    assert formation.yaw_deg == 0.0 and formation.gap_m == DEFAULT_GAP_M
    assert formation.cube_size_m is None and formation.centre_xy_m is None
    # first line is far (+y): y = n_rows - 1 - row index; x = column
    assert _as_set(formation.pieces["V"]) == {(0, 2, 0), (1, 2, 0), (0, 1, 0)}
    assert _as_set(formation.pieces["L"]) == {(2, 2, 0), (3, 2, 0), (4, 2, 0), (4, 1, 0)}
    assert _as_set(formation.pieces["T"]) == {(3, 1, 0), (2, 0, 0), (3, 0, 0), (4, 0, 0)}
    assert formation.layers == ["VVLLL\nV..TL\n..TTT"]
    for cells in formation.pieces.values():
        assert np.issubdtype(cells.dtype, np.integer) and cells.shape[1] == 3


def test_optional_settings_are_read() -> None:
    text = _toml(
        "VV\nV.",
        extra='description = "d"\ncube_size = 0.03\ncentre = [0.5, -0.25]\n'
        "yaw_deg = 30\ngap = 0.001",
    )
    formation = parse_formation(text, "x.toml")
    assert formation.description == "d"
    assert formation.cube_size_m == pytest.approx(0.03)
    assert formation.centre_xy_m == (0.5, -0.25)
    assert formation.yaw_deg == 30.0 and isinstance(formation.yaw_deg, float)
    assert formation.gap_m == pytest.approx(0.001)


def test_blank_lines_and_common_indentation_are_ignored() -> None:
    plain = parse_formation(_toml("VVLLL\nV..TL\n..TTT"), "a")
    indented = parse_formation(_toml("\n\n      VVLLL\n      V..TL\n      ..TTT   \n\n   "), "b")
    assert plain.layers == indented.layers
    for letter in plain.pieces:
        np.testing.assert_array_equal(plain.pieces[letter], indented.pieces[letter])


def test_layer_index_is_z() -> None:
    formation = parse_formation(_toml("PP\n.P", ".P\n.."), "x")
    assert _as_set(formation.pieces["P"]) == {(0, 1, 0), (1, 1, 0), (1, 0, 0), (1, 1, 1)}


# --- refusals: one test per kind -----------------------------------------------------------


def test_toml_syntax_error_has_line() -> None:
    problems = _problems('name = "x"\nlayers = [\n"VV\n')
    assert len(problems) == 1
    assert problems[0].letter is None
    assert "TOML syntax error" in problems[0].reason and "line" in problems[0].reason


def test_missing_name_and_layers() -> None:
    problems = _problems('description = "nothing"\n')
    reasons = " | ".join(p.reason for p in problems)
    assert "missing key 'name'" in reasons and "missing key 'layers'" in reasons


@pytest.mark.parametrize(
    ("extra", "keyword"),
    [
        ("gap = 'wide'", "'gap'"),
        ("gap = -0.1", "'gap'"),
        ("yaw_deg = true", "'yaw_deg'"),
        ("cube_size = 0", "'cube_size'"),
        ("centre = [1.0]", "'centre'"),
        ("description = 3", "'description'"),
        ("yaw_deg = 1" + "0" * 400, "'yaw_deg'"),      # TOML integers are unbounded
        ("cube_size = 1" + "0" * 400, "'cube_size'"),
    ],
)
def test_ill_typed_numbers_are_refused(extra: str, keyword: str) -> None:
    problems = _problems(_toml("VV\nV.", extra=extra))
    assert len(problems) == 1 and keyword in problems[0].reason


def test_ill_typed_name_and_layers() -> None:
    problems = _problems('name = 5\nlayers = "VV"\n')
    reasons = [p.reason for p in problems]
    assert any("'name' must be" in r for r in reasons)
    assert any("'layers' must be a list of strings" in r for r in reasons)


def test_unknown_key_is_refused() -> None:
    problems = _problems(_toml("VV\nV.", extra="colour = 'red'"))
    assert len(problems) == 1 and "unknown key 'colour'" in problems[0].reason


@pytest.mark.parametrize("char", ["X", "l", "1"])
def test_unknown_letter(char: str) -> None:
    problems = _problems(_toml(f"VV{char}\nV.."))
    problem = _only(problems, char)
    assert "unknown letter" in problem.reason and "layer 1 row 1 column 3" in problem.reason
    assert str(problem).startswith(f"bad.toml: {char}: unknown letter")


def test_space_inside_row() -> None:
    problems = _problems(_toml("VV L\nV.LL\n...L"))
    problem = _only(problems, None)
    assert "space" in problem.reason and "row 1 column 3" in problem.reason


def test_indentation_mixing_tabs_and_spaces_is_named_once() -> None:
    problems = _problems(_toml("\tVVLLL\n    V..TL\n\t..TTT"))
    assert [p.reason for p in problems] == [
        "layer 1: indentation mixes tabs and spaces (a tab before rows 1, 3): indent every "
        "row the same way"]


@pytest.mark.parametrize("name", ["a/b", "../../etc/x", "a\\b", "a\\u0007b"])
def test_a_name_that_is_not_a_file_name_is_refused(name: str) -> None:
    text = DESIGN_EXAMPLE.replace('"three-a"', f'"{name}"')
    problem = _only(_problems(text), None)
    assert "'name'" in problem.reason and "names the run's files" in problem.reason


def test_letter_used_for_two_pieces() -> None:
    problems = _problems(_toml("TTT.TTT\n.T...T."))
    problem = _only(problems, "T")
    assert "used for two pieces" in problem.reason
    assert len(problems) == 1  # not also reported as a wrong count


def test_two_touching_pieces_with_one_letter() -> None:
    problems = _problems(_toml("TTTTTT\n.T..T."))
    problem = _only(problems, "T")
    assert "wrong number of cells: 8" in problem.reason and "2 touching pieces" in problem.reason


def test_cells_not_connected() -> None:
    problems = _problems(_toml("LLL.\n...L"))
    problem = _only(problems, "L")
    assert "not connected" in problem.reason and "2 separate groups" in problem.reason


def test_not_connected_and_too_many_cells_reports_both() -> None:
    problems = _problems(_toml("LLL.L\n....L"))
    reasons = [p.reason for p in problems if p.letter == "L"]
    assert any("not connected" in r for r in reasons)
    assert any("wrong number of cells: 5" in r for r in reasons)


def test_cells_not_connected_in_3d() -> None:
    # a cube touching the others only at a corner (next layer up) is not connected
    problems = _problems(_toml("TTT.\n....", "....\n...T"))
    assert "not connected" in _only(problems, "T").reason
    # a cube two layers above its piece is not connected either
    problems = _problems(_toml("LLL\n...", "...\n...", "L..\n..."))
    assert "not connected" in _only(problems, "L").reason


def test_wrong_number_of_cells() -> None:
    problems = _problems(_toml("LLLL\nL..."))
    problem = _only(problems, "L")
    assert "wrong number of cells" in problem.reason and "5" in problem.reason


def test_not_congruent_names_the_shape_it_forms() -> None:
    problems = _problems(_toml("TTT\nT.."))  # an L drawn with T
    problem = _only(problems, "T")
    assert "not congruent to T" in problem.reason and "piece L" in problem.reason


def test_not_congruent_to_any_piece() -> None:
    problems = _problems(_toml("LL\nLL"))  # a square
    assert "not congruent to L" in _only(problems, "L").reason


def test_mirror_image_a_b_is_refused() -> None:
    # canonical B drawn with letter A: B's raised cube sits over the other end of the tromino
    problems = _problems(_toml(".A\nAA", "..\nA."))
    problem = _only(problems, "A")
    assert "mirror image" in problem.reason and "form B" in problem.reason
    problems = _problems(_toml(".B\nBB", ".B\n.."))
    problem = _only(problems, "B")
    assert "mirror image" in problem.reason and "form A" in problem.reason
    # the correct drawings are accepted
    assert parse_formation(_toml(".A\nAA", ".A\n.."), "ok").letters == ["A"]
    assert parse_formation(_toml(".B\nBB", "..\nB."), "ok").letters == ["B"]


def test_unstable_piece_on_table() -> None:
    # L on its short arm with the long arm raised: centre of mass beyond the one support cell
    problems = _problems(_toml("L..", "LLL"))
    problem = _only(problems, "L")
    assert "would not rest stably" in problem.reason and "centre of mass" in problem.reason


def test_unstable_piece_on_another_piece() -> None:
    # L in layer 2 touches V below in one cell only
    problems = _problems(_toml("V...\nVV..", "...L\n.LLL"))
    problem = _only(problems, "L")
    assert "would not rest stably" in problem.reason
    assert [p.letter for p in problems] == ["L"]


def test_floating_piece_has_no_support() -> None:
    problems = _problems(_toml("LLL..\nL....", "...VV\n...V."))
    problem = _only(problems, "V")
    assert "would not rest stably" in problem.reason and "no support" in problem.reason
    assert [p.letter for p in problems] == ["V"]


def test_piece_resting_on_others_is_accepted() -> None:
    formation = parse_formation(_toml("LLL\nL..", "TTT\n.T."), "stack")
    assert formation.letters == ["L", "T"]


def test_rows_of_different_length() -> None:
    problems = _problems(_toml("VV.\nV.", "...\n..."))
    problem = _only(problems, None)
    assert "layer 1 row 2" in problem.reason and "rows of different length" in problem.reason


def test_layers_of_different_size() -> None:
    problems = _problems(_toml("PP\nP.", "P..\n..."))
    problem = _only(problems, None)
    assert "layer 2" in problem.reason and "layers of different size" in problem.reason


def test_empty_formation() -> None:
    assert "empty formation" in _only(_problems(_toml("...\n...")), None).reason
    assert "empty formation" in _only(_problems('name = "e"\nlayers = []\n'), None).reason


def test_all_problems_of_a_file_are_reported() -> None:
    text = _toml(
        "VVLLLLX\nV...TTT\nZZ..AT.\n.ZZ.AA.",
        "....L..\n.......\n....A..\n.......",
        extra="speed = 3\ngap = 'x'",
    )
    problems = _problems(text)
    by_letter = {p.letter: p.reason for p in problems}
    general = [p.reason for p in problems if p.letter is None]
    assert len(general) == 2
    assert any("unknown key 'speed'" in r for r in general)
    assert any("'gap'" in r for r in general)
    assert "unknown letter" in by_letter["X"]
    assert "wrong number of cells" in by_letter["L"]
    assert "mirror image" in by_letter["A"]
    assert "T" not in by_letter and "V" not in by_letter and "Z" not in by_letter
    assert len(problems) == 5
    assert all(str(p).startswith("bad.toml: ") for p in problems)


def test_problem_str_formats() -> None:
    assert str(FormationProblem("f.toml", "L", "r")) == "f.toml: L: r"
    assert str(FormationProblem("f.toml", None, "r")) == "f.toml: r"
    error = FormationError([FormationProblem("a", None, "x"), FormationProblem("a", "B", "y")])
    assert str(error) == "a: x\na: B: y"
    assert isinstance(error, ValueError)


# --- files ---------------------------------------------------------------------------------


def test_check_formation_file(tmp_path: Path) -> None:
    good = tmp_path / "good.toml"
    good.write_text(DESIGN_EXAMPLE)
    assert check_formation(good) == []
    bad = tmp_path / "bad.toml"
    bad.write_text(_toml("LL\nLL"))
    problems = check_formation(bad)
    assert [p.file for p in problems] == [str(bad)] and problems[0].letter == "L"
    missing = check_formation(tmp_path / "missing.toml")
    assert len(missing) == 1 and "not found" in missing[0].reason
    assert "directory" in check_formation(tmp_path)[0].reason
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00name")
    assert "cannot read" in check_formation(binary)[0].reason


def test_a_byte_order_mark_is_read_past(tmp_path: Path) -> None:
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + DESIGN_EXAMPLE.encode())
    assert check_formation(path) == [] and load_formation(path).name == "three-a"


# --- fitting the cell ------------------------------------------------------------------------

WORKSPACE = ([-0.22, 0.28], [0.22, 0.62])


def test_a_formation_fits_the_workspace_at_its_centre() -> None:
    assert placement_problems(load_formation("seven-a"), 0.025, *WORKSPACE) == []


@pytest.mark.parametrize("extra", ["centre = [5.0, 5.0]", "centre = [0.21, 0.45]",
                                   "gap = 0.0025\ncentre = [0.17, 0.45]",
                                   "centre = [0.19, 0.45]\nyaw_deg = 90"])
def test_pieces_outside_the_workspace_are_named(extra: str) -> None:
    f = parse_formation(DESIGN_EXAMPLE.replace("layers", f"{extra}\nlayers"), "off.toml")
    problems = placement_problems(f, 0.025, *WORKSPACE)
    assert problems and all("cubes lie outside the workspace" in p.reason for p in problems)
    assert {p.letter for p in problems} <= {"V", "L", "T"}
    assert str(problems[0]).startswith(f"off.toml: {problems[0].letter}: ")


@pytest.mark.parametrize("gap", ["0.03", "1e308"])
def test_a_gap_beyond_a_tenth_of_the_cube_is_refused(gap: str) -> None:
    """The cell builds every piece on the pitch cube + gap: a 30 mm gap puts air inside each
    piece (vision took V for a tilted piece); 1e308 overflowed the placement and crashed."""
    f = parse_formation(DESIGN_EXAMPLE.replace("layers", f"gap = {gap}\nlayers"), "g.toml")
    (problem,) = placement_problems(f, 0.025, *WORKSPACE)
    assert str(problem) == (f"g.toml: 'gap' {float(gap):g} m is more than 0.1 of the cube "
                            "size (0.0025 m): the cubes of one piece would stand that far apart "
                            "too, with air between them")
    assert placement_problems(parse_formation(DESIGN_EXAMPLE.replace(
        "layers", "gap = 0.0025\nlayers"), "g.toml"), 0.025, *WORKSPACE) == []


def test_a_cube_size_other_than_the_cells_is_refused() -> None:
    f = parse_formation(DESIGN_EXAMPLE.replace("layers", "cube_size = 0.03\nlayers"), "c.toml")
    (problem,) = placement_problems(f, 0.025, *WORKSPACE)
    assert "cube_size 0.03 m differs from the cell's task.cube_size_m 0.025 m" in str(problem)


def test_load_by_name_and_by_path(tmp_path: Path) -> None:
    shipped = load_formation("three-a")
    assert shipped.source == "<shipped:three-a>"
    path = tmp_path / "mine.toml"
    path.write_text(DESIGN_EXAMPLE.replace('"three-a"', '"mine"'))
    assert load_formation(path).name == "mine"
    assert load_formation(str(path)).source == str(path)
    with pytest.raises(FormationError) as info:
        load_formation("no-such-formation")
    assert "seven-a" in str(info.value) and "three-a" in str(info.value)
    with pytest.raises(FormationError) as info:
        load_formation(str(tmp_path / "absent.toml"))
    assert "not found" in str(info.value)


def test_shipped_formations_load_with_right_counts() -> None:
    names = shipped_formation_names()
    for expected in ["three-a", "three-b", "three-c", "four-a", "four-b", "four-c"] + [
        f"seven-{c}" for c in "abcde"
    ]:
        assert expected in names
    counts = {"three": 3, "four": 4, "seven": 7}
    per_kind = {kind: 0 for kind in counts}
    for name in names:
        formation = load_formation(name)
        kind = name.split("-")[0]
        assert formation.name == name
        assert formation.description
        assert formation.n_pieces == counts[kind]
        assert sum(len(c) for c in formation.pieces.values()) == sum(
            PIECES[letter].n_cubes for letter in formation.letters
        )
        per_kind[kind] += 1
    assert per_kind["three"] >= 3 and per_kind["four"] >= 3 and per_kind["seven"] >= 5


def test_shipped_formations_are_varied() -> None:
    threes = {tuple(load_formation(f"three-{c}").letters) for c in "abc"}
    fours = {tuple(load_formation(f"four-{c}").letters) for c in "abc"}
    assert len(threes) == 3 and len(fours) == 3
    layouts = {tuple(load_formation(f"seven-{c}").layers) for c in "abcde"}
    assert len(layouts) == 5


def test_flat_seven_piece_formations() -> None:
    flat = 0
    for c in "abcde":
        formation = load_formation(f"seven-{c}")
        poses = {letter: rest_pose_of(letter, cells) for letter, cells in formation.pieces.items()}
        # flat = as many cells down as the flattest pose (L and Z also lie flat turned over)
        if all(
            pose is not None
            and pose.n_support_cells == flat_rest_pose(letter).n_support_cells
            and pose.height_cells == flat_rest_pose(letter).height_cells
            for letter, pose in poses.items()
        ) and all(cells[:, 2].min() == 0 for cells in formation.pieces.values()):
            flat += 1
            assert len(formation.layers) == 2
            footprint = np.concatenate(list(formation.pieces.values()))[:, :2]
            extent = footprint.max(axis=0) - footprint.min(axis=0) + 1
            assert extent[0] * extent[1] <= 30
    assert flat >= 4


def test_round_trip_toml(tmp_path: Path) -> None:
    originals = [load_formation(name) for name in shipped_formation_names()]
    originals.append(
        parse_formation(
            _toml(
                "PP\nP.",
                "P.\n..",
                extra='description = "say \\"hi\\"\\n\\ttab \\\\ ü"\ncube_size = 0.025\n'
                "centre = [0.1, -0.3]\nyaw_deg = 12.5\ngap = 0.0",
            ),
            "x",
        )
    )
    for original in originals:
        text = formation_to_toml(original)
        again = parse_formation(text, original.source)
        assert again.name == original.name and again.description == original.description
        assert again.layers == original.layers
        assert again.cube_size_m == original.cube_size_m
        assert again.centre_xy_m == original.centre_xy_m
        assert again.yaw_deg == original.yaw_deg and again.gap_m == original.gap_m
        assert list(again.pieces) == list(original.pieces)
        for letter in original.pieces:
            np.testing.assert_array_equal(again.pieces[letter], original.pieces[letter])
    assert originals[-1].description == 'say "hi"\n\ttab \\ ü'
    path = save_formation(originals[0], tmp_path / "saved.toml")
    assert load_formation(path).layers == originals[0].layers


# --- world placement -----------------------------------------------------------------------


def _direct_centres(
    formation: Formation, cube: float, centre: tuple[float, float], yaw: float, table_z: float
) -> dict[str, set[tuple[float, float, float]]]:
    """Cube centres computed straight from the grid, independently of the pose code."""
    pitch = cube + formation.gap_m
    every = np.concatenate(list(formation.pieces.values()))
    mid = pitch * (every[:, :2].min(axis=0) + every[:, :2].max(axis=0)) / 2
    c, s = math.cos(yaw), math.sin(yaw)
    out = {}
    for letter, cells in formation.pieces.items():
        points = set()
        for x, y, z in cells:
            dx, dy = pitch * x - mid[0], pitch * y - mid[1]
            points.add(
                (
                    round(centre[0] + c * dx - s * dy, 9),
                    round(centre[1] + s * dx + c * dy, 9),
                    round(table_z + cube / 2 + z * pitch, 9),
                )
            )
        out[letter] = points
    return out


@pytest.mark.parametrize("name", ["three-a", "four-c", "seven-a", "seven-e"])
@pytest.mark.parametrize("yaw", [0.0, 0.3, -2.0])
def test_cube_centres_agree_with_poses_and_grid(name: str, yaw: float) -> None:
    formation = load_formation(name)
    cube, centre, table_z = 0.025, (0.4, -0.1), 0.02
    poses = piece_poses_world(formation, cube, centre, yaw, table_z)
    centres = cube_centres_world(formation, cube, centre, yaw, table_z)
    direct = _direct_centres(formation, cube, centre, yaw, table_z)
    pitch = cube + formation.gap_m
    assert set(poses) == set(centres) == set(formation.pieces)
    for letter, (position, quat) in poses.items():
        assert position.shape == (3,) and quat.shape == (4,)
        assert np.linalg.norm(quat) == pytest.approx(1.0)
        rot = matrix_from_quaternion(quat)
        expected = position + (pitch * PIECES[letter].cells) @ rot.T
        np.testing.assert_allclose(centres[letter], expected, atol=1e-12)
        assert {tuple(round(float(v), 9) for v in p) for p in centres[letter]} == direct[letter]


def test_bottom_at_table_and_centre_at_target() -> None:
    formation = load_formation("seven-e")
    cube, table_z = 0.03, 0.75
    centres = cube_centres_world(formation, cube, (1.0, 2.0), 0.0, table_z)
    every = np.concatenate(list(centres.values()))
    assert every[:, 2].min() - cube / 2 == pytest.approx(table_z, abs=1e-12)
    np.testing.assert_allclose(
        (every[:, :2].min(axis=0) + every[:, :2].max(axis=0)) / 2, [1.0, 2.0], atol=1e-12
    )
    pitch = cube + formation.gap_m
    layers = np.round((every[:, 2] - table_z - cube / 2) / pitch, 9)
    assert set(layers) == {0.0, 1.0, 2.0}


def test_neighbouring_cubes_of_different_pieces_are_gap_apart() -> None:
    formation = load_formation("seven-a")
    cube = 0.025
    pitch = cube + formation.gap_m
    owner = {
        tuple(int(v) for v in c): letter
        for letter, cells in formation.pieces.items()
        for c in cells
    }
    expected_pairs = sum(
        1
        for (x, y, z), letter in owner.items()
        for step in ((1, 0, 0), (0, 1, 0), (0, 0, 1))
        if owner.get((x + step[0], y + step[1], z + step[2]), letter) != letter
    )
    assert expected_pairs > 10
    centres = cube_centres_world(formation, cube, (0.2, 0.1), 0.7)
    letters = list(centres)
    pairs = 0
    for i, a in enumerate(letters):
        for b in letters[i + 1 :]:
            distances = np.linalg.norm(centres[a][:, None, :] - centres[b][None, :, :], axis=2)
            # never closer than one pitch: faces never overlap
            assert distances.min() >= pitch - 1e-12
            touching = np.abs(distances - pitch) < 1e-12
            pairs += int(touching.sum())
            # face-to-face: centres one pitch apart leave exactly `gap` between the faces
            assert np.all(np.abs(distances[touching] - cube - formation.gap_m) < 1e-12)
    assert pairs == expected_pairs


def test_yaw_rotates_about_the_centre() -> None:
    formation = load_formation("four-b")
    centre = np.array([0.3, 0.2])
    base = cube_centres_world(formation, 0.025, centre, 0.0)
    turned = cube_centres_world(formation, 0.025, centre, math.pi / 3)
    c, s = math.cos(math.pi / 3), math.sin(math.pi / 3)
    rot = np.array([[c, -s], [s, c]])
    for letter in base:
        expected_xy = (base[letter][:, :2] - centre) @ rot.T + centre
        np.testing.assert_allclose(turned[letter][:, :2], expected_xy, atol=1e-12)
        np.testing.assert_allclose(turned[letter][:, 2], base[letter][:, 2], atol=1e-12)


def test_quaternion_matrix_round_trip() -> None:
    for rot in ROTATIONS:
        for yaw in (0.0, 0.4, 2.5, math.pi):
            c, s = math.cos(yaw), math.sin(yaw)
            full = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ rot
            quat = quaternion_xyzw_from_matrix(full)
            assert quat[3] >= 0 and np.linalg.norm(quat) == pytest.approx(1.0)
            np.testing.assert_allclose(matrix_from_quaternion(quat), full, atol=1e-12)


def test_letters_order_is_canonical() -> None:
    formation = load_formation("seven-b")
    assert formation.letters == list(LETTERS) == list(formation.pieces)
