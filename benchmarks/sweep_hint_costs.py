"""Sweep the belief planner's step costs (policies/features/belief.py) with the belief-greedy reference on
the selection suite (seeds 2000-2199; never the validation suite), JSON out. Chose
STEP_COST_SMALL = 1.5, STEP_COST_NEAR_LARGE = 0.5.

    python benchmarks/sweep_hint_costs.py --out docs/results/hint_cost_sweep.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numba
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the repo root: benchmarks.machine

import policies.features.belief as belief  # noqa: E402
from benchmarks.machine import print_and_save  # noqa: E402
from policies.planners.belief_greedy import greedy_actions, slot_starts  # noqa: E402
from worldsim.config import SELECTION_SEEDS, preset  # noqa: E402
from worldsim.engine import World  # noqa: E402

GRID = [(1.0, 0.0), (1.5, 0.0), (1.5, 0.5), (2.0, 0.5), (2.0, 1.0), (3.0, 1.0)]


def run(small: float, near: float, seeds) -> dict:
    belief.STEP_COST_SMALL, belief.STEP_COST_NEAR_LARGE = small, near
    belief._features = numba.njit(belief._features.py_func)  # globals are compile-time constants: recompile
    cfg = preset("paper")
    slots = slot_starts(cfg)
    ms = []
    for s in seeds:
        w = World.from_seed(cfg, s)
        tracker = belief.BeliefTracker(cfg, 1)
        while not w.done:
            o = w.observe()[None]
            a = greedy_actions(tracker.features(o), slots)
            tracker.record_actions(o, a)
            w.step(int(a[0]))
        ms.append(w.metrics)
    ok = [m for m in ms if m.success]
    mean = lambda k: float(np.mean([getattr(m, k) for m in ok]))
    return {"small_cost": small, "near_large_cost": near, "success": len(ok) / len(ms),
            "path_length": mean("path_length"), "small_crossings": mean("small_crossings"), "near_large": mean("near_large")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out")
    args = ap.parse_args()
    rows = [run(s, n, SELECTION_SEEDS) for s, n in GRID]
    print_and_save(json.dumps({"suite": "selection 2000-2199", "policy": "belief-greedy", "rows": rows}, indent=1), args.out)


if __name__ == "__main__":
    main()
