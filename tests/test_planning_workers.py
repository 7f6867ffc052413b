"""The rollout pool (`soma_bt.planning.workers`): a pool closed while its workers are still
rolling jobs out (the run that owns it stopped on Ctrl-C) ends them quietly."""

import subprocess
import sys
import textwrap
from pathlib import Path

SCRIPT = """
import os
import signal
import threading

from soma_bt.cell.config import CellConfig
from soma_bt.cell.sim.cell import SimCell
from soma_bt.physics.params import nominal_params
from soma_bt.planning.scatter import strike_candidates
from soma_bt.planning.virtual_world import VirtualWorld, perceived_pieces
from soma_bt.planning.workers import RolloutJob, RolloutWorkers
from soma_bt.soma.formation import load_formation
from soma_bt.vision.scene import perceive

if __name__ == "__main__":
    cfg = CellConfig()
    cell = SimCell(cfg, load_formation("three-a"), seed=0)
    scene = perceive(cell.capture(), cfg)
    vw = VirtualWorld.from_pieces(perceived_pieces(scene), cfg, nominal_params(cfg),
                                  cell.tcp_position())
    cell.close()
    cands = strike_candidates(vw.start_pieces, cfg, vw)
    jobs = [RolloutJob(vw.spec, c.strike(v)) for c in cands for v in (0.5, 0.7, 0.9)] * 4
    pool = RolloutWorkers(2)
    assert pool.fallback_reason is None, pool.fallback_reason
    pool.run(jobs[:2])                          # both workers up and holding the world
    threading.Timer(0.4, os.kill, (os.getpid(), signal.SIGINT)).start()
    try:
        pool.run(jobs)
        raise SystemExit("the rollouts ended before the interrupt")
    except KeyboardInterrupt:
        pool.close()                            # the workers are mid-rollout
    vw.close()
    print("closed")
"""


def test_a_pool_closed_mid_rollout_ends_its_workers_without_a_traceback(tmp_path: Path) -> None:
    script = tmp_path / "interrupted.py"
    script.write_text(textwrap.dedent(SCRIPT))
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=120, cwd=tmp_path)
    assert done.returncode == 0 and "closed" in done.stdout, done.stdout + done.stderr
    assert "Traceback" not in done.stderr, done.stderr
