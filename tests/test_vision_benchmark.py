"""benchmarks/vision.py (issue #3's measurement): a cell file's workspace is where its
scattered scenes spread, and a bad cell file is refused before anything renders."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parents[1]
SCRIPT = ROOT / "benchmarks" / "vision.py"
SMALL = ["--scenes", "12", "--no-noise"]   # 6 scattered scenes of 3 and 4 pieces, seconds


def spread(*args: str) -> tuple[float, float, float, float]:
    """(x lo, x hi, y lo, y hi) of the true piece centres the benchmark printed."""
    out = subprocess.run([sys.executable, str(SCRIPT), *SMALL, *args], capture_output=True,
                         text=True, check=True).stdout
    assert "clean all" in out
    m = re.search(r"piece centres over x \[(\S+), (\S+)\] m, y \[(\S+), (\S+)\] m", out)
    assert m, out
    return tuple(float(v) for v in m.groups())


def test_scenes_spread_over_the_cell_files_workspace() -> None:
    """On the built-in workspace (x within +-0.29 m) every centre stays 3 cm inside it, and
    past the former one's edge (x +-0.22 m); on that former cell's file the same seeds stay 3
    cm inside its narrower workspace."""
    from soma_bt.bench.campaign import LEGACY_CELL

    x_lo, x_hi, y_lo, y_hi = spread()
    assert max(-x_lo, x_hi) > 0.22
    assert -0.26 <= x_lo and x_hi <= 0.26 and 0.275 <= y_lo and y_hi <= 0.625
    x_lo, x_hi, y_lo, y_hi = spread("--cell", str(ROOT / LEGACY_CELL))
    assert -0.19 <= x_lo and x_hi <= 0.19 and 0.31 <= y_lo and y_hi <= 0.59


def test_a_bad_cell_file_is_refused_naming_the_file_and_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[workspace]\nmin_m = [0.3, 0.245]\n")
    proc = subprocess.run([sys.executable, str(SCRIPT), *SMALL, "--cell", str(bad)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert str(bad) in proc.stderr and "workspace" in proc.stderr
    assert "scenes" not in proc.stdout         # nothing rendered
