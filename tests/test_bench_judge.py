"""The bench's judge: success from the summary's true state, on hand-made
summaries."""

from __future__ import annotations

import copy

from soma_bt.bench.judge import check_pick, judge, reason_kind

CUBE = 0.025
CLEARANCE = 0.02
CELLS = {"V": [(0, 0), (1, 0), (0, 1)], "L": [(0, 0), (1, 0), (2, 0), (0, 1)],
         "T": [(0, 0), (1, 0), (2, 0), (1, 1)]}


def block(letter: str, x: float, y: float) -> dict:
    """A flat piece whose first cube centre is at (x, y)."""
    cubes = [[x + i * CUBE, y + j * CUBE, CUBE / 2] for i, j in CELLS[letter]]
    return {"piece": letter, "quaternion": [0.0, 0.0, 0.0, 1.0], "cubes": cubes}


# Far apart: V at x=-0.15, L at x=-0.02, T at x=0.12 (gaps of several cm), y = 0.45.
APART = [block("V", -0.15, 0.45), block("L", -0.02, 0.45), block("T", 0.12, 0.45)]
# Touching: L starts 1 cm right of V's right face (V's right face at -0.15 + 1.5 * CUBE).
CLOSE = [block("V", -0.15, 0.45), block("L", -0.15 + 2 * CUBE + 0.01, 0.45),
         block("T", 0.12, 0.45)]


def summary(tree: str = "hybrid", picks_tables: list[list[dict]] | None = None,
            order: tuple[str, ...] = ("V", "L", "T"), status: str = "SUCCESS",
            lost: list[str] | None = None, after_scatter: list[dict] | None = None) -> dict:
    """A summary whose i-th pick grasps order[i] with table picks_tables[i]."""
    tables = picks_tables
    if tables is None:
        tables = [[b for b in APART if b["piece"] not in order[:i]] for i in range(len(order))]
    s = {"schema": "soma-bt/run-summary/1", "tree": tree, "backend": "sim",
         "formation": "three-a", "seed": 0, "status": status, "cube_size": CUBE,
         "clearance": CLEARANCE, "workspace": {"min": [-0.22, 0.28], "max": [0.22, 0.62]},
         "counts": {"scatters": 1, "pushes": 0, "picks": len(order), "perceptions": 3,
                    "ticks": 10},
         "times": {"singulation_s": 5.0, "robot_s": 20.0, "compute_s": 1.0, "total_s": 21.0},
         "initial": {"blocks": copy.deepcopy(CLOSE)},
         "picks": [{"piece": k, "time_s": float(i), "table": {"blocks": copy.deepcopy(t)}}
                   for i, (k, t) in enumerate(zip(order, tables, strict=True))],
         "final": {"blocks": []}, "lost": lost or [], "error": None, "recording": None}
    if after_scatter is not None:
        s["after_scatter"] = {"blocks": copy.deepcopy(after_scatter)}
    return s


def test_every_piece_picked_safely_succeeds() -> None:
    v = judge(summary())
    assert v.success and v.reasons == [] and v.picked == ["V", "L", "T"]
    assert v.unsafe_picks == [] and v.lost == []


def test_unsafe_pick_fails_even_though_the_tree_returned_success() -> None:
    tables = [CLOSE, [b for b in CLOSE if b["piece"] != "V"], [CLOSE[2]]]
    v = judge(summary(picks_tables=tables, status="SUCCESS"))
    assert not v.success
    assert v.unsafe_picks == ["V"]
    assert any(r.startswith("unsafe pick: V 10.0 mm from L") for r in v.reasons)
    assert reason_kind(v.reasons[0]) == "unsafe pick"


def test_pick_check_reports_the_nearest_piece_and_distance() -> None:
    c = check_pick({"piece": "V", "table": {"blocks": CLOSE}}, CUBE, CLEARANCE)
    assert not c.safe and c.nearest == "L" and abs(c.distance_m - 0.01) < 1e-9
    exactly = [block("V", -0.15, 0.45), block("L", -0.15 + 2 * CUBE + CLEARANCE, 0.45)]
    assert check_pick({"piece": "V", "table": {"blocks": exactly}}, CUBE, CLEARANCE).safe


def test_picked_piece_missing_from_its_table_is_unsafe() -> None:
    tables = [[APART[1], APART[2]], [APART[1], APART[2]], [APART[2]]]
    v = judge(summary(picks_tables=tables))
    assert not v.success and v.unsafe_picks == ["V"]


def test_lost_piece_fails() -> None:
    v = judge(summary(order=("V", "L"), lost=["T"]))
    assert not v.success
    assert "lost: T" in v.reasons and "not picked: T" in v.reasons


def test_tree_failure_fails_even_when_every_pick_was_safe() -> None:
    v = judge(summary(status="FAILURE"))
    assert not v.success and v.reasons == ["tree status FAILURE"]


def test_failed_grasp_does_not_count_as_a_pick() -> None:
    s = summary()
    failed = copy.deepcopy(s["picks"][0]) | {"failed": "slipped"}
    s["picks"].insert(0, failed)
    v = judge(s)
    assert v.success and v.failed_grasps == 1 and v.picked == ["V", "L", "T"]
    s["picks"] = s["picks"][:1]
    v = judge(s)
    assert not v.success and "not picked: L,T,V" in v.reasons


def test_scatter_once_all_isolated_inside_the_workspace_succeeds() -> None:
    v = judge(summary(tree="scatter_once", order=(), status="SUCCESS", after_scatter=APART))
    assert v.success and v.isolated_after_scatter == ["L", "T", "V"]


def test_scatter_once_is_judged_on_after_scatter_not_the_status() -> None:
    v = judge(summary(tree="scatter_once", order=(), status="SUCCESS", after_scatter=CLOSE))
    assert not v.success and v.reasons == ["clustered: L+V"]
    assert v.isolated_after_scatter == ["T"]
    v = judge(summary(tree="scatter_once", order=(), status="FAILURE", after_scatter=APART))
    assert v.success


def test_the_groups_a_strike_left_are_judged_for_every_tree() -> None:
    v = judge(summary(after_scatter=CLOSE))
    assert v.success and v.groups_after_scatter == [["L", "V"], ["T"]]
    assert v.isolated_after_scatter == ["T"]
    v = judge(summary(tree="scatter_once", order=(), after_scatter=APART))
    assert sorted(map(tuple, v.groups_after_scatter or [])) == [("L",), ("T",), ("V",)]
    v = judge(summary())  # no strike
    assert v.groups_after_scatter is None and v.isolated_after_scatter is None


def test_scatter_once_outside_the_workspace_or_missing_fails() -> None:
    out = [block("V", -0.15, 0.45), block("L", -0.02, 0.45), block("T", 0.25, 0.45)]
    v = judge(summary(tree="scatter_once", order=(), after_scatter=out))
    assert not v.success and v.reasons == ["outside the workspace: T"]
    v = judge(summary(tree="scatter_once", order=(), after_scatter=APART[:2]))
    assert not v.success and v.reasons == ["missing after the strike: T"]
    v = judge(summary(tree="scatter_once", order=()))
    assert not v.success and "after_scatter is absent" in v.reasons[0]


def test_tree_success_with_a_picked_piece_still_on_the_table_fails() -> None:
    """Every grasp safe and the tree said SUCCESS, but the true final state still has a piece
    on the table (it never reached the bin): no success."""
    s = summary()
    s["final"] = {"blocks": [copy.deepcopy(APART[2])]}
    v = judge(s)
    assert not v.success and v.unsafe_picks == [] and s["status"] == "SUCCESS"
    assert v.reasons == ["on the table at the end though picked: T"]
