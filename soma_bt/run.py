"""Run orchestration and the `soma-bt run` / `soma-bt tree show|check` commands.

`run(options)` validates every input before anything moves (cell file, formation, tree file,
parameter file), builds the backend's cell, loads the tree, ticks it until it finishes (or the
tick budget runs out), logs every tick to Rerun and writes the run summary, whatever way the
run ends: SUCCESS, FAILURE, an exception, Ctrl-C / SIGTERM, or the tick budget.

On the sim backend the summary's true-state fields come from the simulated cell's evaluation
hooks (`true_blocks`, `lost`, `picks_log`); behaviours never see them. On dry-run they hold the
perceived state.

`--inject FAULT@N` (sim backend only, repeatable) injects simulated faults: `slip@N` (the N-th
grasp slips during the lift), `knock@N[:PIECE]` (during the N-th push a piece is knocked off the
table), `drop-frame@N` (the N-th capture delivers no frame); `@N-M` covers a range. See
`soma_bt.cell.sim.faults`.

Modules that load pybullet (the simulated cell, its fault injection, the planners) are imported
only when a run needs them, so `soma-bt --help`, `soma-bt tree check|show` and the other
commands that simulate nothing do not print pybullet's build banner on stderr.
"""

from __future__ import annotations

import argparse
import atexit
import math
import os
import secrets
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import py_trees
from py_trees.common import Status

from soma_bt.arguments import EXIT_BAD_INPUT, EXIT_FAILURE, EXIT_SIGINT, EXIT_SIGTERM, EXIT_SUCCESS
from soma_bt.behaviours.context import Event, RunStats, TaskContext, clean_name
from soma_bt.cell.base import Cell, CellFault
from soma_bt.cell.config import CellConfig, CellConfigError, load_cell_config
from soma_bt.physics.params import ParamsError, PhysicalParams, load_params, nominal_params
from soma_bt.planning.plans import ScatterPlan
from soma_bt.soma.formation import (
    Formation,
    FormationError,
    load_formation,
    placement_problems,
)
from soma_bt.soma.generate import random_formation
from soma_bt.telemetry.summary import (
    RunRecord,
    blocked_directory,
    build_summary,
    write_summary,
)
from soma_bt.trees.loader import (
    TreeError,
    build_tree,
    check_tree_file,
    render_tree,
    tree_path,
)

if TYPE_CHECKING:   # these load pybullet and rerun: imported where a run needs them
    from soma_bt.cell.sim.faults import FaultPlan
    from soma_bt.telemetry.recording import Recorder, TreeLogger

BACKENDS = ("sim", "dry-run", "ur")
BUILTIN_HSV = "builtin"     # --hsv builtin: vision's built-in colour ranges, chosen explicitly
REAL_CAMERA_HSV = (
    "--backend ur: the real camera needs calibrated colours: the built-in HSV ranges are the "
    "simulator's; take a frame with `soma-bt vision capture --cell {cell} -o frame.png` (the "
    "camera locked as a run locks it), run `soma-bt vision calibrate --image frame.png -o "
    "hsv.toml` and pass --hsv hsv.toml, or pass --hsv builtin to use the built-in ranges "
    "anyway")
DEFAULT_MAX_TICKS = 20000


class InputError(ValueError):
    """Bad input, refused before anything moves; one line per problem."""


class Terminated(BaseException):  # noqa: N818 - mirrors KeyboardInterrupt
    """SIGTERM arrived during a run."""


@dataclass
class RunOptions:
    """What `soma-bt run` takes (see `register` for the meaning of each)."""

    tree: str = "hybrid"
    formation: str | None = "seven-a"
    random_pieces: int | None = None
    seed: int = 0
    gap: float | None = None
    backend: str = "sim"
    cell: Path | None = None
    params: Path | None = None
    hsv: Path | str | None = None    # a ranges file, BUILTIN_HSV, or None (the built-in ones;
                                     # refused on the ur backend with the real camera)
    summary: Path | None = None
    recording: Path | None = None
    record: bool = True
    images: bool = True
    max_ticks: int = DEFAULT_MAX_TICKS
    log_dir: Path = Path("logs")
    progress: bool = True
    inject: list[str] = field(default_factory=list)
    sigint_stops: bool = True  # SIGINT stops the run even where it was ignored (see run);
                               # the bench's workers say False: their parent decides
    process_exits: bool = False  # the process ends with the run (`soma-bt run`): signals
                                 # after it are noted until then, as while it stops


@dataclass
class RunResult:
    """How a run ended and where its files are."""

    status: str
    exit_code: int
    summary: dict
    summary_path: Path
    recording_path: Path | None
    context: TaskContext | None = field(default=None, repr=False)
    summary_error: str | None = None   # why the summary could not be written (it was not)


@dataclass
class Inputs:
    """Validated inputs of a run."""

    cfg: CellConfig
    formation: Formation
    tree_file: Path
    tree_name: str
    params: PhysicalParams
    faults: FaultPlan | None = None
    hsv: dict | None = None          # vision's colour ranges by letter (None: the built-in ones)


def hsv_argument(text: str) -> Path | str:
    """The value of an `--hsv` option: BUILTIN_HSV for `builtin`, else a file's path (a file
    called builtin is `./builtin`)."""
    return BUILTIN_HSV if text == BUILTIN_HSV else Path(text)


def hsv_file(value: Path | str | None) -> Path | None:
    """The ranges file an `--hsv` value names; None for the built-in ranges (BUILTIN_HSV, or
    no `--hsv` where the built-in ones are the default)."""
    return None if value is None or value == BUILTIN_HSV else Path(value)


def prepare(options: RunOptions, own_cell: bool = False) -> Inputs:
    """Validate every input; raises InputError listing each problem on its own line.
    `own_cell`: the caller builds the cell (`run`'s cell_factory), so what only the backend's
    own devices need is not asked for (the ur backend's RealSense wants calibrated colours)."""
    problems: list[str] = []
    cfg: CellConfig | None = None
    try:
        cfg = load_cell_config(options.cell)
    except CellConfigError as exc:
        problems += [str(p) for p in exc.problems]
    if options.backend not in BACKENDS:
        problems.append(f"--backend {options.backend}: one of {', '.join(BACKENDS)}")
    if options.backend == "ur" and cfg is not None:
        # Checked before anything connects.
        from soma_bt.cell.ur.backend import ur_config_problems

        problems += [str(p) for p in ur_config_problems(cfg)]
    if options.gap is not None and not (0.0 <= options.gap <= 0.9 and math.isfinite(options.gap)):
        problems.append(f"--gap {options.gap}: the reality gap must be in [0, 0.9]")
    if options.max_ticks < 1:
        problems.append(f"--max-ticks {options.max_ticks}: must be at least 1")
    if options.seed < 0:
        problems.append(f"--seed {options.seed}: must be 0 or more (it seeds numpy's "
                        "generators)")
    formation: Formation | None = None
    try:
        if options.random_pieces is not None:
            if options.seed >= 0:                   # (a negative seed is refused above)
                formation = random_formation(options.random_pieces, options.seed)
        elif options.formation is not None:
            formation = load_formation(options.formation)
        else:
            problems.append("no formation: give --formation or --random-pieces")
    except FormationError as exc:
        problems += [str(p) for p in exc.problems]
    except ValueError as exc:
        problems.append(f"--random-pieces {options.random_pieces}: {exc}")
    if cfg is not None and formation is not None:   # set up in this cell, before it is built
        problems += [str(p) for p in placement_problems(
            formation, cfg.task.cube_size_m, cfg.workspace.min_m, cfg.workspace.max_m)]
    faults: FaultPlan | None = None
    if options.inject:
        from soma_bt.cell.sim.faults import FaultSyntaxError, parse_faults

        try:
            faults = parse_faults(options.inject)
        except FaultSyntaxError as exc:
            problems += str(exc).splitlines()
    if faults is not None and faults.faults and options.backend != "sim":
        problems.append(f"--inject: faults are injected on the sim backend only, not "
                        f"--backend {options.backend}")
    if formation is not None and faults is not None:
        problems += [f"--inject {f}: {f.piece} is not in formation {formation.name}"
                     for f in faults.faults if f.piece and f.piece not in formation.letters]
    tree_file: Path | None = None
    try:
        tree_file = tree_path(options.tree)
        tree_problems, _ = check_tree_file(tree_file)
        problems += [str(p) for p in tree_problems]
    except TreeError as exc:
        problems += [str(p) for p in exc.problems]
    params: PhysicalParams | None = None
    if cfg is not None:
        if options.gap is not None and not problems:
            cfg.reality.gap = float(options.gap)
        params = nominal_params(cfg)
        if options.params is not None:
            try:
                params = load_params(options.params, params)
            except ParamsError as exc:
                problems += exc.problems
    hsv: dict | None = None
    if options.hsv is None and options.backend == "ur" and not own_cell:
        problems.append(REAL_CAMERA_HSV.format(cell=options.cell or "CELL"))
    hsv_path = hsv_file(options.hsv)
    if hsv_path is not None:
        from soma_bt.vision.segmentation import HsvFileError, load_hsv

        try:
            hsv = load_hsv(hsv_path)
        except HsvFileError as exc:
            problems.append(str(exc))
    if problems:
        raise InputError("\n".join(problems))
    assert cfg is not None and formation is not None and tree_file is not None
    assert params is not None
    return Inputs(cfg, formation, tree_file, tree_file.stem, params, faults, hsv)


def make_cell(backend: str, inputs: Inputs, seed: int) -> Cell:
    """The cell of a backend, with the formation on the table."""
    if backend == "sim":
        from soma_bt.cell.sim.cell import SimCell

        return SimCell(inputs.cfg, inputs.formation, seed=seed, faults=inputs.faults)
    if backend == "ur":
        from soma_bt.cell.ur.backend import UrCell

        return UrCell(inputs.cfg)
    from soma_bt.cell.dryrun import DryRunCell

    return DryRunCell(inputs.cfg, inputs.formation)


# --------------------------------------------------------------------------------------------
# Event sinks of a run


class StateTracker:
    """Fills the summary's states as the run goes: from the simulator's truth when the cell
    has evaluation hooks, else from what was perceived."""

    def __init__(self, record: RunRecord, cell: Cell) -> None:
        self.record = record
        self.cell = cell
        self.truth: Callable[[], list[dict]] | None = getattr(cell, "true_blocks", None)
        self.last_perceived: list[dict] = []
        self.picked: list[str] = []
        self._after_scatter_pending = False
        if self.truth is not None:
            record.initial = self.truth()

    def on_event(self, event: Event) -> None:
        """Record initial / after-scatter / per-pick states (a pick seen undone is marked
        failed)."""
        if event.kind == "scene":
            from soma_bt.telemetry.recording import perceived_blocks

            self.last_perceived = perceived_blocks(event.data["scene"])
            if self.truth is None and not self.record.initial:
                self.record.initial = list(self.last_perceived)
            if self.truth is None and self._after_scatter_pending:
                self.record.after_scatter = list(self.last_perceived)
                self._after_scatter_pending = False
        elif event.kind == "frame" and self._after_scatter_pending and self.truth is not None:
            # The first look after the strike: the pieces have come to rest by now.
            self.record.after_scatter = self.truth()
            self._after_scatter_pending = False
        elif event.kind == "action" and isinstance(event.data.get("plan"), ScatterPlan):
            # A strike started: whether it ends well or not, the next look is after_scatter.
            self._after_scatter_pending = True
        elif event.kind == "picked":
            piece = event.data["piece"]
            if not hasattr(self.cell, "picks_log"):
                table = [b for b in self.last_perceived if b["piece"] not in self.picked]
                self.record.picks.append({"piece": piece,
                                          "time_s": round(self.cell.robot_time_s, 4),
                                          "table": {"blocks": table}})
            self.picked.append(piece)
        elif event.kind == "unpicked":   # a look saw a placed piece back on the table
            piece = event.data["piece"]
            if piece in self.picked:
                self.picked.remove(piece)
            if not hasattr(self.cell, "picks_log"):
                entry = next((p for p in reversed(self.record.picks)
                              if p["piece"] == piece and "failed" not in p), None)
                if entry is not None:
                    entry["failed"] = "seen on the table again after the place"

    def finish(self, expected: list[str]) -> None:
        """Final state, lost pieces and the picks log at the end of the run."""
        if self._after_scatter_pending:
            self.record.after_scatter = (self.truth() if self.truth is not None
                                         else list(self.last_perceived))
        if self.truth is not None:
            self.record.final = self.truth()
            lost = getattr(self.cell, "lost", None)
            self.record.lost = list(lost()) if callable(lost) else []
            self.record.picks = list(getattr(self.cell, "picks_log", self.record.picks))
        else:
            self.record.final = [b for b in self.last_perceived if b["piece"] not in self.picked]
            seen = {b["piece"] for b in self.last_perceived}
            self.record.lost = sorted(set(expected) - seen - set(self.picked))


class Progress:
    """The live progress line: one line per action, pick, plan, note and error."""

    KINDS = ("action", "picked", "scatter_plan", "scatter_done", "push_plan", "scene", "error",
             "note")

    def __init__(self, ctx: TaskContext, stream: TextIO) -> None:
        self.ctx = ctx
        self.stream = stream

    def on_event(self, event: Event) -> None:
        """Print one line."""
        if event.kind not in self.KINDS:
            return
        if event.kind == "action" and event.data.get("phase") not in ("start", "retry",
                                                                      "fault", "note"):
            return
        source = clean_name(event.source).split(".")[-1]
        tag = "ERROR " if event.kind == "error" else ""
        self.stream.write(f"[tick {self.ctx.stats.ticks + 1:5d} | robot "
                          f"{self.ctx.cell.robot_time_s:6.1f} s] {tag}{source}: "
                          f"{event.message}\n")
        self.stream.flush()


@contextmanager
def signal_raises(signum: int, exception: type[BaseException]) -> Iterator[None]:
    """While inside (main thread only), signal `signum` raises `exception` (so whatever the
    code inside writes on the way out still gets written), whatever its handler was before,
    SIG_IGN included; that handler is put back after."""
    def handler(signum: int, frame: Any) -> None:
        raise exception()

    try:
        previous = signal.signal(signum, handler)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signum, previous if previous is not None else signal.SIG_DFL)


def sigterm_raises(exception: type[BaseException] = Terminated) -> Iterator[None]:
    """While inside (main thread only), SIGTERM raises `exception`."""
    return signal_raises(signal.SIGTERM, exception)


class RunSignals:
    """SIGTERM (and SIGINT when `sigint`) for the whole of a run, from before the cell is built
    to the last byte of the summary and the recording (main thread only; elsewhere signals are
    left alone).

    The first signal raises (Terminated / KeyboardInterrupt) wherever the run is, so the run
    stops the robot and writes its files on the way out. Any later signal, and any signal once
    `finishing()` was called, is only noted on stderr: a second Ctrl-C or a supervisor's
    repeated SIGTERM must not cut the stop or the summary short. SIGINT is taken over even
    where it was ignored (a process started in the background of a script, `soma-bt run ... &`
    or nohup, inherits SIGINT ignored, and a `kill -INT` would have gone unheard while the arm
    moved). The handlers before are put back on exit, unless `keep`: the process ends with
    the run (`soma-bt run`), and a signal between the last byte written and the process's end
    must not decide its exit status either (measured: a SIGINT 0.1 s after a SIGTERM killed a
    run that had written its summary, status -2 instead of 143).
    """

    def __init__(self, sigint: bool = True, keep: bool = False) -> None:
        self.signums = [signal.SIGTERM] + ([signal.SIGINT] if sigint else [])
        self.keep = keep
        self._previous: dict[int, Any] = {}
        self._raised = False
        self._over = False
        self._holding = False
        self._pending: int | None = None

    @staticmethod
    def _raise(signum: int) -> None:
        raise KeyboardInterrupt() if signum == signal.SIGINT else Terminated()

    def _handler(self, signum: int, frame: Any) -> None:
        if self._over:
            sys.stderr.write(f"soma-bt: {signal.Signals(signum).name} after the run: its "
                             "summary and recording are written, exiting\n")
            sys.stderr.flush()
            return
        if self._raised:
            sys.stderr.write(f"soma-bt: {signal.Signals(signum).name} while stopping: the robot "
                             "is being stopped and the summary written first\n")
            sys.stderr.flush()
            return
        self._raised = True
        if self._holding:
            self._pending = signum
            return
        self._raise(signum)

    @contextmanager
    def held(self) -> Iterator[None]:
        """A signal arriving inside is raised at its end (for what must not be left half
        done, such as the recording's set-up: its stream would be lost with it)."""
        self._holding = True
        try:
            yield
        finally:
            self._holding = False
            if self._pending is not None:
                signum, self._pending = self._pending, None
                self._raise(signum)

    @staticmethod
    def _ignore(signums: list[int]) -> None:
        for signum in signums:
            signal.signal(signum, signal.SIG_IGN)

    def finishing(self) -> None:
        """From now on signals are noted, not raised."""
        self._raised = True

    def __enter__(self) -> RunSignals:
        for signum in self.signums:
            try:
                self._previous[signum] = signal.signal(signum, self._handler)
            except ValueError:  # not the main thread
                break
        return self

    def __exit__(self, *exc: object) -> None:
        self._over = True
        if self.keep:
            # Noted until the interpreter finalizes, which puts the default handlers back for
            # every Python handler and then spends ~0.4 s unloading modules: a signal there
            # killed the process (status -2). Ignored from the exit handlers on.
            atexit.register(self._ignore, list(self._previous))
            return
        for signum, previous in self._previous.items():
            signal.signal(signum, previous if previous is not None else signal.SIG_DFL)


def output_problems(recording: Path | None, summary: Path) -> list[str]:
    """Why the run's files could not be written (checked before anything moves, so that a
    run is not made only to lose its summary at the end); empty when they can."""
    problems = []
    if recording is not None and recording.resolve() == summary.resolve():
        problems.append(f"--summary {summary}: the same file as the recording")
    for what, path in (("--recording", recording), ("--summary", summary)):
        if path is None:
            continue
        if path.is_dir():
            problems.append(f"{what} {path}: is a directory")
            continue
        blocked = blocked_directory(path.parent)
        if blocked is not None and blocked[1] == "file":
            problems.append(f"{what} {path}: {blocked[0]} is not a directory")
        elif blocked is not None or (path.exists() and not os.access(path, os.W_OK)):
            problems.append(f"{what} {path}: not writable")
    return problems


# --------------------------------------------------------------------------------------------
# The run


def _paths(options: RunOptions, inputs: Inputs) -> tuple[Path | None, Path]:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    name = (f"{stamp}-{inputs.tree_name}-{inputs.formation.name}-s{options.seed}-"
            f"{secrets.token_hex(3)}")
    recording = None
    if options.record:
        recording = Path(options.recording or Path(options.log_dir) / f"{name}.rrd")
    if options.summary is not None:
        summary = Path(options.summary)
    elif recording is not None:
        summary = recording.with_suffix(".json")
    else:
        summary = Path(options.log_dir) / f"{name}.json"
    return recording, summary


def run(options: RunOptions, out: TextIO | None = None,
        cell_factory: Callable[[Inputs], Cell] | None = None) -> RunResult:
    """Run a tree on a backend; see the module docstring. Raises InputError on bad input (the
    run's files not writable included) and CellFault when the cell cannot be set up.

    `cell_factory` replaces the backend's cell (tests use it to inject a cell).
    """
    from soma_bt.telemetry.recording import Recorder, TreeLogger

    out = out if out is not None else sys.stdout
    inputs = prepare(options, own_cell=cell_factory is not None)
    recording_path, summary_path = _paths(options, inputs)
    problems = output_problems(recording_path, summary_path)
    if problems:
        raise InputError("\n".join(problems))
    formation_label = (inputs.formation.name if options.random_pieces is not None
                       else str(options.formation))
    record = RunRecord(tree=inputs.tree_name, backend=options.backend, formation=formation_label,
                       seed=options.seed,
                       recording=str(recording_path) if recording_path else None)
    cell: Cell | None = None
    ctx: TaskContext | None = None
    recorder: Recorder | None = None
    tree_logger: TreeLogger | None = None
    exit_code = EXIT_FAILURE
    root: py_trees.behaviour.Behaviour | None = None
    status = Status.INVALID
    tracker: StateTracker | None = None
    injector = None
    # Signals are taken over before the cell is built and kept until the files are written:
    # an interrupt at any moment of the run ends in a stopped robot, a summary and a recording.
    with RunSignals(sigint=options.sigint_stops, keep=options.process_exits) as signals:
        try:
            if options.record:
                with signals.held():
                    recorder = Recorder(recording_path, inputs.cfg, images=options.images)
            cell = cell_factory(inputs) if cell_factory else make_cell(options.backend, inputs,
                                                                       options.seed)
            record.backend = cell.backend
            ctx = TaskContext(cell, params=inputs.params, hsv=inputs.hsv,
                              expected=inputs.formation.letters)
            tracker = StateTracker(record, cell)
            ctx.sinks.append(tracker)
            if recorder is not None:
                # a dry run moves nothing: its looks would only show how far a motion was
                # predicted to move the pieces
                recorder.compare_predictions = cell.backend != "dry-run"
                recorder.set_time(0, _clock(cell))
                recorder.log_blocks("true" if tracker.truth else "perceived", record.initial)
                ctx.sinks.append(recorder)
            if options.progress:
                ctx.sinks.append(Progress(ctx, out))
            injector = _notify_to(ctx, cell)      # once the sinks hear: it tells the set-up
            py_trees.blackboard.Blackboard.clear()
            root = build_tree(inputs.tree_file, ctx)
            tree = py_trees.trees.BehaviourTree(root)
            if recorder is not None:
                tree_logger = TreeLogger(recorder, root)
                tree.visitors.append(tree_logger.visitor)
            for _ in range(options.max_ticks):
                if recorder is not None:    # what the leaves report lands on the tick they ran
                    recorder.set_time(ctx.stats.ticks + 1, _clock(cell))
                tree.tick()
                ctx.stats.ticks += 1
                if recorder is not None and tree_logger is not None:
                    tree_logger.after_tick(ctx.stats.ticks, _clock(cell))
                    recorder.log_tcp(cell.tcp_position())
                    recorder.log_stats(ctx.stats, cell.robot_time_s)
                    if tracker.truth is not None and ctx.stats.ticks % 30 == 0:
                        recorder.log_blocks("true", tracker.truth())
                status = root.status
                if status in (Status.SUCCESS, Status.FAILURE):
                    break
            else:
                record.error = f"stopped after --max-ticks {options.max_ticks} ticks"
            exit_code = EXIT_SUCCESS if status == Status.SUCCESS else EXIT_FAILURE
            if status == Status.FAILURE and ctx.errors:
                record.error = ctx.errors[-1]
        except KeyboardInterrupt:
            signals.finishing()
            record.error, exit_code = "interrupted (SIGINT)", EXIT_SIGINT
        except Terminated:
            signals.finishing()
            record.error, exit_code = "terminated (SIGTERM)", EXIT_SIGTERM
        except Exception as exc:  # noqa: BLE001 - any crash still gets its summary
            signals.finishing()
            if cell is None and isinstance(exc, CellFault):
                # The cell could not be set up (no robot, no camera): nothing ran, no summary;
                # the caller reports the fault.
                if recorder is not None and recording_path is not None:
                    recorder.close()
                    recording_path.unlink(missing_ok=True)
                raise
            record.error = f"{type(exc).__name__}: {exc}"
            exit_code = EXIT_FAILURE
            traceback.print_exc()
        finally:
            signals.finishing()
            if cell is not None or record.error is not None:
                if root is not None:
                    status = root.status
                summary, summary_error = _finish(root, cell, ctx, record, tracker,
                                                 recorder, status, inputs, summary_path)
    if options.progress:
        for fault in injector.unfired() if injector is not None else []:
            from soma_bt.cell.sim.faults import EVENT_OF

            event = EVENT_OF[fault.kind]
            out.write(f"note: --inject {fault}: not (fully) applied, the run had "
                      f"{injector.counts[event]} {event}(s)\n")
        out.write(f"{status.value}: {summary['counts']} {summary['times']}\n"
                  f"summary: {summary_path}"
                  f"{' (not written)' if summary_error is not None else ''}\n")
        if recording_path is not None:
            out.write(f"recording: {recording_path}\n  view it with: rerun {recording_path}\n")
    if summary_error is not None:
        sys.stderr.write(f"soma-bt run: {summary_error}\n")
        if exit_code == EXIT_SUCCESS:       # a caller that reads the summary must not find none
            exit_code = EXIT_FAILURE
    return RunResult(status.value, exit_code, summary, summary_path, recording_path, ctx,
                     summary_error)


def _notify_to(ctx: TaskContext, cell: Cell) -> Any:
    """Route the cell's own notes into the run's events, those of its set-up (`notes`: the
    real camera's colour lock) at once; returns the cell's fault injector."""
    for note in getattr(cell, "notes", ()):
        ctx.emit("action", cell.backend, note, phase="note")
    injector = getattr(cell, "injector", None)
    if injector is not None:     # injected faults show in the progress lines and the recording
        injector.notify = lambda message: ctx.emit("action", "inject", message, phase="fault")
    if cell.backend == "dry-run":  # and so do a dry run's motions, with their routes
        def dry_run_note(message: str, route_m: list[Any]) -> None:
            ctx.emit("action", "dry-run", message, phase="note", route_m=route_m)

        cell.notify = dry_run_note  # type: ignore[attr-defined]
    return injector


def _clock(cell: Cell) -> float:
    return float(getattr(cell, "sim_time_s", cell.robot_time_s))


def _finish(root: py_trees.behaviour.Behaviour | None, cell: Cell | None,
            ctx: TaskContext | None, record: RunRecord, tracker: StateTracker | None,
            recorder: Recorder | None, status: Status, inputs: Inputs,
            summary_path: Path) -> tuple[dict, str | None]:
    """Stop the robot, write the summary and the end of the recording, release the cell
    (`cell` None: the run was interrupted while the cell was being set up). Returns the
    summary and, when it could not be written (its directory was removed or replaced while
    the run went on: `output_problems` checked it before anything moved), why; the reason
    also ends the recording's text log."""
    record.status = status.value
    # Two stops, each on its own: a leaf whose cancel raises must not keep the robot from
    # being stopped. A leaf can be running under a root that is not (an exception or signal
    # on the first tick), so any running node preempts the tree.
    try:
        if root is not None and any(b.status == Status.RUNNING for b in root.iterate()):
            root.stop(Status.INVALID)   # preempt: running motions are cancelled safely
    except Exception as exc:  # noqa: BLE001 - keep going: the robot must stop, the summary
        record.error = record.error or f"stopping: {type(exc).__name__}: {exc}"
    try:
        if cell is not None:
            cell.stop()
    except Exception as exc:  # noqa: BLE001 - keep going: the summary must be written
        record.error = record.error or f"stopping: {type(exc).__name__}: {exc}"
    if tracker is not None:
        try:
            tracker.finish(inputs.formation.letters)
        except Exception as exc:  # noqa: BLE001
            record.error = record.error or f"final state: {type(exc).__name__}: {exc}"
    stats = ctx.stats if ctx is not None else RunStats()
    robot_s = cell.robot_time_s if cell is not None else 0.0
    summary = build_summary(record, inputs.cfg, stats, robot_s)
    summary_error = None
    try:
        write_summary(summary_path, summary)
    except OSError as exc:
        blocked = blocked_directory(summary_path.parent)
        why = (f"{blocked[0]} is not a directory" if blocked and blocked[1] == "file" else
               f"{blocked[0]} is not writable" if blocked else
               f"{exc.filename or summary_path}: {exc.strerror or exc}")
        summary_error = f"the summary could not be written to {summary_path}: {why}"
    finally:
        try:
            if recorder is not None:
                try:
                    recorder.set_time(stats.ticks, _clock(cell) if cell is not None else 0.0)
                    if tracker is not None and tracker.truth is not None:
                        recorder.log_blocks("true", record.final)
                    recorder.log_stats(stats, robot_s, force=True)
                    if record.error:
                        recorder.text(f"run: {record.error}", "ERROR")
                    if summary_error is not None:
                        recorder.text(f"run: {summary_error}", "ERROR")
                finally:
                    recorder.close()
        finally:
            if cell is not None:
                cell.close()
    return summary, summary_error


# --------------------------------------------------------------------------------------------
# CLI


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `run` and `tree` commands."""
    p = subparsers.add_parser("run", help="run a behaviour tree on a cell")
    p.add_argument("--tree", default="hybrid",
                   help="shipped tree (hybrid, pure_push, scatter_once) or a tree file")
    form = p.add_mutually_exclusive_group()
    form.add_argument("--formation", default="seven-a", help="shipped formation name or file")
    form.add_argument("--random-pieces", type=int, metavar="N",
                      help="a random formation of N pieces (seeded by --seed)")
    p.add_argument("--seed", type=int, default=0, help="seed of the reality and of --random")
    p.add_argument("--gap", type=float, help="reality gap (default: the cell file's)")
    p.add_argument("--backend", choices=BACKENDS, default="sim")
    p.add_argument("--cell", type=Path, help="cell file (default: built-in defaults)")
    p.add_argument("--params", type=Path, help="estimated physical parameters (TOML)")
    p.add_argument("--hsv", type=hsv_argument, metavar="FILE|builtin",
                   help="the pieces' colour ranges (TOML, from `soma-bt vision calibrate`); "
                        "`builtin`: the built-in ranges (the simulator's; the default, except "
                        "on --backend ur, which needs a file or `builtin` said explicitly)")
    p.add_argument("--summary", type=Path, help="summary JSON (default: beside the .rrd)")
    p.add_argument("--recording", type=Path, help="the .rrd to write (default: logs/<run>.rrd)")
    p.add_argument("--no-recording", action="store_true", help="write no .rrd")
    p.add_argument("--no-images", action="store_true", help="leave camera images out of the "
                                                             "recording")
    p.add_argument("--max-ticks", type=int, default=DEFAULT_MAX_TICKS)
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--inject", action="append", default=[], metavar="FAULT@N",
                   help="sim backend: inject a fault (repeatable): slip@N = the N-th grasp "
                        "slips during the lift; knock@N[:PIECE] = during the N-th push a piece "
                        "is knocked off the table; drop-frame@N = the N-th capture delivers no "
                        "frame; @N-M = a range")
    p.set_defaults(func=_run_command)

    tree = subparsers.add_parser("tree", help="behaviour tree files: show, check, nodes")
    sub = tree.add_subparsers(dest="tree_command", required=True)
    show = sub.add_parser("show", help="print a tree as text")
    show.add_argument("tree", help="shipped tree name or tree file")
    show.set_defaults(func=_show_command)
    check = sub.add_parser("check", help="validate tree files")
    check.add_argument("files", nargs="+")
    check.set_defaults(func=_check_command)
    nodes = sub.add_parser("nodes", help="the node tags a tree file can use, with their ports "
                                         "and parameters")
    nodes.set_defaults(func=_nodes_command)


def _run_command(args: argparse.Namespace) -> int:
    options = RunOptions(
        tree=args.tree, formation=None if args.random_pieces is not None else args.formation,
        random_pieces=args.random_pieces, seed=args.seed, gap=args.gap, backend=args.backend,
        cell=args.cell, params=args.params, hsv=args.hsv, summary=args.summary,
        recording=args.recording, record=not args.no_recording, images=not args.no_images,
        max_ticks=args.max_ticks, progress=not args.quiet, inject=list(args.inject),
        process_exits=True)
    try:
        result = run(options)
    except InputError as exc:
        print(exc, file=sys.stderr)
        return EXIT_BAD_INPUT
    except CellFault as exc:            # the cell could not be set up (e.g. no robot, no camera)
        print(exc, file=sys.stderr)
        return EXIT_FAILURE
    return result.exit_code


def _show_command(args: argparse.Namespace) -> int:
    try:
        root = build_tree(tree_path(args.tree), None)
    except TreeError as exc:
        print(exc, file=sys.stderr)
        return EXIT_BAD_INPUT
    print(render_tree(root))
    return EXIT_SUCCESS


def _nodes_command(args: argparse.Namespace) -> int:
    from soma_bt.behaviours.registry import describe_nodes

    print(describe_nodes())
    print("and py_trees' Sequence, Selector/Fallback, Parallel, SubTree, SubTreePlus and "
          "decorators by class name")
    return EXIT_SUCCESS


def _check_command(args: argparse.Namespace) -> int:
    code = EXIT_SUCCESS
    for name in args.files:
        try:
            problems, _ = check_tree_file(tree_path(name))
        except TreeError as exc:
            problems = exc.problems
        if problems:
            code = EXIT_BAD_INPUT
            for p in problems:
                print(p)
        else:
            print(f"{name}: ok")
    return code
