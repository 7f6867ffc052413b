"""How much does the calibration's error cost? A campaign planned with the reality's truth.

Writes the simulated reality's *true* parameters of each seed at one reality gap as the
parameter files a bench campaign keeps (`DIR/params/seed<S>-gap<G>.toml`, the path
`soma_bt.bench.campaign.params_path` gives). The bench plans with an existing file instead of
calibrating, so a campaign run into DIR afterwards plans with the values `soma-bt estimate`
tries to recover; paired with the same campaign planned on the estimates, it measures what
the estimate's error costs. A diagnostic only: no planner reads the truth otherwise. Its
figures are in docs/experiments.md ("The estimate's error and scatter_once at gap 0.2").
Each file also lists, per parameter, the estimate in `--estimates DIR` beside the truth.

    .venv/bin/python benchmarks/true_params.py --out /tmp/truth --gap 0.2 --seeds 5 \\
        [--estimates docs/results]
    .venv/bin/soma-bt bench --trees scatter_once --pieces 3,4 --random 10 --gap 0.2 \\
        --seeds 5 --out /tmp/truth
"""

from __future__ import annotations

import argparse
from pathlib import Path

from soma_bt.bench.campaign import params_path
from soma_bt.cell.config import CellConfig
from soma_bt.physics.estimation import ParameterError, compare_params
from soma_bt.physics.params import (
    PhysicalParams,
    draw_true_params,
    load_params,
    nominal_params,
    params_to_toml,
)


def differences(truth: PhysicalParams, est: PhysicalParams) -> list[str]:
    """One line per parameter, the estimate against the truth in per cent: those the
    estimation compares (`compare_params`), then the piece-piece friction, which it does not
    identify and keeps at its default."""
    errors = [ParameterError("friction_piece_piece", est.friction_piece_piece,
                             truth.friction_piece_piece), *compare_params(est, truth)]
    return [f"{e.name}: true {e.true:.4g}, estimate {e.estimated:.4g} "
            f"({100 * e.relative_error:+.1f} %)" for e in errors]


def main() -> None:
    """Write the files and print what each seed's estimate gets wrong."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="the campaign directory")
    ap.add_argument("--gap", type=float, default=0.2)
    ap.add_argument("--seeds", type=int, default=5, help="reality seeds 0..K-1")
    ap.add_argument("--estimates", type=Path, default=Path("docs/results"),
                    help="a campaign directory whose params/ holds the estimates to compare")
    args = ap.parse_args()
    if args.gap <= 0:
        ap.error("--gap must be above 0 (at gap 0 the nominal values are the truth)")
    cfg = CellConfig()
    cfg.reality.gap = args.gap
    for seed in range(args.seeds):
        truth = draw_true_params(cfg, seed)
        path = params_path(args.out, seed, args.gap)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(params_to_toml(truth, comment=f"DIAGNOSTIC: the true values of the "
                                       f"simulated reality, seed {seed}, gap {args.gap:g}"),
                        encoding="utf-8")
        print(f"{path}")
        est_path = params_path(args.estimates, seed, args.gap)
        if est_path.is_file():
            est = load_params(est_path, nominal_params(cfg))
            for line in differences(truth, est):
                print(f"  {line}")


if __name__ == "__main__":
    main()
