#!/usr/bin/env bash
# The exact joint teacher's own rows beside the rules on the same maps (docs/results.md "The exact joint
# teacher"): the validation suite and fresh seeds, every policy greedy, one JSON per policy and suite.
#
#   scripts/joint_rows.sh        # ~4 min on 2 cores
set -euo pipefail
cd "$(dirname "$0")/.."
LF=${LF:-.venv/bin/lunarfleet}
OUT=docs/results/joint
mkdir -p "$OUT"
for suite in validation:1000:1200 fresh:11000:11200; do
  IFS=: read -r name a b <<< "$suite"
  for p in joint joint-priced astar belief-greedy; do
    $LF eval --policy "$p" --seeds "$a:$b" --no-progress --json "$OUT/${p}_$name.json" > /dev/null
  done
done
