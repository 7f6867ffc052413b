"""Plans: what the planners decide and the behaviours execute (plain data, SI units)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


@dataclass
class ScatterPlan:
    """One scatter strike and what the virtual world predicted for it."""

    piece: str                      # the piece struck first
    contact_point_m: np.ndarray     # (3,) world point the TCP passes through at contact
    direction: np.ndarray           # (3,) horizontal unit vector of the strike
    speed_mps: float                # TCP speed at contact
    predicted_min_gap_m: float      # smallest predicted piece-to-piece distance at rest
    predicted_isolated: list[str] = field(default_factory=list)
    predicted_lost: list[str] = field(default_factory=list)
    rollouts: int = 0               # virtual-world simulations run to decide
    planning_time_s: float = 0.0    # wall-clock seconds spent deciding
    predicted_blocks: list[dict] = field(default_factory=list)  # BLOCKs at rest (virtual)
    candidates: list[dict] = field(default_factory=list)        # other strikes considered


@dataclass
class PushPlan:
    """A push with the closed gripper separating a pair of pieces."""

    pair: tuple[str, str]           # the contact being separated
    pushed: str                     # the piece the gripper drives
    start_m: np.ndarray             # (3,) TCP start (at push height)
    end_m: np.ndarray               # (3,) TCP end
    speed_mps: float
    planning_time_s: float = 0.0

    def repeats(self, other: PushLike, tol_m: float = 0.01, tol_deg: float = 15.0) -> bool:
        """Whether `other` (a plan or a planner's candidate) is this push again: the same
        piece, a start within `tol_m` and a direction within `tol_deg`."""
        if other.pushed != self.pushed:
            return False
        a0, b0 = np.asarray(self.start_m, float)[:2], np.asarray(other.start_m, float)[:2]
        if float(np.linalg.norm(a0 - b0)) > tol_m:
            return False
        u = np.asarray(self.end_m, float)[:2] - a0
        v = np.asarray(other.end_m, float)[:2] - b0
        nu, nv = float(np.linalg.norm(u)), float(np.linalg.norm(v))
        if nu < 1e-9 or nv < 1e-9:
            return nu < 1e-9 and nv < 1e-9
        return float(u @ v) / (nu * nv) >= math.cos(math.radians(tol_deg))


class PushLike(Protocol):
    """What `PushPlan.repeats` compares: a pushed piece and a TCP start and end."""

    pushed: str
    start_m: np.ndarray
    end_m: np.ndarray


@dataclass
class PickPlan:
    """A grasp of an isolated piece and where it goes."""

    piece: str
    grasp_m: np.ndarray             # (3,) TCP position at grasp
    yaw_rad: float                  # rotation about world z of the fingers' closing axis
    opening_m: float                # finger opening before closing
    place_m: np.ndarray             # (3,) release point above the bin
    planning_time_s: float = 0.0
