"""Lattice refinement of a packed formation's perceived poses.

A formation is built on a cube lattice (layers of grid cells, one yaw, neighbouring cubes `gap`
apart; README, File formats), so the pieces of a packed group share one yaw (modulo a quarter
turn) and their cube centres lie on one lattice of pitch edge + gap. Vision estimates every
piece on its own (about 0.7 mm / 0.1 deg of error, see benchmarks/vision.py); a strike on a
packed group is chaotic, and those errors decide which pieces separate in the virtual world.
This module uses the lattice as a prior: for every group of pieces closer than `touch_m`, when
all their yaws agree within `max_yaw_dev_rad` and every piece lies within `max_residual_m` of
one common lattice, each piece is turned onto the group's yaw (its rotation snapped to the
nearest of the 24 cube rotations in the lattice frame) and moved onto the lattice; the
lattice's yaw and offset are fitted to all the group's cubes at once (least squares on the
circle), so the pieces' errors average out. Groups that do not fit (pieces scattered at random
angles, hand-placed formations off the grid) are left exactly as perceived.

Only perceived poses go in: this never reads the simulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from soma_bt.planning.virtual_world import PerceivedPiece
from soma_bt.soma.distance import clusters
from soma_bt.transforms import rot_z


@dataclass
class LatticeOptions:
    """Thresholds of the lattice refinement."""

    touch_m: float = 0.004                        # pieces closer than this form a group
    max_yaw_dev_rad: float = math.radians(2.0)    # every piece's yaw within this of the group's
    max_residual_m: float = 0.0025                # every piece within this of the lattice


@dataclass
class LatticeReport:
    """What the refinement did: the groups snapped (letters), the groups left alone with the
    reason, and per snapped piece the translation (m) and turn (rad) it received."""

    snapped: list[list[str]] = field(default_factory=list)
    skipped: list[tuple[list[str], str]] = field(default_factory=list)
    moves_m: dict[str, float] = field(default_factory=dict)
    turns_rad: dict[str, float] = field(default_factory=dict)


def piece_yaw(rotation: np.ndarray) -> float:
    """Yaw (rad, modulo a quarter turn, in [-pi/4, pi/4)) of a piece's faces: the direction
    of its most horizontal canonical axis."""
    rot = np.asarray(rotation, float)
    k = int(np.argmin(np.abs(rot[2, :])))
    ang = math.atan2(rot[1, k], rot[0, k])
    return _wrap(ang, math.pi / 2)


def _wrap(angle: float, period: float) -> float:
    """`angle` wrapped into [-period / 2, period / 2)."""
    return (angle + period / 2) % period - period / 2


def formation_yaw(pieces: list[PerceivedPiece]) -> float:
    """Dominant yaw (rad, modulo a quarter turn) of the pieces' faces: the circular mean of
    their yaws with period pi/2 (0 for no pieces)."""
    acc = sum((complex(math.cos(4 * piece_yaw(pc.rotation)), math.sin(4 * piece_yaw(pc.rotation)))
               for pc in pieces), 0j)
    return math.atan2(acc.imag, acc.real) / 4.0 if abs(acc) > 1e-9 else 0.0


def _snap_rotation(rot_lattice: np.ndarray) -> np.ndarray | None:
    """The cube rotation (signed permutation, det +1) nearest a rotation given in the lattice
    frame; None when it is not close to one (more than ~25 deg off)."""
    out = np.zeros((3, 3))
    used = set()
    for i in range(3):
        j = int(np.argmax(np.abs(rot_lattice[i])))
        if j in used or abs(rot_lattice[i, j]) < 0.9:
            return None
        used.add(j)
        out[i, j] = math.copysign(1.0, rot_lattice[i, j])
    return out if np.linalg.det(out) > 0.5 else None


def snap_to_lattice(pieces: list[PerceivedPiece], pitch_m: float,
                    options: LatticeOptions | None = None
                    ) -> tuple[list[PerceivedPiece], LatticeReport]:
    """Refined pieces (same order, every piece keeps its pitch `pitch_m`) and a report; see the
    module docstring. Pieces outside snapped groups are returned unchanged (with the pitch)."""
    opts = options or LatticeOptions()
    out = [pc.with_pitch(pitch_m) if pc.pitch_m is None or abs(pc.cube_pitch_m - pitch_m) > 1e-12
           else pc for pc in pieces]
    report = LatticeReport()
    groups = clusters([pc.geometry() for pc in out], opts.touch_m)
    index = {pc.letter: i for i, pc in enumerate(out)}
    for group in groups:
        letters = sorted(group)
        if len(letters) < 2:
            continue
        members = [out[index[x]] for x in letters]
        theta = formation_yaw(members)
        dev = max(abs(_wrap(piece_yaw(pc.rotation) - theta, math.pi / 2)) for pc in members)
        if dev > opts.max_yaw_dev_rad:
            report.skipped.append((letters, f"yaws differ by up to {math.degrees(dev):.1f} deg"))
            continue
        rz, rz_inv = rot_z(theta), rot_z(-theta)
        turned: list[PerceivedPiece] = []
        for pc in members:
            snapped = _snap_rotation(rz_inv @ np.asarray(pc.rotation, float))
            if snapped is None:
                break
            new = replace(pc, rotation=rz @ snapped)
            turned.append(new.translated(pc.centroid_m - new.centroid_m))
        if len(turned) != len(members):
            report.skipped.append((letters, "a piece is not near a cube rotation of the lattice"))
            continue
        # The lattice offset (in cells) along both lattice axes: circular mean of every cube.
        cells = [(rz_inv @ pc.cubes_m.T).T[:, :2] / pitch_m for pc in turned]
        allc = np.vstack(cells)
        phase = np.angle(np.exp(2j * np.pi * allc).sum(axis=0)) / (2 * np.pi)
        residuals = []
        for c in cells:
            r = c - phase
            r = r - np.round(r)
            residuals.append(r.mean(axis=0))
        worst = max(float(np.linalg.norm(r)) * pitch_m for r in residuals)
        if worst > opts.max_residual_m:
            report.skipped.append((letters, f"a piece is {worst * 1e3:.1f} mm off the lattice"))
            continue
        for pc, orig, r in zip(turned, members, residuals, strict=True):
            shift = rz @ np.array([-r[0] * pitch_m, -r[1] * pitch_m, 0.0])
            new = pc.translated(shift[:2])
            out[index[pc.letter]] = new
            report.moves_m[pc.letter] = float(np.linalg.norm(new.centroid_m[:2]
                                                             - orig.centroid_m[:2]))
            report.turns_rad[pc.letter] = abs(_wrap(piece_yaw(orig.rotation) - theta,
                                                    math.pi / 2))
        report.snapped.append(letters)
    return out, report
