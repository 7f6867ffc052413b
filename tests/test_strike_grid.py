"""benchmarks/strike_grid.py (a diagnostic): a cell file's physics reach the grid's virtual
world, and a bad cell file is refused before anything runs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).parents[1] / "benchmarks" / "strike_grid.py"
# One strike direction at one speed on three-a: two strike lines, two rollouts, seconds.
TINY = ["--formations", "three-a", "--directions", "1", "--speeds", "0.6", "--no-plan",
        "--workers", "1"]


def grid_line(*args: str) -> str:
    out = subprocess.run([sys.executable, str(SCRIPT), *TINY, *args], capture_output=True,
                         text=True, check=True).stdout
    return next(line for line in out.splitlines() if line.startswith("three-a (3 pieces):"))


def test_a_cell_files_physics_are_the_grids(tmp_path: Path) -> None:
    """On a slicker table with bouncier pieces one of the same two strikes throws a piece out of
    the workspace (both did on the former, narrower one); on the built-in cell's physics
    neither does."""
    slick = tmp_path / "slick.toml"
    slick.write_text("[physics]\nfriction_piece_table = 0.15\nfriction_piece_piece = 0.15\n"
                     "restitution_piece_piece = 0.8\nrestitution_piece_gripper = 0.8\n")
    default = grid_line()
    assert "2 rollouts" in default and "lost" not in default.split("; ")[1]
    slick_line = grid_line("--cell", str(slick))
    assert "isolated {3: 1, lost: 1}" in slick_line
    # the strikes that lose a piece, counted as if the workspace were unbounded
    assert "lost ones counted as apart: best 3, all 3 apart 1" in slick_line


def test_a_bad_cell_file_is_refused_naming_the_file_and_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[physics]\nfriction_piece_table = 5\n")
    proc = subprocess.run([sys.executable, str(SCRIPT), *TINY, "--cell", str(bad)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert f"{bad}: physics.friction_piece_table: must be <= 2.0, got 5" in proc.stderr
    assert "three-a" not in proc.stdout        # nothing ran
