"""Faults and bad input, end to end: injected sim faults (`--inject slip@N`, `knock@N`,
`drop-frame@N`) through `soma-bt run` and the tree's response (retry, or a clear FAILURE that
the bench judge also sees); a slip the gripper cannot notice caught by the next look; Ctrl-C /
SIGTERM during a `ur` run against the fake controller; bad files and out-of-envelope speeds
refused before anything connects or moves."""

from __future__ import annotations

import io
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from test_behaviours_fakes import (  # noqa: F401 - fixture
    THREE_CLUSTERED,
    FakeCell,
    clean_blackboard,
    install_fakes,
)
from test_recording_helpers import log_texts
from test_run import soma_bt_command
from test_ur_helpers import (
    fake_joints,
    parse_fake_state,
    rtde_listener,
    skip_if_ports_busy,
    ur_cell_file,
)

from soma_bt.bench.judge import judge_picking
from soma_bt.cli import main
from soma_bt.run import RunOptions, run

SIM = ["run", "--formation", "three-a", "--seed", "0", "--gap", "0", "--quiet",
       "--max-ticks", "6000"]


def sim_run(tmp_path: Path, *argv: str, record: bool = False) -> tuple[int, dict]:
    summary = tmp_path / "s.json"
    out = ["--recording", str(tmp_path / "r.rrd"), "--no-images"] if record else \
        ["--no-recording"]
    code = main([*SIM, "--summary", str(summary), *out, *argv])
    return code, json.loads(summary.read_text())


# --- injected sim faults ------------------------------------------------------------------------

def test_slipped_grasp_is_retried_and_never_counted_as_picked(tmp_path):
    code, s = sim_run(tmp_path, "--tree", "hybrid", "--inject", "slip@1")
    first = s["picks"][0]
    assert "slipped" in first["failed"]                      # the summary marks the slip
    done = [p["piece"] for p in s["picks"] if "failed" not in p]
    assert sorted(done) == ["L", "T", "V"]                   # each piece picked exactly once
    retried = [i for i, p in enumerate(s["picks"]) if p["piece"] == first["piece"]]
    assert len(retried) == 2                                 # the slipped piece, grasped again
    assert s["counts"]["picks"] == 3 and s["final"]["blocks"] == [] and s["lost"] == []
    assert code == 0 and s["status"] == "SUCCESS" and s["error"] is None
    assert judge_picking(s).success


def test_knocked_piece_is_lost_and_the_run_fails_naming_it(tmp_path):
    code, s = sim_run(tmp_path, "--tree", "pure_push", "--inject", "knock@1")
    assert code == 1 and s["status"] == "FAILURE"
    assert len(s["lost"]) == 1
    lost = s["lost"][0]
    assert f"{lost} lost" in s["error"] and "missing from view" in s["error"]
    knocked = next(b for b in s["final"]["blocks"] if b["piece"] == lost)
    assert max(c[2] for c in knocked["cubes"]) < -0.5         # physics took it to the floor
    assert lost not in [p["piece"] for p in s["picks"]]
    verdict = judge_picking(s)
    assert not verdict.success and verdict.lost == [lost]
    # the default target: the piece farthest from the robot base (at the origin here)
    far = max(s["initial"]["blocks"],
              key=lambda b: float(np.linalg.norm(np.mean(b["cubes"], axis=0)[:2])))
    assert lost == far["piece"]


def test_knock_of_a_named_piece_loses_that_one_and_says_so_in_the_progress_lines(tmp_path):
    out = io.StringIO()
    result = run(RunOptions(tree="pure_push", formation="three-a", gap=0.0, inject=["knock@1:V"],
                            summary=tmp_path / "s.json", record=False, max_ticks=6000), out=out)
    s = json.loads((tmp_path / "s.json").read_text())
    far = max(s["initial"]["blocks"],
              key=lambda b: float(np.linalg.norm(np.mean(b["cubes"], axis=0)[:2])))
    assert far["piece"] != "V"                               # not the one knocked by default
    assert result.exit_code == 1 and s["lost"] == ["V"]
    assert re.search(r"inject.*knock@1:V: knocking V off the table", out.getvalue())


def test_dropped_frame_is_retried_and_the_run_goes_on(tmp_path):
    code, s = sim_run(tmp_path, "--tree", "scatter_once", "--inject", "drop-frame@2",
                      record=True)
    assert code == 0 and s["status"] == "SUCCESS"
    assert s["counts"]["perceptions"] == 2 and s["counts"]["scatters"] == 1
    texts = log_texts(tmp_path / "r.rrd")
    assert any("capture 2 dropped" in t and "retrying" in t for t in texts)
    # the recording follows the strike leg by leg
    legs = [t.split(": ", 1)[1] for t in texts if t.startswith("ExecuteScatter: ")]
    order = ["strike: across", "strike: down", "strike line", "strike: retract"]
    assert [leg for leg in legs if leg in order] == order


def test_more_dropped_frames_than_retries_fail_clearly_before_any_motion(tmp_path):
    code, s = sim_run(tmp_path, "--tree", "hybrid", "--inject", "drop-frame@1-3",
                      record=True)
    assert code == 1 and s["status"] == "FAILURE"
    assert "camera: no frame" in s["error"] and "3 attempt(s), giving up" in s["error"]
    assert s["counts"]["perceptions"] == 0 and s["counts"]["scatters"] == 0
    assert any("giving up" in t for t in log_texts(tmp_path / "r.rrd"))


def test_capture_retries_is_a_tree_parameter(tmp_path):
    tree = tmp_path / "look.xml"
    tree.write_text('<root BTCPP_format="4" main_tree_to_execute="look">\n'
                    '  <BehaviorTree ID="look">\n    <Sequence>\n'
                    '      <Capture frame="{frame}" retries="3"/>\n'
                    '      <Perceive frame="{frame}" scene="{scene}"/>\n'
                    "    </Sequence>\n  </BehaviorTree>\n</root>\n")
    code, s = sim_run(tmp_path, "--tree", str(tree), "--inject", "drop-frame@1-3")
    assert code == 0 and s["counts"]["perceptions"] == 1


@pytest.mark.parametrize("value, words", [
    ("slip", "expected KIND@N"),
    ("slip@0", "N counts grasps from 1"),
    ("wobble@1", "unknown fault 'wobble'"),
    ("knock@1:Q", "'Q' is not a piece letter"),
    ("slip@1:V", "only knock takes a piece"),
    ("drop-frame@3-2", "the range 3-2 is empty"),
    ("knock@1:Z", "Z is not in formation three-a"),
])
def test_bad_inject_values_exit_2_with_one_line(tmp_path, capsys, value, words):
    code = main([*SIM, "--no-recording", "--summary", str(tmp_path / "s.json"),
                 "--inject", value])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and words in err[0] and value in err[0]
    assert not (tmp_path / "s.json").exists()


@pytest.mark.parametrize("blow_up, words", [
    ("nan", "pose is no longer finite"),            # of L, or of a piece it touched
    ("fling", "L flies at 100 m/s"),                 # pybullet's speed clamp
])
def test_physics_blow_up_mid_push_is_a_cell_fault_and_the_summary_stays_json(tmp_path, blow_up,
                                                                              words):
    import math

    import pybullet as p

    from soma_bt.cell.sim.cell import SimCell

    class BlowingUp(SimCell):
        def push(self, *args):
            motion = super().push(*args)             # the push starts, then the physics breaks
            v = [math.nan] * 3 if blow_up == "nan" else [0.0, 0.0, 300.0]
            p.resetBaseVelocity(self.world.piece_ids["L"], v, [0.0, 0.0, 0.0],
                                physicsClientId=self.world.client)
            return motion
    result = run(RunOptions(tree="pure_push", formation="three-a", gap=0.0, progress=False,
                            summary=tmp_path / "s.json", recording=tmp_path / "r.rrd",
                            images=False, max_ticks=3000),
                 cell_factory=lambda inputs: BlowingUp(inputs.cfg, inputs.formation))
    text = (tmp_path / "s.json").read_text()
    s = json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in the summary"))
    assert result.exit_code == 1 and s["status"] == "FAILURE"
    assert "physics: the simulation blew up" in s["error"] and words in s["error"]
    assert s["counts"]["pushes"] == 1 and s["counts"]["picks"] == 0 and "L" in s["lost"]
    assert any(words in t for t in log_texts(tmp_path / "r.rrd"))


# --- a slip the gripper cannot notice (no object detection): the next look catches it ----------

def test_piece_seen_back_on_the_table_after_its_place_is_picked_again(monkeypatch, tmp_path):
    cell = FakeCell(THREE_CLUSTERED)
    install_fakes(monkeypatch, cell)
    real_place = cell.place
    places: list[str] = []

    def place_that_drops_the_first():
        if places:
            return real_place()
        places.append(cell.held)
        cell.held = None                      # it fell back onto the table, unnoticed
        return cell._motion("place")
    monkeypatch.setattr(cell, "place", place_that_drops_the_first)
    result = run(RunOptions(tree="pure_push", formation="three-a", log_dir=tmp_path,
                            record=False, progress=False), cell_factory=lambda inputs: cell)
    s = result.summary
    dropped = places[0]
    assert result.status == "SUCCESS" and sorted(cell.picked) == ["L", "T", "V"]
    assert s["counts"]["picks"] == 3
    assert [p["piece"] for p in s["picks"]].count(dropped) == 2
    assert "again" in next(p for p in s["picks"] if p["piece"] == dropped)["failed"]


def test_scatter_once_fails_when_a_piece_is_missing_after_the_strike(monkeypatch, tmp_path):
    cell = FakeCell(THREE_CLUSTERED)
    install_fakes(monkeypatch, cell)
    real_strike = cell.strike

    def strike_sending_t_off(*args):
        motion = real_strike(*args)
        spread = motion.effect

        def effect() -> None:
            spread()
            cell.positions.pop("T")             # it flew off the table
        motion.effect = effect
        return motion
    monkeypatch.setattr(cell, "strike", strike_sending_t_off)
    result = run(RunOptions(tree="scatter_once", formation="three-a", log_dir=tmp_path,
                            record=False, progress=False), cell_factory=lambda inputs: cell)
    assert result.status == "FAILURE" and result.exit_code == 1
    assert "lost: T missing from view" in result.summary["error"]


# --- Ctrl-C / SIGTERM to a `soma-bt run` process -------------------------------------------------

def soma_bt_run(tmp_path: Path, tree: str) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != "RERUN"}
    env["PYTHONUNBUFFERED"] = "1"
    return subprocess.Popen([*soma_bt_command(), "run", "--tree", tree, "--formation", "three-a",
                             "--gap", "0", "--no-images", "--summary", str(tmp_path / "s.json"),
                             "--recording", str(tmp_path / "r.rrd")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                            cwd=tmp_path)


@pytest.mark.parametrize("signum, tree, line", [
    (signal.SIGINT, "hybrid", "Perceive: 3 pieces"),         # while the strike is planned
    (signal.SIGTERM, "pure_push", "ExecutePush: pushing"),    # mid-push
    (signal.SIGTERM, "pure_push", "picking V"),               # mid-pick
])
def test_signal_to_a_soma_bt_run_process_writes_summary_and_recording(tmp_path, signum, tree,
                                                                      line):
    # (a second signal while the run stops is tested in-process below: from outside, it
    # cannot be timed to land there)
    proc = soma_bt_run(tmp_path, tree)
    assert proc.stdout is not None
    seen = []
    for text in proc.stdout:
        seen.append(text)
        if line in text:
            proc.send_signal(signum)
            break
    try:
        rest, _ = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    code, words = next((c, w) for sig, c, w in STOP_SIGNALS if sig == signum)
    assert proc.returncode == code, "".join(seen) + rest
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["status"] != "SUCCESS" and s["error"] == words
    assert f"run: {words}" in log_texts(tmp_path / "r.rrd")


@pytest.mark.parametrize("first", [signal.SIGINT, signal.SIGTERM])
def test_a_second_signal_while_the_run_stops_does_not_lose_the_summary(monkeypatch, tmp_path,
                                                                         first):
    cell = FakeCell(THREE_CLUSTERED)
    install_fakes(monkeypatch, cell)
    real_push, real_stop = cell.push, cell.stop

    def push(*args):
        os.kill(os.getpid(), first)
        return real_push(*args)

    def stop():
        os.kill(os.getpid(), signal.SIGINT)   # Ctrl-C again while the robot is being stopped
        real_stop()
    monkeypatch.setattr(cell, "push", push)
    monkeypatch.setattr(cell, "stop", stop)
    result = run(RunOptions(tree="pure_push", formation="three-a", progress=False,
                            summary=tmp_path / "s.json", recording=tmp_path / "r.rrd"),
                 cell_factory=lambda inputs: cell)
    words = "interrupted (SIGINT)" if first == signal.SIGINT else "terminated (SIGTERM)"
    assert result.exit_code == (130 if first == signal.SIGINT else 143)
    assert json.loads((tmp_path / "s.json").read_text())["error"] == words
    assert f"run: {words}" in log_texts(tmp_path / "r.rrd")
    assert "stop" in cell.calls and cell.closed


def test_ctrl_c_while_the_cell_is_set_up_writes_summary_and_recording(monkeypatch, tmp_path):
    # e.g. while the ur backend connects (up to connect_timeout_s): nothing has moved yet
    cell = FakeCell(THREE_CLUSTERED)
    install_fakes(monkeypatch, cell)

    def connecting(inputs):
        os.kill(os.getpid(), signal.SIGINT)
        return cell
    result = run(RunOptions(tree="pure_push", formation="three-a", progress=False,
                            summary=tmp_path / "s.json", recording=tmp_path / "r.rrd"),
                 cell_factory=connecting)
    s = json.loads((tmp_path / "s.json").read_text())
    assert result.exit_code == 130 and s["error"] == "interrupted (SIGINT)"
    assert s["status"] == "INVALID" and s["counts"]["ticks"] == 0
    assert "run: interrupted (SIGINT)" in log_texts(tmp_path / "r.rrd")


# --- Ctrl-C / SIGTERM during a ur run against the fake controller ------------------------------

@pytest.fixture
def fake_ur() -> Iterator[object]:
    from soma_bt.cell.fake_ur.launcher import FakeUr

    skip_if_ports_busy()
    with FakeUr(time_scale=5.0) as fake:
        yield fake


# Each stopping signal, the exit code it gives and the summary's error. (SIGINT failed in the
# test below whenever the suite ran as a background job, which starts with SIGINT ignored,
# until the run took SIGINT over: tests/test_run.py covers that case on its own.)
STOP_SIGNALS = [(signal.SIGINT, 130, "interrupted (SIGINT)"),
                (signal.SIGTERM, 143, "terminated (SIGTERM)")]


@pytest.mark.realtime
@pytest.mark.parametrize("signum, code, words", STOP_SIGNALS)
def test_signal_during_a_ur_push_stops_the_robot_and_writes_everything(tmp_path, fake_ur,
                                                                        signum, code, words):
    from soma_bt.cell.ur.backend import UrCell
    from soma_bt.cell.ur.camera import SimulatedCamera

    seen: dict[str, object] = {}

    class Cell(UrCell):
        def push(self, *args, **kwargs):
            motion = super().push(*args, **kwargs)
            seen.setdefault("push", time.monotonic())
            seen.setdefault("q_push", fake_joints(fake_ur))
            return motion

        def tcp_position(self):               # called on every tick, in the main thread
            if "push" in seen and "signal" not in seen and \
                    time.monotonic() - seen["push"] > 0.4:
                seen["q_signal"] = fake_joints(fake_ur)
                seen["signal"] = time.monotonic()
                os.kill(os.getpid(), signum)
            return super().tcp_position()

        def stop(self) -> None:
            seen.setdefault("stopped", time.monotonic())
            super().stop()

        def close(self) -> None:              # still connected: is the arm standing still?
            seen["q_close"] = [fake_joints(fake_ur)]
            time.sleep(0.2)
            seen["q_close"].append(fake_joints(fake_ur))
            super().close()

    progress = io.StringIO()
    result = run(RunOptions(tree="pure_push", formation="three-a", backend="ur",
                            cell=ur_cell_file(tmp_path), summary=tmp_path / "s.json",
                            recording=tmp_path / "r.rrd", max_ticks=6000),
                 out=progress, cell_factory=lambda inputs: Cell(
                     inputs.cfg, camera=SimulatedCamera(inputs.cfg, inputs.formation)))
    assert result.exit_code == code and "signal" in seen, (
        sorted(seen), result.summary["error"], result.summary["counts"],
        progress.getvalue()[-3000:])
    assert seen["q_signal"] != seen["q_push"]                 # the arm was moving
    assert seen["stopped"] - seen["signal"] < 1.0
    assert seen["q_close"][0] == seen["q_close"][1]            # stopped, before disconnecting
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["error"] == words and s["backend"] == "ur" and s["counts"]["pushes"] == 1
    assert f"run: {words}" in log_texts(tmp_path / "r.rrd")


UR_RUN = """
import sys
from pathlib import Path

import numpy as np
from soma_bt.run import RunOptions, run
from soma_bt.cell.ur.backend import UrCell
from soma_bt.cell.ur.camera import SimulatedCamera
out = Path(sys.argv[1])
result = run(RunOptions(tree="pure_push", formation="three-a", backend="ur", cell=out / "cell.toml",
                        summary=out / "s.json", recording=out / "r.rrd", images=False),
             cell_factory=lambda inputs: UrCell(inputs.cfg, camera=SimulatedCamera(
                 inputs.cfg, inputs.formation)))
sys.exit(result.exit_code)
"""


@pytest.mark.realtime
@pytest.mark.parametrize("signum, code, words", STOP_SIGNALS)
def test_signal_to_the_whole_process_group_stops_the_arm_through_the_link(tmp_path, fake_ur,
                                                                           signum, code, words):
    # A terminal's Ctrl-C (and a supervisor's stop) reaches every process of the run, the
    # ur_rtde link process too: it used to die at once, so no stopL reached the controller.
    ur_cell_file(tmp_path)
    env = {k: v for k, v in os.environ.items() if k != "RERUN"}
    env["PYTHONUNBUFFERED"] = "1"
    proc = subprocess.Popen([sys.executable, "-c", UR_RUN, str(tmp_path)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    assert proc.stdout is not None
    seen = []
    for text in proc.stdout:
        seen.append(text)
        if "ExecutePush: pushing" in text:
            time.sleep(0.5)                                   # the arm is on its way
            at_signal = fake_ur.dashboard("fake state")
            os.killpg(proc.pid, signum)
            break
    try:
        rest, _ = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        raise
    output = "".join(seen) + rest
    assert proc.returncode == code, output[-3000:]
    assert "Traceback" not in output
    after = fake_ur.dashboard("fake state")
    count = int(parse_fake_state(at_signal)["commands"])
    state = parse_fake_state(after)
    new = [int(c) for c in state["last"].split(",")][-(int(state["commands"]) - count):]
    assert 33 in new and new[-1] == 255, (at_signal, after)   # stopL, then stopScript
    assert json.loads((tmp_path / "s.json").read_text())["error"] == words
    assert f"run: {words}" in log_texts(tmp_path / "r.rrd")


# --- bad input: refused before anything connects or moves --------------------------------------

@pytest.mark.parametrize("what, words", [
    ("formation", "Q: unknown letter"),
    ("tree", "unknown node <Grab>"),
    ("inject", "faults are injected on the sim backend only"),
])
def test_ur_run_with_bad_input_exits_2_without_connecting(tmp_path, capsys, what, words):
    formation = tmp_path / "f.toml"
    formation.write_text('name = "f"\nlayers = ["""\nVV.\nV.Q\n"""]\n')
    tree = tmp_path / "t.xml"
    tree.write_text('<root BTCPP_format="4"><BehaviorTree ID="t"><Grab/></BehaviorTree></root>')
    extra = {"formation": ["--formation", str(formation)], "tree": ["--tree", str(tree)],
             "inject": ["--inject", "slip@1"]}[what]
    with rtde_listener() as (host, listener):
        code = main(["run", "--backend", "ur", "--cell", str(ur_cell_file(tmp_path, host)),
                     "--quiet", "--no-recording", "--summary", str(tmp_path / "s.json"),
                     "--hsv", "builtin", *extra])
        with pytest.raises(BlockingIOError):
            listener.accept()                                 # nobody connected
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and words in err[0]
    assert not (tmp_path / "s.json").exists()


@pytest.mark.parametrize("body, words", [
    ("[safety]\nmax_strike_speed_mps = 9.0\n",
     "safety.max_strike_speed_mps: must be <= 3.0, got 9.0"),
    ("[safety]\nmax_speed_mps = 1.0\nmax_strike_speed_mps = 0.8\n",
     "safety.max_strike_speed_mps: must be at least safety.max_speed_mps"),
    ("[safety]\nmax_accel_mps2 = 80.0\n", "safety.max_accel_mps2: must be <= 50.0, got 80.0"),
])
def test_sim_run_with_out_of_envelope_speed_caps_exits_2(tmp_path, capsys, body, words):
    cell = tmp_path / "cell.toml"
    cell.write_text(body)
    code = main([*SIM, "--no-recording", "--summary", str(tmp_path / "s.json"),
                 "--cell", str(cell)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err == [f"{cell}: {words}"]
    assert not (tmp_path / "s.json").exists()


def test_demo_strike_above_the_cap_is_refused_before_it_moves(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--formation", "three-a", "--speed", "9", "--out", str(out)]) == 2
    lines = capsys.readouterr().out.splitlines()
    assert [ln for ln in lines if "exceeds" in ln] == [
        "safety: max_strike_speed_mps: strike: speed 9.000 m/s exceeds the cap 1.500 m/s"]
    assert not (out / "after.png").exists() and not (out / "state.json").exists()
