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


def test_a_decision_whose_every_rollout_crashed_says_so(monkeypatch) -> None:
    # A rollout that raises inside the simulator came back as a refused one: when all did,
    # the scatter planner said "no strike found" and the push planner fell back, with no
    # trace of the crash. Now the decision raises, naming it.
    import pytest
    from test_planning_helpers import CFG, formation_cell, perceived

    from soma_bt.physics.params import nominal_params
    from soma_bt.planning.push import PushDecision, PushOptions, plan_fallback
    from soma_bt.planning.scatter import plan_scatter
    from soma_bt.planning.virtual_world import VirtualWorld
    from soma_bt.planning.workers import RolloutCrash, RolloutWorkers

    cell = formation_cell("three-a")
    scene, tcp = perceived(cell), cell.tcp_position()
    cell.close()

    def broken(self, *args, **kwargs):
        raise ZeroDivisionError("in the contact model")

    monkeypatch.setattr(VirtualWorld, "rollout", broken)
    monkeypatch.setattr(VirtualWorld, "rollout_push", broken)
    with RolloutWorkers(0) as pool, pytest.raises(RolloutCrash, match="in the contact model"):
        plan_scatter(scene, CFG, nominal_params(CFG), tcp, workers=pool)
    # (a clean push's own check runs in this process, where the error propagates as it is)
    with pytest.raises(RolloutCrash, match="rollouts of the decision raised"):
        plan_fallback(scene, CFG, tcp, nominal_params(CFG), PushOptions(workers=0),
                      PushDecision())
