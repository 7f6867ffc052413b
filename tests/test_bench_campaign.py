"""Bench campaigns: a tiny real campaign writes every output, resume skips completed rows,
a run that raises / dies / hangs becomes a failed row, bad CLI input exits 2."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from soma_bt.bench import campaign
from soma_bt.bench.campaign import (
    BenchInputError,
    FormationSpec,
    Job,
    Settings,
    execute_job,
    load_rows,
    plan_formations,
    plan_jobs,
    run_campaign,
)
from soma_bt.bench.report import PLOTS
from soma_bt.soma.formation import save_formation


def exploding_run(options: object) -> None:
    """A run function that raises (resolved by name inside a worker process)."""
    raise RuntimeError("boom inside the run")


def dying_run(options: object) -> None:
    """A run function whose process dies outright."""
    os._exit(3)


def hanging_run(options: object) -> None:
    """A run function that never returns on its own."""
    time.sleep(60)


def bench(argv: list[str]) -> int:
    """`soma-bt bench ARGV` through the command's own entry point."""
    from soma_bt.cli import main

    return main(["bench", *argv])


JOB = Job("scatter_once", "scatter_once", FormationSpec("three-a", "three-a", 3, "shipped"), 0,
          0.0)


def test_tiny_campaign_writes_everything_and_resumes(tmp_path: Path, capsys) -> None:
    out = tmp_path / "campaign"
    argv = ["--trees", "scatter_once", "--formations", "three-a", "three-b", "--seeds", "2",
            "--gap", "0", "--jobs", "2", "--out", str(out)]
    assert bench(argv) == 0
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert len(rows) == 2   # at gap 0 a second seed would only repeat the run
    assert sorted(r["key"] for r in rows) == ["scatter_once|three-a|0|0",
                                              "scatter_once|three-b|0|0"]
    for r in rows:
        assert r["status"] not in ("ERROR", "TIMEOUT"), r["error"]
        assert r["counts"]["scatters"] == 1 and Path(r["summary"]).is_file()
        assert isinstance(r["success"], bool) and r["recording"] is None
        assert r["times"]["wall_s"] > 0 and r["concurrency"] == 2
    table = (out / "table.md").read_text()
    assert "| scatter_once | 3 | 0 | 2 |" in table
    assert "30.28 s" in table and "6.71 s" in table and "1 of 7" in table  # the paper beside
    with (out / "table.csv").open() as fh:
        lines = list(csv.DictReader(fh))
    assert len(lines) == 1 and lines[0]["runs"] == "2" and lines[0]["tree"] == "scatter_once"
    for plot in PLOTS:
        assert (out / plot).stat().st_size > 1000
    assert not list(out.rglob("*.rrd"))  # recordings are off by default
    capsys.readouterr()

    before = (out / "results.jsonl").read_text()
    assert bench(argv) == 0
    assert "2 already done, 0 run now" in capsys.readouterr().out
    assert (out / "results.jsonl").read_text() == before


def test_exception_in_a_run_becomes_a_failed_row_in_process(tmp_path: Path) -> None:
    row = execute_job(JOB, Settings(tmp_path), runner=exploding_run)
    assert row["status"] == "ERROR" and row["success"] is False
    assert row["error"] == "RuntimeError: boom inside the run"
    assert row["key"] == "scatter_once|three-a|0|0"


def test_a_bench_run_leaves_ctrl_c_to_the_campaign(tmp_path: Path) -> None:
    """A worker ignores SIGINT and its runs do not take it over: the parent decides what Ctrl-C
    means (a run interrupted inside a worker would be booked as a failed row)."""
    seen: list[bool] = []

    def looking_run(options) -> None:
        seen.append(options.sigint_stops)
        raise RuntimeError("seen")
    execute_job(JOB, Settings(tmp_path), runner=looking_run)
    assert seen == [False]


def test_run_over_its_timeout_becomes_a_timeout_row(tmp_path: Path) -> None:
    t0 = time.monotonic()
    row = execute_job(JOB, Settings(tmp_path, timeout_s=0.3), runner=hanging_run)
    assert time.monotonic() - t0 < 5
    assert row["status"] == "TIMEOUT" and not row["success"]
    assert "exceeded" in row["error"]


def test_crashing_runs_in_workers_never_stop_the_campaign(tmp_path: Path) -> None:
    forms = [FormationSpec("three-a", "three-a", 3, "shipped")]
    jobs = plan_jobs(["scatter_once"], forms, 2, [0.2])   # seeds 0 and 1
    boom = Settings(tmp_path, runner="test_bench_campaign:exploding_run")
    outcome = run_campaign(jobs, boom, 2)
    assert [r["status"] for r in outcome.new_rows] == ["ERROR", "ERROR"]
    assert all("boom inside the run" in r["error"] for r in outcome.new_rows)
    assert len(load_rows(tmp_path / "results.jsonl")) == 2

    # Completed (even failed) rows are skipped; --retry-errors reruns them.
    assert run_campaign(jobs, boom, 2).skipped == 2
    dead = Settings(tmp_path, runner="test_bench_campaign:dying_run")
    outcome = run_campaign(jobs, dead, 1, retry_errors=True)
    assert len(outcome.new_rows) == 2  # the dead worker was replaced for the second run
    assert all(r["status"] == "ERROR" and "worker died" in r["error"]
               for r in outcome.new_rows)


def test_a_formation_that_does_not_fit_the_cell_is_refused_before_the_campaign(
        tmp_path: Path) -> None:
    off = tmp_path / "off.toml"
    off.write_text('name = "off"\ncentre = [5.0, 5.0]\nlayers = ["""\nVV\nV.\n"""]\n')
    with pytest.raises(BenchInputError, match="V: 3 of its 3 cubes lie outside the workspace"):
        plan_formations([3], [str(off)], 0, tmp_path)


def test_random_formations_are_seeded_flat_and_mixed(tmp_path: Path) -> None:
    specs = plan_formations([4], [], 3, tmp_path)
    assert [s.label for s in specs] == ["random-4-s0-flat", "random-4-s1", "random-4-s2-flat"]
    assert all(Path(s.source).is_file() and s.pieces == 4 for s in specs)
    shipped = plan_formations([3], None, 0, tmp_path)
    assert {s.label for s in shipped} == {"three-a", "three-b", "three-c"}
    jobs = plan_jobs(["hybrid", "pure_push"], shipped, 2, [0.0, 0.2])
    assert len(jobs) == 3 * 2 * (1 + 2) and len({j.key for j in jobs}) == len(jobs)
    assert {(j.seed, j.gap) for j in jobs} == {(0, 0.0), (0, 0.2), (1, 0.2)}


@pytest.mark.parametrize("argv", [
    ["--trees", "no_such_tree"],
    ["--formations", "no-such-formation"],
    ["--gap", "1.5"],
    ["--pieces", "9"],
    ["--seeds", "0"],
    ["--jobs", "0"],
    ["--pieces", "5"],  # no formation of 5 pieces shipped and no --random
    ["--report-only"],  # nothing to report yet
    ["--gap", "0,0.2,0.20"],  # the same runs twice
])
def test_bad_input_exits_2(tmp_path: Path, argv: list[str], capsys) -> None:
    assert bench([*argv, "--out", str(tmp_path / "x")]) == 2
    assert capsys.readouterr().err.strip()
    assert not (tmp_path / "x" / "results.jsonl").exists()


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="no /proc here")
def test_an_out_dir_that_cannot_be_made_exits_2_before_anything_runs(capsys) -> None:
    # /proc looks writable to the checks (to root) yet takes no new directory: a traceback
    assert bench(["--trees", "scatter_once", "--formations", "three-a", "--gap", "0",
                  "--out", "/proc/soma-bt-bench"]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith(
        "--out /proc/soma-bt-bench: cannot be made: ")


def test_report_only_refuses_a_results_line_that_is_not_a_row(tmp_path: Path, capsys) -> None:
    (tmp_path / "results.jsonl").write_text('{"key": "a|b|0|0"\n{"key": "c"}\n')
    assert bench(["--report-only", "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err.startswith(f"{tmp_path / 'results.jsonl'}:1: not a results row")


def test_every_bad_option_is_named_at_once(tmp_path: Path, capsys) -> None:
    # the formations' problems came only once the rest passed, as '<shipped:NAME>: ...'
    assert bench(["--trees", "nosuch", "--formations", "three-a,three-b", "nosuch",
                  "--jobs", "0", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0] == "--jobs 0: must be at least 1"
    assert err[1].startswith("--trees nosuch: no shipped tree of that name")
    assert err[2].startswith("--formations three-a,three-b: no shipped formation") and \
        err[2].endswith("(--formations takes names separated by spaces)")
    assert err[3].startswith("--formations nosuch: no shipped formation")
    assert len(err) == 4 and not (tmp_path / "x").exists()
    afile = tmp_path / "afile"
    afile.write_text("")
    assert bench(["--report-only", "--out", str(afile)]) == 2
    assert capsys.readouterr().err.strip() == f"--out {afile}: is a file, not a directory"


@pytest.mark.parametrize("under", ["", "sub"])
def test_an_out_dir_that_is_a_file_exits_2_before_anything_runs(tmp_path: Path, under: str,
                                                                capsys) -> None:
    afile = tmp_path / "afile"
    afile.write_text("not a directory\n")
    out = afile / under if under else afile
    assert bench(["--trees", "scatter_once", "--formations", "three-a", "--out", str(out)]) == 2
    assert f"{afile} is a file, not a directory" in capsys.readouterr().err
    assert afile.read_text() == "not a directory\n"


def test_unparsable_numbers_exit_2(tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as exc:
        bench(["--gap", "zero", "--out", str(tmp_path)])
    assert exc.value.code == 2


def stuck_run(options: object) -> None:
    """A run stuck where the in-process deadline cannot reach it (SIGALRM blocked)."""
    import signal

    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGALRM})
    time.sleep(60)


def test_a_hung_worker_is_killed_and_its_run_recorded_as_timeout(tmp_path: Path) -> None:
    jobs = plan_jobs(["scatter_once"], [FormationSpec("three-a", "three-a", 3, "shipped")], 1,
                     [0.0])
    settings = Settings(tmp_path, timeout_s=0.5, kill_grace_s=1.0,
                        runner="test_bench_campaign:stuck_run")
    t0 = time.monotonic()
    outcome = run_campaign(jobs, settings, 1)
    assert time.monotonic() - t0 < 20
    (row,) = outcome.new_rows
    assert row["status"] == "TIMEOUT" and "worker killed" in row["error"]


def test_progress_bar_rewrites_one_line_on_a_tty_and_prints_lines_otherwise() -> None:
    import io

    from soma_bt.bench.campaign import ProgressBar

    tty = io.StringIO()
    bar = ProgressBar(4, tty, tty=True)
    bar.update(0, 0, 2, force=True)
    bar.t0 -= 10.0  # pretend 10 s went by
    bar.update(2, 1, 2, force=True)
    bar.close()
    text = tty.getvalue()
    assert text.count("\r") == 2 and text.endswith("\n") and text.count("\n") == 1
    assert "2/4" in text and "ok 1  fail 1" in text and "ETA 10s" in text

    log = io.StringIO()
    bar = ProgressBar(4, log, tty=False, interval_s=3600)
    bar.update(0, 0, 1)
    bar.update(1, 1, 1)  # throttled
    bar.update(4, 4, 0, force=True)
    lines = log.getvalue().splitlines()
    assert len(lines) == 2 and "\r" not in log.getvalue() and "4/4" in lines[-1]


def quick_run(options: object) -> object:
    """A run function that returns a made-up scatter_once result at once."""
    from types import SimpleNamespace

    block = {"piece": "V", "quaternion": [0, 0, 0, 1], "cubes": [[0.0, 0.45, 0.0125]]}
    summary = {"tree": "scatter_once", "status": "SUCCESS", "cube_size": 0.025,
               "clearance": 0.02, "workspace": {"min": [-0.22, 0.28], "max": [0.22, 0.62]},
               "counts": {"scatters": 1, "pushes": 0, "picks": 0, "perceptions": 2, "ticks": 3},
               "times": {"singulation_s": 1.0, "robot_s": 1.0, "compute_s": 0.1,
                         "total_s": 1.0},
               "initial": {"blocks": [block]}, "after_scatter": {"blocks": [block]},
               "picks": [], "lost": [], "error": None, "recording": None}
    return SimpleNamespace(summary=summary, summary_path=options.summary, context=None)


def test_interrupted_campaign_resumes_where_it_stopped(tmp_path: Path) -> None:
    forms = [FormationSpec(f"f{i}", "three-a", 3, "shipped") for i in range(4)]
    jobs = plan_jobs(["scatter_once"], forms, 1, [0.0])
    settings = Settings(tmp_path, runner="test_bench_campaign:quick_run")

    def stop(row: dict) -> None:
        raise KeyboardInterrupt  # Ctrl-C right after the first row was written

    first = run_campaign(jobs, settings, 1, on_row=stop)
    assert first.interrupted and len(first.new_rows) == 1
    assert len(load_rows(tmp_path / "results.jsonl")) == 1
    second = run_campaign(jobs, settings, 2)
    assert not second.interrupted and second.skipped == 1 and len(second.new_rows) == 3
    rows = load_rows(tmp_path / "results.jsonl")
    assert sorted(rows) == sorted(j.key for j in jobs)
    assert all(r["success"] for r in rows.values())


def test_sigterm_stops_a_campaign_like_ctrl_c(tmp_path: Path) -> None:
    forms = [FormationSpec(f"f{i}", "three-a", 3, "shipped") for i in range(3)]
    jobs = plan_jobs(["scatter_once"], forms, 1, [0.0])
    settings = Settings(tmp_path, runner="test_bench_campaign:quick_run")
    before = signal.getsignal(signal.SIGTERM)

    def terminate(row: dict) -> None:
        os.kill(os.getpid(), signal.SIGTERM)  # `kill` right after the first row was written

    first = run_campaign(jobs, settings, 1, on_row=terminate)
    assert first.interrupted and len(first.new_rows) == 1
    assert len(load_rows(tmp_path / "results.jsonl")) == 1
    assert signal.getsignal(signal.SIGTERM) == before      # the handler is put back


def test_kill_int_stops_a_campaign_started_with_sigint_ignored(tmp_path: Path) -> None:
    # a bench started in the background of a script inherits SIGINT ignored: `kill -INT`
    # went unheard and the campaign ran to its end
    forms = [FormationSpec(f"f{i}", "three-a", 3, "shipped") for i in range(3)]
    jobs = plan_jobs(["scatter_once"], forms, 1, [0.0])
    settings = Settings(tmp_path, runner="test_bench_campaign:quick_run")
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        first = run_campaign(jobs, settings, 1,
                             on_row=lambda row: os.kill(os.getpid(), signal.SIGINT))
        assert first.interrupted and len(first.new_rows) == 1
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN   # put back as it was
    finally:
        signal.signal(signal.SIGINT, before)


def test_a_results_line_that_is_not_a_row_is_refused_naming_it(tmp_path: Path) -> None:
    # skipped before: the run vanished from the tables and a resume ran it again unasked
    forms = [FormationSpec(f"f{i}", "three-a", 3, "shipped") for i in range(2)]
    jobs = plan_jobs(["scatter_once"], forms, 1, [0.0])
    run_campaign(jobs, Settings(tmp_path, runner="test_bench_campaign:quick_run"), 1)
    results = tmp_path / "results.jsonl"
    good = results.read_text().splitlines()
    results.write_text(good[0][:100] + "\n" + good[1] + "\n")
    with pytest.raises(campaign.BenchInputError,
                       match=rf"{results}:1: not a results row \("):
        load_rows(results)
    results.write_text(good[0] + "\n" + good[1][:100])     # torn last line: skipped
    assert list(load_rows(results)) == [json.loads(good[0])["key"]]


def _children(pid: int) -> list[int]:
    """The pids whose parent is `pid` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="no /proc here")
def test_workers_end_soon_after_a_campaign_killed_outright(tmp_path: Path) -> None:
    # SIGKILL on the bench left its worker running its run to the end under init
    proc = subprocess.Popen([sys.executable, "-m", "soma_bt.bench", "--trees", "scatter_once",
                             "--formations", "three-a", "three-b", "--gap", "0", "--jobs", "1",
                             "--no-calibrate", "--out", str(tmp_path)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    log = tmp_path / "logs" / "worker-0.log"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and "--- " not in (log.read_text() if log.is_file()
                                                          else ""):
        time.sleep(0.1)
    workers = _children(proc.pid)
    assert workers, "the worker did not start its first run"
    proc.kill()
    proc.wait(10)
    deadline = time.monotonic() + 3       # its run alone takes longer (planning ~7 s)
    while time.monotonic() < deadline and any(Path(f"/proc/{w}").exists() for w in workers):
        time.sleep(0.1)
    left = [w for w in workers if Path(f"/proc/{w}").exists()
            and Path(f"/proc/{w}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]
    assert not left, f"workers {left} outlived the campaign"
    assert not (tmp_path / "results.jsonl").exists() or \
        len(load_rows(tmp_path / "results.jsonl")) <= 1


def params_run(options: object) -> object:
    """quick_run, reporting in its summary's error field which parameter file it planned with."""
    result = quick_run(options)
    result.summary["error"] = f"params={options.params}"
    return result


def test_runs_at_a_reality_gap_plan_with_parameters_estimated_once_per_reality(
        tmp_path: Path, monkeypatch) -> None:
    calibrated: list[tuple[int, float]] = []

    def fake_calibrate(out_dir: Path, seed: int, gap: float, cell: Path | None = None) -> Path:
        assert cell is None           # the built-in cell
        calibrated.append((seed, gap))
        path = campaign.params_path(out_dir, seed, gap)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("# test\n")
        return path

    monkeypatch.setattr(campaign, "calibrate", fake_calibrate)
    forms = [FormationSpec(f"f{i}", "three-a", 3, "shipped") for i in range(2)]
    jobs = plan_jobs(["scatter_once"], forms, 2, [0.0, 0.2])
    settings = Settings(tmp_path, runner="test_bench_campaign:params_run", calibrate=True)
    run_campaign(jobs, settings, 2)
    assert sorted(calibrated) == [(0, 0.2), (1, 0.2)]  # once per reality, none at gap 0
    rows = load_rows(tmp_path / "results.jsonl")
    assert len(rows) == 6   # seeds 0 and 1 at gap 0.2, seed 0 alone at gap 0
    for r in rows.values():
        expected = (str(campaign.params_path(tmp_path, r["seed"], 0.2)) if r["gap"] > 0
                    else None)
        assert r["error"] == f"params={expected}"
        assert r["params"] == (expected or "nominal")
    # A resumed campaign plans with the same estimates: nothing is calibrated again.
    calibrated.clear()
    jobs_more = plan_jobs(["scatter_once"], [*forms, FormationSpec("f2", "three-a", 3,
                                                                   "shipped")], 2, [0.2])
    run_campaign(jobs_more, settings, 1)
    assert calibrated == []
    # Without calibration every run plans with the nominal parameters.
    row = execute_job(jobs[1], Settings(tmp_path / "nominal"), runner=params_run)
    assert jobs[1].gap == 0.2 and row["params"] == "nominal" and row["error"] == "params=None"


def test_calibrate_estimates_the_reality_of_a_seed_and_gap_once(tmp_path: Path) -> None:
    """The bench's calibration runs the simulated §4 experiments of that reality: its file
    reads back, is closer to the reality's true values than the nominal ones are, and a
    second call keeps it. (One strike and one pair collision, not the default seven pieces'
    experiments: the estimate of every piece is tested in test_calibration; all seven took
    2 minutes here, these 13 s.)"""
    from soma_bt.cell.config import CellConfig
    from soma_bt.physics.calibration import CalibrationPlan
    from soma_bt.physics.params import draw_true_params, load_params, nominal_params

    letters = ("L",)
    plan = CalibrationPlan(strike_letters=letters, pairs=(("T", "L"),))
    path = campaign.calibrate(tmp_path, 0, 0.2, plan)
    assert path == campaign.params_path(tmp_path, 0, 0.2) and path.is_file()
    cfg = CellConfig()
    nominal = nominal_params(cfg)
    cfg.reality.gap = 0.2
    true = draw_true_params(cfg, 0)
    est = load_params(path, nominal)
    for name in ("restitution_piece_gripper", "restitution_piece_piece"):
        e, t, n = getattr(est, name), getattr(true, name), getattr(nominal, name)
        assert abs(e - t) / t < 0.1 and abs(e - t) < abs(n - t), (name, e, t, n)
    for k in letters:
        t = true.friction_piece_table[k]
        assert abs(est.friction_piece_table[k] - t) / t < 0.1, k
    stamp = path.stat().st_mtime_ns
    assert campaign.calibrate(tmp_path, 0, 0.2) == path and path.stat().st_mtime_ns == stamp


def test_true_params_script_writes_the_files_a_campaign_plans_with(tmp_path: Path) -> None:
    """benchmarks/true_params.py (a diagnostic) writes each reality's true values where the
    bench keeps a reality's estimate, so the bench plans with them and calibrates nothing;
    it prints each estimate beside the truth."""
    from soma_bt.cell.config import CellConfig
    from soma_bt.physics.params import draw_true_params, load_params, nominal_params

    est_dir = tmp_path / "est"
    est = campaign.params_path(est_dir, 1, 0.2)
    est.parent.mkdir(parents=True)
    est.write_text("friction_piece_piece = 0.3\n")
    script = Path(__file__).parents[1] / "benchmarks" / "true_params.py"
    out = subprocess.run([sys.executable, str(script), "--out", str(tmp_path / "camp"),
                          "--seeds", "2", "--estimates", str(est_dir)],
                         capture_output=True, text=True, check=True).stdout
    cfg = CellConfig()
    cfg.reality.gap = 0.2
    for seed in (0, 1):
        path = campaign.params_path(tmp_path / "camp", seed, 0.2)
        true = draw_true_params(cfg, seed)
        back = load_params(path, nominal_params(cfg))
        assert back.friction_piece_piece == true.friction_piece_piece
        assert back.mass_kg == true.mass_kg
        assert back.friction_piece_table == true.friction_piece_table
        stamp = path.stat().st_mtime_ns
        assert campaign.calibrate(tmp_path / "camp", seed, 0.2) == path     # kept, not run
        assert path.stat().st_mtime_ns == stamp
    true1 = draw_true_params(cfg, 1).friction_piece_piece
    assert (f"friction_piece_piece: true {true1:.4g}, estimate 0.3 "
            f"({100 * (0.3 / true1 - 1):+.1f} %)") in out
    assert out.count("friction_piece_piece:") == 1          # seed 0 has no estimate there


def test_a_torn_last_line_is_dropped_so_the_resumed_row_is_kept(tmp_path: Path) -> None:
    """A campaign killed while writing a row leaves a line without its newline; the next row
    appended must not be glued to it (and lost from the table)."""
    forms = [FormationSpec(f"f{i}", "three-a", 3, "shipped") for i in range(2)]
    jobs = plan_jobs(["scatter_once"], forms, 1, [0.0])
    settings = Settings(tmp_path, runner="test_bench_campaign:quick_run")
    run_campaign(jobs[:1], settings, 1)
    results = tmp_path / "results.jsonl"
    whole = results.read_text()
    results.write_text(whole + whole[:40])   # the second row cut off mid-write
    outcome = run_campaign(jobs, settings, 1)
    assert outcome.skipped == 1 and len(outcome.new_rows) == 1
    assert sorted(load_rows(results)) == sorted(j.key for j in jobs)
    assert results.read_text().endswith("\n") and len(results.read_text().splitlines()) == 2


def test_progress_line_on_a_narrow_terminal_never_wraps() -> None:
    """A rewritten line longer than the terminal wraps, and \\r then only rewrites its last
    row: every update would leave a line behind."""
    import io

    from soma_bt.bench.campaign import ProgressBar

    tty = io.StringIO()
    bar = ProgressBar(12, tty, tty=True, columns=70)
    bar.update(0, 0, 2, force=True)
    bar.note("ERROR: hybrid|seven-a|0|0: boom")
    bar.update(3, 2, 2, force=True)
    bar.close()
    rows = [seg for line in tty.getvalue().split("\n") for seg in line.split("\r")]
    assert rows and max(len(r) for r in rows) <= 70
    assert any(r.startswith("[") and "3/12" in r and "ETA" in r for r in rows)


def test_resuming_with_another_tick_budget_is_refused_before_anything_runs(
        tmp_path: Path, capsys) -> None:
    from soma_bt.bench.campaign import append_row, make_row

    append_row(tmp_path / "results.jsonl", make_row(JOB, wall_s=1.0, status="ERROR",
                                                    error="x", max_ticks=500))
    before = (tmp_path / "results.jsonl").read_text()
    argv = ["--trees", "scatter_once", "--formations", "three-a", "three-b", "--gap", "0",
            "--out", str(tmp_path)]
    assert bench(argv) == 2
    err = capsys.readouterr().err
    assert "its runs had --max-ticks 500, this campaign 20000" in err and "--out" in err
    assert (tmp_path / "results.jsonl").read_text() == before


def test_resume_conflicts_allow_extending_a_campaign_and_name_what_differs(
        tmp_path: Path) -> None:
    from soma_bt.bench.campaign import make_row, resume_conflicts

    three_a = FormationSpec("three-a", "three-a", 3, "shipped")
    done = plan_jobs(["scatter_once"], [three_a], 1, [0.0, 0.2])
    rows = {j.key: make_row(j, wall_s=1.0, status="SUCCESS", max_ticks=20000,
                            params=tmp_path / "p.toml" if j.gap else None) for j in done}
    calibrated = Settings(tmp_path, calibrate=True)
    more = plan_jobs(["scatter_once", "hybrid"], [three_a, FormationSpec(
        "three-b", "three-b", 3, "shipped")], 2, [0.0, 0.2])
    assert resume_conflicts(more, calibrated, rows) == []   # more trees, formations, seeds
    (line,) = resume_conflicts(more, Settings(tmp_path, calibrate=False), rows)
    assert "1 of its runs at gap > 0 planned with parameters estimated" in line
    mine = FormationSpec("three-a", str(tmp_path / "three-a.toml"), 3, "file")
    (line,) = resume_conflicts(plan_jobs(["hybrid"], [mine], 1, [0.0]), calibrated, rows)
    assert "formation three-a: it ran shipped three-a, this campaign file" in line


def test_a_formation_is_known_by_what_its_runs_set_up_not_by_its_path(tmp_path: Path) -> None:
    # an edited file at the same path was resumed as done; a byte-identical copy elsewhere
    # was refused
    from soma_bt.bench.campaign import make_row, resume_conflicts
    from soma_bt.soma.generate import random_formation

    first, other = tmp_path / "a" / "myf.toml", tmp_path / "b" / "myf.toml"
    for path, seed in ((first, 1), (other, 2)):
        path.parent.mkdir()
        save_formation(replace(random_formation(3, seed), name="myf"), path)
    (spec,) = plan_formations([3], [str(first)], 0, tmp_path)
    rows = {j.key: make_row(j, wall_s=1.0, status="SUCCESS", max_ticks=20000)
            for j in plan_jobs(["scatter_once"], [spec], 1, [0.0])}
    settings = Settings(tmp_path)
    copy = tmp_path / "copy.toml"
    copy.write_bytes(first.read_bytes())
    (same,) = plan_formations([3], [str(copy)], 0, tmp_path)
    assert resume_conflicts(plan_jobs(["scatter_once"], [same], 1, [0.0]), settings, rows) == []
    first.write_bytes(other.read_bytes())               # edited in place
    (edited,) = plan_formations([3], [str(first)], 0, tmp_path)
    (line,) = resume_conflicts(plan_jobs(["scatter_once"], [edited], 1, [0.0]), settings, rows)
    assert "formation myf: its runs set up another formation under this name" in line


def test_rows_record_the_host_and_the_simd_paths_numpy_takes(tmp_path: Path) -> None:
    import numpy as np

    from soma_bt.bench.campaign import make_row

    job = plan_jobs(["scatter_once"], [FormationSpec("three-a", "three-a", 3, "shipped")], 1,
                    [0.0])[0]
    host = make_row(job, wall_s=1.0, status="ERROR")["host"]
    assert host["numpy"] == np.__version__ and host["pybullet"] and host["opencv"]
    assert host["cpu"] and host["machine"]
    assert isinstance(host["numpy_simd"], list)
    json.dumps(host)                                   # a row stays plain JSON


def test_the_campaign_script_keeps_numpy_off_its_avx512_paths() -> None:
    # The campaign's rows replay across CPUs only if numpy takes its AVX2 paths on CPUs with
    # AVX-512 too: run numpy with the script's own setting and ask which it dispatches to.
    script = (Path(__file__).parents[1] / "benchmarks" / "campaign.sh").read_text()
    (value,) = [line.split("NPY_DISABLE_CPU_FEATURES-", 1)[1].rstrip('}"')
                for line in script.splitlines()
                if line.startswith("export NPY_DISABLE_CPU_FEATURES=")]
    probe = ("import json; from soma_bt.bench.campaign import host_info; "
             "print(json.dumps(host_info()['numpy_simd']))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True, env={**os.environ, "NPY_DISABLE_CPU_FEATURES": value})
    simd = json.loads(out.stdout.strip().splitlines()[-1])
    assert simd is not None
    assert not [t for t in simd if t.startswith("AVX512") or t == "X86_V4"], simd


def test_the_campaign_script_passes_cell_to_every_bench_command(tmp_path: Path) -> None:
    """`CELL=FILE benchmarks/campaign.sh` runs the whole campaign on that cell; without CELL,
    on the built-in one. (PY is a stand-in that writes down its arguments.)"""
    script = Path(__file__).parents[1] / "benchmarks" / "campaign.sh"
    log = tmp_path / "calls"
    fake = tmp_path / "py"
    fake.write_text(f'#!/bin/sh\necho "$*" >> {log}\n')
    fake.chmod(0o755)
    for cell in ("docs/results-narrow/cell.toml", None):
        log.unlink(missing_ok=True)
        env = {**os.environ, "PY": str(fake), "OUT": str(tmp_path / "out")}
        if cell:
            env["CELL"] = cell
        subprocess.run(["bash", str(script)], env=env, check=True, capture_output=True)
        calls = log.read_text().splitlines()
        assert len(calls) == 5 and all(c.startswith("-m soma_bt.bench") for c in calls)
        assert all((f"--cell {cell}" in c) if cell else ("--cell" not in c) for c in calls)


# the built-in cell before the wider workspace
NARROW_CELL = (Path(__file__).parents[1] / campaign.LEGACY_CELL).read_text()


def test_a_campaign_on_a_cell_file_runs_on_that_cell(tmp_path: Path, capsys) -> None:
    """`--cell`: every run sets up that cell (its summary's workspace is the file's), the rows
    and the report say which cell, and a resume on another cell is refused."""
    cell = tmp_path / "narrow.toml"
    cell.write_text(NARROW_CELL)
    out = tmp_path / "campaign"
    argv = ["--trees", "scatter_once", "--formations", "three-a", "--gap", "0", "--jobs", "1",
            "--out", str(out)]
    assert bench([*argv, "--cell", str(cell)]) == 0
    (row,) = load_rows(out / "results.jsonl").values()
    assert row["status"] not in ("ERROR", "TIMEOUT"), row["error"]
    assert row["cell"] == str(cell) and row["cell_digest"] == campaign.cell_digest(cell)
    summary = json.loads(Path(row["summary"]).read_text())
    assert summary["workspace"] == {"min": [-0.22, 0.28], "max": [0.22, 0.62]}
    assert f"1 runs on the simulated cell of `{cell}`" in (out / "table.md").read_text()
    capsys.readouterr()
    assert bench(argv) == 2                       # the built-in cell: not the same campaign
    assert "its runs ran on another cell" in capsys.readouterr().err
    moved = tmp_path / "moved.toml"               # the same cell elsewhere, with a comment
    moved.write_text("# the narrow cell\n" + NARROW_CELL)
    assert bench([*argv, "--cell", str(moved)]) == 0
    assert "1 already done, 0 run now" in capsys.readouterr().out


def test_rows_from_before_cell_ran_on_the_former_built_in_cell(tmp_path: Path) -> None:
    """Rows without a cell (campaigns from before `--cell`, as docs/results-narrow) ran on the
    built-in cell of their time, the narrow workspace: its file resumes them, the built-in
    cell of now does not; rows of a file of today's defaults count as the built-in cell's."""
    from soma_bt.bench.campaign import LEGACY_CELL, make_row, resume_conflicts, row_cell
    from soma_bt.bench.report import aggregate, render_markdown
    from soma_bt.cell.config import CellConfig, config_to_toml

    row = make_row(JOB, wall_s=1.0, status="SUCCESS", max_ticks=20000)
    legacy = {JOB.key: {k: v for k, v in row.items() if k not in ("cell", "cell_digest")}}
    narrow = tmp_path / "narrow.toml"               # docs/results-narrow/cell.toml, copied
    narrow.write_text(NARROW_CELL)
    assert campaign.cell_digest(narrow) == campaign.LEGACY_CELL_DIGEST
    assert resume_conflicts([JOB], Settings(tmp_path, cell=narrow), legacy) == []
    (line,) = resume_conflicts([JOB], Settings(tmp_path), legacy)
    assert f"its runs ran on another cell ({LEGACY_CELL}), this campaign on built-in" in line
    defaults = tmp_path / "defaults.toml"
    defaults.write_text(config_to_toml(CellConfig()))
    from_file = {JOB.key: {**row, "cell": str(defaults),
                           "cell_digest": campaign.cell_digest(defaults)}}
    assert row_cell(from_file[JOB.key])[0] == "built-in"
    assert resume_conflicts([JOB], Settings(tmp_path), from_file) == []
    rows = list(from_file.values())
    assert "1 runs on the simulated cell, " in render_markdown(rows, aggregate(rows))


def test_the_cell_digest_is_of_the_values_not_their_documentation(tmp_path: Path) -> None:
    """Rewording a key's documentation in a cell file (as `config_to_toml` writes it) names
    no other cell; another value does. Rows holding a digest of the former kind, which
    hashed the documentation too, resume as the cell they ran on."""
    from soma_bt.bench.campaign import FORMER_DIGESTS, make_row, resume_conflicts, row_cell
    from soma_bt.cell.config import CellConfig, config_to_toml

    text = config_to_toml(CellConfig())
    reworded = tmp_path / "reworded.toml"
    reworded.write_text(text.replace("# workspace corner [x, y] with the smallest values",
                                     "# the near left corner"))
    other = tmp_path / "other.toml"
    other.write_text(text.replace("min_m = [-0.29, 0.245]", "min_m = [-0.28, 0.245]"))
    assert reworded.read_text() != text and other.read_text() != text
    assert campaign.cell_digest(reworded) == campaign.cell_digest(None)
    assert campaign.cell_digest(other) != campaign.cell_digest(None)
    assert set(FORMER_DIGESTS.values()) == {campaign.cell_digest(None),
                                            campaign.LEGACY_CELL_DIGEST}
    row = make_row(JOB, wall_s=1.0, status="SUCCESS", max_ticks=20000)
    built_in_then = {JOB.key: {**row, "cell": "built-in", "cell_digest": "aa3b35460d39a4fb"}}
    assert row_cell(built_in_then[JOB.key]) == ("built-in", campaign.cell_digest(None))
    assert resume_conflicts([JOB], Settings(tmp_path), built_in_then) == []


def test_a_bad_cell_file_exits_2_naming_the_file_and_key(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[physics]\nfriction_piece_table = 5\n")
    assert bench(["--trees", "scatter_once", "--formations", "three-a", "--gap", "0",
                  "--cell", str(bad), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert f"--cell {bad}: physics.friction_piece_table: must be <= 2.0, got 5" in err
    assert err.count("friction_piece_table") == 1      # named once, not again by formations
    assert not (tmp_path / "x").exists()


def test_a_formation_outside_the_cells_workspace_is_refused(tmp_path: Path) -> None:
    small = tmp_path / "small.toml"
    small.write_text("[workspace]\nmin_m = [-0.22, 0.28]\nmax_m = [-0.1, 0.4]\n")
    assert plan_formations([3], ["three-a"], 0, tmp_path)             # the built-in cell
    with pytest.raises(BenchInputError, match="outside the workspace"):
        plan_formations([3], ["three-a"], 0, tmp_path, small)
