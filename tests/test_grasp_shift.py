"""benchmarks/grasp_shift.py (a diagnostic): each pick of a run is measured between its command
and the fingers' closing, from the simulator's true state."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).parents[1] / "benchmarks" / "grasp_shift.py"


def test_every_pick_of_a_run_is_measured() -> None:
    """hybrid on three-a picks its three pieces: three lines, each a move of a millimetre or
    two at most (a grasp that threw the piece would show here) and finite distances to the
    pieces still on the table; the last pick has none left beside it."""
    out = subprocess.run([sys.executable, str(SCRIPT), "--formations", "three-a"],
                         capture_output=True, text=True, check=True).stdout
    lines = [ln for ln in out.splitlines() if ln.startswith("hybrid three-a seed 0 gap 0: ")]
    assert len(lines) == 3, out
    moves = [float(ln.split(" moved ")[1].split(" mm")[0]) for ln in lines]
    assert all(0.0 <= m < 3.0 for m in moves), out
    assert lines[-1].endswith("nearest    inf ->    inf mm"), out
    assert all("inf" not in ln for ln in lines[:2]), out
    assert "3 picks: move median" in out
