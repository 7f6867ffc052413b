#!/usr/bin/env bash
# Regenerate the README "Results" (docs/results/: table.md, table.csv, results.jsonl, plots).
#
#   benchmarks/campaign.sh            # resumes if interrupted: just run it again
#   JOBS=2 OUT=/tmp/res benchmarks/campaign.sh
#   CELL=docs/results-narrow/cell.toml OUT=docs/results-narrow benchmarks/campaign.sh
#                                     # the same campaign on another simulated cell (--cell):
#                                     # here the former built-in one
#
# The campaign, on the simulated cell (at reality gap 0 the reality is the nominal one, so one
# seed; at gap 0.2 a seed draws the reality's physical parameters, estimated first):
#   hybrid and pure_push, 7 pieces:  the 5 shipped and 100 seeded random formations
#                                    (alternately flat and mixed rest poses) at gap 0; the 5
#                                    shipped and the first 20 random ones in 5 realities
#                                    (seeds 0-4) at gap 0.2
#   hybrid and pure_push, 3-4 pieces: the 6 shipped formations at gap 0, and in 5 realities
#                                    at gap 0.2
#   scatter_once:                    every shipped formation and 30 seeded random ones per
#                                    piece count (3, 4, 7) at gap 0; the shipped and the first
#                                    10 random ones in 5 realities at gap 0.2
# 838 runs (210 + 250 + 72 + 101 + 205), about 110 minutes on the 2-core AVX-512 AMD EPYC.
# Rows already in
# $OUT/results.jsonl are skipped, so a stopped campaign resumes; use a fresh OUT after
# changing the planners, or the old rows are kept.
#
# One run at a time by default (JOBS=1): planning and perception are wall-clock time inside
# singulation_s, and each run's scatter planner already uses every core for its rollouts, so
# concurrent runs inflate the very times we compare with the paper (measured on 2 cores: same
# campaign wall time with 1 or 2 workers, planning 2x slower with 2).
#
# numpy's AVX-512 kernels (X86_V4 and up; AVX512F to AVX512_SPR before numpy 2.4) round some
# results differently from its AVX2 ones, and on packed pieces that is enough for a strike or
# push to come out otherwise. The campaign runs on the AVX2 paths, which every x86-64 CPU of
# the last decade has, so that it replays (actions, ticks, robot time) on CPUs with AVX-512
# and without; a name the CPU or numpy lacks is ignored. NPY_DISABLE_CPU_FEATURES= (empty)
# keeps all of them.
set -euo pipefail
export NPY_DISABLE_CPU_FEATURES="${NPY_DISABLE_CPU_FEATURES-X86_V4 AVX512_ICL AVX512_SPR AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX AVX512_CLX AVX512_CNL}"
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-docs/results}
common=(--jobs "${JOBS:-1}" --out "$OUT" ${CELL:+--cell "$CELL"})

"$PY" -m soma_bt.bench --trees hybrid,pure_push --pieces 7 --random 100 --gap 0 --seeds 1 "${common[@]}"
"$PY" -m soma_bt.bench --trees hybrid,pure_push --pieces 7 --random 20 --gap 0.2 --seeds 5 "${common[@]}"
"$PY" -m soma_bt.bench --trees hybrid,pure_push --pieces 3,4 --gap 0,0.2 --seeds 5 "${common[@]}"
"$PY" -m soma_bt.bench --trees scatter_once --pieces 3,4,7 --random 30 --gap 0 "${common[@]}"
"$PY" -m soma_bt.bench --trees scatter_once --pieces 3,4,7 --random 10 --gap 0.2 --seeds 5 "${common[@]}"
echo "results: $OUT/table.md"
