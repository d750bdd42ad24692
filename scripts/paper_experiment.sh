#!/usr/bin/env bash
# The paper's own experiment at its budget (issue 10, docs/results.md "The paper's experiment"):
# Eq. 12 observation, paper / none / potential shaping, epsilon-greedy, 5e6 decisions per run, two
# one-thread runs side by side on a 2-core machine. Trains, exports each run's best selection
# checkpoint, evaluates it on the 200 validation maps with its agreement to the hand-written
# policies, then regenerates docs/results.md. About 20 minutes per pair of runs here.
#
#   scripts/paper_experiment.sh                 # all runs: paper x3, none x3, potential x1, paper-noisy x1
#   RUNS="paper:1 none:1" scripts/paper_experiment.sh
# A kind is a shaping mode, or paper-noisy: the paper's configuration with Rainbow's noisy nets
# (sigma0 0.5) instead of epsilon-greedy.
set -euo pipefail
cd "$(dirname "$0")/.."
LF=${LF:-.venv/bin/lunarfleet}
RUNS=${RUNS:-"paper:1 paper:2 paper:3 none:1 none:2 none:3 potential:1 paper-noisy:1"}
OUT=docs/results/paper_experiment
AGREE=apf-descent,window-planner,belief-greedy
mkdir -p "$OUT/checkpoints" runs

train() {  # kind seed
  case "$1" in
    paper-noisy) flags=(--shaping paper --exploration noisy --noisy-sigma0 0.5) ;;
    *) flags=(--shaping "$1") ;;
  esac
  OMP_NUM_THREADS=1 "$LF" train --base paper-experiment "${flags[@]}" --seed "$2" --out "runs/paper-$1-s$2" \
    --no-progress > "runs/paper-$1-s$2.log" 2>&1
}

set -- $RUNS
while [ $# -gt 0 ]; do  # two runs at a time, one torch thread each
  pair=("$1"); shift
  if [ $# -gt 0 ]; then pair+=("$1"); shift; fi
  for r in "${pair[@]}"; do train "${r%%:*}" "${r##*:}" & done
  wait
done

for r in $RUNS; do
  shaping=${r%%:*} seed=${r##*:}
  cp "runs/paper-$shaping-s$seed/train_log.csv" "$OUT/train_${shaping}_s$seed.csv"
  "$LF" export-policy "runs/paper-$shaping-s$seed/best.pt" "$OUT/checkpoints/${shaping}_s$seed.pt"
  "$LF" eval --policy "$OUT/checkpoints/${shaping}_s$seed.pt" --suite validation --agree-with "$AGREE" \
    --no-progress --json "$OUT/eval_${shaping}_s$seed.json"
done
for p in apf-descent window-planner; do
  "$LF" eval --policy "$p" --suite validation --no-progress --json "docs/results/eval_$p.json"
done
"$LF" report
