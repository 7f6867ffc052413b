"""Physical parameters of the pieces: nominal (from the cell file), drawn "true" values for the
simulated reality (the reality gap), and estimated values for the virtual world (a params file).
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from soma_bt import tomlfiles
from soma_bt.cell.config import CellConfig
from soma_bt.soma.pieces import LETTERS, PIECES


class ParamsError(ValueError):
    """A parameter file was refused; `problems` holds one line per problem (`FILE: key:
    reason`)."""

    def __init__(self, problems: list[str] | str) -> None:
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        super().__init__("\n".join(self.problems))


@dataclass
class PhysicalParams:
    """Per-piece masses and frictions, and the restitution coefficients (all SI).

    `friction_piece_table` and `mass_kg` are per piece letter; the rest are shared.
    """

    mass_kg: dict[str, float]
    friction_piece_table: dict[str, float]
    friction_piece_piece: float
    restitution_piece_piece: float
    restitution_piece_gripper: float
    source: str = field(default="<nominal>")


def nominal_params(cfg: CellConfig) -> PhysicalParams:
    """The cell file's nominal values."""
    ph = cfg.physics
    return PhysicalParams(
        mass_kg={k: ph.mass_ratios[k] * PIECES[k].n_cubes * ph.cube_mass_kg for k in LETTERS},
        friction_piece_table={k: ph.friction_piece_table for k in LETTERS},
        friction_piece_piece=ph.friction_piece_piece,
        restitution_piece_piece=ph.restitution_piece_piece,
        restitution_piece_gripper=ph.restitution_piece_gripper,
    )


def draw_true_params(cfg: CellConfig, seed: int) -> PhysicalParams:
    """The simulated reality's values: each drawn uniformly in nominal x [1 - gap, 1 + gap]
    (per piece for mass and table friction), seeded; gap 0 returns the nominal values."""
    nominal = nominal_params(cfg)
    gap = cfg.reality.gap
    rng = np.random.default_rng([seed, 0x50BA])

    def jitter(value: float, hi: float = np.inf) -> float:
        return float(min(value * (1.0 + rng.uniform(-gap, gap)), hi)) if gap > 0 else value

    return PhysicalParams(
        mass_kg={k: jitter(v) for k, v in nominal.mass_kg.items()},
        friction_piece_table={k: jitter(v) for k, v in nominal.friction_piece_table.items()},
        friction_piece_piece=jitter(nominal.friction_piece_piece),
        restitution_piece_piece=jitter(nominal.restitution_piece_piece, 0.98),
        restitution_piece_gripper=jitter(nominal.restitution_piece_gripper, 0.98),
        source=f"<reality seed={seed} gap={gap}>",
    )


def params_to_toml(params: PhysicalParams, comment: str = "") -> str:
    """A parameter file (the format `soma-bt estimate` writes and the virtual world reads)."""
    lines = [f"# {line}" for line in comment.splitlines()]
    lines.append(f"friction_piece_piece = {params.friction_piece_piece!r}")
    lines.append(f"restitution_piece_piece = {params.restitution_piece_piece!r}")
    lines.append(f"restitution_piece_gripper = {params.restitution_piece_gripper!r}")
    lines.append("")
    lines.append("[mass_kg]")
    lines += [f"{k} = {v!r}" for k, v in params.mass_kg.items()]
    lines.append("")
    lines.append("[friction_piece_table]")
    lines += [f"{k} = {v!r}" for k, v in params.friction_piece_table.items()]
    return "\n".join(lines) + "\n"


_LIMITS = {"friction_piece_piece": (0.0, 2.0), "restitution_piece_piece": (0.0, 1.0),
           "restitution_piece_gripper": (0.0, 1.0)}
_PER_PIECE = {"mass_kg": (1e-6, 10.0), "friction_piece_table": (0.0, 10.0)}


def load_params(path: str | Path, defaults: PhysicalParams) -> PhysicalParams:
    """Read a parameter file; keys it omits keep `defaults`. Raises ParamsError naming the key
    of every problem."""
    path = Path(path)
    try:
        _, data = tomlfiles.load(path)
    except tomlfiles.TomlFileError as exc:
        raise ParamsError(f"{path}: {exc}") from exc
    out = PhysicalParams(dict(defaults.mass_kg), dict(defaults.friction_piece_table),
                         defaults.friction_piece_piece, defaults.restitution_piece_piece,
                         defaults.restitution_piece_gripper, source=str(path))
    problems: list[str] = []
    for key, value in data.items():
        if key in _LIMITS:
            reason = _check(value, *_LIMITS[key])
            if reason:
                problems.append(f"{path}: {key}: {reason}")
            else:
                setattr(out, key, float(value))
        elif key in _PER_PIECE:
            if not isinstance(value, dict):
                problems.append(f"{path}: {key}: expected a table of piece letters "
                                f"([{key}] with V = ..., L = ...), got {value!r}")
                continue
            for letter, v in value.items():
                if letter not in LETTERS:
                    problems.append(f"{path}: {key}.{letter}: unknown piece letter (pieces are "
                                    f"{' '.join(LETTERS)})")
                    continue
                reason = _check(v, *_PER_PIECE[key])
                if reason:
                    problems.append(f"{path}: {key}.{letter}: {reason}")
                else:
                    getattr(out, key)[letter] = float(v)
        else:
            known = [*_LIMITS, *_PER_PIECE]
            close = difflib.get_close_matches(key, known, n=1)
            hint = f"did you mean {close[0]}?" if close else f"known: {', '.join(known)}"
            problems.append(f"{path}: {key}: unknown key ({hint})")
    if problems:
        raise ParamsError(problems)
    return out


def _check(value: object, lo: float, hi: float) -> str | None:
    """Why a value is not a number in [lo, hi] (None when it is)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not lo <= value <= hi:
        return f"expected a number in [{lo}, {hi}], got {value!r}"
    return None
