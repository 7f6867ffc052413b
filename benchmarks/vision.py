"""Vision accuracy and speed over seeded rendered scenes (issue #3 targets).

Builds shipped and random formations and scattered scenes of 3, 4 and 7 pieces (flat and mixed
rest poses) in the simulated cell, renders them from the scan camera, perceives each frame
clean and noisy (RGB sigma 5/255, depth sigma 1 mm, brightness x0.7 / x1.3 alternating) and
compares with the simulator truth. Prints one table row per condition and scene group.

Targets: every visible piece detected and identified; isolated/clustered judgement agrees with
the true pairwise distances for >= 98 % of pairs, every disagreement within +-3 mm of the
clearance; pose error median <= 3 mm and <= 3 deg; rest orientation right >= 98 %; noisy within
a factor 2; segmentation + contacts + arrows <= 15 ms per frame (median); poses <= 50 ms per
7-piece scene (median).

    .venv/bin/python benchmarks/vision.py [--scenes 216] [--seed 0] [--no-noise] [--sensor]
                                             [--json F] [--cell FILE]

`--sensor` adds one row per degradation of `soma_bt.vision.degrade.SENSOR_CONDITIONS`: depth
noise, colour/depth misregistration, flying pixels, edge holes, blur, colour noise and casts,
and two SR305-like chains of them. `--cell` takes a cell file (`soma-bt cell init -o FILE`):
its camera, lighting and workspace, over which the scattered scenes spread to within 3 cm of
its edges (a wider workspace is seen nearer the edge of the image).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np

from soma_bt.cell.config import CellConfigError, load_cell_config
from soma_bt.vision.degrade import SENSOR_CONDITIONS, add_noise
from soma_bt.vision.evaluate import (
    SceneResult,
    build_scene,
    compare,
    scene_specs,
    summarise,
)
from soma_bt.vision.scene import VisionParams, perceive

# Agreement is measured against the true distances at the clearance itself: no isolation
# margin (the executive's default margin makes 20-21.5 mm pairs count as touching on purpose).
RAW = VisionParams(isolation_margin_m=0.0)


def _row(label: str, results: list[SceneResult], clearance_m: float) -> dict:
    s = summarise(results, clearance_m)
    t = s.timings_median_ms
    seven = [r.timings_s["poses_s"] for r in results if r.n_pieces == 7 and "poses_s" in
             r.timings_s]
    stages = ("segmentation_s", "footprints_s", "poses_s", "contacts_s", "arrows_s")
    frame_s = [sum(r.timings_s.get(k, 0.0) for k in stages) for r in results]
    return {
        "group": label, "scenes": s.n_scenes, "visible": s.n_visible, "missed": s.n_missed,
        "false": s.n_false, "wrong_id": s.n_wrong_identity, "iou_med": s.mask_iou_median,
        "pairs": s.n_pairs,
        "agree_%": 100 * s.pair_agreement, "disagree": s.n_disagree,
        "dis_out_3mm": s.n_disagree_outside_3mm, "pos_med_mm": s.position_median_mm,
        "pos_p90_mm": s.position_p90_mm, "rot_med_deg": s.rotation_median_deg,
        "rot_p90_deg": s.rotation_p90_deg, "rest_%": 100 * s.rest_correct,
        "sca_ms": t.get("seg_contacts_arrows_s", float("nan")),
        "pose7_ms": float(np.median(seven)) * 1000 if seven else float("nan"),
        "frame_p90_ms": float(np.percentile(frame_s, 90)) * 1000 if frame_s else float("nan"),
    }


_COLUMNS = [("group", "{:<28}"), ("scenes", "{:>6}"), ("visible", "{:>7}"), ("missed", "{:>6}"),
            ("false", "{:>5}"), ("wrong_id", "{:>8}"), ("iou_med", "{:>7.3f}"),
            ("pairs", "{:>6}"),
            ("agree_%", "{:>8.2f}"), ("disagree", "{:>8}"), ("dis_out_3mm", "{:>11}"),
            ("pos_med_mm", "{:>10.2f}"), ("pos_p90_mm", "{:>10.2f}"),
            ("rot_med_deg", "{:>11.2f}"), ("rot_p90_deg", "{:>11.2f}"), ("rest_%", "{:>7.1f}"),
            ("sca_ms", "{:>7.2f}"), ("pose7_ms", "{:>8.2f}"), ("frame_p90_ms", "{:>12.1f}")]


def _print_table(rows: list[dict]) -> None:
    print("  ".join(f"{name:>{len(fmt.format(rows[0][name]))}}" if i else f"{name:<28}"
                    for i, (name, fmt) in enumerate(_COLUMNS)))
    for row in rows:
        print("  ".join(fmt.format(row[name]) for name, fmt in _COLUMNS))


def main() -> None:
    """Run the benchmark and print the table (optionally write it as JSON)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=216,
                    help="number of scenes (the vision targets are measured on 200 or more)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-noise", action="store_true", help="clean frames only")
    ap.add_argument("--sensor", action="store_true",
                    help="also perceive every scene under each of vision.degrade's "
                         "SENSOR_CONDITIONS (what a real RGB-D camera does to a frame)")
    ap.add_argument("--condition", metavar="NAME", action="append",
                    help="with --sensor: only this one of SENSOR_CONDITIONS (repeatable)")
    ap.add_argument("--json", metavar="FILE", help="also write rows and disagreements here")
    ap.add_argument("--cell", metavar="FILE", default=None,
                    help="cell file (default: the built-in simulated cell)")
    args = ap.parse_args()
    conditions = SENSOR_CONDITIONS if args.sensor else {}
    if args.condition:
        names = args.condition
        unknown = [n for n in names if n not in SENSOR_CONDITIONS]
        if unknown or not args.sensor:
            ap.error(f"--condition needs --sensor and a name from: "
                     f"{', '.join(SENSOR_CONDITIONS)} (unknown: {', '.join(unknown) or '-'})")
        conditions = {n: SENSOR_CONDITIONS[n] for n in names}
    try:
        cfg = load_cell_config(args.cell)
    except CellConfigError as exc:     # bad input: refused before anything renders
        print(f"vision.py: {exc}", file=sys.stderr)
        raise SystemExit(2) from exc
    clearance = cfg.task.clearance_m
    clean: list[SceneResult] = []
    noisy: list[SceneResult] = []
    sensor: dict[str, list[SceneResult]] = {name: [] for name in conditions}
    t0 = time.perf_counter()
    spread = []   # the true piece centres (x, y) of every scene: how near the edges it looked
    for i, (kind, kwargs) in enumerate(scene_specs(args.scenes, args.seed)):
        es = build_scene(cfg, kind, kwargs)
        spread += [t.centres_m.mean(axis=0)[:2] for t in es.truth.values()]
        clean.append(compare(es, perceive(es.frame, cfg, params=RAW), cfg))
        if not args.no_noise:
            rng = np.random.default_rng([args.seed, i, 99])
            frame = add_noise(es.frame, rng, brightness=0.7 if i % 2 == 0 else 1.3)
            noisy.append(compare(es, perceive(frame, cfg, params=RAW), cfg))
        for k, (name, degrade) in enumerate(SENSOR_CONDITIONS.items()):
            if name not in conditions:
                continue
            frame = degrade(es.frame, np.random.default_rng([args.seed, i, 1000 + k]))
            t1 = time.perf_counter()
            scene = perceive(frame, cfg, params=RAW)
            scene.timings_s["perceive_s"] = time.perf_counter() - t1
            sensor[name].append(compare(es, scene, cfg))
    wall = time.perf_counter() - t0
    rows = []
    for label, results in (("clean", clean), ("noisy", noisy)):
        if not results:
            continue
        rows.append(_row(f"{label} all", results, clearance))
        for kind in ("formation", "scattered"):
            rows.append(_row(f"{label} {kind}", [r for r in results if r.kind == kind],
                             clearance))
        for n in (3, 4, 7):
            rows.append(_row(f"{label} {n} pieces", [r for r in results if r.n_pieces == n],
                             clearance))
        for flat in (True, False):
            rows.append(_row(f"{label} {'flat' if flat else 'mixed'}",
                             [r for r in results if r.flat == flat], clearance))
    for name, results in sensor.items():
        rows.append(_row(name, results, clearance))
    print(f"{len(clean)} scenes, {wall:.0f} s wall (sca_ms = segmentation + contacts + arrows "
          "per frame, pose7_ms = poses per 7-piece scene; medians; frame_p90_ms = a whole "
          "perception, 90th percentile)")
    lo, hi = np.min(spread, axis=0), np.max(spread, axis=0)
    w_lo, w_hi = cfg.workspace.min_m, cfg.workspace.max_m
    print(f"piece centres over x [{lo[0]:.3f}, {hi[0]:.3f}] m, y [{lo[1]:.3f}, {hi[1]:.3f}] m "
          f"of the workspace x [{w_lo[0]:.3f}, {w_hi[0]:.3f}] m, y [{w_lo[1]:.3f}, "
          f"{w_hi[1]:.3f}] m")
    _print_table(rows)
    for label, results in (("clean", clean), ("noisy", noisy), *sensor.items()):
        for r in results:
            for p in r.pairs:
                if not p.agrees:
                    print(f"  {label} {r.name}: pair {''.join(p.pair)} true "
                          f"{p.distance_m * 1000:.2f} mm, perceived "
                          f"{'close' if p.perceived_close else 'apart'}")
            if r.missed or r.false_detections or r.wrong_identity:
                print(f"  {label} {r.name}: missed {r.missed} false {r.false_detections} "
                      f"wrong {r.wrong_identity}")
    if args.json:
        details = {label: [dataclasses.asdict(r) for r in res]
                   for label, res in (("clean", clean), ("noisy", noisy), *sensor.items())}
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"rows": rows, "scenes": details}, fh, indent=1, default=float)


if __name__ == "__main__":
    main()
