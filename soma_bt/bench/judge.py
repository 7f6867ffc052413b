"""Success of a run, judged from its summary's true state, never from the tree's
status alone.

Picking trees (`hybrid`, `pure_push`, any user tree): the run succeeds when the tree returned
SUCCESS, no piece was lost, and every piece of the initial state was picked safely: at grasp
time (`picks[i].table`) the picked piece is at least the clearance from every other piece on
the table, and it is not on the table in the `final` state (a pick that did not take the
piece away is no pick). `scatter_once`: the run succeeds when, in `after_scatter`, every
piece is isolated, its centre of mass lies inside the workspace rectangle and not below the
table top, and no piece is in the summary's `lost` (the sim's test, which also counts a piece
above the arm's reach or no longer at a finite point).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from soma_bt.soma.distance import (
    PieceGeometry,
    clusters,
    geometry_from_block,
    piece_distance,
    singletons,
)

SCATTER_ONLY_TREES = ("scatter_once",)


@dataclass
class PickCheck:
    """One grasp: the piece, whether it was isolated, and its nearest neighbour on the table."""

    piece: str
    safe: bool
    nearest: str | None
    distance_m: float | None
    failed: bool = False


@dataclass
class Verdict:
    """The judged outcome of one run; `reasons` says why it failed (empty on success)."""

    success: bool
    reasons: list[str] = field(default_factory=list)
    picked: list[str] = field(default_factory=list)
    unsafe_picks: list[str] = field(default_factory=list)
    failed_grasps: int = 0
    lost: list[str] = field(default_factory=list)
    isolated_after_scatter: list[str] | None = None
    groups_after_scatter: list[list[str]] | None = None  # clusters, isolated pieces as ones


def _geometries(blocks: list[dict], size_m: float) -> list[PieceGeometry]:
    return [geometry_from_block(b, size_m) for b in blocks]


def check_pick(pick: dict[str, Any], size_m: float, clearance_m: float) -> PickCheck:
    """Whether the picked piece was isolated in `pick["table"]` at grasp time."""
    letter = pick["piece"]
    table = _geometries(pick.get("table", {}).get("blocks", []), size_m)
    failed = bool(pick.get("failed"))
    mine = [g for g in table if g.letter == letter]
    if not mine:
        return PickCheck(letter, False, None, None, failed)
    others = [g for g in table if g.letter != letter]
    if not others:
        return PickCheck(letter, True, None, None, failed)
    dists = [(piece_distance(mine[0], g), g.letter) for g in others]
    d, nearest = min(dists)
    return PickCheck(letter, d >= clearance_m, nearest, d, failed)


def after_scatter_groups(summary: dict[str, Any]) -> list[list[str]] | None:
    """The pieces' groups at the clearance once they came to rest after the strike (an
    isolated piece is a group of one), from the true `after_scatter`; None without a strike."""
    after = summary.get("after_scatter")
    if after is None:
        return None
    blocks = after.get("blocks", [])
    return clusters(_geometries(blocks, float(summary["cube_size"])),
                    float(summary["clearance"]))


def _singles(groups: list[list[str]] | None) -> list[str] | None:
    return None if groups is None else singletons(groups)


def _inside(block: dict, lo: np.ndarray, hi: np.ndarray) -> bool:
    com = np.asarray(block["cubes"], float).mean(axis=0)
    return bool(com[2] >= 0.0 and np.all(com[:2] >= lo) and np.all(com[:2] <= hi))


def judge_scatter(summary: dict[str, Any]) -> Verdict:
    """scatter_once: every piece isolated and inside the workspace in `after_scatter`."""
    expected = sorted(b["piece"] for b in summary.get("initial", {}).get("blocks", []))
    lost = sorted(summary.get("lost", []))
    after = summary.get("after_scatter")
    if after is None:
        return Verdict(False, ["no scatter: after_scatter is absent"], lost=lost)
    blocks = after.get("blocks", [])
    reasons: list[str] = []
    present = sorted(b["piece"] for b in blocks)
    missing = sorted(set(expected) - set(present))
    if missing:
        reasons.append(f"missing after the strike: {','.join(missing)}")
    lo = np.asarray(summary["workspace"]["min"], float)
    hi = np.asarray(summary["workspace"]["max"], float)
    outside = sorted(b["piece"] for b in blocks if not _inside(b, lo, hi))
    if outside:
        reasons.append(f"outside the workspace: {','.join(outside)}")
    groups = after_scatter_groups(summary) or []
    joined = ["+".join(g) for g in groups if len(g) > 1]
    if joined:
        reasons.append(f"clustered: {' '.join(joined)}")
    if not expected:
        reasons.append("no initial state")
    return Verdict(not reasons, reasons, lost=lost, isolated_after_scatter=_singles(groups),
                   groups_after_scatter=groups)


def judge_picking(summary: dict[str, Any]) -> Verdict:
    """Picking trees: tree SUCCESS, none lost, every piece picked once and safely."""
    size, clearance = float(summary["cube_size"]), float(summary["clearance"])
    expected = sorted(b["piece"] for b in summary.get("initial", {}).get("blocks", []))
    lost = sorted(summary.get("lost", []))
    reasons: list[str] = []
    if summary.get("status") != "SUCCESS":
        reasons.append(f"tree status {summary.get('status')}")
    if lost:
        reasons.append(f"lost: {','.join(lost)}")
    checks = [check_pick(p, size, clearance) for p in summary.get("picks", [])]
    done = [c for c in checks if not c.failed]
    picked = [c.piece for c in done]
    unsafe = [c.piece for c in done if not c.safe]
    for c in done:
        if not c.safe and c.distance_m is None:
            reasons.append(f"unsafe pick: {c.piece} not on the table at grasp time")
        elif not c.safe:
            reasons.append(f"unsafe pick: {c.piece} {c.distance_m * 1000:.1f} mm from "
                           f"{c.nearest} (< {clearance * 1000:.0f} mm)")
    missing = sorted(set(expected) - set(picked))
    if missing:
        reasons.append(f"not picked: {','.join(missing)}")
    twice = sorted({k for k in picked if picked.count(k) > 1})
    if twice:
        reasons.append(f"picked twice: {','.join(twice)}")
    left = sorted({b["piece"] for b in summary.get("final", {}).get("blocks", [])}
                  & set(picked) - set(lost))   # e.g. placed beside the bin, not in it
    if left:
        reasons.append(f"on the table at the end though picked: {','.join(left)}")
    if not expected:
        reasons.append("no initial state")
    groups = after_scatter_groups(summary)
    return Verdict(not reasons, reasons, picked=picked, unsafe_picks=unsafe,
                   failed_grasps=sum(c.failed for c in checks), lost=lost,
                   isolated_after_scatter=_singles(groups), groups_after_scatter=groups)


def judge(summary: dict[str, Any]) -> Verdict:
    """Judge a run summary: by `judge_scatter` when its tree is scatter_once, else by
    `judge_picking`."""
    if summary.get("tree") in SCATTER_ONLY_TREES:
        return judge_scatter(summary)
    return judge_picking(summary)


def reason_kind(reason: str) -> str:
    """The category of a failure reason: its text before the first ':'."""
    return reason.split(":", 1)[0].strip()
