"""Whole hybrid runs of the `ur` backend through `soma_bt.run.run` against the fake controller:
a digital twin (pybullet pieces moved by a UR5 that follows the controller's joints) makes the
run succeed; a protective stop or a dropped connection mid-push fails the tree within 1 s with
the error in the summary and the recording."""

from __future__ import annotations

import io
import threading
import time

import pytest
from test_recording_helpers import log_texts
from test_ur_helpers import skip_if_ports_busy, ur_cell_file

from soma_bt.cell.fake_ur.launcher import FakeUr
from soma_bt.cell.ur.backend import UrCell
from soma_bt.cell.ur.camera import SimulatedCamera
from soma_bt.cell.ur.twin import DigitalTwin
from soma_bt.run import RunOptions, run

# These tests talk to the fake UR controller in real time on the standard UR ports
# (ur_rtde cannot change them): `make test` runs them alone, one at a time.
pytestmark = pytest.mark.realtime


@pytest.fixture(autouse=True)
def standard_ports():
    skip_if_ports_busy()


def test_whole_hybrid_run_through_the_fake_controller(tmp_path):
    twins: list[DigitalTwin] = []

    def factory(inputs):
        twin = DigitalTwin(inputs.cfg, inputs.formation)
        twins.append(twin)
        return UrCell(inputs.cfg, camera=twin, gripper=twin.gripper,
                      state_listeners=[twin.observe])

    # time_scale 1 (real time): the twin rebuilds the strike from the polls of the joints, so
    # the denser they are the more faithful it is. At 5 the polls grew 0.1-0.6 s apart and a
    # strike mis-interpolated from two or three samples sometimes threw T out of the
    # workspace; at 2 (polls up to 0.08 s apart) the 0.97 m/s strike on L left T at y 0.21-0.31
    # m in 11 runs, out of the workspace (y < 0.245) in 3 of them, once out of view; at 1, at
    # y 0.293-0.300 in 4
    with FakeUr(time_scale=1.0):
        result = run(RunOptions(tree="hybrid", formation="three-a", backend="ur",
                                cell=ur_cell_file(tmp_path), summary=tmp_path / "s.json",
                                recording=tmp_path / "r.rrd", max_ticks=6000),
                     out=io.StringIO(), cell_factory=factory)
    s = result.summary
    assert result.status == "SUCCESS", (s["error"], f"the twin's longest gap between polls "
                                        f"in motion: {twins[0].max_motion_span_s:.3f} s")
    assert s["backend"] == "ur" and s["counts"]["picks"] == 3 and s["counts"]["scatters"] == 1
    assert sorted(twins[0].placed) == ["L", "T", "V"] and twins[0].lost() == []
    assert s["times"]["robot_s"] > 10.0 and s["error"] is None
    assert [p["piece"] for p in s["picks"]] == twins[0].placed


@pytest.mark.parametrize("fault, words", [
    ("protective_stop", "protective stop"),
    ("drop", "connection to the controller lost"),
])
def test_fault_mid_push_fails_the_tree_within_a_second(tmp_path, fault, words):
    times: dict[str, float] = {}
    fake = FakeUr(time_scale=5.0)

    class Cell(UrCell):
        def push(self, *args, **kwargs):
            motion = super().push(*args, **kwargs)
            if "push" not in times:
                def inject() -> None:
                    times["fault"] = time.monotonic()
                    fake.inject_now(fault)
                times["push"] = time.monotonic()
                threading.Timer(0.4, inject).start()
            return motion

        def stop(self) -> None:
            times.setdefault("stopped", time.monotonic())
            super().stop()

    with fake:
        result = run(RunOptions(tree="hybrid", formation="three-a", backend="ur",
                                cell=ur_cell_file(tmp_path), summary=tmp_path / "s.json",
                                recording=tmp_path / "r.rrd", max_ticks=6000),
                     out=io.StringIO(),
                     cell_factory=lambda inputs: Cell(inputs.cfg, camera=SimulatedCamera(
                         inputs.cfg, inputs.formation)))
    assert result.status == "FAILURE" and result.exit_code == 1
    assert times["stopped"] - times["fault"] < 1.0
    error = result.summary["error"]
    assert words in error and result.summary["counts"]["pushes"] == 1
    texts = log_texts(tmp_path / "r.rrd")
    at = next(i for i, text in enumerate(texts) if words in text)
    assert at > 0
    # the recording says which leg of the push the arm was in when the fault came
    legs = [t for t in texts[:at] if t.startswith("ExecutePush: push")]
    assert legs and legs[-1].split(": ", 1)[1] in (
        "push: up to the transit height", "push: across", "push: down", "push: fingers closed",
        "push line", "push: lift")
