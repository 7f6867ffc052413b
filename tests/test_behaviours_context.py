"""TaskContext: what a new run of the tree forgets and what it keeps."""

from test_behaviours_fakes import THREE_CLUSTERED, FakeCell

from soma_bt.behaviours.context import TaskContext


def test_a_new_run_forgets_the_last_runs_records_and_keeps_the_task() -> None:
    ctx = TaskContext(FakeCell(THREE_CLUSTERED), hsv={"V": None}, expected=["V", "L", "T"])
    ctx.pick_attempts["V"] = 3
    ctx.given_up["V"] = "giving up on V"
    ctx.seen.update({"V", "L"})
    ctx.stats.picks = 2
    ctx.errors.append("PickNearestIsolated: giving up on V")
    ctx.new_run()
    assert (ctx.pick_attempts, ctx.given_up, ctx.seen) == ({}, {}, set())
    assert ctx.stats.picks == 2 and ctx.errors == ["PickNearestIsolated: giving up on V"]
    assert ctx.expected == ["V", "L", "T"] and ctx.hsv == {"V": None}
    assert ctx.params is not None
