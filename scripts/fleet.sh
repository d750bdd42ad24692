#!/usr/bin/env bash
# rainbow-fleet, the whole recipe (docs/results.md "One network for the whole fleet"): DAgger from the
# full-map teacher in a mix of worlds (`lunarfleet train-fleet`), one run per seed in SEEDS; the best
# selection checkpoint of each is exported, the first seed's ships as policies/shipped/rainbow_fleet.npz;
# then every evaluation of the section on the validation seeds and on fresh seeds never used before
# (7000+), beside the hand-written policies that see the same information and the full-map planners,
# with agreement rates; then docs/results.md.
#
#   scripts/fleet.sh                     # train (SEEDS, TOTAL decisions each) + evaluate
#   SKIP_TRAIN=1 scripts/fleet.sh        # evaluate the runs in runs/fleet_s*
#
# The ablation rows come from the same script with other flags (docs/results/fleet/notes.md says which).
set -euo pipefail
cd "$(dirname "$0")/.."
LF=${LF:-.venv/bin/lunarfleet}
SEEDS=${SEEDS:-"1 2 3"}
TOTAL=${TOTAL:-1500000}
OUT=docs/results/fleet
mkdir -p "$OUT" runs
TRAIN_FLAGS="--total-decisions $TOTAL --replay-ratio 6 --batch-size 256 --beta-decisions 400000"

if [ -z "${SKIP_TRAIN:-}" ]; then
  for s in $SEEDS; do
    /usr/bin/time -f "%e s wall" "$LF" train-fleet --out "runs/fleet_s$s" --seed "$s" $TRAIN_FLAGS --no-progress \
      > "runs/fleet_s$s.log" 2>&1
  done
fi
first=""
for s in $SEEDS; do
  [ -f "runs/fleet_s$s/best.pt" ] || continue
  cp "runs/fleet_s$s/train_log.csv" "$OUT/train_s$s.csv"
  "$LF" export-policy "runs/fleet_s$s/best.pt" "runs/fleet_s$s/fleet_s$s.npz"
  "$LF" eval --policy "runs/fleet_s$s/fleet_s$s.npz" --no-progress --json "$OUT/eval_seed$s.json" > /dev/null
  first=${first:-$s}
done
cp "runs/fleet_s$first/fleet_s$first.npz" policies/shipped/rainbow_fleet.npz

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
