"""Faults injected into the simulated cell: `soma-bt run --inject FAULT@N` (sim backend only).

Syntax (repeatable): `KIND@N`, `KIND@N-M` (every event from the N-th to the M-th, counted from
1 over the whole run, retries included) and, for `knock`, `KIND@N:PIECE`.

- `slip@N` (N counts grasps: the fingers closed on a piece): once the TCP has lifted
  `SLIP_LIFT_M` the grasp constraint is released and the fingers open a little; the piece falls
  back onto the table by gravity. The gripper is then empty at the place, which is refused.
- `knock@N[:P]` (N counts pushes): when the N-th push starts, piece P (default: the piece
  farthest from the robot base) gets an impulse - `applyExternalForce` at its centre of mass
  over `KNOCK_STEPS` physics steps, horizontal, away from the robot base - large enough to slide
  it off the table's far edge onto the floor.
- `drop-frame@N` (N counts captures): that `capture()` delivers no frame; it raises
  `CameraFault("camera: no frame ...")`.

`FaultPlan` is the parsed option (plain data); `FaultInjector` applies it to one `SimCell`
through the cell's hooks (`before_capture`, `on_grasp`, `on_motion`, `before_step`) and keeps
the counters of that run.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import pybullet as p

from soma_bt.cell.base import CameraFault
from soma_bt.physics.impulse import G_MPS2
from soma_bt.soma.pieces import LETTERS

if TYPE_CHECKING:
    from soma_bt.cell.sim.cell import SimCell, SimCellMotion

FAULT_KINDS = ("slip", "knock", "drop-frame")
EVENT_OF = {"slip": "grasp", "knock": "push", "drop-frame": "capture"}
SLIP_LIFT_M = 0.02          # the piece slips once lifted this far above the grasp
SLIP_EXTRA_OPENING_M = 0.01
KNOCK_STEPS = 4             # 4 x 1/240 s: the impulse lasts 1/60 s
KNOCK_MARGIN_M = 0.10       # slide this far past the table edge
KNOCK_SPEED_FACTOR = 1.5    # on top of the Coulomb sliding speed (tumbling loses energy)
KNOCK_MIN_SPEED_MPS = 1.0
KNOCK_MAX_SPEED_MPS = 5.0

_SYNTAX = re.compile(r"^(?P<kind>[a-z-]+)@(?P<first>\d+)(?:-(?P<last>\d+))?(?::(?P<piece>.+))?$")


class FaultSyntaxError(ValueError):
    """Bad `--inject` values; one line per bad value."""


@dataclass(frozen=True)
class Fault:
    """One injected fault: `kind` on events `first`..`last` (1-based), optionally a piece."""

    kind: str
    first: int
    last: int
    piece: str | None = None

    def covers(self, n: int) -> bool:
        """Whether the n-th event of this fault's kind is faulty."""
        return self.first <= n <= self.last

    def __str__(self) -> str:
        span = str(self.first) if self.first == self.last else f"{self.first}-{self.last}"
        return f"{self.kind}@{span}" + (f":{self.piece}" if self.piece else "")


@dataclass(frozen=True)
class FaultPlan:
    """The faults of one run, as parsed from `--inject`."""

    faults: tuple[Fault, ...] = ()

    def find(self, kind: str, n: int) -> Fault | None:
        """The fault of this kind covering its n-th event, or None."""
        return next((f for f in self.faults if f.kind == kind and f.covers(n)), None)


def parse_fault(text: str) -> Fault:
    """One `--inject` value; raises FaultSyntaxError with one line naming the problem."""
    where = f"--inject {text}"
    m = _SYNTAX.match(text.strip())
    if m is None:
        raise FaultSyntaxError(f"{where}: expected KIND@N, KIND@N-M or knock@N:PIECE (KIND: "
                               f"{', '.join(FAULT_KINDS)}; N counts from 1)")
    kind, piece = m["kind"], m["piece"]
    if kind not in FAULT_KINDS:
        raise FaultSyntaxError(f"{where}: unknown fault {kind!r} (one of "
                               f"{', '.join(FAULT_KINDS)})")
    first = int(m["first"])
    last = int(m["last"]) if m["last"] else first
    if first < 1:
        raise FaultSyntaxError(f"{where}: N counts {EVENT_OF[kind]}s from 1")
    if last < first:
        raise FaultSyntaxError(f"{where}: the range {first}-{last} is empty")
    if piece is not None and kind != "knock":
        raise FaultSyntaxError(f"{where}: only knock takes a piece")
    if piece is not None and piece not in LETTERS:
        raise FaultSyntaxError(f"{where}: {piece!r} is not a piece letter "
                               f"({' '.join(LETTERS)})")
    return Fault(kind, first, last, piece)


def parse_faults(values: Iterable[str]) -> FaultPlan:
    """Every `--inject` value; raises FaultSyntaxError listing each bad one on its own line."""
    faults, problems = [], []
    for text in values:
        try:
            faults.append(parse_fault(text))
        except FaultSyntaxError as exc:
            problems.append(str(exc))
    if problems:
        raise FaultSyntaxError("\n".join(problems))
    return FaultPlan(tuple(faults))


@dataclass
class _Slip:
    fault: Fault
    piece: str
    grasp_z_m: float


@dataclass
class _Knock:
    piece: str
    body_id: int
    force_n: np.ndarray
    speed_mps: float
    steps_left: int = KNOCK_STEPS


@dataclass
class FaultInjector:
    """Applies a FaultPlan to one SimCell (see the module docstring). `notify` hears one line
    per fault that fires; `fired` keeps them."""

    plan: FaultPlan
    notify: Callable[[str], None] | None = None
    counts: dict[str, int] = field(default_factory=lambda: {e: 0 for e in EVENT_OF.values()})
    fired: list[str] = field(default_factory=list)
    _slip: _Slip | None = None
    _knock: _Knock | None = None

    def unfired(self) -> list[Fault]:
        """Faults whose events never (all) happened."""
        return [f for f in self.plan.faults if self.counts[EVENT_OF[f.kind]] < f.last]

    def _fire(self, message: str) -> None:
        self.fired.append(message)
        if self.notify is not None:
            self.notify(message)

    # --- hooks the SimCell calls -------------------------------------------------------------
    def before_capture(self, cell: SimCell) -> None:
        """Count a capture; raise CameraFault when it is to be dropped."""
        n = self.counts["capture"] = self.counts["capture"] + 1
        fault = self.plan.find("drop-frame", n)
        if fault is not None:
            self._fire(f"{fault}: capture {n} delivers no frame")
            raise CameraFault(f"camera: no frame (capture {n} dropped by --inject {fault})")

    def on_grasp(self, cell: SimCell, piece: str) -> None:
        """Count a grasp (the fingers hold `piece`); arm a slip when it is to slip."""
        n = self.counts["grasp"] = self.counts["grasp"] + 1
        fault = self.plan.find("slip", n)
        if fault is not None:
            self._slip = _Slip(fault, piece, float(cell.tcp_position()[2]))

    def on_motion(self, cell: SimCell, kind: str) -> None:
        """Count a motion as it starts; arm a knock at the push it is due in."""
        if kind != "push":
            return
        n = self.counts["push"] = self.counts["push"] + 1
        fault = self.plan.find("knock", n)
        if fault is None:
            return
        knock = self._aim_knock(cell, fault.piece)
        if knock is None:
            self._fire(f"{fault}: no piece to knock on the table at push {n}")
            return
        self._knock = knock
        self._fire(f"{fault}: knocking {knock.piece} off the table at {knock.speed_mps:.2f} m/s "
                   f"during push {n}")

    def before_step(self, cell: SimCell, motion: SimCellMotion) -> None:
        """Before each physics step of a motion: apply a due knock or slip."""
        if self._knock is not None:
            k = self._knock
            if k.piece in cell.world.pieces:
                pos, _ = p.getBasePositionAndOrientation(k.body_id,
                                                         physicsClientId=cell.world.client)
                p.applyExternalForce(k.body_id, -1, k.force_n.tolist(), list(pos),
                                     p.WORLD_FRAME, physicsClientId=cell.world.client)
            k.steps_left -= 1
            if k.steps_left <= 0:
                self._knock = None
        if self._slip is not None and motion.kind == "pick":
            s = self._slip
            if cell.robot.held_piece != s.piece:
                self._slip = None
            elif cell.tcp_position()[2] - s.grasp_z_m >= SLIP_LIFT_M:
                cell.robot.release()
                cell.robot.command_gripper(min(cell.robot.gripper_opening()
                                               + SLIP_EXTRA_OPENING_M,
                                               cell.robot.gripper.stroke_m))
                self._slip = None
                self._fire(f"{s.fault}: {s.piece} slips out of the gripper "
                           f"{SLIP_LIFT_M * 1000:.0f} mm above its grasp")

    # --- internals --------------------------------------------------------------------------
    def _aim_knock(self, cell: SimCell, piece: str | None) -> _Knock | None:
        held = cell.robot.held_piece
        pieces = [k for k in cell.world.pieces if k != held]
        if piece is not None:
            pieces = [k for k in pieces if k == piece]
        if not pieces:
            return None
        base = np.asarray(cell.config.robot.base_position_m, float)[:2]
        coms = {k: cell.world.cube_centres(k).mean(axis=0) for k in pieces}
        letter = max(pieces, key=lambda k: float(np.linalg.norm(coms[k][:2] - base)))
        com = coms[letter][:2]
        away = com - base
        norm = float(np.linalg.norm(away))
        direction = away / norm if norm > 1e-6 else np.array([0.0, 1.0])
        distance = _to_table_edge(cell, com, direction) + KNOCK_MARGIN_M
        mu = float(cell.true_params.friction_piece_table[letter])
        speed = KNOCK_SPEED_FACTOR * math.sqrt(2.0 * mu * G_MPS2 * distance)
        speed = min(max(speed, KNOCK_MIN_SPEED_MPS), KNOCK_MAX_SPEED_MPS)
        body = cell.world.piece_ids[letter]
        impulse = _mass_kg(cell, body) * speed
        force = np.array([direction[0], direction[1], 0.0]) * impulse / (
            KNOCK_STEPS * cell.world.dt_s)
        return _Knock(letter, body, force, speed)


def _mass_kg(cell: SimCell, body_id: int) -> float:
    return float(p.getDynamicsInfo(body_id, -1, physicsClientId=cell.world.client)[0])


def _to_table_edge(cell: SimCell, xy: np.ndarray, direction: np.ndarray) -> float:
    """Distance from xy along the unit direction to the table's edge."""
    centre = np.asarray(cell.config.table.centre_m, float)
    half = np.asarray(cell.config.table.size_m, float) / 2
    ts = [((centre[i] + math.copysign(half[i], direction[i])) - xy[i]) / direction[i]
          for i in range(2) if abs(direction[i]) > 1e-9]
    return max(0.0, min(ts))
