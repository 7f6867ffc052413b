"""The run summary (DESIGN §5): one JSON file per run, written whatever way the run ends.

`RunRecord` collects the states as the run goes (the run orchestration fills it from the sim
backend's evaluation hooks, or from perception on the other backends); `build_summary` turns
it into the contract's JSON object and `write_summary` writes it atomically.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from soma_bt.behaviours.context import RunStats
from soma_bt.cell.config import CellConfig

SCHEMA = "soma-bt/run-summary/1"


@dataclass
class RunRecord:
    """What a summary reports about one run (BLOCK lists are DESIGN §5 BLOCKs)."""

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
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(summary, indent=1, default=_jsonable) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def _jsonable(value: Any) -> Any:
    """numpy scalars and arrays as plain JSON values."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
