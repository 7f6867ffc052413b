"""The default Rerun blueprint of a soma_bt recording: the 3-D cell, the camera images with
their overlays, the tree, the logs and the counters."""

from __future__ import annotations

import rerun.blueprint as rrb


def default_blueprint() -> rrb.Blueprint:
    """3-D world and camera views on the left; tree, logs and counters on the right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="cell", origin="world"),
                rrb.Horizontal(
                    rrb.Spatial2DView(name="rgb + overlays", origin="camera/rgb"),
                    rrb.Spatial2DView(name="segmentation", origin="camera/segmentation"),
                    rrb.Spatial2DView(name="depth", origin="camera/depth"),
                ),
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                rrb.TextDocumentView(name="tree", origin="tree"),
                rrb.Tabs(
                    rrb.TextLogView(name="log", origin="log"),
                    rrb.TextLogView(name="blackboard", origin="blackboard"),
                ),
                rrb.TimeSeriesView(name="counters", origin="stats"),
                row_shares=[3, 2, 2],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(state="collapsed"),
        collapse_panels=False,
    )
