#!/usr/bin/env bash
# The end-to-end policy (issue 11, docs/results.md "Learned end to end"): two seeds of
# `lunarfleet train --base end-to-end` side by side (one torch thread each, 2 cores), each
# stopped at TOTAL decisions; the best selection checkpoint of each is exported to .npz, the
# best seed ships as policies/shipped/rainbow_paper_e2e.npz; then every evaluation of the
# section: the policy and the hand-written baselines on the validation maps, fresh maps
# (5000-5199) and paper3, with agreement rates; then docs/results.md. The same recipe trained on
# paper3 (n_step 6: two turns of each of its 3 rovers; PAPER3_TOTAL decisions) ships as
# rainbow3-e2e.
#
#   scripts/end_to_end.sh                      # train + evaluate (about an hour here)
#   SKIP_TRAIN=1 scripts/end_to_end.sh         # evaluate the runs in runs/e2e_s*
set -euo pipefail
cd "$(dirname "$0")/.."
LF=${LF:-.venv/bin/lunarfleet}
SEEDS=${SEEDS:-"1 2"}
TOTAL=${TOTAL:-8000000}
PAPER3_TOTAL=${PAPER3_TOTAL:-4000000}
OUT=docs/results/end_to_end
mkdir -p "$OUT/checkpoints" runs

if [ -z "${SKIP_TRAIN:-}" ]; then
  for s in $SEEDS; do
    OMP_NUM_THREADS=1 "$LF" train --base end-to-end --seed "$s" --total-decisions "$TOTAL" --out "runs/e2e_s$s" \
      --no-progress > "runs/e2e_s$s.log" 2>&1 &
  done
  wait
  OMP_NUM_THREADS=1 "$LF" train --base end-to-end --preset paper3 --n-step 6 --seed 1 --total-decisions "$PAPER3_TOTAL" \
    --out runs/e2e3_s1 --no-progress > runs/e2e3_s1.log 2>&1
fi

best=""; best_key=""
for s in $SEEDS; do
  cp "runs/e2e_s$s/train_log.csv" "$OUT/train_s$s.csv"
  "$LF" export-policy "runs/e2e_s$s/best.pt" "$OUT/checkpoints/e2e_s$s.npz"
  "$LF" eval --policy "$OUT/checkpoints/e2e_s$s.npz" --no-progress --json "$OUT/eval_seed$s.json" > /dev/null
  # the shipped seed is chosen on the selection suite (its best checkpoint's selection success, then path)
  sel=$(python3 -c "import csv,sys; r=list(csv.DictReader(open(sys.argv[1]))); b=max(r, key=lambda x: (float(x['eval_success']), -float(x['eval_path_length'] if x['eval_path_length'] not in ('', 'nan') else 1e9))); print(b['eval_success'], -float(b['eval_path_length']))" "$OUT/train_s$s.csv")
  if [ -z "$best_key" ] || python3 -c "import sys; a=tuple(map(float, sys.argv[1].split())); b=tuple(map(float, sys.argv[2].split())); sys.exit(0 if a > b else 1)" "$sel" "$best_key"; then
    best=$s; best_key=$sel
  fi
done
cp "$OUT/checkpoints/e2e_s$best.npz" policies/shipped/rainbow_paper_e2e.npz
echo "shipping seed $best (selection: $best_key)"
cp runs/e2e3_s1/train_log.csv "$OUT/train3_s1.csv"
"$LF" export-policy runs/e2e3_s1/best.pt policies/shipped/rainbow_paper3_e2e.npz

AGREE=window-planner,belief-greedy
"$LF" eval --policy rainbow-e2e --agree-with "$AGREE" --no-progress --json "$OUT/eval_rainbow-e2e_validation.json"
"$LF" eval --policy rainbow-e2e --seeds 5000:5200 --agree-with "$AGREE" --no-progress --json "$OUT/eval_rainbow-e2e_fresh.json"
"$LF" eval --policy rainbow-e2e --preset paper3 --agree-with "$AGREE" --no-progress --json "$OUT/eval_rainbow-e2e_paper3.json"
"$LF" eval --policy rainbow3-e2e --preset paper3 --agree-with "$AGREE" --no-progress --json "$OUT/eval_rainbow3-e2e_paper3.json"
cp "$OUT/eval_rainbow-e2e_validation.json" docs/results/eval_rainbow-e2e.json  # into Table 6 beside the others
cp "$OUT/eval_rainbow3-e2e_paper3.json" docs/results/eval_rainbow3-e2e.json
for b in window-planner belief-greedy; do
  "$LF" eval --policy "$b" --no-progress --json "$OUT/eval_${b}_validation.json"
  "$LF" eval --policy "$b" --seeds 5000:5200 --no-progress --json "$OUT/eval_${b}_fresh.json"
  "$LF" eval --policy "$b" --preset paper3 --no-progress --json "$OUT/eval_${b}_paper3.json"
done
"$LF" report
