"""Bench report: group figures, the paired time ratio, the paper beside ours, targets,
failure reasons, CSV and plots — on synthetic rows."""

from __future__ import annotations

import csv
import statistics
from pathlib import Path

import pytest

from soma_bt.bench.campaign import FormationSpec, Job, make_row
from soma_bt.bench.report import (
    PLOTS,
    aggregate,
    paired_ratio,
    pushes_left,
    render_markdown,
    short_error,
    strike_pays_table,
    strike_table,
    write_report,
)

ERROR = ("h.Singulate.PlanPush_2a149e59-9f84-48cd-a32f-b893466d83ef: no push found for the "
         "remaining clusters ['V']")


def row(tree: str, formation: str, seed: int, gap: float, success: bool, t: float,
        pushes: int = 1, pieces: int = 7, planning_s: float = 0.6, status: str = "SUCCESS"
        ) -> dict:
    return {"key": f"{tree}|{formation}|{seed}|{gap:g}", "tree": tree, "formation": formation,
            "pieces": pieces, "seed": seed, "gap": gap, "status": status, "success": success,
            "reasons": [] if success else ["tree status FAILURE", "not picked: A,B"],
            "counts": {"scatters": int(tree != "pure_push"), "pushes": pushes, "picks": 7,
                       "perceptions": 9, "ticks": 100},
            "times": {"singulation_s": t, "planning_s": planning_s, "wall_s": 30.0},
            "decisions": int(tree != "pure_push") + pushes + 7,
            "error": None if success else ERROR}


ROWS = [
    row("hybrid", "seven-a", 0, 0.0, True, 6.0), row("hybrid", "seven-b", 0, 0.0, True, 8.0),
    row("hybrid", "seven-c", 0, 0.0, False, 50.0, pushes=3),
    row("pure_push", "seven-a", 0, 0.0, True, 30.0, pushes=7),
    row("pure_push", "seven-b", 0, 0.0, True, 26.0, pushes=8),
    row("pure_push", "seven-c", 0, 0.0, True, 31.0, pushes=9),
    row("scatter_once", "three-a", 0, 0.0, True, 0.6, pushes=0, pieces=3),
    row("hybrid", "seven-a", 0, 0.2, True, 7.0),
]


def test_group_figures() -> None:
    groups = {(g.tree, g.pieces, g.gap): g for g in aggregate(ROWS)}
    assert list(groups)[:3] == [("hybrid", 7, 0.0), ("hybrid", 7, 0.2), ("pure_push", 7, 0.0)]
    h = groups[("hybrid", 7, 0.0)]
    assert (h.runs, h.successes) == (3, 2) and h.success_rate == pytest.approx(2 / 3)
    assert h.singulation_mean_s == pytest.approx(7.0)  # successful runs only
    assert h.singulation_sd_s == pytest.approx(statistics.stdev([6.0, 8.0]))
    assert h.singulation_cv_percent == pytest.approx(h.singulation_sd_s / 7.0 * 100)
    assert h.pushes_mean == pytest.approx(5 / 3) and h.scatters_mean == 1.0
    assert h.planning_per_decision_s == pytest.approx(3 * 0.6 / (9 + 9 + 11))
    assert groups[("hybrid", 7, 0.2)].singulation_sd_s is None  # one run: no SD


def test_ratio_pairs_only_formations_where_both_trees_succeeded() -> None:
    r = paired_ratio(ROWS, 0.0)
    assert r.pairs == 2  # seven-c: hybrid failed
    assert r.ratio == pytest.approx((30.0 + 26.0) / (6.0 + 8.0))
    assert paired_ratio(ROWS, 0.2).ratio is None


def test_markdown_has_our_table_the_paper_targets_and_failures() -> None:
    md = render_markdown(ROWS, aggregate(ROWS))
    assert "| hybrid | 7 | 0 | 3 | 2/3 (67 %) | 7.00 s |" in md
    assert "6.71 s (2.13 s, 31.8 %)" in md and "30.28 s (2.69 s, 8.9 %)" in md
    assert "| singulation_s ratio pure_push / hybrid, same formations | 4.5 | 4.00 (2 pairs)" in md
    assert "hybrid, 7 pieces: success ≥ 95 % | 67 % **missed**" in md
    assert "pure_push, 7 pieces: singulation_s pure_push / hybrid ≥ 3 | 4.00 met" in md
    assert "not picked ×1" in md and "PlanPush: no push found for the remaining clusters [" in md


def struck(base: dict, groups: list[str] | None) -> dict:
    return {**base, "groups_after_scatter": None if groups is None else [list(g) for g in groups]}


STRUCK = [
    struck(row("hybrid", "seven-a", 0, 0.0, True, 20.0, pushes=4), ["ABLPZ", "T", "V"]),
    struck(row("hybrid", "seven-b", 0, 0.0, True, 30.0, pushes=3), ["ABL", "PZ", "TV"]),
    struck(row("hybrid", "seven-d", 0, 0.0, True, 40.0, pushes=5), ["ABLPZ", "TV"]),
    struck(row("hybrid", "seven-e", 0, 0.0, True, 50.0, pushes=9), None),  # no strike
    struck(row("hybrid", "seven-c", 0, 0.0, False, 60.0), ["ABLPZTV"]),
    *(row("pure_push", f"seven-{x}", 0, 0.0, True, t, pushes=6)
      for x, t in zip("abcde", (35.0, 36.0, 37.0, 38.0, 39.0), strict=True)),
    struck(row("scatter_once", "three-a", 0, 0.0, False, 0.6, pushes=0, pieces=3), ["LT", "V"]),
]


def test_after_the_strike_counts_groups_isolated_pieces_and_the_pushes_they_leave() -> None:
    assert pushes_left([["A", "B", "L"], ["T"], ["P", "Z"]]) == 3
    lines = strike_table(STRUCK)
    assert lines[2] == ("| hybrid | 7 | 0 | 4 | 2.25 | 0.50 | 4.75 | 3.25 | "
                        "5+1+1 ×1, 3+2+2 ×1, 5+2 ×1, 7 ×1 |")
    assert lines[3] == "| scatter_once | 3 | 0 | 1 | 2.00 | 1.00 | 1.00 | 0.00 | 2+1 ×1 |"
    assert len(lines) == 4  # pure_push never strikes


def test_when_the_strike_pays_pairs_successful_runs_by_the_largest_group_left() -> None:
    lines = strike_pays_table(STRUCK)
    assert lines[2:] == [
        "| 7 | 0 | no strike | 1 | 50.00 s | 39.00 s | 9.00 | 6.00 |",
        "| 7 | 0 | 3 | 1 | 30.00 s | 36.00 s | 3.00 | 6.00 |",
        "| 7 | 0 | 5 | 2 | 30.00 s | 36.50 s | 4.50 | 6.00 |",
    ]  # seven-c: hybrid failed
    md = render_markdown(STRUCK, aggregate(STRUCK))
    assert "## After the strike" in md and lines[3] in md
    assert "## After the strike" not in render_markdown(ROWS, aggregate(ROWS))


def test_short_error_drops_tree_path_and_uuid() -> None:
    assert short_error("a.b.PlanPush_2a149e59-9f84-48cd-a32f-b893466d83ef: no push ['V']") == \
        "PlanPush: no push […]"
    assert short_error("RuntimeError: boom") == "RuntimeError: boom"


def test_write_report_writes_table_csv_and_plots(tmp_path: Path) -> None:
    paths = write_report(tmp_path, ROWS)
    assert {p.name for p in paths} == {"table.md", "table.csv", *PLOTS}
    with (tmp_path / "table.csv").open() as fh:
        lines = list(csv.DictReader(fh))
    assert len(lines) == 4 and lines[0]["success_rate"] == str(round(2 / 3, 5))
    for plot in PLOTS:
        assert (tmp_path / plot).read_bytes()[:4] == b"\x89PNG"


def test_crashed_rows_never_succeed_and_count_as_errors() -> None:
    job = Job("hybrid", "hybrid", FormationSpec("seven-a", "seven-a", 7, "shipped"), 0, 0.0)
    r = make_row(job, wall_s=1.0, status="ERROR", error="worker died (exit code -9)")
    assert not r["success"] and r["status"] == "ERROR" and r["summary"] is None
    assert r["reasons"] == ["error: worker died (exit code -9)"]
    (g,) = aggregate([r])
    assert g.errors == 1 and g.runs == 1 and g.success_rate == 0.0


def test_markdown_names_the_host_and_says_when_rows_mix_hosts() -> None:
    one = {"cpu": "AMD EPYC", "machine": "x86_64", "numpy": "2.4.6",
           "numpy_simd": ["X86_V3"], "pybullet": "3.2.7", "opencv": "5.1.0.95"}
    rows = [dict(r, host=one) for r in ROWS]
    md = render_markdown(rows, aggregate(rows))
    assert ("Host: AMD EPYC (x86_64), numpy 2.4.6 with SIMD X86_V3, pybullet 3.2.7, "
            "OpenCV 5.1.0.95.") in md
    other = dict(one, numpy_simd=["X86_V3", "X86_V4", "AVX512_ICL"])
    mixed = [dict(r, host=other if i == 0 else one) for i, r in enumerate(ROWS)]
    md = render_markdown(mixed, aggregate(mixed))
    assert "Hosts (the rows mix them" in md
    assert "X86_V4+AVX512_ICL, pybullet 3.2.7, OpenCV 5.1.0.95 ×1" in md
    assert "unrecorded" in render_markdown(ROWS, aggregate(ROWS))
