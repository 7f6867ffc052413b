"""Run orchestration and CLI: exit codes, a summary for every ending, bad input refused
before anything moves, `tree show|check`, the dry-run backend."""

from __future__ import annotations

import io
import json
import os
import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from test_behaviours_fakes import (  # noqa: F401 - fixture
    THREE_CLUSTERED,
    FakeCell,
    clean_blackboard,
    install_fakes,
)
from test_recording_helpers import log_texts, tcp_path

from soma_bt import run as run_module
from soma_bt.bench.judge import judge
from soma_bt.run import InputError, RunOptions, run


def cli(argv: list[str]) -> int:
    """`soma-bt ARGV` through the command's own entry point (its Ctrl-C and pipe handling)."""
    from soma_bt.cli import main

    return main(argv)


def fake_run(monkeypatch, tmp_path: Path, cell: FakeCell, **kw) -> run_module.RunResult:
    install_fakes(monkeypatch, cell)
    opts = RunOptions(formation="three-a", log_dir=tmp_path, progress=False, **kw)
    return run(opts, cell_factory=lambda inputs: cell)


def summary_of(result: run_module.RunResult) -> dict:
    return json.loads(result.summary_path.read_text())


def test_successful_run_writes_summary_beside_the_recording(monkeypatch, tmp_path) -> None:
    cell = FakeCell(THREE_CLUSTERED)
    result = fake_run(monkeypatch, tmp_path, cell)
    assert result.exit_code == 0 and result.status == "SUCCESS"
    assert result.summary_path == result.recording_path.with_suffix(".json")
    s = summary_of(result)
    assert s["schema"] == "soma-bt/run-summary/1" and s["status"] == "SUCCESS"
    assert s["tree"] == "hybrid" and s["formation"] == "three-a" and s["backend"] == "fake"
    assert [p["piece"] for p in s["picks"]] == cell.picked
    assert "after_scatter" in s and s["error"] is None and cell.closed


def test_summary_path_option_and_no_recording(monkeypatch, tmp_path) -> None:
    target = tmp_path / "elsewhere" / "s.json"
    result = fake_run(monkeypatch, tmp_path, FakeCell(THREE_CLUSTERED), summary=target,
                      record=False, tree="pure_push")
    assert result.summary_path == target and summary_of(result)["recording"] is None
    assert "after_scatter" not in summary_of(result)


def test_failure_exits_1_with_the_error(monkeypatch, tmp_path) -> None:
    cell = FakeCell(THREE_CLUSTERED, fail={"scan": "protective stop"})
    result = fake_run(monkeypatch, tmp_path, cell)
    assert result.exit_code == 1 and result.status == "FAILURE"
    assert "protective stop" in summary_of(result)["error"]


def test_the_summary_error_names_the_node_by_its_tree_path(monkeypatch, tmp_path) -> None:
    # py_trees' parser gives every node a uuid suffix: the error names the node without it
    cell = FakeCell(THREE_CLUSTERED, fail={"pick": "fingers closed on nothing"})
    error = summary_of(fake_run(monkeypatch, tmp_path, cell))["error"]
    assert error.startswith("hybrid.") and ".PickNearestIsolated: giving up on " in error
    assert not re.search(r"[0-9a-f]{8}-[0-9a-f]{4}-", error), error


def test_max_ticks_still_writes_the_summary(monkeypatch, tmp_path) -> None:
    result = fake_run(monkeypatch, tmp_path, FakeCell(THREE_CLUSTERED), max_ticks=5)
    s = summary_of(result)
    assert result.exit_code == 1 and s["status"] == "RUNNING"
    assert s["counts"]["ticks"] == 5 and "max-ticks" in s["error"]


def test_keyboard_interrupt_stops_safely_and_writes_the_summary(monkeypatch, tmp_path) -> None:
    cell = FakeCell(THREE_CLUSTERED)
    cell.interrupt_on = "strike"
    result = fake_run(monkeypatch, tmp_path, cell)
    assert result.exit_code == 130
    assert summary_of(result)["error"] == "interrupted (SIGINT)"
    assert "stop" in cell.calls and cell.closed


def test_a_cancel_that_raises_does_not_keep_the_robot_from_being_stopped(monkeypatch,
                                                                         tmp_path) -> None:
    # Stopped (--max-ticks) while a motion runs, the tree is preempted and that motion's
    # cancel raises: the cell is still stopped and closed, and the summary keeps the first
    # error.
    from test_behaviours_fakes import FakeMotion

    cell = FakeCell(THREE_CLUSTERED, polls=50)
    cancels: list[str] = []

    def cancel(motion: FakeMotion) -> None:
        cancels.append(motion.kind)
        raise RuntimeError("the controller did not answer")
    monkeypatch.setattr(FakeMotion, "cancel", cancel)
    result = fake_run(monkeypatch, tmp_path, cell, max_ticks=5)
    assert len(cancels) == 1
    assert "stop" in cell.calls and cell.closed
    assert result.exit_code == 1 and "max-ticks" in summary_of(result)["error"]


def signal_on_first_push(monkeypatch, cell: FakeCell, signum: int) -> list[int]:
    """The cell's first push sends `signum` to this process first; returns the signals sent."""
    original = cell.push
    sent: list[int] = []

    def push(*args):
        if not sent:
            sent.append(signum)
            os.kill(os.getpid(), signum)
        return original(*args)
    monkeypatch.setattr(cell, "push", push)
    return sent


@contextmanager
def sigint_ignored() -> Iterator[None]:
    """SIGINT ignored, as a process started in the background of a script inherits it."""
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, before)


def test_sigint_stops_a_run_started_with_sigint_ignored(monkeypatch, tmp_path) -> None:
    """`kill -INT` stops a run whose process started with SIGINT ignored (safely, summary
    written), and the ignore is put back after the run."""
    cell = FakeCell(THREE_CLUSTERED)
    sent = signal_on_first_push(monkeypatch, cell, signal.SIGINT)
    with sigint_ignored():
        result = fake_run(monkeypatch, tmp_path, cell, tree="pure_push")
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    assert sent and result.exit_code == 130
    assert summary_of(result)["error"] == "interrupted (SIGINT)"
    assert "stop" in cell.calls and cell.closed


def test_sigint_is_left_alone_when_the_caller_says_so(monkeypatch, tmp_path) -> None:
    """`sigint_stops=False` (the bench's workers): an ignored SIGINT stays ignored."""
    cell = FakeCell(THREE_CLUSTERED)
    sent = signal_on_first_push(monkeypatch, cell, signal.SIGINT)
    with sigint_ignored():
        result = fake_run(monkeypatch, tmp_path, cell, tree="pure_push", sigint_stops=False)
    assert sent and result.exit_code == 0 and summary_of(result)["error"] is None


def test_sigterm_writes_the_summary(monkeypatch, tmp_path) -> None:
    cell = FakeCell(THREE_CLUSTERED)
    before = signal.getsignal(signal.SIGTERM)
    signal_on_first_push(monkeypatch, cell, signal.SIGTERM)
    result = fake_run(monkeypatch, tmp_path, cell, tree="pure_push")
    assert result.exit_code == 143 and summary_of(result)["error"] == "terminated (SIGTERM)"
    assert signal.getsignal(signal.SIGTERM) == before      # the run put the handler back


def test_a_signal_after_a_soma_bt_run_is_noted_until_the_process_exits(monkeypatch, tmp_path,
                                                                        capfd) -> None:
    """`soma-bt run` (`process_exits`): a SIGINT after the SIGTERM-stopped run has written
    its files is only noted, so the process still exits 143; a library call puts the
    handlers back."""
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        cell = FakeCell(THREE_CLUSTERED)
        signal_on_first_push(monkeypatch, cell, signal.SIGTERM)
        result = fake_run(monkeypatch, tmp_path, cell, tree="pure_push", process_exits=True)
        assert result.exit_code == 143 and summary_of(result)["error"] == "terminated (SIGTERM)"
        os.kill(os.getpid(), signal.SIGINT)        # no KeyboardInterrupt: only a note
        os.kill(os.getpid(), signal.SIGTERM)
        err = capfd.readouterr().err
        assert err.count("after the run: its summary and recording are written") == 2, err
    finally:
        for s, handler in before.items():
            signal.signal(s, handler)
    cell = FakeCell(THREE_CLUSTERED)
    fake_run(monkeypatch, tmp_path, cell, tree="pure_push")
    assert {s: signal.getsignal(s) for s in before} == before


def test_exception_in_the_cell_writes_the_summary(monkeypatch, tmp_path) -> None:
    cell = FakeCell(THREE_CLUSTERED)

    def broken():
        raise RuntimeError("camera unplugged")
    monkeypatch.setattr(cell, "capture", broken)
    result = fake_run(monkeypatch, tmp_path, cell)
    assert result.exit_code == 1 and "camera unplugged" in summary_of(result)["error"]


def test_a_pick_that_never_holds_fails_the_run_naming_the_piece(monkeypatch, tmp_path) -> None:
    cell = FakeCell(THREE_CLUSTERED, fail={"pick": "the fingers closed on nothing"})
    result = fake_run(monkeypatch, tmp_path, cell, tree="pure_push", images=False)
    s = summary_of(result)
    assert result.exit_code == 1 and s["status"] == "FAILURE"
    m = re.search(r"giving up on ([A-Z]): 3 pick attempts failed \(max_attempts 3\); last: "
                  r"the fingers closed on nothing$", s["error"] or "")
    assert m, s["error"]
    attempts = result.context.pick_attempts
    assert attempts[m[1]] == 3 and all(n < 3 for k, n in attempts.items() if k != m[1])
    assert cell.calls.count("pick") == sum(attempts.values()) and s["counts"]["picks"] == 0
    assert s["counts"]["ticks"] < 300                  # not the tick budget
    assert any(m[0] in t for t in log_texts(result.recording_path))


@pytest.mark.parametrize(("argv", "words"), [
    (["--tree", "nope"], "no shipped tree"),
    (["--formation", "seven-z"], "no shipped formation"),
    (["--gap", "2"], "--gap 2.0"),
    (["--random-pieces", "9"], "--random-pieces 9"),
    (["--seed", "-1"], "--seed -1: must be 0 or more"),     # crashed on the sim backend
    (["--random-pieces", "3", "--seed", "-1"], "--seed -1: must be 0 or more"),
])
def test_bad_input_exits_2_before_anything_moves(tmp_path, monkeypatch, capsys, argv,
                                                  words) -> None:
    monkeypatch.chdir(tmp_path)                  # where the default logs/ would be made
    code = cli(["run", "--quiet", "--summary", str(tmp_path / "s.json"), *argv])
    assert code == 2
    assert words in capsys.readouterr().err
    assert not (tmp_path / "s.json").exists() and not (tmp_path / "logs").exists()


OFF_WORKSPACE = 'name = "off"\ncentre = [5.0, 5.0]\nlayers = ["""\nVV\nV.\n"""]\n'
BIG_CUBES = 'name = "big"\ncube_size = 0.03\nlayers = ["""\nVV\nV.\n"""]\n'
PARSER_REFUSES = ('<root BTCPP_format="4"><BehaviorTree ID="t"><ReactiveSequence memory="true">'
                  "<MoveHome/></ReactiveSequence></BehaviorTree></root>")


@pytest.mark.parametrize(("name", "text", "flag", "words"), [
    ("off.toml", OFF_WORKSPACE, "--formation", "V: 3 of its 3 cubes lie outside the workspace"),
    ("big.toml", BIG_CUBES, "--formation", "cube_size 0.03 m differs from the cell's"),
    ("t.xml", PARSER_REFUSES, "--tree", "py_trees' parser refuses it"),
    ("dir", None, "--recording", "is a directory"),
])
def test_input_found_bad_only_once_set_up_is_refused_first(tmp_path, monkeypatch, capsys, name,
                                                          text, flag, words) -> None:
    monkeypatch.chdir(tmp_path)                  # where the default logs/ would be made
    path = tmp_path / name
    if text is None:
        path.mkdir()
    else:
        path.write_text(text)
    code = cli(["run", "--quiet", "--summary", str(tmp_path / "s.json"), flag, str(path)])
    assert code == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err
    assert not (tmp_path / "s.json").exists()          # the run never started: no summary,
    assert not (tmp_path / "logs").exists()            # no recording


def test_bad_cell_and_tree_files_exit_2(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)                  # where the default logs/ would be made
    bad_cell = tmp_path / "cell.toml"
    bad_cell.write_text("[safety]\nmax_speed_mps = -1\n")
    assert cli(["run", "--quiet", "--cell", str(bad_cell)]) == 2
    assert "safety.max_speed_mps" in capsys.readouterr().err
    bad_tree = tmp_path / "t.xml"
    bad_tree.write_text('<root BTCPP_format="4"><BehaviorTree ID="t"><Grab/></BehaviorTree>'
                        "</root>")
    assert cli(["run", "--quiet", "--tree", str(bad_tree)]) == 2
    assert f"{bad_tree}:1: unknown node <Grab>" in capsys.readouterr().err
    with pytest.raises(InputError):
        run(RunOptions(tree=str(bad_tree), progress=False))
    assert not (tmp_path / "logs").exists()      # refused: neither summary nor recording


def test_hsv_file_reaches_vision(tmp_path, capsys) -> None:
    """`--hsv`: the calibrated colour ranges are the ones vision segments with (a range no
    pixel of T falls in hides T), and a malformed file is refused before anything moves."""
    hsv = tmp_path / "hsv.toml"
    hsv.write_text("[T]\nh = [90, 90]\ns = [254, 255]\nv = [254, 255]\n")
    result = run(RunOptions(tree="perceive", formation="three-a", hsv=hsv, log_dir=tmp_path,
                            progress=False, images=False))
    assert result.status == "SUCCESS"
    assert result.context is not None and result.context.seen == {"V", "L"}
    plain = run(RunOptions(tree="perceive", formation="three-a", log_dir=tmp_path,
                           progress=False, images=False))
    assert plain.context is not None and plain.context.seen == {"V", "L", "T"}
    hsv.write_text("[T]\nh = [90]\n")
    summary = tmp_path / "refused.json"
    assert cli(["run", "--quiet", "--hsv", str(hsv), "--summary", str(summary)]) == 2
    assert f"{hsv}: T.h: expected [lo, hi] integers" in capsys.readouterr().err
    assert not summary.exists()


def test_the_real_camera_needs_calibrated_colours_or_builtin_said_explicitly(tmp_path,
                                                                          capsys) -> None:
    """On the ur backend with the RealSense, no --hsv is refused before anything connects (the
    built-in ranges are the simulator's); `--hsv builtin` opts in; a cell built by the caller
    (the tests' simulated camera) is not the RealSense and needs neither."""
    from test_ur_helpers import ur_cell_file

    cell_file = ur_cell_file(tmp_path)
    summary = tmp_path / "s.json"
    argv = ["run", "--backend", "ur", "--cell", str(cell_file), "--quiet", "--no-recording",
            "--summary", str(summary)]
    assert cli(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [run_module.REAL_CAMERA_HSV.format(cell=cell_file)] and not summary.exists()
    assert "soma-bt vision calibrate" in err[0] and "--hsv builtin" in err[0]
    assert f"soma-bt vision capture --cell {cell_file} " in err[0]
    # opted in: validation passes and the run goes on to set up the camera (no pyrealsense2
    # or no RealSense here: the cell cannot be set up, exit 1, still before the robot connects)
    recording = tmp_path / "r.rrd"
    opted_in = [a for a in argv if a != "--no-recording"] + ["--recording", str(recording)]
    assert cli([*opted_in, "--hsv", "builtin"]) == 1
    assert capsys.readouterr().err.startswith("camera: ")
    assert not summary.exists() and not recording.exists()     # no run started: no files
    options = RunOptions(backend="ur", cell=cell_file)
    assert run_module.prepare(options, own_cell=True).hsv is None
    options.hsv = run_module.BUILTIN_HSV
    assert run_module.prepare(options).hsv is None
    # a file called builtin is ./builtin
    assert cli([*argv, "--hsv", "./builtin"]) == 2
    assert capsys.readouterr().err.strip() == "builtin: file not found"


def test_hsv_builtin_is_the_built_in_ranges(tmp_path) -> None:
    result = run(RunOptions(tree="perceive", formation="three-a", hsv=run_module.BUILTIN_HSV,
                            log_dir=tmp_path, progress=False, images=False))
    assert result.context is not None and result.context.seen == {"V", "L", "T"}


def test_the_cells_set_up_notes_reach_the_progress_lines_and_the_recording(
        monkeypatch, tmp_path) -> None:
    """What a cell's set-up settled (the RealSense's colour lock) is on the run's record."""
    cell = FakeCell(THREE_CLUSTERED)
    note = "camera: colour locked: exposure_us = 31200 (frozen), gain = 80 (frozen)"
    cell.notes = [note]                                      # type: ignore[attr-defined]
    install_fakes(monkeypatch, cell)
    out = io.StringIO()
    result = run(RunOptions(formation="three-a", log_dir=tmp_path), out=out,
                 cell_factory=lambda inputs: cell)
    assert result.status == "SUCCESS"
    lines = out.getvalue().splitlines()
    assert lines[0] == f"[tick     1 | robot    0.0 s] fake: {note}"
    assert result.recording_path is not None
    assert f"fake: {note}" in log_texts(result.recording_path)


@pytest.mark.parametrize(("where", "words"), [
    ("summary under a file", "afile is not a directory"),
    ("summary is a directory", "is a directory"),
    ("recording under a file", "afile is not a directory"),
    ("summary is the recording", "the same file as the recording"),
])
def test_unwritable_summary_or_recording_is_refused_before_anything_moves(tmp_path, capsys,
                                                                           where, words) -> None:
    # Not at the end of the run, when the summary could no longer be written.
    (tmp_path / "afile").write_text("")
    (tmp_path / "adir").mkdir()
    argv = {"summary under a file": ["--summary", str(tmp_path / "afile" / "s.json")],
            "summary is a directory": ["--summary", str(tmp_path / "adir")],
            "recording under a file": ["--summary", str(tmp_path / "s.json"),
                                       "--recording", str(tmp_path / "afile" / "r.rrd")],
            "summary is the recording": ["--summary", str(tmp_path / "r.rrd"),
                                         "--recording", str(tmp_path / "r.rrd")]}[where]
    assert cli(["run", "--quiet", "--formation", "three-a", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0]
    built: list[object] = []
    with pytest.raises(InputError, match=words):
        run(RunOptions(formation="three-a", progress=False, log_dir=tmp_path,
                       summary=Path(argv[1]), recording=Path(argv[3]) if len(argv) > 2 else None),
            cell_factory=lambda inputs: built.append(inputs))
    assert built == [] and not (tmp_path / "s.json").exists()


def test_a_summary_directory_replaced_during_the_run_is_reported_not_crashed_on(
        monkeypatch, tmp_path, capsys) -> None:
    """The summary's directory, checked before anything moved, becomes a file while the run
    goes on: the run still ends, says why the summary is missing (stderr, the progress line,
    the recording's last line) and does not exit 0, whose caller would read the summary."""
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    cell = FakeCell(THREE_CLUSTERED)
    real_push = cell.push

    def push(*args):
        if out_dir.is_dir():
            out_dir.rmdir()
            out_dir.write_text("")
        return real_push(*args)
    monkeypatch.setattr(cell, "push", push)
    out = io.StringIO()
    install_fakes(monkeypatch, cell)
    result = run(RunOptions(tree="pure_push", formation="three-a", summary=out_dir / "s.json",
                            recording=tmp_path / "r.rrd"), out=out,
                 cell_factory=lambda inputs: cell)
    words = f"the summary could not be written to {out_dir / 's.json'}: {out_dir} is not a " \
            "directory"
    assert result.status == "SUCCESS" and result.exit_code == 1
    assert result.summary_error == words
    assert capsys.readouterr().err.strip().splitlines()[-1] == f"soma-bt run: {words}"
    assert f"summary: {out_dir / 's.json'} (not written)" in out.getvalue()
    assert log_texts(tmp_path / "r.rrd")[-1] == f"run: {words}"
    assert "stop" in cell.calls and cell.closed


def test_tree_show_and_check(tmp_path, capsys) -> None:
    assert cli(["tree", "show", "hybrid"]) == 0
    out = capsys.readouterr().out
    assert "PickNearestIsolated" in out and "scene=/scene" in out
    bad = tmp_path / "bad.xml"
    bad.write_text('<root BTCPP_format="4">\n<BehaviorTree ID="t">\n<SubTree ID="x"/>\n'
                   "</BehaviorTree>\n</root>\n")
    assert cli(["tree", "check", "hybrid", "scatter_once", str(bad)]) == 2
    out = capsys.readouterr().out
    assert "hybrid: ok" in out and f"{bad}:3: missing subtree 'x'" in out
    assert cli(["tree", "show", str(bad)]) == 2
    assert cli(["tree", "nodes"]) == 0
    rows = {line.split()[0]: line for line in capsys.readouterr().out.splitlines() if line}
    assert "scene: in Scene" in rows["PlanPush"] and "push_plan: out PushPlan" in rows["PlanPush"]
    assert "num_attempts=int" in rows["RetryUntilSuccessful"]


BANNER = "pybullet build time"
REPO = Path(__file__).resolve().parent.parent


def soma_bt_command() -> list[str]:
    """The venv's `soma-bt` console script (or the module, if it is not installed)."""
    script = Path(sys.executable).with_name("soma-bt")
    return [str(script)] if script.exists() else [sys.executable, "-m", "soma_bt.cli"]


def test_importing_pybullet_prints_its_banner_on_stderr() -> None:
    # The control for the test below: this is the line it looks for, and where it goes.
    r = subprocess.run([sys.executable, "-c", "import pybullet"], capture_output=True,
                       text=True, timeout=120)
    assert BANNER in r.stderr


@pytest.mark.parametrize("argv", [
    ["tree", "check", "soma_bt/trees/hybrid.xml"],
    ["tree", "show", "hybrid"],
    ["tree", "nodes"],
    ["formation", "list"],
    ["--help"],
])
def test_commands_that_simulate_nothing_print_no_pybullet_banner(argv: list[str]) -> None:
    r = subprocess.run([*soma_bt_command(), *argv], capture_output=True, text=True,
                       timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert BANNER not in r.stderr and BANNER not in r.stdout


# --- end to end on the simulated cell (judged from the true state in the summary) -------------

def _sim_run(tmp_path: Path, tree: str, formation: str) -> dict:
    result = run(RunOptions(tree=tree, formation=formation, seed=0, gap=0.0, log_dir=tmp_path,
                            progress=False, images=False, max_ticks=6000))
    return summary_of(result)


@pytest.mark.parametrize(("tree", "formation"), [("hybrid", "seven-a"), ("pure_push", "seven-a"),
                                                 ("scatter_once", "four-a")])
def test_sim_acceptance_on_packed_shipped_formations(tmp_path, tree, formation) -> None:
    # A sample of issue 5's acceptance (seed 0, gap 0, judged from the true state); the whole
    # of it - every shipped formation and tree - is benchmarks/acceptance.sh. (The same runs
    # on three-a were tests of their own until the suite grew near 10 minutes on a slower
    # machine: these cover them.)
    s = _sim_run(tmp_path, tree, formation)
    verdict = judge(s)
    assert verdict.success and verdict.reasons == [], (verdict.reasons, s["error"])
    if tree == "scatter_once":
        assert sorted(verdict.isolated_after_scatter) == sorted("LTVZ")
    else:
        assert sorted(verdict.picked) == sorted("ABLPTVZ") and verdict.unsafe_picks == []


def test_sim_grasp_that_keeps_slipping_is_given_up(tmp_path) -> None:
    # Every grasp slips: with 3 pieces, one piece has had its 3 attempts by the 7th grasp.
    result = run(RunOptions(tree="hybrid", formation="three-a", seed=0, gap=0.0,
                            inject=["slip@1-9"], recording=tmp_path / "r.rrd", images=False,
                            log_dir=tmp_path, progress=False, max_ticks=6000))
    s = summary_of(result)
    assert result.exit_code == 1 and s["status"] == "FAILURE"
    m = re.search(r"giving up on ([A-Z]): 3 pick attempts failed \(max_attempts 3\); last: "
                  r"place \1: the gripper is empty", s["error"] or "")
    assert m, s["error"]
    tries = [p for p in s["picks"] if p["piece"] == m[1]]
    assert len(tries) == 3 and all("slipped" in p["failed"] for p in tries)
    assert len(s["picks"]) <= 7 and s["counts"]["picks"] == 0
    assert s["counts"]["ticks"] < 6000 and s["lost"] == []
    assert any(f"giving up on {m[1]}" in t for t in log_texts(tmp_path / "r.rrd"))


def test_dry_run_plans_and_logs_without_moving(tmp_path) -> None:
    out = io.StringIO()
    result = run(RunOptions(tree="hybrid", formation="three-a", backend="dry-run", log_dir=tmp_path,
                            images=False), out=out)
    s = summary_of(result)
    # Every motion it would make is in the progress lines and the recording, with its time,
    # and the recorded TCP path runs through its route (down to the strike, up again).
    strike_line = re.search(r"dry-run: would strike .* \(([0-9.]+) s\)", out.getvalue())
    assert strike_line and float(strike_line.group(1)) > 1.0
    texts = log_texts(result.recording_path)
    assert any(t.startswith("dry-run: would strike") for t in texts)
    # nothing moved, so the looks are not held against the virtual world's predictions
    assert not any(t.startswith("virtual world vs camera") for t in texts)
    path = tcp_path(result.recording_path)
    assert path[:, 2].min() < 0.03 and path[:, 2].max() > 0.3
    assert s["backend"] == "dry-run" and s["counts"]["scatters"] == 1
    # It ends on its own (long before --max-ticks): once the planned push repeats itself,
    # because nothing moved, the dry run stops and says why.
    assert s["counts"]["ticks"] < 100 and s["counts"]["pushes"] >= 1
    assert "repeats the previous one" in s["error"]
    assert s["counts"]["perceptions"] >= 2
    # Nothing moved: the perceived pieces are where they were at the start.
    first = {b["piece"]: np.mean(b["cubes"], axis=0) for b in s["initial"]["blocks"]}
    after = {b["piece"]: np.mean(b["cubes"], axis=0) for b in s["after_scatter"]["blocks"]}
    assert first.keys() == after.keys() == {"V", "L", "T"}
    assert all(np.linalg.norm(first[k] - after[k]) < 0.003 for k in first)
    assert s["times"]["robot_s"] > 0
