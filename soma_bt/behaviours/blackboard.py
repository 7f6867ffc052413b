"""Blackboard keys of the shipped trees and the port declarations the soma_bt leaves share.

The shipped trees wire every port to one of the keys below (at the root namespace, so a key
`scene` is the blackboard variable `/scene`). A tree that contains a shipped tree can read them:

| key | type | written by |
|---|---|---|
| `frame` | `soma_bt.cell.frame.Frame` | Capture |
| `scene` | `soma_bt.vision.scene.Scene` | Perceive |
| `scatter_plan` | `soma_bt.planning.plans.ScatterPlan` | PlanScatter |
| `push_plan` | `soma_bt.planning.plans.PushPlan` | PlanPush, PlanTiltedPush, PlanPushOffUnseen |
| `picked` | `list[str]` (letters, in pick order) | PickNearestIsolated |
"""

from __future__ import annotations

from py_trees.ports import PortInformation

from soma_bt.cell.frame import Frame
from soma_bt.vision.scene import Scene

FRAME = "frame"
SCENE = "scene"
SCATTER_PLAN = "scatter_plan"
PUSH_PLAN = "push_plan"
PICKED = "picked"


def frame_port(description: str = "RGB-D frame") -> PortInformation:
    """A port carrying a camera frame."""
    return PortInformation(data_type=Frame, required=True, description=description)


def scene_port(description: str = "what vision perceived") -> PortInformation:
    """A port carrying a perceived scene."""
    return PortInformation(data_type=Scene, required=True, description=description)


def picked_port(description: str = "letters picked so far, in order") -> PortInformation:
    """A port carrying the picked letters; defaults to none picked."""
    return PortInformation(data_type=list[str], required=False, description=description,
                           default_value=[])
