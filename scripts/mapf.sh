#!/usr/bin/env bash
# learned-mapf from scratch (policies/learned/train_mapf.py has the stages and the Config): POGEMA's generator makes
# the instances (.venv-pogema), our refined LaCAM labels them, BC, then Config.dagger_rounds DAgger rounds
# (.venv, with torch), and the last net is shipped as policies/shipped/learned_mapf.npz. A stage whose output is
# in $OUT (default runs/mapf) is skipped, so a rerun resumes; delete $OUT to start again.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/mapf}
export OMP_NUM_THREADS=1
train() { nice .venv/bin/python policies/learned/train_mapf.py "$@" --out "$OUT"; }
nice .venv-pogema/bin/python policies/learned/train_mapf.py instances --out "$OUT"
train teacher
train train 0
rounds=$(.venv/bin/python -c "from policies.learned.train_mapf import Config; print(Config.dagger_rounds)")
for k in $(seq 1 "$rounds"); do
    train dagger "$k"
    train train "$k"
done
train ship
