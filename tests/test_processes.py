"""soma_bt's child processes do not run the caller's main script again (`soma_bt.processes`)."""

import subprocess
import sys
import textwrap
from pathlib import Path

SCRIPT = """
import multiprocessing
from pathlib import Path

from soma_bt.planning.workers import RolloutWorkers
from soma_bt.processes import main_script_hidden

# no `if __name__ == "__main__":` guard: every process that imports this file appends a line
with open({runs!r}, "a") as f:
    f.write("ran\\n")
pool = RolloutWorkers(2)
assert pool.fallback_reason is None, pool.fallback_reason
pool.close()
child = multiprocessing.get_context("spawn").Process(target=Path({touched!r}).touch)
with main_script_hidden():
    child.start()
child.join(60)
assert child.exitcode == 0, child.exitcode
"""


def test_workers_do_not_rerun_an_unguarded_main_script(tmp_path: Path) -> None:
    runs, touched = tmp_path / "runs.txt", tmp_path / "touched"
    script = tmp_path / "task.py"
    script.write_text(textwrap.dedent(SCRIPT.format(runs=str(runs), touched=str(touched))))
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=120, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert touched.exists(), "the spawn child did not run its target"
    assert runs.read_text().splitlines() == ["ran"], "a child process ran the script again"
