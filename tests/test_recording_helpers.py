"""Shared readers of Rerun recordings for the tests (`rerun.chunk.RrdReader`)."""

import warnings
from pathlib import Path

import numpy as np
import rerun.chunk as rrc


def rows_per_entity(path: Path) -> dict[str, int]:
    """Rows logged per entity path in a recording (static rows included)."""
    out: dict[str, int] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for chunk in rrc.RrdReader(path).stream():
            out[str(chunk.entity_path)] = out.get(str(chunk.entity_path), 0) + chunk.num_rows
    return out


def log_texts(rrd: Path) -> list[str]:
    """Every text log line of a recording."""
    texts: list[str] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for chunk in rrc.RrdReader(rrd).stream():
            if str(chunk.entity_path) == "/log":
                for row in chunk.to_record_batch().column("TextLog:text").to_pylist():
                    texts.extend(row or [])
    return texts


def tcp_path(rrd: Path) -> np.ndarray:
    """The last logged TCP path of a recording, (n, 3)."""
    last: list = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for chunk in rrc.RrdReader(rrd).stream():
            if str(chunk.entity_path) == "/world/tcp/path":
                rows = [r for r in chunk.to_record_batch().column("LineStrips3D:strips")
                        .to_pylist() if r]
                last = rows[-1] if rows else last
    return np.asarray(last[0] if last else np.zeros((0, 3)), float)
