"""Formation files: parse, validate, save and place Soma-piece formations (README, File
formats).

A formation is a TOML file whose `layers` draw the pieces on a cube grid, bottom layer first.
Grid coordinates of a character: x = column index, y = n_rows - 1 - row index (the first line
is far from the robot, +y), z = layer index.
"""

from __future__ import annotations

import hashlib
import json
import math
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from soma_bt import tomlfiles
from soma_bt.soma.pieces import (
    LETTERS,
    PIECES,
    com_supported,
    congruence_key,
    find_placement,
    identify,
)
from soma_bt.transforms import matrix_from_quaternion, rot_z

DEFAULT_GAP_M = 0.0005
EMPTY = "."
_KNOWN_KEYS = ("name", "description", "cube_size", "centre", "yaw_deg", "gap", "layers")
_MIRROR_OF = MappingProxyType({"A": "B", "B": "A"})
_FACE_STEPS = np.array(
    [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)], dtype=int
)
_FACE_STEPS.setflags(write=False)


@dataclass
class FormationProblem:
    """One reason a formation is refused: the file, the piece letter (if any) and the reason."""

    file: str
    letter: str | None
    reason: str

    def __str__(self) -> str:
        if self.letter is None:
            return f"{self.file}: {self.reason}"
        return f"{self.file}: {self.letter}: {self.reason}"


class FormationError(ValueError):
    """A formation was refused; `.problems` lists every problem found."""

    def __init__(self, problems: Sequence[FormationProblem]) -> None:
        self.problems: list[FormationProblem] = list(problems)
        super().__init__("\n".join(str(problem) for problem in self.problems))


@dataclass
class Formation:
    """A validated formation: piece letter -> (n, 3) int grid cells, plus placement settings."""

    name: str
    description: str
    layers: list[str]
    pieces: dict[str, np.ndarray]
    cube_size_m: float | None = None
    centre_xy_m: tuple[float, float] | None = None
    yaw_deg: float = 0.0
    gap_m: float = DEFAULT_GAP_M
    source: str = "<generated>"

    @property
    def letters(self) -> list[str]:
        """The piece letters in this formation, in LETTERS order."""
        return [letter for letter in LETTERS if letter in self.pieces]

    @property
    def n_pieces(self) -> int:
        """The number of pieces in the formation."""
        return len(self.pieces)

    def digest(self) -> str:
        """A short hash of what a run sets up from this formation: every piece's cells, the
        cube size, centre, yaw and gap (not the name, description or file): two files that
        build the same table have the same digest."""
        what = {"pieces": {k: sorted(np.asarray(v).tolist())
                           for k, v in sorted(self.pieces.items())},
                "cube_size_m": self.cube_size_m, "centre_xy_m": self.centre_xy_m,
                "yaw_deg": float(self.yaw_deg), "gap_m": float(self.gap_m)}
        return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]


# --- layers and grid ------------------------------------------------------------------------


def normalise_layer(text: str) -> list[str]:
    """Return a layer's rows: leading/trailing blank lines, common indentation and trailing
    whitespace removed."""
    lines = [line.rstrip() for line in text.splitlines()]
    while lines and not lines[0]:
        lines.pop(0)
    while lines and not lines[-1]:
        lines.pop()
    return textwrap.dedent("\n".join(lines)).split("\n") if lines else []


def layers_from_cells(pieces: dict[str, np.ndarray]) -> list[str]:
    """Draw piece cells (letter -> (n, 3) int, non-negative) as normalised layer strings."""
    all_cells = np.concatenate([np.asarray(c, dtype=int) for c in pieces.values()])
    width, depth, height = (all_cells.max(axis=0) + 1).tolist()
    grid = np.full((height, depth, width), EMPTY)
    for letter, cells in pieces.items():
        for x, y, z in np.asarray(cells, dtype=int):
            grid[z, depth - 1 - y, x] = letter
    return ["\n".join("".join(row) for row in layer) for layer in grid]


def face_components(cells: np.ndarray) -> list[np.ndarray]:
    """Split cells into face-connected groups (3-D, 6-neighbourhood); returns (k, 3) int arrays."""
    remaining = {tuple(int(v) for v in c) for c in np.asarray(cells, dtype=int).reshape(-1, 3)}
    groups: list[np.ndarray] = []
    for start in sorted(remaining):
        if start not in remaining:
            continue
        remaining.discard(start)
        stack, group = [start], [start]
        while stack:
            current = np.array(stack.pop())
            for step in _FACE_STEPS:
                neighbour = tuple(int(v) for v in current + step)
                if neighbour in remaining:
                    remaining.discard(neighbour)
                    stack.append(neighbour)
                    group.append(neighbour)
        groups.append(np.array(sorted(group), dtype=int))
    return groups


def support_cells(pieces: dict[str, np.ndarray], letter: str) -> np.ndarray:
    """Return the cells of `letter` that carry it: those at z = 0 and those directly above a
    cell of another piece, (k, 3) int."""
    others = {
        tuple(int(v) for v in c)
        for other, cells in pieces.items()
        if other != letter
        for c in np.asarray(cells, dtype=int)
    }
    own = np.asarray(pieces[letter], dtype=int)
    keep = [c[2] == 0 or (int(c[0]), int(c[1]), int(c[2]) - 1) in others for c in own]
    return own[np.array(keep, dtype=bool)] if len(own) else own


# --- parsing and validation -----------------------------------------------------------------


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _finite(value: object) -> bool:
    """A number a float holds (an integer past 1e308 is none: TOML integers are unbounded)."""
    try:
        return _is_number(value) and math.isfinite(float(value))  # type: ignore[arg-type]
    except OverflowError:
        return False


def _quoted(value: object) -> str:
    """A value as a message quotes it: an integer past the float range by its size."""
    if _is_number(value) and not _finite(value) and isinstance(value, int):
        return f"an integer of {len(str(abs(value)))} digits"
    return repr(value)


def _check_settings(data: dict[str, Any], source: str) -> tuple[list[FormationProblem], dict]:
    """Check the scalar keys; returns the problems and the cleaned settings."""
    problems: list[FormationProblem] = []

    def bad(reason: str) -> None:
        problems.append(FormationProblem(source, None, reason))

    for key in data:
        if key not in _KNOWN_KEYS:
            bad(f"unknown key {key!r} (known: {', '.join(_KNOWN_KEYS)})")
    settings: dict[str, Any] = {
        "name": "",
        "description": "",
        "cube_size_m": None,
        "centre_xy_m": None,
        "yaw_deg": 0.0,
        "gap_m": DEFAULT_GAP_M,
    }
    if "name" not in data:
        bad("missing key 'name'")
    elif not isinstance(data["name"], str) or not data["name"].strip():
        bad("'name' must be a non-empty string")
    elif any(c in "/\\" or not c.isprintable() for c in data["name"]):
        bad(f"'name' {data['name']!r} must not hold '/', '\\' or control characters (it "
            "names the run's files)")
    else:
        settings["name"] = data["name"]
    if "description" in data:
        if isinstance(data["description"], str):
            settings["description"] = data["description"]
        else:
            bad("'description' must be a string")
    if "cube_size" in data:
        value = data["cube_size"]
        if not _finite(value) or value <= 0:
            bad(f"'cube_size' must be a positive number of metres, got {_quoted(value)}")
        else:
            settings["cube_size_m"] = float(value)
    if "centre" in data:
        value = data["centre"]
        if (
            not isinstance(value, list)
            or len(value) != 2
            or not all(_finite(v) for v in value)
        ):
            bad(f"'centre' must be [x, y] in metres, got {_quoted(value)}")
        else:
            settings["centre_xy_m"] = (float(value[0]), float(value[1]))
    if "yaw_deg" in data:
        value = data["yaw_deg"]
        if not _finite(value):
            bad(f"'yaw_deg' must be a number of degrees, got {_quoted(value)}")
        else:
            settings["yaw_deg"] = float(value)
    if "gap" in data:
        value = data["gap"]
        if not _finite(value) or value < 0:
            bad(f"'gap' must be a non-negative number of metres, got {_quoted(value)}")
        else:
            settings["gap_m"] = float(value)
    return problems, settings


def _read_grid(
    layers_value: object, source: str
) -> tuple[list[FormationProblem], list[list[str]], dict[str, list[tuple[int, int, int]]] | None]:
    """Check the layers' characters and shape; returns problems, the normalised rows per layer,
    and letter -> cells (None when the grid shape is inconsistent, so cells are undefined)."""
    problems: list[FormationProblem] = []
    if not isinstance(layers_value, list) or not all(isinstance(v, str) for v in layers_value):
        problems.append(FormationProblem(source, None, "'layers' must be a list of strings"))
        return problems, [], None
    if not layers_value:
        problems.append(FormationProblem(source, None, "empty formation: 'layers' is empty"))
        return problems, [], None
    layers = [normalise_layer(text) for text in layers_value]
    shape_ok = True
    unknown: dict[str, list[str]] = {}
    for z, rows in enumerate(layers, start=1):
        if not rows:
            problems.append(FormationProblem(source, None, f"layer {z} is empty (no rows)"))
            shape_ok = False
            continue
        indents = [row[: len(row) - len(row.lstrip())] for row in rows]
        if any("\t" in indent for indent in indents):
            # common indentation made of tabs on some rows and spaces on others is not common
            tabbed = [str(r) for r, indent in enumerate(indents, start=1) if "\t" in indent]
            problems.append(FormationProblem(
                source, None, f"layer {z}: indentation mixes tabs and spaces (a tab before "
                              f"row{'s' if len(tabbed) > 1 else ''} {', '.join(tabbed)}): "
                              "indent every row the same way"))
            shape_ok = False
            continue
        width = len(rows[0])
        for r, row in enumerate(rows, start=1):
            if len(row) != width:
                problems.append(
                    FormationProblem(
                        source,
                        None,
                        f"layer {z} row {r} has {len(row)} cells, row 1 has {width} "
                        "(rows of different length)",
                    )
                )
                shape_ok = False
            for c, char in enumerate(row, start=1):
                if char != EMPTY and char not in PIECES:
                    unknown.setdefault(char, []).append(f"layer {z} row {r} column {c}")
    for char, places in unknown.items():
        where = places[0] + (f" and {len(places) - 1} more" if len(places) > 1 else "")
        if char.isspace():
            problems.append(
                FormationProblem(
                    source, None, f"space inside a row at {where} (use '.' for an empty cell)"
                )
            )
        else:
            problems.append(
                FormationProblem(
                    source,
                    char,
                    f"unknown letter at {where} (pieces are {' '.join(LETTERS)}, "
                    "upper case; '.' is empty)",
                )
            )
    sizes = [(len(rows), len(rows[0]) if rows else 0) for rows in layers]
    for z, size in enumerate(sizes[1:], start=2):
        if size != sizes[0] and layers[z - 1]:
            problems.append(
                FormationProblem(
                    source,
                    None,
                    f"layer {z} is {size[0]} rows x {size[1]} columns but layer 1 is "
                    f"{sizes[0][0]} x {sizes[0][1]} (layers of different size)",
                )
            )
            shape_ok = False
    if not shape_ok:
        return problems, layers, None
    n_rows = len(layers[0])
    cells: dict[str, list[tuple[int, int, int]]] = {}
    for z, rows in enumerate(layers):
        for r, row in enumerate(rows):
            for x, char in enumerate(row):
                if char in PIECES:
                    cells.setdefault(char, []).append((x, n_rows - 1 - r, z))
    return problems, layers, cells


def _check_piece_shape(letter: str, cells: np.ndarray, source: str) -> list[FormationProblem]:
    """Check one letter's cells form exactly that piece; returns the problems found."""
    problems: list[FormationProblem] = []
    n_expected = PIECES[letter].n_cubes
    groups = face_components(cells)
    if len(groups) > 1:
        sizes = [len(g) for g in groups]
        all_piece_sized = all(size == n_expected for size in sizes)
        if all_piece_sized and len({congruence_key(g) for g in groups}) == 1:
            count = "two" if len(groups) == 2 else str(len(groups))
            problems.append(
                FormationProblem(
                    source,
                    letter,
                    f"letter used for {count} pieces ({len(groups)} separate groups of "
                    f"{n_expected} cells; each piece has one letter)",
                )
            )
            return problems
        problems.append(
            FormationProblem(
                source,
                letter,
                f"cells not connected: {len(groups)} separate groups of "
                f"{'/'.join(str(s) for s in sizes)} cells",
            )
        )
    if len(cells) != n_expected:
        hint = ""
        if len(groups) == 1 and len(cells) % n_expected == 0:
            hint = f" (letter used for {len(cells) // n_expected} touching pieces?)"
        problems.append(
            FormationProblem(
                source,
                letter,
                f"wrong number of cells: {len(cells)}, piece {letter} has {n_expected}{hint}",
            )
        )
    if problems:
        return problems
    if find_placement(letter, cells) is None:
        actual = identify(cells)
        if actual is not None and _MIRROR_OF.get(letter) == actual:
            reason = (
                f"cells form {actual}, the mirror image of {letter}: not congruent to {letter} "
                f"by a proper rotation ({letter} and {actual} are mirror images of each other)"
            )
        elif actual is not None:
            reason = f"cells not congruent to {letter}: they form piece {actual}"
        else:
            reason = f"cells not congruent to {letter} by any proper rotation"
        problems.append(FormationProblem(source, letter, reason))
    return problems


def validate_pieces(pieces: dict[str, np.ndarray], source: str) -> list[FormationProblem]:
    """Check every piece's cells: connected, right count, congruent, resting stably."""
    problems: list[FormationProblem] = []
    if not pieces:
        return [FormationProblem(source, None, "empty formation: no piece cells in 'layers'")]
    for letter in LETTERS:
        if letter not in pieces:
            continue
        cells = np.asarray(pieces[letter], dtype=int)
        shape_problems = _check_piece_shape(letter, cells, source)
        problems.extend(shape_problems)
        if shape_problems:
            continue
        support = support_cells(pieces, letter)
        if not com_supported(cells, support):
            centre = cells[:, :2].mean(axis=0)
            where = (
                "it has no support (no cell on the table or on another piece)"
                if len(support) == 0
                else f"centre of mass ({centre[0]:g}, {centre[1]:g}) is outside its support "
                f"({len(support)} supporting cells)"
            )
            problems.append(FormationProblem(source, letter, f"would not rest stably: {where}"))
    return problems


def parse_formation(text: str, source: str) -> Formation:
    """Parse and validate formation TOML; returns the Formation or raises FormationError
    listing every problem found."""
    try:
        data = tomlfiles.parse(text)
    except tomlfiles.TomlFileError as exc:
        raise FormationError([FormationProblem(source, None, str(exc))]) from exc
    problems, settings = _check_settings(data, source)
    if "layers" not in data:
        problems.append(FormationProblem(source, None, "missing key 'layers'"))
        raise FormationError(problems)
    grid_problems, layers, cells = _read_grid(data["layers"], source)
    problems.extend(grid_problems)
    pieces: dict[str, np.ndarray] = {}
    if cells is not None:
        pieces = {
            letter: np.array(sorted(cells[letter]), dtype=int)
            for letter in LETTERS
            if letter in cells
        }
        problems.extend(validate_pieces(pieces, source))
    if problems:
        raise FormationError(problems)
    return Formation(
        name=settings["name"],
        description=settings["description"],
        layers=["\n".join(rows) for rows in layers],
        pieces=pieces,
        cube_size_m=settings["cube_size_m"],
        centre_xy_m=settings["centre_xy_m"],
        yaw_deg=settings["yaw_deg"],
        gap_m=settings["gap_m"],
        source=source,
    )


# --- files ----------------------------------------------------------------------------------


def _read_text(path: Path, source: str) -> str:
    """Read a formation file, turning OS and encoding errors into FormationError."""
    try:
        return tomlfiles.read_text(path)
    except tomlfiles.TomlFileError as exc:
        raise FormationError([FormationProblem(source, None, str(exc))]) from exc


def check_formation(path: str | Path) -> list[FormationProblem]:
    """Validate a formation file; returns its problems (empty when it is valid)."""
    source = str(path)
    try:
        parse_formation(_read_text(Path(path), source), source)
    except FormationError as exc:
        return exc.problems
    return []


def _shipped_folder() -> Traversable:
    """Return the folder of shipped formation files (package data of soma_bt.soma)."""
    return resources.files("soma_bt.soma").joinpath("formations")


def shipped_formation_names() -> list[str]:
    """Return the names of the formations shipped with soma_bt, sorted."""
    folder = _shipped_folder()
    return sorted(
        entry.name[: -len(".toml")]
        for entry in folder.iterdir()
        if entry.name.endswith(".toml") and entry.is_file()
    )


def load_formation(name_or_path: str | Path) -> Formation:
    """Load a shipped formation by name, or a formation file by path; raises FormationError.

    A str without a path separator and without a `.toml` suffix is a shipped name.
    """
    if isinstance(name_or_path, str) and not _looks_like_path(name_or_path):
        entry = _shipped_folder().joinpath(f"{name_or_path}.toml")
        source = f"<shipped:{name_or_path}>"
        if not entry.is_file():
            names = ", ".join(shipped_formation_names())
            raise FormationError(
                [FormationProblem(source, None, f"no shipped formation of that name ({names})")]
            )
        return parse_formation(entry.read_text(encoding="utf-8"), source)
    path = Path(name_or_path)
    return parse_formation(_read_text(path, str(path)), str(path))


def _looks_like_path(text: str) -> bool:
    return "/" in text or "\\" in text or text.endswith(".toml")


def _toml_string(text: str) -> str:
    """Return `text` as a TOML basic string literal."""
    out = ['"']
    for char in text:
        if char == '"':
            out.append('\\"')
        elif char == "\\":
            out.append("\\\\")
        elif char == "\n":
            out.append("\\n")
        elif char == "\t":
            out.append("\\t")
        elif ord(char) < 0x20 or ord(char) == 0x7F:
            out.append(f"\\u{ord(char):04x}")
        else:
            out.append(char)
    out.append('"')
    return "".join(out)


def formation_to_toml(formation: Formation) -> str:
    """Return the formation as TOML text that parse_formation reads back to the same formation."""
    lines = [f"name = {_toml_string(formation.name)}"]
    if formation.description:
        lines.append(f"description = {_toml_string(formation.description)}")
    if formation.cube_size_m is not None:
        lines.append(f"cube_size = {float(formation.cube_size_m)!r}")
    if formation.centre_xy_m is not None:
        x, y = formation.centre_xy_m
        lines.append(f"centre = [{float(x)!r}, {float(y)!r}]")
    lines.append(f"yaw_deg = {float(formation.yaw_deg)!r}")
    lines.append(f"gap = {float(formation.gap_m)!r}")
    layer_texts = [f'"""\n{layer}\n"""' for layer in formation.layers]
    lines.append("layers = [" + ", ".join(layer_texts) + "]")
    return "\n".join(lines) + "\n"


def save_formation(formation: Formation, path: str | Path) -> Path:
    """Write the formation as TOML to `path`; returns the path written."""
    target = Path(path)
    target.write_text(formation_to_toml(formation), encoding="utf-8")
    return target


# --- world placement ------------------------------------------------------------------------


MAX_GAP_FRACTION = 0.1
"""The largest `gap` as a share of the cube size. The cell builds each piece on the pitch
cube + gap (the play between neighbouring pieces' cubes), so its own cubes stand that far apart
too: at 30 mm on 25 mm cubes, vision took V for a tilted piece. The shipped and random
formations use 0.5 mm (2 %)."""


def placement_problems(formation: Formation, cube_size_m: float,
                       workspace_min_xy_m: Sequence[float],
                       workspace_max_xy_m: Sequence[float]) -> list[FormationProblem]:
    """Check a formation against the cell it is set up in: its cube size is the cell's, its
    gap at most MAX_GAP_FRACTION of it, and every cube, at the formation's centre (default the
    workspace centre) and yaw, lies inside the workspace. Returns one problem per piece that
    does not."""
    source = formation.source
    if formation.cube_size_m is not None and abs(formation.cube_size_m - cube_size_m) > 1e-9:
        return [FormationProblem(source, None, f"cube_size {formation.cube_size_m:g} m differs "
                                               f"from the cell's task.cube_size_m "
                                               f"{cube_size_m:g} m")]
    if formation.gap_m > MAX_GAP_FRACTION * cube_size_m:
        return [FormationProblem(source, None, f"'gap' {formation.gap_m:g} m is more than "
                                               f"{MAX_GAP_FRACTION:g} of the cube size "
                                               f"({MAX_GAP_FRACTION * cube_size_m:g} m): the "
                                               "cubes of one piece would stand that far apart "
                                               "too, with air between them")]
    lo = np.asarray(workspace_min_xy_m, dtype=float)
    hi = np.asarray(workspace_max_xy_m, dtype=float)
    centre = formation.centre_xy_m or tuple((lo + hi) / 2.0)
    yaw = math.radians(formation.yaw_deg)
    # a cube's footprint is its square turned by the yaw: half its bounding box
    half = cube_size_m / 2.0 * (abs(math.cos(yaw)) + abs(math.sin(yaw)))
    problems = []
    for letter, cubes in cube_centres_world(formation, cube_size_m, centre, yaw).items():
        xy = cubes[:, :2]
        outside = int(np.sum(np.any((xy - half < lo - 1e-9) | (xy + half > hi + 1e-9), axis=1)))
        if outside:
            problems.append(FormationProblem(
                source, letter, f"{outside} of its {len(xy)} cubes lie outside the workspace "
                                f"[{lo[0]:g}, {lo[1]:g}]..[{hi[0]:g}, {hi[1]:g}] m (formation "
                                f"centre [{centre[0]:g}, {centre[1]:g}] m, yaw "
                                f"{formation.yaw_deg:g} deg)"))
    return problems


def quaternion_xyzw_from_matrix(rot: np.ndarray) -> np.ndarray:
    """Return the unit quaternion (x, y, z, w), w >= 0, of a 3x3 rotation matrix.

    Not `transforms.quaternion_from_matrix`: it orders the terms of one branch otherwise, so
    some poses differ in the last bit, and the formations' pieces are placed with these."""
    m = np.asarray(rot, dtype=float)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    elif m[0, 0] >= m[1, 1] and m[0, 0] >= m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] >= m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    quat = np.array(q, dtype=float)
    quat /= np.linalg.norm(quat)
    return -quat if quat[3] < 0 else quat


def piece_poses_world(
    formation: Formation,
    cube_size_m: float,
    centre_xy_m: Sequence[float],
    yaw_rad: float,
    table_z_m: float = 0.0,
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Return letter -> (position (3,), quaternion xyzw (4,)) of each piece's canonical frame.

    Cubes sit on a grid of pitch p = cube_size + gap: cell (x, y, z) has its centre at p*(x, y)
    in the formation frame and at height table_z + cube_size/2 + z*p; the xy bounding-box
    centre of the occupied cells goes to `centre_xy_m` and the formation is turned by `yaw_rad`
    about the vertical through it. A body with this pose puts its cube k at
    position + R(quat) @ (p * PIECES[letter].cells[k]).
    """
    pitch = float(cube_size_m) + float(formation.gap_m)
    all_cells = np.concatenate(list(formation.pieces.values())).astype(float)
    bbox_centre = pitch * (all_cells[:, :2].min(axis=0) + all_cells[:, :2].max(axis=0)) / 2.0
    yaw = rot_z(float(yaw_rad))
    origin = np.array(
        [
            *(np.asarray(centre_xy_m, dtype=float) - yaw[:2, :2] @ bbox_centre),
            float(table_z_m) + float(cube_size_m) / 2.0,
        ]
    )
    poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for letter in formation.letters:
        placement = find_placement(letter, formation.pieces[letter])
        if placement is None:
            raise FormationError(
                [FormationProblem(formation.source, letter, "cells not congruent to the piece")]
            )
        rot, translation = placement
        position = origin + yaw @ (pitch * translation.astype(float))
        poses[letter] = (position, quaternion_xyzw_from_matrix(yaw @ rot))
    return poses


def cube_centres_world(
    formation: Formation,
    cube_size_m: float,
    centre_xy_m: Sequence[float],
    yaw_rad: float,
    table_z_m: float = 0.0,
) -> dict[str, np.ndarray]:
    """Return letter -> (n, 3) world cube centres (m), in canonical cell order, computed from
    piece_poses_world as position + R(quat) @ (p * cells[k])."""
    pitch = float(cube_size_m) + float(formation.gap_m)
    poses = piece_poses_world(formation, cube_size_m, centre_xy_m, yaw_rad, table_z_m)
    centres: dict[str, np.ndarray] = {}
    for letter, (position, quat) in poses.items():
        rot = matrix_from_quaternion(quat)
        centres[letter] = position + (pitch * PIECES[letter].cells.astype(float)) @ rot.T
    return centres
