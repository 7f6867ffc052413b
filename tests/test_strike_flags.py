"""benchmarks/strike_flags.py (a diagnostic): a campaign row's strike planned again from the
same look, beside what the run's strike did (with scatter_misses.plan_again, which it shares)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parents[1]
SCRIPT = ROOT / "benchmarks" / "strike_flags.py"


def test_a_rows_strike_is_planned_again_and_set_beside_its_outcome(tmp_path: Path) -> None:
    """One hybrid row of seven-a at gap 0 (the committed campaign's, its outcome edited to a
    lost V and 5 pushes): the strike is planned again (a flag and a rest inside the edge), and
    the report takes the loss and the pushes from the row, not from a run."""
    row = next(r for r in map(json.loads, (ROOT / "docs/results/results.jsonl").open())
               if r["key"] == "hybrid|seven-a|0|0")
    row.update(lost=["V"], counts={**row["counts"], "pushes": 5})
    (tmp_path / "results.jsonl").write_text(json.dumps(row) + "\n")
    out = subprocess.run([sys.executable, str(SCRIPT), "--results", str(tmp_path)],
                         capture_output=True, text=True, check=True, cwd=ROOT).stdout
    line = next(ln for ln in out.splitlines() if ln.startswith("hybrid|seven-a|0|0: "))
    assert line.split(": ", 1)[1].startswith(("safe, ", "risky (")), out
    inside_cm = float(line.split("nearest predicted rest ")[1].split(" cm")[0])
    assert 0.0 < inside_cm < 30.0, out
    assert line.endswith("the cell lost V, 5 pushes"), out
    assert "gap 0: 1 strikes" in out
    assert "strikes that lost a piece rank [1]" in out
