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
from soma_bt.planning.plans import PushPlan
from soma_bt.run import RunOptions, RunResult, run
from soma_bt.telemetry.recording import Recorder
from soma_bt.telemetry.summary import RunRecord, build_summary, write_summary


def recorded_fake_run(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> RunResult:
    """A hybrid run of three-a on the fake cell, recorded to tmp_path/run.rrd."""
    cell = FakeCell(THREE_CLUSTERED)
    install_fakes(monkeypatch, cell)
    result = run(RunOptions(tree="hybrid", formation="three-a", recording=tmp_path / "run.rrd",
                            progress=False), cell_factory=lambda inputs: cell)
    assert result.status == "SUCCESS"
    return result


def test_run_recording_has_every_tick_and_the_entities(monkeypatch: pytest.MonkeyPatch,
                                                       tmp_path: Path) -> None:
    result = recorded_fake_run(monkeypatch, tmp_path)
    rrd = result.recording_path
    assert rrd is not None
    rows = rows_per_entity(rrd)
    ticks = result.summary["counts"]["ticks"]
    assert rows["/tree"] == ticks and rows["/tree/running"] == ticks
    for entity in ("/blackboard", "/world/camera/rgb", "/world/camera/depth",
                   "/world/camera/segmentation", "/world/camera/rgb/contours",
                   "/world/camera/rgb/clusters", "/world/camera",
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


def test_recorder_logs_the_strikes_speed_at_the_contact_beside_the_planned_one(
        tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "r.rrd", CellConfig())
    rec.set_time(1, 0.5)
    rec.on_event(Event("scatter_done", "ExecuteScatter", "strike done: 0.61 m/s at the contact "
                       "(planned 0.80)", {"contact_speed_mps": 0.61, "planned_speed_mps": 0.8}))
    rec.on_event(Event("scatter_done", "ExecuteScatter", "strike done"))   # nothing measured
    rec.close()
    rows = rows_per_entity(tmp_path / "r.rrd")
    assert rows["/stats/strike/contact_speed_mps"] == 1
    assert rows["/stats/strike/planned_speed_mps"] == 1
    assert rows["/log"] == 2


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


def test_recorder_says_what_a_real_cameras_depth_did_to_a_look(tmp_path: Path) -> None:
    clean = perceive_positions({"T": np.array([0.0, 0.4, 0.0125])})
    noisy = perceive_positions({"T": np.array([0.0, 0.4, 0.0125])})
    noisy.depth_noise_m, noisy.stray_depth_readings = 0.0021, 37
    rec = Recorder(tmp_path / "r.rrd", CellConfig())
    for tick, scene in ((1, clean), (2, noisy)):
        rec.set_time(tick, 0.5 * tick)
        rec.log_scene(scene)
    rec.close()
    said = [t for t in log_texts(tmp_path / "r.rrd") if t.startswith("vision: depth")]
    assert said == ["vision: depth noise 2.10 mm on the table; 37 readings from behind pieces "
                    "dropped"]                       # the clean look says nothing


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


# --- what an engineer debugging a run reads back --------------------------------------------

def _rows(rrd: Path) -> list[tuple[str, int | None, set[str], dict[str, list]]]:
    """(entity, tick or None, timelines, {component column: values}) of every row."""
    import warnings

    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for chunk in rrc.RrdReader(rrd).stream():
            batch = chunk.to_record_batch()
            names = [n for n in batch.schema.names if ":" in n]
            cols = {n: batch.column(n).to_pylist() for n in names}
            ticks = (batch.column("tick").to_pylist() if "tick" in batch.schema.names
                     else [None] * chunk.num_rows)
            for i in range(chunk.num_rows):
                out.append((str(chunk.entity_path), ticks[i], set(chunk.timeline_names),
                            {n: v[i] for n, v in cols.items() if v[i] is not None}))
    return out


@pytest.fixture
def fake_run_rrd(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    rrd = recorded_fake_run(monkeypatch, tmp_path).recording_path
    assert rrd is not None
    return rrd


def test_what_a_leaf_reports_is_logged_on_the_tick_it_ran(fake_run_rrd: Path) -> None:
    # Events used to land on the previous tick (the time was set only after each tick): a
    # frame showed one tick before the tree that captured it and the blackboard that got it.
    rows = _rows(fake_run_rrd)
    frames = [t for e, t, _, c in rows if e == "/world/camera" and "Pinhole:resolution" in c]
    board = [t for e, t, _, c in rows if e == "/blackboard"
             and c["TextLog:text"][0].startswith("/frame =")]
    assert frames and frames == board


def test_images_and_overlays_sit_in_the_camera_pinholes_pixel_space(fake_run_rrd: Path) -> None:
    rows = _rows(fake_run_rrd)
    pinholes = {e for e, _, _, c in rows if "Pinhole:image_from_camera" in c}
    assert len(pinholes) == 1
    camera = pinholes.pop()
    pixel_space = {e for e, _, _, c in rows
                   if any(n.split(":")[0] in ("Image", "DepthImage", "SegmentationImage",
                                              "LineStrips2D", "Arrows2D") for n in c)}
    assert {e.rsplit("/", 1)[-1] for e in pixel_space} >= {"rgb", "depth", "segmentation",
                                                            "contours", "clusters"}
    for entity in pixel_space:      # under the pinhole: they overlay and connect to 3-D
        assert entity.startswith(camera + "/"), entity
    overlays = {e for e in pixel_space if e.startswith(camera + "/rgb/")}
    assert {e.rsplit("/", 1)[-1] for e in overlays} >= {"contours", "clusters"}
    for e, _, timelines, c in rows:     # the class colours are static, the rest is timed
        if (e in pixel_space or e == camera) and "AnnotationContext:context" not in c:
            assert {"tick", "sim_time"} <= timelines, e


def _views(node: object) -> list:
    contents = getattr(node, "contents", None)
    if hasattr(node, "origin"):
        return [node]
    return [v for child in contents or [] for v in _views(child)]


def test_every_blueprint_view_shows_entities_the_recording_logs(fake_run_rrd: Path) -> None:
    from soma_bt.telemetry.blueprint import default_blueprint

    rows = _rows(fake_run_rrd)
    logged = {e for e, *_ in rows}
    documents = {e for e, _, _, c in rows if "TextDocument:text" in c}
    views = _views(default_blueprint().root_container)
    assert len(views) >= 8
    for view in views:
        origin = "/" + str(view.origin).strip("/")
        queries = view.contents if isinstance(view.contents, list) else [view.contents]
        shown = set()
        for query in queries:
            path = "/" + str(query).replace("$origin", origin).strip("/")
            if path.endswith("/**"):
                base = path[:-3]
                shown |= {e for e in logged if e == base or e.startswith(base + "/")}
            else:
                shown |= {path} & logged
        assert shown, f"view {view.name!r} shows nothing the recording logs"
        if type(view).__name__ == "TextDocumentView":   # it can show one document only
            assert len(shown & documents) == 1, (view.name, shown & documents)


def test_a_scene_without_pieces_clears_the_last_perceived_pieces(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "r.rrd", CellConfig())
    rec.set_time(1, 0.5)
    rec.log_scene(perceive_positions({"T": np.array([0.0, 0.4, 0.0125])}))
    rec.set_time(2, 1.0)
    rec.log_scene(perceive_positions({}))       # every piece picked: vision sees none
    rec.close()
    perceived = [c for e, _, _, c in sorted(
        ((e, t, tl, c) for e, t, tl, c in _rows(tmp_path / "r.rrd")
         if e == "/world/pieces/perceived"), key=lambda r: r[1])]
    assert "Boxes3D:centers" in perceived[0] and "Clear:is_recursive" in perceived[-1]


def test_an_errors_text_log_names_its_leaf_and_a_fault_is_a_warning(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "r.rrd", CellConfig())
    rec.set_time(3, 1.5)
    rec.on_event(Event("error", "hybrid.Round.PickNearestIsolated_c8704fb6-2b0b-4ab5-b1a1-"
                       "b30e41e65c84", "pick attempt 1 of 3 at V failed"))
    rec.on_event(Event("action", "inject", "slip@1: V slips", {"phase": "fault"}))
    rec.close()
    logs = [(t, c["TextLog:level"][0], c["TextLog:text"][0])
            for e, t, _, c in _rows(tmp_path / "r.rrd") if e == "/log"]
    assert logs == [(3, "ERROR", "PickNearestIsolated: pick attempt 1 of 3 at V failed"),
                    (3, "WARN", "inject: slip@1: V slips")]


def test_the_tree_document_says_why_a_node_failed(tmp_path: Path) -> None:
    import py_trees

    from soma_bt.telemetry.recording import TreeLogger

    class Refuses(py_trees.behaviour.Behaviour):
        def update(self) -> py_trees.common.Status:
            self.feedback_message = "the gripper is empty (the grasp slipped)"
            return py_trees.common.Status.FAILURE

    root = py_trees.composites.Sequence("Root", memory=False,
                                        children=[py_trees.behaviours.Success("Fine"),
                                                  Refuses("Pick")])
    rec = Recorder(tmp_path / "r.rrd", CellConfig())
    logger = TreeLogger(rec, root)
    tree = py_trees.trees.BehaviourTree(root)
    tree.visitors.append(logger.visitor)
    tree.tick()
    logger.after_tick(1, 0.1)
    rec.close()
    doc = next(c["TextDocument:text"][0] for e, _, _, c in _rows(tmp_path / "r.rrd")
               if e == "/tree")
    assert "> ✘   Pick  — the gripper is empty (the grasp slipped)" in doc


def test_the_tcp_path_grows_at_each_leg_of_a_motion(tmp_path: Path) -> None:
    # The path was logged only when a motion started: during a pick it lagged a whole motion.
    rec = Recorder(tmp_path / "r.rrd", CellConfig())
    for tick, z in enumerate([0.40, 0.30, 0.20], start=1):
        rec.set_time(tick, 0.1 * tick)
        rec.log_tcp(np.array([0.0, 0.45, z]))
    rec.on_event(Event("step", "hybrid.PickNearestIsolated", "pick V: descend"))
    rec.set_time(9, 0.9)
    rec.close()
    paths = sorted((t, c["LineStrips3D:strips"][0]) for e, t, _, c in _rows(tmp_path / "r.rrd")
                   if e == "/world/tcp/path")
    assert paths[0][0] == 3 and np.allclose(np.asarray(paths[0][1])[:, 2], [0.40, 0.30, 0.20])


def test_recorder_logs_a_push_with_what_the_virtual_world_predicted(tmp_path: Path) -> None:
    """A rolled-out push shows its rest state and the other pushes tried, each labelled with
    what it left; the next push, planned without a rollout, clears them."""
    block = {"piece": "L", "quaternion": [0, 0, 0, 1],
             "cubes": [[0.0, 0.4, 0.0125], [0.025, 0.4, 0.0125]]}
    tried = [{"pushed": "T", "start_m": [0.0, 0.35, 0.018], "end_m": [0.0, 0.4, 0.018],
              "isolated": 2, "groups": 4},
             {"pushed": "V", "start_m": [0.1, 0.35, 0.018], "end_m": [0.1, 0.4, 0.018],
              "isolated": None, "groups": None}]
    rolled = PushPlan(("L", "T"), "L", np.array([0.0, 0.3, 0.018]), np.array([0.0, 0.36, 0.018]),
                      0.08, predicted_blocks=[block], candidates=tried)
    plain = PushPlan(("L", "T"), "L", np.array([0.0, 0.3, 0.018]), np.array([0.0, 0.36, 0.018]),
                     0.08)
    rec = Recorder(tmp_path / "r.rrd", CellConfig())
    for tick, plan in ((1, rolled), (2, plain)):
        rec.set_time(tick, 0.5 * tick)
        rec.on_event(Event("push_plan", "PlanPush", "push L away from L/T", {"plan": plan}))
    rec.close()
    rows = rows_per_entity(tmp_path / "r.rrd")
    assert rows["/world/push/plan"] == 2
    assert rows["/world/push/predicted"] == 2 and rows["/world/push/candidates"] == 2
    labels = []
    for chunk in rrc.RrdReader(tmp_path / "r.rrd").stream():
        if str(chunk.entity_path) == "/world/push/candidates":
            batch = chunk.to_record_batch()
            if "Arrows3D:labels" in batch.column_names:
                labels += [x for row in batch.column("Arrows3D:labels").to_pylist() if row
                           for x in row]
    assert labels == ["T: 2 isolated, 4 groups", "V: refused"]


def test_recorder_compares_the_virtual_worlds_prediction_with_the_next_look(
        tmp_path: Path) -> None:
    """After a push whose rest state the virtual world predicted, the next scene is compared
    with it (centres of mass); a push that failed, or one with no prediction, is not."""
    seen = perceive_positions({"L": np.array([0.0, 0.4, 0.0125]),
                               "T": np.array([0.1, 0.4, 0.0125])})
    predicted = [dict(b, cubes=(np.asarray(b["cubes"]) + [0.003, 0.0, 0.0]).tolist())
                 for b in (p.block() for p in seen.pieces)]
    predicted[1]["cubes"] = (np.asarray(predicted[1]["cubes"]) + [0.0, 0.004, 0.0]).tolist()
    plan = PushPlan(("L", "T"), "L", np.array([0.0, 0.3, 0.018]), np.array([0.0, 0.36, 0.018]),
                    0.08, predicted_blocks=predicted)
    rec = Recorder(tmp_path / "r.rrd", CellConfig())
    events = [Event("action", "ExecutePush", "pushing L", {"phase": "start", "plan": plan}),
              Event("action", "Capture", "moving to the scan pose", {"phase": "start"}),
              Event("scene", "Perceive", "2 pieces", {"scene": seen}),
              Event("scene", "Perceive", "2 pieces", {"scene": seen}),       # compared once
              Event("action", "ExecutePush", "pushing L", {"phase": "start", "plan": plan}),
              Event("error", "ExecutePush", "protective stop"),
              Event("scene", "Perceive", "2 pieces", {"scene": seen})]
    for tick, event in enumerate(events, start=1):
        rec.set_time(tick, 0.5 * tick)
        rec.on_event(event)
    rec.close()
    rows = rows_per_entity(tmp_path / "r.rrd")
    assert rows["/stats/prediction/mean_m"] == 1 and rows["/stats/prediction/max_m"] == 1
    lines = [t for t in log_texts(tmp_path / "r.rrd") if t.startswith("virtual world")]
    assert lines == ["virtual world vs camera after pushing L: the pieces' centres 4.0 mm from "
                     "where it predicted on average, 5.0 mm at most (T)"]
