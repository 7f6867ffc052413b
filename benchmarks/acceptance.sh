#!/usr/bin/env bash
# Issue 5's acceptance on the simulated cell, seed 0, reality gap 0, judged from each run's true
# state by the bench (`soma_bt.bench.judge`): hybrid and pure_push on every shipped formation, scatter_once
# on every shipped 3- and 4-piece formation. About 6 min on 2 cores. Exit status 0 only when
# every run succeeded.
#
#   benchmarks/acceptance.sh            # OUT=/tmp/soma-acceptance by default
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-/tmp/soma-acceptance}
rm -rf "$OUT"
"$PY" -m soma_bt.bench --trees hybrid,pure_push --pieces 3,4,7 --seeds 1 --gap 0 --jobs 1 --out "$OUT"
"$PY" -m soma_bt.bench --trees scatter_once --pieces 3,4 --seeds 1 --gap 0 --jobs 1 --out "$OUT"
"$PY" - "$OUT/results.jsonl" <<'PYEOF'
import json, sys
rows = [json.loads(line) for line in open(sys.argv[1])]
bad = [f"{r['tree']} {r['formation']}: {', '.join(r['reasons'])}" for r in rows if not r["success"]]
print(f"acceptance: {len(rows) - len(bad)}/{len(rows)} runs succeeded")
for line in bad:
    print("  FAILED", line)
sys.exit(1 if bad else 0)
PYEOF
