#!/usr/bin/env bash
# Issue 12: the planners on the large presets, in process (`lunarfleet eval`), validation seeds.
# large16: 100 maps (1000-1099); large64: 50 maps (1000-1049). Writes docs/results/large/eval_<policy>_<preset>.json.
set -euo pipefail
cd "$(dirname "$0")/.."
LF=${LF:-.venv/bin/lunarfleet}
out=docs/results/large
mkdir -p "$out"
for policy in ${POLICIES:-pibt belief-pibt astar}; do
  "$LF" eval --policy "$policy" --preset large16 --seeds 1000:1100 --json "$out/eval_${policy}_large16.json"
  "$LF" eval --policy "$policy" --preset large64 --seeds 1000:1050 --json "$out/eval_${policy}_large64.json"
done
