"""The default Rerun blueprint of a soma_bt recording: the 3-D cell, the camera images with
their overlays, the tree, the logs and the counters. Every view names entities that
`recording.py` logs (its module docstring lists them)."""

from __future__ import annotations

import rerun.blueprint as rrb

from soma_bt.telemetry.recording import CAMERA


def default_blueprint() -> rrb.Blueprint:
    """3-D world and camera views on the left; tree, logs and counters on the right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="cell", origin="world"),
                # 2-D views of the camera's pixel space (the pinhole at `CAMERA`): each one
                # image, the RGB one with the contours, clusters and push arrows drawn on it
                rrb.Horizontal(
                    rrb.Spatial2DView(name="rgb + overlays", origin=CAMERA,
                                      contents=["$origin/rgb/**"]),
                    rrb.Spatial2DView(name="segmentation", origin=CAMERA,
                                      contents=["$origin/segmentation"]),
                    rrb.Spatial2DView(name="depth", origin=CAMERA, contents=["$origin/depth"]),
                ),
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                # a text document view shows exactly one document: the tree, and apart the
                # running leaves
                rrb.TextDocumentView(name="tree", origin="tree", contents=["$origin"]),
                rrb.TextDocumentView(name="running", origin="tree/running",
                                     contents=["$origin"]),
                rrb.Tabs(
                    rrb.TextLogView(name="log", origin="log"),
                    rrb.TextLogView(name="blackboard", origin="blackboard"),
                ),
                rrb.TimeSeriesView(name="counters", origin="stats"),
                row_shares=[6, 1, 4, 3],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(state="expanded", timeline="tick"),
        collapse_panels=False,
    )
