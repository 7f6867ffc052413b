"""Plans: what the planners decide and the behaviours execute (plain data, SI units)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from soma_bt.cell.paths import PUSH_HEIGHT_M
from soma_bt.soma.distance import singletons


@dataclass
class ScatterPlan:
    """One scatter strike and what the virtual world predicted for it."""

    piece: str                      # the piece struck first
    contact_point_m: np.ndarray     # (3,) world point the TCP passes through at contact
    direction: np.ndarray           # (3,) horizontal unit vector of the strike
    speed_mps: float                # TCP speed at contact
    predicted_min_gap_m: float      # smallest predicted piece-to-piece distance at rest
    predicted_lost: list[str] = field(default_factory=list)
    rollouts: int = 0               # virtual-world simulations run to decide
    planning_time_s: float = 0.0    # wall-clock seconds spent deciding
    predicted_blocks: list[dict] = field(default_factory=list)  # BLOCKs at rest (virtual)
    candidates: list[dict] = field(default_factory=list)        # other strikes considered
    predicted_groups: list[list[str]] = field(default_factory=list)  # clusters at rest, the
    # isolated pieces as groups of one (what the planner valued on 6-7 pieces)
    checked: str = ""               # how the strike fared with the cell's full primitive
    # ("" when not checked; see planning.scatter, 5.), and "risky: ..." when it lost a piece
    # in an uncertainty sample (struck when no strike was safe, or with `singulate_first`)

    @property
    def predicted_isolated(self) -> list[str]:
        """The pieces predicted isolated at rest (the groups of one), sorted."""
        return singletons(self.predicted_groups)


@dataclass
class PushPlan:
    """A push with the closed gripper separating a pair of pieces."""

    pair: tuple[str, str]           # the contact being separated
    pushed: str                     # the piece the gripper drives
    start_m: np.ndarray             # (3,) TCP start (at push height)
    end_m: np.ndarray               # (3,) TCP end
    speed_mps: float
    planning_time_s: float = 0.0
    tip_height_m: float = PUSH_HEIGHT_M   # fingertips above the table while pushing
    predicted_blocks: list[dict] = field(default_factory=list)  # BLOCKs at rest after it, as
    # the virtual world rolled it out (empty when it was not rolled out)
    candidates: list[dict] = field(default_factory=list)  # the other pushes rolled out:
    # {"pushed", "start_m", "end_m", "isolated", "groups"} (fallback pushes)


@dataclass
class PickPlan:
    """A grasp of an isolated piece and where it goes."""

    piece: str
    grasp_m: np.ndarray             # (3,) TCP position at grasp
    yaw_rad: float                  # rotation about world z of the fingers' closing axis
    opening_m: float                # finger opening before closing
    place_m: np.ndarray             # (3,) release point above the bin
    planning_time_s: float = 0.0
