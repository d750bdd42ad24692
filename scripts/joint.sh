#!/usr/bin/env bash
# The learned planner's first step (docs/results.md "The exact joint teacher and its DAgger student"): the
# teacher's own rows (scripts/joint_rows.sh), then DAgger on paper from the exact joint teacher (joint-priced
# labels every state the student reaches), starting from the shipped rainbow-fleet weights, then a second round
# with the student driving every decision; each round's best selection checkpoint is exported and evaluated on
# the validation suite and 200 fresh maps beside the rules, with agreement rates.
#
#   scripts/joint.sh                 # rows (~4 min) + round 1 (~25 min on 2 cores) + round 2 (~15 min) + evals
#   SKIP_TRAIN=1 scripts/joint.sh    # evaluate the runs in runs/joint_s1*
set -euo pipefail
cd "$(dirname "$0")/.."
LF=${LF:-.venv/bin/lunarfleet}
OUT=docs/results/joint
mkdir -p "$OUT" runs
[ -n "${SKIP_TRAIN:-}" ] || scripts/joint_rows.sh
COMMON="--teacher joint --worlds paper --envs 128 --maps 1000 --batch-size 256 --eval-every 100000 --eval-maps 200 --no-progress"
if [ -z "${SKIP_TRAIN:-}" ]; then
  $LF train-fleet --out runs/joint_s1 --seed 1 $COMMON --init policies/shipped/rainbow_fleet.npz --beta0 0.5 \
    --beta-end 0 --beta-decisions 300000 --total-decisions 800000 --replay-ratio 4 --lr 3e-4 --learning-starts 5000 \
    > runs/joint_s1.log 2>&1
  $LF train-fleet --out runs/joint_s1_round2 --seed 11 $COMMON --init runs/joint_s1/best.pt --beta0 0 --beta-end 0 \
    --total-decisions 400000 --replay-ratio 8 --lr 1e-4 --learning-starts 20000 > runs/joint_s1_round2.log 2>&1
fi
cp runs/joint_s1/train_log.csv "$OUT/train_s1.csv"
cp runs/joint_s1_round2/train_log.csv "$OUT/train_s1_round2.csv"
$LF export-policy runs/joint_s1/best.pt runs/joint_s1/joint.npz
for suite in validation:1000:1200 fresh:11000:11200; do
  IFS=: read -r name a b <<< "$suite"
  $LF eval --policy runs/joint_s1/joint.npz --seeds "$a:$b" --no-progress --agree-with belief-greedy,astar,joint-priced \
    --json "$OUT/rainbow-joint_$name.json" > /dev/null
done
