"""Benchmark campaigns: every tree x formation x seed x reality gap, run in worker processes.

Each worker process (multiprocessing "spawn" context) runs its runs in-process one after
another, one pybullet DIRECT world per run, and sends back one row per run. The parent alone
writes `results.jsonl` (one JSON object per line, appended and flushed as each run ends), so an
interrupted campaign resumes from that file: rows are keyed by tree / formation / seed / gap
and completed keys are skipped. A run that raises becomes a failed row with its error; a run
that exceeds the wall-clock timeout is stopped inside its worker (SIGALRM) and becomes a
TIMEOUT row; a worker that dies or hangs past the timeout is killed and replaced, and its run
becomes a failed row. Worker stdout/stderr (pybullet's banner, tracebacks) go to
`DIR/logs/worker-N.log`.
"""

from __future__ import annotations

import functools
import importlib
import importlib.metadata
import json
import math
import multiprocessing
import os
import platform
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field, replace
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from soma_bt.bench.judge import judge
from soma_bt.processes import exit_with_parent, main_script_hidden
from soma_bt.soma.formation import (
    FormationError,
    load_formation,
    placement_problems,
    save_formation,
    shipped_formation_names,
)
from soma_bt.soma.generate import random_formation

if TYPE_CHECKING:
    from soma_bt.physics.calibration import CalibrationPlan

ROW_SCHEMA = "soma-bt/bench-row/1"
RESULTS_FILE = "results.jsonl"
DEFAULT_TIMEOUT_S = 1200.0
KILL_GRACE_S = 60.0
CRASH_STATUSES = ("ERROR", "TIMEOUT")
# With several runs in flight, multi-threaded BLAS in every run and rollout process thrashes
# the cores (measured: 5x slower planning on 2 cores); the workers get one BLAS thread each.
_ONE_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@functools.cache
def host_info() -> dict:
    """What decides whether a run replays elsewhere: the CPU, and the numerical libraries with
    the SIMD paths numpy dispatches to in this process (its AVX-512 kernels round some
    results differently from its AVX2 ones, so on packed pieces a chaotic strike or push comes
    out otherwise; `NPY_DISABLE_CPU_FEATURES`, which `benchmarks/campaign.sh` sets, turns them
    off). Recorded in every row."""
    cpu = platform.processor() or platform.machine()
    with suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    info: dict[str, Any] = {"cpu": cpu, "machine": platform.machine(),
                            "python": platform.python_version(), "numpy_simd": None}
    for name, dists in (("numpy", ("numpy",)), ("pybullet", ("pybullet",)),
                        ("opencv", ("opencv-python-headless", "opencv-python",
                                    "opencv-contrib-python-headless",
                                    "opencv-contrib-python"))):
        info[name] = None
        for dist in dists:
            with suppress(importlib.metadata.PackageNotFoundError):
                info[name] = importlib.metadata.version(dist)
                break
    for module in ("numpy._core._multiarray_umath", "numpy.core._multiarray_umath"):
        with suppress(ImportError, AttributeError):
            umath = importlib.import_module(module)
            features = umath.__cpu_features__
            info["numpy_simd"] = [t for t in umath.__cpu_dispatch__ if features.get(t)]
            break
    return info


class BenchInputError(ValueError):
    """Bad campaign input (unknown tree or formation, bad numbers); one line per problem."""


class RunTimeoutError(BaseException):
    """A run exceeded its wall-clock budget (a BaseException so the run does not swallow it)."""


@dataclass(frozen=True)
class FormationSpec:
    """One formation of a campaign: unique label, what `soma-bt run` loads, piece count."""

    label: str
    source: str
    pieces: int
    kind: str  # "shipped", "file" or "random"
    digest: str = ""  # `Formation.digest`: what its runs set up


@dataclass(frozen=True)
class Job:
    """One run of a campaign."""

    tree: str
    tree_source: str
    formation: FormationSpec
    seed: int
    gap: float

    @property
    def key(self) -> str:
        """The row key: tree|formation|seed|gap."""
        return job_key(self.tree, self.formation.label, self.seed, self.gap)

    @property
    def slug(self) -> str:
        """A file-name stem for this run's summary and recording."""
        return f"{self.formation.label}-s{self.seed}-g{self.gap:g}"


@dataclass(frozen=True)
class Settings:
    """How each run of a campaign is made (the same for every run)."""

    out_dir: Path
    max_ticks: int = 20000
    timeout_s: float = DEFAULT_TIMEOUT_S
    recordings: bool = False
    runner: str = "soma_bt.run:run"  # module:function taking RunOptions (a seam for tests)
    concurrency: int = 1  # runs in flight at once (recorded: compute_s is wall time)
    kill_grace_s: float = KILL_GRACE_S  # past timeout_s + this, the parent kills the worker
    calibrate: bool = False  # at reality gap > 0, plan with parameters estimated in that
                             # reality (see `calibrate`) instead of the nominal ones
    cell: Path | None = None  # the cell file every run (and calibration) uses; None: the
                              # built-in simulated cell
    cell_key: str = ""        # `cell_digest(cell)`, filled in when not given

    def __post_init__(self) -> None:
        if not self.cell_key:
            object.__setattr__(self, "cell_key", cell_digest(self.cell))   # frozen


BUILT_IN_CELL = "built-in"
# Rows from before `--cell` (no "cell" key: docs/results-narrow and the older docs/results-*)
# ran on the built-in cell of their time, with the workspace of 0.44 x 0.34 m, which the file
# below sets up; its `cell_digest`, fixed so that those rows keep naming it whatever the
# built-in cell becomes.
LEGACY_CELL = "docs/results-narrow/cell.toml"
LEGACY_CELL_DIGEST = "557132de5662a593"
# `cell_digest` hashed the cell files' documentation too until 2026-12-25: those digests of
# the two cells campaigns ran on (the built-in one and LEGACY_CELL), as rows written then hold
# them, and the digests of the same values now.
FORMER_DIGESTS = {"aa3b35460d39a4fb": "da494940cd8150bc", "81b028137bebd8e7": LEGACY_CELL_DIGEST}


def cell_digest(cell: Path | None) -> str:
    """What a cell file sets up, as a digest of its validated values (not of its text, so
    comments and key order do not count, and a file of the defaults is the built-in cell):
    the sections and `key = value` lines of `config_to_toml`, without its comment lines, so
    that rewording a key's documentation names no other cell. Raises CellConfigError."""
    import hashlib

    from soma_bt.cell.config import config_to_toml, load_cell_config

    values = [line for line in config_to_toml(load_cell_config(cell)).splitlines()
              if line and not line.startswith("#")]
    return hashlib.sha256("\n".join(values).encode()).hexdigest()[:16]


def row_cell(row: dict) -> tuple[str, str]:
    """The cell a result row ran on: (name, `cell_digest`). The name is "built-in" when the
    row's cell sets up what the built-in cell does now, whatever file it was read from (what
    the cell sets up decides, not where its file is); rows from before `--cell` name
    LEGACY_CELL. A digest of the former kind (`FORMER_DIGESTS`) counts as today's."""
    if "cell" not in row:
        return LEGACY_CELL, LEGACY_CELL_DIGEST
    name = row["cell"]
    digest = row.get("cell_digest") or (_built_in_digest() if name == BUILT_IN_CELL else "")
    digest = FORMER_DIGESTS.get(digest, digest)
    return (BUILT_IN_CELL if digest == _built_in_digest() else name), digest


@functools.cache
def _built_in_digest() -> str:
    return cell_digest(None)


@dataclass
class CampaignOutcome:
    """What a campaign call did: planned runs, those skipped as already done, new rows."""

    planned: int
    skipped: int
    new_rows: list[dict] = field(default_factory=list)
    interrupted: bool = False
    wall_s: float = 0.0


def job_key(tree: str, formation: str, seed: int, gap: float) -> str:
    """The key of a row (gap printed with %g so 0.2 and 0.20 agree)."""
    return f"{tree}|{formation}|{int(seed)}|{float(gap):g}"


# --------------------------------------------------------------------------------------------
# Planning a campaign


def tree_label(tree: str) -> str:
    """The label of a tree: its shipped name, or a tree file's stem."""
    return Path(tree).stem if ("/" in tree or tree.endswith(".xml")) else tree


def _list_hint(item: str, option: str, separator: str) -> str:
    """A hint when a name holds the other option's separator (`--trees` takes a comma list,
    `--formations` a space-separated one)."""
    other = " " if separator == "," else ","
    if other in item.strip():
        how = "commas" if separator == "," else "spaces"
        return f" ({option} takes names separated by {how})"
    return ""


def check_trees(trees: Sequence[str]) -> list[str]:
    """Problems with the tree names / files (validated like `soma-bt run` does)."""
    from soma_bt.trees.loader import TreeError, check_tree_file, tree_path

    problems: list[str] = []
    for tree in trees:
        try:
            found, _ = check_tree_file(tree_path(tree))
            problems += [str(p) for p in found]
        except TreeError as exc:      # no such shipped tree or file: say which option
            problems += [f"--trees {tree}: {p.reason}" + _list_hint(tree, "--trees", ",")
                         for p in exc.problems]
    labels = [tree_label(t) for t in trees]
    if len(set(labels)) != len(labels):
        problems.append(f"--trees {','.join(trees)}: two trees with the same name")
    return problems


def plan_formations(pieces: Sequence[int], formations: Sequence[str] | None, n_random: int,
                    out_dir: Path, cell_file: Path | None = None) -> list[FormationSpec]:
    """The campaign's formations: the given ones (default: the shipped ones with a piece count
    in `pieces`), plus `n_random` seeded random ones per piece count, alternately flat
    (flattest rest poses) and mixed (random rest poses), saved under `out_dir/formations/`.
    A given formation must lie in the workspace of `cell_file` (default: the built-in cell).
    Raises BenchInputError."""
    from soma_bt.cell.config import CellConfigError, load_cell_config

    try:
        cell = load_cell_config(cell_file)
    except CellConfigError as exc:
        raise BenchInputError("\n".join(f"--cell {p}" for p in exc.problems)) from exc
    problems: list[str] = []
    specs: list[FormationSpec] = []
    if formations is None:
        for name in shipped_formation_names():
            f = load_formation(name)
            if f.n_pieces in pieces:
                specs.append(FormationSpec(name, name, f.n_pieces, "shipped", f.digest()))
    else:
        for item in formations:
            try:
                f = load_formation(item)
            except FormationError as exc:
                problems += [f"--formations {item}: {p.reason}"
                             + _list_hint(item, "--formations", " ")
                             if p.file.startswith("<shipped:") else str(p)
                             for p in exc.problems]
                continue
            misplaced = placement_problems(f, cell.task.cube_size_m, cell.workspace.min_m,
                                           cell.workspace.max_m)   # the runs' cell
            if misplaced:   # else every run of it would be refused, one by one
                problems += [str(p) for p in misplaced]
                continue
            shipped = f.source.startswith("<shipped:")
            source = item if shipped else str(Path(item).resolve())
            specs.append(FormationSpec(f.name, source, f.n_pieces, "shipped" if shipped
                                       else "file", f.digest()))
    for n in pieces:
        for i in range(n_random):
            try:
                f = random_formation(n, i, flat=i % 2 == 0)
            except ValueError as exc:
                problems.append(f"--random with {n} pieces: {exc}")
                break
            path = out_dir / "formations" / f"{f.name}.toml"
            if not path.is_file():
                path.parent.mkdir(parents=True, exist_ok=True)
                save_formation(f, path)
            specs.append(FormationSpec(f.name, str(path), n, "random", f.digest()))
    labels = [s.label for s in specs]
    twice = sorted({k for k in labels if labels.count(k) > 1})
    if twice:
        problems.append(f"formations with the same name: {', '.join(twice)} (rename one)")
    if problems:
        raise BenchInputError("\n".join(problems))
    return specs


def plan_jobs(trees: Sequence[str], formations: Sequence[FormationSpec], seeds: int,
              gaps: Sequence[float]) -> list[Job]:
    """Every tree x formation x gap, at reality seeds 0..seeds-1 when the gap is above 0 and
    at seed 0 alone at gap 0 (a seed draws the reality's physical parameters; at gap 0 they
    are the nominal ones whatever the seed, and a run replays exactly, so another seed would
    only repeat the run). The trees of one formation, seed and gap are neighbours so a
    partial campaign still pairs them."""
    return [Job(tree_label(t), t, f, seed, float(gap))
            for seed in range(seeds) for f in formations for gap in gaps for t in trees
            if seed == 0 or float(gap) > 0]


# --------------------------------------------------------------------------------------------
# Rows


def load_rows(path: Path) -> dict[str, dict]:
    """Rows of a results file by key (the last row of a key wins). A last line without its
    newline is a row cut off while it was written (`drop_torn_tail` removes it) and is
    skipped; any other line that is not a row raises BenchInputError naming the file and the
    line: skipping it dropped that run from the tables without a word, and a resume ran it
    again."""
    rows: dict[str, dict] = {}
    if not path.is_file():
        return rows
    text = path.read_text(encoding="utf-8", errors="replace")
    lines = text.splitlines()
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as exc:
            if number == len(lines) and not text.endswith("\n"):
                continue                                 # torn last line
            raise BenchInputError(f"{path}:{number}: not a results row ({exc.msg}): mend or "
                                  "delete the line (its run then runs again)") from exc
        if not isinstance(row, dict) or "key" not in row:
            raise BenchInputError(f"{path}:{number}: not a results row (no 'key'): mend or "
                                  "delete the line (its run then runs again)")
        rows[row["key"]] = row
    return rows


def drop_torn_tail(path: Path) -> str | None:
    """Cut a last line left unfinished by a campaign killed mid-write (no final newline), so
    the next row appended starts a line of its own instead of being glued to the fragment
    and lost; returns the fragment cut (None when the file ends cleanly)."""
    if not path.is_file():
        return None
    data = path.read_bytes()
    if not data or data.endswith(b"\n"):
        return None
    keep = data.rfind(b"\n") + 1
    with path.open("r+b") as fh:
        fh.truncate(keep)
    return data[keep:].decode("utf-8", "replace")


def append_row(path: Path, row: dict) -> None:
    """Append one row to the results file, flushed to disk."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a", encoding="utf-8") as fh:
        fh.write(json.dumps(row, sort_keys=False) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def make_row(job: Job, *, wall_s: float, concurrency: int = 1, summary: dict | None = None,
             summary_path: Path | None = None, planning_s: float | None = None,
             perception_s: float | None = None, status: str | None = None,
             error: str | None = None, params: Path | None = None,
             max_ticks: int | None = None, cell: Path | None = None,
             cell_key: str | None = None) -> dict:
    """The row of one run: key figures, the judged success and the summary path.

    `status` overrides the tree status (ERROR, TIMEOUT); such a row never succeeds.
    `decisions` = scatters + pushes + picks (each one planned); planning time per decision =
    planning wall time / decisions.
    """
    counts = {"scatters": 0, "pushes": 0, "picks": 0, "perceptions": 0, "ticks": 0}
    times: dict[str, float | None] = {"singulation_s": None, "robot_s": None,
                                      "compute_s": None, "total_s": None}
    verdict = None
    if summary is not None:
        counts.update(summary.get("counts", {}))
        times.update(summary.get("times", {}))
        verdict = judge(summary)
        error = error or summary.get("error")
    decisions = counts["scatters"] + counts["pushes"] + counts["picks"]
    per_decision = (planning_s / decisions if planning_s is not None and decisions
                    else None)
    times.update({"planning_s": _r(planning_s), "perception_s": _r(perception_s),
                  "wall_s": _r(wall_s)})
    crashed = status in CRASH_STATUSES
    return {
        "schema": ROW_SCHEMA, "key": job.key, "tree": job.tree, "formation": job.formation.label,
        "formation_kind": job.formation.kind, "formation_source": job.formation.source,
        "formation_digest": job.formation.digest,
        "pieces": job.formation.pieces, "seed": job.seed, "gap": job.gap,
        "status": status or (summary or {}).get("status", "ERROR"),
        "success": bool(verdict is not None and verdict.success and not crashed),
        "reasons": (verdict.reasons if verdict is not None else []) + (
            [f"{status.lower()}: {error}"] if crashed else []),
        "counts": counts, "times": times,
        "decisions": decisions, "planning_per_decision_s": _r(per_decision),
        "concurrency": concurrency,
        "params": str(params) if params is not None else "nominal",
        "cell": str(cell) if cell is not None else BUILT_IN_CELL,
        "cell_digest": cell_key,
        "max_ticks": max_ticks,
        "picked": verdict.picked if verdict else [],
        "unsafe_picks": verdict.unsafe_picks if verdict else [],
        "failed_grasps": verdict.failed_grasps if verdict else 0,
        "lost": verdict.lost if verdict else [],
        "isolated_after_scatter": verdict.isolated_after_scatter if verdict else None,
        "groups_after_scatter": verdict.groups_after_scatter if verdict else None,
        "error": error,
        "summary": str(summary_path) if summary_path is not None and summary is not None
        else None,
        "recording": (summary or {}).get("recording"),
        "host": host_info(),
    }


def _r(x: float | None) -> float | None:
    return None if x is None else round(float(x), 4)


def resume_conflicts(jobs: Sequence[Job], settings: Settings,
                     rows: dict[str, dict]) -> list[str]:
    """Why the rows already in a campaign directory were made differently from how `settings`
    would make these jobs (one line each; empty when they may share its tables). Adding
    trees, formations, seeds or gaps to a directory extends its campaign; a different tick
    budget, calibration, or another formation under a name the directory already ran would
    mix runs that are not comparable (or skip a run as done when it is not)."""
    problems: list[str] = []
    ticks = sorted({int(r["max_ticks"]) for r in rows.values()
                    if r.get("max_ticks") is not None} - {settings.max_ticks})
    if ticks:
        problems.append(f"its runs had --max-ticks {', '.join(map(str, ticks))}, this campaign "
                        f"{settings.max_ticks}")
    shifted = [r for r in rows.values() if float(r["gap"]) > 0
               and r.get("status") not in CRASH_STATUSES]
    other = [r for r in shifted
             if (r.get("params", "nominal") != "nominal") != settings.calibrate]
    if other:
        problems.append(
            f"{len(other)} of its runs at gap > 0 planned with "
            + ("the nominal parameters (--no-calibrate), this campaign calibrates"
               if settings.calibrate else
               "parameters estimated in their reality, this campaign has --no-calibrate"))
    other_cells = sorted({name for name, digest in map(row_cell, rows.values())
                          if digest != settings.cell_key})
    if other_cells:   # what the cell sets up decides, not where its file is
        problems.append(f"its runs ran on another cell ({', '.join(other_cells)}), this "
                        f"campaign on {settings.cell or BUILT_IN_CELL}")
    ran: dict[str, tuple[str, str, str]] = {}
    for r in rows.values():
        ran.setdefault(r["formation"], (r.get("formation_kind", ""),
                                        r.get("formation_source", ""),
                                        r.get("formation_digest", "")))
    for f in sorted({j.formation for j in jobs}, key=lambda f: f.label):
        kind, source, digest = ran.get(f.label, (f.kind, f.source, f.digest))
        if digest and f.digest:
            # What the runs set up decides, not where the file is: the same file edited was
            # resumed as done, a byte-identical copy elsewhere refused.
            if digest != f.digest:
                problems.append(f"formation {f.label}: its runs set up another formation "
                                f"under this name ({kind} {source}), not this campaign's "
                                f"{f.kind} {f.source} (rename one)")
        elif kind != f.kind or (kind == "file" and source != f.source):
            problems.append(f"formation {f.label}: it ran {kind} {source}, this campaign "
                            f"{f.kind} {f.source} (rename one)")
    return [f"{settings.out_dir}: {p}; use the same settings or another --out"
            for p in problems]


# --------------------------------------------------------------------------------------------
# Calibration


def params_path(out_dir: Path, seed: int, gap: float) -> Path:
    """Where a campaign keeps the parameters estimated in the reality of (seed, gap)."""
    return out_dir / "params" / f"seed{int(seed)}-gap{float(gap):g}.toml"


def calibrate(out_dir: Path, seed: int, gap: float,
              plan: CalibrationPlan | None = None, cell: Path | None = None) -> Path:
    """What a user of the cell does before running at an unknown reality: the paper's §4
    calibration (`soma-bt estimate`: strike and pair experiments filmed and tracked in the
    simulated cell of this seed and reality gap, estimated, and corrected by replay in the
    virtual world, as the command does by default). `plan`: which experiments (default:
    every piece, as the command's default); `cell`: the cell file (default: the built-in
    cell). Writes and returns `params_path`; an existing file is kept (a resumed campaign
    plans with the same values)."""
    from soma_bt.cell.config import load_cell_config
    from soma_bt.physics.calibration import plan_for_events, replay_corrected, run_calibration
    from soma_bt.physics.estimation import estimate
    from soma_bt.physics.params import nominal_params, params_to_toml

    path = params_path(out_dir, seed, gap)
    if path.is_file():
        return path
    cfg = load_cell_config(cell)
    cfg.reality.gap = float(gap)
    rec = run_calibration(cfg, seed, plan=plan)
    raw = estimate(rec.tracks, rec.events, nominal_params(cfg))
    est = replay_corrected(cfg, raw, plan_for_events(rec.events), nominal_params(cfg)).estimate
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(params_to_toml(est.params, comment=f"soma-bt bench calibration: simulated "
                                  f"cell, reality seed {seed}, gap {gap:g}, corrected by "
                                  "replay"), encoding="utf-8")
    tmp.replace(path)
    return path


def job_params(job: Job, settings: Settings) -> Path | None:
    """The parameter file a job plans with (None: the nominal values)."""
    return (params_path(settings.out_dir, job.seed, job.gap)
            if settings.calibrate and job.gap > 0 else None)


# --------------------------------------------------------------------------------------------
# One run, inside a worker


@contextmanager
def _deadline(seconds: float) -> Iterator[None]:
    """Raise RunTimeoutError in this (main) thread after `seconds` of wall time."""
    def fire(signum: int, frame: Any) -> None:
        raise RunTimeoutError(f"run exceeded {seconds:g} s of wall time")

    if not (seconds > 0 and math.isfinite(seconds)):
        yield
        return
    try:
        previous = signal.signal(signal.SIGALRM, fire)
    except ValueError:  # not the main thread: no in-process deadline (the parent still kills)
        yield
        return
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)


def resolve_runner(spec: str) -> Callable[..., Any]:
    """The function named "module:function"."""
    module, _, name = spec.partition(":")
    return getattr(importlib.import_module(module), name)


def execute_job(job: Job, settings: Settings,
                runner: Callable[..., Any] | None = None) -> dict:
    """Run one job in this process and return its row; never raises (bar KeyboardInterrupt)."""
    from soma_bt.run import RunOptions

    t0 = time.perf_counter()
    summary_path = settings.out_dir / "summaries" / job.tree / f"{job.slug}.json"
    recording = (settings.out_dir / "recordings" / job.tree / f"{job.slug}.rrd"
                 if settings.recordings else None)
    options = RunOptions(tree=job.tree_source, formation=job.formation.source, seed=job.seed,
                         gap=job.gap, backend="sim", cell=settings.cell,
                         params=job_params(job, settings),
                         summary=summary_path, recording=recording,
                         record=settings.recordings, max_ticks=settings.max_ticks,
                         log_dir=settings.out_dir / "logs", progress=False,
                         sigint_stops=False)   # the worker ignores Ctrl-C: the parent decides
    summary_path.unlink(missing_ok=True)
    base = {"concurrency": settings.concurrency, "summary_path": summary_path,
            "max_ticks": settings.max_ticks,
            "params": options.params, "cell": settings.cell, "cell_key": settings.cell_key}
    try:
        run = runner or resolve_runner(settings.runner)
        with _deadline(settings.timeout_s):
            result = run(options)
    except RunTimeoutError as exc:
        return make_row(job, wall_s=time.perf_counter() - t0, summary=_read(summary_path),
                        status="TIMEOUT", error=str(exc), **base)
    except Exception as exc:  # noqa: BLE001 - one bad run must not end the campaign
        traceback.print_exc()
        return make_row(job, wall_s=time.perf_counter() - t0, summary=_read(summary_path),
                        status="ERROR", error=f"{type(exc).__name__}: {exc}", **base)
    stats = getattr(getattr(result, "context", None), "stats", None)
    base["summary_path"] = Path(getattr(result, "summary_path", summary_path))
    return make_row(job, wall_s=time.perf_counter() - t0, summary=result.summary,
                    planning_s=getattr(stats, "planning_s", None),
                    perception_s=getattr(stats, "perception_s", None), **base)


def _read(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _redirect_output(log_path: Path) -> None:
    """Send this process's stdout and stderr (file descriptors too) to a log file."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    sys.stdout = open(1, "w", buffering=1, closefd=False)
    sys.stderr = open(2, "w", buffering=1, closefd=False)


def worker_main(wid: int, conn: Connection, settings: Settings) -> None:
    """A worker process: receive jobs, run each in-process, send its row back; None ends."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides what Ctrl-C means
    exit_with_parent()
    os.environ.setdefault("MPLBACKEND", "Agg")
    _redirect_output(settings.out_dir / "logs" / f"worker-{wid}.log")
    while True:
        try:
            job = conn.recv()
        except EOFError:
            return
        if job is None:
            return
        print(f"--- {time.strftime('%H:%M:%S')} {job.key}", flush=True)
        conn.send(execute_job(job, settings))


# --------------------------------------------------------------------------------------------
# Progress


class ProgressBar:
    """One progress line with an ETA on stderr: rewritten with \\r on a TTY (cut to the
    terminal's width: a line that wrapped could not be rewritten), else printed every
    `interval_s` seconds."""

    def __init__(self, total: int, stream: TextIO, tty: bool | None = None,
                 interval_s: float = 30.0, width: int = 28, columns: int | None = None
                 ) -> None:
        self.total = total
        self.stream = stream
        self.tty = stream.isatty() if tty is None else tty
        self.columns = columns if columns is not None else _terminal_columns(stream) - 1
        self.interval_s = interval_s
        self.width = width
        self.t0 = time.monotonic()
        self._last = -math.inf
        self._shown = False
        self._text = ""

    def line(self, done: int, ok: int, running: int) -> str:
        """The progress text for `done` of `total` runs finished (`ok` of them successes)."""
        elapsed = time.monotonic() - self.t0
        frac = done / self.total if self.total else 1.0
        eta = (_hms(elapsed / done * (self.total - done)) if done else "--")
        figures = (f"{done}/{self.total} {frac:4.0%}  ok {ok}  fail {done - ok}  "
                   f"running {running}  elapsed {_hms(elapsed)}  ETA {eta}")
        width = min(self.width, self.columns - len(figures) - 3) if self.tty else self.width
        if width < 5:   # a narrow terminal: the figures, without the bar
            return figures
        filled = int(round(frac * width))
        return f"[{'#' * filled}{'.' * (width - filled)}] {figures}"

    def update(self, done: int, ok: int, running: int, force: bool = False) -> None:
        """Show the progress (throttled unless `force`)."""
        now = time.monotonic()
        text = self.line(done, ok, running)
        if self.tty:
            if force or now - self._last >= 0.5:
                self.stream.write("\r" + text.ljust(self.columns)[:self.columns])
                self.stream.flush()
                self._last, self._shown = now, True
        elif (force and text != self._text) or now - self._last >= self.interval_s:
            self.stream.write(text + "\n")
            self.stream.flush()
            self._last, self._text = now, text

    def note(self, text: str) -> None:
        """Print a line of its own without garbling the progress line."""
        if self.tty and self._shown:
            self.stream.write("\r" + " " * self.columns + "\r")
        self.stream.write(text + "\n")
        self.stream.flush()
        self._last = -math.inf

    def close(self) -> None:
        """End the progress line."""
        if self.tty and self._shown:
            self.stream.write("\n")
            self.stream.flush()


def _terminal_columns(stream: TextIO, fallback: int = 111) -> int:
    """The width of the terminal `stream` writes to (`fallback` when it is none)."""
    try:
        return max(os.get_terminal_size(stream.fileno()).columns, 20)
    except (AttributeError, ValueError, OSError):
        return fallback


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else (f"{m}m{s:02d}s" if m else f"{s}s")


# --------------------------------------------------------------------------------------------
# The parent


@dataclass
class _Worker:
    wid: int
    process: Any
    conn: Connection
    job: Job | None = None
    started: float = 0.0


def default_jobs() -> int:
    """All the cores this process may use."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:
        return max(os.cpu_count() or 1, 1)


@contextmanager
def _child_env(concurrency: int) -> Iterator[None]:
    """While inside, processes started inherit one BLAS thread each (when runs overlap and the
    user set nothing); the parent's environment is restored on exit."""
    saved = {k: os.environ.get(k) for k in _ONE_THREAD_ENV}
    if concurrency > 1:
        for k in _ONE_THREAD_ENV:
            os.environ.setdefault(k, "1")
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run_campaign(jobs: Sequence[Job], settings: Settings, n_workers: int | None = None,
                 stream: TextIO | None = None, retry_errors: bool = False,
                 on_row: Callable[[dict], None] | None = None,
                 progress_interval_s: float = 30.0) -> CampaignOutcome:
    """Run the jobs not yet in `out_dir/results.jsonl`, in worker processes; see the module
    docstring. Ctrl-C / SIGTERM stop the campaign (runs in flight are dropped, and redone on
    resume). `retry_errors` also reruns rows whose status is ERROR or TIMEOUT."""
    stream = stream if stream is not None else sys.stderr
    t_start = time.monotonic()
    results = settings.out_dir / RESULTS_FILE
    settings.out_dir.mkdir(parents=True, exist_ok=True)
    torn = drop_torn_tail(results)
    if torn is not None:
        stream.write(f"bench: dropped an unfinished last line of {results} ({len(torn)} "
                     "characters, a run cut off while it was written: it runs again)\n")
    done = load_rows(results)
    todo = [j for j in jobs if j.key not in done
            or (retry_errors and done[j.key].get("status") in CRASH_STATUSES)]
    outcome = CampaignOutcome(planned=len(jobs), skipped=len(jobs) - len(todo))
    if not todo:
        return outcome
    for seed, gap in sorted({(j.seed, j.gap) for j in todo if job_params(j, settings)}):
        if not params_path(settings.out_dir, seed, gap).is_file():
            stream.write(f"bench: calibrating the reality of seed {seed}, gap {gap:g} "
                         "(soma-bt estimate in the simulated cell, about 90 s)\n")
            stream.flush()
            calibrate(settings.out_dir, seed, gap, cell=settings.cell)
    n_workers = max(1, min(n_workers or default_jobs(), len(todo)))
    settings = replace(settings, concurrency=n_workers)
    mp = multiprocessing.get_context("spawn")
    bar = ProgressBar(len(todo), stream, interval_s=progress_interval_s)
    pending = list(reversed(todo))
    workers: dict[int, _Worker] = {}
    next_id = 0
    ok = 0

    def spawn() -> _Worker:
        nonlocal next_id
        parent, child = mp.Pipe()
        proc = mp.Process(target=worker_main, args=(next_id, child, settings), daemon=False,
                          name=f"soma-bt-bench-{next_id}")
        with _child_env(n_workers), main_script_hidden():
            proc.start()
        child.close()
        w = _Worker(next_id, proc, parent)
        workers[next_id] = w
        next_id += 1
        return w

    def record(row: dict) -> None:
        nonlocal ok
        append_row(results, row)
        outcome.new_rows.append(row)
        ok += bool(row["success"])
        if row["status"] in CRASH_STATUSES:
            bar.note(f"{row['status']}: {row['key']}: {row['error']}")
        if on_row is not None:
            on_row(row)

    def retire(w: _Worker) -> None:
        workers.pop(w.wid, None)
        if w.process.is_alive():
            w.process.kill()
        w.process.join(5)
        w.conn.close()

    from soma_bt.run import signal_raises, sigterm_raises

    try:
        # SIGINT too, even where it was inherited ignored (a bench started in the background
        # of a script): `kill -INT` went unheard and the campaign ran to its end.
        with sigterm_raises(KeyboardInterrupt), signal_raises(signal.SIGINT, KeyboardInterrupt):
            for _ in range(n_workers):
                spawn()
            while pending or any(w.job is not None for w in workers.values()):
                for w in list(workers.values()):
                    if w.job is None and pending:
                        job = pending.pop()
                        try:
                            w.conn.send(job)
                        except OSError:  # the idle worker died: replace it, keep the job
                            pending.append(job)
                            retire(w)
                            spawn()
                            continue
                        w.job, w.started = job, time.monotonic()
                busy = [w for w in workers.values() if w.job is not None]
                ready = wait([w.conn for w in busy], timeout=0.5)
                for w in busy:
                    assert w.job is not None
                    elapsed = time.monotonic() - w.started
                    if w.conn in ready:
                        try:
                            row = w.conn.recv()
                        except (EOFError, OSError):
                            w.process.join(5)
                            code = w.process.exitcode
                            row = make_row(w.job, wall_s=elapsed, concurrency=n_workers,
                                           max_ticks=settings.max_ticks, cell=settings.cell,
                                           cell_key=settings.cell_key, status="ERROR",
                                           error=f"worker died (exit code {code})")
                            retire(w)
                            if pending:
                                spawn()
                        else:
                            w.job = None
                        record(row)
                    elif elapsed > settings.timeout_s + settings.kill_grace_s:
                        row = make_row(w.job, wall_s=elapsed, concurrency=n_workers,
                                       max_ticks=settings.max_ticks, cell=settings.cell,
                                       cell_key=settings.cell_key, status="TIMEOUT",
                                       error=f"worker killed after {elapsed:.0f} s")
                        retire(w)
                        record(row)
                        if pending:
                            spawn()
                bar.update(len(outcome.new_rows), ok,
                           sum(w.job is not None for w in workers.values()))
    except KeyboardInterrupt:
        outcome.interrupted = True
    finally:
        for w in list(workers.values()):
            if w.job is None and w.process.is_alive():
                with suppress(OSError):
                    w.conn.send(None)
        for w in list(workers.values()):
            if w.job is None:
                w.process.join(10)
            retire(w)
        bar.update(len(outcome.new_rows), ok, 0, force=True)
        bar.close()
    outcome.wall_s = time.monotonic() - t_start
    return outcome
