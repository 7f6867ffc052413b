"""Telemetry: the .rrd of a run holds one tree row per tick and the expected entities; the
summary has the contract's fields."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import rerun.chunk as rrc
from test_behaviours_fakes import (  # noqa: F401 - fixture
    THREE_CLUSTERED,
    FakeCell,
    clean_blackboard,
    install_fakes,
    perceive_positions,
)
from test_recording_helpers import log_texts, rows_per_entity

from soma_bt.behaviours.context import Event, RunStats
from soma_bt.cell.config import CellConfig
from soma_bt.run import RunOptions, run
from soma_bt.telemetry.recording import Recorder
from soma_bt.telemetry.summary import RunRecord, build_summary, write_summary


@pytest.fixture(autouse=True)
def rerun_on(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("RERUN", raising=False)


def test_run_recording_has_every_tick_and_the_entities(monkeypatch: pytest.MonkeyPatch,
                                                       tmp_path: Path) -> None:
    cell = FakeCell(THREE_CLUSTERED)
    install_fakes(monkeypatch, cell)
    rrd = tmp_path / "run.rrd"
    result = run(RunOptions(tree="hybrid", formation="three-a", recording=rrd, progress=False),
                 cell_factory=lambda inputs: cell)
    assert result.status == "SUCCESS"
    rows = rows_per_entity(rrd)
    ticks = result.summary["counts"]["ticks"]
    assert rows["/tree"] == ticks and rows["/tree/running"] == ticks
    for entity in ("/blackboard", "/camera/rgb", "/camera/depth", "/camera/segmentation",
                   "/camera/rgb/contours", "/camera/rgb/clusters", "/world/camera",
                   "/world/pieces/perceived", "/world/scatter/strike", "/world/scatter/predicted",
                   "/world/pick/grasp", "/world/tcp", "/world/tcp/path", "/stats/counts/picks",
                   "/stats/times/robot_s", "/log", "/world/table", "/world/workspace"):
        assert entity in rows, entity
    reader = rrc.RrdReader(rrd)
    assert reader.blueprints(), "the default blueprint is in the file"


def test_recorder_logs_true_blocks_and_errors(tmp_path: Path) -> None:
    cfg = CellConfig()
    rec = Recorder(tmp_path / "r.rrd", cfg)
    rec.set_time(1, 0.5)
    rec.log_blocks("true", [{"piece": "L", "quaternion": [0, 0, 0, 1],
                             "cubes": [[0.0, 0.4, 0.0125], [0.025, 0.4, 0.0125]]}])
    rec.text("something broke", "ERROR")
    rec.log_stats(RunStats(picks=2), robot_s=3.0)
    rec.close()
    rows = rows_per_entity(tmp_path / "r.rrd")
    assert rows["/world/pieces/true"] == 1 and rows["/log"] == 1
    assert "/stats/counts/picks" in rows


def test_recorder_warns_of_pieces_whose_pose_explains_too_little(tmp_path: Path) -> None:
    scene = perceive_positions({"T": np.array([0.0, 0.4, 0.0125]),
                                "V": np.array([0.2, 0.4, 0.0125])})
    scene.pieces[0].explained = 0.22
    scene.pieces[1].explained = 0.31
    scene.pieces[1].tilted_pose = SimpleNamespace(explained=0.97)    # vision fitted it freely
    assert scene.tilted == ["T", "V"]
    rec = Recorder(tmp_path / "r.rrd", CellConfig())
    rec.set_time(1, 0.5)
    rec.log_scene(scene)
    rec.close()
    texts = log_texts(tmp_path / "r.rrd")
    assert [t for t in texts if t.startswith("vision:")] == [
        "vision: T lies on no face (standing on an edge or leaning): its face-lying pose "
        "explains 22 % of its depth; no free pose explains it: it may be a cube off",
        "vision: V lies on no face (standing on an edge or leaning): its face-lying pose "
        "explains 31 % of its depth; fitted on its edges, its free pose explains 97 %"]


def test_recorder_logs_a_leafs_note(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "r.rrd", CellConfig())
    rec.set_time(1, 0.5)
    rec.on_event(Event("note", "hybrid.PlanTiltedPush_947bc8e0-f075-4e1d-bd80-f3d4108969f3",
                       "T is tilted: picking it as it lies"))
    rec.close()
    assert "PlanTiltedPush: T is tilted: picking it as it lies" in log_texts(tmp_path / "r.rrd")


def test_summary_has_the_contract_fields(tmp_path: Path) -> None:
    record = RunRecord(tree="hybrid", backend="sim", formation="three-a", seed=0,
                       initial=[{"piece": "V", "quaternion": [0, 0, 0, 1], "cubes": [[0, 0, 0]]}],
                       status="SUCCESS", recording="logs/x.rrd")
    stats = RunStats(scatters=1, pushes=2, picks=3, perceptions=4, ticks=50,
                     perception_s=0.5, planning_s=0.7, pick_place_robot_s=4.0)
    summary = build_summary(record, CellConfig(), stats, robot_s=10.0)
    assert list(summary)[:3] == ["schema", "tree", "backend"]
    for key in ("schema", "tree", "backend", "formation", "seed", "status", "cube_size",
                "clearance", "workspace", "counts", "times", "initial", "picks", "final",
                "lost", "error", "recording"):
        assert key in summary, key
    assert "after_scatter" not in summary
    assert summary["counts"] == {"scatters": 1, "pushes": 2, "picks": 3, "perceptions": 4,
                                 "ticks": 50}
    times = summary["times"]
    assert times["robot_s"] == 10.0 and times["compute_s"] == pytest.approx(1.2)
    assert times["singulation_s"] == pytest.approx(6.0 + 1.2)
    assert times["total_s"] == pytest.approx(11.2)
    record.after_scatter = []
    path = write_summary(tmp_path / "s.json", build_summary(record, CellConfig(), stats, 1.0))
    assert '"after_scatter"' in path.read_text() and np.isfinite(times["total_s"])


def test_two_runs_writing_one_summary_path_at_once_each_leave_a_whole_file(tmp_path) -> None:
    # Two runs given the same --summary used to share one temporary file: one run's rename
    # took the other's, which then crashed at its very end.
    import json
    import threading

    path = tmp_path / "s.json"
    errors: list[str] = []

    def writer(n: int) -> None:
        for i in range(200):
            try:
                write_summary(path, {"run": n, "i": i, "pad": "x" * 20000})
            except OSError as exc:
                errors.append(repr(exc))
    threads = [threading.Thread(target=writer, args=(n,)) for n in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and json.loads(path.read_text())["i"] == 199
    assert [p.name for p in tmp_path.iterdir()] == ["s.json"]       # no temporary left
