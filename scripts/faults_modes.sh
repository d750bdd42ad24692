#!/usr/bin/env bash
# Centralized against decentralized under faults, through real fleets (docs/faults.md):
#   modes_target: the 200 validation maps (seeds 1000-1199), rainbow-e2e, 2 rovers, every link 20 ms delay,
#                 5 ms jitter, 10% loss, both modes (EPISODES=... for fewer maps);
#   modes_sweep:  delay 0,20ms x loss 0,0.1 in both modes on the first SWEEP_EPISODES (20) validation maps.
# Niced: the fleets mostly wait on their links, and this machine is shared.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
out=docs/results/faults
nice -n 10 "$PY" -m lunarfleet.cli experiment --policy rainbow-e2e --mode centralized,decentralized --episodes "${EPISODES:-200}" \
  --parallel 8 --delay 20ms --jitter 5ms --loss 0.1 --no-progress --out "$out/modes_target"
nice -n 10 "$PY" -m lunarfleet.cli experiment --policy rainbow-e2e --mode centralized,decentralized --episodes "${SWEEP_EPISODES:-20}" \
  --parallel 4 --delay 0,20ms --loss 0,0.1 --no-progress --out "$out/modes_sweep"
