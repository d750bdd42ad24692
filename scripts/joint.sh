#!/usr/bin/env bash
# The learned planner on paper (docs/results.md "The exact joint teacher and its DAgger student"): the teacher's
# own rows (scripts/joint_rows.sh), then DAgger on paper from the exact joint teacher (joint-priced labels every
# state the student reaches) in three rounds per seed, each starting from the round before:
#   1. from the shipped rainbow-fleet weights (its input grown by the fleet-stall layout's two stand-off counts,
#      their weights at 0), the teacher driving half the decisions at first, annealed to none;
#   2. the student driving: a joint state it repeats (a whole round without a move) labels the actions that change
#      nothing the worst where the teacher's best moves;
#   3. the same on twice the maps, with three times the replay and twice the weight on the teacher's best action;
#   4. DAgger + RL (--td): Q-learning on the return shaped by the teacher's value, from round 3's best, the
#      teacher's labels of the other actions decaying beside it (policies/learned/fleet.py).
# Each seed's round-3 and round-4 best selection checkpoints are exported and evaluated on the validation suite
# and 200 fresh maps beside the rules, with agreement rates (rows: scripts/joint_table.py). Resumable: a round
# whose best.pt exists is not run again.
#
#   scripts/joint.sh                  # rows (~4 min) + per seed ~6 + 5 + 6 + 12 min of training on 2 cores + evals
#   SEEDS="1 2 3" scripts/joint.sh    # three seeds (the default: 1)
#   SKIP_ROWS=1 scripts/joint.sh      # leave the teacher's rows as committed
set -euo pipefail
cd "$(dirname "$0")/.."
LF=${LF:-.venv/bin/lunarfleet}
OUT=docs/results/joint
RUNS=${RUNS:-runs}
mkdir -p "$OUT" "$RUNS"
[ -n "${SKIP_ROWS:-}" ] || scripts/joint_rows.sh
COMMON="--teacher joint --worlds paper --envs 128 --batch-size 256 --eval-maps 200 --layout fleet-stall --no-progress"

round() {  # round NAME ARGS...: train unless its best checkpoint exists
  local name=$1; shift
  [ -f "$RUNS/$name/best.pt" ] && return 0
  $LF train-fleet --out "$RUNS/$name" $COMMON "$@" > "$RUNS/$name.log" 2>&1
}

for seed in ${SEEDS:-1}; do
  r=$RUNS/joint_s$seed
  round "joint_s$seed" --seed "$seed" --maps 1000 --eval-every 100000 --init policies/shipped/rainbow_fleet.npz \
    --beta0 0.5 --beta-end 0 --beta-decisions 300000 --total-decisions 800000 --replay-ratio 4 --lr 3e-4 \
    --learning-starts 5000
  round "joint_s${seed}_r2" --seed $((seed + 10)) --maps 1000 --eval-every 100000 --init "$r/best.pt" \
    --stalled-after 2 --beta0 0.2 --beta-end 0 --beta-decisions 100000 --total-decisions 500000 --replay-ratio 4 \
    --lr 3e-4 --learning-starts 10000
  round "joint_s${seed}_r3" --seed $((seed + 20)) --maps 2000 --eval-every 150000 --init "${r}_r2/best.pt" \
    --stalled-after 2 --beta0 0.1 --beta-end 0 --beta-decisions 100000 --total-decisions 150000 \
    --replay-ratio 12 --label-weight 2 --lr 3e-4 --learning-starts 20000
  round "joint_s${seed}_rl" --seed $((seed + 30)) --maps 2000 --eval-every 50000 --init "${r}_r3/best.pt" \
    --stalled-after 2 --beta0 0 --beta-end 0 --total-decisions 300000 --replay-ratio 8 --label-weight 2 --lr 1e-4 \
    --learning-starts 20000 --td 1 --gamma 0.97 --demo-weight-end 0.1 --demo-decisions 100000 --epsilon 0.02 \
    --target-every 250
  for k in "" _r2 _r3 _rl; do cp "$r$k/train_log.csv" "$OUT/train_s$seed${k:-_r1}.csv"; done
  for stage in r3:rainbow-joint rl:rainbow-joint-rl; do
    IFS=: read -r k row <<< "$stage"
    $LF export-policy "${r}_$k/best.pt" "${r}_$k/$row.npz"
    for suite in validation:1000:1200 fresh:11000:11200; do
      IFS=: read -r name a b <<< "$suite"
      $LF eval --policy "${r}_$k/$row.npz" --seeds "$a:$b" --no-progress \
        --agree-with belief-greedy,astar,joint-priced --json "$OUT/${row}_s${seed}_$name.json" > /dev/null
    done
  done
done
