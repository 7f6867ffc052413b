"""The run summary: one JSON file per run, written whatever way the run ends (README,
Recordings and run summaries).

`RunRecord` collects the states as the run goes (the run orchestration fills it from the sim
backend's evaluation hooks, or from perception on the other backends); `build_summary` turns
it into the contract's JSON object and `write_summary` writes it atomically
(a temporary file of its own, renamed: two runs given the same path each leave a whole file,
the last one's) and as strict JSON (non-finite numbers become null).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from soma_bt.behaviours.context import RunStats
from soma_bt.cell.config import CellConfig

SCHEMA = "soma-bt/run-summary/1"


@dataclass
class RunRecord:
    """What a summary reports about one run (BLOCK lists: the summary's BLOCKs)."""

    tree: str
    backend: str
    formation: str
    seed: int
    initial: list[dict] = field(default_factory=list)
    after_scatter: list[dict] | None = None
    picks: list[dict] = field(default_factory=list)
    final: list[dict] = field(default_factory=list)
    lost: list[str] = field(default_factory=list)
    status: str = "INVALID"
    error: str | None = None
    recording: str | None = None


def build_summary(record: RunRecord, cfg: CellConfig, stats: RunStats,
                  robot_s: float) -> dict[str, Any]:
    """The summary object; `after_scatter` is absent when no scatter happened."""
    out: dict[str, Any] = {
        "schema": SCHEMA,
        "tree": record.tree, "backend": record.backend, "formation": record.formation,
        "seed": record.seed,
        "status": record.status,
        "cube_size": cfg.task.cube_size_m, "clearance": cfg.task.clearance_m,
        "gap": cfg.reality.gap,
        "workspace": {"min": list(cfg.workspace.min_m), "max": list(cfg.workspace.max_m)},
        "counts": stats.counts(),
        "times": stats.times(robot_s),
        "initial": {"blocks": record.initial},
    }
    if record.after_scatter is not None:
        out["after_scatter"] = {"blocks": record.after_scatter}
    out.update({
        "picks": record.picks,
        "final": {"blocks": record.final},
        "lost": sorted(record.lost),
        "error": record.error,
        "recording": record.recording,
    })
    return out


def write_summary(path: str | Path, summary: dict[str, Any]) -> Path:
    """Write the summary JSON (via a temporary file, so a reader never sees half of it)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(_finite(summary), indent=1, default=_jsonable, allow_nan=False) + "\n"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def blocked_directory(directory: str | Path) -> tuple[Path, str] | None:
    """What would stop files being written in `directory`, made with its parents when missing
    (as `write_summary` and the recorder make them): its nearest existing ancestor and why,
    "file" (it is no directory) or "unwritable"; None when nothing would."""
    here = Path(directory)
    while not here.exists() and here != here.parent:
        here = here.parent
    if not here.is_dir():
        return here, "file"
    if not os.access(here, os.W_OK | os.X_OK):
        return here, "unwritable"
    return None


def _jsonable(value: Any) -> Any:
    """numpy scalars and arrays as plain JSON values."""
    if hasattr(value, "tolist"):
        return _finite(value.tolist())
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _finite(value: Any) -> Any:
    """The value with every NaN / infinite float as None (null): JSON has no NaN, and a
    summary must stay readable after a physics blow-up."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value
