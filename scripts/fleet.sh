#!/usr/bin/env bash
# rainbow-fleet, the whole recipe (docs/results.md "One network for the whole fleet"): two rounds of DAgger from
# the full-map teacher in a mix of worlds (`lunarfleet train-fleet`) per seed in SEEDS; each round's best
# selection checkpoint is exported and evaluated, the first seed's round 2 ships as policies/shipped/rainbow_fleet.npz;
# then every evaluation of the section on the validation seeds and on fresh seeds never used before
# (7000+), beside the hand-written policies that see the same information and the full-map planners,
# with agreement rates; then docs/results.md.
#
#   scripts/fleet.sh                     # train (SEEDS, two rounds each: ~20 min per seed on 2 cores) + evaluate
#   SKIP_TRAIN=1 scripts/fleet.sh        # evaluate the runs in runs/fleet_s*
#
# The ablation rows come from the same script with other flags (docs/results/fleet/notes.md says which).
set -euo pipefail
cd "$(dirname "$0")/.."
LF=${LF:-.venv/bin/lunarfleet}
SEEDS=${SEEDS:-"1 2 3"}
OUT=docs/results/fleet
mkdir -p "$OUT" runs
# round 1: the teacher drives first (beta annealed), most environments with 2 or 3 rovers
ROUND1="--total-decisions 750000 --replay-ratio 6 --batch-size 256 --beta-decisions 400000"
# round 2, from round 1's best: the student drives every decision (beta 0), more worlds with many rovers, a lower rate
ROUND2="--beta0 0 --beta-end 0 --beta-end-many 0 --worlds paper paper3 mid6 large16 large64 --envs 96 48 32 16 4
        --total-decisions 600000 --replay-ratio 6 --batch-size 256 --lr 3e-4 --eval-every 200000"

if [ -z "${SKIP_TRAIN:-}" ]; then
  for s in $SEEDS; do
    /usr/bin/time -f "%e s wall" "$LF" train-fleet --out "runs/fleet_s$s" --seed "$s" $ROUND1 --no-progress \
      > "runs/fleet_s$s.log" 2>&1
    /usr/bin/time -f "%e s wall" "$LF" train-fleet --out "runs/fleet_s${s}_round2" --seed "$((10 + s))" \
      --init "runs/fleet_s$s/best.pt" $ROUND2 --no-progress > "runs/fleet_s${s}_round2.log" 2>&1
  done
fi
first=""
for s in $SEEDS; do  # each round's best selection checkpoint on the paper validation maps; round 2's ships
  [ -f "runs/fleet_s${s}_round2/best.pt" ] || continue
  for r in 1 2; do
    run="runs/fleet_s$s"; [ $r = 2 ] && run="${run}_round2"
    cp "$run/train_log.csv" "$OUT/train_s$s$([ $r = 2 ] && echo _round2).csv"
    "$LF" export-policy "$run/best.pt" "$run/fleet.npz"
    "$LF" eval --policy "$run/fleet.npz" --no-progress --json "$OUT/eval_seed$s$([ $r = 1 ] && echo _round1).json" > /dev/null
  done
  first=${first:-$s}
done
cp "runs/fleet_s${first}_round2/fleet.npz" policies/shipped/rainbow_fleet.npz

ev() {  # ev NAME POLICY PRESET SEEDS [agree-with]; a baseline already evaluated is kept (delete its JSON to redo it)
  case "$2" in rainbow-fleet*) ;; *) [ -f "$OUT/eval_$1.json" ] && return 0 ;; esac
  "$LF" eval --policy "$2" --preset "$3" --seeds "$4" ${5:+--agree-with "$5"} --no-progress --json "$OUT/eval_$1.json" > /dev/null
}
for suite in "validation 1000:1200" "fresh 7000:7200"; do
  set -- $suite
  ev "rainbow-fleet_paper_$1" rainbow-fleet paper "$2" belief-greedy,belief-pibt
  ev "rainbow-fleet_paper3_$1" rainbow-fleet paper3 "$2" belief-greedy,belief-pibt
  for b in belief-greedy belief-pibt astar rainbow-e2e; do ev "${b}_paper_$1" "$b" paper "$2"; done
  for b in belief-greedy rainbow3; do ev "${b}_paper3_$1" "$b" paper3 "$2"; done
done
# rainbow-fleet on large16: 100 validation maps, 100 fresh; on large64: 5 validation maps, 5 fresh (an episode of 64
# rovers is ~20,000 decisions, a failed one 300,000: minutes in process on 2 cores); the planners on 100 / 100 and
# 50 / 10 maps; the report compares each row with the planners' episodes on the same seeds
for suite in "validation 1000:1100 1000:1005 1000:1100 1000:1050" "fresh 7000:7100 7000:7005 7000:7100 7000:7010"; do
  set -- $suite
  ev "rainbow-fleet_large16_$1" rainbow-fleet large16 "$2" belief-pibt
  [ "$3" = - ] || ev "rainbow-fleet_large64_$1" rainbow-fleet large64 "$3"
  [ "$1" = validation ] && continue  # the planners' validation rows: docs/results/large (scripts/large_presets.sh)
  for b in pibt belief-pibt; do ev "${b}_large16_$1" "$b" large16 "$4"; ev "${b}_large64_$1" "$b" large64 "$5"; done
done
ev "rainbow-fleet-unshielded_large16_validation" rainbow-fleet-unshielded large16 1000:1003
"$LF" report
